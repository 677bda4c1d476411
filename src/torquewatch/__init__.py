"""torquewatch: proprioceptive collision detection for robot arms.

Joint angles, velocities and torques in; collision, contact link and force out.
"""

import os as _os

# headless rendering (the demo's image of the arm) needs MuJoCo's EGL backend, chosen when mujoco is first
# imported: default to it unless the user chose a backend
_os.environ.setdefault("MUJOCO_GL", "egl")

from .detect import Decision, Detector, available_detectors, load_detector, make_detector
from .model import Robot, known_robots, load_robot
from .monitor import Monitor
from .reaction import Reaction
from .samples import InputError, PayloadAnnouncement, Sample, SampleLog

__all__ = ["Decision", "Detector", "InputError", "Monitor", "Reaction", "Robot", "PayloadAnnouncement", "Sample", "SampleLog",
           "available_detectors", "known_robots", "load_detector", "load_robot", "make_detector"]
__version__ = "0.1.0"
