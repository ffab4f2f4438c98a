"""Level-set surface evolution reference, float64: one explicit step of the photo-consistency flow, one
redistancing iteration.

Everything is in voxel units (index space, h = 1); ``phi`` (nx, ny, nz) is a signed distance, negative inside.
A neighbour off the grid is the border voxel itself (indices clamped per axis), in every difference below. With
``D+ = phi[p + e] - phi[p]``, ``D- = phi[p] - phi[p - e]`` and ``D0 = (D+ + D-) / 2`` along each axis, all three
backends share this contract (module ``levelset``, same names and arguments):

- ``levelset_step(phi, rho, density, lower, upper, area_weight, band, dt)``: one forward-Euler step of
  Faugeras & Keriven's flow of ``E = area_weight * integral of rho dA + integral of density dV`` (the surface
  weighted by the photo-consistency cost ``rho`` (nx, ny, nz), 0 where the views agree; the solid's volume by the
  signed ``density`` (nx, ny, nz): positive where matter costs, negative where it pays):
  ``phi_t = area_weight * (rho * kappa |grad phi| + grad rho . grad phi) + density |grad phi|``, i.e. the surface
  moves along its normal with speed ``-(area_weight * (rho * kappa + grad rho . n) + density)`` (outward
  positive). ``kappa |grad phi|`` (kappa = div(grad phi / |grad phi|), twice the mean curvature) is ``[sum over
  axes a of phi_a^2 (sum of the other two second differences) - 2 sum over pairs phi_a phi_b phi_ab] /
  |grad phi|^2`` from central differences (0 where ``|grad phi|^2 <= LEVELSET_FLAT``); ``grad rho`` is central;
  ``grad rho . grad phi`` is upwind (the advection velocity is ``-area_weight grad rho``: ``D-`` along an axis
  where ``rho_a < 0``, else ``D+``); ``density |grad phi|`` is Osher & Sethian's Godunov gradient for the outward
  speed ``F = -density``: ``sqrt(sum max(D-, 0)^2 + min(D+, 0)^2)`` where F > 0, ``sqrt(sum min(D-, 0)^2 +
  max(D+, 0)^2)`` where F < 0. Only voxels with ``|phi| < band`` change; every voxel is then clamped to
  ``[lower, upper]`` (nx, ny, nz): the surface stays between two bounding surfaces. Returns the new phi.
- ``redistance_step(phi, phi0, dt)``: one iteration of Sussman, Smereka & Osher's ``phi_t = S(phi0) (1 -
  |grad phi|)`` with ``S = phi0 / sqrt(phi0^2 + 1)`` and the Godunov gradient (``max(max(D-, 0)^2, min(D+, 0)^2)``
  per axis where phi0 > 0, ``max(min(D-, 0)^2, max(D+, 0)^2)`` where phi0 < 0), and Russo & Smereka's subcell fix
  so the zero set of ``phi0`` stays where it is: a voxel with a 6-neighbour of the other sign of phi0 (or phi0 = 0)
  is set towards its distance ``d = phi0 / |grad phi0|``, ``phi - dt (sign(phi0) |phi| - d)``, where
  ``|grad phi0|`` takes per axis the largest of ``|D0|``, ``|D+|``, ``|D-|`` of phi0 (at least
  ``LEVELSET_FLAT``). Returns the new phi.
"""

import numpy as np

from ..contract import LEVELSET_FLAT

AXES = range(3)


def _neighbour(padded, offset):
    """The (nx, ny, nz) values at p + offset of an edge-padded (by one) array."""
    return padded[tuple(slice(1 + o, padded.shape[a] - 1 + o) for a, o in enumerate(offset))]


def _unit(axis, sign=1):
    offset = [0, 0, 0]
    offset[axis] = sign
    return offset


def _one_sided(phi):
    """(D+, D-) per axis: two lists of three (nx, ny, nz) arrays."""
    padded = np.pad(phi, 1, mode="edge")
    ahead = [_neighbour(padded, _unit(a)) - phi for a in AXES]
    behind = [phi - _neighbour(padded, _unit(a, -1)) for a in AXES]
    return ahead, behind


def curvature_term(phi):
    """kappa |grad phi| from central differences (0 where the gradient is flat)."""
    padded = np.pad(phi, 1, mode="edge")
    first = [(_neighbour(padded, _unit(a)) - _neighbour(padded, _unit(a, -1))) / 2 for a in AXES]
    second = [_neighbour(padded, _unit(a)) - 2 * phi + _neighbour(padded, _unit(a, -1)) for a in AXES]
    numerator = np.zeros_like(phi)
    for a in AXES:
        numerator += first[a] ** 2 * sum(second[b] for b in AXES if b != a)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        plus_plus = [0, 0, 0]
        plus_plus[a], plus_plus[b] = 1, 1
        plus_minus = [0, 0, 0]
        plus_minus[a], plus_minus[b] = 1, -1
        cross = (
            _neighbour(padded, plus_plus)
            - _neighbour(padded, plus_minus)
            - _neighbour(padded, [-o for o in plus_minus])
            + _neighbour(padded, [-o for o in plus_plus])
        ) / 4
        numerator -= 2 * first[a] * first[b] * cross
    squared = sum(f**2 for f in first)
    return np.where(squared > LEVELSET_FLAT, numerator / np.where(squared > LEVELSET_FLAT, squared, 1.0), 0.0)


def levelset_step(phi, rho, density, lower, upper, area_weight, band, dt, *, device="cpu"):
    """One explicit step of the photo-consistency flow: the new (nx, ny, nz) float64 phi."""
    phi, rho = np.asarray(phi, np.float64), np.asarray(rho, np.float64)
    ahead, behind = _one_sided(phi)
    padded_rho = np.pad(rho, 1, mode="edge")
    advection = np.zeros_like(phi)
    for a in AXES:
        rho_a = (_neighbour(padded_rho, _unit(a)) - _neighbour(padded_rho, _unit(a, -1))) / 2
        advection += rho_a * np.where(rho_a < 0, behind[a], ahead[a])
    outward = -np.asarray(density, np.float64)  # the volume term's outward speed F
    grow = np.sqrt(sum(np.maximum(behind[a], 0) ** 2 + np.minimum(ahead[a], 0) ** 2 for a in AXES))
    shrink = np.sqrt(sum(np.minimum(behind[a], 0) ** 2 + np.maximum(ahead[a], 0) ** 2 for a in AXES))
    carving = -(np.maximum(outward, 0) * grow + np.minimum(outward, 0) * shrink)
    rate = area_weight * (rho * curvature_term(phi) + advection) + carving
    moved = np.where(np.abs(phi) < band, phi + dt * rate, phi)
    return np.clip(moved, np.asarray(lower, np.float64), np.asarray(upper, np.float64))


def redistance_step(phi, phi0, dt, *, device="cpu"):
    """One iteration of the redistancing PDE with the subcell fix: the new (nx, ny, nz) float64 phi."""
    phi, phi0 = np.asarray(phi, np.float64), np.asarray(phi0, np.float64)
    ahead, behind = _one_sided(phi)
    ahead0, behind0 = _one_sided(phi0)
    outside = sum(np.maximum(np.maximum(behind[a], 0) ** 2, np.minimum(ahead[a], 0) ** 2) for a in AXES)
    inside = sum(np.maximum(np.minimum(behind[a], 0) ** 2, np.maximum(ahead[a], 0) ** 2) for a in AXES)
    gradient = np.sqrt(np.where(phi0 > 0, outside, np.where(phi0 < 0, inside, 0.0)))
    sign = phi0 / np.sqrt(phi0**2 + 1.0)
    updated = phi - dt * sign * (gradient - 1.0)
    # the voxels next to the zero set: 6-neighbours of the other sign (phi0 * neighbour < 0), or phi0 = 0
    near = phi0 == 0
    steepest = np.zeros_like(phi0)
    for a in AXES:
        near |= (phi0 * (phi0 + ahead0[a]) < 0) | (phi0 * (phi0 - behind0[a]) < 0)
        central = np.abs(ahead0[a] + behind0[a]) / 2
        steepest += np.maximum(np.maximum(central, np.abs(ahead0[a])), np.abs(behind0[a])) ** 2
    distance = phi0 / np.maximum(np.sqrt(steepest), LEVELSET_FLAT)
    fixed = phi - dt * (np.sign(phi0) * np.abs(phi) - distance)
    return np.where(near, fixed, updated)
