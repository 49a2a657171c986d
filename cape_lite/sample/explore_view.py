"""The latent explorer's pictures: a :class:`Frame` (the arrays one state shows: the posed,
dressed body with garment colours and the canonical body coloured by |D|), drawn either in the
browser by vtk.js (:func:`vtk_views`: two trame ``VtkView``\\ s with linked cameras, fed only the
changed points, normals and scalars of each frame) or off-screen by pyvista (:class:`Snapshot`:
the PNG of ``.snapshot()`` and of a saved notebook). Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.

Why in the browser: a server-rendered (OSMesa) frame of the two views costs 250–500 ms on a
2-core machine, plus the JPEG's trip; vtk.js redraws the same 2k-vertex meshes in a few ms, and
rotating or zooming never leaves the browser.

trame (and its aiohttp) and pyvista are imported where they are used: they are optional heavy
dependencies that only the live views and the snapshot need.
"""
from __future__ import annotations

import base64
import json
from dataclasses import dataclass

import numpy as np

from ..viz import NEUTRAL_MATERIAL, Picture, to_polydata

__all__ = ["Frame", "vertex_normals", "Snapshot", "vtk_views", "faces_cells", "answer_session_manager", "DISP_RANGE_MM",
           "VIEWER_JS", "fit_distance", "project", "FIT_MARGIN", "LABEL_HELP"]

DISP_RANGE_MM = (0.0, 40.0)   # the |D| colour scale

# one-line explanations of the labels, for someone who has not read chapter 06 (tooltips)
CAPTION_HELP = ("the generated outfit on the posed body: clothing type (shortlong = short sleeves, long trousers; "
                "shortshort, longshort, longlong likewise: top, then bottom), motion and frame")
DISP_HELP = ("|D|: how far the clothing layer moves each point of the body, in mm, shown on the body in its "
             "canonical (T-)pose; 0 = bare skin")
LABEL_HELP = {
    "pc": "PC k (x %): the k-th principal axis of the outfit codes z of the training data, explaining x % of their "
          "variance; the slider is the position along it in σ, that axis's standard deviation",
    "z": "|z|: the length of the outfit code z fed to the decoder (a draw from N(0, I) has |z| ≈ √nz, nz its "
         "number of entries)",
    "temperature": "temperature T: scales a random draw's distance from the mixture's mean (0: the mean, 1: as "
                   "trained, > 1: more extreme outfits)",
    "clothing": "clothing type: top then bottom, short or long (shortlong = short sleeves, long trousers)",
    "disp": DISP_HELP,
}


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (N, 3) of the triangle mesh (v, f)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


@dataclass
class Frame:
    """What one explorer state shows: posed vertices and normals (N, 3), per-vertex garment
    colours (N, 3) uint8, canonical (zero-pose) vertices and normals, |D| in mm (N,)."""
    posed: np.ndarray
    posed_normals: np.ndarray
    rgb: np.ndarray
    canonical: np.ndarray
    canonical_normals: np.ndarray
    disp_mm: np.ndarray

    def payload(self) -> dict:
        """The browser's copy: each array as base64 of its float32 (colours uint8) bytes, the form
        trame's vtk.js components read (``{bvals, dtype, shape}``): a 2k-vertex frame is ~140 kB."""
        return {"p": _bytes(self.posed, np.float32), "n": _bytes(self.posed_normals, np.float32),
                "c": _bytes(self.rgb, np.uint8), "q": _bytes(self.canonical, np.float32),
                "m": _bytes(self.canonical_normals, np.float32), "d": _bytes(self.disp_mm, np.float32)}


def _bytes(a, dtype) -> dict:
    a = np.ascontiguousarray(a, dtype=dtype).ravel()
    return {"bvals": base64.b64encode(memoryview(a)).decode("ascii"), "dtype": str(a.dtype), "shape": [a.size]}


def decode_array(d: dict) -> np.ndarray:
    """The array of one :meth:`Frame.payload` entry (the inverse of the encoding)."""
    return np.frombuffer(base64.b64decode(d["bvals"]), dtype=d["dtype"]).reshape(d["shape"])


FIT_MARGIN = 0.06   # the share of the view's width and height left free on each side (the target: ≥ 5 %)


def _fit_terms(span: np.ndarray, view=(0.0, 0.0, 1.0)):
    """(centre, direction, up, right, a, b, c) for the front view of ``span`` (M, 3): per point
    a = |r·up| / tan(15°), b = |r·right| / tan(15°), c = r·d (r from the centre)."""
    d = np.asarray(view, dtype=float)
    d /= np.linalg.norm(d)
    right = np.cross(d, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    p = np.asarray(span, dtype=np.float64)
    c = (p.max(0) + p.min(0)) / 2
    r = p - c
    t = np.tan(np.radians(15))
    return c, d, up, right, np.abs(r @ up) / t, np.abs(r @ right) / t, r @ d


def fit_distance(span: np.ndarray, aspect: float, margin: float = FIT_MARGIN) -> float:
    """The camera's distance from the span's centre (front view, 30° vertical view angle) at
    which every point of ``span`` projects inside a view of ``aspect`` = W / H with ``margin``
    of its width and height free on each side (exact under perspective: a point nearer the
    camera is drawn larger)."""
    _, _, _, _, a, b, c = _fit_terms(span)
    m = 1 - 2 * float(margin)
    return float(max((a / m + c).max(), (b / (m * float(aspect)) + c).max()))


def view_cameras(span: np.ndarray, W: int, H: int) -> dict:
    """One camera for both views (they are linked): it frames ``span`` (every pose and body the
    explorer may show) in a W × H view with :data:`FIT_MARGIN` free on each side; ``fit`` carries
    what the page needs to refit it to each view's own size on load and on resize (the few
    points that decide the distance at some aspect between 0.2 and 5)."""
    cen, d, up, right, a, b, c = _fit_terms(span)
    m = 1 - 2 * FIT_MARGIN
    keep = {int(np.argmax(a / m + c))}
    for asp in np.geomspace(0.2, 5, 60):
        keep.add(int(np.argmax(b / (m * asp) + c)))
    keep = sorted(keep)
    dist = fit_distance(span, W / H)
    as_list = lambda v: [float(x) for x in v]  # noqa: E731
    return {"position": as_list(cen + dist * d), "focalPoint": as_list(cen), "viewUp": as_list(up), "viewAngle": 30,
            "fit": {"centre": as_list(cen), "dir": as_list(d), "a": as_list(a[keep]), "b": as_list(b[keep]),
                    "c": as_list(c[keep]), "margin": FIT_MARGIN}}


def project(points: np.ndarray, camera: dict, W: float, H: float) -> np.ndarray:
    """Pixel coordinates (M, 2), x right and y down from the view's top-left corner, of
    ``points`` seen by a vtk.js ``camera`` (position, focalPoint, viewUp, viewAngle: vertical)
    in a W × H view."""
    pos, foc = np.asarray(camera["position"], float), np.asarray(camera["focalPoint"], float)
    f = foc - pos
    f /= np.linalg.norm(f)
    up = np.asarray(camera["viewUp"], float)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    r = np.asarray(points, float) - pos
    depth = r @ f
    t = np.tan(np.radians(camera.get("viewAngle", 30) / 2))
    x, y = (r @ right) / (depth * t * W / H), (r @ up) / (depth * t)
    return np.stack([(x + 1) / 2 * W, (1 - y) / 2 * H], axis=1)


# The browser side: link the two views' cameras (each interaction copies the moved camera to the
# other view) and set the initial camera once both views exist.
VIEWER_JS = r"""
window.capeViews = window.capeViews || {names: [], camera: null, ready: false, drawn: [], moved: []};
window.capeLink = function (src) {
  const refs = (window.trame && window.trame.refs) || {};
  const a = refs[src];
  if (!a) return;
  const cam = a.getCamera();
  for (const n of window.capeViews.names) {
    if (n !== src && refs[n]) { refs[n].getCamera(); refs[n].setCamera(cam); }
  }
  requestAnimationFrame(() => window.capeViews.moved.push(Date.now()));
};
// the camera that frames every pose of every motion in a view of this aspect (W / H), with the
// margin free on each side: the Python fit_distance, on the few points view_cameras sends
window.capeFitted = function (camera, aspect) {
  const F = camera.fit;
  if (!F || !(aspect > 0)) return camera;
  const m = 1 - 2 * F.margin;
  let dist = 0;
  for (let i = 0; i < F.a.length; i++) {
    dist = Math.max(dist, F.a[i] / m + F.c[i], F.b[i] / (m * aspect) + F.c[i]);
  }
  return {position: F.centre.map((x, k) => x + dist * F.dir[k]), focalPoint: F.centre, viewUp: camera.viewUp,
          viewAngle: camera.viewAngle};
};
window.capeFit = function () {
  // refit both views (linked: one camera) to the narrower view; a resize resets rotate and zoom
  const V = window.capeViews, refs = (window.trame && window.trame.refs) || {};
  let aspect = Infinity;
  for (const el of document.querySelectorAll('.cape-view-canvas')) {
    if (el.clientWidth > 0 && el.clientHeight > 0) aspect = Math.min(aspect, el.clientWidth / el.clientHeight);
  }
  if (!isFinite(aspect)) return;
  const cam = window.capeFitted(V.camera, aspect);
  for (const n of V.names) { if (refs[n]) { refs[n].getCamera(); refs[n].setCamera(cam); } }
  V.fitted = {aspect: aspect, camera: cam, at: Date.now()};
  document.body.dataset.capeFit = String(aspect.toFixed(4));
};
window.capeInitViews = function (names, camera, geo) {
  const V = window.capeViews;
  V.names = names; V.camera = camera;
  const tryInit = (k) => {
    const refs = (window.trame && window.trame.refs) || {};
    if (names.every(n => refs[n])) {
      window.capeFit();
      // vtk.js resets each view's camera to the data's bounds when it gets its container, and once
      // more 100 ms later: for the first seconds, put the fitted camera back until the user moves it
      const guard = (k) => {
        if (V.moved.length || k > 40) return;
        const now = (window.trame && window.trame.refs) || {};   // read afresh: a view may have been re-mounted
        for (const n of names) {
          const c = now[n] && now[n].getCamera();
          const want = V.fitted && V.fitted.camera;
          if (c && c.position && want && c.position.some((x, i) => Math.abs(x - want.position[i]) > 1e-6)) { window.capeFit(); break; }
        }
        setTimeout(() => guard(k + 1), 75);
      };
      guard(0);
      V.ready = true;
      document.body.dataset.capeViews = 'ready';
      if (window.ResizeObserver && !V.observer) {
        V.observer = new ResizeObserver(() => requestAnimationFrame(window.capeFit));
        document.querySelectorAll('.cape-view-canvas').forEach(el => V.observer.observe(el));
      }
    } else if (k < 200) { setTimeout(() => tryInit(k + 1), 50); }
  };
  tryInit(0);
  // when a new frame's arrays arrive, note the time (wall clock, ms) of the first animation
  // frame after them: what the tests and benchmarks read as "input -> changed pixels"
  let last = null, seen = false;
  const watch = () => {
    const g = window.trame && window.trame.state && window.trame.state.get(geo);
    if (seen) { V.drawn.push(Date.now()); seen = false; }
    if (g && g !== last) { if (last !== null) seen = true; last = g; }
    requestAnimationFrame(watch);
  };
  requestAnimationFrame(watch);
};
"""


def vtk_views(geo: str, polys: str, camera: dict, show_disp: bool = True, height: str = "100%"):
    """The two vtk.js views (built inside a trame layout): the posed body with garment colours
    on the left, the canonical body coloured by |D| on the right, cameras linked. ``geo`` names
    the state variable holding :meth:`Frame.payload`, ``polys`` the one holding the faces as a
    vtk cell array (sent once). The cameras start at ``camera``."""
    from trame.widgets import client, html
    from trame.widgets import vtk as vtkw

    names = ["cape_view_body"] + (["cape_view_disp"] if show_disp else [])
    client.Script(VIEWER_JS)
    prop = {k: v for k, v in NEUTRAL_MATERIAL.items() if k in ("ambient", "diffuse", "specular")}
    prop.update(specularPower=NEUTRAL_MATERIAL["specular_power"], interpolation=2)
    cap = "flex:0 0 22px; padding:3px 10px 0; font:13px sans-serif; color:#222; white-space:nowrap; overflow:hidden"
    with html.Div(style=f"display:flex; width:100%; height:{height}; background:white", classes="cape-views"):
        with html.Div(style="flex:1; display:flex; flex-direction:column; min-width:0", classes="cape-view-body"):
            # the caption in its own strip above the picture: it never covers the body
            html.Div("{{ cape_caption }}", classes="cape-caption", title=CAPTION_HELP, style=cap)
            with html.Div(style="flex:1; position:relative; min-height:0", classes="cape-view-canvas"):
                with vtkw.VtkView(ref=names[0], background=([1, 1, 1],), interactor_events=(_EVENTS,), **_link(names[0])):
                    colours = {"colorMode": 0, "scalarMode": 1, "scalarVisibility": True}   # direct RGB per point
                    with vtkw.VtkGeometryRepresentation(property=(_js(prop),), mapper=(_js(colours),)):
                        with vtkw.VtkPolyData("cape_body", points=(f"{geo}.p",), polys=(polys,), connectivity="manual"):
                            with vtkw.VtkPointData():
                                vtkw.VtkDataArray(registration="setNormals", name="Normals", type="Float32Array",
                                                  number_of_components=("3",), values=(f"{geo}.n",))
                                vtkw.VtkDataArray(registration="setScalars", name="colour", type="Uint8Array",
                                                  number_of_components=("3",), values=(f"{geo}.c",))
        if show_disp:
            with html.Div(style="flex:1; display:flex; flex-direction:column; min-width:0", classes="cape-view-disp"):
                html.Div("|D|, canonical pose", classes="cape-caption", title=DISP_HELP, style=cap)
                with html.Div(style="flex:1; display:flex; min-height:0"):
                    with html.Div(style="flex:1; position:relative; min-width:0", classes="cape-view-canvas"):
                        with vtkw.VtkView(ref=names[1], background=([1, 1, 1],), interactor_events=(_EVENTS,),
                                          **_link(names[1])):
                            with vtkw.VtkGeometryRepresentation(
                                    color_map_preset="Viridis (matplotlib)", color_data_range=(_js(list(DISP_RANGE_MM)),),
                                    property=(_js({"ambient": 0.2, "diffuse": 0.85, "interpolation": 2}),),
                                    mapper=(_js({"colorByArrayName": "D", "scalarMode": 1, "interpolateScalarsBeforeMapping": True,
                                                 "scalarVisibility": True}),)):
                                with vtkw.VtkPolyData("cape_disp", points=(f"{geo}.q",), polys=(polys,), connectivity="manual"):
                                    with vtkw.VtkPointData():
                                        vtkw.VtkDataArray(registration="setNormals", name="Normals", type="Float32Array",
                                                          number_of_components=("3",), values=(f"{geo}.m",))
                                        vtkw.VtkDataArray(registration="setScalars", name="D", type="Float32Array",
                                                          values=(f"{geo}.d",))
                    lo, hi = DISP_RANGE_MM
                    # the colour bar beside the picture, not over it (T-pose hands reach the sides)
                    bar = ("flex:0 0 44px; margin:25vh 4px 25vh 0; display:flex; flex-direction:column; font:11px sans-serif;"
                           "color:#222; padding-left:18px; background:"
                           "linear-gradient(to top,#440154,#3b528b,#21918c,#5ec962,#fde725) no-repeat 0 0/14px 100%")
                    with html.Div(classes="cape-colour-bar", style=bar, title=DISP_HELP):
                        html.Span(f"{hi:.0f} mm")
                        html.Span(style="flex:1")
                        html.Span(f"{lo:.0f}")
    client.ClientTriggers(ref="cape_view_triggers", mounted=f"window.capeInitViews({_js(names)}, {_js(camera)}, '{geo}')")
    return names


_EVENTS = "['Animation', 'EndAnimation', 'MouseWheel', 'EndMouseWheel']"   # rotate, pan and zoom


def _link(name: str) -> dict:
    """The view's interaction events, each copying its camera to the other view."""
    return {ev: f"window.capeLink('{name}')" for ev in ("Animation", "EndAnimation", "MouseWheel", "EndMouseWheel")}


def _js(x) -> str:
    return json.dumps(x).replace('"', "'")


def answer_session_manager(server):
    """Answer the trame page's first request, ``POST /paraview/`` (it asks a session manager where
    to connect, and without one logs a 405 and falls back), with this server's own websocket."""
    from aiohttp import web

    async def here(request):
        scheme = "wss" if request.secure else "ws"
        return web.json_response({"sessionURL": f"{scheme}://{request.host}/ws"})

    server.controller.on_server_bind.add(lambda wslink_server: wslink_server.app.router.add_post("/paraview/", here))


def faces_cells(faces: np.ndarray) -> list:
    """Faces (F, 3) as a vtk cell array [3, a, b, c, 3, …] (what VtkPolyData's ``polys`` takes)."""
    f = np.asarray(faces, np.int64)
    return np.hstack([np.full((len(f), 1), 3), f]).ravel().tolist()


class Snapshot:
    """The off-screen pyvista picture of a :class:`Frame` (built on first use, updated in place):
    the same two views, for ``.snapshot()`` and the static PNG a saved notebook carries."""

    def __init__(self, faces: np.ndarray, span: np.ndarray, window_size=(640, 560), show_disp: bool = True):
        import pyvista as pv
        W, H = window_size
        shape = (1, 2) if show_disp else (1, 1)
        self.plotter = pl = pv.Plotter(off_screen=True, window_size=(W, H), shape=shape, border=False)
        pl.set_background("white")
        zero = np.zeros((int(np.max(faces)) + 1, 3))
        self.body = to_polydata(zero, faces)
        self.body.point_data["colour"] = np.zeros((len(zero), 3), np.uint8)
        kw = {k: v for k, v in NEUTRAL_MATERIAL.items() if k not in ("smooth_shading", "color")}
        pl.subplot(0, 0)
        pl.add_mesh(self.body, scalars="colour", rgb=True, smooth_shading=True, **kw)
        self.text = pl.add_text("", position="upper_left", font_size=9, color="black")
        c = view_cameras(span, W // shape[1], H)
        cam = (tuple(c["position"]), tuple(c["focalPoint"]), tuple(c["viewUp"]))
        pl.camera_position, pl.camera.view_angle = list(cam), 30
        self.disp = None
        if show_disp:
            pl.subplot(0, 1)
            self.disp = to_polydata(zero, faces)
            self.disp.point_data["D (mm)"] = np.zeros(len(zero))
            pl.add_mesh(self.disp, scalars="D (mm)", cmap="viridis", clim=DISP_RANGE_MM, smooth_shading=True, ambient=0.2,
                        scalar_bar_args=dict(title="mm", vertical=True, position_x=0.84, position_y=0.25, width=0.07,
                                             height=0.5, color="black", n_labels=5, fmt="%.0f"))
            pl.add_text("canonical pose: size of D", position="upper_left", font_size=9, color="black")
            pl.camera_position, pl.camera.view_angle = list(cam), 30
            pl.subplot(0, 0)

    def picture(self, frame: Frame, caption: str) -> Picture:
        from PIL import Image
        self.body.points[:] = frame.posed
        self.body.point_data["colour"][:] = frame.rgb
        self.body.Modified()
        if self.disp is not None:
            self.disp.points[:] = frame.canonical
            self.disp.point_data["D (mm)"][:] = frame.disp_mm
            self.disp.Modified()
        self.text.SetText(2, caption)
        # render before reading the pixels: after its first picture the off-screen plotter's screenshot
        # gives back the last rendered image, not the meshes as just updated
        self.plotter.render()
        return Picture(Image.fromarray(self.plotter.screenshot(return_img=True)))

    def close(self):
        self.plotter.close()
