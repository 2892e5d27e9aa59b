import json

import pytest

from rp2build.errors import InputError
from rp2build.io.manifest import MANIFEST_OF_SPLIT, ManifestEntry, manifest_path, read_manifest


def test_lines_read_back_in_file_order(tmp_path):
    entries = [ManifestEntry("seg/1/200", "samples/training/seg.parquet", 3), ManifestEntry("seg/1/100", "x", 0)]
    path = manifest_path(tmp_path, MANIFEST_OF_SPLIT["training"])
    path.parent.mkdir()
    lines = [json.dumps({"sample_id": e.sample_id, "shard": e.shard, "row": e.row}, sort_keys=True) for e in entries]
    path.write_text("".join(line + "\n" for line in lines) + "\n")
    assert path == tmp_path / "splits" / "train.jsonl"
    assert read_manifest(tmp_path, "train") == entries


def test_missing_manifest_and_bad_line_name_the_file(tmp_path):
    with pytest.raises(InputError, match="make-splits"):
        read_manifest(tmp_path, "val")
    path = manifest_path(tmp_path, "val")
    path.parent.mkdir()
    path.write_text('{"sample_id": "a", "shard": "s"}\n')
    with pytest.raises(InputError, match="line 1") as info:
        read_manifest(tmp_path, "val")
    assert str(path) in str(info.value)
