"""Moisture diffusion in the flesh with an evaporation boundary (F17 6.4, DESIGN 3.2).

Linear tetrahedral FEM (F17 6.3, 6.45-6.53) on the flesh tets, implicit Euler (6.54-6.61):

    (M + dt (K(phi) + H(phi))) phi^{t+1} = M phi^t + dt f(phi),

with ``K`` the diffusion stiffness, ``H``/``f`` the evaporation (Robin) boundary of 6.42 and
``M`` the moisture capacity. Bone tets are left out, so bone nodes carry no moisture and bone
surfaces no flux. The coefficients are evaluated at the start of the step (semi-implicit), which
keeps every step one linear solve; the system changes with the moisture, so it is re-assembled
every step by one sparse product (:class:`TetLaplacianAssembly`) and solved by a Jacobi-
preconditioned conjugate gradient warm-started from the previous moisture (F17 uses CG too).

Deviations from F17, each for a stated reason:

* The FEM is Lagrangian: it lives on the rest mesh and the unknown is the moisture per *rest*
  volume, so the capacity ``M`` is constant and water is conserved exactly (the moisture lost
  equals the evaporated flux to the solver tolerance). The density change of 6.44,
  ``rho = rho_0 / S_v``, is what keeps the dry mass per rest volume constant; its geometric
  effect enters as the pull-back of an isotropic shrinkage ``s = S_v^(1/3)``: the diffusion
  path shortens (``D s``) and the evaporating area shrinks (``h_m s^2``).
* 6.48 omits the diffusion coefficient from ``K``; here ``K_ij = int D grad N_i . grad N_j``.
* 6.43, ``w = w_0 exp(-phi_0/phi)``, gives ``w_0/e`` for fresh tissue; it is written as
  ``D(phi) = D_0 exp(beta (1 - phi_0/phi))`` so ``D_0`` is the fresh-tissue diffusivity,
  ``beta = 1`` is F17 and ``beta = 0`` a constant diffusivity (the analytic test case).
* Contact (beyond F17, whose body evaporates through its whole surface): where the body lies on
  a support or something presses on it (:attr:`Conditions.pressures`), the air cannot take the
  water up, so each evaporating face's ``h_m`` is scaled by ``clip(d / falloff, 0, 1)``, ``d``
  the distance of its centre from the object and ``falloff`` the object's own (the factor by
  which livor lowers the capacity there, F17 5.9-5.10). A support without a height rests on
  the body's lowest point (of the deformed positions), so the supported side dries slower.
* Capacity and boundary matrices are lumped (row sums of 6.49/6.52). Tets with obtuse
  dihedral angles give positive off-diagonal stiffness entries, and with them over- and
  undershoots (seen: phi = 1.002 on a coarse mesh). When the consistent solution leaves
  [phi_e, phi_0], the step also solves the monotone system without those entries (an M-matrix:
  discrete maximum principle) and goes from it towards the consistent solution by edge fluxes
  limited to stay in the bounds (flux-corrected transport, Kuzmin and Moeller 2005, with global
  bounds). The fluxes are antisymmetric per edge, so water is conserved exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

from decaysim.core.config import check_range, validate_ranges
from decaysim.core.units import DAY
from decaysim.geometry.tets import TET_EDGES, TET_FACES
from decaysim.solvers.base import Solver


@dataclass(frozen=True)
class TissueWater:
    """Water content of fresh soft tissue and its volumetric shrinkage (F17 6.44, 6.94-6.97).

    With the porosity kept at 0 (as in F17) and ``phi`` proportional to the dry-basis water
    content, 6.95 becomes ``S_v(phi) = V/V_0 = 1 - mu (1 - phi/phi_0)`` with
    ``mu = (rho_0/rho_w) X_0/(1 + X_0) = density_ratio * water_mass_fraction``.

    Attributes:
        initial_moisture: phi_0, moisture of fresh tissue [1, fraction of saturation].
        water_mass_fraction: water share of the fresh tissue mass (wet basis) [1]; F17 uses
            0.75, soft tissue is 0.6-0.8; 0 switches shrinkage off.
        density_ratio: rho_0/rho_w, fresh tissue over water density [1]; tissue ~1.06.
    """

    initial_moisture: float = 1.0
    water_mass_fraction: float = 0.70
    density_ratio: float = 1.06

    RANGES: ClassVar[dict] = {
        "initial_moisture": (0.0, 1.0, "1", False),
        "water_mass_fraction": (0.0, 0.9, "1", True),
        "density_ratio": (0.8, 1.1, "1", True),
    }

    def __post_init__(self):
        validate_ranges(self)

    @property
    def shrinkable_fraction(self) -> float:
        """mu, the fraction of the fresh volume lost when all water is gone [1]."""
        return self.density_ratio * self.water_mass_fraction

    def volume_ratio(self, moisture) -> np.ndarray:
        """S_v = V/V_0 [1] at moisture ``moisture`` (6.95 with zero porosity)."""
        return 1.0 - self.shrinkable_fraction * (1.0 - np.asarray(moisture) / self.initial_moisture)


@dataclass(frozen=True)
class MoistureParams:
    """Moisture diffusion and evaporation parameters (F17 6.4.1), validated on creation.

    Defaults are meat-drying values (Gou et al. 2002, Simal et al. 2003; DESIGN 3.2): drying is
    limited by internal diffusion (Biot number ``h_m R / D`` of a forearm ~40).

    Attributes:
        tissue: fresh-tissue water and shrinkage law (phi_0, S_v).
        equilibrium_moisture: phi_e, moisture in equilibrium with the air [1]; lower is drier
            air. The default 0.05 is ~12 % water by mass left in dried tissue.
        diffusivity: D_0, moisture diffusivity of fresh tissue [m^2/s].
        moisture_exponent: beta in ``D = D_0 exp(beta (1 - phi_0/phi))`` [1]; 1 is F17 6.43.
        mass_transfer: h_m, evaporation coefficient [m/s]: flux = h_m (phi - phi_e) per unit
            surface area (6.42); 0 seals the body.
        tolerance: CG stop, residual relative to the right-hand side [1]; the water balance
            holds to about this times the number of steps.
    """

    tissue: TissueWater = field(default_factory=TissueWater)
    equilibrium_moisture: float = 0.05
    diffusivity: float = 2e-10
    moisture_exponent: float = 1.0
    mass_transfer: float = 2e-7
    tolerance: float = 1e-8

    RANGES: ClassVar[dict] = {
        "diffusivity": (1e-12, 1e-8, "m^2/s", True),
        "moisture_exponent": (0.0, 5.0, "1", True),
        "mass_transfer": (0.0, 1e-4, "m/s", True),
        "tolerance": (0.0, 1e-4, "1", False),
    }

    def __post_init__(self):
        validate_ranges(self)
        check_range(
            "equilibrium_moisture",
            self.equilibrium_moisture,
            0.0,
            self.tissue.initial_moisture,
            "1 (below initial_moisture)",
        )
        if self.equilibrium_moisture == self.tissue.initial_moisture:
            raise ValueError(
                f"equilibrium_moisture = {self.equilibrium_moisture!r} must be below "
                f"initial_moisture = {self.tissue.initial_moisture!r}"
            )

    def diffusion(self, moisture: np.ndarray) -> np.ndarray:
        """D(phi) [m^2/s], the moisture-dependent diffusivity (6.43, normalised at phi_0)."""
        phi0 = self.tissue.initial_moisture
        ratio = phi0 / np.maximum(moisture, 1e-12 * phi0)
        return self.diffusivity * np.exp(self.moisture_exponent * (1.0 - ratio))


def averaging_operator(cells: np.ndarray, n: int) -> sp.csr_matrix:
    """(len(cells), n) sparse mean of node values over each cell's (tet's or face's) nodes."""
    k = cells.shape[1]
    return sp.csr_matrix(
        (np.full(cells.size, 1.0 / k), (np.repeat(np.arange(len(cells)), k), cells.ravel())),
        shape=(len(cells), n),
    )


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """Dot product of two 1-D arrays, shape (k,) each, on the calling thread.

    numpy's ``a @ b`` calls OpenBLAS, which splits dot products over 10k entries across its own
    threads; on a machine with few cores those contend with Dr.Jit's pool threads, which are
    still awake right after the skin's and the shrinkage's kernels. Measured on the thesis arm
    (25.7k flesh nodes, 7 CG iterations, right after a skin step, 2 shared cores): the
    moisture step took 421 ms wall / 153 ms CPU with BLAS dots, 76 / 23 ms with these.
    """
    return float(np.einsum("i,i->", a, b))


def conjugate_gradient(
    A: sp.csr_matrix,
    b: np.ndarray,
    x: np.ndarray,
    inverse_diagonal: np.ndarray,
    rtol: float,
    max_iterations: int = 1000,
) -> tuple[np.ndarray, int]:
    """Jacobi-preconditioned CG from ``x`` until ``|b - A x| <= rtol |b|``; (x, iterations).

    Its dot products run on the calling thread (:func:`dot`).

    Raises RuntimeError when it does not converge within ``max_iterations``.
    """
    x = x.copy()
    r = b - A @ x
    z = inverse_diagonal * r
    p = z.copy()
    rz = dot(r, z)
    stop = rtol * rtol * dot(b, b)
    for k in range(max_iterations):
        if dot(r, r) <= stop:
            return x, k
        Ap = A @ p
        alpha = rz / dot(p, Ap)
        x += alpha * p
        r -= alpha * Ap
        z = inverse_diagonal * r
        rz, rz_old = dot(r, z), rz
        p = z + (rz / rz_old) * p
    raise RuntimeError(f"CG did not reach rtol={rtol} in {max_iterations} iterations")


def tet_gradients(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients (m, 4, 3) [1/m] and signed volumes (m,) [m^3] of linear tets."""
    p = nodes[tets]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    rows = np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1)
    det = np.einsum("ij,ij->i", e1, rows[:, 0])
    rows /= det[:, None, None]
    return np.concatenate([-rows.sum(axis=1, keepdims=True), rows], axis=1), det / 6.0


class TetLaplacianAssembly:
    """Vectorised assembly of ``K_ij = sum_e c_e V_e grad N_i . grad N_j`` (F17 6.31, 6.48).

    Assembled edge-wise: the off-diagonal entries come from one sparse (E, m) product of the
    per-tet coefficients, the diagonal from the zero row sums of a Laplacian.

    Args:
        nodes: (n, 3) rest positions [m].
        tets: (m, 4) positively oriented tets indexing ``nodes``.
    """

    def __init__(self, nodes: np.ndarray, tets: np.ndarray):
        n, m = len(nodes), len(tets)
        self.gradients, self.volumes = tet_gradients(nodes, tets)
        a, b = TET_EDGES[:, 0], TET_EDGES[:, 1]
        local = (
            np.einsum("eka,eka->ek", self.gradients[:, a], self.gradients[:, b])
            * self.volumes[:, None]
        )
        pairs = np.sort(tets[:, TET_EDGES], axis=2).reshape(-1, 2)
        keys, edge = np.unique(pairs[:, 0] * n + pairs[:, 1], return_inverse=True)
        self.edges = np.stack([keys // n, keys % n], axis=1)
        self.edge_scatter = sp.csr_matrix(
            (local.ravel(), (edge.ravel(), np.repeat(np.arange(m), 6))), shape=(len(keys), m)
        )
        i, j = self.edges[:, 0], self.edges[:, 1]
        entries = np.concatenate([i * n + j, j * n + i, np.arange(n) * (n + 1)])
        pattern, slot = np.unique(entries, return_inverse=True)
        self.upper, self.lower, self.diagonal = np.split(slot.ravel(), [len(i), 2 * len(i)])
        self.indices = (pattern % n).astype(np.int32)
        self.indptr = np.searchsorted(pattern // n, np.arange(n + 1)).astype(np.int32)
        self.shape = (n, n)
        # (n, E) incidence: the row sums of the off-diagonal entries as one sparse product
        # (two bincounts over the edges took 2.5x as long on the thesis arm).
        self.edge_row_sums = sp.csr_matrix(
            (np.ones(2 * len(i)), (np.concatenate([i, j]), np.tile(np.arange(len(i)), 2))),
            shape=(n, len(i)),
        )

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """A CSR matrix with this pattern and ``data`` (nnz,)."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)

    def edge_weights(self, coefficient) -> np.ndarray:
        """(E,) off-diagonal entries K_ij of :attr:`edges` for per-tet ``coefficient`` (or a
        scalar)."""
        c = np.broadcast_to(
            np.asarray(coefficient, dtype=np.float64), (self.edge_scatter.shape[1],)
        )
        return self.edge_scatter @ c

    def data(self, edge_weights: np.ndarray) -> np.ndarray:
        """CSR data of the Laplacian with off-diagonal ``edge_weights`` and zero row sums."""
        out = np.empty(len(self.indices))
        out[self.upper] = edge_weights
        out[self.lower] = edge_weights
        out[self.diagonal] = -(self.edge_row_sums @ edge_weights)
        return out

    def assemble(self, coefficient) -> sp.csr_matrix:
        """K for per-tet coefficients ``coefficient`` (m,) or a scalar."""
        return self.matrix(self.data(self.edge_weights(coefficient)))


class MoistureSolver(Solver):
    """FEM moisture diffusion with evaporation (F17 6.4.2-6.4.3, eqs. 6.41-6.61).

    Reads and writes ``state.node_moisture`` [1, fraction of saturation; 0 on bone], shape (n,),
    and ``state.node_moisture_rate`` [1/s], shape (n,) (warm start of the next solve); reads
    ``state.node_position`` [m], shape (n, 3) (None: at rest), for the supports. After
    each :meth:`step`, :attr:`last_stats` holds ``evaporation``, the moisture that left through
    the surface in that step [m^3 of rest volume at saturation], and ``cg_iterations``.

    Args:
        body: the :class:`~decaysim.core.body.LayeredBody`.
        params: :class:`MoistureParams`.
    """

    reads = ("node_moisture", "node_moisture_rate", "node_position")
    writes = ("node_moisture", "node_moisture_rate")
    dt_range = (0.0, 30 * DAY, "s", False)

    def __init__(self, body, *, params: MoistureParams | None = None):
        self.body = body
        self.params = params or MoistureParams()
        flesh_tets = body.tets[~body.tet_is_bone]
        self.flesh_nodes = np.flatnonzero(~body.node_is_bone)
        local = np.full(body.n_nodes, -1, dtype=np.int64)
        local[self.flesh_nodes] = np.arange(len(self.flesh_nodes))
        self.tets = local[flesh_tets]
        self.assembly = TetLaplacianAssembly(body.tet_nodes[self.flesh_nodes], self.tets)
        n = len(self.flesh_nodes)
        # Lumped capacity (row sums of 6.49 with unit density per rest volume) [m^3].
        self.capacity = np.bincount(self.tets.ravel(), np.repeat(self.assembly.volumes / 4.0, 4), n)
        # Evaporating faces: flesh-tet faces without a neighbour (6.50-6.53).
        neighbours = body.tet_neighbours[~body.tet_is_bone]
        tet, face = np.nonzero(neighbours < 0)
        self.faces = self.tets[tet[:, None], TET_FACES[face]]
        p = body.tet_nodes[self.flesh_nodes][self.faces]
        self.face_areas = 0.5 * np.linalg.norm(
            np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1
        )
        self.face_scatter = sp.csr_matrix(
            (
                np.full(3 * len(self.faces), 1.0 / 3.0),
                (self.faces.ravel(), np.repeat(np.arange(len(self.faces)), 3)),
            ),
            shape=(n, len(self.faces)),
        )
        self.tet_mean = averaging_operator(self.tets, n)
        self.face_mean = averaging_operator(self.faces, n)
        self._iterations = 0

    def initialise(self, state) -> None:
        """Fresh tissue where missing: phi_0 on flesh nodes, 0 on bone nodes; rate 0."""
        if state.node_moisture is None:
            phi = np.zeros(self.body.n_nodes)
            phi[self.flesh_nodes] = self.params.tissue.initial_moisture
            state.node_moisture = phi
        if state.node_moisture_rate is None:
            state.node_moisture_rate = np.zeros(self.body.n_nodes)

    def moisture_volume(self, state) -> float:
        """Total moisture of the flesh [m^3 of rest volume at saturation]: sum of M phi."""
        return dot(self.capacity, state.node_moisture[self.flesh_nodes])

    def contact_factor(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(n_faces,) share [1] of each evaporating face's ``h_m`` left free by the pressing
        objects and supports of the conditions (module notes), at the node ``positions``
        (n, 3) [m] (None: the rest positions)."""
        factor = np.ones(len(self.faces))
        pressures = self.conditions.pressures
        if not pressures:
            return factor
        nodes = self.body.tet_nodes if positions is None else positions
        centre = self.face_mean @ nodes[self.flesh_nodes]  # one sparse product: 3x faster
        world = centre @ self.conditions.rotation.T
        for obj in pressures:
            d = obj.distance(world if obj.frame == "world" else centre)
            factor = np.minimum(factor, np.clip(d / obj.falloff, 0.0, 1.0))
        return factor

    def boundary_coefficient(
        self, phi: np.ndarray, contact: np.ndarray | None = None
    ) -> np.ndarray:
        """(n_flesh,) lumped H diagonal [m^3/s]: h_m times the shrunk face area shared by nodes,
        times the faces' :meth:`contact_factor` ``contact`` (n_faces,) (None: 1)."""
        tissue = self.params.tissue
        face_ratio = tissue.volume_ratio(self.face_mean @ phi) ** (2.0 / 3.0)
        if contact is not None:
            face_ratio = face_ratio * contact
        return self.face_scatter @ (self.params.mass_transfer * self.face_areas * face_ratio)

    def step(self, state, dt: float) -> None:
        """Advance the moisture by one implicit Euler step of ``dt`` [s] (6.58)."""
        check_range("dt", dt, *self.dt_range)
        self.require(state, "node_moisture")
        p = self.params
        phi = state.node_moisture[self.flesh_nodes]
        self._iterations = 0
        phi_tet = self.tet_mean @ phi
        coefficient = p.diffusion(phi_tet) * p.tissue.volume_ratio(phi_tet) ** (1.0 / 3.0)
        h = self.boundary_coefficient(phi, self.contact_factor(state.node_position))
        weights = self.assembly.edge_weights(coefficient)
        b = self.capacity * phi + dt * p.equilibrium_moisture * h
        # Warm start: extrapolate the last step's rate (the drying rate varies slowly).
        rate = state.node_moisture_rate
        guess = phi if rate is None else phi + dt * rate[self.flesh_nodes]
        new = self._solve(weights, h, b, dt, guess)
        low = new
        if not (p.equilibrium_moisture <= new.min() and new.max() <= p.tissue.initial_moisture):
            low = self._solve(np.minimum(weights, 0.0), h, b, dt, new)
            new = self._flux_correct(low, new, weights, dt)
        self.__dict__["_last_stats"] = {
            "evaporation": dt * dot(h, low - p.equilibrium_moisture),
            "cg_iterations": self._iterations,
        }
        state.node_moisture = state.node_moisture.copy()
        state.node_moisture[self.flesh_nodes] = new
        state.node_moisture_rate = np.zeros(self.body.n_nodes)
        state.node_moisture_rate[self.flesh_nodes] = (new - phi) / dt

    def _solve(
        self, weights: np.ndarray, h: np.ndarray, b: np.ndarray, dt: float, guess: np.ndarray
    ) -> np.ndarray:
        """Solve (M + dt (K + H)) phi = b for K with off-diagonal edge ``weights`` (6.58)."""
        data = dt * self.assembly.data(weights)
        data[self.assembly.diagonal] += self.capacity + dt * h
        phi, iterations = conjugate_gradient(
            self.assembly.matrix(data),
            b,
            guess,
            1.0 / data[self.assembly.diagonal],
            self.params.tolerance,
        )
        self._iterations += iterations
        return phi

    def _flux_correct(
        self, low: np.ndarray, high: np.ndarray, weights: np.ndarray, dt: float
    ) -> np.ndarray:
        """``low`` plus the edge fluxes that turn it into ``high``, limited to [phi_e, phi_0].

        With ``K = L + D`` (``L`` the non-positive, ``D`` the positive off-diagonal part),
        ``M (high - low) = -dt L (high - low) - dt D high`` is a sum of antisymmetric edge fluxes.
        """
        i, j = self.assembly.edges[:, 0], self.assembly.edges[:, 1]
        delta = high - low
        flux = -dt * (
            np.minimum(weights, 0.0) * (delta[j] - delta[i])
            + np.maximum(weights, 0.0) * (high[j] - high[i])
        )  # gained by i [m^3]
        n = len(low)
        gain = np.bincount(i, np.maximum(flux, 0), n) + np.bincount(j, np.maximum(-flux, 0), n)
        loss = np.bincount(i, np.minimum(flux, 0), n) + np.bincount(j, np.minimum(-flux, 0), n)
        room_up = self.capacity * (self.params.tissue.initial_moisture - low)
        room_down = self.capacity * (self.params.equilibrium_moisture - low)
        up = np.minimum(1.0, room_up / np.maximum(gain, 1e-300))
        down = np.minimum(1.0, room_down / np.minimum(loss, -1e-300))
        limited = flux * np.where(flux > 0, np.minimum(up[i], down[j]), np.minimum(down[i], up[j]))
        return low + (np.bincount(i, limited, n) - np.bincount(j, limited, n)) / self.capacity
