"""The Baxter model against the seed's figures, other arms, and bad input."""

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import torquewatch as tw

SEED_LINK_MASSES = [5.70044, 3.22698, 4.31272, 2.07206, 2.24665, 1.60979, 0.54218]


def test_baxter_names_and_sizes(baxter):
    assert baxter.nq == 7
    assert baxter.joint_names == ("left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2")
    assert baxter.link_names == ("left_upper_shoulder", "left_lower_shoulder", "left_upper_elbow",
                                 "left_lower_elbow", "left_upper_forearm", "left_lower_forearm", "left_wrist")
    np.testing.assert_allclose(baxter.effort_limit, [50, 50, 50, 50, 15, 15, 15])
    np.testing.assert_allclose(baxter.damping, 0.7)
    assert baxter.position_lower[1] == pytest.approx(-2.147) and baxter.position_upper[3] == pytest.approx(2.618)


def test_link_masses_equal_the_seed_table(baxter):
    # link 7 of the seed = left_wrist + left_hand (merged by the fixed joint)
    np.testing.assert_allclose(baxter.link_masses, SEED_LINK_MASSES, atol=1e-9)
    assert baxter.link_masses.sum() == pytest.approx(19.71082, abs=1e-9)


def _axis_offset(baxter, q, joint_from, joint_to_point, axis_link):
    rotation, _ = baxter.link_pose(q, axis_link)
    return float((joint_to_point - joint_from) @ rotation[:, 2])


def test_link_lengths_against_the_seed_dh_table(baxter):
    """The URDF wins; the seed's d3, d5 are a few mm short and d7 ~50 mm long (DESIGN §3)."""
    q = np.zeros(7)
    origins = baxter.joint_origins(q)
    model = baxter.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    hand = data.oMf[model.getFrameId("left_hand", pin.FrameType.BODY)].translation
    d3 = _axis_offset(baxter, q, origins[1], origins[3], "left_upper_elbow")
    d5 = _axis_offset(baxter, q, origins[3], origins[5], "left_upper_forearm")
    d7 = _axis_offset(baxter, q, origins[5], hand, "left_wrist")
    assert d3 == pytest.approx(0.36442, abs=1e-9) and abs(d3 - 0.362) < 0.005
    assert d5 == pytest.approx(0.37429, abs=1e-9) and abs(d5 - 0.371) < 0.005
    assert d7 == pytest.approx(0.229525, abs=1e-9) and 0.04 < 0.28 - d7 < 0.06


def test_gravity_at_zero_matches_the_seed_figures_for_the_urdf(baxter):
    g = baxter.gravity(np.zeros(7))
    assert g[1] == pytest.approx(-52.88, abs=0.01)
    assert g[3] == pytest.approx(-15.61, abs=0.01)
    assert g[5] == pytest.approx(-1.82, abs=0.01)


@pytest.mark.parametrize("name,nq", [("panda", 7), ("ur5", 6), ("ur10", 6), ("ur3", 6)])
def test_example_robot_data_arms_load(name, nq):
    robot = tw.load_robot(name)
    assert robot.nq == nq and len(robot.link_names) == nq


def test_load_robot_from_path_with_base_and_tip(baxter):
    path = baxter.urdf_path
    sub = tw.load_robot(path, base="left_upper_shoulder", tip="left_lower_elbow")
    assert sub.joint_names == ("left_s1", "left_e0", "left_e1")
    assert sub.link_names == ("left_lower_shoulder", "left_upper_elbow", "left_lower_elbow")
    full = tw.load_robot(path)
    assert full.joint_names == baxter.joint_names


def test_dynamic_parameters_roundtrip(baxter, rng):
    params = baxter.dynamic_parameters()
    same = baxter.with_dynamic_parameters(params)
    q = baxter.random_configuration(5, rng)
    np.testing.assert_allclose(same.gravity(q), baxter.gravity(q), atol=1e-12)
    heavier = params.copy()
    heavier[6, 0] += 0.3  # 0.3 kg at the wrist origin
    assert not np.allclose(baxter.with_dynamic_parameters(heavier).gravity(q), baxter.gravity(q))
    assert baxter.link_masses[6] == pytest.approx(SEED_LINK_MASSES[6])  # the original is untouched


def test_point_jacobian_matches_finite_differences(baxter, rng):
    q = baxter.random_configuration(1, rng)[0]
    point = np.array([0.02, -0.01, 0.1])
    jac = baxter.point_jacobian(q, "left_lower_elbow", point)

    def position(qq):
        rotation, origin = baxter.link_pose(qq, "left_lower_elbow")
        return origin + rotation @ point

    eps = 1e-6
    numeric = np.column_stack([(position(q + eps * e) - position(q - eps * e)) / (2 * eps) for e in np.eye(7)])
    np.testing.assert_allclose(jac, numeric, atol=1e-7)
    assert np.allclose(jac[:, 4:], 0.0)  # joints after the link do not move it


# -- bad input ------------------------------------------------------------------------------------
def test_unknown_robot_name():
    with pytest.raises(tw.InputError, match="robot: unknown robot name 'baxter_middle'"):
        tw.load_robot("baxter_middle")


def test_baxter_right_arm_is_embedded_and_mirrors_the_left():
    left, right = tw.load_robot("baxter_left"), tw.load_robot("baxter_right")
    assert right.joint_names == tuple(n.replace("left_", "right_") for n in left.joint_names)
    assert right.spring_joints == left.spring_joints == (1,)
    np.testing.assert_allclose(right.link_masses, left.link_masses)
    # mirror image about the x-z plane: s0 mounted at -45° instead of +45°, same gravity torques at zero
    np.testing.assert_allclose(right.gravity(np.zeros(7))[1:], left.gravity(np.zeros(7))[1:], atol=1e-9)
    assert right.joint_origins(np.zeros(7))[0, 1] == pytest.approx(-left.joint_origins(np.zeros(7))[0, 1])


def test_missing_urdf_file(tmp_path):
    with pytest.raises(tw.InputError, match="urdf: no such file"):
        tw.load_robot(tmp_path / "nope.urdf")


def test_invalid_urdf_names_the_file(tmp_path):
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(tw.InputError, match="broken.urdf"):
        tw.load_robot(bad)


def test_unreadable_urdf(tmp_path):
    locked = tmp_path / "locked.urdf"
    locked.mkdir()  # a directory is not a readable file
    with pytest.raises(tw.InputError, match="urdf"):
        tw.load_robot(locked)


def test_unknown_tip_link(baxter):
    with pytest.raises(tw.InputError, match="tip: no link 'left_gripper'"):
        tw.load_robot(baxter.urdf_path, tip="left_gripper")


def test_unsupported_joint_type(tmp_path):
    urdf = tmp_path / "slider.urdf"
    urdf.write_text("""<robot name="slider">
      <link name="base"/><link name="carriage"><inertial><mass value="1"/>
      <inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
      <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
      <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint></robot>""")
    with pytest.raises(tw.InputError, match="joint 'slide'"):
        tw.load_robot(urdf)


def test_branching_tree_needs_a_tip():
    path = Path(tw.load_robot("panda").urdf_path)
    with pytest.raises(tw.InputError, match="pass tip="):
        tw.load_robot(path)


def test_the_scalar_spring_torque_is_the_basis_times_its_coefficients():
    from torquewatch.model import spring_basis, spring_torque_at

    rng = np.random.default_rng(4)
    for angle, coefficients in zip(rng.uniform(-3, 3, 20), rng.normal(scale=20, size=(20, 4))):
        assert spring_torque_at(angle, tuple(coefficients)) == pytest.approx(float(spring_basis(angle) @ coefficients),
                                                                              abs=1e-9)


def test_momentum_terms_equal_the_matrices_they_stand_for(baxter, rng):
    """The observer's fast per-sample terms: p = M q̇ and Cᵀq̇ − g − extra, with springs, offsets and friction,
    against Pinocchio's mass and Coriolis matrices and the robot's own gravity and extra torque."""
    robot = baxter.with_dynamic_parameters(baxter.dynamic_parameters(), damping=np.full(7, 0.3),
                                           friction=np.full(7, 0.2), torque_offset=rng.normal(size=7),
                                           spring_coefficients=rng.normal(size=(1, 4)))
    assert robot.spring_coefficients.any()
    for _ in range(5):
        q, qd = robot.random_configuration(1, rng)[0], rng.normal(size=7)
        momentum, terms = robot.momentum_terms(q, qd)
        np.testing.assert_allclose(momentum, robot.mass_matrix(q) @ qd, atol=1e-12)
        # the extra torque of the batched path (numpy's spring basis), not the per-sample plain math under test
        extra = robot.extra_joint_torque(q[None], qd[None])[0]
        expected = robot.coriolis_matrix(q, qd).T @ qd - robot.gravity(q) - extra
        np.testing.assert_allclose(terms, expected, atol=1e-9)
        np.testing.assert_allclose(robot.spring_torque(q), robot.spring_torque(q[None])[0], atol=1e-12)
