"""Benchmark ``cape_lite.fit.render.soft_silhouette`` (screen-tile culling) against the dense
version of the same code (every pixel × every triangle, ``soft_silhouette_dense``), the way
pytorch3d's CPU rasteriser works.

    python benchmarks/bench_render.py            # repeats from the profile (CAPE_LITE_PROFILE, default 'course')
    python benchmarks/bench_render.py --quick    # 1 repeat

Forward + backward (gradient of the summed silhouette w.r.t. the screen vertices) of one image,
the open bodies 2k and 7k in the zero pose filling ~85 % of the image height, at 64², 128²
and 256², σ = 1e-4 (pytorch3d's default), float32, CPU. Before timing, the culled and dense
results are compared (max |Δα| is printed). The dense version's cost is exactly linear in the
number of triangles, so where all triangles × all pixels would exceed ``--dense-max-pairs``
it is timed on an evenly spaced subset of the triangles and scaled up (marked "scaled").
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_body import cpu_busy, machine_line, print_table  # noqa: E402
from cape_lite import load_body  # noqa: E402
from cape_lite.config import get_profile  # noqa: E402
from cape_lite.fit.render import Camera, soft_silhouette, soft_silhouette_dense  # noqa: E402


def fwd_bwd(fn, uv, faces, size):
    u = uv.clone().requires_grad_()
    t0 = time.perf_counter()
    fn(u, faces, size, sigma=1e-4).sum().backward()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 repeat")
    ap.add_argument("--dense-max-pairs", type=float, default=6e7, help="pixel × triangle pairs above which the dense "
                    "version is timed on a subset of the triangles and scaled")
    a = ap.parse_args(argv)
    repeats = 1 if a.quick else max(1, get_profile().bench_repeats // 3)
    torch.manual_seed(0)
    print(machine_line())
    print(f"CPU busy before the run: {cpu_busy():.0%}; torch threads {torch.get_num_threads()}; {repeats} repeat(s), median\n")
    rows = []
    for name in ("openbody-2k", "openbody-7k"):
        body = load_body(name)
        verts = body(None, torch.zeros(1, 72)).vertices
        faces = body.faces
        for S in (64, 128, 256):
            cam = Camera.front(1, (S, S), focal=2.0 * S, distance=4.0)
            uv = cam.project(verts)[0]
            fwd_bwd(soft_silhouette, uv, faces, (S, S))   # warm-up
            culled = statistics.median(fwd_bwd(soft_silhouette, uv, faces, (S, S)) for _ in range(repeats))
            pairs = S * S * len(faces)
            k = max(1, int(-(-pairs // a.dense_max_pairs)))
            sub = faces[::k]
            if k == 1:
                diff = (soft_silhouette(uv, faces, (S, S)) - soft_silhouette_dense(uv, faces, (S, S))).abs().max()
            else:
                diff = (soft_silhouette(uv, sub, (S, S)) - soft_silhouette_dense(uv, sub, (S, S))).abs().max()
            dense = fwd_bwd(soft_silhouette_dense, uv, sub, (S, S)) * len(faces) / len(sub)
            rows.append([name, f"{S}²", str(len(faces)), f"{culled * 1e3:.0f}", f"{dense * 1e3:.0f}" + (" (scaled)" if k > 1 else ""),
                         f"{dense / culled:.1f}×", f"{float(diff):.1e}"])
            print(f"  {name} {S}²: culled {culled:.3f} s, dense {dense:.2f} s", file=sys.stderr)
    print_table("Soft silhouette, forward + backward of one image (σ = 1e-4, float32, CPU)",
                ["body", "image", "triangles", "culled ms", "dense ms", "dense/culled", "max |Δα|"], rows)
    print("dense = every pixel against every triangle (pytorch3d's CPU rasteriser's approach); 'scaled': timed on "
          "1/k of the triangles and multiplied by k (the dense cost is linear in the triangles).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
