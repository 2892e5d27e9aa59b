import cv2
import numpy as np
import pytest

from rp2build.errors import StageError
from rp2build.io.manifest import read_manifest
from rp2build.io.samples import decode_image
from rp2build.io.shard_reader import ShardReader
from rp2build.viz import preview
from rp2build.viz.config import PreviewConfig


def test_densify_spreads_the_nearest_point_within_the_radius():
    uv = np.array([[1.0, 1.0], [8.2, 1.0]])
    dense = preview.densify(uv, np.array([0.5, 0.2]), 10, 3, radius_px=2.0)
    assert dense[1, 1] == 0.5 and dense[1, 3] == 0.5 and dense[1, 4] == 0.0  # 3 px away: outside the radius
    assert dense[1, 8] == 0.2 and dense[0, 9] == 0.2 and dense.shape == (3, 10)


def test_reconstruction_through_the_ground_truth_beats_the_homography_alone(viz_dataset):
    e = read_manifest(viz_dataset, "val")[0]
    row = ShardReader(viz_dataset, preview.PREVIEW_COLUMNS).row(e.shard, e.row)
    target, warped = decode_image(row["image_target"]), decode_image(row["image_source_warped"])
    K = np.asarray(row["intrinsics"]).reshape(3, 3)
    T = np.asarray(row["target_from_source"]).reshape(4, 4)[:3, 3]
    uv = np.column_stack([row["gt_u_px"], row["gt_v_px"]]).astype(float)
    gamma = preview.densify(uv, row["gt_gamma"], 128, 64, 2.0)
    same = preview.reconstruct_target(warped, np.zeros_like(gamma), K, T, row["camera_height_source_m"])
    assert np.array_equal(same, warped)  # gamma = 0: the homography alone
    recon = preview.reconstruct_target(warped, gamma, K, T, row["camera_height_source_m"])
    sel = (gamma > 0.05) & (recon.sum(axis=2) > 0)
    err = lambda img: np.abs(target.astype(float) - img.astype(float))[sel].mean()  # noqa: E731
    assert err(recon) < 0.8 * err(warped)


def test_panels_and_card_are_written(viz_dataset):
    paths = preview.write_previews(PreviewConfig(out=str(viz_dataset), count=2))
    assert len(paths) == 4 and all(p.is_file() for p in paths)
    img = cv2.imread(str(paths[0]))
    assert img.shape == (2 * (64 + 22), 4 * 128, 3)
    one = PreviewConfig(out=str(viz_dataset), sample=("seg_val_a/FRONT/1100000",), card=True)
    assert preview.run(one) == 0
    assert preview.preview_path(viz_dataset, "seg_val_a/FRONT/1100000").is_file()
    card = (viz_dataset / "dataset.md").read_text()
    assert "| val | 0 (0) | 0 (0) | 3 (1) | 0 (0) | 3 (1) |" in card
    assert "preview/seg_val_a__FRONT__1100000.png" in card
    with pytest.raises(StageError, match="not in the manifests"):
        preview.write_previews(PreviewConfig(out=str(viz_dataset), sample=("nope",)))
