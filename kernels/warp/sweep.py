"""Plane-sweep kernels (Warp, float32): homography warping with bilinear sampling, box sums, costs.

Contract: ``ibmgpu.kernels.numpy.sweep``. Box sums are two running-sum passes (rows, then columns), one thread
per row or column: the cost per pixel does not depend on the window.
"""

import warp as wp

from ._common import to_device

FLAT = wp.constant(1.0e-2)


@wp.kernel
def plane_terms_kernel(
    ref: wp.array2d(dtype=wp.float32),
    sources: wp.array3d(dtype=wp.float32),
    homographies: wp.array3d(dtype=wp.float32),
    cost: int,
    terms: wp.array4d(dtype=wp.float32),
):
    s, v, u = wp.tid()
    source_height = sources.shape[1]
    source_width = sources.shape[2]
    H = homographies
    x_h = H[s, 0, 0] * float(u) + H[s, 0, 1] * float(v) + H[s, 0, 2]
    y_h = H[s, 1, 0] * float(u) + H[s, 1, 1] * float(v) + H[s, 1, 2]
    w_h = H[s, 2, 0] * float(u) + H[s, 2, 1] * float(v) + H[s, 2, 2]
    n_terms = terms.shape[1]
    for t in range(n_terms):
        terms[s, t, v, u] = 0.0
    if w_h <= 0.0:
        return
    su = x_h / w_h
    sv = y_h / w_h
    if su < 0.0 or su > float(source_width - 1) or sv < 0.0 or sv > float(source_height - 1):
        return
    u0 = wp.min(int(wp.floor(su)), source_width - 2)
    v0 = wp.min(int(wp.floor(sv)), source_height - 2)
    fu = su - float(u0)
    fv = sv - float(v0)
    y = (1.0 - fv) * ((1.0 - fu) * sources[s, v0, u0] + fu * sources[s, v0, u0 + 1]) + fv * (
        (1.0 - fu) * sources[s, v0 + 1, u0] + fu * sources[s, v0 + 1, u0 + 1]
    )
    x = ref[v, u]
    if cost == 0:
        terms[s, 0, v, u] = (x - y) * (x - y)
    elif cost == 1:
        terms[s, 0, v, u] = wp.abs(x - y)
    else:
        terms[s, 0, v, u] = y
        terms[s, 1, v, u] = y * y
        terms[s, 2, v, u] = x * y
    terms[s, n_terms - 1, v, u] = 1.0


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
    running = float(0.0)
    for position in range(wp.min(radius, length)):
        running += line_value(images, n, line, position, along_columns)
    for position in range(length):
        if position + radius < length:
            running += line_value(images, n, line, position + radius, along_columns)
        if position - radius - 1 >= 0:
            running -= line_value(images, n, line, position - radius - 1, along_columns)
        if along_columns != 0:
            out[n, position, line] = running
        else:
            out[n, line, position] = running


@wp.kernel
def plane_cost_kernel(
    boxed: wp.array4d(dtype=wp.float32),
    ref_sums: wp.array3d(dtype=wp.float32),
    cost: int,
    out: wp.array2d(dtype=wp.float32),
):
    v, u = wp.tid()
    n_terms = boxed.shape[1]
    sum_x = ref_sums[0, v, u]
    sum_xx = ref_sums[1, v, u]
    count = ref_sums[2, v, u]
    total = float(0.0)
    counting = int(0)
    for s in range(boxed.shape[0]):
        if boxed[s, n_terms - 1, v, u] < count - 0.5:
            continue
        if cost < 2:
            total += boxed[s, 0, v, u] / count
            counting += 1
        else:
            sum_y = boxed[s, 0, v, u]
            var_x = sum_xx - sum_x * sum_x / count
            var_y = boxed[s, 1, v, u] - sum_y * sum_y / count
            covariance = boxed[s, 2, v, u] - sum_x * sum_y / count
            if var_x > FLAT * count and var_y > FLAT * count:
                total += 1.0 - covariance / wp.sqrt(var_x * var_y)
                counting += 1
    if counting > 0:
        out[v, u] = total / float(counting)
    else:
        out[v, u] = wp.inf


def plane_terms(ref, sources, homographies, cost, *, device="cpu"):
    n_sources = sources.shape[0]
    height, width = ref.shape
    terms = wp.empty((n_sources, 4 if cost == 2 else 2, height, width), dtype=wp.float32, device=device)
    wp.launch(
        plane_terms_kernel,
        dim=(n_sources, height, width),
        inputs=[
            to_device(ref, wp.float32, device),
            to_device(sources, wp.float32, device),
            to_device(homographies, wp.float32, device),
            int(cost),
        ],
        outputs=[terms],
        device=device,
    )
    return terms.numpy()


def box_sums(images, window, *, device="cpu"):
    n, height, width = images.shape
    source = to_device(images, wp.float32, device)
    rows = wp.empty((n, height, width), dtype=wp.float32, device=device)
    out = wp.empty((n, height, width), dtype=wp.float32, device=device)
    wp.launch(window_pass_kernel, dim=(n, height), inputs=[source, window // 2, 0], outputs=[rows], device=device)
    wp.launch(window_pass_kernel, dim=(n, width), inputs=[rows, window // 2, 1], outputs=[out], device=device)
    return out.numpy()


def plane_cost(boxed_terms, ref_sums, cost, *, device="cpu"):
    height, width = ref_sums.shape[1:]
    out = wp.empty((height, width), dtype=wp.float32, device=device)
    wp.launch(
        plane_cost_kernel,
        dim=(height, width),
        inputs=[to_device(boxed_terms, wp.float32, device), to_device(ref_sums, wp.float32, device), int(cost)],
        outputs=[out],
        device=device,
    )
    return out.numpy()
