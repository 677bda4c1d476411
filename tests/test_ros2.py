"""Live ROS 2 over DDS (cyclonedds), end to end.

Three independent definitions of the ROS 2 wire meet here: torquewatch's own message types
(`torquewatch.ros.ros2_msgs`), `rosbags`' (its type store, from the ROS 2 .msg files), and Atostek's `ros2-client`
(pure Rust on RustDDS, its own DDS and its own message structs: `tests/ros2_peer`, built with the machine's cargo
from the committed Cargo.lock). Without cargo the peer's tests skip naming it; in CI (CI=true) they fail instead.

Every live test runs on a DDS domain of its own (ROS_DOMAIN_ID), so that runs do not hear each other.
"""

import dataclasses
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torquewatch.ros import ros2_msgs as msg

ROOT = Path(__file__).resolve().parents[1]
PEER_DIR = ROOT / "tests" / "ros2_peer"
IN_CI = os.environ.get("CI", "").lower() == "true"
# real-time processes: one xdist worker runs them all, after each other
pytestmark = pytest.mark.xdist_group("ros2")
_domains = itertools.count(100 + os.getpid() % 50 * 2)


def _domain_env() -> dict:
    return {**os.environ, "ROS_DOMAIN_ID": str(next(_domains)), "COLUMNS": "120"}


def _torquewatch(*args):
    return [sys.executable, "-m", "torquewatch", *args]


# -- the types: CDR bytes equal rosbags' serialization --------------------------------------------------------------
def _examples():
    header = msg.Header(stamp=msg.Time(sec=1_798_000_000, nanosec=123_456_789), frame_id="panda_link5")
    names = [f"panda_joint{i}" for i in range(1, 8)]
    yield msg.JointState(header=header, name=names, position=[0.1 * i for i in range(7)],
                         velocity=[-0.01 * i for i in range(7)], effort=[1.5, -2.25, 3.0, 0.0, 1e-3, 7.0, -1.0])
    yield msg.JointState(header=header, name=names, position=[0.0] * 7, velocity=[], effort=[0.5] * 7)
    yield msg.Bool(data=True)
    yield msg.UInt8(data=2)
    yield msg.Empty()
    yield msg.WrenchStamped(header=header, wrench=msg.Wrench(force=msg.Vector3(1.0, -2.0, 3.5),
                                                             torque=msg.Vector3(0.0, 0.25, -0.5)))
    yield msg.Inertia(m=0.3, com=msg.Vector3(0.0, 0.01, 0.05), ixx=1e-4, iyy=2e-4, izz=3e-4)
    yield msg.Marker(header=header, ns="torquewatch", id=3, type=msg.Marker.ARROW, action=msg.Marker.ADD,
                     pose=msg.Pose(orientation=msg.Quaternion(0.0, 0.0, 0.0, 1.0)),
                     scale=msg.Vector3(0.01, 0.02, 0.03), color=msg.ColorRGBA(1.0, 0.0, 0.0, 1.0),
                     lifetime=msg.Duration(sec=2, nanosec=5), frame_locked=True,
                     points=[msg.Point(0.1, 0.2, 0.3), msg.Point(0.4, 0.5, 0.6)], text="push")
    yield msg.DiagnosticArray(header=header, status=[
        msg.DiagnosticStatus(level=2, name="torquewatch: monitor", message="stall", hardware_id="panda",
                             values=[msg.KeyValue("gap_s", "0.25")]),
        msg.DiagnosticStatus(level=1, name="torquewatch: monitor", message="waiting", hardware_id="panda")])
    yield msg.JointTrajectory(header=msg.Header(), joint_names=names, points=[
        msg.JointTrajectoryPoint(positions=[0.1] * 7, time_from_start=msg.Duration(sec=0, nanosec=100_000_000)),
        msg.JointTrajectoryPoint(positions=[0.2] * 7, velocities=[0.0] * 7,
                                 time_from_start=msg.Duration(sec=1, nanosec=0))])


def _same(ours, theirs, path="") -> None:
    """Every field of our message equals rosbags' (recursively, by name)."""
    for f in dataclasses.fields(ours):
        mine, other = getattr(ours, f.name), getattr(theirs, f.name)
        where = f"{path}.{f.name}"
        if dataclasses.is_dataclass(mine):
            _same(mine, other, where)
        elif isinstance(mine, list) and mine and dataclasses.is_dataclass(mine[0]):
            assert len(mine) == len(other), where
            for k, (a, b) in enumerate(zip(mine, other)):
                _same(a, b, f"{where}[{k}]")
        elif isinstance(mine, list):
            assert list(np.asarray(other).tolist()) == pytest.approx(mine) if mine and isinstance(mine[0], float) \
                else list(other) == mine, where
        else:
            assert other == pytest.approx(mine) if isinstance(mine, float) else other == mine, where


@pytest.mark.parametrize("distro", ["jazzy", "humble"])
@pytest.mark.parametrize("example", list(_examples()), ids=lambda m: type(m).__name__)
def test_the_cdr_bytes_equal_rosbags_serialization(example, distro):
    """Each message type the node uses: rosbags (its own definitions of the ROS 2 types) reads our bytes to the
    same values and writes exactly the same bytes back; and our types read rosbags' bytes."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    name = msg.ros_type_name(type(example))
    ours = example.serialize()
    assert ours[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian (XCDR1), as rmw_cyclonedds writes it
    theirs = store.deserialize_cdr(ours, name)
    _same(example, theirs)
    again = bytes(store.serialize_cdr(theirs, name))
    assert again == ours
    assert type(example).deserialize(again) == example


def test_type_names_and_type_hashes_are_those_of_ros2():
    """DDS type names as rmw names them; the Jazzy type hash in USER_DATA is rosbags' RIHS01 of the same type."""
    from rosbags.typesys import Stores, get_typestore

    from torquewatch.ros.ros2 import _type_hash

    store = get_typestore(Stores.ROS2_JAZZY)
    for cls, ros_name in msg.ROS_TYPE_NAMES.items():
        package, kind, name = ros_name.split("/")
        assert cls.__idl_typename__ == f"{package}::{kind}::dds_::{name}_"
        assert _type_hash(cls, "jazzy") == store.hash_rihs01(ros_name)
        assert _type_hash(cls, "humble") is None
    # the well-known Jazzy hash of sensor_msgs/msg/JointState
    assert _type_hash(msg.JointState, "jazzy") == \
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"


# -- QoS: what the node reads and writes matches what ROS 2 publishers and subscribers offer --------------------------
def test_joint_states_are_read_from_reliable_best_effort_and_transient_local_publishers():
    """The node's reader (best-effort, volatile, keep-last) takes JointState from publishers of every common QoS;
    what it writes (reliable) reaches reliable and best-effort readers alike."""
    from cyclonedds.core import Policy, Qos
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    from torquewatch.ros.ros2 import Ros2Context

    domain = next(_domains)
    node = Ros2Context("torquewatch_qos_test", domain_id=domain)
    other = Ros2Context("publisher", domain_id=domain)
    received = []
    node.reader("/joint_states", msg.JointState, lambda m: received.append(m.header.frame_id), qos="sensor")
    collision = node.writer("/torquewatch/collision", msg.Bool)
    node.start()
    topic = Topic(other.participant, "rt/joint_states", msg.JointState)
    xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
    offered = {"reliable": [Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.Volatile],
               "best_effort": [Policy.Reliability.BestEffort, Policy.Durability.Volatile],
               "transient_local": [Policy.Reliability.Reliable(duration(milliseconds=100)),
                                   Policy.Durability.TransientLocal]}
    writers = {kind: DataWriter(other.participant, topic, qos=Qos(xcdr1, Policy.History.KeepLast(10), *policies))
               for kind, policies in offered.items()}
    bool_topic = Topic(other.participant, "rt/torquewatch/collision", msg.Bool)
    readers = {kind: DataReader(other.participant, bool_topic, qos=Qos(xcdr1, policy, Policy.History.KeepLast(10)))
               for kind, policy in (("reliable", Policy.Reliability.Reliable(duration(milliseconds=100))),
                                    ("best_effort", Policy.Reliability.BestEffort))}
    time.sleep(1.0)  # discovery
    for kind, writer in writers.items():
        for _ in range(3):
            writer.write(msg.JointState(header=msg.Header(frame_id=kind)))
    collision.write(msg.Bool(data=True))
    deadline = time.monotonic() + 5
    got = {kind: [] for kind in readers}
    while time.monotonic() < deadline and (set(received) != set(offered) or not all(got.values())):
        for kind, reader in readers.items():
            got[kind] += [s.data for s in reader.take(N=10)]
        time.sleep(0.05)
    node.close()
    other.close()
    assert set(received) == set(offered)
    assert all(values == [True] for values in got.values()), got


# -- the ros2-client peer -----------------------------------------------------------------------------------------------
def _cargo() -> str | None:
    found = shutil.which("cargo")
    if found:
        return found
    home = Path(os.environ.get("CARGO_HOME", Path.home() / ".cargo")) / "bin" / "cargo"
    return str(home) if home.exists() else None


@pytest.fixture(scope="session")
def peer() -> Path:
    """The ros2-client peer, built (once; cargo keeps it) from the committed Cargo.lock."""
    cargo = _cargo()
    if cargo is None:
        if IN_CI:
            pytest.fail("CI must run the ros2-client peer's tests: cargo not found")
        pytest.skip("the ros2-client peer needs cargo (Rust) to build: not found")
    built = subprocess.run([cargo, "build", "--release", "--locked", "--quiet"], cwd=PEER_DIR, capture_output=True,
                           text=True, timeout=1800)
    if built.returncode != 0:
        message = f"cargo could not build the ros2-client peer:\n{built.stderr[-3000:]}"
        if IN_CI:
            pytest.fail(message)
        pytest.skip(message)
    return PEER_DIR / "target" / "release" / "torquewatch-ros2-peer"


def _write_csv(path: Path, log, joint_names, start_t: float = 0.0) -> None:
    keep = log.t >= start_t
    with path.open("w") as f:
        f.write(",".join(["t", *joint_names]) + "\n")
        for t, q, qd, tau in zip(log.t[keep], log.q[keep], log.qd[keep], log.tau[keep]):
            f.write(",".join(repr(float(v)) for v in (t, *q, *qd, *tau)) + "\n")


@pytest.fixture(scope="session")
def panda_sim_config(tmp_path_factory) -> Path:
    """momentum_observer calibrated on 40 s of the simulated Panda's free motion at Franka's 1 kHz (arm seed 2: the
    arm the peer's tests stream; other seeds of motion and contacts)."""
    folder = tmp_path_factory.mktemp("panda")
    free = folder / "free.npz"
    simulated = subprocess.run(_torquewatch("simulate", "--robot", "panda", "--rate", "1000", "--scenario", "free",
                                            "--duration", "40", "--seed", "1", "--arm-seed", "2", "--out", str(free)),
                               capture_output=True, text=True, timeout=600)
    assert simulated.returncode == 0, simulated.stderr
    config = folder / "panda.json"
    calibrated = subprocess.run(_torquewatch("calibrate", str(free), "--robot", "panda", "--out", str(config)),
                                capture_output=True, text=True, timeout=600)
    assert calibrated.returncode == 0, calibrated.stderr
    return config


def _play(peer: Path, csv: Path, config: Path, *, node_s: float, linger_s: float) -> tuple[dict, dict]:
    """The node (``ros2 --config``, for ``node_s`` s) and the peer playing ``csv`` on a domain of their own:
    (what the peer heard, the node's summary)."""
    env = _domain_env()
    node = subprocess.Popen(_torquewatch("ros2", "--robot", "panda", "--config", str(config), "--duration",
                                         str(node_s), "--json"), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    played = subprocess.run([str(peer), "--input", str(csv), "--linger", str(linger_s)], env=env,
                            capture_output=True, text=True, timeout=120)
    out, err = node.communicate(timeout=60)
    assert played.returncode == 0, played.stderr
    assert node.returncode == 0, err
    return json.loads(played.stdout), json.loads(out)


def test_the_node_catches_a_push_in_the_peers_stream_and_the_peer_gets_the_halt(peer, panda_sim_config, tmp_path):
    """The peer (ros2-client) is the robot: it streams a simulated Panda's joint states at 1 kHz, pushed at 2 s
    (a seed the calibration never saw); the node detects the push, and the peer receives the collision, the
    contact and the halting trajectory (one point at the measured position, the arm's joints by name), re-sent
    while the alarm is latched; ros2-client's graph (ros_discovery_info) shows the node."""
    from torquewatch.model import load_robot
    from torquewatch.sim import SimConfig
    from torquewatch.sim.scenarios import simulate_scenario

    robot = load_robot("panda")
    run = simulate_scenario(robot, "push", duration=7.0, config=SimConfig(seed=5, arm_seed=2, rate_hz=1000.0))
    log = run.log
    csv = tmp_path / "push.csv"
    _write_csv(csv, log, robot.joint_names, start_t=1.0)  # (the simulated arm settles in its first second)
    onsets = log.t[np.flatnonzero(np.diff(log.contact.astype(int)) == 1) + 1]
    assert onsets[0] == pytest.approx(2.0, abs=0.01)
    heard, summary = _play(peer, csv, panda_sim_config, node_s=14, linger_s=1.0)
    assert heard["sent"] == int(np.sum(log.t >= 1.0))
    # the joint states are read best effort, as ROS 2 publishes them: with other tests on the 2 cores a message may
    # be lost on the way, and every one lost but a last is a gap in the stamps (the 1 kHz target, none dropped, is
    # the benchmark's on a quiet machine)
    assert summary["samples"] >= 0.99 * heard["sent"]
    assert summary["samples"] + summary["dropped_samples"] >= heard["sent"] - 1
    assert summary["dropped_samples"] <= 0.01 * summary["samples"]
    # the first alarm: the push at 2 s, within 100 ms, nothing before it
    first_t = summary["detection_stamp"] - heard["epoch"] + heard["t0"]
    assert onsets[0] <= first_t <= onsets[0] + 0.1, (first_t, onsets)
    assert heard["first_collision"] is not None and heard["collision_true"] > 100
    alarm_index = int(np.searchsorted(log.t[log.t >= 1.0], first_t - 1e-6))
    assert heard["first_collision"]["after_sample"] >= alarm_index
    assert heard["levels"].get("2", 0) > 100 and heard["levels"].get("0", 0) > 500
    assert heard["contacts"] and heard["contacts"][0]["frame_id"] in robot.link_names
    assert 0.5 < np.linalg.norm(heard["contacts"][0]["force"]) < 100.0  # (the estimate at the alarm's sample)
    # the halt, the ros2_control way: one point at the measured position, re-sent while latched
    trajectories = heard["trajectories"]
    assert len(trajectories) > 50
    first = trajectories[0]
    assert first["joint_names"] == list(robot.joint_names) and len(first["points"]) == 1
    assert first["points"][0]["time_from_start"] == pytest.approx(0.1)
    q_alarm = log.q[log.t >= 1.0][alarm_index]
    assert np.max(np.abs(np.array(first["points"][0]["positions"]) - q_alarm)) < 1e-9
    # the same halt while the stream lasts (when it stops, the stall's fail-safe holds the last measured position)
    streaming = [t for t in trajectories if t["after_sample"] < heard["sent"]]
    assert len(streaming) > 50 and all(t["points"] == first["points"] for t in streaming)
    assert "/torquewatch" in heard["nodes_seen"]
    assert any("overridden" in d for d in heard["diagnostics"])  # the recording goes on moving: it is reported
    print(f"peer: alarm {1000 * (first_t - onsets[0]):.0f} ms after the push; stamp → publish "
          f"{summary['stamp_latency_ms']}; {len(trajectories)} halting trajectories")


def test_without_a_push_the_peers_stream_raises_no_alarm(peer, panda_sim_config, tmp_path):
    """The same peer and node on contact-free motion of the simulated Panda (another seed): no alarm, no halt."""
    from torquewatch.model import load_robot
    from torquewatch.sim import SimConfig
    from torquewatch.sim.scenarios import simulate_scenario

    robot = load_robot("panda")
    log = simulate_scenario(robot, "free", duration=8.0, config=SimConfig(seed=9, arm_seed=2, rate_hz=1000.0)).log
    csv = tmp_path / "free.csv"
    _write_csv(csv, log, robot.joint_names, start_t=1.0)
    # (the peer stops listening 0.1 s after its last sample: before the node's stall watchdog, 0.2 s, speaks)
    heard, summary = _play(peer, csv, panda_sim_config, node_s=12, linger_s=0.1)
    # (best-effort on 2 shared cores: a few samples may be lost, counted as dropped)
    assert heard["sent"] > 6000 and summary["samples"] >= 0.99 * heard["sent"]
    assert summary["samples"] + summary["dropped_samples"] >= heard["sent"] - 2
    # no alarm while the stream lasted (after it, the stall's fail-safe: collision_detected with a stall fault)
    assert summary["alarms"] == 0 and summary["alarm_stamps"] == [] and heard["collision_true"] == 0
    assert heard["collision_false"] >= summary["samples"] - 5 and heard["trajectories"] == []


# -- end to end against ros2-sim -----------------------------------------------------------------------------------
class _Process:
    def __init__(self, args, env, settle: float = 0.0):
        self.process = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(settle)

    def stop(self) -> str:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        out, err = self.process.communicate(timeout=60)
        assert self.process.returncode == 0, err
        return out


def _sim(env, scenario, summary: Path):
    return _Process(_torquewatch("ros2-sim", "--robot", "panda", "--scenario", scenario, "--summary", str(summary)),
                    env, settle=2.0)


def _program(env, *args):
    return _Process([sys.executable, str(ROOT / "scripts" / "ros2-user-program.py"), "--robot", "panda", *args], env)


GATED = "/torquewatch/joint_trajectory_controller/joint_trajectory"


@pytest.fixture(scope="session")
def live2(tmp_path_factory):
    """A recorded free run of ros2-sim's Panda driven by a user's program (MCAP bag), and a detector calibrated
    on it, as a lab would on its own arm: (node summary, bag, configuration)."""
    folder = tmp_path_factory.mktemp("live2")
    env = _domain_env()
    sim = _sim(env, "free", folder / "sim_free.json")
    program = _program(env, "--targets", "8", "--move-s", "2.5", "--duration", "25")
    bag = folder / "free"
    node = subprocess.run(_torquewatch("ros2", "--robot", "panda", "--no-halt", "--duration", "23", "--record",
                                       str(bag), "--json"), env=env, capture_output=True, text=True, timeout=120)
    program.stop()
    sim.stop()
    assert node.returncode == 0, node.stderr
    config = folder / "live2.json"
    calibrated = subprocess.run(_torquewatch("calibrate", str(bag), "--robot", "panda", "--out", str(config)),
                                capture_output=True, text=True, timeout=600)
    assert calibrated.returncode == 0, calibrated.stderr
    return json.loads(node.stdout), bag, config


def test_a_free_run_is_recorded_as_an_mcap_bag_and_calibrates(live2):
    """Everything the node read and wrote is in the bag (MCAP), with the robot's stream at 1 kHz."""
    from rosbags.highlevel import AnyReader

    summary, bag, config = live2
    assert not summary["collision_detected"] and summary["samples"] > 20_000
    assert summary["rate_hz"] == pytest.approx(1000.0, rel=0.01)
    assert summary["other_commanders"] == ["/torquewatch_user_program"]
    assert list(bag.glob("*.mcap")) and (bag / "metadata.yaml").exists()
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgcount for c in reader.connections}
    assert topics["/joint_states"] == summary["samples"]
    assert topics["/torquewatch/collision"] == topics["/torquewatch/level"] == summary["samples"]
    assert topics["/joint_trajectory_controller/joint_trajectory"] > 300
    assert json.loads(config.read_text())["calibration"]["thresholds"]


def _gated_hold(config: Path, folder: Path, *node_args: str) -> tuple[dict, dict]:
    """ros2-sim's hold scenario, a user's program streaming behind the gate, and the node (``--gate`` and
    ``node_args``) on a domain of their own: (the node's summary, ros2-sim's)."""
    env = _domain_env()
    sim = _sim(env, "hold", folder / "sim.json")
    program = _program(env, "--targets", "8", "--move-s", "2.5", "--duration", "30", "--topic", GATED)
    node = subprocess.run(_torquewatch("ros2", "--robot", "panda", "--config", str(config), "--gate", *node_args,
                                       "--json"), env=env, capture_output=True, text=True, timeout=120)
    program.stop()
    sim.stop()
    assert node.returncode == 0, node.stderr
    return json.loads(node.stdout), json.loads((folder / "sim.json").read_text())


def test_the_hold_is_caught_behind_the_gate_and_the_arm_halted(live2, tmp_path):
    """ros2-sim's hand grips the forearm once the arm reached its third target; the user's program streams its
    trajectories behind the gate all along. The node catches the hold, halts the controller (one-point
    trajectory), drops the program's trajectories from then on, and 1 s later the arm is within 0.02 rad of the
    hold. The recording replays to the same alarm."""
    _, _, config = live2
    bag = tmp_path / "hold"
    summary, simulated = _gated_hold(config, tmp_path, "--duration", "18", "--record", str(bag))
    assert simulated["grip_stamp"] is not None and summary["collision_detected"]
    delay = summary["detection_stamp"] - simulated["contact_onset_stamp"]
    assert 0.0 <= delay <= 0.3, delay
    assert summary["alarm_stamps"] == [summary["detection_stamp"]]  # one alarm, latched
    assert summary["forwarded_commands"] > 10 and summary["gated_commands"] > 10
    assert summary["other_commanders"] == [] and not summary["halt_overridden"]
    hold = np.array(simulated["last_trajectory"]["points"][-1])
    stamps, path = np.array(simulated["path_stamps"]), np.array(simulated["path"])
    after = path[np.searchsorted(stamps, summary["detection_stamp"] + 1.0)]
    assert np.max(np.abs(after - hold)) <= 0.02
    assert np.max(np.abs(path[-1] - hold)) <= 0.02
    # the recording replays as it ran
    replayed = subprocess.run(_torquewatch("replay", str(bag), "--robot", "panda", "--config", str(config),
                                           "--json"), capture_output=True, text=True, timeout=300)
    assert replayed.returncode == 0, replayed.stderr
    assert json.loads(replayed.stdout)["first_detection_stamp"] == pytest.approx(summary["detection_stamp"],
                                                                                 abs=1e-6)
    print(f"ros2 hold: caught {1000 * delay:.0f} ms after the grip's first force; {summary['gated_commands']} "
          f"gated; stamp → publish {summary['stamp_latency_ms']}, {summary['dropped_samples']} dropped")


def test_retract_lets_go_of_the_hand(live2, tmp_path):
    """The same hold with --reaction retract: the node sends the travelled path in reverse as one trajectory;
    the arm backs away along it and what the hand feels falls to a fraction of the force at the alarm."""
    _, _, config = live2
    summary, simulated = _gated_hold(config, tmp_path, "--reaction", "retract", "--duration", "16")
    assert summary["collision_detected"] and summary["reaction"] == "retract"
    first = simulated["last_trajectory"]
    assert first is not None
    print(f"retract live: max {simulated['max_contact_force_n']:.1f} N, at the end "
          f"{simulated['contact_force_n']:.1f} N")
    assert simulated["max_contact_force_n"] > 3.0
    assert simulated["contact_force_n"] <= max(1.0, 0.3 * simulated["max_contact_force_n"])


# -- the JointTrajectoryController's rules, in ros2-sim and in the node's playback ---------------------------------
def test_a_trajectory_replaces_the_last_and_the_arm_holds_at_its_end():
    """ros2-sim's follower (ArmSimulator.follow_path) and the node's playback of other writers' trajectories
    (TrajectoryPlayback): through the points at their times, a new trajectory taking over from where the
    setpoint is, holding at the last point; malformed trajectories rejected."""
    from torquewatch.model import load_robot
    from torquewatch.ros.ros2 import TrajectoryPlayback, joint_trajectory
    from torquewatch.samples import InputError
    from torquewatch.sim import ArmSimulator, SimConfig

    robot = load_robot("ur5")
    sim = ArmSimulator(robot, SimConfig(seed=0, rate_hz=500.0))
    for _ in range(250):
        sim.advance()
    start = sim.data.qpos.copy()
    first = start + np.array([0.3, -0.2, 0.2, 0.0, 0.1, 0.0])
    sim.follow_path(np.array([1.0]), first[None, :])
    for _ in range(250):  # 0.5 s: half way
        sim.advance()
    assert np.allclose(sim.setpoint, 0.5 * (start + first), atol=1e-3)
    second = start - 0.1
    sim.follow_path(np.array([0.5, 1.0]), np.vstack([start, second]))  # replaces it, from where the setpoint is
    for _ in range(1000):
        sim.advance()
    assert np.allclose(sim.setpoint, second) and np.max(np.abs(sim.data.qpos - second)) < 0.02
    with pytest.raises(InputError, match="times"):
        sim.follow_path(np.array([1.0, 0.5]), np.vstack([start, second]))

    playback = TrajectoryPlayback(robot.joint_names)
    assert playback.at(0.0) is None
    names = list(reversed(robot.joint_names))  # by name, in any order
    message = joint_trajectory(tuple(names), np.array([1.0, 2.0]), np.vstack([first[::-1], second[::-1]]))
    assert playback.take(message, 10.0, start)
    assert np.allclose(playback.at(10.5), 0.5 * (start + first)) and np.allclose(playback.at(11.5), 0.5 * (first + second))
    assert np.allclose(playback.at(99.0), second)
    bad = joint_trajectory(tuple(names[:-1]), np.array([1.0]), np.zeros((1, 5)))
    assert not playback.take(bad, 12.0, start)  # another arm's joints
    backwards = joint_trajectory(tuple(names), np.array([2.0, 1.0]), np.vstack([first, second]))
    assert not playback.take(backwards, 12.0, start)
    assert np.allclose(playback.at(99.0), second)  # the rejected ones changed nothing


def test_a_ur5_streams_at_500_hz_and_the_node_keeps_up():
    """ros2-sim's UR5 at the rate of a UR's RTDE (500 Hz), the node on its joint states (other joint names
    than the Panda's), uncalibrated, no alarm while the arm holds."""
    env = _domain_env()
    sim = _Process(_torquewatch("ros2-sim", "--robot", "ur5", "--scenario", "free"), env, settle=1.5)
    node = subprocess.run(_torquewatch("ros2", "--robot", "ur5", "--no-halt", "--duration", "4", "--json"), env=env,
                          capture_output=True, text=True, timeout=60)
    sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert summary["rate_hz"] == pytest.approx(500.0, rel=0.01) and summary["samples"] > 1500
    assert summary["skipped_messages"] == 0 and summary["alarms"] == 0


def test_bad_options_and_no_robot_are_one_line_and_non_zero():
    """Refused before anything starts: comply (no torque interface), a domain out of range; and with no robot on
    the domain, --wait-s ends the node with the topic it waited for."""
    env = _domain_env()
    for args, expected in ((("--reaction", "comply"), "reaction"), (("--domain-id", "300"), "domain_id"),
                           (("--joint-states", "joint_states"), "joint_states")):
        result = subprocess.run(_torquewatch("ros2", "--robot", "panda", *args), env=env, capture_output=True,
                                text=True, timeout=60)
        assert result.returncode == 1 and expected in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
    waited = subprocess.run(_torquewatch("ros2", "--robot", "panda", "--wait-s", "1.5"), env=env, capture_output=True,
                            text=True, timeout=60)
    assert waited.returncode == 1 and "no message on /joint_states" in waited.stderr, waited.stderr
    assert "Traceback" not in waited.stderr


def test_samples_missing_from_the_stream_are_counted_and_a_stall_fails_safe(peer, panda_sim_config, tmp_path):
    """The peer's stream with 1, 2 and 3 samples left out (after the first second) and then silence: the node
    counts 6 dropped samples in 3 gaps, and when the stream stops for longer than max_gap (0.2 s) its watchdog
    reports collision and holds the arm at its last measured position (a one-point trajectory)."""
    from torquewatch.model import load_robot
    from torquewatch.sim import SimConfig
    from torquewatch.sim.scenarios import simulate_scenario

    robot = load_robot("panda")
    log = simulate_scenario(robot, "free", duration=4.0, config=SimConfig(seed=12, arm_seed=2, rate_hz=1000.0)).log
    keep = log.t >= 1.0
    for start, n in ((2000, 1), (2500, 2), (3000, 3)):
        keep[start:start + n] = False
    csv = tmp_path / "gaps.csv"
    _write_csv(csv, log.select(keep), robot.joint_names)
    heard, summary = _play(peer, csv, panda_sim_config, node_s=8, linger_s=1.0)
    assert summary["alarms"] == 0 and summary["stalls"] == 1 and summary["fault"].startswith("stall")
    received_all = summary["samples"] == heard["sent"]
    if received_all:  # (best-effort: a sample lost on the way would be one more)
        assert summary["dropped_samples"] == 6 and summary["gaps"] == 3
    else:
        assert summary["dropped_samples"] >= 6 and summary["gaps"] >= 3
    assert heard["collision_true"] > 10  # the watchdog's, after the stream stopped
    holds = [t for t in heard["trajectories"] if t["after_sample"] == heard["sent"]]
    assert holds and len(holds[0]["points"]) == 1
    last_q = log.select(keep).q[-1]
    assert np.max(np.abs(np.array(holds[0]["points"][0]["positions"]) - last_q)) < 1e-9
