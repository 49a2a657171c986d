"""How far two results that are equal in exact arithmetic may differ in float32, and why.

Nothing in torch promises that two rows of a batch, or the same row in two batches, are computed
by the same sequence of float operations: BLAS kernels block a matrix product by row count,
thread count and CPU model (AVX2 and AVX-512 paths sum in different orders), so identical input
rows can leave a ``nn.Linear`` differing in their last bits. Measured on a 2-core AMD EPYC: the
pose network's first layer gives two identical rows that differ by 2.4e-7, which the decoder
carries to ~2e-8 m in the displacements (~1e-6 of their largest value).

The bound used here is relative to the size of the compared field: ``ROW_RTOL`` = 1e-4, i.e.
float32's unit roundoff (2**-24 ≈ 6e-8) times a budget of ~1700 for the roundoff a dozen layers of
sums up to a few hundred terms long can accumulate (Higham's γ_n ≈ n·u per dot product). That is
100× what was measured and, for a 2 cm field, 2 µm: far below every effect the tests look for
(≥ 0.1 mm). A bitwise check stays only where the code path guarantees it (the same call on the
same tensors in one process, a resume on the same machine).
"""
import torch

ROW_RTOL = 1e-4


def row_tolerance(*fields) -> float:
    """The largest difference float32 rounding may leave between fields equal in exact
    arithmetic: ``ROW_RTOL`` × the largest magnitude among them (plus a floor for all-zero fields)."""
    scale = max(float(torch.as_tensor(f).abs().max()) for f in fields)
    return ROW_RTOL * scale + 1e-12


def assert_equal_up_to_rounding(a, b, what="the two results"):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    assert a.shape == b.shape, f"{what}: shapes {tuple(a.shape)} and {tuple(b.shape)}"
    tol = row_tolerance(a, b)
    err = float((a - b).abs().max())
    assert err <= tol, f"{what} differ by {err:.3g}, more than float32 rounding allows ({tol:.3g})"
