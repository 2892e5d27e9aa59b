"""Binary image masks stored in sample rows (``moving_mask_target`` ...): lossless 1-bit PNG."""

from __future__ import annotations

import cv2
import numpy as np


def encode_mask(mask: np.ndarray) -> bytes:
    """(H, W) bool as a lossless 1-bit PNG (decodes to uint8 0 / 255 with ``cv2.IMREAD_UNCHANGED``)."""
    ok, buf = cv2.imencode(".png", np.where(mask, 255, 0).astype(np.uint8), [cv2.IMWRITE_PNG_BILEVEL, 1])
    if not ok:
        raise ValueError("cv2 could not encode the mask")
    return buf.tobytes()


def decode_mask(data: bytes) -> np.ndarray:
    """(H, W) bool from :func:`encode_mask` bytes.

    Raises:
        ValueError: not a PNG, or not a single-channel image.
    """
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise ValueError("not a single-channel PNG mask")
    return img > 127
