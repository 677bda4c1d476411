"""Input/output at the edges: sample logs (.npz) and ROS 1 bags with Baxter's topics."""

from pathlib import Path

from ..samples import SampleLog
from .bags import command_topic, read_bag, write_bag
from .logs import match_joints, read_log, write_log

__all__ = ["command_topic", "load_samples", "match_joints", "read_bag", "read_log", "write_bag", "write_log"]


def load_samples(path: str | Path, joint_names: tuple[str, ...]) -> SampleLog:
    """A ``.npz`` log or a ROS 1 ``.bag``, with its joints matched by name to ``joint_names``."""
    path = Path(path)
    if path.suffix == ".bag":
        return read_bag(path, joint_names, command_topic=command_topic(joint_names))
    log, _ = read_log(path)
    return match_joints(log, joint_names)
