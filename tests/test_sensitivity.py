"""The sensitivity map: the smallest push each surface point feels, against the running detectors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.sensitivity import (SIGNATURE_BINS, min_detectable_force, point_torque_per_newton, sensitivity_map,
                                     signature_bin, simulated_min_force, surface_samples, torque_signature)


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


@pytest.fixture(scope="module")
def neutral(robot):
    return robot.named_poses["neutral"]


def test_surface_covers_every_link_and_its_area(robot):
    """Capsule cylinders of every link plus the tip's cap, area-weighted (the cylinder's 2πrL, the cap's 2πr²)."""
    surface = surface_samples(robot)
    assert set(surface.link.tolist()) == set(range(robot.nq))
    for k, (start, end, radius) in enumerate(robot.link_capsules()):
        length = np.linalg.norm(end - start)
        expected = 2 * np.pi * radius * length + (2 * np.pi * radius ** 2 if k == robot.nq - 1 else 0.0)
        assert surface.area[surface.link == k].sum() == pytest.approx(expected, rel=1e-9)
        # every point lies on the capsule's surface, its normal radial (unit)
        on = surface.link == k
        np.testing.assert_allclose(np.linalg.norm(surface.normal[on], axis=1), 1.0)
    with pytest.raises(tw.InputError, match="spacing_m"):
        surface_samples(robot, spacing_m=0.0)


def test_torque_per_newton_is_the_point_jacobian(robot, neutral):
    """The batched Jᵀd equals Pinocchio's point Jacobian (Robot.point_jacobian) at random points and directions."""
    from torquewatch.detect.contact import ContactSurface

    rng = np.random.default_rng(0)
    surface = surface_samples(robot)
    q = neutral + rng.uniform(-0.3, 0.3, robot.nq)
    frames = ContactSurface(robot).frames(q)
    pick = rng.choice(len(surface.link), 20, replace=False)
    directions = rng.normal(size=(20, 2, 3))
    batched = point_torque_per_newton(frames, surface.link[pick], surface.point[pick], directions)
    for i, p in enumerate(pick):
        jacobian = robot.point_jacobian(q, robot.link_names[surface.link[p]], surface.point[p])
        np.testing.assert_allclose(batched[i], directions[i] @ jacobian, atol=1e-12)


@pytest.mark.parametrize("kind,rate", [("momentum_observer", 100.0), ("residual", 100.0), ("seed_pf", 100.0),
                                       ("dynamics_pf", 100.0), ("dynamics_pf", 1000.0)])
def test_the_map_agrees_with_the_running_detector(robot, neutral, kind, rate):
    """At points of the distal links, along the normal: the map's minimum force is the running detector's (pushes
    held at rest, noise-free samples, bisection to 2 %) within 12 %; dynamics_pf's computed rule is corrected by
    the simulated factor, which at 1 kHz (the particles' spread costs evidence at every update) is > 1.15."""
    # seed_pf at a low score threshold, where the score of the model's own torque is a good part of it
    params = {"settle_time": 0.0, "threshold": 6.0} if kind == "seed_pf" else {}
    detector = tw.make_detector(kind, robot, **params)
    result = sensitivity_map(detector, neutral, rate_hz=rate)
    if kind == "dynamics_pf":
        factor = float(result.method.split("scaled by ")[1].split(",")[0])
        assert (factor > 1.15) if rate == 1000.0 else (0.9 < factor < 1.15)
    surface = result.surface
    rotation = {k: robot.link_pose(neutral, robot.link_names[k])[0] for k in range(robot.nq)}
    rng = np.random.default_rng(3)
    for k in (3, 4, 6):
        p = rng.choice(np.flatnonzero(surface.link == k))
        mapped = float(result.normal_n[0, p])
        inward = -rotation[k] @ surface.normal[p]
        measured = simulated_min_force(detector, neutral, k, surface.point[p], inward, rate_hz=rate, guess_n=mapped)
        assert measured == pytest.approx(mapped, rel=0.12), (kind, k)


def test_shoulder_pushes_are_felt_worst_and_the_worst_direction_is_worse(robot, neutral):
    """A push on the upper shoulder, whose normal passes near s0's axis, needs far more force than one on the
    forearm; the worst direction of the cone needs at least the normal's."""
    detector = tw.make_detector("momentum_observer", robot)
    result = sensitivity_map(detector, neutral)
    summary = result.link_summary()
    assert summary["left_upper_shoulder"]["normal"]["median_n"] > 10 * summary["left_upper_forearm"]["normal"]["median_n"]
    assert summary["left_upper_shoulder"]["unfelt_share"] > 0.5 and summary["left_wrist"]["unfelt_share"] == 0.0
    assert np.all(result.worst_n >= result.normal_n - 1e-9)
    # per-joint thresholds: halving them halves every minimum force
    halved = tw.make_detector("momentum_observer", robot)
    halved._set_thresholds({**halved._thresholds, "joint_thresholds": (detector.joint_thresholds / 2).tolist()})
    np.testing.assert_allclose(sensitivity_map(halved, neutral).normal_n, result.normal_n / 2, rtol=1e-9)


def test_min_detectable_force_and_signature_of_one_push(robot, neutral):
    """A push along a unit direction: its minimum force is min over joints θ_j / |(Jᵀd)_j|, and the torque signature
    of a force F is max_j |(JᵀF)_j| / σ_j; a push that moves no joint needs an infinite force."""
    detector = tw.make_detector("momentum_observer", robot)
    rule = detector.detection_rule(neutral)
    link = 4
    rotation, origin = robot.link_pose(neutral, robot.link_names[link])
    local = np.array([0.06, 0.0, 0.15])
    world = origin + rotation @ local
    direction = np.array([0.0, 0.0, -1.0])
    per_newton = robot.point_jacobian(neutral, robot.link_names[link], local).T @ direction
    moved = np.abs(per_newton) > 0
    expected = np.min(detector.joint_thresholds[moved] / np.abs(per_newton[moved]))
    assert min_detectable_force(rule, robot, neutral, link, world, 3.0 * direction) == pytest.approx(expected)
    sigma = np.linspace(0.3, 1.5, robot.nq)
    assert torque_signature(robot, neutral, link, world, 10.0 * direction, sigma) == \
        pytest.approx(np.max(np.abs(10.0 * per_newton) / sigma))
    assert math.isinf(float(rule.min_force(np.zeros(robot.nq))))
    assert [signature_bin(s) for s in (0.0, 2.99, 3.0, 7.0, 10.0, 19.9, 20.0, 1e9)] == \
        ["<3", "<3", "3-5", "5-10", "10-20", "10-20", ">=20", ">=20"]
    assert [label for label, _, _ in SIGNATURE_BINS] == ["<3", "3-5", "5-10", "10-20", ">=20"]
    with pytest.raises(tw.InputError, match="model_error_nm"):
        torque_signature(robot, neutral, link, world, direction, np.zeros(robot.nq))


def test_sensitivity_command(tmp_path):
    """The CLI: JSON as DESIGN §2 (per link normal and worst median/p90), a rendered map, clear errors."""
    from typer.testing import CliRunner

    from torquewatch.cli import app

    runner = CliRunner()
    out = tmp_path / "map"
    result = runner.invoke(app, ["sensitivity", "--detector", "momentum_observer", "--no-calibrate", "--pose",
                                 "neutral", "--pose", "0,-0.5,0,0.8,0,1.2,0", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["detector"] == "momentum_observer" and payload["poses"] == 2 and not payload["calibrated"]
    robot = tw.load_robot("baxter_left")
    assert list(payload["links"]) == list(robot.link_names)
    for entry in payload["links"].values():
        for key in ("normal", "worst"):
            assert 0 < entry[key]["median_n"] <= entry[key]["p90_n"]
        assert entry["worst"]["median_n"] >= entry["normal"]["median_n"]
    assert json.loads((out / "sensitivity.json").read_text()) == payload
    for args, field in ((["--pose", "1,2,3"], "pose"), (["--detector", "nope"], "nope"),
                        (["--config", str(out / "sensitivity.json"), "--detector", "residual"], "config"),
                        (["--every", "0", "--log", "x.npz"], "every")):
        bad = runner.invoke(app, ["sensitivity", "--no-calibrate", *args])
        assert bad.exit_code != 0 and field in (bad.output + str(bad.exception)), args


def test_sensitivity_over_the_poses_of_a_log(tmp_path, robot):
    """--log: every pose of a recording, one every --every s, aggregated per link; the map over two poses is the
    map of each pose pooled (the per-point minima do not depend on the other poses)."""
    from typer.testing import CliRunner

    from torquewatch.cli import app
    from torquewatch.evaluate import synthetic
    from torquewatch.io import write_log

    log = synthetic.contact_stream(robot, np.random.default_rng(2), n_moves=2, phase=None)
    path = write_log(tmp_path / "run.npz", log, meta={"robot": robot.name})
    result = CliRunner().invoke(app, ["sensitivity", "--detector", "momentum_observer", "--no-calibrate", "--log",
                                      str(path), "--every", "1.0", "--out", str(tmp_path / "map"), "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    expected_poses = len(np.unique(np.searchsorted(log.t, np.arange(log.t[0], log.t[-1] + 1e-9, 1.0))))
    assert payload["poses"] == expected_poses > 2 and "run.npz" in payload["pose"]
    detector = tw.make_detector("momentum_observer", robot)
    both = sensitivity_map(detector, log.q[[0, -1]])
    first, last = sensitivity_map(detector, log.q[0]), sensitivity_map(detector, log.q[-1])
    np.testing.assert_allclose(both.normal_n, np.concatenate([first.normal_n, last.normal_n]))


def test_link_summary_is_area_weighted_and_the_rule_is_its_own(robot, neutral):
    """Per-link quantiles weigh each point by the area it stands for (a point standing for most of the area sets
    the median and the p90); a rule's scale is a read-only copy of the detector's thresholds."""
    from dataclasses import replace

    detector = tw.make_detector("momentum_observer", robot)
    result = sensitivity_map(detector, neutral)
    on = np.flatnonzero(result.surface.link == 6)
    values = np.arange(1.0, len(on) + 1.0)
    normal = result.normal_n.copy()
    normal[0, on] = values
    area = result.surface.area.copy()
    area[on] = 1.0
    area[on[2]] = 10.0 * len(on)  # the third point stands for most of the wrist
    weighted = replace(result, normal_n=normal, surface=replace(result.surface, area=area))
    entry = weighted.link_summary()["left_wrist"]["normal"]
    assert entry["median_n"] == 3.0 and entry["p90_n"] == 3.0
    area[on[2]] = 1.0  # equal areas: the plain quantiles
    plain = replace(result, normal_n=normal, surface=replace(result.surface, area=area)).link_summary()
    assert plain["left_wrist"]["normal"]["median_n"] == pytest.approx(np.quantile(values, 0.5), abs=1.0)
    assert plain["left_wrist"]["normal"]["p90_n"] == pytest.approx(np.quantile(values, 0.9), abs=1.0)
    rule = detector.detection_rule(neutral)
    with pytest.raises(ValueError):
        rule.scale[0] = 100.0
    assert np.all(detector.joint_thresholds < 100.0)


def test_simulated_pushes_press_on_the_arm_as_the_map_assumes(robot, neutral):
    """The running detector's estimate of the simulated push is +J_cᵀF (the sign the map and the signature use)."""
    from torquewatch.samples import Sample

    detector = tw.make_detector("momentum_observer", robot, bias_time=0.0)
    link, point, direction = 5, np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    per_newton = robot.point_jacobian(neutral, robot.link_names[link], point).T @ direction
    tau = robot.expected_torque(neutral, np.zeros(robot.nq), np.zeros(robot.nq)) - 5.0 * per_newton
    for i in range(100):
        decision = detector.update(Sample(t=0.01 * i, q=neutral, qd=np.zeros(robot.nq), tau=tau))
    np.testing.assert_allclose(decision.external_torque, 5.0 * per_newton, atol=1e-3)
    np.testing.assert_allclose(decision.predicted_tau - tau, decision.external_torque, atol=1e-9)
    # with the drifting bias on, what it follows leaves both the estimate and the prediction
    drifting = tw.make_detector("momentum_observer", robot, bias_time=1.0)
    for i in range(100):
        decision = drifting.update(Sample(t=0.01 * i, q=neutral, qd=np.zeros(robot.nq), tau=tau))
    assert np.max(np.abs(decision.external_torque - 5.0 * per_newton)) > 0.05
    np.testing.assert_allclose(decision.predicted_tau - tau, decision.external_torque, atol=1e-9)


def test_the_friction_cone_has_the_coefficient_it_is_given():
    """The worst-direction search samples the cone of half-angle atan(μ): its axis, a ring at half the slope and
    the edge at slope μ exactly (slopes μ/4 or μ/2 at the edge would under-state the worst direction)."""
    from torquewatch.sensitivity import _cone

    rng = np.random.default_rng(0)
    inward = rng.normal(size=(5, 3))
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    for mu in (0.3, 0.5, 1.0):
        directions = _cone(inward, mu, 8)
        assert directions.shape == (5, 17, 3)
        np.testing.assert_allclose(np.linalg.norm(directions, axis=2), 1.0)
        cosines = np.einsum("pk,pdk->pd", inward, directions)
        slopes = np.tan(np.arccos(np.clip(cosines, -1, 1)))
        np.testing.assert_allclose(slopes[:, 0], 0.0, atol=1e-7)
        np.testing.assert_allclose(slopes[:, 1:9], 0.5 * mu, rtol=1e-9)
        np.testing.assert_allclose(slopes[:, 9:], mu, rtol=1e-9)
