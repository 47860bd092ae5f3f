"""The `spark` command line: parses options and calls the library, nothing else.

Errors of the user's input or environment print one line (`spark: error: PATH: what is wrong`) and exit 2;
SIGINT, SIGTERM and SIGHUP stop a run the same way (temporary files removed, exit 130, a line saying what was
done); -v shows tracebacks.
"""

from __future__ import annotations

import importlib
import logging
import signal
import sys

from spark_cli.live.threads import omp_environment

omp_environment()  # before anything imports torch (libgomp reads it when loaded)

import click  # noqa: E402

from spark_cli import __version__  # noqa: E402
from spark_cli.errors import Interrupted, SparkError  # noqa: E402

# Modules under spark_cli.commands, each exposing one thin click command named `command`.
COMMANDS = ["synth", "info", "importer", "calibrate", "fuse", "run", "view", "evaluate", "config_cmd"]
STOP_SIGNALS = ("SIGTERM", "SIGHUP")  # handled like SIGINT (KeyboardInterrupt)

_state = {"verbose": False}


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="Show details (and tracebacks on errors).")
@click.version_option(__version__, prog_name="spark")
def cli(verbose: bool) -> None:
    """SPARK: real-time multi-camera RGB-D self-calibration and fusion.

    Conventions: metres; poses are camera-to-world 4x4 (T_world_cam); OpenCV camera axes
    (x right, y down, z forward); depth PNGs are uint16 in depth_scale units (1000 = mm), 0 = none.
    """
    _state["verbose"] = verbose
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


for _name in COMMANDS:
    cli.add_command(importlib.import_module(f"spark_cli.commands.{_name}").command)


def _stop(signum, _frame) -> None:
    """SIGTERM / SIGHUP -> Interrupted in the main thread: every `finally` runs (temporary files removed, the
    writer thread drained, summary.json marked incomplete). A second signal kills as the default would."""
    for name in STOP_SIGNALS:
        signal.signal(getattr(signal, name), signal.SIG_DFL)
    raise Interrupted(signal.Signals(signum).name)


def _install_signal_handlers() -> dict:
    old = {}
    for name in STOP_SIGNALS:
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                old[sig] = signal.signal(sig, _stop)
            except ValueError:  # not the main thread (an embedding program): leave its handlers alone
                pass
    # A process started with SIGINT ignored (a background job of a shell script, a child of a runner that ignores
    # it) gets no KeyboardInterrupt from Python; SIGINT is documented to stop a run like the others.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        try:
            old[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
        except ValueError:
            pass
    return old


def _os_error_line(e: OSError) -> str | None:
    from spark_cli.io.atomic import DISK_ERRORS

    why = DISK_ERRORS.get(e.errno)
    if why is None:
        return None
    return f"{why}" + (f" writing {e.filename}" if e.filename else "")


def _say(line: str) -> None:
    """The one line, on a line of its own: progress bars a failing run left open are ended first."""
    try:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()
    except Exception:  # noqa: BLE001 - cosmetic only
        pass
    click.echo(line, err=True)


def _interrupted(e: KeyboardInterrupt) -> None:
    sig, note = getattr(e, "signal_name", "SIGINT"), getattr(e, "note", "")
    _say(f"spark: interrupted ({sig})" + (f": {note}" if note else ""))
    sys.exit(130)


def main(argv=None) -> None:
    old = _install_signal_handlers()
    try:
        # make_context + invoke rather than cli.main: click's main prints a blank line on KeyboardInterrupt
        with cli.make_context("spark", list(sys.argv[1:] if argv is None else argv)) as ctx:
            cli.invoke(ctx)
    except click.exceptions.Exit as e:  # --help, --version
        sys.exit(e.exit_code)
    except SparkError as e:
        if _state["verbose"]:
            raise
        _say(f"spark: error: {e}")
        sys.exit(2)
    except click.exceptions.Abort as e:  # click turns KeyboardInterrupt (our signals too) into Abort
        cause = e.__cause__ or e.__context__
        if isinstance(cause, KeyboardInterrupt):
            _interrupted(cause)
        click.echo("spark: aborted", err=True)
        sys.exit(130)
    except click.UsageError as e:  # one line, like every other error (click's usage text is in -h)
        cmd = e.ctx.command_path if e.ctx is not None else "spark"
        click.echo(f"spark: error: {e.format_message()} (see '{cmd} -h')", err=True)
        sys.exit(e.exit_code)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except KeyboardInterrupt as e:
        _interrupted(e)
    except OSError as e:  # the environment (disk full, read-only, permissions) where no SparkError said it yet
        line = _os_error_line(e)
        if line is None or _state["verbose"]:
            raise
        _say(f"spark: error: {line}")
        sys.exit(2)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    main()
