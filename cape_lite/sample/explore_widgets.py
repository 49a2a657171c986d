"""The latent explorer's controls in JupyterLab: ipywidgets sliders, menus and buttons beside
pyvista's trame view, wired to a :class:`cape_lite.sample.explore.LatentExplorer` (which inherits this
class); callbacks only set the state and request an update. A saved notebook keeps a static PNG
of the explorer next to the widget (:meth:`ExplorerWidgets._repr_mimebundle_`). Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.
"""
from __future__ import annotations

import base64

import numpy as np

from ..data.clothing import CLOTHING_TYPES
from ..body.poses import MOTIONS, NAMED_POSES

__all__ = ["ExplorerWidgets"]


class ExplorerWidgets:
    """The ipywidgets layer of :class:`cape_lite.sample.explore.LatentExplorer` (its state, decoding and
    view live there)."""

    def _status_text(self):
        t = self.timings
        # a machine-readable state for tests and tools: the update count and whether it has settled
        state = f"<span class='cape-state' data-updates='{self.n_updates}' data-settled='{int(self.settled)}'></span>"
        if self.message:
            return state + f"<span style='color:#b00020'><b>not applied:</b> {self.message}</span>"
        return state + (f"decode {t.get('decode_ms', 0):.0f} ms · pose {t.get('pose_ms', 0):.0f} ms · "
                f"push {t.get('push_ms', 0):.0f} ms · render {t.get('render_ms', 0):.0f} ms · total {t.get('total_ms', 0):.0f} ms "
                f"(update {self.n_updates}, decodes {self.n_decodes})")

    def _show_status(self):
        if self._controls is not None:
            self._controls["status"].value = self._status_text()
            self._sync_controls()

    def _sync_controls(self):
        """Show the state set from Python (set/reset/random) in the widgets, without firing them.
        A widget that already shows the state is left alone: writing it again would send the
        kernel's (float32-rounded) copy of a value the browser may already have moved on from,
        a needless message per update while a slider is dragged."""
        c = self._controls
        if getattr(self, "_guard", False):
            return
        self._guard = True

        def show(widget, value):
            if isinstance(value, float) and isinstance(widget.value, float):
                if abs(widget.value - value) <= 1e-6:
                    return
            elif widget.value == value:
                return
            widget.value = value
        try:
            for k in range(self.n_axes):
                show(c[f"z{k}"], float(self.sliders[k]))
            for k in range(3):
                show(c[f"beta{k}"], float(self.betas[k]))
            show(c["clothing"], self.clothing)
            show(c["temperature"], float(self.temperature))
            show(c["frame"], self.frame)
            show(c["motion"], self.motion if self.pose_name is None else "(named pose)")
            if self.pose_name in NAMED_POSES:
                show(c["pose"], self.pose_name)
        finally:
            self._guard = False

    def controls(self):
        """The ipywidgets controls (built once): a dict of name → widget."""
        if self._controls is not None:
            return self._controls
        import ipywidgets as w
        lay = w.Layout(width="330px")
        c = {}
        ex = self.posterior["explained"]
        for k in range(self.n_axes):
            c[f"z{k}"] = w.FloatSlider(value=0.0, min=-3, max=3, step=0.05, description=f"axis {k + 1}",
                                       tooltip=f"{100 * ex[k]:.0f} % of the posterior variance", layout=lay,
                                       continuous_update=True, readout_format=".2f")
        c["clothing"] = w.Dropdown(options=list(CLOTHING_TYPES), value=self.clothing, description="clothing", layout=lay)
        c["motion"] = w.Dropdown(options=["(named pose)"] + sorted(MOTIONS), value=self.motion if self.pose_name is None
                                 else "(named pose)", description="motion", layout=lay)
        c["frame"] = w.IntSlider(value=self.frame, min=0, max=self.n_frames - 1, description="frame", layout=lay)
        c["pose"] = w.Dropdown(options=sorted(NAMED_POSES), value=self.pose_name or "a-pose", description="pose", layout=lay)
        for k in range(3):
            c[f"beta{k}"] = w.FloatSlider(value=float(self.betas[k]), min=-2.5, max=2.5, step=0.05,
                                          description=f"β{k + 1}", layout=lay)
        c["temperature"] = w.FloatSlider(value=self.temperature, min=0, max=2, step=0.05, description="T", layout=lay)
        c["reset"] = w.Button(description="reset", layout=w.Layout(width="110px"))
        c["random"] = w.Button(description="random z", layout=w.Layout(width="110px"))
        c["status"] = w.HTML(self._status_text(), layout=w.Layout(width="340px"))
        self._controls = c
        self._guard = False

        def guarded(fn):
            def cb(change=None):
                if self._guard:
                    return
                try:
                    fn(change)
                except ValueError as e:  # the explorer's refusals: ExplorerError, PoseError, ClothingTypeError
                    self.message = str(e)
                    self._show_status()
            return cb

        def on_slider(_):
            self.sliders = np.array([c[f"z{k}"].value for k in range(self.n_axes)], np.float32)
            self.request()

        def on_beta(_):
            self.set(betas=[c[f"beta{k}"].value for k in range(3)], now=False)
            self.request()

        def on_motion(_):
            if c["motion"].value == "(named pose)":
                self.set(pose=c["pose"].value, now=False)
            else:
                self.set(motion=c["motion"].value, now=False)
            self.request()

        def on_pose(_):
            c["motion"].value = "(named pose)"
            self.set(pose=c["pose"].value, now=False)
            self.request()

        def on_frame(_):
            if self.pose_name is not None:
                self._guard = True
                c["motion"].value = self.motion
                self._guard = False
            self.set(frame=c["frame"].value, pose=None, now=False)
            self.request()

        def zero_sliders():
            self._guard = True
            for k in range(self.n_axes):
                c[f"z{k}"].value = 0.0
            self._guard = False

        def on_reset(_):
            zero_sliders()
            self.reset()

        def on_random(_):
            zero_sliders()
            self.random()

        for k in range(self.n_axes):
            c[f"z{k}"].observe(guarded(on_slider), "value")
        for k in range(3):
            c[f"beta{k}"].observe(guarded(on_beta), "value")
        c["clothing"].observe(guarded(lambda _: (self.set(clothing=c["clothing"].value, now=False), self.request())), "value")
        c["motion"].observe(guarded(on_motion), "value")
        c["pose"].observe(guarded(on_pose), "value")
        c["frame"].observe(guarded(on_frame), "value")
        c["temperature"].observe(guarded(lambda _: self.set(temperature=c["temperature"].value, now=False)), "value")
        c["reset"].on_click(guarded(on_reset))
        c["random"].on_click(guarded(on_random))
        return c

    def widget(self):
        """The app (built once per explorer): controls on the left, pyvista's trame view on the right."""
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
        try:
            import trame_pyvista  # noqa: F401  (registers the trame backends)
        except ImportError:
            pass
        c = self.controls()
        W, H = self.window_size
        view = self._plotter.show(jupyter_backend="trame", return_viewer=True, auto_close=False, jupyter_kwargs=dict(
            mode="server", collapse_menu=True, add_menu=False, width=f"{W + 20}px", height=f"{H + 20}px"))
        self._view = getattr(view, "viewer", None)
        server = getattr(self._view, "server", None)
        if server is not None:
            server.controller.on_client_connected.add(self._greet_client)
        if hasattr(view, "layout"):  # a fixed size: the iframe would otherwise shrink to fit the HBox
            view.layout.width = view.layout.min_width = f"{W + 24}px"
            view.layout.height = f"{H + 24}px"
        left = w.VBox([w.HTML("<b>CAPE latent explorer</b> — sliders: principal axes of the posterior (in stds)")] +
                      [c[f"z{k}"] for k in range(self.n_axes)] + [w.HBox([c["reset"], c["random"]]), c["temperature"],
                      c["clothing"], c["motion"], c["frame"], c["pose"], c["beta0"], c["beta1"], c["beta2"], c["status"]])
        self._widget = w.HBox([left, view])
        self._widget.add_class("cape-latent-explorer")
        return self._widget

    def _repr_mimebundle_(self, include=None, exclude=None):
        png = base64.b64encode(self.snapshot()._repr_png_()).decode()
        try:
            bundle = self.widget()._repr_mimebundle_(include=include, exclude=exclude) or {}
        except Exception as e:  # no trame/jupyter frontend: the picture alone
            self.message = f"interactive view unavailable: {e}"
            bundle = {"text/plain": repr(self)}
        if isinstance(bundle, tuple):
            bundle = bundle[0]
        bundle = dict(bundle)
        bundle["image/png"] = png
        return bundle
