"""Typed configs of every stage, loaded from ``pipelines/*.toml`` (stdlib ``tomllib``) and the command line.

One stage = one frozen dataclass here + one ``run(config)`` in ``rp2build.stages``. A pipeline file has one
table per stage (``[extract]``, ``[fit_planes]``, ...) plus ``[sampling]``, the pair plan that ``extract`` and
``build_samples`` share. Unknown keys and wrong types are errors, never ignored.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rp2build.errors import ConfigError

#: The paper's settings; ``pipelines/mini.toml`` is the CI-sized one.
DEFAULT_PIPELINE = Path(__file__).resolve().parent.parent / "pipelines" / "rp2_waymo.toml"


def _f(default: Any, help: str, **kw: Any) -> Any:  # noqa: A002 - argparse's word
    if isinstance(default, list | dict):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata={"help": help, **kw})


def _req(help: str) -> Any:  # noqa: A002
    return field(metadata={"help": help})


@dataclass(frozen=True)
class SamplingConfig:
    """Which (target, source) pairs become samples. Shared by ``extract`` (what to keep) and ``build_samples``.

    Convention: the source of target frame index ``t`` is frame ``t - source_offset`` of the same camera
    (frames sorted by timestamp), so ``source_offset = 1`` is the paper's ``s = t - 1``.
    """

    source_offset: int = _f(1, "source frame = target frame index minus this (1: s = t - 1; negative: a later frame)")
    pairs_training: int = _f(16, "pairs per segment of the training split, evenly spaced; 0 keeps every pair")
    pairs_validation: int = _f(7, "pairs per segment of the validation split (and testing); 0 keeps every pair")
    min_baseline_m: float = _f(0.2, "skip pairs whose camera centres are closer than this (metres)")
    cameras: tuple[int, ...] = _f((1,), "Waymo CameraName ids (FRONT=1 ... SIDE_RIGHT=5); each its own samples")


@dataclass(frozen=True)
class McapConfig:
    """``[extract.mcap]`` (or ``[mcap]``): how the MCAP source maps a recording's topics and frames to ours.

    Used when ``extract``'s input is a ``.mcap`` file or a folder of them (``rp2build.sources.mcap``). Frames
    follow REP 103 / REP 105: ``base_frame`` x forward, y left, z up; ``world_frame`` (odom or map) z up; the
    frame of a camera message is its optical frame (``*_optical_frame``: x right, y down, z forward).
    """

    image_topics: tuple[str, ...] = _f(
        ("/camera/front/image_raw/compressed",),
        "compressed image topic of each camera, in the order of camera_ids "
        "(sensor_msgs/msg/CompressedImage or foxglove.CompressedImage)",
    )
    camera_info_topics: tuple[str, ...] = _f(
        ("/camera/front/camera_info",),
        "calibration topic of each camera, same order (sensor_msgs/msg/CameraInfo or foxglove.CameraCalibration)",
    )
    camera_ids: tuple[int, ...] = _f(
        (1,), "CameraName id given to each image topic (FRONT=1 ...); the first camera's images are the frames"
    )
    points_topics: tuple[str, ...] = _f(
        (), "point cloud topics (sensor_msgs/msg/PointCloud2 or foxglove.PointCloud), merged per frame as laser TOP; "
        "the first is the main LiDAR; empty: every point cloud topic whose frame has a transform (main: the densest)",
    )
    pose_topic: str = _f(
        "/odom",
        "ego pose topic (nav_msgs/msg/Odometry, foxglove.PoseInFrame or foxglove.Odometry); "
        "empty: world_frame <- base_frame from the transforms of tf_topics",
    )
    tf_topics: tuple[str, ...] = _f(
        ("/tf",), "time-varying transform topics (tf2_msgs/msg/TFMessage, foxglove.FrameTransform(s)); interpolated"
    )
    tf_static_topics: tuple[str, ...] = _f(
        ("/tf_static",), "static transform topics (sensor extrinsics), same message types; each edge constant"
    )
    world_frame: str = _f("odom", "fixed frame of the ego poses (REP 105: odom or map; z up)")
    base_frame: str = _f("base_link", "the vehicle frame (REP 103: x forward, y left, z up)")
    base_height_m: float | None = _f(
        None, "height of base_frame's origin above the road (0 for a frame on the ground such as base_footprint); "
        "unset: estimated from the LiDAR ground under and ahead of the vehicle (recorded in dataset.json)",
    )
    ground_estimate_s: float = _f(
        2.0, "the ground height is estimated from the main LiDAR's clouds of the first this many seconds"
    )
    camera_frames: Literal["optical", "body"] = _f(
        "optical", "frame of the camera messages: optical (REP 103 *_optical_frame, z forward) or body (x forward)"
    )
    point_time_field: str = _f(
        "t", "per-point time field of the clouds, for motion compensation (absent: every point at the cloud's stamp)"
    )
    point_time_unit: Literal["offset_ns", "offset_s", "absolute_ns", "absolute_s"] = _f(
        "offset_ns", "what point_time_field holds: offset from the cloud's stamp (Ouster ns, Velodyne s) or absolute"
    )
    max_cloud_offset_s: float = _f(
        0.1, "a frame takes the cloud stamped nearest its image, if at most this far (seconds); else it has no LiDAR"
    )
    max_camera_offset_s: float = _f(
        0.05, "another camera's image joins a frame when stamped at most this far from the first camera's (seconds)"
    )
    max_pose_gap_s: float = _f(0.5, "interpolate poses only between pose messages at most this far apart (seconds)")
    max_ground_offset_m: float = _f(
        0.03, "warn when a given base_height_m disagrees with the LiDAR ground by more than this (metres)"
    )
    readout_s: tuple[float, ...] = _f(
        (), "rolling-shutter readout duration of each camera, same order as camera_ids (seconds; empty or 0: a "
        "global shutter); the image stamp is then the time its first row or column is read",
    )
    readout_directions: tuple[str, ...] = _f(
        (), "readout direction of each camera with a readout: left_to_right, right_to_left, top_to_bottom or "
        "bottom_to_top (empty: left_to_right)",
    )
    use_log_time: bool = _f(False, "time messages by their MCAP log time instead of their header stamp")
    recording_split: Literal["training", "validation", "testing"] = _f(
        "training", "split of a single .mcap input and of recordings directly in the input folder "
        "(recordings in <input>/<split>/ take their folder's split)",
    )


@dataclass(frozen=True)
class ExecutionConfig:
    """Where and how the segments of a stage run (``rp2build.runner``); shared by every stage and by ``run``.

    How, never what: the output does not depend on these settings (``--workers 4`` writes the same bytes as
    ``--workers 1``), so they are left out of the saved configs (:func:`config_as_dict`). A pipeline file may
    hold them in an ``[execution]`` table.
    """

    workers: int = _f(1, "segments run at a time: 1 runs them in this process, N > 1 in a local process pool")
    executor: Literal["local", "dask"] = _f(
        "local", "local: this machine (--workers); dask: the tasks of a Dask distributed cluster (--scheduler)"
    )
    scheduler: str = _f("", "Dask scheduler address (tcp://host:8786); empty: a local Dask cluster of --workers")
    num_shards: int = _f(1, "split the sorted segment list into this many shards (Slurm arrays, Kubernetes jobs)")
    shard_index: int = _f(0, "run only shard I of --num-shards: segment i of the sorted list goes to shard i mod K")
    retries: int = _f(2, "rerun a segment whose worker process died (killed, out of memory) up to this often")
    max_tasks_per_child: int = _f(4, "recycle a pool worker process after this many segments (no leak accumulates)")
    threads: int = _f(0, "OpenCV and Arrow threads of each worker; 0: the machine's cores divided by --workers")
    shard_segments: tuple[str, ...] = _f(
        (), "run only these segments of a shard (set by `rp2build run` for the stages after extract)", cli=False
    )

    def __post_init__(self) -> None:
        if min(self.workers, self.num_shards, self.max_tasks_per_child) < 1 or min(self.retries, self.threads) < 0:
            raise ConfigError(
                f"[execution]: workers, num_shards and max_tasks_per_child must be >= 1, retries and threads >= 0, "
                f"got {self.workers}, {self.num_shards}, {self.max_tasks_per_child}, {self.retries} and {self.threads}"
            )
        if not 0 <= self.shard_index < self.num_shards:
            raise ConfigError(f"[execution]: shard_index must be in 0..{self.num_shards - 1}, got {self.shard_index}")
        if self.scheduler and self.executor != "dask":
            raise ConfigError("[execution]: --scheduler needs --executor dask")


@dataclass(frozen=True)
class ExtractConfig:
    """``rp2build extract``: per segment, what the later stages need, compact, one folder per segment."""

    input: str = _req(
        "Waymo v2 root (<root>/<split>/<component>/<segment>.parquet; a local path or a URI), or MCAP recordings: "
        "a .mcap file or a folder of them (<input>/<split>/*.mcap, <input>/*.mcap)"
    )
    out: str = _req("output folder of the build")
    splits: tuple[str, ...] = _f(("training", "validation"), "split folders to read (Waymo or MCAP)")
    segments: tuple[str, ...] = _f((), "only these segment names (default: all)")
    lasers: tuple[int, ...] = _f((1,), "Waymo LaserName ids to read (TOP=1; the others are optional)")
    ground_classes: tuple[int, ...] = _f(
        (17, 18, 19, 20, 21, 22), "LiDAR classes kept even outside every camera (curb, road, lane marker, ground)"
    )
    visibility_margin_px: float = _f(
        16.0, "keep LiDAR points projecting up to this far outside a planned camera's raw image (pixels)"
    )
    sampling: SamplingConfig = field(default_factory=SamplingConfig, metadata={"help": "the pair plan"})
    execution: ExecutionConfig = field(
        default_factory=ExecutionConfig, metadata={"help": "where the segments run", "runtime": True}
    )
    mcap: McapConfig = field(default_factory=McapConfig, metadata={"help": "MCAP input: topics and frames"})


@dataclass(frozen=True)
class FitPlanesConfig:
    """``rp2build fit-planes``: the road plane in ``world`` of every frame a sample leans on."""

    out: str = _req("output folder of the build")
    ahead_m: tuple[float, float] = _f((3.0, 40.0), "region of road points, metres ahead of the camera (min, max)")
    lateral_m: float = _f(10.0, "region of road points, metres either side of the camera")
    road_classes: tuple[int, ...] = _f((18, 19), "LiDAR semantic classes fitted in labelled frames (road, lane marker)")
    ransac_distance_m: float = _f(0.05, "RANSAC inlier distance (metres)")
    ransac_iterations: int = _f(1000, "RANSAC iterations")
    max_points: int = _f(40000, "at most this many candidate points go to RANSAC (seeded subsample)")
    prior_band_m: float = _f(0.25, "unlabelled frames: candidates are points this close to the prior plane")
    prior_refits: int = _f(1, "unlabelled frames: re-select the band around the new plane and refit this often")
    prior_ransac_distance_m: float = _f(
        0.03, "unlabelled frames: RANSAC inlier distance (tighter: a wide one tilts onto curbs and verges)"
    )
    min_inliers: int = _f(200, "a fit with fewer inliers fails")
    max_tilt_deg: float = _f(8.0, "a fit whose normal is further than this from the vehicle's up axis fails")
    max_height_error_m: float = _f(0.3, "a fit whose camera height differs more than this from the mounting fails")
    seed: int = _f(0, "seed of the RANSAC sampling and of the subsample")
    segments: tuple[str, ...] = _f((), "only these segment names (default: every extracted segment)")
    execution: ExecutionConfig = field(
        default_factory=ExecutionConfig, metadata={"help": "where the segments run", "runtime": True}
    )


@dataclass(frozen=True)
class SceneRulesConfig:
    """The scene of a segment, first rule that holds: night, highway, city, else suburb.

    Shared by ``build_samples`` (the ``scene`` column) and ``make_splits`` (the manifests).
    """

    night_time_of_day: tuple[str, ...] = _f(("Night",), "time_of_day values that make a segment 'night'")
    highway_min_speed_mps: float = _f(15.0, "'highway' when the segment's median speed is at least this")
    city_locations: tuple[str, ...] = _f(("location_sf",), "locations that make a segment 'city'")
    city_min_pedestrians: float = _f(5.0, "'city' when the stats show on average this many pedestrians a frame")


@dataclass(frozen=True)
class BuildSamplesConfig:
    """``rp2build build-samples``: the sample rows of ``SAMPLES.md``, sharded Parquet (and NPZ)."""

    out: str = _req("output folder of the build")
    crop: tuple[int, int, int, int] = _f((0, 256, 1920, 1024), "crop of the undistorted image: x0, y0, width, height")
    resize: tuple[int, int] = _f((960, 512), "size of the stored images after the crop: width, height")
    interpolation: Literal["lanczos", "linear", "area"] = _f("lanczos", "resampling filter of the resize")
    image_format: Literal["png", "jpeg"] = _f("png", "encoding of the stored images (png is lossless)")
    plane: Literal["lidar", "prior"] = _f("lidar", "lidar: fitted road plane; prior: camera mounting only, no LiDAR")
    npz: bool = _f(False, "also write one .npz per sample with dense float32 maps (NaN where no ground truth)")
    row_group_mb: int = _f(64, "target size of a Parquet row group (MB)")
    visibility_window_px: int = _f(
        3, "visibility test: smallest footprint (pixels, odd) a LiDAR point covers in the occlusion check"
    )
    visibility_margin: float = _f(0.05, "drop a point farther than (1 + margin) x the nearest depth covering it")
    visibility_footprint: float = _f(
        0.5, "visibility test: half-size of a point's footprint, as a fraction of its LiDAR neighbour spacing"
    )
    visibility_edge_footprint: float = _f(
        1.0, "visibility test: upward reach of the footprint of points standing on something (object tops)"
    )
    visibility_object_height_m: float = _f(0.3, "visibility test: points this high above the road are objects")
    visibility_max_half_px: int = _f(16, "visibility test: cap of a footprint's extent (pixels)")
    lidar_columns: int = _f(2650, "azimuth samples per LiDAR turn (TOP: 2650), for the footprint of a point")
    png_compression: int = _f(1, "PNG compression level of the stored images (0-9; 1 is fast, all are lossless)")
    jpeg_quality: int = _f(95, "JPEG quality of the stored images when image_format = jpeg")
    segments: tuple[str, ...] = _f((), "only these segment names (default: every extracted segment)")
    scenes: SceneRulesConfig = field(default_factory=SceneRulesConfig, metadata={"help": "scene rules"})
    execution: ExecutionConfig = field(
        default_factory=ExecutionConfig, metadata={"help": "where the segments run", "runtime": True}
    )


@dataclass(frozen=True)
class MakeSplitsConfig:
    """``rp2build make-splits``: train / val manifests, the scene of every segment, ``dataset.json``."""

    out: str = _req("output folder of the build")
    scenes: SceneRulesConfig = field(default_factory=SceneRulesConfig, metadata={"help": "scene rules"})


@dataclass(frozen=True)
class VerifyConfig:
    """``rp2build verify``: the output against the schema and the identities of ``GEOMETRY.md``."""

    out: str = _req("output folder of the build")
    homography_tol_px: float = _f(1e-6, "stored H against K, R, T and plane: max pixel error on road points")
    gamma_rel_tol: float = _f(1e-5, "depth and height back from gamma against the stored values (relative)")
    min_warp_gain: float = _f(1.2, "road_error_unwarped / road_error_warped must be at least this on average")
    warp_sample_tol: float = _f(0.02, "per sample: road_error_warped may exceed road_error_unwarped by this much")
    plane_tol: float = _f(1e-9, "n_t = R n_s and d_t = d_s + n_t . T: max error (unit vector entries, metres)")
    flow_tol_px: float = _f(1e-3, "residual flow: |p_t + u_res(gamma) - H p_s| max over ground-truth points (px)")
    image_tol: float = _f(0.01, "stored warped image against the source warped by the stored H: mean |diff| (0..1)")
    check_images: bool = _f(True, "decode the images: sizes, and the warped image against the stored H")
    max_failures: int = _f(20, "print at most this many failures (all are counted)")


def _toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {path}: not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from exc


def load_pipeline(path: str | Path | None = None) -> dict[str, Any]:
    """The tables of a pipeline TOML file (default ``pipelines/rp2_waymo.toml``) as plain dicts."""
    return _toml(path or DEFAULT_PIPELINE)


def _convert(name: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: expected a table, got {value!r}")
        return build_config(tp, value, where=name)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{name}: expected one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(name, args[0], value)
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
            value = [value]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{name}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported config type {tp!r}")


def build_config(cls: type, values: dict[str, Any], *, where: str | None = None) -> Any:
    """A config dataclass from a mapping, with type checks; unknown keys and missing required keys raise."""
    where = where or cls.__name__
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"[{where}]: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in values:
            kwargs[name] = _convert(f"[{where}].{name}", hints[name], values[name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"[{where}]: missing required key {name!r}")
    return cls(**kwargs)


def config_as_dict(config: Any) -> dict[str, Any]:
    """A config as JSON-ready plain data (tuples become lists), for ``dataset.json``.

    Fields marked ``runtime`` (the :class:`ExecutionConfig`: how the stage ran, not what it made) are left out,
    so that the saved configs, like the rest of the output, do not depend on the worker count or the shard.
    """

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if not f.metadata.get("runtime")}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(config)
