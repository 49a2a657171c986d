"""Execute the course's notebooks under one profile, save their outputs in place, and record how
long each took in ``notebooks/timings.json`` (what chapter 00's time table prints). The chapters run
in order and chapter 00 last, so that its table shows the times of the same run; appendices run
after the chapter they belong to.

    python scripts/run_notebooks.py                          # every notebook, profile course
    python scripts/run_notebooks.py 06_sampling_and_latent_space.ipynb   # one (its entry is updated)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from strip_dead_views import strip  # noqa: E402  (the saved notebooks must not point at dead servers)
from cape_lite._io import atomic_write_bytes  # noqa: E402
NOTEBOOKS = ROOT / "notebooks"
TIMINGS = NOTEBOOKS / "timings.json"


def order(names):
    """Chapters by number, each appendix (``A5_…`` belongs to ``05_…``) after its chapter, 00 last."""
    def key(name):
        tag = name[:2]
        chapter = int(tag[1]) if tag[0] == "A" else int(tag)
        return (chapter == 0, chapter, tag[0] == "A", name)
    return sorted(names, key=key)


def write_timings(entries: dict, profile: str) -> None:
    old = json.loads(TIMINGS.read_text()) if TIMINGS.exists() else {}
    if old.get("profile") != profile or old.get("cores") != os.cpu_count():
        old = {}  # times of another profile or machine are not comparable: start over
    old.update(entries)  # {notebook file name: wall seconds}, beside "profile" and "cores"
    old.update(profile=profile, cores=os.cpu_count())
    # atomic: an interrupted run keeps the previous table
    atomic_write_bytes(TIMINGS, (json.dumps(old, indent=1, sort_keys=True) + "\n").encode())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("notebooks", nargs="*", help="file names in notebooks/ (default: all)")
    p.add_argument("--profile", default=os.environ.get("CAPE_LITE_PROFILE", "course"))
    a = p.parse_args(argv)
    names = a.notebooks or [f.name for f in NOTEBOOKS.glob("[0-9A][0-9]_*.ipynb")]
    missing = [n for n in names if not (NOTEBOOKS / n).exists()]
    if missing:
        print(f"error: no such notebook in {NOTEBOOKS}: {', '.join(missing)}", file=sys.stderr)
        return 2
    env = dict(os.environ, CAPE_LITE_PROFILE=a.profile)
    jupyter = Path(sys.executable).with_name("jupyter")
    for name in order(names):
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        r = subprocess.run([str(jupyter), "nbconvert", "--to", "notebook", "--execute", "--inplace",
                            "--ExecutePreprocessor.timeout=1800", name], cwd=NOTEBOOKS, env=env)
        if r.returncode:
            return r.returncode
        write_timings({name: round(time.perf_counter() - t0, 1)}, a.profile)
        strip(NOTEBOOKS / name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
