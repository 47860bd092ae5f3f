"""Options and helpers shared by the thin CLI commands."""

from __future__ import annotations

import click

from spark_cli.config import SparkConfig, load_config

config_option = click.option(
    "--config", "config_path", type=click.Path(dir_okay=False), default=None, help="YAML config (see configs/default.yaml); flags override it."
)


def make_config(config_path: str | None, **overrides) -> SparkConfig:
    """Load the config file, then apply flags given as section__key=value (None = not given)."""
    return load_config(config_path, {k.replace("__", "."): v for k, v in overrides.items()})
