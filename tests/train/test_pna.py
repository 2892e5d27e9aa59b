import numpy as np
import torch

from rp2build.geometry.frames import rotation_from_rpy
from rp2build.geometry.parallax import road_homography
from rp2build.train import pna


def test_homography_of_the_predicted_plane_and_pose_is_the_road_homography():
    """K (R + (T / d_s) n_s^T) K^-1 with n_s = R^T n_t equals the numpy road homography (known answer)."""
    K = np.array([[70.0, 0, 63.5], [0, 70.0, 26.0], [0, 0, 1]])
    R = rotation_from_rpy(0.01, -0.02, 0.015)
    T = np.array([0.05, -0.01, -1.1])
    n_t = rotation_from_rpy(0.02, 0.0, -0.01) @ np.array([0.0, 1.0, 0.0])
    d_t = 1.6
    n_s, d_s = R.T @ n_t, d_t - n_t @ T
    pred = {"n_t": torch.tensor(n_t)[None], "R": torch.tensor(R)[None], "T_over_d": torch.tensor(T / d_s)[None]}
    H = pna.homography(torch.tensor(K)[None], pred)[0].numpy()
    expected = road_homography(K, K, R, T, n_s, d_s)
    np.testing.assert_allclose(H / H[2, 2], expected / expected[2, 2], atol=1e-9)


def test_axis_angle_is_a_rotation():
    v = torch.tensor([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]], dtype=torch.float64)
    R = pna.axis_angle_to_matrix(v)
    np.testing.assert_allclose((R @ R.transpose(1, 2)).numpy(), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(R[1].numpy(), np.eye(3), atol=1e-12)
    axis = v[0] / v[0].norm()
    np.testing.assert_allclose((R[0] @ axis).numpy(), axis.numpy(), atol=1e-12)  # the axis is fixed


def test_plane_net_training_lowers_the_photometric_loss_of_its_homography(tiny_dataset):
    """40 steps: the photometric loss of I_s warped by the predicted H falls well below that of the initial one.

    (Measured on this fixture: 0.39 -> 0.28 in 60 steps; the normal and the height do not improve that fast.)
    """
    torch.set_num_threads(1)
    from rp2build.train.dataset import collate

    ds = pna.PairDataset(str(tiny_dataset), "train", 0.5)
    batch = collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        start = pna.pna_losses(pna.PlaneNet(8)(batch["image_target"], batch["image_source"]), batch)
    net, _ = pna.train_pna(str(tiny_dataset), "train", 0.5, 40, 4, 0, channels=8)
    with torch.no_grad():
        end = pna.pna_losses(net(batch["image_target"], batch["image_source"]), batch)
    assert float(end["photo"]) < 0.85 * float(start["photo"])
    assert float(end["cosine"]) < 0.01  # the normal stays within ~8 degrees
