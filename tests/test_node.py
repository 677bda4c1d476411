"""The live node's logic without any middleware (`torquewatch.ros.node.MonitorNode` behind a recording fake
transport): the gate across resets and stalls, the override's thresholds and its re-arming after a reset, the
escalation, other commanders looked for again at an alarm, gaps in the stamps, a reset's measured path."""

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.reaction import Reaction
from torquewatch.ros.node import OVERRIDE_AFTER_S, OVERRIDE_RAD, MonitorNode, StampGaps

from scripted_detector import ScriptedDetector


class _Fake:
    """A transport that keeps what the node sends."""

    topic_joint_states, topic_command, topic_gate = "/joint_states", "/cmd", "/gate"

    def __init__(self):
        self.t = 0.0
        self.decisions, self.commands, self.diagnostics, self.stops = [], [], [], 0
        self.commanders: list[str] = []
        self.asked = 0

    def now(self):
        return self.t

    def shutdown_requested(self):
        return False

    def publish_decision(self, stamp, collision, level):
        self.decisions.append((stamp, collision, level))

    def publish_external_torque(self, stamp, external, names):
        pass

    def publish_command(self, command, stamp, *, reaction=True):
        self.commands.append((stamp, command))

    def publish_contact(self, decision, stamp):
        pass

    def publish_diagnostic(self, text, level):
        self.diagnostics.append((level, text))

    def publish_payload_estimate(self, payload, stamp):
        pass

    def super_stop(self):
        self.stops += 1
        return "stopped"

    def other_commanders(self):
        self.asked += 1
        return list(self.commanders)


@pytest.fixture(scope="module")
def baxter():
    return tw.load_robot("baxter_left")


def _node(robot, *, on=1.0, off=1e9, **options):
    detector = ScriptedDetector(robot, on=on, off=off, contact=on)  # contact level only with the collision
    transport = _Fake()
    node = MonitorNode(robot, detector, transport=transport, **options)
    return node, transport


def _feed(node, transport, t, q):
    transport.t = t
    names = node.names
    return node.on_joint_state(names, list(q), [0.0] * len(q), [0.0] * len(q), t, 0.0)


def test_the_gate_closes_at_the_alarm_opens_at_reset_and_stays_closed_in_a_stall(baxter):
    node, transport = _node(baxter, gate=True, on=1.0, off=1.5)
    q = baxter.named_poses["neutral"]
    forwarded = []
    for k in range(100):  # 0 … 0.99 s: the gate is open
        _feed(node, transport, 0.01 * k, q)
    assert node.on_gated_command(q, lambda: forwarded.append(1))
    _feed(node, transport, 1.0, q)  # the alarm
    assert not node.on_gated_command(q, lambda: forwarded.append(2))
    for k in range(101, 200):
        _feed(node, transport, 0.01 * k, q)  # the detector is quiet again: the alarm stays latched
    assert not node.on_gated_command(q, lambda: forwarded.append(3))
    node.on_reset()
    _feed(node, transport, 2.0, q)  # the reset takes effect at the next sample
    assert node.on_gated_command(q, lambda: forwarded.append(4))
    node._watch(1e9, 0.0, q, 0.2)  # a stall (no joint state for longer than max_gap)
    assert not node.on_gated_command(q, lambda: forwarded.append(5))
    assert forwarded == [1, 4]
    assert node.summary()["gated_commands"] == 3 and node.summary()["forwarded_commands"] == 2


@pytest.mark.parametrize("deviation, after, overridden", [
    (OVERRIDE_RAD * 1.2, OVERRIDE_AFTER_S + 0.1, True),   # beyond 0.05 rad, after 1 s: overridden
    (OVERRIDE_RAD * 0.8, OVERRIDE_AFTER_S + 0.5, False),  # within 0.05 rad
    (OVERRIDE_RAD * 3.0, OVERRIDE_AFTER_S - 0.2, False),  # before 1 s: the contact may still deflect the servo
])
def test_an_override_is_more_than_0_05_rad_from_the_hold_from_1_s_after_the_alarm(baxter, deviation, after, overridden):
    node, transport = _node(baxter, escalate=True, on=1.0)
    q = baxter.named_poses["neutral"].copy()
    _feed(node, transport, 0.99, q)
    _feed(node, transport, 1.0, q)  # the alarm: the hold is here
    moved = q.copy()
    moved[1] += deviation
    _feed(node, transport, 1.0 + after, moved)
    assert node.summary()["halt_overridden"] is overridden


def test_a_second_override_after_a_reset_is_reported_and_escalated_again(baxter):
    node, transport = _node(baxter, escalate=True, on=1.0)
    q = baxter.named_poses["neutral"].copy()
    moved = q.copy()
    moved[0] += 0.2
    _feed(node, transport, 0.99, q)
    _feed(node, transport, 1.0, q)
    _feed(node, transport, 2.5, moved)
    assert node._overridden_pending
    node._overridden_pending = False  # what the spin loop does with the pending override
    node._report_override()
    assert transport.stops == 1 and sum(level == 2 and "overridden" in t for level, t in transport.diagnostics) == 1
    node.on_reset()
    for t in (3.0, 3.01, 3.02):          # reset: the detector restarts; the scripted one alarms again
        _feed(node, transport, t, moved)
    assert node.monitor.alarm is not None and node.monitor.alarm.t >= 3.0
    back = moved.copy()
    back[0] -= 0.2
    _feed(node, transport, 4.5, back)    # overridden again: re-armed by the reset
    assert node._overridden_pending
    node._report_override()
    assert transport.stops == 2
    assert sum(level == 2 and "overridden" in t for level, t in transport.diagnostics) == 2


def test_other_commanders_are_looked_for_again_at_an_alarm(baxter):
    """A program started after the node is named when the alarm comes (the spin loop asks again)."""
    node, transport = _node(baxter, on=1.0)
    node._commanders_pending = False
    node._check_commanders()            # at the start: nobody else
    assert node.summary()["other_commanders"] == []
    transport.commanders = ["/late_program"]
    q = baxter.named_poses["neutral"]
    _feed(node, transport, 0.5, q)
    assert not node._commanders_pending
    _feed(node, transport, 1.0, q)      # the alarm asks for them again
    assert node._commanders_pending
    node._commanders_pending = False
    node._check_commanders()
    assert node.summary()["other_commanders"] == ["/late_program"]
    assert any("/late_program" in text for _, text in transport.diagnostics)


def test_a_reset_forgets_the_measured_path_so_a_second_retract_goes_back_from_the_new_hold(baxter):
    node, transport = _node(baxter, reaction=Reaction("retract", retract_s=0.3), on=1.0, off=1.05)
    start = baxter.named_poses["neutral"].copy()
    for k in range(100):
        q = start.copy()
        q[0] += 0.001 * k               # moving before the first alarm
        _feed(node, transport, 0.01 * k, q)
    _feed(node, transport, 1.0, start + np.array([0.1, 0, 0, 0, 0, 0, 0]))
    node.on_reset()
    here = start + np.array([0.1, 0, 0, 0, 0, 0, 0])
    node.detector._params["on"], node.detector._params["off"] = 1.2, 1e9
    for k in range(101, 120):
        _feed(node, transport, 0.01 * k, here)  # at rest after the reset
    _feed(node, transport, 1.2, here)           # the second alarm
    target = node.monitor.reaction_state.retract_target
    assert np.max(np.abs(target - here)) < 1e-9  # back along the path since the reset: it has stood still


def test_stamp_gaps_count_dropped_samples():
    gaps = StampGaps(learn=10)
    stamps = [0.001 * k for k in range(30)] + [0.001 * k for k in range(33, 40)] + [0.0404, 0.0415]
    for stamp in stamps:
        gaps.add(stamp)
    assert gaps.period == pytest.approx(0.001)
    assert gaps.dropped == 3 and gaps.gaps == 1  # 30, 31, 32 missing; 1.4 periods of jitter is not a gap


def test_the_commanded_angles_reach_the_detector_behind_the_gate_too(baxter):
    """What the controller follows (ROS 2: the trajectory played back) is the detector's q_cmd, gate or not; the
    commands of other nodes on the arm's topic are not, behind the gate (there, only the forwarded ones are)."""
    node, transport = _node(baxter, gate=True, on=1e9)
    q = baxter.named_poses["neutral"]
    node.on_command(q + 0.2)          # another node on the arm's topic: ignored behind the gate
    _feed(node, transport, 0.0, q)
    assert getattr(node.detector, "last_q_cmd", None) is None
    node.set_commanded(q + 0.1)
    _feed(node, transport, 0.01, q)
    np.testing.assert_allclose(node.detector.last_q_cmd, q + 0.1)
