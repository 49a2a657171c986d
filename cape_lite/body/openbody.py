"""Build the open SMPL-format body from ``anny`` (CC0 MakeHuman assets): ``python -m cape_lite build-body``.

The recipe (each step measured when it was built; the numbers are in the build statistics the
body file carries, ``BodyModel.meta``):

1. Anny, rig ``anny``, topology ``notoes`` (one closed mesh, 12 272 vertices), in SMPL's axes
   (y up, facing +z, subject's left = +x), its 104 bones grouped onto SMPL's 24 joints; the
   group sums of Anny's per-bone weights are the 24-column skinning weights.
2. Adult shapes from ``anny.shape_distribution.SimpleShapeDistribution``, each T-posed (arm
   chains onto ±x, elbows straight, palms down) by Anny's own skinning; the posed mesh is the
   shape's template and the posed bone heads its joints.
3. PCA over the T-posed shapes: mean template + 10 directions scaled by their std, so β ~ N(0, 1).
4. Region-aware decimation (torso and limbs keep their vertices; head and hands give them up)
   to two levels of detail; per-vertex arrays move by barycentric transfer.
5. Per level: a non-negative J_regressor (rows summing to 1) by NNLS on nearby vertices, and
   posedirs (207 pose features) by ridge regression against Anny's own skinning of random
   poses: Anny skins its A-pose mesh with 104 bones, our SMPL skins the T-pose-baked mesh with
   24 joints, and the difference (largest at the shoulders, where the T-pose was baked) is a
   pose-dependent correction — exactly what SMPL's pose blend shapes are for.

Needs the ``assets`` extra (anny, pymeshlab). The course never runs this: it loads the result
from ``data_samples/body/``. Taught (as a reading) in ``notebooks/00_welcome.ipynb``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from tqdm.auto import tqdm

from .smpl import JOINT_NAMES, pose_features, rigid_transforms
from ..mesh.geometry import barycentric_closest_points, rodrigues, rotation_to_axis_angle
from ..mesh.topology import topology

ANNY_TO_SMPL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])

#: Anny bone name prefix → SMPL joint (".L"/".R" resolved per side).
BONE_GROUPS = {
    "pelvis": ["root", "pelvis.L", "pelvis.R", "spine05"],
    "spine1": ["spine04", "spine03"], "spine2": ["spine02"], "spine3": ["spine01"],
    "neck": ["neck01", "neck02", "neck03"], "head": ["head", "eye.L", "eye.R"],
    "hip": ["upperleg01", "upperleg02"], "knee": ["lowerleg01", "lowerleg02"],
    "ankle": ["foot"], "foot": ["toe"],
    "collar": ["clavicle", "shoulder01"], "shoulder": ["upperarm01", "upperarm02"],
    "elbow": ["lowerarm01", "lowerarm02"], "wrist": ["wrist", "metacarpal"], "hand": ["finger"],
}
#: The Anny bone whose head is SMPL joint j (None: the mean of several heads, see _joint_heads).
JOINT_BONE = {
    "pelvis": "root", "spine1": "spine04", "spine2": "spine02", "spine3": "spine01",
    "neck": "neck01", "head": "head", "hip": "upperleg01", "knee": "lowerleg01", "ankle": "foot",
    "collar": "clavicle", "shoulder": "upperarm01", "elbow": "lowerarm01", "wrist": "wrist",
}
#: SMPL joint → body part (PART_NAMES) for the per-vertex part labels.
JOINT_PART = {
    "pelvis": "pelvis", "hip": "thigh", "knee": "shin", "ankle": "foot", "foot": "foot",
    "spine1": "torso", "spine2": "torso", "spine3": "torso", "collar": "torso", "neck": "neck",
    "head": "head", "shoulder": "upper_arm", "elbow": "forearm", "wrist": "hand", "hand": "hand",
}
CLOTHED_PARTS = ("torso", "pelvis", "upper_arm", "forearm", "thigh", "shin")
#: Decimation weight per part: how much a vertex resists being collapsed.
PART_QUALITY = {"head": 0.001, "neck": 0.3, "torso": 1.0, "pelvis": 1.0, "upper_arm": 1.0, "forearm": 1.0,
                "hand": 0.002, "thigh": 1.0, "shin": 1.0, "foot": 0.01}

LICENCE = ("Open SMPL-format body derived with cape_lite (Apache-2.0) from the anny package "
           "(code Apache-2.0, NAVER Corp.) and its MakeHuman assets (CC0 1.0, the MakeHuman team). "
           "Not derived from SMPL or any licence-restricted data.")


def _joint_key(name: str) -> str:
    base = name.replace("left_", "").replace("right_", "")
    return base


@dataclass
class BuildParams:
    n_shapes: int = 600
    n_poses: int = 3000
    seed: int = 0
    min_age: float = 20.0
    max_age: float = 70.0
    n_betas: int = 10
    levels: dict = field(default_factory=lambda: {"openbody-7k": 6890, "openbody-2k": 2000})
    ridge: float = 1e-3
    heldout_fraction: float = 0.2


# ----------------------------------------------------------------------------------------
# Anny → SMPL frame, groups, T-pose
# ----------------------------------------------------------------------------------------

def _side(name: str) -> str:
    return "left" if name.endswith(".L") else "right" if name.endswith(".R") else ""


def bone_to_joint(bone_labels) -> np.ndarray:
    """Index of the SMPL joint each Anny bone belongs to, (104,)."""
    out = np.full(len(bone_labels), -1)
    for b, label in enumerate(bone_labels):
        stem = label.split(".")[0]
        for key, prefixes in BONE_GROUPS.items():
            if label in prefixes or any(stem == p or (stem.startswith(p) and p in ("toe", "finger", "metacarpal")) for p in prefixes):
                side = _side(label)
                jname = key if key in ("pelvis", "spine1", "spine2", "spine3", "neck", "head") else f"{side}_{key}"
                out[b] = JOINT_NAMES.index(jname)
                break
    if (out < 0).any():
        raise RuntimeError(f"bones without an SMPL joint: {[bone_labels[i] for i in np.where(out < 0)[0]]}")
    return out


def _descendants(parents, b) -> list[int]:
    out, frontier = [b], [b]
    while frontier:
        frontier = [c for c, p in enumerate(parents) if p in frontier]
        out += frontier
    return out


def _rot_between(a, b):
    """Smallest rotation matrix taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * ((1 - c) / s**2)


def _rot_axis(axis, angle):
    axis = axis / np.linalg.norm(axis)
    return rodrigues(torch.as_tensor(axis * angle)[None]).numpy()[0]


def tpose_bone_transforms(heads: np.ndarray, labels, parents) -> np.ndarray:
    """World rigid transforms (104, 4, 4) taking Anny's A-pose (SMPL axes) to a T-pose:
    each arm onto ±x (the clavicle/shoulder pair takes a fifth of the raise, the upper arm
    the rest), the elbow straightened, the palm turned down by a twist shared by forearm and wrist."""
    nb = len(labels)
    A = np.tile(np.eye(4), (nb, 1, 1))
    H = heads.copy()
    idx = {n: i for i, n in enumerate(labels)}

    def apply(R, pivot, bones):
        G = np.eye(4)
        G[:3, :3] = R
        G[:3, 3] = pivot - R @ pivot
        for b in bones:
            A[b] = G @ A[b]
            H[b] = G[:3, :3] @ H[b] + G[:3, 3]

    for s, sign in (("L", 1.0), ("R", -1.0)):
        target = np.array([sign, 0.0, 0.0])
        clav, ua, la, la2, wr = (idx[f"{n}.{s}"] for n in ("clavicle", "upperarm01", "lowerarm01", "lowerarm02", "wrist"))
        d = H[la] - H[ua]
        R = _rot_between(d, target)
        ax = Rotation_axis_angle(R)
        apply(_rot_axis(ax[0], 0.2 * ax[1]), H[clav].copy(), _descendants(parents, clav))
        apply(_rot_between(H[la] - H[ua], target), H[ua].copy(), _descendants(parents, ua))
        apply(_rot_between(H[wr] - H[la], target), H[la].copy(), _descendants(parents, la))
        # palm down: the pinky→index knuckle line should point forward (+z), horizontal
        k = H[idx[f"finger2-1.{s}"]] - H[idx[f"finger5-1.{s}"]]
        phi = np.arctan2(k[1], k[2])  # angle of k above the horizontal, seen along x
        twist = phi * sign  # rotation about `target` (±x) that brings k to +z
        apply(_rot_axis(target, twist / 2), H[la2].copy(), _descendants(parents, la2))
        apply(_rot_axis(target, twist / 2), H[wr].copy(), _descendants(parents, wr))
    return A


def Rotation_axis_angle(R):
    aa = rotation_to_axis_angle(torch.as_tensor(R)[None]).numpy()[0]
    ang = np.linalg.norm(aa)
    return (aa / ang if ang > 1e-12 else np.array([1.0, 0, 0])), ang


def _joint_heads(H: np.ndarray, labels) -> np.ndarray:
    """The 24 SMPL joints from posed Anny bone heads (104, 3) → (24, 3)."""
    idx = {n: i for i, n in enumerate(labels)}
    J = np.zeros((24, 3))
    for j, name in enumerate(JOINT_NAMES):
        key = _joint_key(name)
        s = "L" if name.startswith("left") else "R"
        if key == "foot":
            J[j] = H[[idx[f"toe{k}-1.{s}"] for k in range(1, 6)]].mean(0)
        elif key == "hand":
            J[j] = H[[idx[f"finger{k}-1.{s}"] for k in range(2, 6)]].mean(0)
        else:
            bone = JOINT_BONE[key]
            J[j] = H[idx[bone if key in ("pelvis", "spine1", "spine2", "spine3", "neck", "head") else f"{bone}.{s}"]]
    return J


def _lbs_np(V, W, A):
    """Linear blend skinning of vertices (N, 3) with weights (N, K) and transforms (K, 4, 4)."""
    T = np.einsum("nk,kij->nij", W, A)
    return np.einsum("nij,nj->ni", T[:, :3, :3], V) + T[:, :3, 3]


# ----------------------------------------------------------------------------------------
# mesh helpers
# ----------------------------------------------------------------------------------------

def smooth_labels(onehot: np.ndarray, faces, iterations: int) -> np.ndarray:
    """Argmax of a label one-hot averaged over mesh neighbours: straight, not ragged, borders."""
    n = onehot.shape[0]
    Adj = topology(faces, n).adjacency + sp.eye(n)
    Pm = sp.diags(1.0 / np.asarray(Adj.sum(1)).ravel()) @ Adj
    x = onehot.astype(np.float64)
    for _ in range(iterations):
        x = Pm @ x
    return x.argmax(1)


def barycentric_transfer(src_vertices, src_faces, points):
    """Closest-point barycentric weights of points on the source mesh (see
    :func:`cape_lite.mesh.geometry.barycentric_closest_points`)."""
    return barycentric_closest_points(src_vertices, src_faces, points)


def _transfer(X, idx, w):
    return np.einsum("mk,mk...->m...", w, X[idx])


JOINT_MARGIN = {"pelvis": 0.20, "spine1": 0.20, "spine2": 0.20, "spine3": 0.20, "collar": 0.12, "neck": 0.10,
                "head": 0.10, "hip": 0.15, "knee": 0.15, "ankle": 0.06, "foot": 0.05, "shoulder": 0.10,
                "elbow": 0.08, "wrist": 0.05, "hand": 0.05}


def fit_joint_regressor(T_shapes, J_shapes, template, max_candidates=2000, sum_weight=50.0):
    """Non-negative J_regressor (24, N), rows summing to 1, by NNLS over shapes.

    T_shapes (S, N, 3) T-posed meshes, J_shapes (S, 24, 3) their joints. For each joint the
    candidates are the vertices within a margin of the nearest one (a ring around a limb joint,
    a large shell around the spine, at most ``max_candidates``)."""
    from scipy.optimize import nnls
    S, N, _ = T_shapes.shape
    Jmean = J_shapes.mean(0)
    R = np.zeros((24, N))
    for j, name in enumerate(JOINT_NAMES):
        d = np.linalg.norm(template - Jmean[j], axis=1)
        margin = JOINT_MARGIN[_joint_key(name)]
        cand = np.where(d < d.min() + margin)[0]
        if len(cand) > max_candidates:
            cand = cand[np.argsort(d[cand])[:max_candidates]]
        # rows: x, y, z of every shape, centred on the mean joint for conditioning, + Σr = 1
        Amat = (T_shapes[:, cand, :] - Jmean[j]).transpose(0, 2, 1).reshape(S * 3, len(cand))
        b = (J_shapes[:, j, :] - Jmean[j]).reshape(S * 3)
        Amat = np.vstack([Amat, sum_weight * np.ones((1, len(cand)))])
        b = np.concatenate([b, [sum_weight]])
        r, _ = nnls(Amat, b, maxiter=50 * len(cand))
        R[j, cand] = r / r.sum()
    return R


def random_poses(n, rng) -> np.ndarray:
    """Random SMPL poses (n, 24, 3) spread over each joint's usual range (for fitting posedirs)."""
    P = rng.normal(0, 1, (n, 24, 3))
    sigma = np.full(24, 0.25)
    for j, name in enumerate(JOINT_NAMES):
        sigma[j] = {"pelvis": 0.0, "spine1": 0.2, "spine2": 0.15, "spine3": 0.15, "neck": 0.25, "head": 0.25,
                    "collar": 0.15, "shoulder": 0.6, "elbow": 0.25, "wrist": 0.4, "hand": 0.2, "hip": 0.45,
                    "knee": 0.15, "ankle": 0.3, "foot": 0.15}[_joint_key(name)]
    P *= sigma[None, :, None]
    L, Rr = JOINT_NAMES.index, JOINT_NAMES.index
    P[:, L("left_elbow"), 1] += -rng.uniform(0, 2.3, n)
    P[:, Rr("right_elbow"), 1] += rng.uniform(0, 2.3, n)
    for side in ("left", "right"):
        P[:, L(f"{side}_knee"), 0] += rng.uniform(0, 2.2, n)
        P[:, L(f"{side}_hip"), 0] += rng.uniform(-1.6, 0.4, n)
    # arms: lower from the T-pose by up to 80° or raise by up to 60° (about z)
    P[:, L("left_shoulder"), 2] += rng.uniform(-1.4, 1.0, n)
    P[:, Rr("right_shoulder"), 2] += rng.uniform(-1.0, 1.4, n)
    return P


def anny_skinning(VA, Wb, A_tpose, b2j, rot, rest_joints, parents):
    """Anny's own LBS of its A-pose rest mesh for an SMPL pose: bone b moves by its joint's SMPL
    transform composed with the bone's own T-pose transform. VA (B, N, 3) A-pose vertices,
    Wb (N, 104) per-bone weights, A_tpose (B, 104, 4, 4), rot (B, 24, 3, 3), rest_joints (B, 24, 3)."""
    B = rot.shape[0]
    _, A = rigid_transforms(rot, rest_joints, parents)
    A4 = torch.cat([A, torch.tensor([0, 0, 0, 1.0], dtype=A.dtype).expand(B, 24, 1, 4)], dim=2)
    Gb = A4[:, b2j] @ A_tpose  # (B, 104, 4, 4)
    T = (Wb @ Gb[:, :, :3].reshape(B, -1, 12)).reshape(B, -1, 3, 4)
    return (T[..., :3] @ VA[..., None])[..., 0] + T[..., 3]


def _posedirs_data(body, VA, Wb, A_tpose, b2j, T_rest, poses, shape_ids, chunk=100, Wp=None):
    """Pose features (P, 207) and canonical residual targets (P, 3N) for the posedirs fit;
    with ``Wp`` given, instead the posed-space errors (mm, (P, N)) of LBS alone and of LBS + Wp."""
    N = body.num_vertices
    feats, targets, errs = [], [], []
    for s in tqdm(range(0, len(poses), chunk), desc="  posedirs targets", leave=False):
        ids = shape_ids[s:s + chunk]
        pose = torch.as_tensor(poses[s:s + chunk])
        B = pose.shape[0]
        rot = rodrigues(pose)
        shaped = torch.as_tensor(T_rest[ids])
        J = body.J_regressor @ shaped
        v_gt = anny_skinning(torch.as_tensor(VA[ids]), Wb, torch.as_tensor(A_tpose[ids]), b2j, rot, J, body.parents)
        _, A = rigid_transforms(rot, J, body.parents)
        T = (body.weights @ A.reshape(B, -1, 12)).reshape(B, N, 3, 4)
        f = pose_features(rot)
        if Wp is not None:
            skin = lambda c: (T[..., :3] @ c[..., None])[..., 0] + T[..., 3]
            corrected = shaped + (f @ torch.as_tensor(Wp)).reshape(B, N, 3)
            errs.append(torch.stack([(skin(shaped) - v_gt).norm(dim=-1), (skin(corrected) - v_gt).norm(dim=-1)]).numpy() * 1000)
            continue
        canon = torch.linalg.solve(T[..., :3], (v_gt - T[..., 3])[..., None])[..., 0]
        r = canon - shaped
        # near-singular blended transforms (deep creases) blow the canonical residual up:
        # clip it so that a few such vertices do not steer the fit
        n = r.norm(dim=-1, keepdim=True)
        r = r * (0.03 / n.clamp_min(0.03))
        targets.append(r.reshape(B, -1).numpy())
        feats.append(f.numpy())
    if Wp is not None:
        return np.concatenate(errs, axis=1)
    return np.concatenate(feats), np.concatenate(targets)


def fit_posedirs(X, Y, ridge):
    """Ridge regression of the residuals Y (P, 3N) on the pose features X (P, 207) → (207, 3N)."""
    G = X.T @ X
    G += ridge * np.trace(G) / G.shape[0] * np.eye(G.shape[0])
    return np.linalg.solve(G, X.T @ Y)


def _skin_error_summary(errs):
    """errs (2, P, N) posed-space distances (mm) of LBS alone / LBS + posedirs to Anny's skinning."""
    return {name: {"mean_mm": round(float(e.mean()), 3), "p99_mm": round(float(np.percentile(e, 99)), 2),
                   "max_mm": round(float(e.max()), 2)} for name, e in zip(("lbs_only", "lbs_posedirs"), errs)}


def _sparse_topk(W, k=9):
    order = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, order, 1)
    return torch.as_tensor(w / w.sum(1, keepdims=True)), torch.as_tensor(order)
