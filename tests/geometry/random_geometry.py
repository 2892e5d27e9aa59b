"""Random cameras, poses and planes for the geometry tests (seeded by the caller's generator)."""

from __future__ import annotations

import numpy as np

from rp2build.geometry.frames import make_transform


def random_rotation(rng: np.random.Generator, max_angle_rad: float = np.pi) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_angle_rad], (3, 3)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_angle_rad)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def random_transform(rng: np.random.Generator, max_angle_rad: float = np.pi, scale_m: float = 10.0) -> np.ndarray:
    """A random rigid (4, 4) transform."""
    return make_transform(random_rotation(rng, max_angle_rad), rng.normal(scale=scale_m, size=3))


def random_K(rng: np.random.Generator, *, skew: bool = False, aspect: float | None = None) -> np.ndarray:
    """A random camera matrix; ``fx != fy`` (aspect drawn from [0.5, 2] unless given), optional skew."""
    fx = rng.uniform(200.0, 2500.0)
    fy = fx * (aspect if aspect is not None else np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    s = rng.uniform(-0.05, 0.05) * fx if skew else 0.0
    return np.array([[fx, s, rng.uniform(100.0, 1000.0)], [0.0, fy, rng.uniform(100.0, 700.0)], [0.0, 0.0, 1.0]])


def random_unit_near(rng: np.random.Generator, direction: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """A unit vector within ``max_angle_rad`` of ``direction``."""
    return random_rotation(rng, max_angle_rad) @ (np.asarray(direction, float) / np.linalg.norm(direction))


def random_pair(rng: np.random.Generator, *, driving: bool) -> dict[str, np.ndarray | float]:
    """A source camera plane and a ``target_from_source`` pose.

    ``driving``: a forward-moving car (small rotation, ``T_z < 0``); otherwise a general pose (any rotation up
    to 60 degrees, any translation direction up to 3 m).
    """
    n_s = random_unit_near(rng, np.array([0.0, 1.0, 0.0]), 0.3)
    d_s = rng.uniform(1.0, 3.0)
    if driving:
        R = random_rotation(rng, 0.05)
        T = np.array([rng.normal(scale=0.05), rng.normal(scale=0.05), -rng.uniform(0.2, 3.0)])
    else:
        R = random_rotation(rng, np.pi / 3)
        T = rng.normal(size=3)
        T *= rng.uniform(0.1, 3.0) / np.linalg.norm(T)
    return {"n_s": n_s, "d_s": d_s, "R": R, "T": T}
