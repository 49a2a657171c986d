"""Chapter 07: plans, the SQLite store, the statistics, the judge and the CLI."""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading

import numpy as np
import pytest

from _study_fixtures import small_study
from cape_lite.study import (
    AnswerError, PlanError, SCHEMA_VERSION, Store, StoreError, bootstrap_ci, exclude_by_catch, fooling_rate,
    make_plan, mixed_model, raters_needed, rates_by, side_bias, summary, two_afc)
from cape_lite.study.plan import Item

TOKS = [f"rater-token-{i:03d}" for i in range(20)]


def _items(n):
    its = []
    for i in range(n):
        its += [Item(f"r{i}", "real", "shortlong", f"{i:024x}.png"), Item(f"f{i}", "cape", "shortlong", f"{i + 100:024x}.png")]
    return its


def _pairs(n):
    return [{"real": f"r{i}", "fake": f"f{i}", "clothing": "shortlong"} for i in range(n)]


# ---------------------------------------------------------------------------- plans
def test_plan_is_seeded_balanced_and_practice_first():
    its = _items(12)
    kw = dict(raters_per_pair=3, trials_per_rater=4, practice=_pairs(12)[10:], catch=[_pairs(12)[9]])
    a = make_plan(its, _pairs(9), seed=3, tokens=TOKS[:7], **kw)
    b = make_plan(its, _pairs(9), seed=3, tokens=TOKS[7:14], **kw)
    c = make_plan(its, _pairs(9), seed=4, tokens=TOKS[:7], **kw)
    assert len(a.raters) == 7  # ceil(9 × 3 / 4)
    assert a.order_hash() == b.order_hash() != c.order_hash()  # tokens do not change the plan; the seed does
    seen = {}
    for order in a.raters.values():
        kinds = [a.trials[t].kind for t, _ in order]
        assert kinds[:2] == ["practice", "practice"] and "practice" not in kinds[2:]
        assert kinds.count("catch") == 1 and kinds.count("test") == 4
        for t, _ in order:
            seen[t] = seen.get(t, 0) + 1
    tests = [t for t in seen if a.trials[t].kind == "test"]
    assert len(tests) == 9 and all(seen[t] >= 3 for t in tests)
    sides = [s for o in a.raters.values() for _, s in o]
    assert 0.2 < sides.count("left") / len(sides) < 0.8


def test_plan_exact_coverage_and_json_roundtrip():
    p = make_plan(_items(10), _pairs(10), n_raters=5, raters_per_pair=2, trials_per_rater=4, seed=1, tokens=TOKS[:5])
    counts = {}
    for o in p.raters.values():
        for t, _ in o:
            counts[t] = counts.get(t, 0) + 1
    assert sorted(counts.values()) == [2] * 10  # 5 × 4 = 10 × 2: every pair exactly twice
    from cape_lite.study import StudyPlan
    q = StudyPlan.from_dict(json.loads(p.to_json()))
    assert q.to_json() == p.to_json()
    assert list(q.raters) == list(p.raters) == TOKS[:5]  # the raters' order (their index) survives


def test_plan_bad_input():
    with pytest.raises(PlanError, match="at least one test pair"):
        make_plan(_items(2), [])
    with pytest.raises(PlanError, match="need ≥ 4 raters"):
        make_plan(_items(4), _pairs(4), n_raters=3, raters_per_pair=4, tokens=TOKS[:3])
    with pytest.raises(PlanError, match="not in the plan's items"):
        make_plan(_items(2), [{"real": "r0", "fake": "nope", "clothing": "shortlong"}], tokens=TOKS[:10])
    with pytest.raises(PlanError, match="expected 'real'"):
        make_plan(_items(2), [{"real": "f0", "fake": "f1", "clothing": "shortlong"}], tokens=TOKS[:10])
    with pytest.raises(PlanError, match="trials_per_rater"):
        make_plan(_items(2), _pairs(2), trials_per_rater=5)
    with pytest.raises(PlanError, match="token"):
        make_plan(_items(2), _pairs(2), raters_per_pair=1, tokens=["bad token!"])
    with pytest.raises(PlanError, match="version"):
        from cape_lite.study import StudyPlan
        StudyPlan.from_dict({"format": "x"})


def test_default_tokens_are_random_and_distinct():
    p = make_plan(_items(3), _pairs(3), raters_per_pair=4, seed=0)
    q = make_plan(_items(3), _pairs(3), raters_per_pair=4, seed=0)
    assert len(set(p.raters)) == 4 and not set(p.raters) & set(q.raters)


# ---------------------------------------------------------------------------- store
def test_store_schema_wal_foreign_keys(tmp_path):
    s = small_study(tmp_path, tokens=TOKS[:6])
    c = sqlite3.connect(tmp_path / "study.sqlite", isolation_level=None)
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    c.execute("PRAGMA foreign_keys=ON")
    with pytest.raises(sqlite3.IntegrityError):  # an answer to no assignment
        c.execute("INSERT INTO answers(token, trial_id, position, chosen_side, real_side, chose_real, answered_at) "
                  "VALUES ('nobody', 't000', 0, 'left', 'left', 1, 'now')")
    tok = s.tokens()[0]
    tid = s.next_trial(tok)["trial_id"]
    s.record(tok, tid, "left")
    with pytest.raises(sqlite3.IntegrityError):  # UNIQUE(token, trial_id) in the schema itself
        c.execute("INSERT INTO answers(token, trial_id, position, chosen_side, real_side, chose_real, answered_at) "
                  "VALUES (?, ?, 0, 'left', 'left', 1, 'now')", (tok, tid))
    c.close()


def test_store_records_once_resumes_and_refuses(tmp_path):
    s = small_study(tmp_path, tokens=TOKS[:6])
    tok, other = s.tokens()[:2]
    order = s.plan().raters[tok]
    n = s.next_trial(tok)
    assert n["position"] == 0 and n["n_done"] == 0 and n["trial_id"] == order[0][0]
    r1 = s.record(tok, order[0][0], "left", response_ms=1234.5, blur_count=1, events=[{"type": "blur", "t": 3}])
    r2 = s.record(tok, order[0][0], "left")
    assert not r1["duplicate"] and r2["duplicate"] and s.count() == 1
    assert r1["chose_real"] == (order[0][1] == "left")
    with pytest.raises(AnswerError, match="cannot be changed") as e:
        s.record(tok, order[0][0], "right")
    assert e.value.status == 409
    s.record(tok, order[2][0], "right")  # out of order is allowed; resume picks the first gap
    assert s.next_trial(tok)["trial_id"] == order[1][0]
    mine = {t for t, _ in order}
    foreign = next(t for t, _ in s.plan().raters[other] if t not in mine) if any(
        t not in mine for t, _ in s.plan().raters[other]) else "t999"
    for bad, status in [((tok, foreign, "left"), 404), (("no-such-token", order[1][0], "left"), 403),
                        ((tok, order[1][0], "up"), 400), ((tok, order[1][0], "left", -5), 400),
                        ((tok, order[1][0], "left", float("nan")), 400)]:
        with pytest.raises(AnswerError) as e:
            s.record(*bad)
        assert e.value.status == status
    with pytest.raises(AnswerError, match="events"):
        s.record(tok, order[1][0], "left", events=[{"x": "y" * 9000}])
    assert s.count() == 2
    a = s.answers(tok)
    assert [r["position"] for r in a] == [0, 2] and a[0]["response_ms"] == 1234.5 and a[0]["blur_count"] == 1
    assert s.answers(other) == []
    for _ in range(len(order)):
        n = s.next_trial(tok)
        if n["done"]:
            break
        s.record(tok, n["trial_id"], "left")
    assert s.next_trial(tok) == {"done": True, "n_total": len(order), "n_done": len(order)}
    assert s.next_trial("unknown-token") is None


def test_store_concurrent_writers_lose_nothing(tmp_path):
    s = small_study(tmp_path, n_pairs=12, raters_per_pair=8, tokens=TOKS[:8])
    errors = []

    def rater(tok):
        try:
            for tid, _ in s.plan().raters[tok]:
                s.record(tok, tid, "left")
                s.record(tok, tid, "left")  # a retry
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)
    th = [threading.Thread(target=rater, args=(t,)) for t in s.tokens()]
    [t.start() for t in th]
    [t.join() for t in th]
    assert not errors
    assert s.count() == s.plan().n_answers() == 8 * 14


def test_store_refuses_foreign_and_newer_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no study database"):
        Store(tmp_path / "none.sqlite")
    c = sqlite3.connect(tmp_path / "other.sqlite")
    c.execute("CREATE TABLE x (a)")
    c.close()
    with pytest.raises(StoreError, match="not a cape_lite study"):
        Store(tmp_path / "other.sqlite")
    small_study(tmp_path / "s", tokens=TOKS[:6])
    c = sqlite3.connect(tmp_path / "s" / "study.sqlite")
    c.execute("PRAGMA user_version = 99")
    c.close()
    with pytest.raises(StoreError, match="schema version 99"):
        Store(tmp_path / "s" / "study.sqlite")
    with pytest.raises(FileExistsError):
        small_study(tmp_path / "s", tokens=TOKS[:6])


def test_export_csv_has_every_answer_and_no_tokens(tmp_path):
    s = small_study(tmp_path, tokens=TOKS[:6])
    for tok in s.tokens()[:2]:
        for tid, _ in s.plan().raters[tok]:
            s.record(tok, tid, "right")
    text = s.export_csv(tmp_path / "a.csv")
    lines = text.strip().split("\n")
    assert len(lines) == 1 + s.count() and "token" not in lines[0].split(",")
    assert not any(t in text for t in TOKS)
    assert (tmp_path / "a.csv").read_text() == text
    assert TOKS[0] in s.export_csv(with_tokens=True)


# ---------------------------------------------------------------------------- statistics
def _sim(n_raters=20, n_trials=30, p=0.35, rater_sd=0.0, n_catch=2, bad=(), seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for r in range(n_raters):
        pr = np.clip(p + rater_sd * rng.standard_normal(), 0.01, 0.99)
        for t in range(n_trials):
            side = "left" if rng.random() < 0.5 else "right"
            fooled = int(rng.random() < pr)
            rows.append(dict(rater_index=r, trial_id=f"t{t}", kind="test", study_case="varied_pose",
                             clothing=["shortlong", "longlong"][t % 2], fake_item=f"f{t}", real_side=side,
                             chosen_side=side if not fooled else ("right" if side == "left" else "left"), fooled=fooled))
        for t in range(n_catch):
            rows.append(dict(rater_index=r, trial_id=f"c{t}", kind="catch", study_case="catch", clothing="shortlong",
                             fake_item=f"c{t}", real_side="left", chosen_side="right" if r in bad else "left",
                             fooled=int(r in bad)))
    import pandas as pd
    return pd.DataFrame(rows)


def test_fooling_rate_is_mean_and_std_over_raters():
    df = _sim(n_raters=3, n_trials=4, n_catch=0)
    per = df.groupby("rater_index")["fooled"].mean()
    fr = fooling_rate(df)
    assert fr["mean"] == pytest.approx(per.mean()) and fr["std"] == pytest.approx(per.std(ddof=1))
    assert fr["n_raters"] == 3 and fr["n_answers"] == 12
    with pytest.raises(ValueError, match="columns"):
        fooling_rate([{"x": 1}])


def test_exclusion_by_catch_trials():
    df = _sim(bad=(2, 5))
    kept, bad = exclude_by_catch(df)
    assert bad == [2, 5] and set(kept["rater_index"]) == set(range(20)) - {2, 5}


def test_bootstrap_covers_the_truth_and_shrinks_with_data():
    small = bootstrap_ci(_sim(n_raters=8, n_trials=10, p=0.35, seed=1), n_boot=300)
    big = bootstrap_ci(_sim(n_raters=40, n_trials=40, p=0.35, seed=2), n_boot=300)
    assert big["lo"] < 0.35 < big["hi"] and small["lo"] <= small["rate"] <= small["hi"]
    assert big["hi"] - big["lo"] < small["hi"] - small["lo"]


def test_mixed_model_recovers_rate_and_tests_against_half():
    m = mixed_model(_sim(n_raters=30, n_trials=30, p=0.3, rater_sd=0.1, seed=3))
    assert 0.24 < m["rate"] < 0.36 and m["lo"] < m["rate"] < m["hi"] and m["p"] < 1e-3 and m["z"] < 0
    m0 = mixed_model(_sim(n_raters=30, n_trials=120, p=0.5, seed=4))  # 150 levels: int8 category codes must not overflow
    assert m0["p"] > 0.01 and m0["lo"] < 0.5 < m0["hi"]


def test_rates_by_side_bias_and_summary():
    df = _sim(seed=5)
    bc = rates_by(df, "clothing")
    assert list(bc["clothing"]) == ["longlong", "shortlong"] and (bc["n"] == 300).all()
    assert ((bc["lo"] <= bc["rate"]) & (bc["rate"] <= bc["hi"])).all()
    sb = side_bias(df)
    assert 0.4 < sb["chose_left"] < 0.6
    s = summary(df, n_boot=100, mixed=False)
    assert s["excluded_raters"] == [] and s["paper"]["n_raters"] == 20


def test_raters_needed():
    n = raters_needed(0.35, 0.5, trials_per_rater=40, between_sd=0.157)
    assert 8 <= n <= 15
    assert raters_needed(0.45, 0.5) > n > raters_needed(0.2, 0.5)


def test_two_afc_counts_ties_half():
    assert list(two_afc([1.0, 0.0, 2.0], [0.0, 1.0, 2.0])) == [0.0, 1.0, 0.5]


# ---------------------------------------------------------------------------- judge + simulation
def test_judge_tells_noise_from_real_and_not_real_from_real():
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.nn.model import clothed_region_mask
    from cape_lite.study import DisplacementJudge, catch_field
    from cape_lite.data.synthcape import load_sample
    d = load_sample()
    body = load_body_cached("openbody-2k")
    mask = clothed_region_mask(body) > 0
    disp = np.asarray(d.disp, dtype=np.float64)
    tr, te = np.arange(0, 48, 2), np.arange(1, 48, 2)
    j = DisplacementJudge(body.faces, mask, n_components=8).fit(disp[tr], catch_field(disp[tr], 0.005, seed=1))
    fooled = two_afc(j.score(disp[te]), j.score(catch_field(disp[te], 0.005, seed=2)))
    assert fooled.mean() < 0.1
    with pytest.raises(ValueError, match="shape"):
        j.score(disp[:, :10])


def test_simulated_raters_through_the_store(tmp_path):
    from cape_lite.study import simulate_answers
    s = small_study(tmp_path, n_pairs=10, raters_per_pair=12, tokens=TOKS[:12])
    n = simulate_answers(s, lambda t: 8.0 if t.kind == "catch" else 2.0, n_inattentive=2, seed=0)
    assert n == s.count() == s.plan().n_answers()
    res = summary(s.answers(), n_boot=100, mixed=False)
    assert res["paper"]["mean"] < 0.5  # skilled raters are fooled less than half the time
    assert all(a["client"] == "sim" for a in s.answers())
    # the first two raters (by rater index) answered at random, the others see the margin
    df = __import__("pandas").DataFrame(s.answers())
    per = df[df.kind == "test"].groupby("rater_index")["fooled"].mean()
    assert abs(per[[0, 1]].mean() - 0.5) < 0.3 and per[list(range(2, 12))].mean() < 0.35


def test_judge_models_auto_uses_finished_table2_runs_else_short_ones(tmp_path, monkeypatch):
    """steps='auto': with no finished Table 2 runs in the cache the profile's short runs are
    trained; once Table 2's seed-0 runs are finished, they are used."""
    from cape_lite.data.splits import split
    from cape_lite.study import judge_models
    from cape_lite.study.judge import _finished_table2_runs
    from cape_lite.data.synthcape import load_sample
    from cape_lite.train.table2 import run_table2
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    d = load_sample()
    sp = split(d)
    names = ["CoMA-1", "CAPE w/o discriminator"]
    assert not _finished_table2_runs("ci", names, d)
    nets = judge_models("ci", d, sp, steps="auto")
    assert nets.pop("steps") == 6 and set(nets) == set(names)        # ci's StudyConfig.judge_steps
    assert (tmp_path / "study-judge" / "ci-steps6").is_dir()
    # Table 2's own runs, finished (ci's whole schedule is a few steps): now 'auto' means them
    run_table2("ci", data=d, splits=sp, methods=names, progress=False, references=False)
    assert _finished_table2_runs("ci", names, d)
    assert judge_models("ci", d, sp, steps="auto")["steps"] is None


# ---------------------------------------------------------------------------- make + CLI
@pytest.mark.slow
def test_make_study_ci_and_cli(tmp_path):
    env = dict(os.environ, CAPE_LITE_PROFILE="ci", OMP_NUM_THREADS="1", VTK_DEFAULT_OPENGL_WINDOW="vtkOSOpenGLRenderWindow")
    study = tmp_path / "st"
    run = lambda *a: subprocess.run([sys.executable, "-m", "cape_lite", "study", *a, "--study", str(study)], env=env,
                                    capture_output=True, text=True, timeout=300)
    r = run("make")
    assert r.returncode == 0, r.stderr
    s = Store(study / "study.sqlite")
    plan = s.plan()
    assert {t.case for t in plan.trials.values()} == {"varied_pose", "a_pose", "practice", "catch"}
    files = {i.file for i in plan.items.values()}
    assert files == set(os.listdir(study / "renders"))
    assert all(s.tokens()[i][:6] in r.stdout for i in range(len(s.tokens())))
    assert (study / "admin_key.txt").stat().st_mode & 0o077 == 0
    r2 = run("make")
    assert r2.returncode == 2 and "exists" in r2.stderr
    from cape_lite.study import simulate_answers
    simulate_answers(s, lambda t: 5.0 if t.kind == "catch" else 0.3, seed=1)
    r = run("analyse", "--bootstrap", "100", "--json", str(tmp_path / "res.json"))
    assert r.returncode == 0, r.stderr
    assert "fooling rate (mean ± std over raters, as the paper)" in r.stdout and (tmp_path / "res.json").exists()
    r = run("export", "--out", str(tmp_path / "a.csv"))
    assert r.returncode == 0 and (tmp_path / "a.csv").read_text().count("\n") == 1 + s.count()
    r = subprocess.run([sys.executable, "-m", "cape_lite", "study", "export", "--study", str(tmp_path / "none")], env=env,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no study database" in r.stderr


def test_study_render_is_cached_and_identical_for_identical_input(tmp_path):
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.study import RenderSettings, render_study_image, study_camera
    body = load_body_cached("openbody-2k")
    v = body.template.numpy() if hasattr(body, "template") else body(np.zeros((1, 10)), np.zeros((1, 72))).vertices[0].numpy()
    st = RenderSettings(size=(60, 90))
    cam = study_camera(v, st)
    a = render_study_image(v, body.faces, cam, tmp_path, st)
    mtime = (tmp_path / a).stat().st_mtime_ns
    assert render_study_image(v, body.faces, cam, tmp_path, st) == a and (tmp_path / a).stat().st_mtime_ns == mtime
    b = render_study_image(v + 0.01, body.faces, cam, tmp_path, st)
    assert a != b
    from PIL import Image
    im = np.asarray(Image.open(tmp_path / a).convert("RGB"))
    assert im.shape == (90, 60, 3) and (im < 250).any() and (im[0, 0] == 255).all()


def test_study_pairs_share_one_garment_colouring(tmp_path):
    # colours from where either field is cloth: the same on both images, so only geometry differs
    from PIL import Image
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.study import RenderSettings, pair_colours, render_study_image, study_camera
    from cape_lite.viz import TOP_RGB
    body = load_body_cached("openbody-2k")
    v = body(np.zeros((1, 10)), np.zeros((1, 72))).vertices[0].numpy()
    labels = np.asarray(body.part_labels)
    from cape_lite.body.smpl import PART_NAMES
    torso = labels == PART_NAMES.index("torso")
    real, fake = np.zeros((len(v), 3)), np.zeros((len(v), 3))
    real[torso, 2], fake[torso & (v[:, 1] > np.median(v[torso, 1])), 2] = 0.01, 0.01   # the fake covers less
    rgb = pair_colours(body, real, fake)
    assert (rgb == pair_colours(body, fake, real)).all(), "the colouring does not depend on which image is real"
    assert (rgb[torso] == TOP_RGB).all() and not (rgb[~torso] == TOP_RGB).all(axis=1).any()
    st = RenderSettings(size=(60, 90))
    cam = study_camera(v, st)
    coloured = np.asarray(Image.open(tmp_path / render_study_image(v, body.faces, cam, tmp_path, st, rgb)).convert("RGB"), float)
    grey = np.asarray(Image.open(tmp_path / render_study_image(v, body.faces, cam, tmp_path, RenderSettings(size=(60, 90), garment_colours=False), rgb)).convert("RGB"), float)
    blue = (coloured[..., 2] - coloured[..., 0]) > 30
    assert blue.sum() > 50, "the shirt is blue in the picture"
    assert not ((grey[..., 2] - grey[..., 0]) > 30).any(), "garment_colours=False renders grey clay"
    with pytest.raises(ValueError, match="per-vertex colours"):
        render_study_image(v, body.faces, cam, tmp_path, st, rgb[:10])
    with pytest.raises(ValueError, match="one shape"):
        pair_colours(body, real, fake[:10])


def test_judge_table_catches_noise_and_not_real_data():
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.nn.model import clothed_region_mask
    from cape_lite.study import catch_field, judge_table, sample_generator
    from cape_lite.data.synthcape import load_sample
    d = load_sample()
    body = load_body_cached("openbody-2k")
    disp = np.asarray(d.disp, dtype=np.float64)
    tr, te = np.arange(0, 48, 2), np.arange(1, 48, 2)
    rng = np.random.default_rng(0)

    def noisy(pose, clothing, g):  # real training frames with 1 cm noise: obviously fake
        return catch_field(disp[rng.choice(tr, len(clothing))], 0.01, seed=int(rng.integers(1 << 30)))

    def real_again(pose, clothing, g):  # other real frames: a judge can only guess
        return disp[rng.choice(np.arange(48), len(clothing))]
    rows = judge_table(d, {"noise": noisy, "real": real_again, "PCA": sample_generator("pca", d, tr, nz=4)}, tr, te,
                       body.faces, clothed_region_mask(body) > 0, n_components=6)
    by = {r["method"]: r for r in rows}
    assert by["noise"]["fooling_rate"] < 0.1 and by["noise"]["judge_accuracy"] > 0.9
    assert by["real"]["lo"] < 0.5 < by["real"]["hi"] and by["real"]["fooling_rate"] > 0.15
    pca = by["PCA"]
    assert pca["pairs"] == len(te) and abs(pca["fooling_rate"] * len(te) - round(pca["fooling_rate"] * len(te))) < 1e-9
    assert pca["lo"] <= pca["fooling_rate"] <= pca["hi"] and pca["hi"] - pca["lo"] > 0.1   # a 24-pair CI is wide
    with pytest.raises(ValueError, match="unknown generator kind"):
        sample_generator("gan", d, tr)
    with pytest.raises(ValueError, match="needs a trained model"):
        sample_generator("cape", d, tr)


def test_pair_fields_a_pose_and_bad_case():
    from cape_lite.body.poses import named_pose
    from cape_lite.study import pair_fields
    from cape_lite.data.synthcape import load_sample
    d = load_sample()
    f = pair_fields(d, [0, 30], "a_pose", seed=0)
    assert np.allclose(f.pose, named_pose("a-pose", 2).numpy()) and f.fake.shape == f.real.shape == (2, d.disp.shape[1], 3)
    assert f.clothing[0] == "shortlong" and list(f.frame) == [0, 30]
    g = pair_fields(d, [0, 30], "a_pose", seed=0)
    assert np.array_equal(f.fake, g.fake)  # seeded
    with pytest.raises(ValueError, match="case must be"):
        pair_fields(d, [0], "t_pose")


def test_generator_data_finds_the_generators_own_training_set(tmp_path, monkeypatch):
    import shutil
    from cape_lite.study import generator_data
    from cape_lite.data.synthcape import SAMPLE_PATH, load_sample
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    (tmp_path / "synthcape").mkdir()
    shutil.copy(SAMPLE_PATH, tmp_path / "synthcape" / "synthcape-0123456789abcdef.npz")
    (tmp_path / "synthcape" / "synthcape-broken.npz").write_bytes(b"not a zip")
    sha = load_sample().meta["sha256"]
    d, note = generator_data({"dataset_sha256": sha}, "course")
    assert d.meta["sha256"] == sha and "own training data" in note and "0123456789abcdef" in note
    d, note = generator_data({"dataset_sha256": sha}, "ci")
    assert len(d) == len(load_sample()) and "ci" in note
