"""How real do a generator's outputs look, patch by patch and in their detail? For the trained
Table 2 networks (seed 0) and the data itself, on held-out frames of the course SynthCAPE:

* ``observer``: the held-out accuracy of a fresh patch discriminator trained after the fact
  (``evaluate.observer_accuracy``, 300 steps) to tell real frames from the network's
  reconstructions (z = μ) and, for the conditional networks, from its samples under the same pose
  and clothing type (z ~ N(0, I)); 0.5 = indistinguishable to a network of that size;
* ``highpass_share``: the share of the outputs' variation above λ = 0.2 of the graph spectrum
  (``detail.highpass_share``) next to the real frames': how much fold-scale detail survives.

Appends one JSON line per measurement to ``--out`` (default: the shipped
``data_samples/checkpoints/course-measurements.jsonl``, read by notebook 05):

    OMP_NUM_THREADS=1 python scripts/sample_realism.py
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table2", default=None, help="the evaluate run's folder (default: the cache's course-nz18)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--frames", type=int, default=256, help="held-out frames measured")
    ap.add_argument("--profile", default="course", help="the data and observer of this profile ('ci': the shipped sample)")
    a = ap.parse_args(argv)
    from cape_lite.nn.baselines import slug
    from cape_lite.train.checkpoint import load_checkpoint
    from cape_lite.config import cache_dir, data_path, model_config
    from cape_lite.data.detail import highpass_share
    from cape_lite.train.evaluate import generated_fields, observer_accuracy
    from cape_lite.nn.model import clothed_region_mask
    from cape_lite.data.splits import heldout_frames, split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    src = Path(a.table2) if a.table2 else cache_dir() / "table2" / f"{a.profile}-nz18"
    out = Path(a.out) if a.out else data_path("checkpoints", "course-measurements.jsonl")
    if a.profile == "ci":
        from cape_lite.data.synthcape import load_sample
        data = load_sample()
    else:
        _, data = make_synthcape(SynthSpec.from_profile(a.profile), progress=False)
    sp = split(data)
    rng = np.random.default_rng(0)
    pool = heldout_frames(sp)
    held = np.sort(rng.choice(pool, size=min(a.frames, len(pool)), replace=False))
    observer_cfg = model_config(a.profile)   # one observer architecture for every generator
    lines = []
    from cape_lite.body.smpl import load_body_cached
    body = load_body_cached(observer_cfg.body)
    faces, mask = body.faces.numpy(), clothed_region_mask(body)
    lines.append({"measure": "highpass_share", "model": "data (held-out frames)",
                  "value": highpass_share(data.disp[held], faces, mask=mask)})
    for name in ("CAPE", "CAPE w/o discriminator", "CoMA-1"):
        path = src / slug(name) / "seed-0" / "checkpoint.pt"
        if not path.exists():
            print(f"skipping {name}: no {path}", file=sys.stderr)
            continue
        G, info = load_checkpoint(path, data=data)
        G.eval()
        fakes = ("reconstruction", "sample") if G.config.conditional else ("reconstruction",)
        for fake in fakes:
            t0 = time.time()
            r = observer_accuracy(G, data, sp["train"], held, fake=fake, steps=a.steps, observer_config=observer_cfg)
            lines.append({"measure": "observer", "model": name, "output": fake, **r, "seconds": round(time.time() - t0, 1)})
            print(json.dumps(lines[-1]), flush=True)
            batch = {"disp": torch.as_tensor(data.disp[held], dtype=torch.float32),
                     "rot": torch.as_tensor(data.rot[held], dtype=torch.float32),
                     "clo_label": torch.as_tensor(data.clo_label[held], dtype=torch.float32)}
            outp = generated_fields(G, batch, fake, generator=torch.Generator().manual_seed(0))
            lines.append({"measure": "highpass_share", "model": name, "output": fake,
                          "value": highpass_share(outp.numpy(), faces, mask=mask)})
            print(json.dumps(lines[-1]), flush=True)
    from cape_lite._io import atomic_write_bytes
    old = out.read_text() if out.exists() else ""
    atomic_write_bytes(out, (old + "".join(json.dumps(line) + "\n" for line in lines)).encode())
    print(f"appended {len(lines)} lines to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
