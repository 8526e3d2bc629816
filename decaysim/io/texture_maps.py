"""Reading a body's texture maps (albedo, melanin, normal; issue 13): the files are read and
checked here, at the boundary, against the limits of :mod:`decaysim.optics.appearance.textures`
(which turns them into base chromophores), and a scenario's ``[body]`` maps become the run's
skin appearance (:func:`body_appearance`). Bad input is a ``ValueError`` naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from decaysim.optics.appearance.textures import (
    KINDS,
    MELANIN_MAX,
    NORMAL_TOLERANCE,
    MappedSkinAppearance,
    invert_albedo,
)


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
