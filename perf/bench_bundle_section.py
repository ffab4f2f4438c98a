"""Bundle adjustment: time per iteration of ours (each backend's kernel under the same sparse Schur LM) against
``scipy.optimize.least_squares`` (method "trf", finite differences over the given ``jac_sparsity``, the same
per-observation robust loss and ``f_scale``) on one synthetic ring problem, plus the time to the optimum.

``bench_bundle(device, ...)`` returns the rows (``harness.Timing``) for ``perf/bench_sfm.py``; run alone:
``python perf/bench_bundle_section.py [--device cpu|cuda] [--quick]`` writes ``perf/results/bundle-*.json``.
``ring_problem`` and ``scipy_bundle_adjust`` are shared with ``tests/test_bundle.py``.
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
from ibmgpu.kernels.numpy.bundle import rotation_matrices  # noqa: E402

from ibmgpu.camera import look_at  # noqa: E402
from ibmgpu.structure_from_motion.bundle import (  # noqa: E402
    INTRINSIC_NAMES,
    BundleProblem,
    Fixed,
    bundle_adjust,
)

LSMR_TOLERANCE = 1e-12  # scipy's inner lsmr solves to this (its default 1e-6 leaves the outer loop crawling)
TRUE_INTRINSICS = np.array([[700.0, 320.0, 240.0, -0.08, 0.02]])  # f, cx, cy, k1, k2 of a 640 x 480 camera


@dataclass
class RingProblem:
    """A synthetic problem: the truth, the perturbed start and which observations are outliers."""

    truth: BundleProblem
    start: BundleProblem
    outliers: np.ndarray  # (O,) bool


def project(poses, intrinsics, points, pose_index, intrinsic_index, point_index) -> np.ndarray:
    """(O, 2) pixels of the observations (the model of ``kernels/numpy/bundle.py``, as a user writes it)."""
    R = rotation_matrices(poses[:, :3])
    X_c = np.einsum("oij,oj->oi", R[pose_index], points[point_index]) + poses[pose_index, 3:]
    f, cx, cy, k1, k2 = intrinsics[intrinsic_index].T
    xy = X_c[:, :2] / X_c[:, 2:]
    r2 = np.sum(xy * xy, axis=1)
    d = 1.0 + k1 * r2 + k2 * r2 * r2
    return (f * d)[:, None] * xy + np.stack([cx, cy], axis=1)


def ring_problem(
    rng: np.random.Generator,
    *,
    n_cameras: int = 10,
    n_points: int = 300,
    noise: float = 0.5,
    outliers: float = 0.1,
    rotation_noise: float = 0.01,
    translation_noise: float = 0.05,
    point_noise: float = 0.05,
    perturb_first: int = 1,
) -> RingProblem:
    """Cameras on a ring of radius 5 around ~``n_points`` random points in [-1, 1]^3, every camera seeing every
    point, shared intrinsics :data:`TRUE_INTRINSICS`; pixels with Gaussian ``noise`` (px per coordinate) and a
    fraction ``outliers`` replaced by uniform pixels of the 640 x 480 image. The start perturbs poses from index
    ``perturb_first`` on (radians, world units), all points, f by +3 % and k1, k2 to 0."""
    poses = []
    for k in range(n_cameras):
        angle = 2 * np.pi * k / n_cameras
        R, t = look_at([5 * np.cos(angle), 5 * np.sin(angle), 1.5 + 0.5 * np.sin(3 * angle)], [0.0, 0.0, 0.0])
        poses.append(np.concatenate([Rotation.from_matrix(R).as_rotvec(), t]))
    poses = np.array(poses)
    points = rng.uniform(-1, 1, size=(n_points, 3))
    pose_index = np.repeat(np.arange(n_cameras), n_points).astype(np.int32)
    point_index = np.tile(np.arange(n_points), n_cameras).astype(np.int32)
    intrinsic_index = np.zeros(len(pose_index), np.int32)
    exact = project(poses, TRUE_INTRINSICS, points, pose_index, intrinsic_index, point_index)
    pixels = exact + rng.normal(scale=noise, size=exact.shape)
    bad = rng.random(len(pixels)) < outliers
    pixels[bad] = rng.uniform([0, 0], [640, 480], size=(bad.sum(), 2))
    truth = BundleProblem(poses, TRUE_INTRINSICS, points, pose_index, intrinsic_index, point_index, pixels)
    start_poses = poses.copy()
    moved = slice(perturb_first, None)
    rotations = Rotation.from_rotvec(rng.normal(scale=rotation_noise, size=(n_cameras, 3))[moved])
    start_poses[moved, :3] = (rotations * Rotation.from_rotvec(poses[moved, :3])).as_rotvec()
    start_poses[moved, 3:] += rng.normal(scale=translation_noise, size=(n_cameras, 3))[moved]
    start_intrinsics = TRUE_INTRINSICS * [1.03, 1, 1, 0, 0]
    start_points = points + rng.normal(scale=point_noise, size=points.shape)
    start = BundleProblem(start_poses, start_intrinsics, start_points, pose_index, intrinsic_index, point_index, pixels)
    return RingProblem(truth, start, bad)


def _scipy_loss(name: str):
    """scipy's callable loss for ``rho`` applied to each observation's squared norm: scipy hands over z = (f / s)^2
    per residual (u and v of observation o at 2 o, 2 o + 1); each gets half of rho(z_u + z_v), and the full rho'
    and rho'' (scipy's Hessian drops the cross terms of u and v; the gradient, hence the optimum, is exact)."""

    def rho(z):
        total = np.repeat(z[0::2] + z[1::2], 2)
        if name == "cauchy":
            return np.stack([0.5 * np.log1p(total), 1 / (1 + total), -1 / (1 + total) ** 2])
        root = np.sqrt(np.maximum(total, 1e-300))
        inside = total <= 1
        return np.stack(
            [
                0.5 * np.where(inside, total, 2 * root - 1),
                np.where(inside, 1.0, 1 / root),
                np.where(inside, 0.0, -0.5 / root**3),
            ]
        )

    return "linear" if name == "squared" else rho


def scipy_bundle_adjust(problem: BundleProblem, fix: Fixed, loss: str, loss_scale: float, *, tolerance=1e-12):
    """The same problem by ``scipy.optimize.least_squares`` ("trf", lsmr, ``jac_sparsity``), rotations by global
    axis-angle. ``fix`` may not name a scale anchor (scipy has no such constraint; leave the scale free or fix two
    poses). Returns (poses, intrinsics, points, scipy's result, seconds)."""
    free_poses = np.setdiff1d(np.arange(len(problem.poses)), fix.poses)
    free_intrinsics = np.ones(problem.intrinsics.shape, bool)
    free_intrinsics[:, [INTRINSIC_NAMES.index(name) for name in fix.intrinsics]] = False
    free_intrinsics[list(fix.intrinsic_rows)] = False
    free_points = np.setdiff1d(np.arange(len(problem.points)), fix.points)
    n_pose, n_intrinsic = 6 * len(free_poses), int(free_intrinsics.sum())

    def unpack(x):
        poses, intrinsics, points = problem.poses.copy(), problem.intrinsics.copy(), problem.points.copy()
        poses[free_poses] = x[:n_pose].reshape(-1, 6)
        intrinsics[free_intrinsics] = x[n_pose : n_pose + n_intrinsic]
        points[free_points] = x[n_pose + n_intrinsic :].reshape(-1, 3)
        return poses, intrinsics, points

    def residuals(x):
        poses, intrinsics, points = unpack(x)
        pixels = project(poses, intrinsics, points, problem.pose_index, problem.intrinsic_index, problem.point_index)
        return (pixels - problem.pixels).ravel()

    # the sparsity: observation o's two rows see its pose's 6, its intrinsics row's free and its point's 3 columns
    pose_column = np.full(len(problem.poses), -1)
    pose_column[free_poses] = 6 * np.arange(len(free_poses))
    intrinsic_column = np.full(problem.intrinsics.shape, -1)
    intrinsic_column[free_intrinsics] = n_pose + np.arange(n_intrinsic)
    point_column = np.full(len(problem.points), -1)
    point_column[free_points] = n_pose + n_intrinsic + 3 * np.arange(len(free_points))
    columns = np.concatenate(
        [
            np.where(
                pose_column[problem.pose_index, None] >= 0, pose_column[problem.pose_index, None] + np.arange(6), -1
            ),
            intrinsic_column[problem.intrinsic_index],
            np.where(
                point_column[problem.point_index, None] >= 0, point_column[problem.point_index, None] + np.arange(3), -1
            ),
        ],
        axis=1,
    )
    rows = np.repeat(2 * np.arange(len(columns))[:, None], columns.shape[1], axis=1)
    rows, columns = np.concatenate([rows, rows + 1]), np.concatenate([columns, columns])
    keep = columns >= 0
    n = n_pose + n_intrinsic + 3 * len(free_points)
    sparsity = scipy.sparse.coo_matrix(
        (np.ones(keep.sum()), (rows[keep], columns[keep])), shape=(2 * problem.n_observations, n)
    ).tocsr()
    x0 = np.concatenate(
        [problem.poses[free_poses].ravel(), problem.intrinsics[free_intrinsics], problem.points[free_points].ravel()]
    )
    start = time.perf_counter()
    result = scipy.optimize.least_squares(
        residuals,
        x0,
        jac_sparsity=sparsity,
        method="trf",
        tr_solver="lsmr",
        loss=_scipy_loss(loss),
        f_scale=loss_scale,
        x_scale="jac",
        ftol=tolerance,
        xtol=tolerance,
        gtol=tolerance,
        tr_options={"atol": LSMR_TOLERANCE, "btol": LSMR_TOLERANCE},
    )
    seconds = time.perf_counter() - start
    return (*unpack(result.x), result, seconds)


def _row(case: str, implementation: str, device: str, work: int, first: float, per_iteration, extra: dict):
    """One row: ``median_s`` is the median time per iteration of the runs."""
    return harness.Timing(
        "bundle",
        case,
        implementation,
        device,
        work,
        "observation",
        first_call_s=first,
        median_s=statistics.median(per_iteration),
        min_s=min(per_iteration),
        max_s=max(per_iteration),
        repeats=len(per_iteration),
        extra=extra,
    )


def bench_bundle(
    device: str,
    *,
    sizes: tuple[tuple[int, int], ...] = ((10, 300), (30, 2000)),
    loss: str = "huber",
    repeats: int = 3,
    with_scipy: bool = True,
) -> list[harness.Timing]:
    """Rows for each (cameras, points) of ``sizes``: ours per backend (NumPy on the CPU too) and scipy's (CPU).

    ``median_s`` is the time per iteration (a residual + Jacobian evaluation and its solves; scipy: total time per
    Jacobian evaluation ``njev``), ``first_call_s`` the whole first run (kernel compile included); ``extra`` holds
    the iterations, the median total time to the optimum and the final cost. Work: observations per iteration.
    Both start from the same perturbed poses and points with the first pose fixed; ours holds the scale by its
    default anchor, scipy leaves it free (it cannot anchor it): the optimum's cost is the same (the scale is a
    symmetry), and ``tests/test_bundle.py`` checks the optima agree.
    """
    names = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    fix = Fixed()
    scipy_fix = Fixed(poses=(0,), scale_anchor=None)
    timings = []
    for n_cameras, n_points in sizes:
        ring = ring_problem(np.random.default_rng(0), n_cameras=n_cameras, n_points=n_points)
        n_obs = ring.start.n_observations
        case = f"BA {n_cameras} cameras x {n_points} points ({n_obs} obs), {loss}"
        for name in names:
            start = time.perf_counter()
            bundle_adjust(ring.start, loss=loss, fix=fix, backend=name, device=device)
            first = time.perf_counter() - start
            per_iteration, totals = [], []
            for _ in range(repeats):
                start = time.perf_counter()
                result = bundle_adjust(ring.start, loss=loss, fix=fix, backend=name, device=device)
                totals.append(time.perf_counter() - start)
                per_iteration.append(result.time_per_iteration_s)
            extra = {
                "iterations": result.iterations,
                "total_median_s": statistics.median(totals),
                "final_cost": result.final_cost,
            }
            timings.append(_row(case, f"ibmgpu-{name}", device, n_obs, first, per_iteration, extra))
            print(
                f"{case:52s} ibmgpu-{name:8s} {timings[-1].median_s * 1e3:8.2f} ms/iteration x {result.iterations}"
                f" = {extra['total_median_s']:.3f} s, cost {result.final_cost:.6f}",
                flush=True,
            )
        if with_scipy and device == "cpu":
            runs = [scipy_bundle_adjust(ring.start, scipy_fix, loss, 2.0) for _ in range(max(1, repeats - 1))]
            seconds = [run[4] for run in runs]
            result = runs[-1][3]
            extra = {
                "iterations": int(result.njev),
                "nfev": int(result.nfev),
                "total_median_s": statistics.median(seconds),
                "final_cost": float(result.cost),
            }
            timings.append(
                _row(case, "scipy-trf", device, n_obs, seconds[0], [s / result.njev for s in seconds], extra)
            )
            print(
                f"{case:52s} scipy-trf       {timings[-1].median_s * 1e3:8.2f} ms/iteration x {result.njev}"
                f" = {extra['total_median_s']:.3f} s, cost {result.cost:.6f}",
                flush=True,
            )
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    sizes = ((10, 300),) if args.quick else ((10, 300), (30, 2000))
    timings = bench_bundle(args.device, sizes=sizes, repeats=2 if args.quick else 3)
    harness.write_results("bundle", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
