"""Does a generator's clothing follow the pose? The pose-response table
(:func:`cape_lite.sample.pose_response.pose_response`) of one or more checkpoints beside the drape's
ground truth: per ramp (and with ``--per-type`` per clothing type), over every covered vertex, the
drape's mean |ΔD|, the model's, their ratio, the direction correlation, the correlation with the
drape's garment-scale (low-band) change, that low band's own ceiling, the correlation within each band
(garment scale / fold texture), and the model's change on the skin the drape leaves bare (where the
drape's is zero). ``--references`` adds two yardsticks measured the same way
(:func:`~cape_lite.sample.pose_response.linear_response`): a linear map of the pose fitted on the
training frames per clothing type, and (seen outfits only) one per garment. Outfits: the course set's
own (``seen``: two subjects' four outfits, on their bodies, in poses the set never shows them in),
fresh ones (``fresh``: two per type, average shape) or both.

    python scripts/pose_response_table.py                        # the shipped generator
    python scripts/pose_response_table.py --checkpoint runs/v4/checkpoint.pt --shipped --per-type
    python scripts/pose_response_table.py --outfits seen --references
"""
from __future__ import annotations

import argparse

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], help="a generator checkpoint (repeatable)")
    ap.add_argument("--shipped", action="store_true", help="also the shipped generator (the default with no --checkpoint)")
    ap.add_argument("--outfits", choices=("seen", "fresh", "both"), default="both")
    ap.add_argument("--per-type", action="store_true", help="a row per clothing type too")
    ap.add_argument("--profile", default="course", help="whose SynthCAPE set the seen outfits come from")
    ap.add_argument("--references", action="store_true",
                    help="also the linear maps of the pose per clothing type and (seen outfits) per garment")
    a = ap.parse_args(argv)
    from cape_lite import load_pretrained
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.synthcape import SynthSpec, outfits
    from cape_lite.sample import pose_response as pr
    from cape_lite.train.checkpoint import load_checkpoint
    models = [("shipped", load_pretrained()[0])] if a.shipped or not a.checkpoint else []
    models += [(p, load_checkpoint(p)[0]) for p in a.checkpoint]
    body = load_body_cached(models[0][1].config.body)
    spec = SynthSpec.from_profile(a.profile)
    sim = load_body_cached(spec.sim_body)
    sets = {}
    seen = [o for o in outfits(spec) if o["subject"] < 2]
    if a.outfits in ("seen", "both"):
        sets["seen"] = pr.ramp_targets(body, sim_body=sim, outfits=seen)
    if a.outfits in ("fresh", "both"):
        sets["fresh"] = pr.ramp_targets(body, sim_body=sim)
    refs = {}
    if a.references:
        from cape_lite.data.splits import split
        from cape_lite.sample.generate import training_data
        data = training_data(load_pretrained()[1], a.profile)
        train = split(data)["train"]
        for label, targets in sets.items():
            refs[label] = {"linear per type": pr.linear_response(targets, data, train, by="type")}
            if label == "seen":
                refs[label]["linear per garment"] = pr.linear_response(
                    targets, data, train, by="outfit", outfit_ids=[o["outfit_id"] for o in seen])
    print("| model | outfits | ramp | clothing | drape (mm) | model (mm) | ratio | correlation | corr. low band | low-band ceiling "
          "| within low / high band | bare skin, model (mm) |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    runs = [(name, model, label, targets, None) for name, model in models for label, targets in sets.items()]
    runs += [(name, None, label, sets[label], f) for label, by in refs.items() for name, f in by.items()]
    for name, model, label, targets, fields in runs:
        with torch.no_grad():
            rows = [r for r in pr.pose_response(model, targets, body=body, fields=fields) if r["region"] == "covered"
                    and (a.per_type or r["clothing"] == "all")]
        for r in rows:
            print(f"| {name} | {label} | {r['ramp']} | {r['clothing']} | {r['data_mm']:.2f} | {r['model_mm']:.2f} | "
                  f"{r['ratio']:.2f} | {r['correlation']:+.2f} | {r['correlation_low']:+.2f} | {r['low_ceiling']:.2f} | "
                  f"{r['low_band_correlation']:+.2f} / {r['high_band_correlation']:+.2f} | {r['bare_mm']:.2f} |")
        every = [r for r in rows if r["clothing"] == "all"]
        print(f"| {name} | {label} | **mean of the ramps** | all | | | {np.mean([r['ratio'] for r in every]):.2f} | "
              f"{np.mean([r['correlation'] for r in every]):+.2f} | {np.mean([r['correlation_low'] for r in every]):+.2f} | | | "
              f"{np.mean([r['bare_mm'] for r in every]):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
