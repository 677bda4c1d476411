"""Detectors on streams generated from the model itself (DESIGN §3–§4, issue "Detectors").

Streams: quintic moves with rests, torque noise σ = 0.5 N·m, contacts τ_ext = Jᵀ F at random points on
links 3–7 whose torque signature peaks at ≥ 8σ (4 N·m). Every detector must stay quiet for ≥ 60 s
without contact, detect ≥ 95 % of contacts with a median delay ≤ 50 ms at 100 Hz (seed_pf at rest,
the others at rest and in motion), and do so at 1 kHz too.
"""

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.evaluate import synthetic
from torquewatch.evaluate.metrics import score_stream

DETECTORS = ["seed_pf", "residual", "momentum_observer", "dynamics_pf"]
PHASES = {"seed_pf": ["rest"], "residual": ["rest", "motion"], "momentum_observer": ["rest", "motion"],
          "dynamics_pf": ["rest", "motion"]}
CASES = [(kind, phase) for kind in DETECTORS for phase in PHASES[kind]]


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


@pytest.fixture(scope="module")
def contact_free_100hz(robot):
    log = synthetic.contact_stream(robot, np.random.default_rng(101), n_moves=10, phase=None)
    assert log.duration >= 60.0 and not log.contact.any()
    return log


@pytest.fixture(scope="module")
def contact_streams_100hz(robot):
    return {phase: synthetic.contact_stream(robot, np.random.default_rng(202 + i), n_moves=20, phase=phase)
            for i, phase in enumerate(("rest", "motion"))}


@pytest.mark.parametrize("kind", DETECTORS)
def test_no_false_alarm_over_a_minute_without_contact(robot, contact_free_100hz, kind):
    detector = tw.make_detector(kind, robot)
    decisions = detector.run(contact_free_100hz)
    assert not any(d.collision for d in decisions)
    assert not any(d.fault for d in decisions)
    evaluated = [d for d in decisions if d.evaluated]
    assert len(evaluated) > 0.3 * len(decisions)


@pytest.mark.parametrize("kind,phase", CASES)
def test_contacts_detected_at_100hz(robot, contact_streams_100hz, kind, phase):
    log = contact_streams_100hz[phase]
    assert len(synthetic_contacts(log)) == 20
    metrics = score_stream(log, tw.make_detector(kind, robot).run(log), robot=robot)
    assert metrics.detection_rate >= 0.95
    assert np.median(metrics.delays) <= 0.050
    assert metrics.false_alarm_onsets == 0


def synthetic_contacts(log):
    from torquewatch.evaluate.metrics import contact_intervals

    return contact_intervals(log.contact)


@pytest.mark.parametrize("kind,phase", CASES)
def test_contacts_detected_at_1khz_without_false_alarms(robot, kind, phase):
    log = synthetic.contact_stream(robot, np.random.default_rng(303), n_moves=8, phase=phase, rate_hz=1000.0)
    # dynamics_pf at 1 kHz with 250 particles (about 0.25 ms per sample instead of 0.6 ms; keeps the suite short)
    params = {"n_particles": 250} if kind == "dynamics_pf" else {}
    metrics = score_stream(log, tw.make_detector(kind, robot, **params).run(log), robot=robot)
    assert metrics.false_alarm_onsets == 0
    assert metrics.detection_rate >= 0.95
    assert np.median(metrics.delays) <= 0.050


def test_momentum_observer_isolation_and_force_error_are_measured(robot, contact_streams_100hz, record_property):
    detector = tw.make_detector("momentum_observer", robot)
    results = {}
    for phase, log in contact_streams_100hz.items():
        metrics = score_stream(log, detector.run(log), robot=robot)
        results[phase] = (metrics.isolation_rate, float(np.median(metrics.force_errors)))
        record_property(f"isolation_rate_{phase}", metrics.isolation_rate)
        record_property(f"force_rel_err_median_{phase}", results[phase][1])
    print("momentum_observer isolation rate, median force error:", results)
    for isolation, force_error in results.values():
        assert isolation >= 0.5          # well above chance (1 in 5 links)
        assert force_error <= 0.5


def test_seed_pf_is_not_evaluated_in_motion(robot, contact_free_100hz):
    decisions = tw.make_detector("seed_pf", robot).run(contact_free_100hz)
    fast = np.max(np.abs(contact_free_100hz.qd), axis=1) > 0.1
    assert fast.any()
    assert not any(decisions[i].evaluated for i in np.flatnonzero(fast))
    assert all(np.isnan(decisions[i].score) for i in np.flatnonzero(fast))


# -- the seed's filter: the compiled step against an independent numpy + Pinocchio implementation --------
def test_seed_pf_kernel_matches_reference(robot):
    from torquewatch import kernels
    from torquewatch.detect.seed_pf import reference_step

    model = robot.pin_model
    data = model.createData()
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q) + np.array([0.3, -2.0, 0.1, 1.5, 0.0, -0.4, 0.2])
    ours = kernels.seed_pf_step(robot.kernels, q, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=1001, seed=5,
                                step=17)
    ref = reference_step(model, data, q, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=1001, seed=5, step=17)
    np.testing.assert_allclose(ours["prior"], ref["prior"], atol=1e-15)
    np.testing.assert_allclose(ours["loglik"], ref["loglik"], atol=1e-9)
    assert ours["log_eta"] == pytest.approx(ref["log_eta"], abs=1e-9)
    np.testing.assert_array_equal(ours["particles"], ref["particles"])
    np.testing.assert_allclose(ours["mean"], ref["mean"], atol=1e-12)
    np.testing.assert_allclose(ours["predicted"], ref["predicted"], atol=1e-9)
    # the prior is truncated at ±3σ around q_ref, and resampling keeps exactly N particles
    assert np.all(np.abs(ours["prior"] - q) <= 3 * 0.0087 + 1e-15)
    assert ours["particles"].shape == (1001, 7)


@pytest.mark.parametrize("sigma_tau", [0.02, 0.5, 50.0])  # weights on a few particles, spread, nearly flat
def test_seed_pf_resampling_matches_a_sorted_search(robot, sigma_tau):
    """The compiled systematic resampling (counts and marks, no search loop) copies for every u_k the first
    particle whose cumulative weight reaches it, as numpy's searchsorted does, over steps and particle counts
    (full and partial blocks, one particle)."""
    from torquewatch import kernels
    from torquewatch.detect.seed_pf import reference_step

    model = robot.pin_model
    data = model.createData()
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q) + np.array([0.05, -0.3, 0.02, 0.2, 0.0, -0.1, 0.03])
    for n, step in [(1, 0), (2, 1), (17, 2), (1000, 3), (1000, 4), (333, 5)]:
        ours = kernels.seed_pf_step(robot.kernels, q, tau, sigma_q=0.0087, sigma_tau=sigma_tau, n_particles=n,
                                    seed=3, step=step)
        ref = reference_step(model, data, q, tau, sigma_q=0.0087, sigma_tau=sigma_tau, n_particles=n, seed=3,
                             step=step)
        np.testing.assert_array_equal(ours["particles"], ref["particles"], err_msg=f"n={n} step={step}")


def _chain_urdf(n_joints: int) -> str:
    """A serial arm of n_joints revolute joints, axes alternating z, y, x, placements turned a little."""
    links = "".join(f'''
  <link name="link{i}"><inertial><origin xyz="0.02 0.01 0.1"/><mass value="{2.0 - 0.1 * i:.2f}"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0" izz="0.01"/></inertial></link>'''
                    for i in range(n_joints + 1))
    axes = ("0 0 1", "0 1 0", "1 0 0")
    joints = "".join(f'''
  <joint name="j{i}" type="revolute"><parent link="link{i}"/><child link="link{i + 1}"/>
    <origin xyz="0 0.01 0.2" rpy="0.1 0 0.2"/><axis xyz="{axes[i % 3]}"/>
    <limit lower="-2" upper="2" effort="50" velocity="2"/></joint>''' for i in range(n_joints))
    return f'<?xml version="1.0"?><robot name="chain{n_joints}">{links}{joints}\n</robot>\n'


def test_seed_pf_kernel_matches_reference_on_a_ten_joint_arm(tmp_path):
    """Rows of more values than one masked vector holds (10 joints) take the kernel's plain row copy."""
    from torquewatch import kernels
    from torquewatch.detect.seed_pf import reference_step

    path = tmp_path / "chain10.urdf"
    path.write_text(_chain_urdf(10))
    arm = tw.load_robot(path)
    assert arm.nq == 10
    model = arm.pin_model
    data = model.createData()
    q = np.linspace(-0.5, 0.6, 10)
    tau = arm.gravity(q) + np.linspace(-0.4, 0.3, 10)
    for n, step in [(1000, 1), (37, 2)]:
        ours = kernels.seed_pf_step(arm.kernels, q, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=n, seed=2,
                                    step=step)
        ref = reference_step(model, data, q, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=n, seed=2, step=step)
        np.testing.assert_allclose(ours["loglik"], ref["loglik"], atol=1e-9)
        np.testing.assert_array_equal(ours["particles"], ref["particles"])


def test_seed_pf_empty_lanes_of_the_last_block_do_not_count(robot):
    """The last block's lanes past the last particle sit at q_ref; with the torque of q_ref itself and a sharp
    likelihood they would dominate the log-sum-exp (and underflow every real weight) if they counted."""
    from torquewatch import kernels
    from torquewatch.detect.seed_pf import reference_step

    model = robot.pin_model
    data = model.createData()
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q)
    for n in (1, 3):
        ours = kernels.seed_pf_step(robot.kernels, q, tau, sigma_q=0.0087, sigma_tau=1e-4, n_particles=n, seed=4,
                                    step=1)
        ref = reference_step(model, data, q, tau, sigma_q=0.0087, sigma_tau=1e-4, n_particles=n, seed=4, step=1)
        assert np.isfinite(ours["log_eta"]) and ours["log_eta"] == pytest.approx(ref["log_eta"], rel=1e-8)
        np.testing.assert_allclose(ours["mean"], ref["mean"], atol=1e-12)


def test_seed_pf_large_prior_uses_the_general_sincos(robot):
    from torquewatch import kernels
    from torquewatch.detect.seed_pf import reference_step

    model = robot.pin_model
    data = model.createData()
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q)
    ours = kernels.seed_pf_step(robot.kernels, q, tau, sigma_q=0.2, sigma_tau=0.5, n_particles=64, seed=1, step=2)
    ref = reference_step(model, data, q, tau, sigma_q=0.2, sigma_tau=0.5, n_particles=64, seed=1, step=2)
    np.testing.assert_allclose(ours["loglik"], ref["loglik"], atol=1e-9)


def test_seed_pf_resampling_concentrates_on_likely_angles(robot):
    """With the measured torque of an arm that is 0.015 rad off in s1, the posterior moves there."""
    detector = tw.make_detector("seed_pf", robot, settle_time=0.0, sigma_tau=0.05)
    q = robot.named_poses["neutral"].copy()
    true_q = q.copy()
    true_q[1] += 0.015
    tau = robot.gravity(true_q)
    for k in range(3):
        detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau))
    assert abs(detector.q_estimate[1] - true_q[1]) < abs(q[1] - true_q[1]) / 2
    assert np.std(detector.particles[:, 1]) < 0.0087


def test_seed_pf_levels_follow_the_score(robot):
    """Below the contact threshold "none", between the two thresholds "contact", above the collision threshold
    "collision": at rest, with growing external torque on s1 (each from a fresh filter)."""
    q = robot.named_poses["neutral"]
    levels = []
    for push in np.linspace(0.0, 6.0, 25):
        detector = tw.make_detector("seed_pf", robot, settle_time=0.0)
        tau = robot.gravity(q) - np.array([0.0, push, 0.0, 0.0, 0.0, 0.0, 0.0])
        decision = [detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau)) for k in range(3)][-1]
        assert decision.evaluated
        expected = ("collision" if decision.score > detector.threshold else
                    "contact" if decision.score > detector.contact_threshold else "none")
        assert decision.level == expected and decision.collision == (expected == "collision")
        levels.append(decision.level)
    assert {"none", "contact", "collision"} <= set(levels)


def test_seed_pf_alarm_carries_the_push_force_and_point(robot):
    """A 30 N push on the forearm of the arm at rest: the alarm's force is the push's (world frame, N) and its
    contact point lies near the pushed point (world frame, m)."""
    from torquewatch.model import random_surface_push

    q = robot.named_poses["neutral"]
    link = robot.link_names[5]
    local_point, direction = random_surface_push(robot, 5, np.random.default_rng(3), along=(0.3, 0.7))
    rotation, origin = robot.link_pose(q, link)
    force = 30.0 * (rotation @ direction)
    tau = robot.gravity(q) - robot.point_jacobian(q, link, local_point).T @ force  # g = τ + τ_ext at rest
    detector = tw.make_detector("seed_pf", robot, settle_time=0.0)
    decisions = [detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau)) for k in range(40)]
    last = decisions[-1]
    assert last.collision and last.force.shape == (3,) and last.contact_point.shape == (3,)
    assert float(last.force @ force) / (np.linalg.norm(last.force) * 30.0) > 0.9
    assert abs(np.linalg.norm(last.force) - 30.0) < 10.0
    assert np.linalg.norm(last.contact_point - (origin + rotation @ local_point)) < 0.15


def test_seed_pf_commanded_prior_centres_on_the_command_and_decisions_keep_their_arrays(robot):
    """With prior="commanded" the score is the compiled update's about q_cmd (not q); a decision's arrays are its
    own (the next update does not change them)."""
    from torquewatch import kernels

    q = robot.named_poses["neutral"]
    q_cmd = q + np.array([0.0, 0.01, 0.0, -0.01, 0.0, 0.0, 0.0])
    tau = robot.gravity(q)
    detector = tw.make_detector("seed_pf", robot, prior="commanded", settle_time=0.0, command_settle_time=0.0)
    first = [detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau, q_cmd=q_cmd)) for k in range(3)]
    step = detector._step_index - 1  # the update that made first[-1]
    expected = kernels.seed_pf_step(robot.kernels, q_cmd, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=1000,
                                    seed=0, step=step)
    assert first[-1].evaluated and first[-1].score == pytest.approx(-expected["log_eta"], abs=1e-9)
    kept = first[-1].predicted_tau.copy(), first[-1].external_torque.copy()
    detector.update(tw.Sample(t=0.03, q=q, qd=np.zeros(7), tau=tau + 1.0, q_cmd=q_cmd))
    np.testing.assert_array_equal(first[-1].predicted_tau, kept[0])
    np.testing.assert_array_equal(first[-1].external_torque, kept[1])


def test_checked_samples_hold_plain_float64_arrays():
    """Integer, masked and other non-plain arrays are converted to plain float64 ndarrays, in every field."""
    q = np.zeros(7)
    for field, value in [("tau", np.zeros(7, int)), ("qd", np.zeros(7, np.float32)), ("q_cmd", np.zeros(7, int)),
                         ("q", np.ma.masked_array(np.zeros(7))), ("tau", np.zeros(7).astype(">f8"))]:
        values = {"q": q, "tau": q, field: value}
        checked = tw.Sample(t=0.0, **values).checked(7)
        converted = getattr(checked, field)
        assert type(converted) is np.ndarray and converted.dtype == np.float64 and converted.dtype.isnative, field


def test_seed_pf_commanded_prior_waits_for_the_move(robot):
    """A new command with the arm not yet moving is not a collision; a held arm (q ≠ q_cmd, still) is."""
    detector = tw.make_detector("seed_pf", robot, prior="commanded")
    q = robot.named_poses["neutral"]
    target = q + np.array([0.0, 0.25, 0.0, -0.25, 0.0, 0.2, 0.0])
    tau = robot.gravity(q)  # the arm stands still at q: no external torque yet
    decisions = [detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau, q_cmd=q)) for k in range(150)]
    assert any(d.evaluated for d in decisions) and not any(d.collision for d in decisions)
    # new command at t = 1.5 s: during command_settle_time (1 s) nothing is judged
    early = [detector.update(tw.Sample(t=1.5 + 0.01 * k, q=q, qd=np.zeros(7), tau=tau, q_cmd=target))
             for k in range(95)]
    assert not any(d.evaluated for d in early) and not any(d.collision for d in early)
    # the arm never moves (held) while its position controller pushes towards the target
    # (τ = g(q) + K_p (q_cmd − q)): once the command has stood long enough, the alarm rises
    pushing = tau + 30.0 * (target - q)
    late = [detector.update(tw.Sample(t=2.45 + 0.01 * k, q=q, qd=np.zeros(7), tau=pushing, q_cmd=target))
            for k in range(30)]
    assert not any(d.evaluated for d in late[:5])
    assert any(d.collision for d in late)


def test_seed_pf_does_not_judge_without_a_command_with_commanded_prior(robot):
    """prior='commanded' without a known command (e.g. before the first one in a bag): not evaluated, no alarm;
    once commanded (and settled) it judges again."""
    detector = tw.make_detector("seed_pf", robot, prior="commanded", settle_time=0.0, command_settle_time=0.0)
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q)
    for k in range(5):
        d = detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau))
        assert not d.evaluated and not d.collision and d.fault is None
    d = [detector.update(tw.Sample(t=0.1 + 0.01 * k, q=q, qd=np.zeros(7), tau=tau, q_cmd=q)) for k in range(5)][-1]
    assert d.evaluated and not d.collision


def test_residual_works_without_measured_velocity(robot):
    rng = np.random.default_rng(7)
    log = synthetic.contact_stream(robot, rng, n_moves=6, phase="mixed", velocity_noise=0.0)
    no_velocity = tw.SampleLog(t=log.t, q=log.q, tau=log.tau, q_cmd=log.q_cmd, contact=log.contact, link=log.link,
                               force=log.force, point=log.point)
    for kind in ("residual", "momentum_observer"):
        metrics = score_stream(no_velocity, tw.make_detector(kind, robot).run(no_velocity), robot=robot)
        assert metrics.detection_rate >= 0.8 and metrics.false_alarm_onsets == 0


# -- protocol ------------------------------------------------------------------------------------------
def test_registry_and_parameters(robot):
    assert tw.available_detectors() == ["seed_pf", "residual", "momentum_observer", "dynamics_pf"]
    with pytest.raises(tw.InputError, match="unknown detector 'kalman'"):
        tw.make_detector("kalman", robot)
    with pytest.raises(tw.InputError, match="n_partcles: unknown parameter"):
        tw.make_detector("seed_pf", robot, n_partcles=10)
    with pytest.raises(tw.InputError, match="prior: expected one of measured, commanded"):
        tw.make_detector("seed_pf", robot, prior="guessed")
    with pytest.raises(tw.InputError, match="gain: must be at least"):
        tw.make_detector("momentum_observer", robot, gain=-1.0)
    with pytest.raises(tw.InputError, match="n_particles: expected a int"):
        tw.make_detector("seed_pf", robot, n_particles="many")
    detector = tw.make_detector("seed_pf", robot, n_particles=200)
    assert detector.params["n_particles"] == 200 and detector.params["sigma_q"] == 0.0087
    assert "seed_pf" in repr(detector)


def test_update_does_not_latch(robot):
    detector = tw.make_detector("residual", robot)
    q = robot.named_poses["neutral"]
    push = np.zeros(7)
    push[3] = 6.0
    decisions = []
    for k in range(60):
        tau = robot.gravity(q) - (push if 10 <= k < 30 else 0.0)
        decisions.append(detector.update(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau)))
    flags = [d.collision for d in decisions]
    assert any(flags[10:30]) and not any(flags[50:])
    alarm = next(d for d in decisions if d.collision)
    assert alarm.link in robot.link_names and alarm.force.shape == (3,)
    assert alarm.score > alarm.threshold


# -- faults -------------------------------------------------------------------------------------------
def _feed(detector, robot, n=20, t0=0.0):
    q = robot.named_poses["neutral"]
    tau = robot.gravity(q)
    out = None
    for k in range(n):
        out = detector.update(tw.Sample(t=t0 + 0.01 * k, q=q, qd=np.zeros(7), tau=tau))
    return out, q, tau


@pytest.mark.parametrize("kind", DETECTORS)
@pytest.mark.parametrize("field", ["q", "tau", "qd", "q_cmd"])
def test_nan_is_a_fail_safe_fault(robot, kind, field):
    detector = tw.make_detector(kind, robot, settle_time=0.0) if kind == "seed_pf" else tw.make_detector(kind, robot)
    _, q, tau = _feed(detector, robot)
    values = {"q": q.copy(), "tau": tau.copy(), "qd": np.zeros(7), "q_cmd": q.copy()}
    values[field][2] = np.inf if field == "q_cmd" else np.nan
    decision = detector.update(tw.Sample(t=0.2, **values))
    assert decision.fault == f"{field}: non-finite value (NaN or inf)"
    assert decision.collision and not decision.evaluated
    # the filter state is not poisoned: the next good sample is judged normally
    after = detector.update(tw.Sample(t=0.21, q=q, qd=np.zeros(7), tau=tau))
    assert after.fault is None and not after.collision
    assert not np.any(np.isnan(after.external_torque)) if after.external_torque is not None else True


@pytest.mark.parametrize("kind", DETECTORS)
def test_fault_without_fail_safe_still_reports(robot, kind):
    detector = tw.make_detector(kind, robot, fail_safe=False)
    _, q, tau = _feed(detector, robot)
    bad = tau.copy()
    bad[0] = np.inf
    decision = detector.update(tw.Sample(t=0.2, q=q, qd=np.zeros(7), tau=bad))
    assert decision.fault is not None and not decision.collision


@pytest.mark.parametrize("kind", DETECTORS)
def test_time_going_backwards_and_gaps(robot, kind):
    detector = tw.make_detector(kind, robot)
    _, q, tau = _feed(detector, robot)  # last sample at t = 0.19
    back = detector.update(tw.Sample(t=0.10, q=q, qd=np.zeros(7), tau=tau))
    assert back.fault.startswith("t: time did not advance") and back.collision
    same = detector.update(tw.Sample(t=0.19, q=q, qd=np.zeros(7), tau=tau))
    assert same.fault.startswith("t: time did not advance")
    gap = detector.update(tw.Sample(t=1.0, q=q, qd=np.zeros(7), tau=tau))
    assert gap.fault.startswith("t: gap of 0.810 s") and gap.collision
    resumed = detector.update(tw.Sample(t=1.01, q=q, qd=np.zeros(7), tau=tau))
    assert resumed.fault is None and not resumed.collision


@pytest.mark.parametrize("kind", DETECTORS)
def test_wrong_joint_count_raises(robot, kind):
    detector = tw.make_detector(kind, robot)
    with pytest.raises(tw.InputError, match="q: expected 7 joint values, got 6"):
        detector.update(tw.Sample(t=0.0, q=np.zeros(6), tau=np.zeros(7)))
    for field in ("tau", "qd", "q_cmd"):  # float64 arrays of the wrong length, each field
        values = {"q": np.zeros(7), "tau": np.zeros(7), field: np.zeros(6)}
        with pytest.raises(tw.InputError, match=f"{field}: expected 7 joint values, got 6"):
            detector.update(tw.Sample(t=0.0, **values))
    with pytest.raises(tw.InputError, match="tau: expected an array of numbers"):
        detector.update(tw.Sample(t=0.0, q=np.zeros(7), tau=["a"] * 7))
    with pytest.raises(tw.InputError, match="sample: expected a torquewatch.Sample"):
        detector.update({"t": 0.0})
    with pytest.raises(tw.InputError, match="t: expected a number"):
        detector.update(tw.Sample(t="soon", q=np.zeros(7), tau=np.zeros(7)))


# -- calibration ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_arm(robot):
    """The 'real' arm: masses ±5 %, centres of mass shifted, and an unmodelled 0.3 kg gripper at the hand."""
    return synthetic.perturbed_robot(robot, np.random.default_rng(5), model_error=0.05, payload_kg=0.3)


@pytest.fixture(scope="module")
def real_logs(real_arm):
    calibration = synthetic.contact_stream(real_arm, np.random.default_rng(11), n_moves=20, phase=None)
    free = synthetic.contact_stream(real_arm, np.random.default_rng(12), n_moves=10, phase=None)
    mixed = synthetic.contact_stream(real_arm, np.random.default_rng(13), n_moves=20, phase="mixed")
    rest = synthetic.contact_stream(real_arm, np.random.default_rng(14), n_moves=12, phase="rest")
    return {"calibration": calibration, "free": free, "mixed": mixed, "rest": rest}


@pytest.mark.parametrize("kind", DETECTORS)
def test_calibration_removes_false_alarms_of_model_error(robot, real_logs, kind, tmp_path):
    if kind in ("residual", "momentum_observer"):  # the model error alone (2–3 N·m on s1) alarms at 2 N·m (their
        # drifting bias, which follows up to 1 N·m of it, off)
        uncalibrated = score_stream(real_logs["free"], tw.make_detector(kind, robot, bias_time=0.0, threshold_nm=2.0)
                                    .run(real_logs["free"]))
        assert uncalibrated.false_alarm_onsets > 0
    elif kind == "seed_pf":  # its drifting bias and default prior (log κ = −6) keep dynamics_pf quiet uncalibrated
        assert score_stream(real_logs["free"], tw.make_detector(kind, robot).run(real_logs["free"])).false_alarm_onsets > 0
    detector = tw.make_detector(kind, robot)

    calibration = detector.calibrate(real_logs["calibration"], false_alarms_per_hour=0.1)
    assert np.all(calibration.rms_after_nm < 0.6)  # down to the sensor noise
    assert calibration.rms_before_nm.max() > 1.0
    calibrated = score_stream(real_logs["free"], detector.run(real_logs["free"]))
    assert calibrated.false_alarm_onsets == 0
    contacts = real_logs["rest"] if kind == "seed_pf" else real_logs["mixed"]
    metrics = score_stream(contacts, detector.run(contacts), robot=robot)
    assert metrics.detection_rate >= 0.9
    assert metrics.false_alarm_onsets == 0

    # the identified model and the thresholds travel with the configuration
    path = tmp_path / f"{kind}.json"
    detector.save(path)
    loaded = tw.load_detector(path, robot)
    assert loaded.threshold == detector.threshold
    np.testing.assert_allclose(loaded.robot.dynamic_parameters(), detector.robot.dynamic_parameters())
    sample = real_logs["free"].sample(500)
    first = [detector.update(real_logs["free"].sample(i)) for i in range(499, 502)][-1]
    second = [loaded.update(real_logs["free"].sample(i)) for i in range(499, 502)][-1]
    assert first.score == pytest.approx(second.score, rel=1e-9, nan_ok=True)
    assert sample.t == real_logs["free"].t[500]


def test_calibration_bad_input(robot, real_logs, tmp_path):
    detector = tw.make_detector("residual", robot)
    with pytest.raises(tw.InputError, match="false_alarms_per_hour"):
        detector.calibrate(real_logs["free"], false_alarms_per_hour=0.0)
    with pytest.raises(tw.InputError, match="at least"):
        detector.calibrate(real_logs["free"].select(slice(0, 30)))
    with pytest.raises(tw.InputError, match="config: cannot read"):
        tw.load_detector(tmp_path / "missing.json", robot)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(tw.InputError, match="is not JSON"):
        tw.load_detector(tmp_path / "bad.json", robot)


def test_threshold_for_rate_extrapolates_conservatively():
    from torquewatch.detect.calibration import threshold_for_rate

    values = np.abs(np.random.default_rng(0).normal(size=20000))
    loose = threshold_for_rate(values, false_alarms_per_hour=100.0, samples_per_hour=360000)
    strict = threshold_for_rate(values, false_alarms_per_hour=0.01, samples_per_hour=360000)
    assert values.max() < loose < strict
    # exact two-sided Gaussian quantile for p = 0.01 / 360000 is 5.55σ: the tail fit gets near it (an exponential
    # tail said 7.4σ, a free generalized Pareto shape 4.6–5.0σ)
    assert 5.0 < strict < 5.8
    # an exponential tail (true ξ = 0) is extrapolated as one: its exact quantile is log(1/p)
    exponential = np.random.default_rng(1).exponential(size=20000)
    p = 0.01 / 360000
    assert threshold_for_rate(exponential, false_alarms_per_hour=0.01, samples_per_hour=360000) == \
        pytest.approx(np.log(1 / p), rel=0.15)
    # correlated values: a run over the threshold is one onset, so a stream of runs of 10 equal values gets the
    # threshold of a stream of its distinct values at a tenth of the rate per sample
    runs = np.repeat(values[:2000], 10)
    declustered = threshold_for_rate(runs, false_alarms_per_hour=0.01, samples_per_hour=360000)
    assert declustered == pytest.approx(
        threshold_for_rate(values[:2000], false_alarms_per_hour=0.01, samples_per_hour=36000), rel=0.1)
    assert declustered < 0.92 * threshold_for_rate(values[:2000], false_alarms_per_hour=0.01, samples_per_hour=360000)


def test_a_calibrated_configuration_saved_before_the_bias_and_velocity_filter_loads_without_them(robot, tmp_path):
    """Its thresholds were chosen without the drifting bias and the velocity low-pass: they stay off."""
    import json

    log = synthetic.contact_stream(robot, np.random.default_rng(3), n_moves=4, phase=None)
    detector = tw.make_detector("momentum_observer", robot)
    detector.calibrate(log)
    config = detector.config()
    del config["params"]["bias_time"], config["params"]["velocity_filter"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(config))
    loaded = tw.load_detector(path, robot)
    assert loaded.params["bias_time"] == 0.0 and loaded.params["velocity_filter"] == 0.0
    detector.save(path)
    assert tw.load_detector(path, robot).params["bias_time"] == 10.0


def test_the_joint_detectors_decisions_name_their_fields_right(baxter):
    """The joint-torque detectors build their Decision as a plain tuple in field order (the per-sample path):
    each field holds what its name says."""
    from torquewatch.detect.base import Decision

    assert Decision._fields == ("t", "collision", "score", "threshold", "evaluated", "link", "force", "fault",
                                "external_torque", "predicted_tau", "contact_point", "level", "cause", "payload")
    detector = tw.make_detector("momentum_observer", baxter)
    q = baxter.named_poses["neutral"]
    tau = baxter.gravity(q)
    detector.update(tw.Sample(t=0.0, q=q, qd=np.zeros(7), tau=tau))
    decision = detector.update(tw.Sample(t=0.01, q=q, qd=np.zeros(7), tau=tau))
    assert decision.t == 0.01 and decision.threshold == 1.0 and decision.evaluated and decision.fault is None
    assert decision.collision is False and decision.level == "none" and decision.link is None
    assert decision.external_torque.shape == decision.predicted_tau.shape == (7,)
    np.testing.assert_allclose(decision.predicted_tau - decision.external_torque, tau, atol=1e-9)
    assert decision.cause is None and decision.payload is None
    detector.set_payload(0.4)
    decision = detector.update(tw.Sample(t=0.02, q=q, qd=np.zeros(7), tau=tau))
    assert decision.payload is detector.payload and decision.payload.mass_kg == 0.4
