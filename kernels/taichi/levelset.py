"""Level-set evolution kernels (Taichi, float32): the photo-consistency flow's explicit step and one redistancing
iteration, one iteration per voxel.

Contract: ``ibmgpu.kernels.numpy.levelset``.
"""

import numpy as np
import taichi as ti

from ..contract import LEVELSET_FLAT


@ti.func
def at(f: ti.template(), p: ti.math.ivec3) -> ti.f32:
    """f at p, each index clamped to the grid (the border voxel stands for its missing neighbours)."""
    q = ti.math.clamp(p, 0, ti.math.ivec3(f.shape[0] - 1, f.shape[1] - 1, f.shape[2] - 1))
    return f[q]


@ti.func
def unit(axis: ti.i32) -> ti.math.ivec3:
    offset = ti.math.ivec3(0, 0, 0)
    offset[axis] = 1
    return offset


@ti.func
def curvature_term(phi: ti.template(), p: ti.math.ivec3) -> ti.f32:
    """kappa |grad phi| from central differences (0 where the gradient is flat)."""
    ex, ey, ez = ti.math.ivec3(1, 0, 0), ti.math.ivec3(0, 1, 0), ti.math.ivec3(0, 0, 1)
    centre = phi[p]
    x = (at(phi, p + ex) - at(phi, p - ex)) * 0.5
    y = (at(phi, p + ey) - at(phi, p - ey)) * 0.5
    z = (at(phi, p + ez) - at(phi, p - ez)) * 0.5
    xx = at(phi, p + ex) - 2.0 * centre + at(phi, p - ex)
    yy = at(phi, p + ey) - 2.0 * centre + at(phi, p - ey)
    zz = at(phi, p + ez) - 2.0 * centre + at(phi, p - ez)
    xy = (at(phi, p + ex + ey) - at(phi, p + ex - ey) - at(phi, p - ex + ey) + at(phi, p - ex - ey)) * 0.25
    xz = (at(phi, p + ex + ez) - at(phi, p + ex - ez) - at(phi, p - ex + ez) + at(phi, p - ex - ez)) * 0.25
    yz = (at(phi, p + ey + ez) - at(phi, p + ey - ez) - at(phi, p - ey + ez) + at(phi, p - ey - ez)) * 0.25
    numerator = x * x * (yy + zz) + y * y * (xx + zz) + z * z * (xx + yy) - 2.0 * (x * y * xy + x * z * xz + y * z * yz)
    squared = x * x + y * y + z * z
    result = 0.0
    if squared > LEVELSET_FLAT:
        result = numerator / squared
    return result


@ti.kernel
def levelset_step_kernel(
    phi: ti.types.ndarray(dtype=ti.f32, ndim=3),
    rho: ti.types.ndarray(dtype=ti.f32, ndim=3),
    density: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lower: ti.types.ndarray(dtype=ti.f32, ndim=3),
    upper: ti.types.ndarray(dtype=ti.f32, ndim=3),
    area_weight: ti.f32,
    band: ti.f32,
    dt: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    for i, j, k in ti.ndrange(phi.shape[0], phi.shape[1], phi.shape[2]):
        p = ti.math.ivec3(i, j, k)
        value = phi[p]
        if ti.abs(value) < band:
            advection, grow, shrink = 0.0, 0.0, 0.0
            for axis in ti.static(range(3)):
                ahead = at(phi, p + unit(axis)) - value
                behind = value - at(phi, p - unit(axis))
                rho_axis = (at(rho, p + unit(axis)) - at(rho, p - unit(axis))) * 0.5
                advection += rho_axis * (behind if rho_axis < 0.0 else ahead)
                grow += ti.max(behind, 0.0) ** 2 + ti.min(ahead, 0.0) ** 2
                shrink += ti.min(behind, 0.0) ** 2 + ti.max(ahead, 0.0) ** 2
            outward = -density[p]
            carving = -(ti.max(outward, 0.0) * ti.sqrt(grow) + ti.min(outward, 0.0) * ti.sqrt(shrink))
            rate = area_weight * (rho[p] * curvature_term(phi, p) + advection) + carving
            value = value + dt * rate
        out[p] = ti.math.clamp(value, lower[p], upper[p])


@ti.kernel
def redistance_step_kernel(
    phi: ti.types.ndarray(dtype=ti.f32, ndim=3),
    phi0: ti.types.ndarray(dtype=ti.f32, ndim=3),
    dt: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    for i, j, k in ti.ndrange(phi.shape[0], phi.shape[1], phi.shape[2]):
        p = ti.math.ivec3(i, j, k)
        value, sign0 = phi[p], phi0[p]
        outside, inside, steepest = 0.0, 0.0, 0.0
        near = sign0 == 0.0
        for axis in ti.static(range(3)):
            ahead = at(phi, p + unit(axis)) - value
            behind = value - at(phi, p - unit(axis))
            outside += ti.max(ti.max(behind, 0.0) ** 2, ti.min(ahead, 0.0) ** 2)
            inside += ti.max(ti.min(behind, 0.0) ** 2, ti.max(ahead, 0.0) ** 2)
            ahead0 = at(phi0, p + unit(axis)) - sign0
            behind0 = sign0 - at(phi0, p - unit(axis))
            if sign0 * (sign0 + ahead0) < 0.0 or sign0 * (sign0 - behind0) < 0.0:
                near = True
            slope = ti.max(ti.max(ti.abs(ahead0 + behind0) * 0.5, ti.abs(ahead0)), ti.abs(behind0))
            steepest += slope * slope
        if near:
            distance = sign0 / ti.max(ti.sqrt(steepest), LEVELSET_FLAT)
            out[p] = value - dt * (ti.math.sign(sign0) * ti.abs(value) - distance)
        else:
            gradient = 0.0
            if sign0 > 0.0:
                gradient = ti.sqrt(outside)
            elif sign0 < 0.0:
                gradient = ti.sqrt(inside)
            out[p] = value - dt * sign0 / ti.sqrt(sign0 * sign0 + 1.0) * (gradient - 1.0)


def _field(array):
    return np.ascontiguousarray(array, np.float32)


def levelset_step(phi, rho, density, lower, upper, area_weight, band, dt, *, device="cpu"):
    out = np.empty(phi.shape, np.float32)
    levelset_step_kernel(
        _field(phi), _field(rho), _field(density), _field(lower), _field(upper), area_weight, band, dt, out
    )
    return out


def redistance_step(phi, phi0, dt, *, device="cpu"):
    out = np.empty(phi.shape, np.float32)
    redistance_step_kernel(_field(phi), _field(phi0), dt, out)
    return out
