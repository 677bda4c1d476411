"""MuJoCo simulation of an arm: Baxter-like position control and sensors, model error, injected contacts."""

import os

# headless rendering (the demo's image of the arm): EGL unless the user chose a backend; must precede mujoco
os.environ.setdefault("MUJOCO_GL", "egl")

from .mjcf import Obstacle, ServoGains, build_mjcf, servo_gains
from .scenarios import (SCENARIOS, HoldSpec, LoadSpec, MoveRun, PushSpec, default_hold, pick_scenario,
                        pushes_during_fast_moves, random_targets, run_moves, simulate_scenario)
from .simulator import ArmSimulator, SimConfig, Truth

__all__ = ["ArmSimulator", "HoldSpec", "MoveRun", "Obstacle", "PushSpec", "SCENARIOS", "ServoGains", "SimConfig",
           "Truth", "build_mjcf", "default_hold", "LoadSpec", "pick_scenario", "pushes_during_fast_moves", "random_targets", "run_moves", "servo_gains", "simulate_scenario"]
