import numpy as np
import pytest

from rp2build.errors import ShapeError
from rp2build.geometry import frames
from rp2build.geometry.plane import (
    CameraPlane,
    Plane,
    fit_plane_least_squares,
    plane_in_camera,
    plane_in_world,
    plane_tilt_rad,
    transfer_plane,
)
from tests.geometry.random_geometry import random_transform, random_unit_near


@pytest.fixture
def rng():
    return np.random.default_rng(99)


def random_world_plane(rng):
    return Plane(normal=random_unit_near(rng, np.array([0.0, 0.0, 1.0]), 0.2), offset_m=rng.normal(scale=20.0))


def camera_above(rng, plane, height_m):
    """optical_from_world of a camera ``height_m`` above ``plane``, looking roughly horizontally."""
    centre = rng.normal(scale=50.0, size=3)
    centre += (height_m - plane.height_of(centre[None])[0]) * plane.normal
    yaw = rng.uniform(-np.pi, np.pi)
    world_from_cam = frames.make_transform(
        frames.rotation_from_rpy(rng.normal(scale=0.05), rng.normal(scale=0.05), yaw), centre
    )
    return frames.invert_rigid(frames.compose(world_from_cam, frames.CAM_FROM_OPTICAL))


def test_known_camera_plane():
    # Camera 1.5 m above flat ground, looking along world +x: the road normal points along optical +y.
    world_from_optical = frames.compose(frames.make_transform(np.eye(3), [3.0, 4.0, 1.5]), frames.CAM_FROM_OPTICAL)
    cam = plane_in_camera(Plane(normal=[0, 0, 1], offset_m=0.0), frames.invert_rigid(world_from_optical))
    np.testing.assert_allclose(cam.normal, [0.0, 1.0, 0.0], atol=1e-15)
    assert cam.height_m == pytest.approx(1.5)
    assert cam.height_of([[0.0, 1.5, 10.0]])[0] == pytest.approx(0.0)  # on the road
    assert cam.height_of([[0.0, 0.5, 10.0]])[0] == pytest.approx(1.0)  # 1 m above it


def test_heights_agree_between_world_and_camera(rng):
    for _ in range(10):
        plane = random_world_plane(rng)
        optical_from_world = camera_above(rng, plane, rng.uniform(1.0, 3.0))
        cam = plane_in_camera(plane, optical_from_world)
        pts_w = rng.normal(scale=30.0, size=(50, 3))
        pts_c = frames.transform_points(optical_from_world, pts_w)
        np.testing.assert_allclose(cam.height_of(pts_c), plane.height_of(pts_w), atol=1e-9)
        assert cam.height_m > 0 and cam.normal[1] > 0.8  # camera above the road, normal roughly +y


def test_world_camera_world_round_trip(rng):
    for _ in range(10):
        plane = random_world_plane(rng)
        optical_from_world = random_transform(rng, scale_m=100.0)
        back = plane_in_world(plane_in_camera(plane, optical_from_world), frames.invert_rigid(optical_from_world))
        np.testing.assert_allclose(back.normal, plane.normal, atol=1e-12)
        assert back.offset_m == pytest.approx(plane.offset_m, abs=1e-9)


def test_transfer_plane_agrees_with_both_cameras(rng):
    for _ in range(10):
        plane = random_world_plane(rng)
        opt_s_from_world = camera_above(rng, plane, rng.uniform(1.0, 3.0))
        opt_t_from_world = camera_above(rng, plane, rng.uniform(1.0, 3.0))
        target_from_source = opt_t_from_world @ frames.invert_rigid(opt_s_from_world)
        cam_s = plane_in_camera(plane, opt_s_from_world)
        cam_t = plane_in_camera(plane, opt_t_from_world)
        moved = transfer_plane(cam_s, target_from_source)
        R, T = target_from_source[:3, :3], target_from_source[:3, 3]
        np.testing.assert_allclose(cam_t.normal, R @ cam_s.normal, atol=1e-12)  # n_t = R n_s
        assert cam_t.height_m == pytest.approx(cam_s.height_m + cam_t.normal @ T, abs=1e-9)  # d_t = d_s + n_t.T
        np.testing.assert_allclose(moved.normal, cam_t.normal, atol=1e-12)
        assert moved.height_m == pytest.approx(cam_t.height_m, abs=1e-9)


def test_fit_plane_far_from_origin(rng):
    true = Plane(normal=random_unit_near(rng, np.array([0.0, 0.0, 1.0]), 0.1), offset_m=0.0)
    origin = np.array([15_000.0, -8_000.0, 120.0])
    true = Plane(normal=true.normal, offset_m=float(true.normal @ origin))
    a = np.cross(true.normal, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(true.normal, a)
    st = rng.uniform(-30, 30, size=(2000, 2))
    pts = origin + st[:, :1] * a + st[:, 1:] * b
    fit = fit_plane_least_squares(pts)
    np.testing.assert_allclose(fit.normal, true.normal, atol=1e-9)
    assert fit.offset_m == pytest.approx(true.offset_m, abs=1e-6)
    assert np.abs(fit.height_of(pts)).max() < 1e-6
    # noise: residual heights have the noise's spread, orientation follows up_hint
    noisy = pts + rng.normal(scale=0.02, size=pts.shape)
    fit = fit_plane_least_squares(noisy)
    assert plane_tilt_rad(fit, true.normal) < 2e-3
    flipped = fit_plane_least_squares(noisy, up_hint=(0.0, 0.0, -1.0))
    np.testing.assert_allclose(flipped.normal, -fit.normal)


def test_fit_plane_rejects_degenerate_input():
    with pytest.raises(ShapeError):
        fit_plane_least_squares(np.zeros((2, 3)))
    with pytest.raises(ShapeError):
        fit_plane_least_squares(np.outer(np.arange(10.0), [1.0, 2.0, 0.0]))  # collinear
    with pytest.raises(ShapeError):
        fit_plane_least_squares([[0.0, 0, 0], [1, 0, 0], [0, 1, np.nan]])


def test_planes_compare_by_value():
    assert Plane(normal=[0, 0, 1], offset_m=1.0) == Plane(normal=[0.0, 0.0, 1.0], offset_m=1.0)
    assert Plane(normal=[0, 0, 1], offset_m=1.0) != Plane(normal=[0, 0, 1], offset_m=2.0)
    assert CameraPlane(normal=[0, 1, 0], height_m=1.5) != CameraPlane(normal=[0, -1, 0], height_m=1.5)
    assert len({CameraPlane(normal=[0, 1, 0], height_m=1.5), CameraPlane(normal=[0, 1, 0], height_m=1.5)}) == 1


def test_plane_tilt_known_angle():
    tilt = np.deg2rad(3.0)
    plane = Plane(normal=[0.0, np.sin(tilt), np.cos(tilt)], offset_m=0.0)
    assert plane_tilt_rad(plane, (0, 0, 1)) == pytest.approx(tilt, rel=1e-12)
    assert plane_tilt_rad(plane, (0, 0, 5)) == pytest.approx(tilt, rel=1e-12)
    assert plane_tilt_rad(Plane(normal=[0, 0, 1], offset_m=0.0)) == 0.0


@pytest.mark.parametrize(
    "cls, kwargs",
    [
        (Plane, dict(normal=[0.0, 0.0, 2.0], offset_m=0.0)),
        (Plane, dict(normal=[0.0, 1.0], offset_m=0.0)),
        (Plane, dict(normal=[0.0, 0.0, 1.0], offset_m=np.nan)),
        (CameraPlane, dict(normal=[0.0, np.nan, 1.0], height_m=1.5)),
        (CameraPlane, dict(normal=[0.0, 1.0, 0.0], height_m=[1.0, 2.0])),
    ],
)
def test_planes_reject_bad_input(cls, kwargs):
    with pytest.raises(ShapeError):
        cls(**kwargs)


def test_plane_in_camera_rejects_non_rigid():
    with pytest.raises(ShapeError):
        plane_in_camera(Plane(normal=[0, 0, 1], offset_m=0.0), np.diag([1.0, 1.0, 2.0, 1.0]))
