"""Data-parallel training on CPU (torch.distributed, gloo, 2 processes, the ``ci`` model): the same
global batch in 1 and 2 processes, a rank killed mid-run, bit-identical resumption from a
mid-epoch checkpoint (after a real SIGKILL), and a refused change of the number of processes.

Every run goes through ``python -m cape_lite train`` (``torchrun`` for the reference run), on the
shipped sample: its 24 training frames make 3 steps per epoch (batch 8), 4 epochs, a
checkpoint every 2 steps (mid-epoch at steps 2, 8 and 10).
"""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from _browser import free_port
from cape_lite import config
from cape_lite.data import splits, synthcape
from cape_lite.train.checkpoint import CheckpointError
from cape_lite.train.trainer import Trainer

pytestmark = [pytest.mark.distributed, pytest.mark.slow]

EPOCHS, BATCH, EVERY = 4, 8, 2
ARGS = ["--profile", "ci", "--data", str(synthcape.SAMPLE_PATH), "--epochs", str(EPOCHS), "--batch-size", str(BATCH),
        "--checkpoint-every-steps", str(EVERY), "--checkpoint-every", "100"]


@pytest.fixture(autouse=True)
def _one_thread():
    """The subprocesses run single-threaded (_env); so do this process's runs that are compared
    with them bit for bit (a float sum's order depends on the thread count)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _env(**kw):
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env = {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CAPE_LITE_DIST_TIMEOUT": "60", **kw}
    return {k: str(v) for k, v in env.items()}


def _ranks(out, n=2, extra=()):
    """n processes of the CLI joined by hand (as torchrun would): their Popen objects."""
    port = free_port()
    return [subprocess.Popen([sys.executable, "-m", "cape_lite", "train", *ARGS, "--out", str(out), *extra],
                             env=_env(RANK=r, LOCAL_RANK=r, WORLD_SIZE=n, MASTER_ADDR="127.0.0.1", MASTER_PORT=port),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for r in range(n)]


def _wait(procs, timeout=240):
    outs = []
    for p in procs:
        try:
            o, e = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        outs.append((p.returncode, o, e))
    return outs


def _ck(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _dense(sd):
    return {k: (v.to_dense() if v.layout != torch.strided else v) for k, v in sd.items()}


def _weights(ck):
    out = {f"G.{k}": v for k, v in _dense(ck["model"]).items()}
    out.update({f"D.{k}": v for k, v in _dense(ck["discriminator"]).items()})
    return out


def _wait_for_checkpoint(path, procs, min_step, timeout=180):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if any(p.poll() is not None for p in procs):
            raise AssertionError(f"a process ended before the checkpoint of step ≥ {min_step}: "
                                 f"{[p.poll() for p in procs]}")
        if path.exists():
            try:
                step = int(_ck(path)["step"])
            except Exception:  # between the rename and the read: try again
                step = -1
            if step >= min_step:
                return step
        time.sleep(0.02)
    raise AssertionError(f"no checkpoint of step ≥ {min_step} at {path} within {timeout} s")


@pytest.fixture(scope="module")
def data():
    return synthcape.load_sample()


def _configs(**over):
    mc = config.model_config("ci", nz=18, body="openbody-2k")
    tc = config.train_config("ci", epochs=EPOCHS, batch_size=BATCH, checkpoint_every_steps=EVERY,
                             checkpoint_every=100, **over)
    return mc, tc


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    """The reference: an uninterrupted run of 2 processes launched by torchrun."""
    out = tmp_path_factory.mktemp("ddp2")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(free_port()),
           "-m", "cape_lite", "train", *ARGS, "--out", str(out)]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained 4 epochs (12 steps)" in r.stdout       # printed once, by rank 0
    assert r.stdout.count("checkpoint:") == 1
    return out, _ck(out / "checkpoint.pt")


def test_two_processes_match_one_at_the_same_global_batch(two_process_run, data, tmp_path):
    out, ck2 = two_process_run
    assert ck2["world_size"] == 2 and ck2["step"] == 12 and len(ck2["rng"]["ranks"]) == 2
    mc, tc = _configs()
    parts = splits.split(data, seed=tc.seed)
    one = Trainer(mc, tc, data, parts["train"], tmp_path, val_idx=parts["test"], progress=False)
    h1 = one.fit()
    h2 = ck2["history"]
    assert [r["step"] for r in h1] == [r["step"] for r in h2] == [3, 6, 9, 12]
    # adversarial training under Adam amplifies float rounding step by step: the first epoch
    # (3 steps) agrees to 1e-4, all four to 2e-3
    for k in ("recon", "edge", "gan", "disc", "total", "val_recon_mm"):
        assert h2[0][k] == pytest.approx(h1[0][k], rel=1e-4, abs=1e-6), k
        assert [r[k] for r in h2] == pytest.approx([r[k] for r in h1], rel=2e-3, abs=1e-6), k
    # the KL is a sum of 18·B terms 1 + log σ² − σ² − μ², each near 0: it amplifies the float
    # rounding of the gradient average (measured: 1e-7 apart after 2 steps, 3e-4 after 3); its
    # weight γ_kl = 8e-4 keeps that out of the total, checked above at 1e-4. After 12 steps the two
    # KLs were 11 % apart on the 48-frame sample, 13.5 % on today's (0.239 against 0.276)
    assert [r["kl"] for r in h2] == pytest.approx([r["kl"] for r in h1], rel=0.3)
    w1 = _weights(_ck(tmp_path / "checkpoint.pt"))
    w2 = _weights(ck2)
    assert w1.keys() == w2.keys()
    # Adam moves a weight by about lr whatever the size of its gradient, so where a gradient is
    # near 0 the rounding decides the sign: after 12 steps the weights agree to a few lr (SGD, in
    # the next test, to float rounding)
    worst = max(float((w1[k] - w2[k]).abs().max()) for k in w1)
    assert worst < 12 * tc.lr, worst
    # not trivially equal: the weights moved during those 12 steps
    init = Trainer(mc, tc, data, parts["train"], tmp_path / "init", progress=False)
    assert not torch.equal(init.model.out.weight, one.model.out.weight)
    # and the log on disk is rank 0's, once
    assert (out / "log.csv").read_text().count("\n") == 5


_SGD_RUN = """
import sys
from cape_lite import config
from cape_lite.data import splits
from cape_lite.data import synthcape
from cape_lite.train.trainer import Trainer, init_distributed
init_distributed()
data = synthcape.load_sample()
tc = config.train_config("ci", epochs=1, batch_size=8, optimizer="sgd", lr=1e-2, max_steps=3)
parts = splits.split(data)
Trainer(config.model_config("ci"), tc, data, parts["train"], sys.argv[1], val_idx=parts["test"], progress=False).fit()
"""


def test_two_processes_give_one_process_weights_under_sgd(data, tmp_path):
    script = tmp_path / "sgd_run.py"
    script.write_text(_SGD_RUN)
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                        str(free_port()), str(script), str(tmp_path / "two")], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ck2 = _ck(tmp_path / "two" / "checkpoint.pt")
    tc = config.train_config("ci", epochs=1, batch_size=8, optimizer="sgd", lr=1e-2, max_steps=3)
    parts = splits.split(data)
    one = Trainer(config.model_config("ci"), tc, data, parts["train"], tmp_path / "one", val_idx=parts["test"],
                  progress=False)
    one.fit()
    w1, w2 = _weights(_ck(tmp_path / "one" / "checkpoint.pt")), _weights(ck2)
    for k in w1:
        assert torch.allclose(w1[k], w2[k], rtol=1e-5, atol=1e-6), (k, float((w1[k] - w2[k]).abs().max()))
    init = Trainer(config.model_config("ci"), tc, data, parts["train"], tmp_path / "init", progress=False)
    assert not torch.allclose(init.model.out.weight, one.model.out.weight, rtol=1e-5, atol=1e-6)
    assert ck2["history"][-1]["total"] == pytest.approx(one.history[-1]["total"], rel=1e-5)


def test_a_killed_rank_stops_the_job_and_resume_is_bit_identical(two_process_run, tmp_path):
    ref_out, ref = two_process_run
    procs = _ranks(tmp_path)
    step = _wait_for_checkpoint(tmp_path / "checkpoint.pt", procs, EVERY)
    procs[1].send_signal(signal.SIGKILL)
    (rc0, _, err0), (rc1, _, _) = _wait(procs, timeout=120)
    assert rc1 == -signal.SIGKILL
    assert rc0 == 4, err0[-2000:]
    assert "rank 0 of 2" in err0 and "another process of the run probably died" in err0 and "--resume" in err0, err0[-2000:]
    saved = _ck(tmp_path / "checkpoint.pt")
    assert EVERY <= saved["step"] < 12 and saved["step"] % EVERY == 0 and saved["step"] >= step
    # relaunched with --resume, the job ends exactly where the uninterrupted one did
    res = _wait(_ranks(tmp_path, extra=["--resume"]))
    assert [r[0] for r in res] == [0, 0], res[0][2][-2000:]
    final = _ck(tmp_path / "checkpoint.pt")
    assert final["step"] == 12
    wf, wr = _weights(final), _weights(ref)
    differing = [k for k in wr if not torch.equal(wf[k], wr[k])]
    assert not differing, differing[:5]
    strip = lambda h: [{k: v for k, v in r.items() if k != "seconds"} for r in h]  # noqa: E731
    assert strip(final["history"]) == strip(ref["history"])


def test_resuming_with_another_number_of_processes_is_refused(two_process_run, data, tmp_path):
    out, _ = two_process_run
    (tmp_path / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    mc, tc = _configs()
    parts = splits.split(data, seed=tc.seed)
    tr = Trainer(mc, tc, data, parts["train"], tmp_path, val_idx=parts["test"], progress=False)
    with pytest.raises(CheckpointError, match=r"written by a run of 2 process\(es\) and this one has 1; relaunch with 2"):
        tr.fit(resume=True)


def test_batch_too_small_for_the_processes_is_refused(data, tmp_path, monkeypatch):
    import cape_lite.train.trainer as train
    monkeypatch.setattr(train, "world", lambda: (0, 4))
    mc, tc = _configs()
    with pytest.raises(ValueError, match="4 processes cannot share a batch of 3 frames"):
        Trainer(mc, config.train_config(tc, batch_size=3), data, np.arange(9), tmp_path, progress=False)


_SLOW_RUN = """
import sys, time, numpy as np
from cape_lite import config
from cape_lite.data import synthcape
from cape_lite.train.trainer import Trainer
data = synthcape.load_sample()
tc = config.train_config("ci", epochs=4, batch_size=4, seed=3, checkpoint_every_steps=3, checkpoint_every=100)
# 16 frames: 4 steps per epoch; checkpoints at steps 3, 6 and 9 fall mid-epoch
Trainer(config.model_config("ci"), tc, data, np.arange(0, 48, 3), sys.argv[1], progress=False,
        callbacks=[lambda tr, row: time.sleep(1.0)]).fit()
"""


def test_sigkill_mid_epoch_then_resume_is_bit_identical(data, tmp_path):
    tc = config.train_config("ci", epochs=4, batch_size=4, seed=3, checkpoint_every_steps=3, checkpoint_every=100)
    frames = np.arange(0, 48, 3)
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_RUN, str(tmp_path / "killed")], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_checkpoint(tmp_path / "killed" / "checkpoint.pt", [proc], 3)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    saved = _ck(tmp_path / "killed" / "checkpoint.pt")
    assert saved["step"] in (3, 6, 9) and saved["epoch_acc"]["n"] > 0       # killed mid-epoch
    mc = config.model_config("ci")
    ref = Trainer(mc, tc, data, frames, tmp_path / "ref", progress=False)
    h_ref = ref.fit()
    resumed = Trainer(mc, tc, data, frames, tmp_path / "killed", progress=False)
    h = resumed.fit(resume=True)
    assert resumed.step == ref.step == 16
    strip = lambda hist: [{k: v for k, v in r.items() if k != "seconds"} for r in hist]  # noqa: E731
    assert strip(h) == strip(h_ref)
    for a, b in zip(resumed.model.parameters(), ref.model.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(resumed.discriminator.parameters(), ref.discriminator.parameters()):
        assert torch.equal(a, b)


def test_two_processes_share_the_pose_refit_and_match_one(data, tmp_path):
    """The blend shapes' closed-form fit after data-parallel training: each rank encodes half the
    frames and cross-validates half the folds; the stored fit equals one process's of the same
    trained weights (to float64 summation order), with its held-out error measured."""
    from cape_lite.train.checkpoint import load_checkpoint
    from cape_lite.train.pose_refit import refit_pose_blend
    out = tmp_path / "refit2"
    # a 4-D code keeps the fit's features at 207 × (4 + 4): its eigendecompositions, not the
    # network, were this test's minutes at nz 18, and the agreement checked is the same
    outs = _wait(_ranks(out, extra=("--pose-refit-rank", "16", "--nz", "4")), timeout=300)
    assert all(rc == 0 for rc, _, _ in outs), [e[-2000:] for _, _, e in outs]
    assert "pose blend shapes fitted in closed form" in outs[0][1]
    g2, info = load_checkpoint(out / "checkpoint.pt")
    trained = load_checkpoint(out / "checkpoint.pt", pose_refit=False)[0]
    assert info["pose_refit"]["rank"] == 16 and np.isfinite(info["pose_refit"]["val_recon_mm"])
    _, tc = _configs()
    g1, rep = refit_pose_blend(trained, data, splits.split(data, seed=tc.seed)["train"], rank=16, seed=tc.seed)
    assert rep["alpha"] == info["pose_refit"]["alpha"] and rep["frames"] == info["pose_refit"]["frames"]
    for a, v in rep["cv_mm"].items():
        assert info["pose_refit"]["cv_mm"][a] == pytest.approx(v, rel=1e-9)
    with torch.no_grad():
        m1 = g1.blend_out.weight.double() @ g1.blend_in.weight.double()
        m2 = g2.blend_out.weight.double() @ g2.blend_in.weight.double()
    assert float((m1 - m2).norm() / m1.norm()) < 1e-5
