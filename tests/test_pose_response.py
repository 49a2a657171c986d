"""The pose-response measure: the drape's ramps, and the ratio and correlation against a model
that copies the drape (1, 1), one that ignores the pose (0) and the shipped generator."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cape_lite import load_pretrained
from cape_lite.body.poses import NAMED_POSES
from cape_lite.body.smpl import load_body_cached
from cape_lite.sample import pose_response as pr

RAMPS = {k: pr.RAMPS[k] for k in ("arms up", "elbow curl")}


@pytest.fixture(scope="module")
def targets():
    body = load_body_cached("openbody-2k")
    return body, pr.ramp_targets(body, types=("shortlong", "longlong"), outfits_per_type=1, ramps=RAMPS, frames=9, hold=3)


def test_ramps_start_in_the_a_pose_and_hold_their_end():
    for end in pr.RAMPS.values():
        p = pr.ramp_poses(end, frames=10, hold=3)
        assert p.shape == (10, 72)
        np.testing.assert_allclose(p[:3], np.repeat(NAMED_POSES["a-pose"].reshape(1, 72), 3, 0))
        np.testing.assert_allclose(p[7:], np.repeat(end.reshape(1, 72), 3, 0))
        assert not np.allclose(p[4], p[3]) and not np.allclose(p[5], p[6])     # the ramp moves in between
    with pytest.raises(ValueError, match="hold"):
        pr.ramp_poses(pr.RAMPS["squat"], frames=5, hold=3)


def _fake(monkeypatch, targets, copy: bool, skin_m: float = 0.0, per_outfit: bool = False):
    """Stand-ins for encode/dress: the decoded fields are the drape's own (copy) or the start
    frame's under both poses (a model that ignores the pose); ``skin_m`` more along x at the end
    pose on every vertex the drape leaves bare (a model that grows cloth on skin)."""
    body, t = targets
    calls = iter(pr._ramp_names(t))
    monkeypatch.setattr(pr, "encode", lambda model, disp, pose, kinds: (torch.zeros(len(disp), 4), None))

    def dress(body_, betas, pose, kinds, z, model):
        r = t[next(calls)]
        out = (r["disp"] if copy else np.repeat(r["disp"][:, :1], 2, 1)).copy()      # (S, 2, N, 3)
        out[:, 1, :, 0] += skin_m * (~r["covered"][:, 0] & ~r["covered"][:, 1])
        return SimpleNamespace(disp=torch.as_tensor(out.reshape(-1, *out.shape[2:])))
    monkeypatch.setattr(pr, "dress", dress)
    return pr.pose_response(SimpleNamespace(config=SimpleNamespace(body="openbody-2k")), t, body=body,
                            per_outfit=per_outfit)


def test_a_model_that_copies_the_drape_scores_one(monkeypatch, targets):
    rows = _fake(monkeypatch, targets, copy=True)
    assert {r["ramp"] for r in rows} == set(RAMPS) and {r["clothing"] for r in rows} == {"shortlong", "longlong", "all"}
    for r in rows:
        assert r["ratio"] == pytest.approx(1.0, abs=1e-9) and r["correlation"] == pytest.approx(1.0, abs=1e-9), r
        assert r["correlation_low"] == pytest.approx(r["low_ceiling"], abs=1e-9)  # the copy against the low band
    up = [r for r in rows if r["ramp"] == "arms up" and r["region"] == "covered" and r["clothing"] == "all"][0]
    assert 0.2 < up["low_ceiling"] < 0.99    # the folds carry part of the change: the low band alone is not all of it
    # the quasi-static drape does not move the knees in an elbow curl: nothing to follow, no row
    assert not [r for r in rows if r["ramp"] == "elbow curl" and r["region"] == "knees"]
    assert all(r["data_mm"] >= pr.MIN_DATA_MM for r in rows)
    assert all(r["bare_mm"] == pytest.approx(r["bare_data_mm"], abs=1e-9) for r in rows)   # the copy moves skin as the drape


def test_cloth_grown_on_bare_skin_is_measured_there_and_only_there(monkeypatch, targets):
    """A model that moves the drape's bare skin by 3 mm at the end pose scores bare_mm 3 mm more
    than the drape, and the same ratio and correlation on the cloth as a model that does not."""
    clean = _fake(monkeypatch, targets, copy=True)
    grown = _fake(monkeypatch, targets, copy=True, skin_m=0.003)
    assert len(clean) == len(grown)
    for a, b in zip(clean, grown):
        assert (a["ramp"], a["clothing"], a["region"]) == (b["ramp"], b["clothing"], b["region"])
        assert b["ratio"] == pytest.approx(a["ratio"]) and b["correlation"] == pytest.approx(a["correlation"])
        assert b["bare_mm"] > a["bare_data_mm"] + 2.0     # 3 mm on the bare skin the drape leaves still (≈0)
    assert all(r["bare_data_mm"] < 0.5 for r in clean if r["clothing"] != "all")  # the drape barely moves bare skin


@pytest.fixture(scope="module")
def two_of_a_type():
    """Two outfits of one type (so that a type's group and an outfit differ) and one of another."""
    body = load_body_cached("openbody-2k")
    t = pr.ramp_targets(body, types=("shortshort", "longshort"), outfits_per_type=2, ramps={"arms up": RAMPS["arms up"]},
                        frames=7, hold=2)
    keep = [0, 1, 2]
    out = {"types": [t["types"][i] for i in keep], "hem": t["hem"][keep], "betas": t["betas"][keep],
           "arms up": {k: (v if k == "pose" else v[keep]) for k, v in t["arms up"].items()}}
    return body, out


def test_rows_per_outfit_are_each_outfits_own(monkeypatch, two_of_a_type):
    """per_outfit: every outfit gets its own rows (outfit = its index), which are what the
    measure gives for that outfit alone — every field, with two outfits of one type so that an
    outfit's rows cannot be its type's; the grouped rows are unchanged and carry outfit None."""
    body, t = targets = two_of_a_type
    assert t["types"][0] == t["types"][1] != t["types"][2]
    rows = _fake(monkeypatch, targets, copy=False, skin_m=0.002, per_outfit=True)
    grouped = _fake(monkeypatch, targets, copy=False, skin_m=0.002)
    assert repr([r for r in rows if r["outfit"] is None]) == repr(grouped)    # repr: NaN equals NaN
    for s, kind in enumerate(t["types"]):
        own = [r for r in rows if r["outfit"] == s]
        assert own and all(r["clothing"] == kind for r in own)
        alone = {"types": [kind], "hem": t["hem"][s:s + 1], "betas": t["betas"][s:s + 1],
                 **{n: {"pose": t[n]["pose"], "disp": t[n]["disp"][s:s + 1], "covered": t[n]["covered"][s:s + 1]}
                    for n in pr._ramp_names(t)}}
        solo = [r for r in _fake(monkeypatch, (body, alone), copy=False, skin_m=0.002) if r["clothing"] == "all"]
        assert len(solo) == len(own)
        for a, b in zip(own, solo):
            assert a["region"] == b["region"] and a["vertices"] == b["vertices"]
            for k in ("data_mm", "model_mm", "ratio", "correlation", "correlation_low", "low_ceiling", "low_band_correlation",
                      "high_band_correlation", "bare_mm",
                      "bare_data_mm"):
                assert a[k] == pytest.approx(b[k], nan_ok=True), (s, a["region"], k)
    group = {r["region"]: r for r in rows if r["outfit"] is None and r["clothing"] == t["types"][0]}
    first = {r["region"]: r for r in rows if r["outfit"] == 0}
    assert any(group[k]["vertices"] != first[k]["vertices"] for k in first)   # the type's group is two outfits


def test_head_hands_and_feet_are_not_bare_skin(monkeypatch, targets):
    """Bare skin is the clothed region only: whatever the model does to head, hands and feet (no
    loss scores them, dress zeroes them) leaves bare_mm as it is."""
    from cape_lite.nn.model import clothed_region_mask
    body, t = targets
    unscored = ~clothed_region_mask(body)
    clean = _fake(monkeypatch, targets, copy=True)
    calls = iter(pr._ramp_names(t))

    def dress(body_, betas, pose, kinds, z, model):
        out = t[next(calls)]["disp"].copy()
        out[:, 1, unscored, 0] += 0.01                           # 10 mm on head, hands and feet at the end pose
        return SimpleNamespace(disp=torch.as_tensor(out.reshape(-1, *out.shape[2:])))
    monkeypatch.setattr(pr, "dress", dress)
    moved = pr.pose_response(SimpleNamespace(config=SimpleNamespace(body="openbody-2k")), t, body=body)
    assert [r["bare_mm"] for r in moved] == pytest.approx([r["bare_mm"] for r in clean])


def test_a_model_that_ignores_the_pose_scores_zero(monkeypatch, targets):
    rows = _fake(monkeypatch, targets, copy=False)
    assert all(r["model_mm"] == 0 and r["ratio"] == 0 and r["bare_mm"] == 0 for r in rows)
    up = [r for r in rows if r["ramp"] == "arms up" and r["region"] == "covered" and r["clothing"] == "all"][0]
    assert up["data_mm"] > 1.0           # the drape moves the clothing: there is something to follow


def test_the_shipped_generator_is_measured(targets):
    body, t = targets
    model, _ = load_pretrained()
    rows = pr.pose_response(model, t, body=body)
    regions = {r["region"] for r in rows}
    assert {"covered", "hem", "elbows"} <= regions
    assert all(np.isfinite([r["data_mm"], r["model_mm"], r["ratio"], r["correlation"], r["bare_mm"]]).all() for r in rows)
    assert all(-1 - 1e-9 <= r["correlation"] <= 1 + 1e-9 and r["vertices"] > 0 for r in rows)


def test_targets_of_a_training_sets_own_outfits():
    """outfits=: the set's seen outfits (each on its subject's body) draped through the ramps, in
    their order; a body shape changes the drape; an unknown clothing type is refused."""
    from cape_lite.data import synthcape
    body = load_body_cached("openbody-2k")
    spec = synthcape.SynthSpec.from_profile("ci")
    seen = synthcape.outfits(spec)[:2]
    assert all(o["subject"] < spec.subjects for o in seen) and synthcape.outfits(spec, seen=False)[0]["subject"] >= spec.subjects
    kw = dict(ramps={"arms up": RAMPS["arms up"]}, frames=7, hold=2)
    t = pr.ramp_targets(body, outfits=seen, **kw)
    assert t["types"] == [o["type"] for o in seen] and t["arms up"]["disp"].shape == (2, 2, body.num_vertices, 3)
    flat = pr.ramp_targets(body, outfits=[dict(o, betas=np.zeros(10)) for o in seen], **kw)
    assert np.abs(t["arms up"]["disp"] - flat["arms up"]["disp"]).max() > 1e-4
    with pytest.raises(ValueError, match="outfit type"):
        pr.ramp_targets(body, outfits=[dict(seen[0], type="poncho")], **kw)


def test_fig6_beside_the_drape_draws_both_on_one_scale(targets, tmp_path):
    """The drape's |ΔD| is the targets' own (covered vertices), the model's is its decode of the
    start frame's code under both poses; one colour scale; bad arguments are refused."""
    body, t = targets
    model, _ = load_pretrained()
    pic, st = pr.fig6_beside_drape(model, body, t, outfit=1, ramp="arms up", clim_mm=15, window_size=(480, 200),
                                   path=tmp_path / "fig6.png")
    D, cov = t["arms up"]["disp"][1], t["arms up"]["covered"][1].all(0)
    np.testing.assert_allclose(st["data_mm"], 1000 * np.linalg.norm((D[1] - D[0]) * cov[:, None], axis=1))
    assert st["model_mm"].shape == (body.num_vertices,) and (st["model_mm"][~cov] == 0).all()
    assert st["data_mm"].max() > 5 and (tmp_path / "fig6.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="ramp"):
        pr.fig6_beside_drape(model, body, t, ramp="cartwheel")
    with pytest.raises(ValueError, match="outfit"):
        pr.fig6_beside_drape(model, body, t, outfit=5)
    with pytest.raises(ValueError, match="clim_mm"):
        pr.fig6_beside_drape(model, body, t, clim_mm=0)


def test_fields_score_any_predictor_and_split_the_bands(targets):
    """fields=: a predictor's own displacements at both ends, scored without a model — the drape's
    own scores 1 on every measure, in both bands; a field of the wrong shape or a missing ramp is
    refused by name."""
    body, t = targets
    own = {n: t[n]["disp"].copy() for n in pr._ramp_names(t)}
    rows = pr.pose_response(None, t, body=body, fields=own)
    assert rows and all(r["correlation"] == pytest.approx(1.0, abs=1e-9) for r in rows)
    for r in rows:
        assert r["low_band_correlation"] == pytest.approx(1.0, abs=1e-9), r
        assert r["high_band_correlation"] == pytest.approx(1.0, abs=1e-9), r
    # the start field under both poses: no change at all; half the change: ratio ½, same direction
    half = {n: np.stack([t[n]["disp"][:, 0], (t[n]["disp"][:, 0] + t[n]["disp"][:, 1]) / 2], 1) for n in own}
    for r in pr.pose_response(None, t, body=body, fields=half):
        assert r["ratio"] == pytest.approx(0.5) and r["correlation"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        pr.pose_response(None, t, body=body, fields={n: v[:, :1] for n, v in own.items()})
    with pytest.raises(ValueError, match="no ramp 'arms up'"):
        pr.pose_response(None, t, body=body, fields={n: v for n, v in own.items() if n != "arms up"})
    with pytest.raises(ValueError, match="needs a model"):
        pr.pose_response(None, t, fields=own)


def _linear_world(rng, outfit_types, frames_per_outfit=200, N=40):
    """Training frames whose displacements are exactly linear in R(θ) − I, one map per outfit."""
    from cape_lite.body.poses import pose_condition
    from cape_lite.data.clothing import clothing_label
    maps = rng.normal(0, 1e-3, (len(outfit_types), 126, N * 3))
    pose = rng.normal(0, 0.3, (len(outfit_types) * frames_per_outfit, 72))
    rot = pose_condition(torch.as_tensor(pose)).numpy()
    oid = np.repeat(np.arange(len(outfit_types)), frames_per_outfit)
    feat = rot - np.tile(np.eye(3).reshape(9), 14)
    disp = np.einsum("mi,mij->mj", feat, maps[oid]).reshape(len(oid), N, 3)
    data = SimpleNamespace(disp=disp, rot=rot, clo_label=clothing_label([outfit_types[o] for o in oid]), outfit_id=oid)
    return data, maps


def test_linear_response_per_garment_and_per_type():
    """On data linear in the pose, one map per garment: by='outfit' predicts each garment's ramp
    exactly; by='type' fits one map to a type's two garments, so it predicts neither exactly but the
    lone garment of the other type exactly. Unknown grouping, missing outfit ids and a garment
    without training frames are refused."""
    from cape_lite.body.poses import pose_condition
    rng = np.random.default_rng(0)
    types = ["shortshort", "shortshort", "longlong"]
    data, maps = _linear_world(rng, types)
    N = data.disp.shape[1]
    pose = np.stack([NAMED_POSES["a-pose"].reshape(72), pr.RAMPS["arms up"]])
    t = {"types": types, "hem": np.zeros((3, N), bool), "betas": np.zeros((3, 10)),
         "arms up": {"pose": pose, "disp": np.zeros((3, 2, N, 3)), "covered": np.ones((3, 2, N), bool)}}
    feat = pose_condition(torch.as_tensor(pose)).numpy() - np.tile(np.eye(3).reshape(9), 14)
    truth = np.einsum("pi,sij->spj", feat, maps).reshape(3, 2, N, 3)
    train = np.arange(len(data.disp))
    per_outfit = pr.linear_response(t, data, train, by="outfit", outfit_ids=[0, 1, 2], alpha=1e-8)["arms up"]
    np.testing.assert_allclose(per_outfit, truth, atol=1e-6)
    per_type = pr.linear_response(t, data, train, by="type", alpha=1e-8)["arms up"]
    np.testing.assert_allclose(per_type[2], truth[2], atol=1e-6)
    assert np.abs(per_type[0] - truth[0]).max() > 1e-3 and np.abs(per_type[1] - truth[1]).max() > 1e-3
    np.testing.assert_allclose(per_type[0], per_type[1])           # one map for the type's two garments
    with pytest.raises(ValueError, match="by must be"):
        pr.linear_response(t, data, train, by="garment")
    with pytest.raises(ValueError, match="outfit_ids"):
        pr.linear_response(t, data, train, by="outfit")
    with pytest.raises(ValueError, match="no training frames"):
        pr.linear_response(t, data, train, by="outfit", outfit_ids=[0, 1, 7])
    with pytest.raises(ValueError, match="outfit_id"):
        pr.linear_response(t, SimpleNamespace(**{**vars(data), "outfit_id": None}), train, by="outfit", outfit_ids=[0, 1, 2])


def test_linear_response_bilinear_in_the_code(monkeypatch):
    """by='code': displacements exactly bilinear in R(θ) − I and [c, z], with z what the (stand-in)
    encoder reads from each frame: the closed-form map predicts each garment's ramp from the code
    of its start frame, so two garments of one type get their own responses; without a model it is
    refused."""
    from cape_lite.body.poses import pose_condition
    from cape_lite.data.clothing import clothing_label
    rng = np.random.default_rng(1)
    types = ["shortshort", "shortshort", "longlong"]
    N, per = 20, 300
    codes = rng.normal(0, 1, (3, 2))                                     # each garment's code, nz = 2
    oid = np.repeat(np.arange(3), per)
    pose = rng.normal(0, 0.3, (len(oid), 72))
    rot = pose_condition(torch.as_tensor(pose)).numpy()
    g = np.concatenate([clothing_label([types[o] for o in oid]).astype(np.float64), codes[oid]], 1)
    A = rng.normal(0, 1e-3, (pr._bilinear_features(rot[:1], g[:1]).shape[1], (N - 1) * 3))
    body_part = (pr._bilinear_features(rot, g) @ A).reshape(len(oid), N - 1, 3)
    tag = np.concatenate([codes[oid], np.zeros((len(oid), 1))], 1)[:, None]   # the last vertex carries the code
    data = SimpleNamespace(disp=np.concatenate([body_part, tag], 1), rot=rot, pose=pose,
                           clo_label=clothing_label([types[o] for o in oid]), outfit_id=oid)
    from cape_lite.sample import generate
    stand_in = lambda model, disp, pose, kinds: (torch.as_tensor(np.asarray(disp)[:, -1, :2]), None)  # noqa: E731
    monkeypatch.setattr(pr, "encode", stand_in)                 # the ramps' start frames
    monkeypatch.setattr(generate, "encode", stand_in)           # the training frames (generate.posterior_codes)
    ends = np.stack([NAMED_POSES["a-pose"].reshape(72), pr.RAMPS["arms up"]])
    start = np.zeros((3, 2, N, 3))
    start[:, :, -1, :2] = codes[:, None]
    t = {"types": types, "hem": np.zeros((3, N), bool), "betas": np.zeros((3, 10)),
         "arms up": {"pose": ends, "disp": start, "covered": np.ones((3, 2, N), bool)}}
    pred = pr.linear_response(t, data, np.arange(len(oid)), by="code", model=object(), alpha=1e-9)["arms up"]
    rot_e = pose_condition(torch.as_tensor(ends)).numpy()
    for s in range(3):
        ge = np.repeat(np.concatenate([clothing_label([types[s]])[0], codes[s]])[None], 2, 0)
        truth = (pr._bilinear_features(rot_e, ge) @ A).reshape(2, N - 1, 3)
        np.testing.assert_allclose(pred[s, :, :-1], truth, atol=1e-6)
    change = pred[:, 1] - pred[:, 0]
    assert np.abs(change[0] - change[1]).max() > 1e-3                   # one type, two garments, two responses
    with pytest.raises(ValueError, match="needs the model"):
        pr.linear_response(t, data, np.arange(len(oid)), by="code")
    with pytest.raises(ValueError, match="alpha"):
        pr.linear_response(t, data, np.arange(len(oid)), by="type", alpha=0)
