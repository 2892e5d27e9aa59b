"""Unit quaternions: conversion to and from rotation matrices, and interpolation of rigid transforms.

Convention: a quaternion is a (4,) or (N, 4) float64 array ordered ``(x, y, z, w)`` (ROS ``geometry_msgs`` and
Foxglove order), Hamilton product, active rotation: ``rotation_from_quaternion(q) @ v`` rotates ``v``. ``q`` and
``-q`` are the same rotation; :func:`quaternion_from_rotation` returns the one with ``w >= 0``.
"""

from __future__ import annotations

import numpy as np

from rp2build.errors import ShapeError
from rp2build.geometry.checks import as_array

#: A stored quaternion whose norm differs from 1 by more than this is not a rotation (after float32 rounding,
#: a norm is off by ~1e-7; a quaternion that was never normalised is off by much more, or is all zeros).
QUATERNION_NORM_TOL = 1e-3


def rotation_from_quaternion(q_xyzw: object, *, tol: float = QUATERNION_NORM_TOL) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    Args:
        q_xyzw: (4,) or (N, 4) ``(x, y, z, w)``; normalised here, after checking that the norm is within
            ``tol`` of 1.

    Returns:
        (3, 3) or (N, 3, 3) float64.

    Raises:
        ShapeError: wrong shape, non-finite values, or a norm off by more than ``tol``.
    """
    single = np.ndim(q_xyzw) == 1
    q = as_array("quaternion", np.atleast_2d(np.asarray(q_xyzw, dtype=np.float64)), shape=(None, 4))
    norm = np.linalg.norm(q, axis=1)
    bad = ~np.isfinite(norm) | (np.abs(norm - 1.0) > tol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ShapeError(f"quaternion (x, y, z, w) = {q[i].tolist()} is not a unit quaternion (norm {norm[i]:.6g})")
    x, y, z, w = (q / norm[:, None]).T
    out = np.empty((q.shape[0], 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out[0] if single else out


def quaternion_from_rotation(rotation: object) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` of (3, 3) or (N, 3, 3) rotation matrices.

    Uses the numerically stable branch (largest diagonal term) for every matrix.
    """
    r = np.asarray(rotation, dtype=np.float64)
    single = r.ndim == 2
    r = as_array("rotation", r[None] if single else r, shape=(None, 3, 3))
    n = r.shape[0]
    q = np.empty((n, 4))
    trace = np.trace(r, axis1=1, axis2=2)
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    case = np.where(trace > diag.max(axis=1), 3, diag.argmax(axis=1))
    for c in range(4):
        m = r[case == c]
        if m.shape[0] == 0:
            continue
        if c == 3:
            s = np.sqrt(1.0 + np.trace(m, axis1=1, axis2=2)) * 2.0
            v = np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 0.25 * s * s], 1)
        else:
            i, j, k = c, (c + 1) % 3, (c + 2) % 3
            s = np.sqrt(1.0 + m[:, i, i] - m[:, j, j] - m[:, k, k]) * 2.0
            v = np.empty((m.shape[0], 4))
            v[:, i] = 0.25 * s * s
            v[:, j] = m[:, j, i] + m[:, i, j]
            v[:, k] = m[:, k, i] + m[:, i, k]
            v[:, 3] = m[:, k, j] - m[:, j, k]
        q[case == c] = v / s[:, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q[0] if single else q


def slerp(q0: object, q1: object, fraction: object) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, along the shorter arc.

    Args:
        q0, q1: (4,) or (N, 4) ``(x, y, z, w)`` unit quaternions (broadcast against each other).
        fraction: scalar or (N,) in [0, 1]: 0 gives ``q0``, 1 gives ``q1`` (up to sign).

    Returns:
        (N, 4) float64 unit quaternions (N = 1 for scalar inputs).
    """
    a = np.atleast_2d(np.asarray(q0, dtype=np.float64))
    b = np.atleast_2d(np.asarray(q1, dtype=np.float64))
    f = np.atleast_1d(np.asarray(fraction, dtype=np.float64))[:, None]
    dot = np.sum(a * b, axis=1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        wa = np.where(near, 1.0 - f, np.sin((1.0 - f) * theta) / sin)
        wb = np.where(near, f, np.sin(f * theta) / sin)
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def interpolate_rigid(
    times: np.ndarray, transforms: np.ndarray, query: object, *, max_gap: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transforms at query times, interpolated between samples of a trajectory.

    Convention: linear in translation, slerp in rotation, between the two samples that bracket each query time
    (a query equal to a sample time returns that sample). No extrapolation.

    Args:
        times: (M,) sample times, strictly increasing (any unit, e.g. integer nanoseconds).
        transforms: (M, 4, 4) float64 rigid transforms at those times (e.g. ``world_from_base``).
        query: scalar or (N,) query times, same unit.
        max_gap: when given, a query whose bracketing samples are further apart than this is not interpolated.

    Returns:
        ``(poses (N, 4, 4) float64, ok (N,) bool)``: ``ok`` is false (and the pose NaN) for a query outside
        ``[times[0], times[-1]]`` or inside a gap longer than ``max_gap``.
    """
    t = np.asarray(times)
    mats = np.asarray(transforms, dtype=np.float64)
    q = np.atleast_1d(np.asarray(query))
    out = np.full((q.shape[0], 4, 4), np.nan)
    if t.shape[0] == 0:
        return out, np.zeros(q.shape[0], dtype=bool)
    hi = np.searchsorted(t, q, side="left")
    exact = (hi < t.shape[0]) & (t[np.minimum(hi, t.shape[0] - 1)] == q)
    ok = exact | ((hi > 0) & (hi < t.shape[0]))
    lo = np.clip(hi - 1, 0, t.shape[0] - 1)
    hi = np.clip(hi, 0, t.shape[0] - 1)
    lo = np.where(exact, hi, lo)
    span = (t[hi] - t[lo]).astype(np.float64)
    if max_gap is not None:
        ok &= exact | (span <= max_gap)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out, ok
    a, b = lo[idx], hi[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(span[idx] > 0, (q[idx] - t[a]).astype(np.float64) / span[idx], 0.0)
    qa = quaternion_from_rotation(mats[a, :3, :3])
    qb = quaternion_from_rotation(mats[b, :3, :3])
    rot = rotation_from_quaternion(slerp(qa, qb, f))
    trans = mats[a, :3, 3] + f[:, None] * (mats[b, :3, 3] - mats[a, :3, 3])
    out[idx, :3, :3] = rot.reshape(-1, 3, 3)
    out[idx, :3, 3] = trans
    out[idx, 3] = (0.0, 0.0, 0.0, 1.0)
    return out, ok
