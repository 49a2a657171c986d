"""Benchmark the study's web app under load: N concurrent simulated raters over HTTP on
127.0.0.1 against `python -m cape_lite study serve` (Flask + waitress, SQLite in WAL mode with
synchronous=FULL), each answering every trial of its plan and resending each answer once (a
client that missed the reply). Reports lost and doubled answers and the latency of the two
calls of a trial (GET next, POST answer), against the same answers written in-process
straight to the store (no HTTP) in the same run.

    python benchmarks/bench_study.py                   # 50 raters × 40 answers (the issue's load)
    python benchmarks/bench_study.py --raters 10 --answers 10

Bounded: at most raters × answers trials, and a wall-clock limit (--timeout, default 300 s).
"""
from __future__ import annotations

import argparse
import io
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import requests
from PIL import Image

from cape_lite.study import Item, Store, make_plan


def study(folder, n_raters, n_answers):
    (folder / "renders").mkdir(parents=True)
    items, pairs = [], []
    for i in range(n_answers):
        for src in ("real", "fake"):
            buf = io.BytesIO()
            Image.new("RGB", (8, 8), (i % 256, 0, 0 if src == "real" else 255)).save(buf, format="PNG")
            name = f"{i:012x}{int(src == 'fake'):012x}.png"
            (folder / "renders" / name).write_bytes(buf.getvalue())
            items.append(Item(f"{src}{i}", "real" if src == "real" else "cape", "shortlong", name))
        pairs.append({"real": f"real{i}", "fake": f"fake{i}", "clothing": "shortlong"})
    plan = make_plan(items, pairs, n_raters=n_raters, raters_per_pair=n_raters, seed=0)
    return Store.create(folder / "study.sqlite", plan)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(x, q):
    return 1000 * float(np.percentile(x, q)) if len(x) else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--raters", type=int, default=50)
    ap.add_argument("--answers", type=int, default=40)
    ap.add_argument("--threads", type=int, default=8, help="waitress worker threads")
    ap.add_argument("--timeout", type=float, default=300.0)
    a = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores | python {platform.python_version()} | "
          f"{a.raters} raters × {a.answers} answers, each answer sent twice, waitress {a.threads} threads\n")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        s = study(tmp / "http", a.raters, a.answers)
        port = free_port()
        env = dict(os.environ, OMP_NUM_THREADS="1")
        p = subprocess.Popen([sys.executable, "-m", "cape_lite", "study", "serve", "--study", str(tmp / "http"), "--port",
                              str(port), "--threads", str(a.threads)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}"
        try:
            for _ in range(300):
                try:
                    requests.get(url + "/", timeout=1)
                    break
                except requests.ConnectionError:
                    time.sleep(0.2)
            lat_next, lat_ans, errors, lock = [], [], [], threading.Lock()
            deadline = time.time() + a.timeout

            def rater(tok):
                sess = requests.Session()
                try:
                    for _ in range(a.answers):
                        if time.time() > deadline:
                            raise TimeoutError("over the time bound")
                        t0 = time.perf_counter()
                        n = sess.get(f"{url}/api/{tok}/next", timeout=60).json()
                        t1 = time.perf_counter()
                        body = {"trial_id": n["trial_id"], "choice": "left", "response_ms": 700}
                        r = sess.post(f"{url}/api/{tok}/answer", json=body, timeout=60)
                        t2 = time.perf_counter()
                        r2 = sess.post(f"{url}/api/{tok}/answer", json=body, timeout=60)
                        if r.status_code != 201 or r2.status_code != 200:
                            raise RuntimeError(f"{r.status_code}/{r2.status_code}: {r.text}")
                        with lock:
                            lat_next.append(t1 - t0)
                            lat_ans.append(t2 - t1)
                except Exception as e:
                    with lock:
                        errors.append(repr(e))
            th = [threading.Thread(target=rater, args=(t,)) for t in s.tokens()]
            t0 = time.perf_counter()
            [t.start() for t in th]
            [t.join() for t in th]
            wall = time.perf_counter() - t0
        finally:
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=20)
        expected = a.raters * a.answers
        stored = s.count()
        doubled = stored - len({(r["token"], r["trial_id"]) for r in s.answers()})
        # the peer: the same answers written in-process, one thread per rater, no HTTP
        s2 = study(tmp / "direct", a.raters, a.answers)
        lat_direct = []

        def direct(tok):
            for tid, _ in s2.plan().raters[tok]:
                t = time.perf_counter()
                s2.record(tok, tid, "left", response_ms=700)
                s2.record(tok, tid, "left", response_ms=700)
                with lock:
                    lat_direct.append(time.perf_counter() - t)
        th = [threading.Thread(target=direct, args=(t,)) for t in s2.tokens()]
        t1 = time.perf_counter()
        [t.start() for t in th]
        [t.join() for t in th]
        wall_direct = time.perf_counter() - t1
    print("| path | answers | wall s | answers/s | p50 ms | p99 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| HTTP GET next | {len(lat_next)} | | | {pct(lat_next, 50):.1f} | {pct(lat_next, 99):.1f} |")
    print(f"| HTTP POST answer (committed) | {len(lat_ans)} | {wall:.1f} | {len(lat_ans) / wall:.0f} | "
          f"{pct(lat_ans, 50):.1f} | {pct(lat_ans, 99):.1f} |")
    print(f"| in-process Store.record ×2 (peer) | {len(lat_direct)} | {wall_direct:.1f} | {len(lat_direct) / wall_direct:.0f} | "
          f"{pct(lat_direct, 50):.1f} | {pct(lat_direct, 99):.1f} |")
    print(f"\nexpected {expected}, stored {stored}, lost {expected - stored}, doubled {doubled}, client errors {len(errors)}"
          + (f" (first: {errors[0]})" if errors else ""))
    print(f"HTTP throughput / in-process throughput: {(len(lat_ans) / wall) / (len(lat_direct) / wall_direct):.2f}")
    return 0 if (stored == expected and doubled == 0 and not errors) else 1


if __name__ == "__main__":
    sys.exit(main())
