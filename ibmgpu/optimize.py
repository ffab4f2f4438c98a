"""Levenberg-Marquardt for the small dense least-squares problems of calibration and two-view geometry.

Our own, so the estimation math is visible end to end (Hartley & Zisserman, appendix A6): minimise
``|r(x)|^2`` by solving ``(J^T J + mu diag(J^T J)) dx = -J^T r`` (Marquardt's scaling), accepting a step when
the cost drops (mu shrinks) and retrying with a larger mu when it does not. The Jacobian is analytic when the
caller gives one, otherwise central differences.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass
class LeastSquaresResult:
    """x: the solution; cost: ``|r(x)|^2``; iterations: steps taken; converged: the stopping test held."""

    x: np.ndarray
    cost: float
    iterations: int
    converged: bool


def numeric_jacobian(residuals: Callable[[np.ndarray], np.ndarray], x: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """(M, N) central-difference Jacobian, steps scaled to each parameter's size."""
    J = np.empty((r0.size, x.size))
    for i in range(x.size):
        step = 1e-6 * max(1.0, abs(x[i]))
        forward, backward = x.copy(), x.copy()
        forward[i] += step
        backward[i] -= step
        J[:, i] = (residuals(forward) - residuals(backward)) / (2 * step)
    return J


def levenberg_marquardt(
    residuals: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    *,
    jacobian: Callable[[np.ndarray], np.ndarray] | None = None,
    max_iterations: int = 100,
    tolerance: float = 1e-12,
) -> LeastSquaresResult:
    """Minimise the sum of squares of ``residuals(x)`` (M,) from ``x0`` (N,).

    Stops when the relative cost decrease or the relative step falls under ``tolerance``, or after
    ``max_iterations`` accepted steps.
    """
    from .views import check_callback, check_number

    if residuals is None:
        raise InputError("residuals must be a function of x returning the (M,) residual vector, got None")
    check_callback(residuals, "residuals")
    check_callback(jacobian, "jacobian")
    max_iterations = check_number(max_iterations, "max_iterations", at_least=1, whole=True)
    tolerance = check_number(tolerance, "tolerance", at_least=0)
    try:
        x = np.asarray(x0, dtype=np.float64).ravel().copy()
    except (TypeError, ValueError):
        raise InputError(f"x0 must be a vector of numbers, got {type(x0).__name__}") from None
    if not np.all(np.isfinite(x)):
        raise InputError("x0 must be finite (no NaN or infinity)")
    r = residuals(x)
    cost = float(r @ r)
    mu = 1e-3
    for iteration in range(1, max_iterations + 1):
        J = jacobian(x) if jacobian is not None else numeric_jacobian(residuals, x, r)
        A = J.T @ J
        g = J.T @ r
        scale = np.maximum(np.diag(A), 1e-12)
        while True:
            try:
                dx = np.linalg.solve(A + mu * np.diag(scale), -g)
            except np.linalg.LinAlgError:
                mu *= 10
                if mu > 1e16:
                    return LeastSquaresResult(x, cost, iteration, False)
                continue
            candidate = x + dx
            r_new = residuals(candidate)
            new_cost = float(r_new @ r_new)
            if np.isfinite(new_cost) and new_cost <= cost:
                decrease = cost - new_cost
                x, r, cost = candidate, r_new, new_cost
                mu = max(mu / 10, 1e-15)
                small_step = np.linalg.norm(dx) <= tolerance * (np.linalg.norm(x) + tolerance)
                if decrease <= tolerance * max(cost, 1e-300) or small_step:
                    return LeastSquaresResult(x, cost, iteration, True)
                break
            mu *= 10
            if mu > 1e16:
                return LeastSquaresResult(x, cost, iteration, True)  # no descent direction left: a minimum
    return LeastSquaresResult(x, cost, max_iterations, False)
