"""A small study made by hand (tiny PNGs, no rendering) for the study tests."""
from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import numpy as np
from PIL import Image

from cape_lite.study import Item, Store, make_plan


def png(color, size=(8, 12)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, color).save(buf, format="PNG")
    return buf.getvalue()


def leaky_png(kind, src, k, size) -> bytes:
    """A render that leaks its label the way real ones do: a real one has fine detail (a larger
    PNG), a fake one is smooth (smaller), a catch fake is noise (the largest)."""
    w, h = size
    rng = np.random.default_rng(k)
    y, x = np.mgrid[0:h, 0:w]
    base = 150 + 60 * np.sin(x / w * 3 + k) * np.cos(y / h * 2)
    noise = {"real": 25.0, "fake": 0.0}[src] if kind != "catch" or src == "real" else 90.0
    img = np.clip(base[..., None] + noise * rng.standard_normal((h, w, 3)), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def small_study(folder, n_pairs=6, raters_per_pair=2, n_raters=None, seed=0, tokens=None, practice=1, catch=1,
                size=(8, 12), leaky=False, trials_per_rater=None):
    """A study folder (renders/, study.sqlite, admin_key 'admin-key-for-tests') with n_pairs
    test pairs, plus practice and catch pairs. ``leaky``: renders whose sizes and file times tell
    real from fake (:func:`leaky_png`; every fake file 100 s newer than every real one)."""
    folder = Path(folder)
    (folder / "renders").mkdir(parents=True, exist_ok=True)
    items, groups = [], {"test": [], "practice": [], "catch": []}
    k = 0
    for kind, n in (("test", n_pairs), ("practice", practice), ("catch", catch)):
        for m in range(n):
            pair = {}
            for src in ("real", "fake"):
                data = leaky_png(kind, src, k, size) if leaky else \
                    png((k * 7 % 256, (k * 13) % 256, 100 if src == "real" else 200), size)
                name = hashlib.sha256(data).hexdigest()[:24] + ".png"
                path = folder / "renders" / name
                path.write_bytes(data)
                if leaky:
                    t = 1_700_000_000 + (100 if src == "fake" else 0)
                    os.utime(path, (t, t))
                iid = f"{kind}{m}-{src}"
                items.append(Item(iid, "real" if src == "real" else ("catch" if kind == "catch" else "cape"),
                                  ["shortlong", "longlong"][m % 2], name))
                pair[src] = iid
                k += 1
            groups[kind].append({"real": pair["real"], "fake": pair["fake"], "clothing": ["shortlong", "longlong"][m % 2],
                                 "case": "varied_pose" if kind == "test" and m % 3 else ("a_pose" if kind == "test" else kind),
                                 "trial_id": f"{kind[0]}{m:03d}"})
    plan = make_plan(items, groups["test"], n_raters=n_raters, raters_per_pair=raters_per_pair,
                     trials_per_rater=trials_per_rater, practice=groups["practice"], catch=groups["catch"], seed=seed,
                     tokens=tokens)
    return Store.create(folder / "study.sqlite", plan, admin_key="admin-key-for-tests")
