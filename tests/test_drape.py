"""The physics-lite drape on a tiny batch: shapes, finiteness, determinism, coverage."""
import numpy as np
import pytest
import torch

from cape_lite import load_body
from cape_lite.data.garments import make_garment, sample_factors
from cape_lite.body.poses import motion_sequence
from cape_lite.data.drape import Draper, DrapeParams
from _rounding import assert_equal_up_to_rounding


@pytest.fixture(scope="module")
def setup():
    body = load_body("openbody-2k")
    rng = np.random.default_rng(0)
    garments = [make_garment(body, np.zeros(10), sample_factors(o, rng)) for o in ("shortlong", "longshort")]
    poses = np.stack([motion_sequence("arm_raise", 3), motion_sequence("squat", 3)])
    return body, garments, poses


def test_drape_shapes_and_values(setup):
    body, garments, poses = setup
    r = Draper(body, DrapeParams(iterations=6)).drape(garments, np.zeros((2, 10)), poses, keep_posed=True, progress=False)
    N = body.num_vertices
    assert r.disp.shape == (2, 3, N, 3) and r.covered.shape == (2, 3, N) and r.posed.shape == (2, 3, N, 3)
    assert torch.isfinite(r.disp).all() and (r.disp.norm(dim=-1) <= 0.08 + 1e-6).all()
    # garments cover roughly their rest masks, and bare skin has no displacement
    for s, g in enumerate(garments):
        cov = r.covered[s, 0].numpy()
        assert (cov == g.covered).mean() > 0.9
        assert r.disp[s, 0][~r.covered[s, 0]].abs().max() < 1e-5
    # the body model reproduces the clothed posed mesh from D
    with torch.no_grad():
        again = body(torch.zeros(2, 10), torch.as_tensor(poses[:, 1], dtype=torch.float32), displacements=r.disp[:, 1]).vertices
    assert (again - r.posed[:, 1]).abs().max() < 1e-4


def test_drape_is_deterministic(setup):
    body, garments, poses = setup
    d = Draper(body, DrapeParams(iterations=4))
    a = d.drape(garments, np.zeros((2, 10)), poses, progress=False).disp
    b = d.drape(garments, np.zeros((2, 10)), poses, progress=False).disp
    assert torch.equal(a, b)


def test_drape_refuses_mismatched_poses(setup):
    body, garments, poses = setup
    with pytest.raises(ValueError, match=r"poses must have shape \(2, T, 72\)"):
        Draper(body).drape(garments, np.zeros((2, 10)), poses[:1], progress=False)


def _tiny_spec(**kw):
    """One subject in the four outfits, one sequence each, simulated and stored on the 2k body."""
    from cape_lite.data.synthcape import SynthSpec
    return SynthSpec(**{**dict(subjects=1, sequences_per_outfit=1, heldout_sequences=0, unseen_subjects=0, frames=3,
                               batch=4, sim_body="openbody-2k", out_body="openbody-2k"), **kw})


def test_same_seed_same_dataset_bytes(tmp_path):
    from cape_lite.data.synthcape import make_synthcape
    spec = _tiny_spec(seed=7)
    pa, a = make_synthcape(spec, path=tmp_path / "a.npz", progress=False)
    pb, b = make_synthcape(spec, path=tmp_path / "b.npz", progress=False)
    assert pa.read_bytes() == pb.read_bytes()
    assert len(a) == 12 and a.meta["generator"]["seed"] == 7
    # a second call with the same spec reuses the file instead of simulating again
    mtime = pa.stat().st_mtime_ns
    make_synthcape(spec, path=pa, progress=False)
    assert pa.stat().st_mtime_ns == mtime
    other = _tiny_spec(seed=8)
    _, c = make_synthcape(other, path=tmp_path / "c.npz", progress=False)
    assert not np.array_equal(c.disp, a.disp)


def test_a_dataset_for_another_body_is_refused(tmp_path):
    from cape_lite.data.datasets import DatasetError, load
    from cape_lite.data.synthcape import make_synthcape
    spec = _tiny_spec(frames=2)
    p, _ = make_synthcape(spec, path=tmp_path / "d.npz", progress=False)
    with pytest.raises(DatasetError, match="another body"):
        load(p, body=load_body("openbody-7k"))


def test_drape_refuses_poses_out_of_range(setup):
    from cape_lite.body.poses import PoseError
    body, garments, poses = setup
    bad = poses.copy()
    bad[1, 2, 4 * 3] = -1.5  # left knee bent backwards
    with pytest.raises(PoseError, match="out of range at frame 5: left_knee"):
        Draper(body).drape(garments, np.zeros((2, 10)), bad, progress=False)


def _down_move_hold(motion, n):
    k = n // 3
    move = motion_sequence(motion, k + 1, fps=2 * k, cycles_per_second=1.0)
    return np.concatenate([np.repeat(move[:1], k, 0), move[1:], np.repeat(move[-1:], n - 2 * k, 0)]), k


def test_raised_arms_lift_the_shirt_but_not_the_trousers(setup):
    """The long-range attachments lift the whole torso panel when the arms go up (the front hem
    rises ≥ 2 cm in the canonical pose), while the trousers hang from their skinned waistband:
    the shirt's pull must not reach the cuffs, and no waist edge is over-stretched."""
    body = setup[0]
    g = make_garment(body, np.zeros(10), sample_factors("shortlong", np.random.default_rng(3)))
    poses, k = _down_move_hold("arm_raise", 12)
    r = Draper(body).drape([g], np.zeros((1, 10)), poses[None], keep_canonical=True, progress=False)
    cg = r.canonical_garment[0]
    front_hem = g.hem & (body.v_template[:, 2].numpy() > 0)
    rise = (cg[-1, front_hem, 1] - cg[k - 1, front_hem, 1]).mean().item()
    assert rise > 0.02, f"front hem rose {100 * rise:.2f} cm"
    shins = (g.bottom >= 0.5) & (body.part_labels == 8)
    cuff_move = (cg[-1, shins] - cg[k - 1, shins]).norm(dim=-1)
    # (the trouser legs sag under gravity, the same in both poses; the shirt's pull, if it reached
    # them, would move them by centimetres)
    assert cuff_move.max() < 3e-3, f"trouser cuffs moved by up to {1000 * cuff_move.max():.1f} mm"
    from cape_lite.mesh.geometry import mesh_edges
    e = torch.as_tensor(mesh_edges(body.faces))
    A = body(torch.zeros(1, 10), torch.as_tensor(poses[-1:], dtype=torch.float32)).vertex_transforms_3x4[0]
    x = (A[..., :3] @ cg[-1][..., None])[..., 0] + A[..., 3]
    rest = torch.as_tensor(g.rest, dtype=torch.float32)
    strain = (x[e[:, 1]] - x[e[:, 0]]).norm(dim=-1) / (rest[e[:, 1]] - rest[e[:, 0]]).norm(dim=-1) - 1
    waist = torch.as_tensor(g.waistband)[e].any(1)
    over = (strain[waist].abs() > 0.5).double().mean().item()
    assert over < 0.02, f"{over:.0%} of the waist edges over-stretched by > 50 %"


def test_unposing_floors_near_singular_blends():
    """A vertex whose blended transform is a rotation is unposed exactly; one whose blend is
    near-singular (two rotations ~opposite, as at the shoulder with the arm raised) gets a
    bounded displacement instead of a spike."""
    body = load_body("openbody-2k")
    d = Draper(body, DrapeParams(min_singular=0.6))
    from scipy.spatial.transform import Rotation
    R = torch.as_tensor(Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix(), dtype=torch.float32)
    off = torch.tensor([[[0.01, 0.02, -0.015]]])
    exact = d._unpose_offsets(R[None, None], off)
    torch.testing.assert_close(R @ exact[0, 0], off[0, 0], atol=1e-6, rtol=0)
    near = torch.diag(torch.tensor([1.0, 1.0, 0.05]))[None, None]  # squashed along z
    spike = torch.linalg.solve(near, torch.tensor([[[0.0, 0.0, 0.02]]])[..., None])[..., 0]
    bounded = d._unpose_offsets(near, torch.tensor([[[0.0, 0.0, 0.02]]]))
    assert spike.norm() > 0.35 and bounded.norm() <= 0.02 / 0.6 + 1e-6


def test_folds_come_from_compression(setup):
    """The fold layer is zero on an uncompressed garment and rises where the drape compresses it:
    a bent elbow folds the long sleeve's inner elbow, within the fabric's amplitude cap."""
    body, garments, _ = setup
    g = make_garment(body, np.zeros(10), sample_factors("longlong", np.random.default_rng(5)))
    d = Draper(body)
    rest = torch.as_tensor(g.rest, dtype=torch.float32)[None]
    p = d.params
    with torch.no_grad():
        e = d.edges
        r0 = rest.transpose(0, 1)
        L = torch.linalg.vector_norm(r0[e[:, 1]] - r0[e[:, 0]], dim=-1, keepdim=True)
        free = torch.as_tensor(g.covered & ~g.waistband)[None, :, None]
        fold = d.fold_setup([g], r0, L, free, body.rest_joints(torch.zeros(1, 10)))
        assert d.fold_heights(r0, fold).abs().max() == 0  # the rest shape is not compressed
        # squash the garment by 10 % along its arms' axis: folds appear, capped at fold_max
        squashed = r0.clone()
        squashed[..., 0] *= 0.9
        h = d.fold_heights(squashed, fold)[:, 0, 0]
    arm = torch.as_tensor(np.isin(body.part_labels, [4, 5]) & g.covered)
    assert h[arm].abs().max() > 0.004 and h.abs().max() <= p.fold_max + 1e-7
    assert (h[~torch.as_tensor(g.covered)] == 0).all()
    # the folds change sign along the arm (ridges and troughs), they are not a uniform puff
    assert (h[arm] > 0.002).any() and (h[arm] < -0.002).any()


def test_drape_with_folds_differs_by_fold_factors(setup):
    """Two garments equal but for the fold phase give different displacements in the same pose
    (stochastic detail), and the same garment twice gives the same ones."""
    body, _, poses = setup
    f = sample_factors("longlong", np.random.default_rng(9))
    from dataclasses import replace
    g1 = make_garment(body, np.zeros(10), f)
    g2 = make_garment(body, np.zeros(10), replace(f, fold_phase=(f.fold_phase + 0.5) % 1.0))
    P = np.repeat(motion_sequence("elbow_curl", 3, fps=4, cycles_per_second=1.0)[None], 3, 0)
    r = Draper(body, DrapeParams(iterations=6)).drape([g1, g2, g1], np.zeros((3, 10)), P, progress=False)
    diff = (r.disp[0, -1] - r.disp[1, -1]).norm(dim=-1)
    assert diff.max() > 0.002
    # rows 0 and 2 are the same garment and poses: equal up to float32 rounding across batch rows
    assert_equal_up_to_rounding(r.disp[0], r.disp[2], "one garment draped in two batch rows")


def _covered_mean(a, b, covered):
    """Mean |a − b| over covered vertices (m)."""
    c = covered.to(a.dtype)
    return float(((a - b).norm(dim=-1) * c).sum() / c.sum())


def test_a_cold_frame_is_a_function_of_its_pose_and_the_warm_drape_is_quasi_static(setup):
    """A frame draped cold (from rest at its pose) is the same frame draped alone; with the
    default sweeps a warm frame (through its sequence) agrees with its cold drape to ≤ 0.3 mm mean;
    with too few sweeps per frame it carries its history."""
    body, garments, poses = setup
    d = Draper(body)
    betas = np.zeros((2, 10))
    cold = d.drape(garments, betas, poses, warm_start=False, progress=False)
    warm = d.drape(garments, betas, poses, progress=False)
    alone = torch.stack([d.drape(garments, betas, poses[:, t:t + 1], progress=False).disp[:, 0] for t in range(3)], 1)
    # the same rows of the same batch through the same sweeps: equal up to float rounding
    assert_equal_up_to_rounding(cold.disp, alone, "a cold frame against the same frame draped alone")
    assert_equal_up_to_rounding(warm.disp[:, 0], alone[:, 0], "the first frame (no history yet)")
    assert _covered_mean(warm.disp[:, 1:], cold.disp[:, 1:], warm.covered[:, 1:]) < 3e-4
    # with too few sweeps a frame carries its history: warm and cold drapes of the same sweeps differ
    short = Draper(body, DrapeParams(iterations=2, settle_iterations=2))
    short_warm = short.drape(garments, betas, poses, progress=False)
    short_cold = short.drape(garments, betas, poses, warm_start=False, progress=False)
    assert _covered_mean(short_warm.disp[:, 1:], short_cold.disp[:, 1:], short_warm.covered[:, 1:]) > 3e-4


def test_a_pose_returned_to_gives_the_clothing_it_had():
    """Equal poses give equal clothing, folds included: a sequence that goes from the A-pose to
    arms up and back ends where it started (≤ 0.3 mm mean), and a small pose step moves D by
    little against the large one."""
    from cape_lite.body.poses import NAMED_POSES
    body = load_body("openbody-2k")
    g = make_garment(body, np.zeros(10), sample_factors("longlong", np.random.default_rng(5)))
    a, up = NAMED_POSES["a-pose"].reshape(72), NAMED_POSES["arms-up"].reshape(72)
    t = np.concatenate([np.linspace(0, 1, 6), np.linspace(1, 0, 6)[1:]])[:, None]
    poses = (1 - t) * a + t * up
    r = Draper(body).drape([g], np.zeros((1, 10)), poses[None], progress=False)
    D, cov = r.disp[0], r.covered[0]
    both = cov[0] & cov[-1]
    assert _covered_mean(D[-1:], D[:1], both[None]) < 3e-4
    big = _covered_mean(D[5:6], D[:1], (cov[0] & cov[5])[None])
    small = _covered_mean(D[1:2], D[:1], (cov[0] & cov[1])[None])
    assert big > 2e-3 and small < 0.5 * big


def test_synthesize_can_drape_every_frame_cold():
    """``synthesize(warm_start=False)``: the same plan, every frame from rest (history-free by
    construction, the floor a history measure is compared with), as far from the warm set as its
    measured warm − cold gap."""
    from cape_lite.data.synthcape import synthesize
    spec = _tiny_spec(frames=4)
    warm, cold = synthesize(spec, progress=False), synthesize(spec, progress=False, warm_start=False)
    assert cold["report"]["warm_cold_mm"] == 0.0 and 0 < warm["report"]["warm_cold_mm"] < 0.3
    cov = torch.as_tensor(warm["arrays"]["covered"] & cold["arrays"]["covered"])
    gap = _covered_mean(torch.as_tensor(warm["arrays"]["disp"]), torch.as_tensor(cold["arrays"]["disp"]), cov)
    assert gap == pytest.approx(warm["report"]["warm_cold_mm"] / 1000, rel=0.05)    # the same measurement
