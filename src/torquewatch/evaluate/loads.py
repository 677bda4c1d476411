"""A load in the hand, evaluated (DESIGN §4, §8): the ``pick`` scenario scored three ways per detector.

In a pick run the hand picks up a load during free motion and puts it down later, with pushes before, during and
after (:func:`torquewatch.sim.pick_scenario`). Its log is replayed by every detector three times:

* ``announced``: the user's program announces mass and centre of mass at the pick, 0 at the place;
* ``unknown``: it announces a load of unknown mass at the pick (the detector estimates it), 0 at the place;
* ``unannounced``: nothing is said (the alarms it raises should be diagnosed ``"payload"``).

Per detector and mode: false collision alarms per pick (onsets outside every push), pushes detected while loaded
and while not by torque-signature bin (and each loaded push against itself in the run's twin with the hand left
empty: the same moves, pushes and noise, so that the load alone makes the difference), the estimate's errors 1 s
after the pick (``unknown``), and the diagnosis (picks diagnosed ``"payload"`` with the mass found; pushes
diagnosed ``"payload"``: a misdiagnosis).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..detect.payload import DIAGNOSIS_SETTLE_S
from ..samples import PayloadAnnouncement, SampleLog

__all__ = ["LOAD_MODES", "announcements_for", "score_pick", "load_metrics", "PICK_MASSES_KG"]

LOAD_MODES = ("announced", "unknown", "unannounced")
#: The masses of the pick scenarios of the full suite (kg).
PICK_MASSES_KG = (0.2, 0.3, 0.5, 1.0, 2.0)
#: A pick is diagnosed by the first alarm that starts while the load is in the hand (from the pick to the next change
#: of load: its place),
#: outside the pushes: the alarm the load raised, wherever the arm's poses first bring its torque over the collision
#: level (a pick that raises none was never taken for a collision: there is nothing to diagnose) ...
#: ... by the cause of the last decision of alarm up to this long (s) after its onset (what a latched alarm shows).
#: A push that starts before then ends the alarm's diagnosis: it is read at the last sample before the push, or, when
#: the push comes before the detector's diagnosis has begun to fit (``Detector.diagnosis_settle_s``), the alarm is
#: passed over for the next (what it said was said with the push acting), and a pick whose alarms all are is counted
#: apart (``alarm_overlapped``), as one without an alarm.
DIAGNOSIS_AFTER_S = 0.5
#: Pushes of at least this force (N) on the last link, more than this angle (deg) from gravity, are the ones a
#: ``"payload"`` diagnosis must not take.
PUSH_DIAGNOSIS_FORCE_N = 10.0
PUSH_DIAGNOSIS_ANGLE_DEG = 30.0
#: A push of the run without the load is the twin of one with it when their onsets are this close (s).
TWIN_MATCH_S = 0.05


def announcements_for(mode: str, loads) -> tuple[PayloadAnnouncement, ...]:
    """What the user's program says in ``mode`` about ``loads`` (the run's :class:`~torquewatch.sim.LoadSpec`)."""
    if mode == "unannounced":
        return ()
    said = []
    for spec in loads:
        if spec.mass_kg == 0.0:
            said.append(PayloadAnnouncement(spec.t, 0.0))
        elif mode == "announced":
            said.append(PayloadAnnouncement(spec.t, spec.mass_kg, None if spec.com is None else tuple(spec.com)))
        else:
            said.append(PayloadAnnouncement(spec.t, math.nan))
    return tuple(said)


def _alarm_episodes(collision: np.ndarray) -> list[tuple[int, int]]:
    padded = np.concatenate([[False], collision, [False]]).astype(int)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def score_pick(log: SampleLog, loads, decisions, *, robot, signatures: list[float],
               without_load: list[tuple[float, bool]] | None = None,
               diagnosis_settle_s: float = DIAGNOSIS_SETTLE_S) -> dict:
    """One replay of a pick run: ``decisions`` for every sample of ``log``; ``loads`` the run's picks and places;
    ``signatures`` the torque signature of each push episode (:func:`torquewatch.evaluate.metrics.episodes` order);
    ``without_load``: (onset s, detected) of each push in the same run with the hand left empty (its twin,
    ``pick_scenario(carry=False)``), each push's ``detected_without_load`` (None: no twin push starts within
    :data:`TWIN_MATCH_S` of it); ``diagnosis_settle_s``: the detector's (see :data:`DIAGNOSIS_AFTER_S`)."""
    from .metrics import episodes, score_stream

    metrics = score_stream(log, decisions, robot=robot)
    t = log.t
    collision = np.array([d.collision for d in decisions])
    pushes = episodes(log)
    in_push = np.zeros(len(log), bool)
    for start, stop in pushes:
        in_push[start:int(np.searchsorted(t, t[stop - 1] + 0.3, side="right"))] = True
    loaded = log.payload_kg if log.payload_kg is not None else np.zeros(len(log))
    g = robot.gravity_vector / np.linalg.norm(robot.gravity_vector)
    push_rows = []
    for (start, stop), outcome, signature in zip(pushes, metrics.outcomes, signatures):
        peak = start + int(np.argmax(np.linalg.norm(log.force[start:stop], axis=1)))
        force = log.force[peak]
        magnitude = float(np.linalg.norm(force))
        angle = math.degrees(math.acos(np.clip(force @ g / max(magnitude, 1e-9), -1.0, 1.0)))
        alarmed = [i for i in range(start, stop) if collision[i]]
        cause = decisions[alarmed[-1]].cause if alarmed else None
        twin = None
        if without_load:
            onset, detected = min(without_load, key=lambda pair: abs(pair[0] - t[start]))
            twin = bool(detected) if abs(onset - t[start]) <= TWIN_MATCH_S else None
        push_rows.append({"loaded": bool(loaded[start] > 0), "detected": outcome.detected, "signature": signature,
                          "force_n": magnitude, "last_link": int(log.link[start]) == robot.nq - 1,
                          "angle_to_gravity_deg": angle, "cause": cause, "detected_without_load": twin})
    picks = []
    push_firsts = np.array([first for first, _ in pushes], dtype=int)
    for spec in loads:
        if spec.mass_kg <= 0:
            continue
        start = int(np.searchsorted(t, spec.t))
        # held until the next change of load (a place, or another load taken in its stead)
        place = min((other.t for other in loads if other.t > spec.t), default=math.inf)
        stop = int(np.searchsorted(t, place))
        # the diagnosis of the first alarm that starts while the load is held (see DIAGNOSIS_AFTER_S)
        held = [a for a, _ in _alarm_episodes(collision) if start <= a < stop and not in_push[a]]
        read = [(a, _diagnosis_read_at(a, t, collision, push_firsts, diagnosis_settle_s)) for a in held]
        alarm, at = next(((a, at) for a, at in read if at is not None), (None, None))
        overlapped = alarm is None and bool(held)
        cause = mass = None
        if alarm is not None:
            final = decisions[at]
            cause = final.cause
            if final.cause == "payload" and final.payload is not None:
                mass = final.payload.mass_kg
        # the estimate adopted after the pick (an announcement of unknown mass)
        estimate = next((d.payload for d in decisions[start:stop] if d.payload is not None
                         and d.payload.source == "estimated"), None)
        entry = {"t": spec.t, "mass_kg": spec.mass_kg, "alarm": alarm is not None, "alarm_overlapped": overlapped,
                 "alarm_after_s": None if alarm is None else float(t[alarm] - spec.t), "cause": cause,
                 "diagnosed_mass_kg": mass, "estimate": None}
        if estimate is not None:
            com_error = estimate.com - np.asarray(spec.com if spec.com is not None else robot.tool_point)
            fixed = np.array(estimate.com_fixed)
            entry["estimate"] = {
                "mass_kg": estimate.mass_kg, "mass_std_kg": estimate.mass_std_kg,
                "mass_rel_err": abs(estimate.mass_kg - spec.mass_kg) / spec.mass_kg,
                "com_err_m": float(np.linalg.norm(com_error)),
                "com_err_fixed_m": float(np.linalg.norm(com_error[fixed])) if fixed.any() else None,
                "com_fixed": [bool(v) for v in fixed], "after_s": (estimate.t or spec.t) - spec.t}
        picks.append(entry)
    false_onsets = [int(a) for a, _ in _alarm_episodes(collision) if not in_push[a]]
    return {"false_alarm_onsets": len(false_onsets), "picks": picks, "pushes": push_rows}


def _diagnosis_read_at(onset: int, t: np.ndarray, collision: np.ndarray, push_firsts: np.ndarray,
                       settle_s: float) -> int | None:
    """The sample whose decision is the diagnosis of the alarm from ``onset``: its last decision of alarm up to
    :data:`DIAGNOSIS_AFTER_S` after the onset (what a latched alarm shows; an alarm that flickers is one), or up to
    the sample before a push that starts sooner; None when that push starts within ``settle_s`` of the onset."""
    due = int(np.searchsorted(t, t[onset] + DIAGNOSIS_AFTER_S))
    reached = push_firsts[(push_firsts > onset) & (push_firsts <= due)]
    if reached.size:
        if t[reached.min()] - t[onset] < settle_s:
            return None
        due = int(reached.min()) - 1
    due = min(due, len(t) - 1)
    return max(i for i in range(onset, due + 1) if collision[i])


def _rate(flags) -> float | None:
    flags = list(flags)
    return float(np.mean(flags)) if flags else None


def load_metrics(results: list[dict], kind: str) -> dict:
    """The loads' metrics of one detector over the pick results: per mode (see the module docstring)."""
    from ..sensitivity import SIGNATURE_BINS, signature_bin

    out = {}
    for mode in LOAD_MODES:
        runs = [r["detectors"][kind][mode] for r in results if mode in r["detectors"].get(kind, {})]
        if not runs:
            continue
        picks = [p for run in runs for p in run["picks"]]
        pushes = [p for run in runs for p in run["pushes"]]
        masses = sorted({p["mass_kg"] for p in picks})
        false_by_mass = {}
        for mass in masses:
            these = [run for r, run in zip(results, runs) if any(p["mass_kg"] == mass for p in run["picks"])]
            false_by_mass[f"{mass:g}"] = sum(run["false_alarm_onsets"] for run in these) / max(len(these), 1)
        by_signature = {}
        for label, _, _ in SIGNATURE_BINS:
            loaded = [p["detected"] for p in pushes if p["loaded"] and signature_bin(p["signature"]) == label]
            free = [p["detected"] for p in pushes if not p["loaded"] and signature_bin(p["signature"]) == label]
            # the same loaded pushes, in the twin run with the hand empty: the comparison the load alone decides
            paired = [(p["detected"], p["detected_without_load"]) for p in pushes if p["loaded"]
                      and signature_bin(p["signature"]) == label and p.get("detected_without_load") is not None]
            by_signature[label] = {"loaded": _rate(loaded), "unloaded": _rate(free), "loaded_pushes": len(loaded),
                                   "unloaded_pushes": len(free),
                                   "paired_loaded": _rate(a for a, _ in paired),
                                   "paired_without_load": _rate(b for _, b in paired), "paired_pushes": len(paired),
                                   # pushes felt in one run and not in the other
                                   "paired_discordant": sum(a != b for a, b in paired)}
        entry = {"picks": len(picks), "false_alarms_per_pick": sum(run["false_alarm_onsets"] for run in runs) / max(len(picks), 1),
                 "false_alarms_per_pick_by_mass": false_by_mass, "detection_by_signature": by_signature}
        estimates = [p for p in picks if p["estimate"] is not None]
        if mode == "unknown":
            entry["estimate"] = {
                f"{mass:g}": {
                    "mass_rel_err_max": max((p["estimate"]["mass_rel_err"] for p in estimates if p["mass_kg"] == mass),
                                            default=None),
                    "com_err_m_max": max((p["estimate"]["com_err_m"] for p in estimates if p["mass_kg"] == mass),
                                         default=None),
                    "com_err_fixed_m_max": max((p["estimate"]["com_err_fixed_m"] for p in estimates
                                                if p["mass_kg"] == mass and p["estimate"]["com_err_fixed_m"] is not None),
                                               default=None),
                    "estimated": sum(p["mass_kg"] == mass for p in estimates)}
                for mass in masses}
        if mode == "unannounced":
            heavy = [p for p in picks if p["mass_kg"] >= 0.3 - 1e-9]
            alarmed = [p for p in heavy if p["alarm"]]  # a pick without an alarm has nothing to diagnose
            right = [p["cause"] == "payload" and p["diagnosed_mass_kg"] is not None
                     and abs(p["diagnosed_mass_kg"] - p["mass_kg"]) <= 0.15 * p["mass_kg"] for p in alarmed]
            side = [p for p in pushes if p["last_link"] and p["force_n"] >= PUSH_DIAGNOSIS_FORCE_N
                    and p["angle_to_gravity_deg"] > PUSH_DIAGNOSIS_ANGLE_DEG and p["detected"]]
            entry["diagnosis"] = {
                "picks_0.3kg_and_more": len(heavy), "picks_0.3kg_and_more_alarmed": len(alarmed),
                # whose every alarm a push reached before the diagnosis began to fit (not among the alarmed)
                "picks_0.3kg_and_more_overlapped": sum(bool(p.get("alarm_overlapped")) for p in heavy),
                # of the picks of 0.3 kg and more that raised an alarm while the load was held
                "picks_diagnosed_payload": _rate(right),
                "picks_diagnosed_payload_by_mass": {f"{m:g}": _rate(r for p, r in zip(alarmed, right)
                                                                    if p["mass_kg"] == m)
                                                    for m in sorted({p["mass_kg"] for p in heavy})},
                "picks_alarmed": _rate(p["alarm"] for p in picks),
                "side_pushes_last_link_10n": len(side),
                "side_pushes_diagnosed_payload": _rate(p["cause"] == "payload" for p in side),
                "pushes_diagnosed_payload": _rate(p["cause"] == "payload" for p in pushes if p["detected"])}
        out[mode] = entry
    return out


def replay_modes(detector, log: SampleLog, loads) -> dict[str, list]:
    """The decisions of ``detector`` over ``log`` in each of :data:`LOAD_MODES`."""
    return {mode: detector.run(dataclasses.replace(log, announcements=announcements_for(mode, loads)))
            for mode in LOAD_MODES}
