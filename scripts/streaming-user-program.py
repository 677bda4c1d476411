"""A user's program as Baxter users write them: random targets reached one after the other the way
baxter_interface's ``Limb.move_to_joint_positions`` does (a first-order filtered command re-sent at 100 Hz on
``/robot/limb/<arm>/joint_command`` until every joint is within the tolerance, or 15 s), moving on at once,
then streaming the last target until stopped. Used by the live tests; run it behind the node's gate with a
ROS remapping, the ROS way:

    python scripts/streaming-user-program.py --targets 6 /robot/limb/left/joint_command:=/torquewatch/limb/left/joint_command

It prints a JSON summary on exit (SIGINT/SIGTERM or ``--duration``): targets reached, commands sent.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np


def main() -> int:
    import rospy
    from sensor_msgs.msg import JointState

    from torquewatch.ros.ros1 import joint_command_class
    from torquewatch.model import load_robot, random_targets

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arm", default="left")
    parser.add_argument("--targets", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--amplitude", type=float, default=0.3, help="rad around Baxter's neutral pose")
    parser.add_argument("--tolerance", type=float, default=0.02, help="rad: a target is reached within this")
    parser.add_argument("--pause", type=float, default=0.0, help="s to wait at each target before the next")
    parser.add_argument("--duration", type=float, default=60.0, help="s before the program stops by itself")
    args = parser.parse_args(rospy.myargv(argv=sys.argv)[1:])

    robot = load_robot(f"baxter_{args.arm}")
    names = list(robot.joint_names)
    start = robot.named_poses["neutral"]
    targets = random_targets(robot, np.random.default_rng([args.seed, 20]), args.targets, start=start,
                             amplitude=args.amplitude)
    rospy.init_node("user_program", anonymous=False, disable_signals=True)
    JointCommand = joint_command_class()
    publisher = rospy.Publisher(f"/robot/limb/{args.arm}/joint_command", JointCommand, queue_size=10,
                                tcp_nodelay=True)
    state: dict[str, np.ndarray | None] = {"q": None}
    lock = threading.Lock()

    def on_joint_state(message) -> None:
        index = {n: i for i, n in enumerate(message.name)}
        if all(n in index for n in names):
            with lock:
                state["q"] = np.array([message.position[index[n]] for n in names])

    rospy.Subscriber("/robot/joint_states", JointState, on_joint_state, queue_size=1, tcp_nodelay=True)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    summary = {"targets": args.targets, "targets_reached": 0, "commands_sent": 0}
    deadline = time.monotonic() + args.duration
    while not stop.is_set() and time.monotonic() < deadline:
        with lock:
            q = state["q"]
        if q is not None:
            break
        time.sleep(0.05)
    rate = 0.01
    command = None if state["q"] is None else state["q"].copy()
    for target in targets:
        began = time.monotonic()
        while not stop.is_set() and time.monotonic() < deadline and command is not None:
            command = 0.012488 * target + 0.98751 * command  # baxter_interface's filtered_cmd (0.2 Hz)
            publisher.publish(JointCommand(mode=1, command=command.tolist(), names=names))
            summary["commands_sent"] += 1
            with lock:
                q = state["q"]
            if np.max(np.abs(q - target)) < args.tolerance:
                summary["targets_reached"] += 1
                break
            if time.monotonic() - began > 15.0:
                break
            time.sleep(rate)
        pause_end = time.monotonic() + args.pause
        while not stop.is_set() and time.monotonic() < min(pause_end, deadline):
            publisher.publish(JointCommand(mode=1, command=target.tolist(), names=names))
            summary["commands_sent"] += 1
            time.sleep(rate)
    while not stop.is_set() and time.monotonic() < deadline and command is not None:  # keep streaming
        publisher.publish(JointCommand(mode=1, command=targets[-1].tolist(), names=names))
        summary["commands_sent"] += 1
        time.sleep(rate)
    rospy.signal_shutdown("done")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
