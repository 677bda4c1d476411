"""How well can 1 s of joint torques weigh a small load? The bound, and what the detectors reach.

For the simulated pick (``pick_scenario``, the 0.2 kg load of issue 27's "within 10 % 1 s after the pick"):

1. the Cramér–Rao bound of the load's mass from the raw joint torques of the window the estimate sees (from 0.15 s
   after the pick, when the weight is on the hand, to 1 s after it), white sensor noise of the simulator's σ per
   joint and sample: the smallest spread any unbiased estimate can have, with the centre of mass unknown (under the
   estimate's own prior of COM_PRIOR_M per axis) and known;
2. with ``--detectors``: the estimate each calibrated detector adopts after an announcement of unknown mass, over
   the same picks, on the simulated arm as it is (Coulomb friction, stiction at rest) and with its Coulomb friction
   taken out (``coulomb_fraction=0``), calibrated on the same arm's free moves as the suite's arms are.

    python scripts/payload-bound.py [--mass 0.2] [--picks 8] [--detectors residual,momentum_observer,dynamics_pf]
        [--model-error 0.03 --arm-seed 1 --arm-payload 0]   (the full suite's arms: 0.03 1 0, and 0.08 3 0.5)
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from torquewatch.detect import make_detector
from torquewatch.detect.payload import COM_PRIOR_M, load_regressor
from torquewatch.evaluate.loads import announcements_for, score_pick
from torquewatch.evaluate.suite import calibration_logs
from torquewatch.model import load_robot
from torquewatch.sim import SimConfig, pick_scenario

WINDOW_S = (0.15, 1.0)  # s after the pick: the weight is on the hand ... the estimate is due


def window_rows(run, window_s: tuple[float, float] = WINDOW_S) -> np.ndarray:
    """The samples of ``run``'s log from ``window_s[0]`` to ``window_s[1]`` s after its pick."""
    t, pick = run.log.t, run.loads[0].t
    return np.where((t >= pick + window_s[0]) & (t <= pick + window_s[1]))[0]


#: A joint counts as moving above this measured speed (rad/s; the simulator's velocity noise is 0.005 rad/s).
MOVING_RAD_S = 0.02


def mass_bound(robot, run, mass: float, sigma: float, *, moving_only: bool = False, prior: bool = True,
               window_s: tuple[float, float] = WINDOW_S) -> tuple[float, float]:
    """std(m)/m of an estimate from the raw torques of ``window_s`` (s after the pick): (centre of mass unknown,
    under the estimate's prior of COM_PRIOR_M per axis (``prior=False``: none, the bound of any unbiased
    estimate); centre of mass known, at the tool point). ``moving_only``: from the joints in motion alone (a
    stopped joint's static friction holds an unknown share of the load: its torque while it stays stopped says
    nothing of the load's weight)."""
    log = run.log
    rows = window_rows(run, window_s)
    fisher = np.zeros((4, 4))
    for i in rows:
        a = load_regressor(robot, log.q[i])
        if moving_only:
            a = a * (np.abs(log.qd[i]) > MOVING_RAD_S)[:, None]
        fisher += a.T @ a / sigma**2
    to_phi = np.eye(4)
    to_phi[1:, 0] = robot.tool_point  # φ = [m, m (c − tool point)]
    fisher = to_phi.T @ fisher @ to_phi
    spread = np.diag([0.0, 1.0, 1.0, 1.0]) / (mass * COM_PRIOR_M) ** 2 if prior else np.zeros((4, 4))
    unknown = float(np.sqrt(np.linalg.inv(fisher + spread)[0, 0]))
    known = float(1.0 / np.sqrt(fisher[0, 0]))
    return unknown / mass, known / mass


def calibrated(robot, config: SimConfig, kinds: list[str]) -> dict:
    """The detectors calibrated as the suite calibrates its arms (its ``calibration_logs`` of the same arm)."""
    logs = calibration_logs(robot, config)
    detectors = {}
    for kind in kinds:
        detectors[kind] = make_detector(kind, robot)
        detectors[kind].calibrate(logs, false_alarms_per_hour=0.1)
    return detectors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mass", type=float, default=0.2, help="the load (kg)")
    parser.add_argument("--picks", type=int, default=8, help="how many picks (seeds)")
    parser.add_argument("--model-error", type=float, default=0.03, help="the simulated arm's model error")
    parser.add_argument("--arm-seed", type=int, default=1, help="the simulated arm's seed")
    parser.add_argument("--arm-payload", type=float, default=0.0, help="what the arm carries unmodelled (kg), "
                        "calibrated with it (the full suite's arm of 8 %% model error: 0.5)")
    parser.add_argument("--detectors", default="", help="comma-separated detectors whose estimates to show")
    parser.add_argument("--window", type=float, nargs=2, default=WINDOW_S, metavar=("FROM", "TO"),
                        help="the samples the bound is of, s after the pick (the estimator's own: about 0.3 1.05)")
    args = parser.parse_args()
    robot = load_robot("baxter_left")
    arm = SimConfig(model_error=args.model_error, payload_kg=args.arm_payload, seed=args.arm_seed)
    seeds = [700_000 + 17 * k for k in range(1, args.picks + 1)]
    runs = [pick_scenario(robot, dataclasses.replace(arm, seed=s, arm_seed=args.arm_seed), mass_kg=args.mass,
                          duration=12.0) for s in seeds]
    window = tuple(args.window)
    bounds = np.array([mass_bound(robot, run, args.mass, arm.torque_noise, window_s=window) for run in runs])
    strict = np.array([mass_bound(robot, run, args.mass, arm.torque_noise, window_s=window, prior=False)[0]
                       for run in runs])
    samples = len(window_rows(runs[0], window))
    print(f"{args.mass:g} kg, {args.picks} picks, σ = {arm.torque_noise} N·m per joint at {arm.rate_hz:g} Hz, "
          f"{samples} samples {window[0]}–{window[1]} s after the pick")
    print(f"Cramér–Rao bound of std(m)/m, the centre of mass unknown: {100 * strict.mean():.1f} % "
          f"({100 * strict.min():.1f}–{100 * strict.max():.1f}) for any unbiased estimate, "
          f"{100 * bounds[:, 0].mean():.1f} % ({100 * bounds[:, 0].min():.1f}–{100 * bounds[:, 0].max():.1f}) "
          f"under the estimate's prior on it; {100 * bounds[:, 1].mean():.1f} % with it known. "
          f"P(|error| > 10 %) at the prior's bound: {100 * np.mean([_outside(0.10 / b) for b in bounds[:, 0]]):.1f} "
          f"% per pick")
    moving = np.array([mass_bound(robot, run, args.mass, arm.torque_noise, moving_only=True, window_s=window)[0]
                       for run in runs])
    print(f"... from the joints in motion alone (faster than {MOVING_RAD_S} rad/s; stopped ones held by static "
          f"friction): {100 * moving.mean():.1f} % ({100 * moving.min():.1f}–{100 * moving.max():.1f}); "
          f"P(|error| > 10 %): {100 * np.mean([_outside(0.10 / b) for b in moving]):.1f} % per pick")
    kinds = [k for k in args.detectors.split(",") if k]
    if not kinds:
        return
    for coulomb in (arm.coulomb_fraction, 0.0):
        config = dataclasses.replace(arm, coulomb_fraction=coulomb)
        detectors = calibrated(robot, config, kinds)
        picked = [pick_scenario(robot, dataclasses.replace(config, seed=s, arm_seed=args.arm_seed), mass_kg=args.mass,
                                duration=40.0) for s in seeds]  # the same picks for every detector
        for kind, detector in detectors.items():
            errors, spreads = [], []
            for run in picked:
                log = dataclasses.replace(run.log, announcements=announcements_for("unknown", run.loads))
                picks = score_pick(run.log, run.loads, detector.run(log), robot=robot, signatures=[0.0] * 99)["picks"]
                estimate = picks[0]["estimate"]
                if estimate is not None:
                    errors.append((estimate["mass_kg"] - args.mass) / args.mass)
                    spreads.append(estimate["mass_std_kg"] / args.mass)
            errors = np.array(errors)
            print(f"{kind:18s} Coulomb {coulomb:g}: errors " + " ".join(f"{100 * e:+.0f}" for e in errors)
                  + f" %: mean {100 * errors.mean():+.1f}, std {100 * errors.std(ddof=1):.1f}, largest "
                  f"{100 * np.abs(errors).max():.1f} %; its own std {100 * np.mean(spreads):.1f} %")


def _outside(z: float) -> float:
    """P(|N(0, 1)| > z)."""
    from math import erfc, sqrt

    return erfc(z / sqrt(2.0))


if __name__ == "__main__":
    main()
