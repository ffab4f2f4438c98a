"""Command line: ``ibmgpu VERB SCENE [options] --out FILE`` (DESIGN.md).

Verbs: ``info`` (versions, backends, devices), ``demo`` (the bundled scene), ``bench`` (the perf runner); the
reconstruction verbs are added as their pipelines land. Errors in the input print one clear line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.resources
import platform
import sys
from pathlib import Path

import numpy as np

from . import backends
from .errors import BackendUnavailableError, MemoryBudgetError, SceneFormatError

DEMO_SCENE = "dinoSparseRing"
# The published tight bounding box of the bundled dino (its README.txt).
DEMO_BBOX = ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495))


def bundled_scene_path(name: str = DEMO_SCENE) -> Path:
    """Folder of a scene shipped inside the package (``ibmgpu/data/<name>``)."""
    path = Path(str(importlib.resources.files("ibmgpu") / "data" / name))
    if not path.is_dir():
        raise FileNotFoundError(f"bundled scene {name!r} is missing from the installation ({path})")
    return path


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def cmd_info(args: argparse.Namespace) -> int:
    """Print versions, the backends that start here and their devices."""
    from . import __version__

    print(f"ibmgpu {__version__}  Python {platform.python_version()}  {platform.machine()} {platform.system()}")
    for package in ("numpy", "warp-lang", "taichi", "opencv-python-headless", "trimesh", "scipy", "scikit-image"):
        print(f"  {package:24s} {_version(package)}")
    print(f"CUDA devices (driver): {backends.cuda_device_count()}")
    print("backends:")
    for backend, devices in backends.available().items():
        started = []
        for device in devices:
            try:
                backends.start_backend(backend, device)
                started.append(device)
            except BackendUnavailableError as error:
                started.append(f"{device} (unavailable: {error})")
        print(f"  {backend:8s} {', '.join(started)}")
    cpu_auto = backends.choose_backend("auto", "cpu")
    print(f"auto on cpu -> {cpu_auto}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Load the bundled dinoSparseRing, validate its cameras and report how its bounding box projects."""
    from .projection import project_points
    from .scene import load_scene

    scene = load_scene(args.scene or bundled_scene_path())
    print(scene)
    lo, hi = np.array(DEMO_BBOX[0]), np.array(DEMO_BBOX[1])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pixels, depth = project_points(scene.cameras, corners, backend=args.backend, device=args.device)
    for view, camera in enumerate(scene.cameras):
        u, v = pixels[view, :, 0], pixels[view, :, 1]
        inside = (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5) & (depth[view] > 0)
        f = camera.K[0, 0]
        print(
            f"  {scene.names[view]:16s} f={f:8.2f} centre=({', '.join(f'{c:+.3f}' for c in camera.center)}) "
            f"bbox corners in image: {int(inside.sum())}/8  u {u.min():6.1f}..{u.max():6.1f} "
            f"v {v.min():6.1f}..{v.max():6.1f}"
        )
    print(f"{len(scene)} cameras loaded from {scene.root} ({scene.format}); projection backend {args.backend}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmarks in ``perf/`` (needs a source checkout)."""
    runner = Path(__file__).resolve().parent.parent / "perf" / "run.py"
    if not runner.is_file():
        raise FileNotFoundError(f"perf/run.py not found next to the package ({runner}); bench needs a source checkout")
    import runpy

    sys.argv = [str(runner), *args.bench_args]
    runpy.run_path(str(runner), run_name="__main__")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ibmgpu", description=__doc__.splitlines()[0])
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    def common(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--backend", default="auto", choices=[*backends.BACKENDS, "auto"])
        sub.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")

    info = verbs.add_parser("info", help="versions, backends and devices found")
    info.set_defaults(run=cmd_info)

    demo = verbs.add_parser("demo", help="run on the bundled dinoSparseRing scene")
    demo.add_argument("scene", nargs="?", default=None, help="another scene folder instead of the bundled one")
    common(demo)
    demo.set_defaults(run=cmd_demo)

    bench = verbs.add_parser("bench", help="run perf/ benchmarks (arguments go to perf/run.py)")
    bench.add_argument("bench_args", nargs=argparse.REMAINDER)
    bench.set_defaults(run=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (SceneFormatError, BackendUnavailableError, MemoryBudgetError, FileNotFoundError, ValueError) as error:
        print(f"ibmgpu {args.verb}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
