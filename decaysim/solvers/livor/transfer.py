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


# The six edges (a, b) of a tetrahedron, by local node index.
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def dual_face_vectors(nodes: np.ndarray, tets: np.ndarray):
    """Area vectors of the median-dual faces between the nodes of a tet mesh.

    In a tet of volume V with barycentric gradients g_k, the dual face between nodes a and b
    (through the edge midpoint, the two face centroids and the centroid) has the area vector
    S_ab = V (g_b - g_a) / 4, pointing from a's cell into b's; summed over the tets around an
    edge it closes every interior node's cell (sum_b S_ab = 0), so a uniform flow has no
    divergence (the finite-volume form of the lumped P1 advection operator).

    Args:
        nodes: node positions [m], shape (n, 3).
        tets: node indices of the tets, shape (m, 4).

    Returns:
        ``(src, dst, S)``: both directions of every edge, shapes (k,), (k,) and (k, 3) [m^2],
        ``S[dst->src] = -S[src->dst]``, sorted by (src, dst).
    """
    x = nodes[tets]
    D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    inverse = np.linalg.inv(D)  # rows: gradients of barycentric coordinates 1..3
    grads = np.concatenate([-inverse.sum(axis=1, keepdims=True), inverse], axis=1)
    volume = np.abs(np.linalg.det(D)) / 6.0
    a, b = _TET_EDGES[:, 0], _TET_EDGES[:, 1]
    vec = (volume[:, None, None] / 4.0) * (grads[:, b] - grads[:, a])  # (m, 6, 3)
    src = np.concatenate([tets[:, a].ravel(), tets[:, b].ravel()])
    dst = np.concatenate([tets[:, b].ravel(), tets[:, a].ravel()])
    vec = np.concatenate([vec.reshape(-1, 3), -vec.reshape(-1, 3)])
    n = len(nodes)
    key = src.astype(np.int64) * n + dst
    unique, inverse_key = np.unique(key, return_inverse=True)
    summed = np.stack([np.bincount(inverse_key, vec[:, k], len(unique)) for k in range(3)], 1)
    return unique // n, unique % n, summed
