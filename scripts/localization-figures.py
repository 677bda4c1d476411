"""Print the README's detection and localization tables (issue 8): every detector on

  * model-based streams (exact model, then a model 3 % off; torque noise σ = 0.5 N·m, contacts Jᵀ F of
    5–30 N on links 3–7 with a torque signature ≥ 4 N·m; 60 contacts per phase at 100 Hz),
  * MuJoCo pushes during fast moves (120 pushes of 20–40 N on links 3–7, 4 runs of 30 moves up to
    ~1.3 rad/s, on an arm with 3 % model error, 0.5 kg payload, spring, friction and sensor offsets),

with link and force judged 100 ms after the alarm. Uncalibrated on the exact-model streams; calibrated on a
collision-free stream of the same arm otherwise. Takes a few minutes:

    .venv/bin/python scripts/localization-figures.py
"""

import numpy as np

import torquewatch as tw
from torquewatch.evaluate import synthetic
from torquewatch.evaluate.metrics import score_stream
from torquewatch.sim import SimConfig, pushes_during_fast_moves, simulate_scenario

DETECTORS = ("seed_pf", "residual", "momentum_observer", "dynamics_pf")
ARM = dict(arm_seed=7, model_error=0.03, payload_kg=0.5)


def row(label, kind, metrics):
    errors = metrics.force_magnitude_errors
    delays = metrics.delays
    print(f"| {label} | {kind} | {metrics.false_alarm_onsets} | {100 * metrics.detection_rate:.0f} % | "
          f"{1e3 * np.median(delays):.0f} ms | {100 * metrics.isolation_rate:.0f} % | "
          f"{100 * np.median(errors):.0f} % | {100 * np.percentile(errors, 90):.0f} % |")


def merged(detector, logs, robot):
    total = None
    for log in logs:
        m = score_stream(log, detector.run(log), robot=robot)
        total = m if total is None else total.merge(m)
    return total


def fast_push_runs(robot):
    return [pushes_during_fast_moves(robot, np.random.default_rng(100 + run), SimConfig(seed=200 + run, **ARM)).log
            for run in range(4)]


def main() -> None:
    robot = tw.load_robot("baxter_left")
    print("| streams | detector | false alarms | detected | median delay | link right | force error median | p90 |")
    print("|---|---|---|---|---|---|---|---|")
    for model_error in (0.0, 0.03):
        truth = robot if model_error == 0 else synthetic.perturbed_robot(robot, np.random.default_rng(9),
                                                                         model_error=model_error)
        free = synthetic.contact_stream(truth, np.random.default_rng(101), n_moves=8, phase=None)
        streams = {phase: [synthetic.contact_stream(truth, np.random.default_rng(seed + k), n_moves=20, phase=phase)
                           for k in (0, 10, 20)] for phase, seed in (("rest", 202), ("motion", 203))}
        for phase, logs in streams.items():
            for kind in DETECTORS:
                if kind == "seed_pf" and phase == "motion":
                    continue
                detector = tw.make_detector(kind, robot)
                if model_error:
                    detector.calibrate(free, identify=False)
                label = f"{phase}, {'exact model' if not model_error else '3 % model error, calibrated'}"
                row(label, kind, merged(detector, logs, robot))
    calibration = simulate_scenario(robot, "free", duration=60.0, config=SimConfig(seed=1, **ARM)).log
    runs = fast_push_runs(robot)
    for kind in DETECTORS[1:]:
        detector = tw.make_detector(kind, robot)
        detector.calibrate(calibration)
        row("MuJoCo pushes in fast moves, calibrated", kind, merged(detector, runs, robot))


if __name__ == "__main__":
    main()
