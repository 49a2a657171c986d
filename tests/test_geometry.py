import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cape_lite.mesh.geometry import mesh_edges, rodrigues, rotation_to_axis_angle, vertex_normals


def _aa(n, seed=0):
    rng = np.random.default_rng(seed)
    aa = rng.normal(size=(n, 3))
    aa /= np.linalg.norm(aa, axis=1, keepdims=True)
    aa *= rng.uniform(0, np.pi, (n, 1))
    return aa


def test_rodrigues_matches_scipy():
    aa = _aa(500)
    R = rodrigues(torch.as_tensor(aa)).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)


def test_rodrigues_small_and_zero_angles():
    aa = np.array([[0.0, 0, 0], [1e-9, 0, 0], [0, 1e-5, 2e-5]])
    R = rodrigues(torch.as_tensor(aa)).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa).as_matrix(), atol=1e-14)


def test_rotation_to_axis_angle_matches_scipy_including_pi():
    aa = _aa(500, seed=1)
    aa[:5] = aa[:5] / np.linalg.norm(aa[:5], axis=1, keepdims=True) * np.pi  # angle exactly π
    R = Rotation.from_rotvec(aa).as_matrix()
    got = rotation_to_axis_angle(torch.as_tensor(R)).numpy()
    # compare as rotations (at π, v and −v are the same rotation)
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), R, atol=1e-10)
    np.testing.assert_allclose(got[5:], Rotation.from_matrix(R[5:]).as_rotvec(), atol=1e-9)


def test_rodrigues_gradient_at_zero_is_finite_and_correct():
    aa = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rodrigues, (aa,))
    aa = torch.as_tensor(_aa(4), dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(rodrigues, (aa,))


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        rodrigues(torch.zeros(4, 4))
    with pytest.raises(ValueError, match=r"3, 3"):
        rotation_to_axis_angle(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        mesh_edges(np.zeros((4, 4), dtype=int))


def test_vertex_normals_of_a_cube_point_outwards():
    import trimesh
    cube = trimesh.creation.box()
    v = torch.as_tensor(cube.vertices)[None]
    n = vertex_normals(v, torch.as_tensor(cube.faces))[0]
    assert (torch.sum(n * v[0], dim=1) > 0).all()
    np.testing.assert_allclose(n.norm(dim=1).numpy(), 1.0)


def test_mesh_edges_of_a_tetrahedron():
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    e = mesh_edges(f)
    assert e.shape == (6, 2) and (e[:, 0] < e[:, 1]).all()
