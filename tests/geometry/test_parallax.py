import numpy as np
import pytest

from rp2build.errors import ShapeError
from rp2build.geometry import camera, frames, parallax
from rp2build.geometry.plane import CameraPlane, transfer_plane
from tests.geometry.random_geometry import random_K, random_pair

SEEDS = range(12)


def scene(seed):
    """A random pair: intrinsics (fx != fy, skew on odd seeds, K_s != K_t), pose, plane in both cameras."""
    rng = np.random.default_rng(seed)
    pair = random_pair(rng, driving=seed % 3 != 2)
    K_t = random_K(rng, skew=seed % 2 == 1)
    K_s = random_K(rng, skew=seed % 2 == 1)
    target_from_source = frames.make_transform(pair["R"], pair["T"])
    plane_t = transfer_plane(CameraPlane(normal=pair["n_s"], height_m=pair["d_s"]), target_from_source)
    return rng, dict(pair, K_t=K_t, K_s=K_s, n_t=plane_t.normal, d_t=plane_t.height_m, pose=target_from_source)


def points_seen_by_both(rng, s, n, *, on_road):
    """(M, 3) target optical points, in front of both cameras; on the road or at random heights."""
    if on_road:
        # points of the plane n_t . X = d_t around the camera's foot d_t n_t, up to 60 m away
        a = np.cross(s["n_t"], [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(s["n_t"], a)
        st = rng.uniform(-60.0, 60.0, size=(n, 2))
        pts_t = s["d_t"] * s["n_t"] + st[:, :1] * a + st[:, 1:] * b
    else:
        uv = rng.uniform([0, 0], [1000, 700], size=(n, 2))
        pts_t = camera.unproject(s["K_t"], uv, rng.uniform(2.0, 60.0, size=n))
    pts_s = frames.transform_points(frames.invert_rigid(s["pose"]), pts_t)
    return pts_t[(pts_s[:, 2] > 0.5) & (pts_t[:, 2] > 0.5)]


@pytest.mark.parametrize("seed", SEEDS)
def test_road_points_map_through_H(seed):
    rng, s = scene(seed)
    H = parallax.road_homography(s["K_t"], s["K_s"], s["R"], s["T"], s["n_s"], s["d_s"])
    assert H[2, 2] == 1.0
    pts_t = points_seen_by_both(rng, s, 500, on_road=True)
    assert len(pts_t) > 50
    np.testing.assert_allclose(CameraPlane(normal=s["n_t"], height_m=s["d_t"]).height_of(pts_t), 0.0, atol=1e-9)
    pts_s = frames.transform_points(frames.invert_rigid(s["pose"]), pts_t)
    p_t = camera.project(s["K_t"], pts_t)
    p_s = camera.project(s["K_s"], pts_s)
    assert np.abs(parallax.apply_homography(H, p_s) - p_t).max() < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_residual_flow_closes_the_homography(seed):
    # p_t + u_res(gamma) = H p_s for points off the road, with any K (fx != fy, skew)
    rng, s = scene(seed)
    assert abs(s["K_t"][0, 0] / s["K_t"][1, 1] - 1.0) > 0.01  # the identity is exact for fx != fy too
    H = parallax.road_homography(s["K_t"], s["K_s"], s["R"], s["T"], s["n_s"], s["d_s"])
    pts_t = points_seen_by_both(rng, s, 500, on_road=False)
    _, height, gamma = parallax.depth_height_gamma_of_points(pts_t, s["n_t"], s["d_t"])
    assert np.abs(height).max() > 1.0  # really off the road
    # stay away from the singular plane gamma T_z = d_s, where the flow is unbounded
    ok = np.abs(s["d_s"] - gamma * s["T"][2]) > 0.2 * s["d_s"]
    pts_t, gamma = pts_t[ok], gamma[ok]
    pts_s = frames.transform_points(frames.invert_rigid(s["pose"]), pts_t)
    p_t = camera.project(s["K_t"], pts_t)
    p_w = parallax.apply_homography(H, camera.project(s["K_s"], pts_s))
    u_res = parallax.residual_flow(p_t, gamma, s["K_t"], s["T"], s["d_s"])
    assert np.abs(u_res).max() > 1.0  # the flow is not trivially zero
    np.testing.assert_allclose(p_t + u_res, p_w, atol=1e-6 * max(1.0, np.abs(u_res).max()))


def test_residual_flow_epipole_form():
    _, s = scene(0)
    rng = np.random.default_rng(5)
    p_t = rng.uniform(0, 1000, size=(100, 2))
    gamma = rng.uniform(-0.2, 0.2, size=100)
    e = (s["K_t"] @ s["T"])[:2] / s["T"][2]
    a = gamma * s["T"][2] / s["d_s"]
    want = (a / (1 - a))[:, None] * (p_t - e)
    np.testing.assert_allclose(
        parallax.residual_flow(p_t, gamma, s["K_t"], s["T"], s["d_s"]), want, rtol=1e-9, atol=1e-9
    )


def test_zero_gamma_zero_flow():
    _, s = scene(1)
    flow = parallax.residual_flow(np.ones((3, 2)), np.zeros(3), s["K_t"], s["T"], s["d_s"])
    np.testing.assert_array_equal(flow, 0.0)


def test_residual_flow_finite_without_forward_motion():
    K = np.array([[1000.0, 0, 500], [0, 900, 300], [0, 0, 1]])
    flow = parallax.residual_flow([[600.0, 400.0]], [0.1], K, [0.5, 0.0, 0.0], 1.5)  # T_z = 0: pure sideways
    np.testing.assert_allclose(flow, [[-0.1 * 500.0 / 1.5, 0.0]])


@pytest.mark.parametrize("seed", SEEDS)
def test_gamma_from_flow_inverts_residual_flow(seed):
    rng, s = scene(seed)
    p_t = rng.uniform([0, 0], [1000, 700], size=(300, 2))
    gamma = rng.uniform(-0.3, 0.3, size=300)
    ok = np.abs(s["d_s"] - gamma * s["T"][2]) > 0.2 * s["d_s"]
    p_t, gamma = p_t[ok], gamma[ok]
    flow = parallax.residual_flow(p_t, gamma, s["K_t"], s["T"], s["d_s"])
    np.testing.assert_allclose(parallax.gamma_from_flow(flow, p_t, s["K_t"], s["T"], s["d_s"]), gamma, atol=1e-9)


def test_gamma_from_flow_nan_at_epipole():
    K = np.array([[1000.0, 0, 500], [0, 1000, 300], [0, 0, 1]])
    T = np.array([0.0, 0.0, -1.0])
    epipole = (K @ T)[:2] / T[2]
    got = parallax.gamma_from_flow(np.zeros((1, 2)), epipole[None], K, T, 1.5)
    assert np.isnan(got).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_depth_and_height_back_from_gamma(seed):
    rng, s = scene(seed)
    pts_t = points_seen_by_both(rng, s, 300, on_road=False)
    depth, height, gamma = parallax.depth_height_gamma_of_points(pts_t, s["n_t"], s["d_t"])
    p_t = camera.project(s["K_t"], pts_t)
    got_depth, got_height = parallax.depth_height_from_gamma(p_t, gamma, s["K_t"], s["n_t"], s["d_t"])
    np.testing.assert_allclose(got_depth, depth, rtol=1e-9)
    np.testing.assert_allclose(got_height, height, atol=1e-8)


def test_depth_and_height_from_float32_storage():
    # Identity 4 of GEOMETRY.md: what a sample stores (float32) gives back its depth and height.
    rng, s = scene(0)
    uv = rng.uniform([0, 0], [1000, 700], size=(2000, 2))
    pts_t = camera.unproject(s["K_t"], uv, rng.uniform(3.0, 50.0, size=2000))
    depth, height, gamma = parallax.depth_height_gamma_of_points(pts_t, s["n_t"], s["d_t"])
    p32 = camera.project(s["K_t"], pts_t).astype(np.float32)
    got_depth, got_height = parallax.depth_height_from_gamma(
        p32.astype(float), gamma.astype(np.float32).astype(float), s["K_t"], s["n_t"], s["d_t"]
    )
    np.testing.assert_allclose(got_depth, depth, rtol=1e-5)
    np.testing.assert_allclose(got_height, height, atol=1e-5 * depth.max())


def test_homography_of_pure_rotation_ignores_plane():
    rng = np.random.default_rng(3)
    K = random_K(rng)
    R = frames.rotation_from_rpy(0.01, -0.02, 0.03)
    H = parallax.road_homography(K, K, R, np.zeros(3), [0.0, 1.0, 0.0], 1.6)
    want = K @ R @ np.linalg.inv(K)
    np.testing.assert_allclose(H, want / want[2, 2], atol=1e-12)


def test_homography_direction_source_to_target():
    # Car drives 1 m forward: a road point ahead of the source camera comes closer, so it moves down in the image.
    K = np.array([[1000.0, 0, 500], [0, 1000, 300], [0, 0, 1]])
    H = parallax.road_homography(K, K, np.eye(3), [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], 1.5)
    p_s = camera.project(K, [[0.0, 1.5, 10.0]])
    p_t = parallax.apply_homography(H, p_s)
    np.testing.assert_allclose(p_t, camera.project(K, [[0.0, 1.5, 9.0]]), atol=1e-9)
    assert p_t[0, 1] > p_s[0, 1]


@pytest.mark.parametrize(
    "args",
    [
        (np.eye(2), np.eye(3), np.eye(3), np.zeros(3), [0, 1, 0], 1.5),
        (np.eye(3), np.eye(3), np.eye(3), np.zeros(2), [0, 1, 0], 1.5),
        (np.eye(3), np.eye(3), np.eye(3), np.zeros(3), [0, 1, 0], 0.0),
        (np.eye(3), np.eye(3), np.eye(3), [0, np.nan, 0], [0, 1, 0], 1.5),
    ],
)
def test_homography_rejects_bad_input(args):
    with pytest.raises(ShapeError):
        parallax.road_homography(*args)


def test_flow_functions_reject_bad_input():
    K = np.eye(3)
    with pytest.raises(ShapeError):
        parallax.residual_flow(np.zeros((3, 2)), np.zeros(2), K, np.zeros(3), 1.5)
    with pytest.raises(ShapeError):
        parallax.gamma_from_flow(np.zeros((3, 3)), np.zeros((3, 2)), K, np.zeros(3), 1.5)
    with pytest.raises(ShapeError):
        parallax.depth_height_from_gamma(np.zeros((3, 2)), [0.0, np.nan, 0.0], K, [0, 1, 0], 1.5)
    with pytest.raises(ValueError):
        parallax.apply_homography(np.eye(3), np.zeros((3, 3)))
