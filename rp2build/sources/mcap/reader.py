"""Reader of MCAP drive recordings (ROS 2 bags, Foxglove recordings): the same typed records as the Waymo reader.

One recording (``.mcap`` file) is one segment, named after the file (its stem). :class:`McapDataset` lists them:
a single file (split ``McapConfig.recording_split``), or a folder with ``<input>/<split>/*.mcap`` (the split of
their folder) and ``<input>/*.mcap`` (``recording_split``). The topics and frames are mapped by
:class:`rp2build.config.McapConfig`; the message types of both families are those of
:mod:`rp2build.sources.mcap.messages`.

Frames and conventions (REP 103 / REP 105, ``GEOMETRY.md``):

- ``vehicle`` is ``McapConfig.base_frame`` (REP 103 body frame: x forward, y left, z up) moved down by its
  height above the road so that its origin is on the road: ``vehicle_from_base`` is a translation by
  ``(0, 0, h)``. ``h`` is ``base_height_m`` when given (0 for ``base_footprint``, REP 105), else estimated from the
  main LiDAR's ground under and ahead of the vehicle over the first ``ground_estimate_s`` seconds
  (:meth:`McapSegment.base_height`: a robust plane fit per cloud, the median over the clouds); a given value
  that disagrees with the estimate by more than ``max_ground_offset_m`` is a warning with both numbers. Value
  and method go to ``dataset.json`` (:meth:`McapSegment.notes`, through the extract marker).
- ``world`` is ``McapConfig.world_frame`` (REP 105 ``odom`` or ``map``; z up, checked at the first pose).
- The frame of a camera message (``header.frame_id`` / ``frame_id``) is its optical frame (REP 103
  ``*_optical_frame``: x right, y down, z forward; also what ``sensor_msgs/CameraInfo`` and
  ``foxglove.CameraCalibration`` define), so ``vehicle_from_cam = vehicle_from_optical @ OPTICAL_FROM_CAM``.
  With ``camera_frames = "body"`` it is a body frame (x forward, y left, z up: Waymo's ``cam``). Either way the
  axes are checked: a camera frame whose axes contradict the convention is an error naming the frame.
- Sensor extrinsics come from static transforms only (``tf_static_topics``, or edges of ``tf_topics`` that never
  change); a missing one is an error naming both frames.
- Intrinsics: ``K`` of CameraInfo / CameraCalibration is in the pixel-centre convention; Waymo's edge convention
  of :class:`records.CameraCalibration` is ``c_u = K[0, 2] + 0.5``. Distortion (``distortion_model``):
  ``plumb_bob`` / ``radtan`` OpenCV ``[k1, k2, p1, p2, k3]``; ``rational_polynomial`` the 8 OpenCV coefficients
  (with k4..k6 = 0 it is plumb_bob); ``equidistant`` / ``fisheye`` / ``kannala_brandt`` OpenCV's fisheye
  ``[k1, k2, k3, k4]`` (:mod:`rp2build.geometry.camera`); any other model is an error naming topic and model.
- Calibration changes (a new, different ``CameraInfo``): each image uses the calibration in force at its stamp
  (:meth:`McapSegment.camera_calibration_versions`); the changes are counted in ``dataset.json``.
- Shutter: global by default; ``readout_s`` / ``readout_directions`` of the pipeline file make a camera
  rolling-shutter (Waymo fields: the image stamp is when the first row or column is read, ``trigger`` = stamp,
  ``shutter`` = 0, ``readout_done`` = trigger + readout). Angular velocity: from the pose track, vehicle axes.

Time (integer nanoseconds inside, microseconds in the records):

- A message's time is its header stamp (``use_log_time``: its MCAP log time; a zero stamp falls back to the log
  time).
- **Frames are the images of the first camera** (``camera_ids[0]``): ``Frame.timestamp_us`` is that image's
  stamp in microseconds (floor), and ``Frame.world_from_vehicle`` the ego pose at that stamp. Another camera
  joins a frame with its image stamped nearest, within ``max_camera_offset_s``; its ``CameraImage`` carries the
  pose at its own stamp (``pose_timestamp_s``).
- Poses: from ``pose_topic`` (or, when empty, the transform tree ``world_frame <- base_frame``), interpolated at
  any time between two messages at most ``max_pose_gap_s`` apart (linear in translation, slerp in rotation),
  never extrapolated. A frame outside the poses gets a NaN pose and no camera pose (the pair plan counts it as
  ``invalid_pose``).
- LiDAR: ``points_topics`` (default: every ``PointCloud2`` / ``foxglove.PointCloud`` topic whose frame has a
  static transform to the base frame, the densest first: the main LiDAR). Per topic, the frame takes the cloud
  whose stamp is nearest its image (ties: the earlier), within ``max_cloud_offset_s`` (the main LiDAR's is
  required); the clouds are merged as laser TOP, ``LidarPoints.laser`` = 1 for the main topic, 2, 3 ... for the
  others. Each point is taken to ``world`` with the pose at its own time (``point_time_field``,
  when the cloud has it; else the cloud's stamp) and back into the frame's ``vehicle`` frame at the image time:
  ``vehicle_t_from_cloud = inv(world_from_vehicle(t_image)) @ world_from_base(t_point) @ base_from_cloud``.
  Points whose time has no pose are dropped. No labels: ``LidarPoints.labels`` is None (the plane falls back
  to the unlabelled fit). TOP's ``LidarCalibration`` is the main LiDAR's: static extrinsic and, from its first
  cloud, the beam inclinations (per ``ring`` field when present, else the elevation range).
- A file without footer (a recorder killed while writing) is read as far as its records are whole, with a
  warning saying what was lost (recorded in ``dataset.json``); an unreadable file fails its segment only.
- Velocities: central differences of the pose track over +-10 ms. No ``stats`` and no labelled frames.

Memory: :meth:`McapSegment.iter_frames` streams the wanted image and cloud messages in log-time order (only
within their time range, only their topics) and yields each frame once its messages are in; a message is
dropped as soon as no later wanted frame needs it. The index pass before it holds per message only its stamps.
"""

from __future__ import annotations

import math
import os
import struct
import sys
from collections import Counter, deque
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rp2build.config import McapConfig
from rp2build.errors import ConfigError, InputError, ShapeError
from rp2build.geometry.camera import DISTORTION_MODELS, EQUIDISTANT, PLUMB_BOB, RATIONAL_POLYNOMIAL
from rp2build.geometry.checks import as_camera_matrix
from rp2build.geometry.frames import OPTICAL_FROM_CAM, invert_rigid, make_transform
from rp2build.geometry.quaternion import quaternion_from_rotation
from rp2build.records import (
    CAMERA_NAMES,
    LASER_NAMES,
    CameraCalibration,
    CameraImage,
    Frame,
    FrameStats,
    LidarCalibration,
    LidarPoints,
)
from rp2build.sources.mcap.messages import (
    CALIBRATION,
    CLOUD,
    FOXGLOVE_SCHEMAS,
    IMAGE,
    POSE,
    ROS2_SCHEMAS,
    TRANSFORM,
    CalibrationMsg,
    CloudMsg,
    Decoders,
    ImageMsg,
    MessageError,
    PoseMsg,
)
from rp2build.sources.mcap.ros2_msgs import short_name
from rp2build.sources.mcap.tf import PoseTrack, TransformLookupError, TransformTree, frame_name
from rp2build.sources.waymo_schema import SPLITS

TOP = 1
#: Waymo RollingShutterReadOutDirection: GLOBAL_SHUTTER unless the pipeline file gives a camera a readout.
GLOBAL_SHUTTER = 5
READOUT_DIRECTIONS: dict[str, int] = {"top_to_bottom": 1, "left_to_right": 2, "bottom_to_top": 3,
                                      "right_to_left": 4}  # fmt: skip
#: ``distortion_model`` names of CameraInfo / CameraCalibration, and the model each one is.
_MODEL_NAMES: dict[str, str] = {"plumb_bob": PLUMB_BOB, "radtan": PLUMB_BOB, "rational_polynomial": RATIONAL_POLYNOMIAL,
                                "equidistant": EQUIDISTANT, "fisheye": EQUIDISTANT, "kannala_brandt": EQUIDISTANT}
#: The last bytes of a complete MCAP file (its closing magic).
_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Half-width of the central difference that gives velocities, nanoseconds.
_VELOCITY_HALF_NS = 10_000_000
#: Axis tests of the frame conventions (cosines): a camera's "down" must point down, its optical axis must not
#: point straight up or down; the base frame's z axis must point up in the world frame.
_DOWN_MIN = 0.3
_AXIS_MAX_VERTICAL = 0.9
_BASE_UP_MIN = 0.8
#: Ground estimate: the box under and ahead of the car (x from, x to, |y| below; metres, base frame), the
#: histogram bin of the first guess, the robust plane fit's inlier band, the clouds used and the points needed.
_GROUND_BOX = (-4.0, 20.0, 3.0)
_GROUND_BIN_M = 0.05
_GROUND_BAND_M = 0.15
_GROUND_MIN_BAND_M = 0.03
_GROUND_MAX_CLOUDS = 10
_GROUND_MIN_POINTS = 200


def _t(ns: int | float) -> str:
    return f"t={ns / 1e9:.6f} s"


def _cam(camera: int) -> str:
    return f"{CAMERA_NAMES.get(camera, 'UNKNOWN')} ({camera})"


@dataclass(frozen=True)
class _Entry:
    """One indexed image or cloud message: its stamp, and where to find it again (topic, log time, occurrence
    among the messages of that topic with that log time)."""

    stamp_ns: int
    topic: str
    log_ns: int
    occurrence: int
    frame_id: str

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.topic, self.log_ns, self.occurrence)


def _check_config(cfg: McapConfig) -> None:
    n = len(cfg.camera_ids)
    if n == 0:
        raise ConfigError("[extract.mcap]: camera_ids is empty")
    if len(cfg.image_topics) != n or len(cfg.camera_info_topics) != n:
        raise ConfigError(
            f"[extract.mcap]: {n} camera_ids but {len(cfg.image_topics)} image_topics and "
            f"{len(cfg.camera_info_topics)} camera_info_topics (one of each per camera)"
        )
    if len(set(cfg.camera_ids)) != n or any(c not in CAMERA_NAMES for c in cfg.camera_ids):
        raise ConfigError(f"[extract.mcap]: camera_ids {list(cfg.camera_ids)} must be distinct CameraName ids "
                          f"{sorted(CAMERA_NAMES)}")  # fmt: skip
    if not cfg.base_frame or not cfg.world_frame:
        raise ConfigError("[extract.mcap]: base_frame and world_frame must be set")
    if len(set(cfg.points_topics)) != len(cfg.points_topics) or any(not t for t in cfg.points_topics):
        raise ConfigError(f"[extract.mcap]: points_topics {list(cfg.points_topics)} must be distinct topic names")
    for name in ("max_cloud_offset_s", "max_camera_offset_s", "max_pose_gap_s", "ground_estimate_s"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"[extract.mcap]: {name} must be > 0, got {getattr(cfg, name)}")
    if cfg.base_height_m is not None and not (math.isfinite(cfg.base_height_m) and abs(cfg.base_height_m) < 10.0):
        raise ConfigError(f"[extract.mcap]: base_height_m must be a height in metres (|h| < 10), got "
                          f"{cfg.base_height_m}")  # fmt: skip
    if len(cfg.readout_s) not in (0, n) or len(cfg.readout_directions) not in (0, n):
        raise ConfigError(f"[extract.mcap]: {n} camera_ids but {len(cfg.readout_s)} readout_s and "
                          f"{len(cfg.readout_directions)} readout_directions (none, or one per camera)")  # fmt: skip
    for topic, value in zip(cfg.image_topics, cfg.readout_s, strict=False):
        if not (math.isfinite(value) and 0.0 <= value < 1.0):
            raise ConfigError(f"[extract.mcap]: readout_s of {topic} must be in [0, 1) seconds, got {value}")
    for topic, value in zip(cfg.image_topics, cfg.readout_directions, strict=False):
        if value not in READOUT_DIRECTIONS:
            raise ConfigError(f"[extract.mcap]: readout_directions of {topic}: {value!r} is not one of "
                              f"{', '.join(READOUT_DIRECTIONS)}")  # fmt: skip


def _topic_kinds(cfg: McapConfig) -> dict[str, str]:
    kinds: dict[str, str] = {}
    wanted = [(t, IMAGE) for t in cfg.image_topics] + [(t, CALIBRATION) for t in cfg.camera_info_topics]
    wanted += [(t, CLOUD) for t in cfg.points_topics] + ([(cfg.pose_topic, POSE)] if cfg.pose_topic else [])
    wanted += [(t, TRANSFORM) for t in (*cfg.tf_topics, *cfg.tf_static_topics)]
    for topic, kind in wanted:
        if kinds.get(topic, kind) != kind:
            raise ConfigError(f"[extract.mcap]: topic {topic} is configured both as {kinds[topic]} and as {kind}")
        kinds[topic] = kind
    return kinds


def _is_cloud_schema(schema: Any, channel: Any) -> bool:
    """Whether a channel carries point clouds this source reads (``PointCloud2`` or ``foxglove.PointCloud``)."""
    name = getattr(schema, "name", "") if schema is not None else ""
    if channel.message_encoding == "cdr":
        return short_name(name) in ROS2_SCHEMAS[CLOUD]
    return channel.message_encoding == "protobuf" and name in FOXGLOVE_SCHEMAS[CLOUD]


def _torn_record(fh: Any, offset: int, size: int) -> dict[str, Any]:
    """What the incomplete last record of a truncated MCAP file was: ``record`` ``chunk`` (with
    ``lost_log_time_ns``, the log-time span of its messages, when its header survived), ``message``, ``other``
    or ``none`` (the file ends on a record boundary)."""
    if offset >= size:
        return {"record": "none"}
    fh.seek(offset)
    head = fh.read(1 + 8 + 16)
    opcode = head[0]
    if opcode == 0x06:  # Chunk: length u64, then message_start_time u64, message_end_time u64
        out: dict[str, Any] = {"record": "chunk"}
        if len(head) == 25:
            start, end = struct.unpack("<QQ", head[9:25])
            out["lost_log_time_ns"] = [int(start), int(end)]
        return out
    return {"record": "message" if opcode == 0x05 else "other"}


def _same_calibration(a: CalibrationMsg, b: CalibrationMsg) -> bool:
    same = (a.width_px, a.height_px, a.distortion_model, frame_name(a.frame_id)) == (
        b.width_px, b.height_px, b.distortion_model, frame_name(b.frame_id))  # fmt: skip
    same = same and np.allclose(a.K, b.K, rtol=1e-9, atol=1e-9) and len(a.D) == len(b.D)
    return bool(same and np.allclose(a.D, b.D, rtol=1e-9, atol=1e-12))


def _rotation_rate(world_from_a: np.ndarray, world_from_b: np.ndarray, dt_s: float) -> np.ndarray:
    """(3,) angular velocity (rad/s) in the body axes carrying rotation ``a`` to ``b`` over ``dt_s`` seconds:
    the rotation vector of ``a_from_b = R_aᵀ R_b`` divided by ``dt_s``."""
    q = quaternion_from_rotation(world_from_a.T @ world_from_b)  # (x, y, z, w)
    if q[3] < 0.0:
        q = -q
    s = float(np.linalg.norm(q[:3]))
    angle = 2.0 * math.atan2(s, float(q[3]))
    axis = q[:3] / s if s > 0.0 else np.zeros(3)
    return axis * angle / dt_s


# ----------------------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------------------


class McapDataset:
    """MCAP recordings as a dataset of segments (one per file), with the Waymo reader's interface.

    Args:
        input: a ``.mcap`` file, or a folder holding ``<split>/*.mcap`` and/or ``*.mcap`` (local paths only).
        config: the topic and frame mapping (defaults: :class:`McapConfig`).

    Raises:
        InputError: the input does not exist, holds no recording, or two recordings of a split share a name.
        ConfigError: an inconsistent mapping (as many image and calibration topics as camera ids).
    """

    def __init__(self, input: str, config: McapConfig | None = None):  # noqa: A002 - the config's word
        self.root = os.path.abspath(input)
        self.config = config or McapConfig()
        _check_config(self.config)
        _topic_kinds(self.config)
        path = Path(self.root)
        self._recordings: dict[str, dict[str, Path]] = {}
        if path.is_file():
            if path.suffix != ".mcap":
                raise InputError("not an .mcap file", path=self.root)
            self._recordings[self.config.recording_split] = {path.stem: path}
        elif path.is_dir():
            found: dict[str, dict[str, Path]] = {}
            places = [(self.config.recording_split, path)] + [(s, path / s) for s in SPLITS]
            for split, folder in places:
                for f in sorted(folder.glob("*.mcap")) if folder.is_dir() else []:
                    other = found.setdefault(split, {}).get(f.stem)
                    if other is not None:
                        raise InputError(f"two recordings named {f.stem!r} in split {split}: {other} and {f}",
                                         path=self.root)  # fmt: skip
                    found[split][f.stem] = f
            if not found:
                raise InputError("no .mcap recording in this folder (nor in its split folders)", path=self.root)
            self._recordings = found
        else:
            raise InputError("MCAP input not found", path=self.root)

    def __repr__(self) -> str:
        return f"McapDataset({self.root!r})"

    def splits(self) -> list[str]:
        """The splits that hold recordings, in the order ``training``, ``validation``, ``testing``."""
        return [s for s in SPLITS if self._recordings.get(s)]

    def segments(self, split: str) -> list[str]:
        """Sorted recording names (file stems) of a split; [] for a split without recordings."""
        if split not in SPLITS:
            raise InputError(f"unknown split {split!r} (expected one of {', '.join(SPLITS)})", path=self.root)
        return sorted(self._recordings.get(split, {}))

    def recording_path(self, split: str, segment: str) -> Path:
        try:
            return self._recordings[split][segment]
        except KeyError:
            raise InputError(f"no recording {segment!r} in split {split}", path=self.root) from None

    def open_segment(self, split: str, segment: str) -> McapSegment:
        """One recording; nothing is read until asked."""
        return McapSegment(self.recording_path(split, segment), split, segment, self.config)


# ----------------------------------------------------------------------------------------------------------
# Segment
# ----------------------------------------------------------------------------------------------------------


class McapSegment:
    """One recording. The index pass (all small topics, the stamps of images and clouds) runs on first use.

    Attributes:
        split, name: where the recording belongs and its name (the file stem).
        path: the ``.mcap`` file.
    """

    def __init__(self, path: str | Path, split: str, name: str, config: McapConfig):
        self.recording = Path(path)
        self.split = split
        self.name = name
        self.config = config
        self.root = str(self.recording.parent)
        _check_config(config)
        self._kinds = _topic_kinds(config)
        self._decoders: Decoders | None = None
        self._loaded = False
        self._cache: dict[str, Any] = {}
        self._warned: set[str] = set()

    @property
    def vehicle_from_base(self) -> np.ndarray:
        """(4, 4) translation by ``(0, 0, base height)``: the given ``base_height_m`` or the LiDAR estimate."""
        return make_transform(np.eye(3), (0.0, 0.0, self.base_height()["base_height_m"]))

    @property
    def base_from_vehicle(self) -> np.ndarray:
        return invert_rigid(self.vehicle_from_base)

    def __repr__(self) -> str:
        return f"McapSegment({self.split!r}, {self.name!r}, recording={str(self.recording)!r})"

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_decoders"] = None  # rebuilt lazily in another process
        state["_cache"] = {k: v for k, v in self._cache.items() if k != "track"}  # the track holds closures
        return state

    def __enter__(self) -> McapSegment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Nothing stays open between calls (each pass opens the file); kept for the reader interface."""

    def path(self, component: str) -> str:
        """Where a component comes from (the reader interface): every component comes from the one recording."""
        return str(self.recording)

    def error(self, reason: str) -> InputError:
        return InputError(reason, segment=self.name, path=str(self.recording))

    # --- file access ------------------------------------------------------------------------------------

    @contextmanager
    def _reader(self) -> Iterator[Any]:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        try:
            with open(self.recording, "rb") as fh:
                yield make_reader(fh)
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
            raise self.error(f"cannot read the MCAP file ({type(exc).__name__}: {exc})") from exc

    def _complete_file(self) -> bool:
        """Whether the recording ends with the MCAP magic (a recorder killed before its footer leaves none)."""

        def build() -> bool:
            try:
                with open(self.recording, "rb") as fh:
                    fh.seek(0, os.SEEK_END)
                    size = fh.tell()
                    fh.seek(max(0, size - len(_MCAP_MAGIC)))
                    return size >= 2 * len(_MCAP_MAGIC) and fh.read() == _MCAP_MAGIC
            except OSError as exc:
                raise self.error(f"cannot read the MCAP file ({type(exc).__name__}: {exc})") from exc

        return self._cached("complete", build)

    def _messages(self, topics: Sequence[str] | None, start_ns: int | None = None,
                  end_ns: int | None = None) -> Iterator[tuple[Any, Any, Any]]:  # fmt: skip
        """``(schema, channel, message)`` of ``topics`` (None: every topic) logged in ``[start_ns, end_ns)``.

        A complete file is read through its index in log-time order. A file without its footer (a recorder killed
        while writing) is read from the start as far as its records are whole, in the order they were written
        (the same order on every pass); the first pass warns with what was lost.
        """
        if self._complete_file():
            with self._reader() as reader:
                yield from reader.iter_messages(topics=topics, starting_at=start_ns, ending_before=end_ns,
                                                log_time_order=True)  # fmt: skip
            return
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        wanted = None if topics is None else set(topics)
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        count, whole_end = 0, 0
        try:
            fh = open(self.recording, "rb")
        except OSError as exc:
            raise self.error(f"cannot read the MCAP file ({type(exc).__name__}: {exc})") from exc
        with fh:
            size = os.fstat(fh.fileno()).st_size
            records = StreamReader(fh).records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 - the torn last record: struct, EOF or decompression errors
                    if whole_end == 0:
                        raise self.error(f"cannot read the MCAP file, no whole record in it ({type(exc).__name__}: "
                                         f"{exc})") from exc  # fmt: skip
                    break
                whole_end = fh.tell()
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    channel = channels.get(rec.channel_id)
                    if channel is None:
                        continue
                    count += 1
                    if wanted is not None and channel.topic not in wanted:
                        continue
                    if (start_ns is not None and rec.log_time < start_ns) or (end_ns is not None and
                                                                              rec.log_time >= end_ns):  # fmt: skip
                        continue
                    yield schemas.get(channel.schema_id), channel, rec
            torn = _torn_record(fh, whole_end, size)
        if "truncated" not in self._warned:
            self._warned.add("truncated")
            lost = size - whole_end
            what = {"chunk": "a torn chunk: its messages, logged from {} to {}, are lost",
                    "message": "a torn message", "other": "a torn index or summary record: no message is lost",
                    "none": "no torn record: no message is lost"}[torn["record"]]  # fmt: skip
            if torn["record"] == "chunk":
                span = torn.get("lost_log_time_ns")
                what = what.format(*(_t(v) for v in span)) if span else "a torn chunk: its messages are lost"
            self.warn(f"the MCAP file has no footer (a recorder stopped while writing): read {count} messages as far "
                      f"as its records are whole; the last {lost} bytes of the file ({100.0 * lost / max(size, 1):.2f} "
                      f"%) are {what}; the summary and footer are missing")  # fmt: skip
            self._cache.setdefault("notes", {})["truncated"] = {"messages_read": count, "bytes_lost": lost,
                                                                "bytes": size, "torn": torn}  # fmt: skip

    def warn(self, text: str) -> None:
        """A warning on stderr naming the recording, also kept for ``dataset.json`` (:meth:`notes`)."""
        line = f"rp2build: warning: {self.name} ({self.recording}): {text}"
        print(line, file=sys.stderr, flush=True)
        self._cache.setdefault("notes", {}).setdefault("warnings", []).append(text)

    def notes(self) -> dict[str, Any]:
        """What this source found out about the recording, for ``dataset.json``: the base height and how it was
        found, the point cloud topics, calibration changes, a missing footer, warnings."""
        self.base_height()
        self._load()
        notes = dict(self._cache.get("notes", {}))
        notes["point_cloud_topics"] = list(self._cloud_topics)
        notes["calibration_changes"] = {str(cam): len(self._calib_versions(topic)) - 1 for cam, topic
                                        in zip(self.config.camera_ids, self.config.camera_info_topics, strict=True)
                                        if topic in self._calibs}  # fmt: skip
        notes.update(self.base_height())
        return dict(sorted(notes.items()))

    def _decoder(self, kind: str, topic: str, schema: Any, channel: Any, log_ns: int) -> Any:
        if self._decoders is None:
            self._decoders = Decoders()
        try:
            return self._decoders.decoder(kind, schema, channel)
        except MessageError as exc:
            raise self.error(f"topic {topic} at {_t(log_ns)}: {exc}") from exc

    def _decode(self, kind: str, topic: str, schema: Any, channel: Any, message: Any) -> Any:
        decode = self._decoder(kind, topic, schema, channel, message.log_time)
        try:
            return decode(message.data)
        except MessageError as exc:
            raise self.error(f"topic {topic} at {_t(message.log_time)}: {exc}") from exc

    def _stamp(self, record_stamp_ns: int, log_ns: int) -> int:
        if self.config.use_log_time or record_stamp_ns <= 0:
            return int(log_ns)
        return int(record_stamp_ns)

    # --- index pass -------------------------------------------------------------------------------------

    def _load(self) -> None:
        if self._loaded:
            return
        cfg = self.config
        kinds = dict(self._kinds)
        auto_clouds = not cfg.points_topics
        statics = set(cfg.tf_static_topics)
        images: dict[str, list[_Entry]] = {t: [] for t in cfg.image_topics}
        first_image: dict[str, ImageMsg] = {}
        calibs: dict[str, list[CalibrationMsg]] = {}
        clouds: dict[str, list[_Entry]] = {t: [] for t in cfg.points_topics}
        poses: list[PoseMsg] = []
        tree = TransformTree(int(round(cfg.max_pose_gap_s * 1e9)))
        counts: Counter[str] = Counter()
        occurrence: Counter[tuple[str, int]] = Counter()
        span = [math.inf, -math.inf]
        if self._complete_file():
            with self._reader() as reader:
                summary = reader.get_summary()
            present = None if summary is None else {c.topic for c in summary.channels.values()}
            if present is not None:
                self._check_topics(present, summary)
        for schema, channel, message in self._messages(None if auto_clouds else sorted(kinds)):
            topic, log_ns = channel.topic, int(message.log_time)
            kind = kinds.get(topic)
            if kind is None:
                if not auto_clouds or not _is_cloud_schema(schema, channel):
                    continue
                kind = kinds[topic] = CLOUD
                clouds[topic] = []
            span = [min(span[0], log_ns), max(span[1], log_ns)]
            counts[topic] += 1
            occ = occurrence[(topic, log_ns)]
            occurrence[(topic, log_ns)] += 1
            rec = self._decode(kind, topic, schema, channel, message)
            if kind == IMAGE:
                images[topic].append(_Entry(self._stamp(rec.stamp_ns, log_ns), topic, log_ns, occ, rec.frame_id))
                first_image.setdefault(topic, rec)
            elif kind == CLOUD:
                clouds[topic].append(_Entry(self._stamp(rec.stamp_ns, log_ns), topic, log_ns, occ, rec.frame_id))
            elif kind == CALIBRATION:
                versions = calibs.setdefault(topic, [])
                stamped = CalibrationMsg(self._stamp(rec.stamp_ns, log_ns), rec.frame_id, rec.width_px, rec.height_px,
                                         rec.distortion_model, rec.D, rec.K)  # fmt: skip
                if not versions or not _same_calibration(versions[-1], stamped):
                    versions.append(stamped)
            elif kind == POSE:
                poses.append(PoseMsg(self._stamp(rec.stamp_ns, log_ns), rec.frame_id, rec.child_frame_id,
                                     rec.frame_from_body))  # fmt: skip
            else:
                for edge in rec:
                    tree.add(edge, static=topic in statics, topic=topic,
                             stamp_ns=self._stamp(edge.stamp_ns, log_ns))  # fmt: skip
        tree.finish()
        self._kinds = kinds
        self._span_ns = (int(span[0]), int(span[1])) if counts else (0, 0)
        for topic in [*cfg.image_topics, *cfg.points_topics, *([cfg.pose_topic] if cfg.pose_topic else [])]:
            if counts[topic] == 0:
                raise self.error(f"topic {topic}: no message in the recording ({self._span_text()}; "
                                 f"configured as the {kinds[topic]} topic)")  # fmt: skip
        for entries in (*images.values(), *clouds.values()):
            entries.sort(key=lambda e: (e.stamp_ns, e.log_ns, e.occurrence))
        for topic, entries in clouds.items():
            frames = {frame_name(e.frame_id) for e in entries}
            if len(frames) > 1:
                raise self.error(f"topic {topic}: clouds in several frames {sorted(frames)}")
        for versions in calibs.values():
            versions.sort(key=lambda c: c.stamp_ns)
        self._images, self._first_image, self._calibs = images, first_image, calibs
        self._poses, self._tree = poses, tree
        self._all_clouds = clouds
        self._loaded = True
        self._cloud_topics = self._choose_cloud_topics(clouds, auto_clouds)
        self._clouds = {t: clouds[t] for t in self._cloud_topics}

    def _choose_cloud_topics(self, clouds: dict[str, list[_Entry]], auto: bool) -> list[str]:
        """The point cloud topics read, the main LiDAR first. Configured: as listed. Automatic: every cloud
        topic whose frame has a static transform to the base frame, the densest first (then by name)."""
        if not auto:
            return list(self.config.points_topics)
        base = frame_name(self.config.base_frame)
        usable, dropped = [], []
        for topic in sorted(clouds):
            frame = frame_name(clouds[topic][0].frame_id) if clouds[topic] else ""
            try:
                if not frame:
                    raise TransformLookupError("the cloud names no frame")
                self._tree.static_transform(base, frame)
                usable.append(topic)
            except TransformLookupError as exc:
                dropped.append(f"{topic} ({exc})")
        if not usable:
            found = ", ".join(sorted(clouds)) or "none"
            why = "; " + "; ".join(dropped) if dropped else ""
            raise self.error(f"no point cloud topic with a transform to {base} (sensor_msgs/msg/PointCloud2 or "
                             f"foxglove.PointCloud topics found: {found}{why})")  # fmt: skip
        if dropped:
            self.warn(f"point cloud topics without a transform to {base} are not read: {'; '.join(dropped)}")
        if len(usable) == 1:
            return usable
        sizes = {}
        for topic in usable:
            ((_, cloud),) = self._fetch([clouds[topic][0]])
            sizes[topic] = int(self._valid_mask(cloud).sum())
        return sorted(usable, key=lambda t: (-sizes[t], t))

    def _span_text(self) -> str:
        a, b = getattr(self, "_span_ns", (0, 0))
        return f"recording from {_t(a)} to {_t(b)}" if b else "no message read"

    def _check_topics(self, present: set[str], summary: Any) -> None:
        cfg = self.config
        stats = getattr(summary, "statistics", None)
        if stats is not None and stats.message_end_time:
            self._span_ns = (int(stats.message_start_time), int(stats.message_end_time))
        required = [*cfg.image_topics, *cfg.points_topics, *([cfg.pose_topic] if cfg.pose_topic else [])]
        for topic in required:
            if topic not in present:
                raise self.error(
                    f"topic {topic} (the {self._kinds[topic]} topic) is not in the recording ({self._span_text()}); "
                    f"its topics: {', '.join(sorted(present)) or 'none'}"
                )

    def _calib_versions(self, topic: str) -> list[CalibrationMsg]:
        """The distinct successive calibrations of a camera_info topic, by stamp (one unless it changes)."""
        self._load()
        return self._calibs.get(topic, [])

    # --- calibrations -----------------------------------------------------------------------------------

    def _cached(self, key: str, build: Any) -> Any:
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def camera_calibrations(self) -> dict[int, CameraCalibration]:
        """Every mapped camera's calibration, by CameraName id (intrinsics + static extrinsic, checked)."""
        return dict(self._cached("cameras", self._read_camera_calibrations))

    def camera_calibration(self, camera: int) -> CameraCalibration:
        """One camera's calibration; InputError naming the mapped cameras when it is not one of them."""
        cals = self.camera_calibrations()
        if camera not in cals:
            have = ", ".join(_cam(c) for c in cals)
            raise self.error(f"no calibration for camera {_cam(camera)}: camera_ids maps {have}")
        return cals[camera]

    def _read_camera_calibrations(self) -> dict[int, CameraCalibration]:
        return {cam: versions[0][1] for cam, versions in self._calibration_versions().items()}

    def camera_calibration_versions(self, camera: int) -> list[tuple[int, CameraCalibration]]:
        """``(from_us, calibration)`` of each calibration a camera's images use, in time order: the first from
        the start, each later one (a new ``CameraInfo``) from its stamp (microseconds, floor) on."""
        self.camera_calibration(camera)
        return list(self._calibration_versions()[camera])

    def camera_calibration_at(self, camera: int, stamp_us: int) -> CameraCalibration:
        """The calibration in force at a stamp (the latest one stamped at or before it; the first before that)."""
        versions = self.camera_calibration_versions(camera)
        starts = [t for t, _ in versions]
        return versions[max(0, int(np.searchsorted(starts, int(stamp_us), side="right")) - 1)][1]

    def _calibration_versions(self) -> dict[int, list[tuple[int, CameraCalibration]]]:
        def build() -> dict[int, list[tuple[int, CameraCalibration]]]:
            self._load()
            cfg = self.config
            out = {}
            for i, (cam, image_topic, info_topic) in enumerate(zip(cfg.camera_ids, cfg.image_topics,
                                                                   cfg.camera_info_topics, strict=True)):  # fmt: skip
                first = self._images[image_topic][0]
                versions = self._calibs.get(info_topic)
                if not versions:
                    raise self.error(
                        f"camera {_cam(cam)}: the images on {image_topic} (first at {_t(first.stamp_ns)}) have no "
                        f"calibration: no message on {info_topic}"
                    )
                cals = [self._camera_calibration(cam, i, image_topic, info_topic, v) for v in versions]
                out[cam] = [(0 if k == 0 else v.stamp_ns // 1000, c) for k, (v, c) in enumerate(zip(versions, cals,
                                                                                                 strict=True))]
            return dict(sorted(out.items()))

        return self._cached("calibration_versions", build)

    def _camera_calibration(self, cam: int, index: int, image_topic: str, info_topic: str,
                            cal: CalibrationMsg) -> CameraCalibration:  # fmt: skip
        cfg = self.config
        first = self._images[image_topic][0]
        where = f"camera {_cam(cam)}, {info_topic} at {_t(cal.stamp_ns)}"
        try:
            K = as_camera_matrix("K", cal.K)
        except ShapeError as exc:
            raise self.error(f"{where}: uncalibrated or invalid K ({exc})") from exc
        if cal.width_px <= 0 or cal.height_px <= 0:
            raise self.error(f"{where}: image size {cal.width_px} x {cal.height_px}")
        distortion, model = self._distortion(cal, where)
        frame, image_frame = frame_name(cal.frame_id), frame_name(first.frame_id)
        if not frame:
            frame = image_frame
        if image_frame and image_frame != frame:
            raise self.error(f"{where}: calibration frame {frame!r} differs from the frame {image_frame!r} of the "
                             f"images on {image_topic} (first at {_t(first.stamp_ns)})")  # fmt: skip
        if not frame:
            raise self.error(f"{where}: neither the calibration nor the images name a frame (frame_id is empty)")
        mismatched = [e for e in self._images[image_topic] if frame_name(e.frame_id) not in ("", frame)]
        if mismatched:
            e = mismatched[0]
            raise self.error(f"topic {image_topic} at {_t(e.stamp_ns)}: image in frame {e.frame_id!r}, the "
                             f"calibration's is {frame!r}")  # fmt: skip
        try:
            base_from_frame = self._tree.static_transform(cfg.base_frame, frame)
        except TransformLookupError as exc:
            raise self.error(f"{where}: camera frame {frame}: {exc}") from exc
        vehicle_from_frame = self.vehicle_from_base @ base_from_frame
        self._check_camera_axes(vehicle_from_frame, frame, where)
        vehicle_from_cam = vehicle_from_frame
        if cfg.camera_frames == "optical":
            vehicle_from_cam = vehicle_from_frame @ OPTICAL_FROM_CAM
        if cal is self._calibs[info_topic][0]:
            self._check_image_size(image_topic, cal, where)
        readout = cfg.readout_s[index] if cfg.readout_s else 0.0
        direction = GLOBAL_SHUTTER
        if readout > 0.0:
            direction = READOUT_DIRECTIONS[cfg.readout_directions[index] if cfg.readout_directions else "left_to_right"]
        return CameraCalibration(
            camera=cam,
            f_u_px=float(K[0, 0]),
            f_v_px=float(K[1, 1]),
            c_u_px=float(K[0, 2]) + 0.5,
            c_v_px=float(K[1, 2]) + 0.5,
            distortion=distortion,
            vehicle_from_cam=vehicle_from_cam,
            width_px=int(cal.width_px),
            height_px=int(cal.height_px),
            rolling_shutter_direction=direction,
            distortion_model=model,
        )

    def _distortion(self, cal: CalibrationMsg, where: str) -> tuple[np.ndarray, str]:
        """The coefficients and model (:mod:`rp2build.geometry.camera`) of a calibration message.

        ``plumb_bob`` / ``radtan``: 5; ``rational_polynomial``: 8 (with k4 = k5 = k6 = 0 it is plumb_bob);
        ``equidistant`` (also ``fisheye``, ``kannala_brandt``): OpenCV's fisheye, 4. Shorter lists are padded
        with zeros; non-zero coefficients beyond the model's are an error.
        """
        name = cal.distortion_model.strip().lower()
        d = np.array(cal.D, dtype=np.float64)
        if name in ("", "none") and not np.any(d):
            return np.zeros(5), PLUMB_BOB
        model = _MODEL_NAMES.get(name)
        if model is None:
            raise self.error(f"{where}: distortion model {cal.distortion_model!r} is not supported "
                             f"(one of {', '.join(sorted(_MODEL_NAMES))})")  # fmt: skip
        n = DISTORTION_MODELS[model]
        if not np.all(np.isfinite(d)):
            raise self.error(f"{where}: non-finite distortion coefficients {d.tolist()}")
        if d.size > n and np.any(np.abs(d[n:]) > 1e-12):
            raise self.error(f"{where}: {cal.distortion_model} has {d.size} coefficients, the model reads {n} "
                             f"(the extra ones {d[n:].tolist()} are not zero)")  # fmt: skip
        out = np.zeros(n)
        out[: min(n, d.size)] = d[:n]
        if model == RATIONAL_POLYNOMIAL and not np.any(out[5:]):
            return out[:5].copy(), PLUMB_BOB  # the same lens, in the plumb_bob model
        return out, model

    def _check_camera_axes(self, vehicle_from_frame: np.ndarray, frame: str, where: str) -> None:
        """REP 103: an optical frame has y down and z (the optical axis) roughly horizontal; a body frame z up."""
        r = vehicle_from_frame[:3, :3]
        base = self.config.base_frame
        axes = f"x = {np.round(r[:, 0], 3).tolist()}, y = {np.round(r[:, 1], 3).tolist()}, " \
               f"z = {np.round(r[:, 2], 3).tolist()} in {base}"  # fmt: skip
        if self.config.camera_frames == "optical":
            if r[2, 1] > -_DOWN_MIN or abs(r[2, 2]) > _AXIS_MAX_VERTICAL:
                hint = " It looks like a body frame (z up): publish the *_optical_frame or set camera_frames = " \
                       "'body'." if r[2, 2] > _DOWN_MIN else ""  # fmt: skip
                raise self.error(f"{where}: camera frame {frame} is not an optical frame (REP 103 *_optical_frame: "
                                 f"x right, y down, z forward); its axes: {axes}.{hint}")  # fmt: skip
        else:
            if r[2, 2] < _DOWN_MIN or abs(r[2, 0]) > _AXIS_MAX_VERTICAL:
                hint = " It looks like an optical frame (y down): set camera_frames = 'optical'." \
                       if r[2, 1] < -_DOWN_MIN else ""  # fmt: skip
                raise self.error(f"{where}: camera frame {frame} is not a body frame (REP 103: x forward, y left, "
                                 f"z up); its axes: {axes}.{hint}")  # fmt: skip
        if vehicle_from_frame[2, 3] <= 0.0:
            raise self.error(f"{where}: camera frame {frame} is at z = {vehicle_from_frame[2, 3]:.3f} m, not above "
                             f"the road (base_frame {base}, base_height_m {self.config.base_height_m})")  # fmt: skip

    def _check_image_size(self, image_topic: str, cal: CalibrationMsg, where: str) -> None:
        import cv2

        img = self._first_image[image_topic]
        decoded = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise self.error(f"topic {image_topic} at {_t(img.stamp_ns)}: cannot decode the {img.format} image")
        h, w = decoded.shape[:2]
        if (w, h) != (cal.width_px, cal.height_px):
            raise self.error(f"topic {image_topic} at {_t(img.stamp_ns)}: image of {w} x {h} pixels, but {where} "
                             f"says {cal.width_px} x {cal.height_px}")  # fmt: skip

    def lidar_calibrations(self) -> dict[int, LidarCalibration]:
        """The point cloud topic as laser TOP (1): static extrinsic and beam inclinations of the first cloud."""
        return dict(self._cached("lidars", self._read_lidar_calibrations))

    def lidar_calibration(self, laser: int) -> LidarCalibration:
        cals = self.lidar_calibrations()
        if laser not in cals:
            raise self.error(f"no calibration for laser {LASER_NAMES.get(laser, 'UNKNOWN')} ({laser}): the MCAP "
                             f"source reads its point cloud topics ({', '.join(self._cloud_topics)}) merged as TOP "
                             f"(1)")  # fmt: skip
        return cals[laser]

    def _main_topic(self) -> str:
        self._load()
        return self._cloud_topics[0]

    def _base_from_cloud_frame(self, topic: str | None = None) -> np.ndarray:
        """(4, 4) static ``base_from_<cloud frame>`` of a point cloud topic (default: the main LiDAR's)."""
        topic = topic or self._main_topic()

        def build() -> np.ndarray:
            first = self._clouds[topic][0]
            frame = frame_name(first.frame_id)
            if not frame:
                raise self.error(f"topic {first.topic} at {_t(first.stamp_ns)}: the cloud names no frame")
            try:
                return self._tree.static_transform(self.config.base_frame, frame)
            except TransformLookupError as exc:
                raise self.error(f"topic {first.topic} at {_t(first.stamp_ns)}: cloud frame {frame}: {exc}") from exc

        return self._cached(f"base_from_cloud/{topic}", build)

    def _read_lidar_calibrations(self) -> dict[int, LidarCalibration]:
        vehicle_from_lidar = self.vehicle_from_base @ self._base_from_cloud_frame()
        first = self._clouds[self._main_topic()][0]
        ((_, cloud),) = self._fetch([first])
        pts, _ = self._cloud_points(cloud, first)
        fields = cloud.fields
        elev = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
        incl = None
        lo, hi = (-0.3, 0.05)
        if elev.size:
            lo, hi = (float(np.percentile(elev, 0.5)), float(np.percentile(elev, 99.5)))
        ring = fields.get("ring")
        if ring is not None and elev.size:
            ring = ring[self._valid_mask(cloud)]
            rings = np.unique(ring)
            if rings.size >= 2:
                incl = np.sort(np.array([np.median(elev[ring == r]) for r in rings]))
                lo, hi = float(incl[0]), float(incl[-1])
        return {TOP: LidarCalibration(TOP, vehicle_from_lidar, lo, hi, incl)}

    # --- poses and frames -------------------------------------------------------------------------------

    def _track(self) -> PoseTrack:
        return self._cached("track", self._build_track)

    def _build_track(self) -> PoseTrack:
        self._load()
        cfg, tree = self.config, self._tree
        world, base = frame_name(cfg.world_frame), frame_name(cfg.base_frame)
        if cfg.pose_topic:
            poses = self._poses
            first = min(poses, key=lambda p: p.stamp_ns)
            where = f"topic {cfg.pose_topic} at {_t(first.stamp_ns)}"
            frames = sorted({frame_name(p.frame_id) for p in poses})
            children = sorted({frame_name(p.child_frame_id) or base for p in poses})
            if len(frames) != 1 or len(children) != 1:
                raise self.error(f"{where}: poses in several frames {frames} / of several bodies {children}")
            frame, child = frames[0], children[0]
            if not frame:
                raise self.error(f"{where}: the pose names no frame (frame_id is empty); expected {world}")
            try:
                world_from_frame = np.eye(4) if frame == world else tree.static_transform(world, frame)
                child_from_base = np.eye(4) if child == base else tree.static_transform(child, base)
            except TransformLookupError as exc:
                raise self.error(f"{where}: poses of {child} in {frame}, wanted {base} in {world}: {exc}") from exc
            gap_ns = int(round(cfg.max_pose_gap_s * 1e9))
            track = PoseTrack.from_messages(poses, world_from_frame, child_from_base, gap_ns, f"topic {cfg.pose_topic}")
        else:
            try:
                track = PoseTrack.from_tree(tree, world, base)
            except TransformLookupError as exc:
                raise self.error(f"ego poses (pose_topic empty): {exc}") from exc
        start = track.span_ns[0]
        pose, ok = track.at(start)
        up = pose[0, 2, 2]
        if ok[0] and up < _BASE_UP_MIN:
            raise self.error(
                f"{track.source} at {_t(start)}: the z axis of {base} points {np.round(pose[0, :3, 2], 3).tolist()} "
                f"in {world}; REP 103/105 want both z up (is {world} a NED or optical frame?)"
            )
        return track

    def _vehicle_poses_at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) ``world_from_vehicle`` at these times (NaN where there is no pose) and (N,) ok."""
        base, ok = self._track().at(stamps_ns)
        return np.einsum("nij,jk->nik", base, self.base_from_vehicle), ok

    def _frames(self) -> dict[str, Any]:
        return self._cached("frames", self._build_frames)

    def _build_frames(self) -> dict[str, Any]:
        self._load()
        cfg = self.config
        ref_topic = cfg.image_topics[0]
        ref = self._images[ref_topic]
        stamps_ns = np.array([e.stamp_ns for e in ref], dtype=np.int64)
        ts_us = stamps_ns // 1000
        dup = np.flatnonzero(np.diff(ts_us) == 0)
        if dup.size:
            raise self.error(f"topic {ref_topic}: two images stamped {_t(int(stamps_ns[dup[0]]))} (frames are the "
                             f"images of camera {_cam(cfg.camera_ids[0])}; their stamps must differ)")  # fmt: skip
        poses, ok = self._vehicle_poses_at(stamps_ns)
        track = self._track()
        if not ok.any():
            raise self.error(
                f"no image on {ref_topic} ({_t(stamps_ns[0])} to {_t(stamps_ns[-1])}) has an ego pose: "
                f"{track.source} covers {_t(track.span_ns[0])} to {_t(track.span_ns[1])} (gaps over "
                f"{cfg.max_pose_gap_s} s are not bridged)"
            )
        frames = [int(t) for t in ts_us]
        # Each camera's image per frame: the reference camera's own, the others' nearest within the offset.
        per_camera: dict[int, dict[int, _Entry]] = {cfg.camera_ids[0]: dict(zip(frames, ref, strict=True))}
        for cam, topic in zip(cfg.camera_ids[1:], cfg.image_topics[1:], strict=True):
            per_camera[cam] = self._nearest(frames, stamps_ns, self._images[topic], cfg.max_camera_offset_s)
        clouds = {topic: self._nearest(frames, stamps_ns, entries, cfg.max_cloud_offset_s)
                  for topic, entries in self._clouds.items()}  # fmt: skip
        return {
            "timestamps": frames,
            "stamps_ns": dict(zip(frames, stamps_ns.tolist(), strict=True)),
            "poses": {t: poses[i] for i, t in enumerate(frames)},
            "ok": {t: bool(ok[i]) for i, t in enumerate(frames)},
            "images": per_camera,
            "clouds": clouds,
        }

    @staticmethod
    def _nearest(frames: list[int], stamps_ns: np.ndarray, entries: list[_Entry], max_offset_s: float
                 ) -> dict[int, _Entry]:  # fmt: skip
        """For each frame, the entry stamped nearest (ties: the earlier) within ``max_offset_s``."""
        if not entries:
            return {}
        times = np.array([e.stamp_ns for e in entries], dtype=np.int64)
        hi = np.clip(np.searchsorted(times, stamps_ns, side="left"), 0, len(entries) - 1)
        lo = np.clip(hi - 1, 0, len(entries) - 1)
        d_lo, d_hi = np.abs(stamps_ns - times[lo]), np.abs(times[hi] - stamps_ns)
        best = np.where(d_lo <= d_hi, lo, hi)
        dist = np.minimum(d_lo, d_hi)
        limit = max_offset_s * 1e9
        return {t: entries[int(best[i])] for i, t in enumerate(frames) if dist[i] <= limit}

    def frame_timestamps(self) -> list[int]:
        """Sorted frame timestamps (microseconds): the stamps of the first camera's images."""
        return list(self._frames()["timestamps"])

    def vehicle_poses(self) -> dict[int, np.ndarray]:
        """``timestamp_us -> (4, 4) world_from_vehicle`` at each frame's image stamp (NaN without a pose)."""
        return {t: p.copy() for t, p in self._frames()["poses"].items()}

    def _camera_table(self, camera: int) -> dict[int, tuple[_Entry, np.ndarray | None, np.ndarray | None]]:
        """``timestamp_us -> (image entry, world_from_vehicle at its stamp or None, velocity (3,) or None,
        angular velocity (3,) in vehicle axes or None)``."""

        def build() -> dict[int, tuple[_Entry, np.ndarray | None, np.ndarray | None]]:
            self.camera_calibration(camera)
            entries = self._frames()["images"][camera]
            stamps = np.array([e.stamp_ns for e in entries.values()], dtype=np.int64)
            if stamps.size == 0:
                return {}
            poses, ok = self._vehicle_poses_at(stamps)
            h = _VELOCITY_HALF_NS
            after, ok_a = self._vehicle_poses_at(stamps + h)
            before, ok_b = self._vehicle_poses_at(stamps - h)
            out = {}
            for i, (t, e) in enumerate(entries.items()):
                vel = ang = None
                if ok_a[i] and ok_b[i]:
                    vel = (after[i, :3, 3] - before[i, :3, 3]) / (2 * h * 1e-9)
                    ang = _rotation_rate(before[i, :3, :3], after[i, :3, :3], 2 * h * 1e-9)
                elif ok[i] and (ok_a[i] or ok_b[i]):
                    other, sign = (after[i], 1.0) if ok_a[i] else (before[i], -1.0)
                    vel = sign * (other[:3, 3] - poses[i, :3, 3]) / (h * 1e-9)
                    a, b = (poses[i], other) if sign > 0 else (other, poses[i])
                    ang = _rotation_rate(a[:3, :3], b[:3, :3], h * 1e-9)
                out[t] = (e, poses[i].copy() if ok[i] else None, vel, ang)
            return out

        return self._cached(f"camera/{camera}", build)

    def camera_poses(self, camera: int) -> dict[int, tuple[np.ndarray, float]]:
        """``timestamp_us -> ((4, 4) world_from_vehicle at the camera's image stamp, that stamp in seconds)``;
        frames where the camera has no image or the image no pose are absent."""
        return {t: (p, e.stamp_ns / 1e9) for t, (e, p, *_) in self._camera_table(camera).items() if p is not None}

    def camera_velocities(self, camera: int) -> dict[int, np.ndarray]:
        """``timestamp_us -> (3,) float64`` ego velocity (m/s, ``world``) at the camera's image stamp."""
        return {t: v for t, (_, _, v, _) in self._camera_table(camera).items() if v is not None}

    def lidar_timestamps(self, laser: int) -> list[int]:
        """Frames with a cloud (nearest within ``max_cloud_offset_s``) stamped inside the poses, and a pose."""
        if laser != TOP:
            return []
        frames = self._frames()
        a, b = self._track().span_ns
        main = frames["clouds"][self._main_topic()]
        return sorted(t for t, e in main.items() if frames["ok"][t] and a <= e.stamp_ns <= b)

    def stats(self) -> dict[int, FrameStats]:
        """No ``stats`` in a recording: {}."""
        return {}

    def labelled_timestamps(self) -> list[int]:
        """No LiDAR labels in a recording: []."""
        return []

    # --- streaming the big messages ---------------------------------------------------------------------

    def _stream(self, keys: Sequence[tuple[str, int, int]]) -> Iterator[tuple[tuple[str, int, int], Any]]:
        """Decode and yield ``(key, record)`` for the wanted messages, in log-time order, reading only their
        topics within their time range."""
        wanted = set(keys)
        if not wanted:
            return
        topics = sorted({k[0] for k in wanted})
        start, end = min(k[1] for k in wanted), max(k[1] for k in wanted) + 1
        occurrence: Counter[tuple[str, int]] = Counter()
        messages = self._messages(topics, start, end)
        try:
            for schema, channel, message in messages:
                topic, log_ns = channel.topic, int(message.log_time)
                key = (topic, log_ns, occurrence[(topic, log_ns)])
                occurrence[(topic, log_ns)] += 1
                if key in wanted:
                    wanted.discard(key)
                    yield key, self._decode(self._kinds[topic], topic, schema, channel, message)
                    if not wanted:
                        return
        finally:
            messages.close()
        if wanted:
            topic, log_ns, _ = min(wanted, key=lambda k: k[1])
            raise self.error(f"topic {topic} at {_t(log_ns)}: a message of the index was not found again")

    def _fetch(self, entries: Iterable[_Entry]) -> list[tuple[_Entry, Any]]:
        by_key = {e.key: e for e in entries}
        return [(by_key[k], rec) for k, rec in self._stream(list(by_key))]

    # --- frames -----------------------------------------------------------------------------------------

    def iter_frames(
        self,
        cameras: Iterable[int] = (1,),
        lasers: Iterable[int] = (1,),
        timestamps: Iterable[int] | None = None,
        with_images: bool = True,
        with_lidar: bool = True,
    ) -> Iterator[Frame]:
        """Yield the recording's frames in timestamp order (the Waymo reader's interface).

        Args:
            cameras: CameraName ids whose images (and poses) each frame carries.
            lasers: LaserName ids; only TOP (1): the point cloud topics merged.
            timestamps: only these frames; other messages are not decoded.
            with_images: when false, each ``CameraImage`` has ``jpeg=b""`` and no image is read.
            with_lidar: when false, ``Frame.lidar`` is None and no cloud is read.

        Raises:
            InputError (when called, before the first frame): an unknown timestamp, an unmapped camera or laser,
            a frame without an image of a wanted camera, without a pose, or (with LiDAR) without a cloud; and while
            iterating: messages that do not decode, a cloud without x, y, z.
        """
        cams = tuple(dict.fromkeys(int(c) for c in cameras))
        lids = tuple(dict.fromkeys(int(s) for s in lasers)) if with_lidar else ()
        plan = self._plan(cams, lids, timestamps, with_images)
        return self._iterate(plan, cams, bool(lids), with_images)

    def _plan(self, cams: tuple[int, ...], lasers: tuple[int, ...], timestamps: Iterable[int] | None,
              with_images: bool) -> list[tuple[int, dict[int, _Entry], list[_Entry]]]:  # fmt: skip
        frames = self._frames()
        want = list(frames["timestamps"])
        if timestamps is not None:
            asked = sorted({int(t) for t in timestamps})
            unknown = [t for t in asked if t not in frames["ok"]]
            if unknown:
                raise self.error(f"no frame with timestamp {unknown[0]} (frames are the images on "
                                 f"{self.config.image_topics[0]})")  # fmt: skip
            want = asked
        tables = {cam: self._camera_table(cam) for cam in cams}
        for laser in lasers:
            self.lidar_calibration(laser)
        if lasers:
            for topic in self._cloud_topics:
                self._base_from_cloud_frame(topic)
        plan = []
        for t in want:
            if not frames["ok"][t]:
                raise self.error(f"frame {t} ({_t(frames['stamps_ns'][t])}): no ego pose from {self._track().source}")
            images = {}
            for cam in cams:
                row = tables[cam].get(t)
                if row is None or row[1] is None:
                    topic = self.config.image_topics[self.config.camera_ids.index(cam)]
                    why = "no image" if row is None else "no ego pose at its image"
                    raise self.error(f"frame {t} ({_t(frames['stamps_ns'][t])}): {why} on {topic} within "
                                     f"{self.config.max_camera_offset_s} s for camera {_cam(cam)}")  # fmt: skip
                images[cam] = row[0]
            cloud: list[_Entry] = []
            if lasers:
                main = self._main_topic()
                if frames["clouds"][main].get(t) is None:
                    raise self.error(f"frame {t} ({_t(frames['stamps_ns'][t])}): no point cloud on "
                                     f"{main} within {self.config.max_cloud_offset_s} s")  # fmt: skip
                # The main LiDAR's cloud, and each other topic's nearest one within the offset (if any).
                cloud = [frames["clouds"][topic][t] for topic in self._cloud_topics if t in frames["clouds"][topic]]
            plan.append((t, images if with_images else {}, cloud))
        return plan

    def _iterate(self, plan: list[tuple[int, dict[int, _Entry], list[_Entry]]], cams: tuple[int, ...],
                 with_lidar: bool, with_images: bool) -> Iterator[Frame]:  # fmt: skip
        frames = self._frames()
        tables = {cam: self._camera_table(cam) for cam in cams}
        cfg = self.config
        readout_of = {cam: (cfg.readout_s[cfg.camera_ids.index(cam)] if cfg.readout_s else 0.0) for cam in cams}
        needed: Counter[tuple[str, int, int]] = Counter()
        for _, images, cloud in plan:
            for e in (*images.values(), *cloud):
                needed[e.key] += 1
        stream = self._stream(list(needed))
        buffer: dict[tuple[str, int, int], Any] = {}
        queue = deque(plan)
        while queue:
            t, images, cloud = queue.popleft()
            keys = [e.key for e in images.values()] + [e.key for e in cloud]
            for key in keys:
                while key not in buffer:
                    try:
                        k, rec = next(stream)
                    except StopIteration:
                        raise self.error(f"frame {t}: message {key} not found again") from None
                    buffer[k] = rec
            world_from_vehicle = frames["poses"][t]
            cam_images = {}
            for cam in cams:
                entry, pose, vel, ang = tables[cam][t]
                data = buffer[entry.key].data if with_images else b""
                stamp_s = entry.stamp_ns / 1e9
                # Rolling shutter (pipeline file): the stamp is when the first row or column is read; no exposure
                # time is known, so shutter = 0 and readout_done = trigger + readout. Global: readout 0.
                readout = readout_of[cam]
                cam_images[cam] = CameraImage(
                    camera=cam, jpeg=data, world_from_vehicle=pose.copy(), pose_timestamp_s=stamp_s,
                    linear_velocity_mps=np.zeros(3) if vel is None else vel.copy(),
                    angular_velocity_radps=np.zeros(3) if ang is None else ang.copy(),
                    shutter_s=0.0, trigger_time_s=stamp_s, readout_done_time_s=stamp_s + readout,
                )  # fmt: skip
            lidar = None
            if with_lidar and cloud:
                lidar = self._lidar_points([(buffer[e.key], e) for e in cloud], world_from_vehicle)
            for key in keys:
                needed[key] -= 1
                if needed[key] == 0:
                    buffer.pop(key, None)
            yield Frame(segment=self.name, timestamp_us=t, world_from_vehicle=world_from_vehicle.copy(),
                        cameras=cam_images, lidar=lidar, stats=None)  # fmt: skip
        stream.close()

    # --- LiDAR ------------------------------------------------------------------------------------------

    def _valid_mask(self, cloud: CloudMsg) -> np.ndarray:
        f = cloud.fields
        xyz = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float64)
        return np.all(np.isfinite(xyz), axis=1) & np.any(xyz != 0.0, axis=1)

    def _cloud_points(self, cloud: CloudMsg, entry: _Entry) -> tuple[np.ndarray, np.ndarray]:
        """Valid points (N, 3) float64 in the cloud's frame and their times (N,) int64 ns."""
        missing = [c for c in "xyz" if c not in cloud.fields]
        if missing:
            raise self.error(f"topic {entry.topic} at {_t(entry.stamp_ns)}: the cloud has no field "
                             f"{', '.join(missing)} (fields: {', '.join(cloud.fields) or 'none'})")  # fmt: skip
        valid = self._valid_mask(cloud)
        f = cloud.fields
        pts = np.stack([f["x"][valid], f["y"][valid], f["z"][valid]], axis=1).astype(np.float64)
        pts = pts @ cloud.frame_from_cloud[:3, :3].T + cloud.frame_from_cloud[:3, 3]
        times = np.full(pts.shape[0], entry.stamp_ns, dtype=np.int64)
        name, unit = self.config.point_time_field, self.config.point_time_unit
        if name and name in f:
            raw = f[name][valid]
            if unit == "offset_ns":
                times = entry.stamp_ns + raw.astype(np.int64)
            elif unit == "offset_s":
                times = entry.stamp_ns + np.round(raw.astype(np.float64) * 1e9).astype(np.int64)
            elif unit == "absolute_ns":
                times = raw.astype(np.int64)
            else:
                times = np.round(raw.astype(np.float64) * 1e9).astype(np.int64)
        return pts, times

    def _lidar_points(self, clouds: list[tuple[CloudMsg, _Entry]], world_from_vehicle: np.ndarray) -> LidarPoints:
        """The clouds of one frame (the main LiDAR's first) in its ``vehicle`` frame, each point carried through
        ``world`` with the pose at its own time, merged; ``laser`` is 1 for the main topic, 2, 3 ... for the
        others in :attr:`_cloud_topics` order."""
        vehicle_from_world = invert_rigid(world_from_vehicle)
        parts, tags = [], []
        for cloud, entry in clouds:
            pts, times = self._cloud_points(cloud, entry)
            base_from_cloud = self._base_from_cloud_frame(entry.topic)
            uniq, inverse = np.unique(times, return_inverse=True)
            world_from_base, ok = self._track().at(uniq)
            rel = np.einsum("ij,njk,kl->nil", vehicle_from_world, np.nan_to_num(world_from_base), base_from_cloud)
            keep = ok[inverse]
            idx = inverse[keep]
            p = pts[keep]
            parts.append(np.einsum("nij,nj->ni", rel[idx, :3, :3], p) + rel[idx, :3, 3])
            tags.append(np.full(p.shape[0], min(self._cloud_topics.index(entry.topic) + 1, 127), np.int8))
        out = np.concatenate(parts) if parts else np.zeros((0, 3))
        n = out.shape[0]
        laser = np.concatenate(tags) if tags else np.zeros(0, np.int8)
        return LidarPoints(points_vehicle=out, laser=laser, return_index=np.ones(n, np.int8), labels=None)

    # --- the base frame's height above the road -----------------------------------------------------------

    def base_height(self) -> dict[str, Any]:
        """The base frame's height above the road and how it was found.

        Returns:
            ``base_height_m`` (the height used), ``base_height_method`` (``given``: the pipeline file's
            ``base_height_m``; ``lidar_ground``: estimated), and the estimate's figures when there is one:
            ``lidar_ground_height_m``, ``lidar_ground_spread_m`` (median absolute deviation over the clouds),
            ``lidar_ground_clouds``, ``lidar_ground_points``.

        Raises:
            InputError: no height given and too few ground points in the first clouds to estimate one.
        """
        return dict(self._cached("base_height", self._find_base_height))

    def _find_base_height(self) -> dict[str, Any]:
        cfg = self.config
        given = cfg.base_height_m
        estimate = self._estimate_ground()
        out: dict[str, Any] = {}
        if estimate is not None:
            out = {f"lidar_ground_{k}": v for k, v in estimate.items()}
        if given is not None:
            out.update(base_height_m=float(given), base_height_method="given")
            if estimate is not None and abs(estimate["height_m"] - given) > cfg.max_ground_offset_m:
                self.warn(f"the given base_height_m = {given:.3f} m of {cfg.base_frame} disagrees with the LiDAR "
                          f"ground, which lies {estimate['height_m']:.3f} m below it (by "
                          f"{abs(estimate['height_m'] - given):.3f} m, more than max_ground_offset_m = "
                          f"{cfg.max_ground_offset_m} m); the given value is used")  # fmt: skip
            return out
        if estimate is None:
            main = self._main_topic()
            raise self.error(f"topic {main}: cannot estimate the height of {cfg.base_frame} above the road: fewer "
                             f"than {_GROUND_MIN_POINTS} ground points under and ahead of the vehicle in the clouds "
                             f"of the first {cfg.ground_estimate_s} s; set base_height_m")  # fmt: skip
        out.update(base_height_m=float(estimate["height_m"]), base_height_method="lidar_ground")
        return out

    def _estimate_ground(self) -> dict[str, Any] | None:
        """The road's depth below the base frame's origin, from the main LiDAR's clouds of the first
        ``ground_estimate_s`` seconds (at most :data:`_GROUND_MAX_CLOUDS`, evenly spaced), or None.

        Per cloud, in the base frame (static extrinsic; no pose needed, so a car standing still is no different):
        the points in the box under and ahead of the car, the most populated height bin as a first guess, then a
        plane ``z = a + b x + c y`` fitted to the points near it, three times with a band shrinking to three
        median absolute deviations (outliers: cars, curbs, vegetation); the road lies ``-a`` below the origin
        (the plane's height under it, whatever the car's pitch and roll). The median over the clouds is the
        estimate.
        """
        self._load()
        main = self._main_topic()
        entries = self._clouds[main]
        first = entries[0].stamp_ns
        early = [e for e in entries if e.stamp_ns <= first + self.config.ground_estimate_s * 1e9]
        pick = np.unique(np.round(np.linspace(0, len(early) - 1, min(len(early), _GROUND_MAX_CLOUDS))).astype(int))
        base_from_cloud = self._base_from_cloud_frame(main)
        heights, points = [], 0
        x0, x1, half = _GROUND_BOX
        for entry, cloud in self._fetch([early[i] for i in pick]):
            pts, _ = self._cloud_points(cloud, entry)
            p = pts @ base_from_cloud[:3, :3].T + base_from_cloud[:3, 3]
            p = p[(p[:, 0] > x0) & (p[:, 0] < x1) & (np.abs(p[:, 1]) < half) & (np.abs(p[:, 2]) < 5.0)]
            if p.shape[0] < _GROUND_MIN_POINTS:
                continue
            hist, edges = np.histogram(p[:, 2], bins=np.arange(-5.0, 5.0 + _GROUND_BIN_M, _GROUND_BIN_M))
            centre = 0.5 * (edges[hist.argmax()] + edges[hist.argmax() + 1])
            band, coef, inliers = _GROUND_BAND_M, np.array([centre, 0.0, 0.0]), np.zeros(0)
            for _ in range(3):
                pred = coef[0] + coef[1] * p[:, 0] + coef[2] * p[:, 1]
                inliers = np.flatnonzero(np.abs(p[:, 2] - pred) < band)
                if inliers.size < _GROUND_MIN_POINTS:
                    break
                q = p[inliers]
                coef = np.linalg.lstsq(np.column_stack([np.ones(q.shape[0]), q[:, 0], q[:, 1]]), q[:, 2], rcond=None)[0]
                res = q[:, 2] - (coef[0] + coef[1] * q[:, 0] + coef[2] * q[:, 1])
                band = max(_GROUND_MIN_BAND_M, 3.0 * 1.4826 * float(np.median(np.abs(res))))
            if inliers.size >= _GROUND_MIN_POINTS:
                heights.append(-float(coef[0]))
                points += int(inliers.size)
        if not heights:
            return None
        h = np.array(heights)
        med = float(np.median(h))
        return {"height_m": round(med, 6), "spread_m": round(float(np.median(np.abs(h - med))), 6),
                "clouds": len(heights), "points": points}  # fmt: skip
