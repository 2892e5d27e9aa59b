"""The torch mirrors of rp2build.geometry.parallax equal the numpy originals."""

import numpy as np
import pytest
import torch

from rp2build.geometry import parallax as npx
from rp2build.train import parallax as tpx
from tests.geometry.random_geometry import random_K, random_pair


def _scene(seed):
    rng = np.random.default_rng(seed)
    pair = random_pair(rng, driving=True)
    K = random_K(rng, skew=seed % 2 == 1)
    R = pair["R"]
    n_t = R @ pair["n_s"]
    d_t = pair["d_s"] + n_t @ pair["T"]
    uv = rng.uniform([0, 0], [1000, 700], size=(2, 50, 2))
    gamma = rng.uniform(-0.05, 0.5, size=(2, 50))
    return K, pair["T"], float(pair["d_s"]), n_t, float(d_t), uv, gamma


def _t(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


@pytest.mark.parametrize("seed", range(6))
def test_residual_flow_matches_numpy(seed):
    K, T, d_s, _, _, uv, gamma = _scene(seed)
    got = tpx.residual_flow(_t(uv), _t(gamma), _t([K, K]), _t([T, T]), _t([d_s, d_s])).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], npx.residual_flow(uv[b], gamma[b], K, T, d_s), rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_gamma_from_flow_matches_numpy_and_inverts(seed):
    K, T, d_s, _, _, uv, gamma = _scene(seed)
    flow = np.stack([npx.residual_flow(uv[b], gamma[b], K, T, d_s) for b in range(2)])
    got = tpx.gamma_from_flow(_t(flow), _t(uv), _t([K, K]), _t([T, T]), _t([d_s, d_s])).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], npx.gamma_from_flow(flow[b], uv[b], K, T, d_s), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got, gamma, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("seed", range(6))
def test_depth_height_from_gamma_matches_numpy(seed):
    K, _, _, n_t, d_t, uv, gamma = _scene(seed)
    depth, height = tpx.depth_height_from_gamma(_t(uv), _t(gamma), _t([K, K]), _t([n_t, n_t]), _t([d_t, d_t]))
    for b in range(2):
        want_d, want_h = npx.depth_height_from_gamma(uv[b], gamma[b], K, n_t, d_t)
        np.testing.assert_allclose(depth[b].numpy(), want_d, rtol=1e-10)
        np.testing.assert_allclose(height[b].numpy(), want_h, rtol=1e-10, atol=1e-12)


def test_mirrors_take_grids_and_float32():
    K, T, d_s, _, _, _, _ = _scene(0)
    grid = tpx.pixel_grid(1, 4, 5)
    assert grid.shape == (1, 4, 5, 2) and grid[0, 2, 3].tolist() == [3.0, 2.0]  # (u, v) = (column, row)
    gamma = torch.full((1, 4, 5), 0.1)
    flow = tpx.residual_flow(grid, gamma, _t([K]).float(), _t([T]).float(), _t([d_s]).float())
    want = npx.residual_flow(grid.reshape(-1, 2).double().numpy(), np.full(20, 0.1), K, T, d_s)
    np.testing.assert_allclose(flow.reshape(-1, 2).numpy(), want, rtol=1e-4, atol=1e-4)


def test_apply_homography_matches_numpy():
    rng = np.random.default_rng(3)
    H = np.eye(3) + rng.normal(scale=0.01, size=(3, 3))
    uv = rng.uniform(0, 500, size=(1, 30, 2))
    got = tpx.apply_homography(_t([H]), _t(uv)).numpy()[0]
    np.testing.assert_allclose(got, npx.apply_homography(H, uv[0]), rtol=1e-12)


def test_sample_at_uses_pixel_centres():
    img = torch.arange(12, dtype=torch.float32).reshape(1, 1, 3, 4)  # value = 4 v + u
    pts = torch.tensor([[[0.0, 0.0], [3.0, 2.0], [1.5, 1.0], [2.0, 0.25]]])
    np.testing.assert_allclose(tpx.sample_at(img, pts)[0, 0].numpy(), [0.0, 11.0, 5.5, 3.0], atol=1e-6)
    grid = torch.zeros(1, 2, 2, 2)
    assert tpx.sample_at(img, grid).shape == (1, 1, 2, 2)
    assert tpx.inside(torch.tensor([[[-0.1, 0.0], [3.0, 2.0], [3.01, 1.0]]]), 3, 4).tolist() == [[False, True, False]]
