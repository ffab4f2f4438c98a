"""Structure from motion, by section (``--only``): descriptor matching (``match_descriptors``: query x train
descriptor pairs per second, the two nearest of every query) on every backend against OpenCV's brute-force matcher
(``cv2.BFMatcher(cv2.NORM_L2).knnMatch(k=2)``, CPU) and PyTorch (``torch.cdist`` + ``topk(2, largest=False)``).
Usage: ``python perf/bench_sfm.py [--device cpu|cuda] [--quick] [--only matching]``.

Each section writes its own family's results (``perf/results/<section>-<host>-<device>.json`` and ``.md``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

from ibmgpu import backends  # noqa: E402

# ---- matching -------------------------------------------------------------------------------------------------

DIMS = 128  # SIFT
# Work model for perf/floors.py: a descriptor pair is D multiply-adds (2 D flops) as a matrix product
# |q|^2 + |t|^2 - 2 q.t (our kernels subtract, then multiply-add: 4 D flops), the two-best update is noise; the
# train block stays in cache across queries
MATCHING_MODEL = {"flops_per_unit": 2.0 * DIMS, "bytes_per_unit": 0.0}
TORCH_ROWS = 4096  # queries per torch.cdist block: a 4096 x 16k float32 distance block is 256 MiB


def opencv_knn(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two nearest as OpenCV gives them (DMatch lists), turned into the contract's arrays: indices (N, 2)
    int32, squared distances (N, 2) float32."""
    import cv2

    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query, train, k=2)
    indices = np.array([[m.trainIdx for m in pair] for pair in knn], np.int32)
    distances = np.array([[m.distance for m in pair] for pair in knn], np.float32) ** 2
    return indices, distances


def torch_knn(query: np.ndarray, train: np.ndarray, device: str) -> tuple[np.ndarray, np.ndarray]:
    """The two nearest by ``torch.cdist`` (float32, Euclidean) and ``topk(2, largest=False)`` over blocks of
    queries; NumPy in, NumPy out like the ibmgpu rows: indices (N, 2) int32, squared distances (N, 2) float32."""
    import torch

    train_t = torch.as_tensor(train, device=device)
    indices, distances = [], []
    for start in range(0, len(query), TORCH_ROWS):
        block = torch.as_tensor(query[start : start + TORCH_ROWS], device=device)
        nearest = torch.cdist(block, train_t).topk(2, dim=1, largest=False)
        indices.append(nearest.indices.int())
        distances.append(nearest.values.square())
    return torch.cat(indices).cpu().numpy(), torch.cat(distances).cpu().numpy()


def matching(args) -> list[harness.Timing]:
    """match_descriptors on N x N random 128-D float32 descriptors for each N of the machine, every backend and
    the peers side by side; checks that every row found the reference's nearest neighbours (up to near ties)."""
    device = args.device
    sizes = harness.by_machine(args, quick=(512, 2_048), gpu=(2_048, 8_192, 16_384, 32_768), cpu=(2_048, 8_192, 16_384))
    repeats = 2 if args.quick else 5 if device != "cpu" else 3
    names = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    calls: dict[str, tuple[Callable, str]] = {}
    for name in names:
        calls[f"ibmgpu-{name}"] = (backends.resolve("match_descriptors", name, device), name)
    if device == "cpu":
        calls["opencv"] = (opencv_knn, "opencv")
    else:
        print("no OpenCV row on CUDA: cv2.cuda needs an OpenCV built with CUDA")
    if harness.torch_peer_runs(device):
        calls["pytorch"] = (partial(torch_knn, device=device), "torch")
    timings = []
    rng = np.random.default_rng(0)
    for n in sizes:
        query = rng.random((n, DIMS), dtype=np.float32)
        train = rng.random((n, DIMS), dtype=np.float32)
        case = f"match {n} x {n} descriptors, D = {DIMS}"
        reference = None
        for implementation, (match, backend) in calls.items():
            stats = harness.time_call(
                partial(match, query, train), repeats=repeats, sync=partial(harness.synchronize, backend, device)
            )
            indices, _ = match(query, train)
            reference = indices if reference is None else reference
            agree = float(np.mean(indices[:, 0] == reference[:, 0]))
            timings.append(
                harness.Timing(
                    "matching",
                    case,
                    implementation,
                    device,
                    float(n) * n,
                    "pair",
                    **stats,
                    extra=MATCHING_MODEL | {"nearest_agrees_with_first_row": agree},
                )
            )
            print(
                f"{case:40s} {implementation:14s} {stats['median_s']:.4f} s  {n * n / stats['median_s']:.3g} pairs/s"
                f"  nearest as {next(iter(calls))}: {agree:.4f}",
                flush=True,
            )
    return timings


# ---- sections -------------------------------------------------------------------------------------------------

SECTIONS: dict[str, Callable] = {"matching": matching}


def main(argv=None) -> int:
    parser = harness.benchmark_arguments(__doc__)
    parser.add_argument("--only", default=None, help=f"comma-separated sections of {', '.join(SECTIONS)} (all)")
    args = parser.parse_args(argv)
    wanted = args.only.split(",") if args.only else list(SECTIONS)
    unknown = sorted(set(wanted) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; available: {list(SECTIONS)}")
    for section in wanted:
        harness.write_results(section, SECTIONS[section](args), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
