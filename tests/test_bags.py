"""ROS 1 bags with Baxter's topics: roundtrip, name matching, replay, bad files."""

import numpy as np
import pytest

import torquewatch as tw
from torquewatch.io import load_samples, read_bag, write_bag
from torquewatch.io.bags import BAXTER_JOINT_ORDER, JOINT_STATES, typestore
from torquewatch.samples import UnreadableFileError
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
    with pytest.raises(UnreadableFileError, match="not a readable bag"):
        read_bag(tmp_path / "junk.bag", robot.joint_names)
    (tmp_path / "noise.bag").write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(UnreadableFileError, match="not a ROS 1 bag"):
        read_bag(tmp_path / "noise.bag", robot.joint_names)
    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names)
    with pytest.raises(tw.InputError, match="has no topic /robot/joint_states_left"):
        read_bag(path, robot.joint_names, states_topic="/robot/joint_states_left")
    ur5 = tw.load_robot("ur5")
    with pytest.raises(tw.InputError, match="no message on /robot/joint_states .* carries all of the robot's joints "
                                            r"\(missing elbow_joint, .*shoulder_pan_joint"):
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


def _write_states(path, store, topic, rows, *, ros2=False, storage=None):
    """A bag with ``rows`` of (stamp s, names, position, velocity, effort) on ``topic``."""
    if ros2:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9, storage_plugin=storage)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with writer:
        connection = writer.add_connection(topic, JointState.__msgtype__, typestore=store)
        for i, (stamp, names, position, velocity, effort) in enumerate(rows):
            sec = int(stamp)
            message = JointState(header=Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))),
                                               frame_id="") if ros2 else
                                 Header(seq=i, stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))),
                                        frame_id=""),
                                 name=list(names), position=np.asarray(position, float),
                                 velocity=np.asarray(velocity, float), effort=np.asarray(effort, float))
            raw = store.serialize_cdr(message, JointState.__msgtype__) if ros2 else \
                store.serialize_ros1(message, JointState.__msgtype__)
            writer.write(connection, int(round(stamp * 1e9)), raw)
    return path


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bags_replay_and_calibrate_any_robot(tmp_path, storage):
    """A Panda's ROS 2 bag (/joint_states, names in another order): replay and calibrate like a ROS 1 bag."""
    import json
    import subprocess
    import sys

    from rosbags.rosbag2 import StoragePlugin
    from rosbags.typesys import Stores, get_typestore
    from torquewatch.sim import simulate_scenario

    panda = tw.load_robot("panda")
    log = simulate_scenario(panda, "free", duration=30.0, config=SimConfig(seed=1, arm_seed=0)).log
    names = tuple(reversed(panda.joint_names)) + ("panda_finger_joint1",)
    order = [panda.joint_names.index(n) for n in names[:-1]]
    rows = [(1.7e9 + log.t[i], names, [*log.q[i, order], 0.04], [*log.qd[i, order], 0.0], [*log.tau[i, order], 0.0])
            for i in range(len(log))]
    store = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    # a first JointState topic that lacks the arm's joints: the one that carries them all is chosen
    bag = tmp_path / f"panda_{storage}"
    from rosbags.rosbag2 import Writer

    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with Writer(bag, version=9, storage_plugin=plugin) as writer:
        gripper = writer.add_connection("/gripper/joint_states", JointState.__msgtype__, typestore=store)
        states = writer.add_connection("/joint_states", JointState.__msgtype__, typestore=store)
        for stamp, n, p, v, e in rows:
            sec = int(stamp)
            header = Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id="")
            writer.write(gripper, int(stamp * 1e9), store.serialize_cdr(JointState(
                header=header, name=["panda_finger_joint1"], position=np.array([0.04]), velocity=np.zeros(1),
                effort=np.zeros(1)), JointState.__msgtype__))
            writer.write(states, int(stamp * 1e9), store.serialize_cdr(JointState(
                header=header, name=list(n), position=np.asarray(p), velocity=np.asarray(v), effort=np.asarray(e)),
                JointState.__msgtype__))
    read = load_samples(bag, panda.joint_names)
    assert len(read) == len(log) and read.q_cmd is None
    np.testing.assert_allclose(read.q, log.q)
    np.testing.assert_allclose(read.tau, log.tau)
    np.testing.assert_allclose(read.t - read.t[0], log.t - log.t[0], atol=1e-6)

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                              timeout=600)

    calibrated = cli("calibrate", str(bag), "--robot", "panda", "--out", str(tmp_path / "panda.json"))
    assert calibrated.returncode == 0, calibrated.stderr
    replay = cli("replay", str(bag), "--robot", "panda", "--config", str(tmp_path / "panda.json"), "--json")
    assert replay.returncode == 0, replay.stderr
    assert json.loads(replay.stdout)["samples"] == len(log)
    wrong = cli("replay", str(bag), "--robot", "panda", "--topic", "/gripper/joint_states")
    assert wrong.returncode == 1 and "missing panda_joint1" in wrong.stderr


def test_truncated_ros1_bag_replays_its_intact_chunks(robot, pushed, tmp_path):
    import subprocess
    import sys

    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[:int(0.6 * len(data))])  # the index (at the end) and the last chunks are gone
    log = read_bag(cut, robot.joint_names)
    assert 0.5 * len(pushed) < len(log) < 0.65 * len(pushed)
    np.testing.assert_array_equal(log.q, pushed.q[:len(log)])
    np.testing.assert_array_equal(log.q_cmd, pushed.q_cmd[:len(log)])
    result = subprocess.run([sys.executable, "-m", "torquewatch", "replay", str(cut), "--json"], capture_output=True,
                            text=True, timeout=600, env={**__import__("os").environ, "COLUMNS": "200"})
    assert result.returncode == 0, result.stderr
    assert "is truncated" in result.stderr and "whole chunk(s), then inside chunk" in result.stderr
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"\x00\x01garbage" * 100)
    result = subprocess.run([sys.executable, "-m", "torquewatch", "replay", str(garbage)], capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 2 and "not a ROS 1 bag" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_a_bag_cut_inside_its_only_chunk_replays_every_whole_message_before_the_cut(robot, pushed, tmp_path,
                                                                                     compression, caplog):
    """A copy cut short inside the last (here: the only) chunk: every message record before the cut is read
    (compressed chunks as far as they decompress), with one warning in words, no Python repr."""
    import logging

    path = write_bag(tmp_path / "one.bag", pushed, joint_names=robot.joint_names, chunk_bytes=1 << 30,
                     compression=compression)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[:int(0.7 * len(data))])
    if compression == "bz2":  # bz2 gives up its data in whole blocks of 900 kB: none of this chunk decompresses
        with pytest.raises(UnreadableFileError) as failure:
            read_bag(cut, robot.joint_names)
        assert "Header could not be read from file" in str(failure.value) and "('" not in str(failure.value)
        return
    with caplog.at_level(logging.WARNING, logger="torquewatch.io.bags"):
        log = read_bag(cut, robot.joint_names)
    floor = 0.6 if compression is None else 0.3  # lz4 gives up its data in blocks
    assert floor * len(pushed) < len(log) <= len(pushed)
    np.testing.assert_array_equal(log.q, pushed.q[:len(log)])
    warning = " ".join(r.getMessage() for r in caplog.records)
    assert "inside chunk 1" in warning and "('" not in warning and "',)" not in warning
    if compression is None:  # every whole record before the cut: only the one it cuts is lost
        assert len(log) >= int(0.7 * len(pushed)) - 2


def test_messages_without_the_arm_are_skipped_velocities_estimated_commands_unknown(robot, tmp_path, caplog):
    """Some messages lack the arm's joints (skipped, counted), some lack velocities (estimated for those samples
    only), and no command is known before the first one (NaN in the log, None in the samples)."""
    store = typestore()
    names = BAXTER_JOINT_ORDER
    index = [names.index(n) for n in robot.joint_names]
    rows = []
    for k in range(300):
        t = 100.0 + 0.01 * k
        position = np.zeros(len(names))
        position[index] = robot.named_poses["neutral"] + 0.1 * np.sin(t)
        velocity = np.zeros(len(names))
        velocity[index] = 0.1 * np.cos(t)
        effort = np.ones(len(names))
        if k % 10 == 5:  # the head only
            rows.append((t, ("head_pan",), [0.0], [0.0], [0.0]))
            continue
        rows.append((t, names, position, velocity if k % 7 else [], effort))
    path = _write_states(tmp_path / "mixed.bag", store, JOINT_STATES, rows)
    import logging

    with caplog.at_level(logging.WARNING):
        log = read_bag(path, robot.joint_names)
    assert len(log) == 270
    assert "skipped 30 message(s)" in caplog.text
    truth = 0.1 * np.cos(log.t)
    np.testing.assert_allclose(log.qd, np.tile(truth[:, None], robot.nq), atol=2e-3)
    assert log.q_cmd is None
    head_only = _write_states(tmp_path / "head.bag", store, JOINT_STATES, [r for r in rows if len(r[1]) == 1])
    with pytest.raises(tw.InputError, match="missing left_e0, left_e1"):
        read_bag(head_only, robot.joint_names)


def test_unknown_command_before_the_first_one(robot, pushed, tmp_path):
    from rosbags.rosbag1 import Writer

    path = write_bag(tmp_path / "run.bag", pushed, joint_names=robot.joint_names)
    log = read_bag(path, robot.joint_names)
    # drop the first 50 commands: those samples have no command yet
    store = typestore()
    trimmed = tmp_path / "late.bag"
    from rosbags.rosbag1 import Reader

    with Reader(path) as reader, Writer(trimmed) as writer:
        connections = {c.topic: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        seen = 0
        for connection, timestamp, raw in reader.messages():
            if connection.topic != JOINT_STATES:
                seen += 1
                if seen <= 50:
                    continue
            writer.write(connections[connection.topic], timestamp, raw)
    late = read_bag(trimmed, robot.joint_names)
    assert np.isnan(late.q_cmd[:50]).all() and not np.isnan(late.q_cmd[50:]).any()
    assert late.sample(10).q_cmd is None and late.sample(60).q_cmd is not None
    np.testing.assert_array_equal(late.q_cmd[50:], log.q_cmd[50:])
    # seed_pf with the seed's commanded prior does not judge a sample whose command is unknown
    decisions = tw.make_detector("seed_pf", robot, prior="commanded").run(late)
    assert not any(d.evaluated for d in decisions[:50]) and not any(d.fault for d in decisions)


def _two_state_topics(path, robot, log, topics):
    """A bag with the same arm on two JointState topics (the second with the torques doubled), interleaved."""
    from rosbags.rosbag1 import Writer

    store = typestore()
    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with Writer(path) as writer:
        connections = [writer.add_connection(topic, JointState.__msgtype__, typestore=store) for topic in topics]
        for i in range(len(log)):
            stamp = 1_700_000_000.0 + float(log.t[i])
            for k, connection in enumerate(connections):
                header = Header(seq=i, stamp=Time(sec=int(stamp), nanosec=int(round((stamp % 1) * 1e9))),
                                frame_id="")
                message = JointState(header=header, name=list(robot.joint_names), position=log.q[i],
                                     velocity=log.qd[i], effort=log.tau[i] * (1 + k))
                writer.write(connection, int(round(stamp * 1e9)), store.serialize_ros1(message, JointState.__msgtype__))
    return path


@pytest.mark.parametrize("topics", [("/robot/joint_states_filtered", "/robot/joint_states"),
                                    ("/arm/joint_states", "/other/joint_states")])
def test_of_two_joint_state_topics_with_the_arm_the_reader_takes_the_first(robot, pushed, tmp_path, topics):
    """/robot/joint_states when it carries the arm, else the first such topic in the bag; never the last."""
    path = _two_state_topics(tmp_path / "two.bag", robot, pushed, topics)
    log = read_bag(path, robot.joint_names)
    expected = 2.0 if topics[1] == JOINT_STATES else 1.0  # the second topic's torques are doubled
    np.testing.assert_allclose(log.tau, expected * pushed.tau)
    np.testing.assert_allclose(read_bag(path, robot.joint_names, states_topic=topics[1]).tau, 2.0 * pushed.tau)


def test_replay_does_not_take_the_monitors_own_reactions_as_commands(robot, pushed, tmp_path):
    """A recording of the live node holds its reactions on Baxter's command topic under REACTION_CALLERID: they are
    not the arm's commanded motion, and q_cmd comes from the other commands only (as the live node reads it)."""
    from rosbags.rosbag1 import Writer

    from torquewatch.io.bags import REACTION_CALLERID

    store = typestore()
    JointState = store.types["sensor_msgs/msg/JointState"]
    JointCommand = store.types["baxter_core_msgs/msg/JointCommand"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    path = tmp_path / "live.bag"
    with Writer(path) as writer:
        states = writer.add_connection(JOINT_STATES, JointState.__msgtype__, typestore=store)
        user = writer.add_connection("/robot/limb/left/joint_command", JointCommand.__msgtype__, typestore=store,
                                     callerid="/user_program")
        reaction = writer.add_connection("/robot/limb/left/joint_command", JointCommand.__msgtype__,
                                         typestore=store, callerid=REACTION_CALLERID)
        for i in range(200):
            stamp = 1_700_000_000.0 + 0.01 * i
            ns = int(round(stamp * 1e9))
            header = Header(seq=i, stamp=Time(sec=int(stamp), nanosec=int(round((stamp % 1) * 1e9))), frame_id="")
            writer.write(states, ns, store.serialize_ros1(JointState(
                header=header, name=list(robot.joint_names), position=pushed.q[i], velocity=pushed.qd[i],
                effort=pushed.tau[i]), JointState.__msgtype__))
            writer.write(user, ns, store.serialize_ros1(JointCommand(
                mode=1, command=np.full(7, 0.1), names=list(robot.joint_names)), JointCommand.__msgtype__))
            if i >= 100:  # the node's halt from sample 100 on
                writer.write(reaction, ns + 1, store.serialize_ros1(JointCommand(
                    mode=1, command=np.full(7, -0.5), names=list(robot.joint_names)), JointCommand.__msgtype__))
    log = read_bag(path, robot.joint_names)
    np.testing.assert_array_equal(log.q_cmd, np.full((200, 7), 0.1))
