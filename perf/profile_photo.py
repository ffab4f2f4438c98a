"""Where voxel colouring's time goes: each per-layer kernel call of the sweep timed apart (the device synchronised
before and after it), and the host work between them as the remainder.

Scene: the photo benchmark's (dented box, 16 views above it, 320x240). Usage:
``python perf/profile_photo.py [--device cuda] [--backend warp] [--resolution 196]``.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_photo import coloring  # noqa: E402
from harness import benchmark_arguments, synchronize  # noqa: E402

import ibmgpu.photo as photo  # noqa: E402
from ibmgpu import backends  # noqa: E402
from ibmgpu.synthetic import make_scene  # noqa: E402

STEPS = {"_splat": "splat_layer", "_ncc": "layer_ncc", "_consistency": "layer_consistency", "_mark": "mark_occlusion"}


def profile(backend: str, device: str, resolution: int) -> dict[str, tuple[int, float]]:
    """{step: (calls, seconds)} of one colouring run, with "total" and "host and transfers" (the remainder)."""
    backends.start_backend(backend, device)
    scene = make_scene("dented_box", 16, width=320, height=240, elevation_deg=40, shading=False, noise=2.0)
    grid = scene.grid(resolution)
    coloring(scene, grid, backend, device)  # compile and warm up
    sync = partial(synchronize, backend, device)
    totals: dict[str, list] = defaultdict(lambda: [0, 0.0])
    original_init = photo._Sweeper.__init__

    def timed(name, fn):
        def call(*args, **kwargs):
            sync()
            start = time.perf_counter()
            result = fn(*args, **kwargs)
            sync()
            totals[name][0] += 1
            totals[name][1] += time.perf_counter() - start
            return result

        return call

    def instrumented_init(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        for attribute, name in STEPS.items():
            setattr(self, attribute, timed(name, getattr(self, attribute)))

    photo._Sweeper.__init__ = instrumented_init
    try:
        start = time.perf_counter()
        coloring(scene, grid, backend, device)
        sync()
        total = time.perf_counter() - start
    finally:
        photo._Sweeper.__init__ = original_init
    result = {name: (calls, seconds) for name, (calls, seconds) in totals.items()}
    result["host and transfers"] = (0, total - sum(seconds for _, seconds in result.values()))
    result["total"] = (0, total)
    return result


def main(argv=None) -> int:
    parser = benchmark_arguments(__doc__)
    parser.add_argument("--backend", default="warp", choices=list(backends.ACCELERATED_BACKENDS))
    parser.add_argument("--resolution", type=int, default=None, help="default 196 on a GPU, 64 on the CPU")
    args = parser.parse_args(argv)
    resolution = args.resolution or (32 if args.quick else 196 if args.device != "cpu" else 64)
    print(f"voxel colouring {resolution}, 16 views, {args.backend} on {args.device}")
    for name, (calls, seconds) in profile(args.backend, args.device, resolution).items():
        per_call = f"{1e3 * seconds / calls:.3f} ms per call" if calls else ""
        print(f"{name:22s} {seconds:8.4f} s  {calls:5d} calls  {per_call}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
