"""Benchmark the SynthCAPE drape: frames per second on ``openbody-7k``, batched over many
sequences at once against the same code one frame sequence at a time (batch 1).

    python benchmarks/bench_synth.py           # batch sizes 1, 8, 32; 12 frames per sequence
    python benchmarks/bench_synth.py --quick   # fewer frames
    python benchmarks/bench_synth.py --build   # the profile's whole SynthCAPE set, timed (course: ≤ 10 min)

Target (issue 3): ≥ 20 frames/s batched on a 2-core CPU. Prints a table; the ratio column is
fps(batched) / fps(batch 1) of the same code in the same run. The last row is the largest batch
with the fold layer off (``DrapeParams(folds=False)``, issue 11): what the folds cost.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch


def cpu_busy(seconds=0.5):
    def snap():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]
    t0, i0 = snap()
    time.sleep(seconds)
    t1, i1 = snap()
    return 100.0 * (1 - (i1 - i0) / max(t1 - t0, 1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--body", default="openbody-7k")
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--build", action="store_true",
                    help="instead: build the profile's SynthCAPE set into a temporary file and time it (course target ≤ 10 min)")
    ap.add_argument("--body-choice", action="store_true",
                    help="instead: the model-body decision of issue 11 (fold retention on 2k, training step 2k vs 7k)")
    a = ap.parse_args()
    if a.body_choice:
        return body_choice()
    if a.build:
        return build()
    import cape_lite
    from cape_lite.data.clothing import CLOTHING_TYPES
    from cape_lite.data.garments import make_garment, sample_factors
    from cape_lite.body.poses import MOTIONS, motion_sequence
    from cape_lite.data.drape import Draper, DrapeParams
    torch.set_grad_enabled(False)
    body = cape_lite.load_body(a.body)
    draper = Draper(body)
    T = 4 if a.quick else 12
    rng = np.random.default_rng(0)
    busy = cpu_busy()
    print(f"machine: {platform.machine()} ({platform.processor() or 'cpu'}), {os.cpu_count()} cores | torch {torch.__version__} "
          f"| threads {torch.get_num_threads()} | CPU busy before start {busy:.0f}%"
          + ("  (WARNING: other processes are running; timings will be noisy)" if busy > 15 else ""))
    print(f"body: {a.body} ({body.num_vertices} vertices), float32 CPU | {draper.params.settle_iterations} PBD iterations "
          f"for a sequence's first frame, {draper.params.iterations} for each later one (warm-started), {T} frames per sequence")
    print("target: ≥ 20 frames/s batched\n")
    rows, base = [], None
    motions = sorted(MOTIONS)
    sizes = [int(x) for x in a.batches.split(",")]
    no_folds = Draper(body, DrapeParams(folds=False))
    for S, d in [(S, draper) for S in sizes] + [(sizes[-1], no_folds)]:
        garments = [make_garment(body, np.zeros(10), sample_factors(CLOTHING_TYPES[i % 4], rng)) for i in range(S)]
        poses = np.stack([motion_sequence(motions[i % len(motions)], T) for i in range(S)])
        d.drape(garments[:1], np.zeros((1, 10)), poses[:1, :2], progress=False)  # warm-up
        t0 = time.perf_counter()
        d.drape(garments, np.zeros((S, 10)), poses, progress=False)
        el = time.perf_counter() - t0
        fps = S * T / el
        base = base or fps
        rows.append((S, S * T, el, fps, fps / base, d.params.folds))
    print(f"| {'batch':>5s} | {'folds':>5s} | {'frames':>6s} | {'seconds':>8s} | {'frames/s':>8s} | {'vs batch 1':>10s} |")
    print(f"| {'----:':>5s} | {'----':>5s} | {'-----:':>6s} | {'-------:':>8s} | {'-------:':>8s} | {'---------:':>10s} |")
    for S, n, el, fps, r, folds in rows:
        print(f"| {S:5d} | {'on' if folds else 'off':>5s} | {n:6d} | {el:8.2f} | {fps:8.1f} | {r:9.2f}× |")
    print(f"\nthe fold layer costs {100 * (1 - rows[-2][3] / rows[-1][3]):.0f} % of the batched throughput "
          f"({rows[-2][3]:.1f} frames/s with folds, {rows[-1][3]:.1f} without)")
    best = max(r[3] for r in rows if r[5])
    print(f"\nbest {best:.1f} frames/s: target {'met' if best >= 20 else 'NOT met'}")


def build() -> int:
    """The profile's whole set, as ``python -m cape_lite synth`` makes it, into a temporary file."""
    import tempfile
    from pathlib import Path
    from cape_lite.config import get_profile
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    prof = get_profile()
    spec = SynthSpec.from_profile(prof)
    busy = cpu_busy()
    print(f"{os.cpu_count()} cores | torch threads {torch.get_num_threads()} | CPU busy before start {busy:.0f}%"
          + ("  (WARNING: other processes are running; the time will be longer)" if busy > 15 else ""))
    print(f"profile {prof.name}: {spec.outfits} outfits, {spec.sequences} sequences × {spec.frames} frames")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _, data = make_synthcape(spec, path=Path(tmp) / "set.npz", progress=False)
        el = time.perf_counter() - t0
    target = 600 if prof.name == "course" else None
    print(f"\n| set | frames | seconds | frames/s | target |\n|---|---:|---:|---:|---|\n"
          f"| {prof.name} | {len(data)} | {el:.0f} | {len(data) / el:.1f} | "
          f"{'≤ 600 s: ' + ('met' if el <= 600 else 'NOT met') if target else '—'} |")
    return 0


def body_choice(steps: int = 4):
    """Issue 11's model-body decision: how much of a fold field of wavelength λ survives being
    stored on openbody-2k (7k → 2k → 7k, barycentric), and the course network's training step
    (batch 16, discriminator + generator update) on openbody-2k against openbody-7k."""
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.config import LossWeights, model_config
    from cape_lite.mesh.geometry import mesh_edges
    from cape_lite.nn.losses import discriminator_gan_loss, generator_loss
    from cape_lite.nn.model import CAPE, PatchDiscriminator, clothed_region_mask
    from cape_lite.data.synthcape import _transfer_weights
    hi, lo = load_body_cached("openbody-7k"), load_body_cached("openbody-2k")
    di, dw = _transfer_weights(hi, lo)
    ui, uw = _transfer_weights(lo, hi)
    V = hi.v_template.double().numpy()
    cloth = np.isin(hi.part_labels, [2, 3, 4, 5, 7, 8])
    print("| fold wavelength | share of the fold field kept on openbody-2k |\n|---:|---:|")
    for lam in (0.03, 0.05, 0.07, 0.10, 0.14):
        rng = np.random.default_rng(0)
        kept = []
        for _ in range(8):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            h = np.sin(2 * np.pi * V @ d / lam + rng.uniform(0, 2 * np.pi)) * cloth
            back = (uw * (dw * h[di]).sum(1)[ui]).sum(1) * cloth
            kept.append(1 - ((back - h) ** 2).sum() / (h ** 2).sum())
        print(f"| {100 * lam:.0f} cm | {100 * np.mean(kept):.0f} % |")
    print(f"\n| body | vertices | training step (s, median of {steps}) | vs openbody-2k |\n|---|---:|---:|---:|")
    base = None
    for name in ("openbody-2k", "openbody-7k"):
        torch.manual_seed(0)
        torch.set_grad_enabled(True)
        cfg = model_config("course", body=name)
        body = load_body_cached(name)
        G, D = CAPE(cfg), PatchDiscriminator(cfg)
        og, od = torch.optim.Adam(G.parameters(), 1e-3), torch.optim.Adam(D.parameters(), 1e-4)
        mask, edges = torch.as_tensor(clothed_region_mask(body)), torch.as_tensor(mesh_edges(body.faces))
        g = torch.Generator().manual_seed(1)
        x = 0.02 * torch.randn(16, body.num_vertices, 3, generator=g)
        rot, clo = torch.randn(16, 126, generator=g), torch.eye(4)[torch.randint(0, 4, (16,), generator=g)]

        def step():
            recon, mu, logvar = G(x, rot, clo)
            od.zero_grad()
            discriminator_gan_loss(D(x, rot, clo), D(recon.detach(), rot, clo)).backward()
            od.step()
            og.zero_grad()
            generator_loss(recon, x, mu, logvar, edges, mask, fake_logits=D(recon, rot, clo), weights=LossWeights())["total"].backward()
            og.step()
        step()
        ts = []
        for _ in range(steps):
            t0 = time.perf_counter()
            step()
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        base = base or med
        print(f"| {name} | {body.num_vertices} | {med:.2f} | {med / base:.2f}× |")


if __name__ == "__main__":
    main()
