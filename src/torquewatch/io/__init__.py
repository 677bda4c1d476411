"""Input/output at the edges: sample logs (.npz), and later ROS bags and the live node."""

from .logs import read_log, write_log

__all__ = ["read_log", "write_log"]
