"""Is SynthCAPE's drape quasi-static? Drapes a few garments through their motions warm (each
frame from the previous one, as SynthCAPE does) and cold (every frame alone, from the rest
garment skinned to its pose and sagged) for several sweep counts per frame (the first frame
too), and prints

* warm against cold per frame (mm, mean over covered vertices): the history a frame carries;
* each mode at one sweep count against the largest: how far from converged it is.

    python scripts/drape_convergence.py --sweeps 4,16,64          # a few minutes on one core
    python scripts/drape_convergence.py --sweeps 12,48 --no-folds  # the relaxation alone
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from cape_lite.body.poses import MOTIONS, motion_sequence
from cape_lite.body.smpl import load_body_cached
from cape_lite.data.clothing import CLOTHING_TYPES
from cape_lite.data.drape import Draper, DrapeParams
from cape_lite.data.garments import make_garment, sample_factors


def covered_mean_mm(a, b, covered):
    """(S, T) mean |a − b| over each frame's covered vertices, mm."""
    return 1000 * ((a - b).norm(dim=-1) * covered).sum(-1) / covered.sum(-1).clamp_min(1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweeps", default="4,16,64", help="PBD sweeps per warm frame, comma-separated")
    ap.add_argument("--garments", type=int, default=8, help="garments (cycling through the clothing types)")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--body", default="openbody-7k", help="the body simulated on (SynthCAPE: openbody-7k)")
    ap.add_argument("--no-folds", action="store_true", help="leave the fold layer out")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    sweeps = sorted(int(s) for s in a.sweeps.split(","))
    body = load_body_cached(a.body)
    rng = np.random.default_rng(a.seed)
    motions = sorted(MOTIONS)
    garments, betas, poses = [], [], []
    for k in range(a.garments):
        o = CLOTHING_TYPES[k % len(CLOTHING_TYPES)]
        b = np.zeros(10)
        b[:4] = rng.normal(0, [1.0, 1.0, 0.8, 0.5])
        garments.append(make_garment(body, b, sample_factors(o, rng)))
        betas.append(b)
        # most of one motion cycle over the sequence, as SynthCAPE's sequences
        poses.append(motion_sequence(motions[(3 * k) % len(motions)], a.frames, fps=15,
                                     cycles_per_second=0.75 * 15 / max(a.frames - 1, 1), amplitude=0.9, phase0=0.1))
    betas, poses = np.stack(betas), np.stack(poses)
    runs = {}
    for k in sweeps:
        d = Draper(body, dataclasses.replace(DrapeParams(), iterations=k, settle_iterations=k, folds=not a.no_folds))
        t0 = time.perf_counter()
        warm = d.drape(garments, betas, poses, progress=False)
        seconds = time.perf_counter() - t0
        cold = d.drape(garments, betas, poses, progress=False, warm_start=False)
        gap = covered_mean_mm(warm.disp, cold.disp, warm.covered)
        runs[k] = (warm, cold)
        print(f"{k:4d} sweeps ({seconds:5.1f} s warm): warm − cold per frame (mm) "
              + " ".join(f"{x:.2f}" for x in gap.mean(0).tolist()) + f" | all {gap.mean():.2f}", flush=True)
    top = sweeps[-1]
    for k in sweeps[:-1]:
        for name, i in (("warm", 0), ("cold", 1)):
            x, y = runs[k][i], runs[top][i]
            print(f"{name}: {k} against {top} sweeps: {covered_mean_mm(x.disp, y.disp, y.covered).mean():.2f} mm")
    p = DrapeParams()
    print(f"gravity–tether time constant: 1 / tether_stiffness = {1 / p.tether_stiffness:.0f} sweeps")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
