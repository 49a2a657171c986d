"""Benchmark chapter 06: how many dressed meshes per second ``cape_lite.dress`` makes at 2k and 7k
vertices, batch 1 and 64, against the plain loop of batch-1 calls measured in the same run; the
explorer's server-side update at 2k vertices (decode + pose + packing the frame's arrays; the
browser draws them with vtk.js, the server renders nothing per update); and the explorer's
latency in the browser, input → changed pixels, per control, against the targets (≤ 200 ms, ≤ 100
ms for rotate and zoom).

    python benchmarks/bench_sample.py              # the tables, the browser's from the last test run
    python benchmarks/bench_sample.py --quick      # fewer repeats, 2k only for dress
    python benchmarks/bench_sample.py --browser    # run tests/test_browser_explore.py first (≈ 3 min)

The 2k rows use the shipped course generator; the 7k rows the same ``course`` network built on
openbody-7k, untrained (the cost of a decode does not depend on the weights). The browser's
latency is measured by ``tests/test_browser_explore.py`` in headless Chromium (software WebGL),
which writes ``explore-latency.json`` under ``$CAPE_LITE_ARTIFACTS`` (default
``.cache/test-artifacts/``); ``--browser`` runs it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_body import machine_line, print_table  # noqa: E402


def _time(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), max(ts) / max(min(ts), 1e-12)


def bench_dress(bodies, batches, repeats):
    from cape_lite import load_body
    from cape_lite.config import model_config
    from cape_lite.nn.model import CAPE
    from cape_lite.body.poses import motion_sequence
    from cape_lite.sample import generate as S
    from cape_lite.sample.generate import dress, load_pretrained
    rows, noisy = [], []
    for name in bodies:
        body = load_body(name)
        model = load_pretrained()[0] if name == "openbody-2k" else CAPE(model_config("course", body=name)).eval()
        for B in batches:
            poses = torch.as_tensor(motion_sequence("walk", B), dtype=torch.float32)
            z = torch.randn(B, model.config.nz, generator=torch.Generator().manual_seed(0))
            batched = lambda: dress(body, torch.zeros(10), poses, "shortlong", z=z, model=model)  # noqa: E731
            loop = lambda: [dress(body, torch.zeros(10), poses[i], "shortlong", z=z[i], model=model) for i in range(B)]  # noqa: E731
            tb, nb = _time(batched, repeats)
            tl, nl = (tb, nb) if B == 1 else _time(loop, max(1, repeats // 2))
            rows.append([f"{name} ({body.num_vertices} v)", str(B), f"{B / tb:.1f}", f"{B / tl:.1f}", f"{tl / tb:.2f}×"])
            noisy += [f"{name} B={B} {k} ({r:.1f}×)" for k, r in (("batched", nb), ("loop", nl)) if r > 1.5]
    print_table(f"dress(): dressed meshes per second (decode + mask + skinning), batched (decoded in chunks of "
                f"{S.DECODE_CHUNK}) vs a loop of batch-1 calls", ["body", "batch", "batched mesh/s", "loop mesh/s",
                                                               "batched/loop"], rows, noisy)


def bench_chunks(repeats):
    """The decoder alone, cost per mesh by batch size (why dress() decodes in chunks)."""
    from cape_lite.data.clothing import clothing_one_hot
    from cape_lite.body.poses import named_pose, pose_condition
    from cape_lite.sample.generate import load_pretrained
    model = load_pretrained()[0]
    rot, clo = pose_condition(named_pose("a-pose").double()).float(), clothing_one_hot("shortlong")
    rows = []
    with torch.no_grad():
        for B in (1, 2, 4, 8, 16, 64):
            z = torch.zeros(B, model.config.nz)
            t, _ = _time(lambda: model.decode(z, rot.expand(B, -1), clo.expand(B, -1)), repeats)  # noqa: B023
            rows.append([str(B), f"{t / B * 1e3:.1f}"])
    print_table("the course decoder alone at 2k vertices: ms per mesh by batch size", ["batch", "ms/mesh"], rows)


def bench_explorer(repeats):
    from cape_lite.sample.explore import LatentExplorer
    from cape_lite.sample.explore_app import answer
    ex = LatentExplorer(show_disp=False)
    ex2 = LatentExplorer(show_disp=True)
    cases = {
        "z slider (new decode)": lambda e, i: e.set(sliders=[0.1 * (i + 1)] + [0.0] * (e.n_axes - 1)),
        "clothing type (new decode)": lambda e, i: e.set(clothing=("longlong", "shortshort")[i % 2], sliders=[3.0 - 0.01 * i] + [0.0] * (e.n_axes - 1)),
        "frame, first visit (new decode)": lambda e, i: e.set(frame=(i % (e.n_frames - 1)) + 1),
        "frame, revisited (cached)": lambda e, i: e.set(frame=(i % (e.n_frames - 1)) + 1),
        "β1 (skinning only)": lambda e, i: e.set(betas=[-1.0 + 0.1 * i]),
    }
    rows = []
    for label, e in (("1 view", ex), ("2 views (+|D| map)", ex2)):
        for name, fn in cases.items():
            ts = [fn(e, i) for i in range(repeats)]
            med = {k: float(np.median([t[k] for t in ts])) for k in ts[0]}
            py = med["decode_ms"] + med["pose_ms"] + med["push_ms"]
            rows.append([label, name, f"{med['decode_ms']:.1f}", f"{med['pose_ms']:.1f}", f"{med['push_ms']:.1f}",
                         f"{py:.1f}"])
    # the served app's whole answer to one browser session: state → checked → frame → packed arrays
    s = ex2.state.to_dict()
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        answer(ex2, dict(s, sliders=[0.05 * (i + 1)] + [0.0] * (ex2.n_axes - 1)))
        ts.append((time.perf_counter() - t0) * 1e3)
    rows.append(["2 views, web app", "answer() to a session (new decode)", "", "", "", f"{np.median(ts):.1f}"])
    print_table("explorer update on the server at 2k vertices (median ms; push = handing the frame's arrays to the "
                "views; no server render)", ["view", "change", "decode", "pose", "push", "server total"], rows)


# The same browser test on the explorer before the rebuild (main at aa83ee9: server rendering through
# OSMesa, one shared state), on this course's 2-core machine under load ≈ 2, the old test's measure
# (the test's call → a screenshot of the view showing a change); two runs where two are given.
BEFORE = [("explore (python -m cape_lite explore)", "z slider", "1059 / 1122"),
          ("explore (python -m cape_lite explore)", "clothing type", "1182 / 1106"),
          ("JupyterLab (notebook 06)", "z slider (drag; from the release)", "666"),
          ("JupyterLab (notebook 06)", "clothing type", "941")]


def browser_table(run: bool):
    """The explorer's latency in the browser, read from the browser test's explore-latency.json."""
    import json
    import os
    import subprocess
    root = Path(__file__).resolve().parents[1]
    art = Path(os.environ.get("CAPE_LITE_ARTIFACTS", root / ".cache" / "test-artifacts"))
    path = art / "explore-latency.json"
    if run:
        path.unlink(missing_ok=True)
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                        str(root / "tests" / "test_browser_explore.py")], cwd=root, check=False)
    if not path.exists():
        print(f"(no browser numbers: run `python benchmarks/bench_sample.py --browser` or the browser test; {path})")
        return
    rows = []
    for where, lat in json.loads(path.read_text()).items():
        for name, ms in lat.items():
            target = 100 if name.startswith(("rotate", "zoom")) else 200
            bound = "" if ("release" in name or "screenshot poll" in where) else f"≤ {target}"
            ok = "" if not bound else ("yes" if ms <= target else "no")
            rows.append([where, name, f"{ms:.0f}", bound, ok])
    rows += [[f"before: {w} — screenshot poll", n, f"{ms}", "", ""] for w, n, ms in BEFORE]
    print_table(f"explorer in headless Chromium: input → changed pixels (ms; from {path.name}, "
                f"{time.strftime('%Y-%m-%d %H:%M', time.localtime(path.stat().st_mtime))})",
                ["where", "input", "ms", "target", "met"], rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--browser", action="store_true", help="run the explorer's browser test first (≈ 3 min)")
    ap.add_argument("--explorer-only", action="store_true", help="only the explorer's tables")
    a = ap.parse_args(argv)
    print(machine_line())
    print()
    repeats = 3 if a.quick else 7
    if not a.explorer_only:
        bench_dress(["openbody-2k"] if a.quick else ["openbody-2k", "openbody-7k"], [1, 64], repeats)
        bench_chunks(repeats)
    bench_explorer(6 if a.quick else 12)
    browser_table(a.browser)


if __name__ == "__main__":
    main()
