"""Numbers in a lesson's prose must be the numbers beside them. A markdown cell that quotes a
measured number (a value with a unit: mm, cm, m, m², %, °, s, min, h, nats) passes only when some
code-cell output of the same section (from one ``#``/``##`` heading to the next) prints it at the
quoted precision — the printed value rounds to the quoted one; mm/cm/m and fraction/percent
conversions count as the same number, and so does its sign's absence ("0.13 mm lower").

A number the chapter does not measure (the paper's, a setting, a geometric fact) is declared in an
HTML comment of its cell, with the reason in parentheses::

    <!-- not measured here: 5.54 mm, 4.21 mm (the paper's Table 2); 90° (a setting) -->

Every declared number must occur in the cell's text (a declaration cannot outlive its sentence).
Inline code, LaTeX and link targets are not prose and are skipped. "95 % interval" (and CI,
confidence, bootstrap) names the interval's level, not a measurement.

    python tests/_notebook_numbers.py notebooks/*.ipynb     # list what a test would fail on
"""
from __future__ import annotations

import json
import re
import sys

UNITS = r"(?:m²|m\^2|mm|min|cm|nats?|m|s|h|%|°)"
QUOTED = re.compile(r"(?<![\w.\-−+/^])([-−+]?\d+(?:\.\d+)?)[ \u00a0\u202f]?(" + UNITS + r")(?![\w²])")
PRINTED = re.compile(r"[-−+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
DECLARED = re.compile(r"<!--\s*not measured here:(.*?)-->", re.S)
LEVEL = re.compile(r"\b9[059][ \u00a0\u202f]?%[ \u00a0\u202f]*(?:bootstrap |confidence |paired |credible )*(?:interval|CI|confidence|bootstrap)", re.I)
FACTORS = (1.0, 10.0, 0.1, 100.0, 0.01, 1000.0, 0.001)


def _prose(src: str, levels: bool = False) -> str:
    src = re.sub(r"```.*?```", " ", src, flags=re.S)
    src = re.sub(r"`[^`]*`", " ", src)
    src = re.sub(r"\$\$.*?\$\$|\$[^$]*\$", " ", src, flags=re.S)
    src = re.sub(r"\]\([^)]*\)", "]", src)
    src = re.sub(r"<[^>]+>", " ", src)
    return src if levels else LEVEL.sub(" ", src)


def _outputs(cell) -> str:
    parts = []
    for o in cell.get("outputs", []):
        if "text" in o:
            parts.append("".join(o["text"]))
        for key in ("text/plain", "text/markdown", "text/html", "text/latex"):
            if key in o.get("data", {}):
                parts.append("".join(o["data"][key]))
    return "\n".join(parts)


def _matches(quoted: str, printed: list[float]) -> bool:
    q = abs(float(quoted.replace("−", "-")))
    decimals = len(quoted.split(".")[1]) if "." in quoted else 0
    tol = 0.5 * 10 ** -decimals + 1e-9
    return any(abs(abs(x) * f - q) <= tol * (1 + 1e-6) for x in printed for f in FACTORS)


def problems(nb: dict) -> list[str]:
    """What a notebook's markdown quotes that its outputs do not show, one line each."""
    cells = nb["cells"]
    section, sections = 0, []
    for c in cells:
        if c["cell_type"] == "markdown" and re.search(r"^#{1,2} ", "".join(c["source"]), re.M):
            section += 1
        sections.append(section)
    printed: dict[int, list[float]] = {}
    for c, s in zip(cells, sections):
        if c["cell_type"] == "code":
            printed.setdefault(s, []).extend(float(t.replace("−", "-")) for t in PRINTED.findall(_outputs(c)))
    out = []
    for i, (c, s) in enumerate(zip(cells, sections)):
        if c["cell_type"] != "markdown":
            continue
        src = "".join(c["source"])
        declared, reasons = set(), []
        for m in DECLARED.finditer(src):
            body = m.group(1)
            if not re.search(r"\([^)]+\)", body):
                out.append(f"cell {i}: its 'not measured here' comment gives no reason in parentheses")
            declared |= {(n.replace("−", "-"), u) for n, u in QUOTED.findall(body)}
        text = _prose(DECLARED.sub(" ", src))
        found = {(n.replace("−", "-"), u) for n, u in QUOTED.findall(_prose(DECLARED.sub(" ", src), levels=True))}
        for n, u in sorted(declared - found):
            out.append(f"cell {i}: declares {n} {u} as not measured, but its text does not quote it")
        for n, u in QUOTED.findall(text):
            if (n.replace("−", "-"), u) in declared or _matches(n, printed.get(s, [])):
                continue
            k = text.find(f"{n}")
            out.append(f"cell {i}: quotes {n} {u}, which no output of its section prints: …{text[max(0, k - 60):k + 30]!r}…")
    return out


if __name__ == "__main__":
    bad = 0
    for path in sys.argv[1:]:
        ps = problems(json.loads(open(path).read()))
        bad += len(ps)
        print(f"{path}: {len(ps)} problem(s)")
        for p in ps:
            print("   ", p)
    sys.exit(1 if bad else 0)
