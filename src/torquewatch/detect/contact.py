"""Isolation (which link) and identification (what force) from an estimate of the external joint torque.

A contact force F (N, world) at a point c on link k produces τ_ext = J_c(q)ᵀ F, which is zero on the
joints after k. Candidate contact points cover each link's capsule surface; for every candidate the
force that best explains τ_ext is a 3-parameter least-squares fit, and forces that pull the surface
outside the friction cone around the inward normal are projected onto it (contacts push, within
friction). The best candidate gives the link, the point and F̂ = (J_cᵀ)⁺ τ_ext.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..model import Robot

__all__ = ["ContactEstimate", "ContactLocator", "ContactTracker"]


@dataclass(frozen=True)
class ContactEstimate:
    link_index: int
    link: str
    force: np.ndarray   # (3,) N, world
    point: np.ndarray   # (3,) m, world
    fit_error: float    # RMS of the unexplained joint torque (N·m)
    point_local: np.ndarray   # (3,) m, link frame
    normal_local: np.ndarray  # (3,) outward surface normal, link frame


def capsule_points(start: np.ndarray, end: np.ndarray, radius: float, *, n_along: int = 6,
                   n_around: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Points on a capsule's cylinder and end caps, with outward normals: (P, 3) and (P, 3)."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    direction = axis / length if length > 1e-6 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    angles = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v  # (n_around, 3)
    points, normals = [], []
    for s in np.linspace(0.0, 1.0, n_along) if length > 1e-6 else [0.0]:
        centre = start + s * axis
        points.append(centre + radius * ring)
        normals.append(ring)
    points.append((end + radius * direction)[None])
    normals.append(direction[None])
    points.append((start - radius * direction)[None])
    normals.append(-direction[None])
    return np.vstack(points), np.vstack(normals)


class ContactLocator:
    """Candidate contact points of a robot (built once) and the least-squares contact fit."""

    def __init__(self, robot: Robot, *, ridge: float = 1e-6, extra_joint_penalty: float = 0.5,
                 friction: float = 0.6, n_along: int = 10, n_around: int = 12) -> None:
        self.robot = robot
        self.ridge = ridge
        self.friction = friction
        self.extra_joint_penalty = extra_joint_penalty
        self._model = robot.pin_model
        self._data = self._model.createData()
        self._frames = [self._model.getFrameId(name, pin.FrameType.BODY) for name in robot.link_names]
        points, normals, owner = [], [], []
        for k, (start, end, radius) in enumerate(robot.link_capsules()):
            p, n = capsule_points(start, end, radius, n_along=n_along, n_around=n_around)
            points.append(p)
            normals.append(n)
            owner.append(np.full(len(p), k))
        self._points = np.concatenate(points)    # (P, 3) link frames
        self._normals = np.concatenate(normals)  # (P, 3) link frames
        self._owner = np.concatenate(owner)      # (P,) link index

    def locate(self, q: np.ndarray, external_torque: np.ndarray, *, first_link: int = 0,
               noise: np.ndarray | None = None) -> ContactEstimate:
        """Best (link, point, force) for ``external_torque`` (nq,) N·m at ``q`` (nq,) rad.

        Only links from ``first_link`` on are candidates (e.g. the last joint with a significant
        residual: a contact on link k leaves the joints after k untouched). ``noise`` (nq,) N·m weighs
        the joints in the fit (default: equal); a candidate link is charged ``extra_joint_penalty`` per
        joint beyond ``first_link`` it may use to fit noise (an information criterion), so that a
        proximal link wins unless a distal one explains clearly more.
        """
        keep = self._owner >= first_link
        return self._fit(q, external_torque, self._points[keep], self._normals[keep], self._owner[keep],
                         first_link, noise)

    def refine(self, q: np.ndarray, external_torque: np.ndarray, previous: ContactEstimate, *,
               noise: np.ndarray | None = None) -> ContactEstimate:
        """Refit the force at the point of ``previous`` (cheap; for the samples between full searches)."""
        k = previous.link_index
        return self._fit(q, external_torque, previous.point_local[None], previous.normal_local[None],
                         np.array([k]), k, noise)

    def _fit(self, q, external_torque, points, normals, owner, first_link, noise) -> ContactEstimate:
        model, data = self._model, self._data
        nq = self.robot.nq
        weight = np.ones(nq) if noise is None else 1.0 / np.asarray(noise, dtype=float)
        target = external_torque * weight
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        links = np.unique(owner)
        jacobians = np.zeros((nq, 6, nq))
        rotations = np.zeros((nq, 3, 3))
        origins = np.zeros((nq, 3))
        for k in links:
            frame = self._frames[k]
            jacobians[k] = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            rotations[k] = data.oMf[frame].rotation
            origins[k] = data.oMf[frame].translation
        jacobians *= weight
        rot = rotations[owner]                                   # (P, 3, 3)
        r = np.einsum("pij,pj->pi", rot, points)                 # offsets from the frame origins, world
        normals_w = np.einsum("pij,pj->pi", rot, normals)
        v, w = jacobians[owner, :3], jacobians[owner, 3:]        # (P, 3, nq)
        # J_c = J_v − r × J_ω (column by column), rows x, y, z as (P, nq)
        ax = v[:, 0] - (r[:, 1:2] * w[:, 2] - r[:, 2:3] * w[:, 1])
        ay = v[:, 1] - (r[:, 2:3] * w[:, 0] - r[:, 0:1] * w[:, 2])
        az = v[:, 2] - (r[:, 0:1] * w[:, 1] - r[:, 1:2] * w[:, 0])
        # normal equations (J Jᵀ + ridge) F = J τ, solved in closed form (symmetric 3×3)
        gxx = np.einsum("pj,pj->p", ax, ax) + self.ridge
        gyy = np.einsum("pj,pj->p", ay, ay) + self.ridge
        gzz = np.einsum("pj,pj->p", az, az) + self.ridge
        gxy, gxz, gyz = (np.einsum("pj,pj->p", a, b) for a, b in ((ax, ay), (ax, az), (ay, az)))
        bx, by, bz = ax @ target, ay @ target, az @ target
        cxx, cyy, czz = gyy * gzz - gyz**2, gxx * gzz - gxz**2, gxx * gyy - gxy**2
        cxy, cxz, cyz = gxz * gyz - gxy * gzz, gxy * gyz - gxz * gyy, gxy * gxz - gxx * gyz
        det = gxx * cxx + gxy * cxy + gxz * cxz
        force = np.stack([cxx * bx + cxy * by + cxz * bz, cxy * bx + cyy * by + cyz * bz,
                          cxz * bx + cyz * by + czz * bz], axis=1) / det[:, None]
        force = _project_to_cone(force, -normals_w, self.friction)
        residual = ax * force[:, :1] + ay * force[:, 1:2] + az * force[:, 2:3] - target
        cost = np.einsum("pj,pj->p", residual, residual) + self.extra_joint_penalty * (owner - first_link)
        i = int(np.argmin(cost))
        k = int(owner[i])
        return ContactEstimate(k, self.robot.link_names[k], force[i].copy(), origins[k] + r[i],
                               float(np.sqrt(np.mean((residual[i] / weight) ** 2))), points[i].copy(),
                               normals[i].copy())


class ContactTracker:
    """Contact estimates during an alarm: a full search at its onset and then every ``interval`` s; the
    estimate is held in between (a search costs about half a millisecond)."""

    def __init__(self, robot: Robot, *, interval: float = 0.02) -> None:
        self.robot = robot
        self.interval = interval
        self._locator: ContactLocator | None = None
        self.reset()

    def reset(self) -> None:
        self._last: ContactEstimate | None = None
        self._t_last = -np.inf

    def estimate(self, t: float, q: np.ndarray, external_torque: np.ndarray, *, first_link: int,
                 noise: np.ndarray | None = None) -> ContactEstimate:
        if self._last is None or t - self._t_last >= self.interval:
            if self._locator is None:
                self._locator = ContactLocator(self.robot)
            self._last = self._locator.locate(q, external_torque, first_link=first_link, noise=noise)
            self._t_last = t
        return self._last


def _project_to_cone(force: np.ndarray, axis: np.ndarray, mu: float) -> np.ndarray:
    """Euclidean projection of forces (P, 3) onto the cones {|f_t| ≤ μ f·a} around unit axes a (P, 3)."""
    f_n = np.einsum("pi,pi->p", force, axis)
    f_t = force - f_n[:, None] * axis
    t = np.linalg.norm(f_t, axis=1)
    inside = t <= mu * f_n
    polar = mu * t <= -f_n
    scale = (f_n + mu * t) / (1.0 + mu * mu)
    unit_t = f_t / np.maximum(t, 1e-12)[:, None]
    projected = scale[:, None] * (axis + mu * unit_t)
    return np.where(inside[:, None], force, np.where(polar[:, None], 0.0, projected))
