"""The study's command line: ``make | serve | links | export | analyse``, each a subcommand with
its own ``--help`` (chapter 07). Usable on its own (``python -m cape_lite.study make --help``) and
meant to be mounted by the package's command line as ``python -m cape_lite study …`` through
:func:`add_parser`; every command only calls library functions.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_parser", "run", "main", "DEFAULT_BASE_URL"]

DEFAULT_BASE_URL = "http://127.0.0.1:8050"


def add_parser(sub, fmt=argparse.ArgumentDefaultsHelpFormatter):
    """Add the ``study`` command (with one subparser per action) to ``sub`` (an
    ``ArgumentParser.add_subparsers()`` object); returns the ``study`` parser."""
    s = sub.add_parser("study", formatter_class=fmt, help="the real-vs-fake user study: make | serve | links | export | analyse",
                       description="The real-vs-fake 2AFC user study (chapter 07). `study ACTION --help` for one action.")
    _actions(s, fmt)
    return s


def _actions(s, fmt):
    acts = s.add_subparsers(dest="action", metavar="ACTION", required=True)

    def action(name, help_, description):
        # the plain formatter: every help text below says its own default
        a = acts.add_parser(name, formatter_class=argparse.HelpFormatter, help=help_, description=description)
        a.add_argument("--study", required=True, help="the study's folder (study.sqlite, renders/, plan.json)")
        a.set_defaults(func=run)
        return a

    m = action("make", "build a study: pairs, renders, plan, database, admin key",
               "Build a study in --study: matched real/fake pairs, their renders, the plan, study.sqlite and "
               "admin_key.txt (sizes from the profile's StudyConfig), and print one full rater link per person.")
    m.add_argument("--profile", default=None, help="sizes from this profile (default: $CAPE_LITE_PROFILE or course)")
    m.add_argument("--data", default=None, help="a packed dataset .npz (default: the profile's SynthCAPE)")
    m.add_argument("--raters", type=int, default=None,
                   help="number of raters (default: the fewest that see every pair --raters-per-pair times)")
    m.add_argument("--pairs", type=int, default=None,
                   help="test pairs, split between varied poses and A-pose (a multiple of the 4 types) as the profile "
                        "does (default: the profile's; ci 8, course 24, paper 700)")
    m.add_argument("--raters-per-pair", type=int, default=None,
                   help="raters who see each test pair (default: the profile's; ci 3, course 5, paper 10 as the paper); "
                        "with --raters, each rater gets pairs × raters-per-pair / raters of the test pairs "
                        "(e.g. --profile course --raters 30 --raters-per-pair 5: 4 each)")
    m.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    m.add_argument("--overwrite", action="store_true", help="replace an existing study database")
    m.add_argument("--base-url", default=DEFAULT_BASE_URL,
                   help=f"the address the raters will open (where `study serve` will be reached), for the printed links (default: {DEFAULT_BASE_URL})")
    v = action("serve", "serve the rater pages and the admin views (waitress)",
               "Serve the study: rater pages at /r/<token>, progress at /admin/progress?key=…, answers at "
               "/admin/export.csv?key=…; prints the full rater links.")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1; 0.0.0.0 for a class network)")
    v.add_argument("--port", type=int, default=8050, help="port (default: 8050)")
    v.add_argument("--threads", type=int, default=8, help="worker threads (default: 8)")
    v.add_argument("--connection-limit", type=int, default=None,
                   help="most connections open at once (default: what the file limit allows, at most 8192)")
    v.add_argument("--channel-timeout", type=float, default=30.0,
                   help="close a connection silent for this many seconds (default: 30)")
    k = action("links", "print the full rater links", "Print one full rater link per person, in rater order.")
    k.add_argument("--base-url", default=DEFAULT_BASE_URL, help=f"the address the raters open, e.g. http://myhost:8050 (default: {DEFAULT_BASE_URL})")
    e = action("export", "the answers as CSV (spreadsheet-safe)",
               "Write every answer as CSV (cells a spreadsheet would run as a formula are neutralised).")
    e.add_argument("--out", default=None, help="CSV file (default: stdout)")
    e.add_argument("--with-tokens", action="store_true", help="include the rater tokens")
    y = action("analyse", "fooling rate, bootstrap CI, mixed model, by clothing type",
               "Analyse the answers: the paper's fooling rate, a two-level bootstrap, a crossed mixed model.")
    y.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    y.add_argument("--max-catch-fooled", type=float, default=0.0,
                   help="exclude raters fooled on more than this fraction of catch trials (default: 0)")
    y.add_argument("--bootstrap", type=int, default=2000, help="bootstrap replicates (default: 2000)")
    y.add_argument("--json", default=None, help="also write the results as JSON here")


def run(a) -> int:
    """Run a parsed study command; bad input exits 2 with a message naming what was expected."""
    from .plan import PlanError
    from .store import StoreError
    try:
        return _run(a, Path(a.study))
    except (StoreError, PlanError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _run(a, study) -> int:
    from .app import rater_links
    from .store import Store
    if a.action == "make":
        from .build import make_study
        _check_base(a.base_url)
        from .build import study_size
        from ..config import get_profile
        size = study_size(get_profile(a.profile).study, n_pairs=a.pairs, raters_per_pair=a.raters_per_pair, n_raters=a.raters)
        if (study / "study.sqlite").exists() and not a.overwrite:
            raise FileExistsError(f"{study / 'study.sqlite'} exists; pass --overwrite to replace it")
        print(f"{size['n_test']} test pairs ({size['varied_pairs']} in varied poses, {size['apose_per_type']} A-pose per type), "
              f"{size['n_raters']} raters, each pair seen by {size['each_pair_seen']}"
              + (f", {size['trials_per_rater']} test pairs per rater" if size["trials_per_rater"] else ""), flush=True)
        data = None
        if a.data:
            from ..data.datasets import load
            data = load(a.data, None)
        s = make_study(study, a.profile, data=data, seed=a.seed, n_raters=a.raters, overwrite=a.overwrite,
                       n_pairs=a.pairs, raters_per_pair=a.raters_per_pair)
        print(f"study in {study}: {len(s.tokens())} raters, {s.plan().n_answers()} answers expected")
        print(f"admin key in {study / 'admin_key.txt'}; rater links (one per person; the server is "
              f"`study serve --study {study}` reached at {a.base_url.rstrip('/')}):")
        for link in rater_links(s, a.base_url):
            print(f"  {link}")
        return 0
    if a.action == "serve":
        from .app import serve
        Store(study / "study.sqlite")  # refuses a missing or foreign database before binding the port
        if not 1 <= a.threads <= 256:
            raise ValueError(f"--threads must be in 1..256, got {a.threads}")
        serve(study, host=a.host, port=a.port, threads=a.threads, connection_limit=a.connection_limit,
              channel_timeout=a.channel_timeout)
        return 0
    store = Store(study / "study.sqlite")
    if a.action == "links":
        for link in rater_links(store, a.base_url):
            print(link)
        return 0
    if a.action == "export":
        text = store.export_csv(a.out, with_tokens=a.with_tokens)
        if a.out is None:
            sys.stdout.write(text)
        else:
            print(f"{store.count()} answers written to {a.out}")
        return 0
    from .stats import summary
    if not 0 <= a.max_catch_fooled <= 1:
        raise ValueError(f"--max-catch-fooled is a fraction in [0, 1], got {a.max_catch_fooled}")
    if a.bootstrap < 10:
        raise ValueError(f"--bootstrap needs at least 10 replicates, got {a.bootstrap}")
    res = summary(store.answers(), max_catch_fooled=a.max_catch_fooled, n_boot=a.bootstrap, seed=a.seed)
    p, b = res["paper"], res["bootstrap"]
    ex = res["exclusion"]
    print(f"answers {p['n_answers']} from {p['n_raters']} raters; excluded by catch trials: {res['excluded_raters']} "
          f"({ex['excluded_raters']} of {ex['raters']} raters fooled on more than {ex['max_fooled']:.0%} of their catch trials, "
          f"{ex['excluded_test_answers']} test answers set aside)")
    print(f"fooling rate (mean ± std over raters, as the paper): {100 * p['mean']:.1f} ± {100 * p['std']:.1f} %")
    print(f"pooled {100 * b['rate']:.1f} %, two-level bootstrap 95 % CI [{100 * b['lo']:.1f}, {100 * b['hi']:.1f}] %")
    if "mixed" in res:
        m = res["mixed"]
        print(f"mixed model (rater × item): {100 * m['rate']:.1f} % [{100 * m['lo']:.1f}, {100 * m['hi']:.1f}], "
              f"z = {m['z']:.2f} against 50 %, p = {m['p']:.3g}")
    print(res["by_clothing"].to_string(index=False))
    if a.json:
        out = {k: (v.to_dict("records") if hasattr(v, "to_dict") else v) for k, v in res.items()}
        from .._io import atomic_write_bytes
        atomic_write_bytes(a.json, json.dumps(out, indent=1).encode())
    return 0


def _check_base(base_url):
    """Refuse a bad --base-url before minutes of rendering."""
    import re
    if not re.match(r"^https?://[^/\s]+", str(base_url)):
        raise ValueError(f"--base-url must be like 'http://host:port', got {base_url!r}")


def main(argv=None) -> int:
    """``python -m cape_lite.study ACTION …``: the study's command line on its own."""
    p = argparse.ArgumentParser(prog="python -m cape_lite.study", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                description="The real-vs-fake 2AFC user study (chapter 07). `ACTION --help` for one action.")
    _actions(p, argparse.ArgumentDefaultsHelpFormatter)
    a = p.parse_args(argv)
    return a.func(a)
