"""``rp2build build-samples``: the sample rows of ``SAMPLES.md``, one Parquet shard per segment.

For each extracted segment (one unit of work, marker ``OUT/build_samples/<split>/<segment>/_DONE.json``) and
each planned pair ``(camera, target t, source s)`` of its ``segment.json``, in order of ``(t, camera)``:

1. decode both JPEGs; undistort, crop and resize in one ``cv2.remap`` with the configured filter (maps built once
   per camera; the area filter alone needs a ``cv2.resize`` after the remap); the stored ``K`` is
   ``raw.undistorted().cropped(...).resized(...)``. A frame that is the source of one pair and the target of the
   next (``s = t - 1``) is decoded, resampled and encoded once for both;
2. ``target_from_source`` from the camera-time poses, as a relative transform (the world offset of a real
   segment, ~15 km, cancels before any rounding);
3. the road plane of the target frame (fitted, or the ``prior``: the ground ``z = 0`` of the target frame's
   ``vehicle`` frame) in both cameras, the road homography ``H`` and the warped source;
4. the sparse ground truth from the target frame's LiDAR: z-buffered projection, a visibility test against
   points the LiDAR sees but the camera cannot (:func:`visible_points`), depth, height, gamma, label;
5. QA: mean grey difference between target and source on road ground-truth pixels, unwarped and warped.

Expected gaps are skipped and counted per reason in the marker (``plane_failed:<reason>``, ``no_lidar``,
``no_road_points``, ``invalid_pose``); the plan's own skips stay in ``plan_skipped`` (``make-splits`` already
counts them from the extract marker). Only the current pair's images are decoded at any time; the shard writer
buffers one row group of encoded rows. Same input and config give byte-identical shards.
"""

from __future__ import annotations

import functools
import math
import shutil
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from rp2build.config import BuildSamplesConfig, config_as_dict
from rp2build.errors import InputError, Rp2Error, StageError
from rp2build.geometry.camera import Intrinsics, undistort_crop_resize_maps
from rp2build.geometry.frames import CAM_FROM_OPTICAL, check_rigid, invert_rigid, transform_from_waymo
from rp2build.geometry.parallax import road_homography
from rp2build.geometry.plane import CameraPlane, Plane, plane_in_camera
from rp2build.geometry.projection import project_sparse
from rp2build.io.atomic import is_done, mark_done, read_json, read_marker, reset_unit, write_bytes, write_json
from rp2build.io.npz import npz_bytes
from rp2build.io.samples import ShardWriter, encode_image, table_rows
from rp2build.runner import SegmentTask, run_segments
from rp2build.scenes import SegmentFeatures, classify_scene
from rp2build.sources.records import CAMERA_NAMES, ROAD_CLASSES

STAGE = "build_samples"
#: A ground-truth point counts as road in the QA when closer than this to the plane (metres).
ROAD_HEIGHT_TOL_M = 0.05
#: Waymo TOP range image: beams and columns (used when the calibration gives no per-beam inclinations).
TOP_BEAMS = 64
TOP_COLUMNS = 2650
#: Read buffer of the streaming Parquet readers (bytes): keeps memory at a few rows, not a row group.
_READ_BUFFER = 1 << 22
_INTERPOLATION = {"lanczos": cv2.INTER_LANCZOS4, "linear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA}


def stage_dir(out: str | Path) -> Path:
    """``OUT/build_samples``."""
    return Path(out) / STAGE


def unit_dir(out: str | Path, split: str, segment: str) -> Path:
    """``OUT/build_samples/<split>/<segment>``: the unit folder (marker) of one segment."""
    return stage_dir(out) / split / segment


def shard_path(out: str | Path, split: str, segment: str) -> Path:
    """``OUT/samples/<split>/<segment>.parquet``."""
    return Path(out) / "samples" / split / f"{segment}.parquet"


def npz_dir(out: str | Path, split: str, segment: str) -> Path:
    """``OUT/npz/<split>/<segment>``."""
    return Path(out) / "npz" / split / segment


def sample_id(segment: str, camera: int, target_us: int) -> str:
    """``<segment>/<CAMERA_NAME>/<target timestamp_us>`` (``SAMPLES.md``)."""
    return f"{segment}/{CAMERA_NAMES[int(camera)]}/{int(target_us)}"


# ----------------------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------------------


def relative_transform(world_from_a: np.ndarray, world_from_b: np.ndarray) -> np.ndarray:
    """``a_from_b = inv(world_from_a) @ world_from_b`` without forming ``inv(world_from_a)``.

    Convention: the translations are subtracted first (``R_aᵀ (t_b - t_a)``), so a large common world offset
    cancels before it can cost precision.

    Args:
        world_from_a, world_from_b: (4, 4) float64 rigid transforms.

    Returns:
        (4, 4) float64 ``a_from_b``.
    """
    a = check_rigid("world_from_a", world_from_a)
    b = check_rigid("world_from_b", world_from_b)
    out = np.eye(4)
    out[:3, :3] = a[:3, :3].T @ b[:3, :3]
    out[:3, 3] = a[:3, :3].T @ (b[:3, 3] - a[:3, 3])
    return out


def orthonormalized(transform: np.ndarray) -> np.ndarray:
    """A (4, 4) transform with its rotation block replaced by the nearest rotation (SVD).

    Poses and extrinsics in the wild are sometimes stored in float32 or rounded: their rotations are then
    orthonormal to ~1e-7 only, and identities such as ``n_t = R n_s`` would hold to that, not to rounding.
    """
    out = np.array(transform, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[:3, :3])
    rot = u @ vt
    if np.linalg.det(rot) < 0:  # not a rotation at all: leave it to check_rigid to complain
        return out
    out[:3, :3] = rot
    return out


@dataclass(frozen=True)
class _Pose:
    world_from_vehicle: np.ndarray | None  # (4, 4) vehicle_pose of the frame
    camera_world_from_vehicle: np.ndarray | None  # (4, 4) camera-time pose
    speed_mps: float


def _read_poses(path: Path, segment: str) -> dict[tuple[int, int], _Pose]:
    try:
        table = pq.read_table(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read poses: {exc}", segment=segment, path=str(path)) from exc
    cols = {name: table.column(name).to_pylist() for name in table.column_names}
    out = {}
    for i, (t, cam) in enumerate(zip(cols["timestamp_us"], cols["camera"], strict=True)):
        mats = []
        for name in ("world_from_vehicle", "camera_world_from_vehicle"):
            value = cols[name][i]
            mat = None if value is None else np.asarray(value, dtype=np.float64).reshape(4, 4)
            mats.append(orthonormalized(mat) if mat is not None and np.all(np.isfinite(mat)) else None)
        speed = cols["speed_mps"][i]
        out[(int(t), int(cam))] = _Pose(mats[0], mats[1], float("nan") if speed is None else float(speed))
    return out


# ----------------------------------------------------------------------------------------------------------
# Streaming readers of the extract files (sorted by key): only the rows still needed are held
# ----------------------------------------------------------------------------------------------------------


class _SortedRows:
    """Rows of a Parquet file sorted by key, streamed forward; rows some pending pair needs are cached.

    ``get(key)`` reads forward until ``key`` (cached) or a larger key (absent: None). ``release(key)`` drops a
    row once its last user is done. Memory: the rows cached ahead of use (a few for ``s = t - 1``).
    """

    def __init__(self, path: Path, key_columns: tuple[str, ...], columns: tuple[str, ...], uses: Counter):
        self.path = path
        self.key_columns = key_columns
        self.uses = uses
        pf = pq.ParquetFile(str(path), pre_buffer=False, buffer_size=_READ_BUFFER)
        self._batches = pf.iter_batches(batch_size=2, columns=[*key_columns, *columns])
        self._cache: dict[Any, dict[str, Any]] = {}
        self._last: Any = None
        self._done = False

    def _key(self, row: dict[str, Any]) -> Any:
        vals = tuple(int(row[c]) for c in self.key_columns)
        return vals[0] if len(vals) == 1 else vals

    def _advance(self) -> bool:
        if self._done:
            return False
        try:
            batch = next(self._batches)
        except StopIteration:
            self._done = True
            return False
        for row in table_rows(pa.Table.from_batches([batch])):
            key = self._key(row)
            if self._last is not None and key <= self._last:
                raise InputError(f"rows not sorted by {self.key_columns} (key {key} after {self._last})",
                                 path=str(self.path))
            self._last = key
            if self.uses.get(key, 0) > 0:
                self._cache[key] = row
        return True

    def get(self, key: Any) -> dict[str, Any] | None:
        while key not in self._cache:
            if self._last is not None and self._last > key:
                return None
            if not self._advance():
                return None
        return self._cache[key]

    def release(self, key: Any) -> None:
        self.uses[key] -= 1
        if self.uses[key] <= 0:
            self._cache.pop(key, None)


# ----------------------------------------------------------------------------------------------------------
# Cameras and images
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _CameraSetup:
    """Everything per camera that is built once: maps, the stored intrinsics, the valid region."""

    camera: int
    raw: Intrinsics
    stored: Intrinsics
    map_x: np.ndarray  # (H, W) float32 raw pixels of the remap's output (the stored image, or the crop)
    map_y: np.ndarray
    remap_interpolation: int  # cv2 flag of the remap
    resize: bool  # a cv2.resize (area filter) follows the remap
    valid: np.ndarray  # (H, W) uint8 255 where the stored image has data from the raw image (eroded)
    optical_from_vehicle_cam: np.ndarray  # (4, 4) inv(vehicle_from_cam @ CAM_FROM_OPTICAL)
    vehicle_from_optical: np.ndarray  # (4, 4) vehicle_from_cam @ CAM_FROM_OPTICAL


def _calibration(d: dict[str, Any]) -> tuple[Intrinsics, np.ndarray]:
    intr = Intrinsics.from_waymo(
        float(d["f_u_px"]), float(d["f_v_px"]), float(d["c_u_px"]), float(d["c_v_px"]),
        np.asarray(d["distortion"], dtype=np.float64), int(d["width_px"]), int(d["height_px"]),
        d.get("distortion_model", "plumb_bob"),
    )  # fmt: skip
    return intr, orthonormalized(transform_from_waymo(d["vehicle_from_cam"]))


def _camera_setup(camera: int, cal: dict[str, Any], config: BuildSamplesConfig) -> _CameraSetup:
    raw, vehicle_from_cam = _calibration(cal)
    x0, y0, cw, ch = (int(v) for v in config.crop)
    cropped = raw.undistorted().cropped(x0, y0, cw, ch)
    scaled = (cw, ch) != tuple(config.resize)
    stored = cropped.resized(*config.resize) if scaled else cropped
    # One resampling pass: undistort, crop and resize composed into one map (built once per camera), sampled
    # with the configured filter; only the area filter (a box average over the source pixels, which no remap
    # does) needs the crop first and a resize after it. Without a resize the undistortion is linear.
    two_pass = scaled and config.interpolation == "area"
    map_x, map_y = undistort_crop_resize_maps(raw, cropped if two_pass else stored)
    flag = _INTERPOLATION[config.interpolation] if scaled and not two_pass else cv2.INTER_LINEAR
    ones = np.full((raw.height_px, raw.width_px), 255, np.uint8)
    valid = cv2.remap(ones, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if two_pass:
        valid = cv2.resize(valid, tuple(config.resize), interpolation=cv2.INTER_LINEAR)
    valid = np.where(valid == 255, 255, 0).astype(np.uint8)
    # The resampling filters reach a few pixels: keep only pixels whose neighbourhood is all image.
    valid = cv2.erode(valid, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    vehicle_from_optical = vehicle_from_cam @ CAM_FROM_OPTICAL
    return _CameraSetup(
        camera=camera, raw=raw, stored=stored, map_x=map_x, map_y=map_y, remap_interpolation=flag, resize=two_pass,
        valid=valid,
        optical_from_vehicle_cam=invert_rigid(vehicle_from_optical), vehicle_from_optical=vehicle_from_optical,
    )  # fmt: skip


def _process_image(jpeg: bytes, cam: _CameraSetup, config: BuildSamplesConfig, where: str) -> np.ndarray:
    """Decode, then undistort + crop + resize in one remap (area filter: remap, then resize): the stored
    (H, W, 3) uint8 BGR image."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{where}: cannot decode the JPEG ({len(jpeg)} bytes)")
    if img.shape[:2] != (cam.raw.height_px, cam.raw.width_px):
        raise InputError(
            f"{where}: image is {img.shape[1]}x{img.shape[0]}, calibration says {cam.raw.width_px}x{cam.raw.height_px}"
        )
    out = cv2.remap(img, cam.map_x, cam.map_y, cam.remap_interpolation, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0)  # fmt: skip
    if cam.resize:
        size = (cam.stored.width_px, cam.stored.height_px)
        out = cv2.resize(out, size, interpolation=_INTERPOLATION[config.interpolation])
    return out


# ----------------------------------------------------------------------------------------------------------
# Ground truth
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LidarSpacing:
    """Angular spacing of the LiDAR samples, for the size of a point's footprint in the image.

    Attributes:
        lidar_in_vehicle: (3,) float64 LiDAR origin in ``vehicle`` (metres).
        lidar_from_vehicle_rotation: (3, 3) float64.
        inclinations_rad: (B,) float64 beam inclinations, ascending.
        azimuth_step_rad: horizontal spacing.
    """

    lidar_in_vehicle: np.ndarray
    lidar_from_vehicle_rotation: np.ndarray
    inclinations_rad: np.ndarray
    azimuth_step_rad: float

    @classmethod
    def from_calibration(cls, cal: dict[str, Any] | None, columns: int = TOP_COLUMNS) -> LidarSpacing:
        """From ``segment.json``'s ``lidars["1"]`` (TOP); defaults to the real TOP when absent."""
        if cal is None:
            vfl = np.eye(4)
            vfl[:3, 3] = (1.43, 0.0, 2.184)
            lo, hi, incl = -0.306, 0.044, None
        else:
            vfl = transform_from_waymo(cal["vehicle_from_lidar"])
            lo, hi = float(cal["beam_inclination_min_rad"]), float(cal["beam_inclination_max_rad"])
            incl = cal.get("beam_inclinations_rad")
        if incl is None or len(incl) < 2:
            incl = lo + (np.arange(TOP_BEAMS) + 0.5) / TOP_BEAMS * (hi - lo)
        return cls(
            lidar_in_vehicle=vfl[:3, 3].copy(),
            lidar_from_vehicle_rotation=vfl[:3, :3].T.copy(),
            inclinations_rad=np.sort(np.asarray(incl, dtype=np.float64)),
            azimuth_step_rad=2.0 * math.pi / columns,
        )

    def of_points(self, points_vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per point: range from the LiDAR (metres), local vertical and horizontal spacing (radians); (N,) each."""
        rel = (points_vehicle - self.lidar_in_vehicle) @ self.lidar_from_vehicle_rotation.T
        rng = np.linalg.norm(rel, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            elev = np.arcsin(np.clip(rel[:, 2] / rng, -1.0, 1.0))
        inc = self.inclinations_rad
        gaps = np.diff(inc)
        # Spacing at an elevation: the larger of the two gaps around the nearest beam (conservative).
        centres = 0.5 * (inc[1:] + inc[:-1])
        pos = np.searchsorted(centres, elev)  # index of the nearest beam
        left = gaps[np.clip(pos - 1, 0, gaps.size - 1)]
        right = gaps[np.clip(pos, 0, gaps.size - 1)]
        return rng, np.maximum(left, right), np.full(rng.shape, self.azimuth_step_rad)


def visible_points(
    u_px: np.ndarray,
    v_px: np.ndarray,
    depth_m: np.ndarray,
    half_u_px: np.ndarray,
    up_px: np.ndarray,
    down_px: np.ndarray,
    width: int,
    height: int,
    margin: float,
) -> np.ndarray:
    """Visibility test of projected LiDAR points: which ones the camera can see.

    Each point covers a rectangle of the image around its pixel: ``±half_u_px`` across, ``up_px`` rows above
    (smaller v) and ``down_px`` rows below: the surface patch between it and its LiDAR neighbours. A point is
    hidden when the patch of another point covers its pixel at a depth smaller than ``depth / (1 + margin)``.
    The LiDAR sits above and behind the camera, so it sees over and behind object edges; such points fall
    inside the image of the nearer object, whose patches tile it.

    Args:
        u_px, v_px: (N,) float64 sub-pixel positions inside the image.
        depth_m: (N,) float64 z-depths, > 0.
        half_u_px, up_px, down_px: (N,) int footprint extents, pixels (>= 0).
        width, height: image size.
        margin: relative depth margin.

    Returns:
        (N,) bool, True where visible.
    """
    col = np.rint(u_px.astype(np.float32)).astype(np.int64)
    row = np.rint(v_px.astype(np.float32)).astype(np.int64)
    pix = row * width + col
    nearest = np.full((height, width), np.inf, np.float32)
    depth32 = depth_m.astype(np.float32)
    hu_all, up_all, down_all = (np.asarray(a, np.int64) for a in (half_u_px, up_px, down_px))
    # One int64 code per footprint (row-major over the three extents): sorts like the rows, far cheaper.
    base = int(max(hu_all.max(initial=0), up_all.max(initial=0), down_all.max(initial=0))) + 1
    codes, inverse = np.unique((hu_all * base + up_all) * base + down_all, return_inverse=True)
    inverse = inverse.reshape(-1)
    for g, code in enumerate(codes.tolist()):
        hu, rest = divmod(code, base * base)
        up, down = divmod(rest, base)
        sel = inverse == g
        zbuf = np.full(height * width, np.inf, np.float32)
        order = np.argsort(-depth32[sel], kind="stable")  # far first: the nearest write wins
        zbuf[pix[sel][order]] = depth32[sel][order]
        zimg = zbuf.reshape(height, width)
        if hu or up or down:
            # dst(y) = min over src rows y - down .. y + up: a point at row r covers rows r - up .. r + down.
            kernel = np.ones((up + down + 1, 2 * hu + 1), np.uint8)
            zimg = cv2.erode(zimg, kernel, anchor=(hu, down), borderType=cv2.BORDER_CONSTANT,
                             borderValue=float("inf"))
        np.minimum(nearest, zimg, out=nearest)
    return depth_m <= (1.0 + margin) * nearest.reshape(-1)[pix].astype(np.float64)


@dataclass(frozen=True)
class GroundTruth:
    """The sparse ground truth of a target image (M kept points, ordered by pixel).

    Attributes:
        u_px, v_px: (M,) float64 sub-pixel positions; col, row: (M,) int64 their pixels.
        points_optical: (M, 3) float64 target ``optical`` frame.
        depth_m, height_m, gamma: (M,) float64.
        label: (M,) int8 (0 where unlabelled).
        projected, hidden: points inside the image before the z-buffer, points the visibility test dropped.
    """

    u_px: np.ndarray
    v_px: np.ndarray
    col: np.ndarray
    row: np.ndarray
    points_optical: np.ndarray
    depth_m: np.ndarray
    height_m: np.ndarray
    gamma: np.ndarray
    label: np.ndarray
    projected: int
    hidden: int


def ground_truth(
    points_vehicle: np.ndarray,
    labels: np.ndarray,
    optical_from_vehicle: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    plane_t: CameraPlane,
    spacing: LidarSpacing,
    config: BuildSamplesConfig,
) -> GroundTruth:
    """The ground truth of a target image from the LiDAR points of the target frame.

    Args:
        points_vehicle: (N, 3) float64, the target frame's ``vehicle`` frame (at its ``vehicle_pose`` time).
        labels: (N,) int8 semantic classes (0 where unlabelled).
        optical_from_vehicle: (4, 4) target ``optical`` from that ``vehicle`` frame.
        K: (3, 3) stored target camera matrix; width, height: stored image size.
        plane_t: the road plane in the target camera.
        spacing: the LiDAR's angular spacing (footprints of the visibility test).
        config: visibility parameters.
    """
    pts = points_vehicle @ optical_from_vehicle[:3, :3].T + optical_from_vehicle[:3, 3]
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pts[:, 0] / z + K[0, 1] * pts[:, 1] / z + K[0, 2]
        v = K[1, 1] * pts[:, 1] / z + K[1, 2]
    ok = np.isfinite(pts).all(axis=1) & (z >= 0.1) & (u > -1.0) & (u < width) & (v > -1.0) & (v < height)
    idx = np.flatnonzero(ok)
    col = np.rint(u[idx].astype(np.float32)).astype(np.int64)
    row = np.rint(v[idx].astype(np.float32)).astype(np.int64)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    idx = idx[inside]

    # Footprints: half the gap to the LiDAR neighbours around a point, except above points that stand on
    # something (object tops): the LiDAR, higher than the camera, sees over an object's top edge, which may lie
    # up to a full beam gap above its highest LiDAR row; there the patch reaches the full gap upwards.
    rng, step_v, step_u = spacing.of_points(points_vehicle[idx])
    scale = rng / z[idx]
    gap_u, gap_v = K[0, 0] * step_u * scale, K[1, 1] * step_v * scale
    h = plane_t.height_m - pts[idx] @ plane_t.normal
    k = config.visibility_footprint
    min_half = max(0, int(config.visibility_window_px) // 2)
    cap = int(config.visibility_max_half_px)

    def extent(gap_px: np.ndarray, frac: float | np.ndarray) -> np.ndarray:
        return np.clip(np.ceil(gap_px * frac - 0.5), min_half, cap).astype(np.int64)

    object_top = np.where(h > config.visibility_object_height_m, max(k, config.visibility_edge_footprint), k)
    vis = visible_points(u[idx], v[idx], z[idx], extent(gap_u, k), extent(gap_v, object_top), extent(gap_v, k),
                         width, height, config.visibility_margin)

    seen = idx[vis]
    sp = project_sparse(pts[seen], K, width, height)
    keep = seen[sp.index]
    X = pts[keep]
    depth = X[:, 2].copy()
    h = plane_t.height_m - X @ plane_t.normal
    return GroundTruth(
        u_px=sp.u_px, v_px=sp.v_px, col=sp.col, row=sp.row, points_optical=X, depth_m=depth, height_m=h,
        gamma=h / depth, label=labels[keep].astype(np.int8), projected=int(idx.size), hidden=int((~vis).sum()),
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------
# One pair
# ----------------------------------------------------------------------------------------------------------


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0


class _FrameImage:
    """One stored image of a frame and what every pair using it needs of it, each computed once, on demand.

    Attributes:
        image: (H, W, 3) uint8 BGR, undistorted, cropped, resized.
        grey: (H, W) float32 0..1 (the QA road errors).
        encoded: the bytes stored in a sample (``image_format``).
    """

    def __init__(self, image: np.ndarray, config: BuildSamplesConfig):
        self.image = image
        self._config = config
        self._grey: np.ndarray | None = None
        self._encoded: bytes | None = None

    @property
    def grey(self) -> np.ndarray:
        if self._grey is None:
            self._grey = _grey(self.image)
        return self._grey

    @property
    def encoded(self) -> bytes:
        if self._encoded is None:
            c = self._config
            self._encoded = encode_image(self.image, c.image_format, png_compression=c.png_compression,
                                         jpeg_quality=c.jpeg_quality)  # fmt: skip
        return self._encoded


def _row_values(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]



def _dense(gt: GroundTruth, values: np.ndarray, width: int, height: int) -> np.ndarray:
    out = np.full((height, width), np.nan, np.float32)
    out[gt.row, gt.col] = values.astype(np.float32)
    return out


def _dense_label(gt: GroundTruth, width: int, height: int) -> np.ndarray:
    out = np.zeros((height, width), np.int8)
    out[gt.row, gt.col] = gt.label
    return out


# ----------------------------------------------------------------------------------------------------------
# One segment
# ----------------------------------------------------------------------------------------------------------


def _read_planes(path: Path, segment: str) -> dict[int, dict[str, Any]]:
    try:
        rows = pq.read_table(path).to_pylist()
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read planes: {exc}", segment=segment, path=str(path)) from exc
    return {int(r["timestamp_us"]): r for r in rows}


class _Skip(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _world_plane(config: BuildSamplesConfig, planes: dict[int, dict[str, Any]], target_us: int,
                 pose_t: _Pose) -> tuple[Plane, str, int, float]:
    """(plane in world, plane_source, inliers, rmse) of the target frame."""
    if config.plane == "prior":
        wfv = pose_t.world_from_vehicle
        if wfv is None:
            raise _Skip("invalid_pose")
        m = wfv[:3, 2] / np.linalg.norm(wfv[:3, 2])
        return Plane(normal=m, offset_m=float(m @ wfv[:3, 3])), "prior", 0, float("nan")
    row = planes.get(target_us)
    if row is None:
        raise _Skip("plane_failed:missing")
    if not row["ok"]:
        raise _Skip(f"plane_failed:{row.get('reason') or 'unknown'}")
    normal = np.asarray(row["normal_world"], dtype=np.float64)
    plane = Plane(normal=normal / np.linalg.norm(normal), offset_m=float(row["offset_m"]))
    rmse = row.get("rmse_m")
    return plane, "lidar", int(row.get("inliers") or 0), float("nan") if rmse is None else float(rmse)


class _SegmentBuilder:
    def __init__(self, config: BuildSamplesConfig, task: SegmentTask):
        self.config = config
        self.task = task
        out = Path(config.out)
        self.ext = out / "extract" / task.split / task.segment
        if not is_done(self.ext):
            raise InputError("extract has not completed this segment (no marker)", segment=task.segment,
                             path=str(self.ext))
        self.info = read_json(self.ext / "segment.json")
        self.planes: dict[int, dict[str, Any]] = {}
        if config.plane == "lidar":
            fp = out / "fit_planes" / task.split / task.segment
            if not is_done(fp):
                raise InputError("fit-planes has not completed this segment (no marker)", segment=task.segment,
                                 path=str(fp))
            self.planes = _read_planes(fp / "planes.parquet", task.segment)
        features = SegmentFeatures.from_dict(self.info["features"])
        self.features = features
        self.scene, _ = classify_scene(features, config.scenes)
        self.poses = _read_poses(self.ext / "poses.parquet", task.segment)
        self.spacing = LidarSpacing.from_calibration((self.info.get("lidars") or {}).get("1"), config.lidar_columns)
        self.cameras: dict[tuple[int, int], _CameraSetup] = {}
        self.pairs = sorted((int(t), int(c), int(s)) for c, t, s in self.info["plan"]["pairs"])

    def camera(self, cam: int, t: int | None = None) -> _CameraSetup:
        """The camera as the image of frame ``t`` was taken: its calibration in force at ``t`` (``segment.json``
        ``camera_versions``, when the calibration changes during the recording; else the one calibration)."""
        version = self.calibration_version(cam, t)
        if (cam, version) not in self.cameras:
            cal = (self.info.get("cameras") or {}).get(str(cam))
            if version:
                cal = self.info["camera_versions"][str(cam)][version]
            if cal is None:
                raise InputError(f"segment.json has no calibration of camera {cam}", segment=self.task.segment)
            self.cameras[(cam, version)] = _camera_setup(cam, cal, self.config)
        return self.cameras[(cam, version)]

    def calibration_version(self, cam: int, t: int | None) -> int:
        """Index of the calibration of camera ``cam`` in force at frame ``t`` (0 without changes)."""
        versions = (self.info.get("camera_versions") or {}).get(str(cam))
        if not versions or t is None:
            return 0
        return max(0, sum(1 for v in versions if int(v["from_us"]) <= t) - 1)

    def pose(self, t: int, cam: int) -> _Pose:
        p = self.poses.get((t, cam))
        if p is None:
            raise InputError(f"poses.parquet has no row for frame {t} camera {cam}", segment=self.task.segment)
        return p

    def build(self) -> dict[str, Any]:
        config, task = self.config, self.task
        out = Path(config.out)
        image_uses: Counter = Counter()
        lidar_uses: Counter = Counter()
        for t, c, s in self.pairs:
            image_uses[(t, c)] += 1
            image_uses[(s, c)] += 1
            lidar_uses[t] += 1
        images = _SortedRows(self.ext / "images.parquet", ("timestamp_us", "camera"), ("jpeg",), image_uses)
        lidar = _SortedRows(self.ext / "lidar.parquet", ("timestamp_us",), ("labelled", "points_vehicle", "label"),
                            lidar_uses)
        shard = shard_path(out, task.split, task.segment)
        npz_root = npz_dir(out, task.split, task.segment)
        if npz_root.exists():
            shutil.rmtree(npz_root)
        skipped: Counter = Counter()
        stats = Counter()
        # The current pair's frames, processed (decoded, remapped, grey, encoded): with s = t - 1 each frame is
        # the target of one pair and the source of the next, so all of it is done once per frame, not per pair.
        processed: dict[tuple[int, int], _FrameImage] = {}
        with ShardWriter(shard, config.row_group_mb) as writer:
            for t, cam, s in tqdm(self.pairs, desc=task.segment[:24], unit="pair", leave=False, disable=None):
                needed = {(t, cam), (s, cam)}
                processed = {k: v for k, v in processed.items() if k in needed}
                try:
                    row, arrays = self.build_pair(t, cam, s, images, lidar, processed, stats)
                except _Skip as skip:
                    skipped[skip.reason] += 1
                    row = None
                finally:
                    images.release((t, cam))
                    images.release((s, cam))
                    lidar.release(t)
                if row is None:
                    continue
                writer.add(row)
                if config.npz:
                    name = f"{CAMERA_NAMES[cam]}_{t}.npz"
                    write_bytes(npz_root / name, npz_bytes(arrays))
                    stats["npz"] += 1
        if writer.rows == 0:
            shard.unlink(missing_ok=True)
        rel = shard.relative_to(out).as_posix()
        info = {
            "rows": writer.rows,
            "row_groups": writer.row_groups,
            "pairs": len(self.pairs),
            "scene": self.scene,
            "skipped": dict(sorted(skipped.items())),
            "plan_skipped": dict(sorted((self.info["plan"].get("skipped") or {}).items())),
            "bytes": {rel: shard.stat().st_size} if writer.rows else {},
            "gt_points": int(stats["gt_points"]),
            "lidar_points_projected": int(stats["projected"]),
            "lidar_points_hidden": int(stats["hidden"]),
            "npz": int(stats["npz"]),
        }
        tqdm.write(
            f"rp2build build-samples: {task.split}/{task.segment}: {writer.rows} samples of {len(self.pairs)} pairs"
            + (f", skipped {dict(sorted(skipped.items()))}" if skipped else "")
        )
        return info

    def _image(self, key: tuple[int, int], images: _SortedRows, processed: dict, cam: _CameraSetup) -> _FrameImage:
        if key not in processed:
            row = images.get(key)
            if row is None:
                raise InputError(f"images.parquet has no image of frame {key[0]} camera {key[1]}",
                                 segment=self.task.segment, path=str(images.path))
            image = _process_image(row["jpeg"], cam, self.config, f"frame {key[0]} camera {key[1]}")
            processed[key] = _FrameImage(image, self.config)
        return processed[key]

    def build_pair(
        self, t: int, cam_id: int, s: int, images: _SortedRows, lidar: _SortedRows, processed: dict, stats: Counter
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        config = self.config
        cam = self.camera(cam_id, t)
        if self.calibration_version(cam_id, s) != self.calibration_version(cam_id, t):
            raise _Skip("calibration_change")  # one stored K per sample: the two images must share a calibration
        pose_t, pose_s = self.pose(t, cam_id), self.pose(s, cam_id)
        if pose_t.camera_world_from_vehicle is None or pose_s.camera_world_from_vehicle is None:
            raise _Skip("invalid_pose")
        if pose_t.world_from_vehicle is None:
            raise _Skip("invalid_pose")
        plane, plane_source, inliers, rmse = _world_plane(config, self.planes, t, pose_t)

        # Poses: relative transforms first, then the fixed camera mounting.
        C, C_inv = cam.vehicle_from_optical, cam.optical_from_vehicle_cam
        target_from_source = C_inv @ relative_transform(pose_t.camera_world_from_vehicle,
                                                        pose_s.camera_world_from_vehicle) @ C
        optical_t_from_vehicle = C_inv @ relative_transform(pose_t.camera_world_from_vehicle,
                                                            pose_t.world_from_vehicle)
        world_from_optical_t = pose_t.camera_world_from_vehicle @ C
        world_from_optical_s = pose_s.camera_world_from_vehicle @ C
        plane_t = plane_in_camera(plane, invert_rigid(world_from_optical_t))
        plane_s = plane_in_camera(plane, invert_rigid(world_from_optical_s))
        if not (plane_t.height_m > 0.0 and plane_s.height_m > 0.0):
            raise _Skip("plane_failed:above_camera")
        R, T = target_from_source[:3, :3], target_from_source[:3, 3]
        K = cam.stored.K
        W, Himg = cam.stored.width_px, cam.stored.height_px
        try:
            H = road_homography(K, K, R, T, plane_s.normal, plane_s.height_m)
        except Rp2Error:
            raise _Skip("degenerate_homography") from None

        # Ground truth (before touching the images: a pair without it is skipped cheaply).
        lrow = lidar.get(t)
        if lrow is None or len(lrow["points_vehicle"]) == 0:
            raise _Skip("no_lidar")
        pts = np.asarray(lrow["points_vehicle"], dtype=np.float32).reshape(-1, 3).astype(np.float64)
        labelled = bool(lrow["labelled"])
        labels = np.asarray(lrow["label"], dtype=np.int8) if labelled else np.zeros(pts.shape[0], np.int8)
        if labels.shape[0] != pts.shape[0]:
            raise InputError(f"lidar.parquet frame {t}: {labels.shape[0]} labels for {pts.shape[0]} points",
                             segment=self.task.segment)
        gt = ground_truth(pts, labels, optical_t_from_vehicle, K, W, Himg, plane_t, self.spacing, config)
        road = np.abs(gt.height_m) < ROAD_HEIGHT_TOL_M
        if labelled:
            road |= np.isin(gt.label, ROAD_CLASSES)

        # Images.
        frame_t = self._image((t, cam_id), images, processed, cam)
        frame_s = self._image((s, cam_id), images, processed, cam)
        img_t, img_s = frame_t.image, frame_s.image
        warped = cv2.warpPerspective(img_s, H, (W, Himg), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=0)
        warped_valid = cv2.warpPerspective(cam.valid, H, (W, Himg), flags=cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ok = road & (warped_valid[gt.row, gt.col] == 255) & (cam.valid[gt.row, gt.col] == 255)
        if not np.any(ok):
            raise _Skip("no_road_points")
        g_t, g_s, g_w = frame_t.grey, frame_s.grey, _grey(warped)
        r, c = gt.row[ok], gt.col[ok]
        err_unwarped = float(np.mean(np.abs(g_t[r, c] - g_s[r, c])))
        err_warped = float(np.mean(np.abs(g_t[r, c] - g_w[r, c])))
        stats["gt_points"] += len(gt.depth_m)
        stats["projected"] += gt.projected
        stats["hidden"] += gt.hidden

        fmt = config.image_format
        enc = {"png_compression": config.png_compression, "jpeg_quality": config.jpeg_quality}
        f = self.features
        row = {
            "sample_id": sample_id(self.task.segment, cam_id, t),
            "segment": self.task.segment,
            "split": self.task.split,
            "camera": cam_id,
            "timestamp_target_us": t,
            "timestamp_source_us": s,
            "scene": self.scene,
            "time_of_day": f.time_of_day,
            "location": f.location,
            "weather": f.weather,
            "ego_speed_mps": pose_t.speed_mps,
            "width": W,
            "height": Himg,
            "image_format": fmt,
            "image_target": frame_t.encoded,
            "image_source": frame_s.encoded,
            "image_source_warped": encode_image(warped, fmt, **enc),
            "intrinsics": _row_values(K),
            "target_from_source": _row_values(target_from_source),
            "homography": _row_values(H),
            "plane_normal_source": _row_values(plane_s.normal),
            "plane_normal_target": _row_values(plane_t.normal),
            "camera_height_source_m": float(plane_s.height_m),
            "camera_height_target_m": float(plane_t.height_m),
            "gt_u_px": gt.u_px.astype(np.float32),
            "gt_v_px": gt.v_px.astype(np.float32),
            "gt_depth_m": gt.depth_m.astype(np.float32),
            "gt_height_m": gt.height_m.astype(np.float32),
            "gt_gamma": gt.gamma.astype(np.float32),
            "gt_label": gt.label,
            "plane_source": plane_source,
            "plane_inliers": inliers,
            "plane_rmse_m": rmse,
            "road_error_unwarped": err_unwarped,
            "road_error_warped": err_warped,
        }
        arrays: dict[str, np.ndarray] = {}
        if config.npz:
            arrays = {
                "depth_m": _dense(gt, gt.depth_m, W, Himg),
                "height_m": _dense(gt, gt.height_m, W, Himg),
                "gamma": _dense(gt, gt.gamma, W, Himg),
                "label": _dense_label(gt, W, Himg),
                "image_target": cv2.cvtColor(img_t, cv2.COLOR_BGR2RGB),
                "image_source": cv2.cvtColor(img_s, cv2.COLOR_BGR2RGB),
                "image_source_warped": cv2.cvtColor(warped, cv2.COLOR_BGR2RGB),
                "intrinsics": np.asarray(K, np.float64),
                "homography": np.asarray(H, np.float64),
                "target_from_source": np.asarray(target_from_source, np.float64),
                "plane_normal_source": np.asarray(plane_s.normal, np.float64),
                "plane_normal_target": np.asarray(plane_t.normal, np.float64),
                "camera_height_source_m": np.float64(plane_s.height_m),
                "camera_height_target_m": np.float64(plane_t.height_m),
            }
        return row, arrays


def _build_segment(config: BuildSamplesConfig, task: SegmentTask) -> dict[str, Any]:
    unit = unit_dir(config.out, task.split, task.segment)
    if is_done(unit):
        return read_marker(unit)
    reset_unit(unit)
    info = _SegmentBuilder(config, task).build()
    mark_done(unit, info)
    return info


def tasks_of(config: BuildSamplesConfig) -> list[SegmentTask]:
    """One task per extracted segment folder (``OUT/extract/<split>/<segment>/``), sorted by split and name.

    Raises:
        StageError: no extract output, or a segment of ``config.segments`` that was not extracted.
    """
    root = Path(config.out) / "extract"
    if not root.is_dir():
        raise StageError(f"{root}: not found (run 'rp2build extract' first)")
    tasks = []
    for split_dir in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))):
        for seg_dir in sorted(p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))):
            if not config.segments or seg_dir.name in config.segments:
                tasks.append(SegmentTask(split_dir.name, seg_dir.name))
    if config.segments:
        missing = sorted(set(config.segments) - {t.segment for t in tasks})
        if missing:
            raise StageError(f"--segments: {', '.join(missing)} not extracted under {root}")
    return tasks


def iter_done_units(out: str | Path) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """``(split, segment, marker info)`` of every completed unit of this stage."""
    root = stage_dir(out)
    for marker in sorted(root.glob("*/*/_DONE.json")):
        yield marker.parent.parent.name, marker.parent.name, read_json(marker)


def run(config: BuildSamplesConfig) -> int:
    """Build the sample shards of every extracted segment of ``config.out``; 1 when some segment failed, else 0.

    Resumable: a segment with a completion marker is skipped, one without is redone from scratch.
    """
    tasks = tasks_of(config)
    if not tasks:
        raise StageError(f"{Path(config.out) / 'extract'}: no extracted segment found")
    out = stage_dir(config.out)
    write_json(out / "_CONFIG.json", config_as_dict(config))
    results = run_segments(STAGE, out, tasks, functools.partial(_build_segment, config), config.execution)
    failed = [r for r in results if not r.ok]
    rows = sum(int(r.info.get("rows", 0)) for r in results if r.ok)
    tqdm.write(f"rp2build build-samples: {rows} samples from {len(results) - len(failed)} segment(s)")
    if failed:
        tqdm.write(f"rp2build build-samples: {len(failed)} of {len(results)} segment(s) failed (see {out / '_failed'})")
    return 1 if failed else 0
