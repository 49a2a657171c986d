"""The generator measures (cape_lite.sample.measures, chapter 06), each on a field whose answer is
known: the drape played back scores the drape's own numbers, 5 mm everywhere paints all the bare
skin, zeros are all holes, a generator that ignores the label switches type at chance, identical
samples have no diversity, a pose-blind field has no off-region change."""
import math
import shutil

import numpy as np
import pytest
import torch

from cape_lite.body.poses import NAMED_POSES, check_poses
from cape_lite.body.smpl import load_body_cached, parts_of
from cape_lite.data.clothing import CLOTHING_TYPES
from cape_lite.sample import measures as M
from cape_lite.sample.generate import DEFAULT_SAMPLER, PRETRAINED_PATH, dress

POSES = {"a-pose": NAMED_POSES["a-pose"].reshape(72), "arms up": NAMED_POSES["arms-up"].reshape(72)}


@pytest.fixture(scope="module")
def body():
    return load_body_cached("openbody-2k")


def _part(body, *names):
    return np.isin(body.part_labels, parts_of(*names))


@pytest.fixture(scope="module")
def synthetic(body):
    """Targets with a known answer: per type, cloth (|D| = 6–13 mm along z) exactly on its parts
    (sleeves to the wrist for 'long', trousers to the ankle), nothing elsewhere; 3 garments per
    type, 2 poses; each garment's magnitude differs, and differs a little between the poses."""
    N = body.num_vertices
    kinds, disp, cov = [], [], []
    for t in CLOTHING_TYPES:
        parts = ["torso", "upper_arm", "pelvis", "thigh"] + (["forearm"] if t.startswith("long") else []) + \
            (["shin"] if t.endswith("long") else [])
        on = _part(body, *parts)
        for g in range(3):
            d = np.zeros((2, N, 3))
            d[0, on, 2] = 0.006 + 0.003 * g
            d[1, on, 2] = 0.007 + 0.003 * g
            kinds.append(t)
            disp.append(d)
            cov.append(np.repeat(on[None], 2, 0))
    return {"types": kinds, "pose_names": list(POSES), "pose": np.stack(list(POSES.values())),
            "disp": np.stack(disp).astype(np.float32), "covered": np.stack(cov), "seed": 0}


class Constant:
    """A generator whose every decode is one field: ``value`` metres along z on every vertex."""
    nz = 3

    def __init__(self, value):
        self.value = value

    def codes(self, clothing, n, seed):
        return torch.zeros(n, self.nz)

    def decode(self, z, pose, clothing):
        out = np.zeros((len(z), 1998, 3))
        out[..., 2] = self.value
        return out

    def encode(self, disp, pose, clothing):
        return np.zeros((len(disp), self.nz))


def test_the_pose_set_is_the_issues_and_in_the_joint_limits():
    assert list(M.POSE_SET)[:4] == ["a-pose", "walk", "squat", "arms up"]
    ends = [k for k in M.POSE_SET if k.endswith("(end)")]
    assert len(ends) == 5 and "arms up (end)" not in ends      # the arms-up ramp ends in "arms up" itself
    np.testing.assert_allclose(M.POSE_SET["arms up"], M.RAMPS["arms up"])
    assert set(M.MEASURE_POSES) == set(M.POSE_SET) | set(M.UNSEEN_POSE)
    check_poses(np.stack(list(M.MEASURE_POSES.values())))


def test_regions_of_the_synthetic_types(body, synthetic):
    reg = M.type_regions(synthetic, body)
    assert not (reg["shortshort"]["bare"] & reg["shortshort"]["covered"]).any()
    assert reg["shortshort"]["bare"][_part(body, "forearm", "shin")].all()
    assert reg["longlong"]["covered"][_part(body, "forearm", "shin")].all()
    assert not reg["longlong"]["bare"][_part(body, "head", "hand", "foot")].any()   # outside the clothed region
    every = M.type_regions(synthetic, body, clothed_only=False)      # the issue's first count: head, hands, feet too
    assert every["longlong"]["bare"][_part(body, "head", "hand", "foot")].all()
    with pytest.raises(ValueError, match="share"):
        M.type_regions(synthetic, body, share=0.4)


def test_the_drape_played_back_scores_the_drapes_numbers(body, synthetic):
    play = M.PlaybackGenerator.from_targets(synthetic)
    rows = M.type_control(play, synthetic, body, n_samples=3)
    assert len(rows) == len(CLOTHING_TYPES) * 2
    for r in rows:
        for k in ("painted_pct", "holes_pct", "bare_mm"):
            assert r[k] == pytest.approx(r[f"drape_{k}"])
        assert r["painted_pct"] == 0 and r["holes_pct"] == 0 and r["bare_mm"] == 0
    samples = M.draw_samples(play, synthetic, 3)
    div = M.diversity(synthetic, samples, M.type_regions(synthetic, body), poses=["a-pose", "arms up"])
    assert all(r["diversity"] == pytest.approx(1.0) and r["drape_mm"] == pytest.approx(3 * 4 / 3) for r in div)


def test_5_mm_everywhere_paints_all_bare_skin_and_zeros_are_all_holes(body, synthetic):
    five = M.type_control(Constant(0.005), synthetic, body, n_samples=2)
    assert all(r["painted_pct"] == 100 and r["holes_pct"] == 0 and r["bare_mm"] == pytest.approx(5.0) for r in five)
    zero = M.type_control(Constant(0.0), synthetic, body, n_samples=2)
    assert all(r["painted_pct"] == 0 and r["holes_pct"] == 100 and r["bare_mm"] == 0 for r in zero)
    s = M.summarize(five)
    assert s["painted_pct"] == 100 and s["drape_painted_pct"] == 0 and math.isnan(s["offregion_mm"])


def test_the_length_rule_reads_the_synthetic_types(body, synthetic):
    read = M.length_rule(synthetic["disp"][:, 0], body)
    assert [CLOTHING_TYPES[i] for i in read] == synthetic["types"]
    with pytest.raises(ValueError, match="shape"):
        M.length_rule(np.zeros((2, 100, 3)), body)


def test_type_switch_at_chance_when_the_label_is_ignored_and_full_when_honoured(body, synthetic):
    judge_like = {"oracle": lambda d: M.length_rule(d, body)}   # any reader: (M, N, 3) → type indices
    blind = M.type_switch(M.PlaybackGenerator.from_targets(synthetic), synthetic, body, n_codes=3, readers=judge_like)
    assert {r["reader"] for r in blind} == {"rule", "oracle"}
    assert all(r["model_pct"] == pytest.approx(25.0) and r["drape_pct"] == 100 for r in blind)
    assert {r["source"] for r in blind} == set(CLOTHING_TYPES) | {"prior", "all"}
    honest = M.type_switch(M.PlaybackGenerator.from_targets(synthetic, honour_label=True), synthetic, body, n_codes=3)
    assert all(r["model_pct"] == 100 for r in honest)
    assert M.summarize(switch=honest)["type_switch_pct"] == 100


def test_identical_samples_have_no_diversity(body, synthetic):
    same = M.PlaybackGenerator.from_targets(synthetic, same_code=True)
    div = M.diversity(synthetic, M.draw_samples(same, synthetic, 3), M.type_regions(synthetic, body), poses=["a-pose"])
    assert all(r["diversity"] == 0 and r["drape_mm"] > 0 for r in div)
    with pytest.raises(ValueError, match="no pose"):
        M.diversity(synthetic, M.draw_samples(same, synthetic, 3), M.type_regions(synthetic, body), poses=["lunge"])
    with pytest.raises(ValueError, match="fresh outfits"):
        M.diversity(synthetic, M.draw_samples(same, synthetic, 5), M.type_regions(synthetic, body), poses=["a-pose"])


def _ramps(body):
    """Two outfits along one ramp: the drape moves only the upper arms (5 mm), nothing else."""
    N = body.num_vertices
    arm = _part(body, "upper_arm")
    D = np.zeros((2, 2, N, 3))
    D[:, :, _part(body, "torso"), 0] = np.array([0.01, 0.02])[:, None, None]
    D[:, 1, arm, 1] = 0.005
    pose = np.stack([POSES["a-pose"], POSES["arms up"]])
    return {"types": ["shortlong", "longlong"], "hem": np.zeros((2, N), bool), "betas": np.zeros((2, 10)),
            "arms up": {"pose": pose, "disp": D, "covered": np.ones((2, 2, N), bool)}}


class Blind:
    """Encodes an outfit as its start field and decodes it unchanged at every pose, plus ``shift``
    metres along x everywhere at the ramp's end pose."""
    nz = None

    def __init__(self, ramps, shift=0.0):
        self.D, self.end, self.shift = ramps["arms up"]["disp"], ramps["arms up"]["pose"][1], shift

    def encode(self, disp, pose, clothing):
        return np.asarray([[int(np.argmin(((self.D[:, 0] - d) ** 2).sum((1, 2))))] for d in disp], np.float64)

    def decode(self, z, pose, clothing):
        out = self.D[z[:, 0].astype(int), 0].copy()
        out[np.abs(pose - self.end).max(1) < 1e-9, :, 0] += self.shift
        return out


def test_locality_of_the_drape_of_a_blind_field_and_of_one_moving_everywhere(body):
    ramps = _ramps(body)
    own = M.locality(M.PlaybackGenerator.from_ramps(ramps), ramps, body)
    assert [r["clothing"] for r in own] == ["shortlong", "longlong", "all"]
    scored = M.clothed_region_mask(body)
    arm = _part(body, "upper_arm")
    for r in own:
        assert r["offregion_mm"] == r["drape_offregion_mm"] == 0
        assert r["moving_mm"] == pytest.approx(5.0) and r["drape_moving_mm"] == pytest.approx(5.0)
        assert r["still_pct"] == pytest.approx(100 * (scored & ~arm).sum() / scored.sum())
    blind = M.locality(Blind(ramps), ramps, body)
    assert all(r["offregion_mm"] == 0 and r["moving_mm"] == 0 for r in blind)
    moved = M.locality(Blind(ramps, shift=0.003), ramps, body)
    assert all(r["offregion_mm"] == pytest.approx(3.0) for r in moved)
    assert M.summarize(local=moved)["offregion_mm"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="still_mm"):
        M.locality(Blind(ramps), ramps, body, still_mm=0)


def test_the_sampler_decision_follows_the_rule():
    s = lambda p, h, t, d: {"painted_pct": p, "holes_pct": h, "type_switch_pct": t, "diversity": d}  # noqa: E731
    out = M.decide_sampler({("gmm", 1.0): s(30, 3, 60, 0.8), ("prior", 1.0): s(50, 3, 55, 0.9),
                            ("gmm", 0.5): s(5, 1, 95, 0.2)})          # the best error, but samples alike: not eligible
    assert out["choice"] == ("gmm", 1.0) and out["eligible"] == [("gmm", 1.0), ("prior", 1.0)]
    assert out["error_pct"][("gmm", 1.0)] == pytest.approx((30 + 3 + 40) / 3)
    with pytest.raises(ValueError, match="diversity"):
        M.decide_sampler({("gmm", 0.5): s(5, 1, 95, 0.2)})
    with pytest.raises(ValueError, match="at least one"):
        M.decide_sampler({})


def test_bad_input_gets_clear_errors(body, synthetic):
    with pytest.raises(ValueError, match="unknown clothing type"):
        M.fresh_targets(body, types=["skirt"], n_per_type=1)
    with pytest.raises(ValueError, match="n_per_type"):
        M.fresh_targets(body, n_per_type=0)
    with pytest.raises(ValueError, match="poses"):
        M.fresh_targets(body, n_per_type=1, poses=np.zeros((2, 69)))
    bad = dict(synthetic, disp=synthetic["disp"][:, :1])
    with pytest.raises(ValueError, match="shape"):
        M.type_control(Constant(0.0), bad, body)
    with pytest.raises(ValueError, match="fresh_targets"):
        M.type_regions({"types": []}, body)
    with pytest.raises(ValueError, match="n_samples"):
        M.draw_samples(Constant(0.0), synthetic, 0)
    with pytest.raises(ValueError, match="unknown clothing type"):
        M.PlaybackGenerator.from_targets(synthetic).codes("skirt", 2, 0)
    with pytest.raises(ValueError, match="disp must be"):
        M.PlaybackGenerator(np.zeros((2, 1, 2, 5, 3)), np.zeros((1, 3, 72)), ["shortlong", "longlong"])


def test_fresh_garments_draped_cold_and_read_by_the_rule(body):
    t = M.fresh_targets(body, types=("shortshort", "longlong"), n_per_type=1, poses={"a-pose": POSES["a-pose"]}, seed=0)
    assert t["disp"].shape == (2, 1, body.num_vertices, 3) and t["covered"].shape == (2, 1, body.num_vertices)
    assert t["types"] == ["shortshort", "longlong"] and t["pose_names"] == ["a-pose"]
    assert [CLOTHING_TYPES[i] for i in M.length_rule(t["disp"][:, 0], body)] == t["types"]
    reg = M.type_regions(t, body)
    assert reg["shortshort"]["bare"].sum() > reg["longlong"]["bare"].sum()


@pytest.fixture(scope="module")
def shipped():
    if not PRETRAINED_PATH.exists():
        pytest.skip("no shipped generator")
    from cape_lite import load_pretrained
    return load_pretrained()


def test_the_model_behind_the_interface(body, shipped):
    model, info = shipped
    gen = M.ModelGenerator(model, body)
    assert (gen.sampler, gen.temperature) == (DEFAULT_SAMPLER["sampler"], DEFAULT_SAMPLER["temperature"])
    z = gen.codes("shortshort", 2, seed=4)
    torch.testing.assert_close(z, gen.codes("shortshort", 2, seed=4))
    d = gen.decode(z, np.stack([POSES["a-pose"]] * 2), ["shortshort"] * 2)
    assert d.shape == (2, body.num_vertices, 3) and np.abs(d).max() > 1e-3
    assert gen.encode(d, np.stack([POSES["a-pose"]] * 2), ["shortshort"] * 2).shape == (2, model.config.nz)
    with pytest.raises(ValueError, match="sampler"):
        M.ModelGenerator(model, body, sampler="uniform")
    with pytest.raises(ValueError, match="temperature"):
        M.ModelGenerator(model, body, temperature=-1.0)
    with pytest.raises(ValueError, match="shape"):
        gen.decode(z[:, :3], np.stack([POSES["a-pose"]] * 2), ["shortshort"] * 2)


def test_dress_draws_from_the_decided_sampler(body, shipped):
    model, info = shipped
    a = dress(body, torch.zeros(10), POSES["a-pose"], "longshort", generator=torch.Generator().manual_seed(3), n=2)
    b = dress(body, torch.zeros(10), POSES["a-pose"], "longshort", generator=torch.Generator().manual_seed(3), n=2,
              sampler=DEFAULT_SAMPLER["sampler"], temperature=DEFAULT_SAMPLER["temperature"])
    torch.testing.assert_close(a.z, b.z)


def test_generator_columns_in_table2(tmp_path):
    from cape_lite.train import table2
    shipped = PRETRAINED_PATH.parent / "table2-course-summary.csv"
    before = table2.load_table2(shipped)
    assert {(r["name"], r["split"]) for r in before} >= {("CAPE", "test"), ("PCA", "test")}
    assert table2.DRAPE_ROW not in {r["name"] for r in before}        # the reference row only when asked for
    ref = [r for r in table2.load_table2(shipped, references=True) if r["name"] == table2.DRAPE_ROW]
    assert len(ref) == 1 and all(np.isfinite(ref[0][k]) for k in table2.GENERATOR_FIELDS)
    cape = [r for r in before if r["name"] == "CAPE"]
    assert all(np.isfinite(r[k]) for r in cape for k in table2.GENERATOR_FIELDS)
    assert all(math.isnan(r["painted_pct"]) for r in before if r["name"] == "CoMA-1")   # no checkpoint measured
    path = tmp_path / "summary.csv"
    shutil.copy(shipped, path)
    summary = {"painted_pct": 12.0, "holes_pct": 3.0, "bare_mm": 1.5, "offregion_mm": 2.0, "type_switch_pct": 50.0,
               "diversity": 0.7, "drape_painted_pct": 1.0, "drape_holes_pct": 0.1, "drape_bare_mm": 0.1,
               "drape_offregion_mm": 0.02, "drape_type_switch_pct": 100.0, "drape_diversity": 1.0}
    table2.add_generator_measures(path, {"PCA": summary}, drape=summary)
    rows = table2.load_table2(path, references=True)
    pca = [r for r in rows if r["name"] == "PCA"]
    assert len(pca) == 3 and all(r["painted_pct"] == 12.0 and r["diversity"] == 0.7 for r in pca)
    drape = [r for r in rows if r["name"] == table2.DRAPE_ROW]
    assert len(drape) == 1 and drape[0]["split"] == table2.GENERATOR_SPLIT and drape[0]["type_switch_pct"] == 100.0
    assert math.isnan(drape[0]["mean"])
    assert len(table2.load_table2(path)) == len(before)
    with pytest.raises(ValueError, match="no rows named"):
        table2.add_generator_measures(path, {"CAPE 2": summary})


# --------------------------------------------------------------------------------------
# per-sample and per-vertex views, the cache, the figures
# --------------------------------------------------------------------------------------

def test_per_sample_control_and_the_control_of_any_fields(body, synthetic):
    reg = M.type_regions(synthetic, body)
    samples = {"shortshort": np.zeros((2, 2, body.num_vertices, 3)), "longlong": np.zeros((2, 2, body.num_vertices, 3))}
    samples["shortshort"][1, :, :, 2] = 0.005                         # the second sample: 5 mm everywhere
    per = M.control_per_sample(samples, reg)
    assert per["shortshort"]["painted_pct"].shape == (2, 2)
    np.testing.assert_allclose(per["shortshort"]["painted_pct"], [[0, 0], [100, 100]])
    np.testing.assert_allclose(per["shortshort"]["holes_pct"], [[100, 100], [0, 0]])
    np.testing.assert_allclose(per["longlong"]["bare_mm"], 0)
    both = M.control_numbers(samples["shortshort"][:, 0], reg["shortshort"])
    assert both == {"painted_pct": 50.0, "holes_pct": 50.0, "bare_mm": pytest.approx(2.5)}


def test_locality_fields_per_outfit_and_vertex(body):
    ramps = _ramps(body)
    f = M.locality_fields(Blind(ramps, shift=0.003), ramps, body, "arms up")
    assert f["model_mm"].shape == f["drape_mm"].shape == (2, body.num_vertices) and f["types"] == ramps["types"]
    np.testing.assert_allclose(f["offregion_mm"], 3.0)                # the blind field moves still cloth by 3 mm
    np.testing.assert_allclose(f["drape_offregion_mm"], 0.0)
    arm = _part(body, "upper_arm")
    np.testing.assert_allclose(f["drape_mm"][:, arm], 5.0)
    row = next(r for r in M.locality(Blind(ramps, shift=0.003), ramps, body) if r["clothing"] == "all")
    assert row["offregion_mm"] == pytest.approx(f["offregion_mm"].mean())
    with pytest.raises(ValueError, match="no ramp"):
        M.locality_fields(Blind(ramps), ramps, body, "squat")


def test_type_switch_hits_agree_with_its_rows(body, synthetic):
    rows, hits = M.type_switch(M.PlaybackGenerator.from_targets(synthetic), synthetic, body, n_codes=3, return_hits=True)
    h = hits["arms up", "rule"]
    assert len(h["hit"]) == len(h["code"]) == 5 * 3 * 4 and len(np.unique(h["code"])) == 15
    row = next(r for r in rows if (r["pose"], r["reader"], r["source"]) == ("arms up", "rule", "all"))
    assert 100 * h["hit"].mean() == pytest.approx(row["model_pct"])
    assert rows == M.type_switch(M.PlaybackGenerator.from_targets(synthetic), synthetic, body, n_codes=3)


def test_cached_targets_read_back_and_regions_from_them(body, synthetic, tmp_path, monkeypatch):
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    ramps = _ramps(body)
    path = M._targets_cache_path(body, 3, 1, 7, None, None)
    assert path.name == f"targets-{body.name}-s7-n3-o1.npz"          # the name scripts/generator_measures.py writes
    assert M._targets_cache_path(body, 3, 1, 7, ("a-pose",), ("arms up",)) != path
    M._save_targets(path, synthetic, ramps)
    t, r = M.cached_targets(body, n_per_type=3, outfits_per_type=1, seed=7)   # read back: nothing draped
    assert t["types"] == synthetic["types"] and t["pose_names"] == synthetic["pose_names"] and t["seed"] == 0
    np.testing.assert_array_equal(t["disp"], synthetic["disp"])
    np.testing.assert_array_equal(r["arms up"]["disp"], ramps["arms up"]["disp"])
    assert r["types"] == ramps["types"]
    reg = M.cached_regions(body, n_per_type=3, seed=7)
    want = M.type_regions(synthetic, body)
    assert all((reg[k]["bare"] == want[k]["bare"]).all() and (reg[k]["covered"] == want[k]["covered"]).all() for k in want)
    with pytest.raises(ValueError, match="unknown pose"):
        M.cached_targets(body, poses=("lunge",))
    with pytest.raises(ValueError, match="unknown ramp"):
        M.cached_targets(body, ramps=("cartwheel",))


def test_the_type_control_figure_has_model_and_drape_grids(body, synthetic):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = M.type_control(Constant(0.005), synthetic, body, n_samples=2)
    fig = M.plot_type_control(rows)
    grids = [ax for ax in fig.axes if ax.images and ax.get_title()]
    assert [ax.get_title() for ax in grids] == ["painted % — model", "painted % — drape", "holes % — model",
                                                "holes % — drape"]
    assert all(ax.images[0].get_array().shape == (len(CLOTHING_TYPES), 2) for ax in grids)
    assert np.asarray(grids[0].images[0].get_array())[0, 0] == 100 and np.asarray(grids[1].images[0].get_array())[0, 0] == 0
    assert len(fig.axes) == 6                                          # four grids, a colour bar per measure
    plt.close(fig)
    with pytest.raises(ValueError, match="rows"):
        M.plot_type_control([{"clothing": "shortlong", "pose": "a-pose"}])


def test_the_switch_and_diversity_figures(body, synthetic):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = M.type_switch(M.PlaybackGenerator.from_targets(synthetic), synthetic, body, n_codes=2)
    fig = M.plot_type_switch(rows, reader="rule")
    assert len(fig.axes) == 1 and len(fig.axes[0].patches) == 2 * len(synthetic["pose_names"])
    plt.close(fig)
    play = M.PlaybackGenerator.from_targets(synthetic)
    div = M.diversity(synthetic, M.draw_samples(play, synthetic, 3), M.type_regions(synthetic, body), poses=["a-pose", "arms up"])
    fig = M.plot_diversity(div)
    assert len(fig.axes) == 1 and len(fig.axes[0].patches) == 2 * len(CLOTHING_TYPES)
    plt.close(fig)
    with pytest.raises(ValueError, match="reader"):
        M.plot_type_switch(rows, reader="judge")


def test_the_locality_map_has_three_panels(body):
    ramps = _ramps(body)
    pic = M.plot_locality(M.locality_fields(Blind(ramps, shift=0.003), ramps, body), body, window_size=(360, 160))
    assert pic.size == (2 * 360 // 3 + 360 // 3, 160)
    img = np.asarray(pic.pil.convert("L"))
    thirds = [img[:, k * 120:(k + 1) * 120] for k in range(3)]
    assert all(t.std() > 5 for t in thirds)                             # three drawn panels, none blank
    with pytest.raises(ValueError, match="locality_fields"):
        M.plot_locality({"model_mm": 0}, body)
