"""Scenarios on the simulated arm: timed random moves (the seed's experiment), holds, pushes, obstacles,
with an optional detector in the loop whose alarm starts a reaction (halt, retract, comply)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..model import Robot, random_surface_push, random_targets
from ..samples import InputError, SampleLog
from .mjcf import Obstacle
from .simulator import ArmSimulator, SimConfig

__all__ = ["MoveRun", "HoldSpec", "PushSpec", "LoadSpec", "pick_scenario", "random_targets", "run_moves", "simulate_scenario", "SCENARIOS",
           "pushes_during_fast_moves",
           "default_hold"]

SCENARIOS = ("free", "hold", "push", "obstacle", "sweep", "pick")
#: The force levels (N) of the ``sweep`` scenario: detection by force.
SWEEP_FORCES_N = (3.0, 5.0, 10.0, 20.0, 40.0)
#: A hold "after move k" grips this long (s) before move k + 1 is commanded (the arm has settled: the servo's
#: integral action may still creep it by millimetres, which the hold's slack takes up).
HOLD_LEAD_S = 0.05


@dataclass(frozen=True)
class HoldSpec:
    """A hand grips link ``link`` at ``point`` (link frame, m) from ``t_start`` s (or after move
    ``after_move``: :data:`HOLD_LEAD_S` before the next move is commanded) and holds it in place."""

    link: int
    point: np.ndarray
    after_move: int | None = None
    t_start: float | None = None


@dataclass(frozen=True)
class PushSpec:
    """A force pulse ``force`` (3,) N on link ``link`` at ``point`` (link frame, m), from ``t_start`` s for
    ``duration`` s; ``force`` is in the world frame, or with ``link_frame`` in the link's frame at the
    pulse's start (then held fixed in the world)."""

    link: int
    point: np.ndarray
    force: np.ndarray
    t_start: float
    duration: float
    link_frame: bool = False


@dataclass(frozen=True)
class LoadSpec:
    """From ``t`` s the hand picks up (or, with 0, puts down) a load of ``mass_kg`` kg at ``com`` (3,) m in the last
    link's frame (None: the tool point); its weight comes onto (or off) the hand linearly over ``ramp_s`` s, as an
    object is lifted off (or set down on) its support (0: at once)."""

    t: float
    mass_kg: float
    com: np.ndarray | None = None
    ramp_s: float = 0.15


def default_hold(robot: Robot) -> HoldSpec:
    """A hand around the forearm: 70 % along the third link from the end."""
    k = max(0, robot.nq - 3)
    start, end, _ = robot.link_capsules()[k]
    return HoldSpec(k, start + 0.7 * (end - start))


@dataclass
class MoveRun:
    """The record of a run: the log with ground truth, the move active at each sample (1-based; 0 before
    the first command), the detector's decisions, and what happened (``interrupted``: Ctrl-C/SIGTERM ended
    it early; the log holds the samples so far)."""

    log: SampleLog
    move_index: np.ndarray
    moves_commanded: int
    moves_completed: int
    decisions: list | None = None
    detection_t: float | None = None
    detected_during_move: int | None = None
    halted: bool = False
    contact_onset_t: float | None = None
    alarm_qpos: np.ndarray | None = None
    alarm_decision: object | None = None
    move_start_t: list[float] = field(default_factory=list)
    interrupted: bool = False
    loads: tuple[LoadSpec, ...] = ()


class InLoop(Protocol):
    """What runs in the loop with the simulated arm (the evaluation's :class:`torquewatch.monitor.Monitor`: the
    simulator knows no detector): ``step(sample)`` for every sample returns an object with ``new_alarm`` (bool),
    ``command`` (a command for :meth:`ArmSimulator.apply`, or None) and ``decision``; ``decisions``: what it
    kept."""

    decisions: list | None

    def step(self, sample): ...


def run_moves(sim: ArmSimulator, targets: np.ndarray, *, move_time: float = 4.0, rest_before: float = 1.0,
              in_loop: "Callable[[ArmSimulator], InLoop] | None" = None, hold: HoldSpec | None = None, pushes: tuple[PushSpec, ...] = (), after_halt: float = 1.0,
              arrival_tolerance: float = 0.02, duration: float | None = None,
              progress: Callable[[float, float], None] | None = None, keep_on_interrupt: bool = False,
              loads: tuple[LoadSpec, ...] = ()) -> MoveRun:
    """Command ``targets`` one every ``move_time`` s after ``rest_before`` s of rest, then rest one more
    ``move_time``; ``in_loop(sim)`` builds what runs on every sample (:class:`InLoop`, e.g. a detector's
    monitor): from its first alarm with a command, that command is sent at every sample (no further moves; the
    run ends ``after_halt`` s after the alarm). ``loads``: the hand picks up and puts
    down loads (:meth:`ArmSimulator.set_load`); the log's ``payload_kg`` records the load in the hand."""
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    n_moves = targets.shape[0]
    command_times = [rest_before + k * move_time for k in range(n_moves)]
    end_t = rest_before + n_moves * move_time + move_time if duration is None else duration
    hold_t = None
    if hold is not None:
        if hold.t_start is not None:
            hold_t = hold.t_start
        elif hold.after_move is not None:
            if not 1 <= hold.after_move < n_moves:
                raise InputError(f"hold: after_move must be between 1 and {n_moves - 1}")
            hold_t = command_times[hold.after_move] - HOLD_LEAD_S
    pending_pushes = sorted(pushes, key=lambda p: p.t_start)
    pending_loads = sorted(loads, key=lambda spec: spec.t)
    ramp = None  # (spec, mass before) while a load comes on or off
    rows = {name: [] for name in ("t", "q", "qd", "tau", "q_cmd", "contact", "link", "force", "point", "move",
                                  "payload")}
    monitor = in_loop(sim) if in_loop is not None else None
    next_move = 0
    completed = 0
    was_moving = False
    events = {"detection_t": None, "detected_during_move": None, "halted": False, "contact_onset_t": None,
              "alarm_qpos": None, "alarm_decision": None}
    move_start_t: list[float] = []
    halt_t = None
    interrupted = False
    try:
        while sim.t < end_t - 1e-9 and (halt_t is None or sim.t < halt_t + after_halt - 1e-9):
            if halt_t is None and next_move < n_moves and sim.t >= command_times[next_move] - 1e-9:
                sim.command(targets[next_move])
                move_start_t.append(sim.t)
                next_move += 1
                was_moving = True
            if hold_t is not None and sim.t >= hold_t - 1e-9:
                sim.start_hold(hold.link, hold.point)
                hold_t = None
            while pending_pushes and sim.t >= pending_pushes[0].t_start - 1e-9:
                p = pending_pushes.pop(0)
                force = p.force
                if p.link_frame:
                    rotation, _ = sim.true_robot.link_pose(sim.data.qpos.copy(), sim.robot.link_names[p.link])
                    force = rotation @ p.force
                sim.push(p.link, p.point, force, p.duration)
            while pending_loads and sim.t >= pending_loads[0].t - 1e-9:
                spec = pending_loads.pop(0)
                ramp = (spec, sim.load_kg, sim.load_com)
            if ramp is not None:  # the weight comes on (or off) the hand over the ramp, one step per sample
                spec, before, before_com = ramp
                share = 1.0 if spec.ramp_s <= 0 else min(1.0, (sim.t - spec.t + sim.sample_period) / spec.ramp_s)
                com = spec.com if spec.mass_kg > 0 else before_com
                sim.set_load(before + share * (spec.mass_kg - before), com)
                if share >= 1.0:
                    sim.set_load(spec.mass_kg, spec.com)
                    ramp = None
            sample, truth = sim.advance()
            if was_moving and not sim.moving and halt_t is None:
                # a move is completed when the arm reached its target (a held arm does not)
                if np.max(np.abs(sample.q - targets[next_move - 1])) <= arrival_tolerance:
                    completed += 1
                    was_moving = False
            rows["t"].append(sample.t)
            rows["q"].append(sample.q)
            rows["qd"].append(sample.qd)
            rows["tau"].append(sample.tau)
            rows["q_cmd"].append(sample.q_cmd)
            rows["contact"].append(truth.contact)
            rows["link"].append(truth.link)
            rows["force"].append(truth.force)
            rows["point"].append(truth.point)
            rows["move"].append(next_move)
            rows["payload"].append(sim.load_kg)
            if truth.contact and events["contact_onset_t"] is None:
                events["contact_onset_t"] = sample.t
            if monitor is not None:
                step = monitor.step(sample)
                if step.new_alarm:
                    events.update(detection_t=sample.t, detected_during_move=next_move if next_move > 0 else None,
                                  alarm_qpos=sim.data.qpos.copy(), alarm_decision=step.decision)
                    if step.command is not None:
                        events["halted"] = True
                        halt_t = sample.t
                if step.command is not None:  # re-sent at every sample, as a live node does
                    sim.apply(step.command)
            if progress:
                progress(sim.t, end_t)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: keep the samples so far (rows cut to the last whole one)
        if not keep_on_interrupt:
            raise
        interrupted = True
        whole = min(len(v) for v in rows.values())
        for values in rows.values():
            del values[whole:]
    log = SampleLog(t=np.array(rows["t"]), q=np.array(rows["q"]), qd=np.array(rows["qd"]),
                    tau=np.array(rows["tau"]), q_cmd=np.array(rows["q_cmd"]), contact=np.array(rows["contact"]),
                    link=np.array(rows["link"]), force=np.array(rows["force"]), point=np.array(rows["point"]),
                    joint_names=sim.robot.joint_names, payload_kg=np.array(rows["payload"]) if loads else None)
    return MoveRun(log=log, move_index=np.array(rows["move"]), moves_commanded=n_moves, moves_completed=completed,
                   decisions=None if monitor is None else monitor.decisions, move_start_t=move_start_t,
                   interrupted=interrupted, loads=tuple(loads), **events)


def _random_push(robot: Robot, rng: np.random.Generator, t_start: float, *, duration: float = 0.3,
                 magnitude: tuple[float, float] = (15.0, 40.0), link: int | None = None) -> PushSpec:
    """A push on a random point of the surface of ``link`` (default: a random one of links 3..) (capsules),
    into the surface within 30° of the inward normal (link frame)."""
    k = int(rng.integers(min(2, robot.nq - 1), robot.nq)) if link is None else link
    point, push = random_surface_push(robot, k, rng, along=(0.2, 0.9))
    return PushSpec(k, point, rng.uniform(*magnitude) * push, t_start, duration, link_frame=True)


def pushes_during_fast_moves(robot: Robot, rng: np.random.Generator, config: SimConfig, *, n_moves: int = 30,
                             move_time: float = 2.5, amplitude: float = 0.5,
                             magnitude: tuple[float, float] = (20.0, 40.0), push_s: float = 0.4) -> MoveRun:
    """``n_moves`` fast moves (±``amplitude`` rad per joint in ``move_time`` s: up to ~1.3 rad/s on Baxter) from
    the neutral pose, each with one push of ``push_s`` s on a random point of links 3.. (``magnitude`` N,
    within 30° of the inward normal) 0.3–0.9 s into the move, its fastest part."""
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    targets = random_targets(robot, rng, n_moves, start=start, amplitude=amplitude)
    rest_before = 1.0
    pushes = tuple(_random_push(robot, rng, rest_before + m * move_time + rng.uniform(0.3, 0.9), duration=push_s,
                                magnitude=magnitude) for m in range(n_moves))
    return run_moves(ArmSimulator(robot, config, start=start), targets, move_time=move_time, rest_before=rest_before,
                     pushes=pushes)


def pick_scenario(robot: Robot, config: SimConfig, *, mass_kg: float, duration: float = 40.0,
                  move_time: float = 4.0, amplitude: float = 0.3, com_spread_m: float = 0.03,
                  push_every_s: float = 3.0, push_forces_n: tuple[float, ...] = (5.0, 10.0, 20.0, 40.0),
                  carry: bool = True) -> MoveRun:
    """Free motion (random moves of ±``amplitude`` rad every ``move_time`` s) in which the hand picks up a load of
    ``mass_kg`` kg, its centre of mass up to ``com_spread_m`` m off the tool point per axis, at rest before the
    move after a quarter of the run, and puts it down at rest before the move after three quarters of it; pushes
    of ``push_forces_n`` N (0.3 s, every ``push_every_s`` s, on a random link, a third of them on the last one)
    before, during and after, none within 1.5 s of the pick or the place. The run's ``loads`` and the log's
    ``payload_kg`` record the load; no announcement is made (``SampleLog.announcements``: the evaluation's modes).
    ``carry=False``: the same run (moves, pushes, noise) with the hand left empty, the twin the same pushes are
    compared with (its ``loads`` is empty)."""
    if not (mass_kg > 0 and np.isfinite(mass_kg)):
        raise InputError(f"mass_kg: expected a positive load (kg), got {mass_kg!r}")
    rng = np.random.default_rng([config.seed, 7])
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    rest_before = 1.0
    n_moves = max(4, int(np.ceil((duration - rest_before) / move_time)))
    targets = random_targets(robot, rng, n_moves, start=start, amplitude=amplitude)
    command_times = [rest_before + k * move_time for k in range(n_moves)]
    pick_t = command_times[max(1, n_moves // 4)] - 0.5
    place_t = command_times[max(2, (3 * n_moves) // 4)] - 0.5
    com = robot.tool_point + rng.uniform(-com_spread_m, com_spread_m, 3)
    loads = (LoadSpec(pick_t, mass_kg, com), LoadSpec(place_t, 0.0))
    pushes = []
    for i, t in enumerate(np.arange(2.0, duration - 1.0, push_every_s)):
        t = float(t) + rng.uniform(0.0, 1.0)
        if min(abs(t - pick_t), abs(t - place_t)) < 1.5 or t > duration - 1.0:
            continue
        link = robot.nq - 1 if i % 3 == 0 else int(rng.integers(min(2, robot.nq - 1), robot.nq))
        force = push_forces_n[i % len(push_forces_n)]
        pushes.append(_random_push(robot, rng, t, magnitude=(force, force), link=link))
    sim = ArmSimulator(robot, config, start=start)
    return run_moves(sim, targets, move_time=move_time, rest_before=rest_before, pushes=tuple(pushes),
                     duration=duration, loads=loads if carry else ())


def _obstacle_in_path(robot: Robot, start: np.ndarray, targets: np.ndarray, *, half_size: float = 0.03,
                      clearance: float = 0.05) -> tuple[Obstacle, int] | None:
    """A box of ``half_size`` m that a point of the arm (the middle of the forearm, else the end of the last
    link) will reach during one of the moves, placed at the first point of a path at least ``clearance`` m
    clear of the arm's start pose and of the pose that move starts from. Returns the box and the (0-based)
    move that reaches it, or None when no move goes far enough."""
    capsules = robot.link_capsules()
    forearm = max(0, robot.nq - 3)
    candidates = [(forearm, 0.5 * (capsules[forearm][0] + capsules[forearm][1]), capsules[forearm][2]),
                  (robot.nq - 1, capsules[-1][1], capsules[-1][2])]
    for k, local, radius in candidates:
        def point_at(q):
            rotation, origin = robot.link_pose(q, robot.link_names[k])
            return origin + rotation @ local

        away = radius + half_size + clearance
        previous = start
        for move, target in enumerate(targets):
            for fraction in np.linspace(0.3, 1.0, 15):
                centre = point_at(previous + fraction * (target - previous))
                if min(np.linalg.norm(centre - point_at(start)), np.linalg.norm(centre - point_at(previous))) > away:
                    return Obstacle(tuple(centre), (half_size, half_size, half_size)), move
            previous = target
    return None


def simulate_scenario(robot: Robot, scenario: str, *, duration: float = 30.0, config: SimConfig | None = None,
                      move_time: float = 4.0, amplitude: float = 0.3,
                      push_magnitude: tuple[float, float] = (15.0, 40.0),
                      progress: Callable[[float, float], None] | None = None,
                      keep_on_interrupt: bool = False, in_loop: "Callable[[ArmSimulator], InLoop] | None" = None,
                      after_alarm_s: float = 2.5, pick_kg: float = 0.5) -> MoveRun:
    """Run ``scenario`` (free, hold, push, obstacle, sweep) for ``duration`` s of random moves (±``amplitude`` rad,
    one every ``move_time`` s). ``push``: a 0.3 s push of ``push_magnitude`` N every 3 s on a random link;
    ``sweep``: a 0.3 s push every 2 s, link after link and force level after level (:data:`SWEEP_FORCES_N`).
    ``in_loop`` (see :func:`run_moves`) runs in the loop; its first alarm's command starts the reaction and the
    run then ends ``after_alarm_s`` later. ``pick``: :func:`pick_scenario` with a load of ``pick_kg`` kg (no detector in the loop)."""
    if scenario not in SCENARIOS:
        raise InputError(f"scenario: expected one of {', '.join(SCENARIOS)}, got {scenario!r}")
    config = config or SimConfig()
    if scenario == "pick":
        if in_loop is not None:
            raise InputError("detector: the pick scenario runs without a detector in the loop (replay its log)")
        return pick_scenario(robot, config, mass_kg=pick_kg, duration=duration, move_time=move_time,
                             amplitude=amplitude)
    rng = np.random.default_rng([config.seed, 3])
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    n_moves = max(2, int(np.ceil((duration - 1.0) / move_time)))
    targets = random_targets(robot, rng, n_moves, start=start, amplitude=amplitude)
    obstacles: tuple[Obstacle, ...] = ()
    hold = None
    pushes: tuple[PushSpec, ...] = ()
    if scenario == "sweep":  # every force level on every link, at rest and in motion (one push every 2 s)
        sweep = []
        for i, t in enumerate(np.arange(2.0, duration - 1.0, 2.0)):
            force = SWEEP_FORCES_N[(i // robot.nq) % len(SWEEP_FORCES_N)]
            sweep.append(_random_push(robot, rng, float(t), magnitude=(force, force), link=i % robot.nq))
        pushes = tuple(sweep)
    elif scenario == "hold":
        spec = default_hold(robot)
        hold = HoldSpec(spec.link, spec.point, after_move=max(1, n_moves // 3))
    elif scenario == "push":
        pushes = tuple(_random_push(robot, rng, float(t), magnitude=push_magnitude)
                       for t in np.arange(2.0, duration - 1.0, 3.0))
    elif scenario == "obstacle":
        placed = _obstacle_in_path(robot, start, targets)
        if placed is None:  # the random moves are all short: make the first one a shoulder swing
            swing = start.copy()
            swing[0] += 0.5 if start[0] + 0.5 < robot.position_upper[0] else -0.5
            targets[0] = swing
            placed = _obstacle_in_path(robot, start, targets)
        if placed is None:
            raise InputError("obstacle: no move of this robot reaches far enough to place an obstacle in its path")
        obstacles = (placed[0],)
    sim = ArmSimulator(robot, config, obstacles=obstacles, start=start)
    return run_moves(sim, targets, move_time=move_time, hold=hold, pushes=pushes, duration=duration,
                     progress=progress, keep_on_interrupt=keep_on_interrupt, in_loop=in_loop,
                     after_halt=after_alarm_s)
