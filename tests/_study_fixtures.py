"""A small study made by hand (tiny PNGs, no rendering) for the study tests."""
from __future__ import annotations

import hashlib
import io
from pathlib import Path

from PIL import Image

from cape_lite.study import Item, Store, make_plan


def png(color) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 12), color).save(buf, format="PNG")
    return buf.getvalue()


def small_study(folder, n_pairs=6, raters_per_pair=2, n_raters=None, seed=0, tokens=None, practice=1, catch=1):
    """A study folder (renders/, study.sqlite, admin_key 'admin-key-for-tests') with n_pairs
    test pairs, plus practice and catch pairs."""
    folder = Path(folder)
    (folder / "renders").mkdir(parents=True, exist_ok=True)
    items, groups = [], {"test": [], "practice": [], "catch": []}
    k = 0
    for kind, n in (("test", n_pairs), ("practice", practice), ("catch", catch)):
        for m in range(n):
            pair = {}
            for src in ("real", "fake"):
                data = png((k * 7 % 256, (k * 13) % 256, 100 if src == "real" else 200))
                name = hashlib.sha256(data).hexdigest()[:24] + ".png"
                (folder / "renders" / name).write_bytes(data)
                iid = f"{kind}{m}-{src}"
                items.append(Item(iid, "real" if src == "real" else ("catch" if kind == "catch" else "cape"),
                                  ["shortlong", "longlong"][m % 2], name))
                pair[src] = iid
                k += 1
            groups[kind].append({"real": pair["real"], "fake": pair["fake"], "clothing": ["shortlong", "longlong"][m % 2],
                                 "case": "varied_pose" if kind == "test" and m % 3 else ("a_pose" if kind == "test" else kind),
                                 "trial_id": f"{kind[0]}{m:03d}"})
    plan = make_plan(items, groups["test"], n_raters=n_raters, raters_per_pair=raters_per_pair,
                     practice=groups["practice"], catch=groups["catch"], seed=seed, tokens=tokens)
    return Store.create(folder / "study.sqlite", plan, admin_key="admin-key-for-tests")
