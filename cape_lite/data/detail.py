"""Metrics that see detail — what the paper claims its discriminator, edge loss and residual
blocks keep — next to the mean per-vertex error, which rewards smooth averages.

A displacement field on the mesh splits into graph frequencies: the eigenvectors of the
normalised graph Laplacian L = I − D^−½ W D^−½ (eigenvalues λ in [0, 2]); small λ are smooth
modes (looseness, length), large λ vary from vertex to vertex (folds, creases).
``notebooks/02_clothing_as_displacements.ipynb`` measures the data with it
(:func:`cape_lite.data.synthcape.detail_measures`); measuring the models with it is the next step of
the model-fidelity work.

* :class:`SpectralBasis` — the eigenbasis of a mesh (dense ``eigh``: ~1–2 s at 2k vertices,
  cached per mesh), the projection of fields onto it, and the split at a cut-off λ;
* :func:`highpass_share` — the share of a set of fields' variation (per-vertex mean removed)
  above the cut-off;
* :func:`band_errors` — a reconstruction's error in the low and the high band, in mm;
* :func:`normal_error_deg` — the angle between the clothed surfaces' vertex normals, which a
  fold changes even where positions barely do.
"""
from __future__ import annotations

import numpy as np
import torch

from ..mesh.geometry import vertex_normals
from ..mesh.topology import topology

__all__ = ["HIGHPASS_CUTOFF", "SpectralBasis", "spectral_basis", "highpass_share", "band_errors", "normal_error_deg"]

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


def spectral_basis(faces, num_vertices: int | None = None) -> SpectralBasis:
    """:class:`SpectralBasis` of a mesh, computed once per face array in this process."""
    key = id(topology(faces, num_vertices))
    if key not in _BASES:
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
