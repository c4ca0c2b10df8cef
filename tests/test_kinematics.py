from pathlib import Path

import numpy as np
import pytest

from hil.arm.kinematics import ArmModel, KinematicsError, euler_rate_inverse, euler_rate_matrix, wrap_angle
from hil.arm.urdf_gen import PAPER_ARM_DH, urdf_from_dh

SHIPPED = Path(__file__).parents[1] / "hil" / "arm" / "models" / "paper_arm7.urdf"
REF_RPY = (-2.27, -0.17, 0.26)


def finite_difference_jacobian(arm, q, h=1e-6):
    jac = np.empty((7, 7))
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        d = arm.task(q + dq) - arm.task(q - dq)
        d[3:] = wrap_angle(d[3:])
        jac[:, i] = d / (2 * h)
    return jac


def well_conditioned_samples(arm, count, seed):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        q = rng.uniform(-2.5, 2.5, 7)
        p = arm.task(q)
        if abs(abs(p[4]) - np.pi / 2) > 0.1:  # keep away from the Euler singularity
            out.append(q)
    return out


def test_shipped_urdf_is_what_the_generator_makes():
    assert SHIPPED.read_text() == urdf_from_dh("paper_arm7", PAPER_ARM_DH)


def test_straight_arm_tool_position():
    # q = 0 stretches the arm along +x: 0.274 (base) + 0.313 + 0.2665 + 0.42
    arm = ArmModel(SHIPPED)
    np.testing.assert_allclose(arm.tool_position(np.zeros(7)), [1.2735, 0, 0], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_jacobian_matches_finite_differences(seed):
    arm = ArmModel(SHIPPED, orientation_reference_rpy=REF_RPY, elbow_reference=(0, 0, 1))
    for q in well_conditioned_samples(arm, 25, seed):
        p, jac = arm.jacobian(q)
        np.testing.assert_allclose(p, arm.task(q), atol=1e-12)
        assert np.max(np.abs(jac - finite_difference_jacobian(arm, q))) <= 1e-6


def test_another_seven_joint_urdf_loads_the_same_way(tmp_path):
    rows = [list(r) for r in PAPER_ARM_DH]
    rows[4][3] = 0.40  # longer upper arm
    rows[6][3] = 0.30  # longer forearm
    path = tmp_path / "other.urdf"
    path.write_text(urdf_from_dh("other_arm", [tuple(r) for r in rows]))
    arm = ArmModel(path)
    np.testing.assert_allclose(arm.tool_position(np.zeros(7)), [0.274 + 0.40 + 0.30 + 0.42, 0, 0], atol=1e-12)
    q = well_conditioned_samples(arm, 1, 3)[0]
    assert np.max(np.abs(arm.jacobian(q)[1] - finite_difference_jacobian(arm, q))) <= 1e-6


def test_wrong_arms_are_refused(tmp_path):
    six = tmp_path / "six.urdf"
    six.write_text(urdf_from_dh("six", [r for r in PAPER_ARM_DH if r != PAPER_ARM_DH[8]]))
    with pytest.raises(KinematicsError, match=r"pose\+elbow needs at least 7 joints"):
        ArmModel(six)
    with pytest.raises(KinematicsError, match="no frame named"):
        ArmModel(SHIPPED, tool_frame="gripper")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot")
    with pytest.raises(KinematicsError, match="bad.urdf"):
        ArmModel(bad)


def test_elbow_angle_turns_with_the_null_space_motion():
    """Moving along the null space of the position/orientation rows changes only phi."""
    arm = ArmModel(SHIPPED, orientation_reference_rpy=REF_RPY, elbow_reference=(0, 0, 1))
    q = np.array([-1.5329, -1.5091, -0.1111, -1.6279, 2.3029, 1.3996, -0.3242])
    p0, jac = arm.jacobian(q)
    null = np.linalg.svd(jac[:6])[2][-1]
    p1 = arm.task(q + 1e-3 * null)
    assert np.max(np.abs(p1[:6] - p0[:6])) < 1e-5
    assert abs(p1[6] - p0[6]) > 1e-4


def test_inverse_kinematics_reaches_the_start_pose():
    arm = ArmModel(SHIPPED, orientation_reference_rpy=REF_RPY, elbow_reference=(0, 0, 1))
    target = np.array([-0.01, 0.34, 0.048, 0.0, 0.0, 0.05, -0.05])
    q = arm.inverse(target, np.array([-1.5319, -1.5092, -0.1123, -1.6279, 2.3041, 1.3986, -0.325]))
    np.testing.assert_allclose(arm.task(q), target, atol=1e-9)


def test_euler_rate_inverse():
    rng = np.random.default_rng(5)
    for _ in range(20):
        angles = rng.uniform([-3, -1.4, -3], [3, 1.4, 3])
        np.testing.assert_allclose(euler_rate_inverse(angles) @ euler_rate_matrix(angles), np.eye(3), atol=1e-12)


def test_batched_task_map_equals_pinocchio_per_configuration():
    """The truth samples are computed after a run, for all configurations at once."""
    arm = ArmModel(SHIPPED, orientation_reference_rpy=REF_RPY, elbow_reference=(0, 0, 1))
    qs = np.random.default_rng(3).uniform(-2.5, 2.5, (400, 7))
    diff = arm.task_many(qs) - np.array([arm.task(q) for q in qs])
    diff[:, 3:] = wrap_angle(diff[:, 3:])
    assert np.max(np.abs(diff)) <= 1e-12
    assert arm.task_many(np.empty((0, 7))).shape == (0, 7)
