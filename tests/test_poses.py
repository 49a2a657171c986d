import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cape_lite.body.poses import (
    JOINT_LIMITS, MOTIONS, NAMED_POSES, PoseError, check_poses, motion_sequence, named_pose, pose_condition)


def test_at_least_twelve_motions_within_limits_and_smooth():
    assert len(MOTIONS) >= 12
    for name, m in MOTIONS.items():
        sides = ["left", "right", "both"] if m.sided else ["both"]
        for side in sides:
            P = motion_sequence(name, 90, fps=30, cycles_per_second=0.5, amplitude=1.0, side=side)
            assert P.shape == (90, 72)
            check_poses(P)
            step = np.abs(np.diff(P, axis=0)).max()
            assert step < 0.25, (name, side, step)  # smooth at 30 fps: < 15° per frame on any component
            assert np.ptp(P, axis=0).max() > 0.2, (name, side)  # it does move


def test_amplitude_and_speed_change_the_motion():
    a = motion_sequence("arm_raise", 60, amplitude=0.5)
    b = motion_sequence("arm_raise", 60, amplitude=1.0)
    assert np.ptp(a, 0).max() < np.ptp(b, 0).max()
    slow = motion_sequence("walk", 60, cycles_per_second=0.5)
    fast = motion_sequence("walk", 60, cycles_per_second=1.0)
    np.testing.assert_allclose(fast[:30], slow[::2][:30], atol=1e-12)


def test_one_sided_motions_move_one_side():
    P = motion_sequence("elbow_curl", 60, side="left").reshape(60, 24, 3)
    assert np.ptp(P[:, 18], 0).max() > 1.0 and np.ptp(P[:, 19], 0).max() < 1e-12


def test_pose_condition_is_14_rotation_matrices():
    P = motion_sequence("squat", 8)
    c = pose_condition(torch.as_tensor(P))
    assert c.shape == (8, 126)
    R = c.reshape(8, 14, 3, 3).numpy()
    from cape_lite.body.smpl import CLOTHING_JOINTS
    ref = Rotation.from_rotvec(P.reshape(8, 24, 3)[:, list(CLOTHING_JOINTS)].reshape(-1, 3)).as_matrix().reshape(8, 14, 3, 3)
    np.testing.assert_allclose(R, ref, atol=1e-10)


def test_named_poses():
    assert named_pose("walk", batch=3).shape == (3, 72)
    for p in NAMED_POSES.values():
        check_poses(p[None])
    with pytest.raises(KeyError, match="unknown pose"):
        named_pose("moonwalk")


def test_bad_poses_are_refused():
    with pytest.raises(PoseError, match="shape"):
        check_poses(np.zeros((4, 71)))
    bad = np.zeros((3, 24, 3))
    bad[2, 4, 0] = -1.0  # a knee bent backwards
    with pytest.raises(PoseError, match="frame 2: left_knee component x"):
        check_poses(bad)
    bad = np.zeros((2, 72))
    bad[1, 5] = np.nan
    with pytest.raises(PoseError, match="NaN"):
        check_poses(bad)
    with pytest.raises(KeyError, match="unknown motion"):
        motion_sequence("cartwheel", 10)
    with pytest.raises(ValueError, match="side"):
        motion_sequence("walk", 10, side="middle")
    assert JOINT_LIMITS.shape == (24, 3, 2)
