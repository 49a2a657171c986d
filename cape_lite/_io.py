"""Small file helpers: atomic writes and content hashes (no course idea lives here)."""
from __future__ import annotations

import csv
import hashlib
import io
import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write(path, write) -> Path:
    """Call ``write(f)`` on a temporary file in the same folder, then rename it over ``path``:
    an interrupted write leaves the old file (or none), never half a file. Streams, so large
    files are never held in memory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_savez(path, compressed: bool = True, **arrays) -> Path:
    """``np.savez(_compressed)`` written atomically."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def content_hash(arrays: dict, keys=None) -> str:
    """sha256 over the named arrays' dtype, shape and bytes, in sorted key order."""
    h = hashlib.sha256()
    for k in sorted(keys if keys is not None else arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_csv_rows(path, rows: list) -> Path:
    """Rows (dicts; the columns in order of first appearance) as a CSV, rewritten atomically: an
    interruption leaves the previous complete file."""
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return atomic_write_bytes(path, buf.getvalue().encode())
