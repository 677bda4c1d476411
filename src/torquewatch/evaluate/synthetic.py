"""Model-based synthetic streams: exact dynamics of a (possibly perturbed) robot model, no physics engine.

The measured torque is what the arm's actuators give for the motion:
    τ = RNEA(q, q̇, q̈) + D q̇ + F_c sign(q̇) − J_cᵀ F + noise      (M q̈ + C q̇ + g = τ + τ_ext)
Motions are quintic point-to-point moves separated by rests (like the seed's experiment); contacts are
forces on points of the links' capsules. Every stream carries the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Robot, perturbed_robot, random_surface_push, random_targets
from ..samples import InputError, SampleLog
from ..trajectory import quintic

__all__ = ["ContactEvent", "Motion", "quintic", "moves_and_rests", "random_contact", "synthesize", "contact_stream", "add_pushes",
           "perturbed_robot"]


@dataclass(frozen=True)
class Motion:
    """A commanded motion sampled at ``rate_hz``: t (T,) s, q/qd/qdd (T, nq), q_cmd (T, nq) the move targets,
    moving (T,) bool, move_index (T,) int (1-based move number, 0 before the first)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    q_cmd: np.ndarray
    moving: np.ndarray
    move_index: np.ndarray


def moves_and_rests(robot: Robot, rng: np.random.Generator, *, n_moves: int, start: np.ndarray | None = None,
                    amplitude: float = 0.3, move_time: float = 4.0, rest_time: float = 2.0,
                    rate_hz: float = 100.0) -> Motion:
    """Rest, then ``n_moves`` random quintic moves (±``amplitude`` rad around ``start``), each followed by a rest."""
    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"]) if start is None else np.asarray(start)
    targets = random_targets(robot, rng, n_moves, start=start, amplitude=amplitude)
    dt = 1.0 / rate_hz
    segments = []
    current = start.copy()
    t0 = 0.0

    def rest(duration, pose, index):
        n = int(round(duration * rate_hz))
        zeros = np.zeros((n, robot.nq))
        segments.append((t0 + dt * np.arange(n), np.tile(pose, (n, 1)), zeros, zeros, np.tile(pose, (n, 1)),
                         np.zeros(n, bool), np.full(n, index)))
        return t0 + n * dt

    t0 = rest(rest_time, current, 0)
    for k, target in enumerate(targets, start=1):
        n = int(round(move_time * rate_hz))
        local = dt * np.arange(n)
        q, qd, qdd = quintic(current, target, move_time, local)
        segments.append((t0 + local, q, qd, qdd, np.tile(target, (n, 1)), np.ones(n, bool), np.full(n, k)))
        t0 += n * dt
        current = target
        t0 = rest(rest_time, current, k)
    parts = list(zip(*segments))
    return Motion(*(np.concatenate(p) for p in parts))


@dataclass(frozen=True)
class ContactEvent:
    """A contact force ``force`` (3,) N, world frame, at ``point`` (3,) m in link ``link``'s frame,
    from ``t_on`` to ``t_off`` s (a step; ``ramp`` s of linear rise)."""

    link: int
    point: np.ndarray
    force: np.ndarray
    t_on: float
    t_off: float
    ramp: float = 0.0

    def scale(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        on = (t >= self.t_on) & (t < self.t_off)
        if self.ramp > 0:
            return on * np.clip((t - self.t_on) / self.ramp, 0.0, 1.0)
        return on.astype(float)


def random_contact(robot: Robot, q: np.ndarray, rng: np.random.Generator, *, t_on: float, duration: float,
                   links: tuple[int, ...] | None = None, magnitude: tuple[float, float] = (10.0, 40.0),
                   min_peak_torque: float = 4.0, max_tries: int = 1000) -> ContactEvent:
    """A push on a random capsule-surface point of a random link (default: links 3 to nq, 0-based 2..),
    pointing into the surface (±30° off the normal), kept only if max |Jᵀ F| ≥ ``min_peak_torque`` N·m."""
    links = tuple(range(2, robot.nq)) if links is None else links
    for _ in range(max_tries):
        k = int(rng.choice(links))
        point, push = random_surface_push(robot, k, rng)
        rotation, _ = robot.link_pose(q, robot.link_names[k])
        force = rng.uniform(*magnitude) * (rotation @ push)
        torque = robot.point_jacobian(q, robot.link_names[k], point).T @ force
        if np.max(np.abs(torque)) >= min_peak_torque:
            return ContactEvent(k, point, force, t_on, t_on + duration)
    raise InputError("contact: no contact with a large enough torque signature was found")


def synthesize(robot: Robot, motion: Motion, rng: np.random.Generator, *, contacts: tuple[ContactEvent, ...] = (),
               torque_noise: float = 0.5, velocity_noise: float = 0.005, angle_resolution: float = 0.0) -> SampleLog:
    """Measured samples of ``motion`` on ``robot`` with ``contacts``: torque noise (N·m, std), velocity noise
    (rad/s, std) and encoder quantization (rad; 0 = none). Ground truth: contact, link, force, point."""
    n = motion.t.shape[0]
    tau = robot.inverse_dynamics(motion.q, motion.qd, motion.qdd) + robot.joint_friction(motion.qd)
    contact = np.zeros(n, bool)
    link = np.full(n, -1)
    force = np.zeros((n, 3))
    point = np.zeros((n, 3))
    for event in contacts:
        scale = event.scale(motion.t)
        for i in np.flatnonzero(scale > 0):
            f = scale[i] * event.force
            jac = robot.point_jacobian(motion.q[i], robot.link_names[event.link], event.point)
            tau[i] -= jac.T @ f
            rotation, origin = robot.link_pose(motion.q[i], robot.link_names[event.link])
            contact[i], link[i], force[i], point[i] = True, event.link, f, origin + rotation @ event.point
    tau = tau + rng.normal(scale=torque_noise, size=tau.shape)
    qd = motion.qd + rng.normal(scale=velocity_noise, size=motion.qd.shape)
    q = motion.q if angle_resolution <= 0 else np.round(motion.q / angle_resolution) * angle_resolution
    return SampleLog(t=motion.t, q=q, qd=qd, tau=tau, q_cmd=motion.q_cmd, contact=contact, link=link,
                     force=force, point=point, joint_names=robot.joint_names)


def contact_stream(robot: Robot, rng: np.random.Generator, *, n_moves: int, phase: str | None = "mixed",
                   rate_hz: float = 100.0, magnitude: tuple[float, float] = (5.0, 30.0),
                   min_peak_torque: float = 4.0, contact_duration: float = 0.5, rest_time: float = 3.0,
                   torque_noise: float = 0.5, velocity_noise: float = 0.005) -> SampleLog:
    """Moves and rests on ``robot`` with one contact per move: at rest (1 s into the rest after the move),
    in motion (1 to 2.5 s into the move), ``mixed`` (alternating), or none (``phase=None``)."""
    if phase not in (None, "rest", "motion", "mixed"):
        raise InputError(f"phase: expected rest, motion, mixed or None, got {phase!r}")
    motion = moves_and_rests(robot, rng, n_moves=n_moves, rate_hz=rate_hz, rest_time=rest_time)
    contacts = []
    for k in range(1, n_moves + 1) if phase else ():
        at_rest = phase == "rest" or (phase == "mixed" and k % 2 == 0)
        index = np.flatnonzero((motion.move_index == k) & (motion.moving != at_rest))
        t_on = motion.t[index[0]] + (1.0 if at_rest else rng.uniform(1.0, 2.5))
        i = int(np.searchsorted(motion.t, t_on))
        contacts.append(random_contact(robot, motion.q[i], rng, t_on=t_on, duration=contact_duration,
                                       magnitude=magnitude, min_peak_torque=min_peak_torque))
    return synthesize(robot, motion, rng, contacts=tuple(contacts), torque_noise=torque_noise,
                      velocity_noise=velocity_noise)


def add_pushes(robot: Robot, log: SampleLog, rng: np.random.Generator, *, peak_torque_nm: tuple[float, float] = (3.0, 9.0),
               every_s: float = 4.0, first_s: float = 3.0, duration_s: tuple[float, float] = (0.3, 0.6),
               first_link: int = 2) -> SampleLog:
    """``log`` (a recording: its arm, noise, model error and task contacts kept) with short pushes added to its
    measured torques, τ − J_cᵀF, and their ground truth (contact, link, force, point; a recording's own contacts are
    unknown, so they count as contact-free). A push every ``every_s`` s from ``first_s`` s: ``duration_s`` long
    (raised-cosine envelope), at a random point of a random link from ``first_link`` on, within 30° of the inward
    normal, its force scaled so that its largest joint torque max_j |(J_cᵀF)_j| at the push's middle is uniform in
    ``peak_torque_nm`` N·m."""
    from dataclasses import replace

    tau = log.tau.copy()
    n = len(log)
    contact, link_of = np.zeros(n, bool), np.full(n, -1)
    force_of, point_of = np.zeros((n, 3)), np.zeros((n, 3))
    start = log.t[0] + first_s
    while start + every_s / 2 < log.t[-1]:
        duration = rng.uniform(*duration_s)
        link = int(rng.integers(first_link, robot.nq))
        name = robot.link_names[link]
        point, direction = random_surface_push(robot, link, rng)
        peak = rng.uniform(*peak_torque_nm)
        inside = np.flatnonzero((log.t >= start) & (log.t <= start + duration))
        if inside.size:
            middle = inside[len(inside) // 2]
            rotation, _ = robot.link_pose(log.q[middle], name)
            per_newton = robot.point_jacobian(log.q[middle], name, point).T @ (rotation @ direction)
            magnitude = peak / max(float(np.max(np.abs(per_newton))), 1e-9)
            for i in inside:
                rotation, origin = robot.link_pose(log.q[i], name)
                force = np.sin(np.pi * (log.t[i] - start) / duration) ** 2 * magnitude * (rotation @ direction)
                tau[i] -= robot.point_jacobian(log.q[i], name, point).T @ force
                contact[i], link_of[i], force_of[i], point_of[i] = np.linalg.norm(force) > 1e-9, link, force, \
                    origin + rotation @ point
        start += every_s
    return replace(log, tau=tau, contact=contact, link=link_of, force=force_of, point=point_of)
