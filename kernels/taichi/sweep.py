"""Plane-sweep kernels (Taichi, float32): homography warping with bilinear sampling, box sums, costs.

Contract: ``ibmgpu.kernels.numpy.sweep``. Box sums are two running-sum passes (rows, then columns), one parallel
iteration per row or column: the cost per pixel does not depend on the window.
"""

import numpy as np
import taichi as ti

FLAT = 1.0e-2


@ti.kernel
def plane_terms_kernel(
    ref: ti.types.ndarray(dtype=ti.f32, ndim=2),
    sources: ti.types.ndarray(dtype=ti.f32, ndim=3),
    homographies: ti.types.ndarray(dtype=ti.f32, ndim=3),
    cost: ti.i32,
    terms: ti.types.ndarray(dtype=ti.f32, ndim=4),
):
    source_height, source_width = sources.shape[1], sources.shape[2]
    n_terms = terms.shape[1]
    for s, v, u in ti.ndrange(sources.shape[0], ref.shape[0], ref.shape[1]):
        for t in range(n_terms):
            terms[s, t, v, u] = 0.0
        x_h = homographies[s, 0, 0] * u + homographies[s, 0, 1] * v + homographies[s, 0, 2]
        y_h = homographies[s, 1, 0] * u + homographies[s, 1, 1] * v + homographies[s, 1, 2]
        w_h = homographies[s, 2, 0] * u + homographies[s, 2, 1] * v + homographies[s, 2, 2]
        if w_h > 0.0:
            su, sv = x_h / w_h, y_h / w_h
            if su >= 0.0 and su <= source_width - 1 and sv >= 0.0 and sv <= source_height - 1:
                u0 = ti.min(ti.cast(ti.floor(su), ti.i32), source_width - 2)
                v0 = ti.min(ti.cast(ti.floor(sv), ti.i32), source_height - 2)
                fu, fv = su - u0, sv - v0
                y = (1.0 - fv) * ((1.0 - fu) * sources[s, v0, u0] + fu * sources[s, v0, u0 + 1]) + fv * (
                    (1.0 - fu) * sources[s, v0 + 1, u0] + fu * sources[s, v0 + 1, u0 + 1]
                )
                x = ref[v, u]
                if cost == 0:
                    terms[s, 0, v, u] = (x - y) * (x - y)
                elif cost == 1:
                    terms[s, 0, v, u] = ti.abs(x - y)
                else:
                    terms[s, 0, v, u] = y
                    terms[s, 1, v, u] = y * y
                    terms[s, 2, v, u] = x * y
                terms[s, n_terms - 1, v, u] = 1.0


@ti.func
def line_value(images: ti.template(), n: ti.i32, line: ti.i32, position: ti.i32, along_columns: ti.i32) -> ti.f32:
    """Element ``position`` of row ``line`` (or of column ``line`` when ``along_columns``)."""
    value = images[n, line, position] if along_columns == 0 else images[n, position, line]
    return value


@ti.kernel
def window_pass_kernel(
    images: ti.types.ndarray(dtype=ti.f32, ndim=3),
    radius: ti.i32,
    along_columns: ti.i32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """Sums over the clipped 1-D window of every element of one row (or column) by a running sum."""
    lines = images.shape[1] if along_columns == 0 else images.shape[2]
    length = images.shape[2] if along_columns == 0 else images.shape[1]
    for n, line in ti.ndrange(images.shape[0], lines):
        running = 0.0
        for position in range(ti.min(radius, length)):
            running += line_value(images, n, line, position, along_columns)
        for position in range(length):
            if position + radius < length:
                running += line_value(images, n, line, position + radius, along_columns)
            if position - radius - 1 >= 0:
                running -= line_value(images, n, line, position - radius - 1, along_columns)
            if along_columns == 0:
                out[n, line, position] = running
            else:
                out[n, position, line] = running


@ti.kernel
def plane_cost_kernel(
    boxed: ti.types.ndarray(dtype=ti.f32, ndim=4),
    ref_sums: ti.types.ndarray(dtype=ti.f32, ndim=3),
    cost: ti.i32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    n_terms = boxed.shape[1]
    for v, u in ti.ndrange(out.shape[0], out.shape[1]):
        sum_x, sum_xx, count = ref_sums[0, v, u], ref_sums[1, v, u], ref_sums[2, v, u]
        total = 0.0
        counting = 0
        for s in range(boxed.shape[0]):
            if boxed[s, n_terms - 1, v, u] >= count - 0.5:
                if cost < 2:
                    total += boxed[s, 0, v, u] / count
                    counting += 1
                else:
                    sum_y = boxed[s, 0, v, u]
                    var_x = sum_xx - sum_x * sum_x / count
                    var_y = boxed[s, 1, v, u] - sum_y * sum_y / count
                    covariance = boxed[s, 2, v, u] - sum_x * sum_y / count
                    if var_x > FLAT * count and var_y > FLAT * count:
                        total += 1.0 - covariance / ti.sqrt(var_x * var_y)
                        counting += 1
        out[v, u] = total / counting if counting > 0 else ti.math.inf


def plane_terms(ref, sources, homographies, cost, *, device="cpu"):
    n_sources = sources.shape[0]
    height, width = ref.shape
    terms = np.empty((n_sources, 4 if cost == 2 else 2, height, width), np.float32)
    plane_terms_kernel(
        np.ascontiguousarray(ref, np.float32),
        np.ascontiguousarray(sources, np.float32),
        np.ascontiguousarray(homographies, np.float32),
        int(cost),
        terms,
    )
    return terms


def box_sums(images, window, *, device="cpu"):
    images = np.ascontiguousarray(images, np.float32)
    rows = np.empty_like(images)
    out = np.empty_like(images)
    window_pass_kernel(images, window // 2, 0, rows)
    window_pass_kernel(rows, window // 2, 1, out)
    return out


def plane_cost(boxed_terms, ref_sums, cost, *, device="cpu"):
    out = np.empty(ref_sums.shape[1:], np.float32)
    plane_cost_kernel(
        np.ascontiguousarray(boxed_terms, np.float32), np.ascontiguousarray(ref_sums, np.float32), int(cost), out
    )
    return out
