"""The transfer kernel of the livor solver: sparse edge products limited by the receivers' space.

Every transfer (pooling 5.3-5.5, the fixation leak 5.11-5.14) is two CSR products over the
edge network; receivers that would overflow take exactly their space and refuse the rest
(computed on the few edges into them), so haemoglobin is conserved to rounding.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse._sparsetools import csr_matvec as _csr_matvec

# Self weight of a transfer that keeps nothing at the sender: it only changes the share of a
# node whose receivers have (almost) no space, so that such a node sends nothing [1].
NO_SELF_WEIGHT = 1e-300


def transfer(
    W: sp.csr_matrix,
    WT: sp.csr_matrix,
    out: np.ndarray,
    preference: np.ndarray,
    space: np.ndarray,
    self_weight: float,
    work: list[np.ndarray],
):
    """Move up to ``out[i]`` from each node i to nodes j along the edges of ``W``.

    Node i sends to j in proportion to ``W[i, j] * preference[j]``; a self weight (> 0) keeps
    a share at i (:data:`NO_SELF_WEIGHT`: none, except all of ``out[i]`` when no receiver of i
    has space). Node j takes at most ``space[j]`` in total. Two sparse products; receivers that
    would overflow take exactly their space and refuse the rest, which their senders keep
    (computed on the few edges into those receivers only). ``work``: >= 5 scratch arrays. Returns
    (inflow, outflow) per node, views of ``work`` valid until the next call; their totals agree
    to rounding.
    """
    edge_total, share, inflow, outflow, flag = work[0], work[1], work[2], work[3], work[4]
    flag = flag.view(bool)[: len(out)]
    matvec(W, preference, edge_total)
    np.add(edge_total, self_weight, out=share)  # weights, preferences >= 0: share finite
    np.divide(out, share, out=share)
    matvec(WT, share, inflow)
    inflow *= preference
    np.multiply(share, edge_total, out=outflow)
    if not np.greater(inflow, space, out=flag).any():
        return inflow, outflow
    receivers = np.flatnonzero(flag)
    # Receiver j takes space_j of inflow_j: each sender i keeps W_ij share_i refused_j.
    refused = preference[receivers] * (1.0 - space[receivers] / inflow[receivers])
    entries, owner = row_entries(WT.indptr, receivers)
    senders = WT.indices[entries]
    kept = np.bincount(senders, WT.data[entries] * refused[owner], minlength=len(out))
    outflow -= np.multiply(share, kept, out=kept)
    inflow[receivers] = space[receivers]
    return inflow, outflow


def row_entries(indptr: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the CSR entries of ``rows`` and, per entry, its position in ``rows``."""
    count = indptr[rows + 1] - indptr[rows]
    owner = np.repeat(np.arange(len(rows)), count)
    first = np.repeat(indptr[rows] - np.cumsum(count) + count, count)
    return first + np.arange(len(owner)), owner


def matvec(A: sp.csr_matrix, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y = A @ x`` into ``y`` (scipy's own CSR kernel, so bitwise equal to ``A @ x``)."""
    y.fill(0.0)
    _csr_matvec(A.shape[0], A.shape[1], A.indptr, A.indices, A.data, x, y)
    return y


def pair_matrix(rows, cols, weights, n) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(W, W^T) CSR for directed edge weights; zero weights (e.g. a node's longest edge in
    5.14) are left out, so the products skip them."""
    keep = weights != 0
    W = sp.csr_matrix((weights[keep], (rows[keep], cols[keep])), shape=(n, n))
    return W, W.T.tocsr()
