"""Live ROS 1, end to end against a real ROS master: roscore on a free loopback port, the simulated Baxter
behind its topics (`torquewatch ros-sim`), and the monitor node (`torquewatch ros`).

Needs Debian's ROS 1 packages (`bash scripts/install-system-deps.sh --ros`, then `make ros-path`); elsewhere
these tests skip naming what is missing. In CI (CI=true), where `.ci/run` installs them, a missing package
fails instead of skipping.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torquewatch.ros.ros1 import ros_available

PROBLEM = ros_available() or (None if shutil.which("roscore") else "ros: roscore not found (install ros-core)")
if PROBLEM and os.environ.get("CI", "").lower() == "true":
    raise RuntimeError(f"CI must run the live-ROS tests: {PROBLEM}")
# one xdist worker runs them all (`make test`: -n 2 --dist loadgroup): one roscore and the live run's calibration
# for the session (fixtures of session scope: the worker interleaves other modules), and real-time processes
# that do not compete with each other
pytestmark = [pytest.mark.skipif(PROBLEM is not None, reason=PROBLEM or ""), pytest.mark.xdist_group("ros")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def ros_env(tmp_path_factory):
    home = tmp_path_factory.mktemp("ros_home")
    port = _free_port()
    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_HOME": str(home),
           "ROS_IP": "127.0.0.1", "COLUMNS": "120"}
    core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 30
    while True:
        probe = subprocess.run([sys.executable, "-c", "import rosgraph, sys; sys.exit(not rosgraph.is_master_online())"],
                               env=env, capture_output=True)
        if probe.returncode == 0:
            break
        if time.monotonic() > deadline:
            os.killpg(core.pid, signal.SIGTERM)
            pytest.fail("roscore did not come up within 30 s")
        time.sleep(0.5)
    yield env
    os.killpg(core.pid, signal.SIGINT)
    try:
        core.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(core.pid, signal.SIGKILL)


def _torquewatch(*args):
    return [sys.executable, "-m", "torquewatch", *args]


class _Sim:
    def __init__(self, env, scenario, summary: Path, *args):
        self.summary = summary
        self.process = subprocess.Popen(_torquewatch("ros-sim", "--scenario", scenario, "--summary", str(summary),
                                                     *args),
                                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(2.0)  # registered with the master and publishing

    def stop(self) -> dict:
        self.process.send_signal(signal.SIGINT)
        _, err = self.process.communicate(timeout=30)
        assert self.process.returncode == 0, err
        return json.loads(self.summary.read_text())


def _monitor(env, *args, timeout=180):
    result = subprocess.run(_torquewatch("ros", *args, "--json"), env=env, capture_output=True, text=True,
                            timeout=timeout)
    return result


@pytest.fixture(scope="session")
def live_run(ros_env, tmp_path_factory):
    """A recorded free run of the simulated arm (--no-halt) and a detector calibrated on the bag, as a lab would
    on its own Baxter: (free summary, ros-sim's summary, bag, configuration)."""
    folder = tmp_path_factory.mktemp("live")
    sim = _Sim(ros_env, "free", folder / "sim_free.json")
    free = _monitor(ros_env, "--moves", "8", "--seed", "1", "--no-halt", "--record", str(folder / "free.bag"))
    sim_free = sim.stop()
    assert free.returncode == 0, free.stderr
    calibrate = subprocess.run(_torquewatch("calibrate", str(folder / "free.bag"), "--out", str(folder / "live.json")),
                               env=ros_env, capture_output=True, text=True, timeout=300)
    assert calibrate.returncode == 0, calibrate.stderr
    return json.loads(free.stdout), sim_free, folder / "free.bag", folder / "live.json"


@pytest.fixture(scope="session")
def live_config(live_run):
    return live_run[3]


def test_a_free_run_is_recorded_and_calibrates(ros_env, tmp_path, live_run):
    """The seed's experiment live, first half: a free run (--no-halt) reaches its 8 targets and is recorded as a
    readable bag, on which `calibrate` runs (the fixture)."""
    free_summary, sim_free, bag, config = live_run
    assert free_summary["moves_commanded"] == 8 and free_summary["moves_completed"] == 8
    assert free_summary["halted"] is False
    assert sim_free["targets_reached"] == 8 and sim_free["contact_onset_stamp"] is None
    # the recording is a readable bag with Baxter's topics and the node's decisions
    from rosbags.rosbag1 import Reader

    with Reader(bag) as reader:
        topics = {c.topic for c in reader.connections}
        assert {"/robot/joint_states", "/torquewatch/collision", "/torquewatch/external_torque"} <= topics
        assert reader.message_count > 3 * 2500


@pytest.mark.parametrize("seed", [0, 1])
def test_the_hold_is_caught_during_move_4_and_the_arm_halted(ros_env, tmp_path, live_run, seed):
    """ros-sim's hand grips after the third target (the node drives the moves); the alarm comes during move 4,
    the arm is still within 0.5 s, target 4 is never reached; two seeds of moves, noise and grip."""
    config = live_run[3]
    sim = _Sim(ros_env, "hold_after_move_3", tmp_path / "sim_hold.json", "--seed", str(seed))
    hold = _monitor(ros_env, "--moves", "10", "--seed", str(seed), "--config", str(config))
    sim_hold = sim.stop()
    assert hold.returncode == 0, hold.stderr
    summary = json.loads(hold.stdout)
    assert set(summary) >= {"detector", "moves_commanded", "moves_completed", "collision_detected",
                            "detected_during_move", "halted", "detection_stamp", "latency_ms"}
    assert summary["collision_detected"] and summary["detected_during_move"] == 4 and summary["halted"]
    assert summary["moves_completed"] == 3
    assert sim_hold["targets_reached"] == 3, json.dumps([sim_hold, summary])  # target 4 never reached
    assert sim_hold["contact_onset_stamp"] is not None
    assert sim_hold["contact_onset_stamp"] <= summary["detection_stamp"] + 0.02
    assert sim_hold["still_from_stamp"] is not None
    assert sim_hold["still_from_stamp"] - summary["detection_stamp"] <= 0.5
    # latency is reported (its size is measured by benchmarks, not asserted: these machines are noisy)
    assert 0.0 < summary["latency_ms"]["median"] <= summary["latency_ms"]["p99"]


def test_a_stall_is_reported_and_fails_safe(ros_env, tmp_path):
    """Joint states stop for longer than max_gap: the watchdog reports the stall as a collision (fail-safe)."""
    sim = _Sim(ros_env, "free", tmp_path / "sim.json")
    node = subprocess.Popen(_torquewatch("ros", "--duration", "6", "--json"), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    sim.process.send_signal(signal.SIGSTOP)
    time.sleep(1.0)
    sim.process.send_signal(signal.SIGCONT)
    out, err = node.communicate(timeout=60)
    sim.stop()
    assert node.returncode == 0, err
    summary = json.loads(out)
    assert summary["collision_detected"] and summary["stalls"] == 1
    assert "stall: no joint state" in err


def test_no_master_or_no_arm_is_one_line_and_non_zero(ros_env, tmp_path):
    env = {**ros_env, "ROS_MASTER_URI": f"http://127.0.0.1:{_free_port()}"}
    result = subprocess.run(_torquewatch("ros"), env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "cannot reach the ROS master" in result.stderr
    assert "Traceback" not in result.stderr
    result = subprocess.run(_torquewatch("ros", "--wait", "2"), env=ros_env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 1 and "no message on /robot/joint_states carried the arm's joints" in result.stderr
    assert "Traceback" not in result.stderr


def test_an_interrupted_recording_is_a_readable_bag(ros_env, tmp_path):
    from torquewatch.io import load_samples
    from torquewatch.model import load_robot

    sim = _Sim(ros_env, "free", tmp_path / "sim.json")
    node = subprocess.Popen(_torquewatch("ros", "--no-halt", "--record", str(tmp_path / "cut.bag")), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)
    node.send_signal(signal.SIGINT)
    _, err = node.communicate(timeout=60)
    sim.stop()
    assert node.returncode == 130 and "interrupted (SIGINT)" in err, err
    log = load_samples(tmp_path / "cut.bag", load_robot("baxter_left").joint_names)
    assert log.duration > 1.0


def test_reset_clears_the_alarm_and_the_detector_restarts(ros_env, tmp_path):
    """The uncalibrated detector alarms at once on the spring-loaded arm and reacts (here: comply, Baxter's
    zero-g, torque mode 3 at every sample); a reset on /torquewatch/reset clears the latch, the detector restarts
    and (the model still wrong) alarms again."""
    sim = _Sim(ros_env, "free", tmp_path / "sim.json")
    node = subprocess.Popen(_torquewatch("ros", "--duration", "7", "--json", "--reaction", "comply"), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.5)
    subprocess.run(["rostopic", "pub", "-1", "/torquewatch/reset", "std_msgs/Empty", "{}"], env=ros_env,
                   capture_output=True, timeout=30)
    out, err = node.communicate(timeout=60)
    sim_summary = sim.stop()
    assert node.returncode == 0, err
    summary = json.loads(out)
    assert summary["resets"] == 1 and summary["alarms"] == 2 and summary["halted"]
    assert summary["reaction"] == "comply" and sim_summary["commands"]["torque"] > 300
    assert sim_summary["commands"]["position"] == 0


PROGRAM = str(Path(__file__).resolve().parents[1] / "scripts" / "streaming-user-program.py")
GATE_REMAP = "/robot/limb/left/joint_command:=/torquewatch/limb/left/joint_command"


class _UserProgram:
    """A user's program streaming its targets the way baxter_interface does (scripts/streaming-user-program.py)."""

    def __init__(self, env, *args):
        self.process = subprocess.Popen([sys.executable, PROGRAM, *args], env=env, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)

    def stop(self) -> dict:
        self.process.send_signal(signal.SIGINT)
        out, err = self.process.communicate(timeout=30)
        assert self.process.returncode == 0, err
        return json.loads(out.strip().splitlines()[-1])


def test_behind_the_gate_the_halt_holds_while_the_user_program_streams(ros_env, tmp_path, live_config):
    """A push while the user's program streams its moves through the gate: the alarm halts the arm, re-sent at
    every sample; the program's commands are dropped from then on and the arm stays within 0.02 rad of where it
    was halted (from 2 s after the alarm, once the push and the arm's momentum are over)."""
    sim = _Sim(ros_env, "push", tmp_path / "sim.json", "--push-every", "100", "--push-start", "5")
    program = _UserProgram(ros_env, "--targets", "20", "--duration", "30", GATE_REMAP)
    node = _monitor(ros_env, "--config", str(live_config), "--gate", "--duration", "8")
    streamed = program.stop()
    sim_summary = sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert summary["collision_detected"] and summary["halted"] and summary["gate"]
    assert summary["forwarded_commands"] > 20 and summary["gated_commands"] > 200
    assert streamed["commands_sent"] >= summary["gated_commands"]
    assert summary["other_commanders"] == [] and not summary["halt_overridden"]
    assert summary["max_deviation_after_alarm_rad"] is not None and summary["max_deviation_after_alarm_rad"] <= 0.02
    # the halt is re-sent at every sample (100 Hz) until the node stops, not once
    node_commands = sim_summary["commands_by_caller"]["/torquewatch"] - summary["forwarded_commands"]
    halted_for = sim_summary["last_command_stamp_by_caller"]["/torquewatch"] - summary["detection_stamp"]
    assert halted_for > 3.0 and node_commands >= 0.8 * 100 * halted_for
    assert "/user_program" not in sim_summary["commands_by_caller"]  # it only ever spoke to the gate
    # once the node has stopped, nothing commands the arm: Baxter's 0.2 s command timeout holds it
    assert sim_summary["timeouts"] >= 1


def test_without_the_gate_the_other_commander_is_named_and_the_override_reported(ros_env, tmp_path, live_config):
    """The user's program on Baxter's own topic overrides the halt: the node names it, reports the halt as
    overridden and (--escalate) stops the arm with /robot/set_super_stop."""
    sim = _Sim(ros_env, "push", tmp_path / "sim.json", "--push-every", "100", "--push-start", "5")
    program = _UserProgram(ros_env, "--targets", "20", "--duration", "30")
    node = _monitor(ros_env, "--config", str(live_config), "--escalate", "--duration", "8")
    program.stop()
    sim_summary = sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert summary["collision_detected"] and summary["gated_commands"] == 0
    assert summary["other_commanders"] == ["/user_program"]
    assert summary["halt_overridden"] and summary["escalated"]
    assert "the halt was overridden" in node.stderr and "other commanders of /robot/limb/left/joint_command" in node.stderr
    assert sim_summary["disabled_stamp"] is not None


def test_a_user_program_that_moves_on_at_once_still_gets_the_grip(ros_env, tmp_path, live_config):
    """ros-sim's hand grips at the third target however the commands come: here a program that moves on as soon
    as a target is reached, behind the gate; the alarm comes, the gate drops the program's commands."""
    sim = _Sim(ros_env, "hold_after_move_3", tmp_path / "sim.json", "--seed", "1")
    program = _UserProgram(ros_env, "--targets", "6", "--duration", "40", "--seed", "3", GATE_REMAP)
    node = _monitor(ros_env, "--config", str(live_config), "--gate", "--duration", "14")
    program.stop()
    sim_summary = sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert sim_summary["targets_reached"] >= 3 and sim_summary["grip_stamp"] is not None
    assert summary["collision_detected"] and summary["detection_stamp"] >= sim_summary["grip_stamp"]
    assert summary["gated_commands"] > 0 and not summary["halt_overridden"]


LISTENER = """
import json, signal, sys, threading, rospy
from std_msgs.msg import Bool, UInt8
counts = {"collision": 0, "collision_true": 0, "level": {}}
lock = threading.Lock()
def on_collision(m):
    with lock:
        counts["collision"] += 1
        counts["collision_true"] += bool(m.data)
def on_level(m):
    with lock:
        counts["level"][str(m.data)] = counts["level"].get(str(m.data), 0) + 1
rospy.init_node("listener", anonymous=True, disable_signals=True)
rospy.Subscriber("/torquewatch/collision", Bool, on_collision, queue_size=1000)
rospy.Subscriber("/torquewatch/level", UInt8, on_level, queue_size=1000)
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
print("ready", flush=True)
stop.wait(120)
rospy.signal_shutdown("done")
print(json.dumps(counts), flush=True)
"""


def test_started_before_the_robot_it_waits_records_everything_and_replays_as_it_ran(ros_env, tmp_path):
    """A lab starts the node before the robot: it waits (WARN, naming the topic), then monitors from the first
    joint state; /torquewatch/collision and /torquewatch/level come at every sample; the recording holds the
    node's reactions, decisions, levels, contact and diagnostics, and replaying it gives the live alarm onsets."""
    from rosbags.highlevel import AnyReader

    from torquewatch.io.bags import REACTION_CALLERID, typestore

    listener = subprocess.Popen([sys.executable, "-c", LISTENER], env=ros_env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "ready"
    bag = tmp_path / "live.bag"
    node = subprocess.Popen(_torquewatch("ros", "--duration", "9", "--json", "--record", str(bag)), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)  # no robot yet
    sim = _Sim(ros_env, "free", tmp_path / "sim.json")
    out, err = node.communicate(timeout=60)
    sim.stop()
    listener.send_signal(signal.SIGINT)
    heard = json.loads(listener.communicate(timeout=30)[0].strip().splitlines()[-1])
    assert node.returncode == 0, err
    summary = json.loads(out)
    assert "waiting for /robot/joint_states" in err
    assert summary["samples"] > 300 and summary["collision_detected"]  # uncalibrated: the s1 spring alarms
    # published at every sample (a listener may miss the first few while it connects)
    assert summary["samples"] - 20 <= heard["collision"] <= summary["samples"]
    assert sum(heard["level"].values()) == heard["collision"] and heard["level"].get("2", 0) >= heard["collision_true"]
    # latency: a real callback takes time; the header stamp is earlier than the receipt
    assert 0.02 < summary["latency_ms"]["median"] <= summary["stamp_latency_ms"]["median"]
    # its size is measured by benchmarks, not asserted here: a loaded CI machine delays a callback by many ms
    assert summary["latency_ms"]["median"] <= summary["latency_ms"]["p99"]
    assert summary["stamp_latency_ms"]["median"] <= summary["stamp_latency_ms"]["p99"]
    with AnyReader([bag], default_typestore=typestore()) as reader:
        topics = {c.topic for c in reader.connections}
        assert {"/robot/joint_states", "/torquewatch/collision", "/torquewatch/level", "/torquewatch/contact",
                "/torquewatch/diagnostics", "/robot/limb/left/joint_command"} <= topics
        reactions = [c for c in reader.connections if c.topic == "/robot/limb/left/joint_command"
                     and c.ext.callerid == REACTION_CALLERID]
        assert reactions and sum(c.msgcount for c in reactions) > 100
        live = []
        previous = False
        states = [c for c in reader.connections if c.topic == "/torquewatch/collision"]
        for _, timestamp, raw in reader.messages(connections=states):
            value = bool(reader.deserialize(raw, "std_msgs/msg/Bool").data)
            if value and not previous:
                live.append(timestamp * 1e-9)
            previous = value
    replay = subprocess.run(_torquewatch("replay", str(bag), "--json"), env=ros_env, capture_output=True, text=True,
                            timeout=120)
    assert replay.returncode == 0, replay.stderr
    replayed = [d["stamp"] for d in json.loads(replay.stdout)["detections"]]
    assert summary["alarms"] == 1 and len(live) >= 1
    np.testing.assert_allclose(replayed, live, rtol=0, atol=1e-6)  # (epoch stamps: no relative tolerance)


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for {pid}")


@pytest.mark.slow
def test_soak_ten_minutes_at_1khz_in_bounded_memory(ros_env, tmp_path):
    """The node against ros-sim at 1 kHz for 10 minutes, its resident memory sampled every 10 s: after the first
    minute it grows by at most 5 MB (no per-sample list anywhere in the live path)."""
    minutes = float(os.environ.get("TORQUEWATCH_SOAK_MINUTES", "10"))
    sim = _Sim(ros_env, "push", tmp_path / "sim.json", "--rate", "1000")
    node = subprocess.Popen(_torquewatch("ros", "--json", "--no-halt", "--duration", str(60 * minutes + 5)),
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = []
    started = time.monotonic()
    while node.poll() is None and time.monotonic() - started < 60 * minutes:
        time.sleep(10.0)
        if node.poll() is None:
            samples.append((time.monotonic() - started, _rss_mb(node.pid)))
    out, err = node.communicate(timeout=120)
    sim.stop()
    assert node.returncode == 0, err
    summary = json.loads(out)
    assert summary["samples"] > 0.5 * 1000 * 60 * minutes  # it kept up with most of the stream
    after_first_minute = [rss for t, rss in samples if t >= 60.0]
    growth = max(after_first_minute) - after_first_minute[0]
    print(f"soak: {summary['samples']} samples, RSS {after_first_minute[0]:.1f} -> {max(after_first_minute):.1f} MB; "
          f"latency {summary['latency_ms']}, stamp latency {summary['stamp_latency_ms']}")
    assert growth <= 5.0, samples


def test_comply_lets_go_of_the_hand_live(ros_env, tmp_path, live_run):
    """The hold after move 3 with --reaction comply: the node floats the arm in Baxter's torque mode, on its
    calibrated model against Baxter's own gravity compensation (/robot/limb/left/gravity_compensation_torques),
    and what the hand feels falls to a fraction of the force at the alarm."""
    sim = _Sim(ros_env, "hold_after_move_3", tmp_path / "sim.json")
    node = _monitor(ros_env, "--moves", "10", "--seed", "0", "--config", str(live_run[3]), "--reaction", "comply")
    sim_summary = sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert summary["collision_detected"] and summary["detected_during_move"] == 4 and summary["reaction"] == "comply"
    assert sim_summary["commands"]["torque"] > 100
    print(f"comply live: max {sim_summary['max_contact_force_n']:.1f} N, at the end {sim_summary['contact_force_n']:.1f} N")
    assert sim_summary["max_contact_force_n"] > 3.0
    assert sim_summary["contact_force_n"] <= max(1.0, 0.2 * sim_summary["max_contact_force_n"])


def test_only_monitoring_behind_the_gate_forwards_every_command(ros_env, tmp_path, live_config):
    """--no-halt only monitors: the gate stays open after the alarm (nothing else would command the arm)."""
    sim = _Sim(ros_env, "push", tmp_path / "sim.json", "--push-every", "100", "--push-start", "5")
    program = _UserProgram(ros_env, "--targets", "20", "--duration", "30", GATE_REMAP)
    node = _monitor(ros_env, "--config", str(live_config), "--gate", "--no-halt", "--duration", "7")
    program.stop()
    sim_summary = sim.stop()
    assert node.returncode == 0, node.stderr
    summary = json.loads(node.stdout)
    assert summary["collision_detected"] and not summary["halted"]
    assert summary["gated_commands"] == 0 and summary["forwarded_commands"] > 300
    # all of them reached the arm (but the last few in flight when the node shut down)
    assert sim_summary["commands_by_caller"]["/torquewatch"] >= 0.95 * summary["forwarded_commands"]


def test_a_load_announced_live_takes_effect_and_an_unknown_one_is_estimated(ros_env, tmp_path, live_config):
    """The user's program announces on /torquewatch/payload (geometry_msgs/Inertia): first a load of unknown mass
    (m NaN), which the node's detector estimates (the simulated hand holds nothing: after payload_wait_s without a
    load, about 0 kg, published on /torquewatch/payload_estimate) without an alarm; then 0.5 kg, which takes effect
    at once: the hand holds no such load, and the detector, expecting it, alarms."""
    sim = _Sim(ros_env, "free", tmp_path / "sim.json")
    node = subprocess.Popen(_torquewatch("ros", "--config", str(live_config), "--no-halt", "--duration", "16",
                                         "--json"), env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    echo = subprocess.Popen(["rostopic", "echo", "-n", "1", "/torquewatch/payload_estimate"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    subprocess.run(["rostopic", "pub", "-1", "/torquewatch/payload", "geometry_msgs/Inertia",
                    "{m: .nan, com: {x: .nan, y: .nan, z: .nan}}"], env=ros_env, capture_output=True, timeout=30)
    announced = time.time()
    time.sleep(5.0)  # (rostopic pub -1 returns some 3 s after it published)
    second = time.time()
    subprocess.run(["rostopic", "pub", "-1", "/torquewatch/payload", "geometry_msgs/Inertia",
                    "{m: 0.5, com: {x: .nan, y: .nan, z: .nan}}"], env=ros_env, capture_output=True, timeout=30)
    out, err = node.communicate(timeout=60)
    sim.stop()
    assert node.returncode == 0, err
    summary = json.loads(out)
    assert summary["payload_announcements"] == 2, summary
    estimate = summary["payload_estimate"]
    assert estimate is not None and abs(estimate["mass_kg"]) < 0.15, estimate  # the simulated hand is empty
    assert summary["payload"]["mass_kg"] == 0.5 and summary["payload"]["source"] == "announced"
    assert summary["collision_detected"] and summary["detection_stamp"] >= second - 0.5
    echoed, _ = echo.communicate(timeout=30)
    assert "m:" in echoed
