"""Batched kernels against Pinocchio (1e-9 N·m), against themselves, and on bad input."""

import numpy as np
import pinocchio as pin
import pytest
from scipy import stats

import torquewatch as tw
from torquewatch import kernels

ARMS = ["baxter_left", "panda", "ur5"]
TOL = 1e-9


def _random_state(robot, n, rng):
    q = robot.random_configuration(n, rng, margin=0.0)
    qd = rng.uniform(-1, 1, size=q.shape) * robot.velocity_limit
    qdd = rng.normal(scale=5.0, size=q.shape)
    return q, qd, qdd


@pytest.mark.parametrize("name", ARMS)
def test_gravity_matches_pinocchio(name, rng):
    robot = tw.load_robot(name)
    model = robot.pin_model
    data = model.createData()
    q, _, _ = _random_state(robot, 257, rng)  # not a multiple of the SIMD block
    expected = np.array([pin.computeGeneralizedGravity(model, data, row) for row in q])
    np.testing.assert_allclose(robot.gravity(q), expected, rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ARMS)
def test_inverse_dynamics_matches_pinocchio(name, rng):
    robot = tw.load_robot(name)
    model = robot.pin_model
    data = model.createData()
    q, qd, qdd = _random_state(robot, 257, rng)
    expected = np.array([pin.rnea(model, data, a, b, c) for a, b, c in zip(q, qd, qdd)])
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), expected, rtol=0, atol=TOL)


def test_rnea_equals_mass_matrix_times_acceleration_plus_bias(baxter, rng):
    q, qd, qdd = _random_state(baxter, 5, rng)
    for a, b, c in zip(q, qd, qdd):
        bias = baxter.inverse_dynamics(a, b, np.zeros(7))
        np.testing.assert_allclose(baxter.inverse_dynamics(a, b, c), baxter.mass_matrix(a) @ c + bias, atol=TOL)
        # and the bias splits into Coriolis and gravity
        np.testing.assert_allclose(bias, baxter.coriolis_matrix(a, b) @ b + baxter.gravity(a), atol=TOL)


def test_zero_velocity_and_acceleration_give_gravity(baxter, rng):
    q = baxter.random_configuration(33, rng)
    zero = np.zeros_like(q)
    np.testing.assert_allclose(baxter.inverse_dynamics(q, zero, zero), baxter.gravity(q), atol=TOL)


def test_gravity_is_the_gradient_of_potential_energy(baxter, rng):
    model = baxter.pin_model
    data = model.createData()
    q = baxter.random_configuration(1, rng)[0]
    eps = 1e-6

    def potential(qq):
        return pin.computePotentialEnergy(model, data, qq)

    numeric = np.array([(potential(q + eps * e) - potential(q - eps * e)) / (2 * eps) for e in np.eye(7)])
    np.testing.assert_allclose(baxter.gravity(q), numeric, atol=1e-6)


def test_large_angles_all_quadrants(baxter, rng):
    model = baxter.pin_model
    data = model.createData()
    q = rng.uniform(-200, 200, size=(64, 7))
    q[0] = np.array([0.5, 1, 1.5, 2, 2.5, 3, 3.5]) * np.pi  # exact quadrant boundaries
    expected = np.array([pin.computeGeneralizedGravity(model, data, row) for row in q])
    np.testing.assert_allclose(baxter.gravity(q), expected, atol=TOL)


def test_single_and_batched_shapes_agree(baxter, rng):
    q, qd, qdd = _random_state(baxter, 9, rng)
    batched_g = baxter.gravity(q)
    batched_t = baxter.inverse_dynamics(q, qd, qdd)
    assert batched_g.shape == (9, 7) and baxter.gravity(q[3]).shape == (7,)
    for i in range(9):
        np.testing.assert_array_equal(baxter.gravity(q[i]), batched_g[i])
        np.testing.assert_array_equal(baxter.inverse_dynamics(q[i], qd[i], qdd[i]), batched_t[i])
    assert baxter.gravity(np.empty((0, 7))).shape == (0, 7)


def test_non_contiguous_and_integer_inputs(baxter, rng):
    q = baxter.random_configuration(8, rng)
    wide = np.zeros((8, 14))
    wide[:, ::2] = q
    np.testing.assert_array_equal(baxter.gravity(wide[:, ::2]), baxter.gravity(q))
    np.testing.assert_allclose(baxter.gravity([0, 0, 0, 0, 0, 0, 0]), baxter.gravity(np.zeros(7)))


def test_inputs_of_any_dtype_and_layout_are_converted_outputs_are_not(baxter, rng):
    """The binding takes C-contiguous float64 through the buffer protocol and converts other inputs (a copy for
    the call); an output it cannot write in place (another dtype or layout, read-only) is refused, never copied."""
    q = baxter.random_configuration(70, rng)  # the 512-bit build's full blocks and a tail
    expected = baxter.gravity(q)
    frozen = q.copy()
    frozen.setflags(write=False)
    for variant in (np.asfortranarray(q), q[::-1][::-1], q.tolist(), frozen):
        np.testing.assert_array_equal(baxter.gravity(variant), expected)
    single = q.astype(np.float32)
    np.testing.assert_array_equal(baxter.gravity(single), baxter.gravity(single.astype(np.float64)))
    out = np.empty((70, 7))
    assert baxter.kernels.gravity(single, out) and np.array_equal(out, baxter.gravity(single.astype(np.float64)))
    read_only = np.empty((70, 7))
    read_only.setflags(write=False)
    for bad_out in (np.empty((70, 7), np.float32), np.empty((70, 7), order="F"), read_only):
        with pytest.raises(TypeError):
            baxter.kernels.gravity(q, bad_out)
        with pytest.raises(tw.InputError, match="out:"):
            kernels.gravity(baxter.kernels, q, out=bad_out)
    with pytest.raises(tw.InputError, match="out:"):  # the same size, another shape
        kernels.gravity(baxter.kernels, q[:4], out=np.empty((7, 4)))
    with pytest.raises(ValueError):
        baxter.kernels.gravity(q[:4], np.empty(28))


@pytest.mark.parametrize("joints", [9, 12])
def test_long_chains_take_the_general_transposes(joints, rng):
    """Chains of more than 8 joints take the table gathers (the 512-bit build transposes 8 x 8 in registers up to
    8 joints): random 9- and 12-joint chains, per-sample and batched builds, against Pinocchio; NaN found."""
    import pinocchio as pin

    model = pin.Model()
    parent, names = 0, []
    for j in range(joints):
        placement = pin.SE3(pin.rpy.rpyToMatrix(*rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-0.2, 0.2, 3))
        axis = (pin.JointModelRX(), pin.JointModelRY(), pin.JointModelRZ())[j % 3]
        parent = model.addJoint(parent, axis, placement, f"joint_{j}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link_{j}", parent, 0, pin.SE3.Identity(), pin.FrameType.BODY))
        names.append(f"link_{j}")
    model.lowerPositionLimit[:], model.upperPositionLimit[:] = -np.pi, np.pi
    model.velocityLimit[:], model.effortLimit[:] = 2.0, 100.0
    robot = tw.Robot(model, name="long_chain", urdf_path=None, base=None, tip=None, link_names=names)
    data = model.createData()
    for n in (20, 100):
        q, qd, qdd = _random_state(robot, n, rng)
        gravity = np.array([pin.computeGeneralizedGravity(model, data, row) for row in q])
        np.testing.assert_allclose(robot.gravity(q), gravity, rtol=0, atol=TOL)
        torque = np.array([pin.rnea(model, data, a, b, c) for a, b, c in zip(q, qd, qdd)])
        np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), torque, rtol=0, atol=TOL)
        q[13, joints - 2] = np.nan
        with pytest.raises(tw.InputError, match=rf"q: non-finite value \(NaN or inf\) at index \(13, {joints - 2}\)"):
            robot.gravity(q)


def _guarded(rows: int, nq: int):
    """A (rows, nq) float64 array that ends exactly where an inaccessible page begins (reading or writing past it
    faults), and what keeps the mapping alive."""
    import ctypes
    import mmap

    page = mmap.PAGESIZE
    size = rows * nq * 8
    span = (size // page + 2) * page
    mapping = mmap.mmap(-1, span)
    buffer = np.frombuffer(mapping, dtype=np.uint8)
    libc = ctypes.CDLL(None, use_errno=True)
    guard = buffer.ctypes.data + span - page
    assert libc.mprotect(ctypes.c_void_p(guard), ctypes.c_size_t(page), 0) == 0  # PROT_NONE
    array = buffer[span - page - size:span - page].view(np.float64).reshape(rows, nq)
    return array, (mapping, buffer, libc, guard, page)


def _unguard(keep) -> None:
    import ctypes

    _, _, libc, guard, page = keep
    libc.mprotect(ctypes.c_void_p(guard), ctypes.c_size_t(page), 3)  # PROT_READ | PROT_WRITE


@pytest.mark.parametrize("rows", [64, 70])
def test_the_transposes_stay_inside_the_arrays(baxter, rows, rng):
    """The masked row loads and stores of the 512-bit build touch nothing past q and out: both end at an
    inaccessible page (a read or write past them would crash), and sentinel rows around an out inside a larger
    array are left as they were."""
    q = baxter.random_configuration(rows, rng)
    expected = baxter.gravity(q)
    guarded_q, keep_q = _guarded(rows, 7)
    guarded_out, keep_out = _guarded(rows, 7)
    try:
        guarded_q[:] = q
        np.testing.assert_array_equal(kernels.gravity(baxter.kernels, guarded_q, out=guarded_out), expected)
        np.testing.assert_array_equal(baxter.inverse_dynamics(guarded_q, q, q), baxter.inverse_dynamics(q, q, q))
    finally:
        _unguard(keep_q)
        _unguard(keep_out)
    framed = np.full((rows + 2, 7), 123.0)
    kernels.gravity(baxter.kernels, q, out=framed[1:-1])
    np.testing.assert_array_equal(framed[1:-1], expected)
    assert np.all(framed[0] == 123.0) and np.all(framed[-1] == 123.0)


def test_other_inputs_are_converted_to_their_values_and_misshapen_ones_named(baxter, rng):
    """Integer arrays are converted by value (not reinterpreted); a list with a NaN in one argument is named;
    an argument of the same size and another shape is named; an array of the wrong rank is refused."""
    integers = np.arange(70 * 7).reshape(70, 7) % 5 - 2
    np.testing.assert_array_equal(baxter.gravity(integers), baxter.gravity(integers.astype(float)))
    np.testing.assert_array_equal(baxter.gravity(np.arange(7)), baxter.gravity(np.arange(7.0)))
    q = baxter.random_configuration(70, rng)
    bad = q.copy()
    bad[69, 3] = np.nan
    with pytest.raises(tw.InputError, match=r"qd: non-finite value \(NaN or inf\) at index \(69, 3\)"):
        baxter.inverse_dynamics(q, bad.tolist(), q)
    with pytest.raises(tw.InputError, match=r"qd: expected shape \(N, 7\), got \(7, 70\)"):  # the same size
        baxter.inverse_dynamics(q, np.ascontiguousarray(q.T), q)
    with pytest.raises(TypeError):  # (nq,) expected
        baxter.kernels.momentum_terms(np.zeros((1, 7)), np.zeros(7), np.empty(7), np.empty(7))
    with pytest.raises(TypeError):
        baxter.kernels.momentum_terms(np.zeros(7), np.zeros(7), np.empty((1, 7)), np.empty(7))


def test_out_argument_is_filled(baxter, rng):
    q = baxter.random_configuration(4, rng)
    out = np.empty((4, 7))
    result = kernels.gravity(baxter.kernels, q, out=out)
    assert result is out
    np.testing.assert_array_equal(out, baxter.gravity(q))
    with pytest.raises(tw.InputError, match="out:"):
        kernels.gravity(baxter.kernels, q, out=np.empty((4, 6)))


def test_armature_is_included_like_pinocchio(baxter, rng):
    model = baxter.pin_model
    model.armature = np.linspace(0.1, 0.7, 7)
    robot = tw.Robot(model, name="with_armature", urdf_path=None, base=None, tip=None,
                     link_names=baxter.link_names)
    data = model.createData()
    q, qd, qdd = _random_state(robot, 17, rng)
    expected = np.array([pin.rnea(model, data, a, b, c) for a, b, c in zip(q, qd, qdd)])
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), expected, atol=TOL)


@pytest.mark.parametrize("bad,match", [
    (np.zeros(6), "q: expected 7 joint values, got 6"),
    (np.zeros((3, 8)), r"q: expected shape \(N, 7\), got \(3, 8\)"),
    (np.zeros((2, 2, 7)), r"q: expected shape \(7,\) or \(N, 7\)"),
    ("abc", "q: expected an array of numbers"),
])
def test_bad_shapes_name_the_field(baxter, bad, match):
    with pytest.raises(tw.InputError, match=match):
        baxter.gravity(bad)


@pytest.mark.parametrize("rows", [20, 100])  # the per-sample build below 64 rows, the batched (wide) one above
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_input_names_field_and_index(baxter, value, rows):
    for row, joint in [(13, 4), (15, 6), (rows - 1, 6)]:  # inside a full block, its last value, the tail block's
        q = np.zeros((rows, 7))
        q[row, joint] = value
        with pytest.raises(tw.InputError, match=rf"q: non-finite value \(NaN or inf\) at index \({row}, {joint}\)"):
            baxter.gravity(q)
    qd = np.zeros((rows, 7))
    qd[2, 1] = value
    with pytest.raises(tw.InputError, match=r"qd: non-finite .* \(2, 1\)"):
        baxter.inverse_dynamics(np.zeros((rows, 7)), qd, np.zeros((rows, 7)))


def test_the_per_sample_and_batched_builds_agree(baxter, rng):
    """Calls of 64 configurations or more run the 512-bit build, smaller ones the 256-bit build: row by row and
    in one batch they give the same torques (to rounding)."""
    q, qd, qdd = _random_state(baxter, 70, rng)
    np.testing.assert_allclose(np.array([baxter.gravity(row) for row in q]), baxter.gravity(q), rtol=0, atol=1e-12)
    one_by_one = np.array([baxter.inverse_dynamics(a, b, c) for a, b, c in zip(q, qd, qdd)])
    np.testing.assert_allclose(one_by_one, baxter.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-11)


def test_mismatched_batch_shapes(baxter):
    with pytest.raises(tw.InputError, match="qdd: expected the shape of q"):
        baxter.inverse_dynamics(np.zeros((3, 7)), np.zeros((3, 7)), np.zeros((2, 7)))


@pytest.mark.parametrize("n", [1, 2, 17, 1000])
def test_systematic_indices_match_a_sorted_search_at_the_boundaries(n):
    """The branch-free resampling against numpy's searchsorted, on cumulative weights placed exactly on the
    comparison points u_k = (u0 + k) cdf[-1] / n and just below them: there the floor estimate of a count is one
    off (either way) and its exact corrections decide; also equal weights and weights of zero (flat steps)."""
    from torquewatch import _kernels

    rng = np.random.default_rng(n)
    cases = []
    for _ in range(20):
        total, u0 = float(rng.uniform(0.5, 2000.0)), float(rng.uniform(0.0, 1.0))
        u = (u0 + np.arange(n, dtype=float)) * (total / n)
        cdf = np.where(rng.random(n) < 0.5, u, np.nextafter(u, -np.inf))
        cdf[-1] = total
        cases.append((cdf, u0))
    cases.append((np.arange(1.0, n + 1.0), 0.0))  # equal weights, u_k = k: u_k on cdf_(k-1) exactly
    flat = np.cumsum(np.where(np.arange(n) % 3 == 1, 0.0, 1.0))  # every third particle without weight
    cases.append((flat if flat[-1] > 0 else np.ones(n), 0.5))
    index = np.empty(n, np.int32)
    for cdf, u0 in cases:
        _kernels.systematic_indices(cdf, u0, index)
        u = (u0 + np.arange(n, dtype=float)) * (cdf[-1] / n)
        np.testing.assert_array_equal(index, np.minimum(np.searchsorted(cdf, u, side="left"), n - 1))


def test_truncated_normal_draws():
    draws = kernels.draw_truncated_normal(7, 3, 200_001)  # odd count uses the tail path
    assert np.abs(draws).max() <= 3.0
    assert stats.kstest(draws, stats.truncnorm(-3, 3).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(draws[:-1:2], draws[1::2])[0, 1]) < 0.01
    np.testing.assert_array_equal(draws, kernels.draw_truncated_normal(7, 3, 200_001))
    assert not np.array_equal(draws[:100], kernels.draw_truncated_normal(7, 4, 100))
    assert 0.0 < kernels.resampling_offset(7, 3) < 1.0


def test_systematic_indices_of_no_weight_resample_nothing(baxter):
    """A total weight of 0, inf or NaN (every likelihood underflowed, or a poisoned one) gives index 0 for every
    copy, without touching memory outside the output; the raw seed_pf binding refuses zero particles and
    mismatched outputs."""
    from torquewatch import _kernels

    index = np.full(5, 7, np.int32)
    for cdf in (np.zeros(5), np.full(5, np.nan), np.array([1.0, 2.0, 3.0, 4.0, np.inf]), np.full(5, -0.0),
                np.array([0.0, 0.0, 0.0, 0.0, 1e-310])):  # the last: n / total would overflow
        _kernels.systematic_indices(cdf, 0.5, index)
        np.testing.assert_array_equal(index, 0)
    with pytest.raises(ValueError):
        _kernels.systematic_indices(np.zeros(0), 0.5, np.empty(0, np.int32))
    q = np.zeros(7)
    with pytest.raises(ValueError):
        baxter.kernels.seed_pf_step(q, q, 0.01, 0.1, 0, 0, np.empty((0, 7)), np.empty(0), np.empty((0, 7)),
                                    np.empty(7), np.empty(7))
    with pytest.raises(ValueError):
        baxter.kernels.seed_pf_step(q, q, 0.01, 0.1, 0, 0, np.empty((4, 7)), np.empty(3), np.empty((4, 7)),
                                    np.empty(7), np.empty(7))


def _splitmix64(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _box_muller(key: np.uint64, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(over="ignore"):
        bits = _splitmix64(key + index.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15))
    u1 = ((bits >> np.uint64(32)).astype(float) + 0.5) * 2.0**-32
    u2 = ((bits & np.uint64(0xFFFFFFFF)).astype(float) + 0.5) * 2.0**-32
    radius = np.sqrt(-2.0 * np.log(u1))
    return radius * np.cos(2 * np.pi * u2), radius * np.sin(2 * np.pi * u2)


@pytest.mark.parametrize("count", [1, 7, 30, 31, 32, 33, 7000, 7001])
def test_truncated_normal_draws_follow_their_definition(count):
    """The compiled draws against numpy from their definition (the kernels' docs): pair k of the (seed, step) key
    gives draws 2k and 2k + 1 by Box-Muller on the two 32-bit halves of one SplitMix64 hash; a draw outside ±3 is
    redrawn from the redraw stream at (i << 20) + attempt. Counts in whole and partial chunks, odd and even."""
    seed, step = 11, 4
    key = _splitmix64(np.uint64(seed) ^ _splitmix64(np.uint64(step + 0x51ED27)))
    even, odd = _box_muller(key, np.arange((count + 1) // 2))
    expected = np.empty(2 * even.size)
    expected[0::2], expected[1::2] = even, odd
    expected = expected[:count]
    for i in np.flatnonzero(np.abs(expected) > 3.0):
        attempt = 0
        while abs(expected[i]) > 3.0:
            expected[i] = _box_muller(key ^ np.uint64(0xA5A5A5A5DEADBEEF),
                                      np.array([(int(i) << 20) + attempt]))[0][0]
            attempt += 1
    np.testing.assert_allclose(kernels.draw_truncated_normal(seed, step, count), expected, rtol=0, atol=1e-13)
    from torquewatch import _kernels

    buffer = np.full(count + 4, np.nan)  # nothing is written past the last draw
    _kernels.draw_truncated_normal(seed, step, buffer[:count])
    assert np.isnan(buffer[count:]).all()


def test_gravity_of_general_placements_matches_the_quarter_turn_path():
    """Placements that are not signed permutations take the kernel's general 3 x 3 path. Turning joint j's
    placement by Rz(a_j) about its own axis is the same chain with q_j offset by a_j: the general path at q must
    give the quarter-turn path's gravity at q + a (which the tests above hold to Pinocchio)."""
    import torquewatch as tw
    from torquewatch import kernels

    robot = tw.load_robot("baxter_left")
    rng = np.random.default_rng(8)
    rotation, *rest = robot.kernel_constants
    offset = rng.uniform(0.2, 1.0, robot.nq)
    turned = np.array([r @ np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
                       for r, a in zip(rotation, offset)])
    general = kernels.ChainKernels(turned, *rest)
    q = robot.random_configuration(64, rng)
    np.testing.assert_allclose(kernels.gravity(general, q), robot.gravity(q + offset), atol=1e-9)


@pytest.mark.parametrize("moved", [False, True])
@pytest.mark.parametrize("name", ARMS)
def test_link_frames_match_pinocchio(name, moved, rng):
    """The compiled link placements and frame Jacobians (the contact fit's inputs) against Pinocchio's
    framesForwardKinematics and getFrameJacobian (LOCAL_WORLD_ALIGNED), at random configurations; also with every
    link frame moved away from its joint's origin (the stock arms' link frames sit at their joints)."""
    robot = tw.load_robot(name)
    model = robot.pin_model
    if moved:
        placements = np.random.default_rng(2)
        for link in robot.link_names:
            frame = model.frames[model.getFrameId(link, pin.FrameType.BODY)]
            frame.placement = pin.SE3(pin.rpy.rpyToMatrix(*placements.uniform(-3, 3, 3)), placements.uniform(-0.2, 0.2, 3))
            model.frames[model.getFrameId(link, pin.FrameType.BODY)] = frame
        robot = tw.Robot(model, name=f"{name}_moved", urdf_path=None, base=None, tip=None, link_names=robot.link_names)
    data = model.createData()
    frames = [model.getFrameId(link, pin.FrameType.BODY) for link in robot.link_names]
    for q in robot.random_configuration(20, rng, margin=0.0):
        rotation, origin, jacobian = robot.link_frames(q)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        for k, frame in enumerate(frames):
            np.testing.assert_allclose(rotation[k], data.oMf[frame].rotation, atol=1e-12)
            np.testing.assert_allclose(origin[k], data.oMf[frame].translation, atol=1e-12)
            expected = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            np.testing.assert_allclose(jacobian[k], expected, atol=1e-12)


@pytest.mark.parametrize("armature", [False, True])
@pytest.mark.parametrize("name", ARMS)
def test_momentum_terms_match_pinocchio(name, armature, rng):
    """The compiled M q̇ and Cᵀ q̇ − g (dual-number Newton-Euler) against Pinocchio's CRBA, Coriolis matrix and
    gravity, in motion (velocities up to the limits); also with rotor inertia (armature, part of M) on a tilted
    mount."""
    robot = tw.load_robot(name)
    model = robot.pin_model
    if armature:  # and gravity off the base's z axis (a tilted mount): every component of the base's acceleration
        model.armature = np.linspace(0.1, 0.7, robot.nq)
        model.gravity.linear = np.array([1.5, -2.0, -9.5])
        robot = tw.Robot(model, name=f"{name}_armature", urdf_path=None, base=None, tip=None,
                         link_names=robot.link_names)
    data = model.createData()
    q, qd, _ = _random_state(robot, 20, rng)
    momentum, terms = np.empty(robot.nq), np.empty(robot.nq)
    for a, b in zip(q, qd):
        robot.kernels.momentum_terms(a, b, momentum, terms)
        mass = pin.crba(model, data, a)
        mass = np.triu(mass) + np.triu(mass, 1).T
        np.testing.assert_allclose(momentum, mass @ b, rtol=0, atol=TOL)
        expected = pin.computeCoriolisMatrix(model, data, a, b).T @ b - pin.computeGeneralizedGravity(model, data, a)
        np.testing.assert_allclose(terms, expected, rtol=0, atol=TOL)


def test_the_new_kernels_refuse_outputs_they_would_write_to_a_copy(baxter):
    """Outputs that nanobind would convert (a copy, written and lost) are refused, and wrong sizes too."""
    q = np.zeros(7)
    with pytest.raises(TypeError):
        baxter.kernels.momentum_terms(q, q, np.empty(14)[::2], np.empty(7))
    with pytest.raises(TypeError):
        baxter.kernels.link_frames(q, np.empty((7, 3, 3)), np.empty((7, 3), order="F"), np.empty((7, 6, 7)))
    with pytest.raises(ValueError):
        baxter.kernels.gravity(np.zeros((3, 7)), np.empty((2, 7)))
