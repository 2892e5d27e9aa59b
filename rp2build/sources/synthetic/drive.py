"""One synthetic drive (segment): world, motion, sensors and its frames, independent of any file format.

A :class:`Drive` is a deterministic function of its :class:`.config.SegmentSpec`: ``drive.frame(i)`` renders
frame ``i`` on its own (frames can be produced in any order), ``drive.truth()`` gives the ground truth without
rendering anything. The Waymo writer (``waymo_writer``) and later writers consume :class:`SynthFrame`.

Timing convention (all from integer microseconds; ``tau`` = seconds since the first frame):
- frame ``i`` has ``timestamp_us = t0_us + i * 100_000``: the start of its TOP sweep;
- LiDAR column ``c`` is fired at ``timestamp + (c + 0.5) / 2650 * 100 ms`` with its own pose (``lidar_pose``);
- ``vehicle_pose`` is the pose at ``timestamp + 50 ms`` (mid-sweep; the forward column fires then);
- each camera is exposed (global shutter) at ``pose_timestamp = timestamp + offset``, the moment the sweep
  crosses its optical axis minus 5 ms (FRONT: +45 ms); its ``pose.transform`` is the pose at that time;
  ``camera_trigger_time = pose_timestamp - shutter / 2``, ``camera_readout_done_time = trigger + shutter``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rp2build.geometry.frames import invert_rigid
from rp2build.sources.synthetic.config import SegmentSpec
from rp2build.sources.synthetic.lidar import LidarSweep, sweep
from rp2build.sources.synthetic.raycast import Caster
from rp2build.sources.synthetic.render import CameraRenderer, NoiseBank, encode_jpeg, make_lighting
from rp2build.sources.synthetic.scene import World, build_world, make_layout
from rp2build.sources.synthetic.sensors import CameraRig, LidarRig, camera_rig, top_lidar
from rp2build.sources.synthetic.trajectory import (
    FRAME_PERIOD_US,
    VEHICLE_POSE_OFFSET_S,
    Mover,
    RoadPlane,
    Route,
    Suspension,
)

#: Frames with ``index % LABEL_EVERY == 0`` get a ``lidar_segmentation`` row (2 Hz, as in Waymo).
LABEL_EVERY = 5
#: Exposure time per time of day, seconds.
SHUTTER_S = {"Day": 0.004, "Dawn/Dusk": 0.012, "Night": 0.025}
#: Object counts of ``stats``: objects within this distance of the car.
COUNT_RANGE_M = 75.0
VEHICLE, PEDESTRIAN = 1, 2


@dataclass(frozen=True)
class CameraFrame:
    """One camera's image of a frame (the Waymo ``camera_image`` row, format-neutral).

    Attributes:
        camera: CameraName id.
        jpeg: JPEG bytes of the raw (distorted) image.
        world_from_vehicle: (4, 4) float64 pose at the exposure.
        pose_timestamp_s: exposure time, seconds since the epoch.
        linear_velocity_mps: (3,) float64 in ``world``; angular_velocity_radps: (3,) float64 in ``world``.
        shutter_s, trigger_time_s, readout_done_time_s: global-shutter parameters (seconds).
    """

    camera: int
    jpeg: bytes
    world_from_vehicle: np.ndarray
    pose_timestamp_s: float
    linear_velocity_mps: np.ndarray
    angular_velocity_radps: np.ndarray
    shutter_s: float
    trigger_time_s: float
    readout_done_time_s: float


@dataclass(frozen=True)
class SynthFrame:
    """One frame of a drive.

    Attributes:
        index: frame number in the segment.
        timestamp_us: start of the TOP sweep.
        world_from_vehicle: (4, 4) float64 ``vehicle_pose`` (mid-sweep).
        cameras: images by CameraName id.
        lidar: the TOP sweep.
        labelled: whether the frame carries ``lidar_segmentation``.
        counts_lidar, counts_camera: object type -> count for ``stats``.
    """

    index: int
    timestamp_us: int
    world_from_vehicle: np.ndarray
    cameras: dict[int, CameraFrame]
    lidar: LidarSweep
    labelled: bool
    counts_lidar: dict[int, int]
    counts_camera: dict[int, int]


class Drive:
    """A synthetic segment: build once, then produce frames and truth."""

    def __init__(self, spec: SegmentSpec):
        self.spec = spec
        rng = np.random.default_rng([spec.seed, 1])
        bearing = rng.uniform(0.0, 2.0 * np.pi)
        radius = rng.uniform(14_000.0, 16_000.0)
        self.world_from_local = np.eye(4)
        self.world_from_local[:3, 3] = (radius * np.cos(bearing), radius * np.sin(bearing), -rng.uniform(630, 670))
        self.t0_us = int(1_550_000_000_000_000 + rng.integers(0, 50_000_000_000_000))
        heading0 = np.deg2rad(45.0 + rng.uniform(-15.0, 15.0))
        curvature = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0 / 3000.0, 1.0 / 1200.0))
        g, c = spec.grade_percent / 100.0, spec.cross_slope_percent / 100.0
        plane = RoadPlane(g * np.cos(heading0) - c * np.sin(heading0), g * np.sin(heading0) + c * np.cos(heading0))
        self.route = Route(float(heading0), curvature, plane)
        self.layout = make_layout(spec.kind, rng)
        lane = int(rng.integers(self.layout.lanes_right))
        moving = spec.speed_mps > 0.0
        scale = min(1.0, spec.speed_mps / 5.0)
        susp = Suspension(
            pitch_amp_rad=float(np.deg2rad(rng.uniform(0.3, 0.5)) * scale), pitch_freq_hz=float(rng.uniform(1.1, 1.6)),
            pitch_phase_rad=float(rng.uniform(0, 2 * np.pi)),
            roll_amp_rad=float(np.deg2rad(rng.uniform(0.2, 0.35)) * scale),
            roll_freq_hz=float(rng.uniform(0.7, 1.1)), roll_phase_rad=float(rng.uniform(0, 2 * np.pi)),
        )  # fmt: skip
        self.ego = Mover(self.route, 0.0, spec.speed_mps, self.layout.lane_center_m(-1, lane), False,
                         susp if moving else None)  # fmt: skip
        duration_s = spec.frames * FRAME_PERIOD_US / 1e6 + 0.2
        s_range = (-90.0, spec.speed_mps * duration_s + 330.0)
        self.world: World = build_world(self.route, self.layout, s_range, self.ego, spec.moving_cars,
                                        spec.pedestrians, rng)  # fmt: skip
        self.caster = Caster(self.world.static, tuple(d.mesh for d in self.world.dynamic))
        self.rigs: dict[int, CameraRig] = {cam: camera_rig(cam, spec.width, spec.height) for cam in spec.cameras}
        self.lidar: LidarRig = top_lidar()
        self.lighting = make_lighting(spec.time_of_day, spec.weather, self.route.heading0_rad, rng)
        self._noise = NoiseBank(np.random.default_rng([spec.seed, 2]))
        self._renderers: dict[int, CameraRenderer] = {}

    # --- timing ----------------------------------------------------------------------------------------------

    def timestamp_us(self, i: int) -> int:
        return self.t0_us + i * FRAME_PERIOD_US

    def tau_s(self, timestamp_us: int) -> float:
        return (timestamp_us - self.t0_us) / 1e6

    def camera_time_us(self, i: int, camera: int) -> int:
        return self.timestamp_us(i) + int(round(self.rigs[camera].pose_offset_s * 1e6))

    def world_from_vehicle_at(self, tau_s: np.ndarray | float) -> np.ndarray:
        """(N, 4, 4) float64 ego pose at times ``tau_s``."""
        return np.einsum("ij,njk->nik", self.world_from_local, self.ego.local_from_body(tau_s))

    def objects_from_local_at(self, tau_s: float) -> np.ndarray:
        """(K, 4, 4) ``object_from_local`` of the moving cars at ``tau_s``."""
        if not self.world.dynamic:
            return np.zeros((0, 4, 4))
        return np.stack([invert_rigid(d.mover.local_from_body(tau_s)[0]) for d in self.world.dynamic])

    # --- frames ----------------------------------------------------------------------------------------------

    def frame(self, i: int) -> SynthFrame:
        """Render frame ``i`` (deterministic; independent of other frames)."""
        spec = self.spec
        ts = self.timestamp_us(i)
        tau = self.tau_s(ts)
        wfv = self.world_from_vehicle_at(tau + VEHICLE_POSE_OFFSET_S)[0]
        cams = {cam: self._camera_frame(i, cam) for cam in spec.cameras}
        rng = np.random.default_rng([spec.seed, 3, i])
        movers = tuple(d.mover for d in self.world.dynamic)
        scan = sweep(self.caster, self.lidar, self.ego, self.world_from_local, movers, tau, rng, spec.lidar_noise_m)
        counts_lidar, counts_camera = self._counts(tau + VEHICLE_POSE_OFFSET_S)
        return SynthFrame(i, ts, wfv, cams, scan, i % LABEL_EVERY == 0, counts_lidar, counts_camera)

    def _camera_frame(self, i: int, cam: int) -> CameraFrame:
        t_us = self.camera_time_us(i, cam)
        tau = self.tau_s(t_us)
        lfv = self.ego.local_from_body(tau)[0]
        image = self.render_camera(i, cam)
        shutter = SHUTTER_S[self.spec.time_of_day]
        pose_time = t_us / 1e6
        return CameraFrame(
            camera=cam,
            jpeg=encode_jpeg(image),
            world_from_vehicle=self.world_from_local @ lfv,
            pose_timestamp_s=pose_time,
            linear_velocity_mps=self.ego.linear_velocity(tau)[0],
            angular_velocity_radps=self.ego.angular_velocity(tau)[0],
            shutter_s=shutter,
            trigger_time_s=pose_time - shutter / 2.0,
            readout_done_time_s=pose_time + shutter / 2.0,
        )

    def render_camera(self, i: int, cam: int) -> np.ndarray:
        """The raw image of frame ``i``, camera ``cam`` as (H, W, 3) uint8 BGR (before JPEG; previews, tests)."""
        rig = self.rigs[cam]
        if cam not in self._renderers:
            self._renderers[cam] = CameraRenderer(rig, self.world, self.caster, self._noise, self.lighting)
        tau = self.tau_s(self.camera_time_us(i, cam))
        objects = self.objects_from_local_at(tau) if self.world.dynamic else None
        return self._renderers[cam].render(self.ego.local_from_body(tau)[0], objects,
                                           np.random.default_rng([self.spec.seed, 4, i, cam]))  # fmt: skip

    def _counts(self, tau: float) -> tuple[dict[int, int], dict[int, int]]:
        lfv = self.ego.local_from_body(tau)[0]
        cars = [self.world.parked_cars_local]
        for d in self.world.dynamic:
            cars.append(d.mover.local_from_body(tau)[0][None, :3, 3])
        pts = np.vstack(cars)
        rel = (pts - lfv[:3, 3]) @ lfv[:3, :3]
        near = np.linalg.norm(rel, axis=1) <= COUNT_RANGE_M
        front = near & (rel[:, 0] > 0) & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) < np.deg2rad(50))
        lidar = {VEHICLE: int(near.sum())}
        camera = {VEHICLE: int(front.sum())}
        if self.spec.pedestrians > 0:
            lidar[PEDESTRIAN] = camera[PEDESTRIAN] = int(self.spec.pedestrians)
        return ({k: v for k, v in lidar.items() if v > 0}, {k: v for k, v in camera.items() if v > 0})
