"""CoMA's mesh sampling: a chain of meshes, finest first, built by quadric-error edge
collapses that keep a subset of the vertices (D selects them), with CoMA's up-sampling U (each
fine vertex as barycentric weights of its closest point on the coarse mesh) between levels.
Computed once per mesh and cached on disk; stored whole in checkpoints (:meth:`MeshSampling.to_arrays`),
so a trained model never depends on the local decimation library. The layers that apply D and U
are :class:`cape_lite.mesh.graph.Pool` and :class:`cape_lite.mesh.graph.Unpool`. Taught in
``notebooks/03_graph_convolutions.ipynb``.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from .._io import atomic_savez
from .graph import check_mesh, scaled_laplacian
from .geometry import barycentric_closest_points
from ..config import cache_dir

__all__ = ["MeshSampling", "mesh_sampling"]



@dataclass
class MeshSampling:
    """A chain of meshes, finest first, with CoMA's sampling matrices between them.

    vertices[l] (N_l, 3), faces[l] (F_l, 3); down[l] (N_{l+1}, N_l) selects the kept vertices
    (kept[l] holds their indices in level l); up[l] (N_l, N_{l+1}) holds the barycentric
    weights of each level-l vertex's closest point on the level-l+1 mesh."""

    vertices: list
    faces: list
    kept: list
    down: list
    up: list
    factors: tuple
    key: str
    seconds: float = 0.0
    from_cache: bool = False

    @property
    def sizes(self) -> list[int]:
        return [len(v) for v in self.vertices]

    def laplacians(self) -> list[sp.csr_matrix]:
        """L̃ of every level."""
        return [scaled_laplacian(f, len(v)) for v, f in zip(self.vertices, self.faces)]

    def to_arrays(self) -> dict:
        """Everything that defines the chain as plain numpy arrays (the coarse faces included), so
        that a checkpoint or a cache file rebuilds it without re-running the decimation."""
        arrays = {"key": np.array(self.key), "factors": np.asarray(self.factors, dtype=np.float64)}
        for l in range(len(self.vertices)):
            arrays[f"v{l}"] = np.asarray(self.vertices[l], dtype=np.float64)
            arrays[f"f{l}"] = np.asarray(self.faces[l], dtype=np.int64)
        for l, (k, U) in enumerate(zip(self.kept, self.up)):
            U = U.tocsr()
            arrays[f"kept{l}"] = np.asarray(k, dtype=np.int64)
            arrays[f"U{l}_data"], arrays[f"U{l}_indices"], arrays[f"U{l}_indptr"] = U.data, U.indices, U.indptr
        return arrays

    @staticmethod
    def from_arrays(arrays, vertices=None, faces=None, seconds: float = 0.0, from_cache: bool = True) -> "MeshSampling":
        """The inverse of :meth:`to_arrays`. With ``vertices``/``faces`` of the finest mesh, the
        stored chain must have been built from exactly that mesh (same content key), else
        ValueError; the up-sampling rows are checked to be barycentric."""
        get = (lambda k: arrays[k]) if isinstance(arrays, dict) else arrays.__getitem__
        try:
            factors = tuple(float(x) for x in np.asarray(get("factors")).tolist())
            key = str(np.asarray(get("key")))
            n_levels = len(factors) + 1
            V = [np.asarray(get(f"v{l}"), dtype=np.float64) for l in range(n_levels)]
            F = [np.asarray(get(f"f{l}"), dtype=np.int64) for l in range(n_levels)]
            kept, down, up = [], [], []
            for l in range(n_levels - 1):
                k = np.asarray(get(f"kept{l}"), dtype=np.int64)
                kept.append(k)
                down.append(sp.csr_matrix((np.ones(len(k)), (np.arange(len(k)), k)), shape=(len(k), len(V[l]))))
                up.append(sp.csr_matrix((np.asarray(get(f"U{l}_data")), np.asarray(get(f"U{l}_indices")),
                                         np.asarray(get(f"U{l}_indptr"))), shape=(len(V[l]), len(V[l + 1]))))
        except KeyError as e:
            raise ValueError(f"mesh-sampling arrays lack {e}: expected the keys of MeshSampling.to_arrays()") from None
        for l in range(n_levels):  # coarse levels may be slightly non-manifold (decimation): check the layout only
            if F[l].ndim != 2 or F[l].shape[1] != 3 or (F[l].size and (F[l].min() < 0 or F[l].max() >= len(V[l]))):
                raise ValueError(f"mesh-sampling level {l}: faces must be (F, 3) indices into its {len(V[l])} vertices")
            if l < n_levels - 1 and (kept[l].max(initial=-1) >= len(V[l]) or len(kept[l]) != len(V[l + 1])):
                raise ValueError(f"mesh-sampling level {l}: kept indices do not match the next level's vertices")
        for U in up:
            _check_upsampling(U)
        if vertices is not None and faces is not None:
            want = _mesh_key(_numpy(vertices, np.float64), _numpy(faces, np.int64), factors)
            if want != key:
                raise ValueError("the stored mesh sampling was built from another mesh or other factors than the "
                                 "body's template (its content key differs)")
        return MeshSampling(V, F, kept, down, up, factors, key, seconds, from_cache)


def _numpy(x, dtype) -> np.ndarray:
    return np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=dtype)


def _mesh_key(vertices, faces, factors) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(faces, dtype=np.int64)).tobytes())
    h.update(json.dumps(list(factors)).encode())
    h.update(b"cape_lite.graph.mesh_sampling v2")
    return h.hexdigest()


def _decimate_subset(vertices, faces, factor):
    """Quadric edge collapses (fast-simplification) to about N/factor vertices; the coarse mesh
    keeps a subset of the original vertices at their original positions."""
    import fast_simplification
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _, _, collapses = fast_simplification.simplify(v, f, target_reduction=1 - 1 / factor, return_collapses=True)
    new_points, new_faces, mapping = fast_simplification.replay_simplification(v.astype(np.float32), f, collapses)
    removed = np.zeros(len(v), bool)
    removed[collapses[:, 1]] = True  # each collapse (i, j) merges j into i
    survivors = np.where(~removed)[0]
    # coarse vertex c is represented by the surviving original vertex mapped to it (if the
    # replay also merged an isolated survivor into c, the one nearest c's position wins)
    kept = np.full(len(new_points), -1, np.int64)
    best = np.full(len(new_points), np.inf)
    dist = np.linalg.norm(v[survivors] - new_points[mapping[survivors]], axis=1)
    for o, c, d in zip(survivors, mapping[survivors], dist):
        if d < best[c]:
            kept[c], best[c] = o, d
    if (kept < 0).any():
        raise RuntimeError(f"{(kept < 0).sum()} coarse vertices have no surviving original vertex")
    new_faces = np.asarray(new_faces, dtype=np.int64)
    good = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (new_faces[:, 0] != new_faces[:, 2])
    new_faces = new_faces[good]
    # near-zero-area slivers have no barycentric frame for the up-sampling: drop them
    tri = v[kept][new_faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    new_faces = new_faces[area > 1e-10]
    # collapses can leave pairs of coincident faces (a flattened "pillow"): drop both copies
    key = np.sort(new_faces, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    new_faces = new_faces[cnt[inv.ravel()] == 1]
    used = np.unique(new_faces)
    if len(used) != len(kept):  # vertices left without faces: drop them too
        remap = -np.ones(len(kept), np.int64)
        remap[used] = np.arange(len(used))
        kept, new_faces = kept[used], remap[new_faces]
    return kept, new_faces


def _upsampling(fine_vertices, coarse_vertices, coarse_faces) -> sp.csr_matrix:
    """CoMA's U: each fine vertex as barycentric weights of its closest point on the coarse mesh."""
    idx, w = barycentric_closest_points(coarse_vertices, coarse_faces, fine_vertices)
    w[w < 1e-12] = 0.0  # drop round-off weights next to a kept vertex's 1
    w /= w.sum(1, keepdims=True)
    rows = np.repeat(np.arange(len(fine_vertices)), 3)
    U = sp.coo_matrix((w.ravel(), (rows, idx.ravel())), shape=(len(fine_vertices), len(coarse_vertices)))
    U.sum_duplicates()
    U.eliminate_zeros()
    return U.tocsr()


def mesh_sampling(vertices, faces, factors=(2, 2, 2), cache: bool | str | Path = True) -> MeshSampling:
    """CoMA's mesh sampling: decimate by each factor in turn (quadric edge collapses keeping a
    subset of the vertices), with D (selection) and U (barycentric) matrices between levels.

    Cached on disk (``cape_lite.config.cache_dir()/sampling``, or the folder given as
    ``cache``), keyed by the mesh's content hash and the factors; ``cache=False`` recomputes.
    Taught in notebook 03.
    """
    t0 = time.perf_counter()
    v0, f0 = _numpy(vertices, np.float64), _numpy(faces, np.int64)
    factors = tuple(float(f) for f in factors)
    if any(f <= 1 for f in factors):
        raise ValueError(f"down-sampling factors must be > 1, got {factors}")
    check_mesh(v0, f0)
    key = _mesh_key(v0, f0, factors)
    path = None
    if cache:
        folder = Path(cache) if isinstance(cache, (str, Path)) else cache_dir() / "sampling"
        path = folder / f"{key[:24]}.npz"
        if path.exists():
            try:
                return _load_sampling(path, key, t0)
            except Exception:  # a stale or damaged cache entry is rebuilt, never trusted
                pass
    V, F, kept, down, up = [v0], [f0], [], [], []
    for factor in factors:
        k, fc = _decimate_subset(V[-1], F[-1], factor)
        vc = V[-1][k]
        D = sp.csr_matrix((np.ones(len(k)), (np.arange(len(k)), k)), shape=(len(k), len(V[-1])))
        kept.append(k)
        down.append(D)
        U = _upsampling(V[-1], vc, fc)
        _check_upsampling(U)
        up.append(U)
        V.append(vc)
        F.append(fc)
    out = MeshSampling(V, F, kept, down, up, factors, key, time.perf_counter() - t0, False)
    if path is not None:
        _save_sampling(path, out)
    return out


def _save_sampling(path: Path, s: MeshSampling):
    atomic_savez(path, **s.to_arrays())


def _load_sampling(path: Path, key: str, t0: float) -> MeshSampling:
    with np.load(path, allow_pickle=False) as z:
        if str(z["key"]) != key:
            raise ValueError("cache key mismatch")
        return MeshSampling.from_arrays(z, seconds=time.perf_counter() - t0, from_cache=True)


def _check_upsampling(U: sp.csr_matrix):
    """U must hold finite, non-negative barycentric rows that sum to 1, at most 3 per row."""
    if not np.isfinite(U.data).all() or (U.data < 0).any():
        raise ValueError("up-sampling matrix with non-finite or negative weights")
    if not np.allclose(np.asarray(U.sum(1)).ravel(), 1, atol=1e-6) or (np.diff(U.indptr) > 3).any():
        raise ValueError("up-sampling rows must be barycentric (≤ 3 weights summing to 1)")
