"""The build of the open bodies (``python -m cape_lite build-body``), as named stages:

1. :func:`load_rig` — Anny (rig ``anny``, topology ``notoes``) in SMPL's axes, its 104 bones
   grouped onto SMPL's 24 joints: per-bone and 24-column skinning weights;
2. :func:`tpose_shapes` — adult shapes, each T-posed by Anny's own skinning and centred on the
   mean pelvis: templates, joints and the transforms that made them;
3. :func:`shape_space` — PCA of the T-posed templates: the mean and 10 directions scaled so that
   β ~ N(0, 1), signs fixed by stature, sex and weight;
4. :func:`full_part_labels` — the per-vertex body part from the skinning weights, smoothed;
5. :func:`remesh_level` — one midpoint subdivision, region-aware decimation to a target vertex
   count, flipped triangles repaired;
6. :func:`fit_level` — the level's skinning weights, shape directions and part labels by
   barycentric transfer, its non-negative joint regressor and its pose blend shapes;
7. :func:`write_level` — the SMPL-format ``.npz`` (atomically) with its metadata and build
   statistics.

Needs the ``assets`` extra (anny, pymeshlab); the course only loads the result from
``data_samples/body/``. Taught (as a reading) in ``notebooks/00_welcome.ipynb``.
"""
from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .._io import atomic_savez
from .smpl import CLOTHING_JOINTS, JOINT_NAMES, PARENTS, PART_NAMES, BodyModel, body_content_hash
from .openbody import (
    ANNY_TO_SMPL, CLOTHED_PARTS, JOINT_PART, LICENCE, PART_QUALITY, BuildParams, _joint_heads, _joint_key, _lbs_np,
    _posedirs_data, _skin_error_summary, _transfer, barycentric_transfer, bone_to_joint, fit_joint_regressor,
    fit_posedirs, random_poses, smooth_labels, tpose_bone_transforms)
from ..mesh.remesh import collapse_flipped_faces, decimate_region_aware, mesh_report, repair_flipped_faces

__all__ = ["Rig", "Shapes", "ShapeSpace", "load_rig", "tpose_shapes", "shape_space", "full_part_labels",
           "remesh_level", "held_out_plan", "fit_level", "write_level", "build_open_body", "format_level_stats"]


@dataclass
class Rig:
    """Anny's mesh and rig in SMPL's terms: faces (F, 3), per-bone weights (N, 104), bone →
    joint map (104,), 24-column skinning weights (N, 24)."""
    model: object
    labels: list
    parents: list
    faces: np.ndarray
    bone_weights: np.ndarray
    bone_to_joint: np.ndarray
    weights24: np.ndarray


@dataclass
class Shapes:
    """T-posed shapes (S of them): templates (S, N, 3), joints (S, 24, 3), Anny's A-pose meshes
    (S, N, 3) and the bone transforms A-pose → T-pose (S, 104, 4, 4), all centred; the sampled
    phenotypes (name → (S,))."""
    templates: np.ndarray
    joints: np.ndarray
    apose: np.ndarray
    tpose_transforms: np.ndarray
    phenotypes: dict


@dataclass
class ShapeSpace:
    """mean (N, 3), shapedirs (N, 3, k) in units of one std, the shapes' betas (S, k), the
    share of variance the k directions explain and the mean reconstruction error (mm)."""
    mean: np.ndarray
    shapedirs: np.ndarray
    betas: np.ndarray
    explained: float
    reconstruction_mm: float


def load_rig() -> Rig:
    """Stage 1: Anny (rig 'anny', topology 'notoes'; the 'smpl'/'smplx' topologies download
    non-commercial files and are never used), its bones grouped onto SMPL's joints."""
    import anny
    model = anny.Anny(rig="anny", topology="notoes", pose_parameterization="world")
    labels, parents = list(model.bone_labels), list(model.bone_parents)
    faces = model.get_triangular_faces().numpy().astype(np.int64)
    n = model.template_vertices.shape[0]
    Wb = np.zeros((n, len(labels)))
    np.put_along_axis(Wb, model.vertex_bone_indices.numpy(), model.vertex_bone_weights.numpy(), 1)
    Wb /= Wb.sum(1, keepdims=True)
    b2j = bone_to_joint(labels)
    return Rig(model, labels, parents, faces, Wb, b2j, Wb @ np.eye(24)[b2j])


def tpose_shapes(rig: Rig, params: BuildParams) -> Shapes:
    """Stage 2: ``params.n_shapes`` adults from anny's ``SimpleShapeDistribution``, each
    T-posed (arm chains onto ±x, elbows straight, palms down) by Anny's own skinning; centred
    on the mean pelvis."""
    from anny.shape_distribution import SimpleShapeDistribution
    age = torch.distributions.Uniform(torch.tensor(params.min_age, dtype=torch.float64),
                                      torch.tensor(params.max_age, dtype=torch.float64))
    _, phen = SimpleShapeDistribution(rig.model, morphological_age_distribution=age).sample(params.n_shapes)
    S, N, B = params.n_shapes, rig.faces.max() + 1, len(rig.labels)
    T, J, VA, A_all = np.zeros((S, N, 3)), np.zeros((S, 24, 3)), np.zeros((S, N, 3)), np.zeros((S, B, 4, 4))
    for s in tqdm(range(0, S, 50), desc="T-posing shapes"):
        out = rig.model(None, {k: v[s:s + 50] for k, v in phen.items()})
        V = out["rest_vertices"].numpy() @ ANNY_TO_SMPL.T
        H = out["rest_bone_heads"].numpy() @ ANNY_TO_SMPL.T
        for i in range(V.shape[0]):
            A = tpose_bone_transforms(H[i], rig.labels, rig.parents)
            VA[s + i], A_all[s + i] = V[i], A
            T[s + i] = _lbs_np(V[i], rig.bone_weights, A)
            J[s + i] = _joint_heads(np.einsum("bij,bj->bi", A[:, :3, :3], H[i]) + A[:, :3, 3], rig.labels)
    centre = J[:, 0].mean(0)
    T -= centre
    J -= centre
    A_all[:, :, :3, 3] -= centre  # A maps A-pose points x to A x; centring subtracts `centre` afterwards
    return Shapes(T, J, VA, A_all, phen)


def shape_space(shapes: Shapes, n_betas: int) -> ShapeSpace:
    """Stage 3: PCA of the T-posed templates; one unit of β is one std of its direction; β1
    taller, β2 towards the phenotype's 'gender' axis, β3 heavier, the others with their largest
    entry positive."""
    T = shapes.templates
    S = len(T)
    mean = T.mean(0)
    U, sv, Vt = np.linalg.svd((T - mean).reshape(S, -1), full_matrices=False)
    std = sv / np.sqrt(S - 1)
    dirs = Vt[:n_betas] * std[:n_betas, None]
    betas = U[:, :n_betas] * np.sqrt(S - 1)
    for i, factor in enumerate(("height", "gender", "weight")[:n_betas]):
        if np.corrcoef(betas[:, i], shapes.phenotypes[factor].numpy())[0, 1] < 0:
            betas[:, i] *= -1
            dirs[i] *= -1
    for i in range(3, n_betas):
        if dirs[i][np.abs(dirs[i]).argmax()] < 0:
            betas[:, i] *= -1
            dirs[i] *= -1
    recon = (mean.reshape(-1) + betas @ dirs).reshape(T.shape)
    return ShapeSpace(mean, dirs.reshape(n_betas, -1, 3).transpose(1, 2, 0), betas,
                      float((sv[:n_betas] ** 2).sum() / (sv ** 2).sum()),
                      float(np.linalg.norm(recon - T, axis=-1).mean() * 1000))


def full_part_labels(rig: Rig) -> np.ndarray:
    """Stage 4: each vertex's body part (index into PART_NAMES): the part of its joints,
    weighted by the skinning weights, smoothed over the mesh."""
    joint_part = np.array([PART_NAMES.index(JOINT_PART[_joint_key(n)]) for n in JOINT_NAMES])
    return smooth_labels(rig.weights24 @ np.eye(len(PART_NAMES))[joint_part], rig.faces, iterations=6)


def remesh_level(mean, faces, parts, target: int):
    """Stage 5: a level of detail of about ``target`` vertices: one midpoint subdivision (the
    surface unchanged) gives the clothed regions enough vertices to choose from, region-aware
    decimation (torso and limbs keep their vertices), flipped triangles repaired; the split
    between regions is varied a little until no triangle is flipped. Returns (vertices, faces,
    mesh report)."""
    import trimesh
    quality = np.array([PART_QUALITY[PART_NAMES[p]] for p in parts])
    Vs, Fs, attr = trimesh.remesh.subdivide(mean, faces, vertex_attributes={"q": quality})
    reference = trimesh.Trimesh(mean, faces, process=False)
    best = None
    for attempt in range(20):
        share = 0.30 + 0.01 * ((attempt + 1) // 2) * (-1) ** attempt  # 0.30, 0.29, 0.31, 0.28, …
        kept, F = decimate_region_aware(Vs, Fs, attr["q"], target, detail_share=share)
        F, n_flips = repair_flipped_faces(Vs[kept], F, reference)
        n_before = len(kept)
        F, survivors = collapse_flipped_faces(Vs[kept], F, reference)
        kept = kept[survivors]
        rep = mesh_report(Vs[kept], F, reference)
        rep.update(repair_edge_flips=n_flips, repair_edge_collapses=n_before - len(kept), detail_share=share)
        if best is None or rep["flipped_faces"] < best[2]["flipped_faces"]:
            best = (Vs[kept], F, rep)
        if rep["flipped_faces"] == 0 and rep["degenerate_faces"] == 0 and rep["watertight"]:
            break
    return best


def held_out_plan(params: BuildParams, rng):
    """The held-out split of the shapes and the random poses the pose blend shapes are fitted
    (and judged) on, drawn once for every level: (train shapes, test shapes, poses, the shape of
    each pose)."""
    S = params.n_shapes
    n_test = int(round(params.heldout_fraction * S))
    perm = rng.permutation(S)
    n_pose_test = max(100, params.n_poses // 10)
    return perm[n_test:], perm[:n_test], random_poses(params.n_poses + n_pose_test, rng), \
        rng.integers(0, S, params.n_poses + n_pose_test)


def fit_level(name, V, F, rig: Rig, shapes: Shapes, space: ShapeSpace, parts_full, params: BuildParams, plan):
    """Stage 6: the level's arrays and its statistics. Per-vertex arrays move by barycentric
    transfer; the joint regressor is non-negative with rows summing to 1 (fitted on training
    shapes, reported on held-out ones, then refitted on all); the pose blend shapes are a ridge
    regression of Anny's own skinning of random poses against the T-pose-baked LBS. Returns
    (arrays for the .npz, statistics)."""
    tl = time.time()
    train, test, pose_all, shape_all = plan

    idx, w = barycentric_transfer(space.mean, rig.faces, V)  # each kept vertex on the original surface
    weights = _transfer(rig.weights24, idx, w)
    weights /= weights.sum(1, keepdims=True)
    shapedirs = _transfer(space.shapedirs, idx, w)
    eye = np.eye(len(PART_NAMES))
    parts = smooth_labels(eye[_transfer(eye[parts_full], idx, w).argmax(1)], F, 2)
    T_lvl = np.einsum("mk,smkc->smc", w, shapes.templates[:, idx])
    R = fit_joint_regressor(T_lvl[train], shapes.joints[train], V)
    jerr = np.linalg.norm(np.einsum("jn,snc->sjc", R, T_lvl[test]) - shapes.joints[test], axis=-1) * 1000
    R = fit_joint_regressor(T_lvl, shapes.joints, V)
    body = BodyModel(V, F, shapedirs, np.zeros((len(V), 3, 207)), R, weights, name=name, dtype=torch.float64)
    args = (body, np.einsum("mk,smkc->smc", w, shapes.apose[:, idx]), torch.as_tensor(_transfer(rig.bone_weights, idx, w)),
            shapes.tpose_transforms, torch.as_tensor(rig.bone_to_joint), T_lvl)
    X, Y = _posedirs_data(*args, pose_all[:params.n_poses], shape_all[:params.n_poses])
    Wp = fit_posedirs(X, Y, params.ridge)
    del X, Y
    Wp16 = Wp.astype(np.float16).astype(np.float64)  # stored in float16: report what ships
    perr = _skin_error_summary(_posedirs_data(*args, pose_all[params.n_poses:], shape_all[params.n_poses:], Wp=Wp16))
    share = {p: round(float((parts == i).mean()), 4) for i, p in enumerate(PART_NAMES)}
    stats = {
        "vertex_share": share,
        "clothed_region_share": round(sum(share[p] for p in CLOTHED_PARTS), 4),
        "joint_regressor_heldout_mm": {"mean": round(float(jerr.mean()), 3), "max": round(float(jerr.max()), 2),
                                       "per_joint_mean": {n: round(float(e), 2) for n, e in zip(JOINT_NAMES, jerr.mean(0))}},
        "posedirs_fit_heldout": perr,
        "build_seconds": round(time.time() - tl, 1),
    }
    arrays = {
        "v_template": V.astype(np.float32), "f": F.astype(np.uint32),
        "shapedirs": shapedirs.astype(np.float32), "posedirs": Wp16.T.reshape(len(V), 3, 207).astype(np.float16),
        "J_regressor": R.astype(np.float32), "weights": weights.astype(np.float32),
        "kintree_table": np.array([[2**32 - 1] + list(PARENTS[1:]), list(range(24))], dtype=np.int64),
        "part_labels": parts.astype(np.uint8),
    }
    return arrays, stats


def write_level(out_dir, name, arrays, stats, pca_stats, params: BuildParams, target: int) -> Path:
    """Stage 7: the SMPL-format ``.npz`` with its metadata (licence, content hash, sources,
    build parameters and statistics), written atomically."""
    import anny
    meta = {
        "name": name, "format": "SMPL-format npz (cape_lite open body)", "version": 1,
        "licence": LICENCE,
        "content_hash": body_content_hash(arrays),
        "part_names": list(PART_NAMES), "joint_names": list(JOINT_NAMES), "clothing_joints": list(CLOTHING_JOINTS),
        "sources": {"anny": anny.__version__, "numpy": np.__version__, "torch": torch.__version__,
                    "python": platform.python_version()},
        "build_params": {**asdict(params), "levels": {name: target}, "rig": "anny", "topology": "notoes",
                         "skinning_target": "anny linear blend skinning of its A-pose rest mesh", "stored": "posedirs float16"},
        "stats": {"pca": pca_stats, **stats},
    }
    return atomic_savez(Path(out_dir) / f"{name}.npz", **arrays, meta=np.array(json.dumps(meta)))


def build_open_body(out_dir="data_samples/body", params: BuildParams | None = None, log=print) -> dict:
    """Build every level of ``params.levels`` (``openbody-7k``, ``openbody-2k``) into
    ``out_dir``, stage by stage; returns the build statistics. Deterministic given the seed."""
    params = params or BuildParams()
    t0 = time.time()
    torch.manual_seed(params.seed)
    rng = np.random.default_rng(params.seed)
    log("building the open body from anny (first run ~70 s to build anny's own cache)…")
    rig = load_rig()
    shapes = tpose_shapes(rig, params)
    space = shape_space(shapes, params.n_betas)
    log(f"shape PCA: {params.n_betas} directions explain {space.explained * 100:.2f} % of the variance; "
        f"mean reconstruction {space.reconstruction_mm:.2f} mm")
    parts_full = full_part_labels(rig)
    plan = held_out_plan(params, rng)
    pca_stats = {"n_shapes": params.n_shapes, "explained_variance": round(space.explained, 5),
                 "mean_reconstruction_mm": round(space.reconstruction_mm, 3)}
    stats = {"pca": pca_stats, "levels": {}}
    out_dir = Path(out_dir)
    for name, target in params.levels.items():
        V, F, rep = remesh_level(space.mean, rig.faces, parts_full, target)
        arrays, lvl = fit_level(name, V, F, rig, shapes, space, parts_full, params, plan)
        lvl = {"mesh": rep, **lvl}
        stats["levels"][name] = lvl
        write_level(out_dir, name, arrays, lvl, pca_stats, params, target)
        log(format_level_stats(name, lvl))
    stats["seconds"] = round(time.time() - t0, 1)
    (out_dir / "ATTRIBUTION.md").write_text(
        "# The open bodies\n\n" + LICENCE + "\n\nBuilt by `python -m cape_lite build-body`; see `cape_lite/openbody_build.py`.\n")
    return stats


def format_level_stats(name, lvl) -> str:
    m = lvl["mesh"]
    lines = [f"{name}: {m['vertices']} vertices, {m['faces']} faces; watertight={m['watertight']} "
             f"edge-manifold={m['edge_manifold']} euler={m['euler_characteristic']} degenerate={m['degenerate_faces']} "
             f"flipped={m.get('flipped_faces')}",
             "  vertex share: " + ", ".join(f"{k} {v * 100:.1f}%" for k, v in lvl["vertex_share"].items()),
             f"  torso+pelvis+arms+legs: {lvl['clothed_region_share'] * 100:.1f} %",
             f"  J_regressor held-out error: mean {lvl['joint_regressor_heldout_mm']['mean']} mm, max {lvl['joint_regressor_heldout_mm']['max']} mm",
             f"  skinning vs Anny's own (held-out poses): LBS only {lvl['posedirs_fit_heldout']['lbs_only']}, "
             f"LBS + posedirs {lvl['posedirs_fit_heldout']['lbs_posedirs']}"]
    return "\n".join(lines)
