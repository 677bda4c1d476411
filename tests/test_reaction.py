"""What follows an alarm: the reactions (halt, retract, comply) as commands, in the monitor and on the simulated
arm, judged by the true force they leave on what was hit; the servo's modes; the contact level below the
collision level."""

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.monitor import Monitor
from torquewatch.reaction import PathHistory, Reaction
from torquewatch.sim import ArmSimulator, SimConfig

from scripted_detector import ScriptedDetector


def _path(nq=7, rate=100.0, seconds=1.0, speed=0.5):
    """A straight path at ``speed`` rad/s on every joint, sampled at ``rate`` Hz: q(t) = speed * t."""
    history = PathHistory(0.35)
    for t in np.arange(0.0, seconds + 1e-9, 1.0 / rate):
        history.add(t, np.full(nq, speed * t))
    return history


def test_each_reaction_commands_what_it_specifies():
    history = _path()
    t_alarm, q_alarm = 1.0, np.full(7, 0.5)
    halt = Reaction("halt").begin(t_alarm, q_alarm, history)
    for t in (1.0, 1.2, 5.0):
        command = halt.command(t, np.zeros(7))
        assert command.mode == "position"
        np.testing.assert_array_equal(command.values, q_alarm)
    retract = Reaction("retract", retract_s=0.3).begin(t_alarm, q_alarm, history)
    np.testing.assert_allclose(retract.retract_target, np.full(7, 0.5 * 0.7))  # where it was 0.3 s before
    for since, back in ((0.0, 0.0), (0.1, 0.1), (0.25, 0.25), (0.3, 0.3), (2.0, 0.3)):  # the path in reverse
        command = retract.command(t_alarm + since, q_alarm)
        assert command.mode == "position"
        np.testing.assert_allclose(command.values, np.full(7, 0.5 * (t_alarm - back)), atol=1e-12)
    comply = Reaction("comply").begin(t_alarm, q_alarm, history)
    for t in (1.0, 3.0, 100.0):
        command = comply.command(t, np.ones(7))
        assert command.mode == "torque" and not command.values.any()
    assert comply.complying and comply.expected_position(2.0) is None
    timed = Reaction("comply", comply_s=0.5).begin(t_alarm, q_alarm, history)
    assert timed.command(1.2, np.ones(7)).mode == "torque"
    after = timed.command(1.6, np.full(7, 0.7))  # then it holds where the arm was pushed to
    assert after.mode == "position"
    np.testing.assert_array_equal(after.values, np.full(7, 0.7))
    np.testing.assert_array_equal(timed.command(9.0, np.zeros(7)).values, np.full(7, 0.7))


def test_reaction_options_are_checked():
    for bad in ({"kind": "stop"}, {"kind": "retract", "retract_s": 0.0}, {"kind": "comply", "comply_s": -1.0},
                {"kind": "retract", "retract_s": float("nan")}):
        with pytest.raises(tw.InputError):
            Reaction(**bad)


def test_the_path_history_is_bounded():
    history = PathHistory(0.3)
    for t in np.arange(0.0, 600.0, 0.001):  # 10 minutes at 1 kHz
        history.add(t, np.zeros(7))
    assert len(history) <= 302


@pytest.mark.parametrize("kind", ["halt", "retract", "comply"])
def test_the_monitor_sends_the_reaction_at_every_sample_until_reset(baxter, kind):
    monitor = Monitor(ScriptedDetector(baxter), reaction=Reaction(kind))
    steps = []
    for k in range(200):
        t = 0.01 * k
        steps.append(monitor.step(tw.Sample(t=t, q=np.full(7, 0.1 * t), qd=np.zeros(7), tau=np.zeros(7))))
    alarm = next(i for i, s in enumerate(steps) if s.new_alarm)
    assert alarm == 100 and sum(s.new_alarm for s in steps) == 1
    assert all(s.command is None for s in steps[:alarm])
    assert all(s.command is not None for s in steps[alarm:])  # re-sent at every sample, not once
    assert sum(s.contact_onset for s in steps) == 1 and steps[50].contact_onset and steps[50].decision.level == "contact"
    if kind == "halt":
        np.testing.assert_allclose(steps[-1].command.values, np.full(7, 0.1))
    elif kind == "retract":
        np.testing.assert_allclose(steps[-1].command.values, np.full(7, 0.1 * 0.7), atol=1e-12)
    else:
        assert steps[-1].command.mode == "torque"
    monitor.reset()
    later = monitor.step(tw.Sample(t=0.0, q=np.zeros(7), qd=np.zeros(7), tau=np.zeros(7)))
    assert later.command is None and monitor.alarm is None
    assert Monitor(ScriptedDetector(baxter), halt=False).step(
        tw.Sample(t=2.0, q=np.zeros(7), qd=np.zeros(7), tau=np.zeros(7))).command is None


# -- the simulated servo's modes --------------------------------------------------------------------------------
def test_position_targets_are_tracked_at_baxters_speed_limit_and_the_last_one_wins(baxter):
    sim = ArmSimulator(baxter, SimConfig(seed=3))
    start = sim.data.qpos.copy()
    target = start + np.array([0.3, -0.2, 0.2, 0.3, -0.4, 0.3, 0.5])
    sim.track(target)
    setpoints = []
    for _ in range(30):
        sim.advance()
        setpoints.append(sim.setpoint)
    speed = np.max(np.abs(np.diff(setpoints, axis=0)), axis=0) / 0.01
    limit = 0.3 * baxter.velocity_limit
    assert np.all(speed <= limit * (1 + 1e-9)) and np.all(speed >= 0.9 * limit)  # every joint at its limit
    other = start - 0.1
    sim.track(other)  # a new command mid-move: from where the setpoint is, towards the new one
    for _ in range(200):
        sim.advance()
    np.testing.assert_allclose(sim.setpoint, other, atol=1e-12)
    np.testing.assert_allclose(sim.data.qpos, other, atol=0.01)


def test_torque_mode_floats_the_arm_and_a_push_moves_it_away(baxter):
    exact = SimConfig(seed=4, model_error=0.0, spring_error=0.0, coulomb_fraction=0.0)
    link = 4
    point = np.array([0.0, 0.0, 0.1])

    def pushed(mode):
        sim = ArmSimulator(baxter, exact)
        for _ in range(20):
            sim.advance()
        q0 = sim.data.qpos.copy()
        if mode == "torque":
            sim.torque_mode(np.zeros(7))
        sim.push(link, point, np.array([0.0, 20.0, 0.0]), 0.3)
        for _ in range(30):
            sim.advance()
        return float(np.max(np.abs(sim.data.qpos - q0)))

    stiff, floating = pushed("position"), pushed("torque")
    assert floating > 5 * stiff and floating > 0.05
    # zero-g with the exact model: the unpushed arm stays where it is (gravity compensated, no servo)
    sim = ArmSimulator(baxter, exact)
    q0 = sim.data.qpos.copy()
    sim.torque_mode(np.zeros(7))
    for _ in range(100):
        sim.advance()
    assert np.max(np.abs(sim.data.qpos - q0)) < 0.01
    # the commanded torque acts on top of the compensation, in its sign
    sim.torque_mode(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5]))
    for _ in range(20):
        sim.advance()
    assert sim.data.qpos[6] - q0[6] > 0.05
    # back to position mode: it holds where it is told
    sim.halt(q0)
    for _ in range(150):
        sim.advance()
    np.testing.assert_allclose(sim.data.qpos, q0, atol=0.01)
    with pytest.raises(tw.InputError, match="torque"):
        sim.torque_mode(np.full(7, np.nan))


def test_a_disabled_arm_falls(baxter):
    sim = ArmSimulator(baxter, SimConfig(seed=5))
    q0 = sim.data.qpos.copy()
    sim.disable()
    for _ in range(50):
        sim.advance()
    assert sim.mode == "disabled" and np.max(np.abs(sim.data.qpos - q0)) > 0.1


# -- the outcome: the force left on what was hit --------------------------------------------------------------
def _after(summary):
    hold = next(r for r in summary["runs"] if r["name"] == "hold_after_move_3")
    assert hold["collision_detected"] and hold["detected_during_move"] == 4
    return hold["force_after_alarm_n"]


@pytest.mark.parametrize("detector,seed,comply_at_2s_n", [("momentum_observer", 0, None), ("residual", 2, 2.5)])
def test_retract_and_comply_let_go_of_the_hand_and_halt_does_not(detector, seed, comply_at_2s_n):
    """The hold is caught during move 4; retract and comply leave at most max(2 N, 20 %) of the force at the alarm
    at +0.5 s and max(1 N, 10 %) at +2 s; halt keeps pressing (the baseline: the test fails for it). Comply's
    quasi-static force is what the calibrated model's static error presses with: on seed 2 (residual) about 2 N,
    bounded by ``comply_at_2s_n``."""
    from torquewatch.evaluate.demo import expected_outcome, run_demo

    forces = {}
    for kind in ("halt", "retract", "comply"):
        summary = run_demo(detector=detector, seed=seed, reaction=kind, render=False).summary
        assert expected_outcome(summary) == [] and summary["reaction"] == kind
        forces[kind] = _after(summary)
    for kind in ("retract", "comply"):
        f = forces[kind]
        assert f["alarm"] == pytest.approx(forces["halt"]["alarm"])  # the same run up to the alarm
        assert f["0.5"] <= max(2.0, 0.2 * f["alarm"]), (kind, f)
        bound = comply_at_2s_n if (kind == "comply" and comply_at_2s_n) else max(1.0, 0.1 * f["alarm"])
        assert f["2.0"] <= bound, (kind, f)
    halt = forces["halt"]
    assert halt["2.0"] > max(1.0, 0.1 * halt["alarm"]) and halt["2.0"] > 3 * max(forces["retract"]["2.0"], 0.5)


# -- two levels ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def level_logs(baxter):
    from torquewatch.sim import simulate_scenario

    config = SimConfig(seed=7, arm_seed=7)
    calibration = simulate_scenario(baxter, "free", duration=60.0, config=config).log
    free = simulate_scenario(baxter, "free", duration=60.0, config=SimConfig(seed=8, arm_seed=7)).log
    pushes = simulate_scenario(baxter, "sweep", duration=60.0, config=SimConfig(seed=9, arm_seed=7),
                               push_magnitude=(3.0, 40.0)).log
    return calibration, free, pushes


@pytest.mark.parametrize("kind", ["momentum_observer", "residual", "dynamics_pf", "seed_pf"])
def test_the_contact_level_comes_first_finds_more_and_stays_rare_without_contact(baxter, level_logs, kind):
    from torquewatch.evaluate.metrics import episodes

    calibration, free, pushes = level_logs
    detector = tw.make_detector(kind, baxter)
    result = detector.calibrate(calibration, false_alarms_per_hour=0.1, contact_alarms_per_hour=10.0)
    assert result.contact_alarms_per_hour == 10.0
    free_levels = [d.level for d in detector.run(free)]
    assert np.mean([level != "none" for level in free_levels]) <= 0.01
    decisions = detector.run(pushes)
    assert all((d.level == "collision") == d.collision for d in decisions)
    contact = np.array([d.level != "none" for d in decisions])
    collision = np.array([d.collision for d in decisions])
    found_contact = found_collision = 0
    for a, b in episodes(pushes):
        end = min(len(pushes), b + 30)
        hits_collision = np.flatnonzero(collision[a:end])
        hits_contact = np.flatnonzero(contact[a:end])
        found_collision += hits_collision.size > 0
        found_contact += hits_contact.size > 0
        if hits_collision.size:
            assert hits_contact.size and hits_contact[0] <= hits_collision[0]
    assert found_contact >= found_collision
    assert found_collision > 0 or kind == "seed_pf"  # seed_pf judges the arm at rest only
    # saved and loaded with the rest of the configuration
    path_thresholds = detector.config()["calibration"]["thresholds"]
    assert any(key.startswith("contact_") for key in path_thresholds)


def test_calibration_rates_are_checked(baxter, level_logs):
    detector = tw.make_detector("residual", baxter)
    with pytest.raises(tw.InputError, match="contact_alarms_per_hour"):
        detector.calibrate(level_logs[0], false_alarms_per_hour=1.0, contact_alarms_per_hour=0.5)
    with pytest.raises(tw.InputError, match="contact_alarms_per_hour"):
        detector.calibrate(level_logs[0], contact_alarms_per_hour=float("inf"))


def test_an_alarm_raised_by_a_sensor_fault_holds_the_last_measured_position(baxter):
    """A NaN sample is a fault, and a fail-safe alarm: the halt must not command NaN, but where the arm was
    last measured."""
    monitor = Monitor(tw.make_detector("momentum_observer", baxter))
    q = baxter.named_poses["neutral"]
    tau = baxter.gravity(q)
    for k in range(5):
        assert monitor.step(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=tau)).command is None
    broken = q.copy()
    broken[2] = np.nan
    step = monitor.step(tw.Sample(t=0.05, q=broken, qd=np.zeros(7), tau=tau))
    assert step.new_alarm and step.decision.fault and step.decision.level == "collision"
    np.testing.assert_array_equal(step.command.values, q)
    later = monitor.step(tw.Sample(t=0.06, q=broken, qd=np.zeros(7), tau=tau))
    assert np.all(np.isfinite(later.command.values))


@pytest.mark.parametrize("kind", ["momentum_observer", "residual", "seed_pf", "dynamics_pf"])
def test_the_contact_level_is_never_above_the_collision_level(baxter, kind):
    """Thresholds loaded with a contact level above the collision level (a hand-edited file): it is clamped."""
    detector = tw.make_detector(kind, baxter)
    thresholds = dict(detector._thresholds)
    if kind in ("momentum_observer", "residual"):
        thresholds["contact_joint_thresholds"] = [10.0 * v for v in thresholds["joint_thresholds"]]
        detector._set_thresholds(thresholds)
        assert np.all(detector.contact_joint_thresholds <= detector.joint_thresholds)
    elif kind == "seed_pf":
        thresholds["contact_threshold"] = 10.0 * thresholds["threshold"]
        detector._set_thresholds(thresholds)
        assert detector.contact_threshold <= detector.threshold
    else:
        thresholds["contact_log_contact_prior"] = 10.0 * thresholds["log_contact_prior"]  # needs more evidence
        detector._set_thresholds(thresholds)
        assert detector._contact_log_prior >= detector.log_contact_prior
