"""Input/output at the edges: sample logs (.npz), ROS 1 and ROS 2 bags, the live ROS 1 node."""

from pathlib import Path

from ..samples import SampleLog
from .bags import command_topic, read_bag, write_bag
from .logs import match_joints, read_log, write_log

__all__ = ["command_topic", "load_samples", "match_joints", "read_bag", "read_log", "write_bag", "write_log"]


def load_samples(path: str | Path, joint_names: tuple[str, ...], *, topic: str | None = None) -> SampleLog:
    """A ``.npz`` log, a ROS 1 ``.bag`` or a ROS 2 bag folder, with its joints matched by name to
    ``joint_names`` (``topic``: the bag's joint-state topic, default the first that carries them all)."""
    path = Path(path)
    if path.suffix == ".bag" or path.is_dir():
        return read_bag(path, joint_names, states_topic=topic, command_topic=command_topic(joint_names))
    log, _ = read_log(path)
    return match_joints(log, joint_names)
