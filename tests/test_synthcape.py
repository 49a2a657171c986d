"""SynthCAPE's detail measures on hand-made datasets whose answers are known, and the shipped
sample's version and report."""
import numpy as np
import pytest

from cape_lite.body.smpl import load_body_cached
from cape_lite.data.datasets import load, pack
from cape_lite.data.detail import DETAIL_TARGETS, detail_measures, format_detail_measures
from cape_lite.data.synthcape import SYNTH_VERSION, load_sample

MOTIONS = ["walk", "squat", "arm_raise", "elbow_curl", "punch", "lunge"]


def _data(tmp_path, disp_fn, S=12, T=5, covered=None, name="d.npz"):
    body = load_body_cached("openbody-2k")
    N = body.num_vertices
    rng = np.random.default_rng(0)
    disp = np.stack([disp_fn(s, t, rng, N) for s in range(S) for t in range(T)]).astype(np.float32)
    pose = np.zeros((S * T, 72))
    pose[:, 16 * 3 + 2] = np.tile(np.linspace(0, 0.5, T), S)  # the left shoulder turns 0 → 0.5 rad
    outfits = np.array(["shortlong", "shortshort", "longshort", "longlong"])[np.arange(S) % 4]
    p = pack(tmp_path / name, disp=disp, pose=pose, betas=np.zeros((S * T, 10)), outfit=np.repeat(outfits, T),
             seq_id=np.repeat(np.arange(S), T), motion=np.repeat([MOTIONS[s % len(MOTIONS)] for s in range(S)], T),
             frame=np.tile(np.arange(T), S), body=body, covered=covered)
    return load(p, body), body


def test_a_pose_blind_dataset_has_no_pose_share(tmp_path):
    """D constant within each sequence: pose share 0, the first frame predicts every frame, and
    smooth random garments (a few low Laplacian modes) have almost no high-pass energy."""
    import torch
    from cape_lite.mesh.geometry import vertex_normals
    body = load_body_cached("openbody-2k")
    smooth = body.v_template.numpy().astype(np.float64)
    nrm = vertex_normals(body.v_template[None].double(), body.faces)[0].numpy()
    base = {s: np.random.default_rng(s).normal(size=3) for s in range(12)}
    # offsets along the normal that vary over metres (a garment's looseness)
    d, _ = _data(tmp_path, lambda s, t, rng, N: 0.01 * (1.5 + np.sin(smooth @ base[s]))[:, None] * nrm)
    m = detail_measures(d, body)
    assert m["pose_share"] == 0 and m["pose_blind_error_mm"] == 0
    assert m["highpass_share"] < 0.05
    assert m["pose_range_deg"]["median"] == pytest.approx(np.degrees(0.5), abs=0.1)
    assert m["spikes"]["clipped"] == 0


def test_frame_noise_is_pose_share_highpass_and_pose_blind_error(tmp_path):
    """Independent per-frame, per-vertex noise: all variance is within sequences (pose share ≈ 1),
    the high-pass modes (λ > 0.2 of 2k's normalised Laplacian) carry most of it, a PCA of 18
    components explains little of held-out frames, and the first-frame predictor's error is
    the noise's √2·σ·√3-ish mean norm."""
    sigma = 0.003
    d, body = _data(tmp_path, lambda s, t, rng, N: rng.normal(0, sigma, (N, 3)))
    m = detail_measures(d, body)
    assert m["pose_share"] > 0.75
    assert m["highpass_share"] > 0.6
    assert m["pca18_heldout_explained"] < 0.1
    # |x − y| for x, y ~ N(0, σ² I₃): mean ≈ 1.596 · √2 σ
    assert m["pose_blind_error_mm"] == pytest.approx(1000 * 1.596 * np.sqrt(2) * sigma, rel=0.05)
    text = format_detail_measures(m)
    assert all(k in text for k in DETAIL_TARGETS) and "fold amplitude" in text


def test_spikes_and_boundary_energy_are_found(tmp_path):
    """A stored spike is counted; energy that sits only at the garment boundary is counted as
    near-boundary."""
    body = load_body_cached("openbody-2k")
    N = body.num_vertices
    cov = np.zeros(N, bool)
    cov[body.part_labels == 2] = True  # the torso is covered
    f = body.faces.numpy()
    boundary = np.zeros(N, bool)
    cross = cov[f].any(1) & ~cov[f].all(1)
    boundary[f[cross].ravel()] = True
    inner = np.where(cov & ~boundary)[0][0]

    def disp(s, t, rng, n):
        x = np.zeros((n, 3))
        x[boundary, 2] = rng.normal(0, 0.004, boundary.sum())
        if s == 3 and t == 2:
            x[inner] = (0.0, 0.08, 0.0)  # a spike, clipped at the generator's 8 cm
        return x
    M = 12 * 5
    d, _ = _data(tmp_path, disp, covered=np.repeat(cov[None], M, 0))
    m = detail_measures(d, body)
    assert m["spikes"]["clipped"] == 1 and m["spikes"]["interior_outliers_2cm"] >= 1
    assert m["highpass_near_boundary"] > 0.6


def test_measures_refuse_another_body(tmp_path):
    d, _ = _data(tmp_path, lambda s, t, rng, N: np.zeros((N, 3)), S=4, T=2)
    from cape_lite.data.datasets import DatasetError
    with pytest.raises(DatasetError, match="vertices"):
        detail_measures(d, load_body_cached("openbody-7k"))


def test_shipped_sample_is_this_version_with_its_measures():
    s = load_sample()
    assert s.meta["generator"]["version"] == SYNTH_VERSION
    q = s.meta["generator"]["quality"]
    assert "detail" in q and "pose_share" in q["detail"]
    assert q["detail"]["spikes"]["clipped"] == 0


def test_the_plan_is_subjects_wearing_outfits_through_every_training_motion():
    """CAPE's regime: each subject wears one outfit of every clothing type, each seen outfit
    performs every training motion (in several sequences once there are more sequences than
    motions) and the held-out motions; one garment per outfit (the same factors in all of its
    sequences); the unseen subjects' outfits only the training motions."""
    from cape_lite.body.poses import MOTIONS
    from cape_lite.data.clothing import CLOTHING_TYPES
    from cape_lite.data.splits import DEFAULT_HELDOUT_MOTIONS
    from cape_lite.data.synthcape import SynthSpec, _sequence_plan
    spec = SynthSpec(subjects=2, sequences_per_outfit=26, heldout_sequences=2, unseen_subjects=1,
                     unseen_outfit_sequences=3)
    plan = _sequence_plan(spec)
    assert len(plan) == spec.sequences == 2 * 4 * 28 + 1 * 4 * 3
    train_motions = set(MOTIONS) - set(DEFAULT_HELDOUT_MOTIONS)
    for oid in range(spec.outfits):
        mine = [q for q in plan if q["outfit_id"] == oid]
        assert len({q["outfit"] for q in mine}) == 1 and len({q["subject"] for q in mine}) == 1
        assert all(q["factors"] == mine[0]["factors"] for q in mine)
        assert all(np.array_equal(q["betas"], mine[0]["betas"]) for q in mine)
        motions = [q["motion"] for q in mine]
        if mine[0]["subject"] < spec.subjects:
            assert set(motions) == train_motions | set(DEFAULT_HELDOUT_MOTIONS)
            assert sum(m in DEFAULT_HELDOUT_MOTIONS for m in motions) == 2
        else:
            assert len(motions) == 3 and set(motions) <= train_motions
    assert {q["outfit"] for q in plan if q["subject"] == 0} == set(CLOTHING_TYPES)
    # 26 sequences: every training motion twice per seen outfit, its two takes on one side but with
    # their own amplitude and start phase
    for oid in range(spec.subjects * 4):
        for m in train_motions:
            takes = [q for q in plan if q["outfit_id"] == oid and q["motion"] == m]
            assert len(takes) == 2 and takes[0]["side"] == takes[1]["side"]
            assert takes[0]["amplitude"] != takes[1]["amplitude"] and takes[0]["phase0"] != takes[1]["phase0"]
    with pytest.raises(ValueError, match="subjects must be ≥ 1"):
        SynthSpec(subjects=0)


def test_the_shipped_sample_has_subjects_outfits_and_all_four_splits():
    from cape_lite.data.splits import split
    s = load_sample()
    assert s.outfit_id is not None and s.subject is not None and s.templates is not None
    parts = split(s)
    assert all(len(parts[k]) for k in ("train", "test", "unseen_pose", "unseen_outfit"))
    # CAPE's test split: sequences of outfits that are also trained on; unseen_outfit: outfits that are not
    assert set(s.outfit_id[parts["test"]].tolist()) <= set(s.outfit_id[parts["train"]].tolist())
    assert not set(s.outfit_id[parts["unseen_outfit"]].tolist()) & set(s.outfit_id[parts["train"]].tolist())
    q = s.meta["generator"]["quality"]
    assert q["warm_cold_mm"] < 0.5 and q["detail"]["history"]["ratio"] is not None
