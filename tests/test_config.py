"""Config: YAML loading, errors naming the file, flag overrides, and configs/default.yaml mirroring the code."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from spark_cli.cli import cli
from spark_cli.commands.common import make_config
from spark_cli.config import SparkConfig, dump_default_yaml, load_config
from spark_cli.errors import SparkError

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return p


def test_defaults_without_file():
    assert load_config(None) == SparkConfig()


def test_yaml_load_sets_values_and_types(tmp_path):
    cfg = load_config(write(tmp_path, "fuse:\n  tau: 0.8\n  neighbors: 6\nreader:\n  prefetch: 5\nimporter:\n  min_overlap: 1\ncalib:\n"))
    assert cfg.fuse.tau == 0.8 and cfg.fuse.neighbors == 6 and cfg.reader.prefetch == 5
    assert cfg.importer.min_overlap == 1.0 and isinstance(cfg.importer.min_overlap, float)  # int widened to float
    assert cfg.calib == SparkConfig().calib  # empty section keeps defaults
    assert cfg.fuse.alpha == SparkConfig().fuse.alpha  # untouched keys keep defaults


def test_unknown_key_names_file_and_key(tmp_path):
    p = write(tmp_path, "fuse:\n  tua: 0.8\n")
    with pytest.raises(SparkError) as e:
        load_config(p)
    assert e.value.path == str(p) and "unknown key 'fuse.tua'" in e.value.message and "tau" in e.value.message


def test_unknown_section_names_file(tmp_path):
    p = write(tmp_path, "fusion:\n  tau: 0.8\n")
    with pytest.raises(SparkError) as e:
        load_config(p)
    assert e.value.path == str(p) and "unknown section 'fusion'" in e.value.message


@pytest.mark.parametrize(
    "text,word",
    [
        ("fuse:\n  neighbors: 2.5\n", "fuse.neighbors must be int"),
        ("fuse:\n  tau: yes\n", "fuse.tau must be float"),
        ("fuse: 3\n", "section 'fuse' must be a mapping"),
        ("- a\n", "must be a mapping of sections"),
        ("fuse: [\n", "invalid YAML at line"),
    ],
)
def test_bad_values_name_file(tmp_path, text, word):
    p = write(tmp_path, text)
    with pytest.raises(SparkError) as e:
        load_config(p)
    assert e.value.path == str(p) and word in e.value.message


def test_missing_config_file(tmp_path):
    with pytest.raises(SparkError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_flags_override_file(tmp_path):
    p = write(tmp_path, "fuse:\n  tau: 0.8\n  alpha: 0.1\n")
    cfg = make_config(str(p), fuse__tau=0.9, fuse__alpha=None, importer__min_overlap=0.5)
    assert cfg.fuse.tau == 0.9  # flag wins over file
    assert cfg.fuse.alpha == 0.1  # flag not given (None): file value stays
    assert cfg.importer.min_overlap == 0.5
    with pytest.raises(SparkError, match="fuse.neighbors must be int"):
        load_config(None, {"fuse.neighbors": "many"})
    with pytest.raises(SparkError, match="unknown setting"):
        load_config(None, {"nosection.x": 1})


def test_default_yaml_mirrors_dataclasses():
    shipped = yaml.safe_load((REPO / "configs" / "default.yaml").read_text())
    assert shipped == dataclasses.asdict(SparkConfig()), "configs/default.yaml is stale: regenerate with `spark config > configs/default.yaml`"


def test_spark_config_output_loads_back_to_defaults(tmp_path):
    res = CliRunner().invoke(cli, ["config"])
    assert res.exit_code == 0
    assert yaml.safe_load(res.output) == dataclasses.asdict(SparkConfig())
    assert res.output == dump_default_yaml()
    assert load_config(write(tmp_path, res.output)) == SparkConfig()
