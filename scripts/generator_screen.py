"""Screen a generator variant: train the course network with ModelConfig / TrainConfig overrides on
the course SynthCAPE (the shipped run's split and seed), export it with its latent mixture attached
(as ``ship_course_model.py`` does), and print its mean error on Table 2's three splits (one seed). Then score it
with ``generator_measures.py --checkpoint``. One thread per run: run variants side by side.

    OMP_NUM_THREADS=1 python scripts/generator_screen.py --name local-cov \\
        --model pose_blend=0 pose_local=16 decoder_pose=False coverage=True condition_encoder=True \\
        --train pose_refit_rank=0
    OMP_NUM_THREADS=1 python scripts/generator_measures.py --seed 3817 \\
        --checkpoint ~/.cache/cape_lite/screen/local-cov/generator.pt
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
import time


def _overrides(items):
    out = {}
    for it in items or ():
        k, _, v = it.partition("=")
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--name", required=True, help="the run's folder under the cache's screen/")
    ap.add_argument("--model", nargs="*", help="ModelConfig overrides, key=value")
    ap.add_argument("--train", nargs="*", help="TrainConfig overrides, key=value (loss weights: kl=…, coverage=…)")
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args(argv)
    t0 = time.time()
    from dataclasses import asdict, fields, replace
    from cape_lite.config import LossWeights, cache_dir, model_config, train_config
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    from cape_lite.nn.latent import fit_latent_density
    from cape_lite.train.checkpoint import attach, export_generator
    from cape_lite.train.trainer import Trainer
    mo, to = _overrides(a.model), _overrides(a.train)
    lw_keys = {f.name for f in fields(LossWeights)}
    lw = {k: to.pop(k) for k in list(to) if k in lw_keys}
    mc = model_config("course", **mo)
    tc = train_config("course", **to)
    if lw:
        tc = replace(tc, loss_weights=LossWeights(**{**asdict(tc.loss_weights), **lw}))
    _, data = make_synthcape(SynthSpec.from_profile("course"), progress=False)
    parts = split(data, seed=tc.seed)
    out = cache_dir() / "screen" / a.name
    trainer = Trainer(mc, tc, data, parts["train"], out, val_idx=parts["test"], progress=False)
    hist = trainer.fit(resume=a.resume)
    target = out / "generator.pt"
    export_generator(out / "checkpoint.pt", target)
    attach(target, latent_density=fit_latent_density(trainer.final_model, data, parts["train"]))
    # Table 2's three splits for this run (one seed: a screen, not the table)
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.nn.model import clothed_region_mask
    from cape_lite.train.evaluate import evaluate_models, model_reconstructor
    rows = evaluate_models({a.name: model_reconstructor(trainer.final_model)}, data, parts,
                           mask=clothed_region_mask(load_body_cached(mc.body)))
    row = {"name": a.name, "model": mo, "train": {**to, **lw}, "val_recon_mm": hist[-1].get("val_recon_mm"),
           "table2_mm": {r["split"]: round(r["mean"], 3) for r in rows},
           "minutes": round((time.time() - t0) / 60, 1), "last": hist[-1]}
    print(json.dumps(row, default=str))
    with open(out / "screen.json", "w") as f:
        json.dump(row, f, default=str, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
