"""Benchmark the SynthCAPE drape: frames per second on ``openbody-7k``, batched over many
sequences at once against the same code one frame sequence at a time (batch 1).

    python benchmarks/bench_synth.py           # batch sizes 1, 8, 32; 12 frames per sequence
    python benchmarks/bench_synth.py --quick   # fewer frames

Target (issue 3): ≥ 20 frames/s batched on a 2-core CPU. Prints a table; the ratio column is
fps(batched) / fps(batch 1) of the same code in the same run.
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
    a = ap.parse_args()
    import cape_lite
    from cape_lite.clothing import CLOTHING_TYPES
    from cape_lite.garments import make_garment, sample_factors
    from cape_lite.poses import MOTIONS, motion_sequence
    from cape_lite.drape import Draper
    torch.set_grad_enabled(False)
    body = cape_lite.load_body(a.body)
    draper = Draper(body)
    T = 4 if a.quick else 12
    rng = np.random.default_rng(0)
    busy = cpu_busy()
    print(f"machine: {platform.machine()} ({platform.processor() or 'cpu'}), {os.cpu_count()} cores | torch {torch.__version__} "
          f"| threads {torch.get_num_threads()} | CPU busy before start {busy:.0f}%"
          + ("  (WARNING: other processes are running; timings will be noisy)" if busy > 15 else ""))
    print(f"body: {a.body} ({body.num_vertices} vertices), float32 CPU | {draper.params.iterations} PBD iterations per frame, "
          f"{T} frames per sequence, warm-started")
    print("target: ≥ 20 frames/s batched\n")
    rows, base = [], None
    motions = sorted(MOTIONS)
    for S in [int(x) for x in a.batches.split(",")]:
        garments = [make_garment(body, np.zeros(10), sample_factors(CLOTHING_TYPES[i % 4], rng)) for i in range(S)]
        poses = np.stack([motion_sequence(motions[i % len(motions)], T) for i in range(S)])
        draper.drape(garments[:1], np.zeros((1, 10)), poses[:1, :2], progress=False)  # warm-up
        t0 = time.perf_counter()
        draper.drape(garments, np.zeros((S, 10)), poses, progress=False)
        el = time.perf_counter() - t0
        fps = S * T / el
        base = base or fps
        rows.append((S, S * T, el, fps, fps / base))
    print(f"{'batch':>5s}  {'frames':>6s}  {'seconds':>8s}  {'frames/s':>8s}  {'vs batch 1':>10s}")
    print(f"{'-----':>5s}  {'------':>6s}  {'--------':>8s}  {'--------':>8s}  {'----------':>10s}")
    for S, n, el, fps, r in rows:
        print(f"{S:5d}  {n:6d}  {el:8.2f}  {fps:8.1f}  {r:9.2f}×")
    best = max(r[3] for r in rows)
    print(f"\nbest {best:.1f} frames/s: target {'met' if best >= 20 else 'NOT met'}")


if __name__ == "__main__":
    main()
