"""The real box (issue 27, item 6): the right arm of ../shared/real/baxter_pnp calibrated on one day and replayed on the
others, before (the box unannounced: calibration learns it as noise) and after (announced from /task_state: a load of
unknown mass at state 5, nothing at state 4); the box's weight from the joint torques against the wrist F/T sensor's
step. Prints a Markdown report (the README's "On a real Baxter" figures): python scripts/real-box.py [--json]."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import torquewatch as tw
from torquewatch.io import load_samples, parse_payload_states
from torquewatch.io.bags import _messages, typestore

REAL = Path(__file__).resolve().parents[2] / "shared" / "real" / "baxter_pnp"
STATES = "5=unknown,4=0"
JOINTS = (0, 1, 2, 3)  # s0, s1, e0, e1: the wrists sit at the 1 N·m floor


def _topic(path: Path, topic: str) -> list:
    store = typestore()
    _, iterate, deserialize, _ = _messages(path, store)
    return [(m.timestamp * 1e-9, deserialize(m.raw, m.msgtype)) for m in iterate({topic})]


def ft_step_kg(path: Path) -> float | None:
    """The box's mass from the F/T sensor: its z force held in states 3 and 5 (after the first 2 s of 5) less
    that in states 1 and 4 (N), over g."""
    states = [(t, int(m.data)) for t, m in _topic(path, "/task_state")]
    wrench = np.array([(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec, m.wrench.force.z)
                       for _, m in _topic(path, "/robotiq_force_torque_wrench")])
    if not states or not len(wrench):
        return None
    times = np.array([t for t, _ in states])
    index = np.searchsorted(times, wrench[:, 0], side="right") - 1
    state = np.array([states[i][1] if i >= 0 else 0 for i in index])
    start5 = next((t for t, s in states if s == 5), None)
    held = ((state == 3) | ((state == 5) & (wrench[:, 0] > (start5 or 0) + 2.0)))
    empty = (state == 1) | (state == 4)
    if not held.any() or not empty.any():
        return None
    return float((np.median(wrench[held, 1]) - np.median(wrench[empty, 1])) / 9.81)


def _onsets(decisions) -> int:
    alarms = [d.collision for d in decisions]
    return sum(1 for a, b in zip([False] + alarms, alarms) if b and not a)


def run() -> dict:
    robot = tw.load_robot("baxter_right")
    files = sorted(REAL.glob("*.bag"))
    states = parse_payload_states(STATES)
    logs = {"before": {f.name: load_samples(f, robot.joint_names) for f in files},
            "after": {f.name: load_samples(f, robot.joint_names, task_topic="/task_state", payload_states=states)
                      for f in files}}
    day = {f.name: f.name.split("_")[0] for f in files}
    result = {"days": {}, "ft_kg": {f.name: ft_step_kg(f) for f in files}}
    for calibration_day in sorted(set(day.values())):
        entry = {}
        for mode, data in logs.items():
            detector = tw.make_detector("momentum_observer", robot)
            calibration = detector.calibrate([log for name, log in data.items() if day[name] == calibration_day])
            held = {name: detector.run(log) for name, log in data.items() if day[name] != calibration_day}
            residual = np.concatenate([[d.external_torque for d in run if d.external_torque is not None]
                                       for run in held.values()])
            estimates = {name: next((d.payload.mass_kg for d in run if d.payload is not None
                                     and d.payload.source == "estimated"), None) for name, run in held.items()}
            entry[mode] = {"threshold_nm": detector.joint_thresholds.tolist(),
                           "held_out_rms_nm": calibration.rms_after_nm.tolist(),
                           "largest_held_out_nm": np.abs(residual).max(axis=0).tolist(),
                           "alarm_onsets_other_days": int(sum(_onsets(run) for run in held.values())),
                           "velocity_filter_s": calibration.velocity_filter_s,
                           "calibration_loads_kg": [load["mass_kg"] for load in calibration.loads or []],
                           "live_estimates_kg": estimates}
        result["days"][calibration_day] = entry
    return result


def report(result: dict) -> str:
    names = ["s0", "s1", "e0", "e1"]
    lines = ["| calibrated on | announced | " + " | ".join(f"{n} thr / RMS / max" for n in names)
             + " | alarms, other days |", "|---|---|" + "---|" * (len(names) + 1)]
    for calibration_day, entry in result["days"].items():
        for mode, label in (("before", "no"), ("after", "box")):
            e = entry[mode]
            cells = [f"{e['threshold_nm'][j]:.1f} / {e['held_out_rms_nm'][j]:.1f} / {e['largest_held_out_nm'][j]:.1f}"
                     for j in JOINTS]
            lines.append(f"| {calibration_day} | {label} | " + " | ".join(cells) + f" | {e['alarm_onsets_other_days']} |")
    lines += ["", "| trial | F/T step (kg) | joint torques, live estimate (kg) | ratio |", "|---|---|---|---|"]
    estimates = {}
    for entry in result["days"].values():
        estimates.update({k: v for k, v in entry["after"]["live_estimates_kg"].items() if v is not None})
    for name, ft in result["ft_kg"].items():
        joint = estimates.get(name)
        ratio = "—" if joint is None or not ft else f"{joint / ft:.2f}"
        lines.append(f"| {name} | {'—' if ft is None else f'{ft:.2f}'} | "
                     f"{'—' if joint is None else f'{joint:.2f}'} | {ratio} |")
    return "\n".join(lines)


if __name__ == "__main__":
    if not REAL.is_dir():
        sys.exit(f"real-box: the recordings are not at {REAL}")
    outcome = run()
    print(json.dumps(outcome, indent=2) if "--json" in sys.argv else report(outcome))
