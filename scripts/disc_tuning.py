"""How fast does the patch discriminator learn, and does it hurt the generator? Short course runs
on SynthCAPE v3 with the discriminator's learning rate, update ratio and architecture varied;
prints held-out D accuracy (real vs reconstruction, z = μ) and reconstruction error every
``--every`` steps. The measurement behind the course profile's discriminator settings
(notebook 05, issue 12):

    OMP_NUM_THREADS=1 python scripts/disc_tuning.py VARIANT --steps 600 --out DIR
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

FIRST_D = {"disc_filters": (16, 32, 32), "disc_K": None, "disc_shared_condition": False}  # the course's first D
RELEASE_D = {"disc_filters": (16, 32, 32, 32), "disc_K": 3, "disc_shared_condition": True}
VARIANTS = {
    # name: (ModelConfig overrides, TrainConfig overrides, LossWeights overrides), on top of the course
    # profile; each spelled out in full, so that the shipped measurements (course-measurements.jsonl)
    # are reproduced whatever the profile says today
    "first-d": (FIRST_D, {"disc_lr": 1e-4, "disc_updates": 1}, {"label_smoothing": 0.0, "edge_form": "squared"}),
    "first-d-lr1e-3": (FIRST_D, {"disc_lr": 1e-3, "disc_updates": 1}, {"label_smoothing": 0.0, "edge_form": "squared"}),
    "first-d-lr3e-3-x5": (FIRST_D, {"disc_lr": 3e-3, "disc_updates": 5}, {"label_smoothing": 0.0, "edge_form": "paper"}),
    "release-d-x3": (RELEASE_D, {"disc_lr": 1e-3, "disc_updates": 3}, {"label_smoothing": 0.1, "edge_form": "paper"}),
    # without a discriminator: the edge form and the generator's release switches
    "no-disc": ({"discriminator": False}, {}, {"edge_form": "paper"}),
    "no-disc-squared-edge": ({"discriminator": False}, {}, {"edge_form": "squared"}),
    "no-disc-release-g": ({"discriminator": False, "encoder_activation": "leaky_relu", "condition_output": True,
                           "normalization": "per_vertex"}, {"grad_clip": 5.0}, {"edge_form": "paper"}),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variant", choices=sorted(VARIANTS))
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--val", type=int, default=256, help="held-out frames for the accuracy")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fakes", default="reconstruction", help="comma-separated: reconstruction,sample")
    ap.add_argument("--observer", type=int, default=0,
                    help="then train a fresh discriminator this many steps on the frozen generator (evaluate.observer_accuracy)")
    a = ap.parse_args(argv)
    from cape_lite.config import model_config, train_config
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    from cape_lite.train.trainer import Trainer
    mo, to, lo = VARIANTS[a.variant]
    tc0 = train_config("course")
    tc = replace(tc0, seed=a.seed, max_steps=a.steps, loss_weights=replace(tc0.loss_weights, **lo), **to)
    mc = model_config("course", **mo)
    _, data = make_synthcape(SynthSpec.from_profile("course"), progress=False)
    sp = split(data)
    rng = np.random.default_rng(0)
    val = np.sort(rng.choice(sp["test"], size=min(a.val, len(sp["test"])), replace=False))
    tr = Trainer(mc, tc, data, sp["train"], a.out, val_idx=val, progress=False)
    setup = {"seed": a.seed, "edge_form": tc.loss_weights.edge_form,
             "D": None if not mc.discriminator else
             f"{len(mc.disc_filters)} blocks {mc.disc_filters}, K {mc.disc_K or mc.K}, "
             f"{'shared' if mc.disc_shared_condition else 'own'} C, s {tc.loss_weights.label_smoothing}, "
             f"lr {tc.disc_lr}, x{tc.disc_updates}"}
    tr._fresh()
    order = np.random.default_rng(a.seed).permutation(sp["train"])
    t0, acc = time.time(), {}
    for step in range(1, a.steps + 1):
        b = (step - 1) % (len(order) // tc.batch_size)
        out = tr.train_step(order[b * tc.batch_size:(b + 1) * tc.batch_size])
        for k, v in out.items():
            acc.setdefault(k, []).append(v)
        if step % a.every == 0:
            row = {"variant": a.variant, "step": step, "s": round(time.time() - t0, 1), **setup,
                   **{k: round(float(np.mean(v)), 4) for k, v in acc.items()},
                   "val_mm": round(tr.validate(), 4)}
            if tr.discriminator is not None:
                row["disc_acc"] = round(tr.discriminator_accuracy(), 4)
            print(json.dumps(row), flush=True)
            acc = {}
    from cape_lite.train.evaluate import frame_metrics, model_reconstructor
    from cape_lite.nn.model import clothed_region_mask
    fm = frame_metrics(model_reconstructor(tr.model), data, val, tr.body, clothed_region_mask(tr.body))
    print(json.dumps({"variant": a.variant, "final": True, **setup, "val_mm": round(float(fm["mean_mm"].mean()), 4),
                      "high_mm": round(float(fm["high_mm"].mean()), 4), "low_mm": round(float(fm["low_mm"].mean()), 4),
                      "normal_deg": round(float(fm["normal_deg"].mean()), 3)}), flush=True)
    if a.observer:
        from cape_lite.train.evaluate import observer_accuracy
        t1 = time.time()
        for fake in a.fakes.split(","):
            r = observer_accuracy(tr.model, data, sp["train"], val, fake=fake, steps=a.observer,
                                  observer_config=model_config("course"))
            print(json.dumps({"variant": a.variant, "observer": fake, **r, "s": round(time.time() - t1, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
