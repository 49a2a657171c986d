"""Seconds per image of SMPLify and SMPLify + CAPE (``cape_lite.fit.smplify``) on this CPU, with the
profile's fitting sizes, and what the 120-example Table 3 would take at that rate.

    python benchmarks/bench_fit.py            # the profile's batch (CAPE_LITE_PROFILE, default 'course')
    python benchmarks/bench_fit.py --batch 4

Examples are frames of the shipped SynthCAPE sample rendered by ``table3.make_examples``; the
silhouette fit without clothing (the Table 3 ablation) is timed too.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_body import cpu_busy, machine_line, print_table  # noqa: E402
from cape_lite.fit import smplify as fit
from cape_lite.fit import table3  # noqa: E402
from cape_lite.body.smpl import load_body_cached  # noqa: E402
from cape_lite.config import get_profile  # noqa: E402
from cape_lite.sample.generate import load_pretrained  # noqa: E402
from cape_lite.data.synthcape import load_sample  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=None, help="images fitted at once (default: the profile's fit.batch)")
    a = ap.parse_args(argv)
    prof = get_profile()
    cfg = prof.fit
    B = a.batch or cfg.batch
    torch.manual_seed(0)
    print(machine_line())
    print(f"CPU busy before the run: {cpu_busy():.0%}; torch threads {torch.get_num_threads()}; profile {prof.name!r}: "
          f"{cfg.image_size}² images, silhouettes at {cfg.fit_size}², {len(cfg.pose_weights)} × {cfg.smplify_steps} SMPLify "
          f"steps + {cfg.camera_steps} camera steps, {cfg.cape_steps} SMPLify + CAPE steps, batch {B}\n")
    body = load_body_cached(prof.model_body)
    data = load_sample()
    ex = table3.make_examples(body, data, table3.select_examples(data, B, split_name=("train", "test", "unseen_pose")), cfg)
    prior, model = fit.load_pose_prior(), load_pretrained()[0]
    t0 = time.perf_counter()
    r0 = fit.smplify(body, ex.keypoints, ex.camera, cfg, prior)
    t_s = (time.perf_counter() - t0) / B
    t0 = time.perf_counter()
    fit.smplify_cape(body, ex.keypoints, ex.masks, ex.camera, ex.clothing, r0, model=model, cfg=cfg, prior=prior)
    t_c = (time.perf_counter() - t0) / B
    t0 = time.perf_counter()
    fit.smplify_cape(body, ex.keypoints, ex.masks, ex.camera, ex.clothing, r0, cfg=cfg, prior=prior, clothing=False)
    t_n = (time.perf_counter() - t0) / B
    rows = [["SMPLify (keypoints)", f"{t_s:.2f}", f"{120 * t_s / 60:.1f}"],
            ["SMPLify + CAPE (after SMPLify)", f"{t_c:.2f}", f"{120 * (t_s + t_c) / 60:.1f}"],
            ["silhouette, no clothing (ablation)", f"{t_n:.2f}", f"{120 * (t_s + t_c + t_n) / 60:.1f}"]]
    print_table(f"Fitting, seconds per image (batch {B}, {prof.name} profile, CPU)",
                ["method", "s / image", "120-example Table 3 up to this row (min)"], rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
