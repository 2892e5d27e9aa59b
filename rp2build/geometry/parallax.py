"""Planar parallax of a pair: road homography, residual flow, gamma, depth and height (``GEOMETRY.md``).

Convention: a pair has a target camera ``t`` and a source camera ``s`` with ``X_t = R X_s + T``
(``target_from_source``, ``optical`` frames, metres). The road plane is ``n · X = d`` in each camera (``n`` unit,
from the camera towards the road, ``d > 0`` the camera height). ``gamma = h / Z``: height above the road over
target z-depth. Pixels use the ``img`` convention (centre of the top-left pixel at (0, 0)).

Derivation of the residual flow (exact for any ``K_t`` whose last row is ``[0, 0, 1]``, i.e. also for
``fx != fy`` and for skew): for a point ``X_t = Z p̃_t`` seen from the target (``p̃_t = K_t⁻¹ (u, v, 1)`` scaled
so that its z is 1), at height ``h`` above the road, ``X_s = Rᵀ (X_t - T)`` and ``n_s · X_s = d_s - h``. Then
``(R + T n_sᵀ / d_s) X_s = X_t - T + T (d_s - h) / d_s = X_t - (h / d_s) T``, so

    H p_s ~ K_t X_t - (h / d_s) K_t T = Z (u, v, 1) - (h / d_s) t,    t = K_t T.

The third entry of ``t`` is ``T_z`` exactly because the last row of ``K_t`` is ``[0, 0, 1]``; no other property
of ``K_t`` is used. Dividing by ``Z`` (``gamma = h / Z``) and by the third entry ``1 - gamma T_z / d_s``:
``p_w = (d_s p_t - gamma t_xy) / (d_s - gamma T_z)`` and ``u_res = p_w - p_t = gamma (T_z p_t - t_xy) /
(d_s - gamma T_z)``, the formula of ``GEOMETRY.md``.
"""

from __future__ import annotations

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array, as_camera_matrix


def road_homography(K_t: object, K_s: object, R: object, T: object, n_s: object, d_s: float) -> np.ndarray:
    """The homography induced by the road plane, ``img_t_from_img_s``.

    ``H = K_t (R + T n_sᵀ / d_s) K_s⁻¹``, normalised so that ``H[2, 2] = 1``.

    Convention: maps a **source** pixel to the **target** pixel of the same road point: ``p_t ~ H p_s`` for
    ``h = 0``. The warped source is ``cv2.warpPerspective(I_s, H, (W, H_img))``, i.e. ``I_s^w(p) = I_s(H⁻¹ p)``.

    Args:
        K_t, K_s: (3, 3) camera matrices of the stored target and source images, pixels.
        R: (3, 3) rotation of ``target_from_source``.
        T: (3,) translation of ``target_from_source``, metres (the source camera centre seen from the target).
        n_s: (3,) unit plane normal in the source ``optical`` frame (camera towards the road).
        d_s: source camera height above the road, metres, > 0.

    Returns:
        (3, 3) float64.

    Raises:
        ShapeError: bad shapes, ``d_s <= 0``, or ``H[2, 2] = 0`` (cannot be normalised: a degenerate pair).
    """
    Kt = as_camera_matrix("K_t", K_t)
    Ks = as_camera_matrix("K_s", K_s)
    rot = as_array("R", R, (3, 3))
    trans = as_array("T", T, (3,))
    normal = as_array("n_s", n_s, (3,))
    height = float(as_array("d_s", d_s, ()))
    if not height > 0.0:
        raise ShapeError(f"d_s: the camera height must be positive, got {height}")
    H = Kt @ (rot + np.outer(trans, normal) / height) @ np.linalg.inv(Ks)
    if not abs(H[2, 2]) > 1e-12 * np.abs(H).max():
        raise ShapeError("road_homography: H[2, 2] is zero, cannot normalise (degenerate pair)")
    return H / H[2, 2]


def apply_homography(H: object, pixels: object) -> np.ndarray:
    """Map pixels through a homography: ``p' ~ H (u, v, 1)``.

    Args:
        H: (3, 3) ``img_b_from_img_a``.
        pixels: (N, 2) float64 pixels of image ``a``.

    Returns:
        (N, 2) float64 pixels of image ``b`` (inf/NaN where the third coordinate is 0).
    """
    mat = as_array("H", H, (3, 3))
    uv = as_array("pixels", pixels, (None, 2))
    hom = uv @ mat[:, :2].T + mat[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return hom[:, :2] / hom[:, 2:3]


def _flow_inputs(pixels_t: object, K_t: object, T: object, d_s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``(g, T_z, d_s)`` with ``g = T_z p_t - t_xy`` (N, 2), ``t = K_t T``."""
    uv = as_array("pixels_t", pixels_t, (None, 2))
    Kt = as_camera_matrix("K_t", K_t)
    trans = as_array("T", T, (3,))
    height = float(as_array("d_s", d_s, ()))
    if not height > 0.0:
        raise ShapeError(f"d_s: the camera height must be positive, got {height}")
    t = Kt @ trans  # t[2] == T_z since the last row of K_t is [0, 0, 1]
    return trans[2] * uv - t[:2], float(trans[2]), height


def residual_flow(pixels_t: object, gamma: object, K_t: object, T: object, d_s: float) -> np.ndarray:
    """Residual flow from target pixels to the warped source: ``p_w = p_t + u_res``.

    ``u_res = gamma (T_z p_t - t_xy) / (d_s - gamma T_z)`` with ``t = K_t T``. Exact for any camera matrix with
    last row ``[0, 0, 1]`` (``fx != fy`` and skew included; see the module docstring for the derivation).

    Convention: ``p_w`` is where the same 3D point appears in ``I_s^w`` (the source warped by
    :func:`road_homography`); ``gamma = 0`` gives zero flow.

    Args:
        pixels_t: (N, 2) float64 target pixels.
        gamma: (N,) float64 height / target depth.
        K_t: (3, 3) target camera matrix.
        T: (3,) translation of ``target_from_source``, metres.
        d_s: source camera height, metres, > 0.

    Returns:
        (N, 2) float64 pixels (inf where ``gamma T_z = d_s``: the point lies in the source camera's plane
        parallel to the road).
    """
    g, t_z, height = _flow_inputs(pixels_t, K_t, T, d_s)
    gam = as_array("gamma", gamma, (g.shape[0],))
    with np.errstate(divide="ignore", invalid="ignore"):
        return (gam / (height - gam * t_z))[:, None] * g


def gamma_from_flow(flow: object, pixels_t: object, K_t: object, T: object, d_s: float) -> np.ndarray:
    """Invert :func:`residual_flow`: gamma from a measured residual flow (the classical "Geometry" baseline).

    With ``g = T_z p_t - t_xy``: ``gamma = d_s (u · g) / (|g|² + T_z (u · g))``. The flow component along
    ``g`` (the epipolar direction) is used; for an exact residual flow this returns the exact gamma.

    Args:
        flow: (N, 2) float64 residual flow, pixels.
        pixels_t: (N, 2) float64 target pixels.
        K_t: (3, 3) target camera matrix.
        T: (3,) translation of ``target_from_source``, metres.
        d_s: source camera height, metres, > 0.

    Returns:
        (N,) float64; NaN where undefined (at the epipole, ``g = 0`` and zero flow).
    """
    g, t_z, height = _flow_inputs(pixels_t, K_t, T, d_s)
    u = as_array("flow", flow, (g.shape[0], 2))
    ug = np.einsum("ij,ij->i", u, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        return height * ug / (np.einsum("ij,ij->i", g, g) + t_z * ug)


def depth_height_from_gamma(
    pixels_t: object, gamma: object, K_t: object, n_t: object, d_t: float
) -> tuple[np.ndarray, np.ndarray]:
    """Z-depth and height of target pixels from their gamma (the paper's Eqn. 4 and 5, our signs).

    ``Z = d_t / (gamma + n_t · K_t⁻¹ p̃)`` with ``p̃ = (u, v, 1)``, and ``h = gamma Z``.

    Args:
        pixels_t: (N, 2) float64 target pixels.
        gamma: (N,) float64.
        K_t: (3, 3) target camera matrix.
        n_t: (3,) unit road normal in the target ``optical`` frame.
        d_t: target camera height, metres.

    Returns:
        ``(depth_m, height_m)``, each (N,) float64 (z-depth along the optical axis, height above the road);
        inf where the ray is parallel to the plane ``h = gamma Z`` (at the horizon for gamma = 0).
    """
    uv = as_array("pixels_t", pixels_t, (None, 2))
    Kt = as_camera_matrix("K_t", K_t)
    gam = as_array("gamma", gamma, (uv.shape[0],))
    normal = as_array("n_t", n_t, (3,))
    height = float(as_array("d_t", d_t, ()))
    rays = np.column_stack([uv, np.ones(uv.shape[0])]) @ np.linalg.inv(Kt).T
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = height / (gam + rays @ normal)
    return depth, gam * depth


def depth_height_gamma_of_points(
    points_optical_t: object, n_t: object, d_t: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of target ``optical`` points: z-depth ``Z = X_z``, height ``h = d_t - n_t · X``, ``h / Z``.

    Args:
        points_optical_t: (N, 3) float64 metres, target ``optical`` frame, Z > 0 expected.
        n_t: (3,) unit road normal in the target frame (camera towards the road).
        d_t: target camera height, metres.

    Returns:
        ``(depth_m, height_m, gamma)``, each (N,) float64.
    """
    pts = as_array("points_optical_t", points_optical_t, (None, 3))
    normal = as_array("n_t", n_t, (3,))
    height = float(as_array("d_t", d_t, ()))
    depth = pts[:, 2].copy()
    h = height - pts @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        return depth, h, h / depth
