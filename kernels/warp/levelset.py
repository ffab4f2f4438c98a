"""Level-set evolution kernels (Warp, float32): the photo-consistency flow's explicit step and one redistancing
iteration, one thread per voxel.

Contract: ``ibmgpu.kernels.numpy.levelset``.
"""

import warp as wp

from ..contract import LEVELSET_FLAT
from ._common import to_device


@wp.func
def at(f: wp.array3d(dtype=wp.float32), i: int, j: int, k: int) -> float:
    """f at (i, j, k), each index clamped to the grid (the border voxel stands for its missing neighbours)."""
    return f[
        wp.clamp(i, 0, f.shape[0] - 1),
        wp.clamp(j, 0, f.shape[1] - 1),
        wp.clamp(k, 0, f.shape[2] - 1),
    ]


@wp.func
def step_along(axis: int, sign: int) -> wp.vec3i:
    offset = wp.vec3i(0, 0, 0)
    offset[axis] = sign
    return offset


@wp.func
def ahead_of(f: wp.array3d(dtype=wp.float32), p: wp.vec3i, axis: int) -> float:
    """D+ along ``axis``."""
    q = p + step_along(axis, 1)
    return at(f, q[0], q[1], q[2]) - f[p[0], p[1], p[2]]


@wp.func
def behind_of(f: wp.array3d(dtype=wp.float32), p: wp.vec3i, axis: int) -> float:
    """D- along ``axis``."""
    q = p - step_along(axis, 1)
    return f[p[0], p[1], p[2]] - at(f, q[0], q[1], q[2])


@wp.func
def curvature_term(phi: wp.array3d(dtype=wp.float32), p: wp.vec3i) -> float:
    """kappa |grad phi| from central differences (0 where the gradient is flat)."""
    i = p[0]
    j = p[1]
    k = p[2]
    centre = phi[i, j, k]
    x = (at(phi, i + 1, j, k) - at(phi, i - 1, j, k)) * 0.5
    y = (at(phi, i, j + 1, k) - at(phi, i, j - 1, k)) * 0.5
    z = (at(phi, i, j, k + 1) - at(phi, i, j, k - 1)) * 0.5
    xx = at(phi, i + 1, j, k) - 2.0 * centre + at(phi, i - 1, j, k)
    yy = at(phi, i, j + 1, k) - 2.0 * centre + at(phi, i, j - 1, k)
    zz = at(phi, i, j, k + 1) - 2.0 * centre + at(phi, i, j, k - 1)
    xy = (
        at(phi, i + 1, j + 1, k) - at(phi, i + 1, j - 1, k) - at(phi, i - 1, j + 1, k) + at(phi, i - 1, j - 1, k)
    ) * 0.25
    xz = (
        at(phi, i + 1, j, k + 1) - at(phi, i + 1, j, k - 1) - at(phi, i - 1, j, k + 1) + at(phi, i - 1, j, k - 1)
    ) * 0.25
    yz = (
        at(phi, i, j + 1, k + 1) - at(phi, i, j + 1, k - 1) - at(phi, i, j - 1, k + 1) + at(phi, i, j - 1, k - 1)
    ) * 0.25
    numerator = x * x * (yy + zz) + y * y * (xx + zz) + z * z * (xx + yy) - 2.0 * (x * y * xy + x * z * xz + y * z * yz)
    squared = x * x + y * y + z * z
    if squared > LEVELSET_FLAT:
        return numerator / squared
    return 0.0


@wp.kernel
def levelset_step_kernel(
    phi: wp.array3d(dtype=wp.float32),
    rho: wp.array3d(dtype=wp.float32),
    density: wp.array3d(dtype=wp.float32),
    lower: wp.array3d(dtype=wp.float32),
    upper: wp.array3d(dtype=wp.float32),
    area_weight: float,
    band: float,
    dt: float,
    out: wp.array3d(dtype=wp.float32),
):
    i, j, k = wp.tid()
    p = wp.vec3i(i, j, k)
    value = phi[i, j, k]
    if wp.abs(value) < band:
        advection = float(0.0)
        grow = float(0.0)
        shrink = float(0.0)
        for axis in range(3):
            ahead = ahead_of(phi, p, axis)
            behind = behind_of(phi, p, axis)
            q = p + step_along(axis, 1)
            r = p - step_along(axis, 1)
            rho_axis = (at(rho, q[0], q[1], q[2]) - at(rho, r[0], r[1], r[2])) * 0.5
            if rho_axis < 0.0:
                advection += rho_axis * behind
            else:
                advection += rho_axis * ahead
            grow += wp.max(behind, 0.0) * wp.max(behind, 0.0) + wp.min(ahead, 0.0) * wp.min(ahead, 0.0)
            shrink += wp.min(behind, 0.0) * wp.min(behind, 0.0) + wp.max(ahead, 0.0) * wp.max(ahead, 0.0)
        outward = -density[i, j, k]
        carving = -(wp.max(outward, 0.0) * wp.sqrt(grow) + wp.min(outward, 0.0) * wp.sqrt(shrink))
        rate = area_weight * (rho[i, j, k] * curvature_term(phi, p) + advection) + carving
        value = value + dt * rate
    out[i, j, k] = wp.clamp(value, lower[i, j, k], upper[i, j, k])


@wp.kernel
def redistance_step_kernel(
    phi: wp.array3d(dtype=wp.float32),
    phi0: wp.array3d(dtype=wp.float32),
    dt: float,
    out: wp.array3d(dtype=wp.float32),
):
    i, j, k = wp.tid()
    p = wp.vec3i(i, j, k)
    value = phi[i, j, k]
    sign0 = phi0[i, j, k]
    outside = float(0.0)
    inside = float(0.0)
    steepest = float(0.0)
    near = sign0 == 0.0
    for axis in range(3):
        ahead = ahead_of(phi, p, axis)
        behind = behind_of(phi, p, axis)
        outside += wp.max(wp.max(behind, 0.0) * wp.max(behind, 0.0), wp.min(ahead, 0.0) * wp.min(ahead, 0.0))
        inside += wp.max(wp.min(behind, 0.0) * wp.min(behind, 0.0), wp.max(ahead, 0.0) * wp.max(ahead, 0.0))
        ahead0 = ahead_of(phi0, p, axis)
        behind0 = behind_of(phi0, p, axis)
        if sign0 * (sign0 + ahead0) < 0.0 or sign0 * (sign0 - behind0) < 0.0:
            near = True
        slope = wp.max(wp.max(wp.abs(ahead0 + behind0) * 0.5, wp.abs(ahead0)), wp.abs(behind0))
        steepest += slope * slope
    if near:
        distance = sign0 / wp.max(wp.sqrt(steepest), LEVELSET_FLAT)
        out[i, j, k] = value - dt * (wp.sign(sign0) * wp.abs(value) - distance)
    else:
        gradient = float(0.0)
        if sign0 > 0.0:
            gradient = wp.sqrt(outside)
        elif sign0 < 0.0:
            gradient = wp.sqrt(inside)
        out[i, j, k] = value - dt * sign0 / wp.sqrt(sign0 * sign0 + 1.0) * (gradient - 1.0)


def levelset_step(phi, rho, density, lower, upper, area_weight, band, dt, *, device="cpu"):
    out = wp.empty(phi.shape, dtype=wp.float32, device=device)
    inputs = [to_device(a, wp.float32, device) for a in (phi, rho, density, lower, upper)]
    inputs += [float(area_weight), float(band), float(dt)]
    wp.launch(levelset_step_kernel, dim=phi.shape, inputs=inputs, outputs=[out], device=device)
    return out.numpy()


def redistance_step(phi, phi0, dt, *, device="cpu"):
    out = wp.empty(phi.shape, dtype=wp.float32, device=device)
    inputs = [to_device(phi, wp.float32, device), to_device(phi0, wp.float32, device), float(dt)]
    wp.launch(redistance_step_kernel, dim=phi.shape, inputs=inputs, outputs=[out], device=device)
    return out.numpy()
