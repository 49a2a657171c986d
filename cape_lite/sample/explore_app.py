"""The latent explorer as a trame web page (``python -m cape_lite explore``): the same
:class:`cape_lite.sample.explore.LatentExplorer`, its controls in a Vuetify drawer and its plotter as a
server-rendered view, on localhost. Taught in ``notebooks/06_sampling_and_latent_space.ipynb``.
"""
from __future__ import annotations

from ..data.clothing import CLOTHING_TYPES
from .explore import ExplorerError, LatentExplorer
from ..body.poses import MOTIONS
from .generate import load_pretrained, posterior_axes, posterior_codes
from ..data.synthcape import load_sample

__all__ = ["build_app", "serve"]


def build_app(ex: LatentExplorer, server=None):
    """A trame (Vue 3 / Vuetify 3) page: the controls in a drawer, the explorer's plotter as a
    server-rendered view. Returns the trame server."""
    from trame.app import get_server
    from trame.ui.vuetify3 import SinglePageWithDrawerLayout
    from trame.widgets import html
    from trame.widgets import vuetify3 as v3
    from trame_pyvista import PyVistaRemoteView

    server = server or get_server("cape-explore", client_type="vue3")
    state = server.state
    names = [f"z{k}" for k in range(ex.n_axes)]
    for n in names:
        state[n] = 0.0
    state.update(clothing=ex.clothing, clothing_types=list(CLOTHING_TYPES), motion=ex.motion, motions=sorted(MOTIONS),
                 frame=0, n_frames=ex.n_frames, beta0=0.0, beta1=0.0, beta2=0.0, temperature=ex.temperature,
                 status=ex._status_text(), n_updates=ex.n_updates)

    def push_status():
        state.status = ex._status_text()
        state.n_updates = ex.n_updates

    @state.change(*names)
    def _on_z(**kw):
        try:
            ex.set(sliders=[float(kw.get(n, state[n])) for n in names])
        except ExplorerError:
            pass
        push_status()

    @state.change("clothing", "motion", "frame", "beta0", "beta1", "beta2", "temperature")
    def _on_other(clothing, motion, frame, beta0, beta1, beta2, temperature, **_):
        try:
            ex.set(clothing=clothing, motion=motion, frame=int(frame), betas=[beta0, beta1, beta2],
                   temperature=float(temperature))
        except (ExplorerError, ValueError, TypeError):
            pass
        push_status()

    def on_reset():
        with state:
            for n in names:
                state[n] = 0.0
        ex.reset()
        push_status()

    def on_random():
        with state:
            for n in names:
                state[n] = 0.0
        ex.random()
        push_status()

    with SinglePageWithDrawerLayout(server) as layout:
        layout.title.set_text("CAPE-lite latent explorer")
        with layout.drawer as drawer:
            drawer.width = 340
            with v3.VContainer(classes="pa-2"):
                html.Div("z along the posterior's principal axes (in stds)", classes="text-caption")
                for k, n in enumerate(names):
                    v3.VSlider(v_model=(n, 0.0), min=-3, max=3, step=0.05, label=f"axis {k + 1}", hide_details=True,
                               density="compact", classes=f"cape-z{k}", thumb_label=True)
                with html.Div(classes="d-flex ga-2 my-2"):
                    v3.VBtn("reset", click=on_reset, classes="cape-reset", size="small")
                    v3.VBtn("random z", click=on_random, classes="cape-random", size="small")
                v3.VSlider(v_model=("temperature", ex.temperature), min=0, max=2, step=0.05, label="T", hide_details=True,
                           density="compact")
                v3.VSelect(v_model=("clothing", ex.clothing), items=("clothing_types",), label="clothing", density="compact",
                           classes="cape-clothing", hide_details=True)
                v3.VSelect(v_model=("motion", ex.motion), items=("motions",), label="motion", density="compact",
                           hide_details=True)
                v3.VSlider(v_model=("frame", 0), min=0, max=("n_frames - 1",), step=1, label="frame", hide_details=True,
                           density="compact")
                for k in range(3):
                    v3.VSlider(v_model=(f"beta{k}", 0.0), min=-2.5, max=2.5, step=0.05, label=f"β{k + 1}",
                               hide_details=True, density="compact")
                html.Div(v_html=("status",), classes="text-caption mt-2 cape-status")
                html.Div("{{ n_updates }}", classes="cape-n-updates", style="display:none")
        with layout.content:
            with v3.VContainer(fluid=True, classes="pa-0 fill-height"):
                view = PyVistaRemoteView(ex._plotter, interactive_ratio=1, still_ratio=1)
    ex._view = view
    server.controller.on_client_connected.add(ex._greet_client)  # every new tab gets the current frame
    return server


def serve(checkpoint=None, port: int = 8080, host: str = "127.0.0.1", open_browser: bool = False, **kw):
    """Serve the explorer of ``checkpoint`` (the shipped generator when None) on http://host:port/.
    The sliders' axes come from the posterior of the shipped SynthCAPE sample (load_sample) when
    its body fits the model's. Blocks until stopped (Ctrl-C)."""
    model, info = load_pretrained(checkpoint) if checkpoint is not None else load_pretrained()
    kw.setdefault("gmm", info.get("latent_density") or False)
    posterior = None
    try:
        data = load_sample()
        if data.num_vertices == model.num_vertices:
            posterior = posterior_axes(posterior_codes(model, data))
    except Exception:  # another body, or no sample shipped: z's own axes
        posterior = None
    ex = LatentExplorer(model, posterior=posterior, **kw)
    server = build_app(ex)
    print(f"CAPE-lite latent explorer on http://{host}:{port}/ (Ctrl-C to stop)", flush=True)
    server.start(port=port, host=host, open_browser=open_browser, show_connection_info=False)
    return 0
