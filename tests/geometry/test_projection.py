import numpy as np
import pytest

from rp2build.errors import ShapeError
from rp2build.geometry import camera
from rp2build.geometry.projection import SparseProjection, pixel_of, project_sparse

K = np.array([[100.0, 0.0, 31.5], [0.0, 120.0, 23.5], [0.0, 0.0, 1.0]])
W, H = 64, 48


def at_pixel(u, v, depth):
    return camera.unproject(K, [[u, v]], [depth])[0]


def test_nearest_point_of_a_pixel_is_kept():
    pts = np.array([at_pixel(10.2, 5.1, 8.0), at_pixel(9.8, 4.9, 3.0), at_pixel(10.4, 5.3, 5.0), at_pixel(20, 20, 7.0)])
    proj = project_sparse(pts, K, W, H)
    assert len(proj) == 2
    np.testing.assert_array_equal(proj.index, [1, 3])  # pixel (10, 5) first (row-major), its nearest point
    np.testing.assert_allclose(proj.depth_m, [3.0, 7.0])
    np.testing.assert_allclose(proj.u_px, [9.8, 20.0])
    np.testing.assert_allclose(proj.v_px, [4.9, 20.0])
    np.testing.assert_array_equal(proj.col, [10, 20])
    np.testing.assert_array_equal(proj.row, [5, 20])


def test_behind_too_close_outside_and_nan_are_dropped():
    pts = np.array(
        [
            [0.0, 0.0, -5.0],  # behind
            [0.0, 0.0, 0.05],  # closer than min_depth_m
            at_pixel(-0.6, 10.0, 5.0),  # left of the image (pixel -1)
            at_pixel(63.6, 10.0, 5.0),  # right of it (pixel 64)
            at_pixel(10.0, 47.6, 5.0),  # below it
            [np.nan, 0.0, 5.0],
            at_pixel(-0.4, 47.4, 5.0),  # the bottom-left pixel: kept
            at_pixel(63.4, 0.0, 5.0),  # the top-right pixel: kept
        ]
    )
    proj = project_sparse(pts, K, W, H)
    np.testing.assert_array_equal(proj.index, [7, 6])
    assert project_sparse(pts[:2], K, W, H, min_depth_m=0.01).index.tolist() == [1]


def test_one_point_per_pixel_the_nearest_and_deterministic():
    rng = np.random.default_rng(11)
    n = 5000
    pts = camera.unproject(K, rng.uniform([-5, -5], [W + 5, H + 5], size=(n, 2)), rng.uniform(-2.0, 30.0, size=n))
    proj = project_sparse(pts, K, W, H)
    pixel = proj.row * W + proj.col
    assert np.all(np.diff(pixel) > 0)  # one per pixel, ordered by pixel index
    # brute force: nearest valid point of every pixel
    best = {}
    for i, (u, v) in enumerate(camera.project(K, pts)):
        c, r = int(np.rint(np.float32(u))), int(np.rint(np.float32(v)))
        if (
            pts[i, 2] >= 0.1
            and 0 <= c < W
            and 0 <= r < H
            and (r * W + c not in best or pts[i, 2] < pts[best[r * W + c], 2])
        ):
            best[r * W + c] = i
    assert sorted(best) == pixel.tolist()
    np.testing.assert_array_equal(proj.index, [best[p] for p in pixel])
    np.testing.assert_allclose(proj.depth_m, pts[proj.index, 2])
    # shuffling the input changes only the indices
    perm = rng.permutation(n)
    again = project_sparse(pts[perm], K, W, H)
    np.testing.assert_array_equal(perm[again.index], proj.index)
    np.testing.assert_array_equal(again.u_px, proj.u_px)


def test_ties_keep_the_lowest_index():
    p = at_pixel(3.0, 3.0, 4.0)
    assert project_sparse(np.array([at_pixel(3.1, 3.0, 4.0), p, p]), K, W, H).index.tolist() == [0]
    assert project_sparse(np.array([p, p]), K, W, H).index.tolist() == [0]


def test_pixel_of_rounds_the_float32_values():
    u = 3.5 - 1e-8  # float64 rounds to 3, but it is stored as float32 3.5, which rounds (half to even) to 4
    col, _ = pixel_of(np.array([u]), np.array([0.0]))
    assert np.rint(u) == 3 and col[0] == 4 == np.rint(np.float32(u))
    # so the stored float32 positions of a projection round to unique pixels
    pts = np.array([at_pixel(u, 2.0, 5.0), at_pixel(4.2, 2.0, 6.0)])
    proj = project_sparse(pts, K, W, H)
    assert proj.index.tolist() == [0]


def test_sparse_projection_checks_shapes():
    with pytest.raises(ShapeError):
        SparseProjection(u_px=np.zeros(3), v_px=np.zeros(2), depth_m=np.zeros(3), index=np.zeros(3))
    with pytest.raises(ShapeError):
        project_sparse(np.zeros((3, 2)), K, W, H)
    with pytest.raises(ShapeError):
        project_sparse(np.zeros((3, 3)), K, 0, H)
    with pytest.raises(ShapeError):
        project_sparse(np.zeros((3, 3)), np.eye(2), W, H)
    with pytest.raises(ShapeError):
        project_sparse(np.zeros((3, 3)), K, W, H, min_depth_m=0.0)
    empty = project_sparse(np.zeros((0, 3)), K, W, H)
    assert len(empty) == 0 and empty.index.dtype == np.int64
