"""The interactive latent-space explorer: a dressed body whose outfit code z, clothing type,
pose (a motion and its frame, or a named pose) and body shape β1–β3 are set by widgets, in a
rotatable, zoomable 3D view. Taught in ``notebooks/06_sampling_and_latent_space.ipynb``.

- In JupyterLab: ``LatentExplorer(...)`` as the last expression of a cell shows ipywidgets
  controls beside pyvista's trame view (server rendering through OSMesa); a saved notebook
  carries a static PNG of the explorer's state next to the widget.
- Outside Jupyter: ``python -m cape_lite explore [--checkpoint PATH] [--port N]`` serves the same
  explorer as a trame web page on localhost (:func:`cape_lite.sample.explore_app.serve`).

How it stays fast (the habits of viser's and aitviewer's SMPL viewers): widget callbacks only
record the new state and mark it dirty; a flush at most every ``min_interval`` seconds decodes
and assigns the mesh's points (and |D| scalars) in place, then renders — the plotter, mapper and
colour bar are built once and never rebuilt. Decoded displacements are cached per (z, type,
pose), so scrubbing back through frames or changing β (skinning only) does not decode. Each
update's decode / pose / push times are measured and shown.

The sliders move z along the principal axes of the training posterior (the encoder's μ over the
training frames, :func:`cape_lite.sample.generate.posterior_axes`), in units of the posterior's std along
each axis; "random" draws z from the checkpoint's latent mixture (``cape_lite.nn.latent``; the
shipped generator carries one) when there is one, else from N(0, T² I) with the temperature T.
"""
from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
import torch

from ..body.smpl import BodyModel, load_body_cached
from ..data.clothing import CLOTHING_TYPES, clothing_one_hot
from ..nn.model import clothed_region_mask
from ..body.poses import MOTIONS, NAMED_POSES, check_poses, motion_sequence, named_pose, pose_condition
from .generate import check_z, load_pretrained, posterior_axes
from .explore_widgets import ExplorerWidgets
from ..viz import NEUTRAL_MATERIAL, Picture, _frame_camera, _use_font, to_polydata

__all__ = ["LatentExplorer", "ExplorerError", "explorer"]


class ExplorerError(ValueError):
    """A state the explorer refuses (wrong z length, NaN, unknown clothing type, motion or pose,
    a frame out of range, a model for another body)."""


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


class LatentExplorer(ExplorerWidgets):
    """An explorer of one generator's latent space (``model``; the shipped one when None) on its
    body. ``posterior``: a :func:`~cape_lite.sample.generate.posterior_axes` dict (or codes μ (M, nz) to
    compute it from); without it the sliders move along z's own coordinates with std 1.
    ``n_axes`` sliders; ``motion`` and ``n_frames`` the pose sequence (or ``pose`` a named pose);
    ``show_disp`` adds a second view with |D| (mm) on the canonical body; ``gmm`` the latent
    mixture for random draws: a :class:`cape_lite.nn.latent.LatentDensity` (what a checkpoint ships,
    ``info['latent_density']``; the default for the shipped model) or an object with ``.sample(n)``
    (scikit-learn's GaussianMixture); ``gmm=False`` draws from N(0, T² I). ``min_interval`` (s)
    throttles updates from slider storms in a live kernel."""

    def __init__(self, model=None, body: BodyModel | None = None, posterior=None, n_axes: int = 6,
                 clothing: str = "shortlong", motion: str = "arm_raise", n_frames: int = 24, pose: str | None = None,
                 temperature: float = 1.0, seed: int = 0, show_disp: bool = True, window_size=(640, 560),
                 min_interval: float = 0.05, gmm=None, cache_size: int = 256):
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
        if posterior is None:
            posterior = {"mean": np.zeros(nz, np.float32), "axes": np.eye(nz, dtype=np.float32),
                         "std": np.ones(nz, np.float32), "explained": np.full(nz, 1.0 / nz, np.float32)}
        elif not isinstance(posterior, dict):
            posterior = posterior_axes(posterior)
        if np.shape(posterior["axes"]) != (nz, nz):
            raise ExplorerError(f"posterior axes must be ({nz}, {nz}) for this model, got {np.shape(posterior['axes'])}")
        self.posterior = {k: np.asarray(v, np.float32) for k, v in posterior.items()}
        self.n_axes = int(min(max(n_axes, 1), nz))
        self.gmm, self.min_interval = (gmm or None), float(min_interval)
        if self.gmm is not None and getattr(self.gmm, "dim", nz) != nz:
            raise ExplorerError(f"the latent mixture is {self.gmm.dim}-dimensional but the model's z has {nz}")
        self._rng = np.random.default_rng(seed)
        self._mask = torch.as_tensor(clothed_region_mask(self.body), dtype=torch.float32)[:, None]
        self._faces = np.asarray(self.body.faces, dtype=np.int64)
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = int(cache_size)
        self.show_disp, self.window_size = bool(show_disp), tuple(window_size)
        # the state
        self.z_base = self.posterior["mean"].copy()
        self.sliders = np.zeros(self.n_axes, np.float32)
        self.clothing = clothing
        self.motion, self.n_frames, self.frame = motion, int(n_frames), 0
        self.pose_name = pose
        self.betas = np.zeros(self.body.num_betas, np.float32)
        self.temperature = float(temperature)
        self.message = ""
        self.timings: dict = {}
        self.n_updates = self.n_decodes = 0
        self._dirty, self._last_flush, self._scheduled, self._scheduled_at = False, 0.0, False, 0.0
        self._plotter = self._mesh = self._disp_mesh = None
        self._trailing = None
        self._widget = self._controls = self._view = None
        self._motion_poses = None
        self._check_state(clothing=clothing, motion=motion, pose=pose, n_frames=n_frames, temperature=temperature)
        self._build_plotter()
        self.update()

    # ---- the state -------------------------------------------------------------------
    @property
    def z(self) -> np.ndarray:
        """The current code (nz,): the base code plus the sliders along the posterior axes."""
        a, s = self.posterior["axes"][:self.n_axes], self.posterior["std"][:self.n_axes]
        return (self.z_base + (self.sliders * s) @ a).astype(np.float32)

    @property
    def pose(self) -> np.ndarray:
        """The current pose (72,)."""
        if self.pose_name is not None:
            return named_pose(self.pose_name)[0].numpy()
        if self._motion_poses is None or self._motion_poses[0] != (self.motion, self.n_frames):
            self._motion_poses = ((self.motion, self.n_frames), motion_sequence(self.motion, self.n_frames).astype(np.float32))
        return self._motion_poses[1][self.frame]

    def _check_state(self, **kw):
        try:
            if "clothing" in kw:
                clothing_one_hot(kw["clothing"])
            if kw.get("motion") is not None and kw["motion"] not in MOTIONS:
                raise ExplorerError(f"unknown motion {kw['motion']!r}: expected one of {sorted(MOTIONS)}")
            if kw.get("pose") is not None and (not isinstance(kw["pose"], str) or kw["pose"] not in NAMED_POSES):
                raise ExplorerError(f"unknown pose {kw['pose']!r}: expected one of {sorted(NAMED_POSES)} (or None for the motion)")
            if "n_frames" in kw and not (isinstance(kw["n_frames"], (int, np.integer)) and kw["n_frames"] >= 1):
                raise ExplorerError(f"n_frames must be an integer ≥ 1, got {kw['n_frames']!r}")
            if "temperature" in kw and not (np.isfinite(kw["temperature"]) and kw["temperature"] >= 0):
                raise ExplorerError(f"temperature must be a finite number ≥ 0, got {kw['temperature']!r}")
        except ExplorerError:
            raise
        except ValueError as e:  # ClothingTypeError
            raise ExplorerError(str(e)) from None

    def set(self, z=None, sliders=None, clothing=None, motion=None, frame=None, pose=False, betas=None,
            temperature=None, now: bool = True):
        """Change the state and update the view (``now``; else only mark it dirty: a live kernel
        flushes within ``min_interval``). ``z`` (nz,) the base code (sliders reset to 0);
        ``sliders`` (n_axes,) positions in posterior stds; ``pose`` a named pose or None (back to the
        motion); ``betas`` the first few shape coefficients. Raises :class:`ExplorerError` and
        keeps the previous state for bad input. Returns the update's timings (ms)."""
        new = {}
        if z is not None:
            try:
                new["z_base"] = check_z(z, self.nz)[0].numpy()
            except ValueError as e:
                raise ExplorerError(str(e)) from None
            new["sliders"] = np.zeros(self.n_axes, np.float32)
        if sliders is not None:
            s = np.asarray(sliders, np.float32).reshape(-1)
            if s.shape != (self.n_axes,) or not np.isfinite(s).all():
                raise ExplorerError(f"sliders must be {self.n_axes} finite numbers, got {np.asarray(sliders).shape} "
                                    f"{'with NaN/inf' if s.size and not np.isfinite(s).all() else ''}".strip())
            new["sliders"] = s
        if clothing is not None:
            self._check_state(clothing=clothing)
            new["clothing"] = CLOTHING_TYPES[int(clothing_one_hot(clothing)[0].argmax())]  # a name, also for an index
        if motion is not None:
            self._check_state(motion=motion)
            new["motion"], new["pose_name"] = motion, None
        if pose is not False:
            self._check_state(pose=pose)
            new["pose_name"] = pose
        if frame is not None:
            if not (isinstance(frame, (int, np.integer)) and 0 <= frame < self.n_frames):
                raise ExplorerError(f"frame must be an integer in [0, {self.n_frames - 1}], got {frame!r}")
            new["frame"] = int(frame)
        if betas is not None:
            b = np.asarray(betas, np.float32).reshape(-1)
            if not (1 <= b.size <= self.body.num_betas) or not np.isfinite(b).all():
                raise ExplorerError(f"betas must be 1 to {self.body.num_betas} finite numbers, got {b.size}"
                                    f"{' with NaN/inf' if not np.isfinite(b).all() else ''}")
            full = self.betas.copy()
            full[:b.size] = b
            new["betas"] = full
        if temperature is not None:
            self._check_state(temperature=temperature)
            new["temperature"] = float(temperature)
        for k, v in new.items():
            setattr(self, k, v)
        self._dirty = True
        return self.update() if now else self.timings

    def reset(self, now: bool = True):
        """z back to the posterior mean, sliders to 0."""
        self.z_base, self.sliders = self.posterior["mean"].copy(), np.zeros(self.n_axes, np.float32)
        self._dirty = True
        return self.update() if now else self.timings

    def random(self, now: bool = True):
        """A random base code: from the checkpoint's latent mixture when there is one (the mixture
        of the current clothing type, offsets scaled by T), else N(0, T² I); sliders to 0."""
        if self.gmm is not None and hasattr(self.gmm, "per_type"):  # a cape_lite.nn.latent.LatentDensity
            z = self.gmm.sample(1, clothing_type=self.clothing, seed=self._rng, temperature=self.temperature)[0].numpy()
        elif self.gmm is not None:  # scikit-learn's GaussianMixture (e.g. the release's pretrained_gmm.pkl)
            z = np.asarray(self.gmm.sample(1)[0], np.float32).reshape(-1)
        else:
            z = (self.temperature * self._rng.standard_normal(self.nz)).astype(np.float32)
        self.z_base, self.sliders = z, np.zeros(self.n_axes, np.float32)
        self._dirty = True
        return self.update() if now else self.timings

    # ---- computing and pushing -------------------------------------------------------
    def _decode(self, z: np.ndarray, pose: np.ndarray, clothing: str) -> torch.Tensor:
        key = (z.tobytes(), pose.tobytes(), clothing)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        p = next(self.model.parameters())
        with torch.no_grad():
            rot = pose_condition(torch.as_tensor(pose, dtype=torch.float64)[None]).to(p)
            d = self.model.decode(torch.as_tensor(z)[None].to(p), rot, clothing_one_hot(clothing).to(p))[0].cpu().float()
        d = d * self._mask
        self._cache[key] = d
        self.n_decodes += 1
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return d

    def compute(self):
        """(posed clothed vertices (N, 3), canonical D (N, 3)) of the current state, and the
        decode and pose times (ms)."""
        z, pose = self.z, self.pose
        if not np.isfinite(z).all():
            raise ExplorerError("z contains NaN or inf")
        check_poses(pose[None])
        t0 = time.perf_counter()
        d = self._decode(z, pose, self.clothing)
        t1 = time.perf_counter()
        with torch.no_grad():
            out = self.body(torch.as_tensor(self.betas)[None].to(self.body.dtype), torch.as_tensor(pose)[None].to(self.body.dtype),
                            displacements=d[None].to(self.body.dtype))
        v = out.vertices[0].detach().cpu().numpy().astype(np.float64)
        t2 = time.perf_counter()
        return v, d.numpy(), (t1 - t0) * 1e3, (t2 - t1) * 1e3

    def _build_plotter(self):
        import pyvista as pv
        W, H = self.window_size
        shape = (1, 2) if self.show_disp else (1, 1)
        self._plotter = pl = pv.Plotter(off_screen=True, window_size=(W, H), shape=shape, border=False)
        pl.set_background("white")
        zero = self.body(torch.zeros(1, self.body.num_betas, dtype=self.body.dtype),
                         torch.zeros(1, 72, dtype=self.body.dtype)).vertices[0].detach().cpu().numpy()
        self._mesh = to_polydata(zero, self._faces)
        self._mesh.point_data["Normals"] = _vertex_normals(self._mesh.points, self._faces)
        self._mesh.point_data.active_normals_name = "Normals"
        pl.subplot(0, 0)
        # our own point normals, updated in place (no normals filter to rebuild)
        kw = {k: v for k, v in NEUTRAL_MATERIAL.items() if k != "smooth_shading"}
        self._actor = pl.add_mesh(self._mesh, **kw)
        self._actor.prop.interpolation = "gouraud"
        self._text = pl.add_text("", position="upper_left", font_size=9, color="black")
        _use_font(self._text.GetTextProperty())
        # one fixed camera that frames the T-pose and raised arms of a tall body (the user zooms)
        span = [self.body(torch.tensor([[s] + [0.0] * (self.body.num_betas - 1)], dtype=self.body.dtype),
                          named_pose(p).to(self.body.dtype)).vertices[0].detach().cpu().numpy()
                for s in (0.0, 1.5) for p in ("t-pose", "arms-up")]
        _frame_camera(pl, np.concatenate(span), W / shape[1], H, "front", pad=1.02)
        if self.show_disp:
            pl.subplot(0, 1)
            self._disp_mesh = to_polydata(zero, self._faces)
            self._disp_mesh.point_data["|D| (mm)"] = np.zeros(len(zero))
            self._disp_mesh.point_data["Normals"] = _vertex_normals(self._disp_mesh.points, self._faces)
            self._disp_mesh.point_data.active_normals_name = "Normals"
            a = pl.add_mesh(self._disp_mesh, scalars="|D| (mm)", cmap="viridis", clim=(0, 40), show_scalar_bar=False,
                            smooth_shading=False, ambient=0.2)
            a.prop.interpolation = "gouraud"
            bar = pl.add_scalar_bar(title="mm", mapper=a.mapper, vertical=True, position_x=0.84, position_y=0.25,
                                    width=0.07, height=0.5, color="black", n_labels=5, fmt="%.0f",
                                    unconstrained_font_size=True, label_font_size=11, title_font_size=12)
            _use_font(bar.GetTitleTextProperty())
            _use_font(bar.GetLabelTextProperty())
            t = pl.add_text("canonical pose: size of D", position="upper_left", font_size=9, color="black")
            _use_font(t.GetTextProperty())
            _frame_camera(pl, np.concatenate(span[:1]), W / shape[1] * 0.8, H, "front", pad=1.1)
            pl.camera.SetWindowCenter(0.15, 0.0)
            pl.subplot(0, 0)
        self._canonical = None

    def update(self) -> dict:
        """Decode (or reuse), pose and push the current state into the view in place: assign the
        mesh's points, normals and |D| scalars and render. Returns timings in ms (decode, pose,
        push = the in-place assignments, render = the off-screen frame, total) and records them in ``timings``; a bad state becomes ``message`` (and an
        :class:`ExplorerError`), the view keeps the last good mesh."""
        t0 = time.perf_counter()
        try:
            v, d, t_dec, t_pose = self.compute()
        except (ValueError, KeyError, RuntimeError) as e:
            self.message = f"{type(e).__name__}: {e.args[0] if e.args else e}"
            raise ExplorerError(self.message) from e
        t1 = time.perf_counter()
        self._mesh.points[:] = v
        self._mesh.point_data["Normals"][:] = _vertex_normals(v, self._faces)
        self._mesh.Modified()
        if self._disp_mesh is not None:
            with torch.no_grad():
                cano = self.body(torch.as_tensor(self.betas)[None].to(self.body.dtype),
                                 torch.zeros(1, 72, dtype=self.body.dtype),
                                 displacements=torch.as_tensor(d)[None].to(self.body.dtype)).vertices[0].numpy()
            self._disp_mesh.points[:] = cano
            self._disp_mesh.point_data["|D| (mm)"][:] = np.linalg.norm(d, axis=1) * 1000
            self._disp_mesh.point_data["Normals"][:] = _vertex_normals(cano, self._faces)
            self._disp_mesh.Modified()
        self.message = ""
        self.n_updates += 1
        self._dirty = False
        self._text.SetText(2, self._label())
        t2 = time.perf_counter()
        self._render()
        t3 = self._last_flush = time.perf_counter()
        self.timings = {"decode_ms": t_dec, "pose_ms": t_pose, "push_ms": (t2 - t1) * 1e3, "render_ms": (t3 - t2) * 1e3,
                        "total_ms": (t3 - t0) * 1e3}
        self._show_status()
        return self.timings

    def _label(self):
        where = self.pose_name if self.pose_name is not None else f"{self.motion} {self.frame + 1}/{self.n_frames}"
        return f"{self.clothing}, {where}"

    def _render(self):
        # a real render every update (pyvista's render() is a no-op before the first show): the
        # timings then include the OSMesa frame the trame view streams
        self._plotter.render_window.Render()
        if self._view is not None:
            self._push_view()
            # and once more a little later: the view streams frames asynchronously and may drop one
            # that arrives while the previous is still in flight (seen in JupyterLab); a trailing
            # push makes the last state the one on screen
            import asyncio
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                return
            if self._trailing is not None:
                self._trailing.cancel()
            self._trailing = loop.call_later(0.3, self._push_view)

    def _push_view(self):
        trailing, self._trailing = self._trailing, None
        try:
            self._view.update()
        except Exception:  # a closed browser tab: the next show() builds a new view
            pass
        if trailing is not None:
            self._show_status()  # the status line's "settled" state: the last frame is out

    def _greet_client(self, **_):
        """A browser that connects (a first load, a reload, JupyterLab re-attaching the output's
        iframe) gets the current frame pushed to it, again a little later: the server-rendered
        view otherwise waits for the client's first size message, which a busy or still-laying-out
        page can send before its view is listening, leaving it blank until the next render."""
        import asyncio
        if self._view is None:
            return
        self._push_view()
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return
        for delay in (0.5, 2.0, 5.0):
            loop.call_later(delay, lambda: self._view is not None and self._push_view())

    @property
    def settled(self) -> bool:
        """No update pending or scheduled and the last frame pushed: what a user sees is the state."""
        return not (self._dirty or self._scheduled or self._trailing is not None)

    def flush(self):
        """Update now if the state is dirty (the poll step of a live kernel)."""
        self._scheduled = False
        if self._dirty:
            try:
                self.update()
            except ExplorerError:
                self._show_status()

    def request(self):
        """Mark the state dirty and update at most every ``min_interval`` s: at once when the
        last update is older, else once, later, from the running event loop (slider storms
        collapse into one update). Without a running loop in this thread, at once."""
        import asyncio
        self._dirty = True
        now = time.perf_counter()
        wait = self.min_interval - (now - self._last_flush)
        if self._scheduled and now - self._scheduled_at > 10 * self.min_interval + 1.0:
            self._scheduled = False  # a lost wake-up (the loop went away): never stay stuck
        if wait <= 0 and not self._scheduled:
            return self.flush()
        if self._scheduled:
            return None
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return self.flush()
        self._scheduled, self._scheduled_at = True, now
        loop.call_later(max(wait, 0.0), self.flush)
        return None

    # ---- pictures --------------------------------------------------------------------
    def snapshot(self) -> Picture:
        """A PNG of the current view (what the widget shows)."""
        from PIL import Image
        self._plotter.render()
        return Picture(Image.fromarray(self._plotter.screenshot(return_img=True)))

    def close(self):
        if self._plotter is not None:
            self._plotter.close()
        self._plotter = self._view = self._widget = None

    def __repr__(self):
        return (f"LatentExplorer({self.model.config.body}, nz={self.nz}, {self._label()}, "
                f"|z|={np.linalg.norm(self.z):.2f})")


_SHARED: dict = {}


def explorer(model=None, body=None, posterior=None, **kw) -> LatentExplorer:
    """One explorer per (model, body), reused across re-runs of a notebook cell (re-running does
    not stack dead views); other keyword arguments as :class:`LatentExplorer` on first use."""
    model = model if model is not None else load_pretrained()[0]
    key = (id(model), id(body))
    ex = _SHARED.get(key)
    if ex is None or ex._plotter is None:
        for old in list(_SHARED.values()):
            old.close()
        _SHARED.clear()
        ex = _SHARED[key] = LatentExplorer(model, body, posterior, **kw)
    return ex
