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

import math
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..body.smpl import BodyModel, rigid_transforms
from ..data.clothing import clothing_rows
from ..config import FitConfig
from ..mesh.geometry import rodrigues
from ..nn.model import clothed_region_mask
from ..body.poses import pose_condition
from .keypoints import (BODY25_TO_SMPL, OPENPOSE_BODY25, FitError, check_keypoints, check_masks, load_openpose_json,
                        openpose_to_smpl)
from .priors import (ANGLE_PRIOR, POSE_PRIOR_PATH, PosePrior, angle_prior, fit_pose_prior, gmof, load_pose_prior,
                     prior_poses, smplify_prior)
from .render import Camera, RenderError, render_silhouette
from ..sample.generate import load_pretrained

__all__ = ["FitError", "OPENPOSE_BODY25", "BODY25_TO_SMPL", "openpose_to_smpl", "load_openpose_json",
           "PosePrior", "fit_pose_prior", "load_pose_prior", "POSE_PRIOR_PATH", "gmof", "angle_prior", "ANGLE_PRIOR",
           "prior_poses",
           "body_joints", "project_joints", "init_translation", "smplify", "smplify_cape", "FitResult",
           "aligned_vertex_error", "check_keypoints", "check_masks", "check_fit_config"]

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


def _keypoint_error_px(body, camera, kp, betas, pose, transl):
    """Each image's mean reprojection error (px) over its visible keypoints: the fit's report."""
    r = (project_joints(camera, body_joints(body, betas, pose, transl)) - kp[..., :2]).norm(dim=-1)
    vis = kp[..., 2] > 0
    return (r * vis).sum(1) / vis.sum(1)


def _check_camera(camera, B):
    if not isinstance(camera, Camera):
        raise FitError(f"camera must be a cape_lite.fit.render.Camera, got {type(camera).__name__}")
    if camera.batch != B:
        raise FitError(f"{camera.batch} cameras for {B} images: give one camera per image")


def check_fit_config(cfg) -> FitConfig:
    """``cfg`` if it is a :class:`~cape_lite.config.FitConfig`; else a TypeError saying where one
    comes from. The fits never read ``$CAPE_LITE_PROFILE`` themselves: the caller's profile decides."""
    if not isinstance(cfg, FitConfig):
        raise TypeError(f"cfg must be a cape_lite.config.FitConfig (a profile's .fit, e.g. get_profile('course').fit), "
                        f"got {type(cfg).__name__}")
    return cfg


def smplify(body: BodyModel, keypoints, camera: Camera, cfg: FitConfig,
            prior: PosePrior | None = None) -> FitResult:
    """SMPLify on 2D keypoints, batched: keypoints (B, 24, 3) in pixels (SMPL joint order,
    confidence in [0, 1]); camera a :class:`~cape_lite.fit.render.Camera` of B known cameras (the
    body's translation is fitted, not the camera). Stage 0 fits the translation and the global
    orientation to the torso (both the facing and the 180°-turned start where the shoulders look
    close together, keeping the better); stages 1… fit everything with the pose/shape weights
    of ``cfg.pose_weights`` / ``cfg.shape_weights`` (SMPLify-X's schedule, scaled). Returns a
    :class:`FitResult`."""
    cfg = check_fit_config(cfg)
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
            loss = (data + cfg.prior_scale * smplify_prior(prior, pose, betas, wp, ws, cfg.angle_weight)).sum()
            _finite(loss, stage, step)
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))
    with torch.no_grad():
        pose = torch.cat([orient, body_pose], 1)
        err = _keypoint_error_px(body, camera, kp, betas, pose, transl)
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
    cfg = check_fit_config(cfg)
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
        try:
            clo = clothing_rows(clothing_type, B, "images")
        except ValueError as e:
            raise FitError(str(e)) from None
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
                + cfg.prior_scale * smplify_prior(prior, pose, betas, wp, ws, cfg.angle_weight))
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
        err = _keypoint_error_px(body, camera, kp, betas, pose, transl)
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
