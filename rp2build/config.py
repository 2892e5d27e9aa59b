"""Typed configs of every stage, loaded from pipeline TOML files (stdlib ``tomllib``) and the command line.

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
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from rp2build.errors import ConfigError

#: The pipeline files shipped inside the package (``rp2build/pipelines/*.toml``, package data of the wheel; the
#: repository's top-level ``pipelines/`` holds byte-identical copies for users of a checkout).
PACKAGED_PIPELINES = Path(str(resources.files("rp2build").joinpath("pipelines")))
#: The paper's settings; ``mini.toml`` beside it is the CI-sized one.
DEFAULT_PIPELINE = PACKAGED_PIPELINES / "rp2_waymo.toml"


def _f(default: Any, help: str, **kw: Any) -> Any:  # noqa: A002 - argparse's word
    if isinstance(default, list | dict):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata={"help": help, **kw})


def _req(help: str) -> Any:  # noqa: A002
    return field(metadata={"help": help})


def _require(ok: bool, where: str, key: str, allowed: str, value: Any) -> None:
    """Raise ``ConfigError`` naming the key and the allowed range unless ``ok``."""
    if not ok:
        raise ConfigError(f"[{where}].{key}: must be {allowed}, got {value!r}")


def _positive(where: str, config: Any, *keys: str) -> None:
    for key in keys:
        value = getattr(config, key)
        _require(value > 0, where, key, "> 0", value)


def _non_negative(where: str, config: Any, *keys: str) -> None:
    for key in keys:
        value = getattr(config, key)
        _require(value >= 0, where, key, ">= 0", value)


@dataclass(frozen=True)
class SamplingConfig:
    """Which (target, source) pairs become samples. Shared by ``extract`` (what to keep) and ``build_samples``.

    Convention: the source of target frame index ``t`` is frame ``t - source_offset`` of the same camera
    (frames sorted by timestamp), so ``source_offset = 1`` is the paper's ``s = t - 1``.
    """

    source_offset: int = _f(1, "source frame = target frame index minus this (1: s = t - 1; negative: a later frame)")
    spacing: Literal["count", "stride"] = _f(
        "count", "count: pairs_* pairs per segment, evenly spaced; stride: one pair every stride_* usable pairs"
    )
    pairs_training: int = _f(16, "spacing = count: pairs per segment of the training split; 0 keeps every pair")
    pairs_validation: int = _f(7, "spacing = count: pairs per segment of validation (and testing); 0 keeps every pair")
    stride_training: float = _f(
        12.125, "spacing = stride: usable pairs per sample in the training split (may be fractional; <= 1 keeps all)"
    )
    stride_validation: float = _f(31.1, "spacing = stride: the same for validation (and testing)")
    min_baseline_m: float = _f(0.2, "skip pairs whose camera centres are closer than this (metres)")
    cameras: tuple[int, ...] = _f((1,), "Waymo CameraName ids (FRONT=1 ... SIDE_RIGHT=5); each its own samples")

    def __post_init__(self) -> None:
        w = "sampling"
        _require(self.source_offset != 0, w, "source_offset", "a non-zero integer", self.source_offset)
        _non_negative(w, self, "pairs_training", "pairs_validation", "min_baseline_m")
        _require(len(self.cameras) > 0 and all(1 <= c <= 5 for c in self.cameras), w, "cameras",
                 "one or more of 1..5 (FRONT .. SIDE_RIGHT)", self.cameras)  # fmt: skip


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

    def __post_init__(self) -> None:
        _non_negative("mcap", self, "max_cloud_offset_s", "max_camera_offset_s", "max_ground_offset_m")
        _positive("mcap", self, "max_pose_gap_s")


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
    projection_check_frames: int = _f(
        3, "lidar_camera_projection self-check: planned target frames per segment compared (0: no check)"
    )
    sampling: SamplingConfig = field(default_factory=SamplingConfig, metadata={"help": "the pair plan"})
    execution: ExecutionConfig = field(
        default_factory=ExecutionConfig, metadata={"help": "where the segments run", "runtime": True}
    )
    mcap: McapConfig = field(default_factory=McapConfig, metadata={"help": "MCAP input: topics and frames"})

    def __post_init__(self) -> None:
        _non_negative("extract", self, "visibility_margin_px")
        _require(len(self.lasers) > 0 and all(1 <= x <= 5 for x in self.lasers), "extract", "lasers",
                 "one or more of 1..5 (TOP .. REAR)", self.lasers)  # fmt: skip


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

    def __post_init__(self) -> None:
        w = "fit_planes"
        _require(0 <= self.ahead_m[0] < self.ahead_m[1], w, "ahead_m", "[min, max] with 0 <= min < max (metres)",
                 self.ahead_m)  # fmt: skip
        _positive(w, self, "lateral_m", "ransac_distance_m", "ransac_iterations", "prior_band_m",
                  "prior_ransac_distance_m", "max_height_error_m")  # fmt: skip
        _non_negative(w, self, "prior_refits")
        _require(self.max_points >= 3, w, "max_points", ">= 3", self.max_points)
        _require(self.min_inliers >= 3, w, "min_inliers", ">= 3", self.min_inliers)
        _require(0 < self.max_tilt_deg < 90, w, "max_tilt_deg", "in (0, 90) degrees", self.max_tilt_deg)


@dataclass(frozen=True)
class SceneRulesConfig:
    """The scene of a segment, first rule that holds: night, highway, city, else suburb.

    Shared by ``build_samples`` (the ``scene`` column) and ``make_splits`` (the manifests).
    """

    night_time_of_day: tuple[str, ...] = _f(("Night",), "time_of_day values that make a segment 'night'")
    highway_min_speed_mps: float = _f(15.0, "'highway' when the segment's median speed is at least this")
    city_locations: tuple[str, ...] = _f(("location_sf",), "locations that make a segment 'city'")
    city_min_pedestrians: float = _f(5.0, "'city' when the stats show on average this many pedestrians a frame")

    def __post_init__(self) -> None:
        _non_negative("scenes", self, "highway_min_speed_mps", "city_min_pedestrians")


@dataclass(frozen=True)
class BuildSamplesConfig:
    """``rp2build build-samples``: the sample rows of ``SAMPLES.md``, sharded Parquet (and NPZ)."""

    out: str = _req("output folder of the build")
    crop: tuple[int, int, int, int] = _f((0, 256, 1920, 1024), "crop of the undistorted image: x0, y0, width, height")
    resize: tuple[int, int] = _f((960, 512), "size of the stored images after the crop: width, height")
    interpolation: Literal["lanczos", "linear", "area"] = _f("lanczos", "resampling filter of the resize")
    antialias: Literal["sinc", "none"] = _f(
        "sinc", "prefilter of the raw image before the one remap when it is reduced (sinc: a Lanczos-3 windowed sinc "
        "at 0.9 x the output's Nyquist limit, no aliasing; none: the remap alone, which aliases); area takes none"
    )
    image_format: Literal["png", "jpeg"] = _f("png", "encoding of the stored images (png is lossless)")
    plane: Literal["lidar", "prior"] = _f("lidar", "lidar: fitted road plane; prior: camera mounting only, no LiDAR")
    shutter: Literal["auto", "global"] = _f(
        "auto", "auto: the shutter model each image declares (rolling shutter); global: assume a global shutter"
    )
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
    moving_speed_mps: float = _f(0.5, "a labelled box moves when its track speed (world) exceeds this (m/s)")
    box_margin_m: float = _f(0.2, "ground-truth points within this of a box (length, width, top) belong to it")
    box_ground_clearance_m: float = _f(0.1, "points this close above a box bottom (the road) are not in it")
    segments: tuple[str, ...] = _f((), "only these segment names (default: every extracted segment)")
    scenes: SceneRulesConfig = field(default_factory=SceneRulesConfig, metadata={"help": "scene rules"})
    execution: ExecutionConfig = field(
        default_factory=ExecutionConfig, metadata={"help": "where the segments run", "runtime": True}
    )

    def __post_init__(self) -> None:
        """Ranges that do not depend on the images (the crop against each camera's size: ``check_crop``)."""
        w = "build_samples"
        x0, y0, cw, ch = self.crop
        _require(x0 >= 0 and y0 >= 0 and cw > 0 and ch > 0, w, "crop",
                 "[x0, y0, width, height] with x0, y0 >= 0 and width, height > 0 (pixels)", self.crop)  # fmt: skip
        _require(min(self.resize) > 0, w, "resize", "[width, height] > 0 (pixels)", self.resize)
        _require(self.visibility_window_px >= 1 and self.visibility_window_px % 2 == 1, w, "visibility_window_px",
                 "an odd integer >= 1", self.visibility_window_px)  # fmt: skip
        _positive(w, self, "row_group_mb", "visibility_footprint", "visibility_edge_footprint",
                  "visibility_object_height_m", "lidar_columns")  # fmt: skip
        _non_negative(w, self, "visibility_margin", "visibility_max_half_px")
        _require(0 <= self.png_compression <= 9, w, "png_compression", "in 0..9", self.png_compression)
        _require(1 <= self.jpeg_quality <= 100, w, "jpeg_quality", "in 1..100", self.jpeg_quality)

    def check_crop(self, width_px: int, height_px: int, where: str) -> None:
        """The crop must lie inside the (undistorted) image of ``width_px`` x ``height_px`` pixels."""
        x0, y0, cw, ch = self.crop
        if x0 + cw > width_px or y0 + ch > height_px:
            raise ConfigError(
                f"[build_samples].crop: must lie inside the {width_px}x{height_px} image of {where} "
                f"(x0 + width <= {width_px}, y0 + height <= {height_px}), got {list(self.crop)}"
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
    capture_time_tol_s: float = _f(
        5e-7, "rolling shutter: |time of the raw pixel of a ground-truth point - its stored capture time| (s)"
    )
    rolling_image_tol: float = _f(
        0.025, "rolling shutter: warped image against the stored source sampled at the exact road map, mean |diff| "
        "(the builder samples the raw source: ~0.01 from resampling alone on sharp synthetic textures)"
    )
    capture_points: int = _f(512, "rolling shutter: ground-truth points per sample checked (identity 6, gamma)")
    projection_max_median_px: float = _f(
        1.0, "lidar_camera_projection self-check: largest median offset (px) of a segment's camera"
    )
    check_data: bool = _f(True, "check the stored geometry against the images (photometric optimum, off-road, plane)")
    data_samples: int = _f(8, "data checks: at most this many samples per segment, evenly spaced (0: all)")
    photometric_tol: float = _f(
        0.005, "data checks: a perturbed geometry may not lower the segment's road error by more than this fraction"
    )
    min_parallax_px: float = _f(1.5, "data checks: off-road points need at least this residual flow (pixels)")
    offroad_max_ratio: float = _f(1.0, "data checks: off-road |I_t - I_s^w| at p_t + u_res over at p_t: below this")
    road_height_p95_m: float = _f(0.05, "data checks: labelled road points' |height| p95 at most this (metres)")
    lidar_shift_tol_m: float = _f(
        0.12, "data checks: LiDAR depth edges must align best with image edges within this camera shift (metres)"
    )
    max_failures: int = _f(20, "print at most this many failures (all are counted)")
    moving_mask_dilate_px: int = _f(2, "moving objects: grow moving_mask_target by this before testing the points")
    moving_outside_tol: float = _f(0.05, "moving objects: largest fraction of moving points outside the grown mask")

    def __post_init__(self) -> None:
        _positive("verify", self, "homography_tol_px", "gamma_rel_tol", "plane_tol", "flow_tol_px", "image_tol")
        _non_negative("verify", self, "min_warp_gain", "warp_sample_tol", "max_failures")


def _toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {path}: not found") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"config file {path}: is a folder, not a TOML file") from exc
    except PermissionError as exc:
        raise ConfigError(f"config file {path}: permission denied") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path}: not UTF-8 text (byte {exc.start}), not a TOML file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from exc


def pipeline_path(ref: str | Path | None = None) -> Path:
    """The pipeline file ``ref`` names: an existing file, else a packaged pipeline by name (``mini``,
    ``rp2_waymo.toml``); ``None`` is the paper's :data:`DEFAULT_PIPELINE`.

    Raises:
        ConfigError: neither a file nor a packaged pipeline.
    """
    if ref is None or ref == "":
        return DEFAULT_PIPELINE
    path = Path(ref)
    if path.is_file() or path.parent != Path("."):
        return path
    packaged = PACKAGED_PIPELINES / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    if packaged.is_file():
        return packaged
    names = sorted(p.stem for p in PACKAGED_PIPELINES.glob("*.toml"))
    raise ConfigError(f"config file {ref}: not found (nor a packaged pipeline: {names})")


def load_pipeline(path: str | Path | None = None) -> dict[str, Any]:
    """The tables of a pipeline TOML file (default: the packaged ``rp2_waymo.toml``) as plain dicts.

    ``path`` may also name a packaged pipeline (``mini``), see :func:`pipeline_path`.
    """
    return _toml(pipeline_path(path))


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
