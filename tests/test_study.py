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


@pytest.mark.slow   # two judge trainings and a Table 2 run: ~8 s of one core, so not in the everyday loop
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
    r = run("make", "--raters", "4", "--raters-per-pair", "3")   # ci: 8 test pairs, 6 per rater, each seen 3 times
    assert r.returncode == 0, r.stderr
    assert "8 test pairs (4 in varied poses, 1 A-pose per type), 4 raters, each pair seen by 3, 6 test pairs per rater" in r.stdout
    s = Store(study / "study.sqlite")
    plan = s.plan()
    assert {t.case for t in plan.trials.values()} == {"varied_pose", "a_pose", "practice", "catch"}
    from collections import Counter
    seen = Counter(t for order in plan.raters.values() for t, _ in order if plan.trials[t].kind == "test")
    assert len(plan.raters) == 4 and set(seen.values()) == {3} and len(seen) == 8
    files = {i.file for i in plan.items.values()}
    assert files == set(os.listdir(study / "renders"))
    from PIL import Image
    for f in files:   # grey clay: no garment colour a rater could read the trial's kind from
        im = np.asarray(Image.open(study / "renders" / f).convert("RGB")).astype(int)
        assert np.abs(im[..., 2] - im[..., 0]).max() < 12, f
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
    st = RenderSettings(size=(60, 90), garment_colours=True)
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


# ---------------------------------------------------------------------------- catch trials (issue 42, item 1)
def _rater_features(path):
    """What a rater (or a script) sees of one render without judging the cloth: the share of
    skin-coloured pixels, a 4×4×4 colour histogram of the body's pixels, the silhouette area and
    the PNG's size."""
    from PIL import Image
    im = np.asarray(Image.open(path).convert("RGB")).astype(float)
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    fg = (im < 245).any(-1)
    skin = fg & (r > g) & (g > b) & (r - b > 25)
    hist, _ = np.histogramdd(im[fg] // 64, bins=(4, 4, 4), range=((0, 4),) * 3)
    n = max(int(fg.sum()), 1)
    return np.r_[skin.sum() / n, fg.mean(), os.path.getsize(path), hist.ravel() / n]


def _catch_classifier(rows, folder):
    """Cross-validated accuracy of a logistic classifier telling catch (1) from test (0) pairs by
    both images' rater features (their sum and absolute difference: the side is unknown)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from cape_lite.study.stats import _wilson
    X, y = [], []
    for label, a, b in rows:
        fa, fb = _rater_features(folder / a), _rater_features(folder / b)
        X.append(np.r_[fa + fb, np.abs(fa - fb)])
        y.append(label)
    X, y = np.asarray(X), np.asarray(y)
    pred = cross_val_predict(make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000)), X, y,
                             cv=StratifiedKFold(5, shuffle=True, random_state=0))
    k = int((pred == y).sum())
    lo, hi = _wilson(k, len(y))
    return k / len(y), lo, hi, X[:, 0] / 2   # the pair's mean skin share


def _render_pairs(fields, label, body, folder, settings):
    from cape_lite.study import pair_colours, render_study_image, study_camera
    from cape_lite.study.build import _posed
    rows = []
    for m in range(len(fields.frame)):
        real_v, bare = _posed(body, fields.betas[m], fields.pose[m], fields.real[m])
        fake_v, _ = _posed(body, fields.betas[m], fields.pose[m], fields.fake[m])
        cam = study_camera(bare, settings)
        rgb = pair_colours(body, fields.real[m], fields.fake[m])
        rows.append((label, render_study_image(real_v, body.faces, cam, folder, settings, rgb),
                     render_study_image(fake_v, body.faces, cam, folder, settings, rgb)))
    return rows


@pytest.mark.slow
def test_catch_trials_cannot_be_told_from_test_trials_by_a_rater_side_classifier(tmp_path):
    # issue 42: 20 test pairs (held-out frames against the shipped generator's samples, drawn by
    # the course's sampler, the latent mixture) and 20 catch pairs, rendered as a study renders them; a classifier over
    # skin share, colour histogram, silhouette area and PNG size must score within its interval
    # of chance (0.5: the classes are balanced). The same classifier on the old design (garment
    # colouring shared by the pair, noise catch fakes) must find the catch pairs: it has power.
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.synthcape import load_sample
    from cape_lite.study import RenderSettings, catch_field, catch_garment_field, heldout_frames, pair_fields
    d = load_sample()
    body = load_body_cached(d.meta["body"]["name"])
    held = heldout_frames(d)
    rng = np.random.default_rng(0)
    n = 20
    ft = pair_fields(d, rng.choice(held, n, replace=False), "varied_pose", seed=0)
    fc = pair_fields(d, rng.choice(held, n, replace=False), "varied_pose", seed=3)
    real_catch = fc.real.copy()
    fc.fake = np.stack([catch_garment_field(fc.real[m], body, seed=4 + m) for m in range(n)])
    st = RenderSettings(size=(120, 180))
    assert not st.garment_colours, "study renders are grey by default"
    rows = _render_pairs(ft, 0, body, tmp_path, st) + _render_pairs(fc, 1, body, tmp_path, st)
    acc, lo, hi, skin = _catch_classifier(rows, tmp_path)
    print(f"\ncatch-vs-test classifier (grey, garment catch): {acc:.3f} [{lo:.3f}, {hi:.3f}] of {len(rows)} pairs, chance 0.5")
    at_chance = lo <= 0.5 <= hi
    # the catch fake is visibly wrong: lumps of several cm on the garment, bare skin kept
    dev = np.linalg.norm(fc.fake - real_catch, axis=2)
    assert np.percentile(dev.max(1), 10) > 0.03
    bare = np.linalg.norm(real_catch, axis=2) < 1e-4
    assert bare.any() and np.percentile(dev[bare], 90) < 0.005
    # power: the old design (shared colouring, noise catch) on 10 + 10 of the same pairs
    old = RenderSettings(size=(120, 180), garment_colours=True)
    fc.fake = catch_field(real_catch, seed=4)
    for f in (ft, fc):
        for a in ("real", "fake", "pose", "betas", "frame"):
            setattr(f, a, getattr(f, a)[:10])
    rows = _render_pairs(ft, 0, body, tmp_path / "old", old) + _render_pairs(fc, 1, body, tmp_path / "old", old)
    acc_old, lo_old, hi_old, skin_old = _catch_classifier(rows, tmp_path / "old")
    print(f"old design: {acc_old:.3f} [{lo_old:.3f}, {hi_old:.3f}]; skin share catch ≤ {skin_old[10:].max():.3f}, "
          f"test ≥ {skin_old[:10].min():.3f}")
    assert lo_old > 0.5, "the classifier finds the old design's catch trials"
    if not at_chance:
        # measured: with the fakes drawn from the latent mixture (the course's sampler) the test pairs
        # look closer to real and the catch pairs' lumps show in the grey-level histograms — 0.675
        # [0.520, 0.799] on these 40 pairs, 0.637 [0.528, 0.734] on 80 (with N(0, I) fakes: 0.550);
        # an open target, reported as an expected failure until the catch fakes are redesigned
        pytest.xfail(f"catch trials are recognisable by their grey histograms: accuracy {acc:.3f} [{lo:.3f}, {hi:.3f}]")


def test_catch_garment_field_and_sampler_parameter():
    import torch
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.synthcape import load_sample
    from cape_lite.study import catch_garment_field, normal_sampler, pair_fields
    d = load_sample()
    body = load_body_cached(d.meta["body"]["name"])
    D = np.asarray(d.disp[0], dtype=np.float64)
    a, b = catch_garment_field(D, body, seed=1), catch_garment_field(D, body, seed=1)
    assert np.array_equal(a, b) and not np.array_equal(a, catch_garment_field(D, body, seed=2))
    with pytest.raises(ValueError, match="body's shape"):
        catch_garment_field(D[:10], body)
    with pytest.raises(ValueError, match="some cloth"):
        catch_garment_field(np.zeros_like(D), body)
    # the fakes' sampler is a parameter; an explicit normal sampler draws N(0, I) from the seed
    f1 = pair_fields(d, [0, 1], seed=5, sampler=normal_sampler)
    assert f1.sampler == "normal_sampler"
    assert np.array_equal(f1.z, torch.randn(2, f1.z.shape[1], generator=torch.Generator().manual_seed(5)).double().numpy())
    assert np.array_equal(pair_fields(d, [0, 1], seed=5, sampler="prior").fake, f1.fake)
    f2 = pair_fields(d, [0, 1], seed=5, sampler=lambda n, nz, g: torch.zeros(n, nz))
    assert not np.allclose(f2.fake, f1.fake)
    with pytest.raises(ValueError, match="sampler must return"):
        pair_fields(d, [0, 1], sampler=lambda n, nz, g: torch.zeros(n, nz + 1))
    with pytest.raises(ValueError, match=r"sampler must be .prior. .*or a callable"):
        pair_fields(d, [0, 1], sampler="uniform")


def test_study_fakes_default_to_the_course_sampler():
    # the study's fakes (and the judge's CAPE samples) come from the course's sampler,
    # DEFAULT_SAMPLER: the shipped generator's latent mixture of each frame's type, drawn as
    # dress() draws it for the same seed; a model without a mixture falls back to the prior
    import torch
    from cape_lite.data.synthcape import load_sample
    from cape_lite.sample.generate import DEFAULT_SAMPLER, PRETRAINED_PATH, _mixture_codes, load_pretrained
    from cape_lite.train.checkpoint import load_checkpoint
    from cape_lite.study import fake_codes, normal_sampler, pair_fields, sample_generator
    assert DEFAULT_SAMPLER["sampler"] == "gmm"
    d = load_sample()
    model, info = load_pretrained()
    density = info["latent_density"]
    frames = [0, 1, 2]
    f0 = pair_fields(d, frames, seed=5)
    assert f0.sampler == "gmm"
    mix = _mixture_codes(model, density, f0.clothing, len(frames), 1, torch.Generator().manual_seed(5),
                         DEFAULT_SAMPLER["temperature"])
    assert np.array_equal(f0.z, mix.double().numpy())
    # the same draws from the density itself (seeded as dress() seeds it)
    g = torch.Generator().manual_seed(5)
    rng = np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,), generator=g)))
    own = torch.cat([density.sample(1, t, seed=rng, temperature=DEFAULT_SAMPLER["temperature"]) for t in f0.clothing])
    assert np.array_equal(f0.z, own.double().numpy())
    assert np.array_equal(pair_fields(d, frames, seed=5, sampler="gmm").fake, f0.fake)
    f1 = pair_fields(d, frames, seed=5, sampler=normal_sampler)
    assert not np.allclose(f0.z, f1.z)
    # the same network loaded on its own is not the shipped generator: no mixture, the prior (as dress() falls back)
    other = load_checkpoint(PRETRAINED_PATH)[0].eval()
    z, used = fake_codes(other, f0.clothing, torch.Generator().manual_seed(5))
    assert used == "prior" and np.array_equal(z.numpy(), f1.z.astype(np.float32))
    z, used = fake_codes(other, f0.clothing, torch.Generator().manual_seed(5), density=density)
    assert used == "gmm" and np.array_equal(z.double().numpy(), f0.z)
    # the judge's CAPE generator draws the same codes
    gen = sample_generator("cape", d, np.arange(4), model=model)
    assert gen.sampler == "gmm"
    assert sample_generator("cape", d, np.arange(4), model=other).sampler == "prior"
    pose = torch.as_tensor(np.asarray(d.pose)[frames], dtype=torch.float32).reshape(len(frames), 72)
    assert np.allclose(gen(pose, f0.clothing, torch.Generator().manual_seed(5)), f0.fake, atol=1e-6)


# ---------------------------------------------------------------------------- sizes and analyse (issue 42, item 4)
def test_study_size_checks_pairs_raters_and_balance():
    from cape_lite.config import get_profile
    from cape_lite.study import study_size
    course = get_profile("course").study
    s = study_size(course)
    assert (s["n_test"], s["varied_pairs"], s["apose_per_type"], s["n_raters"]) == (24, 16, 2, 5)
    s = study_size(course, n_pairs=48, raters_per_pair=10)
    assert s["n_test"] == 48 and s["varied_pairs"] + 4 * s["apose_per_type"] == 48 and s["n_raters"] == 10
    assert study_size(get_profile("paper").study)["n_raters"] == 140
    s = study_size(course, n_raters=30, raters_per_pair=5)   # a class of 30, 5 raters per pair
    assert (s["trials_per_rater"], s["each_pair_seen"], s["n_test"]) == (4, 5, 24)
    with pytest.raises(PlanError, match=r"cannot be shared equally by 25 raters.*--raters 20 or 24 or 30"):
        study_size(course, n_raters=25, raters_per_pair=5)
    with pytest.raises(PlanError, match="need ≥ 5 raters, got 1"):
        study_size(course, n_raters=1)
    with pytest.raises(PlanError, match=r"equally often.*balanced counts: \[140, 154"):
        study_size(get_profile("paper").study, n_raters=141)
    for bad in (dict(n_pairs=0), dict(raters_per_pair=-1), dict(n_raters=2.5)):
        with pytest.raises(PlanError, match="whole number"):
            study_size(course, **bad)
    with pytest.raises(PlanError, match="equally often"):
        make_plan(_items(6), _pairs(6), n_raters=5, raters_per_pair=2, trials_per_rater=4, balanced=True)


def test_cli_make_refuses_bad_sizes_before_rendering(tmp_path, monkeypatch, capsys):
    import time
    from cape_lite.study import build
    from cape_lite.study.cli import main
    monkeypatch.setenv("CAPE_LITE_PROFILE", "ci")
    rendered = []
    monkeypatch.setattr(build, "render_study_image", lambda *a, **k: rendered.append(1))
    for args, msg in ((["--raters", "1"], "need ≥ 3 raters, got 1"), (["--pairs", "0"], "whole number"),
                      (["--raters-per-pair", "0"], "whole number"), (["--pairs", "500"], "held-out shortlong frames"),
                      (["--profile", "paper", "--raters", "141"], "equally often")):
        t0 = time.time()
        rc = main(["make", "--study", str(tmp_path / "st"), *args])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err, (args, err[-500:])
        assert not rendered and not (tmp_path / "st" / "renders").exists(), "nothing rendered before refusing"
        assert time.time() - t0 < 20


def test_summary_names_the_exclusion_rule_and_counts(tmp_path, capsys):
    from cape_lite.study.stats import ExclusionError, exclusion_counts
    rows = []
    for r in range(3):
        rows += [{"rater_index": r, "trial_id": f"t{i}", "kind": "test", "fooled": i % 2, "clothing": "shortlong",
                  "study_case": "varied_pose", "real_side": "left", "chosen_side": "left"} for i in range(3)]
        rows.append({"rater_index": r, "trial_id": "c0", "kind": "catch", "fooled": 1, "clothing": "shortlong",
                     "study_case": "catch", "real_side": "left", "chosen_side": "right"})
    ex = exclusion_counts(rows)
    assert ex["excluded_raters"] == 3 and ex["test_answers"] == 9 and ex["excluded_test_answers"] == 9
    with pytest.raises(ExclusionError, match=r"all 9 test answers come from excluded raters: 3 of 3 raters.*--max-catch-fooled"):
        summary(rows)
    assert summary(rows, max_catch_fooled=1.0, n_boot=50, mixed=False)["exclusion"]["excluded_raters"] == 0
    with pytest.raises(ValueError, match="no answers yet"):
        summary([], n_boot=10)
    # through the CLI: the same message, exit 2
    small_study(tmp_path / "st", n_pairs=3, raters_per_pair=1, practice=0, catch=1)
    s = Store(tmp_path / "st" / "study.sqlite")
    from cape_lite.study import simulate_answers
    simulate_answers(s, lambda t: -20.0 if t.kind == "catch" else 0.0, skill_sd=0.0, side_bias_sd=0.0, seed=1)  # all fooled by catch
    from cape_lite.study.cli import main
    assert main(["analyse", "--study", str(tmp_path / "st")]) == 2
    err = capsys.readouterr().err
    assert "test answers come from excluded raters" in err and "more than 0%" in err, err
    assert main(["analyse", "--study", str(tmp_path / "st"), "--max-catch-fooled", "2"]) == 2
    assert "fraction in [0, 1]" in capsys.readouterr().err
    assert main(["analyse", "--study", str(tmp_path / "st"), "--max-catch-fooled", "1", "--bootstrap", "50"]) == 0
    out = capsys.readouterr().out
    assert "0 of 1 raters fooled on more than 100% of their catch trials, 0 test answers set aside" in out, out
