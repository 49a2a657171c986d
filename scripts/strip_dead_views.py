"""Saved notebooks must not embed views of servers that died with the kernel: the explorer's live
panel is an iframe to a trame server on a local port, which a saved widget state would keep pointing
at. This replaces every such iframe in the notebooks' saved widget state by a note (the static picture
the cell also saves stays). Run by ``make notebooks`` after executing them.

    python scripts/strip_dead_views.py notebooks/*.ipynb
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

DEAD = re.compile(r"<iframe src='http://(127\.0\.0\.1|localhost):\d+[^>]*></iframe>")
NOTE = "<i>(the live 3D view needs a running kernel: run the cell)</i>"


def strip(path: Path) -> int:
    text = path.read_text()
    nb = json.loads(text)
    state = nb.get("metadata", {}).get("widgets", {})
    n = 0
    for bundle in state.values():
        for model in bundle.get("state", {}).values():
            value = model.get("state", {}).get("value")
            if isinstance(value, str) and DEAD.search(value):
                model["state"]["value"], n = DEAD.sub(NOTE, value), n + 1
    if n:
        tmp = path.with_suffix(".ipynb.tmp")
        tmp.write_text(json.dumps(nb, sort_keys=True, indent=1, ensure_ascii=False) + "\n")  # as nbformat writes
        tmp.replace(path)
    return n


if __name__ == "__main__":
    for p in sys.argv[1:]:
        print(f"{p}: {strip(Path(p))} dead views replaced")
