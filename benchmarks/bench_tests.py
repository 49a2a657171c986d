"""Time the README's test command, ``make test``, in its two halves (the unit tests and the
notebooks under nbval), on idle cores and beside one busy loop, in a fresh clone — so that the
README's timing line comes from a script, not from memory.

    python benchmarks/bench_tests.py                          # a fresh clone of HEAD: setup, then idle + busy
    python benchmarks/bench_tests.py --busy-runs 3 --idle-runs 1
    python benchmarks/bench_tests.py --here --idle-runs 1 --busy-runs 0   # this checkout, no clone
    python benchmarks/bench_tests.py --json runs/bench_tests.json

"Busy" is the issue's own load: one ``python3 -c "while True: pass"`` at nice 0, started before
the half and ended by its PID after it — a student's browser or JupyterLab holding one core.
``make setup`` is timed and reported on its own (it is not the tests). The thread setting that
every test worker and notebook kernel used is printed (``cape_lite.config.thread_count``), and the
pass counts are read from pytest's own closing line, so a row that passed fewer tests shows it.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HALVES = ("test-unit", "test-notebooks")
COUNT_WORDS = ("passed", "failed", "errors", "error", "skipped", "xfailed", "xpassed")


def pytest_counts(output: str) -> dict:
    """The counts of pytest's closing line (``== 12 passed, 1 skipped in 3.2s ==`` or ``-q``'s
    ``12 passed, 1 skipped in 3.2s``); ``{}`` when there is none."""
    for line in reversed(output.splitlines()):
        if re.search(r"\b(passed|failed|error|errors)\b.* in [\d.]+s", line):
            found = dict((w, int(n)) for n, w in re.findall(r"(\d+) (" + "|".join(COUNT_WORDS) + r")\b", line))
            if "error" in found:
                found["errors"] = found.pop("error") + found.get("errors", 0)
            return found
    return {}


def fmt_minutes(s: float) -> str:
    m, sec = divmod(int(round(s)), 60)
    return f"{m}:{sec:02d}"


class BusyLoop:
    """One busy Python process at nice 0 for the duration of a ``with`` block, ended by its PID."""

    def __enter__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        return self

    def __exit__(self, *exc):
        os.kill(self.proc.pid, signal.SIGTERM)
        self.proc.wait(timeout=30)
        return False


def run_half(where: Path, target: str, log_dir: Path, label: str) -> dict:
    t0 = time.perf_counter()
    p = subprocess.run(["make", "--no-print-directory", target], cwd=where, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    out = p.stdout + p.stderr
    log = log_dir / f"{label}-{target}.log"
    log.write_text(out)
    return {"target": target, "seconds": round(seconds, 1), "returncode": p.returncode,
            "counts": pytest_counts(out), "log": str(log)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idle-runs", type=int, default=1, help="make test runs on idle cores")
    ap.add_argument("--busy-runs", type=int, default=1, help="make test runs beside one busy loop")
    ap.add_argument("--here", action="store_true", help="time this checkout instead of a fresh clone of HEAD")
    ap.add_argument("--keep", action="store_true", help="keep the fresh clone (its path is printed)")
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args()
    if a.idle_runs < 0 or a.busy_runs < 0 or a.idle_runs + a.busy_runs == 0:
        ap.error("--idle-runs and --busy-runs must be ≥ 0, and at least one run asked for")

    tmp = None
    if a.here:
        where = REPO
    else:
        tmp = Path(tempfile.mkdtemp(prefix="cape-lite-bench-tests-"))
        where = tmp / "clone"
        subprocess.run(["git", "clone", "--quiet", str(REPO), str(where)], check=True)
    log_dir = Path(tempfile.mkdtemp(prefix="cape-lite-bench-logs-"))
    rows = []
    try:
        setup_s = None
        if not (where / ".venv" / "bin" / "python").exists() or not a.here:
            t0 = time.perf_counter()
            s = subprocess.run(["make", "--no-print-directory", "setup"], cwd=where, capture_output=True, text=True)
            setup_s = time.perf_counter() - t0
            (log_dir / "setup.log").write_text(s.stdout + s.stderr)
            if s.returncode:
                print(s.stdout[-3000:], s.stderr[-3000:], sep="\n", file=sys.stderr)
                return 1
        py = where / ".venv" / "bin" / "python"
        threads = subprocess.run([str(py), "-c", "from cape_lite.config import thread_count, worker_count; "
                                  "print(worker_count(), thread_count('worker'))"],
                                 cwd=where, capture_output=True, text=True, check=True).stdout.split()
        plan = [("idle", i) for i in range(a.idle_runs)] + [("busy", i) for i in range(a.busy_runs)]
        for load, i in plan:
            label = f"{load}{i + 1}"
            halves = []
            for target in HALVES:
                if load == "busy":
                    with BusyLoop():
                        halves.append(run_half(where, target, log_dir, label))
                else:
                    halves.append(run_half(where, target, log_dir, label))
                print(f"  {label} {target}: {fmt_minutes(halves[-1]['seconds'])} {halves[-1]['counts']}"
                      f"{'' if halves[-1]['returncode'] == 0 else '  FAILED, see ' + halves[-1]['log']}", flush=True)
            rows.append({"load": load, "run": i + 1, "halves": halves})
    finally:
        if tmp is not None and not a.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            print(f"fresh clone kept at {where}")

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_body import machine_line, print_table
    print(machine_line())
    print(f"workers {threads[0]} (pytest -n auto), threads per worker and per notebook kernel {threads[1]}; "
          f"{'this checkout' if a.here else 'a fresh clone of HEAD'}"
          + (f"; make setup {fmt_minutes(setup_s)}" if setup_s is not None else ""))
    body = []
    for r in rows:
        u, n = r["halves"]
        total = u["seconds"] + n["seconds"]
        ok = all(h["returncode"] == 0 for h in r["halves"])
        body.append([f"{r['load']} {r['run']}", fmt_minutes(u["seconds"]), str(u["counts"].get("passed", 0)),
                     str(u["counts"].get("skipped", 0)), fmt_minutes(n["seconds"]), str(n["counts"].get("passed", 0)),
                     fmt_minutes(total), "yes" if ok else "NO"])
    print_table("make test, its two halves (min:s)", ["run", "unit", "passed", "skipped", "notebooks", "cells passed",
                                                      "total", "green"], body)
    for load, target in (("idle", 10), ("busy", 15)):
        totals = [sum(h["seconds"] for h in r["halves"]) for r in rows if r["load"] == load]
        if totals:
            print(f"README: make test's tests took {', '.join(fmt_minutes(t) for t in totals)} "
                  f"{'on idle cores' if load == 'idle' else 'beside one busy loop'} (target ≤ {target} min)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"setup_seconds": setup_s, "workers": int(threads[0]),
                                            "threads": int(threads[1]), "rows": rows}, indent=1))
    return 0 if all(h["returncode"] == 0 for r in rows for h in r["halves"]) else 1


if __name__ == "__main__":
    sys.exit(main())
