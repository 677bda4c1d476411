"""Live ROS: the transport-free monitor node (:mod:`.node`), its ROS 1 (:mod:`.ros1`, rospy) and ROS 2
(:mod:`.ros2`, DDS with cyclonedds) adapters, the simulated arms behind the robots' topics (:mod:`.sim_node`) and
the recorders (:mod:`.recorder`). Nothing here is imported by the core: ``import torquewatch`` never loads a
middleware."""

from .node import MonitorNode, NodeSummary

__all__ = ["MonitorNode", "NodeSummary"]
