"""``verify``'s data checks (``rp2build.stages.verify_data``): consistent corruptions fail, naming segment and check.

The mini dataset is the two-segment synthetic root built at 240 x 128 (``samples_helpers.built``); each
corruption (``tests/stages/corrupt.py``) keeps every identity of ``GEOMETRY.md`` true, so only the images tell.
"""

import shutil

import numpy as np
import pytest

from rp2build.config import VerifyConfig
from rp2build.io.samples import iter_sample_rows
from rp2build.stages import verify, verify_data
from tests.stages import corrupt
from tests.stages.samples_helpers import built, copy_out, shards


@pytest.fixture(scope="module")
def clean(synth_root, tmp_path_factory):
    return built(synth_root, tmp_path_factory)


def _segments(out):
    return [f"{s.parent.name}/{s.stem}" for s in shards(out)]


def _data_failures(out):
    report = verify.verify(VerifyConfig(out=str(out)))
    return report, {(where, check) for where, check, _ in report.failures if check.startswith("data")}


def test_the_clean_build_passes_every_data_check(clean):
    report, failed = _data_failures(clean)
    assert report.ok, report.text(clean)
    assert not failed
    for key in ("data: photometric, stored error / best perturbed", "data: off-road error at p_t + u_res / at p_t",
                "data: labelled road |height| p95 (m)", "data: road error warped / unwarped"):  # fmt: skip
        assert key in report.worst
    assert "data: LiDAR depth edges, best camera shift |m|" in report.worst
    # Measured: stored / best perturbed 0.989, off-road 0.42, road |height| p95 0.006 m, warped / unwarped 0.30,
    # LiDAR edges best camera shift 0.035 m.
    assert report.worst["data: photometric, stored error / best perturbed"][0] < 1.0
    assert report.worst["data: off-road error at p_t + u_res / at p_t"][0] < 0.6
    # The validation segment has no labels: its plane check is not checkable, and says so.
    assert [(w.split("/")[0], c) for w, c, _ in report.unchecked] == [("validation", "data_road_plane")]


CORRUPTIONS = {
    # name: (row change, the data check that must fail in every segment)
    "T x0.5": (corrupt.scale_translation(0.5), "data_photometric"),
    "principal point +20 px": (corrupt.shift_principal_point(20.0), "data_photometric"),
    "focal length x1.05": (corrupt.scale_focal(1.05), "data_photometric"),
    "camera yaw 1 deg": (corrupt.rotate_camera_yaw(1.0), "data_photometric"),
    # The crop's y0 = 64 raw rows, 32 stored rows after the 2x resize, left in the stored K.
    "crop offset forgotten": (corrupt.shift_principal_point(0.0, 32.0), "data_photometric"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_a_consistent_corruption_fails_naming_segment_and_check(name, clean, tmp_path):
    change, check = CORRUPTIONS[name]
    out = copy_out(clean, tmp_path / "out")
    for shard in shards(out):
        corrupt.rewrite_rows(shard, change)
    report, failed = _data_failures(out)
    for segment in _segments(out):
        assert (segment, check) in failed, (name, sorted(failed))
    # The identities still hold: it is the data checks that catch it.
    assert not {c for _, c, _ in report.failures} & {"homography", "plane", "residual_flow", "gamma"}
    text = report.text(out)
    assert f"{_segments(out)[0]}: {check}:" in text and "FAILED" in text


def test_the_unperturbed_baseline_goes_through_the_pluggable_warp(clean, tmp_path, monkeypatch):
    """Every compared error uses verify_data.WARP: a warp that ignores the geometry makes every error equal, so
    the segment is not checkable rather than passed or failed."""
    calls = []

    def identity_warp(image, geometry):
        calls.append(geometry)
        return image.copy()

    monkeypatch.setattr(verify_data, "WARP", identity_warp)
    report, failed = _data_failures(clean)
    assert calls and not any(c == "data_photometric" for _, c in failed)
    assert {c for _, c, _ in report.unchecked} >= {"data_photometric"}


def test_a_segment_without_texture_is_not_checkable_never_passed(clean, tmp_path):
    out = copy_out(clean, tmp_path / "out")
    shard = shards(out)[0]
    flat = corrupt._png(np.full((128, 240, 3), 128, np.uint8))

    def flatten(row):
        return {**row, "image_target": flat, "image_source": flat, "image_source_warped": flat}

    corrupt.rewrite_rows(shard, flatten)
    report, failed = _data_failures(out)
    segment = f"{shard.parent.name}/{shard.stem}"
    assert not {f for f in failed if f[0] == segment}
    unchecked = {(w, c) for w, c, _ in report.unchecked}
    assert (segment, "data_photometric") in unchecked and (segment, "data_offroad") in unchecked
    assert (segment, "data_lidar_edges") in unchecked
    sid = next(iter_sample_rows(shard, columns=["sample_id"]))["sample_id"]
    assert (sid, "data_warp") in unchecked
    assert "not checkable" in report.text(out)


def test_labelled_road_points_off_the_plane_fail(clean, tmp_path):
    out = copy_out(clean, tmp_path / "out")
    shard = [s for s in shards(out) if s.parent.name == "training"][0]

    def lift(row):
        label = np.asarray(row["gt_label"])
        h = np.asarray(row["gt_height_m"], np.float32).copy()
        h[np.isin(label, (18, 19))] += 0.2  # a plane 20 cm below the labelled road
        return {**row, "gt_height_m": h}

    corrupt.rewrite_rows(shard, lift)
    report = verify.verify(VerifyConfig(out=str(out), check_images=False))
    assert (f"training/{shard.stem}", "data_road_plane") in {(w, c) for w, c, _ in report.failures}


def test_data_checks_can_be_turned_off(clean, tmp_path):
    out = copy_out(clean, tmp_path / "out")
    for shard in shards(out):
        corrupt.rewrite_rows(shard, corrupt.scale_translation(0.5))
    report = verify.verify(VerifyConfig(out=str(out), check_data=False))
    assert not any(c.startswith("data") for _, c, _ in report.failures) and not report.unchecked
    shutil.rmtree(out)


@pytest.fixture(scope="module")
def pose_time_offset(synth_root, tmp_path_factory):
    """The clean build with the camera-time poses of every image taken 20 ms late (extract's poses.parquet
    rewritten, build-samples redone): at 10 m/s every pose is 0.2 m ahead along the trajectory; T and H stay the
    same to 1e-4 m, the LiDAR ground truth moves (GT depth at the same pixel off by a median 0.12-0.16 m)."""
    from rp2build.stages import build_samples
    from tests.stages.samples_helpers import build_config, staged

    out = copy_out(staged(synth_root, tmp_path_factory), tmp_path_factory.mktemp("offset") / "out")
    for unit in sorted((out / "extract").glob("*/*")):
        if unit.is_dir():
            corrupt.offset_pose_times(unit, 0.020)
    assert build_samples.run(build_config(out)) == 0
    return out


def _lidar_shifts(report):
    """Segment -> the camera shift (m) at which the LiDAR depth edges align best, from the failure messages."""
    return {where: float(msg.split("camera moved ")[1].split(" m")[0]) for where, check, msg in report.failures
            if check == "data_lidar_edges"}  # fmt: skip


def test_a_pose_time_offset_fails_the_lidar_edge_check(clean, pose_time_offset, capsys):
    clean_report, _ = _data_failures(clean)
    noise_m = clean_report.worst["data: LiDAR depth edges, best camera shift |m|"][0]
    report, failed = _data_failures(pose_time_offset)
    shifts = _lidar_shifts(report)
    with capsys.disabled():
        print(f"\nLiDAR edge check, best camera shift: clean build |shift| <= {noise_m:.3f} m; 20 ms pose-time "
              f"offset: {', '.join(f'{w.split(chr(47))[0]} {s:+.3f} m' for w, s in sorted(shifts.items()))} "
              f"(tolerance {VerifyConfig.lidar_shift_tol_m:g} m)")
    # Measured: clean 0.035 m (training) / 0.012 m (validation); offset +0.224 / +0.192 m (0.2 m expected).
    assert noise_m < VerifyConfig.lidar_shift_tol_m / 2
    for segment in _segments(pose_time_offset):
        assert (segment, "data_lidar_edges") in failed, sorted(failed)
        assert 0.12 < shifts[segment] < 0.35  # the sign and size of the offset: 20 ms at 10 m/s, camera ahead
    assert not {c for _, c, _ in report.failures} & {"homography", "plane", "residual_flow", "gamma"}
    assert f"{_segments(pose_time_offset)[0]}: data_lidar_edges:" in report.text(pose_time_offset)
