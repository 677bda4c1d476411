"""Offscreen images of the simulated arm (MuJoCo renderer, headless with MUJOCO_GL=egl)."""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["render_state"]


def _check_gl_backend() -> None:
    """Raise (instead of letting GLFW abort the process) when MuJoCo was imported without a headless backend."""
    import os

    from mujoco import gl_context

    context = getattr(gl_context, "GLContext", None)
    module = getattr(context, "__module__", "")
    if context is None or "_MissingGLContext" in getattr(context, "__name__", ""):
        raise RuntimeError("MuJoCo has no OpenGL backend (install libegl1 libgl1-mesa-dri, or set MUJOCO_GL=osmesa)")
    if module.endswith("glfw") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise RuntimeError("MuJoCo was imported with its GLFW backend and there is no display; set MUJOCO_GL=egl "
                           "before importing mujoco")


def render_state(model: mujoco.MjModel, qpos: np.ndarray, *, true_point: np.ndarray | None = None,
                 estimated_point: np.ndarray | None = None, estimated_force: np.ndarray | None = None,
                 true_force: np.ndarray | None = None, width: int = 800, height: int = 600,
                 force_scale: float = 0.02, points: np.ndarray | None = None, point_rgba: np.ndarray | None = None,
                 point_size: np.ndarray | float = 0.008, distance: float = 1.9) -> np.ndarray:
    """An RGB image (height, width, 3) of the arm at ``qpos`` with markers: the true contact point (green)
    and force (green arrow), the estimated point (red) and force (red arrow, ``force_scale`` m per N); and
    coloured dots ``points`` (P, 3) m world, colours ``point_rgba`` (P, 4), radius ``point_size`` m ((P,) or one)
    (the sensitivity map). The camera looks at the arm's centre from ``distance`` m."""
    _check_gl_backend()
    data = mujoco.MjData(model)
    saved_rgba = model.geom_rgba.copy()
    arm = model.geom_bodyid > 0
    model.geom_rgba[arm, 3] = 0.45  # see the markers through the links
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = np.mean(data.xpos[1:], axis=0)
    camera.distance = distance
    camera.azimuth = 150.0
    camera.elevation = -20.0
    extra = 0 if points is None else len(points)
    renderer = mujoco.Renderer(model, height, width, max_geom=10000 + extra)
    try:
        renderer.update_scene(data, camera)
        scene = renderer.scene

        def add(kind, size, pos, rgba):
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float), np.eye(3).reshape(-1),
                                np.asarray(rgba, np.float32))
            scene.ngeom += 1
            return geom

        def arrow(point, force, rgba):
            # the force acts on the arm at ``point``: draw it arriving there
            tail = point - force_scale * force
            geom = add(mujoco.mjtGeom.mjGEOM_ARROW, [0.01, 0.01, 0.01], tail, rgba)
            mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_ARROW, 0.02, np.asarray(tail, float),
                                 np.asarray(point, float))

        if points is not None:
            sizes = np.broadcast_to(np.asarray(point_size, dtype=float), (len(points),))
            for point, rgba, size in zip(np.asarray(points, dtype=float), np.asarray(point_rgba, dtype=float), sizes):
                add(mujoco.mjtGeom.mjGEOM_SPHERE, [size, 0, 0], point, rgba)
        if true_point is not None:
            add(mujoco.mjtGeom.mjGEOM_SPHERE, [0.035, 0, 0], true_point, [0.1, 0.8, 0.2, 1.0])
            if true_force is not None and np.linalg.norm(true_force) > 0:
                arrow(np.asarray(true_point, float), np.asarray(true_force, float), [0.1, 0.8, 0.2, 0.9])
        if estimated_point is not None:
            add(mujoco.mjtGeom.mjGEOM_SPHERE, [0.03, 0, 0], estimated_point, [0.9, 0.1, 0.1, 1.0])
            if estimated_force is not None:
                arrow(np.asarray(estimated_point, float), np.asarray(estimated_force, float), [0.9, 0.1, 0.1, 0.9])
        return renderer.render().copy()
    finally:
        renderer.close()
        model.geom_rgba[:] = saved_rgba
