"""A body's own texture maps (issue 13, texture inputs): albedo, melanin and normal maps.

A character may bring its artist's maps. They are read and checked here (:func:`load_map`):
square images of the run's texture resolution, PNG (8/16 bit; the albedo sRGB-encoded, the
others data) or EXR (linear float, channels ``R, G, B`` or ``Y``). Bad input is a ``ValueError``
naming the file: not readable, not square or of another resolution, the wrong number of
channels, values out of range, or a normal map whose decoded vectors are not unit
(:data:`NORMAL_TOLERANCE`) or point into the surface.

An albedo map is not used as a colour: :func:`invert_albedo` turns it into a base chromophore
state per texel (epidermal ``melanosome_fraction`` and dermal ``blood_fraction``; the other
parameters of :class:`~decaysim.optics.skin_optics.SkinState` from ``base``) whose preview
albedo (:func:`~decaysim.optics.appearance.skin.albedo_rgb`, the adding-doubling model) is the
map's colour, so that the simulation's chromophore changes act on it. The inversion is a table
of the model over a log grid of the two chromophores (:data:`INVERSION_GRID` points each),
interpolated bicubically in CIELAB, and Gauss-Newton steps on that interpolant from the nearest
table node, clipped to the table's range; colours outside the model's gamut get the closest
state and their residual in ``dE00``.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

KINDS = {"albedo": 3, "melanin": 1, "normal": 3}
"""Map kind -> channels."""
NORMAL_TOLERANCE = 0.05
"""Largest ``| |n| - 1 |`` [1] of a decoded normal (8-bit quantisation gives < 0.01)."""
MELANIN_MAX = 0.5
"""Largest melanosome volume fraction [1] (:data:`~decaysim.optics.skin_optics.SKIN_PARAMETERS`)."""
INVERSION_GRID = 10
"""Table points per chromophore of :func:`invert_albedo` [1]."""
MELANIN_RANGE = (0.005, 0.45)  # melanosome fraction of the table, very fair to very dark [1]
BLOOD_RANGE = (0.002, 0.2)  # dermal blood volume fraction of the table [1]


def _read(path: Path) -> np.ndarray:
    """(H, W, C) float image [1]: PNG/JPEG as read (0-1, not linearised), EXR as stored."""
    if not path.is_file():
        raise ValueError(f"{path}: texture map not found")
    if path.suffix.lower() == ".exr":
        from decaysim.io.files import read_exr

        channels = read_exr(path)
        for packed in ("RGB", "RGBA"):  # OpenEXR's Python API packs R, G, B into one
            if packed in channels:
                return np.asarray(channels[packed], float)[..., :3]
        names = [n for n in ("R", "G", "B") if n in channels] or [
            n for n in ("Y", "A") if n in channels
        ][:1]
        if not names:
            raise ValueError(f"{path}: EXR without R, G, B or Y channels ({sorted(channels)})")
        return np.stack([np.asarray(channels[n], float) for n in names], axis=-1)
    from PIL import Image

    try:
        with Image.open(path) as image:
            mode = image.mode
            data = np.asarray(image)
    except Exception as exc:  # noqa: BLE001 - PIL raises many kinds
        raise ValueError(f"{path}: not a readable image ({exc})") from None
    if data.dtype == np.uint8:
        scale = 255.0
    elif data.dtype in (np.uint16, np.int32) or mode.startswith("I"):
        scale = 65535.0
    else:
        raise ValueError(f"{path}: unsupported pixel type {data.dtype} (mode {mode})")
    data = np.atleast_3d(data.astype(float) / scale)
    return data[..., :3] if data.shape[-1] == 4 else data  # alpha dropped


def load_map(path, kind: str, resolution: int) -> np.ndarray:
    """A checked texture map of ``kind`` (:data:`KINDS`) at ``resolution`` x ``resolution``.

    Returns ``albedo``: (R, R, 3) linear sRGB [1] in [0, 1] (PNG decoded from sRGB);
    ``melanin``: (R, R) melanosome volume fraction [1] in [0, 0.5] (PNG: the value over 255);
    ``normal``: (R, R, 3) unit tangent-space normals [1] (OpenGL convention: x along +u, y
    along +v, z out; data ``0.5 n + 0.5``). Raises ``ValueError`` naming the file.
    """
    if kind not in KINDS:
        raise ValueError(f"texture map kind {kind!r}; allowed: {', '.join(KINDS)}")
    path = Path(path)
    data = _read(path)
    H, W, C = data.shape
    if (H, W) != (resolution, resolution):
        raise ValueError(
            f"{path}: {kind} map of {W} x {H} pixels; the body's textures are "
            f"{resolution} x {resolution}"
        )
    want = KINDS[kind]
    if C == 3 and want == 1 and np.allclose(data[..., 0:1], data):
        data, C = data[..., :1], 1  # a grey RGB image as one channel
    if C != want:
        raise ValueError(f"{path}: {kind} map with {C} channels; expected {want}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: {kind} map has non-finite values")
    png = path.suffix.lower() != ".exr"
    if kind == "albedo":
        if png:
            data = np.where(
                data <= 0.04045, data / 12.92, ((data + 0.055) / 1.055) ** 2.4
            )  # sRGB decoding (IEC 61966-2-1)
        if data.min() < 0 or data.max() > 1:
            raise ValueError(f"{path}: albedo values outside [0, 1]")
        return data
    if kind == "melanin":
        data = data[..., 0]
        if data.min() < 0 or data.max() > MELANIN_MAX:
            raise ValueError(
                f"{path}: melanin map values in [{data.min():.3g}, {data.max():.3g}]; "
                f"allowed: melanosome fractions in [0, {MELANIN_MAX}]"
            )
        return data
    normal = 2.0 * data - 1.0
    length = np.linalg.norm(normal, axis=-1)
    worst = float(np.max(np.abs(length - 1.0)))
    if worst > NORMAL_TOLERANCE or normal[..., 2].min() <= 0:
        raise ValueError(
            f"{path}: not a tangent-space normal map (decoded |n| deviates from 1 by up to "
            f"{worst:.3g}, allowed {NORMAL_TOLERANCE}; z must be > 0)"
        )
    return normal / length[..., None]


@functools.lru_cache(maxsize=4)
def _table(base=None, wavelengths=None):
    """(log melanin grid, log blood grid, Lab (G, G, 3)) of the preview albedo (on
    ``wavelengths`` [nm], a tuple; default the BSDF's grid)."""
    from decaysim.optics.appearance.skin import base_albedo, spectrum_grid, spectrum_to_rgb
    from decaysim.optics.colour import linear_srgb_to_lab
    from decaysim.optics.skin_optics import SkinState

    lm = np.linspace(*np.log(MELANIN_RANGE), INVERSION_GRID)
    lb = np.linspace(*np.log(BLOOD_RANGE), INVERSION_GRID)
    m, b = np.meshgrid(np.exp(lm), np.exp(lb), indexing="ij")
    base = SkinState() if base is None else base
    fields = {n: getattr(base, n) for n in base.__dataclass_fields__}
    state = SkinState(**{**fields, "melanosome_fraction": m, "blood_fraction": b})
    wl = spectrum_grid() if wavelengths is None else np.asarray(wavelengths, float)
    rgb = spectrum_to_rgb(base_albedo(state, wl), wl)
    return lm, lb, linear_srgb_to_lab(np.clip(rgb, 1e-6, None))


def invert_albedo(
    albedo: np.ndarray, base=None, steps: int = 8, wavelengths=None
) -> dict[str, np.ndarray]:
    """Base chromophores per texel whose model albedo is ``albedo`` (module docstring).

    ``albedo``: (..., 3) linear sRGB [1]; ``base``: the
    :class:`~decaysim.optics.skin_optics.SkinState` of the other parameters (scalar, default
    :class:`SkinState`); ``wavelengths`` [nm]: the spectral grid of the model's colour
    (default the BSDF's; a :class:`MappedSkinAppearance` passes its own). Returns
    ``melanosome_fraction`` and ``blood_fraction`` [1] (...) and
    ``dE00`` (...) of the table's colour at them against ``albedo``.
    """
    from scipy.interpolate import RegularGridInterpolator

    from decaysim.optics.colour import delta_e00, linear_srgb_to_lab

    albedo = np.asarray(albedo, float)
    if albedo.shape[-1] != 3 or not np.all(np.isfinite(albedo)):
        raise ValueError(f"invert_albedo: finite (..., 3) linear sRGB expected, {albedo.shape}")
    lm, lb, lab = _table(base, None if wavelengths is None else tuple(np.ravel(wavelengths)))
    shape = albedo.shape[:-1]
    target = linear_srgb_to_lab(np.clip(albedo, 1e-6, None)).reshape(-1, 3)
    table = RegularGridInterpolator((lm, lb), lab, method="cubic")
    flat = lab.reshape(-1, 3)
    nearest = np.argmin(((target[:, None, :] - flat[None]) ** 2).sum(-1), axis=1)
    x = np.stack(np.unravel_index(nearest, lab.shape[:2]), axis=1).astype(float)
    x = np.stack([lm[x[:, 0].astype(int)], lb[x[:, 1].astype(int)]], axis=1)
    lo, hi = np.array([lm[0], lb[0]]), np.array([lm[-1], lb[-1]])
    h = 1e-4
    for _ in range(steps):
        f = table(x) - target
        jac = np.stack(
            [
                (table(np.clip(x + h * e, lo, hi)) - table(np.clip(x - h * e, lo, hi)))
                / (np.clip(x + h * e, lo, hi) - np.clip(x - h * e, lo, hi))[:, i : i + 1]
                for i, e in enumerate(np.eye(2))
            ],
            axis=-1,
        )  # (n, 3, 2)
        jtj = np.einsum("nki,nkj->nij", jac, jac) + 1e-9 * np.eye(2)
        step = np.linalg.solve(jtj, np.einsum("nki,nk->ni", jac, f)[..., None])[..., 0]
        x = np.clip(x - step, lo, hi)
    error = delta_e00(table(x), target)
    return {
        "melanosome_fraction": np.exp(x[:, 0]).reshape(shape),
        "blood_fraction": np.exp(x[:, 1]).reshape(shape),
        "dE00": error.reshape(shape),
    }


MELANIN_NODES = 6
"""Base melanin values (log-spaced over a map's range) of :class:`MappedSkinAppearance`'s
tables [1]."""


class MappedSkinAppearance:
    """A :class:`~decaysim.optics.appearance.skin.SkinAppearance` whose base state varies per
    texel: a base ``melanosome_fraction`` and ``blood_fraction`` map (R, R) [1] (from
    :func:`invert_albedo` of a body's albedo map, or a melanin map).

    The simulated fields act on each texel's base as on the scalar one: livor's saturation maps
    to blood by :class:`~decaysim.optics.appearance.skin.BloodMapping` from the texel's base
    blood, drying thins the epidermis and concentrates its melanin from the texel's base
    melanin. The albedo table of the scalar appearance holds one epidermis melanin; here one
    table per :data:`MELANIN_NODES` base melanin (log-spaced over the map), interpolated
    linearly in log melanin per texel. Field textures must have the maps' shape. Has the
    methods the renderer uses (``states``, ``lookup``, ``spectra``, ``albedo``,
    ``transmittance``, ``spectral_albedo``, ``state_space_basis``: the last for the middle
    node's base only).
    """

    def __init__(self, melanin, blood, *, base=None, mapping=None, wavelengths=None, nodes=None):
        from decaysim.optics.appearance.skin import (
            DEFAULT_BASE_STATE,
            BloodMapping,
            SkinAppearance,
        )

        melanin, blood = np.asarray(melanin, float), np.asarray(blood, float)
        if melanin.shape != blood.shape or melanin.ndim != 2:
            raise ValueError(f"melanin {melanin.shape} and blood {blood.shape} maps: two (R, R)")
        if melanin.min() <= 0 or melanin.max() > MELANIN_MAX:
            raise ValueError(f"melanin map outside (0, {MELANIN_MAX}]")
        mapping = BloodMapping() if mapping is None else mapping
        if blood.min() < 0 or blood.max() > mapping.full_blood_fraction:
            raise ValueError(
                f"blood map outside [0, {mapping.full_blood_fraction}] (full_blood_fraction)"
            )
        base = DEFAULT_BASE_STATE if base is None else base
        count = MELANIN_NODES if nodes is None else int(nodes)
        lo, hi = melanin.min(), melanin.max()
        self.nodes = np.geomspace(lo, hi, count) if hi > lo * (1 + 1e-6) else np.array([lo])
        self.melanin, self.blood, self.mapping = melanin, blood, mapping
        fields = {n: getattr(base, n) for n in base.__dataclass_fields__}
        b0 = min(float(np.median(blood)), mapping.full_blood_fraction)
        self.tables = [
            SkinAppearance(
                type(base)(**{**fields, "melanosome_fraction": float(m), "blood_fraction": b0}),
                mapping,
                wavelengths,
            )
            for m in self.nodes
        ]
        middle = self.tables[len(self.tables) // 2]
        self.base, self.wavelengths, self.epidermis = (
            middle.base,
            middle.wavelengths,
            middle.epidermis,
        )
        self.table, self.transmittance_table = middle.table, middle.transmittance_table

    @classmethod
    def from_albedo(cls, albedo, **kwargs):
        """From an (R, R, 3) linear-sRGB albedo map (:func:`invert_albedo` on the appearance's
        spectral grid)."""
        state = invert_albedo(albedo, kwargs.get("base"), wavelengths=kwargs.get("wavelengths"))
        return cls(state["melanosome_fraction"], state["blood_fraction"], **kwargs)

    def states(self, textures: dict):
        """Per-texel states as :meth:`SkinAppearance.states`, from each texel's base."""
        from decaysim.optics.appearance.skin import FIELDS
        from decaysim.optics.skin_optics import SKIN_PARAMETERS, SkinState

        for name in FIELDS:
            if name in textures and np.shape(textures[name]) != self.melanin.shape:
                raise ValueError(
                    f"field texture {name!r} of shape {np.shape(textures[name])}; the body's "
                    f"maps are {self.melanin.shape}"
                )
        state = self.tables[0].states(textures)
        shape = self.melanin.shape
        fields = {n: np.broadcast_to(getattr(state, n), shape) for n in SKIN_PARAMETERS}
        b0 = self.blood
        if "haemoglobin_saturation" in textures:
            s = np.clip(np.asarray(textures["haemoglobin_saturation"], float), 0.0, 1.0)
            s0, full = self.mapping.rest_saturation, self.mapping.full_blood_fraction
            fields["blood_fraction"] = np.where(
                s <= s0, b0 * s / s0, b0 + (full - b0) * (s - s0) / (1.0 - s0)
            )
        else:
            fields["blood_fraction"] = b0
        ratio = fields["epidermis_thickness"] / self.base.epidermis_thickness
        _, _, high, _ = SKIN_PARAMETERS["melanosome_fraction"]
        fields["melanosome_fraction"] = np.minimum(self.melanin / ratio, high)
        return SkinState(**fields)

    def lookup(self, state, table=None):
        """Base albedo (or, with ``table`` :attr:`transmittance_table`, transmittance) spectra
        (state.shape + (W,)) interpolated over the melanin tables by the texel's base melanin
        (its melanin times its epidermis' thickness ratio)."""
        transmit = table is not None and table is self.transmittance_table
        ratio = np.asarray(state.epidermis_thickness, float) / self.base.epidermis_thickness
        base_m = np.asarray(state.melanosome_fraction, float) * ratio
        out = [t.lookup(state, t.transmittance_table if transmit else t.table) for t in self.tables]
        if len(out) == 1:
            return out[0]
        x = np.interp(base_m, self.nodes, np.arange(len(self.nodes)))
        i = np.minimum(x.astype(int), len(self.nodes) - 2)
        f = (x - i)[..., None]
        stack = np.log(np.maximum(np.stack(out), 1e-12))  # melanin attenuates exponentially
        pick = np.take_along_axis(stack, i[None, ..., None], axis=0)[0]
        after = np.take_along_axis(stack, (i + 1)[None, ..., None], axis=0)[0]
        return np.exp((1.0 - f) * pick + f * after)

    def spectra(self, textures: dict) -> np.ndarray:
        return self.lookup(self.states(textures))

    def albedo(self, textures: dict) -> np.ndarray:
        from decaysim.optics.appearance.skin import spectrum_to_rgb

        return spectrum_to_rgb(self.spectra(textures), self.wavelengths)

    def transmittance(self, textures: dict) -> np.ndarray:
        from decaysim.optics.appearance.skin import spectrum_to_rgb

        spectra = self.lookup(self.states(textures), self.transmittance_table)
        return spectrum_to_rgb(spectra, self.wavelengths)

    def spectral_albedo(self, textures: dict, basis: dict | None = None) -> dict:
        from decaysim.optics.appearance.skin import SkinAppearance

        return SkinAppearance.spectral_albedo(self, textures, basis)

    def state_space_basis(self, size=None) -> dict:
        middle = self.tables[len(self.tables) // 2]
        return middle.state_space_basis() if size is None else middle.state_space_basis(size)


def body_appearance(body: dict, root, resolution: int, wavelengths=None):
    """(appearance, normal map) of a scenario's ``[body]`` block (``albedo_map``,
    ``melanin_map``, ``normal_map``: paths relative to ``root``, the scenario's folder) at the
    texture ``resolution``: a :class:`MappedSkinAppearance` where a map gives the base state
    (the melanin map's melanin wins over the albedo map's, whose blood stays), else a plain
    :class:`~decaysim.optics.appearance.skin.SkinAppearance`; the (R, R, 3) normal map or None.
    Errors name the file."""
    from decaysim.optics.appearance.skin import DEFAULT_BASE_STATE, SkinAppearance

    root = Path(root)
    normal = (
        load_map(root / body["normal_map"], "normal", resolution)
        if body.get("normal_map")
        else None
    )
    melanin = blood = None
    if body.get("albedo_map"):
        albedo = load_map(root / body["albedo_map"], "albedo", resolution)
        state = invert_albedo(albedo, wavelengths=wavelengths)
        melanin, blood = state["melanosome_fraction"], state["blood_fraction"]
    if body.get("melanin_map"):
        melanin = np.maximum(load_map(root / body["melanin_map"], "melanin", resolution), 1e-4)
        if blood is None:
            blood = np.full(melanin.shape, float(DEFAULT_BASE_STATE.blood_fraction))
    if melanin is None:
        return SkinAppearance(wavelengths=wavelengths), normal
    return MappedSkinAppearance(melanin, blood, wavelengths=wavelengths), normal
