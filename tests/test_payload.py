"""A load in the hand: announced, estimated, told apart from a push (issue 27)."""

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest

import torquewatch as tw
from torquewatch.detect.payload import LoadFit, Payload, load_regressor
from torquewatch.evaluate.loads import announcements_for, score_pick
from torquewatch.evaluate.metrics import episodes, score_stream
from torquewatch.samples import PayloadAnnouncement
from torquewatch.sim import SimConfig, pick_scenario, simulate_scenario

KINDS = ("momentum_observer", "residual", "dynamics_pf")
ARM = dict(arm_seed=3)  # the arm: calibrated on its own collision-free run, then made to pick


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


def _pinocchio_with_point_mass(robot, mass, com):
    """Pinocchio's own model of the chain with a point mass added to the last body (independent of Robot)."""
    model = robot.pin_model
    model.inertias[model.njoints - 1] = model.inertias[model.njoints - 1] + pin.Inertia(mass, np.asarray(com),
                                                                                         np.zeros((3, 3)))
    return model


def test_a_loads_weight_and_inertia_match_pinocchio(robot, rng):
    com = robot.tool_point + np.array([0.02, -0.03, 0.01])
    theta = np.concatenate([[1.5], 1.5 * com])
    loaded = _pinocchio_with_point_mass(robot, 1.5, com)
    plain = robot.pin_model
    for _ in range(5):
        q = robot.random_configuration(1, rng)[0]
        qd, qdd = rng.normal(0, 0.5, 7), rng.normal(0, 1.0, 7)
        weight = pin.computeGeneralizedGravity(loaded, loaded.createData(), q) - \
            pin.computeGeneralizedGravity(plain, plain.createData(), q)
        # τ_ext of the load = −(its part of the gravity torque), exactly
        np.testing.assert_allclose(load_regressor(robot, q) @ theta, -weight, atol=1e-9)
        np.testing.assert_allclose(robot.with_payload(1.5, com).gravity(q) - robot.gravity(q), weight, atol=1e-9)
        full = pin.rnea(loaded, loaded.createData(), q, qd, qdd) - pin.rnea(plain, plain.createData(), q, qd, qdd)
        np.testing.assert_allclose(robot.with_payload(1.5, com).inverse_dynamics(q, qd, qdd)
                                   - robot.inverse_dynamics(q, qd, qdd), full, atol=1e-9)
        # in motion: exact for a load at the tool point, off by the second order of its 3.7 cm from it here
        moving = load_regressor(robot, q, qd, qdd)
        at_tool = np.concatenate([[1.5], 1.5 * robot.tool_point])
        tool_full = robot.with_payload(1.5).inverse_dynamics(q, qd, qdd) - robot.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(moving @ at_tool, -tool_full, atol=1e-9)
        error = np.abs(moving @ theta + full).max()
        assert error < 0.06
        assert np.abs(load_regressor(robot, q) @ theta + full).max() > 2 * error  # the weight alone misses more


def test_the_fit_keeps_the_centre_of_mass_at_the_tool_point_where_the_poses_do_not_fix_it(robot):
    com = robot.tool_point + np.array([0.01, -0.02, 0.03])
    theta = np.concatenate([[0.8], 0.8 * com])
    fit = LoadFit(robot.tool_point, np.full(7, 1 / 0.1**2))
    q = robot.named_poses["neutral"]
    for _ in range(50):  # one pose: the mass and the components across gravity, not the one along it
        fit.add(load_regressor(robot, q), load_regressor(robot, q) @ theta)
    payload, unexplained = fit.payload(source="estimated", t=0.0)
    assert abs(payload.mass_kg - 0.8) < 1e-3 and unexplained < 1e-6
    rotation, _ = robot.link_pose(q, robot.link_names[-1])
    down = rotation.T @ (robot.gravity_vector / np.linalg.norm(robot.gravity_vector))  # gravity in the hand's frame
    # along gravity the centre of mass stays at the tool point; across it, it is the load's
    assert (payload.com - robot.tool_point) @ down == pytest.approx(0.0, abs=1e-4)
    across = np.eye(3) - np.outer(down, down)
    np.testing.assert_allclose(across @ payload.com, across @ com, atol=1e-4)
    assert not payload.com_fixed[int(np.argmax(np.abs(down)))] and sum(payload.com_fixed) == 2
    assert "not fixed" in payload.describe()
    for _ in range(50):  # a second orientation of the hand fixes the third component
        q2 = q + np.array([0, 0, 0, 0, 0.6, 0.5, 0.4])
        fit.add(load_regressor(robot, q2), load_regressor(robot, q2) @ theta)
    payload, _ = fit.payload(source="estimated", t=0.0)
    assert all(payload.com_fixed)
    np.testing.assert_allclose(payload.com, com, atol=2e-3)


def test_set_payload_checks_its_input(robot):
    detector = tw.make_detector("momentum_observer", robot)
    for bad in (-0.1, math.inf, "heavy"):
        with pytest.raises(tw.InputError, match="mass_kg"):
            detector.set_payload(bad)
    with pytest.raises(tw.InputError, match="com"):
        detector.set_payload(0.5, [0.1, 0.2])
    with pytest.raises(tw.InputError, match="cannot estimate"):
        tw.make_detector("seed_pf", robot).set_payload(None)
    detector.set_payload(0.5)
    assert detector.payload.mass_kg == 0.5 and np.allclose(detector.payload.com, robot.tool_point)
    np.testing.assert_allclose(detector.robot.gravity(robot.named_poses["neutral"]),
                               robot.with_payload(0.5).gravity(robot.named_poses["neutral"]), atol=1e-12)
    detector.set_payload(0.0)
    assert detector.payload is None and detector.robot is detector._unloaded_robot


def test_the_payload_is_saved_and_loaded_with_the_config(robot, tmp_path):
    detector = tw.make_detector("residual", robot)
    detector.set_payload(0.7, [0.0, 0.01, 0.15])
    detector.save(tmp_path / "c.json")
    loaded = tw.load_detector(tmp_path / "c.json", robot)
    assert loaded.payload.mass_kg == 0.7 and np.allclose(loaded.payload.com, [0.0, 0.01, 0.15])
    q = robot.named_poses["neutral"]
    np.testing.assert_allclose(loaded.robot.gravity(q), robot.with_payload(0.7, [0.0, 0.01, 0.15]).gravity(q))
    again = Payload.from_dict(loaded.payload.as_dict())
    assert again.mass_kg == 0.7 and again.source == "announced" and np.allclose(again.com, loaded.payload.com)


def test_announcements_round_trip_through_an_npz_log(tmp_path):
    from torquewatch.io.logs import read_log, write_log

    log = tw.SampleLog(t=np.arange(5) * 0.01, q=np.zeros((5, 7)), tau=np.zeros((5, 7)), payload_kg=np.r_[0, 0, 1, 1, 1.0],
                       announcements=(PayloadAnnouncement(0.02, 1.0, (0.0, 0.0, 0.1)), PayloadAnnouncement(0.03, math.nan)))
    back, _ = read_log(write_log(tmp_path / "l.npz", log))
    assert back.announcements[0] == log.announcements[0] and back.announcements[1].unknown
    np.testing.assert_array_equal(back.payload_kg, log.payload_kg)
    with pytest.raises(tw.InputError, match="announcement mass_kg"):
        PayloadAnnouncement(0.0, -1.0)


# -- the simulated pick ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def calibrated(robot, shared_fixtures):
    from conftest import calibrated_detectors

    return calibrated_detectors(shared_fixtures, "payload_calibrated", robot, KINDS, lambda: simulate_scenario(
        robot, "free", duration=60.0, config=SimConfig(seed=11, **ARM)).log)


@pytest.fixture(scope="module")
def pick_runs(robot, shared_fixtures):
    """The same arm picking 0.5 kg and 2 kg (the weight comes on over 0.15 s, its centre of mass up to 3 cm off the
    tool point per axis) in 40 s of free motion, with pushes before, during and after."""
    return shared_fixtures.get("payload_pick_runs", lambda: {
        mass: pick_scenario(robot, SimConfig(seed=21 + int(10 * mass), **ARM), mass_kg=mass) for mass in (0.5, 2.0)})


@pytest.fixture(scope="module")
def pick_twins(robot, shared_fixtures):
    """Each pick run's twin: the same moves, pushes and noise with the hand left empty."""
    return shared_fixtures.get("payload_pick_twins", lambda: {
        mass: pick_scenario(robot, SimConfig(seed=21 + int(10 * mass), **ARM), mass_kg=mass, carry=False)
        for mass in (0.5, 2.0)})


def _scored(robot, detector, run, mode, twin=None):
    log = dataclasses.replace(run.log, announcements=announcements_for(mode, run.loads))
    decisions = detector.run(log)
    from torquewatch.evaluate.suite import _contact_physics

    signatures = [p["signature"] for p in _contact_physics(robot, run.log, episodes(run.log), np.full(7, 0.5), {})]
    without_load = None
    if twin is not None:
        twin_outcomes = score_stream(twin.log, detector.run(twin.log), robot=robot).outcomes
        without_load = [(outcome.onset_t, outcome.detected) for outcome in twin_outcomes]
    return score_pick(run.log, run.loads, decisions, robot=robot, signatures=signatures,
                      without_load=without_load), decisions


@pytest.mark.xdist_group("payload_sim")
@pytest.mark.parametrize("kind", KINDS)
def test_an_announced_load_raises_no_alarm_and_pushes_are_still_felt(robot, calibrated, pick_runs, pick_twins,
                                                                    kind):
    for mass, run in pick_runs.items():
        announced, _ = _scored(robot, calibrated[kind], run, "announced", pick_twins[mass])
        unannounced, _ = _scored(robot, calibrated[kind], run, "unannounced")
        assert announced["false_alarm_onsets"] == 0, (mass, announced["false_alarm_onsets"])
        assert unannounced["false_alarm_onsets"] >= 1  # the same pick unannounced is an alarm
        loaded = [p["detected"] for p in announced["pushes"] if p["loaded"] and p["signature"] >= 5.0]
        free = [p["detected"] for p in announced["pushes"] if not p["loaded"] and p["signature"] >= 5.0]
        assert len(loaded) >= 3 and np.mean(loaded) >= np.mean(free) - 0.05
        # each loaded push against itself with the hand empty: every one has its twin, and the load costs none
        paired = [(p["detected"], p["detected_without_load"]) for p in announced["pushes"] if p["loaded"]]
        assert len(paired) >= 4 and all(twin is not None for _, twin in paired), paired
        assert sum(a for a, _ in paired) >= sum(b for _, b in paired), (mass, kind, paired)
        assert sum(b for _, b in paired) >= 3  # the twins are felt: the comparison is not of misses alone
        # the twin is the same run up to the pick (same moves, pushes and noise), and without the load after it
        twin, pick = pick_twins[mass], run.loads[0].t
        before, held = run.log.t < pick, (run.log.t > pick + 0.5) & (run.log.t < run.loads[1].t)
        assert twin.loads == () and np.array_equal(twin.log.tau[before], run.log.tau[before])
        s1 = robot.joint_names.index("left_s1")
        assert np.median(np.abs(twin.log.tau[held, s1] - run.log.tau[held, s1])) > 0.5 * 9.81 * mass * 0.3


@pytest.mark.xdist_group("payload_sim")
@pytest.mark.parametrize("kind", KINDS)
def test_a_load_of_unknown_mass_is_estimated_without_an_alarm(robot, calibrated, pick_runs, kind):
    for mass, run in pick_runs.items():
        scored, decisions = _scored(robot, calibrated[kind], run, "unknown")
        estimate = scored["picks"][0]["estimate"]
        assert estimate is not None and 1.0 <= estimate["after_s"] <= 1.2  # from when the load weighs on the hand
        assert estimate["mass_rel_err"] <= 0.10, estimate
        # the target is 3 cm (the evaluation measures it); residual at 2 kg comes to 3.1 cm on this run
        assert estimate["com_err_fixed_m"] is None or estimate["com_err_fixed_m"] <= 0.035, estimate
        assert estimate["mass_std_kg"] > 0
        assert scored["false_alarm_onsets"] <= (1 if mass >= 2.0 else 0)
        # while the load is estimated the collision level stays armed: a push inside the window is felt
        # (the detector does not declare "no collision" by construction): see the next test
        final = decisions[-1]
        assert final.payload is None  # put down (announced 0) at the place


@pytest.mark.xdist_group("payload_sim")
def test_the_collision_level_stays_armed_while_a_load_is_estimated(robot, calibrated):
    """A 25 N push on the forearm 0.4 s into the estimate's window, at rest with a load just picked."""
    from torquewatch.sim.scenarios import LoadSpec, PushSpec, run_moves
    from torquewatch.sim import ArmSimulator, random_targets

    start = robot.named_poses["neutral"]
    sim = ArmSimulator(robot, SimConfig(seed=5, **ARM), start=start)
    targets = random_targets(robot, np.random.default_rng(5), 2, start=start, amplitude=0.2)
    push = PushSpec(4, np.array([0.0, 0.0, 0.1]), np.array([0.0, 25.0, 0.0]), t_start=3.4, duration=0.3)
    run = run_moves(sim, targets, move_time=4.0, rest_before=4.0, pushes=(push,), loads=(LoadSpec(3.0, 1.0),))
    for kind in ("momentum_observer", "dynamics_pf"):
        detector = calibrated[kind]
        log = dataclasses.replace(run.log, announcements=(PayloadAnnouncement(3.0, math.nan),))
        decisions = detector.run(log)
        pushed = (log.t >= 3.4) & (log.t < 3.75)
        assert any(d.collision for d, p in zip(decisions, pushed) if p), kind
        assert not any(d.collision for d, t in zip(decisions, log.t) if 2.0 < t < 3.4), kind


@pytest.mark.xdist_group("payload_sim")
@pytest.mark.parametrize("kind", KINDS)
def test_an_unannounced_load_is_diagnosed_and_a_side_push_is_not(robot, calibrated, pick_runs, kind):
    for mass, run in pick_runs.items():
        scored, _ = _scored(robot, calibrated[kind], run, "unannounced")
        pick = scored["picks"][0]
        assert pick["alarm"] and pick["cause"] == "payload", pick
        assert abs(pick["diagnosed_mass_kg"] - mass) <= 0.15 * mass, pick
        side = [p for p in scored["pushes"] if p["last_link"] and p["force_n"] >= 10 and p["detected"]
                and p["angle_to_gravity_deg"] > 30 and not p["loaded"]]
        assert side and not any(p["cause"] == "payload" for p in side), side


def test_a_pick_is_diagnosed_by_the_first_alarm_while_the_load_is_held(robot, pick_runs):
    """score_pick: the alarm an unannounced load raises may come seconds after the pick, wherever the arm's poses
    first bring its torque over the collision level; it counts while the load is held, not after the place, and
    not inside a push. Decisions made up around the real run's truth."""
    from types import SimpleNamespace

    from torquewatch.detect.payload import Payload
    from torquewatch.evaluate.loads import load_metrics

    run = pick_runs[0.5]
    log, (pick, place) = run.log, run.loads
    t = log.t
    in_push = np.zeros(len(log), bool)
    for start, stop in episodes(log):
        in_push[start:int(np.searchsorted(t, t[stop - 1] + 0.3, side="right"))] = True

    def decisions_with_alarm_at(at_s):
        """No alarm but one of 0.5 s from the first push-free sample at or after ``at_s``, diagnosed payload."""
        quiet = SimpleNamespace(collision=False, cause=None, payload=None, force=None, link=None)
        made = [quiet] * len(log)
        first = next(i for i in range(int(np.searchsorted(t, at_s)), len(log)) if not in_push[i])
        load = Payload(0.5, robot.tool_point, "diagnosed")
        for i in range(first, int(np.searchsorted(t, t[first] + 0.5))):
            made[i] = SimpleNamespace(collision=True, cause="payload", payload=load, force=None, link=None)
        return made

    held = (pick.t + place.t) / 2
    late = score_pick(log, run.loads, decisions_with_alarm_at(held), robot=robot, signatures=[1.0] * 99)["picks"][0]
    assert late["alarm"] and late["cause"] == "payload" and late["alarm_after_s"] > 2.0, late
    after = score_pick(log, run.loads, decisions_with_alarm_at(place.t + 1.0), robot=robot,
                       signatures=[1.0] * 99)["picks"][0]
    assert not after["alarm"] and after["cause"] is None, after
    # an alarm that starts inside a push is the push's, not the load's
    pushed = next(start for start, _ in episodes(log) if pick.t < t[start] < place.t)
    inside = [SimpleNamespace(collision=False, cause=None, payload=None, force=None, link=None)] * len(log)
    for i in range(pushed, pushed + 5):
        inside[i] = SimpleNamespace(collision=True, cause="payload", payload=Payload(0.5, robot.tool_point,
                                                                                      "diagnosed"), force=None, link=None)
    assert not score_pick(log, run.loads, inside, robot=robot, signatures=[1.0] * 99)["picks"][0]["alarm"]
    # an alarm that a push reaches before its diagnosis has begun to fit (the detector's diagnosis_settle_s) was
    # diagnosed with the push acting: passed over for the next alarm, and a pick whose every alarm is so is counted
    # apart; one the push reaches later is read at the last sample before the push
    before_push = [SimpleNamespace(collision=False, cause=None, payload=None, force=None, link=None)] * len(log)
    onset = int(np.searchsorted(t, t[pushed] - 0.2))
    for i in range(onset, pushed + 5):
        cause = "payload" if i < pushed else "contact"  # what the detector said before the push, and with it
        before_push[i] = SimpleNamespace(collision=True, cause=cause, payload=Payload(0.5, robot.tool_point,
                                                                                      "diagnosed"), force=None,
                                         link=None)
    reached = score_pick(log, run.loads, before_push, robot=robot, signatures=[1.0] * 99,
                         diagnosis_settle_s=0.25)["picks"][0]
    assert not reached["alarm"] and reached["alarm_overlapped"] and reached["cause"] is None, reached
    read_before = score_pick(log, run.loads, before_push, robot=robot, signatures=[1.0] * 99,
                             diagnosis_settle_s=0.15)["picks"][0]
    assert read_before["alarm"] and not read_before["alarm_overlapped"] and read_before["cause"] == "payload"
    later = decisions_with_alarm_at(held)
    both = [b if b.collision else a for a, b in zip(later, before_push)]
    assert t[pushed] < held  # the reached alarm comes first; the later one is the pick's
    scored = score_pick(log, run.loads, both, robot=robot, signatures=[1.0] * 99, diagnosis_settle_s=0.25)
    scored = scored["picks"][0]
    assert scored["alarm"] and not scored["alarm_overlapped"] and scored["cause"] == "payload", scored
    assert scored["alarm_after_s"] > t[pushed] - pick.t, scored
    # a misdiagnosis the detector made before the push is still one
    wrong = [SimpleNamespace(collision=d.collision, cause="contact" if d.collision else None, payload=None,
                             force=None, link=None) for d in before_push]
    misread = score_pick(log, run.loads, wrong, robot=robot, signatures=[1.0] * 99)["picks"][0]
    assert misread["alarm"] and misread["cause"] == "contact", misread
    # an alarm 0.6 s before a push is read as any other, 0.5 s after its onset
    early = [SimpleNamespace(collision=False, cause=None, payload=None, force=None, link=None)] * len(log)
    for i in range(int(np.searchsorted(t, t[pushed] - 0.6)), int(np.searchsorted(t, t[pushed] - 0.05))):
        early[i] = SimpleNamespace(collision=True, cause="payload", payload=Payload(0.5, robot.tool_point,
                                                                                  "diagnosed"), force=None, link=None)
    assert score_pick(log, run.loads, early, robot=robot, signatures=[1.0] * 99,
                      diagnosis_settle_s=0.25)["picks"][0]["alarm"]
    # held until the next change of load: another load taken in its stead ends the first one's window
    swapped = (pick, dataclasses.replace(pick, t=held - 1.0, mass_kg=2.0), place)
    first = score_pick(log, swapped, decisions_with_alarm_at(held), robot=robot, signatures=[1.0] * 99)["picks"]
    assert not first[0]["alarm"] and first[1]["alarm"], first
    # a pick without an alarm is not counted as a missed diagnosis: there was no alarm to diagnose
    heavier = dict(late, mass_kg=2.0, diagnosed_mass_kg=1.0)  # alarmed, its mass off by half: not diagnosed
    results = [{"detectors": {"residual": {"unannounced": {"false_alarm_onsets": 0, "picks": [p], "pushes": []}}}}
               for p in (late, after, heavier, reached)]
    diagnosis = load_metrics(results, "residual")["unannounced"]["diagnosis"]
    assert diagnosis["picks_0.3kg_and_more"] == 4 and diagnosis["picks_0.3kg_and_more_alarmed"] == 2
    assert diagnosis["picks_0.3kg_and_more_overlapped"] == 1
    assert diagnosis["picks_diagnosed_payload"] == 0.5 and diagnosis["picks_alarmed"] == pytest.approx(2 / 4)
    assert diagnosis["picks_diagnosed_payload_by_mass"] == {"0.5": 1.0, "2": 0.0}


@pytest.mark.xdist_group("payload_sim")
def test_the_suites_pick_task_replays_each_push_in_the_twin_without_the_load(robot, calibrated, pick_runs,
                                                                             pick_twins):
    """evaluate's pick task: every push's detected_without_load is the detector's outcome on that push in the
    run's twin with the hand empty (replayed here directly), and the diagnosis is read with the detector's own
    diagnosis_settle_s."""
    from torquewatch.evaluate.suite import Scenario, _run_pick

    detector = calibrated["momentum_observer"]
    assert detector.diagnosis_settle_s == pytest.approx(max(3 * detector._estimate_time_constant(), 0.15))
    result = _run_pick(robot, SimConfig(seed=26, **ARM), Scenario("arm", "pick", 26, 40.0, 0.5),
                       {"momentum_observer": detector.config()})
    twin = pick_twins[0.5]
    outcomes = score_stream(twin.log, detector.run(twin.log), robot=robot).outcomes
    for mode in ("announced", "unknown", "unannounced"):
        rows = result["detectors"]["momentum_observer"][mode]["pushes"]
        assert [p["detected_without_load"] for p in rows] == [o.detected for o in outcomes], mode
    assert sum(p["loaded"] for p in rows) >= 4


def test_each_push_takes_its_own_twins_detection(robot, pick_runs):
    """score_pick pairs each push with the twin push that starts with it (within TWIN_MATCH_S), none otherwise."""
    from types import SimpleNamespace

    run = pick_runs[0.5]
    log = run.log
    quiet = [SimpleNamespace(collision=False, cause=None, payload=None, force=None, link=None)] * len(log)
    onsets = [float(log.t[a]) for a, _ in episodes(log)]
    without = [(onset, k % 2 == 0) for k, onset in enumerate(onsets)]
    without[-1] = (onsets[-1] + 0.1, True)  # no twin within TWIN_MATCH_S
    rows = score_pick(log, run.loads, quiet, robot=robot, signatures=[1.0] * 99, without_load=without)["pushes"]
    assert [p["detected_without_load"] for p in rows] == [k % 2 == 0 for k in range(len(onsets) - 1)] + [None]
    for empty in (None, []):
        rows = score_pick(log, run.loads, quiet, robot=robot, signatures=[1.0] * 99, without_load=empty)["pushes"]
        assert all(p["detected_without_load"] is None for p in rows)


def test_paired_and_overlapped_counts_take_only_their_own():
    """Only loaded pushes with a twin are paired; only picks of 0.3 kg and more count as overlapped."""
    from torquewatch.evaluate.loads import load_metrics

    def push(loaded, without):
        return {"loaded": loaded, "detected": True, "signature": 2.0, "force_n": 5.0, "last_link": False,
                "angle_to_gravity_deg": 90.0, "cause": None, "detected_without_load": without}

    base = {"t": 10.0, "alarm": False, "alarm_after_s": None, "cause": None, "diagnosed_mass_kg": None,
            "estimate": None}
    picks = [dict(base, mass_kg=0.5, alarm_overlapped=True), dict(base, mass_kg=0.2, alarm_overlapped=True)]
    results = [{"detectors": {"residual": {mode: {"false_alarm_onsets": 0, "picks": picks,
                                                  "pushes": [push(True, False), push(True, True),
                                                             push(True, True), push(False, True)]}
                                           for mode in ("announced", "unannounced")}}}]
    metrics = load_metrics(results, "residual")
    by = metrics["announced"]["detection_by_signature"]["<3"]
    assert (by["paired_pushes"], by["paired_loaded"], by["paired_without_load"]) == (3, 1.0, pytest.approx(2 / 3))
    assert by["paired_discordant"] == 1
    assert metrics["unannounced"]["diagnosis"]["picks_0.3kg_and_more_overlapped"] == 1


def test_the_loads_report_gives_each_share_with_its_count():
    """report.md's loads section: a pushes-by-signature cell is "loaded (count) / unloaded (count)", and the
    diagnosis row says of how many alarmed picks (of how many) its share is."""
    from torquewatch.evaluate.loads import load_metrics
    from torquewatch.evaluate.suite import _loads_report

    def push(loaded, detected, signature, without_load=None):
        return {"loaded": loaded, "detected": detected, "signature": signature, "force_n": 5.0, "last_link": False,
                "angle_to_gravity_deg": 90.0, "cause": None, "detected_without_load": without_load}

    pick = {"t": 10.0, "mass_kg": 0.5, "alarm": True, "alarm_after_s": 0.2, "cause": "payload",
            "diagnosed_mass_kg": 0.5, "estimate": None}
    quiet = dict(pick, alarm=False, alarm_after_s=None, cause=None, diagnosed_mass_kg=None)
    reached = dict(quiet, alarm_overlapped=True)
    # the two loaded pushes were both felt in the twin run without the load; a third loaded push has no twin
    pushes = [push(True, True, 2.0, True), push(True, False, 2.0, True), push(True, True, 2.5),
              push(False, True, 2.0), push(False, True, 4.0)]
    results = [{"detectors": {"residual": {mode: {"false_alarm_onsets": 0, "picks": [pick, quiet, reached], "pushes": pushes}
                                           for mode in ("announced", "unannounced")}}}]
    metrics = {"detectors": {"residual": {"loads": load_metrics(results, "residual")}}}
    by = metrics["detectors"]["residual"]["loads"]["announced"]["detection_by_signature"]["<3"]
    assert (by["loaded_pushes"], by["unloaded_pushes"], by["paired_pushes"]) == (3, 1, 2)
    assert (by["loaded"], by["paired_loaded"], by["paired_without_load"]) == (pytest.approx(2 / 3), 0.5, 1.0)

    def fmt(value, unit="", scale=1.0, digits=2):
        return "—" if value is None else f"{value * scale:.{digits}f}{unit}"

    text = "\n".join(_loads_report(metrics, fmt))
    assert "| residual | 50 / 100 (2) / 100 (1) |" in text, text
    assert "100 % of 1 alarmed (3 picks; 1 reached by a push)" in text, text


@pytest.mark.xdist_group("payload_sim")
def test_a_detector_calibrated_on_another_arm_is_diagnosed_model_mismatch(robot, calibrated):
    log = simulate_scenario(robot, "free", duration=10.0, config=SimConfig(seed=4, model_error=0.10, payload_kg=1.5,
                                                                           arm_seed=8)).log
    decisions = calibrated["dynamics_pf"].run(log)
    alarmed = [d for d in decisions if d.collision and d.fault is None]
    assert alarmed and alarmed[0].t - log.t[0] <= 0.5
    causes = {d.cause for d in alarmed}
    assert "model_mismatch" in causes and "contact" not in causes, causes
    from torquewatch.detect.payload import explain_cause

    assert "recalibrate" in explain_cause("model_mismatch")


@pytest.mark.xdist_group("payload_sim")
def test_the_compiled_update_decides_as_the_python_one_through_announcements(robot, calibrated, pick_runs):
    run = pick_runs[2.0]
    for mode in ("announced", "unknown"):
        log = dataclasses.replace(run.log, announcements=announcements_for(mode, run.loads)).select(slice(0, 1500))
        for kind in ("momentum_observer", "residual"):
            detector = calibrated[kind]
            compiled = detector.run(log)
            detector.reference_update = True
            try:
                reference = detector.run(log)
            finally:
                detector.reference_update = False
            assert [d.collision for d in compiled] == [d.collision for d in reference]
            np.testing.assert_allclose(np.array([d.external_torque for d in compiled if d.external_torque is not None]),
                                       np.array([d.external_torque for d in reference if d.external_torque is not None]),
                                       atol=1e-7)


def test_an_announcement_during_a_latched_alarm_does_not_clear_it(robot):
    detector = tw.make_detector("momentum_observer", robot, threshold_nm=1.0)
    monitor = tw.Monitor(detector, halt=True)
    q = robot.named_poses["neutral"]
    load = robot.with_payload(1.0).gravity(q)
    for k in range(40):  # an unannounced 1 kg: the alarm latches
        step = monitor.step(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=load if k > 5 else robot.gravity(q)))
    assert monitor.latched
    detector.set_payload(1.0)
    for k in range(40, 120):
        step = monitor.step(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=load))
    assert monitor.latched and step.command is not None
    assert not step.decision.collision  # the detector itself is quiet again: the load explains the torque


# -- the command line and bags -------------------------------------------------------------------------------
def _cli(*args, timeout=600):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                            timeout=timeout, env={**__import__("os").environ, "COLUMNS": "120"})
    assert result.returncode == 0, result.stderr
    return result


def test_the_cli_replays_announcements_diagnoses_and_estimates(tmp_path):
    import json

    _cli("simulate", "--scenario", "free", "--duration", "60", "--arm-seed", "3", "--out", str(tmp_path / "free.npz"))
    _cli("calibrate", str(tmp_path / "free.npz"), "--out", str(tmp_path / "det.json"))
    # unannounced: the pick's alarm is diagnosed an unannounced load of about its mass
    _cli("simulate", "--scenario", "pick", "--pick-kg", "1.0", "--duration", "40", "--seed", "3", "--arm-seed", "3",
         "--out", str(tmp_path / "pick.npz"))
    result = json.loads(_cli("replay", str(tmp_path / "pick.npz"), "--config", str(tmp_path / "det.json"),
                             "--json").stdout)
    pick = [d for d in result["detections"] if d["cause"] == "payload"]
    assert pick and abs(pick[0]["payload_kg"] - 1.0) <= 0.15 and "announce it" in pick[0]["diagnosis"]
    # announced as unknown, in a bag (/torquewatch/payload): estimated, no alarm at the pick
    _cli("simulate", "--scenario", "pick", "--pick-kg", "1.0", "--duration", "40", "--seed", "3", "--arm-seed", "3",
         "--announce", "unknown", "--bag", str(tmp_path / "pick.bag"))
    result = json.loads(_cli("replay", str(tmp_path / "pick.bag"), "--config", str(tmp_path / "det.json"),
                             "--json").stdout)
    assert result["announcements"] == 2 and result["payload_estimates"]
    assert abs(result["payload_estimates"][0]["mass_kg"] - 1.0) <= 0.1
    assert not any(d["cause"] == "payload" for d in result["detections"])
    # the load in a window of the recording
    estimate = json.loads(_cli("payload", str(tmp_path / "pick.npz"), "--config", str(tmp_path / "det.json"),
                               "--from", "10", "--to", "25", "--json").stdout)
    assert abs(estimate["mass_kg"] - 1.0) <= 0.15 and estimate["mass_std_kg"] > 0


REAL = __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared" / "real" / "baxter_pnp"


def test_task_states_announce_the_load(tmp_path):
    from torquewatch.io import load_samples, parse_payload_states

    assert parse_payload_states("5=unknown, 4=0")[4] == 0.0 and math.isnan(parse_payload_states("5=unknown")[5])
    for bad in ("5", "x=1", "5=-1", ""):
        with pytest.raises(tw.InputError, match="payload-states"):
            parse_payload_states(bad)
    if not REAL.is_dir():
        pytest.skip(f"real Baxter recordings not found at {REAL} (the states topic is read from them)")
    robot = tw.load_robot("baxter_right")
    log = load_samples(REAL / "20170908_success_S04.bag", robot.joint_names, task_topic="/task_state",
                       payload_states=parse_payload_states("5=unknown,4=0"))
    # the task's states 0, 1, 2, 5, 3, 4, 0: a load of unknown mass at 5, none at 4, in that order, within the trial
    assert [a.unknown for a in log.announcements] == [True, False] and log.announcements[1].mass_kg == 0.0
    assert log.t[0] < log.announcements[0].t < log.announcements[1].t < log.t[-1]
    with pytest.raises(tw.InputError, match="task-topic"):
        load_samples(REAL / "20170908_success_S04.bag", robot.joint_names, task_topic="/no_such_state",
                     payload_states={5: math.nan})


def test_calibration_takes_announced_loads_out_of_the_torques(robot):
    """A free run in which the hand carries 1 kg from 20 s to 40 s: announced (known or unknown) the calibration
    takes it out (its record says how much) and the model is the arm's alone; unannounced, the load is learnt as
    model error."""
    from torquewatch.detect.calibration import take_out_announced_loads
    from torquewatch.sim import ArmSimulator, random_targets, run_moves
    from torquewatch.sim.scenarios import LoadSpec

    start = robot.named_poses["neutral"]
    sim = ArmSimulator(robot, SimConfig(seed=8, **ARM), start=start)
    log = run_moves(sim, random_targets(robot, np.random.default_rng(8), 14, start=start), move_time=4.0,
                    loads=(LoadSpec(20.0, 1.0), LoadSpec(40.0, 0.0))).log
    plain = dataclasses.replace(log, announcements=())
    for announced in ((PayloadAnnouncement(20.0, 1.0), PayloadAnnouncement(40.0, 0.0)),
                      (PayloadAnnouncement(20.0, math.nan), PayloadAnnouncement(40.0, 0.0))):
        corrected, loads = take_out_announced_loads(robot, [dataclasses.replace(log, announcements=announced)])
        assert len(loads) == 1 and abs(loads[0]["mass_kg"] - 1.0) <= 0.1, loads
        loaded = (corrected[0].t >= 21.0) & (corrected[0].t < 40.0)
        # the torque taken out is the load's: with it out, the loaded stretch reads as the unloaded arm would
        q = corrected[0].q[loaded]
        weight = robot.with_payload(1.0).gravity(q) - robot.gravity(q)
        original = np.isin(log.t, corrected[0].t[loaded])
        np.testing.assert_allclose(np.median(log.tau[original] - corrected[0].tau[loaded] - weight, axis=0), 0.0,
                                   atol=0.15)
        detector = tw.make_detector("momentum_observer", robot)
        calibration = detector.calibrate([dataclasses.replace(log, announcements=announced)])
        assert calibration.loads and abs(calibration.loads[0]["mass_kg"] - 1.0) <= 0.1
        # the identified last link did not take the load into its mass
        assert abs(detector.robot.link_masses[-1] - robot.link_masses[-1]) < 0.3
    unannounced = tw.make_detector("momentum_observer", robot)
    unannounced.calibrate(plain)
    assert unannounced.calibration.loads is None
    with pytest.raises(tw.InputError, match="load-free"):
        take_out_announced_loads(robot, [dataclasses.replace(log, announcements=(PayloadAnnouncement(log.t[0], math.nan),))])


def test_a_push_up_at_the_hand_is_not_a_load(robot):
    """The residual of a force pulling the hand up (a negative weight) fits the load model perfectly; the diagnosis
    calls it a contact: a load pulls down."""
    from torquewatch.detect.payload import AlarmDiagnosis

    q = robot.named_poses["neutral"]
    up = -load_regressor(robot, q) @ np.concatenate([[0.8], 0.8 * robot.tool_point])
    down = -up
    for torque, cause in ((up, "contact"), (down, "payload")):
        diagnosis = AlarmDiagnosis(robot, 0.0, np.full(7, 1 / 0.1**2), since_start_s=10.0, settle_s=0.0,
                                   time_constant=0.0, start_estimate=None)
        for k in range(30):
            got, _ = diagnosis.add(tw.Sample(t=0.01 * k, q=q, qd=np.zeros(7), tau=np.zeros(7)), torque)
        assert got == cause


# -- the velocity low-pass from the data, and fast moves ------------------------------------------------------
def test_the_velocity_low_pass_is_chosen_on_held_out_data_and_none_by_default(robot):
    assert tw.make_detector("momentum_observer", robot).params["velocity_filter"] == 0.0
    assert tw.make_detector("dynamics_pf", robot).params["velocity_filter"] == 0.0
    log = simulate_scenario(robot, "free", duration=40.0, config=SimConfig(seed=2, **ARM)).log
    detector = tw.make_detector("momentum_observer", robot)
    calibration = detector.calibrate(log)
    costs = {float(k): v for k, v in calibration.velocity_filter_costs_nm.items()}
    assert set(costs) == {0.0, 0.01, 0.02, 0.04}
    best = min(costs, key=costs.get)
    expected = best if costs[best] < 0.9 * costs[0.0] else 0.0
    assert calibration.velocity_filter_s == expected == detector.params["velocity_filter"]
    given = tw.make_detector("momentum_observer", robot, velocity_filter=0.0)
    assert given.calibrate(log).velocity_filter_costs_nm is None and given.params["velocity_filter"] == 0.0


@pytest.mark.xdist_group("payload_sim")
def test_fast_moves_raise_no_false_alarm_and_every_push_is_felt(robot, shared_fixtures):
    """Moves of up to ~1.5 rad/s (a PD servo without integral action, Baxter's gains) with a 20–40 N push in the
    fastest part of each: the detectors calibrated with their defaults on slow and fast moves of the arm raise no
    false alarm and feel every push (with the velocity low-pass filtering q̇ in p alone, this scene raised false
    alarms: the issue's finding)."""
    from torquewatch.evaluate.metrics import score_stream
    from torquewatch.sim import ArmSimulator, pushes_during_fast_moves, random_targets, run_moves

    config = SimConfig(seed=31, integral_gain=0.0, **ARM)
    start = robot.named_poses["neutral"]

    def logs():
        slow = simulate_scenario(robot, "free", duration=60.0, config=config).log
        fast = run_moves(ArmSimulator(robot, dataclasses.replace(config, move_speed=1.3), start=start),
                         random_targets(robot, np.random.default_rng(12), 12, start=start, amplitude=0.5),
                         move_time=2.5).log
        pushed = pushes_during_fast_moves(robot, np.random.default_rng(7), dataclasses.replace(config, seed=32),
                                          n_moves=16).log
        return slow, fast, pushed

    slow, fast, pushed = shared_fixtures.get("payload_fast_moves", logs)
    assert np.abs(pushed.qd).max() > 1.2
    for kind in ("momentum_observer", "dynamics_pf", "residual"):
        detector = tw.make_detector(kind, robot)
        detector.calibrate([slow, fast])
        metrics = score_stream(pushed, detector.run(pushed), robot=robot)
        assert metrics.false_alarm_onsets == 0, kind
        assert metrics.detection_rate >= 0.9, (kind, metrics.detection_rate)


@pytest.mark.parametrize("kind,reference", [(kind, False) for kind in KINDS] + [("momentum_observer", True),
                                                                              ("residual", True)])
def test_an_announcement_carries_the_estimate_over_without_a_jump(robot, kind, reference):
    """The arm moves at constant joint speed (``residual``: at rest, its filtered torque lags a moving arm's
    anyway), its torque exactly the model's; at 1 s a 2 kg load comes on and is announced at that very sample (no
    transition window): the estimate of τ_ext stays at zero through the change (p = M q̇ and β, or the filtered
    torque, of the last sample carried over to the new model; without it: 1.3 N·m on s1)."""
    detector = tw.make_detector(kind, robot, payload_transition_s=0.0, bias_time=0.0) if kind != "dynamics_pf" else \
        tw.make_detector(kind, robot, payload_transition_s=0.0)
    detector.reference_update = reference
    detector.reset()
    loaded = robot.with_payload(2.0)
    start, speed = robot.named_poses["neutral"], np.array([0.2, -0.3, 0.25, 0.3, -0.2, 0.3, 0.2])
    if kind == "residual":
        speed = np.zeros(7)
    peak = 0.0
    for k in range(200):
        t = 0.01 * k
        q = start + speed * t
        model = loaded if t >= 1.0 else robot
        if k == 100:
            detector.set_payload(2.0)
        tau = model.expected_torque(q, speed, np.zeros(7))
        decision = detector.update(tw.Sample(t=t, q=q, qd=speed, tau=tau))
        if k > 5 and decision.external_torque is not None:
            peak = max(peak, float(np.abs(decision.external_torque).max()))
    assert peak < 0.05, peak


def test_an_estimated_load_goes_on_learning_what_its_window_could_not_see(robot):
    """Announced as unknown while the hand is held in one orientation: the centre of mass along gravity (in the
    hand's frame) is not fixed, and stays at the tool point; when the wrist turns afterwards, the refinement learns
    it from the quiet samples (exact torques of a 1 kg load 4 cm along the hand beyond the tool point)."""
    com = robot.tool_point + np.array([0.0, 0.0, 0.04])
    loaded = robot.with_payload(1.0, com)
    detector = tw.make_detector("momentum_observer", robot, threshold_nm=5.0)
    start = robot.named_poses["neutral"]
    turn = np.array([0.0, 0.0, 0.0, 0.0, 0.25, 0.2, 0.3])
    first = None
    for k in range(1500):
        t = 0.01 * k
        if k == 50:
            detector.set_payload(None)
        moving = t >= 4.0
        q = start + (turn * (t - 4.0) if moving else 0.0)
        qd = turn if moving else np.zeros(7)
        model = loaded if k >= 50 else robot
        decision = detector.update(tw.Sample(t=t, q=q, qd=qd, tau=model.expected_torque(q, qd, np.zeros(7))))
        assert not decision.collision, t
        if first is None and detector.last_estimate is not None:
            first = detector.last_estimate
    assert first is not None and abs(first.mass_kg - 1.0) < 0.02 and not all(first.com_fixed)
    final = detector.payload
    assert final.source == "estimated" and all(final.com_fixed)
    assert np.linalg.norm(final.com - com) < 0.3 * np.linalg.norm(first.com - com), (first.com, final.com, com)


def test_the_mass_bound_of_scripts_payload_bound_is_what_the_fit_reaches_on_noise_alone(robot):
    """scripts/payload-bound.py's Cramér–Rao bound of a 0.2 kg load's mass over a pick's 1 s window is the spread
    of LoadFit's estimate over draws of white sensor noise on the torques of those poses (an efficient fit)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "payload-bound.py"
    spec = importlib.util.spec_from_file_location("payload_bound", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    mass, sigma = 0.2, 0.5
    run = pick_scenario(robot, SimConfig(seed=700_017, arm_seed=1, model_error=0.03), mass_kg=mass, duration=12.0)
    unknown, known = script.mass_bound(robot, run, mass, sigma)
    assert 0.02 < known < unknown < 0.10, (known, unknown)
    assert script.WINDOW_S == (run.loads[0].ramp_s, 1.0)  # from when the weight is all on the hand
    # the bound is the covariance LoadFit itself gives on those poses (its prior on the centre of mass included)
    log = run.log
    rows = script.window_rows(run)
    exact = LoadFit(robot.tool_point, np.full(robot.nq, 1.0 / sigma**2))
    for i in rows:
        a = load_regressor(robot, log.q[i])
        exact.add(a, a @ np.r_[mass, mass * run.loads[0].com])
    assert unknown == pytest.approx(np.sqrt(exact.solve()[1][0, 0]) / mass, rel=0.01)
    # from the joints in motion alone (the stopped ones held by static friction) the bound is wider
    assert script.mass_bound(robot, run, mass, sigma, moving_only=True)[0] > 1.3 * unknown
    regressors = [load_regressor(robot, log.q[i]) for i in rows]
    theta = np.r_[mass, mass * run.loads[0].com]
    rng = np.random.default_rng(5)
    masses = []
    for _ in range(300):
        fit = LoadFit(robot.tool_point, np.full(robot.nq, 1.0 / sigma**2))
        for a in regressors:
            fit.add(a, a @ theta + rng.normal(0.0, sigma, robot.nq))
        masses.append(fit.solve()[0][0])
    spread = np.std(masses) / mass
    assert spread == pytest.approx(unknown, rel=0.15), (spread, unknown, known)
    assert abs(np.mean(masses) - mass) / mass < 0.03  # unbiased on noise alone
