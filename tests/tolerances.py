"""The one table of parity tolerances (fix the test data before loosening one).

Keyed by quantity and the kernel's float type. float32 kernels are compared against the float64 NumPy reference.
"""

TOLERANCES: dict[tuple[str, str], dict[str, float]] = {
    # pixels of well-conditioned cameras (|u|, |v| < ~2000 px, P normalised): float32 relative 6e-8 of the
    # homogeneous sums, amplified by 1/z; seen 2.2e-4 px on dinoSparseRing
    ("pixels", "float32"): {"atol": 2e-3, "rtol": 0.0},
    ("pixels", "float64"): {"atol": 1e-9, "rtol": 0.0},
    ("depth", "float32"): {"atol": 0.0, "rtol": 1e-5},
    ("depth", "float64"): {"atol": 0.0, "rtol": 1e-12},
    # camera round trips through text files (repr floats: exact; quaternions: a few ulps)
    ("projection_matrix", "float64"): {"atol": 1e-9, "rtol": 0.0},
}


def tolerance(quantity: str, dtype) -> dict[str, float]:
    """``assert_allclose`` keyword arguments for ``quantity`` computed in ``dtype``."""
    return TOLERANCES[(quantity, str(getattr(dtype, "name", dtype)))]
