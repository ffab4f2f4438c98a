"""Descriptor matching kernel (Warp): brute force, one thread per query descriptor over every train descriptor,
keeping the best two. Contract: ``ibmgpu.kernels.numpy.matching``; float32 squared differences.

A thread takes the train rows ``MATCH_BLOCK`` at a time: each query value it loads serves that many rows, whose
partial sums stay in registers (a vector Warp unrolls). On this 2-core CPU 16 rows ran 2.7x faster than one at a
time (31.8 against 11.9 Mpairs/s for 4 and 4.4 for 1, 1k x 1k x 128); Warp unrolls loops up to 16
(``wp.config.max_unroll``). On CUDA the threads of a warp read the same train value at once (one broadcast load).
"""

import numpy as np
import warp as wp

from ..contract import NO_MATCH
from ._common import to_device

MATCH_BLOCK = 16  # train rows per step of a thread
block_sums = wp.types.vector(length=MATCH_BLOCK, dtype=wp.float32)


@wp.func
def keep_two(distance: float, j: int, best: wp.vec2, nearest: wp.vec2i):
    """(best, nearest) after train row ``j`` at ``distance``: strict comparisons, so ties keep the lower index."""
    if distance < best[0]:
        return wp.vec2(distance, best[0]), wp.vec2i(j, nearest[0])
    if distance < best[1]:
        return wp.vec2(best[0], distance), wp.vec2i(nearest[0], j)
    return best, nearest


@wp.kernel
def match_kernel(
    query: wp.array2d(dtype=wp.float32),
    train: wp.array2d(dtype=wp.float32),
    indices: wp.array2d(dtype=wp.int32),
    distances: wp.array2d(dtype=wp.float32),
):
    i = wp.tid()
    n_train = train.shape[0]
    n_dims = train.shape[1]
    best = wp.vec2(wp.inf, wp.inf)
    nearest = wp.vec2i(NO_MATCH, NO_MATCH)
    start = int(0)
    while start + MATCH_BLOCK <= n_train:
        sums = block_sums()
        for k in range(n_dims):
            q = query[i, k]
            for r in range(MATCH_BLOCK):
                difference = q - train[start + r, k]
                sums[r] = sums[r] + difference * difference
        for r in range(MATCH_BLOCK):
            best, nearest = keep_two(sums[r], start + r, best, nearest)
        start += MATCH_BLOCK
    for j in range(start, n_train):
        distance = float(0.0)
        for k in range(n_dims):
            difference = query[i, k] - train[j, k]
            distance += difference * difference
        best, nearest = keep_two(distance, j, best, nearest)
    indices[i, 0] = nearest[0]
    indices[i, 1] = nearest[1]
    distances[i, 0] = best[0]
    distances[i, 1] = best[1]


def match_descriptors(query, train, *, device="cpu"):
    n = len(query)
    if n == 0 or len(train) == 0:  # no launch: nothing to search (or no one asking)
        return np.full((n, 2), NO_MATCH, np.int32), np.full((n, 2), np.inf, np.float32)
    indices = wp.empty((n, 2), dtype=wp.int32, device=device)
    distances = wp.empty((n, 2), dtype=wp.float32, device=device)
    wp.launch(
        match_kernel,
        dim=n,
        inputs=[to_device(query, wp.float32, device), to_device(train, wp.float32, device)],
        outputs=[indices, distances],
        device=device,
    )
    return indices.numpy(), distances.numpy()
