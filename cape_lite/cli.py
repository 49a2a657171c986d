"""Command line: ``python -m cape_lite demo | build-body | synth | train | evaluate | explore |
study | fit``; each command only calls library functions (no logic lives only here)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace

from .config import apply_thread_policy


def _cmd_build_body(a) -> int:
    try:
        import anny  # noqa: F401
        import pymeshlab  # noqa: F401
    except ImportError:
        print("build-body needs the 'assets' extra: pip install -e '.[assets]'", file=sys.stderr)
        return 2
    from .body.openbody import BuildParams
    from .body.openbody_build import build_open_body
    params = BuildParams(n_shapes=a.shapes, n_poses=a.poses, seed=a.seed)
    stats = build_open_body(a.out, params)
    if a.stats_json:
        with open(a.stats_json, "w") as f:
            json.dump(stats, f, indent=1)
    print(f"wrote {', '.join(params.levels)} to {a.out}/ in {stats['seconds']} s")
    return 0


def _cmd_demo(a) -> int:
    from .demo import run_demo
    from pathlib import Path
    from .body.smpl import BodyFileError
    try:
        written = run_demo(a.out, body_name=a.body, seed=a.seed)
    except (FileNotFoundError, BodyFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pngs = [p for p in written if p.suffix == ".png"]
    objs = [p for p in written if p.suffix == ".obj"]
    print(f"wrote {len(pngs)} pictures and {len(objs)} meshes (OBJ, <shape>_<pose>.obj) to {Path(a.out).resolve()}/")
    for p in pngs:
        print(f"  {p}")
    return 0


def _cmd_synth(a) -> int:
    from .data.datasets import DatasetError
    from .data.synthcape import SynthSpec, make_synthcape
    spec = SynthSpec.from_profile(a.profile, seed=a.seed)
    for flag, v in (("--subjects", a.subjects), ("--sequences", a.sequences), ("--frames", a.frames)):
        if v is not None and v < 1:
            print(f"error: {flag} must be ≥ 1, got {v}", file=sys.stderr)
            return 2
    spec = replace(spec, subjects=a.subjects or spec.subjects, sequences_per_outfit=a.sequences or spec.sequences_per_outfit,
                   frames=a.frames or spec.frames)
    try:
        path, data = make_synthcape(spec, path=a.out, force=a.force, report=a.report)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"SynthCAPE: {data} → {path}")
    q = data.meta.get("generator", {}).get("quality") if isinstance(data.meta.get("generator"), dict) else None
    q = q or data.meta.get("quality")
    if q is not None:
        print(json.dumps(q, indent=1))
    from .data.detail import detail_measures, format_detail_measures
    detail = (q or {}).get("detail") or detail_measures(data)  # measured now for a file that lacks them
    print("detail measures (against the course's targets for its data):\n" + format_detail_measures(detail))
    return 0


def _training_data(profile, data_path, body_name=None):
    from .body.smpl import load_body_cached
    from .data.datasets import load
    from .data.synthcape import SynthSpec, make_synthcape
    if data_path:
        from .config import get_profile
        return load(data_path, load_body_cached(body_name or get_profile(profile).model_body))
    return make_synthcape(SynthSpec.from_profile(profile))[1]


def _guarded(run) -> int:
    """Run a command's work; bad data or checkpoints exit 2, a diverged training 3, with the message."""
    from .train.checkpoint import CheckpointError
    from .data.clothing import ClothingTypeError
    from .data.datasets import DatasetError
    from .body.smpl_files import BodyFileError
    from .train.trainer import DistributedError, TrainingDiverged
    try:
        return run()
    except (DatasetError, CheckpointError, ClothingTypeError, BodyFileError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except TrainingDiverged as e:
        print(f"error: training diverged: {e}", file=sys.stderr)
        return 3
    except DistributedError as e:
        print(f"error: {e}", file=sys.stderr)
        return 4


def _cmd_train(a) -> int:
    from pathlib import Path
    from .config import cache_dir, get_profile
    from .data.splits import split
    from .config import model_config, train_config
    from .train.trainer import Trainer, init_distributed
    prof = get_profile(a.profile)
    overrides = {k: v for k, v in (("epochs", a.epochs), ("seed", a.seed), ("batch_size", a.batch_size),
                                   ("max_steps", a.max_steps), ("checkpoint_every_steps", a.checkpoint_every_steps),
                                   ("checkpoint_every_minutes", a.checkpoint_every_minutes),
                                   ("checkpoint_every", a.checkpoint_every),
                                   ("pose_refit_rank", a.pose_refit_rank)) if v is not None}
    if a.amp:
        overrides["amp"] = True
    if a.compile:
        overrides["compile"] = True if a.compile == "inductor" else a.compile
    mc = model_config(prof.name, nz=a.nz, body=a.body or prof.model_body)
    tc = train_config(prof.name, **overrides)
    out = Path(a.out) if a.out else cache_dir() / "runs" / f"cape-{prof.name}-nz{a.nz}"
    if a.body and not a.data:
        print("error: --body needs --data: a dataset packed on that body (cape_raw.pack_cape_raw)", file=sys.stderr)
        return 2

    def run():
        # under torchrun (WORLD_SIZE > 1) every process joins the group and trains its share
        rank, world, dev = init_distributed()
        try:
            if rank == 0:  # rank 0 makes (or finds) the data first; the others then read the cache
                data = _training_data(prof.name, a.data, a.body)
            if world > 1:
                import torch.distributed as dist
                dist.barrier()
            if rank != 0:
                data = _training_data(prof.name, a.data, a.body)
            parts = split(data, seed=tc.seed)
            trainer = Trainer(mc, tc, data, parts["train"], out, val_idx=parts["test"], device=dev)
            trainer.fit(resume=a.resume)
            return _report_training(trainer, a.export) if rank == 0 else 0
        finally:
            if world > 1:
                import torch.distributed as dist
                if dist.is_initialized():
                    dist.destroy_process_group()
    return _guarded(run)


def _report_training(trainer, export) -> int:
    history = trainer.history
    last = history[-1] if history else {}
    print(f"trained {last.get('epoch')} epochs ({last.get('step')} steps) in {sum(r.get('seconds', 0) for r in history) / 60:.1f} min; "
          f"held-out sequences: {last.get('val_recon_mm', float('nan')):.2f} mm mean per-vertex error")
    rep = trainer.refit_report
    if rep:
        print(f"pose blend shapes fitted in closed form after training (rank {rep['rank']}, ridge α {rep['alpha']:g} by "
              f"cross-validation over the training sequences): the residual over all vertices {rep['residual_mm']:.2f} mm → "
              f"{rep['cv_mm'][rep['alpha']]:.2f} mm on held-out sequences"
              + (f"; the generator's error on the validation frames (clothed region) {rep['val_recon_mm']:.2f} mm"
                 if "val_recon_mm" in rep else ""))
    print(f"checkpoint: {trainer.checkpoint_path}\nlog: {trainer.log_path}")
    if export:
        from .train.checkpoint import export_generator
        print(f"generator: {export_generator(trainer.checkpoint_path, export)}")
    return 0


def _default_table2_dir(profile: str, nz: int):
    from .config import cache_dir
    return cache_dir() / "table2" / f"{profile}-nz{nz}"


def _cmd_evaluate(a) -> int:
    from .config import get_profile
    from .train.table2 import load_table2, run_table2, table2_markdown
    prof = get_profile(a.profile)
    def run():
        data = _training_data(prof.name, a.data)
        rows = run_table2(prof.name, out_dir=a.out, nz=a.nz, data=data, retrain=a.retrain,
                          methods=a.methods.split(",") if a.methods else None, seeds=a.seeds,
                          references=not a.no_references)
        from pathlib import Path
        out = Path(a.out) if a.out else None
        summary = load_table2((out or _default_table2_dir(prof.name, a.nz)) / "table2_summary.csv")
        print(table2_markdown(summary))
        print(f"{len(rows)} per-seed rows in all")
        return 0
    return _guarded(run)


def _cmd_explore(a) -> int:
    """explore: the latent-space explorer as a trame web page on localhost (chapter 06)."""
    def run():
        from .sample.explore import ExplorerError
        from .sample.explore_app import serve
        try:
            return serve(a.checkpoint, port=a.port, host=a.host, open_browser=a.open)
        except ExplorerError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    return _guarded(run)


def _cmd_fit(a) -> int:
    def run():
        from .fit.smplify import FitError
        from .fit.table3 import run_table3
        if a.n is not None and a.n < 1:
            print(f"error: --n must be ≥ 1, got {a.n}", file=sys.stderr)
            return 2
        try:
            res = run_table3(a.profile, n=a.n, out=a.out, seed=a.seed, data=a.data)
        except FitError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"Table 3 replica on {len(res['rows'])} held-out examples ({res['seconds'] / len(res['rows']):.1f} s per image) "
              f"→ {res['path']}")
        print("group         n  SMPLify (m²)         SMPLify+CAPE (m²)    silhouette only (m²)  gain")
        for s in res["summary"]:
            print(f"{s['group']:<12} {s['n']:>3}  {s['smplify_mean']:.5f} ± {s['smplify_std']:.5f}    "
                  f"{s['smplify_cape_mean']:.5f} ± {s['smplify_cape_std']:.5f}    "
                  f"{s['smplify_silhouette_mean']:.5f} ± {s['smplify_silhouette_std']:.5f}  {s['gain_percent']:+.1f} %")
        return 0
    return _guarded(run)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cape_lite", description="CAPE-lite: the course's command line")
    sub = p.add_subparsers(dest="command", required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter
    d = sub.add_parser("demo", help="render the open body in several shapes and poses (PNG + OBJ)", formatter_class=fmt)
    d.add_argument("--out", default="demo_out", help="output folder")
    d.add_argument("--body", default="openbody-7k", help="a shipped body (openbody-7k, openbody-2k) or an SMPL .npz/.pkl path")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    d.set_defaults(func=_cmd_demo)
    b = sub.add_parser("build-body", formatter_class=fmt,
                       help="rebuild the open SMPL-format bodies from anny (extra 'assets')",
                       description="Rebuild openbody-7k and openbody-2k from anny (needs the 'assets' extra). "
                                   "The default --out replaces the shipped bodies in data_samples/body/.")
    b.add_argument("--out", default="data_samples/body", help="output folder (the default replaces the shipped bodies)")
    b.add_argument("--shapes", type=int, default=600, help="adult anny shapes sampled for the PCA shape space")
    b.add_argument("--poses", type=int, default=3000, help="random poses for fitting the pose blend shapes")
    b.add_argument("--seed", type=int, default=0, help="random seed")
    b.add_argument("--stats-json", default=None, help="also write the build statistics here")
    b.set_defaults(func=_cmd_build_body)
    y = sub.add_parser("synth", formatter_class=fmt, help="generate (or reuse) a SynthCAPE dataset sized by the profile")
    y.add_argument("--profile", default=None, help="ci, course or paper (default: $CAPE_LITE_PROFILE or course)")
    y.add_argument("--seed", type=int, default=0, help="random seed")
    y.add_argument("--subjects", type=int, default=None, help="subjects seen in training, one outfit per clothing type each (default: the profile's)")
    y.add_argument("--sequences", type=int, default=None, help="sequences of the training motions per outfit (default: the profile's)")
    y.add_argument("--frames", type=int, default=None, help="frames per sequence (default: the profile's)")
    y.add_argument("--out", default=None, help="output .npz (default: the cache, ~/.cache/cape_lite/synthcape/)")
    y.add_argument("--force", action="store_true", help="regenerate even if the cached file exists")
    y.add_argument("--report", action="store_true", help="also measure the drape's quality (hem rise, penetration, flips)")
    y.set_defaults(func=_cmd_synth)
    t = sub.add_parser("train", formatter_class=fmt, help="train CAPE on the profile's SynthCAPE (resumable)")
    t.add_argument("--profile", default=None, help="ci, course or paper (default: $CAPE_LITE_PROFILE or course)")
    t.add_argument("--nz", type=int, default=18, help="latent size (the paper: 18; the release's better-detail variant: 64)")
    t.add_argument("--epochs", type=int, default=None, help="override the profile's epoch count")
    t.add_argument("--seed", type=int, default=None, help="override the profile's seed")
    t.add_argument("--data", default=None, help="a packed dataset .npz (default: the profile's SynthCAPE, generated if needed)")
    t.add_argument("--body", default=None, help="the body the data is on and the network is built on: a shipped "
                   "name or an SMPL .pkl/.npz path, e.g. for real CAPE data (default: the profile's)")
    t.add_argument("--out", default=None, help="run folder (default: ~/.cache/cape_lite/runs/cape-<profile>-nz<nz>)")
    t.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    t.add_argument("--batch-size", type=int, default=None, help="override the profile's global batch size "
                   "(under torchrun, shared by the processes)")
    t.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps in all")
    t.add_argument("--checkpoint-every-steps", type=int, default=None, help="also write the resumable checkpoint "
                   "every N steps, mid-epoch too")
    t.add_argument("--checkpoint-every-minutes", type=float, default=None, help="also write it every M minutes")
    t.add_argument("--checkpoint-every", type=int, default=None, help="write it every N epochs (default: 1)")
    t.add_argument("--pose-refit-rank", type=int, default=None, help="after training, fit the pose blend shapes in "
                   "closed form at this rank (0: keep the trained ones; default: the profile's, course 256)")
    t.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA (ignored on CPU)")
    t.add_argument("--compile", nargs="?", const="inductor", default=None, metavar="BACKEND",
                   help="torch.compile the training step (default backend: inductor)")
    t.add_argument("--export", default=None, help="also write the generator alone (no optimiser state) to this .pt")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("evaluate", formatter_class=fmt,
                       help="Table 2: CAPE against PCA, CoMA-1, CoMA-4 and the ablations (trains what is missing)")
    e.add_argument("--profile", default=None, help="ci, course or paper (default: $CAPE_LITE_PROFILE or course)")
    e.add_argument("--nz", type=int, default=18, help="latent size of every method")
    e.add_argument("--data", default=None, help="a packed dataset .npz (default: the profile's SynthCAPE)")
    e.add_argument("--out", default=None, help="folder for the runs and table2.csv/.md (default: ~/.cache/cape_lite/table2/)")
    e.add_argument("--methods", default=None, help="comma-separated subset of the Table 2 rows")
    e.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="S",
                   help="train every network with each of these seeds (PCA and the references run once)")
    e.add_argument("--no-references", action="store_true",
                   help="leave out the reference rows (first frame, sequence mean)")
    e.add_argument("--retrain", action="store_true", help="retrain even finished runs")
    e.set_defaults(func=_cmd_evaluate)
    from .study.cli import add_parser as add_study_parser  # make | serve | links | export | analyse, each with its --help
    add_study_parser(sub, fmt)
    x = sub.add_parser("explore", formatter_class=fmt, help="the latent-space explorer as a web page on localhost (trame)",
                       description="The latent-space explorer (chapter 06) as a web page on localhost: sliders on "
                                   "the principal axes of the training codes (PC, in σ), clothing type, motion and "
                                   "frame, body shape β and temperature; the posed body with garment colours beside "
                                   "|D| (mm) on the canonical body. The page's state is kept in its address (reload "
                                   "or bookmark to keep it).")
    x.add_argument("--checkpoint", default=None, help="a cape_lite checkpoint (default: the shipped course generator)")
    x.add_argument("--port", type=int, default=8080, help="port on localhost")
    x.add_argument("--host", default="127.0.0.1", help="address to bind (localhost only by default)")
    x.add_argument("--open", action="store_true", help="open a browser tab")
    x.set_defaults(func=_cmd_explore)
    f = sub.add_parser("fit", formatter_class=fmt, help="Table 3: SMPLify vs SMPLify + CAPE on held-out SynthCAPE renders")
    f.add_argument("--profile", default=None, help="ci, course or paper (default: $CAPE_LITE_PROFILE or course)")
    f.add_argument("--n", type=int, default=None, help="examples (default: the profile's fit.n_examples; the paper: 120)")
    f.add_argument("--out", default=None, help="CSV (default: data_samples/checkpoints/table3-<profile>.csv)")
    f.add_argument("--seed", type=int, default=0, help="random seed (examples, cameras, keypoint noise)")
    f.add_argument("--data", default=None, help="a packed dataset .npz on the profile's body (default: the profile's SynthCAPE)")
    f.set_defaults(func=_cmd_fit)
    a = p.parse_args(argv)
    # the only busy process: all the CPUs it may use; one of several torchrun processes: one each
    apply_thread_policy("worker" if int(os.environ.get("WORLD_SIZE", "1")) > 1 else "interactive")
    return a.func(a)
