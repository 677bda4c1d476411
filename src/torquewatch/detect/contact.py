"""Isolation (which link) and identification (what force) of a contact from the external joint torque.

One contact model for every detector (DESIGN §4, after Manuelli & Tedrake's Contact Particle Filter):
a contact is a point c on a link's capsule surface (``Robot.link_capsules``) pushing with a force F (N,
world) that lies in the friction cone around the inward normal; it produces τ_ext = J_c(q)ᵀ F, zero on the
joints after its link. For a hypothesis c, F solves the small non-negative least-squares problem

    min_a ‖W (J_cᵀ D a − τ̂_ext)‖² + ‖a‖² / F_s²,   a ≥ 0 (4 edges D of the friction pyramid),   |D a| ≤ F_max

(W = 1/σ per joint; the ridge is a prior that prefers the smallest force that explains the torque, and
F_max a physical bound, so a point near a joint axis cannot claim a huge force). The minimized objective
is the hypothesis' cost; its likelihood is exp(−cost/2).

:class:`ContactLocator` keeps a particle posterior over hypotheses: each update moves the points (a random
walk on the surface, a fraction reborn uniformly over the links), fits them all in one compiled call
(batched Jacobian-transpose products over particles) and resamples them by likelihood. Because a contact
point stays fixed on its link while the arm moves, the history resolves what one instant cannot.
``dynamics_pf`` runs one continuously; the joint-torque detectors and ``seed_pf`` start one at each
alarm onset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import _kernels
from ..model import Robot
from ..samples import InputError

__all__ = ["ContactEstimate", "ContactSurface", "ContactLocator", "ContactTracker", "LinkFrames", "ContactFitSettings",
           "fit_contacts", "tempered_noise", "tempering_factor", "filter_autocorrelation", "friction_pyramid",
           "reference_fit"]


@dataclass(frozen=True)
class ContactEstimate:
    """The contact that best explains an external-torque estimate.

    ``link_probability`` is the posterior probability of ``link`` given a contact; ``misfit`` the RMS over
    joints of the part of τ̂_ext the contact leaves unexplained, in units of the per-joint noise σ."""

    link_index: int
    link: str
    force: np.ndarray          # (3,) N, world
    point: np.ndarray          # (3,) m, world
    point_local: np.ndarray    # (3,) m, link frame
    link_probability: float
    misfit: float


@dataclass(frozen=True)
class ContactFitSettings:
    """The constrained force fit: friction coefficient μ, force prior scale F_s (N), force bound F_max (N)."""

    friction: float = 0.6
    force_scale_n: float = 50.0
    max_force_n: float = 250.0

    def __post_init__(self) -> None:
        for name in ("friction", "force_scale_n", "max_force_n"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name}: expected a positive number, got {value!r}")

    @property
    def ridge(self) -> float:
        return 1.0 / self.force_scale_n ** 2


@dataclass(frozen=True)
class LinkFrames:
    """Every link's placement and frame Jacobian at one configuration (world-aligned):
    rotation (nq, 3, 3), origin (nq, 3) m, jacobian (nq, 6, nq) [linear; angular] rows."""

    rotation: np.ndarray
    origin: np.ndarray
    jacobian: np.ndarray


class ContactSurface:
    """The contact geometry of a robot (immutable): per link a capsule in the link frame, as arrays
    start (nq, 3), axis = end − start (nq, 3), radius (nq,), a tangent basis u, v (nq, 3) of the axis, and
    end_cap (nq,) 1.0 where the end hemisphere is contact surface, else 0.0 (exactly: the compiled projection
    multiplies by it). A link's surface is its cylinder, plus
    the end hemisphere of the last link (the tip): the other ends lie inside the neighbouring link's
    capsule, and a contact there belongs to that neighbour."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        nq = robot.nq
        self.start, self.axis, self.u, self.v = (np.zeros((nq, 3)) for _ in range(4))
        self.radius = np.zeros(nq)
        self.end_cap = np.zeros(nq)
        for k, (start, end, radius) in enumerate(robot.link_capsules()):
            axis = end - start
            length = float(np.linalg.norm(axis))
            direction = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
            helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            u = np.cross(direction, helper)
            u /= np.linalg.norm(u)
            self.start[k], self.axis[k], self.radius[k], self.u[k], self.v[k] = start, axis, radius, u, np.cross(direction, u)
            self.end_cap[k] = 1.0 if (k == nq - 1 or length < 1e-6) else 0.0
        for arr in (self.start, self.axis, self.radius, self.u, self.v, self.end_cap):
            arr.setflags(write=False)

    def frames(self, q: np.ndarray) -> LinkFrames:
        """:class:`LinkFrames` at ``q`` (nq,) rad (:meth:`torquewatch.Robot.link_frames`, compiled)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.nq,) or not all(map(math.isfinite, q.tolist())):
            raise InputError(f"q: expected {self.robot.nq} finite joint angles (rad)")
        return LinkFrames(*self.robot.link_frames(q))

    def project(self, link: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest surface points of the links ``link`` (P,) to ``point`` (P, 3) (link frames), and the
        outward normals there: (P, 3), (P, 3)."""
        link = np.asarray(link, dtype=int)
        point = np.asarray(point, dtype=float)
        start, axis, radius = self.start[link], self.axis[link], self.radius[link]
        length2 = np.einsum("pi,pi->p", axis, axis)
        t_free = np.where(length2 > 1e-12, np.einsum("pi,pi->p", point - start, axis) / np.maximum(length2, 1e-12), 1.0)
        on_cap = (self.end_cap[link] > 0.5) & (t_free > 1.0)
        t = np.clip(t_free, 0.0, 1.0)
        centre = start + t[:, None] * axis
        offset = point - centre
        along = np.einsum("pi,pi->p", offset, axis) / np.maximum(length2, 1e-12)
        radial = np.where((~on_cap & (length2 > 1e-12))[:, None], offset - along[:, None] * axis, offset)
        norm = np.linalg.norm(radial, axis=1)
        normal = np.where(norm[:, None] > 1e-9, radial / np.maximum(norm, 1e-12)[:, None], self.u[link])
        return centre + radius[:, None] * normal, normal


def fit_contacts(frames: LinkFrames, link: np.ndarray, point: np.ndarray, normal: np.ndarray,
                 external_torque: np.ndarray, noise: np.ndarray,
                 settings: ContactFitSettings = ContactFitSettings()) -> tuple[np.ndarray, np.ndarray]:
    """The constrained force fit of hypotheses (``link`` (P,), ``point`` and outward ``normal`` (P, 3) in the
    link frames) to ``external_torque`` (nq,) N·m weighted by 1/``noise`` (nq,) N·m: force (P, 3) N world,
    cost (P,) (the minimized objective above; the cost of no contact is ‖τ̂_ext / σ‖²)."""
    external_torque, noise = _torque_and_noise(external_torque, noise, frames.origin.shape[0])
    link = np.ascontiguousarray(link, dtype=np.int32)
    force, cost = np.empty((link.shape[0], 3)), np.empty(link.shape[0])
    _kernels.contact_fit(frames.rotation, frames.origin, frames.jacobian, link, np.ascontiguousarray(point, float),
                         np.ascontiguousarray(normal, float), external_torque, 1.0 / noise, settings.friction,
                         settings.ridge, settings.max_force_n, force, cost)
    return force, cost


def tempered_noise(sigma: np.ndarray, autocorrelation: np.ndarray | float) -> np.ndarray:
    """The noise σ (nq,) N·m of a locator update from an estimate whose successive updates are correlated
    with lag-1 autocorrelation ρ (per joint, AR(1)): σ √((1 + ρ)/(1 − ρ)). An update then counts as the
    fraction of an independent observation that it is, so the posterior built over updates is not
    overconfident (a tempered likelihood)."""
    if isinstance(autocorrelation, float):  # one ρ for every joint (the per-sample path): plain math
        return np.asarray(sigma, dtype=float) * tempering_factor(autocorrelation)
    rho = np.clip(np.asarray(autocorrelation, dtype=float), 0.0, 0.999)
    return np.asarray(sigma, dtype=float) * np.sqrt((1.0 + rho) / (1.0 - rho))


def tempering_factor(autocorrelation: float) -> float:
    """√((1 + ρ)/(1 − ρ)) of one lag-1 autocorrelation ρ, clipped to [0, 0.999] (see :func:`tempered_noise`)."""
    rho = min(max(autocorrelation, 0.0), 0.999)
    return math.sqrt((1.0 + rho) / (1.0 - rho))


def filter_autocorrelation(time_constant: float, interval: float) -> float:
    """ρ = exp(−Δt/τ) of a first-order filter's output (time constant τ s) sampled every Δt s."""
    return math.exp(-max(interval, 1e-9) / max(time_constant, 1e-9))


def _torque_and_noise(external_torque: np.ndarray, noise: np.ndarray, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """The fit's inputs as float64 (nq,) arrays, checked (every sample: plain Python over 7 values is faster than
    numpy's calls)."""
    if not (type(external_torque) is np.ndarray and external_torque.dtype == np.float64
            and external_torque.shape == (nq,) and external_torque.flags.c_contiguous):
        external_torque = np.ascontiguousarray(external_torque, dtype=float)
    if not (type(noise) is np.ndarray and noise.dtype == np.float64 and noise.shape == (nq,)
            and noise.flags.c_contiguous):
        noise = np.ascontiguousarray(np.broadcast_to(noise, (nq,)), dtype=float)
    if external_torque.shape != (nq,) or not all(map(math.isfinite, external_torque.tolist())):
        raise InputError(f"external_torque: expected {nq} finite values (N·m)")
    values = noise.tolist()
    if not (all(map(math.isfinite, values)) and min(values) > 0):
        raise InputError(f"noise: expected {nq} positive values (N·m)")
    return external_torque, noise


class ContactLocator:
    """A particle posterior over contact hypotheses given that there is a contact (per-run state).

    Parameters
    ----------
    robot : the model (kinematics and capsules)
    n_particles : number of hypotheses
    diffusion_m : standard deviation (m) of the random walk of a point per update
    birth_fraction : share of the particles reborn uniformly (link uniform, point uniform on its surface)
        at each update, so that a new contact elsewhere is found
    settings : the constrained force fit
    seed : the random stream (draws are a function of (seed, update index): reproducible)
    """

    def __init__(self, robot: Robot, *, n_particles: int = 500, diffusion_m: float = 0.01,
                 birth_fraction: float = 0.1, settings: ContactFitSettings = ContactFitSettings(),
                 seed: int = 0) -> None:
        if n_particles < 1:
            raise InputError("n_particles: expected at least 1")
        if not 0.0 <= birth_fraction <= 1.0:
            raise InputError("birth_fraction: expected a share in [0, 1]")
        if not diffusion_m >= 0.0:
            raise InputError("diffusion_m: expected a non-negative length (m)")
        self.robot = robot
        self.surface = ContactSurface(robot)
        self.n_particles = n_particles
        self.diffusion_m = diffusion_m
        self.birth_fraction = birth_fraction
        self.settings = settings
        self.seed = seed
        n = n_particles
        self._proposal_link = np.empty(n, np.int32)
        self._proposal_point, self._proposal_normal, self._force = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        self._loglik = np.empty(n)
        self._index = np.empty(n, np.int32)
        self._estimate = np.empty(12)  # the kernel's estimate of the last update (dynamics_pf_step's estimate_out)
        # the resampled particles, in two buffers: the kernel reads one and writes the other
        self._buffers = [(np.empty(n, np.int32), np.empty((n, 3))) for _ in range(2)]
        self.reset()

    def reset(self) -> None:
        """Forget the hypotheses: the next update draws all of them afresh (uniform over the surfaces)."""
        self._link, self._point = self._buffers[0]
        self._link.fill(-1)
        self._point.fill(0.0)
        self._step = 0
        self.log_mean_likelihood = float("nan")

    @property
    def particles(self) -> tuple[np.ndarray, np.ndarray]:
        """The resampled hypotheses: link (N,) and point (N, 3) m in the link frame (copies)."""
        return self._link.copy(), self._point.copy()

    def update(self, q: np.ndarray, external_torque: np.ndarray, noise: np.ndarray, *,
               birth_fraction: float | None = None, estimate: bool = True) -> ContactEstimate | None:
        """One update with the external-torque estimate ``external_torque`` (nq,) N·m at ``q`` (nq,) rad, its
        per-joint noise ``noise`` (nq,) N·m; returns the estimate. ``log_mean_likelihood`` is then
        log((1/N) Σ exp(−cost/2)) of the proposed hypotheses (compare with −‖τ̂_ext/σ‖²/2 for no contact).
        ``birth_fraction`` overrides the share of hypotheses drawn afresh for this update (e.g. the share
        of the contact probability that is a newborn contact). With ``estimate=False`` nothing is returned
        (cheaper); :meth:`estimate` gives it later, until the next update."""
        external_torque, noise = _torque_and_noise(external_torque, noise, self.robot.nq)
        frames = self.surface.frames(q)
        s = self.surface
        births = self.birth_fraction if birth_fraction is None else float(birth_fraction)
        # every hypothesis drawn afresh: always the same draw (a fixed sample of the prior), so that the
        # evidence is a deterministic function of the data and not also of Monte Carlo noise
        stream = 0 if births >= 1.0 else self._step + 1
        link_next, point_next = self._buffers[1] if self._link is self._buffers[0][0] else self._buffers[0]
        self.log_mean_likelihood = _kernels.dynamics_pf_step(
            frames.rotation, frames.origin, frames.jacobian, s.start, s.axis, s.radius, s.u, s.v, s.end_cap,
            self._link, self._point, external_torque, 1.0 / noise, self.settings.friction, self.settings.ridge,
            self.settings.max_force_n, self.diffusion_m, births, self.seed, stream,
            self._proposal_link, self._proposal_point, self._proposal_normal, self._force, self._loglik,
            self._index, link_next, point_next, self._estimate)
        self._step += 1
        self._frames = frames  # for reference_estimate
        self._link, self._point = link_next, point_next  # the proposal resampled by index (the kernel's gather)
        return self.estimate() if estimate else None

    def estimate(self) -> ContactEstimate:
        """The estimate of the last update: the most probable link (summed weights of the proposed hypotheses);
        on it, the weighted mean force and the best point (computed by the update's kernel;
        ``reference_estimate`` is its numpy twin)."""
        if self._step == 0:
            raise InputError("locator: no update yet")
        e = self._estimate
        k = int(e[0])
        return ContactEstimate(k, self.robot.link_names[k], e[1:4].copy(), e[7:10].copy(), e[4:7].copy(),
                               float(e[10]), float(e[11]))

    def reference_estimate(self) -> ContactEstimate:
        """:meth:`estimate` in numpy, from the last update's proposals (the tests' reference for the kernel's)."""
        if self._step == 0:
            raise InputError("locator: no update yet")
        weights = np.exp(self._loglik - self._loglik.max())
        by_link = np.bincount(self._proposal_link, weights=weights, minlength=self.robot.nq)
        k = int(np.argmax(by_link))
        on_link = self._proposal_link == k
        w = weights[on_link]
        force = w @ self._force[on_link] / w.sum()
        best = int(np.flatnonzero(on_link)[np.argmax(w)])
        local = self._proposal_point[best].copy()
        frames = self._frames
        point = frames.origin[k] + frames.rotation[k] @ local
        misfit = float(np.sqrt(max(-2.0 * self._loglik[best], 0.0) / self.robot.nq))
        return ContactEstimate(k, self.robot.link_names[k], force, point, local, float(by_link[k] / by_link.sum()),
                               misfit)


class ContactTracker:
    """A :class:`ContactLocator` for the alarms of a detector: started afresh at each alarm onset, then
    updated at most every ``interval`` s while the alarm lasts (the estimate is held in between).
    ``locator_options``: the locator's keyword arguments (``n_particles``, ``settings``, ...)."""

    def __init__(self, robot: Robot, *, interval: float = 0.0, seed: int = 0, **locator_options) -> None:
        self.robot = robot
        self.interval = interval
        self._locator_options = {"seed": seed, **locator_options}  # ContactLocator's keyword arguments
        self._locator: ContactLocator | None = None
        self._last: ContactEstimate | None = None
        self.reset()

    def reset(self) -> None:
        """The alarm is over (or a new run): the next estimate starts a new posterior."""
        if self._locator is not None and self._last is not None:  # updated since the last reset
            self._locator.reset()
        self._last = None
        self._t_last = -np.inf

    def estimate(self, t: float, q: np.ndarray, external_torque: np.ndarray, noise: np.ndarray) -> ContactEstimate:
        """The contact estimate during an alarm at time ``t`` (s) from τ̂_ext (nq,) N·m and its noise (nq,) N·m."""
        if self._last is None or t - self._t_last >= self.interval - 1e-9:
            if self._locator is None:
                self._locator = ContactLocator(self.robot, **self._locator_options)
            self._last = self._locator.update(q, external_torque, noise)
            self._t_last = t
        return self._last


def friction_pyramid(normal: np.ndarray, friction: float) -> np.ndarray:
    """The 4 unit edges (4, 3) of the friction pyramid around the inward normal −``normal`` (3,), in the
    tangent basis the compiled fit uses."""
    helper = np.array([0.0, 1.0, 0.0]) if abs(normal[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = np.cross(normal, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    edges = np.array([-normal + friction * t1, -normal - friction * t1, -normal + friction * t2, -normal - friction * t2])
    return edges / np.sqrt(1.0 + friction ** 2)


def reference_fit(robot: Robot, q: np.ndarray, link: int, point: np.ndarray, normal: np.ndarray,
                  external_torque: np.ndarray, noise: np.ndarray,
                  settings: ContactFitSettings = ContactFitSettings()) -> tuple[np.ndarray, float]:
    """The constrained force fit of one hypothesis with Pinocchio's point Jacobian and SciPy's NNLS (the
    tests' independent implementation and the benchmark's reference): force (3,) N world, cost."""
    from scipy.optimize import nnls

    rotation, _ = robot.link_pose(q, robot.link_names[link])
    jacobian = robot.point_jacobian(q, robot.link_names[link], point)           # (3, nq)
    edges = friction_pyramid(rotation @ normal, settings.friction)              # (4, 3)
    weight = 1.0 / np.asarray(noise, dtype=float)
    a = weight[:, None] * (jacobian.T @ edges.T)                                # (nq, 4)
    y = weight * external_torque
    augmented = np.vstack([a, np.sqrt(settings.ridge) * np.eye(4)])
    alpha, _ = nnls(augmented, np.concatenate([y, np.zeros(4)]))
    force = edges.T @ alpha
    magnitude = np.linalg.norm(force)
    if magnitude > settings.max_force_n:
        alpha *= settings.max_force_n / magnitude
        force = edges.T @ alpha
    cost = float(np.sum((a @ alpha - y) ** 2) + settings.ridge * alpha @ alpha)
    return force, cost
