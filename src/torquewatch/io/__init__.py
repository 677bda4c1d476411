"""Input/output at the edges: sample logs (.npz), and later ROS bags and the live node."""

from .logs import match_joints, read_log, write_log

__all__ = ["match_joints", "read_log", "write_log"]
