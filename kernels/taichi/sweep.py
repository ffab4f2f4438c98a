"""Plane-sweep kernels (Taichi, float32): homography warping with bilinear sampling, window sums, costs, and the
winner-take-all reduction, fused into two or four launches per chunk of planes.

Contract: ``ibmgpu.kernels.numpy.sweep``. Per chunk of planes, with running window sums: (1) one iteration per
(plane, source, column) warps the source and runs the column window sums down the column (the term leaving the
window is sampled again rather than stored); (2) one per row runs the row window sums; (3) one per (plane, pixel)
turns the sums into the plane's cost. With direct window sums, one iteration per (plane, pixel) samples its
window and writes the cost. Then one per pixel folds the chunk's costs into the reduction. Scratch arrays stay on
the device.
"""

import numpy as np
import taichi as ti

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
    SWEEP_FLAT,
    UPPER,
    checked_sides,
    reference_images,
    sweep_plan,
)
from ._common import bilinear, to_device

vec2d = ti.types.vector(2, ti.f64)
vec4d = ti.types.vector(4, ti.f64)


@ti.func
def pixel_terms(
    ref: ti.template(),
    ref_mask: ti.template(),
    sources: ti.template(),
    homographies: ti.template(),
    plane,
    s,
    v,
    u,
    cost,
) -> ti.math.vec4:
    """Terms of source ``s`` warped through ``plane`` at reference pixel (v, u), validity last: "ssd"/"sad"
    [e, valid, 0, 0], "ncc" [y, y^2, x y, valid]; zeros where the sample is invalid or off the reference's mask."""
    source_height, source_width = sources.shape[1], sources.shape[2]
    x_h = homographies[plane, s, 0, 0] * u + homographies[plane, s, 0, 1] * v + homographies[plane, s, 0, 2]
    y_h = homographies[plane, s, 1, 0] * u + homographies[plane, s, 1, 1] * v + homographies[plane, s, 1, 2]
    w_h = homographies[plane, s, 2, 0] * u + homographies[plane, s, 2, 1] * v + homographies[plane, s, 2, 2]
    terms = ti.math.vec4(0.0)
    if w_h > 0.0 and ref_mask[v, u] > 0.0:
        su, sv = x_h / w_h, y_h / w_h
        if su >= 0.0 and su <= source_width - 1 and sv >= 0.0 and sv <= source_height - 1:
            y = bilinear(sources, s, su, sv)
            x = ref[v, u]
            if cost == SSD:
                terms = ti.math.vec4((x - y) * (x - y), 1.0, 0.0, 0.0)
            elif cost == SAD:
                terms = ti.math.vec4(ti.abs(x - y), 1.0, 0.0, 0.0)
            else:
                terms = ti.math.vec4(y, y * y, x * y, 1.0)
    return terms


@ti.kernel
def column_terms_kernel(
    ref: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ref_mask: ti.types.ndarray(dtype=ti.f32, ndim=2),
    sources: ti.types.ndarray(dtype=ti.f32, ndim=3),
    homographies: ti.types.ndarray(dtype=ti.f32, ndim=4),
    count: ti.i32,
    first: ti.i32,
    cost: ti.i32,
    radius: ti.i32,
    n_terms: ti.i32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """Column window sums (chunk x S x T, H, W) of the terms of planes ``first + d``, d < ``count``."""
    height, width, n_sources = ref.shape[0], ref.shape[1], sources.shape[0]
    for d, s, u in ti.ndrange(count, n_sources, width):
        base = (d * n_sources + s) * n_terms
        plane = first + d
        running = vec4d(0.0)
        for v in range(ti.min(radius, height)):
            running += ti.cast(pixel_terms(ref, ref_mask, sources, homographies, plane, s, v, u, cost), ti.f64)
        for v in range(height):
            if v + radius < height:
                running += ti.cast(
                    pixel_terms(ref, ref_mask, sources, homographies, plane, s, v + radius, u, cost), ti.f64
                )
            if v - radius - 1 >= 0:
                running -= ti.cast(
                    pixel_terms(ref, ref_mask, sources, homographies, plane, s, v - radius - 1, u, cost), ti.f64
                )
            for t in ti.static(range(4)):
                if t < n_terms:
                    out[base + t, v, u] = ti.cast(running[t], ti.f32)


@ti.func
def line_value(images: ti.template(), n: ti.i32, line: ti.i32, position: ti.i32, along_columns: ti.i32) -> ti.f32:
    """Element ``position`` of row ``line`` (or of column ``line`` when ``along_columns``)."""
    value = images[n, line, position] if along_columns == 0 else images[n, position, line]
    return value


@ti.kernel
def window_pass_kernel(
    images: ti.types.ndarray(dtype=ti.f32, ndim=3),
    count: ti.i32,
    radius: ti.i32,
    along_columns: ti.i32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """Sums over the clipped 1-D window of every element of one row (or column) of images ``0 .. count - 1``."""
    lines = images.shape[1] if along_columns == 0 else images.shape[2]
    length = images.shape[2] if along_columns == 0 else images.shape[1]
    for n, line in ti.ndrange(count, lines):
        running = ti.f64(0.0)
        for position in range(ti.min(radius, length)):
            running += ti.cast(line_value(images, n, line, position, along_columns), ti.f64)
        for position in range(length):
            if position + radius < length:
                running += ti.cast(line_value(images, n, line, position + radius, along_columns), ti.f64)
            if position - radius - 1 >= 0:
                running -= ti.cast(line_value(images, n, line, position - radius - 1, along_columns), ti.f64)
            if along_columns == 0:
                out[n, line, position] = ti.cast(running, ti.f32)
            else:
                out[n, position, line] = ti.cast(running, ti.f32)


@ti.func
def source_cost(terms, n_terms, sums, cost) -> ti.math.vec2:
    """(1, cost) of one source from the window sums of its terms (validity last of ``n_terms``, float64) and the
    reference's ``sums`` = [sum m x, sum m x^2, sum m] (m the mask); (0, 0) where the source does not count
    (float64 arithmetic, as the reference: the variances cancel)."""
    count = sums[2]
    result = vec2d(0.0)
    if count > 0.5 and terms[n_terms - 1] >= count - 0.5:
        if cost != NCC:
            result = vec2d(1.0, terms[0] / count)
        else:
            var_x = sums[1] - sums[0] * sums[0] / count
            var_y = terms[1] - terms[0] * terms[0] / count
            covariance = terms[2] - sums[0] * terms[0] / count
            if var_x > SWEEP_FLAT * count and var_y > SWEEP_FLAT * count:
                result = vec2d(1.0, 1.0 - covariance / ti.sqrt(var_x * var_y))
    return result


@ti.func
def with_source(total, counted, side):
    """``total`` = [count, sum] of side 0 then of side 1 (float64), one source's ``source_cost`` added to its side."""
    result = total
    if side == 0:
        result[0] += counted[0]
        result[1] += counted[1]
    else:
        result[2] += counted[0]
        result[3] += counted[1]
    return result


@ti.func
def side_cost(total) -> ti.f32:
    """The lower of the two sides' mean costs over their counting sources (``with_source``); +inf when none
    counts."""
    best = ti.f64(ti.math.inf)
    if total[0] > 0.0:
        best = total[1] / total[0]
    if total[2] > 0.0:
        best = ti.min(best, total[3] / total[2])
    return ti.cast(best, ti.f32)


@ti.func
def reference_sums(ref_sums: ti.template(), v, u):
    return ti.cast(ti.math.vec3(ref_sums[0, v, u], ref_sums[1, v, u], ref_sums[2, v, u]), ti.f64)


@ti.kernel
def boxed_cost_kernel(
    boxed: ti.types.ndarray(dtype=ti.f32, ndim=3),
    ref_sums: ti.types.ndarray(dtype=ti.f32, ndim=3),
    source_sides: ti.types.ndarray(dtype=ti.i32, ndim=1),
    count: ti.i32,
    n_sources: ti.i32,
    n_terms: ti.i32,
    cost: ti.i32,
    offset: ti.i32,
    costs: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """Cost of plane ``d`` < ``count`` of the chunk at each pixel from the window sums of its terms, to
    ``costs[offset + d]``."""
    for d, v, u in ti.ndrange(count, costs.shape[1], costs.shape[2]):
        sums = reference_sums(ref_sums, v, u)
        total = vec4d(0.0)
        for s in range(n_sources):
            row = (d * n_sources + s) * n_terms
            terms = vec4d(0.0)
            for t in ti.static(range(4)):
                if t < n_terms:
                    terms[t] = ti.cast(boxed[row + t, v, u], ti.f64)
            total = with_source(total, source_cost(terms, n_terms, sums, cost), source_sides[s])
        costs[offset + d, v, u] = side_cost(total)


@ti.kernel
def direct_cost_kernel(
    ref: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ref_mask: ti.types.ndarray(dtype=ti.f32, ndim=2),
    sources: ti.types.ndarray(dtype=ti.f32, ndim=3),
    homographies: ti.types.ndarray(dtype=ti.f32, ndim=4),
    ref_sums: ti.types.ndarray(dtype=ti.f32, ndim=3),
    source_sides: ti.types.ndarray(dtype=ti.i32, ndim=1),
    count: ti.i32,
    first: ti.i32,
    cost: ti.i32,
    radius: ti.i32,
    n_terms: ti.i32,
    offset: ti.i32,
    costs: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """Cost of plane ``first + d``, d < ``count``, at each pixel, its clipped window's terms sampled and added
    here, to ``costs[offset + d]``."""
    height, width = ref.shape[0], ref.shape[1]
    for d, v, u in ti.ndrange(count, height, width):
        sums = reference_sums(ref_sums, v, u)
        total = vec4d(0.0)
        for s in range(sources.shape[0]):
            terms = vec4d(0.0)
            for row in range(ti.max(v - radius, 0), ti.min(v + radius + 1, height)):
                for column in range(ti.max(u - radius, 0), ti.min(u + radius + 1, width)):
                    terms += ti.cast(
                        pixel_terms(ref, ref_mask, sources, homographies, first + d, s, row, column, cost), ti.f64
                    )
            total = with_source(total, source_cost(terms, n_terms, sums, cost), source_sides[s])
        costs[offset + d, v, u] = side_cost(total)


@ti.kernel
def winner_fold_kernel(
    costs: ti.types.ndarray(dtype=ti.f32, ndim=3),
    offset: ti.i32,
    n_planes: ti.i32,
    first: ti.i32,
    state: ti.types.ndarray(dtype=ti.f32, ndim=3),
    index: ti.types.ndarray(dtype=ti.i32, ndim=2),
):
    """Planes ``first .. first + n_planes - 1`` (their costs at ``costs[offset ..]``) folded in order into the
    reduction at each pixel."""
    for v, u in ti.ndrange(index.shape[0], index.shape[1]):
        best, lower, upper = state[BEST, v, u], state[LOWER, v, u], state[UPPER, v, u]
        left, right = state[LEFT, v, u], state[RIGHT, v, u]
        previous, prefix = state[PREVIOUS, v, u], state[PREFIX, v, u]
        winner = index[v, u]
        for d in range(n_planes):
            plane = first + d
            c = costs[offset + d, v, u]
            if c < best:
                left, lower, upper, right = prefix, previous, ti.math.inf, ti.math.inf
                winner, best = plane, c
            else:
                if winner + 1 == plane:
                    upper = c
                if plane >= winner + 2:
                    right = ti.min(right, c)
            prefix = ti.min(prefix, previous)
            previous = c
        state[BEST, v, u], state[LOWER, v, u], state[UPPER, v, u] = best, lower, upper
        state[LEFT, v, u], state[RIGHT, v, u] = left, right
        state[PREVIOUS, v, u], state[PREFIX, v, u] = previous, prefix
        index[v, u] = winner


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
    ref_device = to_device(ref, ti.f32)
    mask_device = to_device(np.ascontiguousarray(images[2]), ti.f32)
    sources_device = to_device(sources, ti.f32)
    homographies_device = to_device(np.asarray(homographies, np.float32), ti.f32)
    sides_device = to_device(checked_sides(source_sides, n_sources), ti.i32)
    rows = ti.ndarray(ti.f32, (3, height, width))
    ref_sums = ti.ndarray(ti.f32, (3, height, width))
    window_pass_kernel(to_device(images, ti.f32), 3, radius, 0, rows)
    window_pass_kernel(rows, 3, radius, 1, ref_sums)
    if not direct:
        columns = ti.ndarray(ti.f32, (chunk * n_sources * n_terms, height, width))
        boxed = ti.ndarray(ti.f32, (chunk * n_sources * n_terms, height, width))
    state = ti.ndarray(ti.f32, (N_STATE, height, width))
    state.fill(np.inf)
    index = ti.ndarray(ti.i32, (height, width))
    index.fill(0)
    costs = ti.ndarray(ti.f32, (n_planes if keep_volume else chunk, height, width))
    for first in range(0, n_planes, chunk):
        count = min(chunk, n_planes - first)
        offset = first if keep_volume else 0
        if direct:
            direct_cost_kernel(
                ref_device,
                mask_device,
                sources_device,
                homographies_device,
                ref_sums,
                sides_device,
                count,
                first,
                int(cost),
                radius,
                n_terms,
                offset,
                costs,
            )
        else:
            column_terms_kernel(
                ref_device,
                mask_device,
                sources_device,
                homographies_device,
                count,
                first,
                int(cost),
                radius,
                n_terms,
                columns,
            )
            window_pass_kernel(columns, count * n_sources * n_terms, radius, 0, boxed)
            boxed_cost_kernel(boxed, ref_sums, sides_device, count, n_sources, n_terms, int(cost), offset, costs)
        winner_fold_kernel(costs, offset, count, first, state, index)
    return state.to_numpy(), index.to_numpy(), costs.to_numpy() if keep_volume else None
