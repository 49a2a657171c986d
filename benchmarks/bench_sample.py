"""Benchmark chapter 06: how many dressed meshes per second ``cape_lite.dress`` makes at 2k and 7k
vertices, batch 1 and 64, against the plain loop of batch-1 calls measured in the same run; and
the explorer's update latency at 2k vertices (slider change → new mesh in the view, in Python:
decode + pose + in-place push, with the off-screen render reported apart).

    python benchmarks/bench_sample.py            # both tables
    python benchmarks/bench_sample.py --quick    # fewer repeats, 2k only for dress

The 2k rows use the shipped course generator; the 7k rows the same ``course`` network built on
openbody-7k, untrained (the cost of a decode does not depend on the weights). The browser's
latency (input event → canvas changed) is printed by ``tests/test_browser_explore.py``.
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
    ex = LatentExplorer(show_disp=False, window_size=(640, 560))
    ex2 = LatentExplorer(show_disp=True, window_size=(640, 560))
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
                         f"{py:.1f}", "yes" if py <= 100 else "no", f"{med['render_ms']:.1f}", f"{med['total_ms']:.1f}"])
    print_table("explorer update at 2k vertices (median ms; target: decode + pose + push ≤ 100 ms)",
                ["view", "change", "decode", "pose", "push", "decode+pose+push", "≤100", "render (OSMesa)", "total"], rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    print(machine_line())
    print()
    repeats = 3 if a.quick else 7
    bench_dress(["openbody-2k"] if a.quick else ["openbody-2k", "openbody-7k"], [1, 64], repeats)
    bench_chunks(repeats)
    bench_explorer(6 if a.quick else 12)


if __name__ == "__main__":
    main()
