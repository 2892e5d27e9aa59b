"""Waymo range images to points, in numpy (re-derived from the format description, no TensorFlow).

Convention: a range image is (H, W, C) with row 0 the **highest** beam and column ``c`` at azimuth
``(2 (W - c - 0.5) / W - 1) π - yaw(vehicle_from_lidar)`` in the lidar frame: azimuth decreases from left to
right, and for a lidar mounted level the centre of the image looks along the vehicle's +x (forward) whatever
the lidar's own yaw (column 0 looks backwards, column W/4 left). Channel 0 is range in metres (Euclidean
distance from the sensor; <= 0 means no return). Beam inclinations are stored lowest beam first and are reversed
here. A TOP ``lidar_pose`` pixel is ``world_from_vehicle`` at the moment that pixel was fired, as
roll, pitch, yaw (rad), x, y, z (m) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array
from rp2build.geometry.frames import rotation_from_rpy


def beam_inclinations(height: int, min_rad: float, max_rad: float, values_rad: np.ndarray | None = None) -> np.ndarray:
    """Inclination of each range-image row, row 0 the highest beam.

    Args:
        height: number of rows H.
        min_rad, max_rad: calibration ``beam_inclination.min`` / ``.max``.
        values_rad: calibration ``beam_inclination.values`` (lowest beam first), or None (or empty) when uniform.

    Returns:
        (H,) float64 radians: the stored values reversed, or ``min + (i + 0.5) / H (max - min)`` reversed.

    Raises:
        ShapeError: ``values_rad`` does not have H entries.
    """
    if values_rad is not None and len(values_rad) > 0:
        incl = as_array("beam_inclination.values", values_rad, (None,))
        if incl.shape[0] != height:
            raise ShapeError(f"beam_inclination.values: {incl.shape[0]} values for a range image of {height} rows")
    else:
        incl = min_rad + (np.arange(height) + 0.5) / height * (max_rad - min_rad)
    return incl[::-1].copy()


def column_azimuths(width: int, vehicle_from_lidar: np.ndarray) -> np.ndarray:
    """Azimuth of each range-image column in the lidar frame, (W,) float64 radians (decreasing)."""
    ext = as_array("vehicle_from_lidar", vehicle_from_lidar, (4, 4))
    yaw = np.arctan2(ext[1, 0], ext[0, 0])
    c = np.arange(width, dtype=np.float64)
    return (2.0 * (width - c - 0.5) / width - 1.0) * np.pi - yaw


def beam_directions_lidar(inclinations_rad: np.ndarray, azimuths_rad: np.ndarray) -> np.ndarray:
    """Unit ray direction of every range-image pixel in the lidar frame, (H, W, 3) float64."""
    incl = np.asarray(inclinations_rad, np.float64)[:, None]
    az = np.asarray(azimuths_rad, np.float64)[None, :]
    cos_i = np.cos(incl)
    return np.stack(np.broadcast_arrays(np.cos(az) * cos_i, np.sin(az) * cos_i, np.sin(incl)), axis=-1)


#: Ray directions in ``vehicle`` per (range image size, inclinations, extrinsic): the last few, 4 MB each for TOP.
_DIRECTIONS: dict[tuple, np.ndarray] = {}
_DIRECTIONS_KEPT = 4


def _vehicle_directions(height: int, width: int, inclinations: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """(H * W, 3) float64 unit ray of every range-image pixel (C order), rotated into ``vehicle``; cached."""
    key = (height, width, inclinations.tobytes(), extrinsic.tobytes())
    dirs = _DIRECTIONS.get(key)
    if dirs is None:
        lidar = beam_directions_lidar(inclinations, column_azimuths(width, extrinsic)).reshape(-1, 3)
        dirs = lidar @ extrinsic[:3, :3].T
        dirs.setflags(write=False)
        while len(_DIRECTIONS) >= _DIRECTIONS_KEPT:
            _DIRECTIONS.pop(next(iter(_DIRECTIONS)))
        _DIRECTIONS[key] = dirs
    return dirs


def range_image_to_points(
    range_m: np.ndarray, vehicle_from_lidar: np.ndarray, inclinations_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points of a range image in the sensor-time ``vehicle`` frame.

    Args:
        range_m: (H, W) float range channel; pixels with range <= 0 (or NaN) have no return.
        vehicle_from_lidar: (4, 4) extrinsic.
        inclinations_rad: (H,) from :func:`beam_inclinations` (row 0 highest).

    Returns:
        points: (N, 3) float64 in ``vehicle`` (pose of the moment each pixel was fired, not corrected),
            ``p = E[:3, :3] (r cos(az) cos(incl), r sin(az) cos(incl), r sin(incl)) + E[:3, 3]``.
        flat_index: (N,) int64 index of each point's pixel in the C-order flattened (H, W) image, increasing.
    """
    rng = as_array("range", range_m, (None, None), finite=False)
    h, w = rng.shape
    incl = as_array("inclinations", inclinations_rad, (h,))
    ext = as_array("vehicle_from_lidar", vehicle_from_lidar, (4, 4))
    flat_range = rng.reshape(-1)
    flat = np.flatnonzero(flat_range > 0)  # NaN compares False: no return
    # The unit rays of every pixel, already in vehicle, are the same for every frame of the sensor.
    dirs = _vehicle_directions(h, w, incl, ext)[flat]
    dirs *= flat_range[flat, None]
    dirs += ext[:3, 3]
    return dirs, flat


def pose_image_to_transforms(pose_image: np.ndarray, flat_index: np.ndarray) -> np.ndarray:
    """Per-pixel ``world_from_vehicle`` of the TOP ``lidar_pose`` range image at the given pixels.

    Args:
        pose_image: (H, W, 6) roll, pitch, yaw (rad), x, y, z (m).
        flat_index: (N,) pixel indices into the C-order flattened (H, W).

    Returns:
        (N, 4, 4) float64, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
    """
    pose = as_array("lidar_pose", pose_image, (None, None, 6), finite=False).reshape(-1, 6)[flat_index]
    out = np.zeros((pose.shape[0], 4, 4))
    out[:, :3, :3] = rotation_from_rpy(pose[:, 0], pose[:, 1], pose[:, 2])
    out[:, :3, 3] = pose[:, 3:6]
    out[:, 3, 3] = 1.0
    return out


def correct_sweep(
    points_vehicle_fired: np.ndarray, world_from_vehicle_fired: np.ndarray, vehicle_from_world_frame: np.ndarray
) -> np.ndarray:
    """Move points from their own firing-time vehicle frames into the frame's ``vehicle`` frame.

    Args:
        points_vehicle_fired: (N, 3) each point in the vehicle frame at the moment it was fired.
        world_from_vehicle_fired: (N, 4, 4) per-pixel poses from :func:`pose_image_to_transforms`.
        vehicle_from_world_frame: (4, 4) ``inv(vehicle_pose.world_from_vehicle)`` of the frame.

    Returns:
        (N, 3) float64 in the frame's ``vehicle`` frame: ``vehicle_from_world @ world_from_vehicle_fired @ p``.
    """
    pts = as_array("points", points_vehicle_fired, (None, 3))
    poses = as_array("world_from_vehicle_fired", world_from_vehicle_fired, (pts.shape[0], 4, 4))
    inv = as_array("vehicle_from_world", vehicle_from_world_frame, (4, 4))
    # Per point first into world (float64 keeps ~1e-12 m at 15 km from the origin), then one 3x3 product.
    rot = poses[:, :3, :3]
    world = rot[:, :, 0] * pts[:, 0:1] + rot[:, :, 1] * pts[:, 1:2] + rot[:, :, 2] * pts[:, 2:3] + poses[:, :3, 3]
    return world @ inv[:3, :3].T + inv[:3, 3]


def correct_sweep_from_pose_image(
    points_vehicle_fired: np.ndarray,
    pose_image: np.ndarray,
    flat_index: np.ndarray,
    vehicle_from_world_frame: np.ndarray,
) -> np.ndarray:
    """:func:`pose_image_to_transforms` followed by :func:`correct_sweep`, fused (no (N, 4, 4) intermediate).

    A column of the TOP range image fires at one instant, so its pose pixels are normally all equal: then
    ``vehicle_from_world @ world_from_vehicle_fired`` is composed once per column (W of them, not N) and
    applied as one affine map per point. Otherwise each point goes through its own pose as in
    :func:`correct_sweep`. Both agree to float64 rounding (~1e-12 m).

    Args:
        points_vehicle_fired: (N, 3) each point in the vehicle frame at the moment it was fired.
        pose_image: (H, W, 6) TOP ``lidar_pose``: roll, pitch, yaw (rad), x, y, z (m) of ``world_from_vehicle``.
        flat_index: (N,) pixel of each point in the C-order flattened (H, W).
        vehicle_from_world_frame: (4, 4) ``inv(vehicle_pose.world_from_vehicle)`` of the frame.

    Returns:
        (N, 3) float64 in the frame's ``vehicle`` frame.
    """
    pts = as_array("points", points_vehicle_fired, (None, 3))
    dtype = pose_image.dtype if isinstance(pose_image, np.ndarray) and pose_image.dtype.kind == "f" else np.float64
    image = as_array("lidar_pose", pose_image, (None, None, 6), dtype=dtype, finite=False)
    idx = np.asarray(flat_index, dtype=np.int64)
    if idx.shape != (pts.shape[0],):
        raise ShapeError(f"flat_index: expected shape ({pts.shape[0]},), got {idx.shape}")
    inv = as_array("vehicle_from_world", vehicle_from_world_frame, (4, 4))
    h, w = image.shape[:2]
    if idx.size == 0:  # an empty return (TOP's second returns are often all empty)
        return np.zeros((0, 3))
    if h > 1 and np.array_equal(image, np.broadcast_to(image[:1], image.shape)):
        column = image[0].astype(np.float64)  # (W, 6)
        rot = rotation_from_rpy(column[:, 0], column[:, 1], column[:, 2])  # (W, 3, 3) world_from_vehicle_fired
        # vehicle_from_vehicle_fired per column: inv R_c and inv t_c + t_inv (the world offset cancels here).
        affine = np.empty((w, 3, 4))
        affine[:, :, :3] = np.einsum("ij,cjk->cik", inv[:3, :3], rot)
        affine[:, :, 3] = column[:, 3:6] @ inv[:3, :3].T + inv[:3, 3]
        coef = np.ascontiguousarray(affine.reshape(w, 12).T)  # (12, W): one row per matrix entry
        cols = idx % w
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        out = np.empty_like(pts)
        for r in range(3):
            acc = coef[4 * r][cols] * x
            acc += coef[4 * r + 1][cols] * y
            acc += coef[4 * r + 2][cols] * z
            acc += coef[4 * r + 3][cols]
            out[:, r] = acc
        return out
    p = image.reshape(-1, 6)[idx].astype(np.float64)  # (N, 6)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    # Rx(roll), then Ry(pitch), then Rz(yaw): R = Rz Ry Rx applied right to left.
    cr, sr = np.cos(p[:, 0]), np.sin(p[:, 0])
    y, z = cr * y - sr * z, sr * y + cr * z
    cp, sp = np.cos(p[:, 1]), np.sin(p[:, 1])
    x, z = cp * x + sp * z, cp * z - sp * x
    cy, sy = np.cos(p[:, 2]), np.sin(p[:, 2])
    x, y = cy * x - sy * y, sy * x + cy * y
    world = np.stack([x + p[:, 3], y + p[:, 4], z + p[:, 5]], axis=1)
    return world @ inv[:3, :3].T + inv[:3, 3]
