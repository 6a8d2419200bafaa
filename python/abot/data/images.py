"""Image resizing shared by re-encoding, the loader and inference, so that a policy sees its
cameras resized the same way in training and at deployment."""

from __future__ import annotations

import numpy as np


def resize(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 frames as (N, size, size, 3): PIL's bilinear filter, whose support
    widens with the scale when shrinking (antialiased). Frames already that size are returned
    as they are."""
    from PIL import Image

    images = np.asarray(images)
    if images.shape[1:3] == (size, size):
        return images
    out = np.empty((len(images), size, size, 3), dtype=np.uint8)
    for i, img in enumerate(images):
        out[i] = np.asarray(Image.fromarray(img).resize((size, size), Image.Resampling.BILINEAR))
    return out
