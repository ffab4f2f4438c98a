"""The backend registry: one table maps (operation, backend) to a kernel entry function, resolved lazily.

``import ibmgpu`` imports neither Warp nor Taichi (each takes seconds to start); they start on the first
``resolve`` that needs them, in this module only (``ti.init`` is called nowhere else).

Backends: "numpy" (float64 reference, CPU), "warp", "taichi" (CPU and CUDA), and "auto". Devices: "cpu", "cuda",
"cuda:N". Every implementation of an operation lives at ``ibmgpu.kernels.<backend>.<module>.<operation>``, takes
NumPy arrays (and ``device=``) and returns NumPy arrays.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import importlib
import importlib.util
import io
import os
from collections.abc import Callable
from dataclasses import dataclass

from .errors import BackendUnavailableError, InputError
from .kernels import contract

BACKENDS = ("numpy", "warp", "taichi")
ACCELERATED_BACKENDS = ("warp", "taichi")

# operation -> module name inside each backend's kernel package (the same module and function names in all three);
# the operations, their modules and their parameters are stated once, in the kernel contract
OPERATIONS: dict[str, str] = {name: operation.module for name, operation in contract.OPERATIONS.items()}

# "auto" takes the first available backend of this order for the device. Measured, not guessed:
# CPU: Taichi runs a kernel on all cores, Warp's CPU backend on one thread (KERNELS.md; perf/bench_projection.py
# on this 2-core machine: Taichi ahead of Warp, both far ahead of NumPy). CUDA: perf/results on an H100.
AUTO_ORDER: dict[str, tuple[str, ...]] = {
    "cpu": ("taichi", "warp", "numpy"),
    "cuda": ("warp", "taichi"),
}
# operations whose measured CPU order differs: descriptor matching is one matrix product, where the NumPy reference's
# BLAS (float64 GEMM in tiles, 35-56 Mpairs/s on this 2-core VM) beats the brute-force kernels (22-45 Mpairs/s;
# perf/results/matching-*-cpu.md)
AUTO_ORDER_BY_OPERATION: dict[str, dict[str, tuple[str, ...]]] = {
    "match_descriptors": {"cpu": ("numpy", "taichi", "warp")},
}


@dataclass(frozen=True)
class Device:
    """A parsed device: kind "cpu" or "cuda", and the CUDA ordinal."""

    kind: str
    index: int = 0

    def __str__(self) -> str:
        return "cpu" if self.kind == "cpu" else f"cuda:{self.index}"


def parse_device(device: str | Device) -> Device:
    """ "cpu", "cuda" (= "cuda:0") or "cuda:N" -> :class:`Device`; anything else raises ValueError."""
    if isinstance(device, Device):
        return device
    text = str(device).strip().lower()
    if text == "cpu":
        return Device("cpu")
    if text == "cuda":
        return Device("cuda", 0)
    if text.startswith("cuda:") and text[5:].isdigit():
        return Device("cuda", int(text[5:]))
    raise InputError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")


@functools.cache
def cuda_device_count() -> int:
    """Number of CUDA devices the driver reports (0 without a driver), probed through libcuda without a framework."""
    for name in ("libcuda.so.1", "libcuda.so", "nvcuda.dll"):
        try:
            cuda = ctypes.CDLL(name)
        except OSError:
            continue
        count = ctypes.c_int(0)
        if cuda.cuInit(0) != 0 or cuda.cuDeviceGetCount(ctypes.byref(count)) != 0:
            return 0
        return count.value
    return 0


@functools.cache
def _warp():
    os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.expanduser("~"), ".cache", "warp"))
    try:
        import warp as wp
    except ImportError as error:
        raise BackendUnavailableError(f"backend 'warp' is not installed ({error}); pip install warp-lang") from None
    wp.config.log_level = wp.LOG_ERROR  # no banner, no "no CUDA driver" notice (warp 1.19 has no config.quiet)
    wp.init()
    return wp


_taichi_arch: str | None = None


def _taichi(kind: str):
    """Start (or switch) Taichi on 'cpu' or 'cuda'; the only place ``ti.init`` is called."""
    global _taichi_arch
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")  # its banner would go to stdout, the tool's output
    os.environ.setdefault("TI_ENABLE_PYBUF", "0")  # no "Graphical python shell detected" when stdout is wrapped
    try:
        import taichi as ti
    except ImportError as error:
        raise BackendUnavailableError(f"backend 'taichi' is not installed ({error}); pip install taichi") from None
    if _taichi_arch == kind:
        return ti
    if _taichi_arch is not None:
        ti.reset()
    arch = ti.cpu if kind == "cpu" else ti.cuda
    # fast_math off: CUDA's approximate division would move footprints off the reference's pixels
    with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints "[Taichi] Starting on arch=..." to stdout
        ti.init(arch=arch, default_fp=ti.f32, default_ip=ti.i32, offline_cache=True, log_level=ti.WARN, fast_math=False)
    actual = ti.lang.impl.current_cfg().arch
    if kind == "cuda" and actual != ti.cuda:  # Taichi silently falls back to the CPU
        ti.reset()
        _taichi_arch = None
        raise BackendUnavailableError("backend 'taichi' cannot start on CUDA here (no driver or no CUDA build)")
    _taichi_arch = kind
    return ti


def start_backend(backend: str, device: str | Device) -> None:
    """Start ``backend`` on ``device`` (idempotent), or raise BackendUnavailableError naming what is available."""
    dev = parse_device(device)
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)} or 'auto', got {backend!r}")
    if backend == "numpy":
        if dev.kind != "cpu":
            raise BackendUnavailableError(f"backend 'numpy' runs on the CPU only, not {dev}; {_available_text()}")
        return
    if dev.kind == "cuda" and dev.index >= cuda_device_count():
        raise BackendUnavailableError(
            f"device {dev} is not available ({cuda_device_count()} CUDA devices found); {_available_text()}"
        )
    if backend == "warp":
        wp = _warp()
        if dev.kind == "cuda" and not wp.is_cuda_available():
            raise BackendUnavailableError(f"backend 'warp' has no CUDA here; {_available_text()}")
    else:
        if dev.kind == "cuda" and dev.index != 0 and "CUDA_VISIBLE_DEVICES" not in os.environ:
            raise BackendUnavailableError(
                f"backend 'taichi' runs on cuda:0 only; for {dev} set CUDA_VISIBLE_DEVICES={dev.index} and use 'cuda'"
            )
        _taichi(dev.kind)


def available() -> dict[str, list[str]]:
    """Backends that can start here and their devices, e.g. ``{"numpy": ["cpu"], "warp": ["cpu", "cuda:0"]}``."""
    cuda = [f"cuda:{i}" for i in range(cuda_device_count())]
    found = {"numpy": ["cpu"]}
    for backend in ACCELERATED_BACKENDS:
        if importlib.util.find_spec(backend) is None:  # installed? (importing would start seconds of set-up)
            continue
        found[backend] = ["cpu"] + (cuda if backend == "warp" else cuda[:1])
    return found


def _available_text() -> str:
    return "available: " + "; ".join(f"{b} on {', '.join(d)}" for b, d in available().items())


def choose_backend(backend: str, device: str | Device, operation: str | None = None) -> str:
    """The concrete backend for ``backend`` (which may be "auto") on ``device``."""
    dev = parse_device(device)
    if backend != "auto":
        start_backend(backend, dev)
        return backend
    order = AUTO_ORDER_BY_OPERATION.get(operation or "", {}).get(dev.kind, AUTO_ORDER[dev.kind])
    for candidate in order:
        try:
            start_backend(candidate, dev)
        except BackendUnavailableError:
            continue
        return candidate
    raise BackendUnavailableError(f"no backend can run {operation or 'kernels'} on {dev}; {_available_text()}")


def resolve(operation: str, backend: str = "auto", device: str | Device = "cpu") -> Callable:
    """The implementation of ``operation`` for ``backend`` on ``device``, started and ready to call.

    Returns:
        A callable taking the operation's NumPy arguments (``device`` already bound).

    Raises:
        ValueError: an unknown operation, backend or device string.
        BackendUnavailableError: the backend or device cannot run here (the message lists what can).
    """
    if operation not in OPERATIONS:
        raise InputError(f"unknown operation {operation!r}; registered: {', '.join(sorted(OPERATIONS))}")
    dev = parse_device(device)
    name = choose_backend(backend, dev, operation)
    module = importlib.import_module(f"ibmgpu.kernels.{name}.{OPERATIONS[operation]}")
    return functools.partial(getattr(module, operation), device=str(dev))
