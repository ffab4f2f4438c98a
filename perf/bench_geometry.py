"""Two-view geometry kernels: RANSAC hypothesis scoring (hypothesis x correspondence tests per second) and batched
triangulation (points per second) on every backend, against the NumPy reference and OpenCV's
``cv2.triangulatePoints`` (two views) and PyTorch (``perf/torch_peers.py``, float64) as the peers.
Usage: ``python perf/bench_geometry.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
import torch_peers  # noqa: E402

from ibmgpu import backends  # noqa: E402
from ibmgpu.camera import look_at  # noqa: E402

K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


def scene(n_points: int, rng):
    poses = [look_at([0.0, -5.0, 0.5], [0.0, 0.0, 0.0]), look_at([1.5, -4.6, 0.9], [0.1, 0.0, 0.0])]
    P = np.stack([K @ np.hstack([R, t[:, None]]) for R, t in poses])
    X = rng.uniform(-1, 1, size=(n_points, 3))
    h = np.einsum("vij,nj->nvi", P, np.hstack([X, np.ones((n_points, 1))]))
    pixels = h[..., :2] / h[..., 2:] + rng.normal(scale=0.5, size=(n_points, 2, 2))
    return P, pixels


# Work models for perf/floors.py (flops, bytes per unit; the algorithm's, not our implementation's):
# a Sampson test = F x1 and F^T x2 (2 x 9 FMA), x2^T F x1 (3 FMA), the squares and sums of the denominator (7),
# a division, the inlier compare and the MSAC add (~3); the matches stay in cache across hypotheses.
SCORING_MODEL = {"flops_per_unit": 55.0, "bytes_per_unit": 0.0}
# a linear 2-view point = 4 rows of 4 (4 FMA each), their norms (4 FMA, a root, 4 divisions each), the 3 x 3
# normal matrix and right side (9 x 4 FMA), a 3 x 3 solve (~50); reading 2 x 2 float64 pixels, writing 3
LINEAR_MODEL = {"flops_per_unit": 210.0, "bytes_per_unit": 56.0}
# nonlinear: the linear point, then 10 Gauss-Newton steps of 2 projections with their 2 x 3 Jacobians (~60 each),
# a 3 x 3 normal matrix (2 x 2 x 9 FMA) and a solve (~50)
NONLINEAR_MODEL = {"flops_per_unit": 210.0 + 10 * (2 * 60 + 72 + 50), "bytes_per_unit": 56.0}


def opencv_triangulation(P, pixels):
    import cv2

    X = cv2.triangulatePoints(P[0], P[1], pixels[:, 0].T, pixels[:, 1].T)
    return (X[:3] / X[3]).T


def run(device: str, n_hypotheses: int, n_matches: int, n_points: int, repeats: int) -> list[harness.Timing]:
    rng = np.random.default_rng(0)
    P, pixels = scene(max(n_matches, n_points), rng)
    models = rng.normal(size=(n_hypotheses, 3, 3))
    x1, x2 = pixels[:n_matches, 0], pixels[:n_matches, 1]
    names = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    with_torch = harness.torch_peer_runs(device)
    timings = []
    case = f"score {n_hypotheses} F hypotheses x {n_matches} matches"
    calls = {}
    for name in names:
        score = backends.resolve("score_hypotheses", name, device)
        calls[f"ibmgpu-{name}"] = (partial(score, models, x1, x2, 0, 1.0), name)
    if with_torch:
        calls["pytorch"] = (partial(torch_peers.score_hypotheses, models, x1, x2, 1.0, device), "torch")
    for name, (call, backend) in calls.items():
        stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, backend, device))
        timings.append(
            harness.Timing(
                "geometry", case, name, device, n_hypotheses * n_matches, "test", **stats, extra=SCORING_MODEL
            )
        )
        print(f"{case:48s} {name:14s} {stats['median_s']:.4f} s", flush=True)
    points = pixels[:n_points]
    visible = np.ones((n_points, 2), np.uint8)
    for method, label, model in ((0, "linear", LINEAR_MODEL), (2, "nonlinear", NONLINEAR_MODEL)):
        case = f"triangulate {n_points} points, 2 views, {label}"
        for name in names:
            call = partial(backends.resolve("triangulate", name, device), P, points, visible, method, 10)
            stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, name, device))
            timings.append(
                harness.Timing("geometry", case, f"ibmgpu-{name}", device, n_points, "point", **stats, extra=model)
            )
            print(f"{case:48s} {name:8s} {stats['median_s']:.4f} s", flush=True)
        if device == "cpu" and method == 0:
            stats = harness.time_call(partial(opencv_triangulation, P, points), repeats=repeats)
            timings.append(harness.Timing("geometry", case, "opencv", device, n_points, "point", **stats, extra=model))
        if with_torch and method == 0:
            call = partial(torch_peers.triangulate_linear, P, points, device)
            stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, "torch", device))
            timings.append(harness.Timing("geometry", case, "pytorch", device, n_points, "point", **stats, extra=model))
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    sizes = (256, 2_000, 20_000) if args.quick else (2_048, 20_000, 1_000_000)
    timings = run(args.device, *sizes, repeats=2 if args.quick else 5)
    harness.write_results("geometry", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
