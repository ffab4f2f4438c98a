"""One table of every benchmark result in ``perf/results/``: each family x case x implementation x device, with
the speed-up over the NumPy reference and over the fastest peer of the same case and device, and achieved ÷ floor
(from the peaks ``perf/floors.py`` measured on that device).

Usage: ``python perf/summary.py`` writes ``perf/results/summary.md`` and prints it. ``perf/run.py`` calls it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from floors import RESULTS, floor_seconds  # noqa: E402

REFERENCE = "ibmgpu-numpy"


def is_peer(implementation: str) -> bool:
    """Peers are what a user would run instead: anything that is not ibmgpu's."""
    return not implementation.startswith("ibmgpu-")


def load_results() -> tuple[list[dict], dict[str, dict], dict[str, str]]:
    """(timings, peaks per device tag, machine description per device tag) of the full (not ``--quick``) runs."""
    timings, peaks, machines = [], {}, {}
    for path in sorted(RESULTS.glob("*.json")):
        stem = path.stem
        if stem.endswith("-quick"):
            continue
        record = json.loads(path.read_text())
        if stem.startswith("floors-"):
            peaks[stem.removeprefix("floors-")] = record["peaks"]
            continue
        machine = record.get("machine", {})
        for t in record.get("timings", []):
            tag = t["device"].replace(":", "")
            machines.setdefault(
                tag, machine.get("gpu") if tag != "cpu" else f"{machine.get('cpu')} ({machine.get('cores')} cores)"
            )
            timings.append(t)
    return timings, peaks, machines


def ratio(numerator: float | None, denominator: float) -> str:
    return f"{numerator / denominator:.1f}x" if numerator else "-"


def summary() -> str:
    timings, peaks, machines = load_results()
    lines = ["# Benchmark summary", ""]
    lines += [f"- {tag}: {name}" for tag, name in sorted(machines.items())]
    lines += [
        "",
        "Medians of whole calls (NumPy in, NumPy out, unless the implementation says kernel-only); ratios are",
        "within one case on one device (never across runs); floors from `perf/floors.py` (model in perf/README.md).",
        "",
        "| family | case | device | implementation | median (s) | vs NumPy reference | vs fastest peer | "
        "achieved ÷ floor |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for t in timings:
        groups.setdefault((t["family"], t["case"], t["device"]), []).append(t)
    for (family, case, device), rows in sorted(groups.items(), key=lambda item: (item[0][0], item[0][2], item[0][1])):
        reference = next((t["median_s"] for t in rows if t["implementation"] == REFERENCE), None)
        peer_times = [t["median_s"] for t in rows if is_peer(t["implementation"])]
        fastest_peer = min(peer_times) if peer_times else None
        device_peaks = peaks.get(device.replace(":", ""))
        for t in sorted(rows, key=lambda t: -t["median_s"]):
            floor = floor_seconds(family, t["work"], device_peaks, t.get("extra")) if device_peaks else None
            achieved = f"{floor / t['median_s']:.3f}" if floor else "-"
            # kernel-only rows leave out the transfers a whole call (and every peer) pays: no ratio to a peer
            comparable = not is_peer(t["implementation"]) and "kernel-only" not in t["implementation"]
            versus_peer = ratio(fastest_peer, t["median_s"]) if comparable else "-"
            lines.append(
                f"| {family} | {case} | {device} | {t['implementation']} | {t['median_s']:.4g} | "
                f"{ratio(reference, t['median_s'])} | {versus_peer} | {achieved} |"
            )
    return "\n".join(lines) + "\n"


def main() -> int:
    text = summary()
    (RESULTS / "summary.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
