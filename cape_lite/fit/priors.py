"""SMPLify's priors and robust data term (chapter 08): a Gaussian-mixture pose prior fitted with
scikit-learn on the course's motion library, the angle prior on elbows and knees, the shape
prior, and Geman–McClure."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.mixture import GaussianMixture

from .._io import atomic_savez
from ..body.poses import MOTIONS, motion_sequence
from ..config import data_path

__all__ = ["PosePrior", "prior_poses", "fit_pose_prior", "load_pose_prior", "POSE_PRIOR_PATH", "gmof", "ANGLE_PRIOR",
           "angle_prior", "smplify_prior"]

POSE_PRIOR_PATH = data_path("fit", "pose_prior_gmm.npz")


@dataclass
class PosePrior:
    """A Gaussian mixture over the 69 body-pose numbers (joints 1–23, axis-angle), used as
    SMPLify's ``MaxMixturePrior``: −log of the best single weighted component (a bound on the
    mixture's −log density that is smooth and cheap)."""

    means: torch.Tensor        # (K, 69)
    precisions: torch.Tensor   # (K, 69, 69)
    log_weights: torch.Tensor  # (K,) log w_k + ½ log det Λ_k (constant per component)

    def __call__(self, body_pose: torch.Tensor) -> torch.Tensor:
        """body_pose (B, 69) → (B,) prior cost (0.5 · Mahalanobis − log-weight of the best component)."""
        d = body_pose[:, None] - self.means.to(body_pose)                     # (B, K, 69)
        m = torch.einsum("bki,kij,bkj->bk", d, self.precisions.to(body_pose), d)
        return (0.5 * m - self.log_weights.to(body_pose)).min(1).values

    def save(self, path) -> Path:
        return atomic_savez(path, means=self.means.numpy(), precisions=self.precisions.numpy(),
                            log_weights=self.log_weights.numpy())


def prior_poses(heldout=("punch", "lunge"), frames: int = 40) -> np.ndarray:
    """The poses a pose prior is fitted on: every motion of ``poses.MOTIONS`` but ``heldout``
    (Table 3's unseen-pose motions), at three amplitudes, both sides → (M, 72)."""
    out = []
    for name, m in MOTIONS.items():
        if name in heldout:
            continue
        for amp in (0.4, 0.7, 1.0):
            for side in (("left", "right", "both") if m.sided else ("both",)):
                out.append(motion_sequence(name, frames, amplitude=amp, side=side))
    return np.concatenate(out)


def fit_pose_prior(n_components: int = 8, seed: int = 0, heldout=("punch", "lunge")) -> PosePrior:
    """Fit the Gaussian-mixture pose prior with scikit-learn on :func:`prior_poses` (full
    covariances, regularised by 1e-3 rad² on the diagonal: the motion library leaves many
    joints still)."""
    x = prior_poses(heldout)[:, 3:]
    g = GaussianMixture(n_components, covariance_type="full", reg_covar=1e-3, random_state=seed, max_iter=200).fit(x)
    prec = np.linalg.inv(g.covariances_)
    logdet = np.linalg.slogdet(prec)[1]
    return PosePrior(torch.as_tensor(g.means_, dtype=torch.float32), torch.as_tensor(prec, dtype=torch.float32),
                     torch.as_tensor(np.log(g.weights_) + 0.5 * logdet - 0.5 * 69 * math.log(2 * math.pi), dtype=torch.float32))


def load_pose_prior(path=None) -> PosePrior:
    """The shipped pose prior (``data_samples/fit/pose_prior_gmm.npz``, made by
    :func:`fit_pose_prior` with its defaults)."""
    p = Path(path) if path is not None else POSE_PRIOR_PATH
    if not p.exists():
        raise FileNotFoundError(f"no pose prior at {p}: make one with cape_lite.fit.smplify.fit_pose_prior().save(path)")
    with np.load(p, allow_pickle=False) as d:
        return PosePrior(*(torch.as_tensor(d[k], dtype=torch.float32) for k in ("means", "precisions", "log_weights")))


def gmof(r2: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman–McClure of squared residuals: σ² r² / (σ² + r²) — quadratic near 0, bounded by σ²."""
    return sigma ** 2 * r2 / (sigma ** 2 + r2)


#: SMPLify's angle prior: the joint-angle components that bend elbows and knees the wrong way,
#: (joint, axis, sign): penalised as exp(sign · θ)². Signs follow the joint limits of ``poses``
#: (left elbow bends with −y, right with +y, knees with +x).
ANGLE_PRIOR = ((18, 1, 1.0), (19, 1, -1.0), (4, 0, -1.0), (5, 0, -1.0))


def angle_prior(pose: torch.Tensor) -> torch.Tensor:
    """pose (B, 72) → (B,) Σ exp(sign · θ)² over elbows and knees (SMPLify's bending prior)."""
    p = pose.reshape(-1, 24, 3)
    return sum(torch.exp(s * p[:, j, a]) ** 2 for j, a, s in ANGLE_PRIOR)


def smplify_prior(prior: PosePrior, pose: torch.Tensor, betas: torch.Tensor, pose_weight: float, shape_weight: float,
                  angle_weight: float) -> torch.Tensor:
    """SMPLify's prior term per image (B,): w_p² (pose prior + angle_weight · angle prior) +
    w_s² ‖β‖², for pose (B, 72) and betas (B, S)."""
    return (pose_weight ** 2 * (prior(pose[:, 3:]) + angle_weight * angle_prior(pose))
            + shape_weight ** 2 * (betas ** 2).sum(1))
