"""A user's program as ros2_control users write them: it streams short trajectories to a JointTrajectoryController
(a servo loop at 20 Hz: each message one point 0.1 s ahead on a smooth path), through ``--targets`` random
targets ±``--amplitude`` rad around the robot's neutral pose, ``--move-s`` s each, then keeps streaming the last
one until stopped. Used by the ROS 2 live tests; behind the node's gate it publishes on
``/torquewatch/<controller>/joint_trajectory``:

    python scripts/ros2-user-program.py --robot panda --topic /torquewatch/joint_trajectory_controller/joint_trajectory

It prints a JSON summary on exit (SIGINT/SIGTERM or ``--duration``): trajectories sent.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time

import numpy as np


def main() -> int:
    from torquewatch.model import load_robot, random_targets
    from torquewatch.ros import ros2_msgs as msg
    from torquewatch.ros.ros2 import Ros2Context, domain_id_from_env, joint_trajectory
    from torquewatch.trajectory import quintic_position

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--topic", default="/joint_trajectory_controller/joint_trajectory")
    parser.add_argument("--targets", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--amplitude", type=float, default=0.3, help="rad around the neutral pose")
    parser.add_argument("--move-s", type=float, default=3.0, help="s per target")
    parser.add_argument("--start-s", type=float, default=1.0, help="s before the first move")
    parser.add_argument("--duration", type=float, default=60.0, help="s before the program stops by itself")
    parser.add_argument("--domain-id", type=int, default=None)
    args = parser.parse_args()

    robot = load_robot(args.robot)
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    targets = random_targets(robot, np.random.default_rng([args.seed, 10]), args.targets, start=start,
                             amplitude=args.amplitude)
    context = Ros2Context("torquewatch_user_program", domain_id=domain_id_from_env(args.domain_id))
    writer = context.writer(args.topic, msg.JointTrajectory)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    began = time.monotonic()
    sent = 0
    poses = [start, *targets]
    while not stop.is_set() and time.monotonic() - began < args.duration:
        elapsed = time.monotonic() - began - args.start_s
        move = int(np.clip(elapsed // args.move_s, 0, len(targets) - 1)) if elapsed > 0 else 0
        if elapsed <= 0:
            ahead = start
        elif elapsed >= len(targets) * args.move_s:
            ahead = targets[-1]
        else:
            into = min(elapsed - move * args.move_s + 0.1, args.move_s * 0.8)
            ahead = quintic_position(poses[move], poses[move + 1], args.move_s * 0.8, np.array([into]))[0]
        writer.write(joint_trajectory(robot.joint_names, np.array([0.1]), np.asarray(ahead)[None, :]))
        sent += 1
        stop.wait(0.05)
    context.close()
    print(json.dumps({"trajectories_sent": sent, "targets": len(targets)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
