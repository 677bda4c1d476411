"""The live ROS 2 benchmark at a robot's rate (``torquewatch bench --ros2-live S``): ros2-sim streams the
simulated arm's ``/joint_states`` at its rate (Panda: Franka's 1 kHz) for ``S`` s; the monitor node with the
default detector and, in the same run on the same stream, the transport's floor — a bare reader in its own
process that takes each JointState and publishes a Bool at once, nothing else — report their latencies (receipt →
publish, header stamp → publish: median, p99) and the samples they missed (gaps in the stamps). The ratio of the
two p99s is what the node adds to what DDS and Python cost alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

__all__ = ["run_live_benchmark"]


def _floor(seconds: float) -> dict:
    """The bare reader: JointState in (best-effort), Bool out, latencies and gaps as the node measures them."""
    from . import ros2_msgs as msg
    from .node import StampGaps
    from .ros2 import Ros2Context, domain_id_from_env

    context = Ros2Context("torquewatch_floor", domain_id=domain_id_from_env(None))
    writer = context.writer("/torquewatch_floor/collision", msg.Bool)
    receipt, stamp_latency = [], []
    gaps = StampGaps()

    def on_joint_state(message) -> None:
        received = time.perf_counter()
        stamp = message.header.stamp.to_sec()
        writer.write(msg.Bool(data=False))
        receipt.append(1000.0 * (time.perf_counter() - received))
        stamp_latency.append(1000.0 * (time.time() - stamp))
        gaps.add(stamp)

    context.reader("/joint_states", msg.JointState, on_joint_state, qos="sensor", depth=100)
    context.start()
    time.sleep(seconds)
    context.close()
    return {"samples": len(receipt), "latency_ms": _quantiles(receipt), "stamp_latency_ms": _quantiles(stamp_latency),
            **gaps.summary()}


def _quantiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p99": None}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def run_live_benchmark(seconds: float = 60.0, robot: str = "panda", detector: str | None = None) -> dict:
    """Run the benchmark (see the module docstring) on a DDS domain of its own; returns the node's and the floor's
    figures and their ratio."""
    from ..detect import DEFAULT_DETECTOR, make_detector
    from ..model import load_robot
    from .ros2 import run_ros2_node

    if not seconds > 0:
        raise ValueError("seconds: expected > 0")
    env = {**os.environ, "ROS_DOMAIN_ID": os.environ.get("TORQUEWATCH_BENCH_DOMAIN", "231")}
    previous = os.environ.get("ROS_DOMAIN_ID")
    sim = subprocess.Popen([sys.executable, "-m", "torquewatch", "ros2-sim", "--robot", robot, "--scenario", "free"],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    floor = subprocess.Popen([sys.executable, "-m", "torquewatch.ros.live_bench", "--floor", str(seconds + 1.0)],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    try:
        time.sleep(2.0)
        model = load_robot(robot)
        summary, _ = run_ros2_node(model, make_detector(detector or DEFAULT_DETECTOR, model), duration=seconds,
                                   halt=False, node_name="torquewatch_bench")
        out, err = floor.communicate(timeout=seconds + 60)
        if floor.returncode != 0:
            raise RuntimeError(f"the floor reader failed: {err[-2000:]}")
        reference = json.loads(out)
    finally:
        if previous is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = previous
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
        if floor.poll() is None:
            floor.kill()
    node = {key: summary[key] for key in ("samples", "latency_ms", "stamp_latency_ms", "rate_hz", "dropped_samples",
                                          "gaps", "max_interval_ms")}
    node["detector"] = summary["detector"]
    ratio = None
    if node["stamp_latency_ms"]["p99"] and reference["stamp_latency_ms"]["p99"]:
        ratio = node["stamp_latency_ms"]["p99"] / reference["stamp_latency_ms"]["p99"]
    return {"benchmark": "ros2_live", "robot": robot, "seconds": seconds, "node": node, "floor": reference,
            "stamp_p99_over_floor": ratio}


if __name__ == "__main__":  # the floor reader's own process
    if len(sys.argv) == 3 and sys.argv[1] == "--floor":
        print(json.dumps(_floor(float(sys.argv[2]))))
    else:
        raise SystemExit("usage: python -m torquewatch.ros.live_bench --floor SECONDS")
