"""Calibration and detection on data the detectors' own model did not generate: the MuJoCo arm (model error,
payload, friction, s1 spring, sensor offsets and drift) and the real Baxter recordings in ../shared/real.

Each test here is meant to fail on a specific mistake: τ_ext with the wrong sign, save/load dropping the
calibration, thresholds off by 10×, the s1 spring left out of the identification.
"""

from pathlib import Path

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.evaluate.metrics import alarm_onsets, contact_intervals
from torquewatch.model import random_surface_push
from torquewatch.sim import ArmSimulator, PushSpec, SimConfig, run_moves, simulate_scenario

DETECTORS = ["seed_pf", "residual", "momentum_observer", "dynamics_pf"]
ARM = dict(arm_seed=7, model_error=0.03, payload_kg=0.5)  # one simulated arm throughout
# moves are commanded at 3, 10 and 17 s and settle within 3 s; pushes last 2.5 s at rest (a hand that presses and
# holds: the servo's integral action takes ~1.5 s to bring the pushed arm still again, and seed_pf judges only a
# still arm), 0.6 s in motion
REST_PUSHES = (0.3, 6.8, 13.8, 20.5)
MOTION_PUSHES = (3.2, 10.2, 17.2)
REST_PUSH_S, MOTION_PUSH_S = 2.5, 0.6


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


def _calibration_log(robot):
    return simulate_scenario(robot, "free", duration=60.0, config=SimConfig(seed=1, **ARM)).log


@pytest.fixture(scope="module")
def calibration_log(robot, shared_fixtures):
    return shared_fixtures.get("calibration_calibration_log", lambda: _calibration_log(robot))


@pytest.fixture(scope="module")
def calibrated(robot, shared_fixtures):
    from conftest import calibrated_detectors

    return calibrated_detectors(shared_fixtures, "calibration_calibrated", robot, DETECTORS,
                                lambda: _calibration_log(robot))


@pytest.fixture(scope="module")
def push_run(robot, shared_fixtures):
    return shared_fixtures.get("calibration_push_run", lambda: _push_run(robot))


def _push_run(robot):
    """Three moves with 25 N pushes on links 3–7, at rest and in motion; the same arm as the calibration."""
    rng = np.random.default_rng(44)
    start = robot.named_poses["neutral"]
    targets = tw.model.random_targets(robot, rng, 3, start=start, amplitude=0.3)
    pushes = []
    for t in REST_PUSHES + MOTION_PUSHES:
        link = int(rng.integers(2, robot.nq))
        point, direction = random_surface_push(robot, link, rng, along=(0.2, 0.9))
        pushes.append(PushSpec(link, point, 25.0 * direction, t, _push_duration(t), link_frame=True))
    sim = ArmSimulator(robot, SimConfig(seed=2, **ARM), start=start)
    return run_moves(sim, targets, move_time=7.0, rest_before=3.0, pushes=tuple(pushes), duration=24.0).log


def _push_duration(t0):
    return REST_PUSH_S if t0 in REST_PUSHES else MOTION_PUSH_S


def _injected_external_torque(robot, log, i):
    """J_cᵀ F at sample i from the simulator's ground truth (force and point, world frame)."""
    link = robot.link_names[int(log.link[i])]
    rotation, origin = robot.link_pose(log.q[i], link)
    local = rotation.T @ (log.point[i] - origin)
    return robot.point_jacobian(log.q[i], link, local).T @ log.force[i]


@pytest.mark.xdist_group("calibration_sim")  # one worker computes the shared calibration
@pytest.mark.parametrize("kind", DETECTORS)
def test_external_torque_is_the_injected_jacobian_transpose_force(robot, calibrated, push_run, kind):
    """τ_ext = J_cᵀ F for a MuJoCo push (sign and size), late in each push, for every detector."""
    detector = calibrated[kind]
    decisions = detector.run(push_run)
    starts = REST_PUSHES if kind == "seed_pf" else REST_PUSHES + MOTION_PUSHES
    cosines, ratios = [], []
    for t0 in starts:
        late = t0 + (1.8 if kind == "seed_pf" else 0.3)  # seed_pf: once the pushed arm is still again
        for i in np.flatnonzero((push_run.t > late) & (push_run.t < t0 + _push_duration(t0) - 0.02)):
            d = decisions[i]
            if not (d.evaluated and push_run.contact[i]):
                continue
            injected = _injected_external_torque(robot, push_run, i)
            cosines.append(d.external_torque @ injected / (np.linalg.norm(d.external_torque) * np.linalg.norm(injected)))
            ratios.append(np.linalg.norm(d.external_torque) / np.linalg.norm(injected))
    assert len(cosines) >= 30
    assert np.median(cosines) > 0.9
    assert 0.7 < np.median(ratios) < 1.3


@pytest.mark.xdist_group("calibration_sim")  # one worker computes the shared calibration
@pytest.mark.parametrize("kind", DETECTORS)
def test_calibrated_detectors_find_mujoco_pushes_and_keep_quiet_without(robot, calibrated, push_run, kind):
    """On the MuJoCo arm with model error, payload, spring, friction and offsets: a held-out collision-free
    run raises no alarm, and the 25 N pushes are found within 0.2 s (seed_pf: those at rest, once the pushed
    arm is still again)."""
    detector = calibrated[kind]
    free = simulate_scenario(robot, "free", duration=40.0, config=SimConfig(seed=3, **ARM)).log
    assert not any(d.collision for d in detector.run(free))
    decisions = detector.run(push_run)
    alarms = np.array([d.collision for d in decisions])
    starts = REST_PUSHES if kind == "seed_pf" else REST_PUSHES + MOTION_PUSHES
    found = 0
    for t0 in starts:
        window = (push_run.t >= t0) & (push_run.t <= t0 + (2.4 if kind == "seed_pf" else 0.2))
        found += bool(alarms[window].any())
    assert found >= len(starts) - (1 if kind != "seed_pf" else 0)
    # every alarm onset lies in a push (or within 0.3 s after it)
    intervals = [(push_run.t[a], push_run.t[b - 1]) for a, b in contact_intervals(push_run.contact)]
    for i in alarm_onsets(alarms):
        assert any(a <= push_run.t[i] <= b + 0.3 for a, b in intervals), f"false alarm at {push_run.t[i]:.2f} s"


def _weak_push_run(robot, force, duration):
    """Eight pushes of ``force`` N for ``duration`` s on links 4–7 of the resting arm, 4 s apart."""
    rng = np.random.default_rng(45)
    start = robot.named_poses["neutral"]
    pushes = []
    for t in WEAK_PUSHES:
        link = int(rng.integers(3, robot.nq))
        point, direction = random_surface_push(robot, link, rng, along=(0.3, 0.9))
        pushes.append(PushSpec(link, point, force * direction, t, duration, link_frame=True))
    sim = ArmSimulator(robot, SimConfig(seed=5, **ARM), start=start)
    return run_moves(sim, start[None, :], move_time=40.0, rest_before=40.0, pushes=tuple(pushes),
                     duration=34.0).log


WEAK_PUSHES = tuple(1.0 + 4.0 * k for k in range(8))


@pytest.fixture(scope="module")
def weak_pushes(robot):
    return {"held": _weak_push_run(robot, 8.0, 2.5), "brief": _weak_push_run(robot, 4.0, 0.5)}


@pytest.mark.xdist_group("calibration_sim")  # one worker computes the shared calibration
@pytest.mark.parametrize("kind", DETECTORS)
def test_calibrated_thresholds_are_no_wider_than_the_data_needs(robot, calibrated, weak_pushes, kind):
    """Weak pushes the calibrated detectors feel (8 N held 2.5 s; dynamics_pf: 4 N for 0.5 s, its evidence
    adds up) and would miss with thresholds 10× too wide: a calibration that over-pads fails here."""
    log = weak_pushes["brief" if kind == "dynamics_pf" else "held"]
    duration = 0.5 if kind == "dynamics_pf" else 2.5
    alarms = np.array([d.collision for d in calibrated[kind].run(log)])
    found = sum(bool(alarms[(log.t >= t) & (log.t <= t + duration)].any()) for t in WEAK_PUSHES)
    assert found >= 6, f"{kind} found {found} of {len(WEAK_PUSHES)} weak pushes"


@pytest.mark.xdist_group("calibration_sim")  # one worker computes the shared calibration
@pytest.mark.parametrize("kind", DETECTORS)
def test_save_and_load_keep_every_decision(robot, calibration_log, push_run, tmp_path, kind):
    """A saved and reloaded detector decides exactly as the one saved, sample for sample (seed_pf at rest too).
    Calibrated here: the shared `calibrated` detectors are themselves reloaded configurations."""
    detector = tw.make_detector(kind, robot)
    detector.calibrate(calibration_log)
    detector.save(tmp_path / "detector.json")
    loaded = tw.load_detector(tmp_path / "detector.json", robot)
    original, reloaded = detector.run(push_run), loaded.run(push_run)
    uncalibrated = tw.make_detector(kind, robot).run(push_run)

    def trace(decisions):
        return (np.array([d.collision for d in decisions]), np.array([d.score for d in decisions]),
                np.array([np.nan * np.ones(robot.nq) if d.external_torque is None else d.external_torque
                          for d in decisions]))

    evaluated = np.array([d.evaluated for d in original])
    assert evaluated.sum() > 300
    for a, b in zip(trace(original), trace(reloaded)):
        np.testing.assert_array_equal(a, b)
    # and the calibration matters: without it the decisions differ
    assert not np.allclose(trace(original)[1][evaluated], trace(uncalibrated)[1][evaluated], equal_nan=True)
    assert loaded.calibration.as_dict() == detector.calibration.as_dict()


def test_calibration_models_a_spring_loaded_payload_carrying_arm(robot):
    """Out-of-sample model error within 30 % of the sensor noise on every joint (spring, friction, offsets,
    1.5 kg payload, 3 % mass error), the noise estimated from the data, and the s1 spring recovered."""
    config = dict(arm_seed=11, model_error=0.03, payload_kg=1.5)
    trials = [simulate_scenario(robot, "free", duration=40.0, amplitude=0.6, config=SimConfig(seed=s, **config)).log
              for s in (1, 2, 3)]
    detector = tw.make_detector("momentum_observer", robot)
    calibration = detector.calibrate(trials)
    assert calibration.trials == 3 and calibration.folds == 3
    np.testing.assert_allclose(calibration.noise_nm, 0.5, rtol=0.1)
    assert np.all(calibration.rms_after_nm <= 1.3 * calibration.noise_nm), calibration.rms_after_nm
    assert calibration.rms_before_nm[1] > 10.0  # the uncalibrated model misses the spring
    assert calibration.spring_joints == ("left_s1",)
    # the identified spring is the simulated one over the angles visited (not absorbed elsewhere)
    sim = ArmSimulator(robot, SimConfig(seed=1, **config))
    angles = np.linspace(min(t.q[:, 1].min() for t in trials), max(t.q[:, 1].max() for t in trials), 50)
    q = np.tile(robot.named_poses["neutral"], (50, 1))
    q[:, 1] = angles
    true_spring = np.array([sim.true_spring.torque(a) for a in angles])
    identified = detector.robot.spring_torque(q)[:, 1]
    assert np.sqrt(np.mean((identified - true_spring) ** 2)) < 0.15 * np.abs(true_spring).mean()
    # the constant sensor offsets are recovered too (to within the friction the arm holds at rest), except on
    # s1, where the spring's constant part and the offset are one and the same to the data
    others = [j for j in range(robot.nq) if j not in robot.spring_joints]
    np.testing.assert_allclose(detector.robot.torque_offset[others], sim.torque_offset[others], atol=0.35)


def test_calibration_takes_any_sampling_jitter_and_gaps(robot):
    """Samples every 10–20 ms with gaps up to 110 ms (as on a real Baxter): calibrate works from the time
    stamps, the detector reports no gap fault and no alarm on another such log."""
    rng = np.random.default_rng(5)

    def jittered(seed):
        log = simulate_scenario(robot, "free", duration=40.0, config=SimConfig(seed=seed, **ARM)).log
        keep = [0]
        while True:
            step = 11 if rng.random() < 0.01 else int(rng.integers(1, 3))
            if keep[-1] + step >= len(log):
                break
            keep.append(keep[-1] + step)
        return log.select(np.array(keep))

    calibration_log, test_log = jittered(1), jittered(4)
    gaps = np.diff(calibration_log.t)
    assert gaps.min() < 0.0101 and gaps.max() > 0.105
    for kind in ("residual", "momentum_observer"):
        detector = tw.make_detector(kind, robot)
        calibration = detector.calibrate(calibration_log)
        assert np.all(calibration.rms_after_nm < 1.0)
        decisions = detector.run(test_log)
        assert not any(d.fault for d in decisions)
        assert not any(d.collision for d in decisions)


def test_calibration_rejects_what_it_cannot_use(robot):
    log = simulate_scenario(robot, "free", duration=5.0, config=SimConfig(seed=1, **ARM)).log
    detector = tw.make_detector("residual", robot)
    with pytest.raises(tw.InputError, match="false_alarms_per_hour"):
        detector.calibrate(log, false_alarms_per_hour=0.0)
    with pytest.raises(tw.InputError, match="spring_joints: 'left_s9'"):
        detector.calibrate(log, spring_joints=["left_s9"])
    backwards = log.select(np.arange(len(log))[::-1])
    with pytest.raises(tw.InputError, match="t: time does not increase in trial 1"):
        detector.calibrate(backwards)
    with pytest.raises(tw.InputError, match="trial 2 has 6 joints"):
        detector.calibrate([log, tw.SampleLog(t=log.t, q=log.q[:, :6], tau=log.tau[:, :6])])


# -- the real Baxter recordings (../shared/real, not in the repository) -------------------------------------
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "baxter_pnp"
real_data = pytest.mark.skipif(not REAL.is_dir(), reason=f"real Baxter recordings not found at {REAL}")


@pytest.fixture(scope="module")
def real_trials():
    from torquewatch.io import load_samples

    files = sorted(REAL.glob("*.bag"))
    assert len(files) >= 10
    return {side: [load_samples(f, tw.load_robot(f"baxter_{side}").joint_names) for f in files]
            for side in ("left", "right")}


@real_data
@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("kind", ["momentum_observer", "residual"])
def test_real_trials_calibrate_on_some_and_replay_the_others_quietly(real_trials, side, kind):
    """The real arm's torques are off the URDF by ~13 N·m on s1 (its spring): uncalibrated, every trial alarms
    at once; calibrated on every other trial, the held-out trials raise no alarm and no fault."""
    robot = tw.load_robot(f"baxter_{side}")
    trials = real_trials[side]
    uncalibrated = tw.make_detector(kind, robot)
    first = next(d for d in uncalibrated.run(trials[0]) if d.collision)
    assert first.t - trials[0].t[0] < 0.1
    detector = tw.make_detector(kind, robot)
    calibration = detector.calibrate(trials[0::2])
    assert calibration.trials == len(trials[0::2]) and calibration.rms_before_nm[1] > 10.0
    assert calibration.rms_after_nm[1] < 3.0
    for log in trials[1::2]:
        decisions = detector.run(log)
        assert not any(d.fault for d in decisions)
        assert not any(d.collision for d in decisions)
    if kind == "momentum_observer":  # the s1 spring term is what fits s1 out of sample (measured: 25–27 % less)
        rigid = tw.make_detector(kind, robot).calibrate(trials[0::2], spring_joints=())
        assert calibration.rms_after_nm[1] < 0.85 * rigid.rms_after_nm[1]


@pytest.mark.parametrize("kind", DETECTORS)
@pytest.mark.parametrize("before", ["uncalibrated", "calibrated"])
def test_a_failed_calibration_leaves_the_detector_as_it_was(robot, calibration_log, kind, before, monkeypatch):
    """calibrate is all or nothing: when it raises (here: too few evaluated samples for the thresholds, after the
    models of every fold were tried), parameters, model, thresholds and calibration are exactly as before, and so
    is every decision (a dynamics_pf left on a half-identified model once alarmed on 1699 of 1700 samples)."""
    import json

    detector = tw.make_detector(kind, robot)
    if before == "calibrated":
        detector.calibrate(calibration_log.select(slice(0, 3000)))
    config = json.dumps(detector.config())
    probe = calibration_log.select(slice(3000, 3400))
    expected = [(d.collision, d.level, d.score) for d in detector.run(probe)]
    short = calibration_log.select(slice(0, 600)) if kind != "seed_pf" else calibration_log.select(slice(0, 150))
    with pytest.raises(tw.InputError):
        # the thresholds' step fails, after the identification has swapped the models in
        original = type(detector)._thresholds_from_scores

        def failing(self, values, *args):
            original(self, values, *args)
            raise tw.InputError("samples: need at least 200 evaluated collision-free samples to set a threshold")

        monkeypatch.setattr(type(detector), "_thresholds_from_scores", failing)
        detector.calibrate(short)
    monkeypatch.undo()
    assert json.dumps(detector.config()) == config
    assert (detector.calibration is None) == (before == "uncalibrated")
    got = [(d.collision, d.level, d.score) for d in detector.run(probe)]
    np.testing.assert_array_equal(np.array(got, dtype=object)[:, :2], np.array(expected, dtype=object)[:, :2])
    np.testing.assert_allclose([g[2] for g in got], [e[2] for e in expected], equal_nan=True)


def _day(name: str) -> str:
    return name.split("_")[0]


@pytest.fixture(scope="module")
def right_trials_by_name():
    from torquewatch.io import load_samples

    robot = tw.load_robot("baxter_right")
    return {f.name: load_samples(f, robot.joint_names) for f in sorted(REAL.glob("*.bag"))}


@real_data
@pytest.mark.parametrize("day", ["20170908", "20170909", "20170914"])
def test_real_right_arm_calibrated_on_one_day_is_quiet_on_the_others_with_tight_thresholds(right_trials_by_name, day):
    """The working right arm (gripper, F/T sensor, a box picked up): calibrated on one day's collision-free trials,
    replayed on the other days' — no alarm, and thresholds ≤ 4.0 N·m on s0, e0, e1 and ≤ 7.0 N·m on s1 (the
    exponential-tail thresholds of before were 6.8 / 10.3 / 5.2 / 5.7 against held-out maxima of 4.4 / 6.5 / 2.9 /
    5.5: velocity noise through p = M q̇ on s0, the unusual start pose of one trial on e1, session-to-session
    offsets on the wrists)."""
    robot = tw.load_robot("baxter_right")
    calibration_trials = [log for name, log in right_trials_by_name.items() if _day(name) == day]
    others = {name: log for name, log in right_trials_by_name.items() if _day(name) != day}
    detector = tw.make_detector("momentum_observer", robot)
    calibration = detector.calibrate(calibration_trials)
    thresholds = detector.joint_thresholds
    assert np.all(thresholds[[0, 2, 3]] <= 4.0) and thresholds[1] <= 7.0, thresholds
    assert calibration.link_prior_scale == 0.1  # the URDF's links trusted; the last carries the gripper
    assert np.all(thresholds / calibration.rms_after_nm < 20.0)
    for name, log in others.items():
        decisions = detector.run(log)
        assert not any(d.collision for d in decisions), name


@real_data
def test_real_pushes_on_held_out_trials_are_caught_with_no_alarm_outside(right_trials_by_name):
    """Short pushes (largest joint torque 3–9 N·m, 0.3–0.6 s) added to the measured torques of the other days'
    trials: no alarm outside them, every push of ≥ 7 N·m caught (measured 100 % for momentum_observer, 93 % for
    dynamics_pf; 3–5 N·m: 39 % / 33 %, under s1's 6.4 N·m threshold that the box and the grasp require)."""
    from torquewatch.evaluate.metrics import score_stream
    from torquewatch.evaluate.synthetic import add_pushes

    robot = tw.load_robot("baxter_right")
    detector = tw.make_detector("momentum_observer", robot)
    detector.calibrate([log for name, log in right_trials_by_name.items() if _day(name) == "20170909"])
    rng = np.random.default_rng(0)
    caught, strong = [], []
    for name, log in right_trials_by_name.items():
        if _day(name) == "20170909":
            continue
        pushed = add_pushes(robot, log, rng)
        metrics = score_stream(pushed, detector.run(pushed), robot=robot)
        assert metrics.false_alarm_onsets == 0, name
        for outcome in metrics.outcomes:
            caught.append(outcome.detected)
            inside = np.flatnonzero((pushed.t >= outcome.onset_t) & (pushed.t <= outcome.end_t))
            i = inside[np.argmax(np.linalg.norm(pushed.force[inside], axis=1))]
            link = robot.link_names[int(pushed.link[i])]
            rotation, origin = robot.link_pose(pushed.q[i], link)
            torque = robot.point_jacobian(pushed.q[i], link, rotation.T @ (pushed.point[i] - origin)).T @ pushed.force[i]
            if np.max(np.abs(torque)) >= 7.0:
                strong.append(outcome.detected)
    assert len(caught) >= 60 and len(strong) >= 10
    assert all(strong) and np.mean(caught) >= 0.7


@real_data
def test_real_right_arm_dynamics_pf_calibrated_on_one_day_is_quiet_on_the_others(right_trials_by_name):
    """dynamics_pf calibrated on the two trials of 14 Sep: quiet on the 9 of other days. Its σ floor (0.25 N·m)
    keeps a new session's wrist offsets (0.3–0.5 N·m) within its bias' reach (without it: alarms on 6 of 9)."""
    robot = tw.load_robot("baxter_right")
    detector = tw.make_detector("dynamics_pf", robot)
    detector.calibrate([log for name, log in right_trials_by_name.items() if _day(name) == "20170914"])
    assert np.all(detector.sigma >= 0.25)
    for name, log in right_trials_by_name.items():
        if _day(name) != "20170914":
            assert not any(d.collision for d in detector.run(log)), name


def _reference_twin(detector):
    """A detector of the same configuration that runs the Python per-sample update (the compiled one's reference)."""
    import json
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as handle:
        handle.write(json.dumps(detector.config()))
    twin = tw.load_detector(handle.name, detector.nominal_robot)
    Path(handle.name).unlink()
    twin.reference_update = True
    twin.reset()
    return twin


def _faulty_stream(log, *, drop_qd: bool):
    """The log's samples with a NaN torque at 2 s, a NaN commanded angle at 2.5 s, a 0.5 s gap at 6 s (a restart)
    and, with ``drop_qd``, no measured velocity (the detectors differentiate q)."""
    samples = []
    for sample in log.samples():
        if 6.0 <= sample.t < 6.5:
            continue
        qd = None if drop_qd else sample.qd
        tau = sample.tau.copy()
        q_cmd = None if sample.q_cmd is None else sample.q_cmd.copy()
        if abs(sample.t - 2.0) < 1e-9:
            tau[3] = np.nan
        if abs(sample.t - 2.5) < 1e-9:
            q_cmd = np.full_like(sample.q, np.inf)
        samples.append(tw.Sample(t=sample.t, q=sample.q, qd=qd, tau=tau, q_cmd=q_cmd))
    return samples


@pytest.mark.xdist_group("calibration_sim")  # one worker computes the shared calibration
@pytest.mark.parametrize("kind", ["momentum_observer", "residual"])
@pytest.mark.parametrize("drop_qd", [False, True])
def test_the_compiled_updates_follow_the_python_ones_sample_for_sample(robot, calibrated, push_run, kind, drop_qd):
    """The calibrated detectors (identified model, s1 spring, offsets, friction) on MuJoCo pushes, with sensor
    faults and a gap: the compiled per-sample update gives the Python update's every decision (to 1e-9 N·m), and
    the faults are reported by both without changing the state."""
    compiled = calibrated[kind]
    reference = _reference_twin(compiled)
    assert compiled._compiled_step is not None and reference._compiled_step is None
    samples = _faulty_stream(push_run, drop_qd=drop_qd)
    compiled.reset()
    faults = collisions = contacts = 0
    for sample in samples:
        a, b = compiled.update(sample), reference.update(sample)
        assert (a.collision, a.level, a.evaluated, a.fault, a.link) == (b.collision, b.level, b.evaluated, b.fault,
                                                                         b.link), sample.t
        faults += a.fault is not None
        collisions += a.collision
        contacts += a.level == "contact"
        if a.evaluated:
            assert abs(a.score - b.score) <= 1e-9 * max(1.0, abs(b.score)), sample.t
            np.testing.assert_allclose(a.external_torque, b.external_torque, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.predicted_tau, b.predicted_tau, rtol=0, atol=1e-9)
            if a.force is not None:
                np.testing.assert_allclose(a.force, b.force, rtol=0, atol=1e-6)
        if kind == "momentum_observer" and compiled.residual is not None:
            np.testing.assert_allclose(compiled.residual, reference.residual, rtol=0, atol=1e-9)
    assert faults == 3  # the NaN torque, the inf command, the gap
    assert collisions > 50 and contacts > 0  # the pushes were caught, both levels reached


def test_the_compiled_update_is_used_by_default_and_the_reference_on_request(robot):
    for kind in ("momentum_observer", "residual"):
        detector = tw.make_detector(kind, robot)
        assert detector._compiled_step is not None
        detector.reference_update = True
        detector.reset()
        assert detector._compiled_step is None
    for kind in ("seed_pf", "dynamics_pf"):
        assert tw.make_detector(kind, robot)._compiled_step is None


@pytest.mark.parametrize("kind", DETECTORS)
def test_the_contact_level_is_strictly_below_the_collision_level(calibrated, push_run, kind):
    """Calibrated on the same arm, each detector's contact level differs from its collision level (the more
    sensitive one, each in its detector's own sense) on the joints the calibration set (a contact threshold clamped to the collision one, or a level_of that never says
    "contact", would let both levels coincide), and the pushes bring samples at the contact level alone."""
    det = calibrated[kind]
    thresholds = det.calibration.thresholds
    pairs = [(key, "contact_" + key) for key in thresholds if "contact_" + key in thresholds]
    assert pairs, thresholds
    for key, contact_key in pairs:
        collision, contact = np.atleast_1d(thresholds[key]), np.atleast_1d(thresholds[contact_key])
        assert np.any(np.abs(contact - collision) > 1e-9), (key, collision, contact)
    if kind == "seed_pf":  # it evaluates the arm at rest only; these pushes come in motion
        return
    det.reset()
    levels = [det.update(sample).level for sample in push_run.samples()]
    assert "collision" in levels and "contact" in levels


@pytest.mark.parametrize("kind", DETECTORS)
@pytest.mark.parametrize("error", [tw.InputError, KeyboardInterrupt])
def test_an_interrupted_calibration_leaves_the_detector_as_it_was(robot, calibration_log, kind, error, monkeypatch):
    """All or nothing also when the thresholds were already written and when the user presses Ctrl-C
    (KeyboardInterrupt is no Exception: a restore in an `except Exception` would miss it)."""
    import json

    detector = tw.make_detector(kind, robot)
    detector.calibrate(calibration_log.select(slice(0, 3000)))
    config = json.dumps(detector.config())
    short = calibration_log.select(slice(0, 600)) if kind != "seed_pf" else calibration_log.select(slice(0, 150))
    original = type(detector)._set_thresholds
    calls = []

    def set_then_fail(self, thresholds):
        original(self, thresholds)
        calls.append(1)
        raise error("interrupted")

    monkeypatch.setattr(type(detector), "_set_thresholds", set_then_fail)
    with pytest.raises(error):
        detector.calibrate(short)
    monkeypatch.undo()
    assert calls  # the thresholds had been changed when it failed
    assert json.dumps(detector.config()) == config
