"""Input/output at the edges: sample logs (.npz), ROS 1 and ROS 2 bags, the live nodes are in torquewatch.ros."""

from pathlib import Path

from ..samples import InputError, SampleLog
from .bags import command_topic, parse_payload_states, read_bag, write_bag
from .logs import match_joints, read_log, write_log

__all__ = ["command_topic", "load_samples", "parse_payload_states", "match_joints", "read_bag", "read_log", "write_bag", "write_log"]


def load_samples(path: str | Path, joint_names: tuple[str, ...], *, topic: str | None = None,
                 task_topic: str | None = None, payload_states: dict[int, float] | None = None) -> SampleLog:
    """A ``.npz`` log, a ROS 1 ``.bag`` or a ROS 2 bag folder, with its joints matched by name to
    ``joint_names`` (``topic``: the bag's joint-state topic, default the first that carries them all), and the
    announcements of the load in the hand it holds (a bag's ``/torquewatch/payload``, or its ``task_topic`` states
    mapped by ``payload_states``; see :func:`read_bag`)."""
    path = Path(path)
    if path.suffix == ".bag" or path.is_dir():
        return read_bag(path, joint_names, states_topic=topic, command_topic=command_topic(joint_names),
                        task_topic=task_topic, payload_states=payload_states)
    if task_topic is not None:
        raise InputError("task-topic: only for a bag (an .npz log carries its announcements)")
    log, _ = read_log(path)
    return match_joints(log, joint_names)
