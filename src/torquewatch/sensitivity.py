"""The sensitivity map: the smallest push each point of the arm's surface can feel (DESIGN §4).

A push of force F along the unit direction d at a point c of link k puts τ_ext = J_c(q)ᵀ d F on the joints;
a detector's collision level reads a constant τ_ext by its :class:`~torquewatch.detect.base.DetectionRule`
(per-joint thresholds, or a quadratic form for the particle filters), so the minimum detectable force at c
along d is F_min = level / ‖Jᵀd / scale‖ (max-norm for per-joint thresholds: min over joints of θ_j / |(Jᵀd)_j|).
Two directions per point: the inward surface normal, and the worst direction within the friction cone
(μ = 0.5 by default: the one that needs the largest force, sampled on the cone). The surface is the contact
model's (``ContactSurface``: each link's capsule cylinder, plus the tip's end cap), sampled about every
``spacing_m``; per-link figures are area-weighted over it.

The torque signature of a contact, s = max_j |(JᵀF)_j| / σ_j with σ_j the arm's calibrated out-of-sample
model error, is the physics yardstick of ``evaluate`` (:func:`torque_signature`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .detect.base import DetectionRule, Detector
from .detect.contact import ContactSurface, LinkFrames
from .model import Robot
from .samples import InputError, as_joint_vector

__all__ = ["SurfaceSamples", "SensitivityMap", "surface_samples", "sensitivity_map",
           "point_torque_per_newton", "min_detectable_force", "simulated_min_force", "simulated_level_factor",
           "map_rule", "torque_signature", "UNFELT_N", "SIGNATURE_BINS",
           "signature_bin"]

#: Points whose minimum detectable force exceeds this (N) are marked on the map: a push there goes unnoticed
#: in practice (beyond ISO/TS 15066's quasi-static limits for every body region but the thighs and feet).
UNFELT_N = 150.0
#: ``evaluate``'s ``detection_by_signature`` bins of s = max_j |(JᵀF)_j| / σ_j.
SIGNATURE_BINS = (("<3", 0.0, 3.0), ("3-5", 3.0, 5.0), ("5-10", 5.0, 10.0), ("10-20", 10.0, 20.0),
                  (">=20", 20.0, np.inf))


def signature_bin(signature: float) -> str:
    """The :data:`SIGNATURE_BINS` label of a torque signature s (≥ 0)."""
    for label, low, high in SIGNATURE_BINS:
        if low <= signature < high:
            return label
    raise InputError(f"signature: expected a non-negative number, got {signature!r}")


@dataclass(frozen=True)
class SurfaceSamples:
    """Points of the arm's contact surface (immutable): link index (P,), point and outward normal (P, 3) in
    the link frame (m), and the surface area each stands for (P,) m²."""

    link: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    area: np.ndarray


def surface_samples(robot: Robot, *, spacing_m: float = 0.02) -> SurfaceSamples:
    """The contact surface of ``robot`` (``ContactSurface``: capsule cylinders, the tip's end cap) sampled on a
    grid of about ``spacing_m`` m (at least 3 rings of 8 points per link)."""
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise InputError(f"spacing_m: expected a positive length (m), got {spacing_m!r}")
    surface = ContactSurface(robot)
    links, points, normals, areas = [], [], [], []
    for k in range(robot.nq):
        start, axis, radius, u, v = surface.start[k], surface.axis[k], surface.radius[k], surface.u[k], surface.v[k]
        length = float(np.linalg.norm(axis))
        around = max(8, int(round(2 * np.pi * radius / spacing_m)))
        phi = (np.arange(around) + 0.5) * 2 * np.pi / around
        ring = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v            # (around, 3) unit radial
        if length > 1e-6:
            along = max(3, int(round(length / spacing_m)))
            t = (np.arange(along) + 0.5) / along
            centre = start + t[:, None] * axis                                # (along, 3)
            normal = np.broadcast_to(ring, (along, around, 3)).reshape(-1, 3)
            point = (centre[:, None, :] + radius * ring[None, :, :]).reshape(-1, 3)
            links.append(np.full(len(point), k))
            points.append(point)
            normals.append(normal)
            areas.append(np.full(len(point), 2 * np.pi * radius * length / len(point)))
        if surface.end_cap[k] > 0.5:  # a hemisphere about the end (a whole sphere for a point-like link)
            direction = axis / length if length > 1e-6 else np.cross(u, v)
            end = start + axis
            rings = max(2, int(round(0.5 * np.pi * radius / spacing_m)))
            polar = (np.arange(rings) + 0.5) * (0.5 * np.pi / rings)
            if length <= 1e-6:
                polar = np.concatenate([polar, np.pi - polar])
            cap_normals = [np.cos(a) * direction + np.sin(a) * ring for a in polar]
            weights = [np.full(around, np.sin(a)) for a in polar]
            normal = np.concatenate(cap_normals)
            weight = np.concatenate(weights)
            cap_area = (2 if length > 1e-6 else 4) * np.pi * radius ** 2
            links.append(np.full(len(normal), k))
            points.append(end + radius * normal)
            normals.append(normal)
            areas.append(cap_area * weight / weight.sum())
    return SurfaceSamples(np.concatenate(links).astype(int), np.concatenate(points), np.concatenate(normals),
                          np.concatenate(areas))


def point_torque_per_newton(frames: LinkFrames, link: np.ndarray, point: np.ndarray,
                            direction: np.ndarray) -> np.ndarray:
    """Jᵀd (P, K, nq) N·m/N of unit pushes ``direction`` (P, K, 3) world at ``point`` (P, 3) of ``link`` (P,)
    (link frames), from the link frames' Jacobians: J_c = J_v − [R p]× J_ω."""
    link = np.asarray(link, dtype=int)
    offset = np.einsum("pij,pj->pi", frames.rotation[link], point)          # (P, 3) world
    jv, jw = frames.jacobian[link, :3], frames.jacobian[link, 3:]           # (P, 3, nq)
    jc = jv - np.cross(offset[:, :, None], jw, axis=1)                       # (P, 3, nq)
    return np.einsum("pin,pki->pkn", jc, direction)


def _cone(inward: np.ndarray, friction: float, around: int) -> np.ndarray:
    """Unit directions (P, 1 + 2·around, 3) within the friction cone about ``inward`` (P, 3): the axis, a ring at
    half the cone's slope and its edge."""
    helper = np.where(np.abs(inward[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(inward, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(inward, t1)
    phi = np.arange(around) * 2 * np.pi / around
    directions = [inward[:, None, :]]
    for slope in (0.5 * friction, friction):
        tangent = np.cos(phi)[None, :, None] * t1[:, None, :] + np.sin(phi)[None, :, None] * t2[:, None, :]
        d = inward[:, None, :] + slope * tangent
        directions.append(d / np.linalg.norm(d, axis=2, keepdims=True))
    return np.concatenate(directions, axis=1)


@dataclass(frozen=True)
class SensitivityMap:
    """The minimum detectable force (N) at every surface point for one or more poses.

    ``normal_n`` and ``worst_n`` are (S, P): S poses ``q`` (S, nq) rad, P points of ``surface``; ``point_world``
    (S, P, 3) m. ``method`` says how the detector's rule was obtained."""

    detector: str
    method: str
    robot: Robot
    q: np.ndarray
    surface: SurfaceSamples
    point_world: np.ndarray
    normal_n: np.ndarray
    worst_n: np.ndarray
    friction: float

    def link_summary(self) -> dict[str, dict]:
        """Per link: area-weighted median and 90th percentile over its surface (and the poses) of the normal and
        worst-direction minima, N (inf where a push moves no joint), and the share of the surface over
        :data:`UNFELT_N`."""
        summary = {}
        for k, name in enumerate(self.robot.link_names):
            on = self.surface.link == k
            if not on.any():
                continue
            weight = np.broadcast_to(self.surface.area[on], self.normal_n[:, on].shape).ravel()
            entry = {}
            for key, values in (("normal", self.normal_n[:, on]), ("worst", self.worst_n[:, on])):
                values = values.ravel()
                entry[key] = {"median_n": _weighted_quantile(values, weight, 0.5),
                              "p90_n": _weighted_quantile(values, weight, 0.9)}
            entry["unfelt_share"] = float(np.sum(weight * (self.worst_n[:, on].ravel() > UNFELT_N)) / weight.sum())
            summary[name] = entry
        return summary

    def as_dict(self, pose: str | list[float]) -> dict:
        """The JSON of DESIGN §2: ``{"detector", "pose", "links": {LINK: {"normal": {"median_n", "p90_n"},
        "worst": {...}, "unfelt_share"}}, ...}``."""
        return {"detector": self.detector, "pose": pose, "poses": int(self.q.shape[0]), "method": self.method,
                "friction": self.friction, "unfelt_n": UNFELT_N, "links": self.link_summary()}


def _weighted_quantile(values: np.ndarray, weight: np.ndarray, quantile: float) -> float:
    order = np.argsort(values, kind="stable")
    cumulative = np.cumsum(weight[order])
    index = int(np.searchsorted(cumulative, quantile * cumulative[-1]))
    return float(values[order][min(index, len(values) - 1)])


def simulated_min_force(detector: Detector, q: np.ndarray, link: int, point: np.ndarray, direction: np.ndarray, *,
                        rate_hz: float = 100.0, duration_s: float = 1.5, guess_n: float = 10.0,
                        rel_tol: float = 0.02) -> float:
    """The smallest constant force (N) along the unit ``direction`` (3,) world at ``point`` (3,) m of link ``link``
    (link frame) that the running ``detector`` alarms on within ``duration_s`` s, the arm at rest at ``q`` and
    the joint torques exactly its model's (noise-free samples at ``rate_hz`` Hz): bisection on the force,
    to ``rel_tol``. The detector is reset before and after (its per-run state is used)."""
    from .samples import Sample

    robot = detector.robot
    q = as_joint_vector(q, "q", robot.nq)
    jacobian = robot.point_jacobian(q, robot.link_names[link], np.asarray(point, dtype=float))
    direction = np.asarray(direction, dtype=float) / max(float(np.linalg.norm(direction)), 1e-12)
    per_newton = jacobian.T @ direction
    model_torque = robot.expected_torque(q, np.zeros(robot.nq), np.zeros(robot.nq))
    dt, steps = 1.0 / rate_hz, int(round(duration_s * rate_hz))

    def alarms(force: float) -> bool:
        detector.reset()
        tau = model_torque - per_newton * force  # at rest: τ = g(q) + extra − τ_ext
        try:
            return any(detector.update(Sample(t=i * dt, q=q, qd=np.zeros(robot.nq), tau=tau)).collision
                       for i in range(steps))
        finally:
            detector.reset()

    low, high = 0.0, max(guess_n, 1e-3)
    while not alarms(high):
        low, high = high, 2.0 * high
        if high > 1e6:
            return float("inf")
    while high - low > rel_tol * high:
        middle = 0.5 * (low + high)
        low, high = (low, middle) if alarms(middle) else (middle, high)
    return high


def _simulated_level_factor(detector: Detector, rule: DetectionRule, pose: np.ndarray, frames: LinkFrames,
                            surface: SurfaceSamples, points: int, rate_hz: float) -> float:
    """The median ratio of the running detector's minimum force to ``rule``'s at ``points`` surface points (the
    median-sensitivity point of each of the last ``points`` links, along the normal)."""
    robot = detector.robot
    ratios = []
    for k in range(max(robot.nq - points, 0), robot.nq):
        on = np.flatnonzero(surface.link == k)
        if not on.size:
            continue
        inward = -np.einsum("pij,pj->pi", frames.rotation[surface.link[on]], surface.normal[on])
        computed = rule.min_force(point_torque_per_newton(frames, surface.link[on], surface.point[on],
                                                          inward[:, None, :]))[:, 0]
        finite = np.isfinite(computed)
        if not finite.any():
            continue
        middle = np.argsort(computed[finite])[finite.sum() // 2]
        pick, expected = on[finite][middle], float(computed[finite][middle])
        direction = -frames.rotation[k] @ surface.normal[pick]
        measured = simulated_min_force(detector, pose, k, surface.point[pick], direction, rate_hz=rate_hz,
                                       guess_n=expected)
        ratios.append(measured / expected)
    return float(np.median(ratios)) if ratios else 1.0


def simulated_level_factor(detector: Detector, q: np.ndarray, *, rate_hz: float = 100.0, points: int = 3) -> float:
    """The median ratio of the running detector's minimum detectable force (:func:`simulated_min_force`) to its
    rule's, at ``points`` surface points at the pose ``q`` (nq,) rad (see :func:`sensitivity_map`)."""
    robot = detector.robot
    q = as_joint_vector(q, "q", robot.nq)
    frames = ContactSurface(robot).frames(q)
    return _simulated_level_factor(detector, detector.detection_rule(q, rate_hz=rate_hz), q, frames,
                                   surface_samples(robot), points, rate_hz)


def map_rule(detector: Detector, q: np.ndarray, *, rate_hz: float = 100.0, factor: float = 1.0,
             simulated_points: int = 0) -> DetectionRule:
    """The rule the map uses at ``q``: the detector's, its level scaled by ``factor`` (from
    :func:`simulated_level_factor` at ``simulated_points`` points; 1 where the rule is exact), its ``method`` saying
    so."""
    rule = detector.detection_rule(q, rate_hz=rate_hz)
    if factor == 1.0:
        return rule
    return DetectionRule(rule.kind, rule.scale, rule.level * factor,
                         f"{rule.method}; scaled by {factor:.3g}, the running filter's minimum over the computed one "
                         f"at {simulated_points} points (simulated at rest, {rate_hz:g} Hz)")


def sensitivity_map(detector: Detector, q: np.ndarray, *, friction: float = 0.5, rate_hz: float = 100.0,
                    spacing_m: float = 0.02, cone_points: int = 16, simulate_points: int | None = None,
                    progress=None) -> SensitivityMap:
    """The map of ``detector`` (with its current, ideally calibrated, thresholds) at the pose(s) ``q`` ((nq,) or
    (S, nq) rad): pushes along the inward normal and the worst direction within the friction cone of coefficient
    ``friction``, samples at ``rate_hz`` Hz. ``progress(done, total)`` is called after each pose.

    ``simulate_points``: the rule is checked against the running detector (:func:`simulated_min_force`) at this
    many points of the first pose and its level scaled by the median ratio (default: 3 for ``dynamics_pf``, whose
    computed rule leaves out the particles' spread about the contact, which costs evidence at every update and
    grows with the rate; 0 for the others, whose rules are exact to the bisection's tolerance). The detector's
    per-run state is reset."""
    if not (np.isfinite(friction) and friction >= 0):
        raise InputError(f"friction: expected a non-negative coefficient, got {friction!r}")
    robot = detector.robot
    poses = np.atleast_2d(np.asarray(q, dtype=float))
    for i, pose in enumerate(poses):
        as_joint_vector(pose, f"pose {i + 1}" if len(poses) > 1 else "pose", robot.nq)
    surface = surface_samples(robot, spacing_m=spacing_m)
    contact_surface = ContactSurface(robot)
    if simulate_points is None:
        simulate_points = 3 if detector.kind == "dynamics_pf" else 0
    normal_n, worst_n, world, methods = [], [], [], set()
    factor = None
    for i, pose in enumerate(poses):
        frames = contact_surface.frames(pose)
        if factor is None:  # measured once, at the first pose
            factor = 1.0 if simulate_points <= 0 else _simulated_level_factor(
                detector, detector.detection_rule(pose, rate_hz=rate_hz), pose, frames, surface, simulate_points,
                rate_hz)
        rule = map_rule(detector, pose, rate_hz=rate_hz, factor=factor, simulated_points=simulate_points)
        methods.add(rule.method if len(poses) == 1 else rule.method.split(" (")[0])
        rotation = frames.rotation[surface.link]
        inward = -np.einsum("pij,pj->pi", rotation, surface.normal)
        directions = _cone(inward, friction, cone_points) if friction > 0 else inward[:, None, :]
        forces = rule.min_force(point_torque_per_newton(frames, surface.link, surface.point, directions))
        normal_n.append(forces[:, 0])
        worst_n.append(forces.max(axis=1))
        world.append(frames.origin[surface.link] + np.einsum("pij,pj->pi", rotation, surface.point))
        if progress is not None:
            progress(i + 1, len(poses))
    return SensitivityMap(detector.kind, "; ".join(sorted(methods)), robot, poses, surface, np.array(world),
                          np.array(normal_n), np.array(worst_n), float(friction))


def _contact_torque_per_newton(robot: Robot, q: np.ndarray, link: int, point_world: np.ndarray,
                               direction: np.ndarray) -> np.ndarray:
    rotation, origin = robot.link_pose(q, robot.link_names[link])
    jacobian = robot.point_jacobian(q, robot.link_names[link], rotation.T @ (np.asarray(point_world) - origin))
    return jacobian.T @ np.asarray(direction, dtype=float)


def min_detectable_force(rule: DetectionRule, robot: Robot, q: np.ndarray, link: int, point_world: np.ndarray,
                         direction: np.ndarray) -> float:
    """The smallest force (N) along the unit ``direction`` (3,) world at ``point_world`` (3,) m of link ``link``
    at ``q`` (nq,) rad that ``rule`` detects (inf when the push moves no joint)."""
    direction = np.asarray(direction, dtype=float)
    direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
    return float(rule.min_force(_contact_torque_per_newton(robot, q, link, point_world, direction)))


def torque_signature(robot: Robot, q: np.ndarray, link: int, point_world: np.ndarray, force: np.ndarray,
                     model_error_nm: np.ndarray) -> float:
    """s = max_j |(J_cᵀ F)_j| / σ_j of a force ``force`` (3,) N world at ``point_world`` (3,) m of link ``link`` at
    ``q`` (nq,) rad; σ = ``model_error_nm`` (nq,) N·m, the arm's calibrated out-of-sample model error."""
    sigma = np.asarray(model_error_nm, dtype=float)
    if sigma.shape != (robot.nq,) or not np.all(sigma > 0):
        raise InputError(f"model_error_nm: expected {robot.nq} positive values (N·m)")
    torque = _contact_torque_per_newton(robot, q, link, point_world, force)
    return float(np.max(np.abs(torque) / sigma))
