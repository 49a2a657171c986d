"""Graph convolutions on meshes: the mesh graph, its normalised Laplacian, Chebyshev
convolution, the layers that apply CoMA's down/up-sampling matrices (built by
:mod:`cape_lite.mesh.mesh_sampling`) and CAPE's residual blocks.

Taught in ``notebooks/03_graph_convolutions.ipynb``.

Conventions (CoMA, CAPE, PyG's ``ChebConv`` with ``normalization='sym'``, ``lambda_max=2``):
L = I − D^−½ W D^−½ has eigenvalues in [0, 2]; rescaled with λ_max = 2 it is L̃ = L − I =
−D^−½ W D^−½. A Chebyshev convolution with K terms is Σ_{k<K} T_k(L̃) X Θ_k with T_0 = X,
T_1 = L̃X, T_k = 2 L̃ T_{k−1} − T_{k−2}: a K−1-hop filter. Features are (B, N, F), batch first.
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from .topology import topology

__all__ = [
    "MeshGraphError",
    "check_mesh",
    "adjacency",
    "laplacian",
    "scaled_laplacian",
    "to_torch_sparse",
    "sparse_matmul",
    "ChebConv",
    "Pool",
    "Unpool",
    "ResBlock",
]


class MeshGraphError(ValueError):
    """A mesh that cannot be turned into a graph: unreferenced or duplicate vertices,
    non-manifold edges, bad face indices."""


# --------------------------------------------------------------------------------------
# the graph
# --------------------------------------------------------------------------------------

def check_mesh(vertices, faces, allow_boundary: bool = True) -> None:
    """Raise :class:`MeshGraphError` naming the problem when a triangle mesh is unfit for a
    mesh graph: faces not (F, 3) integers in range, degenerate faces (a repeated index),
    unreferenced or duplicate (coincident) vertices, edges shared by more than two faces."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshGraphError(f"vertices must have shape (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise MeshGraphError(f"faces must be an (F, 3) integer array, got shape {f.shape} dtype {f.dtype}")
    n = len(v)
    if f.size and (f.min() < 0 or f.max() >= n):
        raise MeshGraphError(f"faces index vertices outside 0…{n - 1}")
    if ((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any():
        raise MeshGraphError("degenerate faces: a face repeats a vertex index")
    unused = np.setdiff1d(np.arange(n), f.ravel())
    if len(unused):
        raise MeshGraphError(f"{len(unused)} unreferenced vertices (first: {unused[:5].tolist()}); "
                             "remove them first (e.g. trimesh's remove_unreferenced_vertices)")
    _, inverse, counts = np.unique(np.round(v, 9), axis=0, return_inverse=True, return_counts=True)
    if (counts > 1).any():
        dup = np.where(counts[inverse.ravel()] > 1)[0]
        raise MeshGraphError(f"{len(dup)} duplicate vertices share a position (first: {dup[:4].tolist()}); "
                             "merge them first (e.g. trimesh's merge_vertices)")
    ecount = topology(f, n).edge_face_counts
    if (ecount > 2).any():
        raise MeshGraphError(f"non-manifold mesh: {(ecount > 2).sum()} edges are shared by more than two faces")
    if not allow_boundary and (ecount == 1).any():
        raise MeshGraphError(f"open mesh: {(ecount == 1).sum()} boundary edges")


def adjacency(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """Symmetric 0/1 adjacency W (N, N) of the mesh's edges, as scipy CSR (a copy of the cached
    :func:`cape_lite.mesh.topology.topology`'s)."""
    return topology(faces, num_vertices).adjacency.copy()


def laplacian(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """Normalised graph Laplacian L = I − D^−½ W D^−½ (scipy CSR, float64)."""
    W = adjacency(faces, num_vertices)
    d = np.asarray(W.sum(1)).ravel()
    if (d == 0).any():
        raise MeshGraphError(f"{(d == 0).sum()} isolated vertices (degree 0)")
    Dm = sp.diags(1 / np.sqrt(d))
    return (sp.eye(W.shape[0]) - Dm @ W @ Dm).tocsr()


def scaled_laplacian(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """L̃ = 2L/λ_max − I with λ_max = 2, i.e. L − I = −D^−½ W D^−½, whose spectrum is in
    [−1, 1] where Chebyshev polynomials are bounded."""
    L = laplacian(faces, num_vertices)
    return (L - sp.eye(L.shape[0])).tocsr()


def to_torch_sparse(M: sp.spmatrix, layout: str = "csr", dtype=torch.float32, device=None) -> torch.Tensor:
    """A scipy sparse matrix as a torch sparse tensor (``layout``: 'csr' or 'coo')."""
    M = M.tocsr() if layout == "csr" else M.tocoo()
    if layout == "csr":
        with warnings.catch_warnings():  # "sparse CSR support is in beta": it is what we want here
            warnings.simplefilter("ignore", UserWarning)
            t = torch.sparse_csr_tensor(torch.as_tensor(M.indptr, dtype=torch.int64), torch.as_tensor(M.indices, dtype=torch.int64),
                                        torch.as_tensor(M.data, dtype=dtype), size=M.shape, check_invariants=True)
    else:
        t = torch.sparse_coo_tensor(np.vstack([M.row, M.col]), torch.as_tensor(M.data, dtype=dtype), size=M.shape).coalesce()
    return t.to(device) if device is not None else t


class _SparseMatmul(torch.autograd.Function):
    """Y = M X for a constant sparse M, with the backward Mᵀ G done by a second, stored CSR
    matrix (Mᵀ, or M itself when symmetric) instead of autograd's sparse transpose."""

    @staticmethod
    def forward(ctx, M, Mt, X):
        ctx.Mt = Mt
        with torch.autocast(X.device.type, enabled=False):  # no low-precision sparse kernels
            return torch.sparse.mm(M, X) if M.layout != torch.strided else M @ X

    @staticmethod
    def backward(ctx, G):
        Mt = ctx.Mt
        G = G.to(Mt.dtype)
        with torch.autocast(G.device.type, enabled=False):
            return None, None, (torch.sparse.mm(Mt, G) if Mt.layout != torch.strided else Mt @ G)


def sparse_matmul(M: torch.Tensor, X: torch.Tensor, Mt: torch.Tensor | None = None) -> torch.Tensor:
    """M (N, N') · X (N', C) for a constant sparse M; ``Mt`` = Mᵀ for the backward (defaults to
    M, right for symmetric matrices such as L̃). Under mixed precision X is cast to M's dtype:
    torch has no bf16 / fp16 sparse CSR product, and the sparse sums are where low precision hurts."""
    if X.dtype != M.dtype:
        X = X.to(M.dtype)
    return _SparseMatmul.apply(M, M if Mt is None else Mt, X)


def _check_features(x: torch.Tensor, n: int, what: str):
    if x.ndim != 3:
        raise ValueError(f"{what} expects features of shape (B, N, F), got {tuple(x.shape)}")
    if x.shape[1] != n:
        raise ValueError(f"{what} is built for a graph of {n} vertices but got features with N = {x.shape[1]} "
                         f"(shape {tuple(x.shape)}); use the layer of this mesh level")


class ChebConv(nn.Module):
    """Chebyshev graph convolution Σ_{k<K} T_k(L̃) X Θ_k + b on (B, N, F) features.

    Each Chebyshev order is one sparse–dense product of L̃ (N × N, CSR) with all features laid
    out as (N, B·F); each order's weight matrix Θ_k is applied to its term in that layout and
    the K products are summed. Equals ``torch_geometric.nn.ChebConv(in, out, K, normalization='sym')``
    with ``lambda_max=2`` (tests copy weights across). Taught in notebook 03.

    laplacian: L̃ as a scipy sparse matrix, or ``faces`` of the mesh (then L̃ is built).
    """

    def __init__(self, in_channels: int, out_channels: int, K: int, laplacian=None, faces=None,
                 num_vertices: int | None = None, bias: bool = True):
        super().__init__()
        if K < 1:
            raise ValueError(f"K (the number of Chebyshev terms) must be ≥ 1, got {K}")
        if laplacian is None:
            if faces is None:
                raise ValueError("ChebConv needs the scaled Laplacian or the mesh faces")
            laplacian = scaled_laplacian(faces, num_vertices)
        self.in_channels, self.out_channels, self.K = in_channels, out_channels, K
        self.num_vertices = laplacian.shape[0]
        # L̃ is kept in float64; a copy per (dtype, device) of the features is made once and reused
        self.register_buffer("L", to_torch_sparse(laplacian, "csr", torch.float64), persistent=False)
        self._cast = {}
        self.weight = nn.Parameter(torch.empty(K, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.xavier_uniform_(self.weight.view(K * in_channels, out_channels))

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, K={self.K}, N={self.num_vertices}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_features(x, self.num_vertices, "ChebConv")
        B, N, F = x.shape
        if F != self.in_channels:
            raise ValueError(f"ChebConv was built for in_channels = {self.in_channels} features per vertex but got "
                             f"F = {F} (shape {tuple(x.shape)})")
        W = self.weight
        out = x @ W[0]  # T_0(L̃) X = X: applied in the input's own (B, N, F) layout
        if self.K > 1:
            L = _as(self.L, x, self._cast)
            # (B, N, F) → (N, B·F): one sparse product per order serves the whole batch; each
            # term's weights are applied in that layout and summed (addmm), so the K terms are
            # never stacked and laid back out as (B, N, K·F): those two copies took a third of
            # a training step (benchmarks/bench_train.py)
            t_prev = x.transpose(0, 1).reshape(N, B * F)
            t_cur = sparse_matmul(L, t_prev)
            acc = t_cur.view(N * B, F) @ W[1]
            for k in range(2, self.K):
                t_next = 2 * sparse_matmul(L, t_cur) - t_prev
                acc = torch.addmm(acc, t_next.view(N * B, F), W[k])
                t_prev, t_cur = t_cur, t_next
            out = out + acc.view(N, B, self.out_channels).transpose(0, 1)
        return out + self.bias if self.bias is not None else out


class Pool(nn.Module):
    """Down-sampling by D (N_coarse, N_fine): (B, N_fine, F) → (B, N_coarse, F). A selection
    matrix (CoMA's D) becomes an index-select; any other sparse D a sparse product."""

    def __init__(self, D: sp.spmatrix):
        super().__init__()
        D = sp.csr_matrix(D)
        self.n_in, self.n_out = D.shape[1], D.shape[0]
        is_selection = (np.diff(D.indptr) == 1).all() and np.allclose(D.data, 1)
        self.register_buffer("index", torch.as_tensor(D.indices, dtype=torch.int64) if is_selection else None)
        self.register_buffer("D", None if is_selection else to_torch_sparse(D, "csr", torch.float64))
        self.register_buffer("Dt", None if is_selection else to_torch_sparse(D.T.tocsr(), "csr", torch.float64))
        self._cast = {}

    def forward(self, x):
        _check_features(x, self.n_in, "Pool")
        if self.index is not None:
            return x.index_select(1, self.index)
        return _apply_sparse(self.D, self.Dt, x, self._cast)

    def extra_repr(self):
        return f"{self.n_in} → {self.n_out}"


class Unpool(nn.Module):
    """Up-sampling by U (N_fine, N_coarse): (B, N_coarse, F) → (B, N_fine, F)."""

    def __init__(self, U: sp.spmatrix):
        super().__init__()
        U = sp.csr_matrix(U)
        self.n_in, self.n_out = U.shape[1], U.shape[0]
        self.register_buffer("U", to_torch_sparse(U, "csr", torch.float64))
        self.register_buffer("Ut", to_torch_sparse(U.T.tocsr(), "csr", torch.float64))
        self._cast = {}

    def forward(self, x):
        _check_features(x, self.n_in, "Unpool")
        return _apply_sparse(self.U, self.Ut, x, self._cast)

    def extra_repr(self):
        return f"{self.n_in} → {self.n_out}"


def _as(M, x, cache: dict):
    """M in the dtype (float32 for bf16 / fp16 features: there are no low-precision sparse
    kernels) and on the device of x, converted once and cached."""
    dtype = torch.float32 if x.dtype in (torch.bfloat16, torch.float16) else x.dtype
    if M.dtype == dtype and M.device == x.device:
        return M
    key = (id(M), dtype, x.device)
    if key not in cache:
        cache.clear() if len(cache) > 8 else None
        cache[key] = M.to(device=x.device, dtype=dtype)
    return cache[key]


def _apply_sparse(M, Mt, x, cache):
    B, N, F = x.shape
    M, Mt = _as(M, x, cache), _as(Mt, x, cache)
    y = sparse_matmul(M, x.permute(1, 0, 2).reshape(N, B * F), Mt)
    return y.reshape(-1, B, F).permute(1, 0, 2)


# --------------------------------------------------------------------------------------
# residual blocks
# --------------------------------------------------------------------------------------

class _ChannelNorm(nn.Module):
    """Normalisation over the channels of (B, N, F) features: 'group' (GroupNorm with up to 32
    groups, statistics over each sample's vertices, as the official release's decoder), 'batch'
    (BatchNorm, statistics over batch and vertices) or 'none'."""

    def __init__(self, channels, kind):
        super().__init__()
        self.kind = kind
        if kind == "group":
            groups = min(32, channels)
            while channels % groups:
                groups -= 1
            self.norm = nn.GroupNorm(groups, channels)
        elif kind == "batch":
            self.norm = nn.BatchNorm1d(channels)
        elif kind != "none":
            raise ValueError(f"unknown norm {kind!r}: expected 'group', 'batch' or 'none'")

    def forward(self, x):
        if self.kind == "none":
            return x
        # laid back out contiguously: the convolutions and activations after it run 10–15 % faster
        # on contiguous (B, N, C) features than on the transposed view (benchmarks/bench_train.py)
        return self.norm(x.transpose(1, 2)).transpose(1, 2).contiguous()


_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.2)}


class ResBlock(nn.Module):
    """CAPE's residual graph-convolution blocks on one mesh level (the official release has
    three; taught in notebook 03). ``variant``:

    'full' (the encoder block): y = act(norm(conv₂(act(norm(conv₁(x))))) + skip(x)), two
        K-term Chebyshev convolutions (each with a bias), skip a 1 × 1 projection (a K = 1
        graph conv without bias, i.e. a per-vertex linear map) when the channel count changes;
        the release uses no normalisation here (``norm='none'``, the default) and leaky ReLU.
    'bottleneck' (the decoder block, after GraphCMR): norm → act → 1 × 1 to C/2 → norm → act →
        conv to C/2 → norm → act → 1 × 1 to C, plus the (projected) input; GroupNorm, ReLU,
        no filter biases (GroupNorm's shift plays that part).
    'affine' (the lighter block): y = relu(conv(x)) + linear(x), one convolution and a linear
        per-vertex map of the input, no biases (the release uses it with C/2 output channels).
    The defaults (activation, norm, biases) follow the official release.
    """

    def __init__(self, in_channels, out_channels, K, laplacian, variant: str = "full", norm: str | None = None,
                 activation: str | None = None):
        super().__init__()
        if variant not in ("full", "bottleneck", "affine"):
            raise ValueError(f"unknown ResBlock variant {variant!r}: expected 'full', 'bottleneck' or 'affine'")
        # defaults as in the release: leaky ReLU (with a bias per filter) in the encoder, plain ReLU and no
        # filter biases in the decoder blocks
        activation = activation or ("leaky_relu" if variant == "full" else "relu")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}: expected one of {sorted(_ACTIVATIONS)}")
        norm = norm or ("group" if variant == "bottleneck" else "none")
        self.variant, self.act = variant, _ACTIVATIONS[activation]()
        lin = lambda i, o: ChebConv(i, o, 1, laplacian, bias=False)  # K = 1: a per-vertex linear map
        if variant == "full":
            self.conv1 = ChebConv(in_channels, out_channels, K, laplacian)
            self.norm1 = _ChannelNorm(out_channels, norm)
            self.conv2 = ChebConv(out_channels, out_channels, K, laplacian)
            self.norm2 = _ChannelNorm(out_channels, norm)
        elif variant == "bottleneck":
            mid = max(out_channels // 2, 1)
            self.norm0 = _ChannelNorm(in_channels, norm)
            self.lin1 = lin(in_channels, mid)
            self.norm1 = _ChannelNorm(mid, norm)
            self.conv = ChebConv(mid, mid, K, laplacian, bias=False)
            self.norm2 = _ChannelNorm(mid, norm)
            self.lin2 = lin(mid, out_channels)
        else:
            self.conv = ChebConv(in_channels, out_channels, K, laplacian, bias=False)
            self.affine = lin(in_channels, out_channels)
        needs_skip = variant != "affine" and in_channels != out_channels
        self.skip = lin(in_channels, out_channels) if needs_skip else nn.Identity()

    def forward(self, x):
        if self.variant == "full":
            h = self.act(self.norm1(self.conv1(x)))
            return self.act(self.norm2(self.conv2(h)) + self.skip(x))
        if self.variant == "bottleneck":
            h = self.lin1(self.act(self.norm0(x)))
            h = self.conv(self.act(self.norm1(h)))
            h = self.lin2(self.act(self.norm2(h)))
            return h + self.skip(x)
        return self.act(self.conv(x)) + self.affine(x)
