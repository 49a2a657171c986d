"""The blend shapes fitted in closed form after training (train/pose_refit.py) and their place in
the trainer and the checkpoint."""
import numpy as np
import pytest
import torch

from cape_lite import config
from cape_lite.data import synthcape
from cape_lite.data.splits import split
from cape_lite.nn import model as M
from cape_lite.train import checkpoint, pose_refit
from cape_lite.train.checkpoint import CheckpointError
from cape_lite.train.trainer import Trainer


@pytest.fixture(scope="module")
def data():
    return synthcape.load_sample()


@pytest.fixture(scope="module")
def train_idx(data):
    return np.asarray(split(data)["train"])


@pytest.fixture(scope="module")
def net():
    """A ci generator with blend shapes of its own (random, so the sum with the refit is tested)."""
    torch.manual_seed(0)
    g = M.CAPE(config.model_config("ci", pose_blend=3, nz=4))  # nz 4: 1 008 blend features, a fast test
    with torch.no_grad():
        g.blend_out.weight.normal_(0, 0.05)
    return g.eval()


def _tensors(data, idx):
    return (torch.as_tensor(data.disp[idx]), torch.as_tensor(data.rot[idx]), torch.as_tensor(data.clo_label[idx]))


def test_the_refit_reads_the_code_and_changes_nothing_at_the_rest_pose(net, data, train_idx):
    new, rep = pose_refit.refit_pose_blend(net, data, train_idx, rank=8, alphas=(1.0, 100.0))
    assert new.config.pose_blend == 8 and new.config.pose_blend_code and not net.config.pose_blend_code
    assert rep["alpha"] in (1.0, 100.0) and rep["frames"] == len(train_idx)
    # the one-standard-error rule: within one standard error of the best, the strongest penalty
    best = min(rep["cv_mm"].values())
    assert rep["cv_mm"][rep["alpha"]] <= best + rep["cv_se_mm"]
    assert all(a <= rep["alpha"] for a, v in rep["cv_mm"].items() if v <= best + rep["cv_se_mm"])
    disp, rot, clo = _tensors(data, train_idx[:5])
    with torch.no_grad():
        z = net.encode(disp, rot, clo)[0]
        assert torch.allclose(new.encode(disp, rot, clo)[0], z)          # the encoder is the trained one
        rest = M.pose_blend_features(torch.eye(3).reshape(1, 9).repeat(5, 14), clo)  # sanity: zero features
        assert float(rest.abs().max()) == 0.0
        eye = torch.eye(3).reshape(9).repeat(14)[None].repeat(5, 1)
        assert torch.allclose(new.decode(z, eye, clo), net.decode(z, eye, clo), atol=1e-6)
        moved = (new.decode(z, rot, clo) - net.decode(z, rot, clo)).abs().max()
    assert float(moved) > 1e-5  # and it does change the posed frames


def test_at_full_rank_the_refit_lowers_the_training_residual(net, data, train_idx):
    """Ridge regression never leaves a larger residual than no map at all; at full rank the stored
    blend shapes are that regression plus the network's own."""
    K = M.POSE_DIM * (M.N_CLOTHING + net.config.nz)
    new, rep = pose_refit.refit_pose_blend(net, data, train_idx, rank=K, alphas=(1.0,))
    assert rep["kept"] == pytest.approx(1.0)
    disp, rot, clo = _tensors(data, train_idx)
    with torch.no_grad():
        z = net.encode(disp, rot, clo)[0]
        before = float(((net.normalize(disp) - net.normalize(net.decode(z, rot, clo))) ** 2).sum())
        after = float(((net.normalize(disp) - net.normalize(new.decode(z, rot, clo))) ** 2).sum())
    assert after < before, (after, before)
    # and it is that regression: the change it makes is X W, W = (XᵀX + αI)⁻¹ Xᵀ (the residual), from scratch
    with torch.no_grad():
        g = torch.cat([clo, z], -1).double()
        X = M.pose_blend_features(rot.double(), g)
        Y = (net.normalize(disp) - net.normalize(net.decode(z, rot, clo))).reshape(len(X), -1).double()
        W = torch.linalg.solve(X.T @ X + 1.0 * torch.eye(X.shape[1], dtype=X.dtype), X.T @ Y)
        ours = (X @ W).reshape(len(X), -1, 3)
        lib = (net.normalize(new.decode(z, rot, clo)) - net.normalize(net.decode(z, rot, clo))).double()
    assert float((ours - lib).norm() / ours.norm()) < 1e-3


def test_bad_input_is_refused(net, data, train_idx):
    with pytest.raises(ValueError, match="rank must be a positive integer"):
        pose_refit.refit_pose_blend(net, data, train_idx, rank=0)
    with pytest.raises(ValueError, match="alphas"):
        pose_refit.refit_pose_blend(net, data, train_idx, alphas=(10.0, -1.0))
    with pytest.raises(ValueError, match="folds"):
        pose_refit.refit_pose_blend(net, data, train_idx, folds=1)
    one_seq = np.flatnonzero(data.seq_id == data.seq_id[train_idx[0]])
    with pytest.raises(ValueError, match="training sequences"):
        pose_refit.refit_pose_blend(net, data, one_seq)
    with pytest.raises(ValueError, match="conditional"):
        pose_refit.refit_pose_blend(M.CAPE(config.model_config("ci", conditional=False)), data, train_idx)
    with pytest.raises(TypeError, match="CAPE generator"):
        pose_refit.refit_pose_blend(object(), data, train_idx)
    with pytest.raises(ValueError, match="do not fit"):
        pose_refit.with_refit(net, {"rank": 2, "blend_in": torch.zeros(2, 5), "blend_out": torch.zeros(3, 2)})
    with pytest.raises(ValueError, match="incomplete"):
        pose_refit.with_refit(net, {"rank": 2})
    with pytest.raises(ValueError, match="pose_refit_rank"):
        config.train_config("ci", pose_refit_rank=-1)
    with pytest.raises(ValueError, match="pose_refit_rank needs a conditional"):
        Trainer(config.model_config("ci", conditional=False), config.train_config("ci", pose_refit_rank=8), data,
                train_idx, "/nonexistent/never-written", progress=False)


def test_the_trainer_refits_once_stores_it_and_load_checkpoint_returns_it(data, train_idx, tmp_path, monkeypatch):
    mc = config.model_config("ci", pose_blend=3, nz=4)
    tc = config.train_config("ci", epochs=1, batch_size=8, pose_refit_rank=16)
    val = np.setdiff1d(np.arange(len(data.disp)), train_idx)[:8]
    tr = Trainer(mc, tc, data, train_idx, tmp_path, val_idx=val, progress=False)
    tr.fit()
    # the report holds the refitted generator's held-out error, the trainer measures either network
    assert tr.refit_report["val_recon_mm"] == pytest.approx(tr.validate(model=tr.final_model))
    assert tr.validate() != tr.refit_report["val_recon_mm"]
    assert tr.final_model is tr.refitted and tr.final_model.config.pose_blend_code and tr.refit_report["rank"] == 16
    g, info = checkpoint.load_checkpoint(tmp_path / "checkpoint.pt")
    assert g.config.pose_blend == 16 and g.config.pose_blend_code
    assert info["model_config"] == mc and info["pose_refit"]["alpha"] == tr.refit_report["alpha"]
    assert info["train_config"] == tc                      # the run's config, the refit's rank included
    trained = checkpoint.load_checkpoint(tmp_path / "checkpoint.pt", pose_refit=False)[0]
    assert not trained.config.pose_blend_code and trained.config.pose_blend == 3
    disp, rot, clo = _tensors(data, train_idx[:4])
    with torch.no_grad():
        assert torch.allclose(g(disp, rot, clo)[0], tr.final_model(disp, rot, clo)[0], atol=1e-6)
    # a finished run resumed reuses the stored refit instead of fitting it again
    monkeypatch.setattr("cape_lite.train.trainer.refit_pose_blend", lambda *a, **k: pytest.fail("refitted again"))
    again = Trainer(mc, tc, data, train_idx, tmp_path, progress=False)
    again.fit(resume=True)
    assert again.refit_report["alpha"] == tr.refit_report["alpha"]
    # a run without the refit resumes the same checkpoint (the refit acts after training)
    plain = Trainer(mc, config.train_config(tc, pose_refit_rank=0), data, train_idx, tmp_path, progress=False)
    plain.fit(resume=True)
    assert plain.final_model is plain.model and not plain.model.config.pose_blend_code
    # the exported generator keeps it; a corrupt refit is refused by name
    exported = checkpoint.export_generator(tmp_path / "checkpoint.pt", tmp_path / "g.pt")
    assert checkpoint.load_checkpoint(exported)[0].config.pose_blend == 16
    ck = torch.load(exported, weights_only=True)
    ck["pose_refit"]["blend_in"] = torch.zeros(3, 3)
    torch.save(ck, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="pose refit"):
        checkpoint.load_checkpoint(tmp_path / "bad.pt")
    ck = torch.load(exported, weights_only=True)
    ck["pose_refit"]["step"] = int(ck["step"]) - 1        # fitted to other weights than the file holds
    torch.save(ck, tmp_path / "stale.pt")
    with pytest.raises(CheckpointError, match="fitted to the weights of step"):
        checkpoint.load_checkpoint(tmp_path / "stale.pt")
    # the refit's copy of the network leaves the caller's global RNG as it was
    state = torch.random.get_rng_state()
    pose_refit.with_refit(trained, ck["pose_refit"] | {"step": ck["step"]})
    assert torch.equal(state, torch.random.get_rng_state())


def test_table2_fits_blend_shapes_for_the_conditional_rows_only():
    """The unconditional rows (CoMA) have no pose condition: their runs train without the refit, so
    Table 2 and the judge's baselines can use the course profile's training config."""
    from cape_lite.nn.baselines import table2_variants
    rank = config.train_config("course").pose_refit_rank
    assert rank > 0
    for name, (cfg, over) in table2_variants("course").items():
        if cfg is None:
            continue
        tc = config.train_config("course", **over)
        assert tc.pose_refit_rank == (rank if cfg.conditional else 0), name
