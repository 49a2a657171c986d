"""Benchmark ``cape_lite.mesh.graph.ChebConv`` against ``torch_geometric.nn.ChebConv`` and a dense L̃.

All implementations run one Chebyshev convolution (64 → 64 channels, K = 2 and 6) on the
mesh graph of ``openbody-7k`` (6889 vertices) at batch 16, float32, CPU, with the same
weights; before anything is timed the script asserts that they give the same outputs and the
same gradients (w.r.t. the input features, the weights and the bias), so that the tables
compare one computation.

    python benchmarks/bench_graph.py            # repeats from the profile (CAPE_LITE_PROFILE, default 'course')
    python benchmarks/bench_graph.py --quick    # 3 repeats
    python benchmarks/bench_graph.py --no-dense # leave out the dense-L̃ column (seconds a step at K = 6)

Table 1: forward + backward of ``cape_lite.mesh.graph.ChebConv`` ("ours"), PyG's ``ChebConv``
(``normalization='sym'``, ``lambda_max=2``) and the same recurrence with L̃ as a dense (N, N)
matrix. PyG is timed both ways it offers for a batch of copies of one graph: a disjoint
(B·N)-vertex graph with B shifted copies of ``edge_index`` (what ``Batch.from_data_list``
builds; column ``pyg``), and its "static graph" mode, (B, N, F) features with the one
``edge_index`` (column ``pyg-static``); the target ratio is checked against the faster.
Table 2: the sparse product L̃·X inside the same recurrence with L̃ as CSR or COO, the backward
by the symmetric L̃ (a custom autograd function, the library's way) or by autograd's own
sparse backward, and a plain ``index_select`` / ``index_add_`` gather over the edges.
Table 3: ``mesh_sampling(v, f, factors=(2, 2, 2))`` for each body: cold (a fresh cache
folder) and cached (the second call).

Times are the median over the repeats of one step (forward + backward), after warm-up; the
implementations are timed round-robin, and a line flags any whose slowest repeat took > 1.5×
its fastest (a shared machine); the header reports how busy the CPU was just before the run.
Ratios are time(other) / time(ours): > 1 means ours is faster.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))         # the shared helpers of bench_body.py

from bench_body import machine_line, print_table, time_calls  # noqa: E402

from cape_lite import load_body  # noqa: E402
from cape_lite.config import get_profile  # noqa: E402
from cape_lite.mesh.mesh_sampling import mesh_sampling  # noqa: E402
from cape_lite.mesh.graph import (ChebConv, adjacency, check_mesh, scaled_laplacian,  # noqa: E402
                             sparse_matmul, to_torch_sparse)

RTOL = 1e-4      # max |Δ| / max |reference| for outputs and every gradient (float32)
SEED = 0
BATCH, CHANNELS = 16, 64
KS = (2, 6)
TARGET = 1.5     # ours should be at least this much faster than PyG


# --------------------------------------------------------------------------------------
# implementations: each maps features x (B, N, F) to (B, N, F_out) and exposes its weight
# gradient as (K, F_in, F_out), its bias gradient as (F_out,)
# --------------------------------------------------------------------------------------

class Impl:
    def __init__(self, module: nn.Module, forward, weight_grad, bias_grad):
        self.module, self.forward, self.weight_grad, self.bias_grad = module, forward, weight_grad, bias_grad


def make_ours(conv: ChebConv) -> Impl:
    return Impl(conv, conv, lambda: conv.weight.grad, lambda: conv.bias.grad)


def copy_into_pyg(conv: ChebConv, ref) -> None:
    with torch.no_grad():
        for k in range(conv.K):
            ref.lins[k].weight.copy_(conv.weight[k].T)
        ref.bias.copy_(conv.bias)


def make_pyg(conv: ChebConv, faces, static: bool):
    try:
        from torch_geometric.nn import ChebConv as PygChebConv
    except ImportError:
        return None
    N, K = conv.num_vertices, conv.K
    ref = PygChebConv(conv.in_channels, conv.out_channels, K, normalization="sym")
    copy_into_pyg(conv, ref)
    W = adjacency(faces, N).tocoo()
    edge_index = torch.as_tensor(np.vstack([W.row, W.col]), dtype=torch.long)  # both directions
    wg = lambda: torch.stack([lin.weight.grad.T for lin in ref.lins])  # noqa: E731
    bg = lambda: ref.bias.grad  # noqa: E731
    if static:
        # PyG's static-graph mode: node_dim = −2 gathers/scatters along the vertex axis of (B, N, F)
        return Impl(ref, lambda x: ref(x, edge_index, lambda_max=2.0), wg, bg)
    cache = {}

    def forward(x):
        B, _, F = x.shape
        if B not in cache:  # B shifted copies of edge_index: one disjoint graph of B·N vertices
            offsets = (torch.arange(B) * N).view(1, B, 1)
            cache[B] = (edge_index.unsqueeze(1) + offsets).reshape(2, -1)
        return ref(x.reshape(B * N, F), cache[B], lambda_max=2.0).reshape(B, N, -1)
    return Impl(ref, forward, wg, bg)


class DenseCheb(nn.Module):
    """The library's recurrence with L̃ a dense (N, N) float32 matrix (autograd backward)."""

    def __init__(self, conv: ChebConv, laplacian):
        super().__init__()
        self.K = conv.K
        self.register_buffer("L", torch.as_tensor(laplacian.toarray(), dtype=torch.float32))
        self.weight = nn.Parameter(conv.weight.detach().clone())
        self.bias = nn.Parameter(conv.bias.detach().clone())

    def forward(self, x):
        return chebyshev(x, self.weight, self.bias, self.K, lambda t: self.L @ t)


def make_dense(conv, laplacian) -> Impl:
    d = DenseCheb(conv, laplacian)
    return Impl(d, d, lambda: d.weight.grad, lambda: d.bias.grad)


def chebyshev(x, weight, bias, K, mm):
    """ChebConv.forward's recurrence with the product L̃·t (t: (N, B·F)) replaced by ``mm``."""
    B, N, F = x.shape
    t0 = x.permute(1, 0, 2).reshape(N, B * F)
    terms = [t0]
    if K > 1:
        t1 = mm(t0)
        terms.append(t1)
        for _ in range(2, K):
            t2 = 2 * mm(t1) - t0
            terms.append(t2)
            t0, t1 = t1, t2
    T = torch.stack(terms, 0).reshape(K, N, B, F).permute(2, 1, 0, 3).reshape(B, N, K * F)
    return T @ weight.reshape(K * F, -1) + bias


# --------------------------------------------------------------------------------------
# sparse-layout variants of L̃·t for table 2
# --------------------------------------------------------------------------------------

class _SymmetricOp(torch.autograd.Function):
    """y = op(x) for a linear op with a symmetric matrix: the backward is op(g)."""

    @staticmethod
    def forward(ctx, x, op):
        ctx.op = op
        return op(x)

    @staticmethod
    def backward(ctx, g):
        return ctx.op(g), None


def layout_variants(laplacian) -> dict:
    """{name: (mm, description)}; every mm maps t (N, C) to L̃ t, differentiable in t."""
    csr = to_torch_sparse(laplacian, "csr", torch.float32)
    with warnings.catch_warnings():  # torch's "sparse invariant checks are implicitly disabled"
        warnings.simplefilter("ignore", UserWarning)
        coo = to_torch_sparse(laplacian, "coo", torch.float32)
    L = laplacian.tocoo()
    row = torch.as_tensor(L.row, dtype=torch.long)
    col = torch.as_tensor(L.col, dtype=torch.long)
    val = torch.as_tensor(L.data, dtype=torch.float32).unsqueeze(1)

    def gather(t):  # PyG's message passing by hand: x_j = t[col] · w, summed into row
        return torch.zeros_like(t).index_add_(0, row, t.index_select(0, col) * val)

    return {
        "csr + symmetric bwd": (lambda t: sparse_matmul(csr, t),
                                "the library's ChebConv: cape_lite.mesh.graph.sparse_matmul, CSR L̃, backward = L̃ g (L̃ᵀ = L̃)"),
        "coo + symmetric bwd": (lambda t: sparse_matmul(coo, t), "the same custom autograd function with a coalesced COO L̃"),
        "csr + autograd bwd": (lambda t: torch.sparse.mm(csr, t), "torch.sparse.mm(CSR L̃, t); autograd's backward forms L̃ᵀ g"),
        "coo + autograd bwd": (lambda t: torch.sparse.mm(coo, t), "torch.sparse.mm(COO L̃, t); autograd's backward forms L̃ᵀ g"),
        "gather + symmetric bwd": (lambda t: _SymmetricOp.apply(t, gather),
                                   "t.index_select(0, col) · w, index_add_ into row (PyG's message passing); backward = the same gather"),
        "gather + autograd bwd": (gather, "the same gather; autograd's backward (index_select of g, index_add_ into t's grad)"),
    }


# --------------------------------------------------------------------------------------
# checks and steps
# --------------------------------------------------------------------------------------

def leaf(x):
    return x.detach().clone().requires_grad_(True)


def step(impl: Impl, x, w):
    """One training step's work: forward, backward of Σ w·y, gradients cleared first."""
    x.grad = None
    impl.module.zero_grad(set_to_none=True)
    impl.forward(x).backward(w)


def results(impl: Impl, x0, w):
    x = leaf(x0)
    impl.module.zero_grad(set_to_none=True)
    y = impl.forward(x)
    y.backward(w)
    return {"y": y.detach(), "d/dx": x.grad, "d/dweight": impl.weight_grad(), "d/dbias": impl.bias_grad()}


def check_same(impls: dict, x0, w, what: str):
    ref = results(impls["ours"], x0, w)
    worst = {}
    for name, impl in impls.items():
        if name == "ours":
            continue
        got = results(impl, x0, w)
        for key, r in ref.items():
            rel = ((got[key] - r).abs().max() / r.abs().max()).item()
            assert rel < RTOL, f"{what}: {name} and ours disagree on {key} (relative max |Δ| {rel:.3g} ≥ {RTOL:g})"
            worst[name] = max(worst.get(name, 0.0), rel)
    return worst


# --------------------------------------------------------------------------------------
# printing
# --------------------------------------------------------------------------------------

class OthersLoad:
    """Share of the machine's CPU time used by *other* processes while a block ran: the busy
    time in /proc/stat less this process's own CPU time (None where /proc/stat is missing)."""

    def _read(self):
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
        t = os.times()
        return (sum(fields) - idle) / os.sysconf("SC_CLK_TCK"), t.user + t.system, time.perf_counter()

    def __enter__(self):
        try:
            self.start = self._read()
        except (OSError, ValueError, IndexError):
            self.start = None
        return self

    def __exit__(self, *exc):
        self.share = None
        if self.start is not None:
            busy1, own1, wall1 = self._read()
            busy0, own0, wall0 = self.start
            self.share = max(0.0, (busy1 - busy0) - (own1 - own0)) / max((wall1 - wall0) * (os.cpu_count() or 1), 1e-9)
        return False

    def line(self) -> str:
        if self.share is None:
            return ""
        warn = "  (WARNING: timings above are unreliable, rerun when idle)" if self.share > 0.15 else ""
        return f"other processes used {self.share:.0%} of the CPUs while this table ran{warn}"


def ms(seconds):
    return f"{seconds * 1e3:.1f}" if seconds >= 0.01 else f"{seconds * 1e3:.2f}"


# --------------------------------------------------------------------------------------
# the three benchmarks
# --------------------------------------------------------------------------------------

def bench_pyg_dense(faces, laplacian, N, repeats, gen, dense: bool):
    rows, noisy, checked, best = [], [], {}, {}
    names = None
    for K in KS:
        torch.manual_seed(SEED + K)
        conv = ChebConv(CHANNELS, CHANNELS, K, laplacian)
        with torch.no_grad():
            conv.bias.normal_()
        impls = {"ours": make_ours(conv)}
        for label, static in (("pyg", False), ("pyg-static", True)):
            impl = make_pyg(conv, faces, static)
            if impl is not None:
                impls[label] = impl
        if dense:
            impls["dense"] = make_dense(conv, laplacian)
        names = list(impls)
        x0 = torch.randn(BATCH, N, CHANNELS, generator=gen)
        w = torch.randn(BATCH, N, CHANNELS, generator=gen)
        checked[K] = check_same(impls, x0, w, f"K={K}")
        xs = {n: leaf(x0) for n in impls}
        res = time_calls({n: (lambda i=impl, x=xs[n]: step(i, x, w)) for n, impl in impls.items()}, repeats)
        rows.append((K, res))
        noisy += [f"K={K} {n} ({res[n][2]:.1f}×)" for n in names if res[n][2] > 1.5]
        pygs = [n for n in names if n.startswith("pyg")]
        if pygs:
            best[K] = min(pygs, key=lambda n: res[n][0])
    others = [n for n in names if n != "ours"]
    header = ["K"] + [f"{n} ms" for n in names] + [f"{n}/ours" for n in others] + ["calls/rep"]
    body = [[str(K)] + [ms(res[n][0]) for n in names] + [f"{res[n][0] / res['ours'][0]:.2f}×" for n in others]
            + ["/".join(str(res[n][1]) for n in names)] for K, res in rows]
    print_table(f"table 1: ChebConv forward + backward (d/dx, d/dweight, d/dbias), batch {BATCH}, "
                f"{CHANNELS} → {CHANNELS} channels, ms per step", header, body, noisy)
    for K in KS:
        print(f"checked K={K}: outputs and gradients agree, worst relative max |Δ| "
              + ", ".join(f"{n} {v:.1e}" for n, v in checked[K].items()))
    if best:
        verdict = []
        for K, res in rows:
            r = res[best[K]][0] / res["ours"][0]
            verdict.append(f"K={K}: {r:.2f}× vs {best[K]} ({'meets' if r >= TARGET else 'MISSES'} the ≥{TARGET}× target)")
        print("ours vs the faster PyG mode: " + "; ".join(verdict))
    else:
        print("torch_geometric is not installed (pip install torch_geometric): its columns are left out")
    return rows


def pyg_norm_cost(faces, N, repeats):
    """What PyG's ChebConv spends per call recomputing the normalised Laplacian of the batch."""
    try:
        from torch_geometric.nn import ChebConv as PygChebConv
    except ImportError:
        return None
    ref = PygChebConv(CHANNELS, CHANNELS, 2, normalization="sym")
    W = adjacency(faces, N).tocoo()
    ei = torch.as_tensor(np.vstack([W.row, W.col]), dtype=torch.long)
    eib = (ei.unsqueeze(1) + (torch.arange(BATCH) * N).view(1, BATCH, 1)).reshape(2, -1)
    norm = ref.__norm__  # PyG's own normalisation step, called at the top of every ChebConv.forward
    fns = {"disjoint": lambda: norm(eib, BATCH * N, None, "sym", 2.0, dtype=torch.float32),
           "static": lambda: norm(ei, N, None, "sym", 2.0, dtype=torch.float32)}
    res = time_calls(fns, repeats)
    return {k: v[0] for k, v in res.items()}


def bench_layouts(laplacian, N, repeats, gen, ref_conv_times):
    variants = layout_variants(laplacian)
    C = BATCH * CHANNELS
    t = torch.randn(N, C, generator=gen)
    g = torch.randn(N, C, generator=gen)
    # the product alone, t (N, B·F) → L̃ t, and its backward
    ref_y = variants["csr + symmetric bwd"][0](t)
    for name, (mm, _) in variants.items():
        tl = leaf(t)
        y = mm(tl)
        y.backward(g)
        ref_g = torch.sparse.mm(to_torch_sparse(laplacian.T.tocsr(), "csr"), g)
        for what, a, b in (("L̃t", y, ref_y), ("d/dt", tl.grad, ref_g)):
            rel = ((a - b).abs().max() / b.abs().max()).item()
            assert rel < RTOL, f"{name}: {what} differs from the CSR product (relative {rel:.3g})"
    with torch.inference_mode():
        fwd = time_calls({n: (lambda mm=mm: mm(t)) for n, (mm, _) in variants.items()}, repeats)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            fwd1 = time_calls({n: (lambda mm=mm: mm(t)) for n, (mm, _) in variants.items()}, repeats)
        finally:
            torch.set_num_threads(threads)
    tls = {n: leaf(t) for n in variants}

    def fb(mm, tl):
        tl.grad = None
        mm(tl).backward(g)
    fwdbwd = time_calls({n: (lambda mm=mm, tl=tls[n]: fb(mm, tl)) for n, (mm, _) in variants.items()}, repeats)
    # the whole convolution with each product, against the library's ChebConv
    cheb = {}
    for K in KS:
        torch.manual_seed(SEED + K)
        conv = ChebConv(CHANNELS, CHANNELS, K, laplacian)
        x0 = torch.randn(BATCH, N, CHANNELS, generator=gen)
        w = torch.randn(BATCH, N, CHANNELS, generator=gen)
        impls = {"ours": make_ours(conv)}
        for name, (mm, _) in variants.items():
            m = nn.Module()
            m.weight = nn.Parameter(conv.weight.detach().clone())
            m.bias = nn.Parameter(conv.bias.detach().clone())
            impls[name] = Impl(m, lambda x, m=m, mm=mm: chebyshev(x, m.weight, m.bias, K, mm),
                               lambda m=m: m.weight.grad, lambda m=m: m.bias.grad)
        check_same(impls, x0, w, f"layouts K={K}")
        del impls["ours"]  # = "csr + symmetric bwd" (checked equal just above); its time is table 1's
        xs = {n: leaf(x0) for n in impls}
        cheb[K] = time_calls({n: (lambda i=impl, x=xs[n]: step(i, x, w)) for n, impl in impls.items()}, repeats)
    base = "csr + symmetric bwd"
    header = (["L̃ product", "L̃t fwd 1-thread ms", "L̃t fwd ms", "L̃t fwd+bwd ms"] + [f"K={K} step ms" for K in KS]
              + [f"K={K} vs {base}" for K in KS])
    body, noisy = [], []
    for name in variants:
        body.append([name, ms(fwd1[name][0]), ms(fwd[name][0]), ms(fwdbwd[name][0])] + [ms(cheb[K][name][0]) for K in KS]
                    + [f"{cheb[K][name][0] / cheb[K][base][0]:.2f}×" for K in KS])
        for label, res in [("fwd", fwd), ("fwd+bwd", fwdbwd)] + [(f"K={K}", cheb[K]) for K in KS]:
            if res[name][2] > 1.5:
                noisy.append(f"{name} {label} ({res[name][2]:.1f}×)")
    print_table(f"table 2: the sparse product L̃ ({N}×{N}, {laplacian.nnz} non-zeros) · t ({N}×{C}) alone, and inside "
                f"the ChebConv recurrence (a step = forward + backward, batch {BATCH}, {CHANNELS} → {CHANNELS}), ms",
                header, body, noisy)
    print(f"ratios: time(variant) / time({base}), > 1 means the library's choice is faster; "
          f"'fwd' columns under torch.inference_mode, 1-thread with torch.set_num_threads(1), the others with {torch.get_num_threads()}")
    for name, (_, desc) in variants.items():
        print(f"  {name:<{max(map(len, variants))}}  {desc}")
    if ref_conv_times:
        print("the library's own ChebConv (table 1, 'ours'): "
              + ", ".join(f"K={K} {ms(t_)} ms" for K, t_ in ref_conv_times.items()))
    total = {n: sum(cheb[K][n][0] for K in KS) for n in variants}
    winner = min(total, key=total.get)
    print()
    print(f"winner (least K={'+'.join(map(str, KS))} step time): {winner}")
    sc = {n: fwd1[n][0] / fwd[n][0] for n in variants}
    print(LAYOUT_NOTE.format(
        csr_scale=sc["csr + symmetric bwd"], coo_scale=sc["coo + symmetric bwd"], threads=torch.get_num_threads(),
        csr_fb=ms(fwdbwd[base][0]), csr_f=ms(fwd[base][0]),
        csr_ag=ms(fwdbwd["csr + autograd bwd"][0]), coo_ag=ms(fwdbwd["coo + autograd bwd"][0]),
        nnz=laplacian.nnz, C=C, msg_mib=laplacian.nnz * C * 4 / 2**20, t_mib=N * C * 4 / 2**20,
        gather_f=ms(fwd["gather + autograd bwd"][0]), kmax=KS[-1],
        share=(KS[-1] - 1) * fwdbwd[base][0] / cheb[KS[-1]][base][0], prod_ms=ms((KS[-1] - 1) * fwdbwd[base][0]),
        step_ms=ms(cheb[KS[-1]][base][0])))
    if winner != base:
        print(f"  NOTE: in this run {winner} beat {base} by {total[base] / total[winner]:.2f}× overall: if a rerun on an "
              "idle machine (see the 'other processes' line) confirms it, the explanation above does not hold on this "
              "machine and the library's layout should be revisited.")
    return fwd, fwdbwd, cheb


def bench_sampling(repeats):
    rows = []
    # one untimed cold call first: imports fast_simplification / trimesh, warms the caches
    warm = load_body("openbody-2k")
    with tempfile.TemporaryDirectory(prefix="cape_lite_bench_") as tmp:
        mesh_sampling(warm.v_template.numpy(), warm.faces.numpy(), (2, 2, 2), cache=tmp)
    for name in ("openbody-7k", "openbody-2k"):
        body = load_body(name, dtype=torch.float64)
        v, f = body.v_template.numpy(), body.faces.numpy()
        cold, cached, check, sizes = [], [], [], None
        for _ in range(repeats):
            with tempfile.TemporaryDirectory(prefix="cape_lite_bench_") as tmp:
                t0 = time.perf_counter()
                s = mesh_sampling(v, f, factors=(2, 2, 2), cache=tmp)
                cold.append(time.perf_counter() - t0)
                assert not s.from_cache
                sizes = s.sizes
                t0 = time.perf_counter()
                s2 = mesh_sampling(v, f, factors=(2, 2, 2), cache=tmp)
                cached.append(time.perf_counter() - t0)
                assert s2.from_cache and s2.sizes == sizes
                for a, b in zip(s.up + s.down, s2.up + s2.down):
                    assert abs(a - b).max() == 0, "the cached matrices differ from the computed ones"
            t0 = time.perf_counter()
            check_mesh(v, f)
            check.append(time.perf_counter() - t0)
        rows.append((name, sizes, statistics.median(cold), statistics.median(cached), statistics.median(check),
                     max(cold) / min(cold), max(cached) / min(cached)))
    header = ["body", "level sizes", "cold ms", "cached ms", "cold/cached", "check_mesh ms"]
    body = [[n, " → ".join(map(str, s)), ms(c), ms(h), f"{c / h:.1f}×", ms(k)] for n, s, c, h, k, _, _ in rows]
    noisy = [f"{n} {what} ({r:.1f}×)" for n, *_, rc, rh in rows for what, r in (("cold", rc), ("cached", rh)) if r > 1.5]
    print_table(f"table 3: mesh_sampling(v, f, factors=(2, 2, 2), cache=<folder>), ms per call, median of {repeats}",
                header, body, noisy)
    print("cold: a fresh cache folder each repeat (decimation, up-sampling matrices, writing the .npz); "
          "cached: the second call on the same folder (validation, content hash, reading the .npz). "
          "check_mesh, run by both, is timed on its own in the last column.")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats instead of the profile's bench_repeats")
    ap.add_argument("--body", default="openbody-7k", help="body whose mesh graph is used (default openbody-7k)")
    ap.add_argument("--no-dense", action="store_true", help="leave out the dense-L̃ column (slow: seconds a step at K = 6)")
    ap.add_argument("--only", choices=["conv", "layouts", "sampling"], nargs="+",
                    default=["conv", "layouts", "sampling"], help="tables to run (default all)")
    args = ap.parse_args(argv)

    profile = get_profile()
    repeats = 3 if args.quick else profile.bench_repeats
    body = load_body(args.body)
    faces = body.faces.numpy()
    N = body.num_vertices
    laplacian = scaled_laplacian(faces, N)
    gen = torch.Generator().manual_seed(SEED)

    print(machine_line())
    try:
        import torch_geometric
        pyg = f"torch_geometric {torch_geometric.__version__}"
    except ImportError:
        pyg = "torch_geometric not installed"
    print(f"graph: {body.name} ({N} vertices, {laplacian.nnz} non-zeros in L̃), batch {BATCH}, {CHANNELS} → {CHANNELS} "
          f"channels, K in {KS}, float32, CPU | {pyg} | profile '{profile.name}': {repeats} repeats"
          f"{' (--quick)' if args.quick else ''}, median after 2 warm-up calls, implementations interleaved")
    print(f"inputs: x, and the output gradient w, ~ N(0, 1), seed {SEED}; same weights everywhere; outputs and "
          f"gradients checked equal (relative max |Δ| < {RTOL:g}) before timing")
    print(f"target: ours ≥ {TARGET}× faster than PyG's ChebConv (forward + backward)")
    print("ratios: time(other) / time(ours), > 1 means ours is faster")
    if "conv" in args.only:
        print("note: pyg = PyG's ChebConv on one disjoint graph of B·N vertices (B shifted copies of edge_index, built once "
              "outside the timing, as Batch.from_data_list would); pyg-static = PyG's static-graph mode, (B, N, F) features "
              "and the one edge_index. Both recompute the normalised Laplacian inside every forward, as PyG's ChebConv "
              "always does (there is no cached option); its cost is printed below table 1.")
    if not args.no_dense and "conv" in args.only:
        print(f"note: dense = the same recurrence with L̃ as a dense {N}×{N} float32 matrix "
              f"({N * N * 4 / 2**20:.0f} MiB; {2 * N * N * BATCH * CHANNELS / 1e9:.0f} GFLOP per product), "
              "autograd backward")
    print()

    conv_rows = []
    if "conv" in args.only:
        with OthersLoad() as load:
            conv_rows = bench_pyg_dense(faces, laplacian, N, repeats, gen, dense=not args.no_dense)
        print(load.line())
        norm = pyg_norm_cost(faces, N, repeats)
        if norm:
            first = dict(conv_rows)[KS[0]]
            print(f"PyG's per-call Laplacian normalisation (get_laplacian + rescaling) alone: disjoint {ms(norm['disjoint'])} ms, "
                  f"static {ms(norm['static'])} ms (in table 1 at K={KS[0]}: pyg {ms(first['pyg'][0])} ms, "
                  f"pyg-static {ms(first['pyg-static'][0])} ms)")
        print()
    if "layouts" in args.only:
        ref_times = {K: r["ours"][0] for K, r in conv_rows}
        with OthersLoad() as load:
            bench_layouts(laplacian, N, repeats, gen, ref_times)
        print(load.line())
        print()
    if "sampling" in args.only:
        with OthersLoad() as load:
            bench_sampling(repeats)
        print(load.line())
    return 0


LAYOUT_NOTE = """\
why csr + symmetric bwd (the library's choice) should win, and the numbers of this run that show it:
  * forward, CSR vs COO: for a CSR L̃, torch hands L̃·t to MKL's sparse × dense product, which splits the rows of
    L̃ over the threads: each output row is produced by one thread from contiguous {C}-float rows of t, with no
    atomics or write conflicts. It gains {csr_scale:.1f}× from 1 to {threads} threads here. For a COO L̃ torch runs
    its own kernel (s_addmm_out_sparse_dense): zero the output, then walk the {nnz} non-zeros one by one, an axpy
    each, in one thread: {coo_scale:.1f}× from 1 to {threads} threads (only the zero-fill is parallel).
  * backward: d(L̃t)/dt applied to g is L̃ᵀg. L̃ is symmetric, so the custom autograd function
    (cape_lite.mesh.graph.sparse_matmul) multiplies g by the same stored CSR matrix: the backward of a product costs one
    more forward ({csr_f} ms → {csr_fb} ms forward + backward). Autograd's own backward of torch.sparse.mm builds L̃ᵀ
    on every call (for CSR: a transpose to CSC, a sort and a conversion back to CSR of the indices, extra copies):
    {csr_ag} ms forward + backward for CSR, {coo_ag} ms for COO. The saving is small next to a whole step, though:
    the {kmax}−1 products and their backward are {share:.0%} of the K={kmax} step ({prod_ms} of {step_ms} ms); the rest
    is the dense weight product (B·N × K·F)·(K·F × F) with its two backward products, and layout copies.
  * gather (index_select / index_add_, i.e. message passing): t.index_select(0, col) materialises one message
    per non-zero, {nnz} × {C} floats = {msg_mib:.0f} MiB per product (t itself is {t_mib:.0f} MiB), written, scaled,
    read back and scattered by index_add_: several times the memory traffic of the SpMM, which streams t once
    ({gather_f} ms forward). It is what PyG's ChebConv does, which is most of its gap in table 1."""


if __name__ == "__main__":
    sys.exit(main())
