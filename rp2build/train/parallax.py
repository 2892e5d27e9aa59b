"""Torch mirrors of :mod:`rp2build.geometry.parallax` for the losses and the evaluation (differentiable, batched).

Convention: the formulas, frames and signs of ``docs/geometry.md``, exactly as the numpy originals (tests compare
them): ``X_t = R X_s + T`` (``target_from_source``), the plane ``n . X = d`` in each ``optical`` camera, pixels
with the centre of the top-left pixel at (0, 0). Every function takes a leading batch axis ``B`` on the camera
quantities (``K`` (B, 3, 3), ``T`` (B, 3), ``d`` (B,)) and any number of point axes ``*S`` on the pixel
quantities (``pixels`` (B, *S, 2), ``gamma`` (B, *S)).
"""

from __future__ import annotations

import torch


def _per_point(x: torch.Tensor, ndim: int) -> torch.Tensor:
    """A (B, ...) camera quantity broadcast against (B, *S, ...) point quantities with ``len(S) = ndim``."""
    return x.reshape(x.shape[0], *([1] * ndim), *x.shape[1:])


def _flow_inputs(pixels_t: torch.Tensor, K_t: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(g, T_z)`` with ``g = T_z p_t - t_xy`` (B, *S, 2), ``t = K_t T``; ``T_z`` broadcast as (B, *1)."""
    ndim = pixels_t.dim() - 2
    t = torch.einsum("bij,bj->bi", K_t, T)  # t[:, 2] == T_z: the last row of K_t is [0, 0, 1]
    t_z = _per_point(T[:, 2], ndim)
    return t_z[..., None] * pixels_t - _per_point(t[:, :2], ndim), t_z


def residual_flow(
    pixels_t: torch.Tensor, gamma: torch.Tensor, K_t: torch.Tensor, T: torch.Tensor, d_s: torch.Tensor
) -> torch.Tensor:
    """Residual flow from target pixels to the warped source: ``p_w = p_t + u_res``.

    ``u_res = gamma (T_z p_t - t_xy) / (d_s - gamma T_z)``, ``t = K_t T`` (mirror of
    :func:`rp2build.geometry.parallax.residual_flow`).

    Convention: ``p_w`` is where the point seen at target pixel ``p_t`` appears in ``I_s^w``; gamma = 0 gives 0.

    Args:
        pixels_t: (B, *S, 2) target pixels.
        gamma: (B, *S) height / target depth.
        K_t: (B, 3, 3) target camera matrices of the images the pixels belong to.
        T: (B, 3) translation of ``target_from_source``, metres.
        d_s: (B,) source camera heights, metres.

    Returns:
        (B, *S, 2) pixels.
    """
    g, t_z = _flow_inputs(pixels_t, K_t, T)
    height = _per_point(d_s, gamma.dim() - 1)
    return (gamma / (height - gamma * t_z))[..., None] * g


def gamma_from_flow(
    flow: torch.Tensor, pixels_t: torch.Tensor, K_t: torch.Tensor, T: torch.Tensor, d_s: torch.Tensor
) -> torch.Tensor:
    """Invert :func:`residual_flow`: ``gamma = d_s (u . g) / (|g|^2 + T_z (u . g))``, ``g = T_z p_t - t_xy``.

    Args:
        flow: (B, *S, 2) residual flow, pixels.
        pixels_t: (B, *S, 2) target pixels.
        K_t, T, d_s: as in :func:`residual_flow`.

    Returns:
        (B, *S); NaN where undefined (at the epipole with zero flow).
    """
    g, t_z = _flow_inputs(pixels_t, K_t, T)
    ug = (flow * g).sum(-1)
    height = _per_point(d_s, ug.dim() - 1)
    return height * ug / ((g * g).sum(-1) + t_z * ug)


def depth_height_from_gamma(
    pixels_t: torch.Tensor, gamma: torch.Tensor, K_t: torch.Tensor, n_t: torch.Tensor, d_t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Z-depth and height from gamma: ``Z = d_t / (gamma + n_t . K_t^-1 p~)``, ``h = gamma Z``.

    Args:
        pixels_t: (B, *S, 2) target pixels.
        gamma: (B, *S).
        K_t: (B, 3, 3) target camera matrices.
        n_t: (B, 3) unit road normals in the target ``optical`` frame (camera towards the road).
        d_t: (B,) target camera heights, metres.

    Returns:
        ``(depth_m, height_m)``, each (B, *S); inf where the ray is parallel to ``h = gamma Z``.
    """
    ndim = pixels_t.dim() - 2
    # n_t . K^-1 (u, v, 1) = a u + b v + c with (a, b, c) = K^-T n_t
    coeff = torch.linalg.solve(K_t.transpose(1, 2), n_t[..., None])[..., 0]  # (B, 3)
    c = _per_point(coeff, ndim)
    ray_dot_n = pixels_t[..., 0] * c[..., 0] + pixels_t[..., 1] * c[..., 1] + c[..., 2]
    depth = _per_point(d_t, ndim) / (gamma + ray_dot_n)
    return depth, gamma * depth


def pixel_grid(batch: int, height: int, width: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, H, W, 2) pixel centres ``(u, v)`` of an image, ``u`` = column, ``v`` = row (``img`` convention)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1).expand(batch, height, width, 2)


def sample_at(image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``image`` at sub-pixel positions (zeros outside).

    Convention: pixel centres at integers; ``grid_sample(align_corners=True)`` maps -1 and +1 to the centres of
    the first and last pixels, so the normalised coordinate is ``2 u / (W - 1) - 1``.

    Args:
        image: (B, C, H, W).
        pixels: (B, *S, 2) positions ``(u, v)`` in that image's pixels; ``S`` one or two axes.

    Returns:
        (B, C, *S).
    """
    _, _, height, width = image.shape
    scale = pixels.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    grid = pixels * scale - 1.0
    squeeze = grid.dim() == 3
    if squeeze:
        grid = grid[:, None]
    out = torch.nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[:, :, 0] if squeeze else out


def inside(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, *S) bool: the pixel positions lie within the image's pixel centres ``[0, W-1] x [0, H-1]``."""
    u, v = pixels[..., 0], pixels[..., 1]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)


def apply_homography(H: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """``p' ~ H (u, v, 1)`` for (B, 3, 3) ``H`` and (B, *S, 2) pixels; returns (B, *S, 2)."""
    ndim = pixels.dim() - 2
    Hb = H.reshape(H.shape[0], *([1] * ndim), 3, 3)
    hom = (Hb[..., :2] @ pixels[..., None])[..., 0] + Hb[..., 2]
    return hom[..., :2] / hom[..., 2:3]
