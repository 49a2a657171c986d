"""The SMPL body model: T(β, θ) = T̄ + B_S(β) + B_P(θ), posed by linear blend skinning
(the skinning math itself is :mod:`cape_lite.body.lbs`; its names are re-exported here).

Taught step by step in ``notebooks/01_smpl_from_scratch.ipynb``; this module is the version
every later chapter uses. CAPE's clothing layer enters as ``displacements``: added in the
canonical pose after the pose blend shapes and before skinning (CAPE Eq. 3–4), so
``body(betas, pose, displacements=D)`` is the clothed person.

Loads the shipped open bodies by name (``openbody-7k``, ``openbody-2k``), any SMPL-format
``.npz``, or a real SMPL ``.pkl`` (old chumpy pickles included, through a restricted
unpickler that never imports chumpy or anything else unexpected).
"""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write_bytes, content_hash, atomic_savez
from ..config import data_path
from ..mesh.geometry import check_finite, rodrigues
from .lbs import (blend_transforms, blend_transforms_planar, lbs, pose_features, rigid_transforms, skin, skin_planar,
                  unskin)
from .smpl_files import SMPL_KEYS, BodyFileError, read_npz, read_pickle
from ..mesh.topology import topology

__all__ = [
    "JOINT_NAMES",
    "PARENTS",
    "CLOTHING_JOINTS",
    "PART_NAMES",
    "parts_of",
    "BodyModel",
    "BodyOutput",
    "load_body",
    "shipped_bodies",
    "pose_features",
    "rigid_transforms",
    "BodyFileError",
    "body_content_hash",
    "body_hash",
    "load_body_cached",
    "blend_transforms",
    "skin",
    "unskin",
    "lbs",
]

JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)
#: SMPL's kinematic tree: PARENTS[j] is the parent of joint j (−1 for the root).
PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
#: The 14 joints whose rotations condition CAPE's clothing (126 = 14 × 9 numbers).
CLOTHING_JOINTS = (1, 2, 3, 4, 5, 6, 9, 12, 13, 14, 16, 17, 18, 19)
#: Body part labels carried per vertex by the open bodies (``part_labels`` indexes this).
PART_NAMES = ("head", "neck", "torso", "pelvis", "upper_arm", "forearm", "hand", "thigh", "shin", "foot")


def parts_of(*names: str) -> list[int]:
    """The part labels (indices into :data:`PART_NAMES`) of body parts named, e.g.
    ``np.isin(body.part_labels, parts_of("thigh", "shin"))``: parts by name, never by number."""
    bad = [n for n in names if n not in PART_NAMES]
    if bad:
        raise ValueError(f"unknown body parts {bad}: expected names from {list(PART_NAMES)}")
    return [PART_NAMES.index(n) for n in names]


# --------------------------------------------------------------------------------------
# the pure functions of SMPL (notebook 01 rebuilds each of them)
# --------------------------------------------------------------------------------------

@dataclass
class BodyOutput:
    """What ``BodyModel.forward`` returns (B = batch, N = vertices).

    vertices: (B, N, 3) posed (clothed, when displacements were given) vertices, with transl.
    joints: (B, 24, 3) posed joints, with transl.
    canonical_vertices: (B, N, 3) T̄ + B_S + B_P (+ D): the canonical-pose mesh that is skinned.
    rest_joints: (B, 24, 3) J(β), the joints of the shaped body in the zero pose.
    vertex_transforms_3x4: (B, N, 3, 4) each vertex's blended skinning transform Σ_j w_ij A_j
        (without transl; a transposed view of the (B, N, 4, 3) tensor the skinning used, so it
        costs nothing extra — use ``.reshape``/``.contiguous()`` rather than ``.view`` on it);
        ``vertex_transforms`` gives the 4 × 4 homogeneous form, built on demand.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    canonical_vertices: torch.Tensor
    rest_joints: torch.Tensor
    vertex_transforms_3x4: torch.Tensor

    @property
    def vertex_transforms(self) -> torch.Tensor:
        """(B, N, 4, 4) per-vertex skinning transforms (homogeneous form, without transl)."""
        T = self.vertex_transforms_3x4
        bottom = torch.zeros(*T.shape[:-2], 1, 4, dtype=T.dtype, device=T.device)
        bottom[..., 0, 3] = 1
        return torch.cat([T, bottom], dim=-2)


# --------------------------------------------------------------------------------------
# the module
# --------------------------------------------------------------------------------------

class BodyModel(torch.nn.Module):
    """SMPL-format body model (a ``torch.nn.Module``: ``.to(device)``, ``.double()`` work).

    Buffers: v_template (N, 3), faces (F, 3), shapedirs (N, 3, S), posedirs (207, N·3),
    J_regressor (24, N), weights (N, 24). ``meta`` holds the file's metadata (for the open
    bodies: source versions, build statistics, content hash, licence).
    Taught in notebook 01.
    """

    def __init__(self, v_template, faces, shapedirs, posedirs, J_regressor, weights,
                 parents=PARENTS, part_labels=None, meta=None, name="body", dtype=torch.float32):
        super().__init__()
        v_template = np.asarray(v_template, dtype=np.float64)
        N = v_template.shape[0]
        shapedirs = np.asarray(shapedirs, dtype=np.float64)
        posedirs = np.asarray(posedirs, dtype=np.float64)
        J_regressor = np.asarray(J_regressor, dtype=np.float64)
        weights = np.asarray(weights, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        _check_layout(N, faces, shapedirs, posedirs, J_regressor, weights, len(parents))
        row_sums = weights.sum(1, keepdims=True)
        if np.abs(row_sums - 1).max() > 1e-3:
            raise BodyFileError(f"skinning weights must sum to 1 per vertex; rows sum to {row_sums.min():.4f}…{row_sums.max():.4f}")
        weights = weights / row_sums  # exact partition of unity (files store float32)
        if posedirs.ndim == 3:  # SMPL files store (N, 3, 207); matmul wants (207, N·3)
            posedirs = posedirs.reshape(N * 3, -1).T
        self.name = name
        self.parents = tuple(int(p) for p in parents)
        self.meta = dict(meta or {})
        self.part_labels = None if part_labels is None else np.asarray(part_labels, dtype=np.int64)
        # buffers are made in float64 and cast once, so that a float64 model keeps full precision
        f64 = torch.float64
        self.register_buffer("v_template", torch.as_tensor(v_template, dtype=f64))
        self.register_buffer("faces", torch.as_tensor(faces))
        self.register_buffer("shapedirs", torch.as_tensor(shapedirs, dtype=f64))
        self.register_buffer("posedirs", torch.as_tensor(posedirs, dtype=f64))
        self.register_buffer("J_regressor", torch.as_tensor(J_regressor, dtype=f64))
        self.register_buffer("weights", torch.as_tensor(weights, dtype=f64))
        # J(β) is linear in β: regress the template and each shape direction once, so that a
        # forward pass never multiplies the (24, N) regressor by a batch of meshes.
        self.register_buffer("J_template", torch.as_tensor(J_regressor @ v_template, dtype=f64))
        self.register_buffer("J_shapedirs", torch.as_tensor(np.einsum("jn,nks->jks", J_regressor, shapedirs), dtype=f64))
        # [B_S; B_P] stacked once: a forward pass then does both blend shapes in one matrix product
        self.register_buffer("blend_dirs", torch.cat([self.shapedirs.reshape(N * 3, -1).T, self.posedirs]), persistent=False)
        self.to(dtype)

    # ---- sizes -------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def dtype(self) -> torch.dtype:
        return self.v_template.dtype

    @property
    def device(self) -> torch.device:
        return self.v_template.device

    @property
    def topology(self):
        """The mesh's connectivity (edges, adjacency, neighbourhoods), computed once:
        :class:`cape_lite.mesh.topology.MeshTopology`."""
        return topology(self.faces, self.num_vertices)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, vertices={self.num_vertices}, faces={self.faces.shape[0]}, betas={self.num_betas}"

    # ---- input checks ------------------------------------------------------------------
    def _tensor(self, name, x, shape_desc):
        if not isinstance(x, torch.Tensor):
            x = torch.as_tensor(np.asarray(x), device=self.device)
            if x.is_floating_point():
                x = x.to(self.dtype)
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor {shape_desc}, got dtype {x.dtype}")
        if x.dtype != self.dtype:
            raise TypeError(f"{name} has dtype {x.dtype} but the body model is {self.dtype}; "
                            f"convert one of them (e.g. body.to(torch.{str(x.dtype).split('.')[-1]}))")
        if x.device != self.device:
            raise ValueError(f"{name} is on {x.device} but the body model is on {self.device}")
        check_finite(name, x)
        return x

    def _check_inputs(self, betas, pose, transl=None, displacements=None):
        J = self.num_joints
        pose = self._tensor("pose", pose, f"(B, {J * 3}) or (B, {J}, 3)")
        if pose.ndim == 2 and pose.shape[1] == J * 3:
            pose = pose.reshape(-1, J, 3)
        if pose.ndim != 3 or pose.shape[1:] != (J, 3):
            raise ValueError(f"pose must have shape (B, {J * 3}) or (B, {J}, 3) (axis-angle per joint), got {tuple(pose.shape)}")
        B = pose.shape[0]
        if betas is None:  # the average shape
            betas = torch.zeros(1, self.num_betas, dtype=self.dtype, device=self.device)
        betas = self._tensor("betas", betas, f"(B, ≤{self.num_betas})")
        if betas.ndim != 2 or betas.shape[1] > self.num_betas or betas.shape[0] not in (1, B):
            share = "" if B == 1 else " (or (1, k) to share one shape)"
            raise ValueError(f"betas must have shape ({B}, k) with k ≤ {self.num_betas}{share}, got {tuple(betas.shape)}")
        if betas.shape[1] < self.num_betas:  # fewer coefficients: the rest are zero
            betas = torch.nn.functional.pad(betas, (0, self.num_betas - betas.shape[1]))
        betas = betas.expand(B, -1)
        if transl is not None:
            transl = self._tensor("transl", transl, "(B, 3)")
            if transl.shape != (B, 3):
                raise ValueError(f"transl must have shape ({B}, 3), got {tuple(transl.shape)}")
        if displacements is not None:
            displacements = self._tensor("displacements", displacements, f"(B, {self.num_vertices}, 3)")
            if displacements.shape != (B, self.num_vertices, 3):
                raise ValueError(f"displacements must have shape ({B}, {self.num_vertices}, 3) on this body's topology, "
                                 f"got {tuple(displacements.shape)}")
        return betas, pose, transl, displacements

    # ---- SMPL --------------------------------------------------------------------------
    def shaped(self, betas: torch.Tensor) -> torch.Tensor:
        """T̄ + B_S(β): the shaped body in the zero pose, (B, N, 3)."""
        return self.v_template + torch.einsum("bs,nks->bnk", betas, self.shapedirs)

    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        """J(β) = J_regressor · (T̄ + B_S(β)), (B, 24, 3), computed without the full mesh."""
        return self.J_template + torch.einsum("bs,jks->bjk", betas, self.J_shapedirs)

    def forward(self, betas, pose, transl=None, displacements=None) -> BodyOutput:
        """Pose a batch of bodies.

        betas (B, S) shape coefficients (fewer than S columns: the rest are zero; (1, S) is
        shared by the batch; None: the average shape); pose (B, 72) or (B, 24, 3) axis-angle, joint 0 the global
        orientation; transl (B, 3); displacements (B, N, 3) clothing offsets in the canonical
        pose (CAPE's S_clo). Returns a :class:`BodyOutput`.
        """
        betas, pose, transl, displacements = self._check_inputs(betas, pose, transl, displacements)
        B, N = pose.shape[0], self.num_vertices
        rotmats = rodrigues(pose)
        # Everything per vertex is computed "planar" — x, y, z (and the 12 numbers of each blended
        # transform) as separate contiguous rows of N — so that skinning is nine fused
        # multiply-adds over (B, N) rows instead of B·N tiny 3 × 3 matrix products.
        template, dirs, weights_t = _planar_buffers(self)
        # shape and pose blend shapes in one matrix product: [β, f(θ)] · [B_S; B_P], → (B, 3, N)
        coeffs = torch.cat([betas, pose_features(rotmats)], dim=1)
        canonical = torch.addmm(template, coeffs, dirs).view(B, 3, N)
        if displacements is not None:
            canonical = canonical + displacements.transpose(1, 2)
        rest_joints = self.rest_joints(betas)
        joints, A = rigid_transforms(rotmats, rest_joints, self.parents)
        T = blend_transforms_planar(weights_t, A)                    # (B, 3, 4, N)
        vertices = skin_planar(canonical, T).transpose(1, 2)
        if transl is not None:
            vertices = vertices + transl[:, None]
            joints = joints + transl[:, None]
        # (B, N, 3) contiguous vertices; the canonical mesh and the transforms as views of the planar tensors
        return BodyOutput(vertices.contiguous(), joints, canonical.transpose(1, 2), rest_joints, T.permute(0, 3, 1, 2))

    def unpose(self, posed_vertices, pose, betas, transl=None) -> torch.Tensor:
        """Bring posed vertices (B, N, 3), on this body's topology, back to the canonical pose.

        Applies the exact inverse of each vertex's blended transform Σ_j w_ij A_j(θ, β): this
        is how a clothed scan registered to the body becomes canonical displacements,
        ``D = body.unpose(scan, pose, betas) − body(betas, pose).canonical_vertices``.
        """
        betas, pose, transl, _ = self._check_inputs(betas, pose, transl)
        posed = self._tensor("posed_vertices", posed_vertices, f"(B, {self.num_vertices}, 3)")
        if posed.shape != (pose.shape[0], self.num_vertices, 3):
            raise ValueError(f"posed_vertices must have shape ({pose.shape[0]}, {self.num_vertices}, 3), got {tuple(posed.shape)}")
        _, A = rigid_transforms(rodrigues(pose), self.rest_joints(betas), self.parents)
        if transl is not None:
            posed = posed - transl[:, None]
        return unskin(posed, blend_transforms(self.weights, A))

    def pose_blend_shapes(self, pose) -> torch.Tensor:
        """SMPL's pose blend shapes B_P(θ): pose (B, 72) or (B, 24, 3), array or tensor →
        (B, N, 3) float64 on the CPU (what packing a dataset needs, whatever the body's dtype),
        ``pose_features(rodrigues(θ)) @ posedirs``."""
        p = torch.as_tensor(np.asarray(pose, dtype=np.float64)).reshape(-1, self.num_joints, 3)
        feats = pose_features(rodrigues(p))
        return (feats @ self.posedirs.detach().to("cpu", torch.float64)).reshape(p.shape[0], self.num_vertices, 3)

    @property
    def content_hash(self) -> str:
        """The identity of this body that datasets and checkpoints record: see :func:`body_hash`."""
        return body_hash(self)

    # ---- I/O ---------------------------------------------------------------------------
    def smpl_dict(self) -> dict:
        """The model as SMPL's own key layout, float64 numpy arrays."""
        N = self.num_vertices
        return {
            "v_template": self.v_template.double().cpu().numpy(),
            "f": self.faces.cpu().numpy().astype(np.uint32),
            "shapedirs": self.shapedirs.double().cpu().numpy(),
            "posedirs": self.posedirs.double().cpu().numpy().T.reshape(N, 3, -1),
            "J_regressor": self.J_regressor.double().cpu().numpy(),
            "weights": self.weights.double().cpu().numpy(),
            "kintree_table": np.array([[p if p >= 0 else 2**32 - 1 for p in self.parents],
                                       list(range(self.num_joints))], dtype=np.int64),
        }

    def export_smpl_pickle(self, path) -> Path:
        """Write the model as an SMPL pickle (plain numpy arrays) that ``smplx`` loads:
        ``smplx.create(folder, model_type="smpl", gender="neutral", vertex_ids=...)`` reads
        ``<folder>/smpl/SMPL_NEUTRAL.pkl``. Written atomically."""
        return atomic_write_bytes(path, pickle.dumps(self.smpl_dict(), protocol=2))

    def save_npz(self, path) -> Path:
        """Write the model as an SMPL-key ``.npz`` (atomically), with part labels and metadata."""
        d = self.smpl_dict()
        extra = {"meta": np.array(json.dumps(self.meta))}
        if self.part_labels is not None:
            extra["part_labels"] = self.part_labels.astype(np.uint8)
        return atomic_savez(path, **d, **extra)


def _planar_buffers(body: "BodyModel"):
    """The template (1, 3N), the stacked blend directions (S + 207, 3N) with x, y, z as separate
    blocks of N, and the transposed skinning weights (J, N): the layouts ``BodyModel.forward``
    computes in. Made once per body, dtype and device (a cheap key check per call), so that
    ``.to()`` / ``.double()`` keep working."""
    key = (body.blend_dirs.data_ptr(), body.blend_dirs.dtype, body.blend_dirs.device,
           body.weights.data_ptr(), body.v_template.data_ptr())
    cache = body.__dict__.get("_planar")
    if cache is None or cache[0] != key:
        N = body.num_vertices
        with torch.inference_mode(False), torch.no_grad():   # normal tensors even when first made under inference_mode
            dirs = body.blend_dirs.reshape(-1, N, 3).permute(0, 2, 1).reshape(-1, 3 * N).contiguous()
            template = body.v_template.T.reshape(1, 3 * N).contiguous()
            weights_t = body.weights.T.contiguous()
        cache = (key, (template, dirs, weights_t))
        body.__dict__["_planar"] = cache
    return cache[1]


HASHED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights")


def body_content_hash(data: dict) -> str:
    """sha256 of a body's arrays (float keys as float64, faces as int64): the identity of a
    body that datasets and caches built on it record and check."""
    arrays = {k: np.asarray(data[k], dtype=np.int64 if k == "f" else np.float64) for k in HASHED_KEYS}
    return content_hash(arrays)


def body_hash(body: "BodyModel") -> str:
    """The identity of a body that a dataset or a checkpoint records: ``body_content_hash`` of
    the model's arrays rounded to float32.

    Taken from the model's buffers (so any ``BodyModel`` has one, real SMPL and hand-built
    ones included) and rounded to float32, so that a float32 and a float64 copy of one body
    agree. (It differs from the ``content_hash`` in an open body file's meta, which hashes
    the file's arrays before ``BodyModel`` renormalises the skinning weights.)"""
    d = body.smpl_dict()
    return body_content_hash({k: (v if k == "f" else np.asarray(v, dtype=np.float32)) for k, v in d.items()})


def _check_layout(N, faces, shapedirs, posedirs, J_regressor, weights, J):
    def bad(name, expected, got):
        raise BodyFileError(f"{name} must have shape {expected}, got {tuple(got.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        bad("f (faces)", "(F, 3)", faces)
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise BodyFileError(f"faces index vertices outside 0…{N - 1}")
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != (N, 3):
        bad("shapedirs", f"({N}, 3, S)", shapedirs)
    if not (posedirs.shape == (N, 3, (J - 1) * 9) or posedirs.shape == ((J - 1) * 9, N * 3)):
        bad("posedirs", f"({N}, 3, {(J - 1) * 9})", posedirs)
    if J_regressor.shape != (J, N):
        bad("J_regressor", f"({J}, {N})", J_regressor)
    if weights.shape != (N, J):
        bad("weights", f"({N}, {J})", weights)
    for name, a in (("shapedirs", shapedirs), ("posedirs", posedirs), ("J_regressor", J_regressor), ("weights", weights)):
        if not np.isfinite(a).all():
            raise BodyFileError(f"{name} contains NaN or infinite values")


def shipped_bodies() -> list[str]:
    """Names of the bodies shipped in ``data_samples/body/``."""
    return sorted(p.stem for p in data_path("body").glob("*.npz"))


def load_body(name_or_path="openbody-7k", device=None, dtype=torch.float32) -> BodyModel:
    """Load a body: a shipped name (``openbody-7k``, ``openbody-2k``), an SMPL-format ``.npz``
    or an SMPL ``.pkl`` (real SMPL files included). Returns a :class:`BodyModel`."""
    if isinstance(dtype, str):
        if dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be torch.float32 or torch.float64 (or 'float32' / 'float64'), got {dtype!r}")
        dtype = getattr(torch, dtype)
    p = Path(name_or_path)
    looks_like_path = bool(p.suffix) or len(p.parts) > 1
    if not looks_like_path and (data_path("body") / f"{name_or_path}.npz").exists():
        p = data_path("body") / f"{name_or_path}.npz"
    if not p.exists():
        if looks_like_path:
            raise FileNotFoundError(f"body file not found: {p.resolve()} (expected an SMPL-format .npz or .pkl file)")
        raise FileNotFoundError(f"no body named {str(name_or_path)!r}: expected one of {shipped_bodies()} "
                                "or the path of an SMPL-format .npz / .pkl file")
    if p.is_dir():
        raise BodyFileError(f"{p} is a folder: expected an SMPL-format .npz or .pkl file (e.g. {p}/SMPL_NEUTRAL.pkl)")
    if p.suffix == ".pkl":
        data = read_pickle(p)
    elif p.suffix == ".npz":
        data = read_npz(p)
    else:
        raise BodyFileError(f"{p}: expected an SMPL-format .npz or .pkl file")
    missing = [k for k in SMPL_KEYS if k not in data]
    if missing:
        raise BodyFileError(f"{p} lacks the SMPL keys {missing} (expected {list(SMPL_KEYS)})")
    meta = {}
    if "meta" in data:
        meta = json.loads(str(data["meta"]))
    parents = np.asarray(data["kintree_table"], dtype=np.int64)[0].copy()
    parents[parents >= len(parents)] = -1  # SMPL stores the root's parent as 2³²−1
    parents[0] = -1
    for k in ("shapedirs", "posedirs", "J_regressor", "weights", "v_template"):
        data[k] = np.asarray(data[k], dtype=np.float64)
    if meta.get("content_hash"):
        got = body_content_hash(data)
        if got != meta["content_hash"]:
            raise BodyFileError(f"{p}: content hash mismatch (file {got[:12]}…, metadata {meta['content_hash'][:12]}…): "
                                "the arrays were changed after the file was built")
    body = BodyModel(data["v_template"], np.asarray(data["f"], dtype=np.int64), data["shapedirs"], data["posedirs"],
                     data["J_regressor"], data["weights"], parents=tuple(parents.tolist()),
                     part_labels=data.get("part_labels"), meta=meta, name=p.stem, dtype=dtype)
    return body.to(device=device or "cpu")


_BODY_CACHE: dict = {}


def load_body_cached(name: str) -> BodyModel:
    """:func:`load_body` once per name (float32, CPU) for the whole process: datasets, networks
    and checkpoints on the same body share one model. Treat it as read-only."""
    if name not in _BODY_CACHE:
        _BODY_CACHE[name] = load_body(name)
    return _BODY_CACHE[name]
