"""`spark config`: print the default configuration (the content of configs/default.yaml)."""

import click

from spark_cli.config import dump_default_yaml


@click.command("config")
def command() -> None:
    """Print every knob with its default, as YAML (what --config files hold)."""
    click.echo(dump_default_yaml(), nl=False)
