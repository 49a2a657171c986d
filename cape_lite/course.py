"""Small helpers the notebooks share. The library stays the source of truth: a chapter builds
each step from scratch and checks it against the library function with :class:`Checker`.
"""
from __future__ import annotations

import numpy as np

__all__ = ["Checker", "as_array"]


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
