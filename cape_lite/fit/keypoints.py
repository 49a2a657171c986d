"""Fitting's inputs: 2D keypoints in SMPL's joint order (OpenPose BODY_25 converted) and target
silhouettes, validated with errors that name what was expected (chapter 08)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..body.smpl import JOINT_NAMES

__all__ = ["FitError", "OPENPOSE_BODY25", "BODY25_TO_SMPL", "openpose_to_smpl", "load_openpose_json",
           "check_keypoints", "check_masks"]


class FitError(ValueError):
    """Bad input to a fit (keypoints, masks, cameras) or a fit that went wrong (NaN)."""



#: OpenPose's BODY_25 keypoints, in its order.
OPENPOSE_BODY25 = ("nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
                   "left_wrist", "mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
                   "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear", "left_big_toe",
                   "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel")

#: BODY_25 index → SMPL joint index, for the keypoints that are joints of SMPL's skeleton (as
#: SMPLify-X's ``smpl_to_openpose``: neck, shoulders, elbows, wrists, mid-hip = pelvis, hips,
#: knees, ankles). Nose, eyes, ears, toes and heels are surface points, not joints: SMPLify-X
#: takes them from SMPL vertex ids that do not exist on other meshes, so they are dropped here.
#: (OpenPose's hips sit lower and wider than SMPL's hip joints; SMPLify down-weights them.)
BODY25_TO_SMPL = {1: 12, 2: 17, 3: 19, 4: 21, 5: 16, 6: 18, 7: 20, 8: 0, 9: 2, 10: 5, 11: 8, 12: 1, 13: 4, 14: 7}
assert all(JOINT_NAMES[s].replace("pelvis", "mid_hip") == OPENPOSE_BODY25[o] for o, s in BODY25_TO_SMPL.items())


def openpose_to_smpl(keypoints25) -> torch.Tensor:
    """OpenPose BODY_25 keypoints (B, 25, 3) (x, y, confidence) → (B, 24, 3) in SMPL's joint
    order; joints without a BODY_25 counterpart get confidence 0."""
    kp = torch.as_tensor(np.asarray(keypoints25, dtype=np.float32))
    if kp.ndim == 2:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (25, 3):
        raise FitError(f"OpenPose BODY_25 keypoints must have shape (B, 25, 3) (x, y, confidence), got {tuple(kp.shape)}")
    out = torch.zeros(kp.shape[0], 24, 3)
    for o, s in BODY25_TO_SMPL.items():
        out[:, s] = kp[:, o]
    return out


def load_openpose_json(path) -> np.ndarray:
    """The people of an OpenPose ``--write_json`` file → (P, 25, 3) BODY_25 keypoints (x, y,
    confidence). Raises :class:`FitError` for another layout (e.g. COCO-18) or no person."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FitError(f"{p}: not a readable OpenPose JSON file ({e})") from None
    people = d.get("people") if isinstance(d, dict) else None
    if not people:
        raise FitError(f"{p}: no 'people' in the file (expected OpenPose --write_json output with at least one person)")
    out = []
    for i, person in enumerate(people):
        k = np.asarray(person.get("pose_keypoints_2d", []), dtype=np.float32)
        if k.size != 75:
            raise FitError(f"{p}: person {i} has {k.size // 3} keypoints; expected BODY_25's 25 (x, y, c) triples "
                           "(run OpenPose with --model_pose BODY_25)")
        out.append(k.reshape(25, 3))
    return np.stack(out)


def check_keypoints(keypoints, size=None) -> torch.Tensor:
    """Validate keypoints (B, 24, 3) (x, y, confidence in [0, 1], SMPL joint order)."""
    kp = torch.as_tensor(keypoints) if not isinstance(keypoints, torch.Tensor) else keypoints
    if kp.ndim != 3 or kp.shape[1:] != (24, 3):
        hint = " (OpenPose BODY_25? convert with fit.openpose_to_smpl)" if kp.ndim == 3 and kp.shape[1] == 25 else ""
        raise FitError(f"keypoints must have shape (B, 24, 3): (x, y, confidence) per SMPL joint{hint}, got {tuple(kp.shape)}")
    kp = kp.float()
    if not torch.isfinite(kp).all():
        raise FitError("keypoints contain NaN or inf")
    c = kp[..., 2]
    if (c < 0).any() or (c > 1).any():
        raise FitError("keypoint confidences must lie in [0, 1]")
    vis = (c > 0).sum(1)
    if (vis == 0).any():
        raise FitError(f"image {int(torch.nonzero(vis == 0)[0])}: every keypoint is invisible (confidence 0): nothing to fit")
    torso = c[:, [1, 2, 16, 17]].gt(0).sum(1)
    if (torso < 2).any():
        raise FitError(f"image {int(torch.nonzero(torso < 2)[0])}: fewer than two of the hips and shoulders are visible; "
                       "the camera cannot be initialised")
    return kp


def check_masks(masks, size) -> torch.Tensor:
    """Validate target silhouettes (B, H, W) with values in [0, 1] at the camera's size."""
    m = torch.as_tensor(masks) if not isinstance(masks, torch.Tensor) else masks
    if m.ndim != 3 or tuple(m.shape[1:]) != tuple(size):
        raise FitError(f"masks must have shape (B, {size[0]}, {size[1]}) (the camera's image size), got {tuple(m.shape)}")
    m = m.float()
    if not torch.isfinite(m).all() or (m < 0).any() or (m > 1).any():
        raise FitError("masks must hold values in [0, 1]")
    empty = m.flatten(1).sum(1) == 0
    if empty.any():
        raise FitError(f"mask {int(torch.nonzero(empty)[0])} is empty: no person to fit")
    return m
