"""Small helpers the notebooks share. The library stays the source of truth: a chapter builds
each step from scratch and checks it against the library function with :class:`Checker`.
"""
from __future__ import annotations

import numpy as np

from .train.evaluate import bootstrap_mean_ci  # the notebooks' interval (it lives with the errors it bounds)
from .viz import SKIN

__all__ = ["Checker", "as_array", "bootstrap_mean_ci", "with_floor", "fitted_range", "show_widget", "epoch_printer",
           "library_stamp", "STAMP_PREFIX", "Claim", "Scorecard", "VERDICTS"]

#: the first words of :func:`library_stamp`'s line (tests find it in the committed outputs)
STAMP_PREFIX = "library:"


def library_stamp(profile=None) -> str:
    """One line naming the library these outputs come from: its version, a digest of its own
    source (every ``cape_lite/**/*.py``, so an edit changes it where the version does not), the
    shipped generator's file digest, and the profile. Each notebook prints it first; a test checks
    that the committed notebooks all print the same one (one library made every output)."""
    import hashlib
    from pathlib import Path
    from . import __version__
    from .config import get_profile
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    from .sample.generate import pretrained_digest
    model = pretrained_digest()
    return (f"{STAMP_PREFIX} cape_lite {__version__}, source {h.hexdigest()[:10]}, shipped generator {model}, "
            f"profile {get_profile(profile).name!r}")


def as_array(x) -> np.ndarray:
    """A torch tensor (any device, with or without grad), a scipy sparse matrix or anything
    array-like → a float64 numpy array."""
    if hasattr(x, "toarray") and not hasattr(x, "detach"):  # scipy sparse
        x = x.toarray()
    if hasattr(x, "detach"):  # torch
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


class Checker:
    """``check(what, ours, ref, tol)`` prints whether the from-scratch ``ours`` equals the
    library's ``ref`` to ``tol`` (max absolute difference; different shapes never match) and
    keeps the actual number in ``check.errors[what]``. The printed verdict is machine-independent,
    so notebooks can compare it under nbval."""

    def __init__(self, default_tol: float = 1e-10):
        self.default_tol = default_tol
        self.errors: dict = {}

    def __call__(self, what: str, ours, ref, tol: float | None = None) -> None:
        tol = self.default_tol if tol is None else tol
        a, b = as_array(ours), as_array(ref)
        err = float(np.abs(a - b).max()) if a.shape == b.shape and a.size else (0.0 if a.shape == b.shape else float("inf"))
        self.errors[what] = err
        # returns nothing, so that a check on a cell's last line adds no output for nbval to compare
        print(f"{what}: max |ours − library| < {tol:.0e}:", err < tol)

    def answer(self, what: str, value, expected, tol: float = 1e-6):
        """An exercise's check: ``value`` is the student's answer (``None`` = not answered yet,
        which only prints a note, so a notebook run top to bottom passes), ``expected`` the
        reference. Numbers and arrays must agree to ``tol`` (absolute), anything else exactly.
        A wrong answer raises AssertionError naming the exercise."""
        if value is None:
            print(f"{what}: not answered yet (set the variable in the cell above; the solution is hidden above it)")
            return None
        try:
            a, b = as_array(value), as_array(expected)
            ok = a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol))
        except (TypeError, ValueError):
            ok = value == expected
        if not ok:
            raise AssertionError(f"{what}: {value!r} is not the expected answer (tolerance {tol:g}); "
                                 "look again, or open the solution")
        print(f"{what}: correct")
        return True


# ----------------------------------------------------------------------------------------------
# statistics for figures: a confidence interval of a mean over sequences
# ----------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------
# pictures: a floor under posed bodies, colour ranges fitted to the data, widgets + static PNG
# ----------------------------------------------------------------------------------------------
FLOOR_RGB = (214, 214, 214)


def with_floor(meshes, faces, rgb=None, scalars=None, pad: float = 0.2):
    """Stand every mesh on a floor: each (N, 3) mesh is lifted so that its lowest point is at
    y = 0, and a square floor (2 triangles, light grey) is added under it, ``pad`` metres wider
    than the body's footprint on every side. Returns (meshes, faces, rgb, scalars) to pass on
    to ``viz.render_meshes``: the meshes get 4 more vertices each, ``faces`` the floor's two
    triangles, ``rgb`` (if given) the floor's colour and ``scalars`` (if given) NaN on the floor
    (drawn in the NaN colour, outside the colour bar). Use a view from above the horizon
    (``"three-quarter"``) to see the floor; seen exactly from the front it is a line."""
    faces_np = as_array(faces).astype(np.int64)
    if faces_np.ndim != 2 or faces_np.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces_np.shape}")
    if not isinstance(meshes, (list, tuple)):
        meshes = [meshes]
    out = []
    for m in meshes:
        v = as_array(m)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"each mesh must be (N, 3), got {v.shape}")
        v = v - [0.0, v[:, 1].min(), 0.0]
        lo, hi = v.min(0) - pad, v.max(0) + pad
        y = -1e-3                                         # a millimetre below the soles
        floor = np.array([[lo[0], y, lo[2]], [hi[0], y, lo[2]], [hi[0], y, hi[2]], [lo[0], y, hi[2]]])
        out.append(np.concatenate([v, floor]))
    n = out[0].shape[0] - 4
    if any(o.shape[0] - 4 != n for o in out):
        raise ValueError("with_floor: all meshes must share one vertex count (they share faces)")
    floor_faces = np.array([[n, n + 2, n + 1], [n, n + 3, n + 2]])
    faces_out = np.concatenate([faces_np, floor_faces])
    rgb_out = None
    if rgb is not None:
        rgb_out = [None if c is None else np.concatenate([np.asarray(c, np.uint8).reshape(n, 3),
                                                           np.tile(np.array(FLOOR_RGB, np.uint8), (4, 1))])
                   for c in rgb]
    scal_out = None
    if scalars is not None:
        scal_out = [None if s is None else np.concatenate([as_array(s).reshape(n), np.full(4, np.nan)]) for s in scalars]
    if rgb_out is None and scal_out is None:   # plain skin on a grey floor
        skin = np.array([int(SKIN[i:i + 2], 16) for i in (1, 3, 5)], np.uint8)
        rgb_out = [np.concatenate([np.tile(skin, (n, 1)), np.tile(np.array(FLOOR_RGB, np.uint8), (4, 1))]) for _ in out]
    return out, faces_out, rgb_out, scal_out


def fitted_range(values, low: float = 0.0, high: float = 99.0, symmetric: bool = False, name: str = "values",
                 unit: str = "", show: bool = True, from_zero: bool = False):
    """A colour range fitted to the data it will show: the ``low``–``high`` percentiles of all
    finite ``values`` (arrays or a list of them); ``symmetric`` → ±max(|low|, |high|) around 0,
    for signed fields; ``from_zero`` → [0, high percentile], for sizes and errors. Prints the range it chose and the data's full range, so that the reader
    knows what the colours mean and what was clipped. Returns [lo, hi]."""
    arrs = values if isinstance(values, (list, tuple)) else [values]
    flat = np.concatenate([as_array(a).ravel() for a in arrs if a is not None])
    flat = flat[np.isfinite(flat)]
    if flat.size == 0:
        raise ValueError(f"fitted_range: no finite {name} to fit a colour range to")
    lo, hi = np.percentile(flat, [low, high])
    if symmetric:
        m = max(abs(lo), abs(hi))
        lo, hi = -m, m
    elif from_zero:
        lo = 0.0
    if hi <= lo:
        hi = lo + 1e-12
    if show:
        print(f"colour range of {name}: [{lo:.3g}, {hi:.3g}]{' ' + unit if unit else ''} "
              f"(data {flat.min():.3g} … {flat.max():.3g}; percentiles {low:g}–{high:g})")
    return [float(lo), float(hi)]


def show_widget(widget, picture, caption: str = "static picture of the widget's first state (for saved outputs)"):
    """Display an interactive widget AND a static picture of it in the same cell, so that the
    saved notebook shows a PNG where no widget can run (GitHub, VS Code, nbconvert)."""
    from IPython.display import Markdown, display
    display(widget)
    display(Markdown(f"*{caption}:*"))
    display(picture)


def epoch_printer(total_epochs: int):
    """A ``Trainer`` callback that prints one line per finished epoch. Printed text is what a saved
    notebook keeps; a progress-bar widget would be saved showing its first state ("0 %")."""
    import time
    t0 = [time.perf_counter()]

    def callback(trainer, row):
        val = row.get("val_recon_mm")
        val_s = f" | held-out {val:.2f} mm" if val is not None else ""
        total = row.get("total")
        loss_s = f" | loss {total:.4f}" if total is not None else ""
        print(f"epoch {int(row['epoch']):>3d}/{total_epochs} | step {int(row.get('step', trainer.step)):>5d}{loss_s}{val_s}"
              f" | {time.perf_counter() - t0[0]:.0f} s", flush=True)
    return callback


# ---------------------------------------------------------------------------------------------
# the chapter's scorecard: which of the paper's claims this chapter tests, and how they came out

#: the verdicts :class:`Claim` can give, in the order a scorecard lists them
VERDICTS = ("reproduced", "reversed", "inconclusive", "not testable here")


class Claim:
    """One claim of the paper, stated as a measured quantity and the side of a threshold the paper
    puts it on: ``holds_if='<'`` means the paper claims ``value < threshold`` (e.g. CAPE's error
    minus PCA's below 0). The verdict comes from the interval, never from the point value alone:
    *reproduced* when the whole interval is on the paper's side, *reversed* when the whole
    interval is on the other side, *inconclusive* when it straddles the threshold. ``value=None``
    is a claim this chapter cannot test; ``why`` says why (required then).

    ``paper`` is the paper's own number or wording, as cited (a string: it is quoted, not
    measured)."""

    def __init__(self, claim: str, paper: str, value=None, interval=None, holds_if: str = "<",
                 threshold: float = 0.0, unit: str = "", why: str = "", digits: int = 2):
        if holds_if not in ("<", ">"):
            raise ValueError(f"Claim {claim!r}: holds_if must be '<' or '>', got {holds_if!r}")
        if value is None:
            if not why:
                raise ValueError(f"Claim {claim!r}: a claim without a value needs why= (why it is not testable here)")
            interval = None
        else:
            value = float(value)
            if not np.isfinite(value):
                raise ValueError(f"Claim {claim!r}: value must be finite, got {value}")
            if interval is None:
                raise ValueError(f"Claim {claim!r}: a measured claim needs its interval=(low, high) "
                                 "(the verdict is read from the interval)")
            lo, hi = (float(v) for v in interval)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"Claim {claim!r}: interval must be finite (low, high) with low ≤ high, got {interval}")
            interval = (lo, hi)
        self.claim, self.paper, self.value, self.interval = claim, paper, value, interval
        self.holds_if, self.threshold, self.unit, self.why, self.digits = holds_if, float(threshold), unit, why, digits

    @property
    def verdict(self) -> str:
        if self.value is None:
            return "not testable here"
        lo, hi = self.interval
        on_side = (lambda v: v < self.threshold) if self.holds_if == "<" else (lambda v: v > self.threshold)
        if on_side(lo) and on_side(hi):
            return "reproduced"
        if not on_side(lo) and not on_side(hi) and lo != self.threshold and hi != self.threshold:
            return "reversed"
        return "inconclusive"

    def ours(self) -> str:
        if self.value is None:
            return self.why
        f = f"{{:+.{self.digits}f}}" if self.threshold == 0 else f"{{:.{self.digits}f}}"
        u = f" {self.unit}" if self.unit else ""
        lo, hi = self.interval
        return f"{f.format(self.value)}{u} [{f.format(lo)}, {f.format(hi)}] (paper's side: {self.holds_if} {self.threshold:g})"

    def __repr__(self):
        return f"Claim({self.claim!r}: {self.verdict})"


class Scorecard:
    """The paper's claims a chapter tests, with ours beside the paper's and a verdict each. Shown
    as a Markdown table in a notebook (and as plain text elsewhere); every cell of it is generated
    from the numbers passed in, so a re-run cannot leave it stale."""

    def __init__(self, chapter: str, claims):
        claims = list(claims)
        if not claims or not all(isinstance(c, Claim) for c in claims):
            raise TypeError("Scorecard needs a non-empty list of Claim objects")
        self.chapter, self.claims = chapter, claims

    @property
    def verdicts(self) -> dict:
        return {c.claim: c.verdict for c in self.claims}

    def counts(self) -> dict:
        out = {v: 0 for v in VERDICTS}
        for c in self.claims:
            out[c.verdict] += 1
        return out

    def _rows(self):
        esc = lambda s: str(s).replace("|", "\\|")
        return [(esc(c.claim), esc(c.paper), esc(c.ours()), c.verdict) for c in self.claims]

    def _repr_markdown_(self) -> str:
        n = self.counts()
        head = (f"**Scorecard — {self.chapter}:** " + ", ".join(f"{k} {v}" for k, v in n.items() if v) + "\n\n"
                "| the paper's claim | the paper | ours [95 % interval] | verdict |\n|---|---|---|---|\n")
        return head + "\n".join(f"| {a} | {b} | {c} | **{d}** |" for a, b, c, d in self._rows())

    def __str__(self) -> str:
        lines = [f"Scorecard — {self.chapter}"]
        for a, b, c, d in self._rows():
            lines.append(f"  [{d}] {a}\n      paper: {b}\n      ours:  {c}")
        return "\n".join(lines)

    __repr__ = __str__
