"""The real CAPE data (licence-restricted; never shipped or fetched): its raw layout read and
packed into the course's dataset format on the user's own SMPL body.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``.
"""
from __future__ import annotations

import re
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

import torch

from ..body.smpl import BodyModel, blend_transforms, rigid_transforms, skin
from ..mesh.geometry import rodrigues
from .clothing import CLOTHING_TYPES, clothing_indices
from .datasets import DatasetError, pack

__all__ = ["pack_cape_raw", "CAPE_LAYOUT", "V_CANO_CONVENTIONS", "v_cano_convention"]

#: what CAPE's ``v_cano`` holds. 'release': the clothed body with SMPL's pose correctives removed,
#: v_cano = minimal + S_clo, so that posing it with SMPL (which adds B_P(θ)) gives ``v_posed``: what
#: the official release assumes (``lib/prep_data.py``: disp = v_cano − minimal; ``demos.py``:
#: SMPL(v_template = minimal + disp, θ) adds B_P on top). 'with_pose_blend': unposed by inverting
#: the skinning only, v_cano = minimal + B_P(θ) + S_clo. 'auto': decided per sequence by which of
#: the two reproduces the frame's own ``v_posed``.
V_CANO_CONVENTIONS = ("auto", "release", "with_pose_blend")

CAPE_LAYOUT = ("<root>/sequences/<subject>/<cloth>_<seq>/*.npz (keys pose (72,), v_cano (N, 3), v_posed, transl) "
                "and <root>/minimal_body_shape/<subject>/<subject>_minimal.npy (N, 3)")


def _frame_number(p: Path):
    m = re.search(r"(\d+)$", p.stem)
    return int(m.group(1)) if m else None


def _read_frame(p: Path, N: int, body_name: str):
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in ("pose", "v_cano") if k not in z.files]
            if missing:
                raise DatasetError(f"{p} lacks the keys {missing} (a CAPE frame has pose (72,), v_cano (N, 3), "
                                   f"v_posed, transl; found {z.files})")
            pose, v = np.asarray(z["pose"], dtype=np.float64), np.asarray(z["v_cano"], dtype=np.float64)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as e:
        raise DatasetError(f"{p} is not a readable CAPE frame .npz (truncated or corrupt?): {e}") from e
    if pose.size != 72:
        raise DatasetError(f"{p}: pose must have 72 numbers (24 axis-angle joints), got shape {pose.shape}")
    if v.ndim != 2 or v.shape[1] != 3:
        raise DatasetError(f"{p}: v_cano must have shape (N, 3), got {v.shape}")
    _check_vertex_count(v.shape[0], N, body_name, p)
    return pose.reshape(72), v


def _pose_cano(body: BodyModel, cano: np.ndarray, pose: np.ndarray, minimal: np.ndarray) -> np.ndarray:
    """SMPL's skinning of canonical vertices (N, 3) on the subject's own joints (the regressor
    applied to its minimal body), float64."""
    f64 = torch.float64
    J = body.J_regressor.detach().to("cpu", f64) @ torch.as_tensor(minimal, dtype=f64)
    _, A = rigid_transforms(rodrigues(torch.as_tensor(pose, dtype=f64).reshape(1, -1, 3)), J[None], body.parents)
    T = blend_transforms(body.weights.detach().to("cpu", f64), A)
    return skin(torch.as_tensor(cano, dtype=f64)[None], T)[0].numpy()


def v_cano_convention(body: BodyModel, frame_file, minimal: np.ndarray, tol: float = 1e-2):
    """Which :data:`V_CANO_CONVENTIONS` entry a CAPE frame follows: pose ``v_cano`` both ways
    (SMPL adding B_P(θ), or not) on the subject's joints, add ``transl`` and compare with the
    frame's ``v_posed``. Returns ('release' | 'with_pose_blend', the two largest per-vertex
    errors in m), or (None, errors) when neither is within ``tol`` and half the other's error
    (where the joints were regressed from differ by millimetres; a pose without correctives
    cannot tell) or the frame has no ``v_posed``."""
    with np.load(frame_file, allow_pickle=False) as z:
        if not {"pose", "v_cano", "v_posed"} <= set(z.files):
            return None, {}
        pose, v = np.asarray(z["pose"], np.float64).reshape(72), np.asarray(z["v_cano"], np.float64)
        posed = np.asarray(z["v_posed"], np.float64)
        transl = np.asarray(z["transl"], np.float64).reshape(3) if "transl" in z.files else np.zeros(3)
    bp = body.pose_blend_shapes(pose[None]).numpy()[0]
    errs = {"release": float(np.linalg.norm(_pose_cano(body, v + bp, pose, minimal) + transl - posed, axis=1).max()),
            "with_pose_blend": float(np.linalg.norm(_pose_cano(body, v, pose, minimal) + transl - posed, axis=1).max())}
    best, other = sorted(errs, key=errs.get)
    return (best if errs[best] <= tol and errs[best] <= 0.5 * errs[other] else None), errs


def _check_vertex_count(n, N, body_name, where):
    if n != N:
        raise DatasetError(f"{where}: CAPE data has {n} vertices per mesh but body '{body_name}' has {N}: "
                           "CAPE lives on SMPL's topology (6890 vertices): load your SMPL model "
                           "(cape_lite.load_body('…/SMPL_NEUTRAL.pkl')) to pack it")


def pack_cape_raw(root, out_path, body: BodyModel, subjects=None, outfits=None, every_nth: int = 1,
                  meta: dict | None = None, progress: bool = True, v_cano: str = "auto") -> Path:
    """Pack the real CAPE data (licence-restricted; never shipped) into one dataset file.
    Taught in notebook 02.

    Reads CAPE's raw layout ``root/sequences/<subject>/<cloth>_<seq>/*.npz`` (per frame:
    ``pose`` (72,), ``v_cano`` (N, 3) the clothed registration in the canonical pose,
    ``v_posed``, ``transl``; only the first two are used) and
    ``root/minimal_body_shape/<subject>/<subject>_minimal.npy`` (N, 3), the subject's
    minimally clothed body in the zero pose. ``<cloth>`` (``shortlong_hips`` → 'shortlong',
    motion 'hips') must be one of :data:`CLOTHING_TYPES`. ``subjects`` / ``outfits`` restrict what is
    read; ``every_nth`` keeps every n-th frame of each sequence. N must equal
    ``body.num_vertices`` (6890 for CAPE: load your SMPL model); nothing else about the
    topology is assumed.

    The displacement is CAPE's S_clo (Eq. 3: T_clo = T̄ + B_S(β) + B_P(θ) + S_clo), with the
    subject's own minimal template in place of T̄ + B_S(β). What ``v_cano`` holds decides the
    formula (``v_cano``, see :data:`V_CANO_CONVENTIONS`)::

        'release':          D = v_cano − minimal                  (the official release)
        'with_pose_blend':  D = v_cano − minimal − B_P(θ),  B_P(θ) = pose_features(R(θ)) @ posedirs

    'auto' (the default) poses the first frame of every sequence both ways and keeps the
    convention that reproduces its ``v_posed`` (to 1 mm); frames without a usable ``v_posed``
    fall back to 'with_pose_blend' with a warning (pass the convention explicitly to silence
    it). The convention used is recorded per sequence in ``meta['generator']['v_cano']``.
    The minimal template is used rather than fitted betas because CAPE provides no betas and
    a 10-D fit would leave millimetres of body-shape residual inside D.

    So betas are stored as zeros (M, min(10, body.num_betas)), and the templates travel with
    the data: ``templates`` (S, N, 3) once per subject and ``subject`` (M,) per frame (not a
    per-frame copy, which would double the file); the clothed canonical mesh is
    ``templates[subject] + body.pose_blend_shapes(pose) + disp``. Sequence names
    ('<subject>/<folder>') and subject names are in ``meta['generator']``.
    Returns the path written.
    """
    root = Path(root)
    seq_root, min_root = root / "sequences", root / "minimal_body_shape"
    if not seq_root.is_dir() or not min_root.is_dir():
        raise DatasetError(f"{root} is not a CAPE folder: expected {CAPE_LAYOUT}")
    if v_cano not in V_CANO_CONVENTIONS:
        raise DatasetError(f"v_cano must be one of {V_CANO_CONVENTIONS}, got {v_cano!r}")
    if not isinstance(every_nth, int) or every_nth < 1:
        raise DatasetError(f"every_nth must be an integer ≥ 1, got {every_nth!r}")
    available = sorted(p.name for p in seq_root.iterdir() if p.is_dir())
    if subjects is None:
        subjects = available
    else:
        subjects = [str(s) for s in ([subjects] if isinstance(subjects, (str, int)) else subjects)]
        unknown = [s for s in subjects if s not in available]
        if unknown:
            raise DatasetError(f"subjects {unknown} are not in {seq_root}: it has {available}")
    keep = set(CLOTHING_TYPES) if outfits is None else {CLOTHING_TYPES[i] for i in clothing_indices(
        [outfits] if isinstance(outfits, str) else list(outfits))}
    if not subjects:
        raise DatasetError(f"{seq_root} holds no subject folders: expected {CAPE_LAYOUT}")
    N = body.num_vertices

    # the sequence folders, checked before anything is read
    jobs = []
    for si, subj in enumerate(subjects):
        for folder in sorted(p for p in (seq_root / subj).iterdir() if p.is_dir()):
            cloth, _, motion = folder.name.partition("_")
            if cloth not in CLOTHING_TYPES or not motion:
                raise DatasetError(f"{folder}: a CAPE sequence folder is named <cloth>_<seq> with <cloth> one of "
                                   f"{list(CLOTHING_TYPES)} (e.g. shortlong_hips), got {folder.name!r}")
            if cloth in keep:
                jobs.append((si, subj, folder, cloth, motion))
    if not jobs:
        raise DatasetError(f"no sequences of outfits {sorted(keep)} for subjects {subjects} under {seq_root}")

    templates = []
    for subj in subjects:
        p = min_root / subj / f"{subj}_minimal.npy"
        if not p.exists():
            raise DatasetError(f"missing the minimal body of subject {subj}: expected {p}")
        try:
            t = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DatasetError(f"{p} is not a readable .npy (truncated or corrupt?): {e}") from e
        if t.ndim != 2 or t.shape[1] != 3:
            raise DatasetError(f"{p} must hold the minimal body's vertices (N, 3), got {t.shape}")
        _check_vertex_count(t.shape[0], N, body.name, p)
        templates.append(t.astype(np.float64))

    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    it = tqdm(jobs, desc="CAPE sequences", disable=not progress) if tqdm else jobs
    parts = {k: [] for k in ("disp", "pose", "outfit", "seq_id", "motion", "frame", "subject")}
    seq_names, conventions, undecided = [], [], []
    for sid, (si, subj, folder, cloth, motion) in enumerate(it):
        files = sorted(folder.glob("*.npz"))
        if not files:
            raise DatasetError(f"{folder} holds no frame files (*.npz): expected {CAPE_LAYOUT}")
        nums = [_frame_number(f) for f in files]
        if None in nums or len(set(nums)) != len(nums):
            nums = list(range(len(files)))
        order = np.argsort(nums, kind="stable")[::every_nth]
        poses, verts = zip(*(_read_frame(files[i], N, body.name) for i in order))
        poses, verts = np.stack(poses), np.stack(verts)
        if not (np.isfinite(poses).all() and np.isfinite(verts).all()):
            raise DatasetError(f"{folder}: pose or v_cano contain NaN or infinite values")
        conv = v_cano
        if conv == "auto":
            conv, _ = v_cano_convention(body, files[order[0]], templates[si])
            if conv is None:
                conv = "with_pose_blend"
                undecided.append(f"{subj}/{folder.name}")
        D = verts - templates[si][None]
        if conv == "with_pose_blend":
            D = D - body.pose_blend_shapes(poses).numpy()
        conventions.append(conv)
        T = len(order)
        parts["disp"].append(D.astype(np.float32))
        parts["pose"].append(poses)
        parts["outfit"] += [CLOTHING_TYPES.index(cloth)] * T
        parts["seq_id"] += [sid] * T
        parts["motion"] += [motion] * T
        parts["frame"] += [nums[i] for i in order]
        parts["subject"] += [si] * T
        seq_names.append(f"{subj}/{folder.name}")
    if undecided:
        warnings.warn(f"{len(undecided)} sequence(s) (e.g. {undecided[0]}) have no v_posed that either v_cano "
                      "convention reproduces: packed as 'with_pose_blend' (D = v_cano − minimal − B_P); pass "
                      "v_cano='release' or 'with_pose_blend' to choose")
    M = len(parts["seq_id"])
    generator = {"source": "CAPE raw data", "root": str(root), "subjects": list(subjects),
                 "sequences": seq_names, "every_nth": every_nth, "v_cano": conventions,
                 "disp": {"release": "v_cano - minimal", "with_pose_blend": "v_cano - minimal - pose_blend(pose)"},
                 "betas": "zeros: the subject templates replace T + B_S"}
    generator.update(meta or {})
    return pack(out_path, disp=np.concatenate(parts["disp"]), pose=np.concatenate(parts["pose"]),
                betas=np.zeros((M, min(10, body.num_betas)), dtype=np.float32), outfit=np.asarray(parts["outfit"]),
                seq_id=np.asarray(parts["seq_id"]), motion=np.asarray(parts["motion"]),
                frame=np.asarray(parts["frame"]), subject=np.asarray(parts["subject"]),
                # CAPE's outfit: one subject in one clothing type (each subject wears its own garments)
                outfit_id=np.asarray(parts["subject"]) * len(CLOTHING_TYPES) + np.asarray(parts["outfit"]),
                templates=np.stack(templates), body=body, meta=generator)
