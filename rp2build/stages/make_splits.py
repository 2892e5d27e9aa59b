"""``rp2build make-splits``: split manifests, the scene of every segment, and ``OUT/dataset.json``.

Reads what the earlier stages left (``extract/<split>/<segment>/segment.json`` for the scene features, the
sample shards for the rows, every stage's markers, ``_CONFIG.json`` and ``_failed/``) and writes, atomically:

- ``OUT/splits/<name>.jsonl`` for ``train`` / ``val`` (``test`` when the testing split was built) and for each scene
  ``<name>_<scene>``: one ``{"sample_id", "shard", "row"}`` a line, in shard order; every manifest exists, even empty;
- ``OUT/dataset.json``: resolved configs, package and schema versions, input provenance, per-segment scene
  decisions with their features, counts per split, scene and skip reason, and the failed segments with errors.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from rp2build import __version__
from rp2build.config import MakeSplitsConfig, config_as_dict
from rp2build.errors import StageError
from rp2build.io.atomic import MARKER, read_json, write_bytes, write_json
from rp2build.io.manifest import MANIFEST_OF_SPLIT
from rp2build.scenes import SCENES, SegmentFeatures, classify_scene

STAGES = ("extract", "fit_planes", "build_samples")


def _segment_dirs(out: Path, stage: str) -> list[tuple[str, str, Path]]:
    root = out / stage
    found = []
    for split in MANIFEST_OF_SPLIT:
        for d in sorted((root / split).glob("*")) if (root / split).is_dir() else []:
            if d.is_dir():
                found.append((split, d.name, d))
    return found


def _markers(out: Path, stage: str) -> dict[tuple[str, str], dict[str, Any]]:
    return {(sp, seg): read_json(d / MARKER) for sp, seg, d in _segment_dirs(out, stage) if (d / MARKER).is_file()}


def _failures(out: Path) -> list[dict[str, Any]]:
    """One record per failed segment, under the first stage where it failed, with the file that caused it."""
    failed: dict[tuple[str, str], dict[str, Any]] = {}
    for stage in STAGES:
        for f in sorted((out / stage / "_failed").glob("*.json")):
            rec = read_json(f)
            key = (rec.get("split"), rec.get("segment"))
            if key not in failed:
                failed[key] = {k: rec.get(k) for k in ("stage", "split", "segment", "error", "type", "file")}
    return list(failed.values())


def _stage_configs(markers_of: dict[str, dict[tuple[str, str], dict[str, Any]]]) -> dict[str, Any]:
    """The config each stage's outputs were made with, from their markers' provenance (not the last command):
    the one config when every unit agrees, else ``{"mixed": [{"config", "segments"}, ...]}``."""
    configs: dict[str, Any] = {}
    for stage, markers in markers_of.items():
        groups: dict[str, dict[str, Any]] = {}
        for (split, seg), info in sorted(markers.items()):
            prov = info.get("provenance") or {}
            if "config" not in prov:
                continue
            key = json.dumps(prov["config"], sort_keys=True)
            groups.setdefault(key, {"config": prov["config"], "segments": []})["segments"].append(f"{split}/{seg}")
        if len(groups) == 1:
            configs[stage] = next(iter(groups.values()))["config"]
        elif groups:
            configs[stage] = {"mixed": sorted(groups.values(), key=lambda g: g["segments"][0])}
    return configs


def _stale(out: Path) -> list[dict[str, Any]]:
    """What lies in ``OUT/_stale`` (outputs of segments no longer in the input, set aside by extract)."""
    root = out / "_stale"
    found = []
    for d in sorted(root.glob("*/*")) if root.is_dir() else []:
        if d.is_dir():
            found.append({"split": d.parent.name, "segment": d.name, "outputs": sorted(p.name for p in d.iterdir()),
                          "reason": "no longer in the input"})  # fmt: skip
    return found


def _count_skips(markers: dict[tuple[str, str], dict[str, Any]], into: Counter, per_segment: dict) -> None:
    for key, info in markers.items():
        for reason, n in (info.get("skipped") or {}).items():
            into[reason] += int(n)
            per_segment.setdefault(key, Counter())[reason] += int(n)


def _shutter_and_projection(out: Path, segments: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per segment (into ``segments``): the shutter model each camera's samples used (build-samples marker) and
    the ``lidar_camera_projection`` self-check (extract marker). Returns the dataset-level counts."""
    models: dict[str, Counter] = {}
    invalid: Counter = Counter()
    for (_split, seg), info in _markers(out, "build_samples").items():
        if seg not in segments:
            continue
        segments[seg]["shutter"] = info.get("shutter") or {}
        if info.get("shutter_invalid_assumed_global"):
            segments[seg]["shutter_invalid_assumed_global"] = info["shutter_invalid_assumed_global"]
        for cam, per_model in (info.get("shutter") or {}).items():
            models.setdefault(cam, Counter()).update(per_model)
        invalid.update(info.get("shutter_invalid_assumed_global") or {})
    checks: Counter = Counter()
    for (_split, seg), info in _markers(out, "extract").items():
        check = info.get("projection_check")
        if seg in segments and check is not None:
            segments[seg]["projection_check"] = check
        checks[(check or {}).get("status", "absent")] += 1
    return {
        "shutter_models": {cam: dict(sorted(c.items())) for cam, c in sorted(models.items())},
        "shutter_invalid_assumed_global": dict(sorted(invalid.items())),
        "projection_check": dict(sorted(checks.items())),
    }
def _shard_standing(extract_done: dict, built: dict, split: str, segment: str) -> str | None:
    """Why a shard must stay out of the manifests (None: it stands): no completed build-samples unit, or one
    made from an extract output that is no longer the current one."""
    marker = built.get((split, segment))
    if marker is None:
        return "no completed build-samples unit (unfinished or invalidated)"
    if (split, segment) not in extract_done:
        return "its segment has no completed extract unit (failed or no longer in the input)"
    made_from = ((marker.get("provenance") or {}).get("inputs") or {}).get("extract")
    now = (extract_done[(split, segment)].get("provenance") or {}).get("key")
    if made_from is not None and now is not None and made_from != now:
        return "made from an older extract output (rerun build-samples)"
    return None


def run(config: MakeSplitsConfig) -> int:
    """Write the manifests and ``dataset.json`` of ``config.out``; returns 1 when some segment failed."""
    from rp2build.schemas import SCHEMA_VERSION

    out = Path(config.out)
    extract_done = _markers(out, "extract")
    built = _markers(out, "build_samples")
    if not extract_done and not (out / "extract" / "_failed").is_dir():
        raise StageError(f"{out}: no extracted segment found (run 'rp2build extract' first)")

    segments: dict[str, dict[str, Any]] = {}
    scene_of: dict[tuple[str, str], str] = {}
    provenance: dict[str, Any] = {}
    for split, seg in sorted(extract_done):
        info = read_json(out / "extract" / split / seg / "segment.json")
        features = SegmentFeatures.from_dict(info["features"])
        scene, reason = classify_scene(features, config.scenes)
        scene_of[(split, seg)] = scene
        segments[seg] = {"split": split, "scene": scene, "scene_rule": reason, "features": features.as_dict()}
        files = ((extract_done[(split, seg)].get("provenance") or {}).get("inputs") or {}).get("files")
        provenance[seg] = files if files is not None else info.get("input", {})
        if extract_done[(split, seg)].get("source"):  # what the source found out (MCAP: base height, ...)
            segments[seg]["source"] = extract_done[(split, seg)]["source"]

    manifests: dict[str, list[str]] = {}
    for split, name in MANIFEST_OF_SPLIT.items():
        if any(sp == split for sp, _ in extract_done) or (out / "samples" / split).is_dir():
            manifests[name] = []
            for scene in SCENES:
                manifests[f"{name}_{scene}"] = []
    sample_counts: dict[str, Counter] = {}
    left_out: list[dict[str, Any]] = []
    for split, name in MANIFEST_OF_SPLIT.items():
        shard_dir = out / "samples" / split
        for shard in sorted(shard_dir.glob("*.parquet")) if shard_dir.is_dir() else []:
            reason = _shard_standing(extract_done, built, split, shard.stem)
            if reason:
                left_out.append({"shard": shard.relative_to(out).as_posix(), "reason": reason})
                print(f"rp2build make-splits: {shard.relative_to(out).as_posix()}: left out of the manifests: "
                      f"{reason}", file=sys.stderr)  # fmt: skip
                continue
            table = pq.read_table(shard, columns=["sample_id", "segment", "split", "scene"])
            rel = shard.relative_to(out).as_posix()
            for row, (sid, seg, sp, scene) in enumerate(
                zip(*(table.column(c).to_pylist() for c in ("sample_id", "segment", "split", "scene")), strict=True)
            ):
                expected = scene_of.get((split, seg))
                if sp != split or expected is None:
                    raise StageError(f"{rel} row {row}: sample {sid} of segment {seg} has no extracted segment")
                if scene != expected:
                    raise StageError(
                        f"{rel} row {row}: scene {scene!r} but the scene rules give {expected!r}; "
                        "rebuild the samples with the same [scenes] table"
                    )
                line = json.dumps({"sample_id": sid, "shard": rel, "row": row}, sort_keys=True)
                manifests[name].append(line)
                manifests[f"{name}_{scene}"].append(line)
                sample_counts.setdefault(name, Counter())[scene] += 1
                segments[seg]["samples"] = segments[seg].get("samples", 0) + 1

    for name, lines in manifests.items():
        write_bytes(out / "splits" / f"{name}.jsonl", "".join(line + "\n" for line in lines).encode(),
                    if_changed=True)  # fmt: skip

    skipped: Counter = Counter()
    per_segment: dict[tuple[str, str], Counter] = {}
    for stage in STAGES:
        _count_skips(_markers(out, stage), skipped, per_segment)
    for (_split, seg), c in per_segment.items():
        if seg in segments:
            segments[seg]["skipped"] = dict(sorted(c.items()))
    for (_split, seg), info in _markers(out, "build_samples").items():
        if seg in segments and info.get("bad_frames"):  # damaged images: file, camera, timestamp, problem
            segments[seg]["bad_frames"] = info["bad_frames"]
    failed = _failures(out)
    shutter = _shutter_and_projection(out, segments)
    # Labelled boxes (issue 13): segments with and without them (and why), where box velocities came from.
    boxes: Counter = Counter()
    for (_split, seg), info in extract_done.items():
        b = info.get("boxes") or {"status": "absent", "reason": "extracted_without_boxes"}
        if b.get("status") == "present":
            boxes["segments_with_boxes"] += 1
            for source, n in (b.get("velocity") or {}).items():
                boxes[f"velocity_{source}"] += int(n)
        else:
            boxes[f"segments_without_boxes:{b.get('reason')}"] += 1
        if seg in segments:
            segments[seg]["boxes"] = b

    # What the shards are: each stage's config from the markers of the units they were made from.
    standing = {k: m for k, m in built.items() if _shard_standing(extract_done, built, *k) is None}
    planes = {k: m for k, m in _markers(out, "fit_planes").items() if k in extract_done}
    configs = _stage_configs({"extract": extract_done, "fit_planes": planes, "build_samples": standing})
    configs["make_splits"] = config_as_dict(config)
    roots = {str(((m.get("provenance") or {}).get("inputs") or {}).get("root")) for m in extract_done.values()}
    if len(roots) == 1 and "None" not in roots:
        input_root: Any = roots.pop()
    else:
        cfg_path = out / "extract" / "_CONFIG.json"
        input_root = read_json(cfg_path).get("input") if cfg_path.is_file() else None
    segment_counts: dict[str, Counter] = {}
    for (split, _seg), scene in scene_of.items():
        segment_counts.setdefault(MANIFEST_OF_SPLIT[split], Counter())[scene] += 1
    dataset = {
        "package": "rp2build",
        "package_version": __version__,
        "schema_version": SCHEMA_VERSION,
        "config": configs,
        "input": {"root": input_root, "segments": provenance},
        "counts": {
            "samples": {k: dict(sorted(v.items())) for k, v in sorted(sample_counts.items())},
            "samples_total": sum(sum(v.values()) for v in sample_counts.values()),
            "segments": {k: dict(sorted(v.items())) for k, v in sorted(segment_counts.items())},
            "skipped": dict(sorted(skipped.items())),
            "failed_segments": len(failed),
            **shutter,
            "boxes": dict(sorted(boxes.items())),
        },
        "segments": dict(sorted(segments.items())),
        "failed": failed,
        "manifests": {name: len(lines) for name, lines in sorted(manifests.items())},
        "left_out": left_out,
        "stale": _stale(out),
    }
    write_json(out / "dataset.json", dataset, if_changed=True)
    write_json(out / "make_splits" / "_CONFIG.json", config_as_dict(config), if_changed=True)
    return 1 if failed else 0
