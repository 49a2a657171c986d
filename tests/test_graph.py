import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh

from cape_lite import load_body
from cape_lite.mesh.graph import (
    ChebConv, MeshGraphError, Pool, ResBlock, Unpool, adjacency, check_mesh, laplacian, scaled_laplacian)
from cape_lite.mesh.mesh_sampling import mesh_sampling
from conftest import require


@pytest.fixture(scope="module")
def body2k():
    b = load_body("openbody-2k", dtype=torch.float64)
    return b.v_template.numpy(), b.faces.numpy()


@pytest.fixture(scope="module")
def sampling(body2k, tmp_path_factory):
    v, f = body2k
    return mesh_sampling(v, f, factors=(2, 2, 2), cache=tmp_path_factory.mktemp("sampling"))


def test_laplacian_is_symmetric_psd_with_spectrum_in_0_2(body2k):
    v, f = body2k
    L = laplacian(f, len(v))
    assert abs(L - L.T).max() < 1e-12
    ev = np.linalg.eigvalsh(L.toarray())
    assert ev.min() > -1e-10 and ev.max() < 2 + 1e-10
    assert abs(ev.min()) < 1e-10  # one connected mesh: a single zero eigenvalue
    assert ev[1] > 1e-6
    Lt = scaled_laplacian(f, len(v))
    assert abs((Lt - (L - sp.eye(len(v)))).toarray()).max() < 1e-12


def test_adjacency_is_symmetric_binary(body2k):
    v, f = body2k
    W = adjacency(f, len(v))
    assert abs(W - W.T).max() == 0 and set(np.unique(W.data)) == {1.0}
    assert W.diagonal().sum() == 0


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_chebconv_equals_pyg(body2k, K):
    tg = require("torch_geometric", "test")
    from torch_geometric.nn import ChebConv as PygChebConv
    v, f = body2k
    N = len(v)
    ours = ChebConv(7, 5, K, faces=f, num_vertices=N).double()
    ref = PygChebConv(7, 5, K, normalization="sym").double()
    with torch.no_grad():
        for k in range(K):
            ref.lins[k].weight.copy_(ours.weight[k].T)
        ref.bias.copy_(torch.randn(5, dtype=torch.float64))
        ours.bias.copy_(ref.bias)
    W = adjacency(f, N).tocoo()
    edge_index = torch.as_tensor(np.vstack([W.row, W.col]), dtype=torch.long)
    x = torch.randn(3, N, 7, dtype=torch.float64)
    y = ours(x)
    y_ref = torch.stack([ref(x[i], edge_index, lambda_max=2.0) for i in range(3)])
    assert (y - y_ref).abs().max().item() < 1e-5
    assert tg is not None


def test_chebconv_float32_and_gradcheck():
    mesh = trimesh.creation.icosphere(1)
    conv = ChebConv(2, 3, 3, faces=mesh.faces, num_vertices=len(mesh.vertices)).double()
    x = torch.randn(2, len(mesh.vertices), 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(conv, (x,))
    y32 = conv.float()(x.detach().float())
    assert y32.dtype == torch.float32 and torch.allclose(y32.double(), conv.double()(x.detach()), atol=1e-5)


def test_chebconv_k_hop_receptive_field():
    mesh = trimesh.creation.icosphere(2)
    n = len(mesh.vertices)
    for K in (1, 2, 3):
        conv = ChebConv(1, 1, K, faces=mesh.faces, num_vertices=n, bias=False).double()
        x = torch.zeros(1, n, 1, dtype=torch.float64)
        x[0, 0, 0] = 1.0
        reach = (conv(x)[0, :, 0].abs() > 0).numpy()
        A = (adjacency(mesh.faces, n) + sp.eye(n)).toarray() > 0
        hops = np.linalg.matrix_power(A.astype(int), K - 1)[0] > 0
        assert (reach == hops).all()


def test_sampling_keeps_original_vertices_and_halves(sampling, body2k):
    v, f = body2k
    sizes = sampling.sizes
    assert sizes[0] == len(v) and all(abs(sizes[i + 1] - sizes[i] / 2) < 0.03 * sizes[i] for i in range(3))
    level = v
    for k, D, vc in zip(sampling.kept, sampling.down, sampling.vertices[1:]):
        assert len(np.unique(k)) == len(k)
        np.testing.assert_array_equal(vc, level[k])  # kept vertices at their original positions
        Dd = D.toarray()
        assert set(np.unique(Dd)) <= {0.0, 1.0} and (Dd.sum(1) == 1).all()  # D only selects
        np.testing.assert_allclose(D @ level, vc)
        level = vc


def test_upsampling_is_barycentric_and_reproduces_linear_fields(sampling):
    a, c0 = np.array([0.3, -1.2, 2.0]), 0.7
    for l, U in enumerate(sampling.up):
        fine, coarse = sampling.vertices[l], sampling.vertices[l + 1]
        assert U.shape == (len(fine), len(coarse))
        assert (U.data >= 0).all() and np.allclose(np.asarray(U.sum(1)).ravel(), 1)
        assert (np.diff(U.indptr) <= 3).all()
        field = coarse @ a + c0                       # a linear field on the coarse mesh
        got = U @ field
        proj = U @ coarse                             # each fine vertex's point on the coarse mesh
        np.testing.assert_allclose(got, proj @ a + c0, atol=1e-9)
        # and at the fine vertices it is off by at most |a| · (distance to the coarse mesh)
        dist = np.linalg.norm(fine - proj, axis=1)
        assert (np.abs(got - (fine @ a + c0)) <= np.linalg.norm(a) * dist + 1e-9).all()
        kept = sampling.kept[l]
        np.testing.assert_allclose(got[kept], field, atol=1e-9)  # kept vertices map to themselves


def test_sampling_is_cached_by_content(body2k, tmp_path):
    v, f = body2k
    a = mesh_sampling(v, f, cache=tmp_path)
    b = mesh_sampling(v, f, cache=tmp_path)
    assert not a.from_cache and b.from_cache and b.sizes == a.sizes
    for x, y in zip(a.up, b.up):
        assert abs(x - y).max() == 0
    c = mesh_sampling(v + 1e-3, f, cache=tmp_path)  # another mesh: another key
    assert not c.from_cache and c.key != a.key
    (tmp_path / f"{a.key[:24]}.npz").write_bytes(b"not a zip")  # a damaged entry is rebuilt
    d = mesh_sampling(v, f, cache=tmp_path)
    assert not d.from_cache and d.sizes == a.sizes
    # an entry with invalid up-sampling weights (e.g. NaN from an older version) is rebuilt too
    z = dict(np.load(tmp_path / f"{a.key[:24]}.npz"))
    z["U0_data"] = z["U0_data"].copy()
    z["U0_data"][0] = np.nan
    np.savez(tmp_path / f"{a.key[:24]}.npz", **z)
    e = mesh_sampling(v, f, cache=tmp_path)
    assert not e.from_cache and np.isfinite(e.up[0].data).all()


def test_pool_unpool_shapes_and_gradients(sampling):
    x = torch.randn(2, sampling.sizes[0], 4, dtype=torch.float64, requires_grad=True)
    pool, unpool = Pool(sampling.down[0]), Unpool(sampling.up[0])
    y = unpool(pool(x))
    assert y.shape == x.shape
    assert torch.autograd.gradcheck(lambda t: unpool(pool(t)), (x[:1, :, :1].detach().clone().requires_grad_(),))
    torch.testing.assert_close(pool(x), x[:, torch.as_tensor(sampling.kept[0])])


@pytest.mark.parametrize("variant", ["full", "bottleneck", "affine"])
def test_resblock(sampling, variant):
    L = sampling.laplacians()[1]
    blk = ResBlock(4, 8, 2, L, variant=variant).double()
    x = torch.randn(3, sampling.sizes[1], 4, dtype=torch.float64)
    y = blk(x)
    assert y.shape == (3, sampling.sizes[1], 8)
    y.sum().backward()
    assert all(p.grad is not None for p in blk.parameters())
    if variant != "affine":
        assert isinstance(ResBlock(8, 8, 2, L, variant=variant).skip, torch.nn.Identity)
        assert not isinstance(blk.skip, torch.nn.Identity)  # 4 → 8 channels: a 1 × 1 projection


def test_resblock_full_is_two_convs_and_a_skip(sampling):
    L = sampling.laplacians()[1]
    blk = ResBlock(4, 4, 2, L, variant="full").double()
    x = torch.randn(2, sampling.sizes[1], 4, dtype=torch.float64)
    act = torch.nn.LeakyReLU(0.2)
    torch.testing.assert_close(blk(x), act(blk.conv2(act(blk.conv1(x))) + x))
    aff = ResBlock(4, 6, 2, L, variant="affine").double()
    torch.testing.assert_close(aff(x), torch.relu(aff.conv(x)) + aff.affine(x))
    assert aff.conv.bias is None and aff.affine.bias is None


# ------------------------------------------------------------------ bad input
def test_unreferenced_vertices_are_refused():
    m = trimesh.creation.icosphere(1)
    v = np.vstack([m.vertices, [[5.0, 5, 5]]])
    with pytest.raises(MeshGraphError, match="unreferenced"):
        check_mesh(v, m.faces)


def test_duplicate_vertices_are_refused():
    m = trimesh.creation.icosphere(1)
    v = np.vstack([m.vertices, m.vertices[:1]])
    f = m.faces.copy()
    f[0, 0] = len(m.vertices)  # one face uses the copy
    with pytest.raises(MeshGraphError, match="duplicate"):
        check_mesh(v, f)


def test_non_manifold_faces_are_refused():
    m = trimesh.creation.icosphere(1)
    v = np.vstack([m.vertices, [[0.0, 0, 2.0]]])
    a, b = m.faces[0][:2]
    f = np.vstack([m.faces, [[a, b, len(m.vertices)]]])  # a third face on edge (a, b)
    with pytest.raises(MeshGraphError, match="non-manifold"):
        check_mesh(v, f)
    with pytest.raises(MeshGraphError, match="non-manifold"):
        mesh_sampling(v, f, cache=False)


def test_feature_size_mismatch():
    m = trimesh.creation.icosphere(1)
    conv = ChebConv(3, 3, 2, faces=m.faces, num_vertices=len(m.vertices))
    with pytest.raises(ValueError, match="N = 7"):
        conv(torch.zeros(1, 7, 3))
    with pytest.raises(ValueError, match=r"\(B, N, F\)"):
        conv(torch.zeros(len(m.vertices), 3))
    for K in (1, 3):   # the wrong number of features per vertex is named, whatever the order
        with pytest.raises(ValueError, match="in_channels = 3 .* F = 5"):
            ChebConv(3, 3, K, faces=m.faces, num_vertices=len(m.vertices))(torch.zeros(2, len(m.vertices), 5))


def test_sampling_round_trips_through_arrays_without_decimating(body2k, tmp_path, monkeypatch):
    import cape_lite.mesh.mesh_sampling as sampling_mod
    from cape_lite.mesh.mesh_sampling import MeshSampling
    v, f = body2k
    a = mesh_sampling(v, f, cache=False)
    arrays = a.to_arrays()

    def no_decimation(*args, **kw):
        raise AssertionError("the decimation must not run")
    monkeypatch.setattr(sampling_mod, "_decimate_subset", no_decimation)
    b = MeshSampling.from_arrays(arrays, vertices=v, faces=f)
    assert b.sizes == a.sizes and all((x != y).nnz == 0 for x, y in zip(a.up, b.up))
    assert all(np.array_equal(x, y) for x, y in zip(a.faces, b.faces))
    with pytest.raises(ValueError, match="another mesh"):
        MeshSampling.from_arrays(arrays, vertices=v + 1e-3, faces=f)
    broken = dict(arrays)
    del broken["U0_data"]
    with pytest.raises(ValueError, match="lack"):
        MeshSampling.from_arrays(broken)


def test_chebconv_under_bf16_autocast(sampling):
    # torch has no bf16 sparse CSR product: the sparse step runs in the matrix's dtype
    conv = ChebConv(4, 5, 3, sampling.laplacians()[0]).float()
    x = torch.randn(2, sampling.sizes[0], 4, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x.bfloat16())
    y.float().sum().backward()
    ref = conv(x)
    assert torch.isfinite(y.float()).all() and (y.float() - ref).abs().max() < 0.1 * ref.abs().max()
