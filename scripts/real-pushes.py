#!/usr/bin/env python3
"""Short pushes on real Baxter recordings: calibrate on the collision-free trials of one day, then replay the
other days' trials with pushes added to their measured joint torques (τ − J_cᵀF, the arm's own noise, model
error, payload and task contacts left as they were), and count the pushes caught and the alarms outside them.

    .venv/bin/python scripts/real-pushes.py [--day 20170909] [--detector dynamics_pf --detector momentum_observer]

Pushes: ``torquewatch.evaluate.synthetic.add_pushes`` (every 4 s, 0.3–0.6 s long, a random point of a link from
the upper elbow on, largest joint torque max_j |(J_cᵀF)_j| uniform in 3–9 N·m), scored by ``score_stream``.
Prints a table, or JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import torquewatch as tw
from torquewatch.evaluate.metrics import score_stream
from torquewatch.evaluate.synthetic import add_pushes
from torquewatch.io import load_samples
from torquewatch.sensitivity import torque_signature

REAL = Path(__file__).resolve().parents[2] / "shared" / "real" / "baxter_pnp"


def _share(flags: np.ndarray) -> float | None:
    return float(np.mean(flags)) if flags.size else None


def _free(log):
    """The recording as collision-free ground truth (its own task contacts unknown)."""
    from dataclasses import replace

    n = len(log)
    return replace(log, contact=np.zeros(n, bool), link=np.full(n, -1), force=np.zeros((n, 3)), point=np.zeros((n, 3)))


def _peak_torque(robot, log, outcome) -> float:
    """max_j |(J_cᵀF)_j| of a push at its largest force (N·m): its torque signature with σ = 1 N·m."""
    inside = np.flatnonzero((log.t >= outcome.onset_t) & (log.t <= outcome.end_t))
    i = inside[np.argmax(np.linalg.norm(log.force[inside], axis=1))]
    return torque_signature(robot, log.q[i], int(log.link[i]), log.point[i], log.force[i], np.ones(robot.nq))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--day", default="20170909", help="calibrate on this day's trials")
    parser.add_argument("--detector", action="append", help="detectors (default: momentum_observer, dynamics_pf)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    detectors = args.detector or ["momentum_observer", "dynamics_pf"]
    robot = tw.load_robot("baxter_right")
    files = sorted(REAL.glob("*.bag"))
    if not files:
        raise SystemExit(f"no recordings at {REAL}")
    trials = {f.name: load_samples(f, robot.joint_names) for f in files}
    calibration = [log for name, log in trials.items() if name.startswith(args.day)]
    held = {name: log for name, log in trials.items() if not name.startswith(args.day)}
    rng = np.random.default_rng(args.seed)
    pushed = {name: add_pushes(robot, log, rng) for name, log in held.items()}
    results = {}
    for kind in detectors:
        detector = tw.make_detector(kind, robot)
        detector.calibrate(calibration)
        caught, peaks, outside, clean_alarms = [], [], 0, 0
        for name, log in held.items():
            clean_alarms += score_stream(_free(log), detector.run(log)).false_alarm_onsets
            metrics = score_stream(pushed[name], detector.run(pushed[name]), robot=robot)
            outside += metrics.false_alarm_onsets
            caught += [o.detected for o in metrics.outcomes]
            peaks += [_peak_torque(robot, pushed[name], o) for o in metrics.outcomes]
        caught_arr, peaks_arr = np.array(caught), np.array(peaks)
        results[kind] = {"pushes": len(caught), "caught": int(caught_arr.sum()),
                         "caught_by_peak_nm": {f"{lo}-{lo + 2}": _share(caught_arr[(peaks_arr >= (lo if lo > 3 else 0))
                                                                                   & (peaks_arr < (lo + 2 if lo < 7 else np.inf))])
                                               for lo in (3, 5, 7)},
                         "alarms_outside_pushes": outside, "alarms_without_pushes": clean_alarms,
                         "thresholds_nm": (detector.joint_thresholds.round(2).tolist()
                                           if hasattr(detector, "joint_thresholds") else None)}
    if args.json:
        print(json.dumps({"day": args.day, "held_out_trials": len(held), "detectors": results}, indent=2))
        return
    print(f"calibrated on {len(calibration)} trials of {args.day}; {len(held)} other trials with pushes of 3–9 N·m")
    print(f"{'detector':<20} {'caught':>12} {'3-5':>6} {'5-7':>6} {'7-9':>6} {'alarms outside':>15} {'no pushes':>10}")
    for kind, r in results.items():
        by = r["caught_by_peak_nm"]
        cells = " ".join("     —" if v is None else f"{v:>6.0%}" for v in (by["3-5"], by["5-7"], by["7-9"]))
        print(f"{kind:<20} {r['caught']:>5} of {r['pushes']:<4} {cells} "
              f"{r['alarms_outside_pushes']:>15} {r['alarms_without_pushes']:>10}")


if __name__ == "__main__":
    main()
