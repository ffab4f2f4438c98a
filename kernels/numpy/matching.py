"""Descriptor matching reference, float64: the two nearest train descriptors of every query descriptor.

All three backends share this contract (module ``matching``, same names and arguments):

- ``match_descriptors(query, train)``: ``query`` (N, D) float32, ``train`` (M, D) float32, any D >= 1 (128 for
  SIFT). Returns ``indices`` (N, 2) int32, the nearest and second-nearest train row of each query by squared L2
  distance, ties to the lower train index, and ``distances`` (N, 2) float32, those squared distances. Where
  M < 2 the missing neighbour is ``NO_MATCH`` (``kernels/contract.py``) with distance +inf (M = 0: both).

The compiled backends accumulate ``sum (q_k - t_k)^2`` in float32, one query per thread over all train rows: the
differences keep the relative error of a distance at a few float32 ulps times D at worst, whatever the
descriptors' norms.

This reference forms ``|q|^2 + |t|^2 - 2 q . t`` in float64 with one matrix product per tile of queries (BLAS:
the only way a reference stays usable at 16k x 16k), ranking by ``|t|^2 - 2 q . t`` and adding ``|q|^2`` to the
two chosen, clamped at 0. Each product of two float32 values is exact in
float64 (24 + 24 bits < 53), so the error of a distance is a few float64 roundings of the sums, about
``D * 1.1e-16 * (|q|^2 + |t|^2)``: 1e8 times below the float32 kernels' error on descriptors whose distances are
not tiny against their norms (SIFT's are not), so a parity test compares float32 against the truth. Integer-valued
descriptors (SIFT's uint8 values) are exact here and in float32 (``D * 255^2 < 2^24``), ties included.
"""

import numpy as np

from ..contract import NO_MATCH

TILE_BYTES = 64 * 2**20  # float64 distance block of one tile of queries against all train rows


def match_descriptors(query, train, *, device="cpu"):
    """Nearest and second-nearest train rows: ``indices`` (N, 2) int32 and ``distances`` (N, 2) float32 squared
    L2 distances of ``query`` (N, D) against ``train`` (M, D) (module docstring)."""
    query = np.asarray(query, np.float64)
    train = np.asarray(train, np.float64)
    n, m = len(query), len(train)
    indices = np.full((n, 2), NO_MATCH, np.int32)
    distances = np.full((n, 2), np.inf, np.float32)
    if n == 0 or m == 0:
        return indices, distances
    train_norms = np.einsum("md,md->m", train, train)
    rows = np.arange(n)
    tile = max(1, TILE_BYTES // (8 * m))
    for start in range(0, n, tile):
        block = query[start : start + tile]
        # |t|^2 - 2 q . t ranks the train rows of a query as its squared distance does (|q|^2 is the row's constant,
        # added to the two chosen only): two in-place passes over the block instead of four
        partial = block @ train.T
        partial *= -2.0
        partial += train_norms[None, :]
        query_norms = np.einsum("nd,nd->n", block, block)
        here = rows[: len(block)]
        for column in range(min(m, 2)):
            nearest = np.argmin(partial, axis=1)  # the first of equal minima: ties to the lower index
            indices[start : start + len(block), column] = nearest
            distances[start : start + len(block), column] = np.maximum(partial[here, nearest] + query_norms, 0.0)
            partial[here, nearest] = np.inf
    return indices, distances
