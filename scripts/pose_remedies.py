"""Why does CAPE's generator ignore the pose, and what makes it use it? Short course runs on
SynthCAPE, each a switch of the configuration, measured by the pose response against the drape
(:mod:`cape_lite.sample.pose_response`), the held-out reconstruction and the KL. The measurement
behind the course profile's ``cross_frame`` (notebooks 04–05):

    OMP_NUM_THREADS=1 python scripts/pose_remedies.py VARIANT --steps 400 --out DIR

and at full length on the training set's own outfits (notebook A5's code-reading blend shapes, at
rank 64 and 256 and with a ridge penalty on them; the ``course`` rows there are Table 2's CAPE
seeds, measured with ``--checkpoint``):

    OMP_NUM_THREADS=1 python scripts/pose_remedies.py course-blend-code --steps 2016 --seed 0 --outfits seen --out DIR
    OMP_NUM_THREADS=1 python scripts/pose_remedies.py course-blend-code-l2-1e-3 --steps 2016 --seed 0 --outfits seen \
        --targets /tmp/seen-targets.pkl --out DIR
    OMP_NUM_THREADS=1 python scripts/pose_remedies.py course --steps 2016 --seed 0 --outfits seen \
        --checkpoint TABLE2_DIR/cape/seed-0/checkpoint.pt --out DIR
    OMP_NUM_THREADS=1 python scripts/pose_remedies.py course-refit --steps 2016 --seed 0 --outfits seen \
        --checkpoint TABLE2_DIR/cape/seed-0/checkpoint.pt --targets /tmp/seen-targets.pkl --out DIR   # what ships

Appends a row per variant to ``--jsonl`` (default the shipped ``course-measurements.jsonl``).
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

VARIANTS = {
    # name: (ModelConfig overrides, TrainConfig overrides, LossWeights overrides), on top of the
    # course profile as it stood when these were measured (the paper's objective: cross_frame 0)
    "paper-objective": ({}, {"cross_frame": 0.0}, {}),
    "kl-x10": ({}, {"cross_frame": 0.0}, {"kl": 8e-3}),
    "kl-x100": ({}, {"cross_frame": 0.0}, {"kl": 8e-2}),
    "condition-encoder": ({"condition_encoder": True}, {"cross_frame": 0.0}, {}),
    "cross-outfit-0.5": ({}, {"cross_frame": 0.5}, {}),
    "cross-outfit-1.0": ({}, {"cross_frame": 1.0}, {}),
    "cross-sequence-1.0": ({}, {"cross_frame": 1.0, "cross_frame_group": "sequence"}, {}),
    "cross-outfit-1.0-x1": ({}, {"cross_frame": 1.0, "disc_updates": 1}, {}),
    "cross-outfit-1.0-nodisc": ({"discriminator": False}, {"cross_frame": 1.0}, {}),
    "blend64": ({"pose_blend": 64}, {"cross_frame": 0.0}, {}),
    "cross-outfit-1.0-blend64": ({"pose_blend": 64}, {"cross_frame": 1.0}, {}),
    "cross-outfit-0.5-blend64": ({"pose_blend": 64}, {"cross_frame": 0.5}, {}),
    # the course profile as shipped (pose_blend 64, cross_frame 1.0), and with blend shapes that
    # read the code z: each garment its own correctives (bare skin, fold texture)
    "course": ({}, {}, {}),
    "course-blend-code": ({"pose_blend_code": True}, {}, {}),
    # the same at rank 256: a ridge with this structure (scripts/garment_response.py) scores arms-up
    # +0.73 at rank 64 and +0.78 at full rank, so rank 64 may bind
    "course-blend-code-256": ({"pose_blend_code": True, "pose_blend": 256}, {}, {}),
    # the same map penalised like a ridge regression (TrainConfig.blend_weight_decay, Adam's L2 on the
    # blend shapes alone): 1e-3 is about the restoring force of the trained map shrunk by 30 %
    "course-blend-code-l2-1e-3": ({"pose_blend_code": True}, {"blend_weight_decay": 1e-3}, {}),
    "course-blend-code-l2-1e-2": ({"pose_blend_code": True}, {"blend_weight_decay": 1e-2}, {}),
    # the course network with its blend shapes fitted in closed form after training (pose_refit_rank,
    # train/pose_refit.py): what ships. Every variant above was measured without that stage
    "course-refit": ({}, {"pose_refit_rank": 256}, {}),
}


def summarise(rows) -> dict:
    """Over every type and covered vertex: per ramp (ratio, correlation), and their means; per
    ramp the model's mean |ΔD| on the skin the drape leaves bare (mm)."""
    per = {r["ramp"]: (round(r["ratio"], 3), round(r["correlation"], 3)) for r in rows
           if r["clothing"] == "all" and r["region"] == "covered"}
    bare = {r["ramp"]: round(r["bare_mm"], 3) for r in rows if r["clothing"] == "all" and r["region"] == "covered"}
    return {"pose_response": per,
            "mean_ratio": round(float(np.mean([v[0] for v in per.values()])), 3),
            "mean_correlation": round(float(np.mean([v[1] for v in per.values()])), 3),
            "bare_mm": bare}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variant", choices=sorted(VARIANTS))
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val", type=int, default=512, help="held-out frames for the reconstruction error")
    ap.add_argument("--targets", default=None, help="a pickle of ramp_targets to reuse (made and saved when missing)")
    ap.add_argument("--outfits", choices=("fresh", "seen"), default="fresh",
                    help="fresh outfits on the average body, or the training set's own (two subjects', as notebook 06)")
    ap.add_argument("--checkpoint", default=None,
                    help="measure this trained run of VARIANT's configuration (e.g. a Table 2 seed) instead of training one")
    ap.add_argument("--jsonl", default=None)
    a = ap.parse_args(argv)
    import torch
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.config import data_path, model_config, train_config
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape, outfits as synthcape_outfits
    from cape_lite.sample import pose_response as pr
    from cape_lite.train.trainer import Trainer
    mo, to, lo = VARIANTS[a.variant]
    tc0 = train_config("course")
    tc = replace(tc0, seed=a.seed, max_steps=a.steps, loss_weights=replace(tc0.loss_weights, **lo),
                 **{"pose_refit_rank": 0, **to})
    mc = model_config("course", **mo)
    _, data = make_synthcape(SynthSpec.from_profile("course"), progress=False)
    sp = split(data)
    rng = np.random.default_rng(0)
    val = {k: np.sort(rng.choice(sp[k], size=min(a.val, len(sp[k])), replace=False))
           for k in ("test", "unseen_pose", "unseen_outfit")}
    tr = Trainer(mc, tc, data, sp["train"], a.out, val_idx=val["test"], progress=False)
    if a.checkpoint:
        from cape_lite.train.checkpoint import load_checkpoint, relevant_train_dict
        G0, info = load_checkpoint(a.checkpoint, pose_refit=False)   # the network as trained
        # the resume check's notion of "the same run" (steps and checkpointing may differ)
        same = lambda c: relevant_train_dict(c.to_dict(), mc.discriminator)  # noqa: E731
        if G0.config != mc or same(info["train_config"]) != same(tc):
            raise SystemExit(f"{a.checkpoint} is not a run of {a.variant!r} with seed {a.seed}: its model or train "
                             "config differs")
        if info["step"] != a.steps:
            raise SystemExit(f"{a.checkpoint} stopped at step {info['step']}, not at --steps {a.steps}")
        tr.model.load_state_dict(G0.state_dict())
        if tc.pose_refit_rank:  # the checkpoint's own refit when it holds one at this rank, else made here
            from cape_lite.train.pose_refit import refit_pose_blend
            G1, info1 = load_checkpoint(a.checkpoint)
            tr.refitted = G1 if info1["pose_refit"] is not None and G1.config.pose_blend == tc.pose_refit_rank else \
                refit_pose_blend(tr.model, data, sp["train"], rank=tc.pose_refit_rank, seed=a.seed)[0]
        log = Path(a.checkpoint).with_name("log.csv")
        seconds = float(np.genfromtxt(log, delimiter=",", names=True)["seconds"].sum()) if log.exists() else float("nan")
    else:
        t0 = time.time()
        tr.fit()
        seconds = time.time() - t0
    body = load_body_cached(mc.body)
    tpath = Path(a.targets) if a.targets else None
    if tpath is not None and tpath.exists():
        targets = pickle.loads(tpath.read_bytes())
        # the seen outfits stand on their subjects' bodies, the fresh ones on the average body
        if (np.abs(targets["betas"]).sum() > 0) != (a.outfits == "seen"):
            raise SystemExit(f"{tpath} holds {'seen' if a.outfits == 'fresh' else 'fresh'} outfits, not --outfits {a.outfits}")
    else:
        spec = SynthSpec.from_profile("course")
        seen = [o for o in synthcape_outfits(spec) if o["subject"] < 2] if a.outfits == "seen" else None
        targets = pr.ramp_targets(body, sim_body=load_body_cached(spec.sim_body), outfits=seen)
        if tpath is not None:
            tpath.write_bytes(pickle.dumps(targets))
    G = tr.final_model.eval()
    with torch.no_grad():
        rows = pr.pose_response(G, targets, body=body)
        kl = _kl_nats(G, tr, val["test"])
    row = {"variant": a.variant, "study": "pose_response", "steps": a.steps, "seed": a.seed, "s": round(seconds, 1),
           "outfits": a.outfits, "pose_blend": mc.pose_blend, "pose_blend_code": mc.pose_blend_code,
           "cross_frame": tc.cross_frame, "cross_frame_group": tc.cross_frame_group, "kl_weight": tc.loss_weights.kl,
           "blend_weight_decay": tc.blend_weight_decay, "pose_refit_rank": tc.pose_refit_rank,
           "discriminator": mc.discriminator, "disc_updates": tc.disc_updates, "condition_encoder": mc.condition_encoder,
           **{f"val_{k}_mm": round(tr.validate(v, model=G), 4) for k, v in val.items()},
           "kl_nats": round(kl, 2), **summarise(rows)}
    print(json.dumps(row))
    out = Path(a.jsonl) if a.jsonl else data_path("checkpoints", "course-measurements.jsonl")
    with open(out, "a") as f:
        f.write(json.dumps(row) + "\n")
    return 0


def _kl_nats(G, tr, idx) -> float:
    """The mean KL(q(z|x) ‖ N(0, I)) per frame, in nats, over the frames ``idx``."""
    from cape_lite.nn.losses import kl_divergence  # Eq. 7, the batch's mean
    tot, n = 0.0, 0
    for i in range(0, len(idx), 64):
        disp, rot, clo = tr._batch_tensors(idx[i:i + 64])
        tot += float(kl_divergence(*G.encode(disp, rot, clo))) * len(disp)
        n += len(disp)
    return tot / n


if __name__ == "__main__":
    sys.exit(main())
