"""A triangle mesh's connectivity, computed once: unique edges, how many faces share each edge,
the vertex adjacency and k-ring neighbourhoods (in the manner of pytorch3d's ``Meshes``, which
computes its edges once and keeps them).

Every module that needs edges or neighbours asks :func:`topology` (cached per face array), so
there is one definition of an edge in the library. Taught in
``notebooks/03_graph_convolutions.ipynb`` (the mesh graph).
"""
from __future__ import annotations

import hashlib
from functools import cached_property

import numpy as np
import scipy.sparse as sp

__all__ = ["MeshTopology", "mesh_key", "topology"]


class MeshTopology:
    """Connectivity of faces (F, 3) over ``num_vertices`` vertices (default: max index + 1).
    Properties are computed on first use and kept."""

    def __init__(self, faces, num_vertices: int | None = None):
        f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces)
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and not np.issubdtype(f.dtype, np.integer)):
            raise ValueError(f"faces must be an (F, 3) integer array, got shape {f.shape} dtype {f.dtype}")
        self.faces = np.array(f, dtype=np.int64, order="C", copy=True)  # our own copy, read-only
        self.faces.setflags(write=False)
        n = int(self.faces.max() + 1) if self.faces.size else 0
        self.num_vertices = n if num_vertices is None else int(num_vertices)
        if self.num_vertices < n:
            raise ValueError(f"faces index vertex {n - 1} but num_vertices is {self.num_vertices}")

    @cached_property
    def _edges_and_counts(self):
        f = self.faces
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        edges, counts = np.unique(e, axis=0, return_counts=True)
        edges.setflags(write=False)
        return edges.astype(np.int64), counts

    @property
    def edges(self) -> np.ndarray:
        """Unique undirected edges (E, 2) int64, i < j, sorted."""
        return self._edges_and_counts[0]

    @property
    def edge_face_counts(self) -> np.ndarray:
        """(E,) how many faces share each edge: 1 on a boundary, 2 inside, > 2 non-manifold."""
        return self._edges_and_counts[1]

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """Symmetric 0/1 vertex adjacency W (N, N), float64 CSR."""
        e, n = self.edges, self.num_vertices
        W = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
        return W.tocsr()

    @cached_property
    def degree(self) -> np.ndarray:
        """(N,) number of neighbours of each vertex."""
        return np.asarray(self.adjacency.sum(1)).ravel().astype(np.int64)

    def neighbours(self, rings: int = 1) -> list[np.ndarray]:
        """Each vertex's ``rings``-ring neighbourhood (itself included), as sorted index arrays."""
        if rings < 0:
            raise ValueError(f"rings must be ≥ 0, got {rings}")
        A = (self.adjacency + sp.eye(self.num_vertices, format="csr")) > 0
        R = sp.eye(self.num_vertices, format="csr") > 0
        for _ in range(rings):
            R = (R @ A) > 0
        R = R.tocsr()
        return [R.indices[R.indptr[i]:R.indptr[i + 1]].copy() for i in range(self.num_vertices)]


_CACHE: dict = {}


def mesh_key(faces, num_vertices: int | None = None) -> tuple:
    """A content key of a mesh's connectivity: equal for equal face arrays (and vertex counts),
    whatever object holds them — what every per-mesh cache of the package is keyed by."""
    f = np.ascontiguousarray(np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces))
    if num_vertices is None and f.ndim == 2 and f.size:
        num_vertices = int(f.max()) + 1
    return hashlib.sha1(f.tobytes()).hexdigest(), f.shape, str(f.dtype), num_vertices


def topology(faces, num_vertices: int | None = None) -> MeshTopology:
    """The :class:`MeshTopology` of a face array, computed once per distinct (faces,
    num_vertices) in this process."""
    key = mesh_key(faces, num_vertices)
    if key not in _CACHE:
        if len(_CACHE) > 64:
            _CACHE.clear()
        f = np.ascontiguousarray(np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces))
        _CACHE[key] = MeshTopology(f, key[3])
    return _CACHE[key]
