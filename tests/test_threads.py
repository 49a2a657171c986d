"""The thread policy (``cape_lite.config``): one thread per test worker and per process a worker
starts (notebook kernels, subprocesses), as many workers as CPUs, interactive use on all CPUs."""
import json
import os
import subprocess
import sys

import pytest
import torch

from cape_lite import config


def _child(code, **env):
    """Run ``code`` in a fresh interpreter with the thread variables set by ``env`` alone."""
    clean = {k: v for k, v in os.environ.items() if k not in (*config.THREAD_ENV_VARS, "CAPE_LITE_THREADS",
                                                                "CAPE_LITE_WORKERS")}
    clean.update(env)
    r = subprocess.run([sys.executable, "-c", code], env=clean, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip().splitlines()[-1]


def test_this_test_worker_runs_one_thread_and_exports_it():
    # the test configuration (conftest.py) applied the worker policy to this process
    assert torch.get_num_threads() == 1
    for var in config.THREAD_ENV_VARS:
        assert os.environ[var] == "1", var
    assert os.environ["CAPE_LITE_THREADS"] == "1"


def test_worker_count_is_the_affinity_or_the_override(monkeypatch):
    monkeypatch.delenv("CAPE_LITE_WORKERS", raising=False)
    assert config.worker_count() == len(os.sched_getaffinity(0))
    monkeypatch.setenv("CAPE_LITE_WORKERS", "3")
    assert config.worker_count() == 3
    for bad in ("0", "-2", "two", "1.5"):
        monkeypatch.setenv("CAPE_LITE_WORKERS", bad)
        with pytest.raises(ValueError, match=r"\$CAPE_LITE_WORKERS must be a positive integer"):
            config.worker_count()


def test_thread_count_per_role(monkeypatch):
    for var in ("CAPE_LITE_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("CAPE_LITE_WORKERS", "4")
    assert config.thread_count("worker") == 1
    assert config.thread_count("interactive") == 4                 # all the CPUs
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert config.thread_count("interactive") == 2                 # the user's own setting is kept
    assert config.thread_count("worker") == 1
    monkeypatch.setenv("CAPE_LITE_THREADS", "3")                   # the override wins for both
    assert config.thread_count("worker") == config.thread_count("interactive") == 3
    with pytest.raises(ValueError, match=r"thread role must be one of \('worker', 'interactive'\), got 'gpu'"):
        config.thread_count("gpu")


def test_import_apply_and_children_in_a_fresh_process():
    # one fresh interpreter for the three cases (each start costs seconds): (1) a process started by a
    # test worker (a notebook kernel under nbval) inherits CAPE_LITE_THREADS and keeps one thread on
    # importing the library, even where another variable asked for more; (2) interactive use takes
    # every CPU; (3) the worker policy is exported to the processes started after it
    out = _child("import json, os, subprocess, sys, torch, cape_lite\n"
                 "on_import = torch.get_num_threads()\n"
                 "for v in ('CAPE_LITE_THREADS', 'OMP_NUM_THREADS'): os.environ.pop(v)\n"
                 "from cape_lite.config import apply_thread_policy\n"
                 "interactive = [apply_thread_policy('interactive'), torch.get_num_threads()]\n"
                 "worker = [apply_thread_policy('worker'), torch.get_num_threads(), os.environ['OMP_NUM_THREADS']]\n"
                 "child = subprocess.run([sys.executable, '-c', 'import torch; print(torch.get_num_threads())'],\n"
                 "                       capture_output=True, text=True).stdout.strip()\n"
                 "print(json.dumps([on_import, interactive, worker, child]))",
                 CAPE_LITE_THREADS="1", OMP_NUM_THREADS="2", CAPE_LITE_WORKERS="2")
    assert json.loads(out) == [1, [2, 2], [1, 1, "1"], "1"]


def test_a_notebook_kernel_started_by_a_test_runs_one_thread():
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import torch, numpy\nprint(torch.get_num_threads())")])
    nbclient.NotebookClient(nb, timeout=120, kernel_name="python3").execute()
    assert nb.cells[0].outputs[0]["text"].strip() == "1"


def test_pytest_asks_the_policy_for_its_worker_count(monkeypatch, pytestconfig):
    monkeypatch.setenv("CAPE_LITE_WORKERS", "5")
    assert pytestconfig.hook.pytest_xdist_auto_num_workers(config=pytestconfig) == 5
