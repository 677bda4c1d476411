"""ROS 1 bags with Baxter's topics: roundtrip, name matching, replay, bad files."""

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.io import load_samples, read_bag, write_bag
from torquewatch.io.bags import BAXTER_JOINT_ORDER, JOINT_STATES, typestore
from torquewatch.sim import ArmSimulator, PushSpec, SimConfig, random_targets, run_moves


@pytest.fixture(scope="module")
def robot():
    return tw.load_robot("baxter_left")


@pytest.fixture(scope="module")
def pushed(robot):
    sim = ArmSimulator(robot, SimConfig(seed=12))
    targets = random_targets(robot, np.random.default_rng(12), 2, start=robot.named_poses["neutral"])
    return run_moves(sim, targets, pushes=(PushSpec(5, np.array([0.05, 0.05, 0.0]), np.array([0.0, 0.0, -30.0]),
                                                    3.0, 0.4),)).log


def test_roundtrip_in_baxters_joint_order(robot, pushed, tmp_path):
    from rosbags.rosbag1 import Reader

    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names)
    store = typestore()
    with Reader(path) as reader:
        assert {c.topic for c in reader.connections} == {JOINT_STATES, "/robot/limb/left/joint_command"}
        connection = next(c for c in reader.connections if c.topic == JOINT_STATES)
        _, _, raw = next(reader.messages(connections=[connection]))
        message = store.deserialize_ros1(raw, connection.msgtype)
    assert tuple(message.name) == BAXTER_JOINT_ORDER  # all 17 joints, not in kinematic order
    log = read_bag(path, robot.joint_names)
    assert len(log) == len(pushed)
    np.testing.assert_array_equal(log.q, pushed.q)
    np.testing.assert_array_equal(log.tau, pushed.tau)
    np.testing.assert_array_equal(log.qd, pushed.qd)
    np.testing.assert_array_equal(log.q_cmd, pushed.q_cmd)
    np.testing.assert_allclose(log.t - log.t[0], pushed.t - pushed.t[0], atol=1e-6)


def test_replaying_a_bag_finds_what_the_log_shows(robot, pushed, tmp_path):
    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names, t0=1000.0)
    from_bag = tw.make_detector("momentum_observer", robot).run(load_samples(path, robot.joint_names))
    from_log = tw.make_detector("momentum_observer", robot).run(pushed)
    assert [d.collision for d in from_bag] == [d.collision for d in from_log]
    assert any(d.collision for d in from_bag)
    np.testing.assert_allclose([d.score for d in from_bag], [d.score for d in from_log], rtol=1e-6, atol=1e-6)


def test_bag_errors(robot, pushed, tmp_path):
    with pytest.raises(tw.InputError, match="bag: no such file"):
        read_bag(tmp_path / "missing.bag", robot.joint_names)
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(tw.InputError, match="not a readable ROS 1 bag"):
        read_bag(tmp_path / "junk.bag", robot.joint_names)
    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names)
    with pytest.raises(tw.InputError, match="has no topic /robot/joint_states_left"):
        read_bag(path, robot.joint_names, states_topic="/robot/joint_states_left")
    ur5 = tw.load_robot("ur5")
    with pytest.raises(tw.InputError, match="joint_names: /robot/joint_states lacks shoulder_pan_joint"):
        read_bag(path, ur5.joint_names)


def test_bag_without_velocities_or_commands(robot, pushed, tmp_path):
    bare = tw.SampleLog(t=pushed.t, q=pushed.q, tau=pushed.tau, joint_names=robot.joint_names)
    log = read_bag(write_bag(tmp_path / "bare.bag", bare, joint_names=robot.joint_names), robot.joint_names)
    assert log.qd is None and log.q_cmd is None
    decisions = tw.make_detector("residual", robot).run(log)  # differentiates q instead
    assert any(d.collision for d in decisions)


def test_cli_simulate_bag_and_replay(tmp_path):
    import json
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                              timeout=600)

    made = cli("simulate", "--scenario", "hold", "--duration", "12", "--bag", str(tmp_path / "hold.bag"))
    assert made.returncode == 0, made.stderr
    result = cli("replay", str(tmp_path / "hold.bag"), "--json")
    assert result.returncode == 0, result.stderr
    replay = json.loads(result.stdout)
    assert replay["samples"] == 1200 and replay["detections"]
    assert replay["first_detection_stamp"] > 1.6e9  # the messages' header time
    both = cli("simulate", "--out", str(tmp_path / "a.npz"), "--bag", str(tmp_path / "a.bag"))
    assert both.returncode == 1 and "give one of --out FILE.npz or --bag FILE.bag" in both.stderr
