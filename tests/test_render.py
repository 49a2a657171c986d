"""cape_lite.fit.render: camera, hard rasteriser, soft silhouette (forward, gradients, culling)."""
import math

import numpy as np

import pytest
import torch

from cape_lite import load_body
from cape_lite.fit.render import (
    Camera, RenderError, mask_iou, rasterize, render_mask, render_silhouette, soft_silhouette,
    soft_silhouette_dense)


@pytest.fixture(scope="module")
def body():
    return load_body("openbody-2k")


@pytest.fixture(scope="module")
def posed(body):
    torch.manual_seed(0)
    pose = torch.zeros(1, 72)
    pose[0, 16 * 3 + 2] = -0.9   # left shoulder down a little
    pose[0, 4 * 3] = 0.6         # left knee bent
    return body(None, pose).vertices


def test_camera_projects_the_centre_and_a_known_point():
    cam = Camera.front(1, (100, 200), focal=400.0, distance=5.0)
    uv, z = cam.project(torch.tensor([[[0.0, 0.0, 0.0], [0.5, 1.0, 0.0]]]))
    assert torch.allclose(uv[0, 0], torch.tensor([100.0, 50.0]))
    # y up in the world is up in the image (smaller row); x right stays right
    assert torch.allclose(uv[0, 1], torch.tensor([100 + 400 * 0.5 / 5, 50 - 400 * 1.0 / 5]))
    assert torch.allclose(z, torch.tensor([[5.0, 5.0]]))
    cam2 = Camera.front(1, (64, 64), yaw=math.pi / 2)
    _, z2 = cam2.project(torch.tensor([[[1.0, 0.0, 0.0]]]))   # turned 90°: +x comes towards the camera
    assert abs(float(z2) - 3.0) < 1e-5


def test_hard_rasteriser_square_and_depth():
    # a square from (2, 2) to (10, 6) in pixels: pixel centres 2.5…9.5 × 2.5…5.5 → 8 × 4 pixels
    v = torch.tensor([[[2.0, 2.0], [10.0, 2.0], [10.0, 6.0], [2.0, 6.0]]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    m, d = rasterize(v, torch.full((1, 4), 2.5), f, (12, 16))
    assert int(m.sum()) == 32 and bool(m[0, 2:6, 2:10].all())
    assert torch.allclose(d[m], torch.tensor(2.5))
    assert torch.isinf(d[~m]).all()


def test_hard_rasteriser_keeps_the_nearest_triangle():
    v = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0]] * 2])
    f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    _, d = rasterize(v, torch.tensor([[3.0, 3.0, 3.0, 2.0, 2.0, 2.0]]), f, (8, 8))
    assert float(d[0, 1, 1]) == pytest.approx(2.0)


def test_perspective_correct_depth(body):
    cam = Camera.front(1, (64, 64), focal=128.0, distance=4.0, yaw=0.7)   # a slanted plane
    v = torch.tensor([[[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    m, d = render_mask(cam, v, f)
    # cast the ray of each covered pixel and intersect it with the plane z = 0 in the world
    i, j = torch.nonzero(m[0], as_tuple=True)
    dirs = torch.stack([(j + 0.5 - 32) / 128, (i + 0.5 - 32) / 128, torch.ones_like(i, dtype=torch.float32)], -1)
    R, t = cam.R[0], cam.t[0]
    o = -R.T @ t                                   # camera centre in the world
    dw = dirs @ R                                  # ray directions in the world (R^T d)
    s = -o[2] / dw[:, 2]
    assert torch.allclose(d[0][m[0]], s, rtol=1e-4)


def test_soft_silhouette_tends_to_the_hard_mask(body, posed):
    cam = Camera.front(1, (64, 64), focal=128.0, distance=4.0)
    hard, _ = render_mask(cam, posed, body.faces)
    ious = [float(mask_iou(render_silhouette(cam, posed, body.faces, sigma=s), hard)) for s in (1e-3, 1e-4, 1e-5, 1e-7)]
    assert all(a < b for a, b in zip(ious, ious[1:])), ious
    assert ious[-1] > 0.98, ious
    soft = render_silhouette(cam, posed, body.faces, sigma=1e-7)
    assert float(soft.min()) >= 0 and float(soft.max()) <= 1


def test_culled_equals_dense(body, posed):
    cam = Camera.front(1, (40, 40), focal=80.0, distance=4.0)
    uv, _ = cam.project(posed)
    for sigma in (1e-3, 1e-4):
        a = soft_silhouette(uv, body.faces, (40, 40), sigma=sigma, tile=4)
        b = soft_silhouette_dense(uv, body.faces, (40, 40), sigma=sigma, tile=8)
        assert float((a - b).abs().max()) < 1e-4
        u1, u2 = uv.clone().requires_grad_(), uv.clone().requires_grad_()
        w = torch.rand(1, 40, 40, generator=torch.Generator().manual_seed(1))
        (soft_silhouette(u1, body.faces, (40, 40), sigma=sigma) * w).sum().backward()
        (soft_silhouette_dense(u2, body.faces, (40, 40), sigma=sigma) * w).sum().backward()
        assert torch.allclose(u1.grad, u2.grad, atol=1e-3 * float(u2.grad.abs().max()))


def test_chunking_and_tiles_do_not_change_the_result(body, posed):
    cam = Camera.front(1, (48, 48), focal=96.0, distance=4.0)
    uv, _ = cam.project(posed)
    ref = soft_silhouette(uv, body.faces, (48, 48), tile=4)
    for tile, chunk in ((1, 1 << 21), (8, 1 << 21), (4, 999)):
        out = soft_silhouette(uv, body.faces, (48, 48), tile=tile, chunk=chunk)
        assert float((out - ref).abs().max()) < 1e-5


def test_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(0)
    v = (torch.rand(1, 5, 2, generator=g, dtype=torch.float64) * 10 + 1).requires_grad_()
    f = torch.tensor([[0, 1, 2], [2, 3, 4], [0, 3, 4]])

    def fn(x):
        return soft_silhouette(x, f, (12, 12), sigma=2e-2, tile=4, cull_eps=1e-12)
    assert torch.autograd.gradcheck(fn, (v,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradient_through_the_camera_matches_finite_differences(body, posed):
    b64 = body.double()
    v = posed.double()
    cam = Camera.front(1, (32, 32), focal=64.0, distance=4.0, dtype=torch.float64)
    target = render_mask(cam, v + torch.tensor([0.05, -0.03, 0.0], dtype=torch.float64), b64.faces)[0].double()
    tr = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)

    def loss(t):
        return ((render_silhouette(cam, v + t[:, None], b64.faces, sigma=1e-3) - target) ** 2).sum()
    loss(tr).backward()
    h = 1e-5
    for k in range(3):
        e = torch.zeros(1, 3, dtype=torch.float64)
        e[0, k] = h
        fd = (loss(tr.detach() + e) - loss(tr.detach() - e)) / (2 * h)
        assert float(fd) == pytest.approx(float(tr.grad[0, k]), rel=1e-4, abs=1e-4)
    body.float()


def test_batched_equals_one_by_one(body, posed):
    cams = Camera.front(2, (32, 32), focal=64.0, distance=torch.tensor(4.0).item(), yaw=torch.tensor([0.0, 0.8]))
    v = posed.expand(2, -1, -1)
    both = render_silhouette(cams, v, body.faces)
    for i in range(2):
        one = Camera(cams.focal[i:i + 1], cams.center[i:i + 1], cams.R[i:i + 1], cams.t[i:i + 1], cams.size)
        assert torch.allclose(both[i], render_silhouette(one, v[i:i + 1], body.faces)[0], atol=1e-6)


def test_backface_culling_keeps_the_hard_silhouette(body, posed):
    cam = Camera.front(1, (64, 64), focal=128.0, distance=4.0)
    hard, _ = render_mask(cam, posed, body.faces)
    soft_all = render_silhouette(cam, posed, body.faces, sigma=1e-7)
    soft_front = render_silhouette(cam, posed, body.faces, sigma=1e-7, cull_backfaces=True)
    assert float(mask_iou(soft_front, hard)) > 0.97
    assert float(mask_iou(soft_front, soft_all)) > 0.98


def test_bad_input(body, posed):
    cam = Camera.front(1, (32, 32))
    with pytest.raises(RenderError, match="sees nothing"):
        render_silhouette(cam, posed + torch.tensor([0.0, 0.0, 10.0]), body.faces)   # behind the camera
    with pytest.raises(RenderError, match="sees nothing"):
        render_silhouette(cam, posed + torch.tensor([50.0, 0.0, 0.0]), body.faces)   # off to the side
    with pytest.raises(RenderError, match="NaN"):
        render_silhouette(cam, posed * float("nan"), body.faces)
    with pytest.raises(RenderError, match=r"\(B, N, 3\)"):
        render_silhouette(cam, posed[0], body.faces)
    with pytest.raises(RenderError, match="cameras"):
        render_silhouette(cam, posed.expand(2, -1, -1), body.faces)
    uv = torch.rand(1, 3, 2) * 8
    with pytest.raises(RenderError, match="outside"):
        soft_silhouette(uv, torch.tensor([[0, 1, 3]]), (8, 8))
    with pytest.raises(RenderError, match="sigma"):
        soft_silhouette(uv, torch.tensor([[0, 1, 2]]), (8, 8), sigma=0.0)
    with pytest.raises(RenderError, match="size"):
        soft_silhouette(uv, torch.tensor([[0, 1, 2]]), (0, 8))
    with pytest.raises(RenderError, match="integer"):
        soft_silhouette(uv, torch.tensor([[0.0, 1.0, 2.0]]), (8, 8))
    with pytest.raises(RenderError, match="focal"):
        Camera(torch.zeros(1, 2), torch.zeros(1, 2), torch.eye(3)[None], torch.zeros(1, 3), (8, 8))
    with pytest.raises(RenderError, match="shapes"):
        mask_iou(torch.zeros(1, 4, 4), torch.zeros(1, 4, 5))


def test_closeup_has_a_known_metric_scale_and_whole_mesh():
    # a 10 cm × 10 cm square seen face-on in a 20 cm picture fills the middle half of each side
    from cape_lite.viz import closeup, render_closeups
    xs = np.linspace(-0.05, 0.05, 11)
    X, Y = np.meshgrid(xs, xs)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(121).reshape(11, 11)
    f = np.concatenate([np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], 1),
                        np.stack([idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)])
    img = closeup(v, f, (0, 0, 0), radius=0.1, view="front", size=120, supersample=2)
    assert img.shape == (120, 120, 3) and img.dtype == np.uint8
    covered = (img < 245).any(axis=2)
    rows, cols = np.where(covered)
    assert abs(rows.min() - 30) <= 3 and abs(rows.max() - 90) <= 3 and abs(cols.min() - 30) <= 3 and abs(cols.max() - 90) <= 3
    hot = closeup(v, f, (0, 0, 0), 0.1, "front", values=np.full(121, 20.0), clim=(0, 20), size=60, supersample=1)
    assert (hot[30, 30].astype(int)[0] - hot[30, 30].astype(int)[2]) > 60, "values at the top of clim are red"
    with pytest.raises(ValueError, match="clim"):
        closeup(v, f, (0, 0, 0), values=np.zeros(121))
    with pytest.raises(ValueError, match="view"):
        closeup(v, f, (0, 0, 0), view="sideways")
    pic = render_closeups([v, v], f, [(0, 0, 0)] * 2, radius=0.1, titles=["a", "b"], size=80)
    assert pic.pil.size[0] >= 160
    # rows of panels, faces per mesh, values on one scale with a colour bar per row that has them
    grid = render_closeups([v, v, v, v], [f] * 4, [(0, 0, 0)] * 4, radius=0.1, titles=list("abcd"), size=80, ncols=2,
                           values=[None, None, np.full(121, 10.0), None], clim=(0, 20), row_labels=["shading", "mm"])
    w, h = grid.pil.size
    assert h >= 160 and w >= 160 and h > pic.pil.size[1] * 1.6, "two rows are about twice one row's height"
    with pytest.raises(ValueError, match="row labels"):
        render_closeups([v, v], f, [(0, 0, 0)] * 2, radius=0.1, ncols=1, row_labels=["one"])
    with pytest.raises(ValueError, match="ncols"):
        render_closeups([v, v], f, [(0, 0, 0)] * 2, radius=0.1, ncols=3)
    # one face array given as a nested list is still one array for all meshes
    listed = render_closeups([v, v], f.tolist(), [(0, 0, 0)] * 2, radius=0.1, titles=["a", "b"], size=80)
    assert listed.pil.size == pic.pil.size


def test_vtk_titles_draw_the_bars_of_a_magnitude():
    """VTK's text renderer drops the ASCII bar: a title "|ΔD|" must still show its bars (drawn as
    U+2223), or a panel of lengths reads as one of vectors."""
    import trimesh
    from cape_lite.viz import _vtk_text, render_meshes
    assert _vtk_text("|ΔD| (mm)") == "\u2223ΔD\u2223 (mm)" and _vtk_text(3) == "3"
    m = trimesh.creation.icosphere(1)

    def title_ink(title):
        img = np.asarray(render_meshes([m.vertices], m.faces, titles=[title], window_size=(240, 160)).pil.convert("L"))
        return int((img[:24] < 128).sum())         # dark pixels in the title strip
    assert title_ink("|||") > title_ink(" ") + 20
