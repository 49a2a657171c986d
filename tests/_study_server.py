"""Start `python -m cape_lite study serve` as a subprocess for the study's HTTP tests."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import requests


def start(study, port, timeout=60.0, extra=()):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "cape_lite", "study", "serve", "--study", str(study), "--port", str(port),
                          *map(str, extra)],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    t0 = time.time()
    while time.time() - t0 < timeout:
        if p.poll() is not None:
            raise RuntimeError(f"the study server exited with {p.returncode}: {p.stdout.read()}")
        try:
            if requests.get(url + "/", timeout=1).status_code == 200:
                return p, url
        except requests.ConnectionError:
            time.sleep(0.2)
    p.kill()
    raise RuntimeError(f"the study server did not answer on {url} within {timeout} s")


def kill9(p):
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)


@contextlib.contextmanager
def server(study, port, extra=()):
    p, url = start(study, port, extra=extra)
    try:
        yield url
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                kill9(p)
