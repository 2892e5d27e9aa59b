"""Consistently corrupted copies of a built dataset, for ``check-shards``' geometry-sensitive learned test.

A consistent corruption changes one stored geometric quantity and rebuilds everything that depends on it, as a
build with that wrong value would: the identities of ``docs/geometry.md`` still hold, only the images disagree.

- ``T x f`` (:func:`scale_translation`): ``T' = f T``, ``d_s' = d_t - n_t . T'`` (the source plane moved with it),
  ``H' = K (R + T' n_s^T / d_s') K^-1`` rebuilt, ``I_s^w`` re-warped from the stored ``image_source`` with ``H'``;
  the LiDAR ground truth (target time) is unchanged.
- ``cx + du`` (:func:`shift_principal_point`): ``K'`` with the principal point moved by ``du`` pixels in ``u``,
  ``H'`` rebuilt with ``K'``, ``I_s^w`` re-warped; the ground-truth points are the LiDAR points projected with
  ``K'``: ``u' = u + du`` (points that leave the image are dropped); depth, height and gamma stay (the plane is
  in the camera frame, which does not change).

Convention: the re-warp is ``cv2.warpPerspective`` with ``INTER_LINEAR`` and a black border,
``I_s^w(p) = I_s(H^-1 p)``, pixel centres at integers; the clean build's own warp may differ (anti-aliasing,
rolling shutter), so the learned test compares the corrupted copies with a *clean copy* re-warped the same way
(:data:`CLEAN`), and only the geometry differs between the compared datasets.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rp2build.errors import InputError
from rp2build.geometry.parallax import road_homography
from rp2build.io.atomic import write_json
from rp2build.io.samples import decode_image, encode_image, iter_sample_rows, write_shard


@dataclass(frozen=True)
class Corruption:
    """One consistent corruption: ``translation_scale`` multiplies ``T``; ``principal_shift_px`` moves ``c_u``."""

    name: str
    translation_scale: float = 1.0
    principal_shift_px: float = 0.0


#: The clean copy (re-warped by the same code as the corruptions, nothing changed).
CLEAN = Corruption("clean")
#: The corruptions of issue 15 (T x0.5, principal point +20 px) and their mirrors (T x2, -20 px), so that a
#: dataset that is itself off by one of them loses against the copy that undoes it.
CORRUPTIONS: dict[str, Corruption] = {
    c.name: c
    for c in (
        Corruption("T_x0.5", translation_scale=0.5),
        Corruption("T_x2", translation_scale=2.0),
        Corruption("cx_+20px", principal_shift_px=20.0),
        Corruption("cx_-20px", principal_shift_px=-20.0),
    )
}


def _rewarped(row: dict[str, Any], K: np.ndarray, R: np.ndarray, T: np.ndarray, n_s: np.ndarray, d_s: float
              ) -> tuple[np.ndarray, bytes]:  # fmt: skip
    """``(H, image_source_warped bytes)`` of a row for the given geometry (module convention)."""
    H = road_homography(K, K, R, T, n_s, d_s)
    source = decode_image(row["image_source"])
    width, height = int(row["width"]), int(row["height"])
    warped = cv2.warpPerspective(source, H, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0)  # fmt: skip
    return H, encode_image(warped, str(row["image_format"]))


def corrupt_row(row: dict[str, Any], corruption: Corruption) -> dict[str, Any]:
    """A copy of one full shard row with ``corruption`` applied consistently (see the module docstring)."""
    pose = np.asarray(row["target_from_source"], np.float64).reshape(4, 4).copy()
    K = np.asarray(row["intrinsics"], np.float64).reshape(3, 3).copy()
    n_s = np.asarray(row["plane_normal_source"], np.float64)
    n_t = np.asarray(row["plane_normal_target"], np.float64)
    d_t = float(row["camera_height_target_m"])
    d_s = float(row["camera_height_source_m"])
    out = dict(row)
    if corruption.translation_scale != 1.0:
        pose[:3, 3] *= corruption.translation_scale
        d_s = d_t - float(n_t @ pose[:3, 3])
        out["target_from_source"] = pose.ravel().tolist()
        out["camera_height_source_m"] = d_s
    if corruption.principal_shift_px != 0.0:
        K[0, 2] += corruption.principal_shift_px
        out["intrinsics"] = K.ravel().tolist()
        u = np.asarray(row["gt_u_px"], np.float64) + corruption.principal_shift_px
        keep = (u >= -0.5) & (u < int(row["width"]) - 0.5)
        for name in ("gt_v_px", "gt_depth_m", "gt_height_m", "gt_gamma", "gt_label"):
            if row.get(name) is not None:
                out[name] = np.asarray(row[name])[keep]
        out["gt_u_px"] = u[keep].astype(np.float32)
    H, warped = _rewarped(row, K, pose[:3, :3], pose[:3, 3], n_s, d_s)
    out["homography"] = H.ravel().tolist()
    out["image_source_warped"] = warped
    return out


def corrupted_copy(data: str | Path, out: str | Path, corruption: Corruption) -> Path:
    """Write a copy of the dataset ``data`` with every shard row corrupted; manifests and ``dataset.json`` copied.

    Rows keep their shard and position, so the split manifests stay valid. A finished copy (``out/.done`` naming
    the same corruption and the same source files: path, size and modification time of every shard and manifest)
    is reused; anything else is rewritten.

    Raises:
        InputError: ``data`` has no ``samples/`` or no ``splits/``.
    """
    data, out = Path(data), Path(out)
    shards = sorted((data / "samples").rglob("*.parquet"))
    if not shards or not (data / "splits").is_dir():
        raise InputError("no samples/*.parquet or no splits/ to copy", path=str(data))
    sources = [[p.relative_to(data).as_posix(), p.stat().st_size, p.stat().st_mtime_ns]
               for p in [*shards, *sorted((data / "splits").glob("*.jsonl"))]]  # fmt: skip
    stamp = {"corruption": corruption.name, "source": str(data), "files": sources}
    marker = out / ".done"
    if marker.is_file() and json.loads(marker.read_text()) == stamp:
        return out
    marker.unlink(missing_ok=True)
    for shard in shards:
        rel = shard.relative_to(data)
        new = [corrupt_row(r, corruption) for r in iter_sample_rows(shard)]
        write_shard(out / rel, new, row_group_mb=1.0)
    if (out / "splits").exists():
        shutil.rmtree(out / "splits")
    shutil.copytree(data / "splits", out / "splits")
    if (data / "dataset.json").is_file():
        shutil.copy2(data / "dataset.json", out / "dataset.json")
    write_json(marker, stamp)
    return out
