"""Linear blend skinning, the math under :class:`cape_lite.body.smpl.BodyModel` (taught in
``notebooks/01_smpl_from_scratch.ipynb``): pose features, the kinematic chain, blending the
joints' transforms per vertex, skinning and its inverse.

Two layouts of the same operations: per vertex (``(B, N, 3)`` points, ``(B, N, 3, 4)``
transforms: :func:`blend_transforms`, :func:`skin`, :func:`unskin`, :func:`lbs`) for callers
that hold meshes, and "planar" (x, y, z — and the 12 numbers of each transform — as separate
contiguous rows of N: :func:`blend_transforms_planar`, :func:`skin_planar`), which the body's
forward computes in because skinning is then nine fused multiply-adds over (B, N) rows instead
of B·N tiny 3 × 3 products.
"""
from __future__ import annotations

import torch

__all__ = ["pose_features", "rigid_transforms", "blend_transforms", "skin", "unskin", "lbs",
           "blend_transforms_planar", "skin_planar"]


def pose_features(rotmats: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-blend-shape features: (R_j − I) of joints 1…23, flattened → (B, 207).

    The root is left out: turning the whole body must not change its shape."""
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    return (rotmats[:, 1:] - eye).reshape(rotmats.shape[0], -1)


def rigid_transforms(rotmats: torch.Tensor, joints: torch.Tensor, parents) -> tuple[torch.Tensor, torch.Tensor]:
    """The kinematic chain. rotmats (B, J, 3, 3) local rotations, joints (B, J, 3) rest joint
    positions → (posed joints (B, J, 3), skinning transforms (B, J, 3, 4)).

    Joint j's world transform is G_j = G_parent · [R_j | J_j − J_parent]; the skinning transform
    is G_j with the rest joint position taken out, so that it maps rest-pose points to posed
    points: A_j(x) = R^world_j (x − J_j) + t_j, with t_j = G_j(0) the posed joint. Joints are visited in order (parents
    precede children); at 24 joints a plain chain of 4 × 4 products beats batching the tree
    level by level, whose gathers and scatters cost more than they save on the CPU.
    """
    B, J = joints.shape[:2]
    par = [max(p, 0) for p in parents]
    rel = torch.cat([joints[:, :1], joints[:, 1:] - joints[:, par[1:]]], dim=1)
    local = torch.cat([rotmats, rel[..., None]], dim=-1)  # (B, J, 3, 4) = [R_j | J_j − J_parent]
    bottom = local.new_zeros(B, J, 1, 4)
    bottom[..., 3] = 1
    local = torch.cat([local, bottom], dim=-2).unbind(1)  # J × (B, 4, 4)
    G = [local[0]]
    for j in range(1, J):
        G.append(G[parents[j]] @ local[j])
    G = torch.stack(G, dim=1)[..., :3, :]
    world_R, world_t = G[..., :3], G[..., 3]
    t = world_t - (world_R @ joints[..., None])[..., 0]
    return world_t, torch.cat([world_R, t[..., None]], dim=-1)


def blend_transforms(weights: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning's per-vertex transforms: weights (N, J), joint_transforms
    (B, J, 3, 4) → (B, N, 3, 4), T_i = Σ_j w_ij A_j (one matrix product over the 12 numbers).

    The product is taken column-major (the 12 numbers ordered as the 4 columns of A_j), so the
    result is a transposed view of a (B, N, 4, 3) tensor whose columns ``[..., k]`` are
    contiguous (B, N, 3) blocks: :func:`skin` then needs only three fused multiply-adds."""
    B, J = joint_transforms.shape[:2]
    cols = joint_transforms.transpose(-1, -2).reshape(B, J, 12)      # (B, J, 4·3): column-major A_j
    return (weights @ cols).view(B, weights.shape[0], 4, 3).transpose(-1, -2)


def skin(points: torch.Tensor, vertex_transforms: torch.Tensor) -> torch.Tensor:
    """Apply per-vertex blended transforms (B, N, 3, 4) to canonical points (B, N, 3):
    T[:, :, :, 3] + Σ_l T[:, :, :, l] · x_l — three fused multiply-adds on (B, N, 3) blocks
    instead of B·N tiny 3 × 3 matrix products (several times faster on a CPU)."""
    T = vertex_transforms
    v = torch.addcmul(T[..., 3], T[..., 0], points[..., 0:1])
    v = torch.addcmul(v, T[..., 1], points[..., 1:2])
    return torch.addcmul(v, T[..., 2], points[..., 2:3])


def unskin(points: torch.Tensor, vertex_transforms: torch.Tensor) -> torch.Tensor:
    """The exact inverse of :func:`skin`: posed points (B, N, 3) back to the canonical pose."""
    return torch.linalg.solve(vertex_transforms[..., :3], (points - vertex_transforms[..., 3])[..., None])[..., 0]


def lbs(points: torch.Tensor, weights: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning in one call: :func:`skin` of :func:`blend_transforms`. points
    (B, N, 3) canonical, weights (N, J), joint_transforms (B, J, 3, 4) → (B, N, 3) posed."""
    return skin(points, blend_transforms(weights, joint_transforms))


def blend_transforms_planar(weights_t: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """:func:`blend_transforms` in the planar layout: transposed weights (J, N), joint
    transforms (B, J, 3, 4) → (B, 3, 4, N), T_i = Σ_j w_ij A_j as one (B·12, J) · (J, N) product."""
    B = joint_transforms.shape[0]
    return (joint_transforms.reshape(B, -1, 12).transpose(1, 2) @ weights_t).view(B, 3, 4, weights_t.shape[1])


def skin_planar(points: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """:func:`skin` in the planar layout: canonical points (B, 3, N), transforms (B, 3, 4, N)
    → posed points (B, 3, N)."""
    v = torch.addcmul(transforms[:, :, 3], transforms[:, :, 0], points[:, 0:1])
    v = torch.addcmul(v, transforms[:, :, 1], points[:, 1:2])
    return torch.addcmul(v, transforms[:, :, 2], points[:, 2:3])
