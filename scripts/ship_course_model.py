"""Ship the course generator and its Table 2 beside it, from a finished ``evaluate`` run:

    python -m cape_lite evaluate --profile course --seeds 0 1 2      # trains what is missing
    python scripts/ship_course_model.py                              # then this

* ``data_samples/checkpoints/cape-course.pt``: the CAPE row's seed-0 run, exported without its
  discriminator and optimiser states (``checkpoint.export_generator``), with the ex-post Gaussian
  mixture of its training codes attached (``latent.fit_latent_density``, the sampling trick of
  the paper's Sec. 6.2);
* ``table2-course.csv`` (every row and seed), ``table2-course-summary.csv`` (mean over seeds,
  seed spread, sequence-bootstrap CI, detail measures) and ``table2-course-frames.npz`` (every
  held-out frame's mean and high-band error per row and seed, with the frames' sequence ids)
  from that run's folder.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table2", default=None, help="the evaluate run's folder (default: the cache's course-nz18)")
    ap.add_argument("--out", default=None, help="where to write (default: the package's data_samples/checkpoints)")
    ap.add_argument("--table-only", action="store_true",
                    help="ship the run's Table 2 and keep the shipped generator file as it is (it must be the run's seed 0)")
    ap.add_argument("--model-only", action="store_true",
                    help="ship the generator alone and keep the shipped Table 2 (when the run's folder holds only some rows)")
    a = ap.parse_args(argv)
    from cape_lite.train.checkpoint import attach, export_generator, load_checkpoint
    from cape_lite.config import cache_dir, data_path
    from cape_lite.nn.latent import fit_latent_density
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import SynthSpec, make_synthcape
    src = Path(a.table2) if a.table2 else cache_dir() / "table2" / "course-nz18"
    out = Path(a.out) if a.out else data_path("checkpoints")
    run = src / "cape" / "seed-0" / "checkpoint.pt"
    if not run.exists():
        print(f"no finished CAPE run at {run}: run `python -m cape_lite evaluate --profile course` first", file=sys.stderr)
        return 2
    _, data = make_synthcape(SynthSpec.from_profile("course"), progress=False)
    model, info = load_checkpoint(run, data=data)
    if info["epoch"] < info["train_config"].epochs or not info["history"][-1].get("complete", 1):
        print(f"{run} is not a finished run (epoch {info['epoch']} of {info['train_config'].epochs})", file=sys.stderr)
        return 2
    target = out / "cape-course.pt"
    if a.table_only:
        shipped = load_checkpoint(target)[1]
        if shipped["history"] != info["history"]:
            print(f"{target} is not the run {run} (their training histories differ): ship both", file=sys.stderr)
            return 2
    else:
        export_generator(run, target)
        density = fit_latent_density(model, data, split(data)["train"])
        attach(target, latent_density=density)
    if a.model_only:
        print(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB); the shipped Table 2 is unchanged")
        return 0
    for name, shipped in (("table2.csv", "table2-course.csv"), ("table2_summary.csv", "table2-course-summary.csv")):
        shutil.copyfile(src / name, out / shipped)
    # every held-out frame's errors, per row and seed (float32), with the frames' sequences: the
    # notebook's paired intervals need them and not the data
    import numpy as np
    from cape_lite._io import atomic_savez
    from cape_lite.train.table2 import load_runs
    from cape_lite.train.evaluate import SPLITS
    _, frames = load_runs(src)
    arrays = {}
    for (name, seed), fr in frames.items():
        for split_name in SPLITS:
            if f"{split_name}/index" not in fr:  # an empty split (no held-out subjects, say)
                continue
            for metric in ("mean_mm", "high_mm"):
                arrays[f"{name}|{seed}|{split_name}|{metric}"] = fr[f"{split_name}/{metric}"].astype(np.float32)
            idx = fr[f"{split_name}/index"]
            arrays[f"{split_name}|index"] = idx
            arrays[f"{split_name}|seq_id"] = data.seq_id[idx]
    atomic_savez(out / "table2-course-frames.npz", **arrays)
    print(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB), {out / 'table2-course.csv'}, "
          f"{out / 'table2-course-summary.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
