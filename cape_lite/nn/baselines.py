"""The baselines and ablations of the paper's Table 2: PCA, CoMA-1, CoMA-4, and CAPE without
its discriminator, its residual blocks or its edge loss. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Shapes (M = frames, N = body vertices): displacements (M, N, 3) in metres, PCA codes (M, nz).

* :class:`PCABaseline` — a linear auto-encoder of the flattened displacements (M, N·3): the
  first ``nz`` principal components of the training frames (scikit-learn's PCA, not whitened).
* :func:`coma_config` — CoMA (Ranjan et al., ECCV 2018): the unconditional, non-variational
  convolutional mesh auto-encoder (4 Chebyshev conv layers, filters 16, 16, 16, 32), with ×4
  down-sampling after every layer (CoMA-4) or none (CoMA-1), built by the same :class:`CAPE`
  class.
* :data:`TABLE2_MODELS` and :func:`table2_variants` — the rows of Table 2 and how each is built.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from .._io import atomic_savez
from ..config import ModelConfig, model_config, train_config
from ..body.smpl import load_body_cached

__all__ = ["PCABaseline", "PoseLinearBaseline", "PCAFileError", "coma_config", "coma4_factor", "PAPER_COMA4_COARSE", "TABLE2_MODELS", "table2_variants", "slug"]

PCA_FORMAT = "cape_lite.pca_baseline"
PCA_FORMAT_VERSION = 1


class PCAFileError(ValueError):
    """A file that is not a PCA baseline written by :meth:`PCABaseline.save`, or one made for
    another body (vertex count)."""


def _as_disp(disp, num_vertices=None, what="displacements") -> np.ndarray:
    """(M, N, 3) float64 from a numpy array or a torch tensor, with a clear error otherwise."""
    if hasattr(disp, "detach"):
        disp = disp.detach().cpu().numpy()
    d = np.asarray(disp)
    if d.ndim != 3 or d.shape[2] != 3 or (num_vertices is not None and d.shape[1] != num_vertices):
        n = "N" if num_vertices is None else str(num_vertices)
        raise ValueError(f"{what} must have shape (M, {n}, 3), got {d.shape}")
    if d.dtype.kind != "f":
        raise TypeError(f"{what} must be floating point, got {d.dtype}")
    return d.astype(np.float64, copy=False)


class PCABaseline:
    """PCA on the flattened displacements (M, N·3): ``encode`` projects the centred frames on the
    first ``nz`` principal directions, ``decode`` maps codes back (the paper's PCA row of Table 2,
    at the same latent size as the networks). Taught in notebook 05.

    After :meth:`fit`: ``mean`` (N·3,), ``components`` (nz, N·3) orthonormal rows,
    ``explained_variance`` (nz,) and ``explained_variance_ratio`` (nz,), ``num_vertices`` N.
    """

    def __init__(self, nz: int = 18, svd_solver: str = "auto", seed: int = 0):
        if int(nz) != nz or nz < 1:
            raise ValueError(f"nz must be a positive integer, got {nz!r}")
        self.nz, self.svd_solver, self.seed = int(nz), svd_solver, int(seed)
        self.mean = self.components = self.explained_variance = self.explained_variance_ratio = None
        self.num_vertices = None

    @property
    def fitted(self) -> bool:
        return self.components is not None

    def _require_fitted(self):
        if not self.fitted:
            raise RuntimeError("this PCABaseline is not fitted: call .fit(train_disp) or PCABaseline.load(path)")

    def fit(self, disp) -> "PCABaseline":
        """Fit on training displacements (M, N, 3); needs M ≥ nz + 1 frames (centred data of M
        frames has rank ≤ M − 1)."""
        try:
            from sklearn.decomposition import PCA
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("PCABaseline.fit needs scikit-learn (pip install scikit-learn)") from e
        d = _as_disp(disp, what="training displacements")
        M, N, _ = d.shape
        if self.nz > min(M - 1, N * 3):
            raise ValueError(f"PCA with nz={self.nz} needs at least nz + 1 = {self.nz + 1} training frames "
                             f"(and nz ≤ N·3 = {N * 3}); got {M} frames")
        pca = PCA(n_components=self.nz, whiten=False, svd_solver=self.svd_solver, random_state=self.seed)
        pca.fit(d.reshape(M, N * 3))
        self.mean = pca.mean_.astype(np.float64)
        self.components = pca.components_.astype(np.float64)
        self.explained_variance = pca.explained_variance_.astype(np.float64)
        self.explained_variance_ratio = pca.explained_variance_ratio_.astype(np.float64)
        self.num_vertices = N
        return self

    def encode(self, disp) -> np.ndarray:
        """(M, N, 3) → codes (M, nz) float64."""
        self._require_fitted()
        d = _as_disp(disp, self.num_vertices)
        return (d.reshape(len(d), -1) - self.mean) @ self.components.T

    def decode(self, codes) -> np.ndarray:
        """codes (M, nz) → displacements (M, N, 3) float64."""
        self._require_fitted()
        if hasattr(codes, "detach"):
            codes = codes.detach().cpu().numpy()
        c = np.asarray(codes, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != self.nz:
            raise ValueError(f"codes must have shape (M, {self.nz}), got {c.shape}")
        return (c @ self.components + self.mean).reshape(len(c), self.num_vertices, 3)

    def reconstruct(self, disp) -> np.ndarray:
        """decode(encode(disp)): (M, N, 3) → (M, N, 3) float64."""
        return self.decode(self.encode(disp))

    def save(self, path) -> Path:
        """Write the fitted baseline to ``path`` (.npz, atomically)."""
        self._require_fitted()
        meta = {"format": PCA_FORMAT, "format_version": PCA_FORMAT_VERSION, "nz": self.nz,
                "num_vertices": self.num_vertices, "svd_solver": self.svd_solver, "seed": self.seed}
        return atomic_savez(path, meta=np.array(json.dumps(meta)), mean=self.mean, components=self.components,
                            explained_variance=self.explained_variance,
                            explained_variance_ratio=self.explained_variance_ratio)

    @staticmethod
    def load(path, num_vertices: int | None = None) -> "PCABaseline":
        """Read a file written by :meth:`save`. Raises :class:`PCAFileError` for a missing or
        unreadable file, another kind of file, or (with ``num_vertices``) one made for a body
        with another vertex count."""
        path = Path(path)
        if not path.exists():
            raise PCAFileError(f"no PCA baseline file at {path} (write one with PCABaseline(nz).fit(disp).save(path))")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(str(arrays["meta"]))
        except Exception as e:
            raise PCAFileError(f"{path} is not a readable {PCA_FORMAT} .npz (expected the keys meta, mean, "
                               f"components, explained_variance, explained_variance_ratio): {e}") from e
        if not isinstance(meta, dict) or meta.get("format") != PCA_FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else None
            raise PCAFileError(f"{path} is not a {PCA_FORMAT} file (its format is {got!r})")
        if int(meta.get("format_version", 0)) > PCA_FORMAT_VERSION:
            raise PCAFileError(f"{path} has format version {meta['format_version']}, newer than this cape_lite "
                               f"({PCA_FORMAT_VERSION}): update cape_lite")
        N, nz = int(meta["num_vertices"]), int(meta["nz"])
        if num_vertices is not None and N != int(num_vertices):
            raise PCAFileError(f"{path} is a PCA baseline for a body of {N} vertices, but {num_vertices} were expected "
                               "(fit it again on displacements of this body)")
        mean, comp = arrays.get("mean"), arrays.get("components")
        if mean is None or comp is None or mean.shape != (N * 3,) or comp.shape != (nz, N * 3):
            raise PCAFileError(f"{path}: mean {None if mean is None else mean.shape} / components "
                               f"{None if comp is None else comp.shape} do not match nz={nz}, N={N} "
                               f"(expected ({N * 3},) and ({nz}, {N * 3})): corrupt file?")
        p = PCABaseline(nz, svd_solver=meta.get("svd_solver", "auto"), seed=meta.get("seed", 0))
        p.mean, p.components, p.num_vertices = mean.astype(np.float64), comp.astype(np.float64), N
        p.explained_variance = arrays["explained_variance"].astype(np.float64)
        p.explained_variance_ratio = arrays["explained_variance_ratio"].astype(np.float64)
        return p

    def __repr__(self) -> str:
        if not self.fitted:
            return f"PCABaseline(nz={self.nz}, not fitted)"
        return (f"PCABaseline(nz={self.nz}, N={self.num_vertices}, "
                f"explained variance {self.explained_variance_ratio.sum():.1%})")


# --------------------------------------------------------------------------------------
# the pose-conditioned linear baseline (not in the paper)
# --------------------------------------------------------------------------------------

def _pose_features(rot) -> np.ndarray:
    """R(θ) − I of the 14 clothing joints, (M, 126) float64: zero at the rest pose."""
    if hasattr(rot, "detach"):
        rot = rot.detach().cpu().numpy()
    r = np.asarray(rot, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 126:
        raise ValueError(f"rot must have shape (M, 126) (poses.pose_condition), got {r.shape}")
    return r - np.tile(np.eye(3).reshape(9), 14)


class PoseLinearBaseline:
    """What the condition buys, as simply as it can be had: per clothing type a ridge regression
    from the pose condition (R(θ) − I of the 14 joints) to the displacements, then
    :class:`PCABaseline` (``nz`` components) on what the pose leaves unexplained. ``encode``: the
    residual's PCA code; ``decode(codes, rot, clo)``: the type's pose prediction under ``rot`` plus
    the decoded residual. So a code kept while the pose changes moves the clothing by the
    regression's pose effect — the linear answer to Fig. 6. Not in the paper (Table 2's extra row).

    After :meth:`fit`: ``coef`` (4, 126, N·3), ``intercept`` (4, N·3) (a type without training frames
    gets the pooled regression) and ``pca``."""

    def __init__(self, nz: int = 18, alpha: float = 10.0):
        if not (isinstance(alpha, (int, float)) and alpha > 0 and np.isfinite(alpha)):
            raise ValueError(f"alpha (the ridge penalty) must be a positive finite number, got {alpha!r}")
        self.nz, self.alpha = int(nz), float(alpha)
        self.pca = PCABaseline(nz)
        self.coef = self.intercept = None

    def _types(self, clo, M) -> np.ndarray:
        if hasattr(clo, "detach"):
            clo = clo.detach().cpu().numpy()
        c = np.asarray(clo)
        if c.ndim != 2 or c.shape != (M, 4):
            raise ValueError(f"clo must be the clothing one-hot (M, 4) of the M = {M} frames, got {c.shape}")
        return c.argmax(1)

    def _predict(self, rot, clo) -> np.ndarray:
        if self.coef is None:
            raise RuntimeError("this PoseLinearBaseline is not fitted: call .fit(disp, rot, clo)")
        f = _pose_features(rot)
        t = self._types(clo, len(f))
        out = np.empty((len(f), self.coef.shape[2]))
        for k in np.unique(t):  # one matrix product per type (gathering a (126, N·3) map per frame would not fit)
            out[t == k] = f[t == k] @ self.coef[k] + self.intercept[k]
        return out

    def fit(self, disp, rot, clo) -> "PoseLinearBaseline":
        """Fit on training frames: displacements (M, N, 3), rot (M, 126), clo (M, 4) one-hot."""
        from sklearn.linear_model import Ridge
        d = _as_disp(disp, what="training displacements")
        M, N, _ = d.shape
        f, t = _pose_features(rot), self._types(clo, M)
        if len(f) != M:
            raise ValueError(f"{len(f)} poses for {M} frames")
        y = d.reshape(M, -1)
        pooled = Ridge(alpha=self.alpha).fit(f, y)
        self.coef, self.intercept = np.empty((4, 126, N * 3)), np.empty((4, N * 3))
        for k in range(4):
            r = Ridge(alpha=self.alpha).fit(f[t == k], y[t == k]) if (t == k).sum() > 1 else pooled
            self.coef[k], self.intercept[k] = r.coef_.T, r.intercept_
        self.pca.fit((y - self._predict(rot, clo)).reshape(M, N, 3))
        return self

    def pose_prediction(self, rot, clo) -> np.ndarray:
        """(M, N, 3): the type's regression alone under the poses ``rot`` (M, 126) — the part of a
        decode that a change of pose moves."""
        p = self._predict(rot, clo)
        return p.reshape(len(p), -1, 3)

    def encode(self, disp, rot, clo) -> np.ndarray:
        d = _as_disp(disp, self.pca.num_vertices)
        return self.pca.encode(d - self._predict(rot, clo).reshape(d.shape))

    def decode(self, codes, rot, clo) -> np.ndarray:
        r = self.pca.decode(codes)
        return r + self._predict(rot, clo).reshape(r.shape)

    def reconstruct(self, disp, rot, clo) -> np.ndarray:
        return self.decode(self.encode(disp, rot, clo), rot, clo)


# --------------------------------------------------------------------------------------
# CoMA
# --------------------------------------------------------------------------------------

COMA_FILTERS = (16, 16, 16, 32)


#: the paper's CoMA-4 bottleneck: SMPL's 6890 vertices after four ×4 down-samplings
PAPER_COMA4_COARSE = 6890 / 4 ** 4


def coma4_factor(num_vertices: int) -> float:
    """The per-layer down-sampling factor that leaves a mesh of ``num_vertices`` with the paper's
    CoMA-4 bottleneck (about 27 vertices) after four layers: 4 on SMPL's 6890 vertices, about
    2.9 on the course's 2k body (×4 there would leave 8 vertices, a third of the paper's code
    surface)."""
    if num_vertices <= PAPER_COMA4_COARSE:
        raise ValueError(f"a mesh of {num_vertices} vertices is already at CoMA-4's bottleneck")
    return float((num_vertices / PAPER_COMA4_COARSE) ** 0.25)


def coma_config(base: ModelConfig, down: float) -> ModelConfig:
    """CoMA (Ranjan et al. 2018) as a :class:`ModelConfig`: the unconditional, non-variational
    convolutional mesh auto-encoder with 4 Chebyshev conv layers of (16, 16, 16, 32) filters, no
    residual blocks, no 1 × 1 reduction, no discriminator; the mesh down-sampled by ``down``
    after every layer (CoMA-4: ``down=4``), or never (CoMA-1: ``down=1``). Body, K and nz come
    from ``base``, so the comparison is at the same latent size."""
    if not isinstance(base, ModelConfig):
        raise TypeError(f"base must be a ModelConfig (model.model_config(profile)), got {type(base).__name__}")
    if not (isinstance(down, (int, float)) and (down == 1 or down > 1)):
        raise ValueError(f"down must be 1 (CoMA-1) or a down-sampling factor > 1 (CoMA-4: 4), got {down!r}")
    name = f"coma-{int(down)}" if float(down).is_integer() else "coma-4"
    return replace(base, filters=COMA_FILTERS, pool_after=tuple(range(len(COMA_FILTERS))) if down > 1 else (),
                   ds_factor=float(down) if down > 1 else base.ds_factor, reduction=None, residual=False,
                   encoder_residual=False, condition_encoder=False, narrow_decoder=False, conditional=False, pose_blend=0,
                   variational=False, discriminator=False, name=name)


# --------------------------------------------------------------------------------------
# Table 2
# --------------------------------------------------------------------------------------

# The rows of Table 2, in the paper's order: name → (kind, ModelConfig overrides, LossWeights overrides).
# kind: 'pca' (PCABaseline), 'pose-linear' (PoseLinearBaseline: not in the paper, what the condition
# buys a linear model), 'coma-<down>' (coma_config of the profile's network), 'cape'.
TABLE2_MODELS = {
    "PCA": ("pca", {}, {}),
    "pose-linear + PCA": ("pose-linear", {}, {}),
    "CoMA-1": ("coma-1", {}, {}),
    "CoMA-4": ("coma-4", {}, {}),
    "CAPE w/o discriminator": ("cape", {"discriminator": False}, {}),
    "CAPE w/o res-block": ("cape", {"residual": False, "encoder_residual": False}, {}),
    "CAPE w/o edge loss": ("cape", {}, {"edge": 0.0}),
    "CAPE": ("cape", {}, {}),
}


def slug(name: str) -> str:
    """A folder name for a Table 2 row: 'CAPE w/o edge loss' → 'cape-wo-edge-loss'."""
    s = name.lower().replace("w/o", "wo")
    return "-".join("".join(ch if (ch.isascii() and ch.isalnum()) or ch == "-" else " " for ch in s).split())


def _base_loss_weights(profile, train_overrides):
    if "loss_weights" in train_overrides:
        return train_overrides["loss_weights"]
    return train_config(profile).loss_weights


def table2_variants(profile=None, nz: int = 18, train_overrides: dict | None = None, body: str | None = None) -> dict:
    """How to build each row of Table 2 for a profile: {name: (ModelConfig, TrainConfig
    overrides)} in :data:`TABLE2_MODELS`' order; the config is None for PCA (a
    :class:`PCABaseline` of ``nz`` components) and the pose-linear row (:class:`PoseLinearBaseline`). Every network has latent size ``nz``; CoMA-1/4 use
    :func:`coma_config` of the profile's network; 'CAPE w/o edge loss' sets the edge weight of
    the profile's loss weights to 0; the unconditional rows (CoMA) set ``pose_refit_rank`` to 0 (no
    pose condition to fit blend shapes to). ``train_overrides`` (e.g. ``{'max_steps': 10}``) are merged
    into every row's overrides; ``body`` replaces the configs' body (the data's body)."""
    train_overrides = dict(train_overrides or {})
    base = model_config(profile, nz=nz, **({"body": body} if body else {}))
    out = {}
    for name, (kind, mover, lover) in TABLE2_MODELS.items():
        over = dict(train_overrides)
        if kind in ("pca", "pose-linear"):
            out[name] = (None, over)
            continue
        if kind == "coma-4":  # the paper's bottleneck size (~27 vertices), not its factor, on this body
            cfg = coma_config(base, round(coma4_factor(load_body_cached(base.body).num_vertices), 3))
        elif kind.startswith("coma-"):
            cfg = coma_config(base, int(kind.split("-")[1]))
        else:
            cfg = replace(base, **mover, name=slug(name)) if (mover or lover) else base
        if lover:
            over["loss_weights"] = replace(_base_loss_weights(profile, train_overrides), **lover)
        if not cfg.conditional:  # no pose condition, no blend shapes to fit after training
            over["pose_refit_rank"] = 0
        out[name] = (cfg, over)
    return out
