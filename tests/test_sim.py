"""The MuJoCo simulation: its physics against the model, Baxter-like control and sensors, contacts with ground
truth, determinism, logs, and the demo end to end."""

import json
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import torquewatch as tw
from torquewatch.io import read_log, write_log
from torquewatch.sim import ArmSimulator, HoldSpec, PushSpec, SimConfig, default_hold, random_targets, run_moves


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


def _settle(sim, seconds):
    samples = []
    for _ in range(int(round(seconds * sim.config.rate_hz))):
        samples.append(sim.advance())
    return samples


@pytest.mark.parametrize("name", ["baxter_left", "ur5"])
def test_mujoco_model_has_the_robots_dynamics(name):
    robot = tw.load_robot(name)
    sim = ArmSimulator(robot, SimConfig(model_error=0.0))
    rng = np.random.default_rng(3)
    q = robot.random_configuration(1, rng)[0]
    qd = rng.normal(size=robot.nq)
    sim.data.qpos[:] = q
    sim.data.qvel[:] = qd
    mujoco.mj_forward(sim.model, sim.data)
    mass = np.zeros((robot.nq, robot.nq))
    mujoco.mj_fullM(sim.model, sim.data, mass)
    np.testing.assert_allclose(mass, robot.mass_matrix(q), atol=1e-9)
    np.testing.assert_allclose(sim.data.qfrc_bias, robot.inverse_dynamics(q, qd, np.zeros(robot.nq)), atol=1e-9)
    np.testing.assert_allclose(sim.data.qfrc_passive, -sim.true_robot.damping * qd, atol=1e-12)


@pytest.mark.parametrize("name", ["baxter_left", "ur5"])
def test_gravity_compensation_holds_a_pose(name):
    robot = tw.load_robot(name)
    sim = ArmSimulator(robot, SimConfig(seed=1))
    start = sim.data.qpos.copy()
    samples = _settle(sim, 2.0)
    final = samples[-1][0].q
    assert np.max(np.abs(final - start)) < 1e-3


@pytest.mark.parametrize("name", ["baxter_left", "ur5"])
def test_the_compiled_feed_forward_holds_an_exact_arm_without_integral_action(name):
    """The servo's gravity (compiled, one configuration) against MuJoCo's physics: on an arm exactly as modelled,
    without integral action, the PD has nothing to correct, so the arm stays within 1e-6 rad of its pose (3 %
    model error moves it by about 1e-3 rad)."""
    robot = tw.load_robot(name)
    start = robot.random_configuration(1, np.random.default_rng(5), margin=0.3)[0]
    sim = ArmSimulator(robot, SimConfig(seed=5, model_error=0.0, spring_error=0.0, integral_gain=0.0,
                                        torque_noise=0.0, velocity_noise=0.0, encoder_resolution=0.0), start=start)
    _settle(sim, 2.0)
    assert np.max(np.abs(sim.data.qpos - start)) < 1e-6


def test_servo_compensates_gravity_with_the_nominal_model_only(robot):
    """Baxter's controller knows its URDF (and its spring model), not the arm: the feed-forward is the nominal
    gravity less the controller's spring, and without integral action an unmodelled payload makes the arm sag."""
    config = SimConfig(seed=3, payload_kg=2.0, model_error=0.05)
    sim = ArmSimulator(robot, config)
    q = robot.named_poses["neutral"] + 0.1
    expected = robot.gravity(q)
    expected[1] -= config.spring.torque(q[1])
    np.testing.assert_allclose(sim.feedforward_torque(q), expected, atol=1e-9)
    assert np.abs(sim.feedforward_torque(q) - (sim.true_robot.gravity(q) - sim.spring_torque(q))).max() > 5.0

    def sag(integral_gain):
        arm = ArmSimulator(robot, SimConfig(seed=3, payload_kg=2.0, model_error=0.05, integral_gain=integral_gain))
        start = arm.data.qpos.copy()
        final = _settle(arm, 3.0)[-1][0].q
        return np.abs(final - start).max()

    assert sag(0.0) > 0.03       # PD alone: the payload's torque over the servo stiffness
    assert sag(2.0) < 0.005      # integral action takes it up


def test_a_payload_carrying_arm_reaches_its_targets_without_saturating(robot):
    """With 2 kg at the hand every move settles within 0.02 rad of its target, and s1 (which its spring helps)
    is at its effort limit in at most 1 % of samples."""
    start = robot.named_poses["neutral"]
    targets = random_targets(robot, np.random.default_rng(12), 8, start=start)
    sim = ArmSimulator(robot, SimConfig(seed=12, payload_kg=2.0))
    run = run_moves(sim, targets, move_time=4.0)
    assert run.moves_completed == 8
    for k, t0 in enumerate(run.move_start_t):
        i = int(np.searchsorted(run.log.t, t0 + 3.95))
        assert np.abs(run.log.q[i] - targets[k]).max() < 0.02
    s1 = robot.joint_names.index("left_s1")
    assert np.mean(np.abs(run.log.tau[:, s1]) >= 0.99 * robot.effort_limit[s1]) <= 0.01
    # and without its spring, s1 would carry the whole load: the spring's share is large
    assert np.abs([sim.spring_torque(q)[s1] for q in run.log.q[::50]]).min() > 10.0


def test_at_rest_the_measured_torque_is_gravity_within_noise(robot):
    sim = ArmSimulator(robot, SimConfig(seed=2, model_error=0.05))
    _settle(sim, 2.0)  # the servo's integral action takes up the model error
    samples = [s for s, _ in _settle(sim, 3.0)]
    q = np.array([s.q for s in samples])
    tau = np.array([s.tau for s in samples])
    # the SEA effort: gravity less the parallel spring's share, plus the sensor's offset (and a slow drift)
    spring = np.array([sim.spring_torque(qk) for qk in q])
    error = tau - (sim.true_robot.gravity(q) - spring + sim.torque_offset)
    # at rest the joints' static (Coulomb) friction may carry up to its own size
    assert np.all(np.abs(error.mean(axis=0)) < 0.1 + sim.true_robot.friction)
    np.testing.assert_allclose(error.std(axis=0), 0.5, rtol=0.15)
    assert abs(spring[:, 1]).min() > 10.0 and not spring[:, [0, 2, 3, 4, 5, 6]].any()
    # the detector's nominal model differs from the simulated arm (model error)
    assert np.abs(tau.mean(axis=0) - robot.gravity(q[0])).max() > 0.2


def test_encoder_quantization_and_publication_rate(robot):
    sim = ArmSimulator(robot, SimConfig(rate_hz=1000.0, encoder_resolution=1e-3))
    samples = [s for s, _ in _settle(sim, 0.5)]
    assert len(samples) == 500
    np.testing.assert_allclose(np.diff([s.t for s in samples]), 1e-3, atol=1e-12)
    q = samples[-1].q
    np.testing.assert_allclose(q / 1e-3, np.round(q / 1e-3), atol=1e-9)
    with pytest.raises(tw.InputError, match="rate: 300.0 Hz must divide"):
        SimConfig(rate_hz=300.0)


def test_a_push_shows_up_as_jacobian_transpose_force(robot):
    sim = ArmSimulator(robot, SimConfig(seed=4, model_error=0.0, torque_noise=0.0, velocity_noise=0.0, spring=None,
                                        coulomb_fraction=0.0, torque_offset_std=0.0, torque_drift_std=0.0))
    _settle(sim, 0.5)
    link = 4
    point = np.array([0.0, 0.04, 0.15])
    force = np.array([10.0, -15.0, 20.0])
    sim.push(link, point, force, duration=4.0)
    readings = _settle(sim, 3.5)  # the servo's integral action has brought the arm back
    sample, truth = readings[-1]
    assert truth.contact and truth.link == link
    np.testing.assert_allclose(truth.force, force)
    # quasi-static: the servo balances gravity and the push, τ = g(q) − Jᵀ F
    jacobian = robot.point_jacobian(sample.q, robot.link_names[link], point)
    np.testing.assert_allclose(sample.tau, robot.gravity(sample.q) - jacobian.T @ force, atol=0.05)
    # and it ends: no contact once the pulse is over
    later = _settle(sim, 0.6)
    assert not later[-1][1].contact


def test_the_hold_stops_the_arm(robot):
    start = robot.named_poses["neutral"]
    targets = random_targets(robot, np.random.default_rng(8), 3, start=start)
    spec = default_hold(robot)

    def held_point_travel(hold):
        sim = ArmSimulator(robot, SimConfig(seed=8))
        run = run_moves(sim, targets, hold=hold)
        index = np.flatnonzero(run.log.t >= 5.0 - 0.5)  # from the hold on
        points = []
        for i in index:
            rotation, origin = sim.true_robot.link_pose(run.log.q[i], robot.link_names[spec.link])
            points.append(origin + rotation @ spec.point)
        return np.linalg.norm(np.array(points) - points[0], axis=1).max(), run

    free_travel, _ = held_point_travel(None)
    held_travel, run = held_point_travel(HoldSpec(spec.link, spec.point, after_move=1))
    assert free_travel > 0.15
    assert held_travel < 0.05
    assert run.moves_completed == 1  # the held arm does not reach the later targets
    # ground truth: contact from the first instant the grip's force exceeds 1 N, then throughout
    onset = int(np.argmax(run.log.contact))
    assert 4.95 <= run.log.t[onset] < 5.5 and run.log.contact[onset:].all()
    assert np.linalg.norm(run.log.force[onset]) > 1.0 and np.linalg.norm(run.log.force[onset - 1]) <= 1.0
    assert run.log.link[run.log.contact][0] == spec.link


def test_obstacle_is_a_real_contact_with_ground_truth(robot, tmp_path):
    from torquewatch.sim import simulate_scenario

    run = simulate_scenario(robot, "obstacle", duration=10.0, config=SimConfig(seed=0))
    assert run.log.contact.any() and not run.log.contact[:50].any()
    touching = np.flatnonzero(run.log.contact)
    assert np.linalg.norm(run.log.force[touching], axis=1).max() > 5.0
    # the momentum observer sees the same force the physics engine reports (direction)
    detector = tw.make_detector("momentum_observer", robot)
    decisions = detector.run(run.log)
    agreeing = [float(d.force @ run.log.force[i]) / (np.linalg.norm(d.force) * np.linalg.norm(run.log.force[i]))
                for i, d in enumerate(decisions) if d.collision and run.log.contact[i]
                and np.linalg.norm(run.log.force[i]) > 10.0]
    assert agreeing and np.median(agreeing) > 0.9


def test_same_seed_same_log(robot):
    def log(seed):
        sim = ArmSimulator(robot, SimConfig(seed=seed))
        targets = random_targets(robot, np.random.default_rng(seed), 2, start=robot.named_poses["neutral"])
        return run_moves(sim, targets, pushes=(PushSpec(5, np.array([0.05, 0, 0.02]), np.array([0, 0, -20.0]),
                                                        2.0, 0.3),)).log

    first, second, other = log(3), log(3), log(4)
    for name in ("t", "q", "qd", "tau", "q_cmd", "contact", "link", "force"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert not np.array_equal(first.tau, other.tau)


def test_log_roundtrip_and_bad_files(robot, tmp_path):
    sim = ArmSimulator(robot, SimConfig(seed=5))
    run = run_moves(sim, random_targets(robot, np.random.default_rng(5), 1, start=robot.named_poses["neutral"]),
                    move_time=2.0)
    path = write_log(tmp_path / "run.npz", run.log, meta={"scenario": "free"})
    log, meta = read_log(path)
    assert meta == {"scenario": "free"} and log.joint_names == robot.joint_names
    for name in ("t", "q", "qd", "tau", "q_cmd", "contact", "link", "force", "point"):
        np.testing.assert_array_equal(getattr(log, name), getattr(run.log, name))
    with pytest.raises(tw.InputError, match="log: no such file"):
        read_log(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(tw.InputError, match="not a readable .npz log"):
        read_log(tmp_path / "junk.npz")
    np.savez(tmp_path / "partial.npz", t=np.arange(3.0), q=np.zeros((3, 7)))
    with pytest.raises(tw.InputError, match="has no array 'tau'"):
        read_log(tmp_path / "partial.npz")
    np.savez(tmp_path / "backwards.npz", t=np.array([0.0, 0.2, 0.1]), q=np.zeros((3, 7)), tau=np.zeros((3, 7)))
    with pytest.raises(tw.InputError, match="t does not increase at sample 2"):
        read_log(tmp_path / "backwards.npz")


# -- the main job --------------------------------------------------------------------------------------------
SUMMARY_KEYS = {"name", "moves_commanded", "moves_completed", "collision_detected", "detected_during_move", "halted",
                "contact_onset_t", "detection_t", "true_force_n", "estimated_force_n", "true_link", "estimated_link",
                "reaction", "force_after_alarm_n", "estimate_after_100ms"}


@pytest.mark.parametrize("detector,seed,payload", [("momentum_observer", 0, 0.0), ("seed_pf", 0, 0.0),
                                                   ("momentum_observer", 1, 2.0), ("residual", 2, 2.0),
                                                   ("seed_pf", 3, 2.0)])
def test_demo_end_to_end(detector, seed, payload, tmp_path):
    from torquewatch.evaluate.demo import expected_outcome, run_demo

    result = run_demo(detector=detector, seed=seed, payload_kg=payload, out=tmp_path, render=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == result.summary
    assert set(summary) == {"detector", "seed", "payload_kg", "model_error", "reaction", "runs"}
    assert summary["detector"] == detector and summary["payload_kg"] == payload
    runs = {r["name"]: r for r in summary["runs"]}
    assert list(runs) == ["free", "hold_after_move_3"]
    assert all(set(r) == SUMMARY_KEYS for r in runs.values())
    free, hold = runs["free"], runs["hold_after_move_3"]
    assert free == {"name": "free", "moves_commanded": 10, "moves_completed": 10, "collision_detected": False,
                    "detected_during_move": None, "halted": False, "contact_onset_t": None, "detection_t": None,
                    "true_force_n": None, "estimated_force_n": None, "true_link": None, "estimated_link": None,
                    "reaction": "halt", "force_after_alarm_n": {"alarm": None, "0.5": None, "2.0": None},
                    "estimate_after_100ms": {"t": None, "estimated_link": None, "estimated_force_n": None,
                                             "true_link": None, "true_force_n": None}}
    assert hold["collision_detected"] and hold["detected_during_move"] == 4 and hold["halted"]
    assert hold["moves_completed"] == 3 and hold["contact_onset_t"] < hold["detection_t"]
    # the contact starts when the grip's force first exceeds 1 N, once move 4 pulls against it
    assert 13.0 - 0.05 <= hold["contact_onset_t"] < 14.0
    assert hold["true_force_n"] > 1.0 and hold["true_link"] == "left_upper_forearm"
    after = hold["force_after_alarm_n"]
    assert after["alarm"] == pytest.approx(hold["true_force_n"]) and after["2.0"] is not None
    assert hold["estimated_force_n"] > 0.0 and hold["estimated_link"] in tw.load_robot("baxter_left").link_names
    # the estimate a reaction acts on: the last one within 100 ms of the alarm, beside the truth then
    later = hold["estimate_after_100ms"]
    assert later["t"] == pytest.approx(hold["detection_t"] + 0.1)
    assert later["estimated_link"] in tw.load_robot("baxter_left").link_names and later["estimated_force_n"] > 0.0
    settled = [d for d in result.runs["hold_after_move_3"].decisions
               if hold["detection_t"] < d.t <= hold["detection_t"] + 0.1 + 1e-9 and d.force is not None]
    if settled:
        assert later["estimated_link"] == settled[-1].link
        assert later["estimated_force_n"] == pytest.approx(float(np.linalg.norm(settled[-1].force)))
    truth = result.runs["hold_after_move_3"].log
    index = int(np.searchsorted(truth.t, later["t"] - 1e-9))
    assert later["true_force_n"] == pytest.approx(float(np.linalg.norm(truth.force[index])))
    assert expected_outcome(summary) == []
    # halting means commanding the measured position: the command stops at the arm
    run = result.runs["hold_after_move_3"]
    after = run.log.t > hold["detection_t"] + 0.05
    np.testing.assert_allclose(run.log.q_cmd[after][-1], run.log.q[run.log.t >= hold["detection_t"]][0], atol=1e-9)
    for name in ("scores.png", "torques_hold_after_move_3.png", "torques_free.png", "detector.json", "free.npz",
                 "hold_after_move_3.npz"):
        assert (tmp_path / name).stat().st_size > 0
    assert result.calibration is not None and result.calibration.samples > 1000


def test_demo_renders_the_alarm(tmp_path):
    pytest.importorskip("OpenGL.EGL", reason="no EGL (install libegl1 libgl1-mesa-dri: scripts/install-system-deps.sh)")
    from torquewatch.evaluate.demo import run_demo

    run_demo(detector="residual", out=tmp_path)
    image = tmp_path / "alarm.png"
    assert image.exists() and image.stat().st_size > 10_000


def test_cli_demo_and_simulate(tmp_path):
    env = {**os.environ, "COLUMNS": "120"}
    result = subprocess.run([sys.executable, "-m", "torquewatch", "demo", "--out", str(tmp_path / "demo"), "--json",
                             "--detector", "residual", "--seed", "1"], capture_output=True, text=True, env=env,
                            timeout=600)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["detector"] == "residual"
    assert "calibrating residual" in result.stderr
    # the same summary as the table prints it at 80 columns: whole names, no cell cut
    import io

    from rich.console import Console

    import torquewatch.cli as cli

    buffer = io.StringIO()
    saved, cli.out_console = cli.out_console, Console(file=buffer, width=80)
    try:
        cli._print_demo(summary, "residual", 1)
    finally:
        cli.out_console = saved
    text = buffer.getvalue()
    assert "…" not in text and "hold after 3" in text and "upper_forearm" in text, text
    result = subprocess.run([sys.executable, "-m", "torquewatch", "simulate", "--scenario", "push", "--duration", "8",
                             "--out", str(tmp_path / "push.npz"), "--json"], capture_output=True, text=True, env=env,
                            timeout=600)
    assert result.returncode == 0, result.stderr
    log, meta = read_log(tmp_path / "push.npz")
    assert meta["scenario"] == "push" and log.contact.any() and abs(log.duration - 8.0) < 0.5
    bad = subprocess.run([sys.executable, "-m", "torquewatch", "simulate", "--scenario", "tornado", "--out",
                          str(tmp_path / "x.npz")], capture_output=True, text=True, env=env, timeout=600)
    assert bad.returncode == 1 and "scenario: expected one of free, hold, push, obstacle" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "torquewatch", "demo", "--detector", "nope", "--out",
                          str(tmp_path / "d")], capture_output=True, text=True, env=env, timeout=600)
    assert bad.returncode == 1 and "unknown detector 'nope'" in bad.stderr


def test_cli_calibrate_then_replay(tmp_path):
    """simulate (an arm with a 0.5 kg unmodelled payload) -> calibrate -> replay: pushes found, nothing else."""
    from torquewatch.evaluate.metrics import contact_intervals

    def cli(*args):
        result = subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                                timeout=600)
        assert result.returncode == 0, result.stderr
        return result

    cli("simulate", "--scenario", "free", "--duration", "60", "--payload", "0.5", "--out", str(tmp_path / "cal.npz"))
    cli("simulate", "--scenario", "push", "--duration", "20", "--seed", "2", "--payload", "0.5",
        "--out", str(tmp_path / "push.npz"))
    calibration = json.loads(cli("calibrate", str(tmp_path / "cal.npz"), "--out", str(tmp_path / "det.json"),
                                 "--json").stdout)
    assert calibration["false_alarms_per_hour"] == 0.1 and calibration["contact_alarms_per_hour"] == 10.0
    loose = json.loads(cli("calibrate", str(tmp_path / "cal.npz"), "--out", str(tmp_path / "loose.json"),
                           "--false-alarms-per-hour", "20", "--json").stdout)  # the contact level follows
    assert loose["contact_alarms_per_hour"] == 20.0
    assert calibration["rms_before_nm"][1] > 1.0 and max(calibration["rms_after_nm"]) < 0.6
    result = json.loads(cli("replay", str(tmp_path / "push.npz"), "--config", str(tmp_path / "det.json"),
                            "--json").stdout)
    assert set(result) == {"detector", "samples", "duration_s", "first_detection_stamp", "detections", "contacts",
                           "announcements", "payload_estimates"}
    assert result["detector"] == "momentum_observer" and result["samples"] == 2000
    # every alarm lies in a contact-level episode that reached the collision level (one may hold several)
    reached = [c for c in result["contacts"] if c["reached_collision"]]
    assert 0 < len(reached) <= len(result["detections"])
    for detection in result["detections"]:
        assert any(c["stamp"] <= detection["stamp"] <= c["stamp"] + c["duration_s"] + 1e-9 for c in reached)
    log, _ = read_log(tmp_path / "push.npz")
    pushes = [(log.t[a], log.t[b - 1]) for a, b in contact_intervals(log.contact)]
    found = [d for d in result["detections"] if any(a <= d["stamp"] <= b + 0.3 for a, b in pushes)]
    assert len(found) == len(result["detections"])  # no false alarm
    assert len(found) >= 0.8 * len(pushes)
    assert result["first_detection_stamp"] == result["detections"][0]["stamp"]
    assert set(result["detections"][0]) == {"stamp", "t", "link", "force", "score", "cause", "payload_kg", "diagnosis"}
    assert all(d["cause"] == "contact" for d in result["detections"])  # pushes, no load announced or found
    # on another collision-free log of the same arm: the payload alone raises alarms without calibration
    cli("simulate", "--scenario", "free", "--duration", "30", "--seed", "9", "--payload", "0.5",
        "--out", str(tmp_path / "free.npz"))
    assert json.loads(cli("replay", str(tmp_path / "free.npz"), "--json").stdout)["detections"]
    calibrated = json.loads(cli("replay", str(tmp_path / "free.npz"), "--config", str(tmp_path / "det.json"),
                                "--json").stdout)
    assert calibrated["detections"] == [] and calibrated["first_detection_stamp"] is None


def test_replay_matches_joints_by_name(tmp_path, robot):
    from torquewatch.io import match_joints

    sim = ArmSimulator(robot, SimConfig(seed=6))
    run = run_moves(sim, random_targets(robot, np.random.default_rng(6), 1, start=robot.named_poses["neutral"]),
                    move_time=2.0)
    order = [6, 0, 5, 1, 4, 2, 3]
    shuffled = tw.SampleLog(t=run.log.t, q=run.log.q[:, order], tau=run.log.tau[:, order], qd=run.log.qd[:, order],
                            joint_names=tuple(robot.joint_names[i] for i in order))
    matched = match_joints(shuffled, robot.joint_names)
    np.testing.assert_array_equal(matched.q, run.log.q)
    np.testing.assert_array_equal(matched.tau, run.log.tau)
    partial = tw.SampleLog(t=run.log.t, q=run.log.q[:, :6], tau=run.log.tau[:, :6],
                           joint_names=robot.joint_names[:6])
    with pytest.raises(tw.InputError, match="joint_names: the log lacks left_w2"):
        match_joints(partial, robot.joint_names)
    bad = subprocess.run([sys.executable, "-m", "torquewatch", "replay", str(tmp_path / "none.npz")],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1 and "log: no such file" in bad.stderr


def test_a_new_command_mid_move_is_smooth_and_reaches_its_target(robot):
    sim = ArmSimulator(robot, SimConfig(seed=7, model_error=0.0))
    start = sim.setpoint
    sim.command(start + 0.3)
    for _ in range(600):  # 0.6 s into the move: the setpoint is moving
        sim.step()
    before = sim.setpoint
    second = start - 0.2
    sim.command(second)
    sim.step()
    assert np.max(np.abs(sim.setpoint - before)) < 2e-3  # continues from where it was, no jump
    while sim.moving:
        sim.step()
    np.testing.assert_allclose(sim.setpoint, second, atol=1e-12)


def _servo_script(sim, advance, obstacle_target=None):
    """Every path of the servo and its forces, one after the other: a planned move, a push, a hold, a mid-move
    command, release, tracking, torque mode, a disabled arm, a halt, an arm moved by hand (qpos set between
    samples), and with an obstacle a move into it."""
    samples = []

    def run(n):
        samples.extend(advance() for _ in range(n))

    rng = np.random.default_rng(0)
    nq = sim.robot.nq
    start = sim.setpoint
    if obstacle_target is not None:  # into the box and back
        rate = int(sim.config.rate_hz)
        sim.command(obstacle_target)
        run(3 * rate)
        sim.command(start)
        run(rate)
    sim.command(start + 0.3 * rng.uniform(-1, 1, nq))
    run(50)
    sim.push(nq - 4, np.array([0.05, 0.0, 0.0]), np.array([0.0, 20.0, 5.0]), 0.123)  # ends between samples
    run(30)
    sim.start_hold(nq - 3, np.array([0.1, 0.0, 0.0]))
    run(40)
    sim.command(start)
    run(60)
    sim.release()
    run(10)
    sim.start_hold(nq - 2, np.array([0.05, 0.0, 0.0]), max_force=30.0)  # a weak hand: saturates
    sim.command(start - 0.2)
    run(40)
    sim.release()
    sim.push(nq - 1, np.array([0.02, 0.0, 0.0]), np.array([0.6, 0.0, 0.0]), 0.1)  # below CONTACT_ON_N: not touching
    run(15)
    sim.track(start + 0.2)
    run(40)
    sim.torque_mode(np.full(nq, 0.3))
    run(30)
    sim.disable()
    run(20)
    sim.halt()
    run(20)
    sim.data.qpos[:] += 0.01  # moved between samples: the loop must start from this state
    sim.data.qvel[:] = 0.05
    run(20)
    sim.data.qvel[:] = -0.05  # only the velocity
    run(20)
    return samples


@pytest.mark.parametrize("name, config, obstacle", [
    ("baxter_left", dict(seed=3, payload_kg=0.5), False),
    ("baxter_left", dict(seed=4, rate_hz=1000.0, encoder_resolution=0.0), True),
    ("ur5", dict(seed=5, torque_drift_std=0.0), False),
])
def test_the_compiled_servo_gives_the_python_servos_samples(name, config, obstacle):
    """The compiled servo loop against the Python servo and sensors it replaced (tests/servo_reference.py),
    sample for sample on a fixed seed: every mode, push, hold, obstacle contact, with and without the spring,
    the drift and the encoder, at 100 Hz and 1 kHz."""
    from servo_reference import PythonServo
    from torquewatch.sim.scenarios import _obstacle_in_path

    robot = tw.load_robot(name)
    cfg = SimConfig(**config)
    obstacles, target = (), None
    if obstacle:
        start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
        target = random_targets(robot, np.random.default_rng(1), 1, start=start)[0]
        box, _ = _obstacle_in_path(robot, start, target[None, :])
        obstacles = (box,)
    compiled = ArmSimulator(robot, cfg, obstacles=obstacles)
    reference_sim = ArmSimulator(robot, cfg, obstacles=obstacles)
    reference = PythonServo(reference_sim)
    ours = _servo_script(compiled, compiled.advance, target)
    theirs = _servo_script(reference_sim, reference.advance, target)
    assert len(ours) == len(theirs) > 300
    contacts = 0
    for (sample, truth), (expected, expected_truth) in zip(ours, theirs):
        assert sample.t == expected.t
        for field in ("q", "qd", "tau", "q_cmd"):
            np.testing.assert_allclose(getattr(sample, field), getattr(expected, field), rtol=0, atol=1e-9,
                                       err_msg=f"{field} at t = {sample.t}")
        assert (truth.contact, truth.link) == (expected_truth.contact, expected_truth.link), sample.t
        np.testing.assert_allclose(truth.force, expected_truth.force, rtol=0, atol=1e-9)
        np.testing.assert_allclose(truth.point, expected_truth.point, rtol=0, atol=1e-9)
        contacts += truth.contact
    assert contacts > 50
    if obstacle:  # the arm pressed on the box (MuJoCo's contacts, not only the scripted forces)
        assert sum(truth.contact for _, truth in ours[:int(3 * cfg.rate_hz)]) > 1000
    np.testing.assert_allclose(compiled.data.qpos, reference_sim.data.qpos, rtol=0, atol=1e-9)


def test_the_compiled_loop_suspends_mujocos_timer_and_gives_it_back(robot):
    """MuJoCo's profiler timer (the Python bindings install a clock with every MjData) is off while the compiled
    servo steps (its steps are counted without durations) and on again after it, for MuJoCo called directly."""
    sim = ArmSimulator(robot, SimConfig(seed=0))
    step = sim.data.timer[int(mujoco.mjtTimer.mjTIMER_STEP)]
    sim.command(random_targets(robot, np.random.default_rng(0), 1, start=sim.data.qpos[:robot.nq].copy())[0])
    counted, timed = int(step.number), float(step.duration)
    sim.run_steps(200)
    assert int(step.number) == counted + 200  # the steps ran through MuJoCo's mj_step, unmeasured
    assert float(step.duration) == timed
    for _ in range(20):
        mujoco.mj_step(sim.model, sim.data)
    assert int(step.number) == counted + 220 and float(step.duration) > timed


def test_loops_on_two_threads_give_mujocos_timer_back_once_both_are_done(robot):
    """Two servo loops overlapping on two threads (the GIL is released while they step): the timer comes back
    after the last one, not when the first one ends (nor lost when their suspensions interleave)."""
    import threading

    sims = [ArmSimulator(robot, SimConfig(seed=seed)) for seed in (1, 2)]
    for sim in sims:
        sim.command(random_targets(robot, np.random.default_rng(0), 1, start=sim.data.qpos[:robot.nq].copy())[0])

    def run(sim):
        for _ in range(200):
            sim.run_steps(50)

    threads = [threading.Thread(target=run, args=(sim,)) for sim in sims]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    step = sims[0].data.timer[int(mujoco.mjtTimer.mjTIMER_STEP)]
    timed = float(step.duration)
    for _ in range(20):
        mujoco.mj_step(sims[0].model, sims[0].data)
    assert float(step.duration) > timed


def test_a_timer_installed_while_the_loop_runs_is_kept(robot):
    """A profiler callback that the user installs while a servo loop steps on another thread is the one MuJoCo calls
    afterwards: the loop's end does not put back the one it suspended."""
    import threading
    import time

    sim = ArmSimulator(robot, SimConfig(seed=3))
    sim.command(random_targets(robot, np.random.default_rng(0), 1, start=sim.data.qpos[:robot.nq].copy())[0])
    calls = []

    def user_timer() -> float:
        calls.append(1)
        return time.perf_counter()

    worker = threading.Thread(target=sim.run_steps, args=(40_000,))
    try:
        worker.start()
        time.sleep(0.02)  # the loop is stepping (about 0.2 s of work; then slower: the callback takes the GIL)
        mujoco.set_mjcb_time(user_timer)
        worker.join()
        before = len(calls)  # it was called by the rest of the loop's steps too
        mujoco.mj_step(sim.model, sim.data)
        assert len(calls) > before  # the user's callback, not the bindings' clock the loop had suspended
    finally:
        worker.join()
        mujoco.set_mjcb_time(None)


def test_a_loop_that_steps_refuses_other_threads_calls_on_it(robot):
    """The compiled loop steps without the GIL on the arrays it was configured with and on the simulator's MjData:
    another thread's run, configure or sensors call on the same loop meanwhile raises instead of racing it, and
    the loop takes calls again once it is done."""
    import threading
    import time

    sim = ArmSimulator(robot, SimConfig(seed=3))
    sim.run_steps(1)  # configured
    setpoints, torque_command, table = sim._servo_inputs
    worker = threading.Thread(target=sim.run_steps, args=(200_000,))  # about a second of stepping
    started = float(sim.data.time)
    worker.start()
    try:
        while float(sim.data.time) == started:  # until the loop steps (mj_step advances the time)
            time.sleep(0.001)
        with pytest.raises(RuntimeError, match=r"run\(\): this servo loop is running on another thread"):
            sim.run_steps(10)
        with pytest.raises(RuntimeError, match=r"configure\(\): this servo loop is running"):
            sim._servo.configure(setpoints, torque_command, sim._integral, *table)
        with pytest.raises(RuntimeError, match=r"sensors\(\): this servo loop is running"):
            sim._servo.sensors(0.0, np.zeros(robot.nq), np.zeros(robot.nq), 0.0, 0.0, False, np.zeros(robot.nq),
                               np.zeros(robot.nq), np.zeros(robot.nq))
    finally:
        worker.join()
    sim.run_steps(10)
