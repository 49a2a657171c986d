"""Mesh repair and region-aware decimation for the open body's levels of detail: the
report a shipped mesh must pass (closed, manifold, no degenerate or flipped triangles), the
repairs of flipped triangles (edge flips, then edge collapses), and a decimation that spends
the vertices where clothing lives. Used by ``python -m cape_lite build-body``; the MakeHuman
mesh gives a third of its vertices to the head and a quarter to the hands, and plain
decimation keeps that bias.
"""
from __future__ import annotations

import numpy as np

from .topology import topology

__all__ = ["mesh_report", "flipped_faces", "repair_flipped_faces", "collapse_flipped_faces", "decimate_region_aware"]


def mesh_report(vertices, faces, reference=None) -> dict:
    """Closedness, manifoldness, degenerate and flipped triangles (against the ``reference``
    trimesh, see :func:`flipped_faces`) of a mesh."""
    import trimesh
    m = trimesh.Trimesh(vertices, faces, process=False)
    areas = m.area_faces
    counts = topology(faces, len(vertices)).edge_face_counts
    rep = {
        "vertices": int(len(vertices)), "faces": int(len(faces)),
        "watertight": bool(m.is_watertight), "winding_consistent": bool(m.is_winding_consistent),
        "edge_manifold": bool((counts == 2).all()),
        "euler_characteristic": int(m.euler_number),
        "degenerate_faces": int((areas < 1e-10).sum()),
        "min_face_area_mm2": float(areas.min() * 1e6),
        "unreferenced_vertices": int(len(vertices) - len(np.unique(faces))),
    }
    if reference is not None:
        rep["flipped_faces"] = int(len(flipped_faces(vertices, faces, reference)))
    rep["volume_positive"] = bool(m.volume > 0)
    return rep


def _surface_normals(reference, points):
    """Normals of the reference trimesh at the surface points closest to ``points`` (M, 3)."""
    import trimesh
    _, _, tri = trimesh.proximity.closest_point(reference, points)
    return reference.face_normals[tri]


def flipped_faces(vertices, faces, reference) -> np.ndarray:
    """Indices of triangles whose normal points against the reference surface (a trimesh) at
    the point closest to the triangle's centre: triangles turned inside out by decimation."""
    tri = np.asarray(vertices)[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return np.where((n * _surface_normals(reference, tri.mean(1))).sum(1) <= 0)[0]


def repair_flipped_faces(vertices, faces, reference, max_rounds=200):
    """Edge flips that turn a flipped triangle and its neighbour into two unflipped ones, when
    the new edge does not exist yet (so the mesh stays closed and 2-manifold). Coarse triangles
    over fingertips and the nose are the usual cases. Returns (faces, number of edge flips)."""
    F = faces.copy()
    V = np.asarray(vertices)

    def ok(tris):
        t = V[np.asarray(tris)]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        good = np.linalg.norm(n, axis=1) > 2e-10
        return bool(good.all() and ((n * _surface_normals(reference, t.mean(1))).sum(1) > 0).all())

    n_flips = 0
    for _ in range(max_rounds):
        bad = flipped_faces(V, F, reference)
        if len(bad) == 0:
            break
        edge_face = {}
        for fi, (a, b, c) in enumerate(F):
            for u, v in ((a, b), (b, c), (c, a)):
                edge_face[(u, v)] = fi
        progress = False
        for fi in bad:
            for k in range(3):
                a, b, c = F[fi][k], F[fi][(k + 1) % 3], F[fi][(k + 2) % 3]
                gi = edge_face.get((b, a))
                if gi is None:
                    continue
                d = [x for x in F[gi] if x not in (a, b)][0]
                if (c, d) in edge_face or (d, c) in edge_face:
                    continue
                if ok([[c, a, d], [d, b, c]]):
                    F[fi], F[gi] = [c, a, d], [d, b, c]
                    n_flips += 1
                    progress = True
                    break
            if progress:
                break  # the edge map is stale: rebuild it
        if not progress:
            break
    return F, n_flips


def collapse_flipped_faces(vertices, faces, reference, max_collapses=50):
    """Remove flipped triangles that edge flips could not fix by collapsing one of their edges
    onto an end vertex (the mesh keeps a subset of its vertices), when the collapse keeps the
    mesh 2-manifold (the link condition: the edge's end points share exactly two neighbours)
    and leaves no flipped or degenerate triangle around the kept vertex.
    Returns (faces over the surviving vertices, indices of the surviving vertices)."""
    V = np.asarray(vertices)
    F = faces.copy()
    alive = np.ones(len(V), bool)
    for _ in range(max_collapses):
        bad = flipped_faces(V, F, reference)
        if len(bad) == 0:
            break
        done = False
        for fi in bad:
            for k in range(3):
                for a, b in ((F[fi][k], F[fi][(k + 1) % 3]), (F[fi][(k + 1) % 3], F[fi][k])):
                    ring_a = set(F[(F == a).any(1)].ravel()) - {a}
                    ring_b = set(F[(F == b).any(1)].ravel()) - {b}
                    if len(ring_a & ring_b) != 2:  # link condition
                        continue
                    G = F.copy()
                    G[G == a] = b
                    G = G[~((G[:, 0] == G[:, 1]) | (G[:, 1] == G[:, 2]) | (G[:, 0] == G[:, 2]))]
                    around = G[(G == b).any(1)]
                    t = V[around]
                    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
                    if (np.linalg.norm(n, axis=1) <= 2e-10).any():
                        continue
                    if (n * _surface_normals(reference, t.mean(1))).sum(1).min() <= 0:
                        continue
                    F, alive[a], done = G, False, True
                    break
                if done:
                    break
            if done:
                break
        if not done:
            break
    keep = np.where(alive)[0]
    remap = -np.ones(len(V), np.int64)
    remap[keep] = np.arange(len(keep))
    return remap[F], keep


def decimate_region_aware(vertices, faces, quality, target_vertices, detail_share=0.30):
    """Quadric edge collapse (pymeshlab) in two stages that keep a subset of the original
    vertices (no optimal placement): first only the low-quality region (head, hands, feet:
    ``quality < 0.5``) is collapsed until it holds ``detail_share`` of the target, then only
    the rest, until the mesh has ``target_vertices``. Plain decimation would keep the
    MakeHuman mesh's bias (59 % of its vertices on head and hands). Returns (kept original
    indices, faces)."""
    import pymeshlab
    from scipy.spatial import cKDTree
    detail_target = int(round(detail_share * target_vertices))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces, v_scalar_array=quality))

    def collapse(condition, want_vertices, count):
        # collapse only faces whose three vertices meet `condition` until count() ≤ want_vertices;
        # with selected=True pymeshlab's targetfacenum counts the selected faces
        for _ in range(8):
            have = count()
            if have <= want_vertices + max(2, want_vertices // 400):
                return
            ms.compute_selection_by_condition_per_vertex(condselect=condition)
            ms.compute_selection_transfer_vertex_to_face(inclusive=False)
            n_sel = int(ms.current_mesh().face_selection_array().sum())
            ms.meshing_decimation_quadric_edge_collapse(
                targetfacenum=max(4, int(n_sel - 2 * (have - want_vertices))), selected=True, qualityweight=False,
                preservetopology=True, optimalplacement=False, preservenormal=True, planarquadric=True,
                autoclean=True)

    def n_low():
        return int((ms.current_mesh().vertex_scalar_array() < 0.5).sum())

    collapse("q < 0.5", detail_target, n_low)
    collapse("q >= 0.5", target_vertices, lambda: ms.current_mesh().vertex_number())
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix()
    dist, kept = cKDTree(vertices).query(V)
    if dist.max() > 1e-9:
        raise RuntimeError("decimation moved vertices; expected a subset of the originals")
    return kept, F.astype(np.int64)
