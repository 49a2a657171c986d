"""Table 2: the PCA baseline, CoMA configs, per-vertex errors, the table, and run_table2."""
import math

import numpy as np
import pytest
import torch

from cape_lite.nn.baselines import TABLE2_MODELS, PCABaseline, PCAFileError, coma_config, slug, table2_variants
from cape_lite.data.synthcape import load_sample
from cape_lite.data.splits import split
from cape_lite.train.evaluate import (
    evaluate_models, model_reconstructor, pca_reconstructor, per_vertex_errors, summarize, SPLITS)
from cape_lite.train.table2 import load_table2, save_table2, table2_markdown
from cape_lite.nn.model import CAPE, clothed_region_mask, model_config
from cape_lite.body.smpl import load_body_cached


@pytest.fixture(scope="module")
def sample():
    data = load_sample()
    return data, split(data)


@pytest.fixture(scope="module")
def mask():
    return clothed_region_mask(load_body_cached("openbody-2k"))


# --------------------------------------------------------------------------------------
# PCA
# --------------------------------------------------------------------------------------

def test_pca_with_rank_nz_reconstructs_training_frames_and_not_held_out_ones(sample, mask):
    data, s = sample
    tr = s["train"]
    pca = PCABaseline(nz=len(tr) - 1).fit(data.disp[tr])
    err_tr = per_vertex_errors(pca_reconstructor(pca), data, tr, mask)
    err_te = per_vertex_errors(pca_reconstructor(pca), data, s["test"], mask)
    assert err_tr.shape == (len(tr), mask.sum()) and err_te.shape == (len(s["test"]), mask.sum())
    assert err_tr.max() < 1e-3                      # mm: the training frames span the space exactly
    assert summarize(err_te)["mean"] > 1.0          # held-out sequences are not in that span
    codes = pca.encode(data.disp[tr])
    assert codes.shape == (len(tr), len(tr) - 1)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(len(tr) - 1), atol=1e-8)
    # fewer components: the training error grows, and more components never hurt
    e_small = per_vertex_errors(pca_reconstructor(PCABaseline(3).fit(data.disp[tr])), data, tr, mask).mean()
    assert e_small > 100 * err_tr.mean() + 0.1


def test_pca_refuses_too_few_frames_and_wrong_shapes(sample):
    data, s = sample
    with pytest.raises(ValueError, match="at least"):
        PCABaseline(nz=10).fit(data.disp[:10])
    pca = PCABaseline(4).fit(data.disp[:12])
    with pytest.raises(ValueError, match=r"\(M, 1998, 3\)"):
        pca.encode(data.disp[:2, :100])
    with pytest.raises(ValueError, match=r"\(M, 4\)"):
        pca.decode(np.zeros((2, 5)))
    with pytest.raises(RuntimeError, match="not fitted"):
        PCABaseline(4).encode(data.disp[:2])


def test_pca_save_load_round_trip_and_refusals(sample, tmp_path):
    data, s = sample
    pca = PCABaseline(6).fit(data.disp[s["train"]])
    p = pca.save(tmp_path / "pca.npz")
    assert not list(tmp_path.glob(".*.tmp"))       # atomic: no temporary left behind
    back = PCABaseline.load(p, num_vertices=data.num_vertices)
    assert back.nz == 6 and back.num_vertices == data.num_vertices
    np.testing.assert_array_equal(back.reconstruct(data.disp[:5]), pca.reconstruct(data.disp[:5]))
    with pytest.raises(PCAFileError, match="1998 vertices, but 6890"):
        PCABaseline.load(p, num_vertices=6890)
    other = tmp_path / "other.npz"
    np.savez(other, mean=np.zeros(3))
    with pytest.raises(PCAFileError, match="not a readable"):
        PCABaseline.load(other)
    np.savez(other, meta=np.array('{"format": "something.else"}'))
    with pytest.raises(PCAFileError, match="is not a cape_lite.pca_baseline file"):
        PCABaseline.load(other)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PCAFileError):
        PCABaseline.load(tmp_path / "junk.npz")
    with pytest.raises(PCAFileError, match="no PCA baseline file"):
        PCABaseline.load(tmp_path / "missing.npz")


# --------------------------------------------------------------------------------------
# errors and the table
# --------------------------------------------------------------------------------------

def test_per_vertex_errors_of_a_known_offset(sample, mask):
    data, s = sample
    seen = []

    def shifted(batch):
        seen.append(batch["index"].clone())
        out = batch["disp"].clone()
        out[..., 0] += 0.001                       # 1 mm along x everywhere
        out[:, ~torch.from_numpy(mask)] += 1.0    # 1 m off outside the clothed region: must not count
        return out

    idx = s["test"]
    err = per_vertex_errors(shifted, data, idx, mask, batch_size=5)
    assert err.shape == (len(idx), int(mask.sum())) and 0 < mask.sum() < data.num_vertices
    np.testing.assert_allclose(err, 1.0, atol=1e-4)
    assert torch.cat(seen).tolist() == list(idx)     # every frame once, in order, batches of ≤ 5
    full = per_vertex_errors(shifted, data, idx, None)
    assert full.shape == (len(idx), data.num_vertices) and full.max() > 999
    with pytest.raises(ValueError, match="must return"):
        per_vertex_errors(lambda b: b["disp"][:, :10], data, idx, mask)
    with pytest.raises(ValueError, match="bool array"):
        per_vertex_errors(shifted, data, idx, mask[:10])


def test_summarize():
    e = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 15.0]])
    s = summarize(e)
    assert s["mean"] == pytest.approx(5.0) and s["median"] == pytest.approx(3.5)
    assert s["std"] == pytest.approx(np.sqrt(np.mean((e - 5.0) ** 2)))
    assert all(math.isnan(v) for v in summarize(np.empty((0, 3))).values())


def test_evaluate_models_table_markdown_and_csv(sample, mask, tmp_path):
    data, s = sample

    def offset(mm):
        def rec(b):
            out = b["disp"].clone()
            out[..., 1] += mm / 1000
            return out
        return rec

    rows = evaluate_models({"two": offset(2.0), "half": offset(0.5)}, data, s, mask)
    three = ("test", "unseen_pose", "unseen_outfit")
    assert [(r["name"], r["split"]) for r in rows] == [(n, sp) for n in ("two", "half") for sp in three]
    assert rows[0]["mean"] == pytest.approx(2.0, abs=1e-4) and rows[4]["median"] == pytest.approx(0.5, abs=1e-4)
    assert [r["n_frames"] for r in rows[:3]] == [len(s[sp]) for sp in three] and len(s["unseen_outfit"]) > 0
    md = table2_markdown(rows)
    assert "| two | 0 | 2.00 ± 0.00 | 2.00 | 2.00 ± 0.00 | 2.00 | 2.00 ± 0.00 | 2.00 |" in md
    assert "held-out sequences" in md and "unseen poses" in md and "unseen outfits" in md and "| half |" in md
    assert len([l for l in md.splitlines() if l.startswith("|")]) == 2 + 2
    p = save_table2(rows, tmp_path / "t" / "table2.csv")
    back = load_table2(p)
    assert [(r["name"], r["split"], r["n_frames"]) for r in back] == [(r["name"], r["split"], r["n_frames"]) for r in rows]
    np.testing.assert_array_equal([r["mean"] for r in back], [r["mean"] for r in rows])
    with pytest.raises(ValueError, match="lacks"):
        evaluate_models({"two": offset(2.0)}, data, {"test": s["test"]}, mask)


def test_table2_markdown_shows_every_method_and_a_dash_for_an_empty_split():
    rows = [{"name": n, "split": sp, "mean": 1.0 + i, "std": 0.5, "median": 0.9, "n_frames": 7}
            for i, n in enumerate(TABLE2_MODELS) for sp in ("test", "unseen_pose")]
    rows[-1] = {**rows[-1], "mean": float("nan"), "std": float("nan"), "median": float("nan"), "n_frames": 0}
    md = table2_markdown(rows)
    for n in TABLE2_MODELS:
        assert f"| {n} | 0 |" in md
    assert "| PCA | 0 | 1.00 ± 0.50 | 0.90 | 1.00 ± 0.50 | 0.90 |" in md
    assert md.splitlines()[-3].endswith("| — | — |")   # CAPE on the empty split


# --------------------------------------------------------------------------------------
# CoMA and the variants
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("down", [1, 4])
def test_coma_configs_build_and_auto_encode(sample, down):
    data, _ = sample
    base = model_config("ci", nz=18)
    cfg = coma_config(base, down)
    assert (cfg.filters, cfg.conditional, cfg.residual, cfg.variational, cfg.discriminator, cfg.reduction) == \
        ((16, 16, 16, 32), False, False, False, False, None)
    assert not (cfg.encoder_residual or cfg.condition_encoder or cfg.narrow_decoder)
    assert (cfg.body, cfg.K, cfg.nz) == (base.body, base.K, base.nz)
    assert cfg.sampling_factors == ((4.0,) * 4 if down == 4 else ())
    torch.manual_seed(0)
    m = CAPE(cfg)
    disp = torch.from_numpy(data.disp[:3])
    rec = model_reconstructor(m)({"disp": disp, "rot": None, "clo_label": None})
    assert rec.shape == (3, data.num_vertices, 3) and torch.isfinite(rec).all() and m.training
    rec2, mu, logvar = m.eval()(disp)
    assert mu.shape == (3, 18) and logvar is None
    torch.testing.assert_close(rec, rec2)
    if down == 4:
        assert m.coarse_level == 4 and len(m._sizes) == 5
        sizes = m._sizes.tolist()
        assert all(a > b for a, b in zip(sizes, sizes[1:])) and sizes[-1] <= data.num_vertices / 4 ** 3
    else:
        assert m.coarse_level == 0 and m.n_coarse == data.num_vertices
    with pytest.raises(ValueError, match="down"):
        coma_config(base, 0)
    assert coma_config(model_config("course"), down).pose_blend == 0   # CoMA has no conditions to blend


def test_table2_variants():
    v = table2_variants("ci", nz=12, train_overrides={"max_steps": 3})
    assert list(v) == ["PCA", "pose-linear + PCA", "CoMA-1", "CoMA-4", "CAPE w/o discriminator", "CAPE w/o res-block",
                       "CAPE w/o edge loss", "CAPE"]
    assert v["PCA"][0] is None and v["pose-linear + PCA"][0] is None
    assert all(cfg.nz == 12 for cfg, _ in list(v.values())[2:])
    assert all(over["max_steps"] == 3 for _, over in v.values())
    full = v["CAPE"][0]
    assert full == model_config("ci", nz=12)
    assert v["CAPE w/o discriminator"][0].discriminator is False and full.discriminator is True
    assert v["CAPE w/o res-block"][0].residual is False and full.residual is True
    assert v["CAPE w/o res-block"][0].encoder_residual is False and full.encoder_residual is True
    assert v["CAPE w/o edge loss"][1]["loss_weights"].edge == 0.0 and "loss_weights" not in v["CAPE"][1]
    assert v["CoMA-4"][0].pool_after == (0, 1, 2, 3) and v["CoMA-1"][0].pool_after == ()
    # CoMA-4 keeps the paper's bottleneck (~27 vertices of 6890), not its ×4, on the 2k body
    from cape_lite.nn.baselines import coma4_factor
    n = load_body_cached("openbody-2k").num_vertices
    f = v["CoMA-4"][0].ds_factor
    assert f == pytest.approx(coma4_factor(n), abs=1e-3) and 2.5 < f < 3.5 and coma4_factor(6890) == pytest.approx(4.0)
    assert 20 < n / f ** 4 < 35
    assert slug("CAPE, γ_kl 0.01") == "cape-kl-0-01"   # ASCII folder names
    assert len({slug(n) for n in v}) == len(v) and slug("CAPE w/o edge loss") == "cape-wo-edge-loss"


# --------------------------------------------------------------------------------------
# the whole table, tiny
# --------------------------------------------------------------------------------------

@pytest.mark.slow
def test_run_table2_tiny(sample, mask, tmp_path):
    from cape_lite.train.table2 import REFERENCE_ROWS, load_runs, run_table2
    data, s = sample
    out = tmp_path / "t2"
    over = {"max_steps": 2, "epochs": 1}
    rows = run_table2("ci", out, nz=8, data=data, progress=False, train_overrides=over)
    names = list(REFERENCE_ROWS) + list(TABLE2_MODELS)
    assert [(r["name"], r["split"]) for r in rows] == [(n, sp) for n in names for sp in SPLITS]
    assert all(np.isfinite(r["mean"]) and r["mean"] > 0 for r in rows)
    assert all(r["n_frames"] == len(s[r["split"]]) for r in rows)
    assert all(0 < r["high_mm"] and 0 < r["low_mm"] and 0 < r["normal_deg"] < 90 for r in rows)
    # the PCA row is exactly an independent PCA of the training frames
    pca = PCABaseline(8).fit(data.disp[s["train"]])
    ref = summarize(per_vertex_errors(pca_reconstructor(pca), data, s["test"], mask))
    pca_row = next(r for r in rows if r["name"] == "PCA" and r["split"] == "test")
    assert pca_row["mean"] == pytest.approx(ref["mean"], rel=1e-9)
    from cape_lite.nn.baselines import PoseLinearBaseline
    from cape_lite.train.evaluate import pose_linear_reconstructor
    t = s["train"]
    pl = PoseLinearBaseline(8).fit(data.disp[t], data.rot[t], data.clo_label[t])
    pl_ref = summarize(per_vertex_errors(pose_linear_reconstructor(pl), data, s["unseen_outfit"], mask))
    pl_row = next(r for r in rows if r["name"] == "pose-linear + PCA" and r["split"] == "unseen_outfit")
    assert pl_row["mean"] == pytest.approx(pl_ref["mean"], rel=1e-6) and pl_row["mean"] != pca_row["mean"]
    # the pose-blind reference: every frame predicted by its sequence's first frame
    first = {int(q): idx[0] for q, idx in data.sequences().items()}
    j = np.asarray(s["test"])
    err = 1000 * np.linalg.norm(data.disp[j] - data.disp[[first[int(q)] for q in data.seq_id[j]]], axis=-1)[:, mask]
    ff = next(r for r in rows if r["name"] == REFERENCE_ROWS[0] and r["split"] == "test")
    assert ff["mean"] == pytest.approx(err.mean(), rel=1e-5)
    md = (out / "table2.md").read_text()
    assert all(f"| {n} |" in md for n in names)
    assert len(load_table2(out / "table2.csv")) == len(rows)
    summary = load_table2(out / "table2_summary.csv")
    assert all(r["ci_lo"] <= r["mean"] + 1e-9 and r["mean"] <= r["ci_hi"] + 1e-9 for r in summary)
    ckpts = {n: out / slug(n) / "seed-0" / "checkpoint.pt" for n in TABLE2_MODELS if TABLE2_MODELS[n][0] == "coma-1"
             or TABLE2_MODELS[n][0] in ("coma-4", "cape")}
    assert all(p.exists() for p in ckpts.values())
    # a second run reuses the finished runs and their measurements: the same numbers, nothing rewritten
    stamps = {n: (p.stat().st_mtime_ns, (p.parent / "metrics.npz").stat().st_mtime_ns) for n, p in ckpts.items()}
    again = run_table2("ci", out, nz=8, data=data, progress=False, train_overrides=over)
    assert [r["mean"] for r in again] == pytest.approx([r["mean"] for r in rows], rel=1e-6)
    assert {n: (p.stat().st_mtime_ns, (p.parent / "metrics.npz").stat().st_mtime_ns) for n, p in ckpts.items()} == stamps
    # a second seed of one row: its own folder, and the summary counts both seeds
    two = run_table2("ci", out, nz=8, data=data, progress=False, train_overrides=over, methods=["CAPE"], seeds=(0, 1),
                     references=False)
    assert sorted({r["seed"] for r in two}) == [0, 1] and (out / "cape" / "seed-1" / "checkpoint.pt").exists()
    assert {r["name"]: r["n_seeds"] for r in load_table2(out / "table2_summary.csv")}["CAPE"] == 2
    per_seed, frames = load_runs(out)
    assert ("CAPE", 1) in frames and len(frames["CAPE", 1]["test/mean_mm"]) == len(s["test"])
    # a longer run of the same configuration continues that run (and is measured again)
    from cape_lite.train.checkpoint import load_checkpoint
    assert load_checkpoint(ckpts["CoMA-4"])[1]["step"] == 2
    longer = run_table2("ci", out, nz=8, data=data, progress=False, train_overrides={**over, "max_steps": 3},
                        methods=["CoMA-4"], references=False)
    assert [r["name"] for r in longer] == ["CoMA-4"] * len(SPLITS)
    assert load_checkpoint(ckpts["CoMA-4"])[1]["step"] == 3
    assert load_checkpoint(ckpts["CAPE"])[1]["step"] == 2          # the others untouched
    old = next(r for r in rows if r["name"] == "CoMA-4" and r["split"] == "test")["mean"]
    assert longer[0]["mean"] != old
    # an unusable checkpoint (here: truncated) is replaced by a fresh run, with a warning
    raw = ckpts["CAPE"].read_bytes()
    ckpts["CAPE"].write_bytes(raw[: len(raw) // 3])
    with pytest.warns(UserWarning, match="not resumable.*not a readable cape_lite checkpoint"):
        fresh = run_table2("ci", out, nz=8, data=data, progress=False, train_overrides=over, methods=["CAPE"],
                           references=False)
    assert load_checkpoint(ckpts["CAPE"])[1]["step"] == 2
    assert [r["mean"] for r in fresh] == pytest.approx([r["mean"] for r in rows if r["name"] == "CAPE"], rel=1e-6)
    with pytest.raises(ValueError, match="seeds"):
        run_table2("ci", out, nz=8, data=data, progress=False, seeds=(1, 1))


def test_a_baselines_run_ignores_the_discriminators_settings(sample, tmp_path):
    """CoMA and CAPE w/o discriminator have no discriminator: changing its learning rate or update
    ratio must not invalidate their checkpoints (so tuning D never retrains the baselines)."""
    from cape_lite.train.checkpoint import CheckpointError, check_resumable, read_checkpoint
    from cape_lite.config import model_config, train_config
    from cape_lite.train.trainer import Trainer
    data, s = sample
    mc = model_config("ci", discriminator=False)
    tc = train_config("ci", max_steps=1)
    tr = Trainer(mc, tc, data, s["train"][:16], tmp_path / "r", progress=False)
    tr.fit()
    ck = read_checkpoint(tr.checkpoint_path)
    check_resumable(ck, tr.checkpoint_path, mc, train_config(tc, disc_lr=5e-3, disc_updates=3), data,
                    s["train"][:16], tr.body)
    with pytest.raises(CheckpointError, match="lr"):
        check_resumable(ck, tr.checkpoint_path, mc, train_config(tc, lr=5e-3), data, s["train"][:16], tr.body)
    from cape_lite.train.checkpoint import relevant_train_dict
    d = train_config(tc, disc_updates=3).to_dict()
    assert relevant_train_dict(d, True)["disc_updates"] == 3          # with a discriminator they count
    assert "disc_updates" not in relevant_train_dict(d, False) and "gan" not in relevant_train_dict(d, False)["loss_weights"]


# --------------------------------------------------------------------------------------
# do prior samples honour the clothing type?
# --------------------------------------------------------------------------------------

class _TypeMeans(torch.nn.Module):
    """A stand-in generator: decodes each clothing type to the mean displacement of that type's
    frames (``always`` fixes the type it outputs, whatever it is asked for)."""

    def __init__(self, data, idx, always=None):
        super().__init__()
        from types import SimpleNamespace
        means = np.stack([data.disp[idx][data.outfit[idx] == o].mean(0) for o in range(4)])
        self.means = torch.nn.Parameter(torch.as_tensor(means, dtype=torch.float32), requires_grad=False)
        self.config, self.always = SimpleNamespace(conditional=True, nz=3), always

    def decode(self, z, rot, clo):
        c = clo.argmax(1) if self.always is None else torch.full((len(clo),), self.always)
        return self.means[c] + 0 * z.sum(1)[:, None, None]


def test_sample_type_accuracy_counts_what_the_judge_says(sample):
    from cape_lite.train.evaluate import ClothingTypeJudge, sample_type_accuracy
    data, s = sample
    judge = ClothingTypeJudge(data, s["train"], nz=4)
    assert judge.accuracy(data, s["test"]) >= 0.9          # it tells the real types apart
    honest = sample_type_accuracy(_TypeMeans(data, s["train"]), data, judge, s["test"], n_per_type=10)
    assert honest["mean"] == 1.0 and (np.diag(honest["confusion"]) == 10).all()
    stuck = sample_type_accuracy(_TypeMeans(data, s["train"], always=3), data, judge, s["test"], n_per_type=10)
    assert stuck["per_type"] == {"shortlong": 0.0, "shortshort": 0.0, "longshort": 0.0, "longlong": 1.0}
    assert stuck["mean"] == 0.25 and (stuck["confusion"][:, 3] == 10).all() and stuck["confusion"].sum() == 40
    # a real (untrained) network: fractions in [0, 1], one row of the confusion per requested type
    torch.manual_seed(0)
    net = CAPE(model_config("ci"))
    r = sample_type_accuracy(net, data, judge, s["test"], n_per_type=5, temperature=0.5)
    assert 0 <= r["mean"] <= 1 and (r["confusion"].sum(1) == 5).all() and net.training  # mode restored
    with pytest.raises(ValueError, match="conditional"):
        sample_type_accuracy(CAPE(coma_config(model_config("ci"), 1)), data, judge, s["test"])
    with pytest.raises(ValueError, match="temperature"):
        sample_type_accuracy(net, data, judge, s["test"], temperature=-1.0)
    with pytest.raises(ValueError, match="two clothing types"):
        ClothingTypeJudge(data, s["train"][data.outfit[s["train"]] == 0], nz=4)


def test_sample_type_accuracy_draws_from_a_latent_density(sample):
    """With the ex-post mixture the codes come from the density (seeded); a density of another
    dimension is refused."""
    from cape_lite.train.evaluate import ClothingTypeJudge, sample_type_accuracy
    from cape_lite.nn.latent import fit_latent_density
    data, s = sample
    judge = ClothingTypeJudge(data, s["train"], nz=4)
    torch.manual_seed(0)
    net = CAPE(model_config("ci"))
    net.set_normalization(data.disp[s["train"]])
    dens = fit_latent_density(net, data, s["train"], n_components=2)
    a = sample_type_accuracy(net, data, judge, s["test"], n_per_type=6, density=dens)
    b = sample_type_accuracy(net, data, judge, s["test"], n_per_type=6, density=dens)
    assert a["mean"] == b["mean"] and (a["confusion"] == b["confusion"]).all() and (a["confusion"].sum(1) == 6).all()
    overall = sample_type_accuracy(net, data, judge, s["test"], n_per_type=6, density=dens, per_type=False)
    assert (overall["confusion"].sum(1) == 6).all()
    wrong = fit_latent_density(CAPE(model_config("ci", nz=5)), data, s["train"], n_components=2)
    with pytest.raises(ValueError, match="dimension"):
        sample_type_accuracy(net, data, judge, s["test"], density=wrong)


def test_frame_metrics_of_a_known_offset_and_a_rough_error(sample, mask):
    """A constant 2 mm offset is all low band (no detail lost) and leaves the normals alone; a
    vertex-to-vertex alternating error of the same size is mostly high band and tilts them."""
    from cape_lite.train.evaluate import frame_metrics
    data, s = sample
    body = load_body_cached("openbody-2k")
    idx = s["test"][:4]

    def offset(b):
        out = b["disp"].clone()
        out[..., 1] += 0.002
        return out
    m = frame_metrics(offset, data, idx, body, mask)
    assert m["mean_mm"] == pytest.approx(np.full(4, 2.0), abs=1e-4) and m["vertex_mean"] == pytest.approx(2.0, abs=1e-4)
    assert (m["high_mm"] < 0.2).all() and (m["normal_deg"] < 1e-3).all()
    sign = torch.as_tensor(np.where(np.arange(data.num_vertices) % 2 == 0, 1.0, -1.0), dtype=torch.float32)

    def rough(b):
        out = b["disp"].clone()
        out[..., 1] += 0.002 * sign
        return out
    r = frame_metrics(rough, data, idx, body, mask)
    assert r["mean_mm"] == pytest.approx(np.full(4, 2.0), abs=1e-3)
    assert (r["high_mm"] > 5 * m["high_mm"]).all() and (r["normal_deg"] > 0.5).all()
    with pytest.raises(ValueError, match="vertices"):
        frame_metrics(offset, data, idx, load_body_cached("openbody-7k"), mask)


def test_an_observer_tells_a_blurred_generator_from_real_frames(sample):
    """The after-the-fact discriminator: against a 'generator' that returns each frame's own
    truth it stays near chance; against one that returns each frame plus loud noise it learns."""
    from cape_lite.train.evaluate import observer_accuracy
    data, s = sample

    class Echo(torch.nn.Module):
        def __init__(self, noise):
            super().__init__()
            self.config = model_config("ci")
            self.w = torch.nn.Parameter(torch.zeros(()))
            self.noise = noise
            self.register_buffer("scale", torch.tensor(0.01))

        def normalize(self, d):
            return d / self.scale

        def forward(self, disp, rot=None, clo=None, sample=None):
            g = torch.Generator().manual_seed(int(1000 * float(disp.abs().sum())) % 2**31)
            return disp + self.noise * torch.randn(disp.shape, generator=g), None, None
    same = observer_accuracy(Echo(0.0), data, s["train"], s["test"], steps=40, batch_size=8)
    noisy = observer_accuracy(Echo(0.01), data, s["train"], s["test"], steps=40, batch_size=8)
    assert abs(same["accuracy"] - 0.5) < 0.1 < noisy["accuracy"] - 0.5
    assert 0 <= noisy["real"] <= 1 and 0 <= noisy["fake"] <= 1 and noisy["steps"] == 40
    state = torch.random.get_rng_state()
    observer_accuracy(Echo(0.0), data, s["train"], s["test"], steps=2)
    assert torch.equal(state, torch.random.get_rng_state())       # the caller's RNG is left alone
    with pytest.raises(ValueError, match="fake"):
        observer_accuracy(Echo(0.0), data, s["train"], s["test"], fake="other")


def test_generated_fields_reconstructs_as_the_reconstructor_and_samples_seeded(sample):
    from cape_lite.train.evaluate import generated_fields
    data, s = sample
    j = s["test"][:4]
    batch = {k: torch.as_tensor(getattr(data, a)[j], dtype=torch.float32)
             for k, a in (("disp", "disp"), ("rot", "rot"), ("clo_label", "clo_label"))}
    net = CAPE(model_config("ci"))
    assert torch.equal(generated_fields(net, batch), model_reconstructor(net)(batch))
    a = generated_fields(net, batch, "sample", generator=torch.Generator().manual_seed(3))
    b = generated_fields(net, batch, "sample", generator=torch.Generator().manual_seed(3))
    assert a.shape == batch["disp"].shape and torch.equal(a, b) and not a.requires_grad
    assert not torch.equal(a, generated_fields(net, batch, "sample", temperature=0.0))   # T = 0: z = 0
    with pytest.raises(ValueError, match="fake"):
        generated_fields(net, batch, "other")
    with pytest.raises(ValueError, match="conditional"):
        generated_fields(CAPE(coma_config(model_config("ci"), 1)), batch, "sample")


def test_pose_linear_baseline_recovers_a_linear_pose_effect_per_type():
    """Displacements = a type's linear map of R(θ) − I + a low-rank garment part: the baseline
    reconstructs them (nz ≥ the garment part's rank), and a code kept while the pose changes moves
    the clothing by exactly the type's pose effect; bad shapes are refused."""
    import torch
    from cape_lite.body.poses import pose_condition
    from cape_lite.nn.baselines import PoseLinearBaseline
    rng = np.random.default_rng(0)
    M, N = 1600, 30  # 400 frames per type: more than the 126 pose numbers
    pose = rng.normal(0, 0.3, (M, 72))
    rot = pose_condition(torch.as_tensor(pose)).numpy()
    t = rng.integers(0, 4, M)
    clo = np.eye(4)[t]
    A = rng.normal(0, 1e-3, (4, 126, N * 3))
    basis = rng.normal(0, 1e-3, (3, N * 3))
    feat = rot - np.tile(np.eye(3).reshape(9), 14)
    disp = (np.einsum("mi,mij->mj", feat, A[t]) + rng.normal(size=(M, 3)) @ basis).reshape(M, N, 3)
    m = PoseLinearBaseline(nz=3, alpha=1e-8).fit(disp, rot, clo)
    np.testing.assert_allclose(m.reconstruct(disp, rot, clo), disp, atol=1e-8)
    # the pose effect alone (a garment part correlates with the poses of a finite sample)
    m = PoseLinearBaseline(nz=1, alpha=1e-8).fit(np.einsum("mi,mij->mj", feat, A[t]).reshape(M, N, 3), rot, clo)
    code = m.encode(disp[:1], rot[:1], clo[:1])
    moved = m.decode(code, rot[1:2], clo[:1]) - m.decode(code, rot[:1], clo[:1])
    np.testing.assert_allclose(moved.reshape(-1), (feat[1] - feat[0]) @ A[t[0]], atol=1e-8)
    with pytest.raises(ValueError, match="126"):
        m.encode(disp[:2], rot[:2, :72], clo[:2])
    with pytest.raises(ValueError, match="one-hot"):
        m.encode(disp[:2], rot[:2], clo[:1])
    with pytest.raises(RuntimeError, match="fit"):
        PoseLinearBaseline().encode(disp[:1], rot[:1], clo[:1])
    with pytest.raises(ValueError, match="alpha"):
        PoseLinearBaseline(alpha=0)


def test_the_papers_table2_is_cited_under_the_course_row_names():
    from cape_lite.nn.baselines import TABLE2_MODELS
    from cape_lite.train.table2 import PAPER_TABLE2
    assert set(PAPER_TABLE2) <= set(TABLE2_MODELS)
    # what the paper claims: CAPE lowest on both sexes among its rows
    for sex in (0, 1):
        assert min(PAPER_TABLE2, key=lambda k: PAPER_TABLE2[k][sex]) == "CAPE"
