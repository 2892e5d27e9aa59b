import json

from rp2build.train import check_shards
from rp2build.train.config import CheckShardsConfig


def test_check_shards_runs_end_to_end_and_reports(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "check"
    code = check_shards.main(["--data", str(tiny_dataset), "--out-dir", str(out), "--steps", "3", "--batch-size", "2",
                              "--scale", "0.5", "--models", "rpanet", "--no-progress"])  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    assert code == (0 if report["ok"] else 1)
    names = [r["name"] for r in report["evaluation"]]
    assert names == ["zero", "geometry", "rpanet"]
    checks = {c["check"]: c["ok"] for c in report["checks"]}
    assert checks["stored gamma explains the images off the road better than gamma = 0 or flipped T"]
    assert any(k.startswith("rpanet height_mae_m h<1") for k in checks)
    c = report["geometry_consistency"]
    assert c["stored_gamma"] < c["zero_gamma"] and c["stored_gamma"] < c["flipped_T"]
    assert c["stored_gamma_off_road"] < c["zero_gamma_off_road"] < c["flipped_T_off_road"] + 1.0
    md = (out / "report.md").read_text()
    assert "| rpanet |" in md and "## Checks" in md
    assert "PASS stored gamma explains" in capsys.readouterr().out


def test_config_of_the_command_line():
    cfg = check_shards.build_config(CheckShardsConfig, {"data": "d", "models": ("gammanet",)})
    assert cfg.models == ("gammanet",) and cfg.steps == 600
