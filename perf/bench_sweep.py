"""Plane-sweep stereo: pixel x plane x view samples per second, every backend vs the NumPy reference and a plain
PyTorch sweep (``grid_sample`` + ``avg_pool2d``, ``perf/torch_peers.py``); and for a rectified pair OpenCV's
StereoSGBM, the peer a user would pick.

Scene: a textured sphere from a ring (reference + 4 source views), 640x480, 5x5 SNCC. Usage:
``python perf/bench_sweep.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
import torch_peers  # noqa: E402

from ibmgpu.io.images import to_grey  # noqa: E402
from ibmgpu.stereo import disparity_sweep, plane_depths, plane_homographies, plane_sweep  # noqa: E402
from ibmgpu.synthetic import make_scene  # noqa: E402


def sgbm(left, right, disparities):
    import cv2

    grey = [cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) for image in (left, right)]
    matcher = cv2.StereoSGBM_create(
        0, 16 * int(np.ceil(disparities / 16)), 5, P1=200, P2=800, mode=cv2.STEREO_SGBM_MODE_HH
    )
    return matcher.compute(*grey)


def torch_sweep(cameras, images, ref, sources, depth_range, planes, device):
    """The PyTorch peer from the same inputs as ``plane_sweep`` (grey conversion and homographies included)."""
    depths = plane_depths(*depth_range, planes)
    homographies = plane_homographies(cameras[ref], [cameras[s] for s in sources], depths)
    grey = np.stack([to_grey(images[s]) for s in sources])
    index, _ = torch_peers.plane_sweep_sncc(to_grey(images[ref]), grey, homographies, 5, device)
    return depths[index]


def run(device: str, width: int, height: int, plane_counts, repeats: int) -> list[harness.Timing]:
    scene = make_scene("sphere", 24, width=width, height=height, radius=3.0, elevation_deg=20, shading=False)
    images = list(scene.images)
    accelerated = harness.runnable_backends(device)
    names = (["numpy"] if device == "cpu" else []) + accelerated
    # both ways of forming the window sums: the default of the device, and the other one
    other = "running" if device != "cpu" else "direct"
    names += [f"{name}-{other}" for name in accelerated]
    with_torch = harness.torch_peer_runs(device)
    timings = []
    for planes in plane_counts:
        samples = width * height * planes * 4
        case = f"{width}x{height}, {planes} planes, 4 views, sncc 5x5"
        for name in names:
            if name == "numpy" and planes > 32:
                continue  # the reference is timed on the smallest sweep
            backend, _, windows = name.partition("-")
            call = partial(
                plane_sweep,
                scene.cameras,
                images,
                ref=0,
                sources=[1, 2, 22, 23],
                depth_range=(2.3, 3.2),
                n_planes=planes,
                cost="sncc",
                window=5,
                windows=windows or "auto",
                backend=backend,
                device=device,
            )
            stats = harness.time_call(
                call, repeats=1 if name == "numpy" else repeats, sync=partial(harness.synchronize, backend, device)
            )
            timings.append(harness.Timing("sweep", case, f"ibmgpu-{name}", device, samples, "sample", **stats))
            print(
                f"{case:44s} {name:8s} {stats['median_s']:.3f} s  {samples / stats['median_s']:.3g} samples/s",
                flush=True,
            )
        if with_torch and (device != "cpu" or planes <= 32):
            call = partial(torch_sweep, scene.cameras, images, 0, [1, 2, 22, 23], (2.3, 3.2), planes, device)
            stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, "torch", device))
            timings.append(harness.Timing("sweep", case, "pytorch", device, samples, "sample", **stats))
            print(f"{case:44s} pytorch  {stats['median_s']:.3f} s  {samples / stats['median_s']:.3g} samples/s")
    if device == "cpu":  # two rectified views: the pair a user would hand to OpenCV
        left, right = images[0], images[1]
        case = f"rectified-style pair {width}x{height}, 64 disparities"
        samples = width * height * 64
        for name, call in (
            ("opencv-sgbm", partial(sgbm, left, right, 64)),
            (
                "ibmgpu-taichi",
                partial(disparity_sweep, left, right, np.arange(1, 65.0), cost="sncc", window=5, backend="taichi"),
            ),
        ):
            stats = harness.time_call(call, repeats=repeats)
            timings.append(harness.Timing("sweep", case, name, device, samples, "sample", **stats))
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    width, height, planes = harness.by_machine(
        args, quick=(160, 120, [8]), gpu=(640, 480, [64, 256]), cpu=(640, 480, [32, 64])
    )
    timings = run(args.device, width, height, planes, repeats=2 if args.quick else 3)
    harness.write_results("sweep", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
