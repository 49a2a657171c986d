"""Geometry helpers shared by every chapter: Rodrigues' formula (both directions), vertex
normals and mesh edges.

Taught in ``notebooks/01_smpl_from_scratch.ipynb`` (Rodrigues) and used from then on.
All functions are batched-first and differentiable; they work in float32 and float64, on
CPU or CUDA.
"""
from __future__ import annotations

import numpy as np
import torch
from .topology import topology

__all__ = [
    "rodrigues",
    "rotation_to_axis_angle",
    "vertex_normals",
    "face_normals",
    "mesh_edges",
    "check_finite",
]


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise ``ValueError`` naming ``name`` when ``x`` holds NaN or infinity."""
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"{name} contains {bad} NaN or infinite value(s); expected finite numbers")


def rodrigues(axis_angle: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (..., 3) → rotation matrices (..., 3, 3).

    R = I + sin θ K + (1 − cos θ) K², K the cross-product matrix of the unit axis.
    Near θ = 0 the Taylor series of sin θ/θ and (1 − cos θ)/θ² keeps the result (and its
    gradient) exact instead of dividing by zero. Taught in notebook 01.
    """
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis_angle must have shape (..., 3), got {tuple(axis_angle.shape)}")
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    safe_theta2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe_theta2.sqrt()
    # sin(θ)/θ and (1 − cos θ)/θ², with their series below θ² = 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / safe_theta2)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def rotation_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) → axis-angle vectors (..., 3) with angle in [0, π].

    Goes through the unit quaternion (Shepperd's method: pick the largest of w, x, y, z to
    divide by), which is stable for every angle including π, unlike the plain
    arccos((tr R − 1)/2) formula.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # four candidate (unnormalised) quaternions, one per largest component
    qw = torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    qx = torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1)
    qy = torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1)
    qz = torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    cands = torch.stack([qw, qx, qy, qz], -2)  # (..., 4, 4)
    diag = torch.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    idx = diag.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(*idx.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w ≥ 0 → angle in [0, π]
    w, xyz = q[..., 0], q[..., 1:]
    s = xyz.norm(dim=-1)
    angle = 2 * torch.atan2(s, w)
    # angle / sin(angle/2), with its series 2 + angle²/12 near zero
    scale = torch.where(s < 1e-7, 2 + angle * angle / 12, angle / s.clamp_min(1e-12))
    return xyz * scale[..., None]


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Per-face normals (B, F, 3) of vertices (B, N, 3) and faces (F, 3) (counter-clockwise = outward)."""
    v0, v1, v2 = (vertices[:, faces[:, i]] for i in range(3))
    n = torch.cross(v1 - v0, v2 - v0, dim=-1)
    return torch.nn.functional.normalize(n, dim=-1) if normalize else n


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (B, N, 3) of vertices (B, N, 3) and faces (F, 3)."""
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices must have shape (B, N, 3), got {tuple(vertices.shape)}")
    faces = torch.as_tensor(faces, device=vertices.device, dtype=torch.long)
    fn = face_normals(vertices, faces, normalize=False)  # length = 2 × area: area weighting for free
    n = torch.zeros_like(vertices)
    for i in range(3):
        n = n.index_add(1, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1)


def mesh_edges(faces) -> np.ndarray:
    """Unique undirected edges (E, 2), sorted with i < j, of a triangle array (F, 3): the
    cached :func:`cape_lite.mesh.topology.topology`'s edges (read-only)."""
    return topology(faces).edges.copy()


def barycentric_closest_points(vertices, faces, points):
    """For each point (M, 3), the triangle of its closest point on the mesh (vertices (N, 3),
    faces (F, 3)) and the barycentric weights there: (vertex indices (M, 3), weights (M, 3)),
    weights ≥ 0 summing to 1. Apply to any per-vertex array X as ``(X[idx] * w[..., None]).sum(1)``.
    A (near-)degenerate triangle, which has no barycentric frame, gives all weight to its corner
    nearest the point. Moves per-vertex data between meshes (levels of detail, CoMA's U)."""
    import trimesh
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    pts = np.asarray(points, dtype=np.float64)
    closest, _, tri = trimesh.proximity.closest_point(mesh, pts)
    idx = mesh.faces[tri]
    corners = mesh.vertices[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = trimesh.triangles.points_to_barycentric(corners, closest)
    w = np.clip(np.nan_to_num(w, nan=-1.0, posinf=-1.0, neginf=-1.0), 0, None)
    bad = w.sum(1) < 1e-9
    if bad.any():
        near = np.linalg.norm(corners[bad] - closest[bad, None], axis=2).argmin(1)
        w[bad] = np.eye(3)[near]
    return idx, w / w.sum(1, keepdims=True)
