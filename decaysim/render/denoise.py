"""Denoising of rendered frames with Intel Open Image Denoise (``pyoidn``, CPU).

The ``RT`` filter gets the noisy beauty (HDR, linear) with the albedo and shading-normal AOVs of
:data:`decaysim.render.scene.AOV_CHANNELS` as guides (Intel OIDN documentation: auxiliary
images prefiltered by OIDN, ``clean_aux`` false, because they are noisy too at low spp).
"""

from __future__ import annotations

import numpy as np


def denoise(image: np.ndarray) -> np.ndarray:
    """Denoised linear RGB [1], shape (H, W, 3), of a :meth:`FrameRenderer.render` image
    (H, W, 3 + 7: beauty, albedo, normal, depth).

    Raises ``ValueError`` naming ``--denoise`` when ``pyoidn`` is not installed.
    """
    try:
        import pyoidn
    except ImportError as exc:
        raise ValueError(
            "--denoise needs Intel Open Image Denoise's Python binding: pip install pyoidn"
        ) from exc
    image = np.asarray(image, np.float32)
    if image.ndim != 3 or image.shape[2] < 9:
        raise ValueError(f"denoise: expected an (H, W, 10) frame with AOVs, got {image.shape}")
    colour = np.ascontiguousarray(np.maximum(image[..., :3], 0.0))
    albedo = np.ascontiguousarray(np.clip(image[..., 3:6], 0.0, 1.0))
    normal = np.ascontiguousarray(np.clip(image[..., 6:9], -1.0, 1.0))
    return pyoidn.denoise(colour, albedo, normal, hdr=True, quality="high")
