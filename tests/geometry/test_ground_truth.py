import numpy as np

from rp2build.geometry.ground_truth import LidarSpacing, VisibilityParams, ground_truth

W, H = 64, 48
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])


def test_one_nearest_point_per_pixel_with_given_heights_and_index():
    rng = np.random.default_rng(0)
    n = 400
    uv = np.column_stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)])
    z = rng.uniform(5.0, 30.0, n)
    pts = np.column_stack([(uv - K[:2, 2]) / 50.0 * z[:, None], z])
    # A second, farther point behind some of them (same pixel): never kept.
    dup = np.column_stack([pts[:50, :2] * 2.0, pts[:50, 2] * 2.0])
    all_pts = np.concatenate([pts, dup])
    heights = rng.normal(size=all_pts.shape[0])
    labels = np.arange(all_pts.shape[0]) % 23
    # Footprints from a LiDAR at the camera (vehicle = optical here, only ranges matter).
    spacing = LidarSpacing(np.zeros(3), np.eye(3), np.linspace(-0.3, 0.05, 64), 2 * np.pi / 2650)
    gt = ground_truth(all_pts, all_pts, labels.astype(np.int8), heights, K, W, H, spacing,
                      VisibilityParams(window_px=1, footprint=0.0, edge_footprint=0.0))  # fmt: skip
    assert gt.index.max() < n  # the farther duplicates are gone
    pix = gt.row * W + gt.col
    assert np.unique(pix).size == pix.size
    np.testing.assert_array_equal(gt.height_m, heights[gt.index])
    np.testing.assert_array_equal(gt.depth_m, all_pts[gt.index, 2])
    np.testing.assert_allclose(gt.gamma, heights[gt.index] / all_pts[gt.index, 2])
    np.testing.assert_array_equal(gt.label, labels[gt.index])
    np.testing.assert_allclose(gt.u_px, K[0, 0] * gt.points_optical[:, 0] / gt.depth_m + K[0, 2])


def test_nan_points_and_points_behind_are_dropped():
    pts = np.array([[0.0, 0.0, 10.0], [np.nan, 0.0, 10.0], [0.0, 0.0, -5.0], [100.0, 0.0, 1.0]])
    spacing = LidarSpacing.from_calibration(None)
    gt = ground_truth(pts, pts, np.zeros(4, np.int8), np.zeros(4), K, W, H, spacing, VisibilityParams())
    assert gt.index.tolist() == [0]
