import numpy as np
import pytest

from cape_lite import load_body
from cape_lite.mesh.geometry import mesh_edges
from cape_lite.mesh.graph import adjacency
from cape_lite.mesh.topology import MeshTopology, topology

TETRA = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [0, 2, 3]])


def test_tetrahedron():
    t = MeshTopology(TETRA)
    assert t.num_vertices == 4
    assert t.edges.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert (t.edge_face_counts == 2).all()  # closed: every edge between two faces
    assert (t.degree == 3).all()
    W = t.adjacency.toarray()
    assert (W == W.T).all() and np.trace(W) == 0 and W.sum() == 12
    assert all(len(nb) == 4 for nb in t.neighbours(1))
    assert [nb.tolist() for nb in t.neighbours(0)] == [[0], [1], [2], [3]]


def test_open_strip_counts_boundary_edges_and_rings():
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    t = MeshTopology(faces)
    assert sorted(t.edge_face_counts.tolist()) == [1, 1, 1, 1, 1, 2, 2]
    assert t.neighbours(1)[0].tolist() == [0, 1, 2]
    assert t.neighbours(2)[0].tolist() == [0, 1, 2, 3, 4]


def test_cached_once_per_face_array_and_callers_agree():
    body = load_body("openbody-2k")
    f = body.faces.numpy()
    assert topology(f) is topology(f.copy()) is body.topology
    np.testing.assert_array_equal(mesh_edges(body.faces), body.topology.edges)
    assert (adjacency(f) != body.topology.adjacency).nnz == 0
    # the caller's array is neither changed nor frozen
    assert f.flags.writeable
    e = mesh_edges(f)
    e[0, 0] = -1  # a copy: the cache is untouched
    assert body.topology.edges[0, 0] >= 0


def test_bad_faces():
    with pytest.raises(ValueError, match=r"\(F, 3\) integer"):
        MeshTopology(np.zeros((3, 4), int))
    with pytest.raises(ValueError, match=r"\(F, 3\) integer"):
        MeshTopology(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="num_vertices is 2"):
        MeshTopology(TETRA, num_vertices=2)
    with pytest.raises(ValueError, match="rings"):
        MeshTopology(TETRA).neighbours(-1)
