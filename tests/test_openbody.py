"""The open-body builder's mesh tools, on small meshes (no anny needed)."""
import numpy as np
import trimesh

from cape_lite.body.openbody import barycentric_transfer, smooth_labels
from cape_lite.mesh.remesh import collapse_flipped_faces, flipped_faces, mesh_report, repair_flipped_faces


def test_barycentric_transfer_reproduces_linear_fields():
    sphere = trimesh.creation.icosphere(3)
    pts = trimesh.sample.sample_surface(sphere, 200, seed=0)[0]
    idx, w = barycentric_transfer(sphere.vertices, sphere.faces, pts)
    np.testing.assert_allclose(w.sum(1), 1.0)
    field = sphere.vertices @ np.array([1.0, -2.0, 0.5]) + 3.0
    got = (field[idx] * w).sum(1)
    # the closest point lies on the flat triangle, so a linear field is exact there
    closest = (sphere.vertices[idx] * w[..., None]).sum(1)
    np.testing.assert_allclose(got, closest @ np.array([1.0, -2.0, 0.5]) + 3.0, atol=1e-10)


def test_smooth_labels_removes_isolated_vertices():
    sphere = trimesh.creation.icosphere(3)
    labels = (sphere.vertices[:, 1] > 0).astype(int)
    noisy = labels.copy()
    noisy[np.arange(0, len(labels), 37)] ^= 1
    out = smooth_labels(np.eye(2)[noisy], sphere.faces, iterations=3)
    assert (out != labels).mean() < 0.02 < (noisy != labels).mean()


def test_flipped_face_is_found_and_repaired():
    sphere = trimesh.creation.icosphere(2)
    F = sphere.faces.copy()
    F[5] = F[5][[0, 2, 1]]  # turn one triangle inside out: the mesh is no longer consistent
    assert list(flipped_faces(sphere.vertices, F, sphere)) == [5]
    F2, survivors = collapse_flipped_faces(sphere.vertices, F, sphere)
    assert len(flipped_faces(sphere.vertices[survivors], F2, sphere)) == 0


def test_edge_flip_repair_leaves_a_good_mesh_alone():
    sphere = trimesh.creation.icosphere(2)
    F, n = repair_flipped_faces(sphere.vertices, sphere.faces, sphere)
    assert n == 0 and (F == sphere.faces).all()  # nothing to do on a good mesh


def test_mesh_report_of_a_good_and_a_broken_mesh():
    s = trimesh.creation.icosphere(2)
    rep = mesh_report(s.vertices, s.faces, s)
    assert rep["watertight"] and rep["edge_manifold"] and rep["euler_characteristic"] == 2
    assert rep["flipped_faces"] == 0 and rep["degenerate_faces"] == 0
    holed = mesh_report(s.vertices, s.faces[1:])
    assert not holed["watertight"] and not holed["edge_manifold"]


def test_shape_space_stage_recovers_a_planted_basis():
    """Stage 3 on synthetic shapes: templates = mean + Σ β_i d_i exactly → the PCA explains all,
    betas come out standardised (std 1), and the signs follow the phenotypes."""
    import torch
    from cape_lite.body.openbody_build import Shapes, shape_space
    rng = np.random.default_rng(0)
    S, N = 200, 30
    mean = rng.normal(size=(N, 3))
    basis = np.linalg.qr(rng.normal(size=(N * 3, 4)))[0].T * np.array([[3.0], [2.0], [1.0], [0.5]])
    beta = rng.normal(size=(S, 4))
    T = mean + (beta @ basis).reshape(S, N, 3)
    phen = {"height": torch.as_tensor(beta[:, 0]), "gender": torch.as_tensor(-beta[:, 1]),
            "weight": torch.as_tensor(beta[:, 2])}
    sp_ = shape_space(Shapes(T, None, None, None, phen), n_betas=4)
    assert sp_.explained > 1 - 1e-9 and sp_.reconstruction_mm < 1e-6
    np.testing.assert_allclose(sp_.betas.std(0, ddof=1), 1, atol=1e-9)
    assert sp_.shapedirs.shape == (N, 3, 4)
    # β1 correlates positively with height, β2 with the phenotype's 'gender' (planted with a minus sign)
    assert np.corrcoef(sp_.betas[:, 0], phen["height"])[0, 1] > 0.99
    assert np.corrcoef(sp_.betas[:, 1], phen["gender"])[0, 1] > 0.99


def test_held_out_plan_is_deterministic_and_disjoint():
    from cape_lite.body.openbody import BuildParams
    from cape_lite.body.openbody_build import held_out_plan
    p = BuildParams(n_shapes=50, n_poses=200)
    a = held_out_plan(p, np.random.default_rng(3))
    b = held_out_plan(p, np.random.default_rng(3))
    train, test, poses, shapes = a
    assert not set(train) & set(test) and len(train) + len(test) == 50 and len(test) == 10
    assert poses.shape == (300, 24, 3) and shapes.max() < 50
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
