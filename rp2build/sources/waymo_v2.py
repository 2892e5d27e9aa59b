"""Reader of Waymo Open Dataset v2 Parquet segments (``<root>/<split>/<component>/<segment>.parquet``).

Reads with pyarrow and numpy only, from a local path or any ``pyarrow.fs`` URI (``s3://``, ``gs://``,
``file://``), and hands typed records (:mod:`rp2build.records`) inwards.

Files are read defensively (``WAYMO_V2.md``, "Read defensively"): transforms as float32 or float64, ``list`` or
``fixed_size_list``; ``key.camera_name`` / ``key.laser_name`` as integers or as strings (``'FRONT'``, ``'TOP'``);
extra columns (``index``); any compression; several row groups; rows in any order. Rows are joined on the
``key.*`` columns, never on their position.

Memory: a ``camera_image`` file is hundreds of MB and a ``lidar`` file holds a 64 x 2650 x 4 float image per
frame, so no big file is ever read whole. :meth:`WaymoV2Segment.iter_frames` first reads the key columns of each
component (cheap) into an index ``{(timestamp, sensor): (row_group, row)}``, then walks the wanted frames in
timestamp order and fetches each frame's rows through one :class:`_RowGroupStream` per component, which decodes
row group ``g`` (only the needed columns) when a frame needs it and it is not cached.

Buffer rule: per component file at most ``_ROW_GROUP_CACHE`` (2) decoded row groups are held, plus the frame
being built; a row group is dropped as soon as no later wanted frame needs it, and when the cache is full the
row group needed furthest in the future is dropped (the schedule is known in advance). A file written in
timestamp order is therefore read exactly once, one row group at a time; a shuffled file may read a row group
more than once, never more than its rows' count. Row groups that hold none of the wanted frames are never read.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from rp2build.errors import InputError, ShapeError
from rp2build.geometry.frames import invert_rigid
from rp2build.records import (
    CAMERA_IDS,
    CAMERA_NAMES,
    LASER_IDS,
    LASER_NAMES,
    CameraCalibration,
    CameraImage,
    Frame,
    FrameStats,
    LidarCalibration,
    LidarPoints,
)
from rp2build.sources import range_image as ri
from rp2build.sources import waymo_schema as ws

#: Decoded row groups held per component file while iterating frames (see the module docstring).
_ROW_GROUP_CACHE = 2
#: Bound on ``|R Rᵀ - I|`` of a stored rotation (float32 files round at ~1e-7).
_RIGID_TOL = 1e-4
TOP = LASER_IDS["TOP"]

# ----------------------------------------------------------------------------------------------------------
# Arrow -> numpy helpers (no segment context; callers add it)
# ----------------------------------------------------------------------------------------------------------


def _as_array(column: pa.Array | pa.ChunkedArray) -> pa.Array:
    """One contiguous Arrow array, dictionary-decoded."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    if pa.types.is_dictionary(column.type):
        column = column.dictionary_decode()
    return column


def list_column_to_numpy(
    column: pa.Array | pa.ChunkedArray, width: int | None = None, *, dtype: type | np.dtype = np.float64
) -> np.ndarray:
    """A ``list`` / ``large_list`` / ``fixed_size_list`` column of numbers as an (n, k) numpy array.

    Args:
        column: n rows, each a list of k numbers (float or integer, any width); no nulls.
        width: the expected k (16 for a transform, 3 for a shape), or None to take it from the data
            (then every row must have the same length).
        dtype: the output dtype.

    Returns:
        (n, k) array of ``dtype`` (a copy only where a conversion is needed).

    Raises:
        ShapeError: not a list column, a null row or value, or a row of another length.
    """
    arr = _as_array(column)
    kind = arr.type
    if not (pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind)):
        raise ShapeError(f"expected a list column, got {kind}")
    if not (pa.types.is_floating(kind.value_type) or pa.types.is_integer(kind.value_type)):
        raise ShapeError(f"expected a list of numbers, got {kind}")
    n = len(arr)
    if arr.null_count:
        raise ShapeError(f"{arr.null_count} of {n} rows are null")
    if pa.types.is_fixed_size_list(kind):
        k = kind.list_size
        if width is not None and k != width:
            raise ShapeError(f"expected {width} values per row, got {k}")
    else:
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        k = int(lengths[0]) if n else (width or 0)
        if width is not None:
            k = width
        bad = np.flatnonzero(lengths != k)
        if bad.size:
            raise ShapeError(f"expected {k} values per row, row {int(bad[0])} has {int(lengths[bad[0]])}")
    values = arr.flatten()
    if values.null_count:
        raise ShapeError(f"{values.null_count} null values")
    out = values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    return out.reshape(n, k)


def _sensor_ids(column: pa.Array | pa.ChunkedArray, names: dict[str, int]) -> np.ndarray:
    """``key.camera_name`` / ``key.laser_name`` as (n,) int64 ids, from integers or names ('FRONT', '1')."""
    arr = _as_array(column)
    if arr.null_count:
        raise ShapeError(f"{arr.null_count} null names")
    if pa.types.is_integer(arr.type):
        return arr.to_numpy(zero_copy_only=False).astype(np.int64)
    if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
        raise ShapeError(f"expected integer or string names, got {arr.type}")
    lookup: dict[str, int] = {}
    for text in pc.unique(arr).to_pylist():
        key = text.strip().upper().rsplit(".", 1)[-1]  # 'TOP', 'top', 'LaserName.TOP'
        if key.lstrip("-").isdigit():
            lookup[text] = int(key)
        elif key in names:
            lookup[text] = names[key]
        else:
            raise ShapeError(f"unknown name {text!r} (known: {', '.join(names)})")
    return np.array([lookup[t] for t in arr.to_pylist()], dtype=np.int64)


def _float_column(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    arr = _as_array(column)
    if arr.null_count:
        raise ShapeError(f"{arr.null_count} null values")
    if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type)):
        raise ShapeError(f"expected numbers, got {arr.type}")
    return arr.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)


def _rigid_transforms(
    values16: np.ndarray, labels: Sequence[object] | None = None, *, non_finite_as_nan: bool = False
) -> np.ndarray:
    """(n, 16) row-major numbers as (n, 4, 4) float64 rigid transforms.

    Args:
        values16: (n, 16) numbers, row-major.
        labels: how to name row i in an error (``labels[i]``), or None to name it by position.
        non_finite_as_nan: when true, a row with any NaN or inf becomes a (4, 4) matrix full of NaN instead of
            an error (poses: the frame is skipped downstream); finite rows are checked as usual.

    Raises:
        ShapeError: naming the first bad row by ``labels[i]`` (or its position) and showing the matrix.
    """
    mats = values16.reshape(-1, 4, 4).astype(np.float64)  # a copy: rows may be overwritten below
    finite = np.isfinite(mats).all(axis=(1, 2))
    if non_finite_as_nan:
        mats[~finite] = np.nan
    rot = mats[:, :3, :3]
    with np.errstate(invalid="ignore"):
        ortho = np.abs(np.einsum("nij,nkj->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
        bottom = np.abs(mats[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
        bad = ~finite | ~(ortho <= _RIGID_TOL) | ~(bottom <= 1e-6)
        bad |= np.linalg.det(np.nan_to_num(rot)) < 0
        if non_finite_as_nan:
            bad &= finite
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        which = "" if labels is None and len(mats) == 1 else f" of {labels[i] if labels is not None else f'row {i}'}"
        raise ShapeError(f"transform{which} is not rigid: {mats[i].round(6).tolist()}")
    return mats


def _range_image(table: pa.Table, values_col: str, shape_col: str, row: int, channels: int) -> np.ndarray | None:
    """One range image (H, W, channels) of a decoded row group, or None when the row stores none."""
    shape_arr = _as_array(table.column(shape_col).slice(row, 1))
    values_arr = _as_array(table.column(values_col).slice(row, 1))
    if shape_arr.null_count or values_arr.null_count:
        return None
    shape = list_column_to_numpy(shape_arr, None, dtype=np.int64)[0]
    values = values_arr.flatten().to_numpy(zero_copy_only=False)
    if values.size == 0 and (shape.size == 0 or int(np.prod(shape)) == 0):
        return None
    if shape.size != 3 or shape[2] != channels or np.any(shape <= 0):
        raise ShapeError(f"malformed shape {shape.tolist()}: expected [H, W, {channels}]")
    if values.size != int(np.prod(shape)):
        raise ShapeError(f"malformed shape: {values.size} values for shape {shape.tolist()}")
    return values.reshape(tuple(int(s) for s in shape))


def _name(ids: dict[int, str], sensor: int) -> str:
    return f"{ids.get(sensor, 'UNKNOWN')} ({sensor})"


# ----------------------------------------------------------------------------------------------------------
# One component file
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _KeyIndex:
    """Where each row of a component file is: ``rows[(timestamp_us, sensor)] = (row_group, row)``.

    ``sensor`` is 0 for components without a camera/laser key, timestamps are 0 for those without one.
    """

    rows: dict[tuple[int, int], tuple[int, int]]

    def timestamps(self, sensor: int | None = None) -> list[int]:
        return sorted({t for t, s in self.rows if sensor is None or s == sensor})


class _ComponentFile:
    """One ``<component>/<segment>.parquet``: opened lazily, footer and columns checked, errors given context."""

    def __init__(self, fs: pafs.FileSystem, fs_path: str, display_path: str, segment: str, component: str):
        self.fs = fs
        self.fs_path = fs_path
        self.path = display_path
        self.segment = segment
        self.component = component
        self._file: pq.ParquetFile | None = None
        self._index: _KeyIndex | None = None

    def error(self, reason: str) -> InputError:
        return InputError(f"{self.component}: {reason}", segment=self.segment, path=self.path)

    @contextmanager
    def reading(self, what: str) -> Iterator[None]:
        """Turn pyarrow and shape errors raised inside into an :class:`InputError` naming this file."""
        try:
            yield
        except InputError:
            raise
        except ShapeError as exc:
            raise self.error(f"{what}: {exc}") from exc
        except (pa.ArrowException, OSError, ValueError, KeyError) as exc:
            raise self.error(f"{what}: cannot read ({type(exc).__name__}: {exc})") from exc

    def exists(self) -> bool:
        try:
            return self.fs.get_file_info(self.fs_path).type == pafs.FileType.File
        except (pa.ArrowException, OSError) as exc:
            raise self.error(f"cannot stat ({exc})") from exc

    @property
    def parquet(self) -> pq.ParquetFile:
        if self._file is None:
            if not self.exists():
                raise self.error("missing component file")
            with self.reading("not a Parquet file or truncated"):
                parquet = pq.ParquetFile(self.fs.open_input_file(self.fs_path), pre_buffer=False)
                names = set(parquet.schema_arrow.names)
            missing = [c for c in ws.SCHEMAS[self.component].names if c not in names]
            if missing:
                parquet.close()
                raise self.error(f"missing column(s) {', '.join(missing)}")
            self._file = parquet
        return self._file

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def read(self, columns: Sequence[str]) -> pa.Table:
        """These columns of every row (only for small columns: keys, poses, calibrations)."""
        pf = self.parquet
        with self.reading(f"reading {', '.join(columns)}"):
            return pf.read(columns=list(columns), use_threads=False)

    def read_row_group(self, group: int, columns: Sequence[str]) -> pa.Table:
        pf = self.parquet
        with self.reading(f"reading row group {group}"):
            return pf.read_row_group(group, columns=list(columns), use_threads=False)

    def check_segment(self, table: pa.Table) -> None:
        with self.reading(ws.KEY_SEGMENT):
            names = _as_array(table.column(ws.KEY_SEGMENT))
            if names.null_count:
                raise ShapeError("null segment names")
            others = [s for s in pc.unique(names).to_pylist() if s != self.segment]
        if others:
            raise self.error(f"rows of another segment {others[0]!r} ({ws.KEY_SEGMENT})")

    def sensor_keys(self, table: pa.Table, key: str) -> np.ndarray:
        with self.reading(key):
            return _sensor_ids(table.column(key), CAMERA_IDS if key == ws.KEY_CAMERA else LASER_IDS)

    def timestamps(self, table: pa.Table) -> np.ndarray:
        with self.reading(ws.KEY_TIMESTAMP):
            arr = _as_array(table.column(ws.KEY_TIMESTAMP))
            if arr.null_count or not pa.types.is_integer(arr.type):
                raise ShapeError(f"expected non-null integers, got {arr.type} with {arr.null_count} nulls")
            return arr.to_numpy(zero_copy_only=False).astype(np.int64)

    def key_index(self) -> _KeyIndex:
        """Read the key columns only (cheap) and locate every row; duplicates and other segments raise."""
        if self._index is None:
            declared = ws.SCHEMAS[self.component].names
            sensor_key = next((k for k in (ws.KEY_CAMERA, ws.KEY_LASER) if k in declared), None)
            has_ts = ws.KEY_TIMESTAMP in declared
            columns = [ws.KEY_SEGMENT] + ([ws.KEY_TIMESTAMP] if has_ts else []) + ([sensor_key] if sensor_key else [])
            table = self.read(columns)
            self.check_segment(table)
            n = table.num_rows
            ts = self.timestamps(table) if has_ts else np.zeros(n, np.int64)
            sensors = self.sensor_keys(table, sensor_key) if sensor_key else np.zeros(n, np.int64)
            meta = self.parquet.metadata
            sizes = np.array([meta.row_group(g).num_rows for g in range(meta.num_row_groups)], np.int64)
            groups = np.repeat(np.arange(sizes.size), sizes)
            rows_in_group = np.arange(n) - np.repeat(np.cumsum(sizes) - sizes, sizes)
            rows: dict[tuple[int, int], tuple[int, int]] = {}
            for t, s, g, r in zip(ts.tolist(), sensors.tolist(), groups.tolist(), rows_in_group.tolist(), strict=True):
                if (t, s) in rows:
                    sensor = _name(CAMERA_NAMES if sensor_key == ws.KEY_CAMERA else LASER_NAMES, s)
                    raise self.error(f"duplicate rows for timestamp {t}, {sensor}")
                rows[(t, s)] = (g, r)
            self._index = _KeyIndex(rows)
        return self._index


class _RowGroupStream:
    """Serves the row groups of one file in an order known in advance, holding at most ``capacity`` decoded.

    ``schedule`` is the sequence of row groups the caller will ask for; :meth:`get` must be called in that
    order. A row group leaves the cache right after its last use; on a full cache the one needed furthest
    ahead goes (Belady's rule), so a file sorted by time is read exactly once.
    """

    def __init__(
        self, file: _ComponentFile, columns: Sequence[str], schedule: Sequence[int], capacity: int = _ROW_GROUP_CACHE
    ):
        self.file = file
        self.columns = list(columns)
        self.capacity = capacity
        self._uses: dict[int, deque[int]] = defaultdict(deque)
        for position, group in enumerate(schedule):
            self._uses[group].append(position)
        self._cache: dict[int, pa.Table] = {}

    def _next_use(self, group: int) -> float:
        uses = self._uses[group]
        return uses[0] if uses else math.inf

    def get(self, group: int) -> pa.Table:
        uses = self._uses[group]
        if not uses:
            raise RuntimeError(f"row group {group} of {self.file.path} asked for outside the schedule")
        uses.popleft()
        table = self._cache.pop(group, None)
        if table is None:
            table = self.file.read_row_group(group, self.columns)
        if uses:
            if len(self._cache) >= self.capacity:
                victim = max(self._cache, key=self._next_use)
                if self._next_use(victim) < uses[0]:
                    return table  # everything cached is needed sooner than this one: do not keep it
                del self._cache[victim]
            self._cache[group] = table
        return table


# ----------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------


def _filesystem(root: str) -> tuple[pafs.FileSystem, str, str]:
    """(filesystem, path of root inside it, root as shown in messages) for a local path or a URI."""
    if "://" in root:
        try:
            fs, path = pafs.FileSystem.from_uri(root)
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise InputError(f"cannot open dataset root ({exc})", path=root) from exc
        return fs, path.rstrip("/"), root.rstrip("/")
    path = os.path.abspath(root)
    return pafs.LocalFileSystem(), path, path


class WaymoV2Dataset:
    """A Waymo v2 dataset root: ``<root>/<split>/<component>/<segment>.parquet``.

    Args:
        root: a local folder or a ``pyarrow.fs`` URI (``s3://bucket/waymo_v2``, ``gs://...``, ``file:///...``).

    Raises:
        InputError: the root does not exist or cannot be opened.
    """

    def __init__(self, root: str):
        self.root = root
        self._fs, self._fs_root, self._display_root = _filesystem(root)
        try:
            info = self._fs.get_file_info(self._fs_root)
        except (pa.ArrowException, OSError) as exc:
            raise InputError(f"cannot open dataset root ({exc})", path=self._display_root) from exc
        if info.type == pafs.FileType.NotFound:
            raise InputError("dataset root not found", path=self._display_root)

    def _is_dir(self, path: str) -> bool:
        return self._fs.get_file_info(path).type == pafs.FileType.Directory

    def splits(self) -> list[str]:
        """The split folders that exist, among ``training``, ``validation``, ``testing`` (in that order)."""
        return [s for s in ws.SPLITS if self._is_dir(f"{self._fs_root}/{s}")]

    def segments(self, split: str) -> list[str]:
        """Sorted segment names of a split, from ``camera_image/*.parquet``.

        A segment that lacks another component is still listed; :meth:`open_segment` raises for it.

        Raises:
            InputError: unknown split, or the split has no ``camera_image`` folder.
        """
        if split not in ws.SPLITS:
            raise InputError(
                f"unknown split {split!r} (expected one of {', '.join(ws.SPLITS)})", path=self._display_root
            )
        folder = f"{self._fs_root}/{split}/{ws.CAMERA_IMAGE}"
        shown = f"{self._display_root}/{split}/{ws.CAMERA_IMAGE}"
        try:
            infos = self._fs.get_file_info(pafs.FileSelector(folder, allow_not_found=True))
        except (pa.ArrowException, OSError) as exc:
            raise InputError(f"cannot list ({exc})", path=shown) from exc
        if not infos and not self._is_dir(folder):
            raise InputError("no camera_image folder in this split", path=shown)
        return sorted(
            i.base_name[: -len(".parquet")]
            for i in infos
            if i.type == pafs.FileType.File and i.base_name.endswith(".parquet")
        )

    def open_segment(self, split: str, segment: str) -> WaymoV2Segment:
        """Open one segment; checks that every required component file exists (footers are read lazily).

        Raises:
            InputError: a required component file is missing (naming it).
        """
        seg = WaymoV2Segment(self._fs, self._fs_root, self._display_root, split, segment)
        for component in ws.REQUIRED_COMPONENTS:
            if not seg._file(component).exists():
                raise seg._file(component).error("missing component file")
        return seg


class WaymoV2Segment:
    """One segment of a split. Small components are read once and cached; big ones are streamed.

    Attributes:
        split: ``training``, ``validation`` or ``testing``.
        name: the ``segment_context_name``.
        root: the dataset root as shown in messages (absolute local path or URI).
    """

    def __init__(self, fs: pafs.FileSystem, fs_root: str, display_root: str, split: str, name: str):
        self.split = split
        self.name = name
        self.root = display_root
        self._fs = fs
        self._fs_root = fs_root
        self._files: dict[str, _ComponentFile] = {}
        self._cache: dict[str, object] = {}

    def __repr__(self) -> str:
        return f"WaymoV2Segment({self.split!r}, {self.name!r}, root={self.root!r})"

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_files"] = {}  # open file handles do not travel; they reopen lazily
        return state

    def __enter__(self) -> WaymoV2Segment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the open files (they reopen on the next read)."""
        for f in self._files.values():
            f.close()

    def _file(self, component: str) -> _ComponentFile:
        if component not in self._files:
            self._files[component] = _ComponentFile(
                self._fs,
                ws.component_path(self._fs_root, self.split, component, self.name),
                ws.component_path(self.root, self.split, component, self.name),
                self.name,
                component,
            )
        return self._files[component]

    def path(self, component: str) -> str:
        """Where a component's file is (absolute local path or URI)."""
        return self._file(component).path

    def _cached(self, key: str, build: Callable[[], object]) -> object:
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    # --- calibrations -----------------------------------------------------------------------------------

    def camera_calibrations(self) -> dict[int, CameraCalibration]:
        """Every camera's calibration, by CameraName id.

        Raises:
            InputError: missing file or column, a row of another segment, duplicate cameras, a non-rigid extrinsic.
        """
        return dict(self._cached("camera_calibration", self._read_camera_calibrations))  # type: ignore[call-overload]

    def _read_camera_calibrations(self) -> dict[int, CameraCalibration]:
        f = self._file(ws.CAMERA_CALIBRATION)
        table = f.read(ws.SCHEMAS[ws.CAMERA_CALIBRATION].names)
        f.check_segment(table)
        cams = f.sensor_keys(table, ws.KEY_CAMERA)
        with f.reading(ws.CC_EXTRINSIC):
            ext = _rigid_transforms(
                list_column_to_numpy(table.column(ws.CC_EXTRINSIC), 16),
                [f"camera {_name(CAMERA_NAMES, c)}" for c in cams.tolist()],
            )
        intr = {}
        for k, col in ws.CC_INTRINSIC.items():
            with f.reading(col):
                intr[k] = _float_column(table.column(col))
        with f.reading("width/height"):
            width = _float_column(table.column(ws.CC_WIDTH)).astype(np.int64)
            height = _float_column(table.column(ws.CC_HEIGHT)).astype(np.int64)
            direction = _as_array(table.column(ws.CC_ROLLING_SHUTTER_DIRECTION)).fill_null(0)
            direction = direction.to_numpy(zero_copy_only=False).astype(np.int64)
        out: dict[int, CameraCalibration] = {}
        for i, cam in enumerate(cams.tolist()):
            if cam in out:
                raise f.error(f"duplicate calibration rows for camera {_name(CAMERA_NAMES, cam)}")
            out[cam] = CameraCalibration(
                camera=cam,
                f_u_px=float(intr["f_u"][i]),
                f_v_px=float(intr["f_v"][i]),
                c_u_px=float(intr["c_u"][i]),
                c_v_px=float(intr["c_v"][i]),
                distortion=np.array([intr[k][i] for k in ("k1", "k2", "p1", "p2", "k3")], dtype=np.float64),
                vehicle_from_cam=ext[i].copy(),
                width_px=int(width[i]),
                height_px=int(height[i]),
                rolling_shutter_direction=int(direction[i]),
            )
        return dict(sorted(out.items()))

    def camera_calibration(self, camera: int) -> CameraCalibration:
        """One camera's calibration.

        Raises:
            InputError: the calibration file has no row for this camera (naming those it has).
        """
        cals = self.camera_calibrations()
        if camera not in cals:
            have = ", ".join(_name(CAMERA_NAMES, c) for c in cals) or "none"
            raise self._file(ws.CAMERA_CALIBRATION).error(
                f"no calibration for camera {_name(CAMERA_NAMES, camera)}; it has {have}"
            )
        return cals[camera]

    def lidar_calibrations(self) -> dict[int, LidarCalibration]:
        """Every laser's calibration, by LaserName id (``beam_inclinations_rad`` None when uniform)."""
        return dict(self._cached("lidar_calibration", self._read_lidar_calibrations))  # type: ignore[call-overload]

    def _read_lidar_calibrations(self) -> dict[int, LidarCalibration]:
        f = self._file(ws.LIDAR_CALIBRATION)
        table = f.read(ws.SCHEMAS[ws.LIDAR_CALIBRATION].names)
        f.check_segment(table)
        lasers = f.sensor_keys(table, ws.KEY_LASER)
        with f.reading(ws.LC_EXTRINSIC):
            ext = _rigid_transforms(
                list_column_to_numpy(table.column(ws.LC_EXTRINSIC), 16),
                [f"laser {_name(LASER_NAMES, c)}" for c in lasers.tolist()],
            )
        with f.reading("beam_inclination"):
            lo = _float_column(table.column(ws.LC_INCL_MIN))
            hi = _float_column(table.column(ws.LC_INCL_MAX))
            values_col = _as_array(table.column(ws.LC_INCL_VALUES))
        out: dict[int, LidarCalibration] = {}
        for i, laser in enumerate(lasers.tolist()):
            if laser in out:
                raise f.error(f"duplicate calibration rows for laser {_name(LASER_NAMES, laser)}")
            values = None
            if values_col[i].is_valid:
                with f.reading(ws.LC_INCL_VALUES):
                    row = values_col.slice(i, 1)
                    n = len(row.flatten())
                    values = list_column_to_numpy(row, n)[0] if n else None
            out[laser] = LidarCalibration(
                laser=laser,
                vehicle_from_lidar=ext[i].copy(),
                beam_inclination_min_rad=float(lo[i]),
                beam_inclination_max_rad=float(hi[i]),
                beam_inclinations_rad=values,
            )
        return dict(sorted(out.items()))

    def lidar_calibration(self, laser: int) -> LidarCalibration:
        """One laser's calibration; InputError when the file has no row for it."""
        cals = self.lidar_calibrations()
        if laser not in cals:
            have = ", ".join(_name(LASER_NAMES, c) for c in cals) or "none"
            raise self._file(ws.LIDAR_CALIBRATION).error(
                f"no calibration for laser {_name(LASER_NAMES, laser)}; it has {have}"
            )
        return cals[laser]

    # --- poses and time ---------------------------------------------------------------------------------

    def vehicle_poses(self) -> dict[int, np.ndarray]:
        """``timestamp_us -> (4, 4) float64 world_from_vehicle`` of every frame (``vehicle_pose``), sorted by time.

        A pose is NaN-filled when the stored pose is not finite; callers skip such frames.

        Raises:
            InputError: a finite pose that is not rigid, a row of another length than 16, null rows,
                duplicate timestamps, rows of another segment.
        """
        return dict(self._cached("vehicle_pose", self._read_vehicle_poses))  # type: ignore[call-overload]

    def _read_vehicle_poses(self) -> dict[int, np.ndarray]:
        f = self._file(ws.VEHICLE_POSE)
        table = f.read([ws.KEY_SEGMENT, ws.KEY_TIMESTAMP, ws.VP_WORLD_FROM_VEHICLE])
        f.check_segment(table)
        ts = f.timestamps(table)
        with f.reading(ws.VP_WORLD_FROM_VEHICLE):
            poses = _rigid_transforms(
                list_column_to_numpy(table.column(ws.VP_WORLD_FROM_VEHICLE), 16),
                [f"timestamp {t}" for t in ts.tolist()],
                non_finite_as_nan=True,
            )
        if np.unique(ts).size != ts.size:
            raise f.error("duplicate timestamps")
        order = np.argsort(ts, kind="stable")
        return {int(ts[i]): poses[i].copy() for i in order}

    def frame_timestamps(self) -> list[int]:
        """Sorted ``key.frame_timestamp_micros`` of ``vehicle_pose`` (the frames of the segment)."""
        return list(self.vehicle_poses())

    def _camera_rows(self, camera: int, columns: Sequence[str]) -> tuple[np.ndarray, pa.Table]:
        """Timestamps and the given small columns of one camera's ``camera_image`` rows (no image bytes)."""
        f = self._file(ws.CAMERA_IMAGE)
        table = f.read([ws.KEY_SEGMENT, ws.KEY_TIMESTAMP, ws.KEY_CAMERA, *columns])
        f.check_segment(table)
        mask = f.sensor_keys(table, ws.KEY_CAMERA) == camera
        table = table.filter(pa.array(mask))
        ts = f.timestamps(table)
        if np.unique(ts).size != ts.size:
            raise f.error(f"duplicate rows for camera {_name(CAMERA_NAMES, camera)}")
        order = np.argsort(ts, kind="stable")
        return ts[order], table.take(pa.array(order))

    def camera_poses(self, camera: int) -> dict[int, tuple[np.ndarray, float]]:
        """``timestamp_us -> ((4, 4) float64 world_from_vehicle at the camera's exposure, pose_timestamp_s)``.

        Reads only the key and pose columns of ``camera_image`` (no image bytes). Empty for a camera without rows.
        A pose is NaN-filled when the stored pose is not finite; callers skip such frames.

        Raises:
            InputError: a finite pose that is not rigid, a row of another length than 16, null rows.
        """
        f = self._file(ws.CAMERA_IMAGE)
        ts, table = self._camera_rows(camera, [ws.CI_POSE, ws.CI_POSE_TIMESTAMP])
        with f.reading(ws.CI_POSE):
            poses = _rigid_transforms(
                list_column_to_numpy(table.column(ws.CI_POSE), 16),
                [f"timestamp {t}" for t in ts.tolist()],
                non_finite_as_nan=True,
            )
        with f.reading(ws.CI_POSE_TIMESTAMP):
            pose_ts = _float_column(table.column(ws.CI_POSE_TIMESTAMP))
        return {int(t): (poses[i].copy(), float(pose_ts[i])) for i, t in enumerate(ts)}

    def camera_velocities(self, camera: int) -> dict[int, np.ndarray]:
        """``timestamp_us -> (3,) float64`` linear velocity (m/s, ``world``) of one camera's rows; no image bytes."""
        f = self._file(ws.CAMERA_IMAGE)
        ts, table = self._camera_rows(camera, list(ws.CI_VEL_LINEAR))
        with f.reading("velocity.linear_velocity"):
            vel = np.stack([_float_column(table.column(c)) for c in ws.CI_VEL_LINEAR], axis=1)
        return {int(t): vel[i].copy() for i, t in enumerate(ts)}

    # --- stats and labels -------------------------------------------------------------------------------

    def stats(self) -> dict[int, FrameStats]:
        """``timestamp_us -> FrameStats``; {} when the ``stats`` file is absent."""
        return dict(self._cached("stats", self._read_stats))  # type: ignore[call-overload]

    def _read_stats(self) -> dict[int, FrameStats]:
        f = self._file(ws.STATS)
        if not f.exists():
            return {}
        table = f.read(ws.SCHEMAS[ws.STATS].names)
        f.check_segment(table)
        ts = f.timestamps(table)
        with f.reading("stats columns"):
            cols = {c: _as_array(table.column(c)).to_pylist() for c in ws.SCHEMAS[ws.STATS].names[2:]}
        out: dict[int, FrameStats] = {}
        for i, t in enumerate(ts.tolist()):
            if t in out:
                raise f.error(f"duplicate rows for timestamp {t}")
            counts = {}
            for which, (types_col, counts_col) in {
                "lidar": (ws.ST_LIDAR_COUNTS_TYPES, ws.ST_LIDAR_COUNTS_COUNTS),
                "camera": (ws.ST_CAMERA_COUNTS_TYPES, ws.ST_CAMERA_COUNTS_COUNTS),
            }.items():
                types, numbers = cols[types_col][i] or [], cols[counts_col][i] or []
                if len(types) != len(numbers):
                    raise f.error(f"timestamp {t}: {len(types)} object types but {len(numbers)} counts ({which})")
                counts[which] = {int(a): int(b) for a, b in zip(types, numbers, strict=True) if a is not None}
            out[t] = FrameStats(
                time_of_day=cols[ws.ST_TIME_OF_DAY][i],
                location=cols[ws.ST_LOCATION][i],
                weather=cols[ws.ST_WEATHER][i],
                lidar_object_counts=counts["lidar"],
                camera_object_counts=counts["camera"],
            )
        return dict(sorted(out.items()))

    def labelled_timestamps(self) -> list[int]:
        """Sorted timestamps of the frames ``lidar_segmentation`` has (TOP rows; key columns only); [] if absent."""
        f = self._file(ws.LIDAR_SEGMENTATION)
        if not f.exists():
            return []
        return f.key_index().timestamps(TOP)

    def lidar_camera_projections(self, timestamps: Sequence[int]) -> dict[int, dict[int, np.ndarray]] | None:
        """Waymo's own projections of the TOP points into the cameras (``lidar_camera_projection``).

        Read defensively: only the row groups of the wanted frames; values stored as float or integer lists.

        Args:
            timestamps: frames wanted.

        Returns:
            ``timestamp_us -> {return (1, 2) -> (H, W, 6) float64}`` for the wanted frames the file has (a return
            without an image is left out); None when the segment has no such file (the check is not made).

        Raises:
            InputError: malformed rows (wrong shape or channel count, other segments, duplicates).
        """
        f = self._file(ws.LIDAR_CAMERA_PROJECTION)
        if not f.exists():
            return None
        index = f.key_index()
        wanted = {int(t): index.rows[(int(t), TOP)] for t in timestamps if (int(t), TOP) in index.rows}
        columns = [*ws.LCP_RETURN_VALUES.values(), *ws.LCP_RETURN_SHAPE.values()]
        out: dict[int, dict[int, np.ndarray]] = {}
        for group in sorted({g for g, _ in wanted.values()}):
            table = f.read_row_group(group, columns)
            for t, (g, row) in sorted(wanted.items()):
                if g != group:
                    continue
                images = {}
                for r in (1, 2):
                    with f.reading(f"frame {t}, return {r}"):
                        image = _range_image(table, ws.LCP_RETURN_VALUES[r], ws.LCP_RETURN_SHAPE[r], row, 6)
                    if image is not None:
                        images[r] = image.astype(np.float64)
                out[t] = images
        return out

    def lidar_timestamps(self, laser: int = TOP) -> list[int]:
        """Sorted timestamps of the frames whose points :meth:`iter_frames` can read for this laser.

        Those are the frames the ``lidar`` file has a row for, for this laser; for TOP, only those that also
        have a ``lidar_pose`` row (its sweep correction needs it). Reads key columns only. A frame listed here
        still gets ``lidar=None`` from :meth:`iter_frames` when its vehicle pose is not finite.

        Args:
            laser: LaserName id (TOP = 1).

        Raises:
            InputError: a missing or unreadable ``lidar`` (or, for TOP, ``lidar_pose``) file, duplicate rows.
        """
        laser = int(laser)
        stamps = self._file(ws.LIDAR).key_index().timestamps(laser)
        if laser == TOP:
            posed = set(self._file(ws.LIDAR_POSE).key_index().timestamps(TOP))
            stamps = [t for t in stamps if t in posed]
        return stamps

    # --- frames -----------------------------------------------------------------------------------------

    def iter_frames(
        self,
        cameras: Iterable[int] = (1,),
        lasers: Iterable[int] = (1,),
        timestamps: Iterable[int] | None = None,
        with_images: bool = True,
        with_lidar: bool = True,
    ) -> Iterator[Frame]:
        """Yield the segment's frames in timestamp order, streaming the big files (see the module docstring).

        Non-finite poses: ``Frame.world_from_vehicle`` and ``CameraImage.world_from_vehicle`` are NaN-filled
        when the stored pose is not finite; callers skip such frames. A frame whose vehicle pose is not finite
        has ``lidar=None`` (its points cannot be brought into the frame's ``vehicle`` frame), and none of its
        LiDAR rows is read or required.

        Args:
            cameras: CameraName ids whose images (and poses) each frame carries.
            lasers: LaserName ids whose points each frame carries (TOP with its per-pixel sweep correction).
            timestamps: only these frames (``vehicle_pose`` timestamps); row groups without them are not read.
            with_images: when false, each ``CameraImage`` has ``jpeg=b""`` and the image column is never read.
            with_lidar: when false, ``Frame.lidar`` is None and no LiDAR file is read.

        Raises:
            InputError (when called, before the first frame): a wanted timestamp not in ``vehicle_pose``, a
            camera without calibration or without a ``camera_image`` row for a frame, a frame with a finite
            vehicle pose but without a ``lidar`` row for a wanted laser (or without a TOP ``lidar_pose`` row);
            and while iterating: malformed range images, finite transforms that are not rigid.
        """
        cams = tuple(dict.fromkeys(int(c) for c in cameras))  # unique, in the order given
        lidars = tuple(dict.fromkeys(int(s) for s in lasers))
        plan = self._plan(cams, lidars, timestamps, with_images, with_lidar)
        return self._frames(plan)

    def _plan(
        self,
        cameras: tuple[int, ...],
        lasers: tuple[int, ...],
        timestamps: Iterable[int] | None,
        with_images: bool,
        with_lidar: bool,
    ) -> _Plan:
        """Check that every wanted row exists and set up one row-group stream per file to read."""
        poses = self.vehicle_poses()
        want = list(poses)
        if timestamps is not None:
            asked = sorted({int(t) for t in timestamps})
            unknown = [t for t in asked if t not in poses]
            if unknown:
                raise self._file(ws.VEHICLE_POSE).error(f"no frame with timestamp {unknown[0]}")
            want = asked
        plan = _Plan(want, poses, self.stats(), cameras, lasers if with_lidar else (), with_images)
        # Frames whose vehicle pose is not finite get lidar=None: their LiDAR rows are neither needed nor read.
        plan.lidar_frames = [t for t in want if np.isfinite(poses[t]).all()] if plan.lasers else []

        if cameras:
            for cam in cameras:
                self.camera_calibration(cam)
            f = self._file(ws.CAMERA_IMAGE)
            index = f.key_index().rows
            for t in want:
                for cam in cameras:
                    if (t, cam) not in index:
                        raise f.error(f"frame {t} has no row for camera {_name(CAMERA_NAMES, cam)}")
            columns = [c for c in ws.SCHEMAS[ws.CAMERA_IMAGE].names if not c.startswith("key.")]
            if not with_images:
                columns.remove(ws.CI_IMAGE)
            locs = [index[(t, cam)] for t in want for cam in cameras]
            plan.streams[ws.CAMERA_IMAGE] = _RowGroupStream(f, columns, [g for g, _ in locs])
            plan.locations[ws.CAMERA_IMAGE] = index

        if plan.lasers:
            lidar_want = plan.lidar_frames
            for laser in plan.lasers:
                self.lidar_calibration(laser)
            f = self._file(ws.LIDAR)
            index = f.key_index().rows
            for t in lidar_want:
                for laser in plan.lasers:
                    if (t, laser) not in index:
                        raise f.error(f"frame {t} has no LiDAR row for laser {_name(LASER_NAMES, laser)}")
            columns = [ws.L_RETURN_VALUES[1], ws.L_RETURN_SHAPE[1], ws.L_RETURN_VALUES[2], ws.L_RETURN_SHAPE[2]]
            schedule = [index[(t, s)][0] for t in lidar_want for s in plan.lasers]
            plan.streams[ws.LIDAR] = _RowGroupStream(f, columns, schedule)
            plan.locations[ws.LIDAR] = index
            seg = self._file(ws.LIDAR_SEGMENTATION)
            plan.labelled = set(self.labelled_timestamps()) & set(lidar_want)
            if TOP in plan.lasers:
                f = self._file(ws.LIDAR_POSE)
                index = f.key_index().rows
                for t in lidar_want:
                    if (t, TOP) not in index:
                        raise f.error(f"frame {t} has no lidar_pose row for laser TOP")
                plan.streams[ws.LIDAR_POSE] = _RowGroupStream(
                    f, [ws.LP_VALUES, ws.LP_SHAPE], [index[(t, TOP)][0] for t in lidar_want]
                )
                plan.locations[ws.LIDAR_POSE] = index
                if plan.labelled:
                    index = seg.key_index().rows
                    columns = [
                        ws.LS_RETURN_VALUES[1],
                        ws.LS_RETURN_SHAPE[1],
                        ws.LS_RETURN_VALUES[2],
                        ws.LS_RETURN_SHAPE[2],
                    ]
                    schedule = [index[(t, TOP)][0] for t in lidar_want if t in plan.labelled]
                    plan.streams[ws.LIDAR_SEGMENTATION] = _RowGroupStream(seg, columns, schedule)
                    plan.locations[ws.LIDAR_SEGMENTATION] = index
        return plan

    def _frames(self, plan: _Plan) -> Iterator[Frame]:
        lidar_frames = set(plan.lidar_frames)
        for t in plan.timestamps:
            images = {cam: self._camera_image(plan, t, cam) for cam in plan.cameras}
            lidar = self._lidar_points(plan, t) if t in lidar_frames else None
            yield Frame(
                segment=self.name,
                timestamp_us=t,
                world_from_vehicle=plan.poses[t].copy(),
                cameras=images,
                lidar=lidar,
                stats=plan.stats.get(t),
            )

    def _row(self, plan: _Plan, component: str, key: tuple[int, int]) -> tuple[pa.Table, int]:
        group, row = plan.locations[component][key]
        return plan.streams[component].get(group), row

    def _camera_image(self, plan: _Plan, t: int, cam: int) -> CameraImage:
        f = self._file(ws.CAMERA_IMAGE)
        table, row = self._row(plan, ws.CAMERA_IMAGE, (t, cam))
        with f.reading(f"frame {t}, camera {_name(CAMERA_NAMES, cam)}"):
            one = table.slice(row, 1)
            jpeg = b""
            if plan.with_images:
                jpeg = _as_array(one.column(ws.CI_IMAGE))[0].as_py()
                if not jpeg:
                    raise ShapeError("no image bytes")

            def scalar(col: str) -> float:
                return float(_float_column(one.column(col))[0])

            pose = _rigid_transforms(list_column_to_numpy(one.column(ws.CI_POSE), 16), non_finite_as_nan=True)[0]
            return CameraImage(
                camera=cam,
                jpeg=jpeg,
                world_from_vehicle=pose.copy(),
                pose_timestamp_s=scalar(ws.CI_POSE_TIMESTAMP),
                linear_velocity_mps=np.array([scalar(c) for c in ws.CI_VEL_LINEAR]),
                angular_velocity_radps=np.array([scalar(c) for c in ws.CI_VEL_ANGULAR]),
                shutter_s=scalar(ws.CI_SHUTTER),
                trigger_time_s=scalar(ws.CI_TRIGGER_TIME),
                readout_done_time_s=scalar(ws.CI_READOUT_DONE_TIME),
            )

    def _lidar_points(self, plan: _Plan, t: int) -> LidarPoints:
        vehicle_from_world = invert_rigid(plan.poses[t])
        labelled = t in plan.labelled
        pose_image = seg_images = None
        if TOP in plan.lasers:
            f = self._file(ws.LIDAR_POSE)
            table, row = self._row(plan, ws.LIDAR_POSE, (t, TOP))
            with f.reading(f"frame {t}"):
                pose_image = _range_image(table, ws.LP_VALUES, ws.LP_SHAPE, row, 6)
            if pose_image is None:
                raise f.error(f"frame {t}: empty lidar_pose range image for laser TOP")
            if labelled:
                f = self._file(ws.LIDAR_SEGMENTATION)
                table, row = self._row(plan, ws.LIDAR_SEGMENTATION, (t, TOP))
                with f.reading(f"frame {t}"):
                    seg_images = {
                        r: _range_image(table, ws.LS_RETURN_VALUES[r], ws.LS_RETURN_SHAPE[r], row, 2) for r in (1, 2)
                    }

        f = self._file(ws.LIDAR)
        points, laser_ids, returns, labels, pixels = [], [], [], [], []
        for laser in plan.lasers:
            cal = self.lidar_calibration(laser)
            table, row = self._row(plan, ws.LIDAR, (t, laser))
            for r in (1, 2):
                where = f"frame {t}, laser {_name(LASER_NAMES, laser)}, return {r}"
                with f.reading(where):
                    image = _range_image(table, ws.L_RETURN_VALUES[r], ws.L_RETURN_SHAPE[r], row, 4)
                if image is None:
                    continue
                h, w = image.shape[:2]
                with self._file(ws.LIDAR_CALIBRATION).reading(f"laser {_name(LASER_NAMES, laser)}"):
                    incl = self._inclinations(cal, h)
                pts, flat = ri.range_image_to_points(image[..., 0], cal.vehicle_from_lidar, incl)
                if laser == TOP:
                    if pose_image.shape[:2] != (h, w):
                        raise self._file(ws.LIDAR_POSE).error(
                            f"frame {t}: lidar_pose shape {list(pose_image.shape)} does not match the "
                            f"range image {[h, w, 4]} of return {r}"
                        )
                    pts = ri.correct_sweep_from_pose_image(pts, pose_image, flat, vehicle_from_world)
                if labelled:
                    lab = np.zeros(flat.shape[0], np.int8)
                    seg = seg_images[r] if laser == TOP and seg_images else None
                    if seg is not None:
                        if seg.shape[:2] != (h, w):
                            raise self._file(ws.LIDAR_SEGMENTATION).error(
                                f"frame {t}: return {r} labels of shape {list(seg.shape)} do not match the "
                                f"range image {[h, w, 4]}"
                            )
                        lab = seg[..., 1].reshape(-1)[flat].astype(np.int8)
                    labels.append(lab)
                points.append(pts)
                laser_ids.append(np.full(flat.shape[0], laser, np.int8))
                returns.append(np.full(flat.shape[0], r, np.int8))
                pixels.append(np.asarray(flat, np.int64))
        if not points:
            return LidarPoints(
                np.zeros((0, 3)), np.zeros(0, np.int8), np.zeros(0, np.int8), np.zeros(0, np.int8) if labelled else None
            )
        return LidarPoints(
            points_vehicle=np.concatenate(points),
            laser=np.concatenate(laser_ids),
            return_index=np.concatenate(returns),
            labels=np.concatenate(labels) if labelled else None,
            pixel_index=np.concatenate(pixels),
        )

    def _inclinations(self, cal: LidarCalibration, height: int) -> np.ndarray:
        key = f"inclinations/{cal.laser}/{height}"
        return self._cached(
            key,
            lambda: ri.beam_inclinations(  # type: ignore[return-value]
                height, cal.beam_inclination_min_rad, cal.beam_inclination_max_rad, cal.beam_inclinations_rad
            ),
        )


class _Plan:
    """What :meth:`WaymoV2Segment.iter_frames` reads: wanted frames, row locations and one stream per file."""

    def __init__(self, timestamps, poses, stats, cameras, lasers, with_images):
        self.timestamps: list[int] = timestamps
        self.poses: dict[int, np.ndarray] = poses
        self.stats: dict[int, FrameStats] = stats
        self.cameras: tuple[int, ...] = cameras
        self.lasers: tuple[int, ...] = lasers
        self.with_images: bool = with_images
        self.lidar_frames: list[int] = []  # wanted frames whose LiDAR is read (those with a finite vehicle pose)
        self.labelled: set[int] = set()
        self.streams: dict[str, _RowGroupStream] = {}
        self.locations: dict[str, dict[tuple[int, int], tuple[int, int]]] = {}
