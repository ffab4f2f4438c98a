"""Level-set evolution: the ``levelset_step`` and ``redistance_step`` kernels per backend against the NumPy
reference, in voxel updates per second (the whole call, NumPy in and out, as ``ibmgpu.volumetric_level_set`` makes
it). The field is a sphere's signed distance on an N^3 grid with a smooth cost rho and a constant density, every
voxel inside the narrow band (the worst case). Usage: ``python perf/bench_levelset.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

from ibmgpu import backends  # noqa: E402


def fields(n: int) -> dict[str, np.ndarray]:
    """phi (a sphere of radius n / 3, voxel units), rho in [0, 1], density, the bounds; float32 (H, W, D)."""
    axis = np.arange(n, dtype=np.float32) - (n - 1) / 2
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    radius = np.sqrt(x**2 + y**2 + z**2)
    phi = (radius - n / 3).astype(np.float32)
    rho = (0.5 + 0.5 * np.sin(x / 3) * np.cos(y / 4) * np.sin(z / 5)).astype(np.float32)
    return {
        "phi": phi,
        "rho": rho,
        "density": np.full_like(phi, 0.1),
        "lower": phi - n,
        "upper": phi + n,
    }


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    device = args.device
    sizes = harness.by_machine(args, quick=(32,), gpu=(128, 256), cpu=(64, 96))
    repeats = 2 if args.quick else 5
    names = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    timings = []
    for n in sizes:
        f = fields(n)
        stretched = f["phi"] * 1.5  # a non-distance field for the redistancing
        arguments = {  # band = n: every voxel is updated
            "levelset_step": (f["phi"], f["rho"], f["density"], f["lower"], f["upper"], 0.05, float(n), 0.2),
            "redistance_step": (stretched, stretched, 0.3),
        }
        for operation, values in arguments.items():
            reference = None
            for name in names:
                call = partial(backends.resolve(operation, name, device), *values)
                stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, name, device))
                result = np.asarray(call(), np.float64)
                reference = result if reference is None else reference
                worst = float(np.max(np.abs(result - reference)))
                case = f"{operation} {n}^3"
                timings.append(
                    harness.Timing(
                        "levelset",
                        case,
                        f"ibmgpu-{name}",
                        device,
                        float(n) ** 3,
                        "voxel update",
                        **stats,
                        extra={"max_abs_difference_to_first": worst},
                    )  # fmt: skip
                )
                print(
                    f"{case:24s} {name:8s} {stats['median_s']:.4f} s  {n**3 / stats['median_s']:.3g} voxel/s"
                    f"  max |diff| to {names[0]}: {worst:.2g}",
                    flush=True,
                )
    harness.write_results("levelset", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
