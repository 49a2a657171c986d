"""CAPE's four clothing types, the one lookup every module uses: names, indices, one-hot labels.

Names follow CAPE: ``<top><bottom>`` with ``short``/``long`` sleeves, then ``short``/``long``
legs: shortlong = T-shirt + trousers, shortshort = T-shirt + shorts, longshort = long sleeves +
shorts, longlong = long sleeves + trousers. The one-hot clothing condition c of the network
(``clo_label``) is in the order of :data:`CLOTHING_TYPES`. Taught in
``notebooks/02_clothing_as_displacements.ipynb``.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["CLOTHING_TYPES", "ClothingTypeError", "clothing_index", "clothing_indices", "clothing_one_hot", "clothing_rows",
           "clothing_label"]

#: CAPE's clothing types, in the order of the one-hot condition.
CLOTHING_TYPES = ("shortlong", "shortshort", "longshort", "longlong")


class ClothingTypeError(ValueError):
    """An unknown clothing type (a name not in ``CLOTHING_TYPES`` or an index outside 0…3)."""


def _expected() -> str:
    return f"expected one of {list(CLOTHING_TYPES)} or an index 0…{len(CLOTHING_TYPES) - 1}"


def clothing_index(clothing_type) -> int:
    """One clothing type, as a name (``'shortlong'``) or an index 0…3 → its index."""
    if isinstance(clothing_type, (bool, np.bool_)):
        raise ClothingTypeError(f"unknown clothing type {clothing_type!r}: {_expected()}")
    if isinstance(clothing_type, (int, np.integer)):
        if 0 <= int(clothing_type) < len(CLOTHING_TYPES):
            return int(clothing_type)
    elif isinstance(clothing_type, (str, np.str_)) and str(clothing_type) in CLOTHING_TYPES:
        return CLOTHING_TYPES.index(str(clothing_type))
    raise ClothingTypeError(f"unknown clothing type {clothing_type!r}: {_expected()}")


def clothing_indices(clothing_types) -> np.ndarray:
    """Clothing types (M,) as names or indices (or one name/index) → indices (M,) int64."""
    if isinstance(clothing_types, (str, int, np.integer, np.str_)):
        clothing_types = [clothing_types]
    if isinstance(clothing_types, (list, tuple)):  # may mix names and indices
        out = np.empty(len(clothing_types), dtype=np.int64)
        for i, c in enumerate(clothing_types):
            try:
                out[i] = clothing_index(c)
            except ClothingTypeError:
                raise ClothingTypeError(f"unknown clothing type {c!r} (at {i}): {_expected()}") from None
        return out
    a = np.asarray(clothing_types)
    if a.ndim != 1:
        raise ClothingTypeError(f"clothing types must be a 1-D sequence (M,) of names or indices, got shape {a.shape}")
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if a.dtype.kind in "iu":
        bad = (a < 0) | (a >= len(CLOTHING_TYPES))
        if bad.any():
            i = int(np.where(bad)[0][0])
            raise ClothingTypeError(f"unknown clothing type {a[i]} (at {i}): {_expected()}")
        return a.astype(np.int64)
    if a.dtype.kind in "USO":
        out = np.empty(len(a), dtype=np.int64)
        for i, c in enumerate(a.tolist()):
            try:
                out[i] = clothing_index(c)
            except ClothingTypeError:
                raise ClothingTypeError(f"unknown clothing type {c!r} (at {i}): {_expected()}") from None
        return out
    raise ClothingTypeError(f"clothing types must be names or integer indices, got dtype {a.dtype}")


def clothing_label(clothing_types) -> np.ndarray:
    """CAPE's clothing condition as stored in a dataset: one-hot (M, 4) float32."""
    return np.eye(len(CLOTHING_TYPES), dtype=np.float32)[clothing_indices(clothing_types)]


def clothing_one_hot(clothing_types, n: int | None = None) -> torch.Tensor:
    """Clothing types → one-hot (M, 4) float32 tensor; with one type and ``n``, (n, 4)."""
    out = torch.from_numpy(clothing_label(clothing_types))
    if n is not None and len(out) == 1:
        out = out.expand(n, -1)
    return out


def clothing_rows(clothing_types, n: int, what: str = "meshes") -> torch.Tensor:
    """The one-hot condition (n, 4) for ``n`` rows: one type for all, or one per row; any other
    count is a ValueError naming ``what`` the rows are."""
    out = clothing_one_hot(clothing_types, n=n)
    if len(out) != n:
        raise ValueError(f"{len(out)} clothing types for {n} {what}: give one, or one per {what.rstrip('s')}")
    return out
