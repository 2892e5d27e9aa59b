"""``rp2build extract``: per segment, the compact intermediates the later stages need (``docs/stages.md``).

For each segment of the configured splits (one unit of work, ``OUT/extract/<split>/<segment>/``):

1. read the small components (calibrations, vehicle poses, camera-time poses and velocities without image
   bytes, stats, which frames are labelled) and compute the scene features of the whole segment;
2. plan the pairs (:mod:`rp2build.plan`) from the camera-time poses; targets without LiDAR are not planned
   (counted as ``no_lidar``);
3. read the LiDAR of the planned targets and of the labelled frames their plane priors lean on (for each
   unlabelled target, the nearest labelled frame in time), keeping only points a planned camera sees or that
   are labelled ground;
4. read the JPEG bytes of the planned target and source frames (never re-encoded);
5. write ``segment.json``, ``poses.parquet``, ``images.parquet``, ``lidar.parquet`` atomically, then the marker.

Convention: LiDAR points stay in the frame's ``vehicle`` frame (float32 is exact to micrometres within a few
hundred metres of the car); every pose is float64 ``world_from_vehicle``.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import statistics
import sys
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from rp2build.config import ExtractConfig, config_as_dict
from rp2build.errors import ConfigError, InputError, StageError
from rp2build.geometry import rolling_shutter as rs
from rp2build.geometry.camera import Intrinsics, normalize_pixels, project_distorted, undistort_normalized
from rp2build.geometry.frames import CAM_FROM_OPTICAL, invert_rigid
from rp2build.io.atomic import atomic_path, mark_done, reset_unit, write_json
from rp2build.io.boxes import write_boxes
from rp2build.io.provenance import Provenance, current_marker, file_fingerprint, invalidate, stage_fields
from rp2build.plan import INVALID_POSE, NO_LIDAR, merge_plans, nearest_labelled, plan_pairs, segment_phase
from rp2build.progress import tqdm
from rp2build.records import CAMERA_NAMES, CameraCalibration, FrameStats, LidarCalibration, LidarPoints
from rp2build.runner import SegmentTask, run_segments
from rp2build.scenes import SegmentFeatures
from rp2build.sources import waymo_schema as ws
from rp2build.sources.boxes import read_lidar_boxes

STAGE = "extract"
#: Waymo object type PEDESTRIAN of the ``stats`` counts.
PEDESTRIAN = 2
#: Frames per row group of ``lidar.parquet`` and images per row group of ``images.parquet``.
LIDAR_FRAMES_PER_ROW_GROUP = 8
IMAGES_PER_ROW_GROUP = 64
_ZSTD_LEVEL = 3

POSES_SCHEMA = pa.schema(
    [
        ("timestamp_us", pa.int64()),
        ("camera", pa.int8()),
        ("world_from_vehicle", pa.list_(pa.float64(), 16)),
        ("camera_world_from_vehicle", pa.list_(pa.float64(), 16)),
        ("pose_timestamp_s", pa.float64()),
        ("speed_mps", pa.float32()),
        # The image's motion and readout timing (rolling shutter; null for frames no pair uses).
        ("linear_velocity_mps", pa.list_(pa.float64(), 3)),  # vehicle origin, world axes
        ("angular_velocity_radps", pa.list_(pa.float64(), 3)),  # vehicle axes
        ("shutter_s", pa.float64()),
        ("trigger_time_s", pa.float64()),  # absolute, seconds (Waymo camera_trigger_time)
        ("readout_done_time_s", pa.float64()),  # absolute, seconds (Waymo camera_readout_done_time)
    ]
)
IMAGES_SCHEMA = pa.schema([("timestamp_us", pa.int64()), ("camera", pa.int8()), ("jpeg", pa.binary())])
LIDAR_SCHEMA = pa.schema(
    [
        ("timestamp_us", pa.int64()),
        ("labelled", pa.bool_()),
        ("points_vehicle", pa.list_(pa.float32())),
        ("label", pa.list_(pa.int8())),
        ("laser", pa.list_(pa.int8())),
        ("return_index", pa.list_(pa.int8())),  # LiDAR return, 1 or 2
    ]
)


def stage_dir(out: str | Path) -> Path:
    """``OUT/extract``."""
    return Path(out) / STAGE


def unit_dir(out: str | Path, split: str, segment: str) -> Path:
    """``OUT/extract/<split>/<segment>``: the unit folder of one segment."""
    return stage_dir(out) / split / segment


# ----------------------------------------------------------------------------------------------------------
# Segment features (scene rules)
# ----------------------------------------------------------------------------------------------------------


def _most_common(values: Iterable[str | None]) -> str | None:
    """Most common non-null value; ties go to the alphabetically first (deterministic). None when none."""
    counts = Counter(v for v in values if v is not None)
    if not counts:
        return None
    return min(counts.items(), key=lambda kv: (-kv[1], kv[0]))[0]


def segment_features(
    frame_timestamps: Sequence[int], velocities: Mapping[int, np.ndarray], stats: Mapping[int, FrameStats]
) -> SegmentFeatures:
    """The scene features of a segment, from every frame.

    Args:
        frame_timestamps: every frame of the segment.
        velocities: ``timestamp_us -> (3,)`` linear velocity (m/s, ``world``) of the FRONT (or first) camera.
        stats: ``timestamp_us -> FrameStats`` (may be empty).

    Returns:
        Median camera speed over the frames with a finite velocity (0 when none); most common time of day,
        location and weather; mean PEDESTRIAN count per ``stats`` frame, from the LiDAR object counts when any
        frame has LiDAR counts, else from the camera counts, else 0.
    """
    speeds = [float(np.linalg.norm(v)) for v in velocities.values() if np.all(np.isfinite(v))]
    rows = list(stats.values())
    if any(s.lidar_object_counts for s in rows):
        pedestrians = [s.lidar_object_counts.get(PEDESTRIAN, 0) for s in rows]
    elif any(s.camera_object_counts for s in rows):
        pedestrians = [s.camera_object_counts.get(PEDESTRIAN, 0) for s in rows]
    else:
        pedestrians = []
    return SegmentFeatures(
        frames=len(frame_timestamps),
        time_of_day=_most_common(s.time_of_day for s in rows),
        location=_most_common(s.location for s in rows),
        weather=_most_common(s.weather for s in rows),
        median_speed_mps=float(statistics.median(speeds)) if speeds else 0.0,
        pedestrians_per_frame=float(np.mean(pedestrians)) if pedestrians else 0.0,
    )


# ----------------------------------------------------------------------------------------------------------
# Which LiDAR points a camera sees
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraView:
    """What the visibility test needs of one camera.

    Attributes:
        intrinsics: the raw (distorted) image's intrinsics.
        frustum: ``(x_min, x_max, y_min, y_max)`` bounds of undistorted normalised coordinates ``X/Z, Y/Z``
            (``optical``) of every pixel of the image grown by the margin: a conservative frustum.
        margin_px: pixels outside the image still counted as seen.
    """

    intrinsics: Intrinsics
    frustum: tuple[float, float, float, float]
    margin_px: float

    @classmethod
    def of(cls, cal: CameraCalibration, margin_px: float) -> CameraView:
        intr = Intrinsics.from_calibration(cal)
        w, h, m = intr.width_px, intr.height_px, float(margin_px)
        # The border of the image grown by the margin, densely sampled; undistorted, its bounding box bounds
        # the normalised coordinates of everything the (grown) image shows.
        us = np.linspace(-0.5 - m, w - 0.5 + m, 257)
        vs = np.linspace(-0.5 - m, h - 0.5 + m, 257)
        border = np.concatenate(
            [
                np.column_stack([us, np.full_like(us, vs[0])]),
                np.column_stack([us, np.full_like(us, vs[-1])]),
                np.column_stack([np.full_like(vs, us[0]), vs]),
                np.column_stack([np.full_like(vs, us[-1]), vs]),
            ]
        )
        pinhole = normalize_pixels(intr.K, border)
        xy = undistort_normalized(pinhole, intr.distortion)
        bad = ~np.all(np.isfinite(xy), axis=1)
        if np.any(bad):  # beyond the fold of the model: fall back to twice the pinhole extent there
            xy[bad] = 2.0 * pinhole[bad]
        # Both the undistorted and the pinhole extents, for safety against either model being the wider.
        both = np.concatenate([xy, pinhole])
        frustum = (float(both[:, 0].min()), float(both[:, 0].max()), float(both[:, 1].min()), float(both[:, 1].max()))
        return cls(intrinsics=intr, frustum=frustum, margin_px=m)

    def sees(self, points_optical: np.ndarray) -> np.ndarray:
        """(N,) bool: in front of the camera (z > 0), inside the frustum, and projecting (with distortion)
        inside the image grown by the margin. ``points_optical`` is (N, 3) float64, ``optical``."""
        z = points_optical[:, 2]
        out = z > 0.0
        idx = np.flatnonzero(out)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = points_optical[idx, 0] / z[idx]
            y = points_optical[idx, 1] / z[idx]
        x0, x1, y0, y1 = self.frustum
        inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        idx = idx[inside]
        uv = project_distorted(self.intrinsics, points_optical[idx])
        m = self.margin_px
        w, h = self.intrinsics.width_px, self.intrinsics.height_px
        ok = (uv[:, 0] >= -0.5 - m) & (uv[:, 0] <= w - 0.5 + m) & (uv[:, 1] >= -0.5 - m) & (uv[:, 1] <= h - 0.5 + m)
        out[:] = False
        out[idx[ok]] = True
        return out


def keep_mask(
    lidar: LidarPoints,
    world_from_vehicle: np.ndarray,
    views: Mapping[int, tuple[CameraView, np.ndarray, np.ndarray]],
    ground_classes: Sequence[int],
) -> np.ndarray:
    """(N,) bool: the points of a frame that some camera sees or that are labelled ground.

    Args:
        lidar: the frame's points (``vehicle`` frame at the ``vehicle_pose`` time).
        world_from_vehicle: (4, 4) the frame's ``vehicle_pose``.
        views: ``camera -> (view, camera_world_from_vehicle (4, 4) at the exposure, vehicle_from_cam (4, 4))``.
        ground_classes: semantic classes kept wherever they are (labelled frames only).
    """
    pts = lidar.points_vehicle
    keep = np.zeros(pts.shape[0], dtype=bool)
    if lidar.labels is not None and len(ground_classes):
        keep |= np.isin(lidar.labels, np.asarray(ground_classes, dtype=lidar.labels.dtype))
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    for _camera, (view, camera_pose, vehicle_from_cam) in sorted(views.items()):
        world_from_optical = camera_pose @ vehicle_from_cam @ CAM_FROM_OPTICAL
        m = invert_rigid(world_from_optical) @ world_from_vehicle  # optical_from_vehicle
        # Depth first, for every point (elementwise: cheaper than a matrix product on (N, 3), and exact
        # whatever the thread count); the full transform only for the points in front of the camera.
        depth = x * m[2, 0] + y * m[2, 1] + z * m[2, 2] + m[2, 3]
        todo = np.flatnonzero(~keep & (depth > 0.0))
        px, py, pz = x[todo], y[todo], z[todo]
        optical = np.empty((todo.size, 3))
        for r in range(2):
            optical[:, r] = px * m[r, 0] + py * m[r, 1] + pz * m[r, 2] + m[r, 3]
        optical[:, 2] = depth[todo]
        keep[todo[view.sees(optical)]] = True
    return keep


# ----------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------


def _lidar_timestamps(segment: Any, lasers: Sequence[int]) -> set[int]:
    """Frames with a ``lidar`` row for every laser (and, for TOP, a ``lidar_pose`` row): key columns only."""
    have: set[int] | None = None
    for laser in lasers:
        stamps = set(segment.lidar_timestamps(laser))
        have = stamps if have is None else have & stamps
    return have or set()


def _pose_or_none(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    pose = np.asarray(value[0] if isinstance(value, tuple) else value, dtype=np.float64)
    return pose if pose.shape == (4, 4) and np.all(np.isfinite(pose)) else None


@dataclass
class _KeptLidar:
    labelled: bool
    points: np.ndarray  # (N, 3) float32, vehicle
    label: np.ndarray  # (N,) int8
    laser: np.ndarray  # (N,) int8
    return_index: np.ndarray  # (N,) int8, 1 or 2


def _calibration_dict(cal: CameraCalibration) -> dict[str, Any]:
    return {
        "camera": int(cal.camera),
        "f_u_px": float(cal.f_u_px),
        "f_v_px": float(cal.f_v_px),
        "c_u_px": float(cal.c_u_px),
        "c_v_px": float(cal.c_v_px),
        "distortion": [float(x) for x in np.asarray(cal.distortion, dtype=np.float64)],
        "vehicle_from_cam": [float(x) for x in np.asarray(cal.vehicle_from_cam, dtype=np.float64).reshape(16)],
        "width_px": int(cal.width_px),
        "height_px": int(cal.height_px),
        "rolling_shutter_direction": int(cal.rolling_shutter_direction),
        # Only for lenses other than plumb_bob (MCAP rational_polynomial, equidistant).
        **({"distortion_model": cal.distortion_model} if cal.distortion_model != "plumb_bob" else {}),
    }


def _lidar_calibration_dict(cal: LidarCalibration) -> dict[str, Any]:
    incl = cal.beam_inclinations_rad
    return {
        "laser": int(cal.laser),
        "vehicle_from_lidar": [float(x) for x in np.asarray(cal.vehicle_from_lidar, dtype=np.float64).reshape(16)],
        "beam_inclination_min_rad": float(cal.beam_inclination_min_rad),
        "beam_inclination_max_rad": float(cal.beam_inclination_max_rad),
        "beam_inclinations_rad": None if incl is None else [float(x) for x in np.asarray(incl, dtype=np.float64)],
    }


def _file_exists(path: str) -> bool:
    try:
        if "://" in path:
            fs, inner = pafs.FileSystem.from_uri(path)
        else:
            fs, inner = pafs.LocalFileSystem(), path
        return fs.get_file_info(inner).type == pafs.FileType.File
    except (pa.ArrowException, OSError, ValueError):
        return False


def _input_paths(segment: Any) -> dict[str, str]:
    out = {}
    for component in (*ws.REQUIRED_COMPONENTS, *ws.OPTIONAL_COMPONENTS, *ws.CHECK_COMPONENTS):
        path = segment.path(component)
        if component in ws.REQUIRED_COMPONENTS or _file_exists(path):
            out[component] = path
    return dict(sorted(out.items()))


def _key_columns(component: str) -> tuple[str, ...]:
    """The key columns extract joins a component's rows on."""
    if component in (ws.CAMERA_IMAGE, ws.CAMERA_CALIBRATION):
        keys = (ws.KEY_SEGMENT, ws.KEY_TIMESTAMP, ws.KEY_CAMERA)
    elif component in (ws.LIDAR, ws.LIDAR_POSE, ws.LIDAR_SEGMENTATION, ws.LIDAR_CALIBRATION):
        keys = (ws.KEY_SEGMENT, ws.KEY_TIMESTAMP, ws.KEY_LASER)
    else:
        keys = (ws.KEY_SEGMENT, ws.KEY_TIMESTAMP)
    if component in (ws.CAMERA_CALIBRATION, ws.LIDAR_CALIBRATION):
        keys = tuple(k for k in keys if k != ws.KEY_TIMESTAMP)
    return keys


def provenance(segment: Any, config: ExtractConfig, split: str) -> Provenance:
    """What the extract unit of ``segment`` is made from: the config fields that shape it (the pair count of
    the other splits left out; the MCAP mapping only for MCAP input) and every input file's fingerprint (path,
    size, modification time, key columns). One file for all components (an MCAP recording) is listed once."""
    fields = stage_fields(config, leave_out=() if hasattr(segment, "recording") else ("mcap",))
    sampling = dict(fields["sampling"])
    sampling.pop("pairs_validation" if split == "training" else "pairs_training", None)
    fields["sampling"] = sampling
    files: dict[str, Any] = {}
    for component, path in _input_paths(segment).items():
        if hasattr(segment, "recording"):
            files.setdefault("recording", file_fingerprint(path))
        else:
            files[component] = file_fingerprint(path, _key_columns(component))
    return Provenance(config=fields, inputs={"root": str(getattr(segment, "root", "")), "files": files})


# ----------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------


def _write_parquet(path: Path, table: pa.Table, row_group_size: int, **kwargs: Any) -> int:
    """Write ``table`` atomically (temp name, then rename); returns the file size in bytes."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, row_group_size=max(1, row_group_size), write_statistics=True, **kwargs)
    return path.stat().st_size


def _poses_table(
    stamps: Sequence[int],
    cameras: Sequence[int],
    vehicle_poses: Mapping[int, np.ndarray],
    camera_poses: Mapping[int, Mapping[int, Any]],
    velocities: Mapping[int, Mapping[int, np.ndarray]],
    timing: Mapping[tuple[int, int], _ImageTiming] | None = None,
) -> pa.Table:
    cols: dict[str, list] = {name: [] for name in POSES_SCHEMA.names}
    for t in stamps:
        vehicle = np.asarray(vehicle_poses[t], dtype=np.float64).reshape(16)
        for cam in cameras:
            entry = camera_poses[cam].get(t)
            pose = None if entry is None else np.asarray(entry[0] if isinstance(entry, tuple) else entry)
            pose_ts = entry[1] if isinstance(entry, tuple) else None
            vel = velocities[cam].get(t)
            cols["timestamp_us"].append(int(t))
            cols["camera"].append(int(cam))
            cols["world_from_vehicle"].append(vehicle.tolist())
            cols["camera_world_from_vehicle"].append(None if pose is None else pose.reshape(16).astype(float).tolist())
            cols["pose_timestamp_s"].append(None if pose_ts is None else float(pose_ts))
            cols["speed_mps"].append(None if vel is None else float(np.linalg.norm(vel)))
            tm = (timing or {}).get((int(t), int(cam)))
            cols["linear_velocity_mps"].append(None if tm is None else tm.linear_velocity_mps.tolist())
            cols["angular_velocity_radps"].append(None if tm is None else tm.angular_velocity_radps.tolist())
            cols["shutter_s"].append(None if tm is None else tm.shutter_s)
            cols["trigger_time_s"].append(None if tm is None else tm.trigger_time_s)
            cols["readout_done_time_s"].append(None if tm is None else tm.readout_done_time_s)
    return pa.table({k: pa.array(v, type=POSES_SCHEMA.field(k).type) for k, v in cols.items()}, schema=POSES_SCHEMA)


def _images_table(images: Mapping[tuple[int, int], bytes]) -> pa.Table:
    keys = sorted(images)
    return pa.table(
        {
            "timestamp_us": pa.array([t for t, _ in keys], pa.int64()),
            "camera": pa.array([c for _, c in keys], pa.int8()),
            "jpeg": pa.array([images[k] for k in keys], pa.binary()),
        },
        schema=IMAGES_SCHEMA,
    )


def _list_array(arrays: Sequence[np.ndarray], value_type: pa.DataType) -> pa.Array:
    lengths = np.array([a.size for a in arrays], dtype=np.int64)
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32 if lengths.sum() < 2**31 else np.int64)
    np.cumsum(lengths, out=offsets[1:])
    values = np.concatenate(arrays) if arrays else np.zeros(0)
    flat = pa.array(values.astype(value_type.to_pandas_dtype(), copy=False), type=value_type)
    if offsets.dtype == np.int64:
        return pa.LargeListArray.from_arrays(pa.array(offsets), flat).cast(pa.list_(value_type))
    return pa.ListArray.from_arrays(pa.array(offsets), flat)


def _lidar_table(kept: Mapping[int, _KeptLidar]) -> pa.Table:
    stamps = sorted(kept)
    frames = [kept[t] for t in stamps]
    return pa.table(
        {
            "timestamp_us": pa.array(stamps, pa.int64()),
            "labelled": pa.array([f.labelled for f in frames], pa.bool_()),
            "points_vehicle": _list_array([f.points.reshape(-1) for f in frames], pa.float32()),
            "label": _list_array([f.label for f in frames], pa.int8()),
            "laser": _list_array([f.laser for f in frames], pa.int8()),
            "return_index": _list_array([f.return_index for f in frames], pa.int8()),
        },
        schema=LIDAR_SCHEMA,
    )


class _RowGroupWriter:
    """Rows written to a Parquet file ``rows_per_group`` at a time (memory: one row group), atomically.

    Use as a context manager; the file gets its final name when the block ends without error.
    """

    def __init__(self, path: Path, schema: pa.Schema, rows_per_group: int, **kwargs: Any):
        self.path, self.schema, self.rows_per_group, self.kwargs = path, schema, rows_per_group, kwargs
        self.rows = 0
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._writer: pq.ParquetWriter | None = None

    def __enter__(self) -> _RowGroupWriter:
        self._atomic = atomic_path(self.path)
        self._writer = pq.ParquetWriter(self._atomic.__enter__(), self.schema, write_statistics=True, **self.kwargs)
        return self

    def add(self, table: pa.Table) -> None:
        self._pending.append(table)
        self._pending_rows += table.num_rows
        if self._pending_rows >= self.rows_per_group:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            table = pa.concat_tables(self._pending)
            self._writer.write_table(table, row_group_size=self.rows_per_group)
            self.rows += table.num_rows
            self._pending, self._pending_rows = [], 0

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            if exc_type is None:
                self._flush()
            self._writer.close()
        except BaseException as err:
            self._atomic.__exit__(type(err), err, err.__traceback__)
            raise
        self._atomic.__exit__(exc_type, exc, tb)


class _LidarSpill:
    """The kept LiDAR of every frame read so far, on disk instead of in memory (one row group a frame, not
    compressed), until the plan is final; then copied, sorted and compressed, to ``lidar.parquet``.

    Frames come in the order they are read (a redone plan reads more, out of order), and only the planned
    frames are copied: memory stays at one frame, whatever the segment length.
    """

    def __init__(self, path: Path):
        self.path = path
        self.points: dict[int, int] = {}  # timestamp_us -> kept points
        self._group: dict[int, int] = {}
        self._writer = pq.ParquetWriter(str(path), LIDAR_SCHEMA, compression="none", use_dictionary=False,
                                        write_statistics=False)  # fmt: skip

    def add(self, t: int, kept: _KeptLidar) -> None:
        self._writer.write_table(_lidar_table({t: kept}))
        self._group[t] = len(self._group)
        self.points[t] = int(kept.points.shape[0])

    def write(self, path: Path, stamps: Sequence[int]) -> int:
        """Copy the frames ``stamps`` (sorted) to ``path``, compressed as :data:`LIDAR_SCHEMA` asks; its size."""
        self._writer.close()
        spill = pq.ParquetFile(str(self.path), pre_buffer=False)
        try:
            with _RowGroupWriter(
                path, LIDAR_SCHEMA, LIDAR_FRAMES_PER_ROW_GROUP, compression="zstd", compression_level=_ZSTD_LEVEL,
                use_dictionary=False, use_byte_stream_split=["points_vehicle.list.element"],
            ) as writer:  # fmt: skip
                for t in sorted(stamps):
                    writer.add(spill.read_row_group(self._group[t]))
        finally:
            spill.close()
            self.path.unlink(missing_ok=True)
        return path.stat().st_size

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._writer.close()
        self.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class _ImageTiming:
    """What the rolling-shutter model needs of one image (from its :class:`CameraImage`)."""

    linear_velocity_mps: np.ndarray  # (3,) world axes
    angular_velocity_radps: np.ndarray  # (3,) vehicle axes
    shutter_s: float
    trigger_time_s: float  # absolute
    readout_done_time_s: float  # absolute

    @classmethod
    def of(cls, image: Any) -> _ImageTiming:
        return cls(
            np.asarray(image.linear_velocity_mps, dtype=np.float64).reshape(3),
            np.asarray(image.angular_velocity_radps, dtype=np.float64).reshape(3),
            float(image.shutter_s), float(image.trigger_time_s), float(image.readout_done_time_s),
        )  # fmt: skip


def _jpegs(frames: Iterable[Any], cam: int, timing: dict | None = None) -> Iterator[tuple[int, int, bytes]]:
    for frame in frames:
        image = frame.cameras[cam]
        if timing is not None:
            timing[(int(frame.timestamp_us), cam)] = _ImageTiming.of(image)
        yield frame.timestamp_us, cam, bytes(image.jpeg)


def _image_rows(
    segment: Any, pairs: Sequence[Any], cameras: Sequence[int], name: str, timing: dict | None = None
) -> Iterator[tuple]:
    """``(timestamp_us, camera, jpeg)`` of every image a planned pair uses, sorted, streamed (one reader per
    camera, merged); each image's :class:`_ImageTiming` goes into ``timing[(timestamp_us, camera)]``."""
    streams = []
    for cam in cameras:
        frames_cam = sorted({p.target_us for p in pairs if p.camera == cam} | {p.source_us for p in pairs
                                                                              if p.camera == cam})  # fmt: skip
        if frames_cam:
            frames = segment.iter_frames(cameras=(cam,), lasers=(), timestamps=frames_cam, with_images=True,
                                         with_lidar=False)  # fmt: skip
            streams.append(_jpegs(frames, cam, timing))
    total = len({(p.target_us, p.camera) for p in pairs} | {(p.source_us, p.camera) for p in pairs})
    yield from tqdm(heapq.merge(*streams, key=lambda row: row[:2]), total=total, desc=f"{name[:24]} images",
                    unit="frame", leave=False, disable=None)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------
# Self-check against Waymo's own projections (lidar_camera_projection)
# ----------------------------------------------------------------------------------------------------------

#: Laser whose points ``lidar_camera_projection`` projects.
_TOP = 1


def image_camera(
    cal: CameraCalibration, pose: np.ndarray, pose_timestamp_s: float, timing: _ImageTiming, origin: np.ndarray
) -> rs.RollingShutterCamera:
    """The rolling-shutter camera of one image (world shifted by ``-origin``), as build-samples models it.

    Raises:
        rs.ShutterError: invalid shutter parameters.
    """
    intr = Intrinsics.from_calibration(cal)
    shutter = rs.ShutterTiming.from_absolute(
        int(cal.rolling_shutter_direction), pose_timestamp_s, timing.shutter_s, timing.trigger_time_s,
        timing.readout_done_time_s, intr.width_px, intr.height_px,
    )  # fmt: skip
    world_from_vehicle = np.asarray(pose, dtype=np.float64).copy()
    world_from_vehicle[:3, 3] -= origin
    vehicle_from_optical = np.asarray(cal.vehicle_from_cam, dtype=np.float64) @ CAM_FROM_OPTICAL
    motion = rs.CameraMotion(world_from_vehicle, timing.linear_velocity_mps, timing.angular_velocity_radps,
                             vehicle_from_optical)  # fmt: skip
    return rs.RollingShutterCamera(intr, shutter, motion)


def projection_offsets(
    camera: rs.RollingShutterCamera, camera_id: int, points_world: np.ndarray, projection: np.ndarray
) -> np.ndarray:
    """Offsets between the builder's capture-time projection of points and Waymo's stored projection.

    Convention (shared with the synthetic writer): Waymo stores, per point, up to two ``(camera, x, y)`` with x, y
    in raw pixels, 0 at the left/top edge; the stored integer is the pixel that **contains** the projection
    (``floor(x_edge)``), so the projection is compared with ``stored + 0.5`` (up to 0.5 px per axis of rounding).

    Args:
        camera: the image's camera; camera_id: its Waymo CameraName.
        points_world: (N, 3) float64 the points in the camera's (shifted) ``world``.
        projection: (N, 6) the points' ``lidar_camera_projection`` channels.

    Returns:
        (M,) float64 pixel distances, one per stored projection into this camera whose capture converged.
    """
    out = []
    for slot in (0, 3):
        sel = np.flatnonzero(np.rint(projection[:, slot]) == camera_id)
        if sel.size == 0:
            continue
        cap = rs.solve_capture(camera, points_world[sel])
        ok = cap.converged
        edge = cap.uv_raw_px[ok] + 0.5  # Waymo edge coordinates
        stored = projection[sel[ok], slot + 1 : slot + 3] + 0.5
        out.append(np.linalg.norm(edge - stored, axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def _check_frames(targets: Sequence[int], n: int) -> list[int]:
    """Up to ``n`` planned targets, spread evenly over the segment."""
    targets = sorted(targets)
    if n <= 0 or not targets:
        return []
    idx = np.unique(np.linspace(0, len(targets) - 1, min(n, len(targets))).round().astype(int))
    return [targets[i] for i in idx]


def projection_check(
    segment: Any,
    frames: Sequence[int],
    cameras: Sequence[int],
    calibrations: Mapping[int, CameraCalibration],
    vehicle_poses: Mapping[int, np.ndarray],
    camera_poses: Mapping[int, Mapping[int, Any]],
    timing: Mapping[tuple[int, int], _ImageTiming],
) -> dict[str, Any]:
    """Compare the capture-time projection of the TOP points of ``frames`` with ``lidar_camera_projection``.

    Returns:
        ``{"status": "absent"}`` when the segment has no ``lidar_camera_projection`` (or the source none at all),
        ``{"status": "unreadable", "reason": ...}`` when its rows are malformed;
        else ``{"status": "checked", "frames": [...], "cameras": {NAME: {"points", "median_px", "p95_px"} or
        {"skipped": reason}}}``.
    """
    reader = getattr(segment, "lidar_camera_projections", None)
    try:
        projections = reader(frames) if reader is not None and frames else None
    except InputError as exc:  # an optional check file: recorded (verify fails it), the build goes on
        return {"status": "unreadable", "reason": str(exc)}
    if projections is None:
        return {"status": "absent"}
    offsets: dict[int, list[np.ndarray]] = {cam: [] for cam in cameras}
    skipped: dict[int, str] = {}
    have = sorted(t for t in frames if projections.get(t))
    if not have:
        return {"status": "absent", "reason": "no lidar_camera_projection rows for the checked frames"}
    for frame in segment.iter_frames(cameras=(), lasers=(_TOP,), timestamps=have, with_images=False,
                                     with_lidar=True):  # fmt: skip
        t = int(frame.timestamp_us)
        lidar = frame.lidar
        if lidar is None or lidar.pixel_index is None or lidar.points_vehicle.shape[0] == 0:
            continue
        wfv = np.asarray(vehicle_poses[t], dtype=np.float64)
        for cam in cameras:
            entry = camera_poses[cam].get(t)
            pose = _pose_or_none(entry)
            tm = timing.get((t, cam))
            if pose is None or tm is None:
                continue
            origin = pose[:3, 3].copy()
            try:
                camera = image_camera(calibrations[cam], pose, float(entry[1]), tm, origin)
            except rs.ShutterError as exc:
                skipped[cam] = f"invalid shutter: {exc}"
                continue
            top = lidar.laser == _TOP
            for r, image in projections[t].items():
                sel = np.flatnonzero(top & (lidar.return_index == r))
                flat = image.reshape(-1, 6)
                pix = lidar.pixel_index[sel]
                if pix.size and pix.max() >= flat.shape[0]:
                    continue
                pts_world = lidar.points_vehicle[sel] @ wfv[:3, :3].T + (wfv[:3, 3] - origin)
                offsets[cam].append(projection_offsets(camera, cam, pts_world, flat[pix]))
    result: dict[str, Any] = {}
    for cam in cameras:
        name = CAMERA_NAMES.get(cam, str(cam))
        d = np.concatenate(offsets[cam]) if offsets[cam] else np.zeros(0)
        if cam in skipped:
            result[name] = {"skipped": skipped[cam]}
        elif d.size == 0:
            result[name] = {"skipped": "no projected points"}
        else:
            result[name] = {"points": int(d.size), "median_px": float(np.median(d)),
                            "p95_px": float(np.percentile(d, 95))}  # fmt: skip
    return {"status": "checked", "frames": have, "cameras": result}


# ----------------------------------------------------------------------------------------------------------
# One segment
# ----------------------------------------------------------------------------------------------------------


def _extract_segment(dataset: Any, config: ExtractConfig, task: SegmentTask) -> dict[str, Any]:
    unit = unit_dir(config.out, task.split, task.segment)
    try:
        segment = dataset.open_segment(task.split, task.segment)
        prov = provenance(segment, config, task.split)
    except BaseException:
        invalidate(unit)  # an input that cannot be opened any more: the old output no longer stands
        raise
    done = current_marker(unit, prov)
    if done is not None:
        segment.close()
        return done
    invalidate(unit)  # made from another config or input: redone (and so is everything downstream)
    reset_unit(unit)
    sampling = config.sampling
    cameras = tuple(sorted(set(sampling.cameras)))
    lasers = tuple(sorted(set(config.lasers)))
    spill = _LidarSpill(unit / ".lidar.spill.parquet")
    try:
        calibrations = segment.camera_calibrations()
        for cam in cameras:
            segment.camera_calibration(cam)  # raises naming the camera when it has none
        lidar_calibrations = segment.lidar_calibrations()
        for laser in lasers:
            segment.lidar_calibration(laser)
        vehicle_poses = segment.vehicle_poses()
        stamps = list(segment.frame_timestamps())
        camera_poses = {cam: segment.camera_poses(cam) for cam in cameras}
        feature_camera = 1 if 1 in calibrations else min(calibrations)
        velocities = {cam: segment.camera_velocities(cam) for cam in sorted({*cameras, feature_camera})}
        stats = segment.stats()
        labelled = sorted(int(t) for t in segment.labelled_timestamps())
        box_rows, box_absent = read_lidar_boxes(segment)  # optional lidar_box (issue 13)
        # A frame whose vehicle pose is not finite has no usable LiDAR (its sweep cannot be placed): it can be
        # neither a target nor a prior, and is counted as an invalid pose.
        bad_vehicle_pose = {t for t, pose in vehicle_poses.items() if not np.all(np.isfinite(pose))}
        with_lidar = _lidar_timestamps(segment, lasers) - bad_vehicle_pose
        features = segment_features(stamps, velocities[feature_camera], stats)

        views = {cam: CameraView.of(calibrations[cam], config.visibility_margin_px) for cam in cameras}
        # A calibration that changes mid-recording (MCAP: a new CameraInfo): each image uses the one in force at
        # its stamp; ``versions`` holds (from_us, calibration) of each camera that changes.
        versions: dict[int, list[tuple[int, CameraCalibration]]] = {}
        if hasattr(segment, "camera_calibration_versions"):
            versions = {cam: v for cam in cameras if len(v := segment.camera_calibration_versions(cam)) > 1}
        version_views = {cam: [(t0, CameraView.of(c, config.visibility_margin_px),
                                np.asarray(c.vehicle_from_cam, dtype=np.float64)) for t0, c in v]
                         for cam, v in versions.items()}  # fmt: skip
        vehicle_from_cam = {cam: np.asarray(calibrations[cam].vehicle_from_cam, dtype=np.float64) for cam in cameras}
        labelled_set = set(labelled)
        prior_candidates = [t for t in labelled if t in with_lidar]

        # Plan; a target whose LiDAR turns out empty is excluded and the plan redone (rare: empty range images).
        unusable = {t: INVALID_POSE if t in bad_vehicle_pose else NO_LIDAR for t in stamps if t not in with_lidar}
        bar = tqdm(desc=f"{task.segment[:24]} lidar", unit="frame", leave=False, disable=None)
        while True:
            plan = merge_plans(
                [
                    plan_pairs(stamps, camera_poses[cam], vehicle_from_cam[cam], task.split, sampling, camera=cam,
                               unusable_targets=unusable, phase=segment_phase(task.segment))  # fmt: skip
                    for cam in cameras
                ]
            )
            targets = plan.targets
            priors = {}
            for t in targets:
                if t not in labelled_set:
                    p = nearest_labelled(t, prior_candidates)
                    if p is not None:
                        priors[t] = p
            needed = sorted(set(targets) | set(priors.values()))
            todo = [t for t in needed if t not in spill.points]
            target_cams: dict[int, set[int]] = {}
            for p in plan.pairs:
                target_cams.setdefault(p.target_us, set()).add(p.camera)
            if todo:
                for frame in segment.iter_frames(
                    cameras=(), lasers=lasers, timestamps=todo, with_images=False, with_lidar=True
                ):
                    t = frame.timestamp_us
                    lidar = frame.lidar
                    n_points = 0 if lidar is None else int(lidar.points_vehicle.shape[0])
                    cams_here = target_cams.get(t, set(cameras))
                    frame_views = {}
                    for cam in sorted(cams_here):
                        pose = _pose_or_none(camera_poses[cam].get(t))
                        if pose is not None:
                            view, mount = views[cam], vehicle_from_cam[cam]
                            if cam in version_views:
                                _, view, mount = [v for v in version_views[cam] if v[0] <= t][-1]
                            frame_views[cam] = (view, pose, mount)
                    if lidar is None or n_points == 0:
                        spill.add(t, _KeptLidar(t in labelled_set, np.zeros((0, 3), np.float32),
                                                np.zeros(0, np.int8), np.zeros(0, np.int8),
                                                np.zeros(0, np.int8)))  # fmt: skip
                    else:
                        mask = keep_mask(lidar, frame.world_from_vehicle, frame_views, config.ground_classes)
                        labels = lidar.labels[mask] if lidar.labels is not None else np.zeros(int(mask.sum()))
                        spill.add(t, _KeptLidar(
                            labelled=lidar.labels is not None,
                            points=lidar.points_vehicle[mask].astype(np.float32),
                            label=labels.astype(np.int8),
                            laser=lidar.laser[mask].astype(np.int8),
                            return_index=np.asarray(lidar.return_index)[mask].astype(np.int8),
                        ))  # fmt: skip
                    del frame, lidar
                    bar.update(1)
            empty = [t for t in targets if spill.points[t] == 0]
            if not empty:
                break
            unusable.update({t: NO_LIDAR for t in empty})
        bar.close()
        # A frame read for a plan that was then redone may no longer be needed.
        kept = {t: spill.points[t] for t in needed}  # timestamp_us -> kept points
        # Kept points of a target follow that target's cameras; a prior frame that is also read as a target
        # was filtered for the target's cameras (a superset of what its plane needs).
        sizes = {"lidar.parquet": spill.write(unit / "lidar.parquet", sorted(kept))}  # floats: byte stream split

        # The JPEGs, streamed from the input into images.parquet (memory: one row group of them).
        with _RowGroupWriter(unit / "images.parquet", IMAGES_SCHEMA, IMAGES_PER_ROW_GROUP, compression="none",
                             use_dictionary=False) as image_writer:  # fmt: skip
            timing: dict[tuple[int, int], _ImageTiming] = {}
            for t, cam, jpeg in _image_rows(segment, plan.pairs, cameras, task.segment, timing):
                image_writer.add(_images_table({(t, cam): jpeg}))
        sizes["images.parquet"] = (unit / "images.parquet").stat().st_size
        # Labelled boxes of the planned frames, their motion from every frame's boxes (issue 13).
        boxes_info = write_boxes(unit / "boxes.parquet", box_rows, box_absent, vehicle_poses,
                                 [t for p in plan.pairs for t in (p.target_us, p.source_us)])  # fmt: skip
        if boxes_info["status"] == "present":
            sizes["boxes.parquet"] = (unit / "boxes.parquet").stat().st_size
        inputs = _input_paths(segment)
        check = projection_check(segment, _check_frames(plan.targets, config.projection_check_frames), cameras,
                                 calibrations, vehicle_poses, camera_poses, timing)  # fmt: skip
        notes = segment.notes() if hasattr(segment, "notes") else None  # what an MCAP source found out
    finally:
        spill.close()
        segment.close()

    sizes["poses.parquet"] = _write_parquet(
        unit / "poses.parquet",
        _poses_table(stamps, cameras, vehicle_poses, camera_poses, velocities, timing),
        row_group_size=1 << 20,
        compression="zstd",
        compression_level=_ZSTD_LEVEL,
    )
    sizes = dict(sorted(sizes.items()))
    info_json = {
        "segment": task.segment,
        "split": task.split,
        "input": inputs,
        "features": features.as_dict(),
        "cameras": {str(c): _calibration_dict(cal) for c, cal in sorted(calibrations.items())},
        **({"camera_versions": {str(c): [{"from_us": int(t0), **_calibration_dict(cal)} for t0, cal in v]
                                for c, v in sorted(versions.items())}} if versions else {}),  # fmt: skip
        "lidars": {str(k): _lidar_calibration_dict(cal) for k, cal in sorted(lidar_calibrations.items())},
        "sampling_cameras": list(cameras),
        "plan": plan.as_dict(),
        "labelled_timestamps": labelled,
        "prior_frames": sorted(set(priors.values())),
        "prior_of": {str(t): p for t, p in sorted(priors.items())},
        "lidar_frames": sorted(kept),
        "boxes": boxes_info,
    }
    segment_json = unit / "segment.json"
    write_json(segment_json, info_json)
    sizes["segment.json"] = segment_json.stat().st_size
    total = sum(sizes.values())
    marker = {
        "bytes": dict(sorted(sizes.items())),
        "bytes_total": total,
        "frames": len(stamps),
        "pairs": len(plan.pairs),
        "images": image_writer.rows,
        "lidar_frames": len(kept),
        "lidar_points": int(sum(kept.values())),
        "skipped": dict(sorted(plan.skipped.items())),
        "projection_check": check,
        "provenance": prov.as_dict(),
        "boxes": boxes_info,
        **({"source": notes} if notes else {}),
    }
    tqdm.write(
        f"rp2build extract: {task.split}/{task.segment}: {len(plan.pairs)} pairs, {len(kept)} LiDAR frames, "
        f"{total / 1e6:.2f} MB (images {sizes['images.parquet'] / 1e6:.2f}, lidar {sizes['lidar.parquet'] / 1e6:.2f})"
    )
    mark_done(unit, marker)
    return marker


def tasks_of(dataset: Any, config: ExtractConfig) -> list[SegmentTask]:
    """One task per segment of the configured splits (in config order), segments sorted by name.

    Raises:
        ConfigError: a segment named in ``config.segments`` is in none of the splits.
    """
    available = set(dataset.splits())
    tasks = []
    for split in config.splits:
        if split not in available:
            tqdm.write(f"rp2build extract: no {split!r} folder in {config.input}; skipped", file=sys.stderr)
            continue
        names = dataset.segments(split)
        if config.segments:
            names = [s for s in names if s in set(config.segments)]
        tasks += [SegmentTask(split, s) for s in sorted(names)]
    if config.segments:
        missing = sorted(set(config.segments) - {t.segment for t in tasks})
        if missing:
            raise ConfigError(f"--segments: {', '.join(missing)} not found in splits {', '.join(config.splits)}")
    return tasks


#: Per-segment outputs of every stage, as (folder under OUT, suffix): ``OUT/<folder>/<split>/<segment><suffix>``.
SEGMENT_OUTPUTS = (("extract", ""), ("fit_planes", ""), ("build_samples", ""), ("samples", ".parquet"), ("npz", ""))
#: Where the outputs of segments no longer in the input go: ``OUT/_stale/<split>/<segment>/<folder>/...``.
STALE = "_stale"


def set_aside_removed(out: str | Path, splits: Sequence[str], present: set[tuple[str, str]]) -> list[str]:
    """Move the outputs of segments that were extracted before but are no longer in the input to
    ``OUT/_stale/<split>/<segment>/`` (with their failure records), one line each on stderr; returns them.

    Only the configured ``splits`` are looked at (a run restricted to some splits leaves the others alone).
    ``make-splits`` lists what lies in ``OUT/_stale`` in ``dataset.json``; nothing of it is in a manifest.
    """
    import shutil
    import sys

    out = Path(out)
    moved = []
    for split in splits:
        folder = out / STAGE / split
        found = folder.iterdir() if folder.is_dir() else []
        names = sorted(d.name for d in found if d.is_dir() and d.name[0] not in "._")
        for name in names:
            if (split, name) in present:
                continue
            dest = out / STALE / split / name
            if dest.exists():
                shutil.rmtree(dest)
            for sub, suffix in SEGMENT_OUTPUTS:
                src = out / sub / split / f"{name}{suffix}"
                if src.exists():
                    dest.mkdir(parents=True, exist_ok=True)
                    shutil.move(str(src), str(dest / f"{sub}{suffix}"))
            for failed in out.glob(f"*/_failed/{split}__{name}.json"):
                failed.unlink()
            moved.append(f"{split}/{name}")
            print(f"rp2build extract: {split}/{name}: no longer in the input; its outputs were moved to {dest}",
                  file=sys.stderr)  # fmt: skip
    return moved


def run(config: ExtractConfig) -> int:
    """Extract every segment of ``config.input`` into ``OUT/extract``; 1 when some segment failed, else 0.

    Resumable: a segment with a completion marker is skipped, one without is redone from scratch.
    """
    from rp2build.sources import open_dataset

    dataset = open_dataset(config.input, config.mcap)
    tasks = tasks_of(dataset, config)
    if not tasks:
        raise StageError(f"{config.input}: no segment found in splits {', '.join(config.splits)}")
    out = stage_dir(config.out)
    write_json(out / "_CONFIG.json", config_as_dict(config), if_changed=True)
    if not config.segments and config.execution.num_shards == 1:
        set_aside_removed(config.out, config.splits, {(t.split, t.segment) for t in tasks})
    results = run_segments(STAGE, out, tasks, functools.partial(_extract_segment, dataset, config), config.execution)
    failed = [r for r in results if not r.ok]
    if failed:
        tqdm.write(f"rp2build extract: {len(failed)} of {len(results)} segment(s) failed (see {out / '_failed'})",
                   file=sys.stderr)  # fmt: skip
    return 1 if failed else 0

