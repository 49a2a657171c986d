"""Clothing as displacements, packed: the dataset format shared by SynthCAPE and the real CAPE
data (``ClothingData``, :func:`pack`, :func:`load`) and a torch ``Dataset`` over it.
Whole-sequence splits are in :mod:`cape_lite.data.splits`, the real CAPE reader in
:mod:`cape_lite.data.cape_raw`, SynthCAPE's generator and cache in :mod:`cape_lite.data.synthcape`.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``. A dataset is M frames of
clothing displacements D (M, N, 3) on a body's own topology (CAPE's S_clo: offsets in the
canonical pose, added after the pose blend shapes and before skinning), with what CAPE's
networks are conditioned on: the pose θ (M, 72), its 14-joint rotation condition
``rot`` (M, 126) and the clothing type ``clo_label`` (M, 4), one-hot in :data:`~cape_lite.data.clothing.CLOTHING_TYPES`.

One dataset is ONE ``.npz`` file (written atomically: an interrupted write leaves the old
file or none). Field names follow CAPE's own packed data where it has them::

    disp       (M, N, 3) float32  clothing displacements in the canonical pose, metres
    pose       (M, 72)   float32  SMPL axis-angle pose (joint 0: global orientation)
    rot        (M, 126)  float32  poses.pose_condition(pose): rotation matrices of CLOTHING_JOINTS
    clo_label  (M, 4)    float32  one-hot clothing type, in the order of CLOTHING_TYPES
    betas      (M, B)    float32  body shape (B = 10 usually; zeros for CAPE, see pack_cape_raw)
    seq_id     (M,)      int64    sequence id (one body shape + one garment + one motion)
    motion     (M,)      str      motion type of the frame's sequence
    frame      (M,)      int64    frame number inside its sequence
    factor_<k> (M,)      float32  one per garment factor (looseness, sleeve length, …), optional
    covered    (M, N)    uint8    1 where a garment covers the vertex, optional
    outfit_id  (M,)      int64    the garment instance (one subject in one outfit), optional:
                                  SynthCAPE's outfits and CAPE's subject × clothing type
    subject    (M,)      int64    index into ``templates``, optional (the subject: a body shape)
    templates  (S, N, 3) float32  per-subject minimal-body templates, optional (CAPE)
    meta       ()        str      JSON: format + version, body name + content hash + N, the
                                  generator's own meta, and a sha256 over all of the above

The sha256 covers every array and the rest of the meta, so that a truncated, half-written
or edited file is refused on :func:`load` instead of training on it silently.

Displacements are stored as float32. (float16 would halve the file: its spacing is 2⁻¹⁴ m
≈ 0.06 mm for |D| in [0.125, 0.25) m, so the rounding error stays under 0.1 mm for any
|D| < 0.25 m; the format keeps float32 so that a packed file reproduces its source
exactly. zlib shrinks float32 displacements only by ~20 % (measured on smooth synthetic
fields at 6.9k vertices: 200 frames, 16.5 MB raw → 13.3 MB).)
"""
from __future__ import annotations

import json
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write, content_hash
from ..body.smpl import BodyModel, body_hash
from .clothing import CLOTHING_TYPES, clothing_indices, clothing_label
from ..body.poses import pose_condition

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "DatasetError",
    "ClothingData",
    "ClothingDataset",
    "frame_indices",
    "check_data_body",
    "plan_hash",
    "pack",
    "load",
]

FORMAT = "cape_lite.clothing_data"
FORMAT_VERSION = 1
_REQUIRED = ("disp", "pose", "rot", "clo_label", "betas", "seq_id", "motion", "frame", "meta")
_FACTOR = "factor_"
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class DatasetError(ValueError):
    """A dataset file is missing, truncated, edited or made for another body, or the arrays
    given to :func:`pack` / found in a CAPE folder do not have the expected layout."""


# --------------------------------------------------------------------------------------
# the in-memory dataset
# --------------------------------------------------------------------------------------

@dataclass
class ClothingData:
    """A packed dataset in memory (M frames, N vertices). Taught in notebook 02.

    disp (M, N, 3), pose (M, 72), rot (M, 126), clo_label (M, 4), betas (M, B) float32;
    seq_id (M,), frame (M,) int64; motion (M,) str; factors: name → (M,) float32;
    covered (M, N) bool or None; outfit_id (M,) int64 or None (which garment: one subject in one
    outfit); subject (M,) int64 and templates (S, N, 3) or None;
    meta: the file's metadata (``meta['body']``, ``meta['generator']``, …).
    """

    disp: np.ndarray
    pose: np.ndarray
    rot: np.ndarray
    clo_label: np.ndarray
    betas: np.ndarray
    seq_id: np.ndarray
    motion: np.ndarray
    frame: np.ndarray
    factors: dict = field(default_factory=dict)
    covered: np.ndarray | None = None
    subject: np.ndarray | None = None
    templates: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    outfit_id: np.ndarray | None = None

    def __len__(self) -> int:
        return self.disp.shape[0]

    @property
    def num_vertices(self) -> int:
        return self.disp.shape[1]

    @property
    def outfit(self) -> np.ndarray:
        """(M,) int64 index into :data:`CLOTHING_TYPES`."""
        return self.clo_label.argmax(1).astype(np.int64)

    @property
    def outfit_names(self) -> np.ndarray:
        """(M,) the clothing type of each frame by name."""
        return np.asarray(CLOTHING_TYPES)[self.outfit]

    def sequences(self) -> dict:
        """{seq_id: frame indices (into this dataset) of that sequence, ordered by frame}."""
        order = np.lexsort((self.frame, self.seq_id))
        ids, starts = np.unique(self.seq_id[order], return_index=True)
        return {int(s): idx for s, idx in zip(ids, np.split(order, starts[1:]))}

    def select(self, mask) -> "ClothingData":
        """The frames picked by a boolean mask (M,) or an index array, as a new ClothingData
        (arrays copied; ``templates`` and ``meta`` carried over)."""
        m = np.asarray(mask)
        if m.dtype == bool:
            if m.shape != (len(self),):
                raise DatasetError(f"a boolean mask must have shape ({len(self)},), got {m.shape}")
            m = np.where(m)[0]
        elif m.dtype.kind not in "iu" and m.size:
            raise DatasetError(f"select takes a boolean mask ({len(self)},) or integer indices, got dtype {m.dtype}")
        m = m.astype(np.int64).reshape(-1)
        if m.size and (m.min() < -len(self) or m.max() >= len(self)):
            raise DatasetError(f"indices out of range for a dataset of {len(self)} frames")
        take = lambda a: None if a is None else a[m]  # noqa: E731
        return ClothingData(
            disp=self.disp[m], pose=self.pose[m], rot=self.rot[m], clo_label=self.clo_label[m],
            betas=self.betas[m], seq_id=self.seq_id[m], motion=self.motion[m], frame=self.frame[m],
            factors={k: v[m] for k, v in self.factors.items()}, covered=take(self.covered),
            subject=take(self.subject), templates=self.templates, meta=json.loads(json.dumps(self.meta)),
            outfit_id=take(self.outfit_id))

    def save(self, path, body: BodyModel) -> Path:
        """Pack these frames into ``path`` (see :func:`pack`), keeping the generator meta."""
        return pack(path, disp=self.disp, pose=self.pose, betas=self.betas, outfit=self.outfit,
                    seq_id=self.seq_id, motion=self.motion, frame=self.frame, garment_factors=self.factors,
                    covered=self.covered, subject=self.subject, templates=self.templates, body=body,
                    outfit_id=self.outfit_id, meta=self.meta.get("generator", {}))

    def __repr__(self) -> str:
        counts = {CLOTHING_TYPES[i]: int(c) for i, c in enumerate(np.bincount(self.outfit, minlength=4)) if c}
        body = self.meta.get("body", {}).get("name", "?")
        return (f"ClothingData({len(self)} frames, {len(np.unique(self.seq_id))} sequences, "
                f"{self.num_vertices} vertices, body={body!r}, outfits={counts})")


# --------------------------------------------------------------------------------------
# pack / load
# --------------------------------------------------------------------------------------

def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"meta values must be JSON-serialisable, got {type(o).__name__}")


def _canonical_json(d: dict) -> str:
    return json.dumps(d, sort_keys=True, ensure_ascii=True, separators=(",", ":"))


def _digest(arrays: dict, meta_wo_hash: dict) -> str:
    """sha256 over all arrays and the meta (without its own hash field)."""
    blob = np.frombuffer(_canonical_json(meta_wo_hash).encode(), dtype=np.uint8)
    return content_hash({**arrays, "meta": blob})


def _float_array(name, x, shape, shape_desc, dtype=np.float32):
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if a.dtype.kind not in "fiu" or a.dtype == bool:
        raise DatasetError(f"{name} must be a float array of shape {shape_desc}, got dtype {a.dtype}")
    if a.shape != shape:
        raise DatasetError(f"{name} must have shape {shape_desc}, got {a.shape}")
    if not np.isfinite(a).all():
        bad = ~np.isfinite(a)
        first = int(np.where(bad.reshape(a.shape[0], -1).any(1))[0][0]) if a.ndim else 0
        raise DatasetError(f"{name} contains {int(bad.sum())} NaN or infinite value(s) (first in frame {first}); "
                           "expected finite numbers")
    return a.astype(dtype)


def _int_array(name, x, M):
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if a.shape != (M,):
        raise DatasetError(f"{name} must have shape ({M},), got {a.shape}")
    if a.dtype.kind not in "iu":
        raise DatasetError(f"{name} must be integers (M,), got dtype {a.dtype}")
    return a.astype(np.int64)


def _write_npz_deterministic(f, arrays: dict):
    """An ``np.savez_compressed``-compatible archive with fixed entry timestamps and order, so
    that the same arrays always give the same bytes (np.savez stamps the current time)."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as out:
                np.lib.format.write_array(out, np.asanyarray(arrays[name]), allow_pickle=False)


def _atomic_savez_compressed(path: Path, arrays: dict) -> Path:
    """The archive streamed into a temporary file and renamed over ``path`` (``_io.atomic_write``):
    an interrupted write leaves the old file (or none); streaming matters because the real CAPE
    data packs to gigabytes."""
    return atomic_write(path, lambda f: _write_npz_deterministic(f, arrays))


def pack(path, *, disp, pose, betas, outfit, seq_id, motion, frame, body: BodyModel,
         garment_factors: dict | None = None, covered=None, subject=None, templates=None,
         outfit_id=None, meta: dict | None = None) -> Path:
    """Validate a dataset and write it as one ``.npz`` (atomically). Taught in notebook 02.

    disp (M, N, 3) clothing displacements in the canonical pose on ``body``'s topology
    (N = body.num_vertices), metres; pose (M, 72) or (M, 24, 3) axis-angle; betas (M, B),
    B ≤ body.num_betas; outfit (M,) names from :data:`CLOTHING_TYPES` or indices; seq_id (M,) int;
    motion (M,) str; frame (M,) int; garment_factors {name: (M,) float}; covered (M, N)
    bool/uint8 (1 where a garment covers the vertex); outfit_id (M,) int (which garment: every
    frame of a sequence has one, of one clothing type); subject (M,) int indexing templates
    (S, N, 3) (per-subject minimal bodies, see :func:`pack_cape_raw`); body: the
    :class:`~cape_lite.body.smpl.BodyModel` the displacements live on (its name and
    :func:`body_hash` are recorded); meta: the generator's JSON-serialisable parameters
    (seed, version, quality report, …).

    A sequence is one body shape + garment + motion: every frame of a ``seq_id`` must have
    the same outfit and motion, and distinct frame numbers. ``rot`` (M, 126) is computed
    with ``poses.pose_condition`` and ``clo_label`` (M, 4) with :func:`clo_label`.
    Returns the path written.
    """
    if not isinstance(body, BodyModel):
        raise DatasetError(f"body must be a BodyModel (the body the displacements live on), got {type(body).__name__}")
    path = Path(path)
    N = body.num_vertices
    if isinstance(disp, torch.Tensor):
        disp = disp.detach().cpu().numpy()
    disp_shape = np.shape(disp)
    if len(disp_shape) != 3 or disp_shape[1:] != (N, 3):
        raise DatasetError(f"disp must have shape (M, {N}, 3) (M frames on body '{body.name}' with {N} vertices), "
                           f"got {disp_shape}")
    M = disp_shape[0]
    if M == 0:
        raise DatasetError("a dataset needs at least one frame (disp has shape (0, N, 3))")
    disp = _float_array("disp", disp, (M, N, 3), f"(M, {N}, 3)")
    if isinstance(pose, torch.Tensor):
        pose = pose.detach().cpu().numpy()
    pose = np.asarray(pose)
    J = body.num_joints
    if pose.shape == (M, J, 3):
        pose = pose.reshape(M, J * 3)
    pose = _float_array("pose", pose, (M, J * 3), f"({M}, {J * 3}) or ({M}, {J}, 3)")
    betas_shape = np.shape(betas)
    if len(betas_shape) != 2 or betas_shape[0] != M or not 1 <= betas_shape[1] <= body.num_betas:
        raise DatasetError(f"betas must have shape ({M}, B) with 1 ≤ B ≤ {body.num_betas} (usually ({M}, 10)), "
                           f"got {betas_shape}")
    betas = _float_array("betas", betas, betas_shape, f"({M}, {betas_shape[1]})")
    oidx = clothing_indices(outfit)
    if oidx.shape != (M,):
        raise DatasetError(f"outfit must have shape ({M},), got {oidx.shape}")
    seq_id = _int_array("seq_id", seq_id, M)
    frame = _int_array("frame", frame, M)
    motion = np.asarray(motion)
    if motion.shape != (M,):
        raise DatasetError(f"motion must have shape ({M},) (one motion name per frame), got {motion.shape}")
    if motion.dtype.kind not in "USO" or not all(isinstance(m, str) and m for m in motion.tolist()):
        raise DatasetError("motion must hold non-empty strings (M,), the motion type of each frame")
    motion = np.asarray(motion.tolist(), dtype=str)

    # a sequence is one body shape + garment + motion
    order = np.lexsort((frame, seq_id))
    s, o, mo, fr = seq_id[order], oidx[order], motion[order], frame[order]
    same = s[1:] == s[:-1]
    for what, arr in (("outfit", o), ("motion", mo)):
        bad = same & (arr[1:] != arr[:-1])
        if bad.any():
            sid = int(s[1:][bad][0])
            vals = sorted(set(arr[s == sid].tolist()))
            vals = [CLOTHING_TYPES[v] for v in vals] if what == "outfit" else vals
            raise DatasetError(f"sequence {sid} mixes {what}s {vals}: a sequence is one body shape + garment + motion")
    dup = same & (fr[1:] == fr[:-1])
    if dup.any():
        raise DatasetError(f"sequence {int(s[1:][dup][0])} holds frame {int(fr[1:][dup][0])} twice")

    arrays = {
        "disp": disp, "pose": pose,
        "rot": pose_condition(torch.as_tensor(pose, dtype=torch.float64)).numpy().astype(np.float32),
        "clo_label": clothing_label(oidx), "betas": betas, "seq_id": seq_id, "motion": motion, "frame": frame,
    }
    factors = dict(garment_factors or {})
    for name, v in factors.items():
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise DatasetError(f"garment factor names must be identifiers (letters, digits, _), got {name!r}")
        arrays[_FACTOR + name] = _float_array(f"garment factor {name!r}", v, (M,), f"({M},)")
    if covered is not None:
        c = np.asarray(covered.detach().cpu() if isinstance(covered, torch.Tensor) else covered)
        if c.shape != (M, N):
            raise DatasetError(f"covered must have shape ({M}, {N}) (per frame and vertex: covered by a garment), got {c.shape}")
        if c.dtype != bool and not (c.dtype.kind in "iu" and np.isin(c, (0, 1)).all()):
            raise DatasetError(f"covered must be bool or 0/1 integers, got dtype {c.dtype}")
        arrays["covered"] = c.astype(np.uint8)
    if outfit_id is not None:
        outfit_id = _int_array("outfit_id", outfit_id, M)
        if outfit_id.min() < 0:
            raise DatasetError(f"outfit_id must be ≥ 0, got {int(outfit_id.min())}")
        oid = outfit_id[order]
        bad = same & (oid[1:] != oid[:-1])
        if bad.any():
            raise DatasetError(f"sequence {int(s[1:][bad][0])} mixes outfit ids: a sequence is one garment")
        # an outfit is of one clothing type and one subject's: each outfit id pairs with one value
        for what, values in (("clothing type", oidx), ("subject", None if subject is None else _int_array("subject", subject, M))):
            if values is None:
                continue
            pairs = np.unique(np.stack([outfit_id, values], 1), axis=0)
            ids, counts = np.unique(pairs[:, 0], return_counts=True)
            if (counts > 1).any():
                i = int(ids[counts > 1][0])
                two = pairs[pairs[:, 0] == i, 1][:2].tolist()
                if what == "clothing type":
                    raise DatasetError(f"outfit_id {i} has frames of clothing types {CLOTHING_TYPES[two[0]]!r} and "
                                       f"{CLOTHING_TYPES[two[1]]!r}: an outfit is of one clothing type")
                raise DatasetError(f"outfit_id {i} is worn by subjects {two[0]} and {two[1]}: an outfit is one "
                                   "subject's garment")
        arrays["outfit_id"] = outfit_id
    if (subject is None) != (templates is None):
        raise DatasetError("subject (M,) and templates (S, N, 3) go together: give both or neither")
    if templates is not None:
        t_shape = np.shape(templates)
        if len(t_shape) != 3 or t_shape[1:] != (N, 3) or t_shape[0] < 1:
            raise DatasetError(f"templates must have shape (S, {N}, 3), got {t_shape}")
        arrays["templates"] = _float_array("templates", templates, t_shape, f"(S, {N}, 3)")
        subject = _int_array("subject", subject, M)
        if subject.min() < 0 or subject.max() >= t_shape[0]:
            raise DatasetError(f"subject indices must be in 0…{t_shape[0] - 1} (one per template)")
        arrays["subject"] = subject

    try:
        generator = json.loads(json.dumps(dict(meta or {}), default=_json_default))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"meta must be JSON-serialisable: {e}") from e
    info = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "body": {"name": body.name, "content_hash": body_hash(body), "num_vertices": N,
                 "file_content_hash": body.meta.get("content_hash")},
        "N": N,
        "M": M,
        "outfits": list(CLOTHING_TYPES),
        "garment_factors": sorted(factors),
        "generator": generator,
    }
    info["sha256"] = _digest(arrays, info)
    arrays["meta"] = np.array(_canonical_json(info))
    return _atomic_savez_compressed(path, arrays)


def load(path, body: BodyModel | None = None) -> ClothingData:
    """Read a dataset written by :func:`pack`. Taught in notebook 02.

    Raises :class:`DatasetError` for a missing file, a truncated or corrupt one (not a
    readable zip, or its sha256 does not match: half-written or edited), missing fields, and,
    when ``body`` is given, a dataset made for another body (its :func:`body_hash` differs
    from the recorded one)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"no dataset file at {path} (write one with cape_lite.data.datasets.pack, "
                           "or pack_cape_raw for the real CAPE data)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, NotImplementedError) as e:
        raise DatasetError(f"{path} is not a readable dataset .npz (truncated or corrupt?): {e}") from e
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise DatasetError(f"{path} lacks the fields {missing} (a {FORMAT} file has {list(_REQUIRED)})")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except ValueError as e:
        raise DatasetError(f"{path}: its meta is not valid JSON (corrupt file?): {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a {FORMAT} file (meta format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise DatasetError(f"{path} has format version {meta['format_version']}, newer than this cape_lite "
                           f"({FORMAT_VERSION}): update cape_lite")
    recorded = meta.pop("sha256", None)
    got = _digest(arrays, meta)
    if recorded != got:
        raise DatasetError(f"{path}: content hash mismatch (file {got[:12]}…, recorded {str(recorded)[:12]}…): "
                           "the file was edited or half-written; regenerate it")
    meta["sha256"] = recorded
    rec = meta["body"]
    if body is not None:
        mine = body_hash(body)
        if mine != rec["content_hash"]:
            raise DatasetError(
                f"{path} was made for another body: it records body '{rec['name']}' (content hash "
                f"{rec['content_hash'][:12]}…, {rec['num_vertices']} vertices), but the body given is "
                f"'{body.name}' (content hash {mine[:12]}…, {body.num_vertices} vertices). Load the body the "
                "dataset was made for, or regenerate the dataset for this body.")
    factors = {k[len(_FACTOR):]: v for k, v in arrays.items() if k.startswith(_FACTOR)}
    covered = arrays.get("covered")
    return ClothingData(
        disp=arrays["disp"], pose=arrays["pose"], rot=arrays["rot"], clo_label=arrays["clo_label"],
        betas=arrays["betas"], seq_id=arrays["seq_id"], motion=arrays["motion"], frame=arrays["frame"],
        factors=factors, covered=None if covered is None else covered.astype(bool),
        subject=arrays.get("subject"), templates=arrays.get("templates"), meta=meta,
        outfit_id=arrays.get("outfit_id"))


# --------------------------------------------------------------------------------------
# torch Dataset
# --------------------------------------------------------------------------------------

def frame_indices(data: ClothingData, indices=None, what: str = "indices") -> np.ndarray:
    """Validated int64 frame indices into ``data``: a 1-D integer or boolean array (from
    :func:`split`), or None for every frame. Raises DatasetError naming ``what``."""
    idx = np.arange(len(data)) if indices is None else np.asarray(indices)
    if idx.dtype == bool:
        idx = np.where(idx)[0]
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise DatasetError(f"{what} must be a 1-D integer array (from split()), got shape {idx.shape} dtype {idx.dtype}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(data)):
        raise DatasetError(f"{what} out of range 0…{len(data) - 1}")
    return idx.astype(np.int64)


class ClothingDataset(torch.utils.data.Dataset):
    """The frames ``indices`` of a :class:`ClothingData` (all when None) as a torch Dataset.

    Each item is a dict: ``disp`` (N, 3), ``pose`` (72,), ``rot`` (126,), ``clo_label`` (4,),
    ``betas`` (B,) tensors of ``dtype``; ``seq_id``, ``frame``, ``outfit`` ints; and
    ``covered`` (N,) bool when the data has it. Taught in notebook 02."""

    def __init__(self, data: ClothingData, indices=None, dtype: torch.dtype = torch.float32):
        if not dtype.is_floating_point:
            raise DatasetError(f"dtype must be a floating-point torch dtype, got {dtype}")
        self.data, self.indices, self.dtype = data, frame_indices(data, indices), dtype
        self._outfit = data.outfit

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i) -> dict:
        j = int(self.indices[i])
        d = self.data
        t = lambda a: torch.from_numpy(np.array(a[j])).to(self.dtype)  # noqa: E731
        item = {"disp": t(d.disp), "pose": t(d.pose), "rot": t(d.rot), "clo_label": t(d.clo_label),
                "betas": t(d.betas), "seq_id": int(d.seq_id[j]), "frame": int(d.frame[j]),
                "outfit": int(self._outfit[j])}
        if d.covered is not None:
            item["covered"] = torch.from_numpy(np.array(d.covered[j]))
        return item


def plan_hash(data: ClothingData) -> str:
    """sha256 of which frames a dataset holds — sequence ids, motions, frame numbers, clothing
    types, body shapes, garment factors and the generator's version, spec and drape settings — but not
    the simulated floats (D, poses), which another CPU may round differently in their last bits,
    nor the file's report. Two SynthCAPE files of one spec and generator version have the same
    plan, hence the same split: a checkpoint records it so that its held-out frames can be found
    again on another machine (``meta['sha256']`` alone differs there)."""
    gen = (data.meta or {}).get("generator")
    gen = gen if isinstance(gen, dict) else {}
    arrays = {"seq_id": np.asarray(data.seq_id, np.int64), "frame": np.asarray(data.frame, np.int64),
              "outfit": np.asarray(data.outfit, np.int64), "betas": np.asarray(data.betas, np.float32),
              "motion": np.frombuffer("\n".join(map(str, data.motion)).encode(), np.uint8),
              "generator": np.frombuffer(json.dumps({k: gen.get(k) for k in ("version", "spec", "drape")},
                                                    sort_keys=True).encode(), np.uint8)}
    arrays.update({f"factor_{k}": np.asarray(v, np.float32) for k, v in sorted(data.factors.items())})
    if data.outfit_id is not None:  # SynthCAPE v4 on; older files (and CAPE packs with subjects only) hash as before
        arrays["outfit_id"] = np.asarray(data.outfit_id, np.int64)
        if data.subject is not None:
            arrays["subject"] = np.asarray(data.subject, np.int64)
    return content_hash(arrays)


def check_data_body(data, body, what: str = "the data") -> None:
    """Refuse data made for another body than ``body`` (vertex count, recorded name or content
    hash): a clear ValueError."""
    if data.num_vertices != body.num_vertices:
        raise ValueError(f"{what} has {data.num_vertices} vertices per frame but the model config's body "
                         f"{body.name!r} has {body.num_vertices}: train on data packed for {body.name!r} "
                         "(or choose model_config(..., body=...) to match the data)")
    rec = (data.meta or {}).get("body") or {}
    if rec.get("name") not in (None, body.name):
        raise ValueError(f"{what} was made for body {rec['name']!r} but the model config's body is {body.name!r}")
    if rec.get("content_hash"):
        if rec["content_hash"] != body_hash(body):
            raise ValueError(f"{what} was made for another version of body {body.name!r} (its body hash "
                             f"{rec['content_hash'][:12]}… differs from the installed body's {body_hash(body)[:12]}…)")
