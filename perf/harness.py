"""Timing harness shared by the ``perf/bench_*.py`` scripts.

Each case is timed after a warm-up call (whose time is reported apart as ``first_call_s``: compile + first
transfer), ``repeats`` times, synchronising the device inside the timed region. Results carry the work count and
throughput, and go to ``perf/results/<family>-<host>-<device>.json`` with machine (and GPU card) metadata.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass
class Timing:
    family: str
    case: str
    implementation: str  # "ibmgpu-taichi", "numpy-naive", "opencv", ...
    device: str
    work: float  # units of work per call (e.g. point·views)
    work_unit: str
    first_call_s: float
    median_s: float
    min_s: float
    max_s: float
    repeats: int
    extra: dict = field(default_factory=dict)

    @property
    def throughput(self) -> float:
        return self.work / self.median_s


def benchmark_arguments(doc: str):
    """The parser every ``bench_*.py`` starts from: ``--device`` and ``--quick``."""
    import argparse

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--quick", action="store_true", help="small sizes, few repeats")
    return parser


def result_tag(args) -> str:
    """The device part of the result file names; ``--quick`` runs get their own files (they never overwrite the
    full results)."""
    return args.device.replace(":", "") + ("-quick" if args.quick else "")


def torch_peer_runs(device: str) -> bool:
    """Whether the PyTorch peer (``perf/torch_peers.py``) can run on ``device``; says why not when it cannot."""
    try:
        import torch
    except ImportError:
        print("no PyTorch row: torch is not installed")
        return False
    if device.startswith("cuda") and not torch.cuda.is_available():
        print(f"no PyTorch row: torch {torch.__version__} sees no CUDA device")
        return False
    return True


def runnable_backends(device: str) -> list[str]:
    """The accelerated backends that start on ``device`` (each one that cannot is reported and left out)."""
    from ibmgpu import backends

    found = []
    for backend in backends.ACCELERATED_BACKENDS:
        try:
            backends.start_backend(backend, device)
            found.append(backend)
        except backends.BackendUnavailableError as error:
            print(f"skip {backend} on {device}: {error}")
    return found


def synchronize(backend: str, device: str) -> None:
    """Wait for the device: kernels launched by the backend have finished when this returns."""
    if backend == "warp":
        import warp as wp

        wp.synchronize_device(device)
    elif backend == "taichi":
        import taichi as ti

        ti.sync()
    elif backend == "torch" and device.startswith("cuda"):
        import torch

        torch.cuda.synchronize(device)


def time_call(fn: Callable[[], object], *, repeats: int = 7, sync: Callable[[], None] = lambda: None) -> dict:
    """Warm up once, then time ``repeats`` calls (each followed by ``sync``)."""
    start = time.perf_counter()
    fn()
    sync()
    first = time.perf_counter() - start
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        samples.append(time.perf_counter() - start)
    return {
        "first_call_s": first,
        "median_s": statistics.median(samples),
        "min_s": min(samples),
        "max_s": max(samples),
        "repeats": repeats,
    }


def gpu_name() -> str | None:
    try:
        output = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return output.stdout.strip().splitlines()[0] if output.returncode == 0 and output.stdout.strip() else None


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    import numpy as np

    info = {
        "host": platform.node(),
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gpu": gpu_name(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    for package in ("warp", "taichi"):
        try:
            module = __import__(package)
            info[package] = getattr(module, "__version__", None) or ".".join(map(str, module.version))
        except ImportError:
            info[package] = None
    return info


def markdown_table(timings: list[Timing], baseline: str) -> str:
    """One row per timing; ``vs <baseline>`` is the speed-up over the baseline implementation of the same case."""
    reference = {(t.case, t.device): t.median_s for t in timings if t.implementation == baseline}
    reference.update({(t.case, None): t.median_s for t in timings if t.implementation == baseline})
    rows = [
        f"| case | implementation | device | first call (s) | median (s) | spread (s) | throughput | vs {baseline} |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for t in timings:
        base = reference.get((t.case, None))
        ratio = f"{base / t.median_s:.1f}x" if base else "-"
        rows.append(
            f"| {t.case} | {t.implementation} | {t.device} | {t.first_call_s:.3f} | {t.median_s:.4g} | "
            f"{t.min_s:.3g}-{t.max_s:.3g} | {t.throughput:.3g} {t.work_unit}/s | {ratio} |"
        )
    return "\n".join(rows)


def write_results(family: str, timings: list[Timing], args, cpu_baseline: str = "ibmgpu-numpy") -> Path:
    """Write the JSON record and the markdown table of a run with ``args`` (``--device``, ``--quick``); print the
    table. Ratios are to ``cpu_baseline`` on the CPU and to Warp on a GPU. Returns the JSON path."""
    if not timings:  # nothing ran (e.g. no backend starts on the device): keep the last real results
        raise SystemExit(f"{family}: nothing was timed on {args.device}; no results written")
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = machine()
    baseline = cpu_baseline if args.device == "cpu" else "ibmgpu-warp"
    stem = f"{family}-{meta['host']}-{result_tag(args)}"
    record = {"family": family, "machine": meta, "timings": [asdict(t) | {"throughput": t.throughput} for t in timings]}
    path = RESULTS / f"{stem}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    table = markdown_table(timings, baseline)
    header = f"### {family} — {meta['cpu']} ({meta['cores']} cores)" + (f", GPU {meta['gpu']}" if meta["gpu"] else "")
    (RESULTS / f"{stem}.md").write_text(header + "\n\n" + table + "\n")
    print(header)
    print(table)
    return path


def by_machine(args, *, quick, gpu, cpu):
    """The sizes of a run: ``quick`` with ``--quick``, else ``gpu`` on a CUDA device, else ``cpu``."""
    return quick if args.quick else gpu if args.device != "cpu" else cpu
