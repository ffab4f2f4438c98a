"""Batched projection of N points through V cameras: ibmgpu backends vs the peers a user would pick.

Peers: NumPy as a user writes it (homogeneous matmul per camera, float64), OpenCV ``cv2.projectPoints`` per
camera, and PyTorch (one einsum, float32; ``perf/torch_peers.py``) on the same device. Work = points x views.
Usage: ``python perf/bench_projection.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
import torch_peers  # noqa: E402

import ibmgpu  # noqa: E402
from ibmgpu.synthetic import ring_cameras  # noqa: E402


def numpy_by_hand(P: np.ndarray, X: np.ndarray):
    homogeneous = np.hstack([X, np.ones((len(X), 1))])
    out = [homogeneous @ Pv.T for Pv in P]
    return [(h[:, :2] / h[:, 2:3], h[:, 2]) for h in out]


def opencv_peer(cameras, X: np.ndarray):
    import cv2

    results = []
    for camera in cameras:
        rvec, _ = cv2.Rodrigues(camera.R)
        pixels, _ = cv2.projectPoints(X, rvec, camera.t, camera.K, None)
        results.append(pixels)
    return results


def implementations(device: str, cameras, P: np.ndarray, X: np.ndarray, with_opencv: bool) -> dict:
    """name -> (zero-argument call, backend to synchronise)."""
    calls = {}
    if device == "cpu":
        calls["numpy-by-hand"] = (partial(numpy_by_hand, P, X), "numpy")
        if with_opencv:  # OpenCV takes ~15 s per call at 1e6 points x 36 views
            calls["opencv"] = (partial(opencv_peer, cameras, X), "numpy")
        calls["ibmgpu-numpy"] = (partial(ibmgpu.project_points, P, X, backend="numpy"), "numpy")
    if harness.torch_peer_runs(device):
        calls["pytorch"] = (partial(torch_peers.project_points, P, X, device), "torch")
    for backend in harness.runnable_backends(device):
        calls[f"ibmgpu-{backend}"] = (partial(ibmgpu.project_points, P, X, backend=backend, device=device), backend)
    return calls


def run(device: str, quick: bool) -> list[harness.Timing]:
    sizes = [(36, 100_000)] if quick else [(36, 100_000), (36, 1_000_000)]
    timings = []
    for views, points in sizes:
        cameras = ring_cameras(views, width=640, height=480)
        P = np.stack([c.P for c in cameras])
        X = np.random.default_rng(0).uniform(-1, 1, (points, 3))
        case = f"{views} views x {points} points"
        for name, (call, backend) in implementations(device, cameras, P, X, points <= 100_000).items():
            stats = harness.time_call(
                call, repeats=3 if quick else 7, sync=partial(harness.synchronize, backend, device)
            )
            timings.append(harness.Timing("projection", case, name, device, views * points, "point·view", **stats))
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    harness.write_results("projection", run(args.device, args.quick), args, cpu_baseline="numpy-by-hand")
    return 0


if __name__ == "__main__":
    sys.exit(main())
