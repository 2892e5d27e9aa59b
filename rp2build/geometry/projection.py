"""Sparse projection of points into an image with a z-buffer (the LiDAR ground truth of a sample).

Convention: points in the ``optical`` frame (metres), pixels in the ``img`` convention (centre of the top-left
pixel at (0, 0)). A point at sub-pixel ``(u, v)`` belongs to pixel ``(col, row) = (rint(u), rint(v))`` where
``rint`` rounds half to even (as ``np.round`` and Python's ``round``), computed on the **float32** values of
``u`` and ``v``: samples store ``gt_u_px``/``gt_v_px`` as float32, and a reader who rounds the stored values
must find the same pixel (rounding the float64 values would disagree for points within float32 precision of
a pixel border, a few per image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array, as_camera_matrix


def pixel_of(u_px: object, v_px: object) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel ``(col, row)`` of sub-pixel positions, by the module's rounding rule.

    Args:
        u_px, v_px: (N,) pixel positions (any float dtype; rounded to float32 first).

    Returns:
        ``(col, row)``, each (N,) int64.
    """
    u = np.asarray(u_px).astype(np.float32)
    v = np.asarray(v_px).astype(np.float32)
    return np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)


@dataclass(frozen=True, eq=False)
class SparseProjection:
    """Points kept by :func:`project_sparse`, ordered by pixel (row-major: ``row * width + col``).

    Attributes:
        u_px, v_px: (M,) float64 sub-pixel positions in the image.
        depth_m: (M,) float64 z-depth (``X_z``, not range), metres.
        index: (M,) int64 index of each kept point into the input points.
    """

    u_px: np.ndarray
    v_px: np.ndarray
    depth_m: np.ndarray
    index: np.ndarray

    def __post_init__(self) -> None:
        u = as_array("u_px", self.u_px, (None,))
        n = u.shape[0]
        fields = {
            "u_px": u,
            "v_px": as_array("v_px", self.v_px, (n,)),
            "depth_m": as_array("depth_m", self.depth_m, (n,)),
            "index": as_array("index", self.index, (n,), dtype=np.int64),
        }
        for name, arr in fields.items():
            arr = arr.copy() if arr.flags.writeable else arr
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.u_px.shape[0])

    @property
    def col(self) -> np.ndarray:
        """(M,) int64 pixel column of each point (module rounding rule)."""
        return pixel_of(self.u_px, self.v_px)[0]

    @property
    def row(self) -> np.ndarray:
        """(M,) int64 pixel row of each point (module rounding rule)."""
        return pixel_of(self.u_px, self.v_px)[1]


def project_sparse(
    points_optical: object, K: object, width: int, height: int, *, min_depth_m: float = 0.1
) -> SparseProjection:
    """Project points with a z-buffer: at most one point per pixel, the nearest.

    Points with ``Z < min_depth_m`` (behind or too close to the camera), non-finite points, and points whose
    pixel falls outside ``[0, width) x [0, height)`` are dropped. Among the points of one pixel the smallest
    z-depth is kept (ties: the lowest input index). Deterministic; vectorised (one ``np.lexsort``).

    Args:
        points_optical: (N, 3) float64 metres, ``optical`` frame (NaN rows allowed: they are dropped).
        K: (3, 3) camera matrix of the (undistorted) image, pixels.
        width, height: image size, pixels.
        min_depth_m: nearest z-depth kept, metres, > 0.

    Returns:
        The kept points, ordered by pixel index ``row * width + col``.
    """
    pts = as_array("points_optical", points_optical, (None, 3), finite=False)
    mat = as_camera_matrix("K", K)
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise ShapeError(f"image size must be positive integers, got {width} x {height}")
    if not min_depth_m > 0.0:
        raise ShapeError(f"min_depth_m must be positive, got {min_depth_m}")
    width, height = int(width), int(height)

    z = pts[:, 2]
    front = np.flatnonzero(np.isfinite(pts).all(axis=1) & (z >= min_depth_m))
    p = pts[front]
    x = p[:, 0] / p[:, 2]
    y = p[:, 1] / p[:, 2]
    u = mat[0, 0] * x + mat[0, 1] * y + mat[0, 2]
    v = mat[1, 1] * y + mat[1, 2]
    # Guard the integer cast against huge values (points just in front of the camera, far to the side).
    inside_box = (u > -1.0) & (u < width) & (v > -1.0) & (v < height)
    front, u, v, depth = front[inside_box], u[inside_box], v[inside_box], p[inside_box, 2]
    col, row = pixel_of(u, v)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    front, u, v, depth, col, row = front[inside], u[inside], v[inside], depth[inside], col[inside], row[inside]

    pixel = row * width + col
    order = np.lexsort((front, depth, pixel))  # by pixel, then depth, then input index
    pixel_sorted = pixel[order]
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = pixel_sorted[1:] != pixel_sorted[:-1]
    keep = order[first]
    return SparseProjection(u_px=u[keep], v_px=v[keep], depth_m=depth[keep], index=front[keep])
