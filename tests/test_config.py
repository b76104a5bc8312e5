"""Config: one leaf source of every setting, YAML or JSON, --set overrides, validated at load."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from treeloc.cli import app
from treeloc.config import SliceConfig, TreelocConfig, load_config
from treeloc.errors import InputError

runner = CliRunner()


def test_defaults_are_the_papers() -> None:
    cfg = load_config(None)
    assert cfg == TreelocConfig()
    assert cfg.slices.slice_width_m == 0.2 == cfg.segmentation.slice_width_m


def test_yaml_and_json_files_and_overrides(tmp_path: Path) -> None:
    y = tmp_path / "c.yaml"
    y.write_text("segmentation:\n  gap_min_m: 0.8\nlocalisation:\n  p_turn: 0.02\n")
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"segmentation": {"gap_min_m": 0.8}, "localisation": {"p_turn": 0.02}}))
    a, b = load_config(y), load_config(j)
    assert a == b and a.segmentation.gap_min_m == 0.8 and a.localisation.p_turn == 0.02
    c = load_config(y, ["segmentation.gap_min_m=1.0", "rows.line_offset_m=3.2"])
    assert c.segmentation.gap_min_m == 1.0 and c.rows.line_offset_m == 3.2
    assert c.localisation.p_turn == 0.02  # the file's other settings stay


def test_one_slice_width() -> None:
    cfg = load_config(None, ["slices.slice_width_m=0.25"])
    assert cfg.segmentation.slice_width_m == 0.25  # the segmentation follows the slices
    with pytest.raises(InputError, match="slice_width_m"):
        load_config(None, ["slices.slice_width_m=0.25", "segmentation.slice_width_m=0.2"])


@pytest.mark.parametrize(
    "override, field",
    [
        ("slices.slice_width_m=-1", "slice_width_m"),
        ("segmentation.gap_min_m=0.1", "gap_min_m"),  # shorter than one slice
        ("slices.dma_narrow_m=5", "dma_narrow_m"),  # narrow window wider than the broad one
        ("nosuch.key=1", "nosuch"),
        ("localisation.p_next=abc", "p_next"),
    ],
)
def test_bad_values_are_one_line_errors(override: str, field: str) -> None:
    with pytest.raises(InputError) as err:
        load_config(None, [override])
    assert field in str(err.value) and "\n" not in str(err.value)


def test_unreadable_file_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        load_config(bad)
    with pytest.raises(InputError, match="no such config"):
        load_config(tmp_path / "missing.yaml")


def test_config_show_prints_defaults_and_a_maps_config(orchard: dict[str, Path]) -> None:
    res = runner.invoke(app, ["config", "show", "--format", "json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == TreelocConfig().model_dump(mode="json")
    res = runner.invoke(
        app, ["config", "show", "--map", str(orchard["gpkg"]), "--set", "slices.max_fill_m=2"]
    )
    assert res.exit_code == 0, res.output
    assert "max_fill_m: 2" in res.output
    res = runner.invoke(app, ["config", "show", "--set", "slices.slice_width_m=0"])
    assert res.exit_code == 2 and "slice_width_m" in res.output


def test_a_bad_config_fails_before_reading_the_survey(tmp_path: Path) -> None:
    # the survey does not even exist: the config error must come first
    res = runner.invoke(
        app,
        [
            "map",
            str(tmp_path / "nosurvey"),
            "-o",
            str(tmp_path / "m.gpkg"),
            "--set",
            "slices.voxel_edge_m=0",
        ],
    )
    assert res.exit_code == 2 and "voxel_edge_m" in res.output
    assert SliceConfig().voxel_edge_m == 0.2
