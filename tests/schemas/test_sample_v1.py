import io
import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rp2build.errors import SchemaError
from rp2build.schemas import sample_v1
from rp2build.schemas.sample_v1 import SAMPLE_SCHEMA, SCHEMA_VERSION, schema_as_json, validate_table

F64, F32 = pa.float64(), pa.float32()
# SAMPLES.md, "Sample row (schema version 1)", in table order, written out independently of the code.
EXPECTED = [
    ("sample_id", pa.string()),
    ("segment", pa.string()),
    ("split", pa.string()),
    ("camera", pa.int8()),
    ("timestamp_target_us", pa.int64()),
    ("timestamp_source_us", pa.int64()),
    ("scene", pa.string()),
    ("time_of_day", pa.string()),
    ("location", pa.string()),
    ("weather", pa.string()),
    ("ego_speed_mps", F32),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("image_format", pa.string()),
    ("image_target", pa.binary()),
    ("image_source", pa.binary()),
    ("image_source_warped", pa.binary()),
    ("intrinsics", pa.list_(F64, 9)),
    ("target_from_source", pa.list_(F64, 16)),
    ("homography", pa.list_(F64, 9)),
    ("plane_normal_source", pa.list_(F64, 3)),
    ("plane_normal_target", pa.list_(F64, 3)),
    ("camera_height_source_m", F64),
    ("camera_height_target_m", F64),
    ("gt_u_px", pa.list_(F32)),
    ("gt_v_px", pa.list_(F32)),
    ("gt_depth_m", pa.list_(F32)),
    ("gt_height_m", pa.list_(F32)),
    ("gt_gamma", pa.list_(F32)),
    ("gt_label", pa.list_(pa.int8())),
    ("plane_source", pa.string()),
    ("plane_inliers", pa.int32()),
    ("plane_rmse_m", F32),
    ("road_error_unwarped", F32),
    ("road_error_warped", F32),
]


def one_row():
    """A valid one-row sample table (typed by SAMPLE_SCHEMA)."""
    row = {
        "sample_id": "seg/FRONT/1000",
        "segment": "seg",
        "split": "training",
        "camera": 1,
        "timestamp_target_us": 1000,
        "timestamp_source_us": 900,
        "scene": "city",
        "time_of_day": None,
        "location": "location_sf",
        "weather": "sunny",
        "ego_speed_mps": 10.0,
        "width": 640,
        "height": 320,
        "image_format": "png",
        "image_target": b"t",
        "image_source": b"s",
        "image_source_warped": b"w",
        "intrinsics": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
        "target_from_source": [float(i % 5 == 0) for i in range(16)],
        "homography": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
        "plane_normal_source": [0.0, 1, 0],
        "plane_normal_target": [0.0, 1, 0],
        "camera_height_source_m": 2.1,
        "camera_height_target_m": 2.1,
        "gt_u_px": [1.5, 2.5],
        "gt_v_px": [3.0, 4.0],
        "gt_depth_m": [5.0, 6.0],
        "gt_height_m": [0.0, 0.1],
        "gt_gamma": [0.0, 0.016],
        "gt_label": [18, 1],
        "plane_source": "lidar",
        "plane_inliers": 1000,
        "plane_rmse_m": 0.02,
        "road_error_unwarped": 0.2,
        "road_error_warped": 0.05,
    }
    return pa.Table.from_pylist([row], schema=SAMPLE_SCHEMA)


def test_version_and_columns_follow_samples_md():
    assert SCHEMA_VERSION == 1
    assert SAMPLE_SCHEMA.names == [name for name, _ in EXPECTED]
    for field, (name, typ) in zip(SAMPLE_SCHEMA, EXPECTED, strict=True):
        assert field.type == typ, name
        assert field.nullable == (name in {"time_of_day", "location", "weather"}), name
        assert field.metadata[b"doc"].decode().strip(), name
    assert SAMPLE_SCHEMA.metadata[b"rp2build.schema_version"] == b"1"


def test_a_valid_table_passes_also_after_parquet_round_trip():
    table = one_row()
    validate_table(table)
    validate_table(table.schema)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    back = pq.read_table(io.BytesIO(buf.getvalue()))
    validate_table(back)  # list items come back named "element"
    assert back.column("intrinsics").type == pa.list_(F64, 9)


def test_extra_columns_and_any_order_are_allowed():
    table = one_row()
    table = table.append_column("new_column", pa.array([1.0]))
    validate_table(table.select(list(reversed(table.column_names))))


def test_missing_column_is_named():
    table = one_row().drop_columns(["homography"])
    with pytest.raises(SchemaError, match="'homography' is missing"):
        validate_table(table)


def test_first_wrong_column_is_named():
    table = one_row()
    i = table.schema.get_field_index("gt_gamma")
    table = table.set_column(i, "gt_gamma", pa.array([[0.0, 0.1]], pa.list_(F64)))  # float64 instead of float32
    j = table.schema.get_field_index("plane_rmse_m")
    table = table.set_column(j, "plane_rmse_m", pa.array([0.02], F64))
    with pytest.raises(SchemaError, match="'gt_gamma'"):
        validate_table(table)
    with pytest.raises(SchemaError, match="'plane_rmse_m'"):
        validate_table(table.drop_columns(["gt_gamma"]).append_column("gt_gamma", one_row().column("gt_gamma")))


@pytest.mark.parametrize(
    "name, array",
    [
        ("intrinsics", pa.array([[1.0] * 9], pa.list_(F64))),  # variable instead of fixed size
        ("target_from_source", pa.array([[1.0] * 9], pa.list_(F64, 9))),  # wrong fixed size
        ("camera", pa.array([1], pa.int32())),
        ("sample_id", pa.array(["x"], pa.large_string())),
        ("gt_label", pa.array([[1]], pa.list_(pa.int32()))),
    ],
)
def test_wrong_types_are_rejected(name, array):
    table = one_row()
    table = table.set_column(table.schema.get_field_index(name), name, array)
    with pytest.raises(SchemaError, match=repr(name)):
        validate_table(table)


def test_nulls_only_where_nullable():
    table = one_row()
    validate_table(table.set_column(table.schema.get_field_index("weather"), "weather", pa.array([None], pa.string())))
    bad = table.set_column(table.schema.get_field_index("scene"), "scene", pa.array([None], pa.string()))
    with pytest.raises(SchemaError, match="'scene'"):
        validate_table(bad)


def test_rejects_non_tables():
    with pytest.raises(TypeError):
        validate_table({"sample_id": []})


def test_committed_json_equals_generated():
    committed = sample_v1.SCHEMA_JSON_PATH.read_text(encoding="utf-8")
    assert json.loads(committed) == schema_as_json()
    assert committed == sample_v1.render_schema_json()
    assert [c["name"] for c in schema_as_json()] == SAMPLE_SCHEMA.names
    assert schema_as_json()[17] == {
        "name": "intrinsics",
        "type": "fixed_size_list<item: double>[9]",
        "nullable": False,
        "doc": "K of the stored images, row-major, pixel centres at integers",
    }
