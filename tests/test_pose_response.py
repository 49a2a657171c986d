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


def _fake(monkeypatch, targets, copy: bool):
    """Stand-ins for encode/dress: the decoded fields are the drape's own (copy) or the start
    frame's under both poses (a model that ignores the pose)."""
    body, t = targets
    calls = iter([n for n in t if n not in ("types", "hem")])
    monkeypatch.setattr(pr, "encode", lambda model, disp, pose, kinds: (torch.zeros(len(disp), 4), None))

    def dress(body_, betas, pose, kinds, z, model):
        D = t[next(calls)]["disp"]                                   # (S, 2, N, 3)
        out = D if copy else np.repeat(D[:, :1], 2, 1)
        return SimpleNamespace(disp=torch.as_tensor(out.reshape(-1, *out.shape[2:])))
    monkeypatch.setattr(pr, "dress", dress)
    return pr.pose_response(SimpleNamespace(config=SimpleNamespace(body="openbody-2k")), t, body=body)


def test_a_model_that_copies_the_drape_scores_one(monkeypatch, targets):
    rows = _fake(monkeypatch, targets, copy=True)
    assert {r["ramp"] for r in rows} == set(RAMPS) and {r["clothing"] for r in rows} == {"shortlong", "longlong", "all"}
    for r in rows:
        assert r["ratio"] == pytest.approx(1.0, abs=1e-9) and r["correlation"] == pytest.approx(1.0, abs=1e-9), r
    # the quasi-static drape does not move the knees in an elbow curl: nothing to follow, no row
    assert not [r for r in rows if r["ramp"] == "elbow curl" and r["region"] == "knees"]
    assert all(r["data_mm"] >= pr.MIN_DATA_MM for r in rows)


def test_a_model_that_ignores_the_pose_scores_zero(monkeypatch, targets):
    rows = _fake(monkeypatch, targets, copy=False)
    assert all(r["model_mm"] == 0 and r["ratio"] == 0 for r in rows)
    up = [r for r in rows if r["ramp"] == "arms up" and r["region"] == "covered" and r["clothing"] == "all"][0]
    assert up["data_mm"] > 1.0           # the drape moves the clothing: there is something to follow


def test_the_shipped_generator_is_measured(targets):
    body, t = targets
    model, _ = load_pretrained()
    rows = pr.pose_response(model, t, body=body)
    regions = {r["region"] for r in rows}
    assert {"covered", "hem", "elbows"} <= regions
    assert all(np.isfinite([r["data_mm"], r["model_mm"], r["ratio"], r["correlation"]]).all() for r in rows)
    assert all(-1 - 1e-9 <= r["correlation"] <= 1 + 1e-9 and r["vertices"] > 0 for r in rows)
