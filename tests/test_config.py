import dataclasses
from pathlib import Path

import pytest

from rp2build import cli
from rp2build.config import (
    DEFAULT_PIPELINE,
    BuildSamplesConfig,
    ExtractConfig,
    FitPlanesConfig,
    MakeSplitsConfig,
    SamplingConfig,
    build_config,
    config_as_dict,
    load_pipeline,
)
from rp2build.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def test_every_pipeline_file_loads_into_the_stage_configs():
    from rp2build.stages.pipeline import RunConfig, stage_configs

    for path in sorted((ROOT / "pipelines").glob("*.toml")):
        configs = stage_configs(RunConfig(input="in", out="out", config=str(path)))
        assert set(configs) == {"extract", "fit_planes", "build_samples", "make_splits"}
        assert configs["extract"].input == "in"
        assert all(c.out == "out" for c in configs.values())


def test_paper_pipeline_has_the_papers_settings():
    pipeline = load_pipeline(DEFAULT_PIPELINE)
    sampling = build_config(SamplingConfig, pipeline["sampling"])
    assert (sampling.source_offset, sampling.pairs_training, sampling.pairs_validation) == (1, 16, 7)
    build = build_config(BuildSamplesConfig, {**pipeline["build_samples"], "out": "o"})
    assert build.crop == (0, 256, 1920, 1024) and build.resize == (960, 512) and build.interpolation == "lanczos"


def test_unknown_key_wrong_type_and_missing_key_are_errors():
    with pytest.raises(ConfigError, match="unknown key"):
        build_config(FitPlanesConfig, {"out": "o", "ransac_distanse_m": 0.1})
    with pytest.raises(ConfigError, match="expected a number"):
        build_config(FitPlanesConfig, {"out": "o", "ransac_distance_m": "far"})
    with pytest.raises(ConfigError, match="expected an integer"):
        build_config(SamplingConfig, {"source_offset": 1.5})
    with pytest.raises(ConfigError, match="missing required key 'out'"):
        build_config(FitPlanesConfig, {})
    with pytest.raises(ConfigError, match="expected 2 values"):
        build_config(FitPlanesConfig, {"out": "o", "ahead_m": [1.0, 2.0, 3.0]})
    with pytest.raises(ConfigError, match="expected one of"):
        build_config(BuildSamplesConfig, {"out": "o", "plane": "guess"})


def test_config_round_trips_through_plain_data():
    cfg = build_config(ExtractConfig, {"input": "i", "out": "o", "sampling": {"cameras": [1, 2]}})
    again = build_config(ExtractConfig, config_as_dict(cfg))
    assert again == cfg and again.sampling.cameras == (1, 2)


def test_cli_options_override_the_pipeline_table(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[fit_planes]\nlateral_m = 4.0\nseed = 3\n[scenes]\nhighway_min_speed_mps = 20.0\n')
    cfg = cli.config_from_argv("fit-planes", ["--out", "o", "--config", str(toml), "--seed", "5"])
    assert (cfg.lateral_m, cfg.seed, cfg.out) == (4.0, 5, "o")
    ms = cli.config_from_argv("make-splits", ["--out", "o", "--config", str(toml)])
    assert isinstance(ms, MakeSplitsConfig) and ms.scenes.highway_min_speed_mps == 20.0
    ex = cli.config_from_argv("extract", ["--input", "i", "--out", "o", "--cameras", "1", "3"])
    assert ex.sampling.cameras == (1, 3)


def test_cli_reports_errors_in_one_line(tmp_path, capsys):
    status = cli.main(["fit-planes", "--out", "o", "--config", str(tmp_path / "missing.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 1 and len(err) == 1 and "missing.toml" in err[0] and err[0].startswith("rp2build fit-planes:")


def test_cli_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0 and "rp2build" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and all(name in out for name in cli.COMMANDS)


def test_every_config_field_has_help():
    for cls in (SamplingConfig, ExtractConfig, FitPlanesConfig, BuildSamplesConfig, MakeSplitsConfig):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help"
