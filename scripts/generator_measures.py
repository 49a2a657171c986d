"""What Fig. 1, 5 and 6 claim of a generator, measured (:mod:`cape_lite.sample.measures`): type control
(painted skin, holes, |D| on always-bare skin per type × pose), locality (the model's change where the
drape leaves the cloth still, per ramp), type switch (one code, four labels; read by the clothing-type
judge and by the sleeve/trouser-length rule) and diversity (samples against fresh outfits), for each
candidate sampler, with the drape's numbers beside; then the sampler the measures choose. Fresh
garments are made and draped cold on ``--seed``. Prints the tables (markdown), writes every row to
``--csv`` and, with ``--table2``, the summary columns into Table 2's summary CSV (the CAPE rows and
the drape's reference row).

    OMP_NUM_THREADS=1 python scripts/generator_measures.py --seed 3817 --csv /tmp/generator_measures.csv
    OMP_NUM_THREADS=1 python scripts/generator_measures.py --seed 3817 \\
        --table2 data_samples/checkpoints/table2-course-summary.csv
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _fmt(x, d=2):
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{d}f}"


def _table(head, rows):
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] * len(head)) + "|")
    for r in rows:
        print("| " + " | ".join(str(c) for c in r) + " |")
    print()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, required=True, help="the fresh garments' and the samples' seed")
    ap.add_argument("--checkpoint", default=None, help="a generator checkpoint (default the shipped one)")
    ap.add_argument("--n-per-type", type=int, default=48, help="fresh garments per clothing type")
    ap.add_argument("--samples", type=int, default=8, help="samples per type (type control, diversity)")
    ap.add_argument("--codes", type=int, default=8, help="codes per source (type switch)")
    ap.add_argument("--outfits-per-type", type=int, default=2, help="fresh outfits per type along each ramp")
    ap.add_argument("--csv", default=None, help="write every row here")
    ap.add_argument("--table2", default=None, help="Table 2's summary CSV to add the generator columns to")
    ap.add_argument("--candidates", default=None,
                    help="samplers to compare, e.g. 'gmm:1,prior:1' (default measures.SAMPLER_CANDIDATES)")
    a = ap.parse_args(argv)
    t0 = time.time()
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.splits import heldout_frames, split
    from cape_lite.data.synthcape import SynthSpec, load_sample
    from cape_lite.sample import measures as M
    from cape_lite.sample.generate import DEFAULT_SAMPLER, load_pretrained
    from cape_lite.train.evaluate import ClothingTypeJudge
    if a.checkpoint:
        from cape_lite.train.checkpoint import load_checkpoint
        model, info = load_checkpoint(a.checkpoint)
        model.eval()
    else:
        model, info = load_pretrained()
    density = info.get("latent_density")
    body = load_body_cached(model.config.body)
    sim = load_body_cached(SynthSpec.from_profile("course").sim_body)
    log = lambda *m: print(f"[{time.time() - t0:7.1f} s]", *m, file=sys.stderr, flush=True)  # noqa: E731

    # the drape's ground truth, read back from the cache chapter 06 and the demo share when drawn before
    targets, ramps = M.cached_targets(body, a.n_per_type, a.outfits_per_type, a.seed, sim, progress=True)
    log(f"the drape: {len(targets['types'])} fresh garments × {len(targets['pose_names'])} poses, "
        f"{len(ramps['types'])} fresh outfits along {len(M.RAMPS)} ramps")
    sample = load_sample()
    sp = split(sample)
    judge = ClothingTypeJudge(sample, sp["train"])
    held = heldout_frames(sp)
    ceiling = judge.accuracy(sample, held)
    log(f"judge trained on the shipped sample: {100 * ceiling:.1f} % on its {len(held)} held-out frames")

    cands = M.SAMPLER_CANDIDATES if a.candidates is None else \
        tuple((s.split(":")[0], float(s.split(":")[1])) for s in a.candidates.split(","))
    default = (DEFAULT_SAMPLER["sampler"], float(DEFAULT_SAMPLER["temperature"]))
    if default not in cands:
        cands = (default,) + tuple(cands)
    local = M.locality(M.ModelGenerator(model, body, "prior", 1.0), ramps, body)   # μ codes: the sampler plays no part
    results = {}
    for cand in cands:
        if cand[0] == "gmm" and density is None:
            log(f"skipping {cand}: the checkpoint has no latent density")
            continue
        gen = M.ModelGenerator(model, body, cand[0], cand[1], density=density if cand[0] == "gmm" else None)
        r = M.measure_generator(gen, targets, None, body, n_samples=a.samples, n_codes=a.codes, seed=a.seed, judge=judge)
        r["locality"] = local
        r["summary"] = M.summarize(r["type_control"], local, r["type_switch"], r["diversity"])
        results[cand] = r
        log(f"measured {cand}")
    decision = M.decide_sampler({k: r["summary"] for k, r in results.items()})
    chosen = decision["choice"]
    shown = default if default in results else chosen
    name = lambda c: f"{c[0]} T={c[1]:g}"  # noqa: E731
    R = results[shown]

    print(f"# Generator measures — seed {a.seed}, {a.n_per_type} fresh garments per type, {a.samples} samples per "
          f"type, {a.codes} codes per source, {a.outfits_per_type} outfits per type per ramp; sampler shown: "
          f"{name(shown)}\n")
    print("## Type control (model / drape)\n")
    _table(["clothing", "pose", "painted %", "drape", "holes %", "drape", "bare |D| (mm)", "drape"],
           [[r["clothing"], r["pose"], _fmt(r["painted_pct"], 1), _fmt(r["drape_painted_pct"], 1), _fmt(r["holes_pct"], 1),
             _fmt(r["drape_holes_pct"], 1), _fmt(r["bare_mm"]), _fmt(r["drape_bare_mm"])] for r in R["type_control"]])
    print("## Locality: mean |ΔD| (mm) where the drape leaves the cloth still (< 0.5 mm) and where it moves\n")
    _table(["ramp", "clothing", "still %", "off-region model", "drape", "moving model", "drape"],
           [[r["ramp"], r["clothing"], _fmt(r["still_pct"], 1), _fmt(r["offregion_mm"]), _fmt(r["drape_offregion_mm"]),
             _fmt(r["moving_mm"]), _fmt(r["drape_moving_mm"])] for r in local])
    print(f"## Type switch: share of decodes read as the label asked for (%); judge's held-out accuracy "
          f"{100 * ceiling:.1f} % (the ceiling)\n")
    sw = {(r["pose"], r["reader"], r["source"]): r for r in R["type_switch"]}
    srcs = ["all", "prior"] + [s for s in ("shortlong", "shortshort", "longshort", "longlong")]
    _table(["pose", "reader", "drape"] + srcs,
           [[p, rd, _fmt(sw[p, rd, "all"]["drape_pct"], 0)] + [_fmt(sw[p, rd, s]["model_pct"], 0) for s in srcs]
            for p in targets["pose_names"] for rd in ("judge", "rule")])
    print("## Diversity: mean pairwise distance over the always-covered region (mm), samples / fresh outfits\n")
    _table(["clothing", "pose", "samples (mm)", "fresh outfits (mm)", "diversity"],
           [[r["clothing"], r["pose"], _fmt(r["model_mm"]), _fmt(r["drape_mm"]), _fmt(r["diversity"])] for r in R["diversity"]])
    print("## The sampler\n")
    keys = ("painted_pct", "holes_pct", "bare_mm", "type_switch_pct", "diversity")
    _table(["sampler"] + list(keys) + ["error %", "eligible"],
           [[name(c)] + [_fmt(results[c]["summary"][k]) for k in keys] + [_fmt(decision["error_pct"][c]),
                                                                        "yes" if c in decision["eligible"] else "no"]
            for c in results])
    s = R["summary"]
    print(f"drape: painted {_fmt(s['drape_painted_pct'])} %, holes {_fmt(s['drape_holes_pct'])} %, bare "
          f"{_fmt(s['drape_bare_mm'])} mm, off-region {_fmt(s['drape_offregion_mm'])} mm, type switch "
          f"{_fmt(s['drape_type_switch_pct'])} % ({s['type_switch_reader']} on the drape's frames)")
    print(f"choice: {name(chosen)} (error = mean of painted %, holes %, 100 − type switch %, among diversity ≥ "
          f"{M.DIVERSITY_FLOOR}); the library's DEFAULT_SAMPLER: {name(default)}"
          f"{'' if chosen == default else ' — DIFFERS: set generate.DEFAULT_SAMPLER to the choice'}")

    if a.csv:
        from cape_lite._io import write_csv_rows
        out = []
        for c, r in results.items():
            for measure in ("type_control", "locality", "type_switch", "diversity"):
                out += [{"measure": measure, "sampler": name(c), "seed": a.seed, **row} for row in r[measure]]
            out.append({"measure": "summary", "sampler": name(c), "seed": a.seed, **r["summary"],
                        "error_pct": decision["error_pct"][c], "chosen": c == chosen})
        write_csv_rows(a.csv, out)
        log(f"wrote {len(out)} rows to {a.csv}")
    if a.table2:
        from cape_lite.train import table2
        table2.add_generator_measures(a.table2, {"CAPE": R["summary"]}, drape=R["summary"])
        log(f"added the generator columns ({name(shown)}) to {a.table2}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
