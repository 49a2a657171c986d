"""Where does a trained generator keep the pose? Three probes on held-out frames of its own
training data (the shipped model by default):

* the KL of each latent dimension to N(0, I), in nats (an unused dimension has ~0);
* a ridge regression from μ to the 126-number pose condition, held-out R² (how much pose the
  code carries);
* the decoder's change when only the pose condition is swapped for another frame's, against when
  only the code is swapped (mm, mean per vertex), next to how much two data frames differ.

    python scripts/latent_pose_probe.py [--checkpoint PATH] [--profile course]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from sklearn.linear_model import Ridge

from cape_lite.data.splits import heldout_frames, split
from cape_lite.sample.generate import find_training_data, load_pretrained
from cape_lite.train.checkpoint import load_checkpoint


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="a generator checkpoint (default: the shipped one)")
    ap.add_argument("--profile", default="course", help="whose SynthCAPE to look for in the cache")
    ap.add_argument("--frames", type=int, default=1500, help="training frames for the probe")
    a = ap.parse_args(argv)
    model, info = load_pretrained() if a.checkpoint is None else load_checkpoint(a.checkpoint)
    data, path = find_training_data(info, a.profile)
    if data is None:
        raise SystemExit("the generator's training data is not in the cache: build it with "
                         f"`python -m cape_lite synth --profile {a.profile}`")
    s = split(data)
    rng = np.random.default_rng(0)
    train = rng.choice(s["train"], min(a.frames, len(s["train"])), replace=False)
    held = heldout_frames(s)
    held = rng.choice(held, min(600, len(held)), replace=False)

    def inputs(idx):
        return tuple(torch.as_tensor(x[idx]) for x in (data.disp, data.rot, data.clo_label))

    with torch.no_grad():
        codes = [model.encode(*inputs(idx)) for idx in (train, held)]
    mu = [c[0].numpy() for c in codes]
    logvar = np.concatenate([c[1].numpy() for c in codes])
    mu_all = np.concatenate(mu)
    kl = 0.5 * (mu_all ** 2 + np.exp(logvar) - 1 - logvar).mean(0)
    print(f"data: {path.name}; {len(train)} training and {len(held)} held-out frames")
    print("KL per latent dimension (nats):", " ".join(f"{x:.2f}" for x in kl), f"| sum {kl.sum():.1f}")
    probe = Ridge(alpha=1.0).fit(mu[0], data.rot[train])
    y = data.rot[held]
    r2 = 1 - ((probe.predict(mu[1]) - y) ** 2).sum() / ((y - data.rot[train].mean(0)) ** 2).sum()
    print(f"pose condition from μ (ridge), held-out R²: {r2:.3f}")
    n = min(200, len(held))
    disp, rot, clo = inputs(held[:n])
    z = torch.as_tensor(mu[1][:n])
    other = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        base = model.decode(z, rot, clo)
        pose_only = (model.decode(z, rot[other], clo) - base).norm(dim=-1).mean()
        code_only = (model.decode(z[other], rot, clo) - base).norm(dim=-1).mean()
    frames = (disp - disp[other]).norm(dim=-1).mean()
    print(f"decoder change, mean per vertex: only the pose swapped {1000 * pose_only:.2f} mm; only the code swapped "
          f"{1000 * code_only:.2f} mm; two data frames differ by {1000 * frames:.2f} mm")


if __name__ == "__main__":
    main()
