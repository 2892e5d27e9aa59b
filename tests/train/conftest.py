"""Shared fixtures: a tiny, geometrically exact dataset written as real shards (``synthetic_shards``)."""

from __future__ import annotations

import pytest

from tests.train.synthetic_shards import write_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Three segments (two train, one val), 128 x 64 images, ~30 % of the pixels with ground truth."""
    return write_dataset(tmp_path_factory.mktemp("tiny") / "out")


@pytest.fixture(scope="session")
def dense_dataset(tmp_path_factory):
    """Like ``tiny_dataset`` but every pixel has ground truth (dense gamma maps at scale 1)."""
    segments = (("validation", "seg_dense", "city", 2),)
    return write_dataset(tmp_path_factory.mktemp("dense") / "out", segments=segments, gt_fraction=1.0)
