"""Shrinkage of the flesh volume as it loses water (F17 6.5, DESIGN 3.2).

The moisture sets a volumetric shrinkage coefficient ``S_v`` per tet (6.94-6.97, with the
porosity at 0, :class:`~decaysim.solvers.moisture.TissueWater`) and with it a shrinkage strain
``eps_ml = (S_v^(1/3) - 1) I`` (6.98, isotropic, ``gamma = 1``). The thesis integrates the
warped linear elasticity of 6.84-6.101 dynamically with implicit Euler and CG. The process is
quasi-static over days, so here each step moves to (towards) the equilibrium instead, with
projective dynamics (Bouaziz et al. 2014) on shrinking rest shapes:

    E(x) = sum_e V_e (|F_e - s_e R_e|^2 + w_v |F_e - P_v(F_e)|^2),   s_e = S_v^(1/3),

where ``R_e`` is the rotation of the deformation gradient ``F_e`` (the stiffness-warping
rotation of 6.85-6.93, extracted by the warm-started method of Mueller et al. 2016 instead of a
polar decomposition per step) and ``P_v`` scales ``F_e`` to the target volume
``det = S_v``, so the volume follows the water loss even where bones restrain the shape. Every
local-global iteration costs one batched 3x3 update and one solve with the same matrix
``sum_e V_e G_e^T G_e`` (a Laplacian, shared by x, y, z), factorised once. Nodes of bone tets
are fixed (the bones stay rigid and in place).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..backend import drjit
from ..config import validate_ranges
from .moisture import TetLaplacianAssembly, TissueWater, averaging_operator


UNTANGLE_ITERATIONS = 32
"""Extra local-global iterations a step may take while some tet is inverted [1]."""


@dataclass(frozen=True)
class ShrinkageParams:
    """Volume deformation parameters (F17 6.5), validated on creation.

    Attributes:
        tissue: the fresh-tissue water and shrinkage law, the same as the moisture solver's.
        volume_weight: w_v, weight of the target-volume term against the shape term [1].
        iterations: local-global iterations per step (warm-started from the last step).
    """

    tissue: TissueWater = field(default_factory=TissueWater)
    volume_weight: float = 100.0
    iterations: int = 4

    RANGES: ClassVar[dict] = {
        "volume_weight": (0.0, 1e4, "1", True),
        "iterations": (1, 100, "iterations", True),
    }

    def __post_init__(self):
        validate_ranges(self)
        if int(self.iterations) != self.iterations:
            raise ValueError(f"iterations = {self.iterations!r} must be an integer")


def rotation_update(F: np.ndarray, R: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Rotations (m, 3, 3) closer to the rotational part of ``F`` (m, 3, 3), from ``R``.

    Mueller et al. (2016), "A robust method to extract the rotational part of deformations":
    rotate ``R`` about ``omega = sum_k r_k x f_k / |sum_k r_k . f_k|`` (columns ``r_k``,
    ``f_k``) by ``|omega|``. Warm-started it converges to the polar rotation within a few
    iterations and, unlike a polar decomposition, never flips for inverted ``F``. One fused
    Dr.Jit LLVM kernel in double precision over all tets (DESIGN 5: compiled batched rotations
    are ~7x faster than numpy here).
    """
    dr = drjit()
    Float = dr.llvm.Float64
    f = [Float(np.ascontiguousarray(F[:, i, j])) for i in range(3) for j in range(3)]
    r = [Float(np.ascontiguousarray(R[:, i, j])) for i in range(3) for j in range(3)]
    for _ in range(iterations):
        wx, wy, wz, dot = Float(0.0), Float(0.0), Float(0.0), Float(0.0)
        for k in range(3):
            (r0, r1, r2), (f0, f1, f2) = (r[k], r[3 + k], r[6 + k]), (f[k], f[3 + k], f[6 + k])
            wx, wy, wz = wx + (r1 * f2 - r2 * f1), wy + (r2 * f0 - r0 * f2), wz + (r0 * f1 - r1 * f0)
            dot = dot + (r0 * f0 + r1 * f1 + r2 * f2)
        inv = 1.0 / (dr.abs(dot) + 1e-12)
        wx, wy, wz = wx * inv, wy * inv, wz * inv
        angle = dr.sqrt(wx * wx + wy * wy + wz * wz)
        inv_angle = 1.0 / dr.maximum(angle, 1e-300)
        ax, ay, az = wx * inv_angle, wy * inv_angle, wz * inv_angle
        c, s = dr.cos(angle), dr.sin(angle)
        t = 1.0 - c
        Q = [c + t * ax * ax, t * ax * ay - s * az, t * ax * az + s * ay,        # Rodrigues
             t * ay * ax + s * az, c + t * ay * ay, t * ay * az - s * ax,
             t * az * ax - s * ay, t * az * ay + s * ax, c + t * az * az]
        r = [Q[3 * i] * r[j] + Q[3 * i + 1] * r[3 + j] + Q[3 * i + 2] * r[6 + j]
             for i in range(3) for j in range(3)]
        dr.eval(r)  # one cached kernel per iteration
    return np.stack([np.asarray(x) for x in r], axis=1).reshape(-1, 3, 3)


def determinant(F: np.ndarray) -> np.ndarray:
    """(m,) determinants of (m, 3, 3) matrices (explicit cofactor expansion)."""
    return (F[:, 0, 0] * (F[:, 1, 1] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 1])
            - F[:, 0, 1] * (F[:, 1, 0] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 0])
            + F[:, 0, 2] * (F[:, 1, 0] * F[:, 2, 1] - F[:, 1, 1] * F[:, 2, 0]))


class Shrinkage:
    """Quasi-static shrinkage of the flesh from its moisture loss (F17 6.5.2-6.5.4, 6.94-6.101).

    Reads ``state.node_moisture`` (n,) [1], ``state.node_position`` (n, 3) [m] (``None``: the
    rest positions) and ``state.tet_rotation`` (m, 3, 3) [1]; writes ``node_position`` and
    ``tet_rotation`` (the warm start of the next polar decompositions, so a resumed run is
    identical). Does not advance ``state.time``.

    Args:
        body: the :class:`~decaysim.body.LayeredBody`.
        params: :class:`ShrinkageParams`.
    """

    def __init__(self, body, *, params: ShrinkageParams | None = None):
        self.body = body
        self.params = params or ShrinkageParams()
        n = body.n_nodes
        self.tets = body.tets[~body.tet_is_bone]
        assembly = TetLaplacianAssembly(body.tet_nodes, self.tets)
        self.gradients, self.volumes = assembly.gradients, assembly.volumes
        self.fixed = np.zeros(n, dtype=bool)
        self.fixed[body.tets[body.tet_is_bone].ravel()] = True
        self.fixed[np.setdiff1d(np.arange(n), self.tets.ravel())] = True
        self.free = np.flatnonzero(~self.fixed)
        L = assembly.assemble(1.0).tocsc()
        L_ff = L[self.free][:, self.free]
        if not self.fixed.any():   # no bone: pin the drift with a tiny anchor to the last state
            self._anchor = 1e-9 * L_ff.diagonal().mean()
            L_ff = L_ff + self._anchor * sp.identity(len(self.free), format="csc")
        else:
            self._anchor = 0.0
        # Symmetric positive definite: a symmetric ordering halves SuperLU's fill (and solve time).
        self._factor = splu(L_ff.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True})
        self._L_fb = L[self.free][:, np.flatnonzero(self.fixed)].tocsr()
        m = len(self.tets)
        # B (3m, n): (B x)[3e + b, a] = sum_i x_ia dN_i/dx_b = F_e[a, b]; B^T gives the forces.
        self._B = sp.csr_matrix((self.gradients.transpose(0, 2, 1).ravel(),
                                 (np.repeat(np.arange(3 * m), 4), np.repeat(self.tets, 3, axis=0).ravel())),
                                shape=(3 * m, n))
        self._BT_free = (self._B.T.tocsr() @ sp.diags(np.repeat(self.volumes, 3)))[self.free].tocsr()
        self.tet_mean = averaging_operator(self.tets, n)
        self.flesh_tets = np.flatnonzero(~body.tet_is_bone)

    def initialise(self, state) -> None:
        """Undeformed volume (unless a previous phase moved it) and identity tet rotations."""
        if state.node_position is None:
            state.node_position = self.body.tet_nodes.copy()
        if state.tet_rotation is None:
            state.tet_rotation = np.broadcast_to(np.eye(3), (len(self.body.tets), 3, 3)).copy()

    def deformation_gradients(self, positions: np.ndarray) -> np.ndarray:
        """(m, 3, 3) deformation gradients F = sum_i x_i grad N_i^T of the flesh tets."""
        return np.ascontiguousarray((self._B @ positions).reshape(-1, 3, 3).transpose(0, 2, 1))

    def target_volume_ratio(self, state) -> np.ndarray:
        """(m,) S_v of each flesh tet from the moisture at its nodes (6.95)."""
        return self.params.tissue.volume_ratio(self.tet_mean @ state.node_moisture)

    def step(self, state, dt: float | None = None) -> None:
        """Move ``state.node_position`` towards the equilibrium for the current moisture.

        ``dt`` is accepted for the common solver interface; the equilibrium does not depend on it.
        """
        if state.node_moisture is None:
            raise ValueError("state has no moisture: initialise it with MoistureDiffusion first")
        x = (self.body.tet_nodes if state.node_position is None else state.node_position).copy()
        ratio = self.target_volume_ratio(state)
        scale = np.cbrt(ratio)[:, None, None]
        w_v = self.params.volume_weight
        fixed_load = self._L_fb @ x[self.fixed]
        if state.tet_rotation is None:
            raise ValueError("state has no tet rotations: call Shrinkage.initialise(state) first")
        rotations = state.tet_rotation[self.flesh_tets]
        iteration, limit = 0, int(self.params.iterations)
        while iteration < limit:
            iteration += 1
            F = self.deformation_gradients(x)
            rotations = rotation_update(F, rotations)
            shape_target = scale * rotations
            det = determinant(F)
            volume_target = np.where((det > 0)[:, None, None],
                                     F * np.cbrt(ratio / np.maximum(det, 1e-300))[:, None, None],
                                     shape_target)
            P = (shape_target + w_v * volume_target) / (1.0 + w_v)
            rhs = self._BT_free @ P.transpose(0, 2, 1).reshape(-1, 3) - fixed_load
            x[self.free] = self._factor.solve(rhs + self._anchor * x[self.free])
            if iteration == limit and limit < self.params.iterations + UNTANGLE_ITERATIONS \
                    and (determinant(self.deformation_gradients(x)) <= 0).any():
                limit += 1   # an inverted tet: iterate on (its target is its rotated rest shape)
        state.node_position = x
        state.tet_rotation = state.tet_rotation.copy()
        state.tet_rotation[self.flesh_tets] = rotations

    def flesh_volume(self, positions: np.ndarray) -> float:
        """Total deformed volume of the flesh tets [m^3]."""
        return float(determinant(self.deformation_gradients(positions)) @ self.volumes)
