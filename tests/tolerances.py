"""The one table of comparison tolerances (fix the test data before loosening one).

Keyed by quantity and the float type it is computed in. Two kinds of comparison draw on it: a backend's kernel
against the float64 NumPy reference (float32 kernels against float64), and our float64 routines against the
OpenCV routine that solves the same problem on the same input (the peer). Every entry says what it is based on.
Bounds against analytic truth that come from the test's own data (its noise, a file's printed digits) stay in
the test beside that data.
"""

TOLERANCES: dict[tuple[str, str], dict[str, float]] = {
    # --- backends against the NumPy reference ---------------------------------------------------------------
    # pixels of well-conditioned cameras (|u|, |v| < ~2000 px, P normalised): float32 relative 6e-8 of the
    # homogeneous sums, amplified by 1/z; seen 2.2e-4 px on dinoSparseRing. float64: ours against
    # cv2.projectPoints / cv2.undistortPoints run to convergence, seen 1.1e-13 px
    ("pixels", "float32"): {"atol": 2e-3, "rtol": 0.0},
    ("pixels", "float64"): {"atol": 1e-9, "rtol": 0.0},
    # float32 depth and sub-plane depth: a few ulps of 1/z (6e-8 each)
    ("depth", "float32"): {"atol": 0.0, "rtol": 1e-5},
    ("depth", "float64"): {"atol": 0.0, "rtol": 1e-12},
    # camera round trips through text files (repr floats: exact; quaternions: a few ulps)
    ("projection_matrix", "float64"): {"atol": 1e-9, "rtol": 0.0},
    # plane-sweep costs from float32 window sums: sum y^2 ~ 1.6e6 for a 5x5 window, so low-contrast windows lose
    # ~1e-2 of 1 - NCC to cancellation, and SSSD (up to ~1.3e4) keeps ~2e-6 relative; seen 2.9e-2 absolute at
    # SSSD 1.2e4 and 2.2e-4 on SNCC (CPU)
    ("sweep_cost", "float32"): {"atol": 1e-2, "rtol": 1e-3},
    # the sweep's confidence 1 - c1 / c2 of float32 costs in [0, 1]: a few ulps
    ("confidence", "float32"): {"atol": 1e-6, "rtol": 0.0},
    # semi-global aggregation in float32: a sum of 8 path costs < 8, each rounded once per step (ulp(8) 9.5e-7)
    ("aggregated_cost", "float32"): {"atol": 1e-5, "rtol": 0.0},
    # voxel colouring's per-layer colour mean and spread (0..255) from float32 sums of per-view means: 1e-2
    # levels, far below one colour level
    ("colour", "float32"): {"atol": 1e-2, "rtol": 0.0},
    # space carving's NCC in [-1, 1] from float32 sums over a view's footprint
    ("ncc", "float32"): {"atol": 1e-4, "rtol": 0.0},
    # graph cut's photo-consistency score (mean NCC over view pairs, [-1, 1]) from float32 bilinear patches
    ("photo_score", "float32"): {"atol": 2e-3, "rtol": 0.0},
    # graph cut's n-link weights factor * (rho_p + rho_q) / 2 and the inside distance (square root of float32
    # squared-distance passes, against scipy's float64 transform): a few float32 roundings per value
    ("edge_weights", "float32"): {"atol": 0.0, "rtol": 1e-6},
    ("distance", "float32"): {"atol": 0.0, "rtol": 1e-6},
    # float64 kernels (geometry): the same arithmetic in another order; Sampson costs up to ~1e6 px^2 for random
    # models, triangulated points ~1 world unit after 10 Gauss-Newton steps
    ("sampson_cost", "float64"): {"atol": 0.0, "rtol": 1e-9},
    ("points", "float64"): {"atol": 1e-9, "rtol": 0.0},
    # bundle adjustment's residuals (pixels) and Jacobians (pixels per radian / world unit / intrinsic unit, up to
    # ~1e3) in float64, the same formulas in another order: seen 2.3e-13 absolute, 1.3e-13 relative
    ("reprojection_jacobian", "float64"): {"atol": 1e-9, "rtol": 1e-10},
    # descriptor matching's squared distances sum (q_k - t_k)^2 in float32: at most (D + 2) roundings of 6e-8
    # relative each, 7.8e-6 for D = 128 (typically sqrt(D) of them); the float64 reference is ~1e-14 relative
    ("squared_distance", "float32"): {"atol": 0.0, "rtol": 1e-5},
    # --- our float64 routines against OpenCV on the same input ----------------------------------------------
    # rotation matrices from rotation vectors (cv2.Rodrigues): seen 4.4e-16
    ("rotation", "float64"): {"atol": 1e-12, "rtol": 0.0},
    # rotation vector round trip: the log map loses digits near an angle of pi; seen 1.8e-10
    ("rotation_vector", "float64"): {"atol": 1e-9, "rtol": 0.0},
    # cv2.calibrateCamera / cv2.stereoCalibrate and ours minimise the same reprojection error over the same model
    # from the same corners, each to its own convergence test: seen RMS 4e-15 px, fx fy cx cy 6.5e-10 relative,
    # distortion 2.2e-8, stereo T 2.1e-6 squares (of |T| 3.35), relative R 1.6e-7 rad
    ("reprojection_rms", "float64"): {"atol": 1e-6, "rtol": 0.0},
    ("intrinsics", "float64"): {"atol": 0.0, "rtol": 1e-7},
    ("distortion", "float64"): {"atol": 1e-6, "rtol": 0.0},
    ("stereo_translation", "float64"): {"atol": 1e-4, "rtol": 0.0},
    ("stereo_rotation", "float64"): {"atol": 1e-5, "rtol": 0.0},
}


def tolerance(quantity: str, dtype) -> dict[str, float]:
    """``assert_allclose`` keyword arguments for ``quantity`` computed in ``dtype``."""
    return TOLERANCES[(quantity, str(getattr(dtype, "name", dtype)))]
