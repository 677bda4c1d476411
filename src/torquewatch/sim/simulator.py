"""The simulated arm: MuJoCo physics at 1 kHz, Baxter-like position control, Baxter-like sensors, contacts.

The MuJoCo model (``mjModel``) is built once from the robot with its model error and stays constant;
the state (``mjData``, the setpoint trajectory, active contacts, noise generator) belongs to one
:class:`ArmSimulator` run. Everything is deterministic for a given seed.

Control (Baxter's position mode): a command is a target pose; the controller plans a quintic from its
current setpoint (and setpoint velocity) to the target, with a duration set by ``move_speed``, and a
joint servo tracks it: PD about the setpoint, integral action, and a feed-forward gravity compensation
computed from the *nominal* model (the URDF, as a real controller only knows its model) less the
controller's internal model of the parallel springs; the total is clamped to the URDF's effort limits.
Halting is commanding the current measured position, as Baxter's SDK does. Besides planned moves
(:meth:`ArmSimulator.command`) the controller takes what Baxter's takes on its joint-command topic: a
position target tracked at Baxter's joint speed limit (:meth:`ArmSimulator.track`, last command wins), torque
mode (:meth:`ArmSimulator.torque_mode`: the commanded torques on top of the nominal gravity compensation, the
position servo off; zero torque is Baxter's zero-g) and a disabled arm (:meth:`ArmSimulator.disable`: no motor
torque at all, as after ``/robot/set_super_stop``).

The arm (what the detectors do not know): the nominal model with ``model_error`` on link masses and
centres of mass, an optional payload, viscous and Coulomb joint friction that differ from the URDF's,
and on the robot's spring-loaded joints (Baxter: s1) a geometric extension spring in parallel with the
actuator (:class:`GeometricSpring`; its stiffness differs from the controller's model by up to
``spring_error``).

Sensors (``/robot/joint_states``): published at ``rate_hz`` (default 100 Hz); joint angles quantized by
the encoder resolution, velocities with noise, and the measured joint torque at the actuator output
(the servo's torque, as on Baxter's series-elastic actuators: the parallel spring's torque is not in
it) with white noise, a constant per-joint offset and a slow drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..model import Robot, perturbed_robot
from ..samples import InputError, Sample
from ..trajectory import quintic_position
from . import _servo
from .mjcf import Obstacle, build_mjcf, servo_gains

__all__ = ["SimConfig", "Truth", "ArmSimulator", "GeometricSpring", "BAXTER_S1_SPRING", "CONTACT_ON_N",
           "POSITION_SPEED_RATIO"]

#: Ground truth counts a contact from the first instant its force exceeds this (N).
CONTACT_ON_N = 1.0
#: Baxter's position mode moves each joint at most at this fraction of its URDF velocity limit (baxter_interface's
#: default joint position speed, ``set_joint_position_speed(0.3)``).
POSITION_SPEED_RATIO = 0.3


@dataclass(frozen=True)
class GeometricSpring:
    """An extension spring between a point at ``lever_a`` m from a joint axis on the parent link and a point at
    ``lever_b`` m on the child link; ``angle_offset`` rad is the joint angle at which the two points line up
    on the same side. Its length is L(θ) = √(a² + b² − 2ab cos(θ − θ₀)) and its torque on the joint
    τ(θ) = −k (L − L₀) ∂L/∂θ = −k (L − L₀) a b sin(θ − θ₀) / L (N·m), with stiffness k (N/m) and free
    length L₀ (m)."""

    stiffness: float
    lever_a: float
    lever_b: float
    free_length: float
    angle_offset: float

    def torque(self, angle: float) -> float:
        """τ(θ) (N·m) at the joint angle θ (rad)."""
        psi = float(angle) - self.angle_offset
        a, b = self.lever_a, self.lever_b
        length = math.sqrt(a * a + b * b - 2.0 * a * b * math.cos(psi))
        return -self.stiffness * (length - self.free_length) * a * b * math.sin(psi) / length

    def scaled(self, factor: float) -> "GeometricSpring":
        return GeometricSpring(self.stiffness * factor, self.lever_a, self.lever_b, self.free_length,
                               self.angle_offset)


#: Baxter's s1 spring. Rethink does not publish its constants: these are assumed (levers 6 and 25 cm, free
#: length 12 cm), with stiffness and angle offset chosen so that the spring carries what the real recordings
#: in shared/real show the URDF's gravity model to be off by on s1 (about 13 N·m at s1 = −1.0 rad and 20 N·m
#: at −0.73 rad): about half of s1's gravity load, 24 N·m at the neutral pose.
BAXTER_S1_SPRING = GeometricSpring(stiffness=4265.0, lever_a=0.06, lever_b=0.25, free_length=0.12,
                                   angle_offset=-1.5305)


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings (units in the names' docs).

    physics_hz : physics and control rate (Hz);  rate_hz : sample publication rate (Hz), divides physics_hz
    torque_noise : N·m (std);  velocity_noise : rad/s (std);  encoder_resolution : rad (0 = exact)
    move_speed : rad/s, peak joint speed of a planned move;  min_move_time : s
    model_error : relative perturbation of link masses and centres of mass of the simulated arm against
        the nominal model;  payload_kg : unmodelled point mass at the hand (kg)
    spring : the parallel spring on the robot's ``spring_joints`` (None: no spring);  spring_error : the
        true spring's stiffness is the controller's model × (1 + U(±spring_error))
    friction_error : the arm's viscous damping is the URDF's × (1 + U(±friction_error));  coulomb_fraction :
        its Coulomb friction is this fraction of each joint's effort limit × (1 + U(±friction_error)) (N·m)
    torque_offset_std : N·m, per-joint constant sensor offset (std);  torque_drift_std : N·m, stationary
        std of a slow sensor drift (Ornstein–Uhlenbeck, time constant ``drift_time`` s)
    integral_gain : 1/s, the servo's integral action (ki = integral_gain × kp; 0: none)
    seed : random seed (moves, contacts, sensor noise; and the arm unless ``arm_seed`` is given)
    arm_seed : random seed of the arm alone (model error, friction, spring, sensor offsets: the same arm in
        runs with different ``seed``)
    """

    physics_hz: float = 1000.0
    rate_hz: float = 100.0
    torque_noise: float = 0.5
    velocity_noise: float = 0.005
    encoder_resolution: float = 2 * math.pi / 2**16
    move_speed: float = 0.4
    min_move_time: float = 1.0
    model_error: float = 0.03
    payload_kg: float = 0.0
    spring: GeometricSpring | None = BAXTER_S1_SPRING
    spring_error: float = 0.1
    friction_error: float = 0.5
    coulomb_fraction: float = 0.01
    torque_offset_std: float = 0.3
    torque_drift_std: float = 0.05
    drift_time: float = 60.0
    integral_gain: float = 2.0
    seed: int = 0
    arm_seed: int | None = None

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= self.physics_hz):
            raise InputError(f"rate: expected 0 < rate <= {self.physics_hz} Hz, got {self.rate_hz}")
        ratio = self.physics_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise InputError(f"rate: {self.rate_hz} Hz must divide the physics rate {self.physics_hz} Hz")
        for name in ("torque_noise", "velocity_noise", "encoder_resolution", "model_error", "payload_kg",
                     "spring_error", "friction_error", "coulomb_fraction", "torque_offset_std", "torque_drift_std",
                     "integral_gain"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise InputError(f"{name}: expected a finite value >= 0, got {value}")
        if self.move_speed <= 0:
            raise InputError(f"move_speed: expected > 0 rad/s, got {self.move_speed}")


@dataclass(frozen=True)
class Truth:
    """Ground truth at a sample: a contact acts (bool: from the first instant its force exceeds
    :data:`CONTACT_ON_N`), its link index (-1: none), the total contact force on the arm (3,) N and the point
    it acts at (3,) m, world frame."""

    contact: bool
    link: int
    force: np.ndarray
    point: np.ndarray


@dataclass
class _PointForce:
    body: int
    link: int
    point_local: np.ndarray
    force: np.ndarray | None = None        # constant world force (push)
    until: float = math.inf
    anchor: np.ndarray | None = None       # hold: spring to this world point
    stiffness: float = 0.0
    damping: float = 0.0
    max_force: float = math.inf
    slack: float = 0.0
    last_force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    last_point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    touching: bool = False  # its force has exceeded CONTACT_ON_N


_MODES = {"position": 0, "torque": 1, "disabled": 2}  # the compiled loop's mode numbers
_NOISE_BLOCK = 128  # samples of sensor noise drawn at a time


class ArmSimulator:
    """One simulated run of an arm (see the module docstring).

    Parameters
    ----------
    robot : Robot
        The nominal model (what detectors and the servo's gravity compensation know); the simulated arm
        is this model with the errors of ``config`` applied (``true_robot``, ``true_spring``).
    config : SimConfig
    obstacles : boxes in the world (real MuJoCo contacts with the links' capsules)
    start : (nq,) rad, initial pose (default: the robot's ``neutral`` or ``mid_range`` pose)
    """

    def __init__(self, robot: Robot, config: SimConfig | None = None, *, obstacles: tuple[Obstacle, ...] = (),
                 start: np.ndarray | None = None) -> None:
        self.config = config or SimConfig()
        self.robot = robot
        arm_seed = self.config.seed if self.config.arm_seed is None else self.config.arm_seed
        model_rng = np.random.default_rng([arm_seed, 1])
        cfg = self.config
        true_robot = robot
        if cfg.model_error > 0 or cfg.payload_kg > 0:
            true_robot = perturbed_robot(robot, model_rng, model_error=cfg.model_error, payload_kg=cfg.payload_kg)
        arm_rng = np.random.default_rng([arm_seed, 4])
        damping = robot.damping * (1.0 + arm_rng.uniform(-cfg.friction_error, cfg.friction_error, robot.nq))
        coulomb = cfg.coulomb_fraction * robot.effort_limit * (
            1.0 + arm_rng.uniform(-cfg.friction_error, cfg.friction_error, robot.nq))
        self.true_robot = true_robot.with_dynamic_parameters(true_robot.dynamic_parameters(), damping=damping,
                                                             friction=coulomb, name=true_robot.name)
        self.spring_joints = robot.spring_joints if cfg.spring is not None else ()
        self.spring_model = cfg.spring
        self.true_spring = None if cfg.spring is None else cfg.spring.scaled(
            1.0 + arm_rng.uniform(-cfg.spring_error, cfg.spring_error))
        self.torque_offset = arm_rng.normal(scale=cfg.torque_offset_std, size=robot.nq)
        self._drift = arm_rng.normal(scale=cfg.torque_drift_std, size=robot.nq)
        self.gains = servo_gains(robot)
        self._gravity_q = np.zeros((1, robot.nq))
        self._gravity_out = np.zeros((1, robot.nq))
        self._integral = np.zeros(robot.nq)
        self._ki_dt = cfg.integral_gain * self.gains.kp / cfg.physics_hz
        self._ki_on = bool(cfg.integral_gain > 0)
        self._integral_limit = 0.5 * np.asarray(robot.effort_limit)
        self.obstacles = tuple(obstacles)
        self.model = mujoco.MjModel.from_xml_string(
            build_mjcf(self.true_robot, self.gains, obstacles=self.obstacles, timestep=1.0 / self.config.physics_hz))
        if not self.obstacles:  # links collide with obstacles only: without any, skip collision detection (exact)
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.data = mujoco.MjData(self.model)
        self._bodies = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name) for name in robot.link_names]
        hand = self._bodies[-1]  # the hand's own inertia, which a picked load adds to (set_load)
        self._hand_inertia = (float(self.model.body_mass[hand]), self.model.body_ipos[hand].copy(),
                              self.model.body_iquat[hand].copy(), self.model.body_inertia[hand].copy())
        self.load_kg = 0.0
        self.load_com: np.ndarray | None = None
        self._body_to_link = {b: k for k, b in enumerate(self._bodies)}
        self._robot_geoms = {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name + "_capsule"): k
                             for k, name in enumerate(robot.link_names)}
        start = robot.named_poses.get("neutral", robot.named_poses["mid_range"]) if start is None else start
        start = np.asarray(start, dtype=float)
        if start.shape != (robot.nq,):
            raise InputError(f"start: expected {robot.nq} joint angles, got shape {start.shape}")
        self.data.qpos[:] = start
        self.data.ctrl[:robot.nq] = start
        self.data.ctrl[robot.nq:] = self.feedforward_torque(start)
        mujoco.mj_forward(self.model, self.data)
        self._noise = np.random.default_rng([self.config.seed, 2])
        self._noise_scale = np.array([cfg.velocity_noise] + ([1.0] if cfg.torque_drift_std > 0 else [])
                                     + [cfg.torque_noise])
        self._noise_block = np.zeros((0, len(self._noise_scale), robot.nq))
        self._noise_next = 0
        self._drift_decay = math.exp(-1.0 / (cfg.rate_hz * cfg.drift_time))
        self._steps_per_sample = int(round(self.config.physics_hz / self.config.rate_hz))
        self._dt = 1.0 / self.config.physics_hz
        self._step = 0
        self._setpoints = start[None, :].copy()   # future setpoints, one per physics step
        self._setpoint_index = 0
        self._setpoint_velocity = np.zeros(robot.nq)
        self.q_cmd = start.copy()
        self._forces: list[_PointForce] = []
        self._last_sample: Sample | None = None
        nq = robot.nq
        self._servo_gain = self.model.actuator_gainprm[:nq, 0].copy()
        self._servo_bias = self.model.actuator_biasprm[:nq, :3].copy()
        self.mode = "position"          # "position", "torque" or "disabled"
        self._torque_command = np.zeros(nq)
        # the compiled servo loop on this run's mjModel/mjData (step, run_steps, advance, measure); the Python servo
        # it replaced is the tests' reference (tests/servo_reference.py)
        springs = [np.zeros(5) if spring is None else np.array(
            [spring.stiffness, spring.lever_a, spring.lever_b, spring.free_length, spring.angle_offset])
            for spring in (self.true_spring, self.spring_model)]
        self._servo = _servo.ServoLoop(self.model._address, self.data._address, self._dt, *robot.kernel_constants,
                                       np.asarray(self._ki_dt, dtype=float), self._integral_limit, self._ki_on,
                                       np.asarray(self.spring_joints, dtype=np.int32), *springs)
        self._servo_owner = (self.model, self.data)  # the loop holds their addresses: they must stay these
        self._force_table: tuple[np.ndarray, ...] | None = None
        self._servo_inputs: tuple = ()    # what the compiled loop was last configured with
        # the sensors: the reading (q rad, qd rad/s, tau N·m) is written into _reading; an Ornstein–Uhlenbeck drift
        # advanced over one sample period, in place
        self._reading = np.zeros((3, nq))
        self._no_reading = np.zeros((0, nq))
        drift_gain = cfg.torque_drift_std * math.sqrt(1.0 - self._drift_decay * self._drift_decay)
        self._servo.sensors(cfg.encoder_resolution, self.torque_offset, self._drift, self._drift_decay, drift_gain,
                            cfg.torque_drift_std > 0, *self._reading)

    # -- time -------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self._step * self._dt

    @property
    def sample_period(self) -> float:
        """Time between published samples (s)."""
        return self._steps_per_sample * self._dt

    @property
    def setpoint(self) -> np.ndarray:
        return self._setpoints[min(self._setpoint_index, len(self._setpoints) - 1)].copy()

    @property
    def moving(self) -> bool:
        """True while the setpoint trajectory of the last command is still running."""
        return self._setpoint_index < len(self._setpoints) - 1

    def spring_torque(self, q: np.ndarray, *, true: bool = True) -> np.ndarray:
        """Torque of the parallel springs (N·m, (nq,)) at q: the arm's own (``true``) or the controller's model."""
        spring = self.true_spring if true else self.spring_model
        torque = np.zeros(self.robot.nq)
        for joint in self.spring_joints:
            torque[joint] = spring.torque(q[joint])
        return torque

    def feedforward_torque(self, q: np.ndarray) -> np.ndarray:
        """The servo's gravity compensation at q (N·m, (nq,)): the *nominal* model's gravity less the
        controller's spring model, as Baxter's controller computes it (it knows its URDF, not the arm)."""
        # the compiled kernel straight on this step's buffers (1 kHz: skip the public call's checks)
        self._gravity_q[0] = q
        self.robot.kernels.gravity(self._gravity_q, self._gravity_out)
        torque = self._gravity_out[0].copy()
        for joint in self.spring_joints:
            torque[joint] -= float(self.spring_model.torque(q[joint]))
        return torque

    # -- commands -----------------------------------------------------------------------------------
    def _position_target(self, q_target: np.ndarray) -> np.ndarray:
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (self.robot.nq,) or not np.all(np.isfinite(q_target)):
            raise InputError(f"q_cmd: expected {self.robot.nq} finite joint angles")
        self._set_mode("position")
        return np.clip(q_target, self.robot.position_lower, self.robot.position_upper)

    def _set_mode(self, mode: str) -> None:
        """Switch the servo: position (PD on), torque or disabled (PD off); the integral restarts."""
        if mode == self.mode:
            return
        nq = self.robot.nq
        on = mode == "position"
        self.model.actuator_gainprm[:nq, 0] = self._servo_gain if on else 0.0
        self.model.actuator_biasprm[:nq, :3] = self._servo_bias if on else 0.0
        self._integral[:] = 0.0
        if on:  # hold where the arm is until told otherwise
            q = self.data.qpos.copy()
            self._setpoints = q[None, :]
            self._setpoint_index = 0
        self.mode = mode

    def command(self, q_target: np.ndarray) -> float:
        """Command a target pose (rad, (nq,)); returns the planned move duration (s)."""
        q_target = self._position_target(q_target)
        start = self.setpoint
        velocity = self._current_setpoint_velocity()
        distance = float(np.max(np.abs(q_target - start)))
        duration = max(self.config.min_move_time, 1.875 * distance / self.config.move_speed)
        n = int(math.ceil(duration / self._dt))
        times = self._dt * np.arange(1, n + 1)
        self._setpoints = quintic_position(start, q_target, duration, times, v0=velocity)
        self._setpoint_index = 0
        self.q_cmd = q_target.copy()
        return duration

    def halt(self, position: np.ndarray | None = None) -> None:
        """Command ``position`` (rad, (nq,); default the last measured one: Baxter SDK's stop) and hold it."""
        q = position if position is not None else (
            self._last_sample.q if self._last_sample is not None else self.data.qpos.copy())
        q = self._position_target(q)
        self._setpoints = q[None, :].copy()
        self._setpoint_index = 0
        self.q_cmd = self._setpoints[0].copy()

    def track(self, q_target: np.ndarray, *, speed_ratio: float = POSITION_SPEED_RATIO) -> None:
        """Baxter's position mode: move every joint's setpoint straight to ``q_target`` (rad, (nq,)) at most at
        ``speed_ratio`` × its velocity limit, from where the setpoint is now (the last command wins)."""
        q_target = self._position_target(q_target)
        start = self.setpoint
        step = speed_ratio * self.robot.velocity_limit * self._dt        # rad per physics step, (nq,)
        distance = q_target - start
        n = max(1, int(math.ceil(float(np.max(np.abs(distance) / step)))))
        k = np.arange(1, n + 1)[:, None]
        self._setpoints = start + np.clip(distance, -step * k, step * k)
        self._setpoint_index = 0
        self.q_cmd = q_target.copy()

    def follow_path(self, times: np.ndarray, points: np.ndarray) -> None:
        """A trajectory controller's way (ros2_control's JointTrajectoryController): the setpoint goes from where
        it is now through ``points`` (rad, (k, nq)) at ``times`` (s from now, increasing, (k,)), linear in
        between, and holds the last point (the last command wins)."""
        times = np.asarray(times, dtype=float)
        points = np.array([self._position_target(p) for p in np.asarray(points, dtype=float)])
        if times.ndim != 1 or len(times) != len(points) or len(times) == 0 or np.any(np.diff(times) <= 0):
            raise InputError("times: expected increasing times (s), one per point")
        start = self.setpoint
        if times[0] > 0:
            times, points = np.append(0.0, times), np.vstack([start, points])
        n = max(1, int(math.ceil(times[-1] / self._dt)))
        steps = self._dt * np.arange(1, n + 1)
        self._setpoints = np.column_stack([np.interp(steps, times, points[:, j]) for j in range(points.shape[1])])
        self._setpoint_index = 0
        self.q_cmd = points[-1].copy()

    def torque_mode(self, torque: np.ndarray) -> None:
        """Baxter's torque mode: ``torque`` (N·m, (nq,)) on top of the controller's gravity compensation, the
        position servo off (zero torque: zero-g, the arm floats)."""
        torque = np.asarray(torque, dtype=float)
        if torque.shape != (self.robot.nq,) or not np.all(np.isfinite(torque)):
            raise InputError(f"torque: expected {self.robot.nq} finite joint torques (N·m)")
        self._set_mode("torque")
        self._torque_command = np.clip(torque, -self.robot.effort_limit, self.robot.effort_limit)
        self.q_cmd = self.data.qpos.copy()

    def disable(self) -> None:
        """No motor torque at all (Baxter after ``/robot/set_super_stop``): the arm falls under gravity against
        its joint friction, until a new command enables it again."""
        self._set_mode("disabled")

    def apply(self, command) -> None:
        """Send a :class:`torquewatch.reaction.ReactionCommand` (position: hold it at once; torque: torque mode)."""
        if command.mode == "torque":
            self.torque_mode(command.values)
        else:
            self.halt(command.values)

    def _current_setpoint_velocity(self) -> np.ndarray:
        i = self._setpoint_index
        if i <= 0 or i >= len(self._setpoints):
            return np.zeros(self.robot.nq)
        return (self._setpoints[i] - self._setpoints[i - 1]) / self._dt

    # -- a load in the hand ---------------------------------------------------------------------------------
    def set_load(self, mass_kg: float, com: np.ndarray | None = None) -> None:
        """The hand now holds a point load of ``mass_kg`` kg at ``com`` (3,) m in the last link's frame (default:
        the robot's tool point), on top of ``payload_kg``: the hand body's mass, centre of mass and inertia change in
        this run's mjModel from the next step (a grasp welds the object to the hand); 0 puts it down."""
        mass = float(mass_kg)
        if not (math.isfinite(mass) and mass >= 0.0):
            raise InputError(f"mass_kg: expected a finite mass >= 0 kg, got {mass_kg!r}")
        where = self.robot.tool_point if com is None else np.asarray(com, dtype=float)
        if where.shape != (3,) or not np.all(np.isfinite(where)):
            raise InputError(f"com: expected 3 finite coordinates (m), got {com!r}")
        hand = self._bodies[-1]
        mass0, ipos0, iquat0, diagonal0 = self._hand_inertia
        rotation0 = np.empty(9)
        mujoco.mju_quat2Mat(rotation0, iquat0)
        rotation0 = rotation0.reshape(3, 3)
        total = mass0 + mass
        centre = (mass0 * ipos0 + mass * where) / total
        # the hand's inertia about the new centre of mass (parallel axes), in the body frame
        inertia = rotation0 @ np.diag(diagonal0) @ rotation0.T
        for m, c in ((mass0, ipos0), (mass, where)):
            d = c - centre
            inertia = inertia + m * ((d @ d) * np.eye(3) - np.outer(d, d))
        principal, axes = np.linalg.eigh(inertia)
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, axes.reshape(-1))
        self.model.body_mass[hand] = total
        self.model.body_ipos[hand] = centre
        self.model.body_iquat[hand] = quat
        self.model.body_inertia[hand] = np.maximum(principal, 1e-9)
        self.load_kg = mass
        self.load_com = where.copy() if mass > 0 else None

    # -- contacts ---------------------------------------------------------------------------------------
    def _point_world(self, body: int, point_local: np.ndarray) -> np.ndarray:
        return self.data.xpos[body] + self.data.xmat[body].reshape(3, 3) @ point_local

    def start_hold(self, link: int, point_local: np.ndarray, *, stiffness: float = 6000.0, damping: float = 80.0,
                   max_force: float = 400.0, slack: float = 0.004) -> None:
        """A hand grips ``point_local`` (link frame, m) of link ``link`` and holds it where it is now: a
        spring-damper (N/m, N·s/m) to that world point, saturating at ``max_force`` N, that gives ``slack`` m
        before it pulls (fingers and skin: the servo's integral action still creeps the settled arm by a few
        millimetres, which a hand does not resist)."""
        body = self._bodies[link]
        anchor = self._point_world(body, np.asarray(point_local, dtype=float))
        self._forces.append(_PointForce(body, link, np.asarray(point_local, dtype=float), anchor=anchor,
                                        stiffness=stiffness, damping=damping, max_force=max_force, slack=slack))
        self._force_table = None

    def release(self) -> None:
        """End every hold and push."""
        self._forces.clear()
        self._force_table = None

    def push(self, link: int, point_local: np.ndarray, force: np.ndarray, duration: float) -> None:
        """A force pulse ``force`` (3,) N, world frame, at ``point_local`` of link ``link`` for ``duration`` s."""
        self._forces.append(_PointForce(self._bodies[link], link, np.asarray(point_local, dtype=float),
                                        force=np.asarray(force, dtype=float), until=self.t + duration))
        self._force_table = None

    def _truth(self) -> Truth:
        if not self._forces and self.data.ncon == 0:
            return Truth(False, -1, np.zeros(3), np.zeros(3))
        total = np.zeros(3)
        moment_point = np.zeros(3)
        link = -1
        best = 0.0
        for source in self._forces:
            if not source.touching:
                continue
            magnitude = float(np.linalg.norm(source.last_force))
            total += source.last_force
            if magnitude >= best:
                best, link, moment_point = magnitude, source.link, source.last_point
        wrench = np.zeros(6)
        for i in range(self.data.ncon):
            contact = self.data.contact[i]
            g1, g2 = int(contact.geom1), int(contact.geom2)
            if g1 in self._robot_geoms:
                sign, k = -1.0, self._robot_geoms[g1]
            elif g2 in self._robot_geoms:
                sign, k = 1.0, self._robot_geoms[g2]
            else:
                continue
            mujoco.mj_contactForce(self.model, self.data, i, wrench)
            force = sign * contact.frame.reshape(3, 3).T @ wrench[:3]  # contact frame -> world, on the arm
            magnitude = float(np.linalg.norm(force))
            if magnitude <= CONTACT_ON_N:
                continue
            total += force
            if magnitude >= best:
                best, link, moment_point = magnitude, k, contact.pos.copy()
        on = best > 0.0 or any(source.touching for source in self._forces)
        return Truth(on, link if on else -1, total, moment_point if on else np.zeros(3))

    def _drop_ended_forces(self, t: float) -> None:
        """Forget the point forces that ended at or before time ``t`` (s)."""
        kept = [f for f in self._forces if t < f.until]
        if len(kept) != len(self._forces):
            self._forces = kept
            self._force_table = None

    def _point_force_table(self) -> tuple[np.ndarray, ...]:
        """The point forces as the compiled loop's arrays (built again only when they change)."""
        if self._force_table is None:
            forces = self._forces
            k = len(forces)
            vec = lambda values: np.array(values, dtype=float).reshape(k, 3)  # noqa: E731
            self._force_table = (
                np.array([f.body for f in forces], dtype=np.int32), vec([f.point_local for f in forces]),
                vec([np.zeros(3) if f.force is None else f.force for f in forces]),
                vec([np.zeros(3) if f.anchor is None else f.anchor for f in forces]),
                np.array([f.until for f in forces], dtype=float),
                np.array([f.anchor is not None for f in forces], dtype=np.int32),
                np.array([f.stiffness for f in forces], dtype=float), np.array([f.damping for f in forces], dtype=float),
                np.array([f.max_force for f in forces], dtype=float), np.array([f.slack for f in forces], dtype=float),
                vec([f.last_force for f in forces]), vec([f.last_point for f in forces]),
                np.array([f.touching for f in forces], dtype=np.uint8))
        return self._force_table

    def run_steps(self, n: int) -> None:
        """``n`` physics steps (the controller, forces and integration of the module docstring, compiled: no
        Python per step)."""
        if n <= 0:
            return
        self._run_compiled(n, self._no_reading)

    def _run_compiled(self, n: int, noise: np.ndarray) -> None:
        """n compiled steps, then the sensors' reading when ``noise`` has rows (see :meth:`_sensor_noise`)."""
        if self.model is not self._servo_owner[0] or self.data is not self._servo_owner[1]:
            raise InputError("model, data: replaced after the simulator was built (build a new ArmSimulator)")
        table = self._point_force_table()
        if not self._setpoints.flags.c_contiguous:
            self._setpoints = np.ascontiguousarray(self._setpoints)
        configured = self._servo_inputs
        if (not configured or configured[0] is not self._setpoints or configured[1] is not self._torque_command
                or configured[2] is not table):
            self._servo.configure(self._setpoints, self._torque_command, self._integral, *table)
            self._servo_inputs = (self._setpoints, self._torque_command, table)
        self._servo.run(n, self._step, self._setpoint_index, _MODES[self.mode], noise)
        self._step += n
        self._setpoint_index += n
        if self._forces and n > 0:
            last_force, last_point, touching = table[-3:]
            for k, source in enumerate(self._forces):
                source.last_force, source.last_point = last_force[k].copy(), last_point[k].copy()
                source.touching = source.touching or bool(touching[k])
            self._drop_ended_forces((self._step - 1) * self._dt)

    # -- stepping ---------------------------------------------------------------------------------------
    def step(self) -> None:
        """One physics step (1 ms by default): setpoint, servo, contact forces, integration."""
        self._run_compiled(1, self._no_reading)

    def advance(self) -> tuple[Sample, Truth]:
        """Run the physics to the next publication time and return the published sample and the truth."""
        self._run_compiled(self._steps_per_sample, self._sensor_noise())
        return self._sample_and_truth()

    def measure(self) -> tuple[Sample, Truth]:
        """The sensors' reading now (Baxter-like noise and quantization) and the ground truth."""
        self._run_compiled(0, self._sensor_noise())  # torques and kinematics of this very state, then the sensors
        return self._sample_and_truth()

    def _sensor_noise(self) -> np.ndarray:
        """This sample's noise, (2 or 3, nq): velocity (rad/s), the drift's unit innovation when there is a drift,
        torque (N·m); drawn from the run's generator in blocks of samples, in the order single draws would take."""
        if self._noise_next >= len(self._noise_block):
            scale = self._noise_scale
            block = self._noise.standard_normal((_NOISE_BLOCK, len(scale), self.robot.nq))
            self._noise_block = block * scale[None, :, None]
            self._noise_next = 0
        self._noise_next += 1
        return self._noise_block[self._noise_next - 1]

    def _sample_and_truth(self) -> tuple[Sample, Truth]:
        """The reading the compiled loop just wrote (quantized angles, velocities and torques with noise, offset
        and drift) as a Sample, and the truth."""
        sample = Sample(t=self.t, q=self._reading[0].copy(), qd=self._reading[1].copy(), tau=self._reading[2].copy(),
                        q_cmd=self.q_cmd.copy())
        self._last_sample = sample
        return sample, self._truth()
