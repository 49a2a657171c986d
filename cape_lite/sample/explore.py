"""The interactive latent-space explorer: a dressed body whose outfit code z, clothing type,
pose (a motion and its frame, or a named pose) and body shape β1–β3 are set by controls, in two
rotatable, zoomable 3D views with linked cameras. Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.

The rooms:

- :mod:`~cape_lite.sample.explore_state` — :class:`ExplorerState`, what the controls set, checked;
- this module — :class:`FrameMaker` (a state → the arrays it shows: decode with a cache, skin)
  and :class:`LatentExplorer` (one state, its update scheduler and its listeners);
- :mod:`~cape_lite.sample.explore_view` — the pictures: vtk.js views in the browser, a pyvista
  snapshot off-screen;
- :mod:`~cape_lite.sample.explore_widgets` — the JupyterLab controls (ipywidgets) and view;
- :mod:`~cape_lite.sample.explore_app` — ``python -m cape_lite explore``, one state per browser
  session.

How it stays fast (the habits of viser's and aitviewer's SMPL viewers): a control only records
the new state; an update decodes (cached per (z, type, pose): β or revisiting a frame costs no
decode), skins, and sends the points, normals and scalars that changed to the browser, which draws
them with vtk.js — the server renders nothing per update, and rotating or zooming never leaves the
browser. Slider storms collapse: at most one update per ``min_interval`` in a kernel, one in
flight per browser session in the app.

The sliders move z along the principal axes of the training posterior
(:func:`cape_lite.sample.generate.posterior_axes`), in posterior stds; "random z" draws from the
checkpoint's latent mixture (``cape_lite.nn.latent``) when there is one, else from N(0, T² I); the
temperature T rescales the current random draw at once (the same draw, its offset from the type's mean code scaled).
"""
from __future__ import annotations

import asyncio
import time
from collections import OrderedDict

import numpy as np
import torch

from ..body.poses import MOTIONS, check_poses, named_pose, pose_condition
from ..body.smpl import BodyModel, load_body_cached
from ..data.clothing import clothing_one_hot
from ..nn.model import clothed_region_mask
from ..viz import Picture, clothing_rgb
from .explore_state import ExplorerError, ExplorerState, axis_labels
from .explore_view import Frame, Snapshot, vertex_normals, view_cameras
from .explore_widgets import ExplorerWidgets, mimebundle
from .generate import load_pretrained, posterior_axes

__all__ = ["LatentExplorer", "ExplorerError", "ExplorerState", "FrameMaker", "explorer"]


SPAN_BETAS = (0.0, 0.5)   # β1 (stature) of the bodies the cameras frame
SPAN_CLOTH_M = 0.03       # room for the clothing layer around the bare body (m)


class FrameMaker:
    """A state → its :class:`~cape_lite.sample.explore_view.Frame`, for one model and body:
    decodes (with an LRU cache of ``cache_size`` fields per (z, pose, type)), masks, skins; and
    draws random codes. Shared by every state (every browser session) of one explorer."""

    def __init__(self, model, body: BodyModel, posterior: dict, gmm=None, cache_size: int = 256):
        self.model, self.body, self.posterior, self.gmm = model, body, posterior, gmm
        self.faces = np.asarray(body.faces, dtype=np.int64)
        self.mask = torch.as_tensor(clothed_region_mask(body), dtype=torch.float32)[:, None]
        self.parts = np.asarray(body.part_labels) if getattr(body, "part_labels", None) is not None else None
        self.cache: OrderedDict = OrderedDict()
        self.cache_size = int(cache_size)
        self.n_decodes = 0

    def z(self, s: ExplorerState) -> np.ndarray:
        """The code (nz,) of ``s``: its base code plus its sliders along the posterior axes."""
        n = s.n_axes
        return (s.z_base + (s.sliders * self.posterior["std"][:n]) @ self.posterior["axes"][:n]).astype(np.float32)

    def decode(self, z: np.ndarray, pose: np.ndarray, clothing: str) -> torch.Tensor:
        key = (z.tobytes(), pose.tobytes(), clothing)
        hit = self.cache.get(key)
        if hit is not None:
            self.cache.move_to_end(key)
            return hit
        p = next(self.model.parameters())
        with torch.no_grad():
            rot = pose_condition(torch.as_tensor(pose, dtype=torch.float64)[None]).to(p)
            d = self.model.decode(torch.as_tensor(z)[None].to(p), rot, clothing_one_hot(clothing).to(p))[0].cpu().float()
        d = d * self.mask
        self.cache[key] = d
        self.n_decodes += 1
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return d

    def _skin(self, betas, pose, d) -> np.ndarray:
        dt = self.body.dtype
        with torch.no_grad():
            out = self.body(torch.as_tensor(betas)[None].to(dt), torch.as_tensor(pose)[None].to(dt),
                            displacements=torch.as_tensor(d)[None].to(dt))
        return out.vertices[0].detach().cpu().numpy().astype(np.float64)

    def frame(self, s: ExplorerState, canonical: bool = True):
        """(the frame of ``s``, timings in ms: decode, pose). Raises :class:`ExplorerError`."""
        z, pose = self.z(s), s.pose()
        if not np.isfinite(z).all():
            raise ExplorerError("z contains NaN or inf")
        try:
            check_poses(pose[None])
        except ValueError as e:
            raise ExplorerError(str(e)) from None
        t0 = time.perf_counter()
        d = self.decode(z, pose, s.clothing)
        t1 = time.perf_counter()
        v = self._skin(s.betas, pose, d)
        dn = d.numpy()
        cano = self._skin(s.betas, np.zeros(72, np.float32), dn) if canonical else v
        rgb = (clothing_rgb(self.parts, dn) if self.parts is not None else np.full((len(v), 3), 200, np.uint8))
        fr = Frame(v, vertex_normals(v, self.faces), rgb, cano, vertex_normals(cano, self.faces),
                   np.linalg.norm(dn, axis=1) * 1000)
        return fr, {"decode_ms": (t1 - t0) * 1e3, "pose_ms": (time.perf_counter() - t1) * 1e3}

    def random_z(self, clothing: str, seed: int, temperature: float) -> np.ndarray:
        """The random code of draw ``seed`` at ``temperature``: the same seed at another T is the
        same draw with its offset from the type's mean code rescaled (the prior's mean is 0; a
        mixture's is its weighted mean of the component means — its components can be as tight as
        one training outfit each, so scaling the offset within a component would barely move the
        outfit); a scikit-learn mixture ignores T."""
        if self.gmm is not None and hasattr(self.gmm, "per_type"):  # a cape_lite.nn.latent.LatentDensity
            g = self.gmm.mixture(clothing)
            draw = self.gmm.sample(1, clothing_type=clothing, seed=seed)[0].numpy().astype(np.float64)
            centre = (np.asarray(g.weights)[:, None] * np.asarray(g.means)).sum(0)
            return (centre + temperature * (draw - centre)).astype(np.float32)
        if self.gmm is not None:  # scikit-learn's GaussianMixture (e.g. the release's pretrained_gmm.pkl)
            self.gmm.random_state = seed
            return np.asarray(self.gmm.sample(1)[0], np.float32).reshape(-1)
        return (temperature * np.random.default_rng(seed).standard_normal(len(self.posterior["mean"]))).astype(np.float32)

    def span(self, n_frames: int = 24) -> np.ndarray:
        """Points the cameras frame: the body at β = ``SPAN_BETAS`` in every frame of every motion
        (``n_frames`` each) and in the T-pose and arms-up, each point pushed ``SPAN_CLOTH_M`` out
        along its normal for the clothing. (A body made much taller with the β sliders can come
        closer to the edges than the 5 % the default body keeps.)"""
        from .explore_state import _motion
        b, dt = self.body, self.body.dtype
        poses = np.concatenate([_motion(m, int(n_frames)) for m in sorted(MOTIONS)] +
                               [named_pose(p).numpy().astype(np.float32) for p in ("t-pose", "arms-up")])
        out = []
        with torch.no_grad():
            for s in SPAN_BETAS:
                beta = torch.zeros(len(poses), b.num_betas, dtype=dt)
                beta[:, 0] = s
                v = b(beta, torch.as_tensor(poses).to(dt)).vertices.detach().cpu().numpy().astype(np.float64)
                for vi in v:
                    out.append(vi + SPAN_CLOTH_M * vertex_normals(vi, self.faces))
        return np.concatenate(out)


def _check_posterior(posterior, nz: int) -> dict:
    if posterior is None:
        posterior = {"mean": np.zeros(nz, np.float32), "axes": np.eye(nz, dtype=np.float32),
                     "std": np.ones(nz, np.float32), "explained": np.full(nz, 1.0 / nz, np.float32)}
    elif not isinstance(posterior, dict):
        posterior = posterior_axes(posterior)
    if np.shape(posterior["axes"]) != (nz, nz):
        raise ExplorerError(f"posterior axes must be ({nz}, {nz}) for this model, got {np.shape(posterior['axes'])}")
    return {k: np.asarray(v, np.float32) for k, v in posterior.items()}


class LatentExplorer:
    """An explorer of one generator's latent space (``model``; the shipped one when None) on its
    body. ``posterior``: a :func:`~cape_lite.sample.generate.posterior_axes` dict (or codes μ (M, nz)
    to compute it from); without it the sliders move along z's own coordinates with std 1.
    ``n_axes`` sliders; ``motion`` and ``n_frames`` the pose sequence (or ``pose`` a named pose);
    ``show_disp`` adds a second view with |D| (mm) on the canonical body; ``gmm`` the latent
    mixture for random draws: a :class:`cape_lite.nn.latent.LatentDensity` (what a checkpoint
    ships, ``info['latent_density']``; the default for the shipped model) or an object with
    ``.sample(n)`` (scikit-learn's GaussianMixture); ``gmm=False`` draws from N(0, T² I).
    ``min_interval`` (s) throttles updates from slider storms in a live kernel.

    The explorer holds one :class:`ExplorerState` (``.state``), a :class:`FrameMaker` and the
    last frame; views listen (``listeners``: callables of the explorer, called after each update)."""

    def __init__(self, model=None, body: BodyModel | None = None, posterior=None, n_axes: int = 6,
                 clothing: str = "shortlong", motion: str = "arm_raise", n_frames: int = 24, pose: str | None = None,
                 temperature: float = 1.0, seed: int = 0, show_disp: bool = True, window_size=(640, 560),
                 min_interval: float = 0.03, gmm=None, cache_size: int = 256):
        if model is None:
            model, info = load_pretrained()
            gmm = info.get("latent_density") if gmm is None else gmm
        self.model = model.eval()
        self.body = body if body is not None else load_body_cached(model.config.body)
        if self.body.num_vertices != model.num_vertices:
            raise ExplorerError(f"the model was trained on a body of {model.num_vertices} vertices ({model.config.body}) "
                                f"but the body {self.body.name!r} has {self.body.num_vertices}: pass "
                                f"body=cape_lite.load_body({model.config.body!r})")
        self.nz = nz = model.config.nz
        self.posterior = _check_posterior(posterior, nz)
        self.n_axes = int(min(max(n_axes, 1), nz))
        gmm = gmm or None
        if gmm is not None and getattr(gmm, "dim", nz) != nz:
            raise ExplorerError(f"the latent mixture is {gmm.dim}-dimensional but the model's z has {nz}")
        self.maker = FrameMaker(self.model, self.body, self.posterior, gmm, cache_size)
        self.axis_labels = axis_labels(self.posterior, self.n_axes)
        self.show_disp, self.window_size, self.min_interval = bool(show_disp), tuple(window_size), float(min_interval)
        self._rng = np.random.default_rng(seed)
        initial = ExplorerState(self.posterior["mean"].copy(), np.zeros(self.n_axes, np.float32), clothing, motion,
                                n_frames, 0, None, np.zeros(self.body.num_betas, np.float32), 1.0)
        if not (isinstance(n_frames, (int, np.integer)) and n_frames >= 1):
            raise ExplorerError(f"n_frames must be an integer ≥ 1, got {n_frames!r}")
        self.state = initial.changed(clothing=clothing, motion=motion, pose=pose, temperature=temperature)
        self.span = self.maker.span(n_frames)
        self.camera = view_cameras(self.span, self.window_size[0] // (2 if show_disp else 1), self.window_size[1])
        self.listeners: list = []
        self.message, self.timings, self.n_updates = "", {}, 0
        self.last_frame: Frame | None = None
        self._dirty, self._scheduled, self._scheduled_at, self._last_flush = False, False, 0.0, 0.0
        self._snapshot: Snapshot | None = None
        self._widgets, self._closed = None, False
        self.update()

    # ---- the state (read-only views of .state) ----------------------------------------
    z = property(lambda self: self.maker.z(self.state), doc="The current code (nz,).")
    pose = property(lambda self: self.state.pose(), doc="The current pose (72,).")
    clothing = property(lambda self: self.state.clothing)
    sliders = property(lambda self: self.state.sliders)
    betas = property(lambda self: self.state.betas)
    frame = property(lambda self: self.state.frame)
    pose_name = property(lambda self: self.state.pose_name)
    n_frames = property(lambda self: self.state.n_frames)
    temperature = property(lambda self: self.state.temperature)
    n_decodes = property(lambda self: self.maker.n_decodes)

    def set(self, z=None, sliders=None, clothing=None, motion=None, frame=None, pose=False, betas=None,
            temperature=None, now: bool = True):
        """Change the state and update the views (``now``; else only mark it dirty and
        :meth:`request` an update). ``z`` (nz,) the base code (sliders reset to 0); ``sliders``
        (n_axes,) positions in posterior stds; ``pose`` a named pose or None (back to the motion);
        ``betas`` the first few shape coefficients; ``temperature`` rescales the current random
        draw. Raises :class:`ExplorerError` and keeps the previous state for bad input. Returns
        the update's timings (ms)."""
        try:
            s = self.state.changed(z=z, sliders=sliders, clothing=clothing, motion=motion, frame=frame, pose=pose,
                                   betas=betas, temperature=temperature)
        except ExplorerError as e:   # the views say so; the state stays
            self.message = str(e)
            self._notify()
            raise
        if temperature is not None and s.draw is not None:
            s.z_base = self.maker.random_z(s.clothing, s.draw, s.temperature)
        return self._apply(s, now)

    def reset(self, now: bool = True):
        """z back to the posterior mean, sliders to 0."""
        s = self.state.copy()
        s.z_base, s.sliders, s.draw = self.posterior["mean"].copy(), np.zeros(self.n_axes, np.float32), None
        return self._apply(s, now)

    def random(self, now: bool = True):
        """A random base code: from the checkpoint's latent mixture when there is one (the mixture
        of the current clothing type, offsets scaled by T), else N(0, T² I); sliders to 0."""
        s = self.state.copy()
        s.draw = self.new_draw()
        s.z_base, s.sliders = self.maker.random_z(s.clothing, s.draw, s.temperature), np.zeros(self.n_axes, np.float32)
        return self._apply(s, now)

    def new_draw(self) -> int:
        """The seed of a new random draw (from the explorer's own generator, ``seed``)."""
        return int(self._rng.integers(2 ** 31))

    def _apply(self, s: ExplorerState, now: bool):
        self.state, self._dirty = s, True
        if now:
            return self.update()
        self.request()
        return self.timings

    # ---- updating -------------------------------------------------------------------
    def update(self) -> dict:
        """Compute the current state's frame (decode or reuse, skin) and hand it to every
        listening view. Returns timings in ms (decode, pose, push = the views' share, render =
        off-screen rendering, 0: the browser draws, total) and records them in ``timings``; a bad
        state becomes ``message`` (and an :class:`ExplorerError`), the views keep the last good frame."""
        t0 = time.perf_counter()
        self._dirty = False
        try:
            self.state.check()
            fr, t = self.maker.frame(self.state, canonical=self.show_disp)
        except (ExplorerError, ValueError, KeyError, RuntimeError) as e:
            self.message = f"{type(e).__name__}: {e.args[0] if e.args else e}"
            self._notify()
            raise ExplorerError(self.message) from e
        t1 = time.perf_counter()
        self.last_frame, self.message = fr, ""
        self.n_updates += 1
        self._notify()
        t2 = self._last_flush = time.perf_counter()
        self.timings = {**t, "push_ms": (t2 - t1) * 1e3, "render_ms": 0.0, "total_ms": (t2 - t0) * 1e3}
        return self.timings

    def _notify(self):
        for fn in list(self.listeners):
            fn(self)

    @property
    def settled(self) -> bool:
        """No update pending or scheduled: what the views show is the state."""
        return not (self._dirty or self._scheduled)

    def flush(self):
        """Update now if the state is dirty (the poll step of a live kernel)."""
        self._scheduled = False
        if self._dirty:
            try:
                self.update()
            except ExplorerError:
                pass
        else:
            self._notify()

    def request(self):
        """Mark the state dirty and update at most every ``min_interval`` s: at once when the
        last update is older, else once, later, from the running event loop (slider storms
        collapse into one update, the last state wins). Without a running loop, at once."""
        self._dirty = True
        now = time.perf_counter()
        wait = self.min_interval - (now - self._last_flush)
        if self._scheduled and now - self._scheduled_at > 10 * self.min_interval + 1.0:
            self._scheduled = False  # a lost wake-up (the loop went away): never stay stuck
        if self._scheduled:
            return None
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return self.flush()
        if wait <= 0:
            return self.flush()
        self._scheduled, self._scheduled_at = True, now
        loop.call_later(wait, self.flush)
        return None

    # ---- words and pictures ---------------------------------------------------------
    def caption(self) -> str:
        return f"{self.state.clothing}, {self.state.where()}"

    def status(self) -> dict:
        """What the status line says: ``text`` for users, ``details`` (timings) for developers,
        ``message`` (a refused state) and the machine-readable ``updates``/``settled``."""
        t = self.timings
        details = (f"decode {t.get('decode_ms', 0):.0f} ms · pose {t.get('pose_ms', 0):.0f} ms · push "
                   f"{t.get('push_ms', 0):.0f} ms · update {self.n_updates} · decodes {self.n_decodes}")
        return {"text": f"{self.caption()} · |z| = {np.linalg.norm(self.z):.2f}", "details": details,
                "message": self.message, "updates": self.n_updates, "settled": self.settled}

    def snapshot(self) -> Picture:
        """A PNG of the current frame, rendered off-screen (what the views show)."""
        if self._snapshot is None:
            self._snapshot = Snapshot(self.maker.faces, self.span, self.window_size, self.show_disp)
        return self._snapshot.picture(self.last_frame, self.caption())

    def controls(self):
        """The ipywidgets controls (built once): a dict of name → widget."""
        return self._jupyter().controls

    def widget(self):
        """The JupyterLab app (built once): controls on the left, the vtk.js views on the right."""
        return self._jupyter().widget()

    def _jupyter(self):
        if self._widgets is None:
            self._widgets = ExplorerWidgets(self)
        return self._widgets

    def _repr_mimebundle_(self, include=None, exclude=None):
        return mimebundle(self, include, exclude)

    def close(self):
        if self._snapshot is not None:
            self._snapshot.close()
        if self._widgets is not None:
            self._widgets.close()
        self._snapshot = self._widgets = None
        self.listeners = []
        self._closed = True

    def __repr__(self):
        return f"LatentExplorer({self.model.config.body}, nz={self.nz}, {self.caption()}, |z|={np.linalg.norm(self.z):.2f})"


_SHARED: dict = {}


def explorer(model=None, body=None, posterior=None, **kw) -> LatentExplorer:
    """One explorer per (model, body), reused across re-runs of a notebook cell (re-running does
    not stack dead views); other keyword arguments as :class:`LatentExplorer` on first use."""
    model = model if model is not None else load_pretrained()[0]
    key = (id(model), id(body))
    ex = _SHARED.get(key)
    if ex is None or getattr(ex, "_closed", False):
        for old in list(_SHARED.values()):
            old.close()
        _SHARED.clear()
        ex = _SHARED[key] = LatentExplorer(model, body, posterior, **kw)
    return ex
