"""Simulated arms behind a robot's live topics, in real time: ``torquewatch ros-sim`` (Baxter on ROS 1:
:class:`SimNode`) and ``torquewatch ros2-sim`` (a ros2_control arm on ROS 2: :class:`Ros2SimNode`). They join the
simulator (:mod:`torquewatch.sim`) and a middleware; they know no detector."""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from ..reaction import PathHistory
from ..samples import InputError
from .node import by_name as _by_name, install_stop_signals as _install_stop_signals
from .ros1 import (POSITION_MODE, SUPER_STOP, TORQUE_MODE, JOINT_STATES, check_master as _check_master,
                   command_topic as _command_topic, gravity_topic as _gravity_topic, init_node as _init_node,
                   joint_command_class, require_ros as _require_ros,
                   sea_joint_state_class)

__all__ = ["SimNode", "Ros2SimNode", "run_sim_node", "run_ros2_sim_node"]

log = logging.getLogger(__name__)

#: Baxter's controller holds the arm where it is when its last command is older than this (s).
COMMAND_TIMEOUT_S = 0.2
#: a target is reached within this distance (rad, every joint).
ARRIVAL_RAD = 0.02
#: a command has come to rest when it moves slower than this (rad/s, every joint) — a program that
#: filters its command towards the target as baxter_interface does comes to rest within a few cm of it.
RESTING_RAD_S = 0.1
#: the hold scenario: the hand grips after the arm stayed this long (s) at its third target.
HOLD_AFTER_STAY_S = 0.3


class SimNode:
    """The MuJoCo arm behind Baxter's topics in real time (``torquewatch ros-sim``): publishes
    ``/robot/joint_states`` at the sample rate (all 17 of Baxter's joints, alphabetical, effort = measured
    torque) and obeys ``/robot/limb/<arm>/joint_command`` as Baxter's controller does: at each control tick the
    last command received wins; a position target (mode 1) is tracked at Baxter's joint speed limit; torque mode
    (mode 3) applies the commanded torques on top of the controller's gravity compensation (nominal model); a
    command older than :data:`COMMAND_TIMEOUT_S` makes the arm hold where it is; ``/robot/set_super_stop``
    disables the motors for good (a real Baxter needs ``/robot/set_super_enable`` and a person; ros-sim has no
    enable: restart it).

    ``scenario``: ``free``; ``hold_after_move_3`` (a hand grips the forearm once the arm has reached its third
    target — within 0.02 rad of a command that has come to rest — and stayed there 0.3 s, or at once when the
    command moves on before that, however the commands come); ``push`` (a 0.3 s push of 15–40 N on a random
    link from ``push_start`` s on, every ``push_every`` s)."""

    SCENARIOS = ("free", "hold_after_move_3", "push")

    def __init__(self, robot, *, scenario: str = "free", seed: int = 0, arm_seed: int = 0,
                 still_speed: float = 0.05, push_every: float = 3.0, push_start: float = 2.0,
                 rate_hz: float = 100.0) -> None:
        from ..sim import ArmSimulator, SimConfig, default_hold

        if scenario not in self.SCENARIOS:
            raise InputError(f"scenario: expected one of {', '.join(self.SCENARIOS)}, got {scenario!r}")
        self.robot = robot
        self.scenario = scenario
        self.all_joints = self._published_joints(robot)
        self.sim = ArmSimulator(robot, SimConfig(seed=seed, arm_seed=arm_seed, rate_hz=rate_hz))
        self._arm_index = [self.all_joints.index(n) for n in robot.joint_names]
        self._hold = default_hold(robot)
        self._rng = np.random.default_rng([seed, 3])
        self._lock = threading.Lock()
        self._pending: tuple[str, np.ndarray, float] | None = None
        self._command: tuple[str, np.ndarray] | None = None
        self._command_wall: float | None = None
        self._timed_out = True
        self._disable_pending = False
        self.disabled_stamp: float | None = None
        self.commands = {"position": 0, "torque": 0, "ignored": 0}
        self.commands_by_caller: dict[str, int] = {}
        self.last_command_stamp_by_caller: dict[str, float] = {}
        self.timeouts = 0
        self.targets_reached = 0
        self._reached: list[np.ndarray] = []
        self.reached_stamps: list[float] = []
        self._departed = False
        self._command_history = PathHistory(0.1)   # the position commands of the last 0.1 s
        self._last_command: np.ndarray | None = None
        self._hold_command: np.ndarray | None = None
        self._recent_path = PathHistory(0.5)       # the arm's measured path of the last 0.5 s
        self._held = False
        self.grip_stamp: float | None = None
        self._third_since: float | None = None
        self._next_push = float(push_start)
        if not push_every > 0:
            raise InputError(f"push_every: expected > 0 s, got {push_every}")
        self.push_every = push_every
        self.still_speed = still_speed
        self.contact_onset_stamp: float | None = None
        self.contact_force_n = 0.0
        self.max_contact_force_n = 0.0
        self._still_from: float | None = None
        self.end_stamp: float | None = None
        self._stop = threading.Event()

    @staticmethod
    def _published_joints(robot) -> tuple[str, ...]:
        """Every joint the robot's joint states carry, in their order (Baxter: 17, alphabetical)."""
        from ..io.bags import BAXTER_JOINT_ORDER

        if not set(robot.joint_names) <= set(BAXTER_JOINT_ORDER):
            raise InputError(f"robot: ros-sim simulates a Baxter arm, got {robot.name}")
        return BAXTER_JOINT_ORDER

    def request_stop(self, _reason: str = "") -> None:
        self._stop.set()

    def _on_command(self, message) -> None:
        values = _by_name(message.names, message.command, self.robot.joint_names) \
            if message.mode in (POSITION_MODE, TORQUE_MODE) else None
        if values is None or not np.all(np.isfinite(values)):
            with self._lock:
                self.commands["ignored"] += 1
            return
        mode = "position" if message.mode == POSITION_MODE else "torque"
        caller = (getattr(message, "_connection_header", None) or {}).get("callerid", "?")
        import rospy

        with self._lock:
            self._pending = (mode, values, time.monotonic())
            self.commands[mode] += 1
            self.commands_by_caller[caller] = self.commands_by_caller.get(caller, 0) + 1
            self.last_command_stamp_by_caller[caller] = rospy.get_time()

    def _on_super_stop(self, _message) -> None:
        with self._lock:
            self._disable_pending = True

    def _control_tick(self, now: float) -> None:
        """Baxter's controller at one tick: the last command wins; a stale one holds the arm where it is."""
        with self._lock:
            pending, self._pending = self._pending, None
            disable, self._disable_pending = self._disable_pending, False
        sim = self.sim
        if disable and sim.mode != "disabled":
            sim.disable()
            self.disabled_stamp = sim.t
            log.warning("ros-sim: %s received: the arm's motors are disabled", SUPER_STOP)
        if sim.mode == "disabled":
            return
        if pending is not None:
            mode, values, wall = pending
            self._command_wall = wall
            self._timed_out = False
            if mode == "torque":
                sim.torque_mode(values)
            elif self._command is None or self._command[0] != "position" or \
                    not np.array_equal(values, self._command[1]) or sim.mode != "position":
                sim.track(values)
            self._command = (mode, values)
        elif not self._timed_out and self._command_wall is not None and \
                now - self._command_wall > COMMAND_TIMEOUT_S:
            self._timed_out = True
            self.timeouts += 1
            self._command = None
            sim.halt(sim.data.qpos.copy())  # Baxter holds where the arm is

    def _tick_and_wait(self, due: float):
        """One control tick and one sample of the simulator, then wait until ``due`` (time.monotonic()): (sample,
        truth, (position, velocity, effort) of every published joint, the arm's filled in, the others 0)."""
        self._control_tick(time.monotonic())
        sample, truth = self.sim.advance()
        n_all = len(self.all_joints)
        position, velocity, effort = [0.0] * n_all, [0.0] * n_all, [0.0] * n_all
        for j, i in enumerate(self._arm_index):
            position[i], velocity[i], effort[i] = float(sample.q[j]), float(sample.qd[j]), float(sample.tau[j])
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        return sample, truth, (position, velocity, effort)

    def _scenario_step(self, stamp: float) -> None:
        sim = self.sim
        if self.scenario in ("hold_after_move_3", "hold") and not self._held and self.targets_reached >= 3:
            third = self._reached[2]
            command = self._command[1] if self._command is not None and self._command[0] == "position" else None
            moved_on = command is not None and float(np.max(np.abs(command - third))) > ARRIVAL_RAD
            stayed = self._third_since is not None and stamp - self._third_since >= HOLD_AFTER_STAY_S
            if stayed or moved_on:  # a hand takes hold where the arm is: 0.3 s at its third target, or as it leaves
                sim.start_hold(self._hold.link, self._hold.point)
                self._held = True
                self.grip_stamp = stamp
        elif self.scenario == "push" and sim.t >= self._next_push:
            from ..sim.scenarios import _random_push

            spec = _random_push(self.robot, self._rng, sim.t)
            rotation, _ = sim.true_robot.link_pose(sim.data.qpos.copy(), self.robot.link_names[spec.link])
            sim.push(spec.link, spec.point, rotation @ spec.force, spec.duration)
            self._next_push += self.push_every

    def spin(self) -> None:
        import rospy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Empty

        JointCommand = joint_command_class()
        SEAJointState = sea_joint_state_class()
        publisher = rospy.Publisher(JOINT_STATES, JointState, queue_size=10, tcp_nodelay=True)
        arm = self.robot.joint_names[0].split("_", 1)[0]
        gravity_publisher = rospy.Publisher(_gravity_topic(arm), SEAJointState, queue_size=1, tcp_nodelay=True)
        gravity = SEAJointState(name=list(self.robot.joint_names))
        rospy.Subscriber(_command_topic(arm), JointCommand, self._on_command, queue_size=10, tcp_nodelay=True)
        rospy.Subscriber(SUPER_STOP, Empty, self._on_super_stop, queue_size=1)
        period = 1.0 / self.sim.config.rate_hz
        message = JointState(name=list(self.all_joints))
        start = time.monotonic()
        k = 0
        while not self._stop.is_set() and not rospy.is_shutdown():
            sample, truth, (position, velocity, effort) = self._tick_and_wait(start + (k + 1) * period)
            k += 1
            stamp = rospy.Time.now()
            message.header.seq = k
            message.header.stamp = stamp
            message.position, message.velocity, message.effort = position, velocity, effort
            publisher.publish(message)
            gravity.header.stamp = stamp
            gravity.actual_position, gravity.actual_effort = sample.q.tolist(), sample.tau.tolist()
            gravity.gravity_model_effort = self.sim.feedforward_torque(self.sim.data.qpos).tolist()
            gravity_publisher.publish(gravity)
            self._account(sample, truth, stamp.to_sec())
            self._scenario_step(stamp.to_sec())

    def _account(self, sample, truth, stamp: float) -> None:
        """Targets reached: the arm within ARRIVAL_RAD of a position command that has come to rest (it moved less
        than RESTING_RAD_S over the last 0.1 s), after having been away from it, and not the target reached last.
        A command that jumps to where the arm has just been (a halt, a retract: a point of its last 0.5 s of path) is
        a hold, no target."""
        command = self._command[1] if self._command is not None and self._command[0] == "position" else None
        history = self._command_history
        recent = self._recent_path
        recent.add(stamp, sample.q)
        if command is not None:
            previous = self._last_command
            if previous is not None and not np.array_equal(command, previous):
                jump = float(np.max(np.abs(command - previous))) > ARRIVAL_RAD
                on_path = jump and min(float(np.max(np.abs(command - q)))
                                       for _, q in recent) <= ARRIVAL_RAD
                if on_path:
                    self._hold_command, self._departed = command.copy(), False
                elif self._hold_command is not None and \
                        float(np.max(np.abs(command - self._hold_command))) > ARRIVAL_RAD:
                    self._hold_command = None
            self._last_command = command
            history.add(stamp, command)
            error = float(np.max(np.abs(sample.q - command)))
            if error > ARRIVAL_RAD and self._hold_command is None:
                self._departed = True
            since, before = history.oldest
            resting = stamp - since >= 0.05 and \
                float(np.max(np.abs(command - before))) <= RESTING_RAD_S * (stamp - since)
            new = not self._reached or float(np.max(np.abs(command - self._reached[-1]))) > ARRIVAL_RAD
            if self._departed and resting and error <= ARRIVAL_RAD and new:
                self._reached.append(command.copy())
                self.reached_stamps.append(stamp)
                self.targets_reached += 1
                self._departed = False
        else:
            history.clear()
        if self.targets_reached >= 3 and self._third_since is None and \
                float(np.max(np.abs(sample.q - self._reached[2]))) <= ARRIVAL_RAD:
            self._third_since = stamp
        elif self._third_since is not None and not self._held and \
                float(np.max(np.abs(sample.q - self._reached[2]))) > ARRIVAL_RAD:
            self._third_since = None
        if truth.contact and self.contact_onset_stamp is None:
            self.contact_onset_stamp = stamp
        self.contact_force_n = float(np.linalg.norm(truth.force))
        self.max_contact_force_n = max(self.max_contact_force_n, self.contact_force_n)
        speed = float(np.max(np.abs(self.sim.data.qvel)))
        if speed >= self.still_speed:
            self._still_from = None
        elif self._still_from is None:
            self._still_from = stamp
        self.end_stamp = stamp

    def summary(self) -> dict:
        return {"scenario": self.scenario, "targets_reached": self.targets_reached,
                "targets_reached_stamps": list(self.reached_stamps), "grip_stamp": self.grip_stamp,
                "contact_onset_stamp": self.contact_onset_stamp, "contact_force_n": self.contact_force_n,
                "max_contact_force_n": self.max_contact_force_n, "still_from_stamp": self._still_from,
                "end_stamp": self.end_stamp, "commands": dict(self.commands),
                "commands_by_caller": dict(self.commands_by_caller),
                "last_command_stamp_by_caller": dict(self.last_command_stamp_by_caller), "timeouts": self.timeouts,
                "disabled_stamp": self.disabled_stamp}


def run_sim_node(robot, *, summary_path: Path | None = None, master_timeout: float = 5.0,
                 **options) -> dict:
    """Start ``torquewatch ros-sim`` and spin until SIGINT/SIGTERM; write the summary JSON; return it."""
    _require_ros()
    import rospy

    node = SimNode(robot, **options)  # bad options fail before the master is asked for
    _check_master(master_timeout)
    _init_node("torquewatch_sim")
    _install_stop_signals(node.request_stop)
    try:
        node.spin()
    finally:
        rospy.signal_shutdown("torquewatch ros-sim stops")
        summary = node.summary()
        if summary_path is not None:
            Path(summary_path).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


# -- a ros2_control arm behind its ROS 2 topics ------------------------------------------------------------------
#: the rates of the arms' joint-state streams (Hz): Franka's FCI at 1 kHz, UR's RTDE at 500 Hz
ROS2_SIM_RATES_HZ = {"panda": 1000.0, "ur3": 500.0, "ur5": 500.0, "ur10": 500.0}
#: joints a robot's /joint_states carries beside the arm's (franka_ros2 publishes the gripper's fingers too)
ROS2_EXTRA_JOINTS = {"panda": ("panda_finger_joint1", "panda_finger_joint2")}


class Ros2SimNode(SimNode):
    """The MuJoCo arm behind ros2_control's topics in real time (``torquewatch ros2-sim``): publishes
    ``/joint_states`` (``sensor_msgs/JointState``, effort = measured joint torque, reliable keep-last 10 as
    joint_state_broadcaster does) at the robot's rate, and follows ``/<controller>/joint_trajectory`` as the
    JointTrajectoryController does: a new trajectory replaces the one followed, from where the setpoint is, through
    its points at their ``time_from_start`` (a header stamp in the future delays it), and the arm holds at the last
    point; there is no command timeout. A trajectory for other joints, with points of the wrong length, times not
    increasing or not finite is rejected (counted in ``commands.ignored``), as the controller rejects it.

    ``scenario``: ``free``; ``hold`` (a hand grips the forearm once the arm has reached its third target and
    stayed there 0.3 s, or as it leaves it: the ros-sim rule); ``push`` (0.3 s pushes of 15–40 N on a random link
    from ``push_start`` s on, every ``push_every`` s). The summary adds the measured path every 10 ms
    (``path_stamps``, ``path``) and the last trajectory taken."""

    SCENARIOS = ("free", "hold", "push")

    def __init__(self, robot, *, controller: str = "joint_trajectory_controller",
                 joint_states: str = "/joint_states", domain_id: int | None = None, distro: str = "jazzy",
                 **options) -> None:
        options.setdefault("rate_hz", ROS2_SIM_RATES_HZ.get(robot.name, 1000.0))
        super().__init__(robot, **options)
        self.controller = controller
        self.joint_states_topic = joint_states
        self.domain_id = domain_id
        self.distro = distro
        self._path_stamps: list[float] = []
        self._path: list[list[float]] = []
        self._last_path_stamp = -np.inf
        self.last_trajectory: dict | None = None

    @staticmethod
    def _published_joints(robot) -> tuple[str, ...]:
        return tuple(robot.joint_names) + ROS2_EXTRA_JOINTS.get(robot.name, ())

    def _on_trajectory(self, message) -> None:
        from .ros2 import TrajectoryPlayback

        playback = TrajectoryPlayback(self.robot.joint_names)
        now = time.time()
        if not playback.take(message, now, None):
            with self._lock:
                self.commands["ignored"] += 1
            return
        names = list(message.joint_names)
        index = [names.index(n) for n in self.robot.joint_names]
        times = np.array([p.time_from_start.to_sec() for p in message.points])
        points = np.array([[p.positions[i] for i in index] for p in message.points], dtype=float)
        stamp = message.header.stamp.to_sec()
        if stamp > now:  # a trajectory that starts later: the setpoint waits where it is until then
            times = times + (stamp - now)
        with self._lock:
            self._pending = ("trajectory", (times, points), time.monotonic())
            self.commands["position"] += 1
            self.last_trajectory = {"received_stamp": now, "times": times.tolist(), "points": points.tolist()}

    def _control_tick(self, now: float) -> None:
        """The JointTrajectoryController at one tick: the last trajectory wins; the arm holds at its end."""
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        _, (times, points), wall = pending
        self._command_wall = wall
        self.sim.follow_path(times, points)
        self._command = ("position", points[-1].copy())

    def _account(self, sample, truth, stamp: float) -> None:
        super()._account(sample, truth, stamp)
        if stamp - self._last_path_stamp >= 0.01 - 1e-6:
            self._last_path_stamp = stamp
            self._path_stamps.append(stamp)
            self._path.append([round(float(v), 6) for v in sample.q])

    def spin(self) -> None:
        from . import ros2_msgs as msg
        from .ros2 import Ros2Context, domain_id_from_env, trajectory_topic

        context = Ros2Context("torquewatch_sim", domain_id=domain_id_from_env(self.domain_id), distro=self.distro)
        self.context = context
        writer = context.writer(self.joint_states_topic, msg.JointState)
        context.reader(trajectory_topic(self.controller), msg.JointTrajectory, self._on_trajectory)
        context.start()
        period = 1.0 / self.sim.config.rate_hz
        names = list(self.all_joints)
        start = time.monotonic()
        epoch = time.time()  # stamps at the nominal sample times, as a robot stamps its measurements
        k = 0
        try:
            while not self._stop.is_set():
                sample, truth, (position, velocity, effort) = self._tick_and_wait(start + (k + 1) * period)
                k += 1
                stamp = epoch + k * period
                writer.write(msg.JointState(header=msg.Header(stamp=msg.Time.from_sec(stamp)), name=names,
                                            position=position, velocity=velocity, effort=effort))
                self._account(sample, truth, stamp)
                self._scenario_step(stamp)
        finally:
            context.close()

    def summary(self) -> dict:
        result = super().summary()
        for key in ("timeouts", "disabled_stamp", "last_command_stamp_by_caller", "commands_by_caller"):
            result.pop(key, None)
        result.update({"robot": self.robot.name, "rate_hz": self.sim.config.rate_hz, "controller": self.controller,
                       "last_trajectory": self.last_trajectory, "path_stamps": self._path_stamps,
                       "path": self._path})
        return result


def run_ros2_sim_node(robot, *, summary_path: Path | None = None, **options) -> dict:
    """Start ``torquewatch ros2-sim`` and spin until SIGINT/SIGTERM (or ``duration``); write the summary JSON."""
    from .node import install_stop_signals

    node = Ros2SimNode(robot, **options)
    install_stop_signals(node.request_stop)
    try:
        node.spin()
    finally:
        summary = node.summary()
        if summary_path is not None:
            Path(summary_path).write_text(json.dumps(summary) + "\n")
    return summary
