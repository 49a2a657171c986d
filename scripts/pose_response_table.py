"""Does a generator's clothing follow the pose? The pose-response table
(:func:`cape_lite.sample.pose_response.pose_response`) of one or more checkpoints beside the drape's
ground truth: per ramp, over every covered vertex of fresh outfits of every clothing type, the
drape's mean |ΔD|, the model's, their ratio and the direction correlation.

    python scripts/pose_response_table.py                        # the shipped generator
    python scripts/pose_response_table.py --checkpoint runs/v4/checkpoint.pt --shipped
"""
from __future__ import annotations

import argparse

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], help="a generator checkpoint (repeatable)")
    ap.add_argument("--shipped", action="store_true", help="also the shipped generator (the default with no --checkpoint)")
    ap.add_argument("--sim-body", default="openbody-7k", help="the body the ground truth is draped on (SynthCAPE's)")
    a = ap.parse_args(argv)
    from cape_lite import load_pretrained
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.sample import pose_response as pr
    from cape_lite.train.checkpoint import load_checkpoint
    models = [("shipped", load_pretrained()[0])] if a.shipped or not a.checkpoint else []
    models += [(p, load_checkpoint(p)[0]) for p in a.checkpoint]
    body = load_body_cached(models[0][1].config.body)
    targets = pr.ramp_targets(body, sim_body=load_body_cached(a.sim_body))
    print(f"| model | ramp | drape, mean ‖ΔD‖ (mm) | model (mm) | ratio | correlation |\n|---|---|---:|---:|---:|---:|")
    for name, model in models:
        with torch.no_grad():
            rows = pr.pose_response(model, targets, body=body)
        for r in rows:
            if r["clothing"] == "all" and r["region"] == "covered":
                print(f"| {name} | {r['ramp']} | {r['data_mm']:.2f} | {r['model_mm']:.2f} | {r['ratio']:.2f} | {r['correlation']:+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
