"""Pictures: static renders of body meshes with pyvista (off-screen), for notebooks, the demo
and saved outputs. Chapter 06 adds the interactive latent-space explorer here.

Off-screen rendering without X: VTK's OSMesa window (``libosmesa6``), selected by
``VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow`` (set here when there is no display).
"""
from __future__ import annotations

import os

import numpy as np

if not os.environ.get("DISPLAY") and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
    os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkOSOpenGLRenderWindow"

__all__ = ["to_polydata", "render_meshes", "side_by_side", "Picture", "SKIN", "part_colors", "VIEWS"]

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
    from .body import PART_NAMES
    upper = np.isin(np.asarray(part_labels), [PART_NAMES.index(p) for p in
                                              ("head", "neck", "torso", "upper_arm", "forearm", "hand")])
    cloth = np.linalg.norm(_np(disp), axis=-1) > threshold
    skin = tuple(int(SKIN[i:i + 2], 16) for i in (1, 3, 5))
    return np.where(cloth[:, None], np.where(upper[:, None], TOP_RGB, BOTTOM_RGB), skin).astype(np.uint8)


def _font_file():
    """DejaVu Sans (shipped with matplotlib): VTK's built-in fonts lack Greek letters and '|'."""
    import matplotlib
    return os.path.join(matplotlib.get_data_path(), "fonts", "ttf", "DejaVuSans.ttf")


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
        from ._io import atomic_write_bytes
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
    from PIL import Image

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
            actor = pl.add_text(titles[i], font_size=max(6, round(H / 60)), color="black", position="upper_edge")
            _use_font(actor.GetTextProperty())
        if has_bar and i == n - 1:
            bar = pl.add_scalar_bar(title=scalar_bar_title or "", mapper=scalar_actor.mapper, vertical=True, position_x=0.80, position_y=0.2,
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
    img = pl.screenshot(return_img=True)
    pl.close()
    pic = Picture(Image.fromarray(img))
    if path is not None:
        pic.save(path)
    return pic
