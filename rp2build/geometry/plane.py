"""The road plane in ``world`` and in ``optical`` camera frames (``GEOMETRY.md``, "Road plane").

Convention: in ``world`` the plane is ``{X : m · X = e}`` with ``m`` the unit **up** normal, and the height of a
point is ``m · X - e`` (positive above the road). In an ``optical`` frame it is ``{X : n · X = d}`` with ``n``
the unit normal pointing **from the camera towards the road** (roughly +y) and ``d > 0`` the camera's height
above the road; the height of a point is ``d - n · X``. Both forms give the same height for the same point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array
from rp2build.geometry.frames import check_rigid

_UNIT_TOL = 1e-6


def _unit_normal(name: str, value: object) -> np.ndarray:
    normal = as_array(name, value, (3,)).copy()
    norm = float(np.linalg.norm(normal))
    if abs(norm - 1.0) > _UNIT_TOL:
        raise ShapeError(f"{name}: expected a unit vector, got norm {norm}")
    normal /= norm
    normal.setflags(write=False)
    return normal


def _finite_float(name: str, value: object) -> float:
    out = float(as_array(name, value, ()))
    return out


@dataclass(frozen=True)
class Plane:
    """The road plane in ``world``: ``{X : normal · X = offset_m}``.

    Attributes:
        normal: (3,) float64 unit **up** normal ``m``.
        offset_m: ``e``, metres.
    """

    normal: np.ndarray
    offset_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "normal", _unit_normal("normal", self.normal))
        object.__setattr__(self, "offset_m", _finite_float("offset_m", self.offset_m))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Plane):
            return NotImplemented
        return self.offset_m == other.offset_m and np.array_equal(self.normal, other.normal)

    def __hash__(self) -> int:
        return hash((self.normal.tobytes(), self.offset_m))

    def height_of(self, points_world: object) -> np.ndarray:
        """Heights ``m · X - e`` (metres, positive above the road) of (N, 3) float64 ``world`` points -> (N,)."""
        pts = as_array("points_world", points_world, (None, 3), finite=False)
        return pts @ self.normal - self.offset_m


@dataclass(frozen=True)
class CameraPlane:
    """The road plane in an ``optical`` camera frame: ``{X : normal · X = height_m}``.

    Attributes:
        normal: (3,) float64 unit normal ``n`` pointing from the camera towards the road (roughly +y).
        height_m: ``d``, the camera's height above the road, metres (positive when the camera is above it).
    """

    normal: np.ndarray
    height_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "normal", _unit_normal("normal", self.normal))
        object.__setattr__(self, "height_m", _finite_float("height_m", self.height_m))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraPlane):
            return NotImplemented
        return self.height_m == other.height_m and np.array_equal(self.normal, other.normal)

    def __hash__(self) -> int:
        return hash((self.normal.tobytes(), self.height_m))

    def height_of(self, points_optical: object) -> np.ndarray:
        """Heights ``d - n · X`` (metres, positive above the road) of (N, 3) float64 ``optical`` points -> (N,)."""
        pts = as_array("points_optical", points_optical, (None, 3), finite=False)
        return self.height_m - pts @ self.normal


def plane_in_camera(plane: Plane, optical_from_world: object) -> CameraPlane:
    """Express a ``world`` plane in a camera's ``optical`` frame.

    With ``X_c = R X_w + t`` (``optical_from_world``): ``n_c = -R m``, ``d_c = n_c · t - e``.

    Args:
        plane: the plane in ``world``.
        optical_from_world: (4, 4) rigid transform.
    """
    mat = check_rigid("optical_from_world", optical_from_world)
    n_c = -mat[:3, :3] @ plane.normal
    return CameraPlane(normal=n_c, height_m=float(n_c @ mat[:3, 3] - plane.offset_m))


def plane_in_world(cam_plane: CameraPlane, world_from_optical: object) -> Plane:
    """Inverse of :func:`plane_in_camera`: ``m = -R n_c``, ``e = m · t - d_c`` with ``X_w = R X_c + t``.

    Args:
        cam_plane: the plane in the camera's ``optical`` frame.
        world_from_optical: (4, 4) rigid transform.
    """
    mat = check_rigid("world_from_optical", world_from_optical)
    m = -mat[:3, :3] @ cam_plane.normal
    return Plane(normal=m, offset_m=float(m @ mat[:3, 3] - cam_plane.height_m))


def transfer_plane(cam_plane_s: CameraPlane, target_from_source: object) -> CameraPlane:
    """Move a camera plane from the source camera of a pair to the target camera.

    With ``X_t = R X_s + T``: ``n_t = R n_s``, ``d_t = d_s + n_t · T``.

    Args:
        cam_plane_s: the plane in the source ``optical`` frame.
        target_from_source: (4, 4) rigid ``optical_t_from_optical_s``.
    """
    mat = check_rigid("target_from_source", target_from_source)
    n_t = mat[:3, :3] @ cam_plane_s.normal
    return CameraPlane(normal=n_t, height_m=float(cam_plane_s.height_m + n_t @ mat[:3, 3]))


def fit_plane_least_squares(points_world: object, up_hint: object = (0.0, 0.0, 1.0)) -> Plane:
    """Least-squares (orthogonal distance) plane through points.

    Centred SVD in float64 (world coordinates sit kilometres from the origin: the centring keeps precision).

    Args:
        points_world: (N, 3) float64, N >= 3, ``world`` frame, metres.
        up_hint: (3,) direction the normal is oriented along (``m · up_hint > 0``).

    Returns:
        The plane minimising the sum of squared orthogonal distances, normal pointing up.

    Raises:
        ShapeError: fewer than 3 points, non-finite points, a zero ``up_hint``, or points on a line (degenerate).
    """
    pts = as_array("points_world", points_world, (None, 3))
    up = as_array("up_hint", up_hint, (3,))
    if pts.shape[0] < 3:
        raise ShapeError(f"points_world: a plane needs at least 3 points, got {pts.shape[0]}")
    if not np.linalg.norm(up) > 0.0:
        raise ShapeError("up_hint: must be non-zero")
    centre = pts.mean(axis=0)
    _, sing, vt = np.linalg.svd(pts - centre, full_matrices=False)
    if not sing[1] > 1e-9 * max(float(sing[0]), 1e-300):
        raise ShapeError("points_world: points are collinear or coincident, the plane is undefined")
    normal = vt[2] / np.linalg.norm(vt[2])
    if normal @ up < 0.0:
        normal = -normal
    return Plane(normal=normal, offset_m=float(normal @ centre))


def plane_tilt_rad(plane: Plane, up: object = (0.0, 0.0, 1.0)) -> float:
    """Angle (radians, in [0, π]) between the plane's up normal and the direction ``up`` ((3,), any length)."""
    u = as_array("up", up, (3,))
    norm = float(np.linalg.norm(u))
    if not norm > 0.0:
        raise ShapeError("up: must be non-zero")
    # atan2 of |cross| and dot: accurate for small angles, unlike arccos.
    return float(np.arctan2(np.linalg.norm(np.cross(plane.normal, u)), plane.normal @ u))
