"""Collision detectors behind one protocol (see :class:`Detector`).

    det = make_detector("momentum_observer", robot, gain=25.0)
    decision = det.update(Sample(t=t, q=q, qd=qd, tau=tau))

Which detector for which use:
  * ``seed_pf`` — the seed's gravity-only particle filter (corrected). At rest only (``evaluated=False``
    while the arm moves); robust to joint-angle error through its particles. Suits pick-and-hold tasks and
    the seed's experiment.
  * ``residual`` — direct torque residual with filtered derivatives. Works in motion, reacts immediately,
    but needs accelerations: at 100 Hz their lag shows in fast moves.
  * ``momentum_observer`` — the industry's standard: no acceleration, first-order estimate of τ_ext,
    isolation and force identification; the default for motion at 100 Hz and 1 kHz.
  * ``dynamics_pf`` — the contact particle filter on the full dynamics: the posterior probability of a
    contact, its link, point and force at once; rest and motion; the most expensive (one compiled
    particle update per sample: about 0.3 ms per sample at its default 500 particles).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..model import Robot
from ..samples import InputError
from .base import Calibration, Decision, Detector, Parameter
from .dynamics_pf import DynamicsParticleFilter
from .momentum_observer import MomentumObserver
from .residual import TorqueResidual
from .seed_pf import SeedParticleFilter

__all__ = ["Calibration", "Decision", "Detector", "Parameter", "available_detectors", "make_detector",
           "load_detector", "detector_class", "DEFAULT_DETECTOR"]

_REGISTRY: dict[str, type[Detector]] = {cls.kind: cls for cls in (SeedParticleFilter, TorqueResidual,
                                                                  MomentumObserver, DynamicsParticleFilter)}
DEFAULT_DETECTOR = "momentum_observer"
#: Parameters added after configurations were first saved, off (0) in a calibrated configuration that lacks
#: them: its thresholds were chosen without them.
UNCALIBRATED_WITHOUT = ("velocity_filter", "bias_time")


def available_detectors() -> list[str]:
    """Names accepted by :func:`make_detector`."""
    return list(_REGISTRY)


def detector_class(kind: str) -> type[Detector]:
    try:
        return _REGISTRY[kind]
    except KeyError:
        raise InputError(f"detector: unknown detector {kind!r}; available: {', '.join(_REGISTRY)}") from None


def make_detector(kind: str, robot: Robot, **params: Any) -> Detector:
    """A new detector of ``kind`` for ``robot``; unknown or invalid parameters raise InputError."""
    return detector_class(kind)(robot, **params)


def load_detector(path: str | Path, robot: Robot) -> Detector:
    """A detector from a configuration written by :meth:`Detector.save` (parameters and calibration)."""
    try:
        config = json.loads(Path(path).read_text())
    except OSError as err:
        raise InputError(f"config: cannot read {str(path)!r}: {err.strerror}") from err
    except json.JSONDecodeError as err:
        raise InputError(f"config: {str(path)!r} is not JSON: {err}") from err
    if not isinstance(config, dict) or "kind" not in config:
        raise InputError(f"config: {str(path)!r} has no detector 'kind'")
    params = dict(config.get("params", {}))
    if config.get("calibration"):  # calibrated before these terms existed: its thresholds were chosen without them
        spec = detector_class(config["kind"]).parameter_spec()
        for name in UNCALIBRATED_WITHOUT:
            if name in spec and name not in params:
                params[name] = 0.0
    detector = make_detector(config["kind"], robot, **params)
    if "params_given" in config:  # what its user chose, not what its calibration chose for it
        detector._given = frozenset(config["params_given"])
    else:  # saved before calibration chose the velocity low-pass: a recalibration chooses it
        detector._given = frozenset(params) - {"velocity_filter"}
        if config.get("calibration") and float(params.get("velocity_filter", 0.0) or 0.0) > 0.0:
            import logging

            logging.getLogger(__name__).warning(
                "velocity_filter: %s was calibrated with the earlier low-pass of q̇ alone (%g s); it now low-passes "
                "the observer's drive, with somewhat more lag: recalibrate", path, params["velocity_filter"])
    if config.get("calibration"):
        detector._apply_calibration(Calibration.from_dict(config["calibration"]))
    if config.get("payload"):
        from .payload import Payload

        detector._put_payload(Payload.from_dict(config["payload"]))  # its source and uncertainty too
    return detector
