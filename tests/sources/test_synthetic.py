"""Tests of ``rp2build synth``: exact Waymo v2 layout, determinism, truth consistency and reader round trips."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rp2build.errors import ConfigError
from rp2build.geometry.frames import invert_rigid
from rp2build.sources import range_image as ri
from rp2build.sources import waymo_schema as ws
from rp2build.sources.synthetic import SynthConfig, load_truth, raycast, raycast_depth, resolve_segments, run
from rp2build.sources.synthetic.drive import Drive
from rp2build.sources.synthetic.sensors import camera_rig
from rp2build.sources.waymo_v2 import WaymoV2Dataset

SMALL = dict(width=192, height=128, progress=False)
COMPONENTS = (*ws.REQUIRED_COMPONENTS, *ws.OPTIONAL_COMPONENTS)


def digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def frames_of(root: Path, split: str, segment: str, cameras=(1,)):
    with WaymoV2Dataset(str(root)).open_segment(split, segment) as seg:
        return list(seg.iter_frames(cameras=cameras))


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """6 frames (labelled: 0 and 5), FRONT + FRONT_LEFT, 10 m/s, graded road, moving cars."""
    root = tmp_path_factory.mktemp("plain")
    cfg = SynthConfig(out=str(root), frames=6, cameras=(1, 2), speed_mps=10.0, grade_percent=4.0,
                      cross_slope_percent=-1.5, pedestrians=6, seed=7, **SMALL)  # fmt: skip
    (seg,) = run(cfg)
    return root, seg, cfg


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    """One labelled frame at 25 m/s on a 6 % grade, no other cars."""
    root = tmp_path_factory.mktemp("fast")
    cfg = SynthConfig(out=str(root), frames=1, speed_mps=25.0, grade_percent=6.0, moving_cars=0, seed=11, **SMALL)
    (seg,) = run(cfg)
    return root, seg


# --- layout and schemas ----------------------------------------------------------------------------------------


def test_files_exist_with_exactly_the_declared_schemas(plain):
    root, seg, cfg = plain
    assert re.fullmatch(r"\d{19,20}_\d{4}_000_\d{4}_000", seg.segment)
    for component in COMPONENTS:
        path = root / "training" / component / f"{seg.segment}.parquet"
        schema = pq.read_schema(path)
        assert schema.equals(ws.SCHEMAS[component]), (component, schema)
        assert str(schema) == str(ws.SCHEMAS[component])  # field names of lists too ("item")
    rows = {c: pq.ParquetFile(root / "training" / c / f"{seg.segment}.parquet").metadata.num_rows for c in COMPONENTS}
    assert rows.pop("lidar_box") > 0  # issue 13: boxes of the cars and pedestrians in range
    assert rows == {"camera_image": 12, "camera_calibration": 2, "lidar": 6, "lidar_calibration": 1,
                    "lidar_pose": 6, "vehicle_pose": 6, "lidar_segmentation": 2, "stats": 6}  # fmt: skip
    assert (root / "training" / "truth" / f"{seg.segment}.npz").is_file()
    assert (root / "training" / "truth" / f"{seg.segment}.json").is_file()
    lid = pq.read_table(root / "training" / "lidar" / f"{seg.segment}.parquet").slice(0, 1).to_pylist()[0]
    assert lid[ws.L_RETURN_SHAPE[1]] == [64, 2650, 4] and len(lid[ws.L_RETURN_VALUES[1]]) == 64 * 2650 * 4
    assert lid[ws.L_RETURN_SHAPE[2]] == [64, 2650, 4]


def test_calibration_is_the_real_front_camera_scaled():
    rig = camera_rig(1, 960, 640)
    assert rig.f_u_px == pytest.approx(2044.5 / 2) and rig.f_v_px == pytest.approx(2044.5 / 2)
    assert (rig.c_u_px, rig.c_v_px) == pytest.approx((949.6 / 2, 633.2 / 2))
    assert rig.intrinsics.cx == pytest.approx(949.6 / 2 - 0.5)
    assert rig.distortion.tolist() == [0.0404, -0.330, 0.00104, -0.00157, 0.0]
    assert rig.vehicle_from_cam[:3, 3].tolist() == [1.54, -0.02, 2.115]
    assert camera_rig(4, 960, 640).height_px == 443  # SIDE cameras keep 1920 x 886


def test_same_seed_gives_byte_identical_files(plain, tmp_path):
    root, seg, cfg = plain
    (again,) = run(SynthConfig(**{**cfg.__dict__, "out": str(tmp_path)}))
    assert again.segment == seg.segment
    assert digest(tmp_path) == digest(root)
    other = resolve_segments(SynthConfig(seed=cfg.seed + 1))[0]
    assert other.name != seg.segment


def test_rerun_keeps_a_complete_segment(plain):
    root, seg, cfg = plain
    path = Path(seg.paths["lidar"])
    mtime = path.stat().st_mtime_ns
    (again,) = run(cfg)
    assert again.skipped and path.stat().st_mtime_ns == mtime


# --- truth ---------------------------------------------------------------------------------------------------------


def test_truth_camera_poses_differ_from_vehicle_pose_by_the_motion_in_between(plain):
    root, seg, cfg = plain
    truth = load_truth(root, "training", seg.segment)
    t_vp = truth.arrays["vehicle_pose_timestamp_s"]
    assert np.allclose(t_vp - truth.timestamps_us / 1e6, 0.05)
    for cam in (1, 2):
        dt = truth.camera_pose_timestamp_s(cam) - t_vp
        assert np.all(dt < -1e-3)  # FRONT: +45 ms, FRONT_LEFT: +32.5 ms after the sweep start, vehicle_pose +50 ms
        moved = truth.camera_world_from_vehicle(cam)[:, :3, 3] - truth.world_from_vehicle[:, :3, 3]
        gap = np.linalg.norm(moved, axis=1)
        assert np.allclose(gap, cfg.speed_mps * np.abs(dt), rtol=0.01, atol=2e-4)
    assert truth.camera_pose_timestamp_s(1)[0] - truth.timestamps_us[0] / 1e6 == pytest.approx(0.045, abs=1e-4)
    # world coordinates like the real ones: far from the origin, below z = 0
    xyz = truth.world_from_vehicle[0, :3, 3]
    assert 13_000 < np.hypot(xyz[0], xyz[1]) < 17_000 and -700 < xyz[2] < -600
    # the car stands on the road plane
    assert np.all(np.abs(truth.plane(0).height_of(truth.world_from_vehicle[:, :3, 3])) < 1e-6)
    assert np.allclose(truth.arrays["plane_normal"] @ [0, 0, 1], 1 / np.sqrt(1 + 0.04**2 + 0.015**2))


def test_raycast_depth_lies_on_the_truth_plane_and_agrees_with_the_lidar(plain):
    root, seg, cfg = plain
    truth = load_truth(root, "training", seg.segment)
    K = np.array([[400.0, 0, 319.5], [0, 400.0, 199.5], [0, 0, 1]])
    optical_from_world = invert_rigid(truth.world_from_optical(0, 1))
    depth, labels = raycast(truth, optical_from_world, K, 640, 400)
    assert np.array_equal(np.isnan(depth), labels == 0) and np.isnan(depth[:50]).mean() > 0.2  # sky
    road = np.isin(labels, (18, 19)) & ~np.isnan(depth)
    v, u = np.nonzero(road)
    rays = np.column_stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.size)])
    pts_opt = rays * depth[road][:, None]
    world = invert_rigid(optical_from_world)
    heights = truth.plane(0).height_of(pts_opt @ world[:3, :3].T + world[:3, 3])
    assert road.mean() > 0.2 and np.abs(heights).max() < 2e-3
    assert np.array_equal(raycast_depth(truth, optical_from_world, K, 640, 400), depth, equal_nan=True)
    # LiDAR points of static surfaces land where the truth mesh is (z-depth, within noise and pixel size)
    frame = frames_of(root, "training", seg.segment)[0]
    pts = frame.lidar.points_vehicle[frame.lidar.labels != 1]  # cars may move
    cam = optical_from_world @ frame.world_from_vehicle
    X = pts @ cam[:3, :3].T + cam[:3, 3]
    X = X[X[:, 2] > 2.0]
    px = np.rint(X[:, :2] / X[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 400)
    d_ray = depth[px[inside, 1], px[inside, 0]]
    rel = np.abs(d_ray - X[inside, 2]) / X[inside, 2]
    assert inside.sum() > 1000 and np.nanmedian(rel) < 0.01


def test_raycast_places_the_moving_cars_at_the_given_time(plain):
    root, seg, cfg = plain
    truth = load_truth(root, "training", seg.segment)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 99.5], [0, 0, 1]])
    optical_from_world = invert_rigid(truth.world_from_optical(2, 1))
    t_cam = float(truth.camera_pose_timestamp_s(1)[2])
    _, static = raycast(truth, optical_from_world, K, 320, 200)
    _, moving = raycast(truth, optical_from_world, K, 320, 200, time_s=t_cam)
    lead = truth.arrays["dynamic_instances"][truth.arrays["dynamic_object"] == 0][0]
    assert lead > 0 and (moving == 1).sum() > (static == 1).sum() + 50  # the leading car (class 1) appears
    local_car = truth.local_from_objects(t_cam)[0]
    ego = invert_rigid(truth.world_from_local) @ truth.camera_world_from_vehicle(1)[2]
    ahead = (invert_rigid(ego) @ local_car)[:3, 3]
    assert 10.0 < ahead[0] < 35.0 and abs(ahead[1]) < 0.5  # in the ego lane, ahead


# --- round trips through the reader -----------------------------------------------------------------------------


def test_round_trip_gives_back_poses_and_lidar_on_the_true_surfaces(plain):
    root, seg, cfg = plain
    truth = load_truth(root, "training", seg.segment)
    frames = frames_of(root, "training", seg.segment, cameras=(1, 2))
    assert [f.timestamp_us for f in frames] == truth.timestamps_us.tolist()
    assert [f.lidar.labels is not None for f in frames] == [True, False, False, False, False, True]
    plane = truth.plane(0)
    for i, f in enumerate(frames):
        assert np.array_equal(f.world_from_vehicle, truth.world_from_vehicle[i])
        for cam in (1, 2):
            assert np.array_equal(f.cameras[cam].world_from_vehicle, truth.camera_world_from_vehicle(cam)[i])
            assert f.cameras[cam].pose_timestamp_s == truth.camera_pose_timestamp_s(cam)[i]
            c = f.cameras[cam]
            assert c.readout_done_time_s - c.trigger_time_s == pytest.approx(c.shutter_s, abs=1e-6)  # global
            assert np.linalg.norm(c.linear_velocity_mps) == pytest.approx(cfg.speed_mps * np.sqrt(1 + 0.04**2),
                                                                          rel=0.02)  # fmt: skip
        assert f.stats.location == "location_sf" and f.stats.lidar_object_counts.get(2) == 6
        if f.lidar.labels is None:
            continue
        world = f.lidar.points_vehicle @ f.world_from_vehicle[:3, :3].T + f.world_from_vehicle[:3, 3]
        road = np.isin(f.lidar.labels, (18, 19))
        h = plane.height_of(world[road])
        assert road.sum() > 10_000 and (f.lidar.labels == 19).sum() > 200
        assert np.abs(h).max() < 0.05 and np.std(h) < 0.02  # sigma = 1.5 cm along the ray
        for cls in (17, 22):  # curbs and sidewalks stand 10-20 cm higher
            assert 0.04 < np.median(plane.height_of(world[f.lidar.labels == cls])) < 0.21
        assert set(np.unique(f.lidar.labels)) >= {1, 10, 14, 15, 16, 17, 18, 19, 22}


def test_without_the_per_pixel_pose_road_points_miss_the_plane_by_decimetres(fast):
    root, seg = fast
    truth = load_truth(root, "training", seg.segment)
    lidar = pq.read_table(root / "training" / "lidar" / f"{seg.segment}.parquet").to_pylist()[0]
    labels = pq.read_table(root / "training" / "lidar_segmentation" / f"{seg.segment}.parquet").to_pylist()[0]
    image = np.asarray(lidar[ws.L_RETURN_VALUES[1]], np.float32).reshape(64, 2650, 4)
    classes = np.asarray(labels[ws.LS_RETURN_VALUES[1]]).reshape(64, 2650, 2)[..., 1]
    ext = truth.arrays["vehicle_from_lidar"]
    pts, flat = ri.range_image_to_points(image[..., 0], ext, ri.beam_inclinations(64, -0.306, 0.044))
    road = np.isin(classes.reshape(-1)[flat], (18, 19))
    wfv = truth.world_from_vehicle[0]
    uncorrected = truth.plane(0).height_of(pts[road] @ wfv[:3, :3].T + wfv[:3, 3])
    frame = frames_of(root, "training", seg.segment)[0]
    corrected = truth.plane(0).height_of(frame.lidar.points_vehicle @ wfv[:3, :3].T + wfv[:3, 3])[road]
    assert np.abs(corrected).max() < 0.05
    assert np.abs(uncorrected).max() > 0.10
    assert np.percentile(np.abs(uncorrected), 90) > 3 * np.percentile(np.abs(corrected), 90)
    # and the points themselves are smeared by about the distance driven in half a sweep
    pose = np.asarray(pq.read_table(root / "training" / "lidar_pose" / f"{seg.segment}.parquet").to_pylist()[0][
        ws.LP_VALUES], np.float64).reshape(64, 2650, 6)  # fmt: skip
    drift = np.linalg.norm(pose[0, [0, -1], 3:] - wfv[:3, 3], axis=1)
    assert drift == pytest.approx([1.25, 1.25], abs=0.02)


def test_wild_encoding_reads_to_the_same_frames(plain, tmp_path):
    root, seg, cfg = plain
    run(SynthConfig(**{**cfg.__dict__, "out": str(tmp_path), "wild": True}))
    cam_file = pq.ParquetFile(tmp_path / "training" / "camera_image" / f"{seg.segment}.parquet")
    schema = cam_file.schema_arrow
    assert str(schema.field(ws.KEY_CAMERA).type) == "string" and "index" in schema.names
    assert str(schema.field(ws.CI_POSE).type) == "list<item: float>"
    assert cam_file.metadata.num_row_groups >= 3
    assert cam_file.metadata.row_group(0).column(0).compression == "BROTLI"
    ts = pq.read_table(tmp_path / "training" / "vehicle_pose" / f"{seg.segment}.parquet")[ws.KEY_TIMESTAMP]
    assert ts.to_pylist() != sorted(ts.to_pylist())
    a = frames_of(root, "training", seg.segment, cameras=(1, 2))
    b = frames_of(tmp_path, "training", seg.segment, cameras=(1, 2))
    assert [f.timestamp_us for f in a] == [f.timestamp_us for f in b]
    for fa, fb in zip(a, b, strict=True):
        assert np.allclose(fa.world_from_vehicle, fb.world_from_vehicle, atol=2e-3, rtol=0)  # float32 at 15 km
        for cam in (1, 2):
            assert fa.cameras[cam].jpeg == fb.cameras[cam].jpeg
            assert np.allclose(fa.cameras[cam].world_from_vehicle, fb.cameras[cam].world_from_vehicle, atol=2e-3,
                               rtol=0)  # fmt: skip
        assert fa.stats == fb.stats or (fa.stats.time_of_day, fa.stats.location) == (
            fb.stats.time_of_day,
            fb.stats.location,
        )
        assert fa.lidar.points_vehicle.shape == fb.lidar.points_vehicle.shape
        assert np.abs(fa.lidar.points_vehicle - fb.lidar.points_vehicle).max() < 5e-3
        assert (fa.lidar.labels is None) == (fb.lidar.labels is None)
        if fa.lidar.labels is not None:
            assert np.array_equal(fa.lidar.labels, fb.lidar.labels)


def test_a_car_standing_still_has_identical_poses(tmp_path):
    (seg,) = run(SynthConfig(out=str(tmp_path), frames=3, speed_mps=0.0, location="location_phx", seed=5, **SMALL))
    truth = load_truth(tmp_path, "training", seg.segment)
    assert seg.scene == "suburb"
    frames = frames_of(tmp_path, "training", seg.segment)
    for f in frames:
        assert np.array_equal(f.world_from_vehicle, frames[0].world_from_vehicle)
        assert np.array_equal(f.cameras[1].world_from_vehicle, frames[0].world_from_vehicle)
        assert np.all(f.cameras[1].linear_velocity_mps == 0.0)
    pose = np.asarray(pq.read_table(tmp_path / "training" / "lidar_pose" / f"{seg.segment}.parquet")[
        ws.LP_VALUES].to_pylist(), np.float32).reshape(3, -1, 6)  # fmt: skip
    assert np.all(pose == pose[0, 0])
    assert np.ptp(truth.world_from_vehicle, axis=0).max() == 0.0


def test_night_images_are_darker_and_noisier_than_day():
    day, night = (Drive(resolve_segments(SynthConfig(time_of_day=t, seed=2, **SMALL))[0]) for t in ("Day", "Night"))
    a, b = day.render_camera(0, 1).astype(float), night.render_camera(0, 1).astype(float)
    assert b.mean() < 0.6 * a.mean()
    lower = slice(day.rigs[1].height_px * 3 // 4, None)  # the road in front: headlights
    assert b[lower].mean() > b[: day.rigs[1].height_px // 4].mean()


def test_rendered_frame_looks_like_a_road_scene():
    drive = Drive(resolve_segments(SynthConfig(seed=3, **SMALL))[0])
    img = drive.render_camera(0, 1)
    h = img.shape[0]
    sky, road = img[: h // 6].astype(float), img[-h // 5 :].astype(float)
    assert sky[..., 0].mean() > sky[..., 2].mean()  # BGR: the sky is blue
    assert road.std() > 5 and abs(road[..., 0].mean() - road[..., 2].mean()) < 25  # textured grey road


# --- config --------------------------------------------------------------------------------------------------------


def test_mini_preset_reaches_every_scene_and_has_a_car_standing_still():
    specs = resolve_segments(SynthConfig(preset="mini"))
    assert len(specs) >= 4 and {s.split for s in specs} == {"training", "validation"}
    assert {s.scene for s in specs} == {"night", "highway", "city", "suburb"}
    assert any(s.speed_mps == 0.0 for s in specs)
    assert len({s.name for s in specs}) == len(specs)
    assert all((s.width, s.height) == (960, 640) for s in specs)


@pytest.mark.parametrize(
    "bad", [dict(frames=0), dict(split="train"), dict(speed_mps=-1.0), dict(width=4), dict(cameras=(9,)),
            dict(time_of_day="Noon"), dict(grade_percent=40.0)],
)  # fmt: skip
def test_bad_options_raise_config_error(bad):
    with pytest.raises(ConfigError):
        resolve_segments(SynthConfig(**bad))
