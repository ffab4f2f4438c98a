"""Plane-sweep kernels (Warp, float32): homography warping with bilinear sampling, window sums, costs, and the
winner-take-all reduction, fused into two or four launches per chunk of planes with every array kept on the
device.

Contract: ``ibmgpu.kernels.numpy.sweep``. Per chunk of planes, with running window sums: (1) one thread per
(plane, source, column) warps the source and runs the column window sums down the column (the term leaving the
window is sampled again rather than stored); (2) one thread per row runs the row window sums; (3) one thread per
(plane, pixel) turns the sums into the plane's cost. With direct window sums, one thread per (plane, pixel)
samples its window and writes the cost. Then one thread per pixel folds the chunk's costs into the reduction.
"""

import numpy as np
import warp as wp

from .. import contract
from ..contract import (
    BEST,
    LEFT,
    LOWER,
    N_STATE,
    NCC,
    PREFIX,
    PREVIOUS,
    RIGHT,
    SAD,
    SSD,
    UPPER,
    checked_sides,
    reference_images,
    sweep_plan,
)
from ._common import bilinear, to_device

SWEEP_FLAT = wp.constant(wp.float64(contract.SWEEP_FLAT))  # compared in float64


@wp.func
def pixel_terms(
    ref: wp.array2d(dtype=wp.float32),
    ref_mask: wp.array2d(dtype=wp.float32),
    sources: wp.array3d(dtype=wp.float32),
    homographies: wp.array4d(dtype=wp.float32),
    plane: int,
    s: int,
    v: int,
    u: int,
    cost: int,
) -> wp.vec4:
    """Terms of source ``s`` warped through ``plane`` at reference pixel (v, u), validity last: "ssd"/"sad"
    [e, valid, 0, 0], "ncc" [y, y^2, x y, valid]; zeros where the sample is invalid or off the reference's mask."""
    if ref_mask[v, u] <= 0.0:
        return wp.vec4(0.0)
    H = homographies
    x_h = H[plane, s, 0, 0] * float(u) + H[plane, s, 0, 1] * float(v) + H[plane, s, 0, 2]
    y_h = H[plane, s, 1, 0] * float(u) + H[plane, s, 1, 1] * float(v) + H[plane, s, 1, 2]
    w_h = H[plane, s, 2, 0] * float(u) + H[plane, s, 2, 1] * float(v) + H[plane, s, 2, 2]
    source_height = sources.shape[1]
    source_width = sources.shape[2]
    if w_h <= 0.0:
        return wp.vec4(0.0)
    su = x_h / w_h
    sv = y_h / w_h
    if su < 0.0 or su > float(source_width - 1) or sv < 0.0 or sv > float(source_height - 1):
        return wp.vec4(0.0)
    y = bilinear(sources, s, su, sv)
    x = ref[v, u]
    if cost == SSD:
        return wp.vec4((x - y) * (x - y), 1.0, 0.0, 0.0)
    if cost == SAD:
        return wp.vec4(wp.abs(x - y), 1.0, 0.0, 0.0)
    return wp.vec4(y, y * y, x * y, 1.0)


@wp.kernel
def column_terms_kernel(
    ref: wp.array2d(dtype=wp.float32),
    ref_mask: wp.array2d(dtype=wp.float32),
    sources: wp.array3d(dtype=wp.float32),
    homographies: wp.array4d(dtype=wp.float32),
    first: int,
    cost: int,
    radius: int,
    n_terms: int,
    out: wp.array3d(dtype=wp.float32),
):
    """Column window sums (chunk x S x T, H, W) of the terms of planes ``first + d``."""
    d, s, u = wp.tid()
    height = ref.shape[0]
    base = (d * sources.shape[0] + s) * n_terms
    plane = first + d
    running = wp.vec4d()
    for v in range(wp.min(radius, height)):
        running += wp.vec4d(pixel_terms(ref, ref_mask, sources, homographies, plane, s, v, u, cost))
    for v in range(height):
        if v + radius < height:
            running += wp.vec4d(pixel_terms(ref, ref_mask, sources, homographies, plane, s, v + radius, u, cost))
        if v - radius - 1 >= 0:
            running -= wp.vec4d(pixel_terms(ref, ref_mask, sources, homographies, plane, s, v - radius - 1, u, cost))
        for t in range(n_terms):
            out[base + t, v, u] = wp.float32(running[t])


@wp.func
def line_value(images: wp.array3d(dtype=wp.float32), n: int, line: int, position: int, along_columns: int) -> float:
    """Element ``position`` of row ``line`` (or of column ``line`` when ``along_columns``)."""
    if along_columns != 0:
        return images[n, position, line]
    return images[n, line, position]


@wp.kernel
def window_pass_kernel(
    images: wp.array3d(dtype=wp.float32), radius: int, along_columns: int, out: wp.array3d(dtype=wp.float32)
):
    """Sums over the clipped 1-D window of every element of one row (or column) by a running sum."""
    n, line = wp.tid()
    length = images.shape[2]
    if along_columns != 0:
        length = images.shape[1]
    running = wp.float64(0.0)
    for position in range(wp.min(radius, length)):
        running += wp.float64(line_value(images, n, line, position, along_columns))
    for position in range(length):
        if position + radius < length:
            running += wp.float64(line_value(images, n, line, position + radius, along_columns))
        if position - radius - 1 >= 0:
            running -= wp.float64(line_value(images, n, line, position - radius - 1, along_columns))
        if along_columns != 0:
            out[n, position, line] = wp.float32(running)
        else:
            out[n, line, position] = wp.float32(running)


@wp.func
def source_cost(terms: wp.vec4d, n_terms: int, sums: wp.vec3d, cost: int) -> wp.vec2d:
    """(1, cost) of one source from the window sums of its terms (validity last of ``n_terms``) and the
    reference's ``sums`` = [sum m x, sum m x^2, sum m] (m the mask); (0, 0) where the source does not count
    (float64 arithmetic, as the reference: the variances cancel)."""
    count = sums[2]
    if count < wp.float64(0.5) or terms[n_terms - 1] < count - wp.float64(0.5):
        return wp.vec2d()
    if cost != NCC:
        return wp.vec2d(wp.float64(1.0), terms[0] / count)
    var_x = sums[1] - sums[0] * sums[0] / count
    var_y = terms[1] - terms[0] * terms[0] / count
    covariance = terms[2] - sums[0] * terms[0] / count
    if var_x > SWEEP_FLAT * count and var_y > SWEEP_FLAT * count:
        return wp.vec2d(wp.float64(1.0), wp.float64(1.0) - covariance / wp.sqrt(var_x * var_y))
    return wp.vec2d()


@wp.func
def with_source(total: wp.vec4d, counted: wp.vec2d, side: int) -> wp.vec4d:
    """``total`` = [count, sum] of side 0 then of side 1, with one source's ``source_cost`` added to its side."""
    if side == 0:
        return wp.vec4d(total[0] + counted[0], total[1] + counted[1], total[2], total[3])
    return wp.vec4d(total[0], total[1], total[2] + counted[0], total[3] + counted[1])


@wp.func
def side_cost(total: wp.vec4d) -> float:
    """The lower of the two sides' mean costs over their counting sources (``with_source``); +inf when none
    counts."""
    best = wp.float64(wp.inf)
    if total[0] > wp.float64(0.0):
        best = total[1] / total[0]
    if total[2] > wp.float64(0.0):
        best = wp.min(best, total[3] / total[2])
    return wp.float32(best)


@wp.func
def reference_sums(ref_sums: wp.array3d(dtype=wp.float32), v: int, u: int) -> wp.vec3d:
    return wp.vec3d(wp.float64(ref_sums[0, v, u]), wp.float64(ref_sums[1, v, u]), wp.float64(ref_sums[2, v, u]))


@wp.func
def boxed_term(boxed: wp.array3d(dtype=wp.float32), row: int, t: int, n_terms: int, v: int, u: int) -> wp.float64:
    if t < n_terms:
        return wp.float64(boxed[row + t, v, u])
    return wp.float64(0.0)


@wp.kernel
def boxed_cost_kernel(
    boxed: wp.array3d(dtype=wp.float32),
    ref_sums: wp.array3d(dtype=wp.float32),
    source_sides: wp.array(dtype=wp.int32),
    n_sources: int,
    n_terms: int,
    cost: int,
    offset: int,
    costs: wp.array3d(dtype=wp.float32),
):
    """Cost of plane ``d`` of the chunk at (v, u) from the window sums of its terms, to ``costs[offset + d]``."""
    d, v, u = wp.tid()
    sums = reference_sums(ref_sums, v, u)
    total = wp.vec4d()
    for s in range(n_sources):
        row = (d * n_sources + s) * n_terms
        terms = wp.vec4d(
            boxed_term(boxed, row, 0, n_terms, v, u),
            boxed_term(boxed, row, 1, n_terms, v, u),
            boxed_term(boxed, row, 2, n_terms, v, u),
            boxed_term(boxed, row, 3, n_terms, v, u),
        )
        total = with_source(total, source_cost(terms, n_terms, sums, cost), source_sides[s])
    costs[offset + d, v, u] = side_cost(total)


@wp.kernel
def direct_cost_kernel(
    ref: wp.array2d(dtype=wp.float32),
    ref_mask: wp.array2d(dtype=wp.float32),
    sources: wp.array3d(dtype=wp.float32),
    homographies: wp.array4d(dtype=wp.float32),
    ref_sums: wp.array3d(dtype=wp.float32),
    source_sides: wp.array(dtype=wp.int32),
    first: int,
    cost: int,
    radius: int,
    n_terms: int,
    offset: int,
    costs: wp.array3d(dtype=wp.float32),
):
    """Cost of plane ``first + d`` at (v, u), its clipped window's terms sampled and added here, to
    ``costs[offset + d]``."""
    d, v, u = wp.tid()
    height = ref.shape[0]
    width = ref.shape[1]
    sums = reference_sums(ref_sums, v, u)
    total = wp.vec4d()
    for s in range(sources.shape[0]):
        terms = wp.vec4d()
        for row in range(wp.max(v - radius, 0), wp.min(v + radius + 1, height)):
            for column in range(wp.max(u - radius, 0), wp.min(u + radius + 1, width)):
                terms += wp.vec4d(pixel_terms(ref, ref_mask, sources, homographies, first + d, s, row, column, cost))
        total = with_source(total, source_cost(terms, n_terms, sums, cost), source_sides[s])
    costs[offset + d, v, u] = side_cost(total)


@wp.kernel
def winner_fold_kernel(
    costs: wp.array3d(dtype=wp.float32),
    offset: int,
    n_planes: int,
    first: int,
    state: wp.array3d(dtype=wp.float32),
    index: wp.array2d(dtype=wp.int32),
):
    """Planes ``first .. first + n_planes - 1`` (their costs at ``costs[offset ..]``) folded in order into the
    reduction at one pixel."""
    v, u = wp.tid()
    best = state[BEST, v, u]
    lower = state[LOWER, v, u]
    upper = state[UPPER, v, u]
    left = state[LEFT, v, u]
    right = state[RIGHT, v, u]
    previous = state[PREVIOUS, v, u]
    prefix = state[PREFIX, v, u]
    winner = index[v, u]
    for d in range(n_planes):
        plane = first + d
        c = costs[offset + d, v, u]
        if c < best:
            left = prefix
            lower = previous
            upper = wp.inf
            right = wp.inf
            winner = plane
            best = c
        else:
            if winner + 1 == plane:
                upper = c
            if plane >= winner + 2:
                right = wp.min(right, c)
        prefix = wp.min(prefix, previous)
        previous = c
    state[BEST, v, u] = best
    state[LOWER, v, u] = lower
    state[UPPER, v, u] = upper
    state[LEFT, v, u] = left
    state[RIGHT, v, u] = right
    state[PREVIOUS, v, u] = previous
    state[PREFIX, v, u] = prefix
    index[v, u] = winner


def window_sums(images, radius, device):
    """Clipped window sums (N, H, W) of a device array by a row pass then a column pass."""
    n, height, width = images.shape
    rows = wp.empty((n, height, width), dtype=wp.float32, device=device)
    out = wp.empty((n, height, width), dtype=wp.float32, device=device)
    wp.launch(window_pass_kernel, dim=(n, height), inputs=[images, radius, 0], outputs=[rows], device=device)
    wp.launch(window_pass_kernel, dim=(n, width), inputs=[rows, radius, 1], outputs=[out], device=device)
    return out


def sweep_winner(
    ref,
    sources,
    homographies,
    cost,
    window,
    chunk=1,
    keep_volume=False,
    *,
    ref_mask=None,
    source_sides=None,
    windows="auto",
    device="cpu",
):
    height, width, n_planes, n_sources, n_terms, radius, direct, chunk = sweep_plan(
        ref, homographies, cost, window, chunk, windows, device
    )
    ref = np.ascontiguousarray(ref, np.float32)
    images = reference_images(ref, ref_mask)
    ref_device = to_device(ref, wp.float32, device)
    mask_device = to_device(images[2], wp.float32, device)
    sources_device = to_device(sources, wp.float32, device)
    homographies_device = to_device(homographies, wp.float32, device)
    sides_device = to_device(checked_sides(source_sides, n_sources), wp.int32, device)
    ref_sums = window_sums(to_device(images, wp.float32, device), radius, device)
    if not direct:
        columns = wp.empty((chunk * n_sources * n_terms, height, width), dtype=wp.float32, device=device)
        boxed = wp.empty_like(columns)
    state = wp.full((N_STATE, height, width), wp.inf, dtype=wp.float32, device=device)
    index = wp.zeros((height, width), dtype=wp.int32, device=device)
    costs = wp.empty((n_planes if keep_volume else chunk, height, width), dtype=wp.float32, device=device)
    for first in range(0, n_planes, chunk):
        count = min(chunk, n_planes - first)
        offset = first if keep_volume else 0
        if direct:
            wp.launch(
                direct_cost_kernel,
                dim=(count, height, width),
                inputs=[
                    ref_device,
                    mask_device,
                    sources_device,
                    homographies_device,
                    ref_sums,
                    sides_device,
                    first,
                    int(cost),
                    radius,
                    n_terms,
                    offset,
                ],
                outputs=[costs],
                device=device,
            )
        else:
            wp.launch(
                column_terms_kernel,
                dim=(count, n_sources, width),
                inputs=[
                    ref_device,
                    mask_device,
                    sources_device,
                    homographies_device,
                    first,
                    int(cost),
                    radius,
                    n_terms,
                ],
                outputs=[columns],
                device=device,
            )
            wp.launch(
                window_pass_kernel,
                dim=(count * n_sources * n_terms, height),
                inputs=[columns, radius, 0],
                outputs=[boxed],
                device=device,
            )
            wp.launch(
                boxed_cost_kernel,
                dim=(count, height, width),
                inputs=[boxed, ref_sums, sides_device, n_sources, n_terms, int(cost), offset],
                outputs=[costs],
                device=device,
            )
        wp.launch(
            winner_fold_kernel,
            dim=(height, width),
            inputs=[costs, offset, count, first],
            outputs=[state, index],
            device=device,
        )
    return state.numpy(), index.numpy(), costs.numpy() if keep_volume else None
