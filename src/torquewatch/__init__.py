"""torquewatch: proprioceptive collision detection for robot arms.

Joint angles, velocities and torques in; collision, contact link and force out.
"""

from .model import Robot, known_robots, load_robot
from .samples import InputError, Sample

__all__ = ["InputError", "Robot", "Sample", "known_robots", "load_robot"]
__version__ = "0.1.0"
