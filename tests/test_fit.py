"""cape_lite.fit.smplify: SMPLify on keypoints, SMPLify + CAPE on silhouettes, the paper's evaluation."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from cape_lite.body.smpl import JOINT_NAMES, load_body_cached
from cape_lite.config import get_profile
from cape_lite.fit.smplify import (
    BODY25_TO_SMPL, OPENPOSE_BODY25, FitError, PosePrior, aligned_vertex_error, angle_prior, body_joints,
    check_keypoints, fit_pose_prior, gmof, load_openpose_json, load_pose_prior, openpose_to_smpl, prior_poses,
    smplify, smplify_cape)
from cape_lite.fit.table3 import make_examples, select_examples
from cape_lite.nn.model import clothed_region_mask
from cape_lite.fit.render import Camera
from cape_lite.data.synthcape import load_sample

CFG = replace(get_profile("ci").fit, camera_steps=30, smplify_steps=25, cape_steps=6)


@pytest.fixture(scope="module")
def body():
    return load_body_cached("openbody-2k")


@pytest.fixture(scope="module")
def data():
    return load_sample()


@pytest.fixture(scope="module")
def examples(body, data):
    idx = select_examples(data, 2, split_name="train")
    return make_examples(body, data, idx, replace(CFG, keypoint_noise_px=0.0), seed=0)


@pytest.fixture(scope="module")
def fitted(body, examples):
    return smplify(body, examples.keypoints, examples.camera, CFG)


def test_body25_mapping_is_stated_and_applied(tmp_path):
    assert len(OPENPOSE_BODY25) == 25
    named = {OPENPOSE_BODY25[o]: JOINT_NAMES[s] for o, s in BODY25_TO_SMPL.items()}
    assert named["neck"] == "neck" and named["mid_hip"] == "pelvis"
    assert named["right_wrist"] == "right_wrist" and named["left_knee"] == "left_knee"
    assert len(set(BODY25_TO_SMPL.values())) == len(BODY25_TO_SMPL) == 14
    kp = np.zeros((25, 3), np.float32)
    kp[:, 0] = np.arange(25)
    kp[:, 2] = 0.9
    (tmp_path / "k.json").write_text(json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": kp.ravel().tolist()}]}))
    loaded = load_openpose_json(tmp_path / "k.json")
    assert loaded.shape == (1, 25, 3)
    smpl = openpose_to_smpl(loaded)
    assert smpl.shape == (1, 24, 3)
    assert float(smpl[0, JOINT_NAMES.index("right_elbow"), 0]) == OPENPOSE_BODY25.index("right_elbow")
    assert float(smpl[0, JOINT_NAMES.index("left_ankle"), 0]) == OPENPOSE_BODY25.index("left_ankle")
    assert float(smpl[0, JOINT_NAMES.index("spine1"), 2]) == 0.0    # no BODY_25 counterpart: invisible
    (tmp_path / "coco.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": [0.0] * 54}]}))
    with pytest.raises(FitError, match="BODY_25"):
        load_openpose_json(tmp_path / "coco.json")
    (tmp_path / "none.json").write_text(json.dumps({"people": []}))
    with pytest.raises(FitError, match="people"):
        load_openpose_json(tmp_path / "none.json")


def test_keypoint_checks():
    good = torch.rand(1, 24, 3)
    good[..., 2] = 1
    check_keypoints(good)
    with pytest.raises(FitError, match="openpose_to_smpl"):
        check_keypoints(torch.rand(1, 25, 3))
    with pytest.raises(FitError, match=r"\(B, 24, 3\)"):
        check_keypoints(torch.rand(24, 3))
    bad = good.clone()
    bad[..., 2] = 0
    with pytest.raises(FitError, match="invisible"):
        check_keypoints(bad)
    bad = good.clone()
    bad[0, 3, 0] = float("nan")
    with pytest.raises(FitError, match="NaN"):
        check_keypoints(bad)
    bad = good.clone()
    bad[0, [1, 2, 16], 2] = 0
    with pytest.raises(FitError, match="hips and shoulders"):
        check_keypoints(bad)


def test_priors():
    r2 = torch.tensor([0.0, 1.0, 1e6])
    g = gmof(r2, 10.0)
    assert float(g[0]) == 0 and float(g[2]) < 100 and float(g[1]) == pytest.approx(100 / 101)
    natural = torch.zeros(1, 72)
    natural[0, 4 * 3] = 1.0          # left knee bent forwards
    natural[0, 18 * 3 + 1] = -1.0    # left elbow bent
    wrong = -natural
    assert float(angle_prior(natural)) < float(angle_prior(wrong))
    prior = load_pose_prior()
    lib = torch.as_tensor(prior_poses()[::50, 3:], dtype=torch.float32)
    rand = 0.8 * torch.randn(len(lib), 69, generator=torch.Generator().manual_seed(0))
    assert float(prior(lib).max()) < float(prior(rand).min())


def test_shipped_pose_prior_is_reproducible():
    ref = load_pose_prior()
    new = fit_pose_prior()
    assert torch.allclose(ref.means, new.means, atol=1e-4)
    assert torch.allclose(ref.log_weights, new.log_weights, rtol=1e-4, atol=1e-2)


def test_smplify_recovers_pose_and_shape(body, examples, fitted):
    assert float(fitted.keypoint_error_px.max()) < 1.5
    true_j = body_joints(body, examples.betas, examples.pose, torch.zeros(len(examples), 3))
    fit_j = body_joints(body, fitted.betas, fitted.pose, torch.zeros(len(examples), 3))
    rel = lambda j: j - j[:, :1]   # noqa: E731
    err = (rel(fit_j) - rel(true_j)).norm(dim=-1).mean(1)
    start = (rel(body_joints(body, torch.zeros_like(examples.betas), torch.zeros_like(examples.pose),
                             torch.zeros(len(examples), 3))) - rel(true_j)).norm(dim=-1).mean(1)
    assert (err < 0.6 * start).all(), (err, start)
    assert (err < 0.08).all(), err
    # the body's global orientation: the true one is turned by the camera's yaw relative to "facing"
    assert float((fitted.pose[:, 3:] - examples.pose[:, 3:]).abs().mean()) < float(examples.pose[:, 3:].abs().mean())


def test_every_parameter_moves(body, examples, fitted):
    assert (fitted.betas.abs().sum(1) > 1e-3).all()
    assert (fitted.pose[:, 3:].abs().sum(1) > 1e-2).all()
    from cape_lite.fit.smplify import _facing, init_translation
    start_orient = _facing(examples.camera)
    assert ((fitted.pose[:, :3] - start_orient).abs().sum(1) > 1e-3).all()
    start_t = init_translation(body, examples.keypoints, examples.camera, start_orient)
    assert ((fitted.transl - start_t).abs().sum(1) > 1e-3).all()
    r = smplify_cape(body, examples.keypoints, examples.masks, examples.camera, examples.clothing, fitted, cfg=CFG)
    for name, a, b in (("betas", r.betas, fitted.betas), ("pose", r.pose, fitted.pose), ("transl", r.transl, fitted.transl)):
        assert ((a - b).abs().sum(1) > 1e-5).all(), name
    assert (r.z.abs().sum(1) > 1e-4).all()
    assert r.disp.shape == (len(examples), body.num_vertices, 3)


def test_flip_is_tried_and_chosen(body, data):
    """A person seen from behind: starting from "facing the camera" is 180° wrong."""
    cfg = replace(CFG, yaw=0.0, flip_ratio=10.0, keypoint_noise_px=0.0)   # force both starts
    ex = make_examples(body, data, select_examples(data, 1, split_name="train"), cfg)
    back = Camera.front(1, ex.camera.size, focal=cfg.focal, distance=float(ex.camera.t[0, 2]), yaw=math.pi)
    with torch.no_grad():
        j = body(ex.betas, ex.pose).joints
        kp = torch.cat([back.project(j)[0], torch.ones(1, 24, 1)], -1)
    r = smplify(body, kp, back, cfg)
    assert bool(r.flipped[0])
    assert float(r.keypoint_error_px[0]) < 2.0


def test_aligned_error_is_invariant_to_scale_and_translation():
    g = torch.Generator().manual_seed(0)
    gt = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    pred = 1.3 * gt + torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
    assert float(aligned_vertex_error(pred, gt).max()) < 1e-20
    noisy = pred + 0.01 * torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    e, aligned = aligned_vertex_error(noisy, gt, return_aligned=True)
    for b in range(2):   # the closed form equals a least-squares solve for (s, t)
        A = torch.cat([noisy[b].reshape(-1, 1), torch.eye(3, dtype=torch.float64).repeat(50, 1)], 1)
        sol = torch.linalg.lstsq(A, gt[b].reshape(-1, 1)).solution
        ref = ((A @ sol).reshape(50, 3) - gt[b]).pow(2).sum(-1).mean()
        assert float(e[b]) == pytest.approx(float(ref), rel=1e-9)
    mask = torch.zeros(50, dtype=torch.bool)
    mask[:10] = True
    assert aligned_vertex_error(noisy, gt, mask).shape == (2,)
    with pytest.raises(FitError, match=r"\(B, N, 3\)"):
        aligned_vertex_error(noisy[:, :10], gt)


def test_cape_fit_beats_the_bare_body_on_a_loose_example(body, data, examples, fitted):
    """The clothing layer must move the fitted surface towards the clothed truth."""
    cfg = replace(CFG, cape_steps=15)
    region = clothed_region_mask(body)
    r = smplify_cape(body, examples.keypoints, examples.masks, examples.camera, examples.clothing, fitted, cfg=cfg)
    e0 = aligned_vertex_error(fitted.vertices(body), examples.vertices, region)
    e1 = aligned_vertex_error(r.vertices(body), examples.vertices, region)
    assert float(e1.mean()) < float(e0.mean())
    assert r.history[-1] < r.history[0]


def test_bad_input(body, examples, fitted):
    with pytest.raises(FitError, match="cameras"):
        smplify(body, examples.keypoints[:1], examples.camera, CFG)
    with pytest.raises(FitError, match="image size"):
        smplify_cape(body, examples.keypoints, examples.masks[:, :-1], examples.camera, examples.clothing, fitted, cfg=CFG)
    empty = torch.zeros_like(examples.masks)
    with pytest.raises(FitError, match="empty"):
        smplify_cape(body, examples.keypoints, empty, examples.camera, examples.clothing, fitted, cfg=CFG)
    with pytest.raises(FitError, match="clothing types"):
        smplify_cape(body, examples.keypoints, examples.masks, examples.camera, ["shortlong"] * 3, fitted, cfg=CFG)
    nan_prior = load_pose_prior()
    nan_prior = PosePrior(nan_prior.means * float("nan"), nan_prior.precisions, nan_prior.log_weights)
    with pytest.raises(FitError, match="NaN"):
        smplify(body, examples.keypoints, examples.camera, CFG, prior=nan_prior)
    far = Camera(examples.camera.focal, examples.camera.center, examples.camera.R,
                 examples.camera.t + torch.tensor([100.0, 0.0, 0.0]), examples.camera.size)
    with pytest.raises(FitError, match="sees nothing"):
        smplify_cape(body, examples.keypoints, examples.masks, far, examples.clothing, fitted, cfg=CFG)


def test_cli_fit_writes_the_table(tmp_path):
    from cape_lite.cli import main
    out = tmp_path / "t3.csv"
    assert main(["fit", "--profile", "ci", "--n", "2", "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# Table 3 replica") and "smplify_cape_mean" in text and "\nall,2," in text
    assert main(["fit", "--profile", "ci", "--n", "0", "--out", str(out)]) == 2


def test_the_fits_take_the_callers_config_and_never_read_the_environment(body, examples, monkeypatch):
    """No FitConfig → a TypeError saying where one comes from (a fit never falls back to
    $CAPE_LITE_PROFILE, which would give a notebook another profile's sizes silently)."""
    monkeypatch.setenv("CAPE_LITE_PROFILE", "paper")
    with pytest.raises(TypeError, match="FitConfig"):
        smplify(body, examples.keypoints, examples.camera, None)
    with pytest.raises(TypeError, match="FitConfig"):
        smplify_cape(body, examples.keypoints, examples.masks, examples.camera, examples.clothing, None)


@pytest.mark.slow
def test_table3_names_the_generator_and_data_it_measured(tmp_path):
    # a Table 3 file is read beside the generator shipped with it: its header must say which one
    import hashlib
    from cape_lite.fit.table3 import run_table3
    from cape_lite.sample.generate import PRETRAINED_PATH
    out = tmp_path / "t3.csv"
    res = run_table3("ci", n=4, out=out, progress=False)
    head = out.read_text().splitlines()[0]
    digest = hashlib.sha256(PRETRAINED_PATH.read_bytes()).hexdigest()[:10]
    assert f"generator={digest}" in head and "profile=ci" in head and "n=4" in head
    assert len(res["rows"]) == 4 and all(r["smplify_m2"] > 0 and r["smplify_cape_m2"] > 0 for r in res["rows"])
    assert not list(tmp_path.glob("*.tmp*")), "the file is written atomically"
    # read back by the library's reader (what chapter 08 uses), and the same digest helper
    from cape_lite.fit.table3 import read_table3
    from cape_lite.sample.generate import pretrained_digest
    t3 = read_table3(out)
    assert t3["meta"]["generator"] == pretrained_digest() == digest
    assert [r["example"] for r in t3["rows"]] == [r["example"] for r in res["rows"]]
    assert t3["summary"][0]["group"] == "all" and t3["summary"][0]["n"] == 4


def test_table3_file_round_trips_and_bad_files_are_named(tmp_path):
    from cape_lite.fit.table3 import Table3FileError, read_table3, summarise, write_table3
    rows = [{"example": i, "clothing": c, "looseness_mm": 10.0 + i, "smplify_m2": 0.007 + 1e-4 * i,
             "smplify_cape_m2": 0.006, "smplify_silhouette_m2": 0.0065} for i, c in enumerate(["shortlong", "longlong"] * 2)]
    path = write_table3(tmp_path / "t3.csv", rows, summarise(rows), meta={"profile": "ci", "generator": "abc123", "n": 4})
    t3 = read_table3(path)
    assert t3["meta"] == {"profile": "ci", "generator": "abc123", "n": "4"}
    assert len(t3["rows"]) == 4 and t3["rows"][3]["smplify_m2"] == pytest.approx(0.0073)
    assert {s["group"] for s in t3["summary"]} >= {"all", "shortlong", "longlong"}
    assert next(s for s in t3["summary"] if s["group"] == "all")["gain_percent"] == pytest.approx(
        100 * (1 - 0.006 / np.mean([r["smplify_m2"] for r in rows])), rel=1e-5)
    with pytest.raises(Table3FileError, match="no Table 3 file"):
        read_table3(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("group,n\nall,4\n")
    with pytest.raises(Table3FileError, match="not a Table 3 file"):
        read_table3(bad)
    text = path.read_text().splitlines()
    bad.write_text("\n".join(text[: text.index("")]) + "\n")  # cut after the summary
    with pytest.raises(Table3FileError, match="truncated"):
        read_table3(bad)
    bad.write_text("\n".join(text[:-1] + [text[-1].replace(text[-1].split(",")[3], "oops")]) + "\n")
    with pytest.raises(Table3FileError, match="not a number"):
        read_table3(bad)
