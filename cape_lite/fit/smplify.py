"""Fitting bodies to images: SMPLify on 2D keypoints, SMPLify + CAPE on silhouettes, and the
paper's evaluation (CAPE Sec. 5.3, Table 3). Taught in ``notebooks/08_image_fitting.ipynb``.

* :func:`smplify` — Bogo et al.'s SMPLify, batched over images: the body's joints projected
  through a known camera, a Geman–McClure robust data term, a Gaussian-mixture pose prior
  (:class:`PosePrior`, fitted with scikit-learn on the course's motion library), an angle prior
  on elbows and knees, a shape prior, the translation initialised from the torso's length (the
  180° turn tried where the shoulders are close together), staged weights as SMPLify-X's
  ``fit_smpl.yaml``, Adam.
* :func:`smplify_cape` — dress the SMPLify result with the generator for the known clothing type
  and optimise β, θ, z and the translation against a soft silhouette (``cape_lite.fit.render``),
  plus the keypoints and the priors (z under its N(0, I) prior). With ``clothing=False`` the
  same silhouette fit without clothing (the ablation that tells the clothing's share of the
  gain from the silhouette's).
* :func:`aligned_vertex_error` — per-vertex squared error (m²) on the clothed region after the
  best global scale and translation of each prediction (closed form), as the paper.
* the paper's Table 3 on held-out SynthCAPE frames rendered with known cameras is
  :mod:`cape_lite.fit.table3`.

Keypoints are (B, 24, 3) rows (x, y, confidence) in pixels, in SMPL's joint order
(``body.JOINT_NAMES``); :func:`openpose_to_smpl` maps OpenPose BODY_25 detections to that layout.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..body.smpl import JOINT_NAMES, BodyModel, rigid_transforms
from ..data.clothing import clothing_one_hot
from ..config import FitConfig, data_path, get_profile
from ..mesh.geometry import rodrigues
from ..nn.model import clothed_region_mask
from ..body.poses import MOTIONS, motion_sequence, pose_condition
from .render import Camera, RenderError, render_silhouette
from ..sample.generate import load_pretrained
from .._io import atomic_savez

__all__ = ["FitError", "OPENPOSE_BODY25", "BODY25_TO_SMPL", "openpose_to_smpl", "load_openpose_json",
           "PosePrior", "fit_pose_prior", "load_pose_prior", "POSE_PRIOR_PATH", "gmof", "angle_prior",
           "body_joints", "project_joints", "init_translation", "smplify", "smplify_cape", "FitResult",
           "aligned_vertex_error", "check_keypoints", "check_masks"]

POSE_PRIOR_PATH = data_path("fit", "pose_prior_gmm.npz")


class FitError(ValueError):
    """Bad input to a fit (keypoints, masks, cameras) or a fit that went wrong (NaN)."""


# --------------------------------------------------------------------------------------
# keypoints: SMPL's 24 joints, and OpenPose BODY_25
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# priors and the robust data term
# --------------------------------------------------------------------------------------

@dataclass
class PosePrior:
    """A Gaussian mixture over the 69 body-pose numbers (joints 1–23, axis-angle), used as
    SMPLify's ``MaxMixturePrior``: −log of the best single weighted component (a bound on the
    mixture's −log density that is smooth and cheap)."""

    means: torch.Tensor        # (K, 69)
    precisions: torch.Tensor   # (K, 69, 69)
    log_weights: torch.Tensor  # (K,) log w_k + ½ log det Λ_k (constant per component)

    def __call__(self, body_pose: torch.Tensor) -> torch.Tensor:
        """body_pose (B, 69) → (B,) prior cost (0.5 · Mahalanobis − log-weight of the best component)."""
        d = body_pose[:, None] - self.means.to(body_pose)                     # (B, K, 69)
        m = torch.einsum("bki,kij,bkj->bk", d, self.precisions.to(body_pose), d)
        return (0.5 * m - self.log_weights.to(body_pose)).min(1).values

    def save(self, path) -> Path:
        return atomic_savez(path, means=self.means.numpy(), precisions=self.precisions.numpy(),
                            log_weights=self.log_weights.numpy())


def prior_poses(heldout=("punch", "lunge"), frames: int = 40) -> np.ndarray:
    """The poses a pose prior is fitted on: every motion of ``poses.MOTIONS`` but ``heldout``
    (Table 3's unseen-pose motions), at three amplitudes, both sides → (M, 72)."""
    out = []
    for name, m in MOTIONS.items():
        if name in heldout:
            continue
        for amp in (0.4, 0.7, 1.0):
            for side in (("left", "right", "both") if m.sided else ("both",)):
                out.append(motion_sequence(name, frames, amplitude=amp, side=side))
    return np.concatenate(out)


def fit_pose_prior(n_components: int = 8, seed: int = 0, heldout=("punch", "lunge")) -> PosePrior:
    """Fit the Gaussian-mixture pose prior with scikit-learn on :func:`prior_poses` (full
    covariances, regularised by 1e-3 rad² on the diagonal: the motion library leaves many
    joints still)."""
    from sklearn.mixture import GaussianMixture
    x = prior_poses(heldout)[:, 3:]
    g = GaussianMixture(n_components, covariance_type="full", reg_covar=1e-3, random_state=seed, max_iter=200).fit(x)
    prec = np.linalg.inv(g.covariances_)
    logdet = np.linalg.slogdet(prec)[1]
    return PosePrior(torch.as_tensor(g.means_, dtype=torch.float32), torch.as_tensor(prec, dtype=torch.float32),
                     torch.as_tensor(np.log(g.weights_) + 0.5 * logdet - 0.5 * 69 * math.log(2 * math.pi), dtype=torch.float32))


def load_pose_prior(path=None) -> PosePrior:
    """The shipped pose prior (``data_samples/fit/pose_prior_gmm.npz``, made by
    :func:`fit_pose_prior` with its defaults)."""
    p = Path(path) if path is not None else POSE_PRIOR_PATH
    if not p.exists():
        raise FileNotFoundError(f"no pose prior at {p}: make one with cape_lite.fit.smplify.fit_pose_prior().save(path)")
    with np.load(p, allow_pickle=False) as d:
        return PosePrior(*(torch.as_tensor(d[k], dtype=torch.float32) for k in ("means", "precisions", "log_weights")))


def gmof(r2: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman–McClure of squared residuals: σ² r² / (σ² + r²) — quadratic near 0, bounded by σ²."""
    return sigma ** 2 * r2 / (sigma ** 2 + r2)


#: SMPLify's angle prior: the joint-angle components that bend elbows and knees the wrong way,
#: (joint, axis, sign): penalised as exp(sign · θ)². Signs follow the joint limits of ``poses``
#: (left elbow bends with −y, right with +y, knees with +x).
ANGLE_PRIOR = ((18, 1, 1.0), (19, 1, -1.0), (4, 0, -1.0), (5, 0, -1.0))


def angle_prior(pose: torch.Tensor) -> torch.Tensor:
    """pose (B, 72) → (B,) Σ exp(sign · θ)² over elbows and knees (SMPLify's bending prior)."""
    p = pose.reshape(-1, 24, 3)
    return sum(torch.exp(s * p[:, j, a]) ** 2 for j, a, s in ANGLE_PRIOR)


# --------------------------------------------------------------------------------------
# joints, projection and the initial translation
# --------------------------------------------------------------------------------------

def body_joints(body: BodyModel, betas, pose, transl) -> torch.Tensor:
    """The posed joints (B, 24, 3) without the mesh (what keypoint fitting needs): J(β) from the
    regressed shape directions, then the kinematic chain."""
    rest = body.rest_joints(betas)
    joints, _ = rigid_transforms(rodrigues(pose.reshape(-1, 24, 3)), rest, body.parents)
    return joints + transl[:, None]


def project_joints(camera: Camera, joints):
    return camera.project(joints)[0]


def init_translation(body: BodyModel, keypoints, camera: Camera, orient):
    """SMPLify's initial translation: the depth at which the mean body's torso (shoulder to hip
    on both sides) has the detected length in pixels (similar triangles), placed so that its
    pelvis lands on the detected torso centre. orient (B, 3) the initial global orientation."""
    B = keypoints.shape[0]
    zero = torch.zeros(B, 72, dtype=body.dtype)
    zero[:, :3] = orient
    J = body_joints(body, torch.zeros(B, body.num_betas, dtype=body.dtype), zero, torch.zeros(B, 3, dtype=body.dtype))
    pairs = ((16, 1), (17, 2))
    c = keypoints[..., 2]
    L3 = sum((J[:, a] - J[:, b]).norm(dim=-1) * (c[:, a] * c[:, b] > 0) for a, b in pairs)
    L2 = sum((keypoints[:, a, :2] - keypoints[:, b, :2]).norm(dim=-1) * (c[:, a] * c[:, b] > 0) for a, b in pairs)
    if (L2 <= 1e-3).any():
        # only crossed hips/shoulders: fall back on the span of the visible keypoints
        span = torch.stack([(keypoints[i, c[i] > 0, 1].max() - keypoints[i, c[i] > 0, 1].min()) for i in range(B)])
        L2 = torch.where(L2 > 1e-3, L2, span.clamp(min=1.0))
        L3 = torch.where(L2 > 1e-3, L3, torch.full_like(L3, 1.2))
    f = camera.focal.mean(1)
    depth = f * L3 / L2
    torso = [1, 2, 16, 17]
    w = c[:, torso]
    centre2d = (keypoints[:, torso, :2] * w[..., None]).sum(1) / w.sum(1, keepdim=True)
    centre3d = (J[:, torso] * w[..., None]).sum(1) / w.sum(1, keepdim=True)
    ray = torch.cat([(centre2d - camera.center) / camera.focal, torch.ones(B, 1)], 1) * depth[:, None]
    world = ((ray - camera.t)[:, None] @ camera.R)[:, 0]          # Rᵀ (x_cam − t)
    return world - centre3d


def _facing(camera: Camera):
    """The global orientation (B, 3) that turns the body (facing +z, y up) to the camera."""
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    Rg = camera.R.transpose(1, 2) @ flip
    return _matrix_to_axis_angle(Rg)


def _matrix_to_axis_angle(R):
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    ang = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = torch.sin(ang)
    axis = v / (2 * s.clamp(min=1e-6))[..., None]
    # near π the formula above loses the axis: take it from the diagonal
    near_pi = ang > math.pi - 1e-3
    if near_pi.any():
        d = ((R.diagonal(dim1=-2, dim2=-1) + 1) / 2).clamp(min=0).sqrt()
        k = d.argmax(-1)
        ax = d.clone()
        sign = torch.sign(torch.gather(R[..., :, :], -2, k[..., None, None].expand(*k.shape, 1, 3))[..., 0, :])
        ax = ax * torch.where(sign == 0, torch.ones_like(sign), sign)
        axis = torch.where(near_pi[..., None], ax / ax.norm(dim=-1, keepdim=True), axis)
    return axis * ang[..., None]


def _turn_y(orient, angle):
    """Compose a global orientation with a turn of ``angle`` about the body's own y axis."""
    c, s = math.cos(angle), math.sin(angle)
    Ry = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=orient.dtype)
    return _matrix_to_axis_angle(rodrigues(orient) @ Ry)


# --------------------------------------------------------------------------------------
# SMPLify
# --------------------------------------------------------------------------------------

@dataclass
class FitResult:
    """A batch of fitted bodies: betas (B, S), pose (B, 72), transl (B, 3), z (B, nz) or None,
    the final keypoint error in pixels (B,), the loss history (list of floats, summed over the
    batch), seconds taken, and for SMPLify + CAPE the clothing displacements (B, N, 3)."""

    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    keypoint_error_px: torch.Tensor
    history: list
    seconds: float
    z: torch.Tensor | None = None
    disp: torch.Tensor | None = None
    flipped: torch.Tensor | None = None

    def vertices(self, body: BodyModel) -> torch.Tensor:
        with torch.no_grad():
            return body(self.betas, self.pose, self.transl, displacements=self.disp).vertices


def _finite(loss, stage, step):
    if not torch.isfinite(loss):
        raise FitError(f"the fit produced NaN/inf at stage {stage}, step {step}: check the keypoints, the "
                       "camera and the weights (a loss that explodes usually means a camera that sees nothing)")


def _kp_term(body, cam, kp, betas, pose, transl, sigma):
    j2 = project_joints(cam, body_joints(body, betas, pose, transl))
    r2 = ((j2 - kp[..., :2]) ** 2).sum(-1)
    return (kp[..., 2] ** 2 * gmof(r2, sigma)).sum(1), r2


def _check_camera(camera, B):
    if not isinstance(camera, Camera):
        raise FitError(f"camera must be a cape_lite.fit.render.Camera, got {type(camera).__name__}")
    if camera.batch != B:
        raise FitError(f"{camera.batch} cameras for {B} images: give one camera per image")


def smplify(body: BodyModel, keypoints, camera: Camera, cfg: FitConfig | None = None,
            prior: PosePrior | None = None) -> FitResult:
    """SMPLify on 2D keypoints, batched: keypoints (B, 24, 3) in pixels (SMPL joint order,
    confidence in [0, 1]); camera a :class:`~cape_lite.fit.render.Camera` of B known cameras (the
    body's translation is fitted, not the camera). Stage 0 fits the translation and the global
    orientation to the torso (both the facing and the 180°-turned start where the shoulders look
    close together, keeping the better); stages 1… fit everything with the pose/shape weights
    of ``cfg.pose_weights`` / ``cfg.shape_weights`` (SMPLify-X's schedule, scaled). Returns a
    :class:`FitResult`."""
    cfg = cfg or get_profile().fit
    prior = prior or load_pose_prior()
    kp = check_keypoints(keypoints)
    B = kp.shape[0]
    _check_camera(camera, B)
    t0 = time.perf_counter()
    S = body.num_betas
    facing = _facing(camera)
    # shoulders close together in the image relative to the torso: the person may be turned sideways or away
    c = kp[..., 2]
    sh = (kp[:, 16, :2] - kp[:, 17, :2]).norm(dim=-1)
    torso = 0.5 * ((kp[:, 16, :2] - kp[:, 1, :2]).norm(dim=-1) + (kp[:, 17, :2] - kp[:, 2, :2]).norm(dim=-1))
    close = (sh < cfg.flip_ratio * torso) | (c[:, 16] * c[:, 17] == 0)
    history = []

    def stage0(orient0):
        orient = orient0.clone().requires_grad_()
        transl = init_translation(body, kp, camera, orient0).detach().requires_grad_()
        opt = torch.optim.Adam([orient, transl], lr=cfg.lr)
        tk = kp.clone()
        tk[..., 2] = tk[..., 2] * torch.isin(torch.arange(24), torch.tensor([1, 2, 16, 17, 0, 12])).float()
        pose0 = torch.zeros(B, 69)
        betas0 = torch.zeros(B, S)
        for step in range(cfg.camera_steps):
            opt.zero_grad()
            pose = torch.cat([orient, pose0], 1)
            data, _ = _kp_term(body, camera, tk, betas0, pose, transl, cfg.rho)
            loss = data.sum()
            _finite(loss, 0, step)
            loss.backward()
            opt.step()
        with torch.no_grad():
            data, _ = _kp_term(body, camera, tk, betas0, torch.cat([orient, pose0], 1), transl, cfg.rho)
        return orient.detach(), transl.detach(), data

    o1, t1, l1 = stage0(facing)
    flipped = torch.zeros(B, dtype=torch.bool)
    if close.any():
        o2, t2, l2 = stage0(_turn_y(facing, math.pi))
        flipped = close & (l2 < l1)
        o1 = torch.where(flipped[:, None], o2, o1)
        t1 = torch.where(flipped[:, None], t2, t1)
    orient = o1.clone().requires_grad_()
    transl = t1.clone().requires_grad_()
    body_pose = torch.zeros(B, 69, requires_grad=True)
    betas = torch.zeros(B, S, requires_grad=True)
    for stage, (wp, ws) in enumerate(zip(cfg.pose_weights, cfg.shape_weights), start=1):
        opt = torch.optim.Adam([orient, transl, body_pose, betas], lr=cfg.lr)
        for step in range(cfg.smplify_steps):
            opt.zero_grad()
            pose = torch.cat([orient, body_pose], 1)
            data, _ = _kp_term(body, camera, kp, betas, pose, transl, cfg.rho)
            loss = (data + cfg.prior_scale * (wp ** 2 * prior(body_pose) + wp ** 2 * cfg.angle_weight * angle_prior(pose)
                                              + ws ** 2 * (betas ** 2).sum(1))).sum()
            _finite(loss, stage, step)
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))
    with torch.no_grad():
        pose = torch.cat([orient, body_pose], 1)
        _, r2 = _kp_term(body, camera, kp, betas, pose, transl, cfg.rho)
        vis = kp[..., 2] > 0
        err = (r2.sqrt() * vis).sum(1) / vis.sum(1)
    return FitResult(betas.detach(), pose.detach(), transl.detach(), err, history, time.perf_counter() - t0,
                     flipped=flipped)


# --------------------------------------------------------------------------------------
# SMPLify + CAPE
# --------------------------------------------------------------------------------------

def _pool_to(masks, camera: Camera, size):
    """Target masks and cameras at the fitting resolution (area-averaged masks, scaled intrinsics)."""
    H, W = camera.size
    h, w = size
    if (h, w) == (H, W):
        return masks, camera
    if H % h or W % w or H // h != W // w:
        raise FitError(f"the fitting size {size} must divide the image size {camera.size} by one integer factor")
    k = H // h
    m = F.avg_pool2d(masks[:, None], k)[:, 0]
    cam = Camera(camera.focal / k, camera.center / k, camera.R, camera.t, (h, w))
    return m, cam


def smplify_cape(body: BodyModel, keypoints, masks, camera: Camera, clothing_type, init: FitResult,
                 model=None, cfg: FitConfig | None = None, prior: PosePrior | None = None,
                 clothing: bool = True) -> FitResult:
    """SMPLify + CAPE: start from ``init`` (a :func:`smplify` result), dress the body with the
    generator for ``clothing_type`` (a name, or one per image) at z = 0 (the prior's mean), and
    optimise β, θ, z and the translation against the soft silhouette of the clothed mesh (masks
    (B, H, W) in [0, 1] at the camera's size; fitted at ``cfg.fit_size``), plus the keypoints,
    the SMPLify priors at the last stage's weights and ‖z‖² (z ~ N(0, I)). ``clothing=False``:
    the same silhouette fit of the minimally-clothed body (no z). Returns a :class:`FitResult`
    with ``z`` and ``disp``."""
    cfg = cfg or get_profile().fit
    prior = prior or load_pose_prior()
    kp = check_keypoints(keypoints)
    B = kp.shape[0]
    _check_camera(camera, B)
    masks = check_masks(masks, camera.size)
    t0 = time.perf_counter()
    target, cam = _pool_to(masks, camera, (cfg.fit_size, cfg.fit_size))
    if clothing:
        if model is None:
            model = load_pretrained()[0]
        if model.num_vertices != body.num_vertices:
            raise FitError(f"the generator was trained on {model.num_vertices} vertices but the body has {body.num_vertices}")
        clo = clothing_one_hot(clothing_type)
        clo = clo.expand(B, -1) if len(clo) == 1 else clo
        if len(clo) != B:
            raise FitError(f"{len(clo)} clothing types for {B} images: give one, or one per image")
        region = torch.as_tensor(clothed_region_mask(body), dtype=body.dtype)[:, None]
        for p in model.parameters():
            p.requires_grad_(False)
    scale = kp.new_tensor(1.0)
    orient = init.pose[:, :3].clone().requires_grad_()
    body_pose = init.pose[:, 3:].clone().requires_grad_()
    betas = init.betas.clone().requires_grad_()
    transl = init.transl.clone().requires_grad_()
    params = [orient, body_pose, betas, transl]
    z = None
    if clothing:
        z = torch.zeros(B, model.config.nz, requires_grad=True)
        params.append(z)
    opt = torch.optim.Adam(params, lr=cfg.cape_lr)
    wp, ws = cfg.pose_weights[-1], cfg.shape_weights[-1]
    history = []
    disp = None
    faces = body.faces
    for step in range(cfg.cape_steps):
        opt.zero_grad()
        pose = torch.cat([orient, body_pose], 1)
        if clothing:
            disp = model.decode(z, pose_condition(pose), clo) * region
        verts = body(betas, pose, transl, displacements=disp).vertices
        try:
            sil = render_silhouette(cam, verts, faces, sigma=cfg.sigma, cull_backfaces=True, tile=2, cull_eps=1e-4)
        except RenderError as e:
            raise FitError(f"step {step}: {e}") from None
        sil_loss = ((sil - target) ** 2).flatten(1).sum(1) * (scale / target.flatten(1).sum(1).clamp(min=1.0))
        data, _ = _kp_term(body, camera, kp, betas, pose, transl, cfg.rho)
        loss = (cfg.sil_weight * sil_loss + cfg.cape_kp_weight * data
                + cfg.prior_scale * (wp ** 2 * prior(body_pose) + wp ** 2 * cfg.angle_weight * angle_prior(pose)
                                     + ws ** 2 * (betas ** 2).sum(1)))
        if clothing:
            loss = loss + cfg.z_weight * (z ** 2).sum(1)
        loss = loss.sum()
        _finite(loss, "cape", step)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    with torch.no_grad():
        pose = torch.cat([orient, body_pose], 1)
        if clothing:
            disp = model.decode(z, pose_condition(pose), clo) * region
        _, r2 = _kp_term(body, camera, kp, betas, pose, transl, cfg.rho)
        vis = kp[..., 2] > 0
        err = (r2.sqrt() * vis).sum(1) / vis.sum(1)
    return FitResult(betas.detach(), pose.detach(), transl.detach(), err, history, time.perf_counter() - t0,
                     z=None if z is None else z.detach(), disp=None if disp is None else disp.detach(),
                     flipped=init.flipped)


# --------------------------------------------------------------------------------------
# the paper's evaluation
# --------------------------------------------------------------------------------------

def aligned_vertex_error(pred: torch.Tensor, gt: torch.Tensor, mask=None, return_aligned: bool = False):
    """Per-vertex squared error (m²), averaged over the vertices of ``mask`` (N,) bool (the
    clothed region), after the best global scale s and translation t of each prediction:
    min_{s,t} mean ‖s·P + t − G‖² in closed form (centre both, s = ⟨P̃, G̃⟩ / ‖P̃‖²). pred, gt
    (B, N, 3) → (B,) (and the aligned predictions with ``return_aligned``)."""
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise FitError(f"pred and gt must both have shape (B, N, 3), got {tuple(pred.shape)} and {tuple(gt.shape)}")
    m = torch.ones(pred.shape[1], dtype=torch.bool) if mask is None else torch.as_tensor(mask, dtype=torch.bool)
    P, G = pred[:, m].double(), gt[:, m].double()
    pc, gc = P.mean(1, keepdim=True), G.mean(1, keepdim=True)
    s = ((P - pc) * (G - gc)).sum((1, 2)) / ((P - pc) ** 2).sum((1, 2)).clamp(min=1e-12)
    t = gc - s[:, None, None] * pc
    err = ((s[:, None, None] * P + t - G) ** 2).sum(-1).mean(1)
    if return_aligned:
        return err, (s[:, None, None] * pred.double() + t).to(pred.dtype)
    return err
