"""Run every ``perf/bench_*.py`` on every available device (the CPU, and CUDA when ``nvidia-smi`` sees a GPU), then
the floors and the summary table (``perf/results/summary.md``):
``python perf/run.py [--device cpu --device cuda] [--quick] [--only projection,sweep]``."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from harness import gpu_name  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--device", action="append", default=None, help="cpu, cuda or cuda:N (repeatable)")
    parser.add_argument("--quick", action="store_true", help="small sizes, few repeats (results kept apart)")
    parser.add_argument("--only", default=None, help="comma-separated families, e.g. projection,visual_hull")
    args = parser.parse_args(argv)
    devices = args.device or (["cpu", "cuda"] if gpu_name() else ["cpu"])
    if any(device != "cpu" for device in devices) and not gpu_name():
        parser.error(f"--device {' '.join(devices)}: no CUDA device here (nvidia-smi finds none)")
    families = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    if args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - set(families))
        if unknown:
            parser.error(f"unknown families {unknown}; available: {families}")
        families = [f for f in families if f in wanted]
    for device in devices:
        for family in families:
            print(f"== {family} on {device}", flush=True)
            module = importlib.import_module(f"bench_{family}")
            module.main(["--device", device, *(["--quick"] if args.quick else [])])
    if not args.quick:  # achieved / floor of the new results, then the table of every result
        import floors
        import summary

        for device in devices:
            floors.main(["--device", device])
        summary.main()
    return 0


if __name__ == "__main__":
    sys.exit(main())
