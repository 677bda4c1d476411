"""The compiled kernels per instruction set (torquewatch._kernels_<isa>): each one this CPU supports gives the
results of the baseline module (to 1e-12 relative, the contact fits' ill-conditioned forces aside), the choice at
import follows the CPU and TORQUEWATCH_ISA, and an instruction set the CPU lacks is an error, not a crash."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import torquewatch as tw
from torquewatch import _kernels
from torquewatch.detect.contact import ContactSurface

RELATIVE = 1e-12


def assert_relatively_close(actual: np.ndarray, expected: np.ndarray, what: str, rtol: float = RELATIVE) -> None:
    """|actual - expected| <= rtol max(|expected|, 1) element-wise over the array (scaled by its largest value)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, what
    scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
    error = float(np.abs(actual - expected).max(initial=0.0))
    assert error <= rtol * scale, f"{what}: differs by {error:.3g} (scale {scale:.3g})"


def other_isas() -> list[str]:
    return [isa for isa in _kernels.supported_isas() if isa != "baseline"]


@pytest.fixture(params=other_isas() or [pytest.param(None, marks=pytest.mark.skip(
    reason="this CPU supports only the baseline kernels: nothing to compare them with"))])
def isa(request):
    return request.param


def chains(robot: tw.Robot, isa: str):
    """The robot's compiled constants in the baseline module and in isa's."""
    out = []
    for module in (_kernels.load_isa("baseline"), _kernels.load_isa(isa)):
        chain = module.ChainKernels(*robot.kernel_constants)
        chain.set_link_offsets(*robot._link_offsets(robot.pin_model))
        out.append(chain)
    return out


@pytest.mark.parametrize("name", ["baxter_left", "panda", "ur5"])
def test_every_instruction_set_gives_the_baselines_dynamics(isa, name):
    robot = tw.load_robot(name)
    reference, chain = chains(robot, isa)
    rng = np.random.default_rng(7)
    for rows in (1, 5, 63, 64, 77, 1000):  # the per-sample unit below 64 rows, the batched one from 64; tails
        q = robot.random_configuration(rows, rng) + rng.normal(scale=3.0, size=(rows, robot.nq))
        qd, qdd = rng.normal(size=q.shape), rng.normal(size=q.shape)
        expected, actual = np.empty_like(q), np.empty_like(q)
        assert reference.gravity(q, expected) and chain.gravity(q, actual)
        assert_relatively_close(actual, expected, f"{isa} gravity, {rows} rows")
        assert reference.inverse_dynamics(q, qd, qdd, expected) and chain.inverse_dynamics(q, qd, qdd, actual)
        assert_relatively_close(actual, expected, f"{isa} inverse dynamics, {rows} rows")
    q, qd = robot.random_configuration(1, rng)[0], rng.normal(size=robot.nq)
    results = []
    for c in (reference, chain):
        momentum, coriolis_gravity = np.empty(robot.nq), np.empty(robot.nq)
        c.momentum_terms(q, qd, momentum, coriolis_gravity)
        rotation, origin = np.empty((robot.nq, 3, 3)), np.empty((robot.nq, 3))
        jacobian = np.empty((robot.nq, 6, robot.nq))
        c.link_frames(q, rotation, origin, jacobian)
        results.append((momentum, coriolis_gravity, rotation, origin, jacobian))
    for field, expected, actual in zip(("momentum", "coriolis_gravity", "rotation", "origin", "jacobian"),
                                       *results):
        assert_relatively_close(actual, expected, f"{isa} {field}")


@pytest.mark.parametrize("n, sigma_q", [(1000, 0.01), (77, 0.2)])  # the short-offset series and full sin/cos
def test_every_instruction_set_gives_the_baselines_seed_filter(isa, n, sigma_q):
    robot = tw.load_robot("baxter_left")
    q_ref = robot.named_poses["neutral"]
    tau = robot.gravity(q_ref) + 0.4
    outputs = []
    for c in chains(robot, isa):
        out = [np.empty((n, 7)), np.empty(n), np.empty((n, 7)), np.empty(7), np.empty(7)]
        log_eta = c.seed_pf_step(q_ref, tau, sigma_q, 0.5, 3, 11, *out)
        outputs.append([log_eta, *out])
    for field, expected, actual in zip(("log_eta", "particles", "loglik", "prior", "mean", "predicted"),
                                       *outputs):
        assert_relatively_close(actual, expected, f"{isa} seed_pf_step {field}")
    draws = [module.draw_truncated_normal for module in (_kernels.load_isa("baseline"), _kernels.load_isa(isa))]
    normals = []
    for draw in draws:
        out = np.empty(7001)
        draw(5, 9, out)
        normals.append(out)
    assert_relatively_close(normals[1], normals[0], f"{isa} truncated normals")


def test_every_instruction_set_gives_the_baselines_contact_filter(isa):
    """The contact filter's step: the same proposals, resampling and costs; the forces to 1e-12 of the largest
    where the fit is well conditioned. On links whose Jacobian has rank below 3 (the first three of Baxter), the
    force along the unobservable direction is fixed only by the small ridge: there the cost is flat, and the
    vector code's other rounding (FMA contraction) moves the force by up to 3e-7 N and the cost by 1e-7 (1e-9
    relative): asserted to 1e-8 relative."""
    robot = tw.load_robot("baxter_left")
    surface = ContactSurface(robot)
    frames = surface.frames(robot.named_poses["neutral"])
    rng = np.random.default_rng(2)
    n = 1000
    link = rng.integers(-1, robot.nq, n).astype(np.int32)  # -1: not yet born
    point = surface.start[np.maximum(link, 0)] + 0.5 * surface.axis[np.maximum(link, 0)]
    y = np.linspace(-3.0, 4.0, robot.nq)
    outputs = []
    for module in (_kernels.load_isa("baseline"), _kernels.load_isa(isa)):
        out = [np.empty(n, np.int32), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty(n),
               np.empty(n, np.int32), np.empty(n, np.int32), np.empty((n, 3)), np.empty(12)]
        log_mean = module.dynamics_pf_step(frames.rotation, frames.origin, frames.jacobian, surface.start,
                                           surface.axis, surface.radius, surface.u, surface.v, surface.end_cap,
                                           link, point, y, np.full(robot.nq, 2.0), 0.6, 1e-6, 80.0, 0.01, 0.1,
                                           4, 5, *out)
        outputs.append((log_mean, *out))
    (log0, link0, point0, normal0, force0, ll0, index0, next_link0, next_point0, estimate0), \
        (log1, link1, point1, normal1, force1, ll1, index1, next_link1, next_point1, estimate1) = outputs
    np.testing.assert_array_equal(link1, link0)
    np.testing.assert_array_equal(index1, index0)
    np.testing.assert_array_equal(next_link1, next_link0)
    assert_relatively_close(next_point1, next_point0, f"{isa} resampled points")
    assert estimate1[0] == estimate0[0]  # the estimate's link; its force, point and misfit on it
    assert_relatively_close(estimate1[1:], estimate0[1:], f"{isa} estimate", rtol=1e-8)
    assert_relatively_close(point1, point0, f"{isa} points")
    assert_relatively_close(normal1, normal0, f"{isa} normals")
    assert_relatively_close(ll1, ll0, f"{isa} log-likelihoods", rtol=1e-8)
    assert_relatively_close(log1, log0, f"{isa} log mean likelihood", rtol=1e-8)
    observable = link0 >= 3  # Baxter's links 0-2: Jacobians of rank below 3 at the neutral pose
    assert_relatively_close(force1[observable], force0[observable], f"{isa} forces")
    assert_relatively_close(ll1[observable], ll0[observable], f"{isa} log-likelihoods of observable fits")


def test_the_import_takes_the_widest_supported_instruction_set():
    assert _kernels.supported_isas()[-1] == "baseline"
    assert set(_kernels.supported_isas()) <= set(_kernels.built_isas())
    if "TORQUEWATCH_ISA" not in os.environ:
        assert _kernels.ISA == _kernels.supported_isas()[0]
    assert _kernels.load_isa(_kernels.ISA).ISA == _kernels.ISA


def _import_with(isa: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, TORQUEWATCH_ISA=isa)
    code = "import torquewatch as tw, torquewatch._kernels as k; print(k.ISA, tw.load_robot('panda').gravity([0.0] * 7)[1])"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("isa", _kernels.supported_isas())
def test_torquewatch_isa_forces_each_supported_one(isa):
    result = _import_with(isa)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[0] == isa


@pytest.mark.parametrize("isa", ["sse9", *[isa for isa in _kernels.ISAS if isa not in _kernels.supported_isas()]])
def test_an_unknown_or_unsupported_instruction_set_is_an_error_not_a_crash(isa):
    result = _import_with(isa)
    assert result.returncode == 1, (result.returncode, result.stderr)  # a Python exception, not a signal
    assert "IsaError" in result.stderr and f"TORQUEWATCH_ISA={isa!r}" in result.stderr
    with pytest.raises(_kernels.IsaError, match=isa):
        _kernels.load_isa(isa)


def test_info_and_bench_say_which_instruction_set_runs():
    from typer.testing import CliRunner

    from torquewatch.cli import app

    result = CliRunner().invoke(app, ["info", "panda", "--json"])
    assert result.exit_code == 0, result.output
    import json

    assert json.loads(result.output)["isa"] == _kernels.ISA
    result = CliRunner().invoke(app, ["bench", "--quick", "--json", "--kernel", "gravity", "--kernel", "mujoco_step",
                                      "--kernel", "simulate", "--robot", "panda"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["isa"] == _kernels.ISA
    rows = {(r["kernel"], r["n"]): r for r in payload["results"]}
    assert {("mujoco_step", 1000), ("simulate", 1000)} <= set(rows)
    fraction = rows["simulate", 1000]["fraction_of_mujoco_step"]
    assert 0.05 < fraction < 1.5  # the servo loop around mj_step costs something, never a multiple of it


@pytest.mark.parametrize("rows", [8, 16, 64, 77, 1000])
def test_gravity_and_dynamics_may_write_over_their_input(rows):
    """``out`` may be ``q`` itself (numpy's in-place style): a block is read whole before its rows are written,
    and no store of a row reaches into the next block (the 4-wide stores past a row's end stay in its block)."""
    robot = tw.load_robot("baxter_left")
    rng = np.random.default_rng(rows)
    q = robot.random_configuration(rows, rng)
    qd, qdd = rng.normal(size=q.shape), rng.normal(size=q.shape)
    # gravity tilted off joint 0's axis (a mount on a slope): every angle matters, s0's too
    constants = (*robot.kernel_constants[:6], np.array([2.0, -1.0, -9.5]))
    for isa in _kernels.supported_isas():
        chain = _kernels.load_isa(isa).ChainKernels(*constants)
        expected_gravity, expected_dynamics = np.empty_like(q), np.empty_like(q)
        assert chain.gravity(q, expected_gravity) and chain.inverse_dynamics(q, qd, qdd, expected_dynamics)
        in_place = q.copy()
        assert chain.gravity(in_place, in_place)
        assert_relatively_close(in_place, expected_gravity, f"{isa} gravity in place, {rows} rows")
        in_place = q.copy()
        assert chain.inverse_dynamics(in_place, qd, qdd, in_place)
        assert_relatively_close(in_place, expected_dynamics, f"{isa} inverse dynamics in place, {rows} rows")


def test_gravity_off_the_first_axis_matches_pinocchio():
    """With gravity tilted off joint 0's axis the kernels need joint 0's angle (the level-base shortcut, which
    skips its sin and cos, must not apply): every module against Pinocchio with the same gravity."""
    import pinocchio as pin

    robot = tw.load_robot("baxter_left")
    tilted = np.array([2.0, -1.0, -9.5])
    model = robot.pin_model.copy()
    model.gravity.linear = tilted
    data = model.createData()
    q = robot.random_configuration(100, np.random.default_rng(3))
    expected = np.array([pin.computeGeneralizedGravity(model, data, row) for row in q])
    assert np.abs(expected[:, 0]).max() > 1.0  # joint 0 carries a gravity torque now
    for isa in _kernels.supported_isas():
        chain = _kernels.load_isa(isa).ChainKernels(*robot.kernel_constants[:6], tilted)
        for rows in (1, 100):  # the per-sample and the batched unit
            out = np.empty((rows, robot.nq))
            assert chain.gravity(q[:rows], out)
            np.testing.assert_allclose(out, expected[:rows], rtol=0, atol=1e-9, err_msg=isa)


def test_the_uniform_draws_follow_their_definition_to_the_bit():
    """The contact filter's uniforms (birth stream) and the resampling offset, in every module: the 53 high bits
    of SplitMix64 of (key + i φ), plus 0.5, times 2^-53, exactly (the vector code builds the double in two parts)."""
    from test_kernels import _splitmix64

    seed, step, count = 9, 6, 4 * 1000 + 3
    key = _splitmix64(np.uint64(seed) ^ _splitmix64(np.uint64(step + 0x51ED27)))
    with np.errstate(over="ignore"):
        birth = key ^ np.uint64(0x5EEDB1A7C0FFEE11)
        bits = _splitmix64(birth + np.arange(count, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(11)
        offset_bits = _splitmix64(key ^ np.uint64(0x0123456789ABCDEF)) >> np.uint64(11)
    expected = (bits.astype(np.float64) + 0.5) * 2.0 ** -53
    for isa in _kernels.supported_isas():
        module = _kernels.load_isa(isa)
        out = np.empty(count)
        module.draw_birth_uniforms(seed, step, out)
        np.testing.assert_array_equal(out, expected, err_msg=isa)
        assert module.resampling_offset(seed, step) == (float(offset_bits) + 0.5) * 2.0 ** -53


def test_the_command_with_an_unusable_instruction_set_says_so_in_one_line():
    env = dict(os.environ, TORQUEWATCH_ISA="sse9")
    result = subprocess.run([sys.executable, "-m", "torquewatch", "info", "panda"], env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        "error: TORQUEWATCH_ISA='sse9': unknown instruction set; expected one of avx512, avx2, baseline"]
