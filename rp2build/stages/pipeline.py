"""``rp2build run``: extract, fit-planes, build-samples and make-splits in order, from one pipeline file."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rp2build.config import (
    DEFAULT_PIPELINE,
    BuildSamplesConfig,
    ExtractConfig,
    FitPlanesConfig,
    MakeSplitsConfig,
    build_config,
    load_pipeline,
)

_SHARED = ("sampling", "scenes")


@dataclass(frozen=True)
class RunConfig:
    """``rp2build run``: every stage of a build, each configured by its table of ``config``."""

    input: str = field(metadata={"help": "Waymo v2 root (<root>/<split>/<component>/<segment>.parquet)"})
    out: str = field(metadata={"help": "output folder of the build"})
    config: str = field(
        default=str(DEFAULT_PIPELINE), metadata={"help": "pipeline TOML file (pipelines/rp2_waymo.toml: the paper)"}
    )


def stage_configs(config: RunConfig) -> dict[str, Any]:
    """The typed config of each stage, resolved from the pipeline file, in run order."""
    pipeline = load_pipeline(config.config)
    unknown = sorted(set(pipeline) - {"extract", "fit_planes", "build_samples", "make_splits", "verify", *_SHARED})
    if unknown:
        from rp2build.errors import ConfigError

        raise ConfigError(f"config file {config.config}: unknown table(s) {unknown}")

    def section(name: str, cls: type, **fixed: Any) -> Any:
        values: dict[str, Any] = dict(pipeline.get(name, {}))
        fields = cls.__dataclass_fields__
        for shared in _SHARED:
            if shared in fields and shared in pipeline:
                values[shared] = pipeline[shared]
        values.update(fixed)
        return build_config(cls, values, where=name)

    return {
        "extract": section("extract", ExtractConfig, input=config.input, out=config.out),
        "fit_planes": section("fit_planes", FitPlanesConfig, out=config.out),
        "build_samples": section("build_samples", BuildSamplesConfig, out=config.out),
        "make_splits": section("make_splits", MakeSplitsConfig, out=config.out),
    }


def run(config: RunConfig) -> int:
    """Run the four stages; a failed segment does not stop the others. Returns the worst exit status."""
    from rp2build.stages import build_samples, extract, fit_planes, make_splits

    runners = {"extract": extract.run, "fit_planes": fit_planes.run,
               "build_samples": build_samples.run, "make_splits": make_splits.run}  # fmt: skip
    status = 0
    for name, cfg in stage_configs(config).items():
        status = max(status, runners[name](cfg))
    return status
