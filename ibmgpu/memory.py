"""Memory budget: estimate a large allocation first and refuse it, with the estimate, when over budget."""

from __future__ import annotations

import math
import numbers
import os

import numpy as np

from .errors import InputError, MemoryBudgetError

DEFAULT_FRACTION = 0.5  # of the memory available now
_budget_override: int | None = None


def available_memory() -> int:
    """Bytes of memory available to this process now (MemAvailable on Linux, else physical memory)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def memory_budget() -> int:
    """The budget in bytes: ``set_memory_budget``'s value, else env ``IBMGPU_MEMORY_BUDGET`` (bytes), else half of
    the memory available now."""
    if _budget_override is not None:
        return _budget_override
    if "IBMGPU_MEMORY_BUDGET" in os.environ:
        text = os.environ["IBMGPU_MEMORY_BUDGET"]
        # ASCII only: float() also reads Arabic-Indic and full-width digits ("٣٠٠"), which no one means as bytes
        plain = text.strip()
        try:
            nbytes = float(plain) if plain.isascii() and "_" not in plain else float("nan")
        except ValueError:
            nbytes = float("nan")
        if not (math.isfinite(nbytes) and nbytes >= 1):
            raise InputError(
                f"IBMGPU_MEMORY_BUDGET must be a positive number of bytes in ASCII digits (e.g. 4e9), got {text!r}; "
                "fix or unset it"
            )
        return int(nbytes)
    return int(DEFAULT_FRACTION * available_memory())


def set_memory_budget(nbytes: int | None) -> None:
    """Set the budget in bytes for this process (None: back to the default).

    Raises:
        InputError: ``nbytes`` is not a finite number of at least one byte (bools, strings such as "1G", NaN).
    """
    global _budget_override
    if nbytes is None:
        _budget_override = None
        return
    number = nbytes if isinstance(nbytes, numbers.Real) and not isinstance(nbytes, bool | np.bool_) else None
    if number is None or not math.isfinite(number) or number < 1:
        raise InputError(f"memory budget must be a positive number of bytes (e.g. 2**30 for 1 GiB), got {nbytes!r}")
    _budget_override = int(number)


def format_bytes(nbytes: float) -> str:
    """``1536`` -> ``"1.5 KiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(nbytes) < 1024 or unit == "GiB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.2f} {unit}"
        nbytes /= 1024
    raise AssertionError("unreachable")


DEFAULT_ADVICE = "lower the resolution, shrink the box, use fewer views"


def check_allocation(nbytes: int, what: str, budget: int | None = None, advice: str | None = None) -> None:
    """Raise MemoryBudgetError when ``nbytes`` (an estimate for ``what``) exceeds the budget.

    ``advice`` says what shrinks this allocation (default: resolution, box, views, which fits the voxel grids); the
    message always ends with how to raise the budget.
    """
    budget = memory_budget() if budget is None else budget
    if nbytes > budget:
        raise MemoryBudgetError(
            f"{what} needs about {format_bytes(nbytes)}, over the memory budget of {format_bytes(budget)}; "
            f"{advice or DEFAULT_ADVICE}, or raise the budget (ibmgpu.set_memory_budget or IBMGPU_MEMORY_BUDGET)"
        )
