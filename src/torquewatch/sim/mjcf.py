"""MJCF for the simulated arm, built from a :class:`torquewatch.Robot` (the URDF's chain, with its model
error applied): bodies with the URDF placements and inertias, hinge joints with the URDF's damping,
ranges and effort limits, capsule collision geometry along each link, and Baxter-like joint position
servos: a position actuator (PD about the setpoint) and a motor actuator per joint that carries the
controller's feed-forward (gravity compensation from the *nominal* model, integral action), set by the
simulator at every step. The joint's ``actuatorfrcrange`` clamps their sum to the effort limit.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np
import pinocchio as pin

from ..model import Robot

__all__ = ["Obstacle", "ServoGains", "build_mjcf", "servo_gains"]


@dataclass(frozen=True)
class Obstacle:
    """A fixed box in the world: centre (3,) m, half sizes (3,) m."""

    centre: tuple[float, float, float]
    half_size: tuple[float, float, float]
    name: str = "obstacle"


@dataclass(frozen=True)
class ServoGains:
    """Joint position servo gains: stiffness kp (N·m/rad) and damping kv (N·m·s/rad), (nq,) each."""

    kp: np.ndarray
    kv: np.ndarray


def servo_gains(robot: Robot, *, stiffness_per_effort: float = 4.0, damping_ratio: float = 1.0) -> ServoGains:
    """Baxter-like gains: kp = 4 × effort limit (so 0.25 rad of error saturates a joint), kv for the given
    damping ratio on the diagonal of M(q) at the robot's start pose."""
    q = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    kp = stiffness_per_effort * np.asarray(robot.effort_limit)
    inertia = np.diag(robot.mass_matrix(q))
    kv = 2.0 * damping_ratio * np.sqrt(kp * inertia)
    return ServoGains(kp, kv)


def _vec(values) -> str:
    return " ".join(f"{float(v):.12g}" for v in values)


def _quat(rotation: np.ndarray) -> str:
    q = pin.Quaternion(rotation)
    return _vec([q.w, q.x, q.y, q.z])


def build_mjcf(robot: Robot, gains: ServoGains, *, obstacles: tuple[Obstacle, ...] = (),
               timestep: float = 0.001) -> str:
    """MJCF text of ``robot`` (fixed base) with servos and ``obstacles``.

    Link geoms collide with obstacles only (contype 1 / conaffinity 0 against 0 / 1), not with each other.
    """
    model = robot.pin_model
    capsules = robot.link_capsules()
    g = robot.gravity_vector
    lines = [f'<mujoco model={quoteattr(robot.name)}>',
             '  <compiler angle="radian" autolimits="true"/>',
             f'  <option timestep="{timestep}" integrator="implicitfast" gravity="{_vec(g)}"/>',
             '  <visual><global offwidth="960" offheight="720"/><headlight ambient="0.35 0.35 0.35"/></visual>',
             '  <asset><texture name="sky" type="skybox" builtin="gradient" rgb1="0.95 0.96 1" rgb2="0.65 0.72 0.82" '
             'width="64" height="64"/></asset>',
             '  <worldbody>',
             '    <light pos="0 -1 3" dir="0 0.3 -1" diffuse="0.8 0.8 0.8"/>',
             '    <light pos="2 2 3" dir="-0.5 -0.5 -1" diffuse="0.4 0.4 0.4"/>',
             '    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.9" rgba="0.85 0.85 0.88 1" '
             'contype="0" conaffinity="0"/>']
    indent = "    "
    for j in range(1, model.njoints):
        k = j - 1
        placement = model.jointPlacements[j]
        joint = model.joints[j]
        short = joint.shortname()
        axis = {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0), "JointModelRZ": (0, 0, 1)}.get(short)
        if axis is None:
            axis = tuple(joint.extract().axis)
        inertia = model.inertias[j]
        i_c = inertia.inertia
        name = robot.link_names[k]
        lines.append(f'{indent}<body name={quoteattr(name)} pos="{_vec(placement.translation)}" '
                     f'quat="{_quat(placement.rotation)}">')
        lower, upper = robot.position_lower[k], robot.position_upper[k]
        limits = f'range="{lower:.12g} {upper:.12g}" ' if np.isfinite(lower) and np.isfinite(upper) else ""
        effort = robot.effort_limit[k]
        lines.append(f'{indent}  <joint name={quoteattr(robot.joint_names[k])} type="hinge" axis="{_vec(axis)}" '
                     f'{limits}damping="{robot.damping[k]:.12g}" armature="{robot.armature[k]:.12g}" '
                     f'frictionloss="{robot.friction[k]:.12g}" '
                     f'actuatorfrcrange="{-effort:.12g} {effort:.12g}"/>')
        lines.append(f'{indent}  <inertial pos="{_vec(inertia.lever)}" mass="{inertia.mass:.12g}" '
                     f'fullinertia="{_vec([i_c[0, 0], i_c[1, 1], i_c[2, 2], i_c[0, 1], i_c[0, 2], i_c[1, 2]])}"/>')
        start, end, radius = capsules[k]
        shade = 0.55 + 0.06 * (k % 2)
        if np.linalg.norm(end - start) > 1e-6:
            lines.append(f'{indent}  <geom name={quoteattr(name + "_capsule")} type="capsule" '
                         f'fromto="{_vec(start)} {_vec(end)}" size="{radius:.6g}" contype="1" conaffinity="0" '
                         f'rgba="{shade} {shade} {shade + 0.1} 1" mass="0"/>')
        else:
            lines.append(f'{indent}  <geom name={quoteattr(name + "_capsule")} type="sphere" pos="{_vec(start)}" '
                         f'size="{radius:.6g}" contype="1" conaffinity="0" rgba="{shade} {shade} {shade} 1" mass="0"/>')
        indent += "  "
    for _ in range(1, model.njoints):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    for obstacle in obstacles:
        lines.append(f'    <geom name={quoteattr(obstacle.name)} type="box" pos="{_vec(obstacle.centre)}" '
                     f'size="{_vec(obstacle.half_size)}" contype="0" conaffinity="1" rgba="0.8 0.3 0.2 1"/>')
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for k, joint_name in enumerate(robot.joint_names):
        lines.append(f'    <position name={quoteattr(joint_name + "_servo")} joint={quoteattr(joint_name)} '
                     f'kp="{gains.kp[k]:.12g}" kv="{gains.kv[k]:.12g}"/>')
    for joint_name in robot.joint_names:
        lines.append(f'    <motor name={quoteattr(joint_name + "_feedforward")} joint={quoteattr(joint_name)} gear="1"/>')
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines)
