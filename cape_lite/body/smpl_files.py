"""SMPL model files: reading ``.npz`` and ``.pkl`` (old chumpy pickles included) into plain
numpy arrays through a restricted unpickler that never imports chumpy or anything else
unexpected. :func:`cape_lite.body.smpl.load_body` builds the model from what these return.
Taught (as a reading) in ``notebooks/01_smpl_from_scratch.ipynb``.
"""
from __future__ import annotations

import copyreg
import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["SMPL_KEYS", "BodyFileError", "read_pickle", "read_npz"]

SMPL_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")


class BodyFileError(ValueError):
    """A body file is missing, truncated, or does not hold an SMPL-format model."""



class _ChumpyStandIn:
    """Receives the state of a pickled ``chumpy.Ch`` without importing chumpy."""

    def __setstate__(self, state):
        self.__dict__.update(state if isinstance(state, dict) else {"state": state})

    def to_numpy(self):
        for key in ("x", "a", "r"):
            if key in self.__dict__:
                return np.asarray(_plain(self.__dict__[key]))
        raise BodyFileError("a chumpy object in the pickle holds no array ('x')")


class _SparseStandIn:
    """Receives the state of a pickled ``scipy.sparse`` CSC/CSR matrix."""

    fmt = "csc"  # a class attribute: unpickling creates instances without calling __init__

    def __setstate__(self, state):
        self.__dict__.update(state)

    def to_numpy(self):
        import scipy.sparse as sp
        d = self.__dict__
        shape = d.get("_shape", d.get("shape"))
        cls = sp.csr_matrix if d.get("format", self.fmt) == "csr" else sp.csc_matrix
        return cls((d["data"], d["indices"], d["indptr"]), shape=shape).toarray()


def _sparse_cls(fmt):
    return type(f"_{fmt}_standin", (_SparseStandIn,), {"fmt": fmt})


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickles SMPL model files and nothing else: numpy arrays and dtypes, scipy sparse
    matrices and chumpy arrays (both replaced by inert stand-ins). Any other global — a
    function, a module, ``os.system`` — is refused before it is imported."""

    _NUMPY = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    }

    def find_class(self, module, name):
        if (module, name) in self._NUMPY:
            import importlib
            try:  # pickles written by numpy 1 name numpy.core, numpy 2 names numpy._core
                mod = importlib.import_module(module.replace("numpy.core", "numpy._core"))
            except ImportError:
                mod = importlib.import_module(module.replace("numpy._core", "numpy.core"))
            return getattr(mod, name)
        if (module, name) in {("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor")}:
            return copyreg._reconstructor
        if module in ("__builtin__", "builtins") and name in ("object", "set", "frozenset", "slice"):
            return {"object": object, "set": set, "frozenset": frozenset, "slice": slice}[name]
        if (module, name) == ("_codecs", "encode"):  # protocol-2 pickles of numpy bytes use it
            import codecs
            return codecs.encode
        if module.split(".")[0] == "chumpy":
            return _ChumpyStandIn
        if module.startswith("scipy.sparse") and name in ("csc_matrix", "csr_matrix"):
            return _sparse_cls(name[:3])
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name} from an SMPL pickle: only numpy arrays, scipy sparse "
            "matrices and chumpy arrays are expected in a body model file")


def _plain(x):
    if isinstance(x, (_ChumpyStandIn, _SparseStandIn)):
        return x.to_numpy()
    return x


def read_pickle(path: Path) -> dict:
    raw = path.read_bytes()
    try:
        data = _RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except pickle.UnpicklingError as e:
        if "refusing" in str(e):
            raise
        raise BodyFileError(f"{path} is not a readable SMPL pickle (truncated or corrupt?): {e}") from e
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as e:
        raise BodyFileError(f"{path} is not a readable SMPL pickle (truncated or corrupt?): {e!r}") from e
    if not isinstance(data, dict):
        raise BodyFileError(f"{path} holds a {type(data).__name__}, expected a dict with SMPL keys {SMPL_KEYS}")
    return {k: _plain(v) for k, v in data.items()}


def read_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise BodyFileError(f"{path} is not a readable .npz (truncated or corrupt?): {e}") from e
