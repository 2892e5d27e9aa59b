"""The two baselines that need no training: ``zero`` (everything is road) and the paper's ``Geometry``.

``Geometry``: dense optical flow between ``I_t`` and ``I_s^w`` with OpenCV's DIS, turned into gamma by inverting
the residual flow (:func:`rp2build.geometry.parallax.gamma_from_flow`), at the full stored resolution.

Convention: ``cv2.DISOpticalFlow.calc(I0, I1)`` returns ``flow`` with ``I0(p) ~ I1(p + flow(p))``; with
``I0 = I_t`` and ``I1 = I_s^w`` that is the residual flow of ``docs/geometry.md``: ``p_w = p_t + u``.
"""

from __future__ import annotations

import cv2
import numpy as np

from rp2build.geometry import parallax

#: OpenCV's DIS presets by name.
DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _grey(image_bgr: np.ndarray) -> np.ndarray:
    return image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)


def dis_flow(target_bgr: np.ndarray, warped_bgr: np.ndarray, preset: str = "medium") -> np.ndarray:
    """Dense residual flow from the target to the warped source, DIS (OpenCV).

    Args:
        target_bgr: (H, W, 3) or (H, W) uint8 ``I_t``.
        warped_bgr: (H, W, 3) or (H, W) uint8 ``I_s^w``.
        preset: ``ultrafast``, ``fast`` or ``medium`` (the paper's baseline: medium).

    Returns:
        (H, W, 2) float32 ``u`` such that ``I_t(p) ~ I_s^w(p + u(p))`` (pixels, ``(du, dv)``).
    """
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
    return dis.calc(_grey(target_bgr), _grey(warped_bgr), None)


def sample_flow(flow: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W, 2) flow at (N, 2) sub-pixel positions (pixel centres at integers); (N, 2)."""
    if len(uv_px) == 0:
        return np.zeros((0, 2), np.float64)
    map_x = np.ascontiguousarray(uv_px[:, 0:1], dtype=np.float32)
    map_y = np.ascontiguousarray(uv_px[:, 1:2], dtype=np.float32)
    out = cv2.remap(flow, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out[:, 0, :].astype(np.float64)


def geometry_gamma(
    target_bgr: np.ndarray,
    warped_bgr: np.ndarray,
    uv_px: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    d_s: float,
    preset: str = "medium",
) -> np.ndarray:
    """The "Geometry" baseline at points: DIS residual flow -> gamma (0 where the inversion is undefined).

    Args:
        target_bgr, warped_bgr: the stored images.
        uv_px: (N, 2) float64 target pixels.
        K: (3, 3) camera matrix of the stored images; ``T`` (3,) of ``target_from_source``; ``d_s`` metres.

    Returns:
        (N,) float64 gamma.
    """
    flow = dis_flow(target_bgr, warped_bgr, preset)
    gamma = parallax.gamma_from_flow(sample_flow(flow, uv_px), uv_px, K, T, d_s)
    return np.where(np.isfinite(gamma), gamma, 0.0)


def zero_gamma(uv_px: np.ndarray) -> np.ndarray:
    """The ``zero`` baseline: gamma = 0 everywhere (every pixel on the road plane); (N,) float64."""
    return np.zeros(len(uv_px), np.float64)
