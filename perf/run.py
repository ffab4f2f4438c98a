"""Run every ``perf/bench_*.py`` for a device, then the floors and the summary table (``perf/results/summary.md``):
``python perf/run.py [--device cuda] [--quick] [--only projection]``."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", default=None, help="comma-separated families, e.g. projection,visual_hull")
    args = parser.parse_args(argv)
    families = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    if args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - set(families))
        if unknown:
            parser.error(f"unknown families {unknown}; available: {families}")
        families = [f for f in families if f in wanted]
    for family in families:
        module = importlib.import_module(f"bench_{family}")
        module.main(["--device", args.device, *(["--quick"] if args.quick else [])])
    if not args.quick:  # achieved / floor of the new results, then the table of every result
        import floors
        import summary

        floors.main(["--device", args.device])
        summary.main()
    return 0


if __name__ == "__main__":
    sys.exit(main())
