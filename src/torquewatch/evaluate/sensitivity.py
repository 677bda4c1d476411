"""``torquewatch sensitivity``: the sensitivity map of a detector written as JSON, a per-link table and a
rendered heatmap (the map itself is :mod:`torquewatch.sensitivity`)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..detect import Detector
from ..sensitivity import UNFELT_N, SensitivityMap, sensitivity_map

__all__ = ["SensitivityResult", "run_sensitivity", "write_sensitivity"]

log = logging.getLogger(__name__)


@dataclass
class SensitivityResult:
    summary: dict
    map: SensitivityMap
    files: list[Path]


def run_sensitivity(detector: Detector, poses: np.ndarray, *, pose_label: str | list[float], out: Path | None,
                    friction: float = 0.5, rate_hz: float = 100.0, render: bool = True,
                    progress: Callable[[int, int], None] | None = None) -> SensitivityResult:
    """The map of ``detector`` at ``poses`` (S, nq) rad; ``sensitivity.json`` and ``sensitivity.png`` in ``out``."""
    result = sensitivity_map(detector, poses, friction=friction, rate_hz=rate_hz, progress=progress)
    summary = result.as_dict(pose_label)
    summary["rate_hz"] = rate_hz
    calibration = detector.calibration
    summary["calibrated"] = calibration is not None
    files: list[Path] = []
    if out is not None:
        files = write_sensitivity(Path(out), summary, result, render=render, robot=detector.nominal_robot)
    return SensitivityResult(summary, result, files)


def write_sensitivity(out: Path, summary: dict, result: SensitivityMap, *, render: bool = True,
                      robot=None) -> list[Path]:
    """``sensitivity.json`` and (``render``) ``sensitivity.png`` drawn on ``robot`` (default: the map's; the
    nominal model renders where an identified one's inertias are not physical)."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "sensitivity.json"]
    files[0].write_text(json.dumps(summary, indent=2) + "\n")  # inf where a push moves no joint (JSON: Infinity)
    if render:
        try:
            files.append(_render(out / "sensitivity.png", result, robot or result.robot))
        except Exception as err:  # no OpenGL on this machine: the numbers are still written
            log.warning("could not render the sensitivity map (%s: %s); set MUJOCO_GL=egl or osmesa",
                        type(err).__name__, err)
    return files


def _render(path: Path, result: SensitivityMap, robot) -> Path:
    from ..sim import ArmSimulator
    from ..sim.render import render_state
    from .plots import force_colours, save_sensitivity_image

    model = ArmSimulator(robot).model
    images = {}
    for key, label in (("normal_n", "inward normal"), ("worst_n", f"worst direction, friction cone μ = "
                                                                  f"{result.friction:g}")):
        values = np.median(getattr(result, key), axis=0)  # per point, over the poses
        sizes = np.where(values > UNFELT_N, 0.011, 0.008)
        images[label] = render_state(model, result.q[0], points=result.point_world[0], point_rgba=force_colours(values),
                                     point_size=sizes, width=640, height=560, distance=1.25)
    poses = result.q.shape[0]
    title = (f"{result.detector}: the smallest push each point feels"
             + (f" (median over {poses} poses, drawn at the first)" if poses > 1 else ""))
    links = {name: (entry["normal"]["median_n"], entry["worst"]["median_n"])
             for name, entry in result.link_summary().items()}
    return save_sensitivity_image(images, path, title=title, high_n=UNFELT_N, links=links)
