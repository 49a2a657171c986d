"""SMPL poses: named static poses, a motion library standing in for CAPE's captured
sequences, joint limits, and the pose condition CAPE's networks see.

Taught in ``notebooks/02_clothing_as_displacements.ipynb`` (the motions) and used by the
demo and notebook 00 (the named poses).

Conventions: axis-angle per joint, (24, 3), SMPL joint order; the zero pose is the T-pose.
Knees bend with positive rotation about +x, hips flex (leg forward) about −x; the spine bends
forward about +x and twists about +y; the left elbow bends forward about −y, the right about
+y; arms come down from the T-pose about −z (left) / +z (right) and swing forward about −y
(left) / +y (right).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from .smpl import CLOTHING_JOINTS, JOINT_NAMES
from ..mesh.geometry import rodrigues

__all__ = ["NAMED_POSES", "named_pose", "MOTIONS", "Motion", "motion_sequence", "JOINT_LIMITS",
           "check_poses", "clip_to_limits", "pose_condition", "PoseError"]

_J = JOINT_NAMES.index


class PoseError(ValueError):
    """Poses of the wrong shape, with NaN, or outside the joint limits."""


def _pose(**joints) -> np.ndarray:
    p = np.zeros((24, 3))
    for name, aa in joints.items():
        p[_J(name)] = aa
    return p


NAMED_POSES = {
    "t-pose": _pose(),
    "a-pose": _pose(left_shoulder=(0, 0, -0.75), right_shoulder=(0, 0, 0.75)),
    "arms-up": _pose(left_shoulder=(0, 0, 1.1), right_shoulder=(0, 0, -1.1), left_collar=(0, 0, 0.2), right_collar=(0, 0, -0.2)),
    "walk": _pose(left_hip=(-0.45, 0, 0.03), right_hip=(0.35, 0, -0.03), left_knee=(0.25, 0, 0), right_knee=(0.6, 0, 0),
                  left_shoulder=(0.3, 0, -1.2), right_shoulder=(-0.35, 0, 1.2), left_elbow=(0, -0.35, 0),
                  right_elbow=(0, 0.35, 0), spine1=(0.05, 0.08, 0)),
    "squat": _pose(left_hip=(-1.4, 0, 0.12), right_hip=(-1.4, 0, -0.12), left_knee=(1.8, 0, 0), right_knee=(1.8, 0, 0),
                   left_ankle=(-0.35, 0, 0), right_ankle=(-0.35, 0, 0), spine1=(0.35, 0, 0),
                   left_shoulder=(0, -1.0, -0.2), right_shoulder=(0, 1.0, 0.2), left_elbow=(0, -0.3, 0), right_elbow=(0, 0.3, 0)),
    "boxer": _pose(left_shoulder=(0, -0.5, -1.1), right_shoulder=(0, 0.5, 1.1), left_elbow=(0, -1.9, 0), right_elbow=(0, 1.9, 0),
                   left_hip=(-0.2, 0, 0.1), right_hip=(0.1, 0, -0.1), left_knee=(0.3, 0, 0), right_knee=(0.25, 0, 0),
                   spine2=(0.1, 0.25, 0)),
}


def named_pose(name: str, batch: int = 1, dtype=torch.float32) -> torch.Tensor:
    """A named pose as a (batch, 72) tensor. Names: ``NAMED_POSES``."""
    if name not in NAMED_POSES:
        raise KeyError(f"unknown pose {name!r}: expected one of {sorted(NAMED_POSES)}")
    return torch.as_tensor(NAMED_POSES[name].reshape(1, 72), dtype=dtype).repeat(batch, 1)


# --------------------------------------------------------------------------------------
# joint limits
# --------------------------------------------------------------------------------------

def _limits():
    """Per joint and axis-angle component, (low, high) in radians: generous human ranges
    for the parameterisation above (a component bound, not an anatomical cone)."""
    lim = np.zeros((24, 3, 2))
    lim[:, :, 0], lim[:, :, 1] = -0.6, 0.6
    big = np.pi
    lim[0] = [[-big, big]] * 3                                  # global orientation: free
    for s, sg in (("left", 1), ("right", -1)):
        lim[_J(f"{s}_hip")] = [[-2.3, 0.8], [-0.9, 0.9], [-1.0, 1.0]]
        lim[_J(f"{s}_knee")] = [[-0.05, 2.5], [-0.3, 0.3], [-0.3, 0.3]]
        lim[_J(f"{s}_ankle")] = [[-0.8, 0.8], [-0.5, 0.5], [-0.5, 0.5]]
        lim[_J(f"{s}_foot")] = [[-0.5, 0.5], [-0.3, 0.3], [-0.3, 0.3]]
        lim[_J(f"{s}_collar")] = [[-0.5, 0.5], [-0.5, 0.5], [-0.6, 0.6]]
        lim[_J(f"{s}_shoulder")] = [[-1.8, 1.8], [-2.0, 2.0], [-1.8, 1.8]]
        elbow_y = [-2.6, 0.1] if sg > 0 else [-0.1, 2.6]
        lim[_J(f"{s}_elbow")] = [[-1.2, 1.2], elbow_y, [-0.3, 0.3]]
        lim[_J(f"{s}_wrist")] = [[-1.3, 1.3], [-0.8, 0.8], [-1.2, 1.2]]
        lim[_J(f"{s}_hand")] = [[-0.6, 0.6], [-0.6, 0.6], [-0.6, 0.6]]
    for j in ("spine1", "spine2", "spine3"):
        lim[_J(j)] = [[-0.5, 0.8], [-0.6, 0.6], [-0.5, 0.5]]
    lim[_J("neck")] = [[-0.7, 0.8], [-0.9, 0.9], [-0.6, 0.6]]
    lim[_J("head")] = [[-0.6, 0.6], [-0.8, 0.8], [-0.5, 0.5]]
    return lim


#: (24, 3, 2) lower / upper bounds of each axis-angle component, radians.
JOINT_LIMITS = _limits()


def _as_poses(poses) -> np.ndarray:
    p = np.asarray(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
    if p.ndim == 2 and p.shape[1] == 72:
        p = p.reshape(-1, 24, 3)
    if p.ndim != 3 or p.shape[1:] != (24, 3):
        raise PoseError(f"poses must have shape (M, 72) or (M, 24, 3), got {p.shape}")
    return p


def check_poses(poses, tolerance: float = 1e-6) -> None:
    """Raise :class:`PoseError` for poses of the wrong shape, with NaN, or outside
    ``JOINT_LIMITS`` (naming the first offending frame, joint and component)."""
    p = _as_poses(poses)
    if not np.isfinite(p).all():
        frame = int(np.where(~np.isfinite(p).all(axis=(1, 2)))[0][0])
        raise PoseError(f"poses contain NaN or infinite values (first at frame {frame})")
    lo, hi = JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1]
    bad = (p < lo - tolerance) | (p > hi + tolerance)
    if bad.any():
        m, j, c = (int(x[0]) for x in np.where(bad))
        raise PoseError(f"pose out of range at frame {m}: {JOINT_NAMES[j]} component {'xyz'[c]} = {p[m, j, c]:.3f} rad, "
                        f"allowed [{lo[j, c]:.2f}, {hi[j, c]:.2f}]")


def clip_to_limits(poses) -> np.ndarray:
    """Poses (M, 24, 3) clipped into ``JOINT_LIMITS``."""
    return np.clip(_as_poses(poses), JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1])


def pose_condition(poses) -> torch.Tensor:
    """CAPE's pose condition: the rotation matrices of the 14 clothing-relevant joints
    (``CLOTHING_JOINTS``), flattened → (M, 126). Input (M, 72) or (M, 24, 3)."""
    p = torch.as_tensor(poses) if not isinstance(poses, torch.Tensor) else poses
    if p.ndim == 2 and p.shape[1] == 72:
        p = p.reshape(-1, 24, 3)
    if p.ndim != 3 or p.shape[1:] != (24, 3):
        raise PoseError(f"poses must have shape (M, 72) or (M, 24, 3), got {tuple(p.shape)}")
    if not p.is_floating_point():
        p = p.double()
    return rodrigues(p[:, list(CLOTHING_JOINTS)]).reshape(p.shape[0], -1)


# --------------------------------------------------------------------------------------
# the motion library
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Motion:
    """A named, parameterised motion: ``fn(phase, amplitude, side)`` gives poses (T, 24, 3)
    for phases (T,) in cycles (1.0 = one repetition); side ∈ {'left', 'right', 'both'}."""

    name: str
    description: str
    fn: Callable
    sided: bool = False


def _arm(p, side, lower, swing):
    """Set a shoulder so that the upper arm points where lowering it by ``lower`` (radians,
    in the frontal plane; negative raises it) and then swinging it forward by ``swing``
    (about the left-right axis) takes it, by the smallest rotation from the T-pose (no twist).
    lower, swing: arrays (T,) or scalars."""
    from scipy.spatial.transform import Rotation
    T = p.shape[0]
    sg = 1.0 if side == "left" else -1.0
    lower = np.broadcast_to(np.asarray(lower, dtype=float), (T,))
    swing = np.broadcast_to(np.asarray(swing, dtype=float), (T,))
    d = np.stack([sg * np.cos(lower), -np.sin(lower) * np.cos(swing), np.sin(lower) * np.sin(swing)], 1)
    rest = np.array([sg, 0.0, 0.0])
    axis = np.cross(rest, d)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.arctan2(s[:, 0], d @ rest)
    with np.errstate(invalid="ignore", divide="ignore"):
        rv = np.where(s > 1e-9, axis / s * ang[:, None], 0.0)
    p[:, _J(f"{side}_shoulder")] = Rotation.from_rotvec(rv).as_rotvec()
    return p


def _base(T):
    # a relaxed standing pose: arms lowered about 65° from the T-pose, elbows slightly bent
    p = np.zeros((T, 24, 3))
    for s in ("left", "right"):
        _arm(p, s, 1.15, 0.0)
    p[:, _J("left_elbow"), 1] = -0.2
    p[:, _J("right_elbow"), 1] = 0.2
    return p


def _sides(side):
    return {"left": [("left", 1)], "right": [("right", -1)], "both": [("left", 1), ("right", -1)]}[side]


def _s(phase):
    return np.sin(2 * np.pi * phase)


def _u(phase):
    """0 → 1 → 0 once per cycle, smooth at both ends."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * phase)


def _arm_raise(ph, a, side):  # lateral raise from the arms-down pose to above the shoulders
    p = _base(len(ph))
    for s, sg in _sides(side):
        _arm(p, s, 1.15 - a * 2.1 * _u(ph), 0.0)
        p[:, _J(f"{s}_collar"), 2] = sg * a * 0.3 * _u(ph)
    return p


def _arm_raise_front(ph, a, side):  # forward raise (shoulder flexion)
    p = _base(len(ph))
    for s, sg in _sides(side):
        _arm(p, s, 1.15 + 0.35 * a * _u(ph), a * 1.5 * _u(ph))
    return p


def _shoulder_mill(ph, a, side):  # arm circles
    p = _base(len(ph))
    for s, sg in _sides(side):
        _arm(p, s, 0.6 - a * 0.6 * np.cos(2 * np.pi * ph), a * 0.8 * np.sin(2 * np.pi * ph))
    return p


def _elbow_curl(ph, a, side):
    p = _base(len(ph))
    for s, sg in _sides(side):
        _arm(p, s, 1.35, 0.25)
        p[:, _J(f"{s}_elbow"), 1] = -sg * (0.2 + a * 2.0 * _u(ph))
    return p


def _squat(ph, a, side):
    p = _base(len(ph))
    u = a * _u(ph)
    for s, sg in _sides("both"):
        p[:, _J(f"{s}_hip"), 0] = -1.5 * u
        p[:, _J(f"{s}_hip"), 2] = sg * 0.12 * u
        p[:, _J(f"{s}_knee"), 0] = 2.0 * u
        p[:, _J(f"{s}_ankle"), 0] = -0.45 * u
        _arm(p, s, 1.15 + 0.3 * u, 1.3 * u)  # arms reach forward for balance
    p[:, _J("spine1"), 0] = 0.35 * u
    return p


def _torso_twist(ph, a, side):
    p = _base(len(ph))
    tw = a * 0.45 * _s(ph)
    for j in ("spine1", "spine2", "spine3"):
        p[:, _J(j), 1] = tw
    return p


def _forward_bend(ph, a, side):
    p = _base(len(ph))
    u = a * _u(ph)
    p[:, _J("pelvis"), 0] = 0.6 * u   # the pelvis tips forward …
    p[:, _J("spine1"), 0] = 0.35 * u
    p[:, _J("spine2"), 0] = 0.25 * u
    p[:, _J("spine3"), 0] = 0.2 * u
    for s, sg in _sides("both"):
        p[:, _J(f"{s}_hip"), 0] = -0.6 * u  # … while the hips flex by as much: the legs stay upright
    return p


def _side_bend(ph, a, side):
    p = _base(len(ph))
    b = a * 0.3 * _s(ph)
    for j in ("spine1", "spine2", "spine3"):
        p[:, _J(j), 2] = b
    return p


def _leg_swing(ph, a, side):
    p = _base(len(ph))
    for s, sg in _sides(side if side != "both" else "left"):
        p[:, _J(f"{s}_hip"), 0] = -a * 1.0 * _s(ph) - 0.2 * a
        p[:, _J(f"{s}_knee"), 0] = a * 0.4 * _u(ph)
    return p


def _walk(ph, a, side):
    p = _base(len(ph))
    w = 2 * np.pi * ph
    for s, sg, off in (("left", 1, 0.0), ("right", -1, np.pi)):
        p[:, _J(f"{s}_hip"), 0] = -a * 0.45 * np.sin(w + off)
        p[:, _J(f"{s}_knee"), 0] = a * 0.6 * np.clip(np.sin(w + off + 1.2), 0, None) + 0.05
        _arm(p, s, 1.35, -a * 0.4 * np.sin(w + off))  # arms swing against the legs
        p[:, _J(f"{s}_elbow"), 1] = -sg * (0.25 + 0.15 * a * np.clip(np.sin(w + off + np.pi), 0, None))
    p[:, _J("spine2"), 1] = a * 0.08 * np.sin(w)
    return p


def _jumping_jacks(ph, a, side):
    p = _base(len(ph))
    u = a * _u(ph)
    for s, sg in _sides("both"):
        _arm(p, s, 1.15 - 2.2 * u, 0.0)
        p[:, _J(f"{s}_hip"), 2] = sg * 0.35 * u
    return p


def _punch(ph, a, side):
    p = _base(len(ph))
    for s, sg in _sides(side):
        ext = a * _u(ph)
        _arm(p, s, 1.45, 0.5 + 1.0 * ext)  # from the guard to a straight punch at shoulder height
        p[:, _J(f"{s}_elbow"), 1] = -sg * 1.9 * (1 - 0.95 * ext)
    p[:, _J("spine2"), 1] = 0.15 * a * _s(ph)
    return p


def _hip_circle(ph, a, side):
    p = _base(len(ph))
    w = 2 * np.pi * ph
    p[:, _J("pelvis"), 0] = a * 0.12 * np.sin(w)
    p[:, _J("pelvis"), 2] = a * 0.12 * np.cos(w)
    p[:, _J("spine1"), 0] = -a * 0.12 * np.sin(w)
    p[:, _J("spine1"), 2] = -a * 0.12 * np.cos(w)
    return p


def _lunge(ph, a, side):
    p = _base(len(ph))
    u = a * _u(ph)
    s_f = "left" if side != "right" else "right"
    s_b = "right" if s_f == "left" else "left"
    p[:, _J(f"{s_f}_hip"), 0] = -0.9 * u
    p[:, _J(f"{s_f}_knee"), 0] = 1.0 * u
    p[:, _J(f"{s_b}_hip"), 0] = 0.35 * u
    p[:, _J(f"{s_b}_knee"), 0] = 0.7 * u
    return p


_MODEL_KEYS = [
    _pose(left_shoulder=(0, 0, -1.2), right_shoulder=(0, 0, 1.2), left_hip=(0, 0, 0.1), right_knee=(0.3, 0, 0)),
    _pose(left_shoulder=(0, -0.9, -0.9), right_shoulder=(0, 0, 1.2), left_elbow=(0, -1.8, 0), spine2=(0, 0.2, 0),
          right_hip=(-0.3, 0, 0)),
    _pose(left_shoulder=(0, 0, -0.2), right_shoulder=(0, 0, 0.2), left_elbow=(0, -0.6, 0), right_elbow=(0, 0.6, 0),
          spine1=(0, 0, 0.12), left_hip=(0, 0, 0.25)),
    _pose(left_shoulder=(0, -0.6, -1.0), right_shoulder=(0, 0.6, 1.0), left_elbow=(0, -1.6, 0), right_elbow=(0, 1.6, 0),
          spine1=(-0.1, 0, 0), head=(0.2, 0, 0)),
]


def _model_pose(ph, a, side):  # a catwalk-style sequence of held poses with smooth blends
    T = len(ph)
    k = len(_MODEL_KEYS)
    x = (np.asarray(ph) * 2) % k  # two held poses per cycle; the sequence repeats every k/2 cycles
    i0 = np.floor(x).astype(int) % k
    i1 = (i0 + 1) % k
    f = x - np.floor(x)
    f = np.clip((f - 0.5) * 2, 0, 1)  # hold for half a segment, then blend
    f = f * f * (3 - 2 * f)
    keys = np.stack(_MODEL_KEYS)
    base = _base(T)
    pose = keys[i0] * (1 - f)[:, None, None] + keys[i1] * f[:, None, None]
    return base * (1 - a) + pose * a


MOTIONS = {m.name: m for m in [
    Motion("arm_raise", "lateral arm raises to above the shoulders", _arm_raise, sided=True),
    Motion("arm_raise_front", "forward arm raises (shoulder flexion)", _arm_raise_front, sided=True),
    Motion("shoulder_mill", "arm circles", _shoulder_mill, sided=True),
    Motion("elbow_curl", "biceps curls", _elbow_curl, sided=True),
    Motion("squat", "squats with arms reaching forward", _squat),
    Motion("torso_twist", "twisting the torso left and right", _torso_twist),
    Motion("forward_bend", "bending forward at spine and hips", _forward_bend),
    Motion("side_bend", "bending the torso sideways", _side_bend),
    Motion("leg_swing", "swinging one leg forward and back", _leg_swing, sided=True),
    Motion("walk", "walking on the spot", _walk),
    Motion("jumping_jacks", "jumping jacks", _jumping_jacks),
    Motion("punch", "boxing punches", _punch, sided=True),
    Motion("hip_circle", "circling the hips", _hip_circle),
    Motion("lunge", "forward lunges", _lunge, sided=True),
    Motion("model_pose", "a sequence of held model poses", _model_pose),
]}


def motion_sequence(name: str, n_frames: int, fps: float = 30.0, cycles_per_second: float = 0.5,
                    amplitude: float = 1.0, side: str = "both", phase0: float = 0.0) -> np.ndarray:
    """Poses (n_frames, 72) of a named motion sampled at ``fps``: ``cycles_per_second``
    repetitions per second (speed), ``amplitude`` in [0, 1.2] scales the motion, ``side``
    'left', 'right' or 'both' (for one-sided motions). Smooth in time, clipped to the joint
    limits (an amplitude above 1 saturates at them)."""
    if name not in MOTIONS:
        raise KeyError(f"unknown motion {name!r}: expected one of {sorted(MOTIONS)}")
    if side not in ("left", "right", "both"):
        raise ValueError(f"side must be 'left', 'right' or 'both', got {side!r}")
    if not 0 <= amplitude <= 1.2:
        raise ValueError(f"amplitude must be in [0, 1.2], got {amplitude}")
    if n_frames < 1 or fps <= 0 or cycles_per_second < 0:
        raise ValueError("n_frames must be ≥ 1, fps > 0 and cycles_per_second ≥ 0")
    phase = phase0 + np.arange(n_frames) / fps * cycles_per_second
    poses = MOTIONS[name].fn(phase, amplitude, side)
    return clip_to_limits(poses).reshape(n_frames, 72)
