"""Evaluation of every detector side by side on simulated scenarios (DESIGN §7, §8).

A suite is a list of arms (each with its own model error and payload) and scenarios on them. Every
arm is calibrated once per detector on its own collision-free run; then each scenario is an
independent task (simulate, run every detector, score against the ground truth), run on local
processes. Results depend only on the seeds, not on how many processes ran them.
"""

from __future__ import annotations

import dataclasses
import gc
import json
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..samples import InputError

__all__ = ["Arm", "Scenario", "SUITES", "suite_tasks", "run_suite", "detector_metrics", "ScenarioFailed"]


class ScenarioFailed(Exception):
    """A task of the suite failed (``task`` names it, ``cause`` says why); ``evaluation`` is what
    :func:`run_suite` returns, over the scenarios that finished (None when none could run)."""

    def __init__(self, task: str, cause: str, evaluation: dict | None) -> None:
        super().__init__(f"{task} failed: {cause}")
        self.task, self.cause, self.evaluation = task, cause, evaluation

WINDOW_S = 0.5  # ROC: contact windows against contact-free windows of this length
PUSH_MAGNITUDE_N = (3.0, 40.0)  # pushes from barely felt to firm, to find the smallest detectable force
REST_BEFORE_S = 0.3  # a rest-only detector (seed_pf) can judge a push only if the arm was still this long before it
FIRM_CONTACT_N = 10.0  # `detection_rate_10n_and_above`: the share of the contacts of at least this force detected
#: `--reaction`: the scenarios whose contacts persist (a hand holds the arm, the arm drives into a box), rerun with
#: each detector in the loop, are judged by the true force the reaction leaves
REACTION_SCENARIOS = ("hold", "obstacle")


@dataclass(frozen=True)
class Arm:
    """A simulated arm: the nominal robot with ``model_error`` and ``payload_kg``, drawn from ``seed``."""

    name: str
    model_error: float
    payload_kg: float
    seed: int


@dataclass(frozen=True)
class Scenario:
    """One task: ``kind`` (free, push, sweep, hold, obstacle, pick) on ``arm`` for ``duration`` s, from ``seed``;
    ``load_kg``: the load a ``pick`` picks up."""

    arm: str
    kind: str
    seed: int
    duration: float
    load_kg: float = 0.0


PICK_S = 40.0  # a pick scenario's length
FAST_MOVE_SPEED = 1.3  # rad/s: the peak joint speed of the calibration's fast moves (``fast``: up to ~1.5)


def _picks(arms: list[Arm], masses: tuple[float, ...]) -> list[Scenario]:
    """A pick of each mass on each arm, each with its own seed."""
    return [Scenario(arm.name, "pick", 700_000 + 1000 * i + k, PICK_S, mass) for i, arm in enumerate(arms)
            for k, mass in enumerate(masses)]


def _suite(arms: list[Arm], per_arm: list[tuple[str, float, int]]) -> tuple[list[Arm], list[Scenario]]:
    """Every arm gets ``copies`` scenarios of each (kind, duration, copies), each with its own seed."""
    scenarios = [Scenario(arm.name, kind, 1000 * (i + 1) + 100 * k + c, duration)
                 for i, arm in enumerate(arms) for k, (kind, duration, copies) in enumerate(per_arm)
                 for c in range(copies)]
    return arms, scenarios


FREE_CHUNK_S = 600.0  # the long collision-free runs of `full` are tasks of this length


def _full(hours: float) -> tuple[list[Arm], list[Scenario]]:
    """Five arms (0–8 % model error, payloads up to 1 kg); ``hours`` of collision-free motion spread over them in
    :data:`FREE_CHUNK_S` tasks, plus pushes, force sweeps, holds and obstacles."""
    arms = [Arm(f"baxter_{int(100 * e)}pct_{p:g}kg_{s}", e, p, s)
            for s, (e, p) in enumerate([(0.0, 0.0), (0.03, 0.0), (0.05, 0.3), (0.08, 0.5), (0.03, 1.0)])]
    chunks = int(np.ceil(hours * 3600.0 / FREE_CHUNK_S))
    arms_, scenarios = _suite(arms, [("push", 120.0, 4), ("sweep", 75.0, 2), ("hold", 25.0, 2), ("obstacle", 15.0, 2),
                                     ("fast", 75.0, 2)])
    free = [Scenario(arms[c % len(arms)].name, "free", 900_000 + c, FREE_CHUNK_S) for c in range(chunks)]
    from .loads import PICK_MASSES_KG

    return arms_, free + scenarios + _picks([arms[1], arms[3]], PICK_MASSES_KG)


def _quick() -> tuple[list[Arm], list[Scenario]]:
    # two model-error levels, the second with a gripper's payload; pushes, force sweeps, holds, obstacles, picks
    arms, scenarios = _suite([Arm("baxter_3pct", 0.03, 0.0, 0), Arm("baxter_5pct_gripper", 0.05, 0.3, 1)],
                             [("free", 60.0, 1), ("push", 45.0, 2), ("sweep", 75.0, 1), ("hold", 25.0, 1),
                              ("obstacle", 15.0, 1)])
    scenarios += [Scenario(arms[0].name, "fast", 600_000, 50.0)]
    return arms, scenarios + _picks(arms[:1], (0.3, 1.0))


SUITES = {
    "smoke": _suite([Arm("baxter_3pct", 0.03, 0.0, 0)], [("push", 10.0, 1), ("hold", 12.0, 1)]),
    "quick": _quick(),
}
FULL_HOURS = 10.0  # 0 false alarms in 10 h bounds the rate at 0.3/h (95 %)


def suite_tasks(suite: str, *, hours: float | None = None) -> tuple[list[Arm], list[Scenario]]:
    """The arms and scenarios of ``suite`` (smoke, quick, full); ``hours`` of collision-free motion for full."""
    if hours is not None and suite != "full":
        raise InputError("hours: only with --suite full")
    if suite == "full":
        hours = FULL_HOURS if hours is None else hours
        if not hours > 0:
            raise InputError(f"hours: expected > 0, got {hours}")
        return _full(hours)
    try:
        return SUITES[suite]
    except KeyError:
        raise InputError(f"suite: expected one of smoke, quick, full, got {suite!r}") from None


# -- tasks (module-level functions: they run in worker processes) ----------------------------------------
def calibration_logs(robot, config) -> list:
    """The collision-free runs an arm of the suite is calibrated on: 15 random moves of ±0.3 rad about the neutral
    pose, and 12 fast ones (up to ~1.3 rad/s: calibrate on the motion the arm will make), drawn from ``config.seed``."""
    from ..sim import ArmSimulator, random_targets, run_moves

    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    targets = random_targets(robot, np.random.default_rng([config.seed, 11]), 15, start=start)
    log = run_moves(ArmSimulator(robot, config, start=start), targets).log
    fast_config = dataclasses.replace(config, move_speed=FAST_MOVE_SPEED)
    fast_targets = random_targets(robot, np.random.default_rng([config.seed, 12]), 12, start=start, amplitude=0.5)
    fast = run_moves(ArmSimulator(robot, fast_config, start=start), fast_targets, move_time=2.5).log
    return [log, fast]


def _calibrate_arm(robot_name: str, arm: Arm, detectors: tuple[str, ...]) -> dict[str, dict]:
    from ..detect import make_detector
    from ..model import load_robot
    from ..sim import SimConfig

    robot = load_robot(robot_name)
    config = SimConfig(model_error=arm.model_error, payload_kg=arm.payload_kg, seed=arm.seed)
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    logs = calibration_logs(robot, config)
    from ..sensitivity import simulated_level_factor

    configs = {}
    for kind in detectors:
        detector = make_detector(kind, robot)
        detector.calibrate(logs, false_alarms_per_hour=0.1)
        configs[kind] = detector.config()
        # the sensitivity map's check of its rule against the running detector (dynamics_pf), as `sensitivity` does
        configs[kind]["map_level_factor"] = simulated_level_factor(detector, start) if kind == "dynamics_pf" else 1.0
    return configs


def _contact_physics(robot, log, intervals: list[tuple[int, int]], model_error_nm: np.ndarray,
                     detectors: dict) -> list[dict]:
    """Per contact episode, at its sample of largest force: the torque signature s = max_j |(JᵀF)_j| / σ_j and,
    per detector, the sensitivity map's minimum detectable force along that push (N)."""
    from ..sensitivity import map_rule, min_detectable_force, torque_signature

    physics = []
    for start, stop in intervals:
        forces = np.linalg.norm(log.force[start:stop], axis=1)
        i = start + int(np.argmax(forces))
        link, point, force, q = int(log.link[i]), log.point[i], log.force[i], log.q[i]
        entry = {"signature": torque_signature(robot, q, link, point, force, model_error_nm), "map_min_force_n": {}}
        # the arm's largest joint speed from REST_BEFORE_S before the contact to its peak (the map is at rest)
        before = int(np.searchsorted(log.t, log.t[start] - REST_BEFORE_S))
        speed = float(np.abs(log.qd[before:i + 1]).max()) if log.qd is not None else 0.0
        for kind, (detector, factor) in detectors.items():
            if not detector.judges_motion and speed > detector.params.get("settle_velocity", 0.05):
                entry["map_min_force_n"][kind] = float("inf")  # it does not judge a push in motion at all
                continue
            rule = map_rule(detector, q, factor=factor)
            entry["map_min_force_n"][kind] = min_detectable_force(rule, robot, q, link, point, force)
        physics.append(entry)
    return physics


def _configured(robot, saved: dict):
    from ..detect import Calibration, make_detector

    detector = make_detector(saved["kind"], robot, **saved["params"])
    detector._apply_calibration(Calibration.from_dict(saved["calibration"]))
    return detector


def _reaction_outcome(robot, config, scenario: Scenario, saved: dict, reaction: str) -> dict | None:
    """The scenario again, with the detector in the loop reacting to its first alarm: the true force at the
    alarm and after it (``force_after_alarm``), or None when the first alarm is not inside a contact."""
    from ..reaction import Reaction
    from ..sim import simulate_scenario
    from .closed_loop import monitor_in_loop
    from .metrics import force_after_alarm

    run = simulate_scenario(robot, scenario.kind, duration=scenario.duration, config=config,
                            push_magnitude=PUSH_MAGNITUDE_N,
                            in_loop=monitor_in_loop(_configured(robot, saved), Reaction(reaction)))
    if run.detection_t is None:
        return None
    index = int(np.searchsorted(run.log.t, run.detection_t - 1e-9))
    if not run.log.contact[index]:
        return None
    return force_after_alarm(run.log, run.detection_t)


@contextmanager
def _cyclic_gc_paused():
    """Python's cyclic garbage collector paused, then run once. A scenario keeps every sample and every detector's
    decisions to its end (hundreds of thousands of objects for a 10-minute task, none in a reference cycle), and the
    collector would traverse them again and again as they accumulate: 15 % of a 10-minute task's time, measured."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        gc.collect()


def _run_scenario(robot_name: str, arm: Arm, scenario: Scenario, configs: dict[str, dict],
                  reactions: tuple[str, ...] = ()) -> dict:
    with _cyclic_gc_paused():
        return _run_scenario_body(robot_name, arm, scenario, configs, reactions)


def _run_pick(robot, config, scenario: Scenario, configs: dict[str, dict]) -> dict:
    """A pick run replayed by every detector in every mode of :mod:`torquewatch.evaluate.loads`."""
    from ..sim import pick_scenario
    from .loads import LOAD_MODES, announcements_for, score_pick
    from .metrics import episodes, score_stream

    run = pick_scenario(robot, config, mass_kg=scenario.load_kg, duration=scenario.duration)
    log = run.log
    # its twin with the hand left empty: each loaded push is compared with itself there
    twin = pick_scenario(robot, config, mass_kg=scenario.load_kg, duration=scenario.duration, carry=False).log
    model_error_nm = np.median([saved["calibration"]["rms_after_nm"] for saved in configs.values()], axis=0)
    configured = {kind: _configured(robot, saved) for kind, saved in configs.items()}
    physics = _contact_physics(robot, log, episodes(log), model_error_nm, {})
    signatures = [entry["signature"] for entry in physics]
    result = {"scenario": asdict(scenario), "sim_s": log.duration, "loads": True, "detectors": {},
              "pick": {"mass_kg": scenario.load_kg, "com_m": run.loads[0].com.tolist()}}
    for kind, detector in configured.items():
        result["detectors"][kind] = {}
        twin_outcomes = score_stream(twin, detector.run(twin), robot=robot).outcomes
        without_load = [(outcome.onset_t, outcome.detected) for outcome in twin_outcomes]
        for mode in LOAD_MODES:
            if mode == "unknown" and not detector.can_estimate_payload:
                continue
            announced = dataclasses.replace(log, announcements=announcements_for(mode, run.loads))
            decisions = detector.run(announced)
            result["detectors"][kind][mode] = score_pick(log, run.loads, decisions, robot=robot,
                                                         signatures=signatures, without_load=without_load,
                                                         diagnosis_settle_s=detector.diagnosis_settle_s)
    return result


def _run_scenario_body(robot_name: str, arm: Arm, scenario: Scenario, configs: dict[str, dict],
                       reactions: tuple[str, ...]) -> dict:
    from ..model import load_robot
    from ..sim import SimConfig, simulate_scenario
    from .metrics import episodes, score_stream

    robot = load_robot(robot_name)
    # the arm (model error) comes from the arm's seed; the scenario's moves, contacts and noise from its own
    config = SimConfig(model_error=arm.model_error, payload_kg=arm.payload_kg, seed=scenario.seed,
                       arm_seed=arm.seed)
    if scenario.kind == "pick":
        return _run_pick(robot, config, scenario, configs)
    if scenario.kind == "fast":  # fast moves (1–1.5 rad/s), a push in the fastest part of each
        from ..sim import pushes_during_fast_moves

        run = pushes_during_fast_moves(robot, np.random.default_rng([scenario.seed, 5]), config,
                                       n_moves=max(1, int(scenario.duration // 2.5)))
    else:
        run = simulate_scenario(robot, scenario.kind, duration=scenario.duration, config=config,
                                push_magnitude=PUSH_MAGNITUDE_N)
    log = run.log
    intervals = episodes(log)
    # σ of the torque signature: the arm's calibrated out-of-sample model error (the same identification for all)
    model_error_nm = np.median([saved["calibration"]["rms_after_nm"] for saved in configs.values()], axis=0)
    configured = {kind: _configured(robot, saved) for kind, saved in configs.items()}
    physics = _contact_physics(robot, log, intervals, model_error_nm,
                               {kind: (configured[kind], saved.get("map_level_factor", 1.0))
                                for kind, saved in configs.items()})
    result = {"scenario": asdict(scenario), "sim_s": log.duration, "detectors": {},
              "model_error_nm": model_error_nm.tolist(),
              "peak_speed_rad_s": float(np.abs(log.qd).max()) if log.qd is not None else None}
    samples = list(log.samples())  # once for every detector
    for kind, saved in configs.items():
        detector = configured[kind]
        detector.reset()  # the scenario ran without halting: the decisions are the whole story
        decisions = [detector.update(sample) for sample in samples]
        metrics = score_stream(log, decisions, robot=robot)
        ratio = np.array([d.score / d.threshold if np.isfinite(d.score) else 0.0 for d in decisions])
        positives = [float(ratio[a:b].max()) for a, b in intervals]
        negatives = _free_window_maxima(log, ratio)
        outcomes = [asdict(o) for o in metrics.outcomes]
        for outcome, contact in zip(outcomes, physics):  # a sweep's pushes are constant: their level is the force
            outcome["force_level_n"] = _nearest_level(outcome["force_true_n"]) if scenario.kind == "sweep" else None
            outcome["signature"] = contact["signature"]
            outcome["map_min_force_n"] = contact["map_min_force_n"][kind]
        result["detectors"][kind] = {
            "contact_free_s": metrics.contact_free_s, "false_alarm_onsets": metrics.false_alarm_onsets,
            "outcomes": outcomes, "positives": positives, "negatives": negatives}
        if reactions and scenario.kind in REACTION_SCENARIOS:
            result["detectors"][kind]["reactions"] = {
                reaction: _reaction_outcome(robot, config, scenario, saved, reaction) for reaction in reactions}
    return result


def _nearest_level(force: float) -> float:
    from ..sim.scenarios import SWEEP_FORCES_N

    return min(SWEEP_FORCES_N, key=lambda level: abs(np.log(max(force, 1e-3) / level)))


def _free_window_maxima(log, ratio: np.ndarray) -> list[float]:
    """Max score/threshold over consecutive contact-free windows of WINDOW_S (away from any contact)."""
    from .metrics import episodes

    step = float(np.median(np.diff(log.t)))
    width = max(1, int(round(WINDOW_S / step)))
    free = ~log.contact.copy()
    for a, b in episodes(log):  # keep 1 s clear after a contact (the residual decays)
        free[a:min(len(free), b + int(round(1.0 / step)))] = False
    maxima = []
    for start in range(0, len(log) - width, width):
        if free[start:start + width].all():
            maxima.append(float(ratio[start:start + width].max()))
    return maxima


# -- aggregation ------------------------------------------------------------------------------------------
def _rounded(value):
    """Floats to 10 significant digits: worker processes may differ in the last bits (BLAS threads), the
    metrics must not."""
    if isinstance(value, float):
        return float(f"{value:.10g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def _rate(flags: list[bool]) -> float | None:
    return float(np.mean(flags)) if flags else None


def _poisson_upper95(events: int) -> float:
    """One-sided 95 % upper confidence bound of a Poisson mean after ``events`` events (0 -> 3.0)."""
    from scipy.stats import chi2

    return float(chi2.ppf(0.95, 2 * (events + 1)) / 2.0)

def _auc(positives: list[float], negatives: list[float]) -> float | None:
    """P(score of a contact window > score of a contact-free window) (Mann–Whitney; ties count half)."""
    if not positives or not negatives:
        return None
    pos = np.asarray(positives)[:, None]
    neg = np.asarray(negatives)[None, :]
    return float(np.mean((pos > neg) + 0.5 * (pos == neg)))


def _roc(positives: list[float], negatives: list[float]) -> tuple[list[float], list[float]]:
    thresholds = np.unique(np.concatenate([positives, negatives, [np.inf, -np.inf]]))[::-1]
    pos, neg = np.asarray(positives), np.asarray(negatives)
    tpr = [float(np.mean(pos > t)) if pos.size else 0.0 for t in thresholds]
    fpr = [float(np.mean(neg > t)) if neg.size else 0.0 for t in thresholds]
    return fpr, tpr


def detector_metrics(results: list[dict], kind: str) -> dict:
    """The metrics of DESIGN §2 for one detector over all scenario results."""
    free_s = sum(r["detectors"][kind]["contact_free_s"] for r in results)
    onsets = sum(r["detectors"][kind]["false_alarm_onsets"] for r in results)
    outcomes = [o for r in results for o in r["detectors"][kind]["outcomes"]]
    detected = [o for o in outcomes if o["detected"]]
    delays = np.array([o["delay_s"] for o in detected])
    isolation = [o["link_estimated"] == o["link_true"] for o in detected]
    force_errors = [o["force_rel_err"] for o in detected if o["force_rel_err"] is not None]
    magnitude_errors = [o["force_magnitude_rel_err"] for o in detected if o.get("force_magnitude_rel_err") is not None]
    positives = [p for r in results for p in r["detectors"][kind]["positives"]]
    negatives = [n for r in results for n in r["detectors"][kind]["negatives"]]
    # the smallest force above which at least 90 % of contacts are detected; forces compared at 10 significant
    # digits (a 3 N push is 3 N whether its norm comes out as 3.0 or 3.0000000000000004)
    forces = [_rounded(float(o["force_true_n"])) for o in outcomes]
    min_force = None
    for force in sorted(set(forces)):
        above = [o["detected"] for o, f in zip(outcomes, forces) if f >= force]
        if above and np.mean(above) >= 0.9:
            min_force = float(force)
            break
    from ..sim.scenarios import SWEEP_FORCES_N

    swept = [o for o in outcomes if o.get("force_level_n") is not None]
    by_force = {f"{level:g}": _rate([o["detected"] for o in swept if o["force_level_n"] == level])
                for level in SWEEP_FORCES_N}
    by_link: dict[str, dict[str, float | None]] = {}
    min_by_link: dict[str, float | None] = {}
    for link in sorted({o["link_true"] for o in swept}):
        rates = {f"{level:g}": _rate([o["detected"] for o in swept
                                      if o["force_level_n"] == level and o["link_true"] == link])
                 for level in SWEEP_FORCES_N}
        by_link[str(link)] = rates
        # the smallest level from which on every level of this link is detected at least 90 % of the time
        levels = [level for level in SWEEP_FORCES_N if rates[f"{level:g}"] is not None]
        min_by_link[str(link)] = next((level for i, level in enumerate(levels)
                                       if all(rates[f"{l:g}"] >= 0.9 for l in levels[i:])), None)
    by_signature, signature_counts, signature_10 = _by_signature(outcomes)
    map_by_link = _map_check_by_link(swept, min_by_link)
    # a sweep's push counts at its level (its measured peak may fall a hair short of it); others at their peak
    firm = [o["detected"] for o in outcomes
            if (o["force_level_n"] if o.get("force_level_n") is not None else o["force_true_n"]) >= FIRM_CONTACT_N]
    hours = free_s / 3600.0
    reacted = [r["detectors"][kind].get("reactions") for r in results if r["detectors"][kind].get("reactions")]
    after_alarm = {}
    for reaction in sorted({name for entry in reacted for name in entry}):
        judged = [entry[reaction] for entry in reacted if entry.get(reaction) is not None]
        after_alarm[reaction] = {key: (float(np.median([j[key] for j in judged if j[key] is not None]))
                                       if any(j[key] is not None for j in judged) else None)
                                 for key in ("alarm", "0.5", "2.0")}
        after_alarm[reaction]["contacts"] = len(judged)
    extra = {}
    if after_alarm:
        extra = {"force_after_alarm_n": after_alarm[max(after_alarm, key=lambda name: name != "halt")],
                 "force_after_alarm_by_reaction_n": after_alarm}
    return {**extra,
        "false_alarms_per_hour": onsets / hours if free_s > 0 else None,
        "false_alarms_per_hour_upper95": _poisson_upper95(onsets) / hours if free_s > 0 else None,
        "false_alarm_onsets": int(onsets),
        "contact_free_hours": hours,
        "detection_by_force": by_force,
        "detection_by_force_and_link": by_link,
        "min_detectable_force_by_link_n": min_by_link,
        "detection_by_signature": by_signature,
        "contacts_by_signature": signature_counts,
        "detection_rate_signature_10_and_above": signature_10,
        "sensitivity_map_check_by_link": map_by_link,
        "detection_rate": float(np.mean([o["detected"] for o in outcomes])) if outcomes else None,
        "detection_rate_10n_and_above": _rate(firm),
        "median_delay_s": float(np.median(delays)) if delays.size else None,
        "p95_delay_s": float(np.percentile(delays, 95)) if delays.size else None,
        "isolation_rate": float(np.mean(isolation)) if isolation else None,
        "force_rel_err_median": float(np.median(force_errors)) if force_errors else None,
        "force_magnitude_rel_err_median": float(np.median(magnitude_errors)) if magnitude_errors else None,
        "force_magnitude_rel_err_p90": float(np.percentile(magnitude_errors, 90)) if magnitude_errors else None,
        "min_detectable_force_n": min_force,
        "auc": _auc(positives, negatives),
    }


def fast_move_metrics(results: list[dict], kind: str) -> dict:
    """The fast-move scenarios' false alarms and detection for one detector (moves of 1–1.5 rad/s, a push in each)."""
    entries = [r["detectors"][kind] for r in results]
    outcomes = [o for e in entries for o in e["outcomes"]]
    free_s = sum(e["contact_free_s"] for e in entries)
    peak = max((r.get("peak_speed_rad_s", 0.0) for r in results), default=None)
    return {"false_alarm_onsets": int(sum(e["false_alarm_onsets"] for e in entries)), "contact_free_s": free_s,
            "pushes": len(outcomes), "detection_rate": _rate([o["detected"] for o in outcomes]),
            "median_delay_s": float(np.median([o["delay_s"] for o in outcomes if o["detected"]]))
            if any(o["detected"] for o in outcomes) else None, "peak_speed_rad_s": peak}


def _by_signature(outcomes: list[dict]) -> tuple[dict, dict, float | None]:
    """Detection rate and number of contacts per torque-signature bin (:data:`torquewatch.sensitivity.SIGNATURE_BINS`),
    and the rate over s ≥ 10."""
    from ..sensitivity import SIGNATURE_BINS, signature_bin

    judged = [o for o in outcomes if o.get("signature") is not None]
    rates = {label: _rate([o["detected"] for o in judged if signature_bin(o["signature"]) == label])
             for label, _, _ in SIGNATURE_BINS}
    counts = {label: sum(signature_bin(o["signature"]) == label for o in judged) for label, _, _ in SIGNATURE_BINS}
    return rates, counts, _rate([o["detected"] for o in judged if o["signature"] >= 10.0])


def _map_check_by_link(swept: list[dict], measured_by_link: dict) -> dict:
    """Per link of the sweeps: the minimum detectable force level the sensitivity map predicts (the same rule as the
    measured one: the smallest level from which every level's pushes are at least 90 % detectable, a push being
    detectable when its level reaches the map's minimum along it) beside the measured one, and whether they agree
    within one level (None on both sides agrees)."""
    from ..sim.scenarios import SWEEP_FORCES_N

    check = {}
    for link, measured in measured_by_link.items():
        pushes = [o for o in swept if str(o["link_true"]) == link and o.get("map_min_force_n") is not None]
        rates = {level: _rate([o["force_level_n"] >= o["map_min_force_n"] for o in pushes if o["force_level_n"] == level])
                 for level in SWEEP_FORCES_N}
        levels = [level for level in SWEEP_FORCES_N if rates[level] is not None]
        predicted = next((level for i, level in enumerate(levels) if all(rates[l] >= 0.9 for l in levels[i:])), None)
        index = {level: i for i, level in enumerate(SWEEP_FORCES_N)}
        # None (not detectable up to the largest level) sits one level above it
        position = [len(SWEEP_FORCES_N) if v is None else index[v] for v in (measured, predicted)]
        agreement = _rate([o["detected"] == (o["force_level_n"] >= o["map_min_force_n"]) for o in pushes])
        check[link] = {"measured_n": measured, "map_n": predicted, "agrees": abs(position[0] - position[1]) <= 1,
                       "push_agreement": agreement}
    return check


def run_suite(suite: str, *, robot: str = "baxter_left", detectors: tuple[str, ...] | None = None,
              jobs: int = 1, executor: str = "local", address: str | None = None, hours: float | None = None,
              reaction: str | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Run a suite; returns ``{"metrics": <metrics.json>, "results": [per-scenario results], "wall_s"}``.

    ``executor``: ``local`` (this process with ``jobs`` = 1, else local processes) or ``ray`` (the cluster at
    ``address``, or a local Ray instance with ``jobs`` CPUs); the metrics are the same for any executor and
    number of workers. ``reaction`` (halt, retract, comply): the hold and obstacle scenarios are also run with each
    detector in the loop reacting with it, and with ``halt`` beside it, and judged by the true force after the
    alarm (``force_after_alarm_n``). Ctrl-C (KeyboardInterrupt) cancels the scenarios not yet run and keeps those that
    finished: the metrics then cover them and carry ``"interrupted": true`` (KeyboardInterrupt again when
    none had finished)."""
    import time

    from ..detect import available_detectors
    from .executors import Interrupted, TaskFailed, make_runner

    arms, scenarios = suite_tasks(suite, hours=hours)
    detectors = tuple(detectors or available_detectors())
    reactions: tuple[str, ...] = ()
    if reaction is not None:
        from ..reaction import Reaction

        Reaction(reaction)  # a bad name fails before any work
        reactions = ("halt",) if reaction == "halt" else ("halt", reaction)
    by_name = {arm.name: arm for arm in arms}
    total = len(arms) + len(scenarios)
    done = 0

    def tick():
        nonlocal done
        done += 1
        if progress:
            progress(done, total)

    started = time.perf_counter()
    results: list[dict] = []
    interrupted = False
    failed = None
    with make_runner(executor, jobs=jobs, address=address) as runner:
        try:
            calibrated = runner.map(_calibrate_arm, [(robot, arm, detectors) for arm in arms], tick)
        except Interrupted:  # no scenario has run yet
            raise KeyboardInterrupt from None
        except TaskFailed as failure:
            arm = arms[failure.index]
            raise ScenarioFailed(f"calibrating arm {arm.name!r}", failure.cause, None) from None
        configs = {arm.name: config for arm, config in zip(arms, calibrated)}
        try:
            results = runner.map(_run_scenario, [(robot, by_name[s.arm], s, configs[s.arm], reactions)
                                                 for s in scenarios], tick)
        except Interrupted as stop:
            interrupted = True
            results = [result for _, result in stop.finished]
        except TaskFailed as failure:
            s = scenarios[failure.index]
            failed = (f"scenario {failure.index + 1} of {len(scenarios)} ({s.kind} on {s.arm}, seed {s.seed}, "
                      f"{s.duration:g} s)", failure.cause)
            results = [result for _, result in sorted(failure.finished, key=lambda pair: pair[0])]
    if interrupted and not results:
        raise KeyboardInterrupt
    from .loads import load_metrics

    # the fast moves and the picks have metrics of their own (the others' are comparable across builds)
    standard = [r for r in results if not r.get("loads") and r["scenario"]["kind"] != "fast"]
    fast = [r for r in results if r["scenario"]["kind"] == "fast"]
    picks = [r for r in results if r.get("loads")]
    metrics = {"suite": suite, "scenarios": len(results), "sim_hours": sum(r["sim_s"] for r in results) / 3600.0,
               "detectors": {kind: detector_metrics(standard, kind) for kind in detectors}}
    if picks:
        for kind in detectors:
            metrics["detectors"][kind]["loads"] = load_metrics(picks, kind)
    if fast:
        for kind in detectors:
            metrics["detectors"][kind]["fast_moves"] = fast_move_metrics(fast, kind)
    if reaction is not None:
        metrics["reaction"] = reaction
    if interrupted or failed:
        metrics["interrupted"] = True
        metrics["scenarios_planned"] = len(scenarios)
    if failed:
        metrics["failed"] = {"task": failed[0], "cause": failed[1]}
    metrics = _rounded(metrics)
    evaluation = {"metrics": metrics, "results": results, "arms": [asdict(a) for a in arms],
                  "wall_s": time.perf_counter() - started, "executor": executor, "jobs": jobs, "robot": robot}
    if failed:
        raise ScenarioFailed(failed[0], failed[1], evaluation)
    return evaluation


def write_report(out: Path, evaluation: dict, *, command: str) -> list[Path]:
    """metrics.json, roc.png, delays.png, detection_by_force.png and report.md in ``out``."""
    from ..model import load_robot
    from ..sim.scenarios import SWEEP_FORCES_N
    from .plots import plot_delays, plot_detection_by_force, plot_roc

    out.mkdir(parents=True, exist_ok=True)
    metrics = evaluation["metrics"]
    files = [out / "metrics.json"]
    files[0].write_text(json.dumps(metrics, indent=2) + "\n")
    results = [r for r in evaluation["results"] if not r.get("loads") and r["scenario"]["kind"] != "fast"]
    kinds = list(metrics["detectors"])
    rocs = {k: _roc([p for r in results for p in r["detectors"][k]["positives"]],
                    [n for r in results for n in r["detectors"][k]["negatives"]]) for k in kinds}
    files.append(plot_roc(rocs, {k: metrics["detectors"][k]["auc"] for k in kinds}, out / "roc.png"))
    delays = {k: [o["delay_s"] for r in results for o in r["detectors"][k]["outcomes"] if o["detected"]]
              for k in kinds}
    files.append(plot_delays(delays, out / "delays.png"))
    by_link = {k: metrics["detectors"][k]["detection_by_force_and_link"] for k in kinds}
    if any(by_link.values()):
        files.append(plot_detection_by_force(by_link, load_robot(evaluation.get("robot", "baxter_left")).link_names,
                                             out / "detection_by_force.png"))

    def fmt(value, unit="", scale=1.0, digits=2):
        return "—" if value is None else f"{value * scale:.{digits}f}{unit}"

    wall = evaluation.get("wall_s")
    lines = [f"# torquewatch evaluation: suite `{metrics['suite']}`", "",
             f"{metrics['scenarios']} scenarios, {metrics['sim_hours']:.2f} simulated hours"
             + (f" in {wall / 60:.1f} min of wall time on {evaluation.get('executor', 'local')} with "
                f"{evaluation.get('jobs', 1)} worker(s)" if wall else "") + f". Reproduce with `{command}`.", "",
             *([f"**Interrupted**: only {metrics['scenarios']} of the {metrics['scenarios_planned']} scenarios "
                "finished; the figures cover those."
                + (f" {metrics['failed']['task']} failed: {metrics['failed']['cause']}." if metrics.get("failed")
                   else ""), ""] if metrics.get("interrupted") else []),
             "| detector | false alarms/h | detected | detected ≥ 10 N | median delay | p95 delay | link right "
             "| |F| error median | p90 | min. detectable force | AUC |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind, m in metrics["detectors"].items():
        lines.append(f"| {kind} | {fmt(m['false_alarms_per_hour'], digits=1)} | {fmt(m['detection_rate'], ' %', 100, 0)} "
                     f"| {fmt(m.get('detection_rate_10n_and_above'), ' %', 100, 0)} "
                     f"| {fmt(m['median_delay_s'], ' ms', 1000, 0)} | {fmt(m['p95_delay_s'], ' ms', 1000, 0)} "
                     f"| {fmt(m['isolation_rate'], ' %', 100, 0)} "
                     f"| {fmt(m.get('force_magnitude_rel_err_median'), ' %', 100, 0)} "
                     f"| {fmt(m.get('force_magnitude_rel_err_p90'), ' %', 100, 0)} "
                     f"| {fmt(m['min_detectable_force_n'], ' N', digits=1)} | {fmt(m['auc'], digits=3)} |")
    lines += ["", "False alarms over the collision-free time, with the one-sided 95 % upper bound of the rate:", "",
              "| detector | contact-free hours | false alarms | rate (1/h) | 95 % bound (1/h) |", "|---|---|---|---|---|"]
    for kind, m in metrics["detectors"].items():
        lines.append(f"| {kind} | {m['contact_free_hours']:.2f} | {m['false_alarm_onsets']} "
                     f"| {fmt(m['false_alarms_per_hour'], digits=2)} | {fmt(m['false_alarms_per_hour_upper95'], digits=2)} |")
    levels = [f"{level:g}" for level in SWEEP_FORCES_N]
    if any(m["detection_by_force"][level] is not None for m in metrics["detectors"].values() for level in levels):
        lines += ["", "Detection by force (sweeps: pushes of 0.3 s on every link, at rest and in motion):", "",
                  "| detector | " + " | ".join(f"{level} N" for level in levels) + " | min. detectable force by link (N) |",
                  "|---|" + "---|" * len(levels) + "---|"]
        for kind, m in metrics["detectors"].items():
            by_link = ", ".join(f"{int(k) + 1}: {fmt(v, digits=0)}" for k, v in m["min_detectable_force_by_link_n"].items())
            lines.append(f"| {kind} | " + " | ".join(fmt(m["detection_by_force"][level], " %", 100, 0) for level in levels)
                         + f" | {by_link} |")
        lines += ["", "![detection by force](detection_by_force.png)"]
    from ..sensitivity import SIGNATURE_BINS

    labels = [label for label, _, _ in SIGNATURE_BINS]
    if any(m.get("detection_by_signature") for m in metrics["detectors"].values()):
        first = next(iter(metrics["detectors"].values()))
        counts = first.get("contacts_by_signature", {})
        lines += ["", "Detection by torque signature s = max_j |(JᵀF)_j| / σ_j (σ: the arm's calibrated out-of-sample "
                  "model error; all contacts, at their largest force; contacts per bin: "
                  + ", ".join(f"{label}: {counts.get(label, 0)}" for label in labels) + "):", "",
                  "| detector | " + " | ".join(f"s {label}" for label in labels) + " | s ≥ 10 |",
                  "|---|" + "---|" * (len(labels) + 1)]
        for kind, m in metrics["detectors"].items():
            by = m.get("detection_by_signature", {})
            lines.append(f"| {kind} | " + " | ".join(fmt(by.get(label), " %", 100, 0) for label in labels)
                         + f" | {fmt(m.get('detection_rate_signature_10_and_above'), ' %', 100, 0)} |")
    checks = {kind: m.get("sensitivity_map_check_by_link") for kind, m in metrics["detectors"].items()
              if m.get("sensitivity_map_check_by_link")}
    if checks:
        link_names = load_robot(evaluation.get("robot", "baxter_left")).link_names
        lines += ["", "Minimum detectable force by link (N; the sweeps' levels): measured against the sensitivity map "
                  "at the pushes' own poses and directions (`torquewatch sensitivity`); ✓ within one level. "
                  "Agreement: the share of pushes whose outcome the map predicts.", "",
                  "| detector | " + " | ".join(link_names) + " | agreement |", "|---|" + "---|" * (len(link_names) + 1)]
        for kind, check in checks.items():
            cells = []
            for k in range(len(link_names)):
                c = check.get(str(k))
                cells.append("—" if c is None else f"{fmt(c['measured_n'], digits=0)} / {fmt(c['map_n'], digits=0)} "
                             + ("✓" if c["agrees"] else "✗"))
            shares = [c["push_agreement"] for c in check.values() if c["push_agreement"] is not None]
            lines.append(f"| {kind} | " + " | ".join(cells) + f" | {fmt(float(np.mean(shares)) if shares else None, ' %', 100, 0)} |")
    reacted = {kind: m["force_after_alarm_by_reaction_n"] for kind, m in metrics["detectors"].items()
               if m.get("force_after_alarm_by_reaction_n")}
    if reacted:
        names = sorted({name for entry in reacted.values() for name in entry}, key=lambda n: (n != "halt", n))
        lines += ["", "After the alarm: the true contact force (median over the hold and obstacle contacts detected, "
                  "each scenario rerun with the detector in the loop and the reaction acting; N):", "",
                  "| detector | reaction | contacts | at the alarm | +0.5 s | +2 s |", "|---|---|---|---|---|---|"]
        for kind, entry in reacted.items():
            for name in names:
                f = entry.get(name)
                if f is not None:
                    lines.append(f"| {kind} | {name} | {f['contacts']} | {fmt(f['alarm'], digits=1)} "
                                 f"| {fmt(f['0.5'], digits=1)} | {fmt(f['2.0'], digits=1)} |")
    fast = {kind: m["fast_moves"] for kind, m in metrics["detectors"].items() if m.get("fast_moves")}
    if fast:
        first = next(iter(fast.values()))
        lines += ["", f"Fast moves (peak joint speed {fmt(first['peak_speed_rad_s'], ' rad/s', digits=1)}, a 20–40 N push "
                  "in the fastest part of each move; the arms are calibrated on slow and fast moves):", "",
                  "| detector | false alarms | contact-free s | pushes | detected | median delay |", "|---|---|---|---|---|---|"]
        for kind, f in fast.items():
            lines.append(f"| {kind} | {f['false_alarm_onsets']} | {f['contact_free_s']:.0f} | {f['pushes']} "
                         f"| {fmt(f['detection_rate'], ' %', 100, 0)} | {fmt(f['median_delay_s'], ' ms', 1000, 0)} |")
    lines += _loads_report(metrics, fmt)
    lines += ["", "Arms (simulated Baxter left arm against the nominal URDF model):", ""]
    lines += [f"- `{a['name']}`: model error {a['model_error']:.0%}, unmodelled payload {a['payload_kg']} kg"
              for a in evaluation["arms"]]
    lines += ["", "Definitions: a contact is detected by an alarm during it; delay from contact onset to the first "
              "alarm; an alarm onset outside every contact (and 0.3 s after it) is a false alarm, counted per hour "
              "of contact-free time; link and force-magnitude error ||F̂| − |F||/|F| from the estimate 0.1 s after "
              "detection; "
              "`seed_pf` judges the arm at rest only, so contacts in motion count as missed for it. AUC: contact "
              f"windows against {WINDOW_S} s contact-free windows, by their largest score/threshold.", "",
              "![ROC](roc.png)", "", "![delays](delays.png)", ""]
    files.append(out / "report.md")
    files[-1].write_text("\n".join(lines))
    return files


def _loads_report(metrics: dict, fmt) -> list[str]:
    """report.md's section on loads in the hand (the pick scenarios), when the suite had any."""
    loaded = {kind: m["loads"] for kind, m in metrics["detectors"].items() if m.get("loads")}
    if not loaded:
        return []
    from ..sensitivity import SIGNATURE_BINS
    from .loads import LOAD_MODES

    labels = [label for label, _, _ in SIGNATURE_BINS]
    lines = ["", "A load in the hand (pick scenarios: the hand picks up a load during free motion and puts it down, "
             "pushes before, during and after; replayed with the load announced, announced as unknown, or "
             "unannounced). False collision alarms per pick (onsets outside every push), by mass (kg):", ""]
    masses = sorted({mass for entry in loaded.values() for mode in entry.values()
                     for mass in mode["false_alarms_per_pick_by_mass"]}, key=float)
    lines += ["| detector | mode | " + " | ".join(f"{m} kg" for m in masses) + " |", "|---|---|" + "---|" * len(masses)]
    for kind, entry in loaded.items():
        for mode in LOAD_MODES:
            if mode in entry:
                by = entry[mode]["false_alarms_per_pick_by_mass"]
                lines.append(f"| {kind} | {mode} | " + " | ".join(fmt(by.get(m), digits=2) for m in masses) + " |")
    lines += ["", "Pushes detected while the hand is loaded, by torque signature (announced; %): loaded / the same "
              "pushes in the run's twin with the hand empty (how many pushes) / the runs' other pushes, made while "
              "the hand was empty (how many):", "",
              "| detector | " + " | ".join(f"s {label}" for label in labels) + " |", "|---|" + "---|" * len(labels)]
    for kind, entry in loaded.items():
        by = entry.get("announced", {}).get("detection_by_signature", {})

        def cell(b: dict) -> str:
            return (f"{fmt(b.get('paired_loaded'), '', 100, 0)} / {fmt(b.get('paired_without_load'), '', 100, 0)} "
                    f"({b.get('paired_pushes', 0)}) / {fmt(b.get('unloaded'), '', 100, 0)} "
                    f"({b.get('unloaded_pushes', 0)})")

        lines.append(f"| {kind} | " + " | ".join(cell(by.get(label, {})) for label in labels) + " |")
    lines += ["", "The estimate of a load announced as unknown, 1 s after the pick: largest mass error (%) and "
              "centre-of-mass error (cm; all components / those the poses fixed), by mass:", "",
              "| detector | " + " | ".join(f"{m} kg" for m in masses) + " |", "|---|" + "---|" * len(masses)]
    for kind, entry in loaded.items():
        est = entry.get("unknown", {}).get("estimate")
        if not est:
            continue
        lines.append(f"| {kind} | " + " | ".join(
            "—" if est.get(m) is None else f"{fmt(est[m]['mass_rel_err_max'], '', 100, 1)} %, "
            f"{fmt(est[m]['com_err_m_max'], '', 100, 1)} / {fmt(est[m]['com_err_fixed_m_max'], '', 100, 1)} cm"
            for m in masses) + " |")
    lines += ["", "Unannounced loads: picks of 0.3 kg and more that raised an alarm while the load was held, diagnosed "
              "`payload` with the mass within 15 % (a pick that raised none was not taken for a collision; an alarm "
              "a push reaches within 0.5 s is read before the push, or passed over when the push comes before the "
              "detector's diagnosis has begun to fit, and a pick whose every alarm is so is counted apart); pushes "
              "of 10 N and more on the last link, more than 30° from gravity, diagnosed `payload` (a misdiagnosis):",
              "",
              "| detector | picks diagnosed | side pushes diagnosed `payload` | all pushes diagnosed `payload` |",
              "|---|---|---|---|"]
    for kind, entry in loaded.items():
        d = entry.get("unannounced", {}).get("diagnosis")
        if d:
            lines.append(f"| {kind} | {fmt(d['picks_diagnosed_payload'], ' %', 100, 0)} of "
                         f"{d['picks_0.3kg_and_more_alarmed']} alarmed ({d['picks_0.3kg_and_more']} picks"
                         + (f"; {d['picks_0.3kg_and_more_overlapped']} reached by a push"
                            if d.get('picks_0.3kg_and_more_overlapped') else "") + ") "
                         f"| {fmt(d['side_pushes_diagnosed_payload'], ' %', 100, 0)} of {d['side_pushes_last_link_10n']} "
                         f"| {fmt(d['pushes_diagnosed_payload'], ' %', 100, 0)} |")
    return lines
