"""Training: over-fitting, bit-identical resume, checkpoint refusal, the NaN guard, the log."""
import csv
import dataclasses
import fractions
import hashlib
import math

import numpy as np
import pytest
import torch

from cape_lite.nn import model
from cape_lite.train import checkpoint
from cape_lite.train.checkpoint import CheckpointError
from cape_lite.train.trainer import Trainer, TrainingDiverged
from cape_lite import config
from cape_lite.data import synthcape  # noqa: F401
from cape_lite.body.smpl import load_body_cached

FRAMES = np.array([0, 5, 10, 15, 20, 25, 30, 35])   # 8 frames over all four outfits
VAL = np.array([2, 13, 40])


@pytest.fixture(scope="module")
def data():
    return synthcape.load_sample()


def _tc(**kw):
    return config.train_config("ci", **{"epochs": 3, "batch_size": 4, "lr": 3e-3, "seed": 1, **kw})


def _dense(sd):
    return {k: (v.to_dense() if v.layout != torch.strided else v) for k, v in sd.items()}


def _params(tr):
    """Every parameter and buffer of both networks (sparse Laplacians made dense for torch.equal)."""
    sd = _dense(tr.model.state_dict())
    if tr.discriminator is not None:
        sd.update({f"D.{k}": v for k, v in _dense(tr.discriminator.state_dict()).items()})
    return sd


def _assert_same_weights(a, b):
    pa, pb = _params(a), _params(b)
    assert pa.keys() == pb.keys()
    differing = [k for k in pa if not torch.equal(pa[k], pb[k])]
    assert not differing, f"weights differ: {differing[:5]}"


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """An uninterrupted 3-epoch run of the tiny conditional VAE-GAN (2 steps per epoch)."""
    out = tmp_path_factory.mktemp("reference")
    tr = Trainer(config.model_config("ci"), _tc(), data, FRAMES, out, val_idx=VAL, progress=False)
    history = tr.fit()
    return tr, history, out


def _losses(history):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in history]


# ---- 1. over-fitting -------------------------------------------------------------------

@pytest.mark.slow
def test_overfits_a_few_meshes(data, tmp_path):
    idx = np.array([0, 21])
    # twice the ci widths: the ci network cannot hold two v3 garments' folds (the loss falls only 4.6×)
    mc = config.model_config("ci", discriminator=False, variational=False, filters=(8, 8, 16, 16))
    # 400 epochs: the loss has fallen 14× by then (27× at 800; the 10× asked for comes at ~250)
    tc = config.train_config("ci", epochs=400, batch_size=2, lr=1e-2, lr_decay=0.997, checkpoint_every=1000)
    tr = Trainer(mc, tc, data, idx, tmp_path, progress=False)
    h = tr.fit()
    first, last = h[0], h[-1]
    assert last["recon"] * 10 <= first["recon"], (first["recon"], last["recon"])
    assert last["total"] * 10 <= first["total"], (first["total"], last["total"])
    # and far better than predicting no displacement at all (the loss is in units of the data's std)
    mask = model.clothed_region_mask(load_body_cached("openbody-2k"))
    zero_l1 = float(np.abs(data.disp[idx][:, mask]).mean())
    recon_m = last["recon"] * tr.model.scale_m
    assert recon_m < 0.3 * zero_l1, (recon_m, zero_l1)


# ---- 2. kill and resume ----------------------------------------------------------------

def test_interrupted_and_resumed_run_matches_uninterrupted(data, tmp_path, reference):
    ref, ref_history, _ = reference

    def kill_after_epoch_1(trainer, row):
        if row["epoch"] == 1:
            raise KeyboardInterrupt

    tr = Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, val_idx=VAL, progress=False,
                 callbacks=[kill_after_epoch_1])
    with pytest.raises(KeyboardInterrupt):
        tr.fit()
    assert checkpoint.load_checkpoint(tmp_path / "checkpoint.pt")[1]["epoch"] == 1
    # whatever ran in between must not matter: the RNG state comes from the checkpoint
    torch.manual_seed(12345)
    torch.randn(100)
    resumed = Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    history = resumed.fit(resume=True)
    _assert_same_weights(resumed, ref)
    assert _losses(history) == _losses(ref_history)
    assert resumed.step == ref.step == 6


def test_resume_mid_epoch_after_max_steps(data, tmp_path, reference):
    ref, ref_history, _ = reference
    # 3 steps: stops in the middle of epoch 2
    part = Trainer(config.model_config("ci"), _tc(max_steps=3), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    h = part.fit()
    assert part.step == 3 and h[-1]["complete"] == 0 and h[-1]["epoch"] == 2
    # resuming with the same max_steps has nothing left to do
    same = Trainer(config.model_config("ci"), _tc(max_steps=3), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    assert _losses(same.fit(resume=True)) == _losses(h) and same.step == 3
    rest = Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    history = rest.fit(resume=True)
    _assert_same_weights(rest, ref)
    assert _losses(history) == _losses(ref_history)


def test_fresh_runs_with_the_same_seed_agree_and_other_seeds_differ(data, tmp_path, reference):
    ref, _, _ = reference
    mc = config.model_config("ci")
    again = Trainer(mc, _tc(), data, FRAMES, tmp_path / "a", val_idx=VAL, progress=False)
    again.fit()
    _assert_same_weights(again, ref)
    again.fit()   # a second fresh fit starts again from the initial weights, not from the trained ones
    _assert_same_weights(again, ref)
    other = Trainer(mc, _tc(seed=2, epochs=1), data, FRAMES, tmp_path / "b", progress=False)
    other.fit()
    assert not torch.equal(other.model.out.weight, ref.model.out.weight)


# ---- 3. checkpoints that must be refused ---------------------------------------------

def test_load_checkpoint_roundtrip(reference, data):
    ref, history, out = reference
    cape, info = checkpoint.load_checkpoint(out / "checkpoint.pt", body=load_body_cached("openbody-2k"),
                                       model_config=config.model_config("ci"), data=data)
    assert not cape.training
    assert info["epoch"] == 3 and info["step"] == 6 and info["same_dataset"] is True
    assert info["train_config"] == _tc() and info["model_config"] == config.model_config("ci")
    assert info["dataset_sha256"] == data.meta["sha256"] and info["body_name"] == "openbody-2k"
    from cape_lite.data.datasets import plan_hash
    assert info["dataset_plan_sha256"] == plan_hash(data)   # found again where the file is regenerated
    mine, theirs = _dense(cape.state_dict()), _dense(ref.model.state_dict())
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


def test_exported_generator_loads_but_does_not_resume(reference, data, tmp_path):
    ref, _, out = reference
    path = checkpoint.export_generator(out / "checkpoint.pt", tmp_path / "checkpoint.pt")
    assert path.stat().st_size < (out / "checkpoint.pt").stat().st_size
    cape, info = checkpoint.load_checkpoint(path, model_config=config.model_config("ci"))
    assert info["step"] == 6 and not info["has_discriminator"]
    assert torch.equal(cape.out.weight, ref.model.out.weight)
    with pytest.raises(CheckpointError, match="exported generator"):
        Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, progress=False).fit(resume=True)


def test_corrupt_and_foreign_files_are_refused(reference, tmp_path):
    _, _, out = reference
    raw = (out / "checkpoint.pt").read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="not a readable cape_lite checkpoint"):
        checkpoint.load_checkpoint(bad)
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="not a readable cape_lite checkpoint"):
        checkpoint.load_checkpoint(bad)
    torch.save({"weights": torch.zeros(3)}, bad)
    with pytest.raises(CheckpointError, match="not a cape_lite checkpoint"):
        checkpoint.load_checkpoint(bad)
    torch.save({"x": fractions.Fraction(1, 3)}, bad)   # an object weights_only must not unpickle
    with pytest.raises(CheckpointError, match="not a readable"):
        checkpoint.load_checkpoint(bad)


def test_checkpoint_of_another_config_or_body_is_refused(reference, tmp_path):
    _, _, out = reference
    path = out / "checkpoint.pt"
    with pytest.raises(CheckpointError, match=r"another network.*nz: 18 \(checkpoint\) vs 7"):
        checkpoint.load_checkpoint(path, model_config=config.model_config("ci", nz=7))
    with pytest.raises(CheckpointError, match=r"trained on body 'openbody-2k' \(1998 vertices\), not on 'openbody-7k'"):
        checkpoint.load_checkpoint(path, body=load_body_cached("openbody-7k"))
    # same vertex count, another body version: the content hash tells
    ck = torch.load(path, weights_only=True)
    ck["body"]["content_hash"] = "0" * 64
    other = tmp_path / "other_body.pt"
    torch.save(ck, other)
    with pytest.raises(CheckpointError, match="another body or version"):
        checkpoint.load_checkpoint(other)


def test_resume_refuses_other_configs(data, reference, tmp_path):
    _, _, out = reference
    target = tmp_path / "run"
    target.mkdir()
    (target / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    with pytest.raises(CheckpointError, match=r"train config differs.*lr: 0.003 \(checkpoint\) vs 0.01"):
        Trainer(config.model_config("ci"), _tc(lr=1e-2), data, FRAMES, target, progress=False).fit(resume=True)
    with pytest.raises(CheckpointError, match=r"model config differs.*nz"):
        Trainer(config.model_config("ci", nz=7), _tc(), data, FRAMES, target, progress=False).fit(resume=True)
    with pytest.raises(CheckpointError, match="other frames"):
        Trainer(config.model_config("ci"), _tc(), data, FRAMES[:-1], target, progress=False).fit(resume=True)
    # epochs may grow: a longer run continues from the checkpoint
    longer = Trainer(config.model_config("ci"), _tc(epochs=4), data, FRAMES, target, progress=False)
    h = longer.fit(resume=True)
    assert len(h) == 4 and longer.step == 8


def test_data_of_another_body_is_refused(data, tmp_path):
    sub = data.select(FRAMES)
    wrong = dataclasses.replace(sub, disp=np.ascontiguousarray(sub.disp[:, :1000]))
    with pytest.raises(ValueError, match="1000 vertices per frame but the model config's body 'openbody-2k' has 1998"):
        Trainer(config.model_config("ci"), _tc(), wrong, np.arange(len(FRAMES)), tmp_path, progress=False)
    renamed = dataclasses.replace(sub, meta={**sub.meta, "body": {**sub.meta["body"], "name": "smpl"}})
    with pytest.raises(ValueError, match="made for body 'smpl'"):
        Trainer(config.model_config("ci"), _tc(), renamed, np.arange(len(FRAMES)), tmp_path, progress=False)


# ---- 4. the NaN guard ------------------------------------------------------------------

def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("discriminator, term", [(True, "disc"), (False, "recon")])
def test_nan_guard(data, tmp_path, discriminator, term):
    sub = data.select(FRAMES)   # a copy: the fixture stays clean
    seen = {}

    def poison(trainer, row):   # a NaN turns up in the data after epoch 1's checkpoint
        seen["digest"] = _digest(tmp_path / "checkpoint.pt")
        trainer.data.disp[:, 100, 1] = np.nan

    tr = Trainer(config.model_config("ci", discriminator=discriminator), _tc(), sub, np.arange(len(FRAMES)),
                 tmp_path, progress=False, callbacks=[poison])
    with pytest.raises(TrainingDiverged, match=rf"epoch 2, step 3: the loss term '{term}' is nan"):
        tr.fit()
    assert _digest(tmp_path / "checkpoint.pt") == seen["digest"]
    cape, info = checkpoint.load_checkpoint(tmp_path / "checkpoint.pt")
    assert info["epoch"] == 1 and info["step"] == 2
    assert all(torch.isfinite(p).all() for p in cape.parameters())


def test_huge_learning_rate_diverges(data, tmp_path):
    tc = _tc(optimizer="sgd", lr=1e6, momentum=0.0, epochs=5)
    with pytest.raises(TrainingDiverged, match=r"training diverged at epoch \d+, step \d+: the loss term"):
        Trainer(config.model_config("ci", discriminator=False), tc, data, FRAMES, tmp_path, progress=False).fit()


# ---- 5. the log -------------------------------------------------------------------------

def test_csv_log_has_a_row_per_epoch(reference):
    _, history, out = reference
    with open(out / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert [int(r["step"]) for r in rows] == [2, 4, 6]
    for col in ("recon", "edge", "kl", "gan", "disc", "total", "val_recon_mm", "lr", "disc_lr", "seconds"):
        vals = [float(r[col]) for r in rows]
        assert all(math.isfinite(v) for v in vals), col
        assert vals == pytest.approx([h[col] for h in history], rel=1e-12), col
    lrs = [float(r["lr"]) for r in rows]
    assert lrs == pytest.approx([3e-3 * 0.99 ** e for e in range(3)])
    assert not list(out.glob(".*.tmp")), "temporary files left behind"


def test_train_config_roundtrip_and_profiles():
    tc = config.train_config("paper")
    assert (tc.optimizer, tc.lr, tc.weight_decay, tc.batch_size, tc.epochs) == ("sgd", 8e-3, 2e-3, 16, 60)
    assert config.TrainConfig.from_dict(tc.to_dict()) == tc
    assert config.train_config("course").optimizer == "adam"
    assert config.train_config("ci", epochs=5).epochs == 5
    with pytest.raises(ValueError, match="optimizer must be 'adam' or 'sgd'"):
        config.train_config("ci", optimizer="rmsprop")
    with pytest.raises(ValueError, match="unknown train-config fields"):
        config.TrainConfig.from_dict({"epochs": 1, "learning_rate": 1})


# ---- 6. one step counter, explicit seeds, format 1, the new switches ----------------------

def test_old_train_config_dicts_load_with_defaults_for_new_fields():
    tc = config.train_config("ci")
    old = {k: v for k, v in tc.to_dict().items()
           if k not in ("checkpoint_every_steps", "checkpoint_every_minutes", "amp", "compile")}
    assert config.TrainConfig.from_dict(old) == tc
    with pytest.raises(ValueError, match="checkpoint_every_steps must be None or a positive integer"):
        config.train_config("ci", checkpoint_every_steps=0)
    with pytest.raises(ValueError, match="checkpoint_every_minutes must be None or a positive number"):
        config.train_config("ci", checkpoint_every_minutes=-1.0)


def test_the_trainer_leaves_the_global_rng_alone(data, tmp_path):
    torch.manual_seed(5)
    before = torch.get_rng_state()
    tr = Trainer(config.model_config("ci"), _tc(max_steps=2), data, FRAMES, tmp_path, progress=False)
    tr.fit()
    assert torch.equal(torch.get_rng_state(), before)
    # the step counter alone says where the run is
    assert (tr.step, tr.epoch, tr.steps_per_epoch, tr.total_steps) == (2, 1, 2, 2)
    np.testing.assert_array_equal(tr.batch_at(3), tr._epoch_batches(1)[1])


def test_a_format_1_checkpoint_resumes_bit_identically(data, tmp_path, reference):
    """The layout before the step counter (epoch + batch + partial, the global torch RNG state)."""
    ref, ref_history, _ = reference
    part = Trainer(config.model_config("ci"), _tc(max_steps=3), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    part.fit()
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    v1 = {k: v for k, v in ck.items() if k not in ("world_size", "epoch_acc", "steps_per_epoch", "rng")}
    v1.update(format_version=1, batch=1, partial=ck["epoch_acc"], rng={"torch": ck["rng"]["ranks"][0]["generator"]})
    v1["train_config"] = {k: v for k, v in v1["train_config"].items()
                          if k not in ("checkpoint_every_steps", "checkpoint_every_minutes", "amp", "compile")}
    torch.save(v1, tmp_path / "checkpoint.pt")
    rest = Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    history = rest.fit(resume=True)
    _assert_same_weights(rest, ref)
    assert _losses(history) == _losses(ref_history)


def test_a_checkpoint_from_before_a_model_switch_resumes_with_the_switch_at_its_default(data, tmp_path, reference):
    """A model-config field added after a checkpoint was written (here ``pose_blend_code``, dropped
    from the stored config) builds the same network at its default: the run resumes and loads
    against today's config; with the switch on it is another network and is refused."""
    ref, ref_history, _ = reference
    part = Trainer(config.model_config("ci"), _tc(max_steps=3), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    part.fit()
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    ck["model_config"] = {k: v for k, v in ck["model_config"].items() if k != "pose_blend_code"}
    torch.save(ck, tmp_path / "checkpoint.pt")
    checkpoint.load_checkpoint(tmp_path / "checkpoint.pt", model_config=config.model_config("ci"))
    with pytest.raises(CheckpointError, match="another network.*pose_blend_code"):
        checkpoint.load_checkpoint(tmp_path / "checkpoint.pt",
                                   model_config=config.model_config("ci", pose_blend=4, pose_blend_code=True))
    rest = Trainer(config.model_config("ci"), _tc(), data, FRAMES, tmp_path, val_idx=VAL, progress=False)
    history = rest.fit(resume=True)
    _assert_same_weights(rest, ref)
    assert _losses(history) == _losses(ref_history)


@pytest.mark.slow
def test_step_checkpoints_and_compile(data, tmp_path, reference):
    ref, ref_history, _ = reference
    # a checkpoint every step: the run is the same, and the last one is where it ended
    tr = Trainer(config.model_config("ci"), _tc(checkpoint_every_steps=1, max_steps=3), data, FRAMES, tmp_path / "s",
                 val_idx=VAL, progress=False)
    tr.fit()
    assert checkpoint.load_checkpoint(tmp_path / "s" / "checkpoint.pt")[1]["step"] == 3
    # torch.compile (the cheap 'eager' backend: the tracing, not the code generation) trains alike
    comp = Trainer(config.model_config("ci"), _tc(compile="eager", max_steps=2), data, FRAMES, tmp_path / "c",
                   val_idx=VAL, progress=False)
    h = comp.fit()
    assert h[0]["total"] == pytest.approx(ref_history[0]["total"], rel=1e-5)


def test_checkpoints_by_minutes(data, tmp_path, monkeypatch):
    saved = []
    real = Trainer.save_checkpoint

    def counting(self):
        saved.append(self.step)
        return real(self)
    monkeypatch.setattr(Trainer, "save_checkpoint", counting)
    tc = _tc(epochs=2, checkpoint_every=100, checkpoint_every_minutes=1e-9)   # due after every step
    Trainer(config.model_config("ci"), tc, data, FRAMES, tmp_path / "m", progress=False).fit()
    assert saved == [1, 2, 3, 4]
    saved.clear()
    Trainer(config.model_config("ci"), _tc(epochs=2, checkpoint_every=100), data, FRAMES, tmp_path / "n",
            progress=False).fit()
    assert saved == [4]                                                       # only at the end


def test_release_switches_train_and_report_the_discriminator(data, tmp_path):
    """D sharing G's condition networks, label smoothing, gradient clipping: the run trains, D's
    own loss leaves G's condition networks alone, and every epoch row reports D's accuracy."""
    mc = config.model_config("ci", disc_shared_condition=True, disc_K=3, condition_output=True,
                             encoder_activation="leaky_relu")
    tc = _tc(epochs=2, grad_clip=5.0, loss_weights=config.LossWeights(label_smoothing=0.1))
    tr = Trainer(mc, tc, data, FRAMES, tmp_path / "rel", val_idx=VAL, progress=False)
    assert tr.discriminator.cond is None and not any(k.startswith("cond") for k in tr.discriminator.state_dict())
    before = {k: v.clone() for k, v in tr.model.cond.state_dict().items()}
    hist = tr.fit()
    assert all(0.0 <= r["disc_acc"] <= 1.0 for r in hist) and len(hist) == 2
    assert any(not torch.equal(before[k], v) for k, v in tr.model.cond.state_dict().items())  # G trains them
    # the checkpoint carries the mesh sampling: it loads without running the decimation
    ck = torch.load(tr.checkpoint_path, weights_only=True)
    assert "sampling" in ck and ck["sampling"]["f1"].shape[1] == 3
    with pytest.raises(ValueError, match="condition_nets"):
        model.PatchDiscriminator(mc)


def test_discriminator_update_ratio(data, tmp_path):
    """disc_updates = 3: three discriminator steps for every generator step (Adam's step counts),
    and a bad ratio is refused by the config."""
    tc = _tc(epochs=1, max_steps=2, disc_updates=3)
    tr = Trainer(config.model_config("ci"), tc, data, FRAMES, tmp_path / "ratio", progress=False)
    tr.fit()
    steps = lambda opt: {int(st["step"]) for st in opt.state_dict()["state"].values()}  # noqa: E731
    assert steps(tr.optimizer) == {2} and steps(tr.disc_optimizer) == {6}
    with pytest.raises(ValueError, match="disc_updates"):
        _tc(epochs=1, disc_updates=0)


def test_checkpoints_load_without_the_decimation(reference, data, tmp_path, monkeypatch):
    """A checkpoint holds its coarse meshes: with the decimation unavailable and no sampling cache,
    the shipped generator and a trained one load and reconstruct exactly as before."""
    import cape_lite.mesh.mesh_sampling as sampling_mod
    from cape_lite.sample.generate import PRETRAINED_PATH
    idx = np.arange(6)
    batch = [torch.from_numpy(np.ascontiguousarray(a[idx], np.float32)) for a in (data.disp, data.rot, data.clo_label)]
    normal = {p: checkpoint.load_checkpoint(p)[0](*batch)[0] for p in (PRETRAINED_PATH, reference[0].checkpoint_path)}

    def unavailable(*a, **k):
        raise ImportError("fast_simplification is not installed")
    monkeypatch.setattr(sampling_mod, "_decimate_subset", unavailable)
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    for p, want in normal.items():
        m, info = checkpoint.load_checkpoint(p)
        torch.testing.assert_close(m(*batch)[0], want, rtol=0, atol=0)
    assert checkpoint.load_checkpoint(PRETRAINED_PATH)[1]["latent_density"] is not None


def test_cross_frame_partners_share_the_outfit_and_are_drawn_from_the_step(data, tmp_path):
    """cross_frame = 1: every frame's code comes from a training frame of its own outfit, drawn from
    (seed, step) alone; 0.5 keeps about half the frames their own; the group may be the sequence."""
    train = np.flatnonzero(np.isin(data.outfit_id, data.outfit_id[[0, 40]]))  # two outfits, every frame
    tr = Trainer(config.model_config("ci"), _tc(cross_frame=1.0), data, train, tmp_path / "x", progress=False)
    idx = train[::3]
    p = tr.partners_at(idx, 7)
    assert np.isin(p, train).all() and (data.outfit_id[p] == data.outfit_id[idx]).all()
    assert (p != idx).mean() > 0.5                      # other frames (a group holds ≥ 12)
    np.testing.assert_array_equal(p, tr.partners_at(idx, 7))
    assert not np.array_equal(p, tr.partners_at(idx, 8))
    drawn = np.stack([tr.partners_at(idx, s) for s in range(200)])
    assert set(np.unique(drawn[:, 0])) == set(train[data.outfit_id[train] == data.outfit_id[idx[0]]])  # uniform over the group
    half = Trainer(config.model_config("ci"), _tc(cross_frame=0.5), data, train, tmp_path / "h", progress=False)
    kept = np.mean([(half.partners_at(idx, s) == idx).mean() for s in range(100)])
    assert 0.45 < kept < 0.65                           # 0.5 kept, plus the swaps that drew themselves
    seq = Trainer(config.model_config("ci"), _tc(cross_frame=1.0, cross_frame_group="sequence"), data, train,
                  tmp_path / "s", progress=False)
    assert (data.seq_id[seq.partners_at(idx, 3)] == data.seq_id[idx]).all()
    with pytest.raises(ValueError, match="train_idx"):
        tr.partners_at(np.setdiff1d(np.arange(len(data)), train)[:2], 0)
    off = Trainer(config.model_config("ci"), _tc(), data, train, tmp_path / "o", progress=False)
    np.testing.assert_array_equal(off.partners_at(idx, 7), idx)
    for bad in ({"cross_frame": 1.5}, {"cross_frame": -0.1}, {"cross_frame_group": "subject"}):
        with pytest.raises(ValueError, match="cross_frame"):
            _tc(**bad)


def test_cross_frame_training_decodes_the_partners_code_under_the_frames_own_pose(data, tmp_path):
    """The step encodes the partner and decodes under the target's pose: with the encoder's input
    replaced, the loss of the step is the loss of reconstructing the target from the partner's code;
    the run resumes bit-identically (the partners come from the step)."""
    train = np.flatnonzero(np.isin(data.outfit_id, data.outfit_id[[0, 40]]))
    tc = _tc(cross_frame=1.0, epochs=2, batch_size=8)
    ref = Trainer(config.model_config("ci"), tc, data, train, tmp_path / "ref", progress=False)
    ref.fit()

    def stop(trainer, row):
        if row["epoch"] == 1:
            raise KeyboardInterrupt
    cut = Trainer(config.model_config("ci"), tc, data, train, tmp_path / "cut", progress=False, callbacks=[stop])
    with pytest.raises(KeyboardInterrupt):
        cut.fit()
    resumed = Trainer(config.model_config("ci"), tc, data, train, tmp_path / "cut", progress=False)
    resumed.fit(resume=True)
    _assert_same_weights(resumed, ref)
    # the generator's forward in the step: code from the partner, pose from the target
    G = ref.model.eval()
    idx = train[:4]
    src = ref.partners_at(idx, 0)
    assert (src != idx).any()
    from cape_lite.train.steps import GeneratorStep
    d, r, c = ref._batch_tensors(idx)
    ds, rs, _ = ref._batch_tensors(src)
    with torch.no_grad():
        eps = torch.zeros(len(idx), G.config.nz)
        out = GeneratorStep(G)(d, r, c, eps, ds, rs)[0]
        mu, _ = G.encode(ds, rs, c)
        torch.testing.assert_close(out, G.decode(mu, r, c))
        assert not torch.allclose(out, GeneratorStep(G)(d, r, c, eps)[0])


def test_blend_weight_decay_penalises_the_blend_shapes_alone(data, tmp_path):
    """blend_weight_decay: the blend shapes get an optimiser group of their own with the extra L2
    (the rest keeps weight_decay); without it there is one group, as older runs' optimiser states
    have; a strong penalty leaves smaller blend weights after the same steps; a model without
    blend shapes and a negative value are refused."""
    mc = config.model_config("ci", discriminator=False, pose_blend=4, pose_blend_code=True)
    plain = Trainer(mc, _tc(epochs=2), data, FRAMES, tmp_path / "plain", progress=False)
    assert len(plain.optimizer.param_groups) == 1
    tr = Trainer(mc, _tc(epochs=2, weight_decay=1e-4, blend_weight_decay=10.0), data, FRAMES, tmp_path / "l2", progress=False)
    blend_ids = {id(p) for n, p in tr.model.named_parameters() if n.startswith(("blend_in.", "blend_out."))}
    groups = tr.optimizer.param_groups
    assert len(groups) == 2 and {id(p) for p in groups[1]["params"]} == blend_ids
    assert groups[0]["weight_decay"] == pytest.approx(1e-4) and groups[1]["weight_decay"] == pytest.approx(10.0 + 1e-4)
    assert sum(len(g["params"]) for g in groups) == len(list(tr.model.parameters()))
    plain.fit(), tr.fit()
    norm = lambda t: float(t.model.blend_in.weight.detach().norm())  # noqa: E731 (blend_out starts at zero in both)
    assert norm(tr) < 0.9 * norm(plain), (norm(tr), norm(plain))
    with pytest.raises(ValueError, match="blend shapes"):
        Trainer(config.model_config("ci", discriminator=False), _tc(blend_weight_decay=1e-3), data, FRAMES,
                tmp_path / "none", progress=False)
    with pytest.raises(ValueError, match="blend_weight_decay"):
        _tc(blend_weight_decay=-1.0)


def test_a_coverage_model_learns_the_covered_masks_and_its_refusals(data, tmp_path):
    """A generator with a coverage output and local pose correctives trains on the data's covered
    masks: the coverage term is logged and falls, and the learnt probability separates the frames'
    covered vertices from their bare ones; data without masks and a closed-form refit of a gated,
    local model are refused before training."""
    mc = config.model_config("ci", discriminator=False, coverage=True, pose_local=2, decoder_pose=False,
                             condition_encoder=True)
    tr = Trainer(mc, _tc(epochs=25, lr=1e-2, pose_refit_rank=0), data, FRAMES, tmp_path / "cov", progress=False)
    hist = tr.fit()
    assert hist[-1]["coverage"] < 0.8 * hist[0]["coverage"], [h["coverage"] for h in hist]
    G = tr.model.eval()
    with torch.no_grad():
        d = torch.as_tensor(data.disp[FRAMES], dtype=torch.float32)
        rot, clo = torch.as_tensor(data.rot[FRAMES], dtype=torch.float32), torch.as_tensor(data.clo_label[FRAMES], dtype=torch.float32)
        p = G.coverage(G.encode(d, rot, clo)[0], rot, clo).numpy()
    cov = data.covered[FRAMES].astype(bool)
    def bce(q):
        q = np.clip(q, 1e-6, 1 - 1e-6)
        return float(-(cov * np.log(q) + ~cov * np.log(1 - q)).mean())
    # the start is each vertex's rate; trained, the code and label tell the frames' garments apart
    prior = np.clip(np.broadcast_to(cov.mean(0), p.shape), 0.02, 0.98)
    assert bce(p) < 0.7 * bce(prior), (bce(p), bce(prior))
    bare = dataclasses.replace(data, covered=None)
    with pytest.raises(ValueError, match="covered masks"):
        Trainer(mc, _tc(pose_refit_rank=0), bare, FRAMES, tmp_path / "bare", progress=False)
    with pytest.raises(ValueError, match="pose_refit_rank=0"):
        Trainer(mc, _tc(pose_refit_rank=8), data, FRAMES, tmp_path / "refit", progress=False)
