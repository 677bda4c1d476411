"""Robot models: URDF -> immutable :class:`Robot` (Pinocchio model + compiled batched kernels).

A :class:`Robot` is built once by :func:`load_robot` and never changes. It holds a Pinocchio
``Model`` of the serial chain (every joint not on the base -> tip path is locked), the joint and link
names, limits, and the compiled constants used by the batched kernels. Per-call scratch (Pinocchio
``Data``) lives in a thread-local cache, so a Robot can be shared freely.
"""

from __future__ import annotations

import math
import os
import sysconfig
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

from . import kernels
from .samples import InputError, as_joint_array, as_joint_vector

__all__ = ["Robot", "load_robot", "known_robots", "perturbed_robot", "random_surface_push", "random_targets",
           "COULOMB_SMOOTHING", "smooth_sign", "spring_basis", "spring_torque_at", "SPRING_BASIS_SIZE"]

#: Velocity scale (rad/s) below which Coulomb friction fades out: sign(q̇) ≈ tanh(q̇ / 0.01).
COULOMB_SMOOTHING = 0.01
#: Capsule radius (m) of a link whose robot gives none.
DEFAULT_LINK_RADIUS = 0.05
#: The tool point (where a load in the hand sits by default) lies this far beyond the end of the last link's capsule,
#: along its axis (m): a gripper's fingers.
TOOL_OFFSET_M = 0.03


def smooth_sign(qd: np.ndarray) -> np.ndarray:
    """sign(q̇) smoothed over :data:`COULOMB_SMOOTHING` (so friction is defined at rest)."""
    return np.tanh(np.asarray(qd) / COULOMB_SMOOTHING)


#: Number of basis functions of a spring-loaded joint's torque (see :func:`spring_basis`).
SPRING_BASIS_SIZE = 4


def spring_basis(angle: np.ndarray) -> np.ndarray:
    """Basis of a parallel spring's joint torque as a function of its joint angle (rad): the first two
    harmonics ``[sin θ, cos θ, sin 2θ, cos 2θ]``, shape ``angle.shape + (4,)``. A geometric extension spring
    (torque −k (L(θ) − L₀) ∂L/∂θ) is smooth and periodic in θ; two harmonics fit it over a joint's range."""
    angle = np.asarray(angle, dtype=float)
    return np.stack([np.sin(angle), np.cos(angle), np.sin(2 * angle), np.cos(2 * angle)], axis=-1)


def spring_torque_at(angle: float, coefficients: tuple[float, float, float, float]) -> float:
    """``spring_basis(angle) @ coefficients`` for one joint angle (rad), in plain math: for per-sample loops,
    where numpy's call overhead would dominate (N·m)."""
    c0, c1, c2, c3 = coefficients
    return c0 * math.sin(angle) + c1 * math.cos(angle) + c2 * math.sin(2 * angle) + c3 * math.cos(2 * angle)

_REVOLUTE = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class _KnownRobot:
    source: str  # "embedded" or "example-robot-data"
    path: str    # relative to the package data folder or to example-robot-data's robots/ folder
    base: str | None
    tip: str
    description: str
    poses: tuple[tuple[str, tuple[float, ...]], ...] = ()
    link_radii: tuple[float, ...] = ()
    spring_joints: tuple[str, ...] = ()


def _baxter(side: str) -> _KnownRobot:
    return _KnownRobot("embedded", f"baxter_{side}_arm.urdf", None, f"{side}_hand",
                       f"Rethink Baxter, {side} arm (7 joints), no gripper; s1 spring-loaded",
                       # baxter_interface Limb.move_to_neutral()
                       (("neutral", (0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0)),),
                       # approximate shells of the links (m), for contact geometry
                       (0.08, 0.07, 0.07, 0.06, 0.06, 0.05, 0.045),
                       # s1 carries a parallel gravity-assist spring that the SEA effort excludes
                       (f"{side}_s1",))


_KNOWN: dict[str, _KnownRobot] = {
    "baxter_left": _baxter("left"),
    "baxter_right": _baxter("right"),
    "panda": _KnownRobot("example-robot-data", "panda_description/urdf/panda.urdf", "panda_link0",
                         "panda_hand", "Franka Emika Panda (7 joints), fingers locked"),
    "ur3": _KnownRobot("example-robot-data", "ur_description/urdf/ur3_robot.urdf", "base_link", "tool0",
                       "Universal Robots UR3 (6 joints)"),
    "ur5": _KnownRobot("example-robot-data", "ur_description/urdf/ur5_robot.urdf", "base_link", "tool0",
                       "Universal Robots UR5 (6 joints)"),
    "ur10": _KnownRobot("example-robot-data", "ur_description/urdf/ur10_robot.urdf", "base_link", "tool0",
                        "Universal Robots UR10 (6 joints)"),
}


def known_robots() -> dict[str, str]:
    """Names accepted by :func:`load_robot`, with a one-line description each."""
    return {name: entry.description for name, entry in _KNOWN.items()}


def robots_matching(joint_names) -> list[str]:
    """The known robots (:func:`known_robots`) whose joints all appear in ``joint_names`` (e.g. a recording's),
    in the order of :func:`known_robots`; a robot whose model cannot be loaded here is left out."""
    present = set(joint_names)
    if not present:
        return []
    matches = []
    for name in _KNOWN:
        try:
            joints = _known_joint_names(name)
        except InputError:
            continue
        if set(joints) <= present:
            matches.append(name)
    return matches


_JOINT_NAMES_CACHE: dict[str, tuple[str, ...]] = {}


def _known_joint_names(name: str) -> tuple[str, ...]:
    if name not in _JOINT_NAMES_CACHE:
        _JOINT_NAMES_CACHE[name] = tuple(load_robot(name).joint_names)
    return _JOINT_NAMES_CACHE[name]


def robot_for_joints(joint_names, *, what: str = "log") -> str:
    """The one known robot whose joints ``joint_names`` carries (``--robot`` left out); an :class:`InputError`
    naming the candidates when several match, or the joints found when none does."""
    matches = robots_matching(joint_names)
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        raise InputError(f"robot: the {what}'s joints match several known robots ({', '.join(matches)}): "
                         "give --robot")
    shown = ", ".join(list(joint_names)[:8]) + (" …" if len(joint_names) > 8 else "")
    raise InputError(f"robot: the {what}'s joints ({shown or 'none'}) match no known robot "
                     f"({', '.join(_KNOWN)}): give --robot with its URDF")


def _example_robot_data_dir() -> Path:
    candidates = [Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data"]
    candidates += [Path(p) / "share" / "example-robot-data" for p in os.environ.get("CMAKE_PREFIX_PATH", "").split(":") if p]
    for candidate in candidates:
        if (candidate / "robots").is_dir():
            return candidate / "robots"
    raise InputError("robot: example-robot-data is not installed (pip install example-robot-data==6.0.0)")


def _resolve(name_or_path: str | os.PathLike) -> tuple[Path, str | None, str | None, str]:
    text = os.fspath(name_or_path)
    if text in _KNOWN:
        entry = _KNOWN[text]
        if entry.source == "embedded":
            path = Path(str(resources.files("torquewatch") / "data" / entry.path))
        else:
            path = _example_robot_data_dir() / entry.path
        return path, entry.base, entry.tip, text
    path = Path(text)
    if path.suffix.lower() != ".urdf" and not path.exists():
        raise InputError(f"robot: unknown robot name {text!r}; known names: {', '.join(_KNOWN)}, "
                         "or a path to a URDF file")
    return path, None, None, path.stem


def load_robot(name_or_path: str | os.PathLike = "baxter_left", *, base: str | None = None,
               tip: str | None = None) -> "Robot":
    """Load a robot arm as an immutable :class:`Robot`.

    Parameters
    ----------
    name_or_path : str or path
        A known name (``baxter_left`` — the embedded default — ``panda``, ``ur3``, ``ur5``,
        ``ur10``, ``baxter_right``; see :func:`known_robots`) or the path of a URDF file.
    base, tip : str, optional
        Links bounding the serial chain. Joints outside the base -> tip path are locked at their
        neutral position (their links become part of the rigid bodies they hang from). Default: the
        URDF's root link, and the single leaf of the moving joints' chain.

    Raises
    ------
    InputError
        Unknown name, unreadable or invalid URDF (the message names the file), unknown link names,
        a branching tree without ``tip``, or a joint type other than revolute on the chain.
    """
    path, default_base, default_tip, name = _resolve(name_or_path)
    if not path.is_file():
        raise InputError(f"urdf: no such file {str(path)!r}")
    try:
        path.read_bytes()
    except OSError as err:
        raise InputError(f"urdf: cannot read {str(path)!r}: {err.strerror}") from err
    try:
        full = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"urdf: {str(path)!r} is not a valid URDF: {first_line}") from err
    robot = Robot._from_full_model(full, name=name, urdf_path=path, base=base or default_base,
                                   tip=tip or default_tip)
    if name in _KNOWN and base is None and tip is None:
        for pose_name, pose in _KNOWN[name].poses:
            robot._add_pose(pose_name, np.array(pose))
        if _KNOWN[name].link_radii:
            robot._link_radii = np.array(_KNOWN[name].link_radii)
        if _KNOWN[name].spring_joints:
            robot = robot.with_spring_joints(_KNOWN[name].spring_joints)
    return robot


def _link_parent_joint(model: pin.Model, link: str, field: str) -> int:
    if not model.existFrame(link, pin.FrameType.BODY):
        links = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
        raise InputError(f"{field}: no link {link!r} in the URDF (links: {', '.join(links)})")
    return model.frames[model.getFrameId(link, pin.FrameType.BODY)].parentJoint


def _chain_joints(model: pin.Model, base: str | None, tip: str | None) -> list[int]:
    """Joint ids (of ``model``) on the path from ``base`` to ``tip``, root first."""
    if tip is None:
        moving = list(range(1, model.njoints))
        children = {j: [k for k in moving if model.parents[k] == j] for j in range(model.njoints)}
        leaves = [j for j in moving if not children[j]]
        if len(leaves) != 1:
            names = [model.names[j] for j in leaves]
            raise InputError(f"tip: the URDF's joints branch (leaf joints: {', '.join(names)}); "
                             "pass tip=<link> to choose the chain")
        end = leaves[0]
    else:
        end = _link_parent_joint(model, tip, "tip")
    path = []
    j = end
    while j != 0:
        path.append(j)
        j = model.parents[j]
    path.reverse()
    if base is not None:
        base_joint = _link_parent_joint(model, base, "base")
        if base_joint != 0 and base_joint not in path:
            raise InputError(f"base: link {base!r} is not on the path to the tip")
        if base_joint != 0:
            path = path[path.index(base_joint) + 1:]
    if not path:
        raise InputError("tip: the chain from base to tip has no moving joint")
    return path


def _revolute_axis(joint: pin.JointModel, name: str) -> np.ndarray:
    short = joint.shortname()
    if short in _REVOLUTE:
        return np.array(_REVOLUTE[short])
    if short == "JointModelRevoluteUnaligned":
        return np.array(joint.extract().axis, dtype=float)
    raise InputError(f"urdf: joint {name!r} is {short.removeprefix('JointModel')}; torquewatch supports "
                     "revolute joints on the chain (lock others with base=/tip=)")


def _rotation_z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation A with A @ e_z = axis."""
    return pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis).matrix()


class Robot:
    """An immutable serial-chain robot arm model.

    Attributes (read-only)
    ----------------------
    name : str
    joint_names : tuple[str, ...]
        Moving joints in kinematic order; every array argument uses this order.
    link_names : tuple[str, ...]
        The link each joint moves (its child link).
    nq : int
    position_lower, position_upper : (nq,) arrays (rad)
    velocity_limit : (nq,) array (rad/s)
    effort_limit : (nq,) array (N·m)
    damping : (nq,) array, viscous joint damping from the URDF (N·m·s/rad)
    friction : (nq,) array, Coulomb joint friction from the URDF (N·m)
    link_masses : (nq,) array, mass moved by each joint's link, fixed children merged (kg)
    gravity_vector : (3,) array, gravity in the base frame (m/s²)
    spring_joints : tuple[int, ...], indices of joints with a parallel spring whose torque the joint-torque
        sensor does not see (Baxter: s1); their spring torque is modelled by :func:`spring_basis`
    spring_coefficients : (len(spring_joints), 4) array, the spring torque of each such joint
        (N·m per basis function; zero until calibrated)
    torque_offset : (nq,) array, constant offset of the joint-torque sensors (N·m; zero until calibrated)
    """

    def __init__(self, model: pin.Model, *, name: str, urdf_path: Path | None, base: str | None,
                 tip: str | None, link_names: Sequence[str]) -> None:
        self._model = model
        self.name = name
        self.urdf_path = urdf_path
        self.base_link = base
        self.tip_link = tip
        self.nq = int(model.nq)
        self.joint_names = tuple(model.names[j] for j in range(1, model.njoints))
        self.link_names = tuple(link_names)
        self.position_lower = np.array(model.lowerPositionLimit, dtype=float)
        self.position_upper = np.array(model.upperPositionLimit, dtype=float)
        self.velocity_limit = np.array(model.velocityLimit, dtype=float)
        self.effort_limit = np.array(model.effortLimit, dtype=float)
        self.damping = np.array(model.damping, dtype=float)
        self.friction = np.array(model.friction, dtype=float)
        self.armature = np.array(model.armature, dtype=float)
        self.link_masses = np.array([model.inertias[j].mass for j in range(1, model.njoints)])
        self.gravity_vector = np.array(model.gravity.linear, dtype=float)
        for arr in (self.position_lower, self.position_upper, self.velocity_limit, self.effort_limit,
                    self.damping, self.friction, self.armature, self.link_masses, self.gravity_vector):
            arr.setflags(write=False)
        self._link_frame = {ln: model.getFrameId(ln, pin.FrameType.BODY) for ln in self.link_names}
        self._link_joint = {ln: j + 1 for j, ln in enumerate(self.link_names)}
        #: the kernels' compiled constants (joint axes folded to z): placement rotations (nq, 3, 3) and translations
        #: (nq, 3), masses (nq,), centres of mass (nq, 3), inertias about the joint origins (nq, 3, 3), armature
        #: (nq,), gravity (3,); read-only
        self.kernel_constants = self._kernel_constants(model)
        self.kernels = kernels.ChainKernels(*self.kernel_constants)
        self.kernels.set_link_offsets(*self._link_offsets(model))  # for link_frames
        self._local = threading.local()
        self._upper_triangle = np.triu(np.ones((self.nq, self.nq), dtype=bool))  # where CRBA writes M
        lower = np.where(np.isfinite(self.position_lower), self.position_lower, -np.pi)
        upper = np.where(np.isfinite(self.position_upper), self.position_upper, np.pi)
        self._poses: dict[str, np.ndarray] = {}
        self._add_pose("zero", np.zeros(self.nq))
        self._add_pose("mid_range", 0.5 * (lower + upper))
        self._link_radii = np.full(self.nq, DEFAULT_LINK_RADIUS)
        self._segments = self._link_segments(model, tip)
        self.spring_joints: tuple[int, ...] = ()
        self.spring_coefficients = np.zeros((0, SPRING_BASIS_SIZE))
        self._spring_terms: tuple[tuple[int, tuple[float, ...]], ...] = ()
        self.torque_offset = np.zeros(self.nq)
        self.torque_offset.setflags(write=False)
        self.spring_coefficients.setflags(write=False)

    def _link_segments(self, model: pin.Model, tip: str | None) -> np.ndarray:
        """(nq, 2, 3): each link's axis segment in its own frame, from its joint to the next joint
        (the last link: to the tip frame, or its centre of mass doubled when there is none)."""
        segments = np.zeros((self.nq, 2, 3))
        for j in range(1, self.nq + 1):
            if j < self.nq:
                segments[j - 1, 1] = model.jointPlacements[j + 1].translation
            else:
                end = 2.0 * model.inertias[j].lever
                if tip is not None and model.existFrame(tip, pin.FrameType.BODY):
                    frame = model.frames[model.getFrameId(tip, pin.FrameType.BODY)]
                    if frame.parentJoint == j and np.linalg.norm(frame.placement.translation) > 1e-3:
                        end = frame.placement.translation
                segments[j - 1, 1] = end
        return segments

    def link_capsules(self) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Contact geometry: per link, a capsule (start (3,), end (3,) in the link frame, m; radius m)."""
        return [(self._segments[j, 0].copy(), self._segments[j, 1].copy(), float(self._link_radii[j]))
                for j in range(self.nq)]

    @property
    def tool_point(self) -> np.ndarray:
        """The hand's tool point (3,) m in the last link's frame: :data:`TOOL_OFFSET_M` beyond the end of its
        capsule, along its axis (where a load in the hand sits by default, and the simulator's ``payload_kg``)."""
        start, end = self._segments[-1]
        axis = end - start
        return end + TOOL_OFFSET_M * axis / max(float(np.linalg.norm(axis)), 1e-9)

    def with_payload(self, mass_kg: float, com: np.ndarray | None = None, *, name: str | None = None) -> "Robot":
        """A new Robot whose last link also carries a point mass ``mass_kg`` kg at ``com`` (3,) m, last link's frame
        (default: :attr:`tool_point`); a negative mass takes one off (the result's link mass must stay positive)."""
        mass = float(mass_kg)
        if not math.isfinite(mass):
            raise InputError(f"mass_kg: expected a finite mass (kg), got {mass_kg!r}")
        where = self.tool_point if com is None else np.asarray(com, dtype=float)
        if where.shape != (3,) or not np.all(np.isfinite(where)):
            raise InputError(f"com: expected 3 finite coordinates (m, the last link's frame), got {com!r}")
        if mass == 0.0:
            return self
        params = self.dynamic_parameters()
        params[-1] += point_mass_parameters(mass, where)
        if params[-1, 0] <= 0.0:
            raise InputError(f"mass_kg: removing {-mass:g} kg leaves the last link without mass")
        return self.with_dynamic_parameters(params, name=name or self.name)

    def _add_pose(self, name: str, q: np.ndarray) -> None:
        q = np.array(q, dtype=float)
        q.setflags(write=False)
        self._poses[name] = q

    @property
    def named_poses(self) -> dict[str, np.ndarray]:
        """Reference configurations (rad): ``zero``, ``mid_range`` and the robot's own (Baxter: ``neutral``)."""
        return dict(self._poses)

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def _from_full_model(cls, full: pin.Model, *, name: str, urdf_path: Path | None, base: str | None,
                         tip: str | None) -> "Robot":
        chain = _chain_joints(full, base, tip)
        for j in chain:
            if full.joints[j].nq != 1 or full.joints[j].nv != 1:
                raise InputError(f"urdf: joint {full.names[j]!r} is {full.joints[j].shortname()}; "
                                 "torquewatch supports revolute joints on the chain")
            _revolute_axis(full.joints[j], full.names[j])
        locked = [j for j in range(1, full.njoints) if j not in chain]
        model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full.copy()
        link_names = []
        for j in range(1, model.njoints):
            bodies = [f for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint == j]
            link_names.append(bodies[0].name)
        return cls(model, name=name, urdf_path=urdf_path, base=base, tip=tip, link_names=link_names)

    @staticmethod
    def _kernel_constants(model: pin.Model) -> tuple[np.ndarray, ...]:
        nq = model.nq
        if nq > kernels.MAX_JOINTS:
            raise InputError(f"urdf: chain has {nq} joints; the kernels support at most {kernels.MAX_JOINTS}")
        rot = np.empty((nq, 3, 3))
        trans = np.empty((nq, 3))
        mass = np.empty(nq)
        com = np.empty((nq, 3))
        inertia = np.empty((nq, 3, 3))
        fold_prev = np.eye(3)
        for j in range(1, model.njoints):
            if model.parents[j] != j - 1:
                raise InputError("urdf: the joints do not form a serial chain")
            fold = _rotation_z_to(_revolute_axis(model.joints[j], model.names[j]))
            placement = model.jointPlacements[j]
            # frame'_j = frame_j A_j turns about its own z: placement' = A_{j-1}^T P_j A_j
            rot[j - 1] = fold_prev.T @ placement.rotation @ fold
            trans[j - 1] = fold_prev.T @ placement.translation
            body = model.inertias[j]
            c = fold.T @ body.lever
            i_com = fold.T @ body.inertia @ fold
            mass[j - 1] = body.mass
            com[j - 1] = c
            inertia[j - 1] = i_com + body.mass * (c @ c * np.eye(3) - np.outer(c, c))
            fold_prev = fold
        constants = (rot, trans, mass, com, inertia, np.array(model.armature, dtype=float),
                     np.array(model.gravity.linear, dtype=float))
        for arr in constants:
            arr.setflags(write=False)
        return constants

    def _link_offsets(self, model: pin.Model) -> tuple[np.ndarray, np.ndarray]:
        """Each link frame's fixed placement in its joint's kernel frame (the joint frame with its axis folded to z):
        rotations (nq, 3, 3) and translations (nq, 3) m, from both frames at q = 0."""
        data = model.createData()
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        rot_chain, trans_chain = self.kernel_constants[:2]
        rotation, translation = np.empty((self.nq, 3, 3)), np.empty((self.nq, 3))
        frame_rotation, frame_origin = np.eye(3), np.zeros(3)  # joint k's kernel frame at q = 0, world
        for k, link in enumerate(self.link_names):
            frame_origin = frame_origin + frame_rotation @ trans_chain[k]
            frame_rotation = frame_rotation @ rot_chain[k]
            placement = data.oMf[self._link_frame[link]]
            rotation[k] = frame_rotation.T @ placement.rotation
            translation[k] = frame_rotation.T @ (placement.translation - frame_origin)
        return rotation, translation

    def link_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every link's world rotation (nq, 3, 3), origin (nq, 3) m and frame Jacobian (nq, 6, nq) at q (nq,) rad:
        [linear; angular] rows of the link frame's origin, world-aligned (Pinocchio's ``getFrameJacobian`` with
        ``LOCAL_WORLD_ALIGNED``), columns of the joints after the link zero. Compiled; q must be a finite float64
        (nq,) array (not checked: the per-sample path)."""
        rotation, origin, jacobian = np.empty((self.nq, 3, 3)), np.empty((self.nq, 3)), np.empty((self.nq, 6, self.nq))
        self.kernels.link_frames(q, rotation, origin, jacobian)
        return rotation, origin, jacobian

    def with_spring_joints(self, joints: Sequence[str | int]) -> "Robot":
        """A new Robot whose ``joints`` (names or indices) carry a parallel spring (coefficients zero)."""
        index = []
        for joint in joints:
            if isinstance(joint, (int, np.integer)):
                if not 0 <= int(joint) < self.nq:
                    raise InputError(f"spring_joints: joint index {joint} outside 0..{self.nq - 1}")
                index.append(int(joint))
            elif joint in self.joint_names:
                index.append(self.joint_names.index(joint))
            else:
                raise InputError(f"spring_joints: {joint!r} is not one of {', '.join(self.joint_names)}")
        robot = self._copy(self._model.copy(), self.name)
        robot._set_torque_terms(tuple(sorted(set(index))), None, self.torque_offset)
        return robot

    def _set_torque_terms(self, spring_joints: tuple[int, ...], coefficients: np.ndarray | None,
                          offset: np.ndarray) -> None:
        coefficients = np.zeros((len(spring_joints), SPRING_BASIS_SIZE)) if coefficients is None else \
            np.array(coefficients, dtype=float).reshape(len(spring_joints), SPRING_BASIS_SIZE)
        offset = np.array(offset, dtype=float)
        coefficients.setflags(write=False)
        offset.setflags(write=False)
        self.spring_joints, self.spring_coefficients, self.torque_offset = spring_joints, coefficients, offset
        # (joint, coefficients as Python floats) for the per-sample path's plain math (spring_torque_at)
        self._spring_terms = tuple((joint, tuple(map(float, row))) for joint, row in zip(spring_joints, coefficients))

    def _copy(self, model: pin.Model, name: str) -> "Robot":
        robot = Robot(model, name=name, urdf_path=self.urdf_path, base=self.base_link, tip=self.tip_link,
                      link_names=self.link_names)
        for pose_name, pose in self._poses.items():
            robot._add_pose(pose_name, pose)
        robot._link_radii = self._link_radii.copy()
        robot._set_torque_terms(self.spring_joints, self.spring_coefficients, self.torque_offset)
        return robot

    def with_dynamic_parameters(self, parameters: np.ndarray, *, damping: np.ndarray | None = None,
                                friction: np.ndarray | None = None, torque_offset: np.ndarray | None = None,
                                spring_coefficients: np.ndarray | None = None,
                                name: str | None = None) -> "Robot":
        """A new Robot with the same kinematics and other inertial parameters.

        Parameters
        ----------
        parameters : (nq, 10) array
            Per link, Pinocchio's dynamic parameters ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy,
            I_xz, I_yz, I_zz]`` (kg, kg·m, kg·m²; inertia about the joint origin, joint frame).
        damping, friction : (nq,) arrays, optional
            Viscous (N·m·s/rad) and Coulomb (N·m) joint friction; default: this robot's.
        torque_offset : (nq,) array, optional
            Joint-torque sensor offsets (N·m); default: this robot's.
        spring_coefficients : (len(spring_joints), 4) array, optional
            Spring torque coefficients of the spring-loaded joints (N·m); default: this robot's.
        """
        parameters = np.asarray(parameters, dtype=float)
        if parameters.shape != (self.nq, 10) or not np.all(np.isfinite(parameters)):
            raise InputError(f"parameters: expected finite values of shape ({self.nq}, 10)")
        if np.any(parameters[:, 0] <= 0):
            raise InputError("parameters: every link mass must be positive")
        model = self._model.copy()
        for j in range(self.nq):
            model.inertias[j + 1] = pin.Inertia.FromDynamicParameters(parameters[j])
        if damping is not None:
            model.damping = as_joint_vector(damping, "damping", self.nq)
        if friction is not None:
            model.friction = as_joint_vector(friction, "friction", self.nq)
        robot = self._copy(model, name or self.name)
        if spring_coefficients is not None:
            coefficients = np.asarray(spring_coefficients, dtype=float)
            if coefficients.shape != (len(self.spring_joints), SPRING_BASIS_SIZE) or not np.all(np.isfinite(coefficients)):
                raise InputError(f"spring_coefficients: expected finite values of shape "
                                 f"({len(self.spring_joints)}, {SPRING_BASIS_SIZE}), got {coefficients.shape}")
        else:
            coefficients = self.spring_coefficients
        offset = self.torque_offset if torque_offset is None else as_joint_vector(torque_offset, "torque_offset",
                                                                                   self.nq)
        robot._set_torque_terms(self.spring_joints, coefficients, offset)
        return robot

    def dynamic_parameters(self) -> np.ndarray:
        """Per-link dynamic parameters, shape (nq, 10); see :meth:`with_dynamic_parameters`."""
        return np.array([self._model.inertias[j].toDynamicParameters() for j in range(1, self.nq + 1)])

    # -- read-only views ------------------------------------------------------------------------
    @property
    def pin_model(self) -> pin.Model:
        """A copy of the Pinocchio model of the chain (the Robot's own stays untouched)."""
        return self._model.copy()

    @property
    def _data(self) -> pin.Data:
        data = getattr(self._local, "data", None)
        if data is None:
            data = self._local.data = self._model.createData()
        return data

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, nq={self.nq}, joints={list(self.joint_names)})"

    def link_index(self, link: str) -> int:
        """Index (0-based joint index) of ``link`` in :attr:`link_names`."""
        try:
            return self.link_names.index(link)
        except ValueError:
            raise InputError(f"link: {link!r} is not one of {', '.join(self.link_names)}") from None

    # -- batched dynamics ------------------------------------------------------------------------
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque g(q): q (nq,) or (N, nq) rad -> N·m, same shape."""
        return kernels.gravity(self.kernels, q)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """RNEA τ = M(q) q̈ + C(q, q̇) q̇ + g(q): arrays (nq,) or (N, nq) in rad, rad/s, rad/s² -> N·m.

        Joint friction is separate: add :meth:`joint_friction` for the torque a motor must give.
        """
        return kernels.inverse_dynamics(self.kernels, q, qd, qdd)

    def spring_torque(self, q: np.ndarray) -> np.ndarray:
        """Torque of the parallel springs on their joints (N·m, zero elsewhere): q (nq,) or (N, nq) rad -> same
        shape. It helps the actuators carry the arm, so a joint-torque sensor that excludes it reads less."""
        q = np.asarray(q, dtype=float)
        result = np.zeros_like(q)
        if q.ndim == 1:  # one configuration (the per-sample path): plain math, numpy's overhead would dominate
            for joint, coefficients in self._spring_terms:
                result[joint] = spring_torque_at(float(q[joint]), coefficients)
            return result
        for row, joint in enumerate(self.spring_joints):
            result[..., joint] = spring_basis(q[..., joint]) @ self.spring_coefficients[row]
        return result

    def extra_joint_torque(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """What the joint-torque sensors read beyond the rigid-body dynamics (N·m): friction
        (:meth:`joint_friction`), the sensor offsets, less the parallel springs' torque
        (:meth:`spring_torque`). Arrays (nq,) or (N, nq) in rad, rad/s."""
        return self.joint_friction(qd) + self.torque_offset - self.spring_torque(q)

    def sensor_torque_terms(self) -> np.ndarray:
        """The per-joint constants of :meth:`extra_joint_torque` as the compiled per-sample detector updates take
        them: (nq, 7) columns damping (N·m·s/rad), Coulomb friction (N·m), sensor offset (N·m) and the parallel
        spring's four coefficients of :func:`spring_basis` (N·m, zero on joints without a spring)."""
        terms = np.zeros((self.nq, 3 + SPRING_BASIS_SIZE))
        terms[:, 0], terms[:, 1], terms[:, 2] = self.damping, self.friction, self.torque_offset
        for joint, coefficients in self._spring_terms:
            terms[joint, 3:] = coefficients
        return terms

    def expected_torque(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """The joint torque the sensors should read without contact (N·m): RNEA + :meth:`extra_joint_torque`."""
        return self.inverse_dynamics(q, qd, qdd) + self.extra_joint_torque(q, qd)

    def joint_friction(self, qd: np.ndarray) -> np.ndarray:
        """Friction torque the joints resist with: damping · q̇ + friction · sign(q̇) (N·m), same shape as qd.

        sign is smoothed (:func:`smooth_sign`), so the Coulomb term vanishes at rest.
        """
        qd = as_joint_array(qd, "qd", self.nq)
        return self.damping * qd + self.friction * smooth_sign(qd)

    # -- per-configuration quantities (Pinocchio) ---------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia matrix M(q), (nq, nq) kg·m², for q (nq,) rad (armature included)."""
        q = as_joint_vector(q, "q", self.nq)
        m = pin.crba(self._model, self._data, q)
        return np.where(self._upper_triangle, m, m.T)

    def momentum_terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The momentum observer's per-sample terms at one state: p = M(q) q̇ (nq,) and
        Cᵀ(q, q̇) q̇ − g(q) − :meth:`extra_joint_torque` (nq,) N·m. For the per-sample hot path: q and qd
        must be finite float64 (nq,) arrays (not checked; :class:`torquewatch.Sample` does that)."""
        momentum, terms = np.empty(self.nq), np.empty(self.nq)
        self.kernels.momentum_terms(q, qd, momentum, terms)  # M q̇ and Cᵀ q̇ − g, compiled (one Newton-Euler in duals)
        terms -= self.damping * qd + self.friction * smooth_sign(qd) + self.torque_offset
        for joint, coefficients in self._spring_terms:
            terms[joint] += spring_torque_at(float(q[joint]), coefficients)
        return momentum, terms

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis matrix C(q, q̇), (nq, nq), with Ṁ − 2C skew-symmetric (Pinocchio's)."""
        q = as_joint_vector(q, "q", self.nq)
        qd = as_joint_vector(qd, "qd", self.nq)
        return np.array(pin.computeCoriolisMatrix(self._model, self._data, q, qd))

    def link_pose(self, q: np.ndarray, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (3, 3) and position (3,) m of ``link``'s frame at q (nq,) rad."""
        q = as_joint_vector(q, "q", self.nq)
        frame = self._link_frame[self.link_names[self.link_index(link)]]
        pin.framesForwardKinematics(self._model, self._data, q)
        placement = self._data.oMf[frame]
        return np.array(placement.rotation), np.array(placement.translation)

    def link_motion(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, link: str) -> tuple[np.ndarray, ...]:
        """``link``'s world rotation (3, 3), angular velocity ω (3,) rad/s, angular acceleration α (3,) rad/s² and the
        classical linear acceleration of its origin (3,) m/s², world frame, at (q, q̇, q̈) (nq,) each."""
        q = as_joint_vector(q, "q", self.nq)
        qd = as_joint_vector(qd, "qd", self.nq)
        qdd = as_joint_vector(qdd, "qdd", self.nq)
        frame = self._link_frame[self.link_names[self.link_index(link)]]
        data = self._data
        pin.forwardKinematics(self._model, data, q, qd, qdd)
        pin.updateFramePlacements(self._model, data)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        velocity = pin.getFrameVelocity(self._model, data, frame, world)
        acceleration = pin.getFrameClassicalAcceleration(self._model, data, frame, world)
        return (np.array(data.oMf[frame].rotation), np.array(velocity.angular), np.array(acceleration.angular),
                np.array(acceleration.linear))

    def joint_origins(self, q: np.ndarray) -> np.ndarray:
        """World positions of every joint origin, (nq, 3) m, at q (nq,) rad."""
        q = as_joint_vector(q, "q", self.nq)
        pin.forwardKinematics(self._model, self._data, q)
        return np.array([self._data.oMi[j].translation for j in range(1, self.nq + 1)])

    def point_jacobian(self, q: np.ndarray, link: str, point: np.ndarray) -> np.ndarray:
        """Linear Jacobian (3, nq) of a point on ``link``, world frame.

        Parameters
        ----------
        q : (nq,) array, rad
        link : str, one of :attr:`link_names`
        point : (3,) array, the point in the link's frame (m)

        With a world-frame force F (N) at that point, the joint torque it causes is ``J.T @ F``.
        """
        q = as_joint_vector(q, "q", self.nq)
        point = np.asarray(point, dtype=float)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise InputError(f"point: expected 3 finite coordinates (m), got shape {point.shape}")
        frame = self._link_frame[self.link_names[self.link_index(link)]]
        data = self._data
        pin.computeJointJacobians(self._model, data, q)
        pin.updateFramePlacements(self._model, data)
        jac = pin.getFrameJacobian(self._model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        offset = data.oMf[frame].rotation @ point
        # v_point = v_frame + ω × r  =>  J_point = J_v − [r]× J_ω
        return jac[:3] - np.cross(offset[:, None], jac[3:], axis=0)

    def random_configuration(self, n: int, rng: np.random.Generator, *, margin: float = 0.05) -> np.ndarray:
        """``n`` joint configurations (n, nq) rad drawn uniformly inside the limits (less ``margin``)."""
        lower = np.where(np.isfinite(self.position_lower), self.position_lower + margin, -np.pi)
        upper = np.where(np.isfinite(self.position_upper), self.position_upper - margin, np.pi)
        return rng.uniform(lower, upper, size=(n, self.nq))


def perturbed_robot(robot: Robot, rng: np.random.Generator, *, model_error: float = 0.03,
                    payload_kg: float = 0.0) -> Robot:
    """The 'real' robot: link masses scaled by 1 + U(±model_error), centres of mass shifted by up to
    ``model_error`` × 0.1 m, and an optional point payload at the last link's tool point (``Robot.tool_point``)."""
    params = robot.dynamic_parameters().copy()
    nq = robot.nq
    for j in range(nq):
        mass = params[j, 0]
        com = params[j, 1:4] / mass
        new_mass = mass * (1.0 + rng.uniform(-model_error, model_error))
        new_com = com + rng.uniform(-1, 1, 3) * model_error * 0.1
        # keep the rotational inertia about the centre of mass: I_o = I_c + m S(c)ᵀS(c)
        inertia_o = _inertia_matrix(params[j, 4:])
        inertia_c = inertia_o - mass * _lever_term(com)
        new_o = inertia_c * (new_mass / mass) + new_mass * _lever_term(new_com)
        params[j, 0], params[j, 1:4], params[j, 4:] = new_mass, new_mass * new_com, _inertia_vector(new_o)
    if payload_kg > 0:
        params[-1] += point_mass_parameters(payload_kg, robot.tool_point)
    return robot.with_dynamic_parameters(params, name=f"{robot.name} (perturbed)")


def point_mass_parameters(mass_kg: float, point: np.ndarray) -> np.ndarray:
    """The dynamic parameters (10,) of a point mass ``mass_kg`` kg at ``point`` (3,) m of a link's frame, in the
    order of :meth:`Robot.with_dynamic_parameters` (they add to a link's)."""
    point = np.asarray(point, dtype=float)
    return np.concatenate([[mass_kg], mass_kg * point, _inertia_vector(mass_kg * _lever_term(point))])


def _lever_term(c: np.ndarray) -> np.ndarray:
    return (c @ c) * np.eye(3) - np.outer(c, c)


def _inertia_matrix(v: np.ndarray) -> np.ndarray:
    ixx, ixy, iyy, ixz, iyz, izz = v
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _inertia_vector(m: np.ndarray) -> np.ndarray:
    return np.array([m[0, 0], m[0, 1], m[1, 1], m[0, 2], m[1, 2], m[2, 2]])


def random_surface_push(robot: Robot, link: int, rng: np.random.Generator, *, along: tuple[float, float] = (0.1, 0.9),
                        max_angle_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A random point on link ``link``'s capsule surface (``along`` its axis, as fractions) and a unit push
    direction into the surface within ``max_angle_deg`` of the inward normal; both in the link frame."""
    start, end, radius = robot.link_capsules()[link]
    axis = end - start
    length = np.linalg.norm(axis)
    direction = axis / length if length > 1e-6 else np.array([0.0, 0.0, 1.0])
    normal = rng.normal(size=3)
    normal -= normal @ direction * direction
    normal /= np.linalg.norm(normal)
    point = start + rng.uniform(*along) * axis + radius * normal
    tangent = rng.normal(size=3)
    tangent -= tangent @ normal * normal
    tangent /= np.linalg.norm(tangent)
    push = -normal + np.tan(np.radians(rng.uniform(0.0, max_angle_deg))) * tangent
    return point, push / np.linalg.norm(push)


def random_targets(robot: Robot, rng: np.random.Generator, n: int, *, start: np.ndarray,
                   amplitude: float = 0.3) -> np.ndarray:
    """``n`` targets (n, nq) rad, each joint uniform within ±``amplitude`` of ``start``, inside the limits."""
    lower, upper = robot.position_lower + 0.05, robot.position_upper - 0.05
    return np.clip(start + rng.uniform(-amplitude, amplitude, size=(n, robot.nq)), lower, upper)
