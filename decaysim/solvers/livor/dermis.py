"""The dermal capillary compartment of the physical livor model: the blood that shows.

Livor mortis is the colour of the blood in the skin's own capillary plexus, a layer of
dermis about a millimetre thick, while the tet nodes behind it stand for centimetres of
tissue. Each skin (boundary) node therefore carries a dermal compartment of thickness ``d``
over its share ``A_i`` of the skin [m^2] (a third of each incident boundary face), with the
blood capacity of that volume. Blood settles into it from the node behind when the skin
faces down and drains out of it when the skin faces up, by a hindered sedimentation flux like
the one between nodes, at the slower capillary velocity v (gravity component along the outward
normal n_i):

    into the dermis:  v (g . n_i)+  A_i rho phi_i (1 - phi_d)
    out of it:        v (-g . n_i)+ A_i rho phi_d (1 - phi_i)

with rho the capacity per volume and phi the fills. Its rate v / d does not depend on the tet
size, so the skin's colour and the time when livor becomes visible converge as the mesh is
refined (the node fills alone would change at v / (tet size)). The vessel texture, its
distension and the skin pressure act on this compartment (F17 5.4.2, 5.15).
"""

from __future__ import annotations

import numpy as np


class Dermis:
    """Dermal compartments of the skin nodes.

    Args:
        capacity_density: blood capacity per tissue volume [ml/m^3].
        areas: skin area of each node [m^2], shape (n,) (0 off the skin).
        normals: outward unit normals [1], shape (n, 3).
        thickness: dermis thickness d [m].

    Attributes:
        capacity: dermal capacity c_d = rho A_i d [ml], shape (n,).
    """

    def __init__(self, *, capacity_density: float, areas, normals, thickness: float):
        self.areas, self.normals, self.thickness = areas, normals, thickness
        self.capacity = capacity_density * areas * thickness
        self.on_skin = self.capacity > 0
        self._capacity_safe = np.where(self.on_skin, self.capacity, 1.0)

    def exchange(self, h, h_d, *, node_fill_space, node_space, available, rates):
        """Sedimentation between each node and its dermis over one step.

        Args:
            h: node mobile haemoglobin [ml], shape (n,).
            h_d: dermal mobile haemoglobin [ml], shape (n,).
            node_fill_space: 1 - fill of each node [1] (hindrance of the outflow).
            node_space: free capacity of each node [ml] (caps the outflow).
            available: dermal capacity the mobile blood may fill [ml] (min(a_d, c_d - f_d)).
            rates: ``(into, out_of)``: dt v (g.n)+ A / V_i and dt v (-g.n)+ / d [1].

        Returns the new ``(h, h_d)``; their sum is unchanged. Backward-Euler limits
        ``x / (1 + x)`` keep each share below the sender's content.
        """
        into, out_of = rates
        space_d = np.subtract(available, h_d)
        np.maximum(space_d, 0.0, out=space_d)
        x = np.divide(space_d, self._capacity_safe)
        x *= into
        share = np.add(x, 1.0)
        np.divide(x, share, out=share)
        share *= h
        moved = np.minimum(share, space_d, out=share)  # down into the dermis
        y = np.multiply(out_of, node_fill_space, out=x)
        up = np.add(y, 1.0, out=space_d)
        np.divide(y, up, out=up)
        up *= h_d
        np.minimum(up, node_space, out=up)
        moved -= up
        return h - moved, h_d + moved

    def press_out(self, h, h_d, available):
        """Dermal blood above ``available`` is pressed back into the node behind (the skin
        blanches; the node passes it on with its own press-out). Returns ``(h, h_d)``."""
        excess = h_d - available
        if not (excess > 0).any():
            return h, h_d
        np.maximum(excess, 0.0, out=excess)
        return h + excess, h_d - excess

    def saturation(self, h_d, f_d) -> np.ndarray:
        """Blood fill of the dermis (h_d + f_d) / c_d [1], shape (n,) (0 off the skin)."""
        return np.where(self.on_skin, (h_d + f_d) / self._capacity_safe, 0.0)
