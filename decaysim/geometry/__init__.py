"""Geometry: surfaces, tet meshes and the numerical geometry on them, free of simulation state.

* :mod:`.surface`: :class:`~.surface.SurfaceMesh` (OBJ-style UV layout), render layout.
* :mod:`.meshing`: input validation, fTetWild tetrahedralisation with embedded bones, cache.
* :mod:`.uv_atlas`: automatic UV atlas (xatlas charts and packing), overlap checks.
* :mod:`.raster`: texel enumeration and the UV triangle rasteriser.
* :mod:`.tets`: tet face and edge tables, signed volumes, boundary faces, dihedral angles.
* :mod:`.closest_point`: closest points and exact sides on a deforming triangle mesh (Dr.Jit).
* :mod:`.sdf`: signed distance functions and their meshing (marching cubes, relaxation).
"""
