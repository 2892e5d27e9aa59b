"""``check-shards``: do the shards hold consistent, learnable geometry? Train, evaluate, compare, decide.

1. Geometry of the stored samples: the mean colour error ``|I_t(p) - I_s^w(p + u_res(gamma*))|`` at the
   ground-truth points of the validation split (stored resolution), with the stored gamma, with gamma = 0 (the
   homography alone) and with the sign of ``T`` flipped (broken poses). Consistent shards: off the road, the
   stored gamma beats both.
2. Train each network of ``models`` on ``train_split`` (:mod:`rp2build.train.trainer`).
3. Evaluate ``zero``, ``geometry`` and every network on ``val_split`` (held-out segments).
4. One side-by-side table (overall and per scene) in ``<out_dir>/report.md`` and ``report.json``.

Pass (exit 0) when: RPANet's height MAE (h < 1 m) and depth MAE (d < 30 m) are at least ``min_gain`` below the
zero baseline's, the photometric loss of every network fell during training (on the fixed probe batch, and
between the first and the last logged window), and the stored geometry passes step 1.

Run as ``python -m rp2build.train.check_shards --data OUT [--steps N ...]`` (or ``rp2build check-shards``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rp2build.config import build_config, config_as_dict
from rp2build.errors import Rp2Error
from rp2build.io.atomic import write_bytes, write_json
from rp2build.train import evaluate, trainer
from rp2build.train.config import CheckShardsConfig, EvalConfig, TrainConfig
from rp2build.train.dataset import ParallaxDataset, collate
from rp2build.train.losses import photometric_at_points


def flip_translation(row: dict[str, Any]) -> dict[str, Any]:
    """A copy of a shard row with the sign of ``T`` in ``target_from_source`` flipped (everything else kept)."""
    pose = np.asarray(row["target_from_source"], np.float64).reshape(4, 4).copy()
    pose[:3, 3] *= -1.0
    return {**row, "target_from_source": pose.ravel()}


#: Points with a stored |gamma| at least this are "off the road" in the geometry check.
OFF_ROAD_GAMMA = 0.02


def geometry_consistency(data: str | Path, split: str, scale: float = 1.0, limit: int = 0, batch_size: int = 4
                         ) -> dict[str, float]:  # fmt: skip
    """Mean colour error (0..1) at ground-truth points: stored gamma, gamma = 0, and stored gamma with ``-T``.

    Keys ``<case>`` over all points and ``<case>_off_road`` over points with ``|gamma*| >= OFF_ROAD_GAMMA``, where
    the residual flow is not zero and the three cases differ most. Computed at ``scale`` (1: the stored images).
    """
    cases = ("stored_gamma", "zero_gamma", "flipped_T")
    sums: dict[str, list[float]] = {k + s: [] for k in cases for s in ("", "_off_road")}
    for name, transform in (("stored_gamma", None), ("flipped_T", flip_translation)):
        ds = ParallaxDataset(data, split, scale, limit=limit, transform_rows=transform)
        for first in range(0, len(ds), batch_size):
            batch = collate([ds[i] for i in range(first, min(first + batch_size, len(ds)))])
            for suffix, g in (("", 0.0), ("_off_road", OFF_ROAD_GAMMA)):
                sums[name + suffix] += photometric_at_points(batch, min_abs_gamma=g).tolist()
                if name == "stored_gamma":
                    zeros = [np.zeros_like(p) for p in batch["points_gamma"]]
                    sums["zero_gamma" + suffix] += photometric_at_points(batch, zeros, min_abs_gamma=g).tolist()
    return {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in sums.items()}


def _log_windows(run_dir: Path) -> tuple[float | None, float | None]:
    lines = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines() if x.strip()]
    if not lines:
        return None, None
    k = max(1, len(lines) // 10)
    return float(np.mean([x["photo"] for x in lines[:k]])), float(np.mean([x["photo"] for x in lines[-k:]]))


def check(config: CheckShardsConfig) -> dict[str, Any]:
    """Run the whole check; returns the report (also written to ``<out_dir>/report.json`` and ``.md``)."""
    torch.set_num_threads(2)
    out_dir = Path(config.out_dir) if config.out_dir else Path(config.data) / "check_shards"
    eval_dir = out_dir / "eval"
    consistency = geometry_consistency(config.data, config.val_split, 1.0, config.limit_val)
    print("geometry of the stored samples, mean |I_t - I_s^w(p + u_res)| at ground-truth points (0..1): "
          + ", ".join(f"{k} {v:.4f}" for k, v in consistency.items()))  # fmt: skip

    training = {}
    for model in config.models:
        tc = TrainConfig(
            data=config.data, split=config.train_split, run_dir=str(out_dir / model), model=model,  # type: ignore[arg-type]
            scale=config.scale, steps=config.steps, batch_size=config.batch_size, seed=config.seed,
            progress=config.progress,
        )  # fmt: skip
        summary = trainer.train(tc)
        first, last = _log_windows(out_dir / model)
        training[model] = {
            "steps": summary["steps"],
            "seconds_this_run": summary["seconds_this_run"],
            "samples": summary["samples"],
            "probe_photo_start": summary["probe_start"]["photo"],
            "probe_photo_end": summary["probe_end"]["photo"],
            "log_photo_first": first,
            "log_photo_last": last,
            "probe_start": summary["probe_start"],
            "probe_end": summary["probe_end"],
        }
        print(f"{model}: photometric loss on the probe batch {summary['probe_start']['photo']:.4f} -> "
              f"{summary['probe_end']['photo']:.4f}; logged {first:.4f} -> {last:.4f}")  # fmt: skip

    reports = []
    for method in ("zero", "geometry"):
        reports.append(evaluate.evaluate(EvalConfig(
            data=config.data, split=config.val_split, method=method, out_dir=str(eval_dir), limit=config.limit_val,
            progress=config.progress)))  # type: ignore[arg-type]  # fmt: skip
    for model in config.models:
        reports.append(evaluate.evaluate(EvalConfig(
            data=config.data, split=config.val_split, checkpoint=str(out_dir / model / "last.pt"), name=model,
            out_dir=str(eval_dir), limit=config.limit_val, progress=config.progress)))  # fmt: skip
    by_name = {r["name"]: r for r in reports}

    checks = []
    zero = by_name["zero"]["overall"]
    if "rpanet" in by_name:
        rp = by_name["rpanet"]["overall"]
        for kind, key in (("height_mae_m", "h<1"), ("depth_mae_m", "d<30")):
            a, z = rp[kind].get(key), zero[kind].get(key)
            ok = a is not None and z is not None and a <= (1.0 - config.min_gain) * z
            checks.append({"check": f"rpanet {kind} {key} <= (1 - {config.min_gain:g}) x zero", "rpanet": a,
                           "zero": z, "ok": bool(ok)})  # fmt: skip
    for model, t in training.items():
        ok = t["probe_photo_end"] < t["probe_photo_start"] and (
            t["log_photo_first"] is None or t["log_photo_last"] < t["log_photo_first"])
        checks.append({"check": f"{model}: the photometric loss falls", "start": t["probe_photo_start"],
                       "end": t["probe_photo_end"], "ok": bool(ok)})  # fmt: skip
    off = {k: consistency[f"{k}_off_road"] for k in ("stored_gamma", "zero_gamma", "flipped_T")}
    ok = off["stored_gamma"] < min(off["zero_gamma"], off["flipped_T"])
    checks.append({"check": "stored gamma explains the images off the road better than gamma = 0 or flipped T",
                   **consistency, "ok": bool(ok)})  # fmt: skip

    report = {
        "config": config_as_dict(config),
        "geometry_consistency": consistency,
        "training": training,
        "evaluation": reports,
        "checks": checks,
        "ok": all(c["ok"] for c in checks),
    }
    write_json(out_dir / "report.json", evaluate._json_ready(report))
    write_bytes(out_dir / "report.md", markdown(report).encode())
    header, rows = evaluate.table_rows(reports)
    print(evaluate.text_table(header, rows), end="")
    for c in checks:
        print(("PASS " if c["ok"] else "FAIL ") + c["check"])
    print(f"wrote {out_dir / 'report.md'}")
    return report


def markdown(report: dict[str, Any]) -> str:
    """The report as Markdown: the tables of :func:`rp2build.train.evaluate.markdown_report` and the checks."""
    cfg = report["config"]
    parts = [
        "# check-shards\n",
        f"Data `{cfg['data']}`: trained on `{cfg['train_split']}` for {cfg['steps']} steps (batch {cfg['batch_size']}, "
        f"scale {cfg['scale']}, seed {cfg['seed']}), evaluated on `{cfg['val_split']}`.\n",
        "## Stored geometry\n",
        "Mean |I_t(p) - I_s^w(p + u_res(gamma))| (0..1, RGB, stored resolution) at the ground-truth points of the "
        f"validation split; off the road: |gamma| >= {OFF_ROAD_GAMMA}:\n",
        evaluate.markdown_table(["points", "stored gamma", "gamma = 0", "stored gamma, T flipped"], [
            [label, *(f"{report['geometry_consistency'][k + suffix]:.4f}"
                      for k in ("stored_gamma", "zero_gamma", "flipped_T"))]
            for label, suffix in (("all", ""), ("off the road", "_off_road"))]),
        "## Training\n",
        evaluate.markdown_table(
            ["model", "steps", "seconds", "probe photo start", "probe photo end", "logged photo first", "last"],
            [[m, str(t["steps"]), f"{t['seconds_this_run']:.0f}", f"{t['probe_photo_start']:.4f}",
              f"{t['probe_photo_end']:.4f}", f"{t['log_photo_first']:.4f}", f"{t['log_photo_last']:.4f}"]
             for m, t in report["training"].items()]),
        evaluate.markdown_report(report["evaluation"]).replace("# Evaluation on", "## Evaluation on", 1),
        "## Checks\n",
        "".join(("- PASS " if c["ok"] else "- FAIL ") + c["check"] + "\n" for c in report["checks"]),
    ]  # fmt: skip
    return "\n".join(parts)


def run(config: CheckShardsConfig) -> int:
    """The ``check-shards`` command; 0 when every check passes, 1 otherwise."""
    return 0 if check(config)["ok"] else 1


def _parser() -> argparse.ArgumentParser:
    """Options from the fields of :class:`CheckShardsConfig` (as the ``rp2build`` CLI builds them)."""
    parser = argparse.ArgumentParser(prog="python -m rp2build.train.check_shards", description=__doc__.splitlines()[0])
    hints = typing.get_type_hints(CheckShardsConfig)
    for f in dataclasses.fields(CheckShardsConfig):
        tp = hints[f.name]
        kwargs: dict[str, Any] = {"dest": f.name, "default": None, "help": f.metadata.get("help", "")}
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kwargs.update(nargs="*", type=typing.get_args(tp)[0])
        else:
            kwargs["type"] = tp
        parser.add_argument(f"--{f.name.replace('_', '-')}", **kwargs)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    ns = vars(_parser().parse_args(argv))
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in ns.items() if v is not None}
    try:
        return run(build_config(CheckShardsConfig, values))
    except Rp2Error as exc:
        print(f"check-shards: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
