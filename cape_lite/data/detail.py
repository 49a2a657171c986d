"""Metrics that see detail — what the paper claims its discriminator, edge loss and residual
blocks keep — next to the mean per-vertex error, which rewards smooth averages.

A displacement field on the mesh splits into graph frequencies: the eigenvectors of the
normalised graph Laplacian L = I − D^−½ W D^−½ (eigenvalues λ in [0, 2]); small λ are smooth
modes (looseness, length), large λ vary from vertex to vertex (folds, creases).
``notebooks/02_clothing_as_displacements.ipynb`` measures the data with it
(:func:`detail_measures`, one function per measure below it); chapter 05 measures the models.

* :class:`SpectralBasis` — the eigenbasis of a mesh (dense ``eigh``: ~1–2 s at 2k vertices,
  cached per mesh), the projection of fields onto it, and the split at a cut-off λ;
* :func:`highpass_share` — the share of a set of fields' variation (per-vertex mean removed)
  above the cut-off;
* :func:`band_errors` — a reconstruction's error in the low and the high band, in mm;
* :func:`normal_error_deg` — the angle between the clothed surfaces' vertex normals, which a
  fold changes even where positions barely do;
* :func:`history_ratio`, :func:`pose_explained_share` — whether the clothing is a function of the
  outfit and the pose (what CAPE conditions on) or of the sequence that led to the frame.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..body.smpl import CLOTHING_JOINTS, PART_NAMES, load_body_cached
from ..mesh.geometry import vertex_normals
from ..mesh.topology import mesh_key, topology
from .datasets import DatasetError
from .splits import heldout_frames, split

__all__ = ["HIGHPASS_CUTOFF", "SpectralBasis", "spectral_basis", "highpass_share", "band_errors", "normal_error_deg",
           "pca_heldout_explained", "pose_share", "pose_blind_error_mm", "pose_distance", "history_ratio",
           "pose_explained_share", "pose_range_deg", "garment_boundary",
           "garment_interior", "fold_amplitude_mm", "interior_outliers", "detail_measures", "DETAIL_TARGETS",
           "format_detail_measures"]

#: λ above which a mode counts as detail (normalised Laplacian, spectrum in [0, 2]): at the
#: course's ~3.5 cm torso edges modes above 0.2 have wavelengths of a few edges (≲ 15 cm).
HIGHPASS_CUTOFF = 0.2


class SpectralBasis:
    """The orthonormal eigenbasis U (N, N) and eigenvalues λ (N,) of a mesh's normalised graph
    Laplacian; :meth:`split` separates fields (..., N, C) into their low and high bands."""

    def __init__(self, faces, num_vertices: int | None = None):
        t = topology(faces, num_vertices)
        W = t.adjacency.toarray()
        d = W.sum(1)
        if (d == 0).any():
            raise ValueError(f"{int((d == 0).sum())} isolated vertices: the normalised Laplacian needs every vertex on an edge")
        s = 1 / np.sqrt(d)
        L = np.eye(len(W)) - s[:, None] * W * s[None, :]
        self.eigenvalues, self.eigenvectors = np.linalg.eigh(L)
        self.num_vertices = len(W)

    def _fields(self, x) -> np.ndarray:
        a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
        if a.ndim < 2 or a.shape[-2] != self.num_vertices:
            raise ValueError(f"fields must have shape (..., {self.num_vertices}, C), got {a.shape}")
        return a

    def coefficients(self, x) -> np.ndarray:
        """Spectral coefficients Uᵀx of fields (..., N, C)."""
        return np.matmul(self.eigenvectors.T, self._fields(x))  # BLAS, broadcast over the leading axes

    def split(self, x, cutoff: float = HIGHPASS_CUTOFF):
        """(low, high) bands of fields (..., N, C): x = low + high, high holding the modes λ > cutoff."""
        a = self._fields(x)
        hi = self.eigenvalues > cutoff
        U = self.eigenvectors[:, hi]
        high = np.matmul(U, np.matmul(U.T, a))  # BLAS (einsum's loops are ~5× slower here)
        return a - high, high


_BASES: dict = {}
_MAX_BASES = 4  # each holds a dense N × N float64 basis: 32 MB at 2k vertices, 380 MB at 7k


def spectral_basis(faces, num_vertices: int | None = None) -> SpectralBasis:
    """:class:`SpectralBasis` of a mesh, computed once per distinct face array in this process
    (keyed by the faces' content, so another mesh can never get this one's basis)."""
    key = mesh_key(faces, num_vertices)
    if key not in _BASES:
        while len(_BASES) >= _MAX_BASES:
            _BASES.pop(next(iter(_BASES)))
        _BASES[key] = SpectralBasis(faces, num_vertices)
    return _BASES[key]


def highpass_share(fields, faces, cutoff: float = HIGHPASS_CUTOFF, mask=None) -> float:
    """The share of the variation of fields (M, N, C) across the M samples — each vertex's mean
    over the samples removed — that lies in modes above ``cutoff``; with ``mask`` (N,) bool only
    those vertices' energy is counted. In [0, 1]."""
    a = np.asarray(fields.detach().cpu() if isinstance(fields, torch.Tensor) else fields, dtype=np.float64)
    if a.ndim != 3 or len(a) < 2:
        raise ValueError(f"highpass_share needs (M ≥ 2, N, C) fields, got {a.shape}")
    a = a - a.mean(0, keepdims=True)
    _, high = spectral_basis(faces, a.shape[1]).split(a, cutoff)
    m = slice(None) if mask is None else np.asarray(mask, bool)
    total = float((a[:, m] ** 2).sum())
    return float((high[:, m] ** 2).sum() / total) if total > 0 else 0.0


def band_errors(pred, target, faces, mask=None, cutoff: float = HIGHPASS_CUTOFF, per_frame: bool = False) -> dict:
    """Per-vertex Euclidean error of pred against target (M, N, 3), in mm, in the low and high
    bands of the graph spectrum and in all: {'low_mm', 'high_mm', 'all_mm'} means over the
    masked vertices (``per_frame``: each frame's mean, (M,) arrays). A smoothing model has a low
    'low_mm' and a high 'high_mm'."""
    e = np.asarray(pred.detach().cpu() if isinstance(pred, torch.Tensor) else pred, np.float64) - \
        np.asarray(target.detach().cpu() if isinstance(target, torch.Tensor) else target, np.float64)
    if e.ndim != 3 or e.shape[-1] != 3:
        raise ValueError(f"pred and target must be (M, N, 3) and equal in shape, got {e.shape}")
    low, high = spectral_basis(faces, e.shape[1]).split(e, cutoff)
    m = slice(None) if mask is None else np.asarray(mask, bool)
    if per_frame:
        mm = lambda x: np.linalg.norm(x[:, m], axis=-1).mean(1) * 1000  # noqa: E731
    else:
        mm = lambda x: float(np.linalg.norm(x[:, m], axis=-1).mean() * 1000)  # noqa: E731
    return {"low_mm": mm(low), "high_mm": mm(high), "all_mm": mm(e)}


def normal_error_deg(pred_vertices, true_vertices, faces, mask=None, per_frame: bool = False):
    """Mean angle (degrees) between the vertex normals of two meshes on one topology, (M, N, 3)
    each (e.g. clothed canonical meshes T + D), over the masked vertices (``per_frame``: each
    frame's mean, an (M,) array)."""
    p = torch.as_tensor(np.asarray(pred_vertices, np.float64)) if not isinstance(pred_vertices, torch.Tensor) else pred_vertices.double()
    t = torch.as_tensor(np.asarray(true_vertices, np.float64)) if not isinstance(true_vertices, torch.Tensor) else true_vertices.double()
    if p.shape != t.shape or p.ndim != 3:
        raise ValueError(f"meshes must be (M, N, 3) and equal in shape, got {tuple(p.shape)} and {tuple(t.shape)}")
    f = torch.as_tensor(np.asarray(faces.cpu() if isinstance(faces, torch.Tensor) else faces), dtype=torch.long)
    cos = (vertex_normals(p, f) * vertex_normals(t, f)).sum(-1).clamp(-1, 1)
    ang = torch.rad2deg(torch.arccos(cos)).numpy()
    m = slice(None) if mask is None else np.asarray(mask, bool)
    return ang[:, m].mean(1) if per_frame else float(ang[:, m].mean())


# --------------------------------------------------------------------------------------
# the data's detail measures (notebook 02): is there anything in it a linear basis cannot hold?
# one function per measure; detail_measures() runs them all on a packed dataset
# --------------------------------------------------------------------------------------
def pca_heldout_explained(disp, train, heldout, n_components: int = 18, seed: int = 0) -> float | None:
    """Share of the variance of the held-out frames ``disp[heldout]`` (M, N, 3) that a PCA of
    ``n_components`` fitted on ``disp[train]`` explains — CAPE's PCA baseline (scikit-learn's
    randomised SVD). Low means detail a linear basis cannot hold; None without enough frames."""
    if len(heldout) == 0 or len(train) <= n_components:
        return None
    D = np.asarray(disp, np.float64)
    X = D[train].reshape(len(train), -1)
    mu = X.mean(0)
    from sklearn.utils.extmath import randomized_svd   # here: scikit-learn's import costs every process a second
    _, _, B = randomized_svd(X - mu, n_components, n_oversamples=16, n_iter=4, random_state=seed)
    Y = D[heldout].reshape(len(heldout), -1) - mu
    R = Y - (Y @ B.T) @ B
    return float(1 - (R ** 2).sum() / (Y ** 2).sum())


def pose_share(disp, sequences: dict) -> float:
    """The within-sequence share of the variance of D — one garment on one shape, so what pose
    (and the sequence's history) moves: Σ|D − D̄_seq|² / Σ|D − D̄|²."""
    D = np.asarray(disp, np.float64)
    total = ((D - D.mean(0)) ** 2).sum()
    within = sum(((D[i] - D[i].mean(0)) ** 2).sum() for i in sequences.values())
    return float(within / max(total, 1e-30))


def pose_blind_error_mm(disp, sequences: dict) -> float:
    """Mean per-vertex error (mm) of predicting every frame by its sequence's first frame (frames
    after the first, all vertices): what a model that ignores pose scores."""
    D = np.asarray(disp, np.float64)
    err, n = 0.0, 0
    for i in sequences.values():
        if len(i) > 1:
            err += np.linalg.norm(D[i[1:]] - D[i[:1]], axis=-1).sum()
            n += (len(i) - 1) * D.shape[1]
    return float(1000 * err / max(n, 1))


def pose_distance(pose_a, pose_b, chunk: int = 2048) -> np.ndarray:
    """(Ma, Mb): the mean over the 23 body joints (global orientation left out) of the Frobenius
    distance ‖R_a − R_b‖ between the joints' rotation matrices, for SMPL poses (Ma, 72), (Mb, 72).
    One joint turned by θ contributes 2√2 sin(θ/2) ≈ 1.41 θ, so 0.05 is about 2° on every joint.
    Uses ‖R_a − R_b‖² = 6 − 2 tr(R_aᵀ R_b), one matrix product per joint."""
    def mats(p):
        p = np.asarray(p, np.float64)
        if p.ndim != 2 or p.shape[1] != 72:
            raise ValueError(f"pose_distance: expected SMPL poses (M, 72), got {p.shape}")
        return Rotation.from_rotvec(p.reshape(-1, 3)).as_matrix().reshape(len(p), 24, 9)[:, 1:]
    A, B = mats(pose_a), mats(pose_b)
    out = np.empty((len(A), len(B)))
    for s in range(0, len(A), chunk):
        a = A[s:s + chunk]
        acc = np.zeros((len(a), len(B)))
        for j in range(A.shape[1]):
            acc += np.sqrt(np.clip(6.0 - 2.0 * (a[:, j] @ B[:, j].T), 0.0, None))
        out[s:s + chunk] = acc / A.shape[1]
    return out


def history_ratio(disp, pose, outfit, seq_id, pose_tol: float = 0.05, mask=None,
                  max_pairs: int = 20000, seed: int = 0) -> dict:
    """Does a frame's clothing depend on its pose or on its sequence's history? Over pairs of
    frames of the same outfit at nearly the same pose (:func:`pose_distance` < ``pose_tol``), the
    mean per-vertex |D_i − D_j| (mm, over ``mask`` (N,) where given) for pairs from different
    sequences against pairs from the same sequence; ``ratio`` = across / within. Clothing that is a
    function of outfit, body and pose scores ≈ 1; a drape that carries its history scores more.
    ``outfit`` (M,) groups the frames of one garment on one body (several sequences each); at most
    ``max_pairs`` pairs of each kind (drawn with ``seed``) are measured. ``ratio`` is None where
    either kind has no pair (e.g. every garment seen in one sequence only)."""
    D = np.asarray(disp, np.float64)
    outfit, seq_id = np.asarray(outfit), np.asarray(seq_id)
    if not (len(D) == len(pose) == len(outfit) == len(seq_id)):
        raise ValueError(f"history_ratio: disp, pose, outfit and seq_id must have one row per frame, got "
                         f"{len(D)}, {len(pose)}, {len(outfit)}, {len(seq_id)}")
    sel = slice(None) if mask is None else np.asarray(mask, bool)
    pairs = {"within": [], "across": []}
    for o in np.unique(outfit):
        idx = np.flatnonzero(outfit == o)
        if len(idx) < 2:
            continue
        i, j = np.nonzero(np.triu(pose_distance(pose[idx], pose[idx]) < pose_tol, k=1))
        same = seq_id[idx[i]] == seq_id[idx[j]]
        pairs["within"].append(np.stack([idx[i[same]], idx[j[same]]], 1))
        pairs["across"].append(np.stack([idx[i[~same]], idx[j[~same]]], 1))
    rng = np.random.default_rng(seed)
    out = {}
    for kind, ps in pairs.items():
        P = np.concatenate(ps) if ps else np.zeros((0, 2), np.int64)
        out[f"pairs_{kind}"] = int(len(P))
        if len(P) > max_pairs:
            P = P[rng.choice(len(P), max_pairs, replace=False)]
        # in chunks of pairs: 20 000 pairs of 7k-vertex frames would be gigabytes at once
        total = sum(float(np.linalg.norm(D[P[c:c + 500, 0]][:, sel] - D[P[c:c + 500, 1]][:, sel], axis=-1).mean(-1).sum())
                    for c in range(0, len(P), 500))
        out[f"{kind}_mm"] = 1000 * total / len(P) if len(P) else None
    w, a = out["within_mm"], out["across_mm"]
    out["ratio"] = None if w is None or a is None else float(a / max(w, 1e-12))
    return out


def pose_explained_share(disp, pose, outfit, train, heldout, k: int = 5) -> float | None:
    """How much of an outfit's variation its pose explains: per outfit, each held-out frame is
    predicted by the mean D of the ``k`` training frames of the same outfit nearest in pose
    (:func:`pose_distance`); the share is 1 − Σ|D − D̂|² / Σ|D − D̄|², D̄ the outfit's training mean,
    summed over the outfits that have both training and held-out frames (``train``/``heldout``:
    frame indices). 1: pose determines the clothing; 0: no better than the outfit's mean. None
    where no outfit has both."""
    D = np.asarray(disp, np.float64)
    outfit = np.asarray(outfit)
    train, heldout = np.asarray(train, np.int64), np.asarray(heldout, np.int64)
    num = den = 0.0
    for o in np.unique(outfit[heldout]):
        tr, te = train[outfit[train] == o], heldout[outfit[heldout] == o]
        if len(tr) == 0:
            continue
        near = np.argsort(pose_distance(pose[te], pose[tr]), axis=1)[:, :min(k, len(tr))]
        pred = D[tr][near].mean(1)
        num += ((D[te] - pred) ** 2).sum()
        den += ((D[te] - D[tr].mean(0)) ** 2).sum()
    return None if den == 0 else float(1 - num / den)


def pose_range_deg(pose, sequences: dict, joints=CLOTHING_JOINTS) -> dict:
    """Per sequence, the largest rotation of any of ``joints`` away from the sequence's first
    frame (degrees); {'median', 'p10', 'p90'} over the sequences."""
    ranges = []
    for i in sequences.values():
        P = np.asarray(pose[i], np.float64).reshape(len(i), 24, 3)[:, list(joints)]
        R0 = Rotation.from_rotvec(np.repeat(P[:1], len(i), 0).reshape(-1, 3))
        ranges.append(np.degrees((R0.inv() * Rotation.from_rotvec(P.reshape(-1, 3))).magnitude().max()))
    r = np.asarray(ranges)
    return {"median": float(np.median(r)), "p10": float(np.percentile(r, 10)), "p90": float(np.percentile(r, 90))}


def garment_boundary(covered, adjacency) -> np.ndarray:
    """(F, N) bool: vertices on a frame's garment boundary — a ring holding both covered and bare
    vertices, or a vertex unlike all of its neighbours."""
    cov = np.asarray(covered, np.float64)
    deg = np.asarray(adjacency.sum(1)).ravel()
    frac = (cov @ adjacency.T) / np.maximum(deg, 1)       # covered share of each vertex's neighbours
    return ((frac > 0) & (frac < 1)) | ((cov > 0.5) & (frac == 0)) | ((cov < 0.5) & (frac == 1))


def garment_interior(covered, adjacency, rings: int = 2) -> np.ndarray:
    """(F, N) bool: covered vertices whose ``rings``-ring neighbourhood is all covered."""
    cov = np.asarray(covered, np.float64)
    reach = adjacency
    for _ in range(rings - 1):
        reach = reach @ adjacency + reach
    R = (reach > 0).astype(np.float64)
    return (cov > 0.5) & ((cov @ R.T) >= np.asarray(R.sum(1)).ravel() - 0.5)


def fold_amplitude_mm(normal_offset, faces, part_labels, interior=None, cutoff: float = HIGHPASS_CUTOFF,
                      min_vertices: int = 50) -> dict:
    """Per body part, the 95th percentile (mm) of the high-passed normal offset of each frame
    (F, N) over the part's garment-interior vertices: the folds' half peak-to-trough. Parts with
    ``min_vertices`` or fewer are left out."""
    o = np.asarray(normal_offset, np.float64)
    folds = np.abs(spectral_basis(faces, o.shape[1]).split(o[..., None], cutoff)[1][..., 0])
    amp = {}
    if part_labels is None:
        return amp
    for k, name in enumerate(PART_NAMES):
        m = (np.asarray(part_labels) == k)[None] & (interior if interior is not None else True)
        if m.sum() > min_vertices:
            amp[name] = float(1000 * np.percentile(folds[np.broadcast_to(m, folds.shape)], 95))
    return amp


def interior_outliers(disp, adjacency, covered=None, threshold: float = 0.02, chunk: int = 256) -> int:
    """Garment-interior vertices (every frame's) farther than ``threshold`` (m) from the mean of
    their ring neighbours' D: spikes a smooth drape does not make. A hem's step from cloth to skin
    is not counted (only vertices whose whole ring is covered, when ``covered`` is given)."""
    D = np.asarray(disp, np.float64)
    M, N = D.shape[:2]
    deg = np.asarray(adjacency.sum(1)).ravel()
    rows = adjacency.multiply(1 / np.maximum(deg, 1)[:, None]).tocsr()
    count = 0
    for s in range(0, M, chunk):
        Dm = D[s:s + chunk]
        F = len(Dm)
        ring_mean = (rows @ Dm.transpose(1, 0, 2).reshape(N, F * 3)).reshape(N, F, 3).transpose(1, 0, 2)
        far = np.linalg.norm(Dm - ring_mean, axis=-1) > threshold
        if covered is not None:
            c = np.asarray(covered[s:s + chunk], np.float64)
            far &= (c @ adjacency.T >= deg - 0.5) & (c > 0.5)
        count += int(far.sum())
    return count


def detail_measures(data, body=None, n_components: int = 18, cutoff: float = HIGHPASS_CUTOFF,
                    max_frames: int = 2048, seed: int = 0, clip: float = 0.08) -> dict:
    """Every detail measure of a packed dataset (:class:`~cape_lite.data.datasets.ClothingData`),
    taught in notebook 02:

    - ``pca18_heldout_explained`` (:func:`pca_heldout_explained`) on the held-out sequences (test +
      unseen pose of :func:`cape_lite.data.splits.split`);
    - ``pose_share`` (:func:`pose_share`) and ``pose_blind_error_mm`` (:func:`pose_blind_error_mm`);
    - ``pose_range_deg`` (:func:`pose_range_deg`) over the clothing joints;
    - ``history`` (:func:`history_ratio`, per garment: ``data.outfit_id``, else each sequence is
      its own garment) and ``pose_explained_share`` (:func:`pose_explained_share`: each garment's
      training sequences predicting its held-out ones, the 'test' split);
    - ``highpass_share`` (:func:`highpass_share`) of the normal offset ⟨D, n⟩ on the template,
      ``highpass_near_boundary``: the part of that high-pass energy on the frames' garment
      boundaries (:func:`garment_boundary`), and ``boundary_vertex_fraction``;
    - ``fold_amplitude_mm`` (:func:`fold_amplitude_mm`) over the two-ring garment interior;
    - ``spikes``: stored vertices whose |D| sits at the generator's clip (``clip``, m), interior
      outliers (:func:`interior_outliers`), and what the generator reported clipping.

    At most ``max_frames`` frames (whole sequences, drawn with ``seed``) enter the Laplacian and
    amplitude measures."""
    if body is None:
        meta_body = data.meta.get("body")
        body = load_body_cached(meta_body.get("name", "openbody-2k") if isinstance(meta_body, dict) else "openbody-2k")
    if body.num_vertices != data.num_vertices:
        raise DatasetError(f"detail_measures: the body has {body.num_vertices} vertices, the data {data.num_vertices}")
    D = data.disp.astype(np.float64)
    seqs = data.sequences()
    out = {"frames": int(len(D)), "sequences": len(seqs)}
    try:
        s = split(data)
        train, heldout = s["train"], heldout_frames(s)
        test = s["test"]
    except DatasetError:  # too few sequences to hold any out
        train, heldout, test = np.arange(len(D)), np.arange(0), np.arange(0)
    garment = data.outfit_id if data.outfit_id is not None else data.seq_id
    h = history_ratio(D, data.pose, garment, data.seq_id)
    out["history"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in h.items()}
    pe = pose_explained_share(D, data.pose, garment, train, test)
    out["pose_explained_share"] = None if pe is None else round(pe, 4)
    pca = pca_heldout_explained(D, train, heldout, n_components, seed)
    out["pca18_heldout_explained"] = None if pca is None else round(pca, 4)
    out["pose_share"] = round(pose_share(D, seqs), 4)
    out["pose_blind_error_mm"] = round(pose_blind_error_mm(D, seqs), 3)
    out["pose_range_deg"] = {k: round(v, 1) for k, v in pose_range_deg(data.pose, seqs).items()}
    # the spectral measures on a seeded subset of whole sequences
    ids = list(seqs)
    np.random.default_rng(seed).shuffle(ids)
    take, n = [], 0
    for k in ids:
        if n >= max_frames:
            break
        take.append(seqs[k])
        n += len(seqs[k])
    take = np.sort(np.concatenate(take))
    with torch.no_grad():
        normals = vertex_normals(body.v_template[None].double(), body.faces)[0].cpu().numpy()
    o = (D[take] * normals).sum(-1)                       # (F, N) normal offset
    out["highpass_share"] = round(highpass_share(o[..., None], body.faces, cutoff), 4)
    W = body.topology.adjacency
    interior = None
    if data.covered is not None:
        cov = data.covered[take]
        var = o - o.mean(0)
        high = spectral_basis(body.faces, body.num_vertices).split(var[..., None], cutoff)[1][..., 0]
        boundary = garment_boundary(cov, W)
        out["highpass_near_boundary"] = round(float((high ** 2 * boundary).sum() / max(float((high ** 2).sum()), 1e-30)), 4)
        out["boundary_vertex_fraction"] = round(float(boundary.mean()), 4)
        interior = garment_interior(cov, W, rings=2)
    else:
        out["highpass_near_boundary"] = None
    out["fold_amplitude_mm"] = {k: round(v, 2) for k, v in
                                fold_amplitude_mm(o, body.faces, body.part_labels, interior, cutoff).items()}
    gen = data.meta.get("generator") if isinstance(data.meta.get("generator"), dict) else {}
    out["spikes"] = {"clipped": int((np.linalg.norm(D, axis=-1) > clip - 1e-5).sum()),
                     "interior_outliers_2cm": interior_outliers(D, W, data.covered),
                     "clipped_in_generation": (gen.get("quality") or {}).get("clipped_spikes")}
    return out


#: what a dataset must reach to hold detail worth modelling (the course's data requirements)
#: (the pose-blind error is reported without a target: where a drape carries its history, a
#: sequence's first frame is also unsettled and the error counts that too; whether the clothing
#: follows the pose is what the pose-explained share and the history ratio ask)
DETAIL_TARGETS = {"pca18_heldout_explained": ("≤", 0.85), "pose_share": ("≥", 0.10), "highpass_share": ("≥", 0.20),
                  "highpass_near_boundary": ("<", 1 / 3),
                  # clothing as a function of outfit, body and pose (CAPE's premise)
                  "history_ratio": ("≤", 1.3), "pose_explained_share": ("≥", 0.60)}


def format_detail_measures(m: dict) -> str:
    """The detail measures as a short table, each against its target in :data:`DETAIL_TARGETS` (✓/✗)."""
    lines = [f"{'measure':34s} {'value':>10s}  target"]
    for k, (op, t) in DETAIL_TARGETS.items():
        v = (m.get("history") or {}).get("ratio") if k == "history_ratio" else m.get(k)
        v = round(v, 3) if isinstance(v, float) else v
        ok = v is not None and {"≤": v <= t, "≥": v >= t, "<": v < t}[op]
        lines.append(f"{k:34s} {v if v is not None else '—':>10}  {op} {t:.3g} {'✓' if ok else '✗'}")
    lines.append(f"{'pose_blind_error_mm':34s} {m['pose_blind_error_mm']:>10}  (no target)")
    sp = m["spikes"]
    lines.append(f"{'clipped spikes (stored)':34s} {sp['clipped']:>10}  = 0 {'✓' if sp['clipped'] == 0 else '✗'}")
    lines.append(f"{'clipped in generation':34s} {str(sp['clipped_in_generation']):>10}")
    lines.append(f"{'interior outliers (> 2 cm)':34s} {sp['interior_outliers_2cm']:>10}")
    h = m.get("history") or {}
    if h.get("within_mm") is not None and h.get("across_mm") is not None:
        lines.append(f"{'  same pose, same / other sequence':34s} {h['within_mm']:>6.2f} / {h['across_mm']:.2f} mm  "
                     f"({h['pairs_within']} / {h['pairs_across']} pairs)")
    pr = m["pose_range_deg"]
    lines.append(f"{'pose range per sequence (deg)':34s} {pr['median']:>10}  (p10 {pr['p10']}, p90 {pr['p90']})")
    lines.append("fold amplitude p95 (mm): " + ", ".join(f"{k} {v}" for k, v in m["fold_amplitude_mm"].items()))
    return "\n".join(lines)
