"""Two-view geometry kernels (Warp): hypothesis scoring (one thread per model and correspondence block) and
batched linear triangulation (one thread per point). Contract: ``ibmgpu.kernels.numpy.geometry``; float64, since
a fundamental matrix's entries span many orders of magnitude in pixel coordinates."""

import numpy as np
import warp as wp

from .. import contract
from ..contract import FUNDAMENTAL, LINEAR, MIDPOINT, NONLINEAR, SCORE_BLOCK
from ._common import to_device

# compared in float64
AT_INFINITY = wp.constant(wp.float64(contract.AT_INFINITY))
SINGULAR = wp.constant(wp.float64(contract.SINGULAR))


@wp.func
def model_error(M: wp.mat33d, x1: wp.vec2d, x2: wp.vec2d, kind: int) -> wp.float64:
    h1 = wp.vec3d(x1[0], x1[1], wp.float64(1.0))
    mapped = M * h1
    if kind == FUNDAMENTAL:
        h2 = wp.vec3d(x2[0], x2[1], wp.float64(1.0))
        back = wp.transpose(M) * h2
        numerator = wp.dot(mapped, h2) * wp.dot(mapped, h2)
        denominator = mapped[0] * mapped[0] + mapped[1] * mapped[1] + back[0] * back[0] + back[1] * back[1]
        if denominator > wp.float64(0.0):
            return numerator / denominator
        return wp.float64(wp.inf)
    if wp.abs(mapped[2]) <= AT_INFINITY:
        return wp.float64(wp.inf)
    du = mapped[0] / mapped[2] - x2[0]
    dv = mapped[1] / mapped[2] - x2[1]
    return du * du + dv * dv


@wp.kernel
def score_kernel(
    models: wp.array(dtype=wp.mat33d),
    x1: wp.array(dtype=wp.vec2d),
    x2: wp.array(dtype=wp.vec2d),
    kind: int,
    limit: wp.float64,
    counts: wp.array(dtype=wp.int32),
    costs: wp.array(dtype=wp.float64),
):
    m, block = wp.tid()
    M = models[m]
    count = int(0)
    cost = wp.float64(0.0)
    start = block * SCORE_BLOCK
    for n in range(start, wp.min(start + SCORE_BLOCK, x1.shape[0])):
        error = model_error(M, x1[n], x2[n], kind)
        if error < limit:
            count += 1
        cost += wp.min(error, limit)
    wp.atomic_add(counts, m, count)
    wp.atomic_add(costs, m, cost)


@wp.func
def solvable(A: wp.mat33d) -> int:
    trace = A[0, 0] + A[1, 1] + A[2, 2]
    if wp.abs(wp.determinant(A)) > SINGULAR * wp.abs(trace * trace * trace):
        return 1
    return 0


@wp.func
def linear_point(
    P: wp.array3d(dtype=wp.float64), pixels: wp.array3d(dtype=wp.float64), visible: wp.array2d(dtype=wp.uint8), n: int
) -> wp.vec4d:
    """(X, 1) by the inhomogeneous DLT, or (0, 0, 0, 0) when singular."""
    A = wp.mat44d()
    for view in range(P.shape[0]):
        if visible[n, view] == wp.uint8(0):
            continue
        for coordinate in range(2):
            row = wp.vec4d(
                pixels[n, view, coordinate] * P[view, 2, 0] - P[view, coordinate, 0],
                pixels[n, view, coordinate] * P[view, 2, 1] - P[view, coordinate, 1],
                pixels[n, view, coordinate] * P[view, 2, 2] - P[view, coordinate, 2],
                pixels[n, view, coordinate] * P[view, 2, 3] - P[view, coordinate, 3],
            )
            length = wp.length(row)
            if length > wp.float64(0.0):
                row = row / length
            A = A + wp.outer(row, row)
    lhs = wp.mat33d(A[0, 0], A[0, 1], A[0, 2], A[1, 0], A[1, 1], A[1, 2], A[2, 0], A[2, 1], A[2, 2])
    if solvable(lhs) == 0:
        return wp.vec4d()
    X = wp.inverse(lhs) * wp.vec3d(-A[0, 3], -A[1, 3], -A[2, 3])
    return wp.vec4d(X[0], X[1], X[2], wp.float64(1.0))


@wp.func
def midpoint_point(
    P: wp.array3d(dtype=wp.float64), pixels: wp.array3d(dtype=wp.float64), visible: wp.array2d(dtype=wp.uint8), n: int
) -> wp.vec4d:
    A = wp.mat33d()
    b = wp.vec3d()
    identity = wp.identity(n=3, dtype=wp.float64)
    for view in range(P.shape[0]):
        if visible[n, view] == wp.uint8(0):
            continue
        M = wp.mat33d(
            P[view, 0, 0],
            P[view, 0, 1],
            P[view, 0, 2],
            P[view, 1, 0],
            P[view, 1, 1],
            P[view, 1, 2],
            P[view, 2, 0],
            P[view, 2, 1],
            P[view, 2, 2],
        )
        inverse = wp.inverse(M)
        centre = -(inverse * wp.vec3d(P[view, 0, 3], P[view, 1, 3], P[view, 2, 3]))
        ray = wp.normalize(inverse * wp.vec3d(pixels[n, view, 0], pixels[n, view, 1], wp.float64(1.0)))
        projector = identity - wp.outer(ray, ray)
        A = A + projector
        b = b + projector * centre
    if solvable(A) == 0:
        return wp.vec4d()
    X = wp.inverse(A) * b
    return wp.vec4d(X[0], X[1], X[2], wp.float64(1.0))


@wp.kernel
def triangulate_kernel(
    P: wp.array3d(dtype=wp.float64),
    pixels: wp.array3d(dtype=wp.float64),
    visible: wp.array2d(dtype=wp.uint8),
    method: int,
    iterations: int,
    out: wp.array(dtype=wp.vec3d),
):
    n = wp.tid()
    nan = wp.float64(wp.nan)
    out[n] = wp.vec3d(nan, nan, nan)
    seen = int(0)
    for view in range(P.shape[0]):
        if visible[n, view] != wp.uint8(0):
            seen += 1
    if seen < 2:
        return
    found = wp.vec4d()
    if method == MIDPOINT:
        found = midpoint_point(P, pixels, visible, n)
    else:
        found = linear_point(P, pixels, visible, n)
    if found[3] == wp.float64(0.0):
        return
    X = wp.vec3d(found[0], found[1], found[2])
    if method == NONLINEAR:
        for _ in range(iterations):
            JtJ = wp.mat33d()
            Jtr = wp.vec3d()
            for view in range(P.shape[0]):
                if visible[n, view] == wp.uint8(0):
                    continue
                p3 = wp.vec3d(P[view, 2, 0], P[view, 2, 1], P[view, 2, 2])
                w = wp.dot(p3, X) + P[view, 2, 3]
                if w == wp.float64(0.0):
                    w = wp.float64(1.0)
                for coordinate in range(2):
                    pc = wp.vec3d(P[view, coordinate, 0], P[view, coordinate, 1], P[view, coordinate, 2])
                    predicted = (wp.dot(pc, X) + P[view, coordinate, 3]) / w
                    row = (pc - predicted * p3) / w
                    JtJ = JtJ + wp.outer(row, row)
                    Jtr = Jtr + row * (predicted - pixels[n, view, coordinate])
            if solvable(JtJ) != 0:
                X = X - wp.inverse(JtJ) * Jtr
    out[n] = X


def score_hypotheses(models, x1, x2, kind, threshold, *, device="cpu"):
    n_models, n = len(models), len(x1)
    counts = wp.zeros(n_models, dtype=wp.int32, device=device)
    costs = wp.zeros(n_models, dtype=wp.float64, device=device)
    if n_models and n:
        wp.launch(
            score_kernel,
            dim=(n_models, (n + SCORE_BLOCK - 1) // SCORE_BLOCK),
            inputs=[
                wp.array(np.ascontiguousarray(models, np.float64), dtype=wp.mat33d, device=device),
                wp.array(np.ascontiguousarray(x1, np.float64), dtype=wp.vec2d, device=device),
                wp.array(np.ascontiguousarray(x2, np.float64), dtype=wp.vec2d, device=device),
                int(kind),
                wp.float64(float(threshold) ** 2),
            ],
            outputs=[counts, costs],
            device=device,
        )
    return counts.numpy(), costs.numpy()


def triangulate(P, pixels, visible, method=LINEAR, iterations=10, *, device="cpu"):
    out = wp.empty(len(pixels), dtype=wp.vec3d, device=device)
    if len(pixels):
        wp.launch(
            triangulate_kernel,
            dim=len(pixels),
            inputs=[
                to_device(P, wp.float64, device),
                to_device(pixels, wp.float64, device),
                to_device(visible, wp.uint8, device),
                int(method),
                int(iterations),
            ],
            outputs=[out],
            device=device,
        )
    return out.numpy().reshape(-1, 3)
