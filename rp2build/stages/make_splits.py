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
from collections import Counter
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from rp2build import __version__
from rp2build.config import MakeSplitsConfig, config_as_dict
from rp2build.errors import StageError
from rp2build.io.atomic import MARKER, read_json, write_bytes, write_json
from rp2build.scenes import SCENES, SegmentFeatures, classify_scene

#: Manifest name of each Waymo split folder.
MANIFEST_OF_SPLIT = {"training": "train", "validation": "val", "testing": "test"}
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
    failed = []
    for stage in STAGES:
        for f in sorted((out / stage / "_failed").glob("*.json")):
            rec = read_json(f)
            failed.append({k: rec.get(k) for k in ("stage", "split", "segment", "error", "type")})
    return failed


def _count_skips(markers: dict[tuple[str, str], dict[str, Any]], into: Counter, per_segment: dict) -> None:
    for key, info in markers.items():
        for reason, n in (info.get("skipped") or {}).items():
            into[reason] += int(n)
            per_segment.setdefault(key, Counter())[reason] += int(n)


def run(config: MakeSplitsConfig) -> int:
    """Write the manifests and ``dataset.json`` of ``config.out``; returns 1 when some segment failed."""
    from schemas import SCHEMA_VERSION

    out = Path(config.out)
    extract_done = _markers(out, "extract")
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
        if extract_done[(split, seg)].get("source"):  # what the source found out (MCAP: base height, ...)
            segments[seg]["source"] = extract_done[(split, seg)]["source"]
        provenance[seg] = info.get("input", {})

    manifests: dict[str, list[str]] = {}
    for split, name in MANIFEST_OF_SPLIT.items():
        if any(sp == split for sp, _ in extract_done) or (out / "samples" / split).is_dir():
            manifests[name] = []
            for scene in SCENES:
                manifests[f"{name}_{scene}"] = []
    sample_counts: dict[str, Counter] = {}
    for split, name in MANIFEST_OF_SPLIT.items():
        shard_dir = out / "samples" / split
        for shard in sorted(shard_dir.glob("*.parquet")) if shard_dir.is_dir() else []:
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
        write_bytes(out / "splits" / f"{name}.jsonl", "".join(line + "\n" for line in lines).encode())

    skipped: Counter = Counter()
    per_segment: dict[tuple[str, str], Counter] = {}
    for stage in STAGES:
        _count_skips(_markers(out, stage), skipped, per_segment)
    for (_split, seg), c in per_segment.items():
        if seg in segments:
            segments[seg]["skipped"] = dict(sorted(c.items()))
    failed = _failures(out)

    configs = {}
    for stage in (*STAGES, "make_splits"):
        path = out / stage / "_CONFIG.json"
        if path.is_file():
            configs[stage] = read_json(path)
    configs["make_splits"] = config_as_dict(config)
    segment_counts: dict[str, Counter] = {}
    for (split, _seg), scene in scene_of.items():
        segment_counts.setdefault(MANIFEST_OF_SPLIT[split], Counter())[scene] += 1
    dataset = {
        "package": "rp2build",
        "package_version": __version__,
        "schema_version": SCHEMA_VERSION,
        "config": configs,
        "input": {"root": configs.get("extract", {}).get("input"), "segments": provenance},
        "counts": {
            "samples": {k: dict(sorted(v.items())) for k, v in sorted(sample_counts.items())},
            "samples_total": sum(sum(v.values()) for v in sample_counts.values()),
            "segments": {k: dict(sorted(v.items())) for k, v in sorted(segment_counts.items())},
            "skipped": dict(sorted(skipped.items())),
            "failed_segments": len(failed),
        },
        "segments": dict(sorted(segments.items())),
        "failed": failed,
        "manifests": {name: len(lines) for name, lines in sorted(manifests.items())},
    }
    write_json(out / "dataset.json", dataset)
    write_json(out / "make_splits" / "_CONFIG.json", config_as_dict(config))
    return 1 if failed else 0
