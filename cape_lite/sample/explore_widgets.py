"""The latent explorer in JupyterLab: ipywidgets controls beside the explorer's vtk.js views,
which a small trame server in the kernel serves to an iframe (each update sends the changed
points, normals and scalars; the browser draws, rotates and zooms). :class:`ExplorerWidgets`
takes a :class:`cape_lite.sample.explore.LatentExplorer`, reads its ``state`` and calls its
``set``/``reset``/``random``/``request``; it listens for its updates. A saved notebook keeps a
static PNG of the explorer next to the widget (:func:`mimebundle`). Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.

ipywidgets and trame are imported when the widget is built (optional: only Jupyter needs them).
"""
from __future__ import annotations

import asyncio
import base64
import html as _html
import socket
import threading

from ..body.poses import MOTIONS, NAMED_POSES
from ..data.clothing import CLOTHING_TYPES
from .explore_state import ExplorerError
from .explore_view import answer_session_manager, faces_cells, vtk_views

__all__ = ["ExplorerWidgets", "status_html", "mimebundle"]


def status_html(status: dict) -> str:
    """The status line: the state in words, a refused input in red, the timings behind a
    'details' toggle, and a machine-readable ``.cape-state`` span (``data-updates``,
    ``data-settled``; only when ``status`` has ``updates``: the web page writes its own) for tests
    and tools."""
    out = (f"<span class='cape-state' data-updates='{status['updates']}' data-settled='{int(status['settled'])}'></span>"
           if "updates" in status else "") + f"<span class='cape-text'>{_html.escape(status['text'])}</span>"
    if status["message"]:
        out += f"<div class='cape-error' style='color:#b00020'><b>not applied:</b> {_html.escape(status['message'])}</div>"
    return out + (f"<details class='cape-details'><summary>timings</summary>"
                  f"<span class='cape-timings'>{_html.escape(status['details'])}</span></details>")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ExplorerWidgets:
    """The ipywidgets controls and the vtk.js view of one explorer ``ex``."""

    def __init__(self, ex):
        self.ex = ex
        self.controls = self._build_controls()
        self.server = self._widget = self._loop = None
        self._guard = False
        ex.listeners.append(self._on_update)

    # ---- controls --------------------------------------------------------------------
    def _build_controls(self) -> dict:
        import ipywidgets as w
        ex, s = self.ex, self.ex.state
        lay, style = w.Layout(width="400px"), {"description_width": "170px"}
        c = {}
        for k in range(ex.n_axes):
            c[f"z{k}"] = w.FloatSlider(value=float(s.sliders[k]), min=-3, max=3, step=0.05, description=ex.axis_labels[k],
                                       tooltip="position along this principal axis of the posterior, in posterior stds",
                                       layout=lay, style=style, continuous_update=True, readout_format=".2f")
        c["reset"] = w.Button(description="reset (mean z)", layout=w.Layout(width="130px"))
        c["random"] = w.Button(description="random z", layout=w.Layout(width="130px"))
        c["temperature"] = w.FloatSlider(value=s.temperature, min=0, max=2, step=0.05, layout=lay, style=style,
                                         description="T (scales the draw)",
                                         tooltip="temperature: scales the random draw's offset from its mixture mean")
        c["clothing"] = w.Dropdown(options=list(CLOTHING_TYPES), value=s.clothing, description="clothing", layout=lay,
                                   style=style)
        c["motion"] = w.Dropdown(options=["(named pose)"] + sorted(MOTIONS), description="motion", layout=lay, style=style,
                                 value=s.motion if s.pose_name is None else "(named pose)")
        c["frame"] = w.IntSlider(value=s.frame, min=0, max=s.n_frames - 1, description="frame", layout=lay, style=style)
        c["pose"] = w.Dropdown(options=sorted(NAMED_POSES), value=s.pose_name or "a-pose", description="pose",
                               layout=lay, style=style)
        for k in range(3):
            c[f"beta{k}"] = w.FloatSlider(value=float(s.betas[k]), min=-2.5, max=2.5, step=0.05, layout=lay, style=style,
                                          description=f"β{k + 1} (body shape)", readout_format=".2f")
        c["status"] = w.HTML(status_html(ex.status()), layout=w.Layout(width="400px"))
        c["status"].add_class("cape-status")
        self._wire(c)
        return c

    def _wire(self, c):
        ex = self.ex

        def guarded(fn):
            def cb(change=None):
                if self._guard:
                    return
                try:
                    fn(change)
                except ExplorerError:   # a refused input: the explorer shows the message, the last good state stays
                    pass
            return cb

        def on_pose(_):
            self._show(c["motion"], "(named pose)")
            ex.set(pose=c["pose"].value, now=False)

        def on_motion(_):
            if c["motion"].value == "(named pose)":
                ex.set(pose=c["pose"].value, now=False)
            else:
                ex.set(motion=c["motion"].value, now=False)

        def on_frame(_):
            self._show(c["motion"], ex.state.motion)
            ex.set(frame=c["frame"].value, pose=None, now=False)

        for k in range(ex.n_axes):
            c[f"z{k}"].observe(guarded(lambda _: ex.set(sliders=[c[f"z{j}"].value for j in range(ex.n_axes)],
                                                        now=False)), "value")
        for k in range(3):
            c[f"beta{k}"].observe(guarded(lambda _: ex.set(betas=[c[f"beta{j}"].value for j in range(3)], now=False)),
                                  "value")
        c["clothing"].observe(guarded(lambda _: ex.set(clothing=c["clothing"].value, now=False)), "value")
        c["temperature"].observe(guarded(lambda _: ex.set(temperature=c["temperature"].value, now=False)), "value")
        c["motion"].observe(guarded(on_motion), "value")
        c["pose"].observe(guarded(on_pose), "value")
        c["frame"].observe(guarded(on_frame), "value")
        c["reset"].on_click(guarded(lambda _: ex.reset()))
        c["random"].on_click(guarded(lambda _: ex.random()))

    def _show(self, widget, value):
        """Show ``value`` in ``widget`` without firing it (skipped when it already shows it:
        writing back the kernel's float32-rounded copy of a value the browser may already have
        moved on from would be a needless message per update while a slider is dragged)."""
        if isinstance(value, float) and isinstance(widget.value, float):
            if abs(widget.value - value) <= 1e-6:
                return
        elif widget.value == value:
            return
        self._guard = True
        try:
            widget.value = value
        finally:
            self._guard = False

    def _sync(self):
        """Show the state set from Python (set/reset/random) in the widgets."""
        c, s = self.controls, self.ex.state
        for k in range(self.ex.n_axes):
            self._show(c[f"z{k}"], float(s.sliders[k]))
        for k in range(3):
            self._show(c[f"beta{k}"], float(s.betas[k]))
        self._show(c["clothing"], s.clothing)
        self._show(c["temperature"], float(s.temperature))
        self._show(c["frame"], s.frame)
        self._show(c["motion"], s.motion if s.pose_name is None else "(named pose)")
        if s.pose_name in NAMED_POSES:
            self._show(c["pose"], s.pose_name)

    def _show_status(self):
        self.controls["status"].value = status_html(self.ex.status())

    def _on_update(self, ex):
        if self.server is not None and ex.last_frame is not None:   # the frame first, then the widgets
            self._loop.call_soon_threadsafe(self._push, ex.last_frame.payload(), ex.caption())
        self._sync()
        self._show_status()

    def _push(self, geo, caption):
        """On the view server's loop: the new frame's arrays into the trame state (sent at once)."""
        if self.server is not None:
            with self.server.state as state:
                state.cape_geo, state.cape_caption = geo, caption

    # ---- the view ----------------------------------------------------------------------
    def widget(self):
        """Controls on the left, the vtk.js views (an iframe of the kernel's trame server) on the right."""
        if self._widget is not None:
            return self._widget
        import ipywidgets as w
        try:
            from IPython import get_ipython
            kernel = getattr(get_ipython(), "kernel", None)
        except ImportError:
            kernel = None
        if kernel is None:
            raise RuntimeError("the interactive explorer needs a Jupyter kernel (JupyterLab); outside Jupyter use "
                               "`python -m cape_lite explore` or .snapshot()")
        W, H = self.ex.window_size
        src = self._start_server()
        view = w.HTML(f"<iframe src='{src}' class='cape-view-frame' style='width:{W}px; height:{H}px; border:0'></iframe>",
                      layout=w.Layout(width=f"{W + 8}px", min_width=f"{W + 8}px", height=f"{H + 8}px"))
        c = self.controls
        head = w.HTML("<b>CAPE latent explorer</b><br><small>sliders: the posterior's principal axes (PC), in stds; "
                      "drag in either view to rotate, scroll to zoom (the views are linked)</small>")
        left = w.VBox([head] + [c[f"z{k}"] for k in range(self.ex.n_axes)] +
                      [w.HBox([c["reset"], c["random"]]), c["temperature"], c["clothing"], c["motion"], c["frame"],
                       c["pose"], c["beta0"], c["beta1"], c["beta2"], c["status"]])
        self._widget = w.HBox([left, view])
        self._widget.add_class("cape-latent-explorer")
        return self._widget

    def _start_server(self) -> str:
        """A trame server on the kernel's event loop serving the two vtk.js views; its URL."""
        from trame.app import get_server
        from trame.ui.html import DivLayout
        ex = self.ex
        self.server = server = get_server(f"cape-explore-{id(self)}", client_type="vue3")
        server.state.update(cape_geo=ex.last_frame.payload(), cape_polys=faces_cells(ex.maker.faces),
                            cape_caption=ex.caption(), trame__title="CAPE latent explorer")
        with DivLayout(server) as layout:
            layout.root.style = "width:100vw; height:100vh; margin:0; overflow:hidden"
            vtk_views("cape_geo", "cape_polys", ex.camera, ex.show_disp)
        answer_session_manager(server)
        port = _free_port()
        # its own thread and event loop (as pyvista's trame backend does): the page can load, and
        # frames arrive, while the kernel is busy running later cells
        self._loop = loop = asyncio.new_event_loop()
        ready = threading.Event()
        server.controller.on_server_ready.add(lambda **_: ready.set())

        def run():
            asyncio.set_event_loop(loop)
            loop.run_until_complete(server.start(exec_mode="coroutine", thread=True, port=port, host="127.0.0.1",
                                                 open_browser=False, show_connection_info=False,
                                                 disable_logging=True, timeout=0))
        threading.Thread(target=run, name="cape-explorer-views", daemon=True).start()
        ready.wait(60)
        import pyvista as pv
        proxy = pv.global_theme.trame   # a JupyterHub behind jupyter-server-proxy: pyvista's settings
        if proxy.server_proxy_enabled:
            return f"{proxy.server_proxy_prefix or ''}{port}/index.html"
        return f"http://127.0.0.1:{port}/index.html"

    def close(self):
        if self.ex.listeners and self._on_update in self.ex.listeners:
            self.ex.listeners.remove(self._on_update)
        server, self.server, self._widget = self.server, None, None
        if server is not None:
            try:
                asyncio.run_coroutine_threadsafe(server.stop(), self._loop)
            except Exception:  # the loop is gone: the server goes with the process
                pass


def mimebundle(ex, include=None, exclude=None) -> dict:
    """The explorer in a notebook: the live widget and a static PNG of its state (what a saved
    notebook, or one run under nbval, shows instead of an empty box)."""
    png = base64.b64encode(ex.snapshot()._repr_png_()).decode()
    try:
        bundle = ex.widget()._repr_mimebundle_(include=include, exclude=exclude) or {}
    except Exception as e:  # no trame/jupyter frontend: the picture alone
        bundle = {"text/plain": f"{ex!r} (interactive view unavailable: {e})"}
    if isinstance(bundle, tuple):
        bundle = bundle[0]
    bundle = dict(bundle)
    bundle["image/png"] = png
    return bundle

