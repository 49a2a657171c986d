"""Clothing as displacements, packed: the SynthCAPE / CAPE dataset format, whole-sequence
splits, a torch ``Dataset``, and the reader of the real CAPE data's raw layout.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``. A dataset is M frames of
clothing displacements D (M, N, 3) on a body's own topology (CAPE's S_clo: offsets in the
canonical pose, added after the pose blend shapes and before skinning), with what CAPE's
networks are conditioned on: the pose θ (M, 72), its 14-joint rotation condition
``rot`` (M, 126) and the clothing type ``clo_label`` (M, 4), one-hot in :data:`OUTFITS`.

One dataset is ONE ``.npz`` file (written atomically: an interrupted write leaves the old
file or none). Field names follow CAPE's own packed data where it has them::

    disp       (M, N, 3) float32  clothing displacements in the canonical pose, metres
    pose       (M, 72)   float32  SMPL axis-angle pose (joint 0: global orientation)
    rot        (M, 126)  float32  poses.pose_condition(pose): rotation matrices of CLOTHING_JOINTS
    clo_label  (M, 4)    float32  one-hot clothing type, in the order of OUTFITS
    betas      (M, B)    float32  body shape (B = 10 usually; zeros for CAPE, see pack_cape_raw)
    seq_id     (M,)      int64    sequence id (one body shape + one garment + one motion)
    motion     (M,)      str      motion type of the frame's sequence
    frame      (M,)      int64    frame number inside its sequence
    factor_<k> (M,)      float32  one per garment factor (looseness, sleeve length, …), optional
    covered    (M, N)    uint8    1 where a garment covers the vertex, optional
    subject    (M,)      int64    index into ``templates``, optional (CAPE: the subject)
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

from ._io import atomic_write, content_hash
from .body import BodyModel, body_content_hash, pose_features
from .garments import OUTFITS
from .geometry import rodrigues
from .poses import MOTIONS, pose_condition

__all__ = [
    "OUTFITS",
    "FORMAT",
    "FORMAT_VERSION",
    "DEFAULT_HELDOUT_MOTIONS",
    "DatasetError",
    "ClothingData",
    "ClothingDataset",
    "clo_label",
    "outfit_indices",
    "body_hash",
    "pack",
    "load",
    "split",
    "pack_cape_raw",
    "pose_blend",
]

#: CAPE's four clothing types; ``clo_label`` is the one-hot in this order.
FORMAT = "cape_lite.clothing_data"
FORMAT_VERSION = 1
#: Motion types held out for the unseen-pose test by default (from ``poses.MOTIONS``): punches
#: (arms forward, elbows bent) and lunges (one leg forward, one back) combine joint angles the
#: other motions reach only separately.
DEFAULT_HELDOUT_MOTIONS = ("punch", "lunge")
assert all(m in MOTIONS for m in DEFAULT_HELDOUT_MOTIONS)

_REQUIRED = ("disp", "pose", "rot", "clo_label", "betas", "seq_id", "motion", "frame", "meta")
_FACTOR = "factor_"
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class DatasetError(ValueError):
    """A dataset file is missing, truncated, edited or made for another body, or the arrays
    given to :func:`pack` / found in a CAPE folder do not have the expected layout."""


# --------------------------------------------------------------------------------------
# clothing labels and body identity
# --------------------------------------------------------------------------------------

def outfit_indices(outfit) -> np.ndarray:
    """Clothing types as names (``'shortlong'``, …) or indices 0…3 → indices (M,) int64."""
    a = np.asarray(outfit)
    if a.ndim != 1:
        raise DatasetError(f"outfit must be a 1-D sequence (M,) of names or indices, got shape {a.shape}")
    if a.dtype.kind in "USO":
        idx = np.empty(len(a), dtype=np.int64)
        for i, name in enumerate(a.tolist()):
            if name not in OUTFITS:
                raise DatasetError(f"unknown outfit type {name!r} (at {i}): expected one of {list(OUTFITS)}")
            idx[i] = OUTFITS.index(name)
        return idx
    if a.dtype.kind in "iu":
        bad = (a < 0) | (a >= len(OUTFITS))
        if bad.any():
            i = int(np.where(bad)[0][0])
            raise DatasetError(f"unknown outfit index {a[i]} (at {i}): expected 0…{len(OUTFITS) - 1} "
                               f"for {list(OUTFITS)}")
        return a.astype(np.int64)
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    raise DatasetError(f"outfit must hold names {list(OUTFITS)} or integer indices, got dtype {a.dtype}")


def clo_label(outfit_names) -> np.ndarray:
    """CAPE's clothing condition: one-hot (M, 4) float32 in the order of :data:`OUTFITS`.

    ``outfit_names`` (M,): names (``'longshort'``, …) or indices 0…3; an unknown type raises
    :class:`DatasetError` naming the allowed ones. Taught in notebook 02."""
    idx = outfit_indices(outfit_names)
    return np.eye(len(OUTFITS), dtype=np.float32)[idx]


def body_hash(body: BodyModel) -> str:
    """The identity of a body that a dataset records: ``body_content_hash`` of the model's
    arrays rounded to float32.

    Taken from the model's buffers (so any ``BodyModel`` has one, real SMPL and hand-built
    ones included) and rounded to float32, so that a float32 and a float64 copy of one body
    agree. (It differs from the ``content_hash`` in an open body file's meta, which hashes
    the file's arrays before ``BodyModel`` renormalises the skinning weights.)"""
    d = body.smpl_dict()
    return body_content_hash({k: (v if k == "f" else np.asarray(v, dtype=np.float32)) for k, v in d.items()})


def pose_blend(body: BodyModel, pose) -> torch.Tensor:
    """SMPL's pose blend shapes B_P(θ) of ``body``: pose (M, 72) or (M, 24, 3) → (M, N, 3),
    float64, ``pose_features(rodrigues(θ)) @ posedirs``."""
    p = torch.as_tensor(np.asarray(pose, dtype=np.float64)).reshape(-1, body.num_joints, 3)
    feats = pose_features(rodrigues(p))
    return (feats @ body.posedirs.detach().to("cpu", torch.float64)).reshape(p.shape[0], body.num_vertices, 3)


# --------------------------------------------------------------------------------------
# the in-memory dataset
# --------------------------------------------------------------------------------------

@dataclass
class ClothingData:
    """A packed dataset in memory (M frames, N vertices). Taught in notebook 02.

    disp (M, N, 3), pose (M, 72), rot (M, 126), clo_label (M, 4), betas (M, B) float32;
    seq_id (M,), frame (M,) int64; motion (M,) str; factors: name → (M,) float32;
    covered (M, N) bool or None; subject (M,) int64 and templates (S, N, 3) or None;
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

    def __len__(self) -> int:
        return self.disp.shape[0]

    @property
    def num_vertices(self) -> int:
        return self.disp.shape[1]

    @property
    def outfit(self) -> np.ndarray:
        """(M,) int64 index into :data:`OUTFITS`."""
        return self.clo_label.argmax(1).astype(np.int64)

    @property
    def outfit_names(self) -> np.ndarray:
        """(M,) the clothing type of each frame by name."""
        return np.asarray(OUTFITS)[self.outfit]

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
            subject=take(self.subject), templates=self.templates, meta=json.loads(json.dumps(self.meta)))

    def save(self, path, body: BodyModel) -> Path:
        """Pack these frames into ``path`` (see :func:`pack`), keeping the generator meta."""
        return pack(path, disp=self.disp, pose=self.pose, betas=self.betas, outfit=self.outfit,
                    seq_id=self.seq_id, motion=self.motion, frame=self.frame, garment_factors=self.factors,
                    covered=self.covered, subject=self.subject, templates=self.templates, body=body,
                    meta=self.meta.get("generator", {}))

    def __repr__(self) -> str:
        counts = {OUTFITS[i]: int(c) for i, c in enumerate(np.bincount(self.outfit, minlength=4)) if c}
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
         meta: dict | None = None) -> Path:
    """Validate a dataset and write it as one ``.npz`` (atomically). Taught in notebook 02.

    disp (M, N, 3) clothing displacements in the canonical pose on ``body``'s topology
    (N = body.num_vertices), metres; pose (M, 72) or (M, 24, 3) axis-angle; betas (M, B),
    B ≤ body.num_betas; outfit (M,) names from :data:`OUTFITS` or indices; seq_id (M,) int;
    motion (M,) str; frame (M,) int; garment_factors {name: (M,) float}; covered (M, N)
    bool/uint8 (1 where a garment covers the vertex); subject (M,) int indexing templates
    (S, N, 3) (per-subject minimal bodies, see :func:`pack_cape_raw`); body: the
    :class:`~cape_lite.body.BodyModel` the displacements live on (its name and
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
    oidx = outfit_indices(outfit)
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
            vals = [OUTFITS[v] for v in vals] if what == "outfit" else vals
            raise DatasetError(f"sequence {sid} mixes {what}s {vals}: a sequence is one body shape + garment + motion")
    dup = same & (fr[1:] == fr[:-1])
    if dup.any():
        raise DatasetError(f"sequence {int(s[1:][dup][0])} holds frame {int(fr[1:][dup][0])} twice")

    arrays = {
        "disp": disp, "pose": pose,
        "rot": pose_condition(torch.as_tensor(pose, dtype=torch.float64)).numpy().astype(np.float32),
        "clo_label": clo_label(oidx), "betas": betas, "seq_id": seq_id, "motion": motion, "frame": frame,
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
        "outfits": list(OUTFITS),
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
        raise DatasetError(f"no dataset file at {path} (write one with cape_lite.datasets.pack, "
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
        subject=arrays.get("subject"), templates=arrays.get("templates"), meta=meta)


# --------------------------------------------------------------------------------------
# splits by whole sequence
# --------------------------------------------------------------------------------------

def split(data: ClothingData, test_fraction: float = 0.2, heldout_motions=None, seed: int = 0) -> dict:
    """Train / test / unseen-pose split by whole sequence. Taught in notebook 02.

    Returns {'train', 'test', 'unseen_pose'}: sorted int64 index arrays into ``data``.
    'unseen_pose' holds every frame of the ``heldout_motions`` (motion types never seen in
    training: CAPE's held-out-pose test). None (the default) means those of
    ``DEFAULT_HELDOUT_MOTIONS`` that occur in the data (a small dataset may lack some); motions
    named explicitly must occur, and ``()`` holds none out. Of the other sequences, ``round(test_fraction · n)``
    of the n sequences of each outfit type go to 'test' (at least one, and at least one left
    for training, when an outfit has two or more sequences and test_fraction > 0), the rest to
    'train'. Deterministic given ``seed`` (each outfit type draws from its own generator, so
    adding an outfit does not reshuffle the others).

    Why whole sequences: adjacent frames of a captured or simulated motion differ by about
    0.25 mm, far below the model's error, so a test frame whose neighbours are in the
    training set measures memorisation, not generalisation.
    """
    if not 0 <= test_fraction < 1:
        raise DatasetError(f"test_fraction must be in [0, 1), got {test_fraction}")
    if isinstance(heldout_motions, str):
        heldout_motions = (heldout_motions,)
    present = sorted(set(data.motion.tolist()))
    if heldout_motions is None:
        heldout_motions = [m for m in DEFAULT_HELDOUT_MOTIONS if m in present]
    heldout = tuple(heldout_motions)
    absent = [m for m in heldout if m not in present]
    if absent:
        raise DatasetError(f"held-out motions {absent} do not occur in the data; it has {present} "
                           "(pass heldout_motions=... with some of those, or () for no unseen-pose split)")
    unseen_mask = np.isin(data.motion, heldout) if heldout else np.zeros(len(data), dtype=bool)
    outfit = data.outfit
    seqs = data.sequences()
    test_mask = np.zeros(len(data), dtype=bool)
    by_outfit = {o: [] for o in range(len(OUTFITS))}
    for sid, idx in seqs.items():
        if len(set(data.motion[idx].tolist())) > 1 or len(set(outfit[idx].tolist())) > 1:
            raise DatasetError(f"sequence {sid} mixes motions or outfits: cannot split by whole sequence")
        if not unseen_mask[idx[0]]:
            by_outfit[int(outfit[idx[0]])].append(sid)
    for o, ids in by_outfit.items():
        n = len(ids)
        if n == 0:
            continue
        n_test = int(round(test_fraction * n))
        if test_fraction > 0 and n >= 2:
            n_test = min(max(n_test, 1), n - 1)
        rng = np.random.default_rng([int(seed), o])
        for sid in np.asarray(sorted(ids))[rng.permutation(n)[:n_test]]:
            test_mask[seqs[int(sid)]] = True
    train_mask = ~unseen_mask & ~test_mask
    return {k: np.where(m)[0].astype(np.int64) for k, m in
            (("train", train_mask), ("test", test_mask), ("unseen_pose", unseen_mask))}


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


# --------------------------------------------------------------------------------------
# the real CAPE data
# --------------------------------------------------------------------------------------

_CAPE_LAYOUT = ("<root>/sequences/<subject>/<cloth>_<seq>/*.npz (keys pose (72,), v_cano (N, 3), v_posed, transl) "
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


def _check_vertex_count(n, N, body_name, where):
    if n != N:
        raise DatasetError(f"{where}: CAPE data has {n} vertices per mesh but body '{body_name}' has {N}: "
                           "CAPE lives on SMPL's topology (6890 vertices): load your SMPL model "
                           "(cape_lite.load_body('…/SMPL_NEUTRAL.pkl')) to pack it")


def pack_cape_raw(root, out_path, body: BodyModel, subjects=None, outfits=None, every_nth: int = 1,
                  meta: dict | None = None, progress: bool = True) -> Path:
    """Pack the real CAPE data (licence-restricted; never shipped) into one dataset file.
    Taught in notebook 02.

    Reads CAPE's raw layout ``root/sequences/<subject>/<cloth>_<seq>/*.npz`` (per frame:
    ``pose`` (72,), ``v_cano`` (N, 3) the clothed registration in the canonical pose,
    ``v_posed``, ``transl``; only the first two are used) and
    ``root/minimal_body_shape/<subject>/<subject>_minimal.npy`` (N, 3), the subject's
    minimally clothed body in the zero pose. ``<cloth>`` (``shortlong_hips`` → 'shortlong',
    motion 'hips') must be one of :data:`OUTFITS`. ``subjects`` / ``outfits`` restrict what is
    read; ``every_nth`` keeps every n-th frame of each sequence. N must equal
    ``body.num_vertices`` (6890 for CAPE: load your SMPL model); nothing else about the
    topology is assumed.

    The displacement is CAPE's S_clo (Eq. 3: T_clo = T̄ + B_S(β) + B_P(θ) + S_clo), with the
    subject's own minimal template in place of T̄ + B_S(β)::

        D = v_cano − minimal − pose_blend(pose),  pose_blend(θ) = pose_features(R(θ)) @ posedirs

    ``v_cano`` was unposed by inverting the skinning only, so it still holds the body's
    pose-dependent correctives; subtracting the body model's B_P(θ) leaves the clothing.
    The minimal template is used rather than fitted betas because CAPE provides no betas and
    a 10-D fit would leave millimetres of body-shape residual inside D.

    So betas are stored as zeros (M, min(10, body.num_betas)), and the templates travel with
    the data: ``templates`` (S, N, 3) once per subject and ``subject`` (M,) per frame (not a
    per-frame copy, which would double the file); the clothed canonical mesh is
    ``templates[subject] + pose_blend(body, pose) + disp``. Sequence names
    ('<subject>/<folder>') and subject names are in ``meta['generator']``.
    Returns the path written.
    """
    root = Path(root)
    seq_root, min_root = root / "sequences", root / "minimal_body_shape"
    if not seq_root.is_dir() or not min_root.is_dir():
        raise DatasetError(f"{root} is not a CAPE folder: expected {_CAPE_LAYOUT}")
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
    keep = set(OUTFITS) if outfits is None else {OUTFITS[i] for i in outfit_indices(
        [outfits] if isinstance(outfits, str) else list(outfits))}
    if not subjects:
        raise DatasetError(f"{seq_root} holds no subject folders: expected {_CAPE_LAYOUT}")
    N = body.num_vertices

    # the sequence folders, checked before anything is read
    jobs = []
    for si, subj in enumerate(subjects):
        for folder in sorted(p for p in (seq_root / subj).iterdir() if p.is_dir()):
            cloth, _, motion = folder.name.partition("_")
            if cloth not in OUTFITS or not motion:
                raise DatasetError(f"{folder}: a CAPE sequence folder is named <cloth>_<seq> with <cloth> one of "
                                   f"{list(OUTFITS)} (e.g. shortlong_hips), got {folder.name!r}")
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
    seq_names = []
    for sid, (si, subj, folder, cloth, motion) in enumerate(it):
        files = sorted(folder.glob("*.npz"))
        if not files:
            raise DatasetError(f"{folder} holds no frame files (*.npz): expected {_CAPE_LAYOUT}")
        nums = [_frame_number(f) for f in files]
        if None in nums or len(set(nums)) != len(nums):
            nums = list(range(len(files)))
        order = np.argsort(nums, kind="stable")[::every_nth]
        poses, verts = zip(*(_read_frame(files[i], N, body.name) for i in order))
        poses, verts = np.stack(poses), np.stack(verts)
        if not (np.isfinite(poses).all() and np.isfinite(verts).all()):
            raise DatasetError(f"{folder}: pose or v_cano contain NaN or infinite values")
        D = verts - templates[si][None] - pose_blend(body, poses).numpy()
        T = len(order)
        parts["disp"].append(D.astype(np.float32))
        parts["pose"].append(poses)
        parts["outfit"] += [OUTFITS.index(cloth)] * T
        parts["seq_id"] += [sid] * T
        parts["motion"] += [motion] * T
        parts["frame"] += [nums[i] for i in order]
        parts["subject"] += [si] * T
        seq_names.append(f"{subj}/{folder.name}")
    M = len(parts["seq_id"])
    generator = {"source": "CAPE raw data", "root": str(root), "subjects": list(subjects),
                 "sequences": seq_names, "every_nth": every_nth,
                 "disp": "v_cano - minimal - pose_blend(pose)", "betas": "zeros: the subject templates replace T + B_S"}
    generator.update(meta or {})
    return pack(out_path, disp=np.concatenate(parts["disp"]), pose=np.concatenate(parts["pose"]),
                betas=np.zeros((M, min(10, body.num_betas)), dtype=np.float32), outfit=np.asarray(parts["outfit"]),
                seq_id=np.asarray(parts["seq_id"]), motion=np.asarray(parts["motion"]),
                frame=np.asarray(parts["frame"]), subject=np.asarray(parts["subject"]),
                templates=np.stack(templates), body=body, meta=generator)


# --------------------------------------------------------------------------------------
# SynthCAPE: generate, measure, pack, cache
# --------------------------------------------------------------------------------------

SYNTH_VERSION = 2  # bump whenever synth/garments/poses change what a spec generates


@dataclass(frozen=True)
class SynthSpec:
    """What a SynthCAPE dataset is made of. Simulated on ``sim_body`` and stored on
    ``out_body`` (D transferred barycentrically in the canonical pose)."""

    sequences_per_outfit: int = 32
    frames: int = 40
    batch: int = 32
    fps: float = 15.0
    seed: int = 0
    sim_body: str = "openbody-7k"
    out_body: str = "openbody-2k"

    @staticmethod
    def from_profile(profile=None, seed: int = 0) -> "SynthSpec":
        from .config import get_profile
        p = get_profile(profile) if not hasattr(profile, "synth_frames") else profile
        return SynthSpec(sequences_per_outfit=p.synth_sequences, frames=p.synth_frames, batch=p.synth_batch, seed=seed,
                         out_body=p.model_body)


def _transfer_weights(src: BodyModel, dst: BodyModel):
    """Barycentric weights of each dst template vertex's closest point on the src template."""
    from .geometry import barycentric_closest_points
    return barycentric_closest_points(src.v_template.double().cpu().numpy(), src.faces.cpu().numpy(),
                                      dst.v_template.double().cpu().numpy())


def _sequence_plan(spec: SynthSpec):
    """Every sequence's outfit, shape, garment factors and motion, drawn from one seeded RNG."""
    from .garments import sample_factors
    rng = np.random.default_rng(spec.seed)
    motions = sorted(MOTIONS)
    plan = []
    for o in OUTFITS:
        for _ in range(spec.sequences_per_outfit):
            betas = np.zeros(10)
            betas[:4] = rng.normal(0, [1.0, 1.0, 0.8, 0.5])
            m = motions[len(plan) % len(motions)] if spec.sequences_per_outfit * 4 >= len(motions) else motions[rng.integers(len(motions))]
            plan.append(dict(outfit=o, betas=np.clip(betas, -2.5, 2.5), factors=sample_factors(o, rng), motion=m,
                             amplitude=float(rng.uniform(0.6, 1.0)), speed=float(rng.uniform(0.3, 0.7)),
                             side=str(rng.choice(["left", "right", "both"])) if MOTIONS[m].sided else "both",
                             phase0=float(rng.uniform(0, 1))))
    return plan


def synthesize(spec: SynthSpec, progress: bool = True) -> dict:
    """Simulate SynthCAPE: returns the arrays for :func:`pack` (on ``spec.out_body``) and a
    quality report. Deterministic on CPU for a given spec."""
    from tqdm.auto import tqdm
    from .garments import make_garment
    from .poses import motion_sequence
    from .synth import Draper
    torch.manual_seed(spec.seed)
    sim = load_body_cached(spec.sim_body)
    out = load_body_cached(spec.out_body) if spec.out_body != spec.sim_body else sim
    tidx, tw = _transfer_weights(sim, out) if out is not sim else (None, None)
    plan = _sequence_plan(spec)
    draper = Draper(sim)
    T = spec.frames
    chunks = {k: [] for k in ("disp", "covered", "pose", "betas")}
    spikes = []
    bar = tqdm(total=len(plan) * T, desc="SynthCAPE frames", disable=not progress)
    for s0 in range(0, len(plan), spec.batch):
        part = plan[s0:s0 + spec.batch]
        garments = [make_garment(sim, q["betas"], q["factors"]) for q in part]
        poses = np.stack([motion_sequence(q["motion"], T, fps=spec.fps, cycles_per_second=q["speed"],
                                          amplitude=q["amplitude"], side=q["side"], phase0=q["phase0"]) for q in part])
        betas = np.stack([q["betas"] for q in part])
        r = draper.drape(garments, betas, poses, progress=False)
        D, cov = r.disp.double().cpu().numpy(), r.covered.cpu().numpy()
        if tidx is not None:
            D = np.einsum("nk,stnkc->stnc", tw, D[:, :, tidx])
            cov = np.einsum("nk,stnk->stn", tw, cov[:, :, tidx].astype(np.float64)) >= 0.5
        chunks["disp"].append(D.astype(np.float32))
        chunks["covered"].append(cov)
        chunks["pose"].append(poses)
        chunks["betas"].append(np.repeat(betas[:, None], T, 1))
        spikes.append(r.spikes.cpu().numpy())
        bar.update(len(part) * T)
    bar.close()
    S = len(plan)
    arrays = dict(
        disp=np.concatenate(chunks["disp"]).reshape(S * T, out.num_vertices, 3),
        covered=np.concatenate(chunks["covered"]).reshape(S * T, out.num_vertices),
        pose=np.concatenate(chunks["pose"]).reshape(S * T, 72),
        betas=np.concatenate(chunks["betas"]).reshape(S * T, 10),
        outfit=np.repeat([q["outfit"] for q in plan], T),
        seq_id=np.repeat(np.arange(S), T),
        motion=np.repeat([q["motion"] for q in plan], T),
        frame=np.tile(np.arange(T), S),
        garment_factors={k: np.repeat([q["factors"].as_dict()[k] for q in plan], T) for k in plan[0]["factors"].as_dict()},
    )
    spikes = np.concatenate(spikes)
    step = np.linalg.norm(np.diff(arrays["disp"].reshape(S, T, -1, 3), axis=1), axis=-1)
    report = {"frames": S * T, "sequences": S, "clipped_spikes": int(spikes.sum()),
              "frames_with_spikes": int((spikes > 0).sum()),
              "frame_to_frame_change_mm": {"mean": round(float(step.mean() * 1000), 3),
                                           "p99": round(float(np.percentile(step, 99) * 1000), 2)} if T > 1 else None}
    return {"arrays": arrays, "report": report, "plan": plan, "body": out}


_BODY_CACHE: dict = {}


def load_body_cached(name: str) -> BodyModel:
    from .body import load_body
    if name not in _BODY_CACHE:
        _BODY_CACHE[name] = load_body(name)
    return _BODY_CACHE[name]


def synthcape_path(spec: SynthSpec) -> Path:
    """Where the dataset of a spec is cached: ``cache_dir()/synthcape/<key>.npz``."""
    from .config import cache_dir
    from dataclasses import asdict
    from .synth import DrapeParams
    key = json.dumps({**spec.__dict__, "version": SYNTH_VERSION, "drape": asdict(DrapeParams()),
                      "sim": body_hash(load_body_cached(spec.sim_body))[:16],
                      "out": body_hash(load_body_cached(spec.out_body))[:16]}, sort_keys=True)
    import hashlib
    return cache_dir() / "synthcape" / f"synthcape-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


def make_synthcape(spec: SynthSpec, path=None, force: bool = False, report: bool = False, progress: bool = True):
    """Generate (or reuse from the cache) a SynthCAPE dataset; returns (path, ClothingData).
    A second call with the same spec reuses the file; an interrupted run leaves the old file
    or none (atomic write)."""
    path = Path(path) if path is not None else synthcape_path(spec)
    if path.exists() and not force:
        try:
            return path, load(path, load_body_cached(spec.out_body))
        except DatasetError:
            pass  # a damaged cache entry is rebuilt
    from dataclasses import asdict
    from .synth import DrapeParams
    res = synthesize(spec, progress=progress)
    if report:
        from .synth import quality_report
        res["report"].update(quality_report(spec, progress=progress))
    a = res["arrays"]
    pack(path, disp=a["disp"], pose=a["pose"], betas=a["betas"], outfit=a["outfit"], seq_id=a["seq_id"],
         motion=a["motion"], frame=a["frame"], body=res["body"], garment_factors=a["garment_factors"],
         covered=a["covered"], meta={"generator": "cape_lite SynthCAPE", "version": SYNTH_VERSION,
                                     "spec": spec.__dict__, "drape": asdict(DrapeParams()), "seed": spec.seed,
                                     "quality": res["report"]})
    return path, load(path, res["body"])


SAMPLE_PATH = Path(__file__).resolve().parent.parent / "data_samples" / "synthcape" / "synthcape-sample.npz"


def load_sample() -> ClothingData:
    """The small SynthCAPE sample shipped in ``data_samples/synthcape/`` (the ``ci`` spec:
    8 sequences × 6 frames on openbody-2k, simulated on openbody-7k), with its quality report
    in ``meta['generator']['quality']``: notebooks can start without simulating."""
    return load(SAMPLE_PATH, load_body_cached("openbody-2k"))
