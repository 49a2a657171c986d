"""Benchmark CAPE training steps: steps/s, meshes/s and peak memory for the ``course`` and
``paper`` networks at batch 16 on this machine, against the same network with every Chebyshev
convolution replaced by PyG's ``ChebConv`` (same weights), measured in the same run.

    python benchmarks/bench_train.py             # course and paper, 5 timed steps each
    python benchmarks/bench_train.py --quick     # course only, 3 steps
    python benchmarks/bench_train.py --configs course --steps 10
    python benchmarks/bench_train.py --quick --time-to-quality   # + retrain the course model, timed
    python benchmarks/bench_train.py --quick --time-to-quality --processes 2   # the same in 2 data-parallel processes
    python benchmarks/bench_train.py --ddp --configs ci,course   # data-parallel scaling only (gloo, CPU)

``--ddp``: the Trainer's own step (``Trainer.train_step``) at one global batch of 16 in 1 process
and in 2 processes (``torchrun``, gloo), steps/s and the scaling efficiency (speed-up / 2).
``--compile`` adds a 1-process row with ``train_config(compile=True)`` (inductor; its compile
time is printed apart).

One step is what ``cape_lite.train.trainer.Trainer`` does per batch: a discriminator update on real and
(detached) generated meshes, then a generator update with the full loss (L1 + edge + KL + GAN).
Each (config, implementation) runs in its own process, so that its peak memory is its own.
The shipped checkpoint's training time (time to its quality) is printed from its own log.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_body import machine_line, print_table  # noqa: E402

BATCH = 16
IMPL_NAMES = {"ours": "cape_lite", "stacked": "cape_lite, terms stacked", "pyg": "PyG ChebConv"}


def _rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _use_pyg(model):
    """Swap every cape_lite ChebConv's forward for PyG's ChebConv with the same weights."""
    import torch
    from torch_geometric.nn import ChebConv as PygChebConv
    from cape_lite.mesh.graph import ChebConv
    for m in model.modules():
        if not isinstance(m, ChebConv):
            continue
        ref = PygChebConv(m.in_channels, m.out_channels, m.K, normalization="sym", bias=m.bias is not None)
        with torch.no_grad():
            for k in range(m.K):
                ref.lins[k].weight.copy_(m.weight[k].T)
            if m.bias is not None:
                ref.bias.copy_(m.bias)
        L = m.L.to_sparse_coo().coalesce()
        edge_index = L.indices()[:, L.indices()[0] != L.indices()[1]].contiguous()
        m.pyg = ref  # registered, so the optimiser trains PyG's copy of the weights
        m.forward = (lambda ref, ei: (lambda x: ref(x, ei, lambda_max=2.0)))(ref, edge_index)
        m._parameters.pop("weight")  # the PyG module owns the weights now
        m._parameters.pop("bias", None)
        m.weight = m.bias = None


def _stacked_forward(m):
    """A ChebConv forward that stacks the K Chebyshev terms and lays them out as (B, N, K·F) for
    one product with all K weight matrices (the layout cape_lite used before it summed per-term
    products): the peer that shows what the layout costs, with the same weights."""
    import torch
    from cape_lite.mesh.graph import _as, sparse_matmul

    def forward(x):
        B, N, F = x.shape
        L = _as(m.L, x, m._cast)
        t0 = x.permute(1, 0, 2).reshape(N, B * F)
        terms = [t0]
        if m.K > 1:
            t1 = sparse_matmul(L, t0)
            terms.append(t1)
            for _ in range(2, m.K):
                t2 = 2 * sparse_matmul(L, t1) - t0
                terms.append(t2)
                t0, t1 = t1, t2
        T = torch.stack(terms, 0).reshape(m.K, N, B, F).permute(2, 1, 0, 3).reshape(B, N, m.K * F)
        out = T @ m.weight.reshape(m.K * F, m.out_channels)
        return out + m.bias if m.bias is not None else out
    return forward


def _sample_on(body_name: str):
    """The shipped sample's frames (poses, outfits, sequences) on ``body_name``: the sample
    itself on its own body, otherwise its frames with displacements of that body's size (a
    training step's cost does not depend on the values)."""
    from dataclasses import replace
    import numpy as np
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.synthcape import load_sample
    data = load_sample()
    body = load_body_cached(body_name)
    if body.num_vertices == data.num_vertices:
        return data
    g = np.random.default_rng(0)
    return replace(data, disp=(0.01 * g.standard_normal((len(data), body.num_vertices, 3))).astype(np.float32),
                   covered=None, templates=None, meta={**data.meta, "body": {"name": body.name}})


def worker(config: str, impl: str, steps: int) -> dict:
    """One (config, impl): the Trainer's own training step (``Trainer.train_step``: cross-frame
    codes, pose blend shapes, the discriminator's and the generator's updates, as the course
    model was trained) at batch 16 on the shipped sample; build, warm up, time ``steps`` steps;
    print a JSON line. ``impl``: 'ours', 'pyg' (every ChebConv replaced by PyG's, same weights)
    or 'stacked' (cape_lite's convolutions with the stacked-terms layout)."""
    import tempfile
    import numpy as np
    from cape_lite.config import model_config, train_config
    from cape_lite.mesh.graph import ChebConv
    from cape_lite.train.trainer import Trainer
    data = _sample_on(model_config(config).body)
    tc = train_config(config, epochs=1000, batch_size=BATCH)
    with tempfile.TemporaryDirectory() as d:
        # on the CPU even where CUDA exists: the table is a CPU measurement (and PyG's copies are built there)
        tr = Trainer(model_config(config), tc, data, np.arange(len(data)), d, progress=False, device="cpu")
        G, D, st = tr.state.model, tr.state.discriminator, tr.state
        if impl == "pyg":
            for net in (G, D):
                if net is not None:
                    _use_pyg(net)
            # the optimisers must hold the PyG modules' weights (the originals were popped); only
            # train_step runs here, so the learning-rate schedulers (never stepped) keep the old ones
            st.optimizer = tr._make_optimizer([p for p in G.parameters() if p is not None], tc.lr)
            if D is not None:
                st.disc_optimizer = tr._make_optimizer([p for p in D.parameters() if p is not None], tc.disc_lr)
        elif impl == "stacked":
            for net in (G, D):
                for m in (net.modules() if net is not None else ()):
                    if isinstance(m, ChebConv):
                        m.forward = _stacked_forward(m)
        tr.train_step(tr.batch_at(0))  # warm-up: caches, allocator
        rss0 = _rss_mib()
        times = []
        for s in range(1, steps + 1):
            t0 = time.perf_counter()
            tr.train_step(tr.batch_at(s))
            times.append(time.perf_counter() - t0)
        n_params = sum(p.numel() for net in (G, D) if net is not None for p in net.parameters() if p is not None)
    import resource
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"config": config, "impl": impl, "median_s": float(np.median(times)), "max_over_min": max(times) / min(times),
            "peak_mib": peak, "step_mib": peak - rss0, "params": n_params, "N": data.num_vertices}


def ddp_worker(config: str, steps: int, compile_: bool = False) -> dict | None:
    """One process of the scaling table (run alone, or by torchrun): ``steps`` timed Trainer steps
    at global batch 16 after a warm-up; rank 0 returns the times."""
    import tempfile
    import numpy as np
    from cape_lite.config import model_config, train_config
    from cape_lite.data.synthcape import load_sample
    from cape_lite.train.trainer import Trainer, init_distributed
    rank, world, _ = init_distributed()
    data = load_sample()
    tc = train_config(config, epochs=1000, batch_size=BATCH, compile=compile_)
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(model_config(config), tc, data, np.arange(len(data)), d, progress=False)
        t0 = time.perf_counter()
        tr.train_step(tr.batch_at(0))
        first = time.perf_counter() - t0
        times = []
        for s in range(1, steps + 1):
            t0 = time.perf_counter()
            tr.train_step(tr.batch_at(s))
            times.append(time.perf_counter() - t0)
    if world > 1:
        import torch.distributed as dist
        dist.destroy_process_group()
    if rank:
        return None
    return {"config": config, "world": world, "median_s": float(np.median(times)), "first_s": first,
            "max_over_min": max(times) / min(times), "N": data.num_vertices}


def ddp_table(configs, steps, compile_=False):
    """Markdown table: 1 vs 2 processes at the same global batch."""
    res, rows, noisy = {}, [], []
    for c in configs:
        runs = [("1 process", [sys.executable, __file__, "--ddp-worker", c]),
                ("2 processes (gloo)", _torchrun(2, "--ddp-worker", c))]
        if compile_:
            runs.append(("1 process, torch.compile", [sys.executable, __file__, "--ddp-worker", c, "--compile"]))
        for name, cmd in runs:
            env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
            out = subprocess.run(cmd + ["--steps", str(steps)], capture_output=True, text=True, env=env)
            if out.returncode != 0:
                print(f"{c}/{name} failed:\n{out.stderr[-2000:]}")
                continue
            res[c, name] = r = _last_json(out.stdout)
            if r is None:
                print(f"{c}/{name} printed no result:\n{out.stdout[-2000:]}")
                continue
            if r["max_over_min"] > 1.5:
                noisy.append(f"{c}/{name}")
        one = res.get((c, "1 process"))
        for name, _ in runs:
            r = res.get((c, name))
            if r is None:
                continue
            speed = one["median_s"] / r["median_s"] if one else float("nan")
            eff = f"{100 * speed / r['world']:.0f} %" if r["world"] > 1 else "—"
            rows.append([f"{c} ({r['N']} v)", name, f"{1000 * r['median_s']:.0f}", f"{1 / r['median_s']:.2f}",
                         f"{BATCH / r['median_s']:.1f}", f"{speed:.2f}×", eff, f"{r['first_s']:.1f}"])
    print_table(f"Data-parallel training, global batch {BATCH} (Trainer.train_step; torch.distributed, gloo, CPU)",
                ["config", "processes", "ms/step", "steps/s", "meshes/s", "speed-up vs 1 process",
                 "scaling efficiency", "first step s"], rows, noisy)


def _torchrun(processes: int, *args) -> list:
    """The command that runs this file with ``args`` in ``processes`` processes (torchrun, a free port)."""
    return [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(processes),
            "--master-port", str(_free_port()), __file__, *args]


def _last_json(stdout: str):
    """A worker's result: the last JSON line it printed (None when it printed none)."""
    found = [line for line in stdout.splitlines() if line.startswith("{")]
    return json.loads(found[-1]) if found else None


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shipped_training_time():
    try:
        from cape_lite.sample.generate import PRETRAINED_PATH, load_pretrained
        if not PRETRAINED_PATH.exists():
            return None
        _, info = load_pretrained()
    except Exception as e:  # the benchmark still reports the steps
        return f"shipped checkpoint unreadable: {e}"
    hist = info.get("history") or []
    if not hist:
        return None
    last = hist[-1]
    secs = [r.get("seconds", 0) for r in hist]
    return (f"shipped checkpoint ({PRETRAINED_PATH.name}, {info['model_config'].name} network): trained {last.get('epoch')} "
            f"epochs, {last.get('step')} steps in {sum(secs) / 60:.1f} min as logged (epochs took {min(secs):.0f}–"
            f"{max(secs):.0f} s: the slow ones shared the CPU; fastest epoch × epochs = {len(secs) * min(secs) / 60:.1f} min); "
            f"held-out sequences {last.get('val_recon_mm', float('nan')):.2f} mm (target: that quality in ≤ 20 min on 2 cores)")


def _ttq_train() -> dict | None:
    """Train the course network on the course SynthCAPE from scratch (as the shipped model was:
    its training frames, validated on the held-out sequences) in this process — or, under torchrun,
    in each process on its share of every batch; rank 0 returns the wall time until the held-out
    error first reached the shipped checkpoint's, the whole schedule's, and the last error."""
    import tempfile
    from cape_lite.config import model_config, train_config
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    from cape_lite.sample.generate import load_pretrained
    from cape_lite.train.trainer import Trainer, init_distributed
    rank, world, _ = init_distributed()
    _, info = load_pretrained()
    # the shipped generator's quality: after the blend shapes' closed-form fit when it had one (the
    # trained network's last epoch otherwise); a refitted run reaches it only after that fit
    shipped_refit = (info.get("pose_refit") or {}).get("val_recon_mm")
    refitting = bool(train_config("course").pose_refit_rank) and shipped_refit is not None
    target = shipped_refit if refitting else info["history"][-1]["val_recon_mm"]
    _, data = make_synthcape(SynthSpec.from_profile("course"), progress=False)
    parts = split(data)
    t0, reached = time.perf_counter(), {}

    def stop_at_target(trainer, row):
        if not refitting and row["val_recon_mm"] <= target + 1e-6 and not reached:
            reached.update(minutes=(time.perf_counter() - t0) / 60, epoch=row["epoch"])
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(model_config("course"), train_config("course"), data, parts["train"], d, val_idx=parts["test"],
                     progress=False, callbacks=[stop_at_target])
        hist = tr.fit()
    total = (time.perf_counter() - t0) / 60   # the blend shapes' closed-form fit after the last step included
    refit = dict(tr.refit_report or {})   # its held-out error measured by the trainer, inside the timed run
    if refitting and refit.get("val_recon_mm") is not None and refit["val_recon_mm"] <= target + 1e-6:
        reached.update(minutes=total, epoch=f"{len(hist)}, then the closed-form fit")
    if world > 1:
        import torch.distributed as dist
        dist.destroy_process_group()
    if rank:
        return None
    return {"target": target, "reached": reached or None, "total_min": total, "last_mm": hist[-1]["val_recon_mm"],
            "world": world, "epochs_mm": [round(r["val_recon_mm"], 3) for r in hist],
            "refit_s": refit.get("seconds"), "refit_mm": refit.get("val_recon_mm")}


def time_to_quality(processes: int = 1):
    """Retrain the course model from scratch in 1 process (``threads`` = all cores) or in
    ``processes`` data-parallel processes of one thread each (torchrun, gloo: the same global
    batch, the gradients averaged), and print the wall time to the shipped checkpoint's quality."""
    if processes == 1:
        r = _ttq_train()
    else:
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        out = subprocess.run(_torchrun(processes, "--ttq-worker"), capture_output=True, text=True, env=env)
        if out.returncode != 0:
            print(f"time to quality with {processes} processes failed:\n{out.stderr[-2000:]}")
            return
        r = _last_json(out.stdout)
        if r is None:
            print(f"time to quality with {processes} processes printed no result:\n{out.stdout[-2000:]}")
            return
    how = "1 process" if r["world"] == 1 else f"{r['world']} processes × 1 thread (torchrun, gloo)"
    line = (f"{how}: held-out error per epoch {', '.join(f'{v:.2f}' for v in r['epochs_mm'])} mm"
            + (f", then the blend shapes' closed-form fit ({r['refit_s']:.0f} s"
               + (f", after it {r['refit_mm']:.2f} mm)" if r.get("refit_mm") is not None else ")")
               if r.get("refit_s") is not None else "")
            + f"; whole schedule {r['total_min']:.1f} min (target ≤ 20 min on 2 cores)")
    if r["reached"]:
        print(f"time to the shipped quality ({r['target']:.2f} mm held-out), {how}: {r['reached']['minutes']:.1f} min "
              f"(epoch {r['reached']['epoch']})\n  {line}")
    else:
        print(f"the shipped quality ({r['target']:.2f} mm) was not reached, {how}: last epoch "
              f"{r['last_mm']:.2f} mm\n  {line}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--configs", default=None, help="comma-separated: course,paper")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--time-to-quality", action="store_true",
                    help="also retrain the course model from scratch and time it to the shipped checkpoint's quality (~20 min)")
    ap.add_argument("--worker", nargs=2, metavar=("CONFIG", "IMPL"), help=argparse.SUPPRESS)
    ap.add_argument("--ddp", action="store_true", help="only the data-parallel scaling table (1 vs 2 processes)")
    ap.add_argument("--compile", action="store_true", help="with --ddp: add a torch.compile row")
    ap.add_argument("--ddp-worker", metavar="CONFIG", help=argparse.SUPPRESS)
    ap.add_argument("--ttq-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--processes", type=int, default=1,
                    help="with --time-to-quality: train in this many data-parallel processes of one thread each")
    a = ap.parse_args()
    if a.processes < 1:
        ap.error(f"--processes must be ≥ 1, got {a.processes}")
    steps = a.steps or (3 if a.quick else 5)
    if a.worker:
        print(json.dumps(worker(a.worker[0], a.worker[1], steps)))
        return
    if a.ttq_worker:
        r = _ttq_train()
        if r is not None:
            print(json.dumps(r))
        return
    if a.ddp_worker:
        r = ddp_worker(a.ddp_worker, steps, a.compile)
        if r is not None:
            print(json.dumps(r))
        return
    if a.ddp:
        print(machine_line())
        ddp_table((a.configs or "ci,course").split(","), a.steps or 10, a.compile)
        return
    configs = (a.configs or ("course" if a.quick else "course,paper")).split(",")
    try:
        import torch_geometric  # noqa: F401
        impls = ["ours", "stacked", "pyg"]
    except ImportError:
        impls = ["ours", "stacked"]
        print("torch_geometric not installed: no PyG peer (pip install -e '.[test]')")
    print(machine_line())
    print(f"batch {BATCH}, {steps} timed steps after one warm-up step, Adam, float32 CPU\n")
    res = {}
    for c in configs:
        for impl in impls:
            out = subprocess.run([sys.executable, __file__, "--worker", c, impl, "--steps", str(steps)],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{c}/{impl} failed:\n{out.stderr[-2000:]}")
                continue
            r = _last_json(out.stdout)
            if r is None:
                print(f"{c}/{impl} printed no result:\n{out.stdout[-2000:]}")
                continue
            res[c, impl] = r
    rows, noisy = [], []
    for c in configs:
        base, stacked = res.get((c, "pyg")), res.get((c, "stacked"))
        for impl in impls:
            r = res.get((c, impl))
            if r is None:
                continue
            if r["max_over_min"] > 1.5:
                noisy.append(f"{c}/{impl}")
            ratio = f"{base['median_s'] / r['median_s']:.2f}×" if base else "—"
            vs_stacked = f"{stacked['median_s'] / r['median_s']:.2f}×" if stacked else "—"
            rows.append([f"{c} ({r['N']} v, {r['params'] / 1e6:.1f} M params)", IMPL_NAMES[impl],
                         f"{1000 * r['median_s']:.0f}", f"{1 / r['median_s']:.2f}", f"{BATCH / r['median_s']:.1f}",
                         f"{r['peak_mib']:.0f}", f"{r['step_mib']:.0f}", ratio, vs_stacked])
    if not rows:
        raise SystemExit("no configuration ran (see the failures above)")
    print_table(f"Training step (Trainer.train_step: discriminator + generator update), batch {BATCH}",
                ["config", "convolutions", "ms/step", "steps/s", "meshes/s", "peak MiB", "Δ MiB in steps", "speed vs PyG",
                 "speed vs stacked terms"], rows, noisy)
    line = shipped_training_time()
    if line:
        print(line)
    if a.time_to_quality:
        time_to_quality(a.processes)


if __name__ == "__main__":
    main()
