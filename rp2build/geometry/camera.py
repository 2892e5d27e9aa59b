"""Pinhole cameras with OpenCV distortion: intrinsics, projection, undistortion maps.

Convention: points are in the ``optical`` frame (OpenCV: x right, y down, z forward, metres); pixels are in the
``img`` convention (u right, v down, the **centre** of the top-left pixel at (0, 0)). Normalised coordinates
are ``(X / Z, Y / Z)``. Distortion is OpenCV's 5-parameter model ``[k1, k2, p1, p2, k3]`` applied to
normalised coordinates, before ``K``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array, as_camera_matrix


class WaymoIntrinsicFields(Protocol):
    """What :meth:`Intrinsics.from_calibration` reads: a camera calibration's intrinsic fields (Waymo edge
    convention), e.g. a ``CameraCalibration`` record of a reader; the geometry core does not import the readers."""

    f_u_px: float
    f_v_px: float
    c_u_px: float
    c_v_px: float
    distortion: np.ndarray
    width_px: int
    height_px: int

#: Iterations of the undistortion solver: fixed-point warm start, then Newton.
_FIXED_POINT_ITERATIONS = 4
_NEWTON_ITERATIONS = 20
#: Residual |distort(x) - x_d| (normalised units) below which an undistorted point counts as converged.
UNDISTORT_TOL = 1e-12
_BLOCK = 1 << 15


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of one image: camera matrix, size and lens distortion.

    Convention: ``K`` maps normalised coordinates to ``img`` pixels whose centres sit at integers (top-left
    pixel centre at (0, 0)); a pixel ``(u, v)`` covers ``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)``.

    Attributes:
        K: (3, 3) float64, upper triangular, last row ``[0, 0, 1]``, pixels.
        width_px, height_px: image size in pixels.
        distortion: (5,) float64 OpenCV ``[k1, k2, p1, p2, k3]``; zeros for an undistorted image.
    """

    K: np.ndarray
    width_px: int
    height_px: int
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        K = as_camera_matrix("K", self.K).copy()
        dist = as_array("distortion", self.distortion, (5,)).copy()
        K.setflags(write=False)
        dist.setflags(write=False)
        width, height = int(self.width_px), int(self.height_px)
        if width != self.width_px or height != self.height_px or width <= 0 or height <= 0:
            raise ShapeError(f"image size must be positive integers, got {self.width_px} x {self.height_px}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "width_px", width)
        object.__setattr__(self, "height_px", height)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Intrinsics):
            return NotImplemented
        return (
            (self.width_px, self.height_px) == (other.width_px, other.height_px)
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.distortion, other.distortion)
        )

    def __hash__(self) -> int:
        return hash((self.width_px, self.height_px, self.K.tobytes(), self.distortion.tobytes()))

    @classmethod
    def from_waymo(
        cls,
        f_u: float,
        f_v: float,
        c_u: float,
        c_v: float,
        distortion: object,
        width: int,
        height: int,
    ) -> Intrinsics:
        """Intrinsics from Waymo's ``camera_calibration`` values.

        Convention: Waymo puts 0 at the left/top **edge** of the first pixel; here pixel centres are integers,
        so ``cx = c_u - 0.5`` and ``cy = c_v - 0.5``.

        Args:
            f_u, f_v: focal lengths, pixels.
            c_u, c_v: principal point, pixels, Waymo (edge) convention.
            distortion: (5,) ``[k1, k2, p1, p2, k3]``.
            width, height: image size, pixels.
        """
        K = np.array([[f_u, 0.0, c_u - 0.5], [0.0, f_v, c_v - 0.5], [0.0, 0.0, 1.0]], dtype=np.float64)
        return cls(K=K, width_px=width, height_px=height, distortion=distortion)

    @classmethod
    def from_calibration(cls, cal: WaymoIntrinsicFields) -> Intrinsics:
        """Intrinsics from a camera calibration record (any object with the fields of :class:`WaymoIntrinsicFields`)."""
        return cls.from_waymo(
            cal.f_u_px, cal.f_v_px, cal.c_u_px, cal.c_v_px, cal.distortion, cal.width_px, cal.height_px
        )

    @property
    def fx(self) -> float:
        """Focal length along u, pixels."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along v, pixels."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point u, pixels (pixel-centre convention)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point v, pixels (pixel-centre convention)."""
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return bool(np.any(self.distortion != 0.0))

    def undistorted(self) -> Intrinsics:
        """The same ``K`` and size with zero distortion: the intrinsics of the undistorted image."""
        return Intrinsics(K=self.K, width_px=self.width_px, height_px=self.height_px, distortion=np.zeros(5))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Intrinsics:
        """Intrinsics of the crop ``[x0, x0 + width) x [y0, y0 + height)`` (pixels) of this image.

        Convention: output pixel ``(u', v') = (u - x0, v - y0)``; distortion (on normalised coordinates) is kept.
        The crop may extend past the image (then the outside is black in the cropped image).
        """
        if int(width) <= 0 or int(height) <= 0:
            raise ShapeError(f"crop size must be positive, got {width} x {height}")
        A = _crop_resize_matrix(float(x0), float(y0), 1.0, 1.0)
        return Intrinsics(K=A @ self.K, width_px=width, height_px=height, distortion=self.distortion)

    def resized(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of this image resized to ``width x height`` pixels.

        Convention: pixel centres scale about the image edge: ``u' = (u + 0.5) * sx - 0.5`` with
        ``sx = width / width_px`` (as ``cv2.resize`` and ``cv2.remap`` on centres do); likewise v.
        """
        if int(width) <= 0 or int(height) <= 0:
            raise ShapeError(f"resize size must be positive, got {width} x {height}")
        sx, sy = width / self.width_px, height / self.height_px
        A = _crop_resize_matrix(0.0, 0.0, sx, sy)
        return Intrinsics(K=A @ self.K, width_px=width, height_px=height, distortion=self.distortion)


def _crop_resize_matrix(x0: float, y0: float, sx: float, sy: float) -> np.ndarray:
    """(3, 3) affine pixel map ``u' = (u - x0 + 0.5) * sx - 0.5``, ``v' = (v - y0 + 0.5) * sy - 0.5``."""
    return np.array(
        [[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5], [0.0, 0.0, 1.0]], dtype=np.float64
    )


def crop_resize_pixels(uv: object, x0: float, y0: float, sx: float, sy: float) -> np.ndarray:
    """Move pixels of an image into its crop at ``(x0, y0)`` resized by ``(sx, sy)``.

    Convention: pixel centres at integers: ``u' = (u - x0 + 0.5) * sx - 0.5``, ``v' = (v - y0 + 0.5) * sy - 0.5``.
    Agrees with ``Intrinsics.cropped(x0, y0, ...).resized(...)`` when ``sx = width' / crop width``.

    Args:
        uv: (N, 2) float64 pixels of the original image.
        x0, y0: top-left corner of the crop, pixels of the original image.
        sx, sy: scale factors (output size / crop size).

    Returns:
        (N, 2) float64 pixels of the cropped and resized image.
    """
    pts = as_array("uv", uv, (None, 2))
    out = np.empty_like(pts)
    out[:, 0] = (pts[:, 0] - x0 + 0.5) * sx - 0.5
    out[:, 1] = (pts[:, 1] - y0 + 0.5) * sy - 0.5
    return out


def project(K: object, points_optical: object) -> np.ndarray:
    """Pinhole projection, no distortion.

    Args:
        K: (3, 3) camera matrix, pixels.
        points_optical: (N, 3) float64 metres, ``optical`` frame; Z must be non-zero (no check of sign: points
            behind the camera project through the centre, mirrored).

    Returns:
        (N, 2) float64 pixels ``K X / Z`` (pixel-centre convention).
    """
    mat = as_camera_matrix("K", K)
    pts = as_array("points_optical", points_optical, (None, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pts[:, :2] / pts[:, 2:3]
    return _apply_K(mat, xy)


def unproject(K: object, pixels: object, depth_m: object) -> np.ndarray:
    """Inverse of :func:`project`: the points at z-depth ``depth_m`` behind pixels.

    Args:
        K: (3, 3) camera matrix, pixels.
        pixels: (N, 2) float64 pixels (undistorted image).
        depth_m: (N,) float64 z-depth (not range), metres.

    Returns:
        (N, 3) float64 metres, ``optical`` frame.
    """
    mat = as_camera_matrix("K", K)
    uv = as_array("pixels", pixels, (None, 2))
    depth = as_array("depth_m", depth_m, (uv.shape[0],))
    xy = normalize_pixels(mat, uv)
    return np.column_stack([xy * depth[:, None], depth])


def normalize_pixels(K: object, pixels: object) -> np.ndarray:
    """Normalised coordinates ``K⁻¹ (u, v, 1)`` (first two entries) of pixels; (N, 2) -> (N, 2) float64."""
    mat = as_camera_matrix("K", K)
    uv = as_array("pixels", pixels, (None, 2))
    fx, s, cx, fy, cy = mat[0, 0], mat[0, 1], mat[0, 2], mat[1, 1], mat[1, 2]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - s * y) / fx
    return np.column_stack([x, y])


def _apply_K(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels ``K (x, y, 1)`` of (N, 2) normalised coordinates."""
    return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])


def _distort_xy(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV distortion of normalised coordinates given as two (N,) arrays."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    return xd, yd


def _distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    xd, yd = _distort_xy(xy[:, 0], xy[:, 1], dist)
    return np.column_stack([xd, yd])


def distort_normalized(xy: object, distortion: object) -> np.ndarray:
    """Apply OpenCV's 5-parameter distortion to normalised coordinates.

    ``r² = x² + y²``, ``x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)``,
    ``y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y``.

    Args:
        xy: (N, 2) float64 undistorted normalised coordinates.
        distortion: (5,) ``[k1, k2, p1, p2, k3]``.

    Returns:
        (N, 2) float64 distorted normalised coordinates.
    """
    pts = as_array("xy", xy, (None, 2))
    dist = as_array("distortion", distortion, (5,))
    return _distort(pts, dist)


def _distort_jacobian(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries ``(dxd/dx, dxd/dy = dyd/dx, dyd/dy)`` of the (symmetric) Jacobian of the distortion."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    a = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    d = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, d


def undistort_normalized(xy_d: object, distortion: object) -> np.ndarray:
    """Invert :func:`distort_normalized`: the undistorted normalised coordinates of distorted ones.

    A few fixed-point iterations ``x = (x_d - tangential(x)) / radial(x)`` (OpenCV's scheme) give a warm start;
    Newton's method with the analytic Jacobian then converges quadratically, also where the fixed point converges
    slowly or not at all (strong distortion near the fold). For the Waymo FRONT model the fixed point alone needs
    ~12 iterations at the image corners to reach 1e-12 (OpenCV's default 5 leave ~5e-7, about 1e-3 px);
    Newton after the warm start needs 2-3. Vectorised over points, in cache-sized blocks.

    Args:
        xy_d: (N, 2) float64 distorted normalised coordinates.
        distortion: (5,) ``[k1, k2, p1, p2, k3]``.

    Returns:
        (N, 2) float64 undistorted normalised coordinates, with ``|distort(x) - x_d| < UNDISTORT_TOL`` (1e-12)
        per coordinate. Points where the model cannot be inverted (beyond the radius where it folds back, or
        where Newton fails to converge) come back as NaN.
    """
    target = as_array("xy_d", xy_d, (None, 2))
    dist = as_array("distortion", distortion, (5,))
    if not np.any(dist != 0.0):
        return target.copy()
    out = np.empty_like(target)
    # Blocks that stay in cache: several times faster than whole-image temporaries.
    for start in range(0, target.shape[0], _BLOCK):
        stop = start + _BLOCK
        out[start:stop] = _undistort_block(target[start:stop, 0].copy(), target[start:stop, 1].copy(), dist)
    return out


def _undistort_block(tx: np.ndarray, ty: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """:func:`undistort_normalized` of distorted coordinates ``(tx, ty)``, each (N,) float64 -> (N, 2)."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)

    with np.errstate(all="ignore"):
        # Warm start: fixed point, kept only where it improved on the identity start.
        x, y = tx.copy(), ty.copy()
        for _ in range(_FIXED_POINT_ITERATIONS):
            xx, yy, xy = x * x, y * y, x * y
            r2 = xx + yy
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x, y = (
                (tx - 2.0 * p1 * xy - p2 * (r2 + 2.0 * xx)) / radial,
                (ty - p1 * (r2 + 2.0 * yy) - 2.0 * p2 * xy) / radial,
            )
        xd, yd = _distort_xy(x, y, dist)
        x0d, y0d = _distort_xy(tx, ty, dist)
        worse = ~(np.maximum(np.abs(xd - tx), np.abs(yd - ty)) <= np.maximum(np.abs(x0d - tx), np.abs(y0d - ty)))
        x[worse], y[worse] = tx[worse], ty[worse]

        # Newton on the points not yet converged (the active set shrinks quadratically fast).
        active = np.arange(tx.shape[0])
        cx, cy = x, y
        for _ in range(_NEWTON_ITERATIONS):
            xd, yd = _distort_xy(cx, cy, dist)
            rx, ry = xd - tx[active], yd - ty[active]
            todo = ~(np.maximum(np.abs(rx), np.abs(ry)) < UNDISTORT_TOL * 1e-3)
            if not np.any(todo):
                break
            if not np.all(todo):
                active, cx, cy, rx, ry = active[todo], cx[todo], cy[todo], rx[todo], ry[todo]
            a, b, d = _distort_jacobian(cx, cy, dist)
            det = a * d - b * b
            cx = cx - (d * rx - b * ry) / det
            cy = cy - (a * ry - b * rx) / det
            x[active], y[active] = cx, cy
        # Converged, and on the invertible branch (positive definite Jacobian, as at the image centre).
        xd, yd = _distort_xy(x, y, dist)
        a, b, d = _distort_jacobian(x, y, dist)
        ok = (np.maximum(np.abs(xd - tx), np.abs(yd - ty)) < UNDISTORT_TOL) & (a * d - b * b > 0.0) & (a > 0.0)
    out = np.column_stack([x, y])
    out[~ok] = np.nan
    return out


def project_distorted(intr: Intrinsics, points_optical: object) -> np.ndarray:
    """Project points into the raw (distorted) image of ``intr``.

    Args:
        intr: intrinsics with their distortion.
        points_optical: (N, 3) float64 metres, ``optical`` frame, Z > 0 expected.

    Returns:
        (N, 2) float64 pixels ``K distort(X / Z, Y / Z)`` (pixel-centre convention); not clipped to the image.
    """
    pts = as_array("points_optical", points_optical, (None, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pts[:, :2] / pts[:, 2:3]
    return _apply_K(intr.K, _distort(xy, intr.distortion))


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """Viewing rays of every pixel centre of the (distorted) image of ``intr``.

    Returns:
        (height_px, width_px, 3) float64 rays ``(x, y, 1)`` in ``optical`` (unit z, not unit length):
        ``ray[v, u]`` is undistorted ``K⁻¹ (u, v, 1)``. NaN where the distortion cannot be inverted.
    """
    vv, uu = np.mgrid[0 : intr.height_px, 0 : intr.width_px].astype(np.float64)
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    xy = undistort_normalized(normalize_pixels(intr.K, uv), intr.distortion)
    rays = np.empty((intr.height_px * intr.width_px, 3))
    rays[:, :2] = xy
    rays[:, 2] = 1.0
    return rays.reshape(intr.height_px, intr.width_px, 3)


def undistort_crop_resize_maps(src: Intrinsics, dst: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Maps for ``cv2.remap`` that undistort, crop and resize a raw image in one pass.

    Build ``dst`` as ``src.undistorted().cropped(...).resized(...)`` (any ``K`` of the same camera works).
    ``dst.distortion`` is ignored: the output image is undistorted by definition.

    Convention: backward map. For each output pixel centre ``(u, v)`` of ``dst``: ``x = K_dst⁻¹ (u, v, 1)``,
    then the source pixel ``K_src distort(x)`` of the raw image; ``cv2.remap(raw, map_x, map_y, ...)`` samples
    the raw image there. Pixel centres at integers in both images (as ``cv2.remap`` expects).

    Args:
        src: intrinsics of the raw distorted image.
        dst: intrinsics of the output image (K, size).

    Returns:
        ``(map_x, map_y)``, each (dst.height_px, dst.width_px) float32 pixels of the raw image.
    """
    vv, uu = np.mgrid[0 : dst.height_px, 0 : dst.width_px].astype(np.float64)
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    src_uv = _apply_K(src.K, _distort(normalize_pixels(dst.K, uv), src.distortion))
    shape = (dst.height_px, dst.width_px)
    return src_uv[:, 0].reshape(shape).astype(np.float32), src_uv[:, 1].reshape(shape).astype(np.float32)
