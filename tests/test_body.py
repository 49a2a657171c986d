import pickle

import numpy as np
import pytest
import torch

from cape_lite import config, load_body
from cape_lite.body.smpl import BodyFileError, shipped_bodies, body_content_hash
from conftest import random_betas, random_pose


def test_shipped_bodies_are_listed():
    assert {"openbody-7k", "openbody-2k"} <= set(shipped_bodies())


def test_zero_pose_zero_shape_is_the_template(body64):
    out = body64(torch.zeros(1, 10, dtype=torch.float64), torch.zeros(1, 72, dtype=torch.float64))
    torch.testing.assert_close(out.vertices[0], body64.v_template, atol=1e-12, rtol=0)
    torch.testing.assert_close(out.joints[0], body64.J_regressor @ body64.v_template, atol=1e-12, rtol=0)


def test_unpose_inverts_pose(body64):
    betas, pose = random_betas(6), random_pose(6, scale=0.6)
    D = torch.randn(6, body64.num_vertices, 3, dtype=torch.float64) * 0.02
    transl = torch.randn(6, 3, dtype=torch.float64)
    out = body64(betas, pose, transl=transl, displacements=D)
    canon = body64.unpose(out.vertices, pose, betas, transl=transl)
    assert (canon - out.canonical_vertices).norm(dim=-1).max() < 1e-5
    # and so displacements come back from a posed clothed mesh
    D_back = canon - body64(betas, pose).canonical_vertices
    assert (D_back - D).abs().max() < 1e-5


def test_displacements_are_added_before_skinning(body64):
    betas, pose = random_betas(2), random_pose(2)
    D = torch.zeros(2, body64.num_vertices, 3, dtype=torch.float64)
    D[:, :, 1] = 0.01
    a, b = body64(betas, pose), body64(betas, pose, displacements=D)
    torch.testing.assert_close(b.canonical_vertices - a.canonical_vertices, D)
    # the offset is skinned with its vertex: posed difference = linear part of T_i times D_i
    diff = b.vertices - a.vertices
    T = a.vertex_transforms_3x4[..., :3]
    torch.testing.assert_close(diff, (T @ D[..., None])[..., 0], atol=1e-12, rtol=0)
    assert (diff - D).norm(dim=-1).max() > 1e-3  # where limbs turned, it is not the plain offset


def test_rigid_root_rotation_rotates_everything(body64):
    betas = random_betas(1)
    pose = torch.zeros(1, 24, 3, dtype=torch.float64)
    pose[0, 0] = torch.tensor([0.0, np.pi / 2, 0.0], dtype=torch.float64)
    out, ref = body64(betas, pose), body64(betas, torch.zeros_like(pose))
    R = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)
    root = ref.joints[0, 0]
    torch.testing.assert_close(out.vertices[0], (ref.vertices[0] - root) @ R.T + root, atol=1e-10, rtol=0)


def test_gradients_flow_to_betas_pose_and_displacements(body64):
    betas = random_betas(2).requires_grad_()
    pose = random_pose(2).requires_grad_()
    D = torch.zeros(2, body64.num_vertices, 3, dtype=torch.float64, requires_grad=True)
    out = body64(betas, pose, displacements=D)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for name, t in (("betas", betas), ("pose", pose), ("displacements", D)):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name


def test_gradcheck_on_a_few_parameters(body64):
    betas = random_betas(1)
    pose0 = random_pose(1)

    def f(p):
        pose = pose0.clone()
        pose[0, 18] = p  # left elbow
        return body64(betas, pose).vertices[0, ::97]
    assert torch.autograd.gradcheck(f, (pose0[0, 18].clone().requires_grad_(),))


def test_float32_matches_float64(body64):
    body32 = load_body("openbody-2k")
    betas, pose = random_betas(3), random_pose(3)
    v64 = body64(betas, pose).vertices
    v32 = body32(betas.float(), pose.float()).vertices
    assert (v64 - v32.double()).abs().max() < 1e-5


def test_batches_are_independent(body64):
    betas, pose = random_betas(4), random_pose(4)
    full = body64(betas, pose).vertices
    one = body64(betas[2:3], pose[2:3]).vertices
    torch.testing.assert_close(full[2:3], one, atol=1e-12, rtol=0)


def test_pose_layouts_and_short_betas(body64):
    betas, pose = random_betas(2), random_pose(2)
    a = body64(betas, pose).vertices
    b = body64(betas, pose.reshape(2, 72)).vertices
    torch.testing.assert_close(a, b)
    c = body64(betas[:, :3], pose).vertices
    d = body64(torch.cat([betas[:, :3], torch.zeros(2, 7, dtype=torch.float64)], 1), pose).vertices
    torch.testing.assert_close(c, d)


def test_vertex_transforms_are_homogeneous(body64):
    out = body64(random_betas(1), random_pose(1))
    T = out.vertex_transforms
    assert T.shape == (1, body64.num_vertices, 4, 4)
    assert torch.all(T[..., 3, :3] == 0) and torch.all(T[..., 3, 3] == 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(body64):
    betas, pose = random_betas(2), random_pose(2)
    cpu = body64(betas, pose).vertices
    gpu = body64.to("cuda")(betas.cuda(), pose.cuda()).vertices.cpu()
    body64.to("cpu")
    torch.testing.assert_close(cpu, gpu)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("pose_shape", [(2, 71), (2, 24, 4), (2, 23, 3), (72,)])
def test_wrong_pose_shape(body64, pose_shape):
    with pytest.raises(ValueError, match="pose must have shape"):
        body64(random_betas(2), torch.zeros(pose_shape, dtype=torch.float64))


def test_wrong_betas_shape(body64):
    with pytest.raises(ValueError, match="betas must have shape"):
        body64(torch.zeros(3, 10, dtype=torch.float64), random_pose(2))
    with pytest.raises(ValueError, match="betas must have shape"):
        body64(torch.zeros(2, 11, dtype=torch.float64), random_pose(2))


def test_nan_in_pose(body64):
    pose = random_pose(2)
    pose[1, 5, 0] = float("nan")
    with pytest.raises(ValueError, match="pose contains 1 NaN"):
        body64(random_betas(2), pose)


def test_wrong_dtype(body64):
    with pytest.raises(TypeError, match="float32 but the body model is torch.float64|dtype torch.float32"):
        body64(random_betas(2).float(), random_pose(2).float())
    with pytest.raises(TypeError, match="floating-point"):
        body64(torch.zeros(2, 10, dtype=torch.long), random_pose(2))


def test_displacements_of_another_topology(body64):
    with pytest.raises(ValueError, match="displacements must have shape"):
        body64(random_betas(1), random_pose(1), displacements=torch.zeros(1, 6890, 3, dtype=torch.float64))


def test_unknown_body_name():
    with pytest.raises(FileNotFoundError, match="openbody-7k"):
        load_body("openbody-13k")


def test_npz_without_smpl_keys(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, v_template=np.zeros((10, 3)))
    with pytest.raises(BodyFileError, match="lacks the SMPL keys"):
        load_body(p)


def test_truncated_npz(tmp_path):
    src = (config.data_path("body") / "openbody-2k.npz").read_bytes()
    p = tmp_path / "cut.npz"
    p.write_bytes(src[: len(src) // 2])
    with pytest.raises(BodyFileError, match="truncated or corrupt"):
        load_body(p)


def test_truncated_pickle(tmp_path, body64):
    p = tmp_path / "model.pkl"
    body64.export_smpl_pickle(p)
    q = tmp_path / "cut.pkl"
    q.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(BodyFileError, match="truncated or corrupt"):
        load_body(q)


def test_changed_arrays_fail_the_content_hash(tmp_path):
    z = dict(np.load(config.data_path("body") / "openbody-2k.npz"))
    z["v_template"] = z["v_template"] + np.float32(0.001)
    p = tmp_path / "edited.npz"
    np.savez(p, **z)
    with pytest.raises(BodyFileError, match="content hash mismatch"):
        load_body(p)


class _Evil:
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned > /tmp/cape_lite_pwned",))


def test_pickle_that_imports_something_unexpected_is_refused(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match="refusing to load posix.system|refusing to load os.system"):
        load_body(p)


def test_pickle_roundtrip_keeps_the_model(tmp_path, body64):
    p = tmp_path / "model.pkl"
    body64.export_smpl_pickle(p)
    again = load_body(p, dtype=torch.float64)
    betas, pose = random_betas(2), random_pose(2)
    torch.testing.assert_close(again(betas, pose).vertices, body64(betas, pose).vertices, atol=1e-12, rtol=0)


def _chumpy_like_pickle(body) -> bytes:
    """A pickle laid out like the real SMPL files: Python-2 protocol, chumpy.ch.Ch objects for
    some arrays and a scipy csc_matrix J_regressor, built without chumpy installed."""
    import scipy.sparse as sp
    import types, sys
    d = body.smpl_dict()
    ch = types.ModuleType("chumpy.ch")

    class Ch:  # stands in for chumpy.ch.Ch at pickling time
        def __init__(self, x):
            self.x = x

        def __reduce__(self):
            return (copyreg_reconstructor, (Ch, object, None), {"x": self.x, "_dirty_vars": set()})
    import copyreg
    copyreg_reconstructor = copyreg._reconstructor
    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch.Ch = Ch
    sys.modules["chumpy"] = types.ModuleType("chumpy")
    sys.modules["chumpy.ch"] = ch
    try:
        d["shapedirs"] = Ch(d["shapedirs"])
        d["v_template"] = Ch(d["v_template"])
        d["J_regressor"] = sp.csc_matrix(d["J_regressor"])
        d["bs_style"] = "lbs"
        return pickle.dumps(d, protocol=2)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def test_chumpy_style_smpl_pickle_loads_without_chumpy(tmp_path, body64):
    p = tmp_path / "SMPL_NEUTRAL.pkl"
    p.write_bytes(_chumpy_like_pickle(body64))
    again = load_body(p, dtype=torch.float64)
    betas, pose = random_betas(2), random_pose(2)
    torch.testing.assert_close(again(betas, pose).vertices, body64(betas, pose).vertices, atol=1e-12, rtol=0)


def test_shipped_files_carry_metadata_and_licence():
    for name in ("openbody-7k", "openbody-2k"):
        b = load_body(name)
        m = b.meta
        raw = dict(np.load(config.data_path("body") / f"{name}.npz"))
        assert len(m["content_hash"]) == 64 and m["content_hash"] == body_content_hash(raw)
        assert "CC0" in m["licence"] and "anny" in m["sources"]
        st = m["stats"]
        assert st["mesh"]["watertight"] and st["mesh"]["edge_manifold"]
        assert st["mesh"]["degenerate_faces"] == 0 and st["mesh"]["flipped_faces"] == 0
        assert st["mesh"]["euler_characteristic"] == 2
        assert st["clothed_region_share"] >= 0.55
        assert b.part_labels is not None and len(np.unique(b.part_labels)) == 10


def test_shipped_meshes_are_closed_2_manifold_and_consistent():
    import trimesh
    for name, (lo, hi) in {"openbody-7k": (6500, 7300), "openbody-2k": (1800, 2200)}.items():
        b = load_body(name)
        m = trimesh.Trimesh(b.v_template.numpy(), b.faces.numpy(), process=False)
        assert lo <= b.num_vertices <= hi
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0
        assert m.area_faces.min() > 1e-9


def test_body_is_smpl_like(body7k):
    v = body7k.v_template
    height = (v[:, 1].max() - v[:, 1].min()).item()
    assert 1.5 < height < 1.9                      # metres, y up
    J = body7k.J_regressor @ v
    assert J[16, 0] > 0 and J[17, 0] < 0            # subject's left = +x
    assert abs(J[20, 1] - J[16, 1]) < 0.03          # T-pose: wrists level with shoulders
    nose_z = v[body7k.part_labels == 0][:, 2].max()
    back_z = v[body7k.part_labels == 0][:, 2].min()
    assert nose_z > abs(back_z) * 0.5 and nose_z > 0  # the face looks along +z
    W = body7k.weights
    torch.testing.assert_close(W.sum(1), torch.ones(body7k.num_vertices), atol=1e-5, rtol=0)
    R = body7k.J_regressor
    assert (R >= 0).all()
    torch.testing.assert_close(R.sum(1), torch.ones(24), atol=1e-5, rtol=0)


def test_betas_are_standardised(body7k):
    """β ~ N(0, 1): one unit of β1 moves the body by about one std of stature."""
    b = torch.zeros(1, 10)
    h = lambda v: (v[0, :, 1].max() - v[0, :, 1].min()).item()
    tall = body7k(b + torch.tensor([[1.0] + [0] * 9]), torch.zeros(1, 72)).vertices
    base = body7k(b, torch.zeros(1, 72)).vertices
    assert 0.02 < h(tall) - h(base) < 0.15


def test_missing_file_is_reported_as_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="body file not found: .*SMPL_NEUTRAL.pkl"):
        load_body(tmp_path / "SMPL_NEUTRAL.pkl")
    (tmp_path / "models").mkdir()
    with pytest.raises(BodyFileError, match="is a folder"):
        load_body(tmp_path / "models")


def test_dtype_strings_and_default_betas(body64):
    b = load_body("openbody-2k", dtype="float64")
    assert b.dtype == torch.float64
    with pytest.raises(ValueError, match="dtype must be"):
        load_body("openbody-2k", dtype="int8")
    out = body64(None, random_pose(2))
    torch.testing.assert_close(out.vertices, body64(torch.zeros(2, 10, dtype=torch.float64), random_pose(2)).vertices)


def test_forward_is_lbs_of_the_canonical_mesh_and_unskin_inverts_it():
    """The forward's planar skinning and the per-vertex functions are one computation: posing the
    forward's own canonical mesh (blend shapes and displacements included) with lbs() gives its
    vertices, and unskin() with the same transforms gives the canonical mesh back."""
    from cape_lite.body.lbs import blend_transforms, lbs, rigid_transforms, unskin
    from cape_lite.mesh.geometry import rodrigues
    body = load_body("openbody-2k", dtype=torch.float64)
    betas, pose = random_betas(2, seed=3), random_pose(2, seed=4)
    disp = 0.01 * torch.randn(2, body.num_vertices, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    out = body(betas, pose, displacements=disp)
    _, A = rigid_transforms(rodrigues(pose.reshape(2, 24, 3)), body.rest_joints(betas), body.parents)
    torch.testing.assert_close(lbs(out.canonical_vertices, body.weights, A), out.vertices, rtol=0, atol=1e-12)
    torch.testing.assert_close(unskin(out.vertices, blend_transforms(body.weights, A)), out.canonical_vertices,
                               rtol=0, atol=1e-10)
