"""Descriptor matching kernel (Taichi): brute force, one iteration of the parallel loop per query descriptor over
every train descriptor, keeping the best two. Contract: ``ibmgpu.kernels.numpy.matching``; float32 squared
differences.

An iteration takes the train rows ``MATCH_BLOCK`` at a time: each query value it loads serves that many rows,
whose partial sums stay in registers (``ti.static`` unrolls the block). On this 2-core CPU (2k x 2k x 128) 16 rows
ran at 40-77 Mpairs/s, 8 at 42-63, 4 at 31, 32 at 28 (noisy shared machine); 16 also suits Warp's kernel.
"""

import numpy as np
import taichi as ti

from ..contract import NO_MATCH

MATCH_BLOCK = 16  # train rows per step of an iteration
pair = ti.types.vector(2, ti.f32)
index_pair = ti.types.vector(2, ti.i32)


@ti.func
def keep_two(distance: ti.f32, j: ti.i32, best: pair, nearest: index_pair):
    """(best, nearest) after train row ``j`` at ``distance``: strict comparisons, so ties keep the lower index."""
    if distance < best[0]:
        best = pair(distance, best[0])
        nearest = index_pair(j, nearest[0])
    elif distance < best[1]:
        best[1] = distance
        nearest[1] = j
    return best, nearest


@ti.kernel
def match_kernel(
    query: ti.types.ndarray(dtype=ti.f32, ndim=2),
    train: ti.types.ndarray(dtype=ti.f32, ndim=2),
    indices: ti.types.ndarray(dtype=ti.i32, ndim=2),
    distances: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    n_train, n_dims = train.shape[0], train.shape[1]
    blocked = n_train // MATCH_BLOCK * MATCH_BLOCK
    for i in range(query.shape[0]):
        best = pair(ti.math.inf, ti.math.inf)
        nearest = index_pair(NO_MATCH, NO_MATCH)
        for block in range(n_train // MATCH_BLOCK):
            start = block * MATCH_BLOCK
            sums = ti.Vector([0.0] * MATCH_BLOCK, ti.f32)
            for k in range(n_dims):
                q = query[i, k]
                for r in ti.static(range(MATCH_BLOCK)):
                    difference = q - train[start + r, k]
                    sums[r] += difference * difference
            for r in ti.static(range(MATCH_BLOCK)):
                best, nearest = keep_two(sums[r], start + r, best, nearest)
        for j in range(blocked, n_train):
            distance = ti.f32(0.0)
            for k in range(n_dims):
                difference = query[i, k] - train[j, k]
                distance += difference * difference
            best, nearest = keep_two(distance, j, best, nearest)
        for c in ti.static(range(2)):
            indices[i, c] = nearest[c]
            distances[i, c] = best[c]


def match_descriptors(query, train, *, device="cpu"):
    n = len(query)
    indices = np.full((n, 2), NO_MATCH, np.int32)
    distances = np.full((n, 2), np.inf, np.float32)
    if n and len(train):  # no launch on empty arrays (nothing to search, or no one asking)
        match_kernel(
            np.ascontiguousarray(query, np.float32), np.ascontiguousarray(train, np.float32), indices, distances
        )
    return indices, distances
