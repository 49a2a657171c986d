"""A pinhole camera, a hard rasteriser (masks and depth) and a differentiable soft silhouette,
in pure torch, batched, float32 (float64 for tests), on the CPU or CUDA.

Taught in ``notebooks/08_image_fitting.ipynb``. The soft silhouette follows SoftRas / pytorch3d:
for every pixel p and triangle f, a probability

    P(p, f) = sigmoid(−d(p, f) / σ),   d = ± (distance from p to f)²   (− inside, + outside)

with the squared distance measured in NDC units (the shorter image side spans [−1, 1], as in
pytorch3d; its default σ = 1e-4, SoftRas's 1e-5), and the silhouette aggregates them as
α(p) = 1 − ∏_f (1 − P(p, f)), computed as 1 − exp(Σ_f log σ(d/σ)) for stability.

Every pixel against every triangle (what pytorch3d's CPU rasteriser does) costs H·W·F; here a
triangle is paired only with the screen tiles its bounding box touches, widened by the distance
beyond which P < ``cull_eps``: that changes each pixel's α by less than ~F_near·cull_eps and costs
a few tiles per triangle. Pairs are processed in chunks, each under activation checkpointing
when a gradient is needed, so that memory stays bounded at any image size.

Conventions: the camera frame is OpenCV's (x right, y down, z forward, depth = z > 0); pixel
(i, j) (row i, column j) covers [j, j+1) × [i, i+1) and its centre is (j + ½, i + ½); images
are (B, H, W).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["Camera", "RenderError", "soft_silhouette", "soft_silhouette_dense", "rasterize", "render_silhouette",
           "render_mask", "mask_iou", "cull_distance_px"]


class RenderError(ValueError):
    """Bad input to the renderer (shapes, NaN, a camera that sees nothing)."""


# --------------------------------------------------------------------------------------
# the camera
# --------------------------------------------------------------------------------------

@dataclass
class Camera:
    """A batch of pinhole cameras. ``focal`` (B, 2) fx, fy in pixels; ``center`` (B, 2) cx, cy in
    pixels; ``R`` (B, 3, 3) and ``t`` (B, 3) world → camera (x_cam = R x + t, OpenCV axes);
    ``size`` (H, W). Build the usual one with :meth:`front`."""

    focal: torch.Tensor
    center: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    size: tuple

    def __post_init__(self):
        H, W = self.size
        if not (int(H) > 0 and int(W) > 0):
            raise RenderError(f"size must be (H, W) with positive integers, got {self.size}")
        self.size = (int(H), int(W))
        B = self.R.shape[0] if self.R.ndim == 3 else None
        for name, x, shp in (("focal", self.focal, (2,)), ("center", self.center, (2,)), ("R", self.R, (3, 3)),
                             ("t", self.t, (3,))):
            if x.ndim != len(shp) + 1 or tuple(x.shape[1:]) != shp or (B is not None and x.shape[0] != B):
                raise RenderError(f"camera {name} must have shape (B, {', '.join(map(str, shp))}) with one batch size B, "
                                  f"got {tuple(x.shape)}")
            if not torch.isfinite(x).all():
                raise RenderError(f"camera {name} contains NaN or inf")
        if (self.focal <= 0).any():
            raise RenderError("camera focal lengths must be positive")

    @property
    def batch(self) -> int:
        return self.R.shape[0]

    @staticmethod
    def front(batch: int = 1, size=(256, 256), focal: float = 500.0, distance: float = 4.0, yaw=0.0,
              dtype=torch.float32, device=None) -> "Camera":
        """Cameras on the +z side of the world origin looking at it (the body faces +z, y up),
        ``distance`` metres away, turned by ``yaw`` radians (float or (B,)) about the world's y
        axis; principal point at the image centre."""
        H, W = size
        yaw = torch.as_tensor(yaw, dtype=dtype, device=device).reshape(-1).expand(batch)
        c, s = torch.cos(yaw), torch.sin(yaw)
        z, o = torch.zeros_like(c), torch.ones_like(c)
        # world → camera: flip y and z (camera looks along −z of the world), after turning the world by −yaw
        Ry = torch.stack([c, z, -s, z, o, z, s, z, c], -1).reshape(batch, 3, 3)
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype, device=device))
        R = flip @ Ry
        t = torch.tensor([0.0, 0.0, float(distance)], dtype=dtype, device=device).expand(batch, 3).clone()
        f = torch.full((batch, 2), float(focal), dtype=dtype, device=device)
        cen = torch.tensor([W / 2, H / 2], dtype=dtype, device=device).expand(batch, 2).clone()
        return Camera(f, cen, R, t, (H, W))

    def to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """World points (B, N, 3) → camera-frame points (B, N, 3)."""
        _check_points(points, self.batch)
        return points @ self.R.transpose(1, 2) + self.t[:, None]

    def project(self, points: torch.Tensor, near: float = 1e-3):
        """World points (B, N, 3) → (pixels (B, N, 2) as (x, y) = (column, row), depth (B, N)).
        Points with depth below ``near`` are projected with the depth clamped (their pixels are
        meaningless; :func:`render_silhouette` drops triangles that touch them)."""
        pc = self.to_camera(points)
        z = pc[..., 2]
        zc = z.clamp(min=near)
        uv = pc[..., :2] / zc[..., None] * self.focal[:, None] + self.center[:, None]
        return uv, z


def _check_points(points, batch=None):
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        raise RenderError(f"points must be a (B, N, 3) tensor, got {tuple(points.shape) if hasattr(points, 'shape') else type(points).__name__}")
    if batch is not None and points.shape[0] != batch:
        raise RenderError(f"{points.shape[0]} meshes for {batch} cameras: give one camera per mesh")
    if not torch.isfinite(points).all():
        raise RenderError("points contain NaN or inf")


def _check_2d(verts, faces, size):
    if not isinstance(verts, torch.Tensor) or verts.ndim != 3 or verts.shape[-1] != 2:
        raise RenderError(f"screen vertices must be a (B, N, 2) tensor of pixel coordinates, got "
                          f"{tuple(verts.shape) if hasattr(verts, 'shape') else type(verts).__name__}")
    if not verts.is_floating_point():
        raise RenderError(f"screen vertices must be floating point, got {verts.dtype}")
    if not torch.isfinite(verts).all():
        raise RenderError("screen vertices contain NaN or inf")
    if not isinstance(faces, torch.Tensor) or faces.ndim != 2 or faces.shape[1] != 3 or faces.is_floating_point():
        raise RenderError(f"faces must be an integer (F, 3) tensor, got {tuple(faces.shape) if hasattr(faces, 'shape') else type(faces).__name__}")
    if faces.numel() and (faces.min() < 0 or faces.max() >= verts.shape[1]):
        raise RenderError(f"faces index vertices outside 0…{verts.shape[1] - 1}")
    try:
        H, W = (int(s) for s in size)
    except Exception:
        raise RenderError(f"size must be (H, W), got {size!r}") from None
    if H <= 0 or W <= 0:
        raise RenderError(f"size must be (H, W) with positive integers, got {size!r}")
    return H, W


# --------------------------------------------------------------------------------------
# pairs of triangles and screen tiles
# --------------------------------------------------------------------------------------

def cull_distance_px(sigma: float, size, cull_eps: float) -> float:
    """The distance in pixels beyond which a triangle's P(p, f) falls below ``cull_eps``:
    d²/σ > log(1/eps − 1) in NDC² units."""
    H, W = size
    ndc_per_px = 2.0 / min(H, W)
    return math.sqrt(sigma * math.log(1.0 / cull_eps - 1.0)) / ndc_per_px


def _tile_pairs(tri, valid, H, W, tile, margin, dense=False):
    """tri (B, F, 3, 2) screen triangles (no grad needed), valid (B, F) bool → (bf (P,) flat
    triangle index b·F + f, tile x (P,), tile y (P,)): every tile of ``tile`` × ``tile`` pixels
    whose pixel centres the triangle's bounding box, widened by ``margin`` pixels, reaches (all
    tiles for every valid triangle with ``dense``)."""
    B, Fn = tri.shape[:2]
    ntx, nty = (W + tile - 1) // tile, (H + tile - 1) // tile
    dev = tri.device
    if dense:
        bf = torch.nonzero(valid.reshape(-1)).reshape(-1)
        T = ntx * nty
        tiles = torch.arange(T, device=dev)
        bf = bf.repeat_interleave(T)
        tt = tiles.repeat(len(bf) // T if T else 0)
        return bf, tt % ntx, tt // ntx
    lo = tri.amin(2) - margin
    hi = tri.amax(2) + margin
    # pixel j is reached when its centre j + ½ lies in [lo, hi]
    x0 = torch.ceil(lo[..., 0] - 0.5).clamp(min=0)
    x1 = torch.floor(hi[..., 0] - 0.5).clamp(max=W - 1)
    y0 = torch.ceil(lo[..., 1] - 0.5).clamp(min=0)
    y1 = torch.floor(hi[..., 1] - 0.5).clamp(max=H - 1)
    keep = valid & (x0 <= x1) & (y0 <= y1)
    bf = torch.nonzero(keep.reshape(-1)).reshape(-1)
    tx0 = (x0.reshape(-1)[bf] // tile).long()
    tx1 = (x1.reshape(-1)[bf] // tile).long()
    ty0 = (y0.reshape(-1)[bf] // tile).long()
    ty1 = (y1.reshape(-1)[bf] // tile).long()
    nx, ny = tx1 - tx0 + 1, ty1 - ty0 + 1
    counts = nx * ny
    pid = torch.repeat_interleave(torch.arange(len(bf), device=dev), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(len(pid), device=dev) - start[pid]
    return bf[pid], tx0[pid] + local % nx[pid], ty0[pid] + local // nx[pid]


def _pixels(tx, ty, tile, H, W):
    """The pixels of tiles: column and row offsets of the tile's origin (P, 1) and of each
    pixel in the tile (1, T²), the flat pixel index y·W + x (P, T²) and the in-image mask (P, T²)."""
    o = torch.arange(tile, device=tx.device)
    ox, oy = o.repeat(tile)[None], o.repeat_interleave(tile)[None]
    x0, y0 = (tx * tile)[:, None], (ty * tile)[:, None]
    px, py = x0 + ox, y0 + oy
    inside = (px < W) & (py < H)
    return (x0, y0, ox, oy), (py * W + px).clamp(max=H * W - 1), inside


def _edge_terms(tri, grid):
    """tri (P, 3, 2) screen triangles, grid from :func:`_pixels` → (squared distance from each
    pixel centre to the triangle's boundary (P, Q), inside (P, Q) bool, edge functions
    c_k (P, Q) of the edges (0,1), (1,2), (2,0), oriented so that inside means all ≥ 0, and
    the doubled signed area (P, 1)). Components are kept apart ((P, Q) tensors, no size-2
    dimension): broadcasting over a trailing 2 is several times slower on the CPU."""
    x0, y0, ox, oy = grid
    X, Y = tri[..., 0], tri[..., 1]                                  # (P, 3)
    # pixel centre relative to the tile origin; vertices relative to the tile origin
    cx, cy = ox.to(tri.dtype) + 0.5, oy.to(tri.dtype) + 0.5           # (1, Q)
    X = X - x0.to(tri.dtype)
    Y = Y - y0.to(tri.dtype)
    area = (X[:, 1] - X[:, 0]) * (Y[:, 2] - Y[:, 0]) - (Y[:, 1] - Y[:, 0]) * (X[:, 2] - X[:, 0])
    orient = torch.where(area < 0, -torch.ones_like(area), torch.ones_like(area))[:, None]
    d2, cross = None, []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        ax, ay = X[:, i:i + 1], Y[:, i:i + 1]
        ex, ey = X[:, j:j + 1] - ax, Y[:, j:j + 1] - ay               # (P, 1)
        inv = 1.0 / (ex * ex + ey * ey).clamp(min=1e-12)
        wx, wy = cx - ax, cy - ay                                      # (P, Q)
        t = ((wx * ex + wy * ey) * inv).clamp(0, 1)
        rx, ry = wx - t * ex, wy - t * ey
        di = rx * rx + ry * ry
        d2 = di if d2 is None else torch.minimum(d2, di)
        cross.append((ex * wy - ey * wx) * orient)
    inside = (torch.minimum(torch.minimum(cross[0], cross[1]), cross[2]) >= 0) & (area != 0)[:, None]
    return d2, inside, cross, (area * orient[:, 0])[:, None]


def _nearest_edge(tri, grid):
    """For each pixel of each pair: (d² to the nearest edge, inside, nearest edge k ∈ {0, 1, 2}
    (the edge from vertex k to k + 1), its clamped parameter t and the residual r = p − a − t·e)."""
    x0, y0, ox, oy = grid
    X = tri[..., 0] - x0.to(tri.dtype)
    Y = tri[..., 1] - y0.to(tri.dtype)
    cx, cy = ox.to(tri.dtype) + 0.5, oy.to(tri.dtype) + 0.5
    area = (X[:, 1] - X[:, 0]) * (Y[:, 2] - Y[:, 0]) - (Y[:, 1] - Y[:, 0]) * (X[:, 2] - X[:, 0])
    orient = torch.where(area < 0, -torch.ones_like(area), torch.ones_like(area))[:, None]
    best = None
    cmin = None
    for k, (i, j) in enumerate(((0, 1), (1, 2), (2, 0))):
        ax, ay = X[:, i:i + 1], Y[:, i:i + 1]
        ex, ey = X[:, j:j + 1] - ax, Y[:, j:j + 1] - ay
        inv = 1.0 / (ex * ex + ey * ey).clamp(min=1e-12)
        wx, wy = cx - ax, cy - ay
        t = ((wx * ex + wy * ey) * inv).clamp(0, 1)
        rx, ry = wx - t * ex, wy - t * ey
        di = rx * rx + ry * ry
        c = (ex * wy - ey * wx) * orient
        cmin = c if cmin is None else torch.minimum(cmin, c)
        if best is None:
            best = [di, torch.zeros_like(di, dtype=torch.uint8), t, rx, ry]
        else:
            m = di < best[0]
            best = [torch.where(m, di, best[0]), best[1].masked_fill(m, k), torch.where(m, t, best[2]),
                    torch.where(m, rx, best[3]), torch.where(m, ry, best[4])]
    inside = (cmin >= 0) & (area != 0)[:, None]
    return best[0], inside, best[1], best[2], best[3], best[4]


class _SoftLogQ(torch.autograd.Function):
    """Σ_f log(1 − P(p, f)) per pixel, (B·H·W,), over (triangle, tile) pairs, with a hand-written
    backward that recomputes each chunk (nothing per pair is kept between the passes).

    d log σ(s)/ds = σ(−s), s = ±d²·(ndc²/σ); for the nearest edge a→b with clamped parameter t
    and residual r = p − (1 − t) a − t b, ∂d²/∂a = −2 (1 − t) r and ∂d²/∂b = −2 t r (t's own
    derivative drops out: it is zero at an interior minimum and t is constant where clamped)."""

    @staticmethod
    def forward(ctx, tri_all, bf, tx, ty, meta):
        n_out, Fn, H, W, tile, k, per = meta
        acc = torch.zeros(n_out, dtype=tri_all.dtype, device=tri_all.device)
        for s in range(0, len(bf), per):
            b_f = bf[s:s + per]
            grid, pix, ok = _pixels(tx[s:s + per], ty[s:s + per], tile, H, W)
            d2, inside, *_ = _nearest_edge(tri_all.index_select(0, b_f), grid)
            logq = F.logsigmoid(torch.where(inside, -d2, d2) * k).masked_fill(~ok, 0.0)
            acc.index_add_(0, ((b_f // Fn)[:, None] * (H * W) + pix).reshape(-1), logq.reshape(-1))
        ctx.save_for_backward(tri_all, bf, tx, ty)
        ctx.meta = meta
        return acc

    @staticmethod
    def backward(ctx, g):
        tri_all, bf, tx, ty = ctx.saved_tensors
        n_out, Fn, H, W, tile, k, per = ctx.meta
        grad = torch.zeros_like(tri_all)
        for s in range(0, len(bf), per):
            b_f = bf[s:s + per]
            grid, pix, ok = _pixels(tx[s:s + per], ty[s:s + per], tile, H, W)
            d2, inside, edge, t, rx, ry = _nearest_edge(tri_all.index_select(0, b_f), grid)
            sgn = torch.where(inside, -k, k)
            G = g.index_select(0, ((b_f // Fn)[:, None] * (H * W) + pix).reshape(-1)).reshape(pix.shape)
            G = (G * torch.sigmoid(-d2 * sgn) * sgn).masked_fill(~ok, 0.0) * -2.0
            ga, gb = G * (1 - t), G * t                      # coefficients of r for the edge's a and b
            out = torch.zeros(len(b_f), 3, 2, dtype=tri_all.dtype, device=tri_all.device)
            for e in range(3):
                m = edge == e
                ca, cb = ga * m, gb * m
                out[:, e, 0] += (ca * rx).sum(1)
                out[:, e, 1] += (ca * ry).sum(1)
                out[:, (e + 1) % 3, 0] += (cb * rx).sum(1)
                out[:, (e + 1) % 3, 1] += (cb * ry).sum(1)
            grad.index_add_(0, b_f, out)
        return grad, None, None, None, None


def _soft(verts, faces, size, sigma, tile, cull_eps, valid, chunk, dense):
    H, W = _check_2d(verts, faces, size)
    if not (isinstance(sigma, (int, float)) and sigma > 0 and math.isfinite(sigma)):
        raise RenderError(f"sigma must be a positive finite number (squared NDC units), got {sigma!r}")
    if not (0 < cull_eps < 0.5):
        raise RenderError(f"cull_eps must be in (0, 0.5), got {cull_eps!r}")
    if not (isinstance(tile, int) and tile >= 1):
        raise RenderError(f"tile must be a positive integer (pixels), got {tile!r}")
    B, Fn = verts.shape[0], faces.shape[0]
    tri = verts[:, faces]                              # (B, F, 3, 2)
    if valid is None:
        valid = torch.ones(B, Fn, dtype=torch.bool, device=verts.device)
    margin = cull_distance_px(sigma, (H, W), cull_eps)
    with torch.no_grad():
        bf, tx, ty = _tile_pairs(tri.detach(), valid, H, W, tile, margin, dense=dense)
    n_out = B * H * W
    k = (2.0 / min(H, W)) ** 2 / sigma
    per = max(1, chunk // (tile * tile))
    acc = _SoftLogQ.apply(tri.reshape(B * Fn, 3, 2), bf, tx, ty, (n_out, Fn, H, W, tile, k, per))
    return (1 - torch.exp(acc)).reshape(B, H, W)


def soft_silhouette(verts: torch.Tensor, faces: torch.Tensor, size, sigma: float = 1e-4, tile: int = 8,
                    cull_eps: float = 1e-6, valid: torch.Tensor | None = None, chunk: int = 1 << 21) -> torch.Tensor:
    """Differentiable soft silhouette α (B, H, W) in [0, 1) of screen triangles.

    verts (B, N, 2) pixel coordinates (x = column, y = row), faces (F, 3) int, size (H, W);
    ``sigma`` in squared NDC units (pytorch3d's default 1e-4; smaller is sharper); ``tile`` the
    side of the screen tiles in pixels; ``cull_eps`` the probability below which a triangle is
    not paired with a pixel (the result differs from :func:`soft_silhouette_dense` by less than
    about (triangles near a pixel) × cull_eps); ``valid`` (B, F) bool drops triangles; ``chunk``
    pixel-triangle pairs per chunk (memory). Taught in notebook 08.
    """
    return _soft(verts, faces, size, sigma, tile, cull_eps, valid, chunk, dense=False)


def soft_silhouette_dense(verts, faces, size, sigma: float = 1e-4, tile: int = 8, valid=None,
                          chunk: int = 1 << 21) -> torch.Tensor:
    """The same soft silhouette with every pixel against every triangle (no culling): the
    reference :func:`soft_silhouette` is tested and benchmarked against."""
    return _soft(verts, faces, size, sigma, tile, 1e-6, valid, chunk, dense=True)


# --------------------------------------------------------------------------------------
# the hard rasteriser (ground-truth masks and depth)
# --------------------------------------------------------------------------------------

def rasterize(verts: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, size, tile: int = 8,
              valid: torch.Tensor | None = None, chunk: int = 1 << 21):
    """Hard rasterisation of screen triangles: verts (B, N, 2) pixels, depth (B, N) camera
    depth, faces (F, 3) → (mask (B, H, W) bool: a pixel centre inside some triangle, depth
    (B, H, W) of the nearest triangle there (+inf elsewhere; 1/z interpolated linearly in
    screen space, which is perspective-correct)). No gradient."""
    H, W = _check_2d(verts, faces, size)
    B, Fn = verts.shape[0], faces.shape[0]
    with torch.no_grad():
        tri = verts[:, faces].detach()
        iz = 1.0 / depth.detach().clamp(min=1e-9)[:, faces]   # (B, F, 3)
        if valid is None:
            valid = torch.ones(B, Fn, dtype=torch.bool, device=verts.device)
        bf, tx, ty = _tile_pairs(tri, valid, H, W, tile, 0.0)
        tri_all, iz_all = tri.reshape(B * Fn, 3, 2), iz.reshape(B * Fn, 3)
        zbuf = torch.full((B * H * W,), math.inf, dtype=verts.dtype, device=verts.device)
        per = max(1, chunk // (tile * tile))
        for s in range(0, len(bf), per):
            b_f = bf[s:s + per]
            t3 = tri_all.index_select(0, b_f)
            grid, pix, ok = _pixels(tx[s:s + per], ty[s:s + per], tile, H, W)
            _, inside, c, area = _edge_terms(t3, grid)  # noqa: F841
            # barycentric weight of vertex k: the edge function of the opposite edge over the area
            area = torch.where(area == 0, torch.ones_like(area), area)
            izf = iz_all.index_select(0, b_f)
            z = 1.0 / ((c[1] * izf[:, :1] + c[2] * izf[:, 1:2] + c[0] * izf[:, 2:]) / area).clamp(min=1e-12)
            hit = inside & ok
            flat = ((b_f // Fn)[:, None] * (H * W) + pix)[hit]
            zbuf.scatter_reduce_(0, flat, z[hit], reduce="amin")
        zbuf = zbuf.reshape(B, H, W)
        return torch.isfinite(zbuf), zbuf


# --------------------------------------------------------------------------------------
# meshes through a camera
# --------------------------------------------------------------------------------------

def _project_mesh(camera: Camera, vertices, faces, near):
    if not isinstance(camera, Camera):
        raise RenderError(f"camera must be a cape_lite.fit.render.Camera, got {type(camera).__name__}")
    _check_points(vertices, camera.batch)
    uv, z = camera.project(vertices, near=near)
    valid = (z[:, faces] > near).all(-1)              # (B, F): triangles wholly in front of the camera
    H, W = camera.size
    tri = uv.detach()[:, faces]
    on_screen = valid & (tri[..., 0].amax(-1) >= 0) & (tri[..., 0].amin(-1) <= W) & \
        (tri[..., 1].amax(-1) >= 0) & (tri[..., 1].amin(-1) <= H)
    empty = ~on_screen.any(1)
    if empty.any():
        i = int(torch.nonzero(empty)[0])
        raise RenderError(f"camera {i} sees nothing of mesh {i}: no triangle lies in front of it and inside the "
                          f"{H}×{W} image (check the camera translation and the mesh's units, metres)")
    return uv, z, valid


def render_silhouette(camera: Camera, vertices: torch.Tensor, faces: torch.Tensor, sigma: float = 1e-4,
                      near: float = 1e-2, cull_backfaces: bool = False, **kw) -> torch.Tensor:
    """Soft silhouette (B, H, W) of meshes (B, N, 3) in world coordinates seen by ``camera``;
    differentiable in the vertices (and the camera's t, R, focal). Triangles with a vertex
    closer than ``near`` are dropped. ``cull_backfaces``: drop triangles facing away from the
    camera (for a closed mesh with outward, counter-clockwise faces the hard silhouette is the
    union of the front faces, so this halves the work; the soft edge changes a little).
    Keywords go to :func:`soft_silhouette`."""
    uv, _, valid = _project_mesh(camera, vertices, faces, near)
    if cull_backfaces:
        t = uv.detach()[:, faces]
        area = (t[..., 1, 0] - t[..., 0, 0]) * (t[..., 2, 1] - t[..., 0, 1]) - \
            (t[..., 1, 1] - t[..., 0, 1]) * (t[..., 2, 0] - t[..., 0, 0])
        valid = valid & (area <= 0)   # image y points down: a face turned to the camera winds clockwise on screen
    return soft_silhouette(uv, faces, camera.size, sigma=sigma, valid=valid, **kw)


def render_mask(camera: Camera, vertices: torch.Tensor, faces: torch.Tensor, near: float = 1e-2):
    """Hard mask (B, H, W) bool and depth (B, H, W) of meshes (B, N, 3) seen by ``camera``."""
    uv, z, valid = _project_mesh(camera, vertices, faces, near)
    return rasterize(uv, z, faces, camera.size, valid=valid)


def mask_iou(a: torch.Tensor, b: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Intersection over union (B,) of two batches of masks (B, H, W); soft masks are
    thresholded at ``threshold``."""
    if a.shape != b.shape:
        raise RenderError(f"masks of different shapes {tuple(a.shape)} and {tuple(b.shape)}")
    a = a > threshold if a.is_floating_point() else a.bool()
    b = b > threshold if b.is_floating_point() else b.bool()
    inter = (a & b).flatten(1).sum(1).double()
    union = (a | b).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))
