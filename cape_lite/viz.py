"""Pictures: static renders of body meshes with pyvista (off-screen), for notebooks, the demo
and saved outputs, including the neutral shaded material that shows folds. The interactive
latent-space explorer is :mod:`cape_lite.sample.explore`.

Off-screen rendering without X: VTK's OSMesa window (``libosmesa6``), selected by
``VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow`` (set here when there is no display).
"""
from __future__ import annotations

import os

import numpy as np
from .body.smpl import PART_NAMES
from ._io import atomic_write_bytes

if not os.environ.get("DISPLAY") and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
    os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkOSOpenGLRenderWindow"

__all__ = ["to_polydata", "render_meshes", "side_by_side", "Picture", "SKIN", "part_colors", "VIEWS", "NEUTRAL",
           "NEUTRAL_MATERIAL", "render_grid", "render_frames", "render_neutral", "camera_framing", "clothing_rgb",
           "closeup", "scale_bar", "render_closeups"]

SKIN = "#d9b8a0"
# head, neck, torso, pelvis, upper arm, forearm, hand, thigh, shin, foot
PART_COLORS = ["#8c6d5a", "#c49a7a", "#4c72b0", "#55a868", "#dd8452", "#e6b34d", "#da8bc3", "#8172b3", "#64b5cd", "#c44e52"]


def _np(x):
    try:
        import torch
        if isinstance(x, torch.Tensor):
            return x.detach().cpu().numpy()
    except ImportError:
        pass
    return np.asarray(x)


def to_polydata(vertices, faces):
    """A ``pyvista.PolyData`` of vertices (N, 3) and triangles (F, 3)."""
    import pyvista as pv
    v, f = _np(vertices).astype(np.float64), _np(faces).astype(np.int64)
    return pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())


def part_colors(labels):
    """RGB (N, 3) uint8 colours for per-vertex part labels."""
    pal = np.array([[int(c[i:i + 2], 16) for i in (1, 3, 5)] for c in PART_COLORS], dtype=np.uint8)
    return pal[_np(labels) % len(pal)]


TOP_RGB, BOTTOM_RGB = (76, 114, 176), (85, 168, 104)   # blue shirts, green trousers and shorts


def clothing_rgb(part_labels, disp, threshold: float = 0.0025) -> np.ndarray:
    """(N, 3) uint8 colours of a clothed body: vertices displaced by more than ``threshold`` (m)
    are cloth (blue on the upper body, green below the waist), the rest skin. disp (N, 3). The
    default sits under SynthCAPE's 3 mm collision margin (real cloth is never closer) and above
    most of a trained decoder's residue on bare skin."""
    upper = np.isin(np.asarray(part_labels), [PART_NAMES.index(p) for p in
                                              ("head", "neck", "torso", "upper_arm", "forearm", "hand")])
    cloth = np.linalg.norm(_np(disp), axis=-1) > threshold
    skin = tuple(int(SKIN[i:i + 2], 16) for i in (1, 3, 5))
    return np.where(cloth[:, None], np.where(upper[:, None], TOP_RGB, BOTTOM_RGB), skin).astype(np.uint8)


def _font_file():
    """DejaVu Sans (shipped with matplotlib): VTK's built-in fonts lack Greek letters and '|'."""
    import matplotlib
    return os.path.join(matplotlib.get_data_path(), "fonts", "ttf", "DejaVuSans.ttf")


def _vtk_text(text) -> str:
    """Text for a VTK text actor. VTK's text renderer drops the ASCII bar '|' (a title "|ΔD| (mm)"
    would read "ΔD (mm)", a vector for its length), so bars are drawn as U+2223 '∣', which
    DejaVu Sans has and which looks the same."""
    return str(text).replace("|", "\u2223")


def _use_font(text_property):
    import vtk
    text_property.SetFontFamily(vtk.VTK_FONT_FILE)
    text_property.SetFontFile(_font_file())


class Picture:
    """A rendered image: shows itself once, as PNG, in Jupyter (a PIL image would also store a
    JPEG copy). ``.pil`` is the PIL image; ``.save(path)`` writes a PNG atomically."""

    def __init__(self, pil_image):
        self.pil = pil_image

    @property
    def size(self):
        return self.pil.size

    def _repr_png_(self):
        import io
        buf = io.BytesIO()
        self.pil.save(buf, format="PNG", optimize=True)
        return buf.getvalue()

    def save(self, path):
        return atomic_write_bytes(path, self._repr_png_())

    def __repr__(self):
        return f"Picture({self.pil.width}×{self.pil.height})"


def side_by_side(pictures) -> Picture:
    """Paste pictures left to right on white."""
    from PIL import Image
    ims = [p.pil if isinstance(p, Picture) else p for p in pictures]
    out = Image.new("RGB", (sum(im.width for im in ims), max(im.height for im in ims)), "white")
    x = 0
    for im in ims:
        out.paste(im, (x, (out.height - im.height) // 2))
        x += im.width
    return Picture(out)


VIEWS = {"front": (0, 0, 1), "back": (0, 0, -1), "side": (1, 0, 0), "right-side": (-1, 0, 0),
         "three-quarter": (0.6, 0.15, 0.8), "top": (0, 1, 0.01)}


def render_meshes(meshes, faces, titles=None, scalars=None, cmap="coolwarm", clim=None, rgb=None,
                  view="front", window_size=(900, 600), points=None, point_color="black", point_size=None,
                  show_edges=False, opacity=1.0, scalar_bar_title=None, color=None, path=None) -> Picture:
    """Render meshes side by side (one panel each) off-screen and return a :class:`Picture`.

    meshes: a list of (N, 3) vertex arrays (or one array) sharing ``faces``; scalars: per-vertex
    values per mesh (list, entries may be None) coloured by ``cmap`` within ``clim`` (one colour
    bar, in a strip at the right of the last panel); rgb: per-vertex uint8 colours per mesh; points: per-mesh (K, 3)
    points (joints) drawn as spheres; opacity < 1 lets points inside the body show; view: one
    of ``VIEWS``, or a list with one view per panel. All panels share one camera distance (sizes
    compare across panels) and, for side-on views, one height (a common floor); each aims at its
    own bounding-box centre.
    Writes a PNG to ``path`` if given.
    """
    import pyvista as pv

    if not isinstance(meshes, (list, tuple)):
        meshes = [meshes]
    n = len(meshes)
    W, H = int(window_size[0]), int(window_size[1])
    pl = pv.Plotter(off_screen=True, shape=(1, n), window_size=(W, H), border=False)
    pl.set_background("white")
    has_bar = scalars is not None and any(s is not None for s in scalars)
    scalar_actor = None
    for i, v in enumerate(meshes):
        pl.subplot(0, i)
        mesh = to_polydata(v, faces)
        kw = dict(smooth_shading=True, show_edges=show_edges, edge_color="#8a7a70", line_width=0.3,
                  specular=0.2, ambient=0.15, opacity=opacity)
        if scalars is not None and scalars[i] is not None:
            mesh["values"] = _np(scalars[i])
            scalar_actor = pl.add_mesh(mesh, scalars="values", cmap=cmap, clim=clim, show_scalar_bar=False, **kw)
        elif rgb is not None and rgb[i] is not None:
            mesh["rgb"] = _np(rgb[i])
            pl.add_mesh(mesh, scalars="rgb", rgb=True, **kw)
        else:
            pl.add_mesh(mesh, color=color or SKIN, **kw)
        if points is not None and points[i] is not None:
            pl.add_points(_np(points[i]).astype(np.float64), color=point_color, point_size=point_size or max(4.0, H / 45),
                          render_points_as_spheres=True)
        if titles:
            actor = pl.add_text(_vtk_text(titles[i]), font_size=max(6, round(H / 60)), color="black", position="upper_edge")
            _use_font(actor.GetTextProperty())
        if has_bar and i == n - 1:
            bar = pl.add_scalar_bar(title=_vtk_text(scalar_bar_title or ""), mapper=scalar_actor.mapper, vertical=True, position_x=0.80, position_y=0.2,
                                    width=0.07, height=0.6, color="black", label_font_size=max(7, round(H / 55)),
                                    title_font_size=max(7, round(H / 50)), n_labels=5, fmt="%.3g",
                                    unconstrained_font_size=True)
            bar.SetVerticalTitleSeparation(max(4, round(H / 40)))  # keep the title off the top label
            _use_font(bar.GetTitleTextProperty())
            _use_font(bar.GetLabelTextProperty())
    # one camera distance for all panels, so that sizes compare across panels (β1 = ±2 must
    # look taller and shorter); each panel aims at its own bounding-box centre
    t = np.tan(np.radians(15))
    all_pts = [_np(v).astype(np.float64) for v in meshes]
    level = np.mean([(p[:, 1].max() + p[:, 1].min()) / 2 for p in all_pts])  # a common height
    frames, dist = [], 0.0
    for i, pts in enumerate(all_pts):
        d = np.asarray(VIEWS[view if isinstance(view, str) else view[i]], dtype=float)
        d /= np.linalg.norm(d)
        right = np.cross(d, (0.0, 1.0, 0.0))
        right /= np.linalg.norm(right)
        up = np.cross(right, d)
        c = (pts.max(0) + pts.min(0)) / 2
        if abs(d[1]) < 0.5:  # side-on views share one height: a common floor across panels
            c[1] = level
        rel = pts - c
        half_w, half_h = np.abs(rel @ right).max(), np.abs(rel @ up).max()
        depth = np.abs(rel @ d).max()
        aspect = (W / n) / H * (0.8 if has_bar and i == n - 1 else 1.0)
        top_room = 1.14 if titles else 1.04
        # the nearest points sit about half the depth closer than the centre
        dist = max(dist, max(top_room * half_h / t, 1.05 * half_w / (t * aspect)) + 0.5 * depth)
        frames.append((c, d, up))
    for i, (c, d, up) in enumerate(frames):
        pl.subplot(0, i)
        pl.camera_position = [tuple(c + dist * d), tuple(c), tuple(up)]
        pl.camera.view_angle = 30
        if has_bar and i == n - 1:  # leave the colour bar its own strip on the right
            pl.camera.SetWindowCenter(0.2, 0.0)  # shifts the view right: the mesh moves left
    return _picture(pl, path)


# --------------------------------------------------------------------------------------
# chapter 06: grids of samples, animation frames, a neutral shaded material
# --------------------------------------------------------------------------------------

NEUTRAL = "#c9c4bd"
# a matte clay with a little specular: folds read from the shading, not from colours
NEUTRAL_MATERIAL = dict(color=NEUTRAL, smooth_shading=True, ambient=0.18, diffuse=0.85, specular=0.25, specular_power=18)


def _picture(pl, path=None) -> "Picture":
    """The plotter's screenshot as a Picture (saved to ``path`` when given); closes the plotter."""
    from PIL import Image
    img = pl.screenshot(return_img=True)
    pl.close()
    pic = Picture(Image.fromarray(img))
    if path is not None:
        pic.save(path)
    return pic


def camera_framing(pts, W, H, view="front", pad=1.06):
    """The camera (position, focal point, view-up; a 30° view angle) that frames the points
    ``pts`` (M, 3) seen from ``view`` (a key of ``VIEWS``) in a W × H picture with a margin of
    ``pad``: what every chapter-06 picture uses, and the explorer's views (pyvista and vtk.js)."""
    t = np.tan(np.radians(15))
    d = np.asarray(VIEWS[view], dtype=float)
    d /= np.linalg.norm(d)
    right = np.cross(d, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    c = (pts.max(0) + pts.min(0)) / 2
    rel = pts - c
    half_w, half_h, depth = np.abs(rel @ right).max(), np.abs(rel @ up).max(), np.abs(rel @ d).max()
    dist = max(pad * half_h / t, pad * half_w / (t * W / H)) + 0.5 * depth
    return tuple(c + dist * d), tuple(c), tuple(up)


def _frame_camera(pl, pts, W, H, view="front", pad=1.06):
    pl.camera_position = list(camera_framing(pts, W, H, view, pad))
    pl.camera.view_angle = 30


def render_grid(rows, faces, rgb=None, row_labels=None, gap: float = 0.15, row_gap: float = 0.25,
                window_size=(1200, 900), view="front", path=None) -> Picture:
    """A grid of meshes in ONE scene (one scale): ``rows`` a list of rows, each a list of (N, 3)
    vertex arrays sharing ``faces``; each mesh stands with its lowest point on its row's floor
    (a grey line), columns spaced by the widest mesh + ``gap`` (m). ``rgb``: per-vertex uint8
    colours, nested like ``rows``; ``row_labels``: one text per row at its left."""
    import pyvista as pv
    f = _np(faces).astype(np.int64)
    R = len(rows)
    verts = [[_np(v).astype(np.float64) for v in row] for row in rows]
    width = max(np.ptp(v[:, 0]) for row in verts for v in row) + gap
    height = max(np.ptp(v[:, 1]) for row in verts for v in row) + row_gap
    label_room = 1.4 * width if row_labels else 0.0
    all_v, all_f, all_c, off = [], [], [], 0
    for r, row in enumerate(verts):
        for c, v in enumerate(row):
            x = v - [(v[:, 0].max() + v[:, 0].min()) / 2, v[:, 1].min(), (v[:, 2].max() + v[:, 2].min()) / 2]
            x = x + [label_room + c * width, (R - 1 - r) * height, 0.0]
            all_v.append(x)
            all_f.append(f + off)
            off += len(x)
            col = rgb[r][c] if rgb is not None else None
            all_c.append(np.broadcast_to(np.array([int(NEUTRAL[i:i + 2], 16) for i in (1, 3, 5)], np.uint8), x.shape)
                         if col is None else _np(col).astype(np.uint8))
    V, F, C = np.concatenate(all_v), np.concatenate(all_f), np.concatenate(all_c)
    W, H = int(window_size[0]), int(window_size[1])
    pl = pv.Plotter(off_screen=True, window_size=(W, H), border=False)
    pl.set_background("white")
    mesh = to_polydata(V, F)
    mesh["rgb"] = C
    pl.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True, specular=0.2, ambient=0.15)
    n_cols = max(len(r) for r in verts)
    for r in range(R):  # the floors
        y = (R - 1 - r) * height - 0.005
        pl.add_mesh(pv.Line((label_room - width / 2, y, 0), (label_room + (n_cols - 0.5) * width, y, 0)), color="#9a9a9a",
                    line_width=2)
    # frame the meshes and the labels' room on the left
    _frame_camera(pl, np.vstack([V, [[0.0, V[:, 1].min(), 0.0]]]) if row_labels else V, W, H, view, pad=1.03)
    if row_labels:  # at the height of each row's middle, projected to pixels through the camera
        import vtk
        coord = vtk.vtkCoordinate()
        coord.SetCoordinateSystemToWorld()
        for r, text in enumerate(row_labels):
            coord.SetValue(0.0, (R - 1 - r) * height + 0.5 * (height - row_gap), 0.0)
            py = coord.GetComputedDisplayValue(pl.renderer)[1]
            actor = pl.add_text(_vtk_text(text), position=(6, int(py)), font_size=max(8, H // (40 * max(R, 1)) + 6), color="black")
            _use_font(actor.GetTextProperty())
    return _picture(pl, path)


def render_frames(vertices, faces, rgb=None, window_size=(360, 480), view="front") -> list:
    """Frames (T, N, 3) of one animated mesh rendered with one plotter and a fixed camera that
    frames every frame: a list of T (H, W, 3) uint8 images (for a GIF/MP4). The mesh's points (and
    colours) are assigned in place per frame."""
    import pyvista as pv
    V = _np(vertices).astype(np.float64)
    W, H = int(window_size[0]), int(window_size[1])
    pl = pv.Plotter(off_screen=True, window_size=(W, H), border=False)
    pl.set_background("white")
    mesh = to_polydata(V[0], faces)
    if rgb is not None:
        mesh["rgb"] = _np(rgb[0]).astype(np.uint8)
        pl.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True, specular=0.2, ambient=0.15)
    else:
        pl.add_mesh(mesh, **NEUTRAL_MATERIAL)
    _frame_camera(pl, V.reshape(-1, 3), W, H, view)
    frames = []
    for i in range(len(V)):
        mesh.points[:] = V[i]
        if rgb is not None:
            mesh["rgb"][:] = _np(rgb[i]).astype(np.uint8)
        pl.render()
        frames.append(np.asarray(pl.screenshot(return_img=True)).copy())
    pl.close()
    return frames


def render_neutral(meshes, faces, titles=None, view="front", window_size=(900, 600), path=None) -> Picture:
    """:func:`render_meshes` in the neutral shaded material (one clay colour, so that folds read
    from the shading)."""
    return render_meshes(meshes, faces, titles=titles, view=view, window_size=window_size, color=NEUTRAL, path=path)


def closeup(vertices, faces, centre, radius: float = 0.2, view="side", values=None, clim=None, cmap="YlOrRd",
            size: int = 340, supersample: int = 3) -> np.ndarray:
    """A (size, size, 3) uint8 close-up of a whole mesh (N, 3) around ``centre`` (3,): a parallel
    camera from ``view`` (one of ``VIEWS``) frames a square ``2 · radius`` metres wide, so the picture
    has a known metric scale (:func:`scale_bar`) and no cut edges; rendered at ``supersample`` × the
    size and downsampled (anti-aliased). Without ``values`` the neutral material (folds read from the
    shading); with per-vertex ``values`` (N,) coloured by ``cmap`` on the fixed range ``clim``."""
    import pyvista as pv
    from PIL import Image
    v = _np(vertices).astype(np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"closeup: vertices must be (N, 3), got {v.shape}")
    if view not in VIEWS:
        raise ValueError(f"closeup: view must be one of {sorted(VIEWS)}, got {view!r}")
    if not radius > 0:
        raise ValueError(f"closeup: radius must be > 0 (metres), got {radius}")
    c = _np(centre).astype(np.float64).reshape(3)
    d = np.asarray(VIEWS[view], dtype=np.float64)
    d /= np.linalg.norm(d)
    pl = pv.Plotter(off_screen=True, window_size=(supersample * size, supersample * size), border=False)
    pl.set_background("white")
    mesh = to_polydata(v, faces)
    if values is None:
        pl.add_mesh(mesh, **NEUTRAL_MATERIAL)
    else:
        vals = _np(values).astype(np.float64).reshape(-1)
        if len(vals) != len(v):
            raise ValueError(f"closeup: values must be one per vertex ({len(v)}), got {len(vals)}")
        if clim is None:
            raise ValueError("closeup: values need a fixed clim=(low, high) (pictures compared side by side share it)")
        mesh["values"] = vals
        pl.add_mesh(mesh, scalars="values", cmap=cmap, clim=list(clim), show_scalar_bar=False,
                    smooth_shading=True, ambient=0.18, diffuse=0.85, specular=0.15)
    up = (0.0, 0.0, -1.0) if view == "top" else (0.0, 1.0, 0.0)
    pl.camera_position = [tuple(c + 2.0 * d), tuple(c), up]
    pl.enable_parallel_projection()
    pl.camera.parallel_scale = radius   # half the picture's height, in metres
    img = Image.fromarray(pl.screenshot(return_img=True)).resize((size, size), Image.LANCZOS)
    pl.close()
    return np.asarray(img.convert("RGB"))


def scale_bar(ax, radius: float, size: int, cm: float = 5.0, color="black") -> None:
    """Draw a ``cm`` centimetre bar in the lower left of a matplotlib axis showing a
    :func:`closeup` of ``radius`` metres rendered at ``size`` pixels."""
    px = cm / 100 * size / (2 * radius)
    x0, y0 = 0.06 * size, 0.94 * size
    ax.plot([x0, x0 + px], [y0, y0], color=color, lw=3, solid_capstyle="butt")
    ax.text(x0 + px / 2, y0 - 0.02 * size, f"{cm:g} cm", ha="center", va="bottom", fontsize=8, color=color)


def render_closeups(meshes, faces, centers, radius: float = 0.18, titles=None, view="front",
                    size: int = 300, values=None, clim=None, bar_cm: float = 5.0, path=None, ncols: int | None = None,
                    row_labels=None, values_label: str = "|ΔD| (mm)", cmap: str = "YlOrRd") -> Picture:
    """Close-ups (:func:`closeup`) of each mesh (N, 3) round its centre (3,), in rows of ``ncols``
    panels (default: one row), each titled and with a ``bar_cm`` scale bar. ``faces``: one (F, 3)
    array for all meshes or one per mesh (meshes of different bodies side by side); ``view``: one
    of ``VIEWS`` or one per panel; ``values``: None or one (N,) array or None per mesh, all on the
    one range ``clim`` (a row with values gets a colour bar labelled ``values_label``);
    ``row_labels``: one per row. Used by notebook 02 for elbows and knees."""
    import matplotlib
    import matplotlib.pyplot as plt
    from PIL import Image
    import io
    n = len(meshes)
    ncols = n if ncols is None else int(ncols)
    if not 1 <= ncols <= max(n, 1):
        raise ValueError(f"render_closeups: ncols must be between 1 and the number of meshes ({n}), got {ncols}")
    nrows = -(-n // ncols)
    # one face array per mesh, or one (F, 3) array for all (which may itself come as a nested list)
    per_mesh_faces = isinstance(faces, (list, tuple)) and len(faces) > 0 and np.ndim(faces[0]) == 2
    face_list = list(faces) if per_mesh_faces else [faces] * n
    views = list(view) if isinstance(view, (list, tuple)) else [view] * n
    vals = list(values) if values is not None else [None] * n
    if not (len(centers) == len(views) == len(vals) == len(face_list) == n) or (titles is not None and len(titles) != n):
        raise ValueError("render_closeups: one centre, view, values array, title (and faces, when given per mesh) per mesh")
    if row_labels is not None and len(row_labels) != nrows:
        raise ValueError(f"render_closeups: {nrows} rows of {ncols} panels need {nrows} row labels, got {len(row_labels)}")
    with matplotlib.rc_context({"figure.dpi": 100}):
        fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * size / 100 + 0.6, nrows * (size / 100 + (0.3 if titles else 0))),
                                 squeeze=False)
        for i, ax in enumerate(axes.flat):
            if i >= n:
                ax.set_axis_off()
                continue
            ax.imshow(closeup(meshes[i], face_list[i], centers[i], radius, views[i], vals[i], clim, cmap=cmap, size=size))
            scale_bar(ax, radius, size, bar_cm)
            if titles:
                ax.set_title(titles[i], fontsize=9)
            ax.set_xticks([]), ax.set_yticks([])
            for sp in ax.spines.values():
                sp.set_visible(False)
            if row_labels is not None and i % ncols == 0:
                ax.set_ylabel(row_labels[i // ncols], fontsize=9)
        bars = [r for r in range(nrows) if any(v is not None for v in vals[r * ncols:(r + 1) * ncols])]
        # the colour bars get a strip of their own at the right, so that every panel keeps one size
        fig.tight_layout(pad=0.2, rect=(0, 0, 0.93 if bars else 1, 1))
        for r in bars:
            box = axes[r, 0].get_position()
            cax = fig.add_axes((0.945, box.y0 + 0.1 * box.height, 0.012, 0.8 * box.height))
            fig.colorbar(plt.cm.ScalarMappable(norm=plt.Normalize(*clim), cmap=cmap), cax=cax, label=values_label)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", facecolor="white", bbox_inches="tight", pad_inches=0.05)
        plt.close(fig)
    pic = Picture(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    if path is not None:
        pic.save(path)
    return pic


