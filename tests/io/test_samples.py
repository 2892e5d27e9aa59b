import numpy as np
import pyarrow.parquet as pq
import pytest

from rp2build.errors import SchemaError
from rp2build.io.samples import (
    IMAGE_COLUMNS,
    ShardWriter,
    decode_image,
    encode_image,
    iter_row_groups,
    iter_sample_rows,
    write_shard,
)
from rp2build.schemas import SAMPLE_SCHEMA


def fake_row(i: int, rng: np.random.Generator, n_gt: int = 50, image_bytes: int = 20000) -> dict:
    """A schema-valid row with random payloads (not geometrically meaningful)."""
    return {
        "sample_id": f"seg/FRONT/{1000 + i}",
        "segment": "seg",
        "split": "training",
        "camera": 1,
        "timestamp_target_us": 1000 + i,
        "timestamp_source_us": 900 + i,
        "scene": "suburb",
        "time_of_day": "Day" if i % 2 else None,
        "location": None,
        "weather": "sunny",
        "ego_speed_mps": 10.0,
        "width": 8,
        "height": 4,
        "image_format": "png",
        "image_target": rng.bytes(image_bytes),
        "image_source": rng.bytes(image_bytes),
        "image_source_warped": rng.bytes(image_bytes),
        "intrinsics": np.eye(3).ravel(),
        "target_from_source": np.eye(4).ravel(),
        "homography": np.eye(3).ravel(),
        "plane_normal_source": [0.0, 1.0, 0.0],
        "plane_normal_target": [0.0, 1.0, 0.0],
        "camera_height_source_m": 2.0,
        "camera_height_target_m": 2.0,
        "gt_u_px": rng.random(n_gt, dtype=np.float32),
        "gt_v_px": rng.random(n_gt, dtype=np.float32),
        "gt_depth_m": rng.random(n_gt, dtype=np.float32),
        "gt_height_m": rng.random(n_gt, dtype=np.float32),
        "gt_gamma": rng.random(n_gt, dtype=np.float32),
        "gt_label": rng.integers(0, 23, n_gt).astype(np.int8),
        "plane_source": "lidar",
        "plane_inliers": 100,
        "plane_rmse_m": 0.01,
        "road_error_unwarped": 0.1,
        "road_error_warped": 0.05,
    }


def test_round_trip_row_groups_and_encodings(tmp_path):
    rng = np.random.default_rng(0)
    rows = [fake_row(i, rng) for i in range(10)]
    path = tmp_path / "s.parquet"
    # ~60 kB of images a row, 0.125 MB row groups: a row group every ~2-3 rows.
    assert write_shard(path, rows, row_group_mb=0.125) == 10
    pf = pq.ParquetFile(path)
    assert pf.schema_arrow.equals(SAMPLE_SCHEMA, check_metadata=False)
    assert pf.num_row_groups >= 3
    meta = pf.metadata.row_group(0)
    for j in range(meta.num_columns):
        col = meta.column(j)
        name = col.path_in_schema.split(".")[0]
        if name in IMAGE_COLUMNS:
            assert col.compression == "UNCOMPRESSED"
            assert "RLE_DICTIONARY" not in col.encodings and "PLAIN_DICTIONARY" not in col.encodings
        else:
            assert col.compression == "ZSTD"
    back = list(iter_sample_rows(path))
    assert [r["sample_id"] for r in back] == [r["sample_id"] for r in rows]
    for a, b in zip(rows, back, strict=True):
        assert a["image_target"] == b["image_target"]
        np.testing.assert_array_equal(a["gt_gamma"], b["gt_gamma"])
        assert b["gt_gamma"].dtype == np.float32 and b["gt_label"].dtype == np.int8
        np.testing.assert_array_equal(b["intrinsics"], np.eye(3).ravel())
        assert a["time_of_day"] == b["time_of_day"]
    starts = [start for start, _ in iter_row_groups(path, columns=["sample_id"])]
    assert starts[0] == 0 and starts == sorted(starts)
    only = next(iter_sample_rows(path, columns=["sample_id", "gt_depth_m"]))
    assert set(only) == {"sample_id", "gt_depth_m"}


def test_byte_identical_and_atomic(tmp_path):
    rows = [fake_row(i, np.random.default_rng(i)) for i in range(4)]
    write_shard(tmp_path / "a.parquet", rows, row_group_mb=1)
    write_shard(tmp_path / "b.parquet", rows, row_group_mb=1)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    # A failing row leaves nothing behind (not even a temporary file).
    bad = dict(rows[0])
    del bad["gt_gamma"]
    with pytest.raises(SchemaError, match="gt_gamma"):
        with ShardWriter(tmp_path / "c.parquet", row_group_mb=1) as w:
            w.add(rows[0])
            w.add(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet", "b.parquet"]
    # No rows: no file.
    assert write_shard(tmp_path / "d.parquet", []) == 0
    assert not (tmp_path / "d.parquet").exists()


def test_nulls_in_non_nullable_column_are_refused(tmp_path):
    row = fake_row(0, np.random.default_rng(0))
    row["scene"] = None
    with pytest.raises(SchemaError, match="scene"):
        write_shard(tmp_path / "x.parquet", [row])


def test_image_codecs_round_trip():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    png = encode_image(img, "png")
    assert png == encode_image(img, "png")  # deterministic
    np.testing.assert_array_equal(decode_image(png), img)
    jpg = encode_image(img, "jpeg", jpeg_quality=90)
    assert decode_image(jpg).shape == img.shape
