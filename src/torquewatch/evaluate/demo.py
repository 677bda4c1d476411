"""The main job: the seed's experiment in simulation.

A Baxter-like simulated arm (with model error) is calibrated on a collision-free run, as a user would on
their own robot; then two runs of 10 random moves (±0.3 rad around the neutral pose, 4 s each) with the
detector in the loop: ``free`` (no alarm expected) and ``hold_after_move_3`` (a hand holds the forearm
after move 3: the alarm must come during move 4, and the arm reacts: ``halt`` commands its measured position,
``retract`` goes back along its path, ``comply`` floats it in zero-g). Each run reports the true contact force at
the alarm and 0.5 s and 2 s after it, by which a reaction is judged.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .metrics import force_after_alarm
from ..detect import DEFAULT_DETECTOR, Calibration, Detector, make_detector
from ..model import load_robot
from ..reaction import Reaction
from ..sim import ArmSimulator, HoldSpec, MoveRun, SimConfig, default_hold, random_targets, run_moves
from .closed_loop import monitor_in_loop

__all__ = ["DemoResult", "run_demo", "expected_outcome", "calibrate_on_simulated_arm", "short_link"]

log = logging.getLogger(__name__)

N_MOVES = 10
HOLD_AFTER = 3
MOVE_TIME = 4.0
AMPLITUDE = 0.3
AFTER_ALARM_S = 2.5  # a run goes on this long after its alarm (the force at +2 s judges the reaction)


@dataclass
class DemoResult:
    summary: dict
    runs: dict[str, MoveRun]
    calibration: Calibration | None
    detector: Detector
    sim: ArmSimulator
    files: list[Path]


ESTIMATE_AFTER_S = 0.1  # the estimate a reaction would act on: the last one this long after the alarm


def estimate_after_alarm(run: MoveRun, after_s: float = ESTIMATE_AFTER_S):
    """The last decision with a contact estimate (link, force) from the alarm to ``after_s`` s after it (the
    locator's posterior has then seen the contact for that long), or None."""
    decision = run.alarm_decision
    if decision is None or not run.decisions:
        return None
    best = decision if decision.force is not None else None
    for later in run.decisions:
        if decision.t < later.t <= decision.t + after_s + 1e-9 and later.force is not None and later.link is not None:
            best = later
    return best


def short_link(link: str | None) -> str:
    """A link name without its arm's prefix (``left_upper_forearm`` -> ``upper_forearm``; "—" for none), for
    tables and captions."""
    if link is None:
        return "—"
    return link.split("_", 1)[1] if link.startswith(("left_", "right_")) else link


def _truth_at(run: MoveRun, robot, t: float) -> tuple[str | None, float | None]:
    index = min(int(np.searchsorted(run.log.t, t - 1e-9)), len(run.log) - 1)
    if not run.log.contact[index]:
        return None, None
    return robot.link_names[int(run.log.link[index])], float(np.linalg.norm(run.log.force[index]))


def _run_summary(name: str, run: MoveRun, robot, reaction: Reaction) -> dict:
    """One run's entry of summary.json; at the alarm and :data:`ESTIMATE_AFTER_S` later, the true contact (link,
    |F| N) and the detector's estimate."""
    true_force = true_link = estimated_force = estimated_link = None
    later: dict = {"t": None, "estimated_link": None, "estimated_force_n": None, "true_link": None,
                   "true_force_n": None}
    decision = run.alarm_decision
    if decision is not None:
        true_link, true_force = _truth_at(run, robot, decision.t)
        if decision.force is not None:
            estimated_force = float(np.linalg.norm(decision.force))
        estimated_link = decision.link
        settled = estimate_after_alarm(run)
        t_later = decision.t + ESTIMATE_AFTER_S
        link_later, force_later = _truth_at(run, robot, t_later)
        later = {"t": t_later, "estimated_link": None if settled is None else settled.link,
                 "estimated_force_n": None if settled is None else float(np.linalg.norm(settled.force)),
                 "true_link": link_later, "true_force_n": force_later}
    return {"name": name, "moves_commanded": run.moves_commanded, "moves_completed": run.moves_completed,
            "collision_detected": run.detection_t is not None, "detected_during_move": run.detected_during_move,
            "halted": run.halted, "reaction": reaction.kind, "contact_onset_t": run.contact_onset_t,
            "detection_t": run.detection_t, "force_after_alarm_n": force_after_alarm(run.log, run.detection_t),
            "true_force_n": true_force, "estimated_force_n": estimated_force, "true_link": true_link,
            "estimated_link": estimated_link, "estimate_after_100ms": later}


def calibrate_on_simulated_arm(detector: Detector, config: SimConfig, *, seed: int = 0,
                               progress: Callable[[float, float], None] | None = None) -> Calibration:
    """Calibrate ``detector`` as a user would on their own robot: on a collision-free run of the simulated arm
    ``config`` (15 random moves of ±0.3 rad about the neutral pose, 4 s each, drawn from ``seed``), for 0.1 false
    alarms per hour. ``progress(t, end)`` follows the simulation."""
    model = detector.nominal_robot
    start = model.named_poses.get("neutral", model.named_poses["mid_range"])
    targets = random_targets(model, np.random.default_rng([seed, 11]), 15, start=start, amplitude=AMPLITUDE)
    run = run_moves(ArmSimulator(model, config, start=start), targets, move_time=MOVE_TIME, progress=progress)
    calibration = detector.calibrate(run.log, false_alarms_per_hour=0.1)
    log.info("calibrated %s on %.0f s of collision-free motion", detector.kind, calibration.duration_s)
    return calibration


def expected_outcome(summary: dict) -> list[str]:
    """What went differently from the experiment's expectation (empty when all is as expected)."""
    problems = []
    runs = {r["name"]: r for r in summary["runs"]}
    free, hold = runs["free"], runs["hold_after_move_3"]
    if free["collision_detected"]:
        problems.append(f"free run: false alarm at t = {free['detection_t']:.2f} s")
    if free["moves_completed"] != N_MOVES:
        problems.append(f"free run: {free['moves_completed']} of {N_MOVES} moves completed")
    if not hold["collision_detected"]:
        problems.append("hold run: the hold was not detected")
    elif hold["detected_during_move"] != HOLD_AFTER + 1:
        problems.append(f"hold run: detected during move {hold['detected_during_move']}, expected {HOLD_AFTER + 1}")
    if hold["collision_detected"] and not hold["halted"]:
        problems.append("hold run: the arm was not halted")
    return problems


def run_demo(*, detector: str = DEFAULT_DETECTOR, seed: int = 0, calibrate: bool = True,
             robot: str = "baxter_left", out: Path | None = None, config: SimConfig | None = None,
             payload_kg: float = 0.0, model_error: float = 0.03, reaction: Reaction | str = "halt",
             progress: Callable[[str, float], None] | None = None, render: bool = True) -> DemoResult:
    """Run the experiment; write ``summary.json``, plots, logs and the detector configuration to ``out``.

    The simulated arm (``seed``; or ``config``) carries ``payload_kg`` kg at the hand and ``model_error`` on its
    link masses and centres of mass, both unknown to the detector until it is calibrated. ``reaction``: what the
    arm does after the alarm (a :class:`torquewatch.reaction.Reaction` or its kind)."""
    reaction = Reaction(reaction) if isinstance(reaction, str) else reaction
    model = load_robot(robot)
    config = config or SimConfig(seed=seed, payload_kg=payload_kg, model_error=model_error)
    start = model.named_poses.get("neutral", model.named_poses["mid_range"])
    targets = random_targets(model, np.random.default_rng([seed, 10]), N_MOVES, start=start, amplitude=AMPLITUDE)
    det = make_detector(detector, model)

    def stage(name):
        return (lambda t, end: progress(name, t / end)) if progress else None

    calibration = None
    if calibrate:
        calibration = calibrate_on_simulated_arm(det, config, seed=seed, progress=stage("calibration run"))
    hold_spec = default_hold(model)
    runs: dict[str, MoveRun] = {}
    sim = None
    for name, hold in (("free", None), ("hold_after_move_3", HoldSpec(hold_spec.link, hold_spec.point,
                                                                      after_move=HOLD_AFTER))):
        sim = ArmSimulator(model, config, start=start)
        runs[name] = run_moves(sim, targets, move_time=MOVE_TIME, in_loop=monitor_in_loop(det, reaction), hold=hold,
                               after_halt=AFTER_ALARM_S, progress=stage(f"run {name}"))
    summary = {"detector": detector, "seed": seed, "payload_kg": config.payload_kg, "model_error": config.model_error,
               "reaction": reaction.kind,
               "runs": [_run_summary(n, r, model, reaction) for n, r in runs.items()]}
    files: list[Path] = []
    if out is not None:
        files = _write_outputs(Path(out), summary, runs, det, calibration, sim, model, render=render)
    return DemoResult(summary, runs, calibration, det, sim, files)


def _write_outputs(out: Path, summary: dict, runs: dict[str, MoveRun], det: Detector,
                   calibration: Calibration | None, sim: ArmSimulator, model, *, render: bool) -> list[Path]:
    from ..io import write_log
    from .plots import plot_scores, plot_torques, save_alarm_image

    out.mkdir(parents=True, exist_ok=True)
    files = [out / "summary.json"]
    files[0].write_text(json.dumps(summary, indent=2) + "\n")
    det.save(out / "detector.json")
    files.append(out / "detector.json")
    for name, run in runs.items():
        files.append(write_log(out / f"{name}.npz", run.log, meta={"robot": model.name, "run": name,
                                                                   "detector": det.kind}))
    hold = runs["hold_after_move_3"]
    files.append(plot_torques(hold.log, hold.decisions, model.joint_names, out / "torques_hold_after_move_3.png",
                              title=f"{det.kind}: measured vs predicted joint torque, hold after move 3"))
    files.append(plot_torques(runs["free"].log, runs["free"].decisions, model.joint_names, out / "torques_free.png",
                              title=f"{det.kind}: measured vs predicted joint torque, free run"))
    files.append(plot_scores({name: (run.log, run.decisions) for name, run in runs.items()}, out / "scores.png",
                             title=f"{det.kind}: score against threshold"))
    if render and hold.alarm_qpos is not None:
        try:
            from ..sim.render import render_state

            decision = hold.alarm_decision
            settled = estimate_after_alarm(hold) or decision
            index = int(np.searchsorted(hold.log.t, decision.t))
            later = min(int(np.searchsorted(hold.log.t, decision.t + ESTIMATE_AFTER_S - 1e-9)), len(hold.log) - 1)
            image = render_state(sim.model, hold.alarm_qpos, true_point=hold.log.point[later],
                                 true_force=hold.log.force[later], estimated_point=settled.contact_point,
                                 estimated_force=settled.force)

            def described(d, i) -> str:
                force = np.linalg.norm(d.force) if d.force is not None else float("nan")
                true = (f"{short_link(model.link_names[hold.log.link[i]])} {np.linalg.norm(hold.log.force[i]):.1f} N"
                        if hold.log.contact[i] else "no contact")
                return f"estimated {short_link(d.link)} {force:.1f} N, true {true}"

            caption = (f"{det.kind}, alarm at t = {decision.t:.2f} s: {described(decision, index)}\n"
                       f"+{1000 * ESTIMATE_AFTER_S:.0f} ms (drawn: estimate red, truth green): {described(settled, later)}")
            files.append(save_alarm_image(image, out / "alarm.png", caption=caption))
        except Exception as err:  # no OpenGL on this machine: everything else is still written
            log.warning("could not render the alarm image (%s: %s); set MUJOCO_GL=egl or osmesa",
                        type(err).__name__, err)
    return files
