import numpy as np
import pytest

from rp2build.io.samples import iter_sample_rows
from rp2build.train import corrupt
from rp2build.train.dataset import ParallaxDataset


def test_corrupted_copy_is_consistent(tiny_dataset, tmp_path):
    """T x0.5: d_s and H follow T, the ground truth stays; c_u + 20: the points move with the principal point."""
    shard = next((tiny_dataset / "samples").rglob("*.parquet"))
    row = next(iter_sample_rows(shard))
    half = corrupt.corrupt_row(row, corrupt.CORRUPTIONS["T_x0.5"])
    T, T2 = (np.asarray(r["target_from_source"]).reshape(4, 4)[:3, 3] for r in (row, half))
    np.testing.assert_allclose(T2, 0.5 * T)
    n_t, d_t = np.asarray(row["plane_normal_target"]), row["camera_height_target_m"]
    assert half["camera_height_source_m"] == pytest.approx(d_t - n_t @ T2)
    assert not np.allclose(half["homography"], row["homography"])
    np.testing.assert_array_equal(half["gt_u_px"], row["gt_u_px"])
    moved = corrupt.corrupt_row(row, corrupt.CORRUPTIONS["cx_+20px"])
    assert np.asarray(moved["intrinsics"])[2] == pytest.approx(np.asarray(row["intrinsics"])[2] + 20.0)
    assert len(moved["gt_u_px"]) < len(row["gt_u_px"]) and len(moved["gt_u_px"]) == len(moved["gt_gamma"])
    assert np.max(moved["gt_u_px"]) < 127.5


def test_corrupted_copy_is_a_readable_dataset_and_is_reused(tiny_dataset, tmp_path):
    out = corrupt.corrupted_copy(tiny_dataset, tmp_path / "copy", corrupt.CORRUPTIONS["T_x2"])
    ds = ParallaxDataset(out, "val", 0.5)
    clean = ParallaxDataset(tiny_dataset, "val", 0.5)
    assert len(ds) == len(clean) == 3
    np.testing.assert_allclose(ds[0]["T"].numpy(), 2 * clean[0]["T"].numpy(), rtol=1e-6)
    assert not np.array_equal(ds[0]["image_source_warped"].numpy(), clean[0]["image_source_warped"].numpy())
    stamp = (out / ".done").stat().st_mtime_ns
    corrupt.corrupted_copy(tiny_dataset, out, corrupt.CORRUPTIONS["T_x2"])
    assert (out / ".done").stat().st_mtime_ns == stamp


def test_corrupted_copy_is_rewritten_when_its_source_changes(tmp_path):
    import os

    from tests.train.synthetic_shards import write_dataset

    data = write_dataset(tmp_path / "data", segments=(("validation", "seg_v", "city", 1),))
    out = corrupt.corrupted_copy(data, tmp_path / "copy", corrupt.CORRUPTIONS["cx_+20px"])
    before = (out / ".done").read_text()
    shard = next((data / "samples").rglob("*.parquet"))
    os.utime(shard, ns=(shard.stat().st_atime_ns, shard.stat().st_mtime_ns + 10**9))
    corrupt.corrupted_copy(data, out, corrupt.CORRUPTIONS["cx_+20px"])
    assert (out / ".done").read_text() != before
