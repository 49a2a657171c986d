"""What the latent explorer's controls set, and nothing else: :class:`ExplorerState` (the outfit
code as a base code plus slider positions, the clothing type, the pose — a motion and its frame, or
a named pose —, the body shape β and the sampling temperature), checked on every change, and
:class:`ExplorerError` for a change it refuses. A state is a plain value: the Jupyter widgets and
each browser session of the served app hold their own. Taught in
``notebooks/06_sampling_and_latent_space.ipynb``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..body.poses import MOTIONS, NAMED_POSES, motion_sequence, named_pose
from ..data.clothing import CLOTHING_TYPES, ClothingTypeError, clothing_one_hot

__all__ = ["ExplorerError", "ExplorerState", "axis_labels"]


class ExplorerError(ValueError):
    """A state the explorer refuses (wrong z length, NaN, unknown clothing type, motion or pose,
    a frame out of range, a model for another body)."""


def _finite(name, values, lo: int, hi: int) -> np.ndarray:
    a = np.asarray(values, np.float32).reshape(-1)
    if not lo <= a.size <= hi:
        raise ExplorerError(f"{name} must be {lo if lo == hi else f'{lo} to {hi}'} finite numbers, got {a.size}")
    if not np.isfinite(a).all():
        raise ExplorerError(f"{name} must be {lo if lo == hi else f'{lo} to {hi}'} finite numbers, got NaN/inf")
    return a


@dataclass
class ExplorerState:
    """One explorer state. ``z_base`` (nz,) the base code; ``sliders`` (n_axes,) offsets along the
    posterior's principal axes in posterior stds; ``pose_name`` a named pose, or None for frame
    ``frame`` of ``motion`` (``n_frames`` frames); ``betas`` (num_betas,); ``draw`` the seed of
    the random draw that gave ``z_base`` (a new temperature rescales that draw), None when
    ``z_base`` was set directly."""
    z_base: np.ndarray
    sliders: np.ndarray
    clothing: str = "shortlong"
    motion: str = "arm_raise"
    n_frames: int = 24
    frame: int = 0
    pose_name: str | None = None
    betas: np.ndarray = field(default_factory=lambda: np.zeros(10, np.float32))
    temperature: float = 1.0
    draw: int | None = None   # the seed of the random draw z_base came from (T rescales it), None if set

    @property
    def nz(self) -> int:
        return int(self.z_base.shape[0])

    @property
    def n_axes(self) -> int:
        return int(self.sliders.shape[0])

    def copy(self) -> "ExplorerState":
        return dataclasses.replace(self, z_base=self.z_base.copy(), sliders=self.sliders.copy(), betas=self.betas.copy())

    def changed(self, z=None, sliders=None, clothing=None, motion=None, frame=None, pose=False, betas=None,
                temperature=None) -> "ExplorerState":
        """A checked copy with the given changes (as :meth:`LatentExplorer.set
        <cape_lite.sample.explore.LatentExplorer.set>`); raises :class:`ExplorerError` for bad input."""
        s = self.copy()
        if z is not None:
            if np.shape(z) not in ((self.nz,), (1, self.nz)):
                raise ExplorerError(f"z must have shape ({self.nz},), got {np.shape(z)}")
            s.z_base, s.sliders, s.draw = _finite("z", z, self.nz, self.nz), np.zeros(self.n_axes, np.float32), None
        if sliders is not None:
            s.sliders = _finite("sliders", sliders, self.n_axes, self.n_axes)
        if clothing is not None:
            try:
                s.clothing = CLOTHING_TYPES[int(clothing_one_hot(clothing)[0].argmax())]  # a name, also for an index
            except (ClothingTypeError, ValueError, TypeError) as e:
                raise ExplorerError(str(e)) from None
        if motion is not None:
            if motion not in MOTIONS:
                raise ExplorerError(f"unknown motion {motion!r}: expected one of {sorted(MOTIONS)}")
            s.motion, s.pose_name = motion, None
        if pose is not False:
            if pose is not None and (not isinstance(pose, str) or pose not in NAMED_POSES):
                raise ExplorerError(f"unknown pose {pose!r}: expected one of {sorted(NAMED_POSES)} (or None for the motion)")
            s.pose_name = pose
        if frame is not None:
            if not (isinstance(frame, (int, np.integer)) and not isinstance(frame, bool) and 0 <= frame < self.n_frames):
                raise ExplorerError(f"frame must be an integer in [0, {self.n_frames - 1}], got {frame!r}")
            s.frame = int(frame)
        if betas is not None:
            b = _finite("betas", betas, 1, self.betas.size)
            s.betas = self.betas.copy()
            s.betas[:b.size] = b
        if temperature is not None:
            if not (isinstance(temperature, (int, float, np.number)) and np.isfinite(temperature) and temperature >= 0):
                raise ExplorerError(f"temperature must be a finite number ≥ 0, got {temperature!r}")
            s.temperature = float(temperature)
        return s

    def check(self) -> "ExplorerState":
        """Raise :class:`ExplorerError` unless every field is valid (e.g. a state edited by hand)."""
        if self.motion not in MOTIONS:
            raise ExplorerError(f"unknown motion {self.motion!r}: expected one of {sorted(MOTIONS)}")
        if not (isinstance(self.n_frames, (int, np.integer)) and self.n_frames >= 1):
            raise ExplorerError(f"n_frames must be an integer ≥ 1, got {self.n_frames!r}")
        self.changed(clothing=self.clothing, pose=self.pose_name, frame=self.frame, temperature=self.temperature)
        if not (np.isfinite(self.z_base).all() and np.isfinite(self.sliders).all()):
            raise ExplorerError("z contains NaN or inf")
        return self

    def pose(self) -> np.ndarray:
        """The pose (72,) this state shows."""
        if self.pose_name is not None:
            return named_pose(self.pose_name)[0].numpy().astype(np.float32)
        return _motion(self.motion, self.n_frames)[self.frame]

    def where(self) -> str:
        """The pose in words: 'arm_raise 3/24' or the named pose."""
        return self.pose_name if self.pose_name is not None else f"{self.motion} {self.frame + 1}/{self.n_frames}"

    # ---- a browser session's copy (JSON-able) ---------------------------------------
    def to_dict(self) -> dict:
        return {"z_base": self.z_base.tolist(), "sliders": self.sliders.tolist(), "clothing": self.clothing,
                "motion": self.motion, "frame": self.frame, "pose": self.pose_name, "betas": self.betas[:3].tolist(),
                "temperature": self.temperature, "draw": self.draw}

    def from_dict(self, d: dict) -> "ExplorerState":
        """This state changed to a browser session's copy (:meth:`to_dict`), checked."""
        s = self.changed(z=d["z_base"]) if "z_base" in d else self.copy()
        if d.get("draw") is not None:
            s.draw = int(d["draw"])
        return s.changed(sliders=d.get("sliders"), clothing=d.get("clothing"), motion=d.get("motion"),
                         frame=None if d.get("frame") is None else int(d["frame"]), pose=d.get("pose", False),
                         betas=d.get("betas"), temperature=d.get("temperature"))


_MOTIONS: dict = {}


def _motion(name: str, n: int) -> np.ndarray:
    key = (name, n)
    if key not in _MOTIONS:
        _MOTIONS[key] = motion_sequence(name, n).astype(np.float32)
    return _MOTIONS[key]


def axis_labels(posterior: dict, n_axes: int) -> list:
    """A label per slider: 'axis k · p % of the variance' (the posterior's principal axes), or
    'z k' when the axes are z's own coordinates (no posterior)."""
    ex = np.asarray(posterior["explained"], float)
    own = np.allclose(posterior["axes"], np.eye(len(ex))) and np.allclose(ex, ex[0])
    return [f"z{k + 1} (own axis)" if own else f"PC{k + 1} · {100 * ex[k]:.0f} % of variance" for k in range(n_axes)]
