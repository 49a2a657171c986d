"""The latent explorer as a web page (``python -m cape_lite explore``): controls in a drawer, the
explorer's two vtk.js views (linked cameras) beside them, on localhost. Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.

**One state per browser session.** The page keeps its state (sliders, menus, camera) in the
browser — trame's client-only state, never shared — and asks the server for the frame of that
state (:func:`answer`, a trame trigger); the server keeps no session state at all, only the
shared decode cache of one :class:`~cape_lite.sample.explore.LatentExplorer`. A second tab or
browser starts from the default state and moves independently. A session has at most one request
in flight; inputs meanwhile collapse into the next one (the last state wins).
"""
from __future__ import annotations

import time

import numpy as np

from ..body.poses import MOTIONS
from ..data.clothing import CLOTHING_TYPES
from ..data.synthcape import load_sample
from .explore import ExplorerError, LatentExplorer
from .explore_state import ExplorerState
from .explore_view import LABEL_HELP, answer_session_manager, faces_cells, vtk_views
from .explore_widgets import status_html
from .generate import load_pretrained, posterior_axes, posterior_codes

__all__ = ["answer", "build_app", "serve"]


def answer(ex: LatentExplorer, d: dict, what: str = "frame") -> dict:
    """The server's reply to one browser session: its state ``d`` (:meth:`ExplorerState.to_dict`)
    after the action ``what`` ('frame', 'random', 'reset', 'temperature'), as ``state`` (when the
    action changed the code), ``geo`` (the frame's arrays), ``caption`` and ``status`` (HTML; a
    refused state is a message there and no ``geo``: the page keeps its last good frame)."""
    t0 = time.perf_counter()
    try:
        s: ExplorerState = ex.state.from_dict(d)
        if what == "random":
            s.draw = ex.new_draw()
            s.sliders[:] = 0
        elif what == "reset":
            s.z_base, s.draw, s.sliders[:] = ex.posterior["mean"].copy(), None, 0
        if s.draw is not None and what in ("random", "temperature"):
            s.z_base = ex.maker.random_z(s.clothing, s.draw, s.temperature)
        fr, t = ex.maker.frame(s.check())
    except (ExplorerError, ValueError, TypeError, KeyError) as e:
        msg = str(e) if isinstance(e, ExplorerError) else f"{type(e).__name__}: {e}"
        return {"status": status_html({"text": "", "details": "", "message": msg})}
    geo = fr.payload()
    t["push_ms"] = (time.perf_counter() - t0) * 1e3 - t["decode_ms"] - t["pose_ms"]
    details = (f"server: decode {t['decode_ms']:.0f} ms · pose {t['pose_ms']:.0f} ms · pack {t['push_ms']:.0f} ms · "
               f"decodes (all sessions) {ex.n_decodes}")
    text = f"{s.clothing}, {s.where()} · |z| = {np.linalg.norm(ex.maker.z(s)):.2f}"
    return {"state": s.to_dict() if what in ("random", "reset", "temperature") else None, "geo": geo,
            "caption": f"{s.clothing}, {s.where()}",
            "status": status_html({"text": text, "details": details, "message": ""})}


# the page's side of a session: one request in flight, inputs meanwhile collapse into the next
SESSION_JS = r"""
window.capeSession = {pending: null, busy: false, t: null, n: 0, latencies: []};
// the state lives in the page's URL (after '#'): a reload, a bookmark or a shared link shows it again
window.capeToUrl = function () {
  const st = window.trame.state, n = st.get('cape_n_axes'), r = (x, k) => Number(x).toFixed(k);
  const q = new URLSearchParams();
  q.set('clothing', st.get('clothing')); q.set('motion', st.get('motion')); q.set('frame', Math.round(st.get('frame')));
  q.set('T', r(st.get('temperature'), 2));
  q.set('z', [...Array(n).keys()].map(k => r(st.get('z' + k), 2)).join(','));
  q.set('beta', [0, 1, 2].map(k => r(st.get('beta' + k), 2)).join(','));
  const d = st.get('cape_draw');
  if (d !== null && d !== undefined) { q.set('draw', d); q.set('zb', st.get('cape_zbase').map(x => r(x, 5)).join(',')); }
  history.replaceState(null, '', '#' + q.toString());
};
window.capeFromUrl = function () {
  // apply a state from the URL (the server checks it; a refused one is a message on the page)
  if (!location.hash || location.hash.length < 2) return false;
  const st = window.trame.state, q = new URLSearchParams(location.hash.slice(1)), n = st.get('cape_n_axes');
  const num = (s) => { const x = Number(s); return Number.isFinite(x) ? x : null; };
  if (q.has('clothing')) st.set('clothing', q.get('clothing'));
  if (q.has('motion')) st.set('motion', q.get('motion'));
  if (q.has('frame') && num(q.get('frame')) !== null) st.set('frame', num(q.get('frame')));
  if (q.has('T') && num(q.get('T')) !== null) st.set('temperature', num(q.get('T')));
  (q.get('z') || '').split(',').slice(0, n).forEach((v, k) => { if (num(v) !== null && v !== '') st.set('z' + k, num(v)); });
  (q.get('beta') || '').split(',').slice(0, 3).forEach((v, k) => { if (num(v) !== null && v !== '') st.set('beta' + k, num(v)); });
  if (q.has('draw') && q.has('zb')) {
    const zb = q.get('zb').split(',').map(Number);
    if (zb.length === st.get('cape_zbase').length && zb.every(Number.isFinite)) {
      st.set('cape_draw', num(q.get('draw'))); st.set('cape_zbase', zb);
    }
  }
  window.capeRequest('frame');
  return true;
};
window.capeBoot = function (k) {
  // once trame's state exists: restore the URL's state, else write the default one into the URL
  k = k || 0;
  if (!(window.trame && window.trame.state && window.trame.state.get('cape_n_axes'))) {
    if (k < 400) setTimeout(() => window.capeBoot(k + 1), 25);
    return;
  }
  if (!window.capeFromUrl()) window.capeToUrl();
};
window.capeRequest = function (what) {
  const S = window.capeSession;
  what = what || 'frame';
  if (S.t === null) S.t = performance.now();
  if (what !== 'frame' || S.pending === null) S.pending = what;
  window.trame.state.set('cape_settled', false);
  if (!S.busy) setTimeout(window.capePump, 0);
};
window.capePump = async function () {
  const S = window.capeSession, st = window.trame.state;
  if (S.busy) return;
  S.busy = true;
  try {
    while (S.pending !== null) {
      const what = S.pending, t0 = S.t;
      S.pending = null; S.t = null;
      const n = st.get('cape_n_axes');
      const d = {z_base: st.get('cape_zbase'), draw: st.get('cape_draw'), clothing: st.get('clothing'),
                 motion: st.get('motion'), frame: Math.round(st.get('frame')), temperature: st.get('temperature'),
                 sliders: [...Array(n).keys()].map(k => st.get('z' + k)),
                 betas: [0, 1, 2].map(k => st.get('beta' + k))};
      let r;
      try { r = await window.trame.trigger('cape_frame', [d, what]); }
      catch (e) { r = {status: "<div class='cape-error' style='color:#b00020'><b>not applied:</b> " + e + "</div>"}; }
      if (r.state) {
        st.set('cape_zbase', r.state.z_base); st.set('cape_draw', r.state.draw);
        r.state.sliders.forEach((v, k) => st.set('z' + k, v));
      }
      if (r.geo) { st.set('cape_geo', r.geo); st.set('cape_caption', r.caption); window.capeToUrl(); }
      st.set('cape_status', r.status);
      S.n += 1;
      if (r.geo && t0 !== null) {
        await new Promise(res => requestAnimationFrame(() => requestAnimationFrame(res)));
        S.latencies.push(performance.now() - t0);
      }
    }
  } finally {
    S.busy = false;
    st.set('cape_n', S.n);
    st.set('cape_settled', S.pending === null);
  }
};
"""


def build_app(ex: LatentExplorer, server=None):
    """A trame (Vue 3 / Vuetify 3) page: the controls in a drawer, the explorer's two vtk.js views.
    Every control's value lives in the browser session (client-only state). Returns the server."""
    from trame.app import get_server
    from trame.ui.vuetify3 import SinglePageWithDrawerLayout
    from trame.widgets import client, html
    from trame.widgets import vuetify3 as v3

    server = server or get_server("cape-explore", client_type="vue3")
    state, s = server.state, ex.state
    zs = [f"z{k}" for k in range(ex.n_axes)]
    session_keys = zs + ["clothing", "motion", "frame", "beta0", "beta1", "beta2", "temperature", "cape_zbase",
                         "cape_draw", "cape_geo", "cape_caption", "cape_status", "cape_n", "cape_settled"]
    first = answer(ex, s.to_dict())
    state.update({k: 0.0 for k in zs})
    state.update(clothing=s.clothing, clothing_types=list(CLOTHING_TYPES), motion=s.motion, motions=sorted(MOTIONS),
                 frame=0, n_frames=s.n_frames, beta0=0.0, beta1=0.0, beta2=0.0, temperature=s.temperature,
                 cape_zbase=s.z_base.tolist(), cape_draw=None, cape_n_axes=ex.n_axes, cape_geo=first["geo"],
                 cape_caption=first["caption"], cape_status=first["status"], cape_n=0, cape_settled=True,
                 cape_polys=faces_cells(ex.maker.faces), trame__title="CAPE-lite latent explorer")
    state.client_only(*session_keys)
    server.controller.trigger("cape_frame")(lambda d, what="frame": answer(ex, d, what))
    answer_session_manager(server)

    ask = "window.capeRequest('frame')"
    with SinglePageWithDrawerLayout(server) as layout:
        layout.title.set_text("CAPE-lite latent explorer")
        client.Script(SESSION_JS)
        client.ClientTriggers(ref="cape_boot", mounted="window.capeBoot(0)")
        with layout.drawer as drawer:
            drawer.width = 360
            with v3.VContainer(classes="pa-3"):
                html.Div(v_html=("`<span class='cape-state' data-updates='${cape_n}' "
                                 "data-settled='${cape_settled ? 1 : 0}'></span>` + cape_status",),
                         classes="text-body-2 mb-2 pa-2 cape-status", style="background:#f4f4f6; border-radius:4px",
                         title=LABEL_HELP["z"])
                html.Div("Outfit code z: position along the principal axes (PC) of the training posterior, in "
                         "posterior stds (σ).", classes="text-caption mb-1")
                with html.Details(classes="text-caption mb-2 cape-legend"):
                    html.Summary("what the labels mean")
                    with html.Ul(style="padding-left:16px"):
                        for key in ("pc", "z", "temperature", "clothing", "disp"):
                            html.Li(LABEL_HELP[key], classes=f"cape-legend-{key}")
                for k, n in enumerate(zs):
                    html.Div(f"{ex.axis_labels[k]}: {{{{ Number({n}).toFixed(2) }}}} σ", classes="text-body-2 cape-z-label",
                             title=LABEL_HELP["pc"])
                    v3.VSlider(v_model=(n, 0.0), min=-3, max=3, step=0.05, hide_details=True, density="compact",
                               classes=f"cape-z{k}", update_modelValue=ask)
                with html.Div(classes="d-flex ga-2 my-2"):
                    v3.VBtn("reset (mean z)", click="window.capeRequest('reset')", classes="cape-reset", size="small")
                    v3.VBtn("random z", click="window.capeRequest('random')", classes="cape-random", size="small")
                html.Div("temperature T: {{ Number(temperature).toFixed(2) }} — "
                         "{{ cape_draw === null ? 'scales a random draw: press “random z” first' : "
                         "'scales the current random draw' }}", classes="text-body-2 cape-t-label",
                         title=LABEL_HELP["temperature"])
                v3.VSlider(v_model=("temperature", s.temperature), min=0, max=2, step=0.05, hide_details=True,
                           density="compact", classes="cape-temperature", update_modelValue="window.capeRequest('temperature')")
                v3.VSelect(v_model=("clothing", s.clothing), items=("clothing_types",), label="clothing type",
                           density="compact", classes="cape-clothing mt-2", hide_details=True, update_modelValue=ask,
                           title=LABEL_HELP["clothing"])
                v3.VSelect(v_model=("motion", s.motion), items=("motions",), label="motion", density="compact",
                           hide_details=True, classes="cape-motion mt-2", update_modelValue=ask)
                html.Div("frame: {{ Math.round(frame) + 1 }} / {{ n_frames }}", classes="text-body-2 mt-2")
                v3.VSlider(v_model=("frame", 0), min=0, max=("n_frames - 1",), step=1, hide_details=True,
                           density="compact", classes="cape-frame", update_modelValue=ask)
                for k in range(3):
                    html.Div(f"β{k + 1} (body shape): {{{{ Number(beta{k}).toFixed(2) }}}}", classes="text-body-2")
                    v3.VSlider(v_model=(f"beta{k}", 0.0), min=-2.5, max=2.5, step=0.05, hide_details=True,
                               density="compact", classes=f"cape-beta{k}", update_modelValue=ask)
                html.Div("Drag in either view to rotate, scroll to zoom, shift-drag to pan; the two views move "
                         "together (resizing the window frames the body again). This page's state is its own: other "
                         "tabs do not see it; the address bar holds it (reload or bookmark to keep it).",
                         classes="text-caption mt-2 text-medium-emphasis")
        with layout.content:
            with html.Div(style="height: calc(100vh - 64px - 24px); width: 100%"):
                vtk_views("cape_geo", "cape_polys", ex.camera, ex.show_disp)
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
