"""The `conquer` typer app: global options, error handling, stage registration."""

from __future__ import annotations

import sys
import traceback

# Before anything can import torch: libgomp reads OMP_WAIT_POLICY once, when torch loads it
# (a value already in the environment is kept; see conquer.train.threads).
from conquer.train.threads import set_wait_policy_env

set_wait_policy_env()

import typer  # noqa: E402
from rich.markup import escape  # noqa: E402

from conquer.errors import ConquerError  # noqa: E402
from conquer_cli import configs_cmd, pipeline_cmd, predict, prepare, report, synth  # noqa: E402
from conquer_cli import eval as eval_cmd  # noqa: E402
from conquer_cli import export as export_cmd  # noqa: E402
from conquer_cli import train as train_cmd  # noqa: E402
from conquer_cli.console import console, err_console, options  # noqa: E402
from conquer_cli.exit_codes import FAILED, INTERRUPTED, USAGE, exit_code_help  # noqa: E402
from conquer_cli.third_party_warnings import filter_third_party_warnings  # noqa: E402
from conquer_cli.world_errors import world_error  # noqa: E402

app = typer.Typer(
    name="conquer",
    help="ConQueR / Voxel-DETR 3D object detection on the Waymo Open Dataset: stage commands that chain into a "
    "pipeline.",
    epilog=exit_code_help(),
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


#: The flags of the app itself that may also follow the command name (see hoist_global_flags).
GLOBAL_FLAGS = ("--quiet", "-q", "--debug")


def _show_version(value: bool) -> None:
    if value:
        from conquer import __version__

        console.print(f"conquer {__version__}")
        raise typer.Exit(0)


@app.callback()
def _global(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors (also after the command)."),
    quiet: bool = typer.Option(False, "--quiet", "-q",
                               help="No progress bars or status lines, for scripts (also after the command)."),
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_show_version,
                                 help="Print the version and exit."),
) -> None:
    options.debug = debug
    options.quiet = quiet
    filter_third_party_warnings(debug)


app.command("synth", help=synth.HELP, short_help="Write synthetic WOD-format segments (the embedded sample data).")(
    synth.synth
)
app.command(
    "prepare", help=prepare.HELP, short_help="WOD .tfrecord segments -> parquet voxel caches + GT database."
)(prepare.prepare_command)
app.command("info", help=prepare.INFO_HELP, short_help="Describe a prepared cache split.")(prepare.info_command)
app.command(
    "train", help=train_cmd.HELP, short_help="Train Voxel-DETR / ConQueR from a prepared cache (resumable, DDP)."
)(train_cmd.train_command)
app.command(
    "predict", help=predict.HELP, short_help="A checkpoint's predictions for a prepared split (eval's schema)."
)(predict.predict_command)
app.command(
    "eval", help=eval_cmd.HELP, short_help="WOD-exact AP/APH (L1/L2) with and without NMS, sparsity, false positives."
)(eval_cmd.eval_command)
app.command("report", help=report.HELP, short_help="The paper's tables and plots from eval results.")(
    report.report_command
)
app.command("show", help=report.SHOW_HELP, short_help="Bird's-eye view of one frame with GT and predictions.")(
    report.show_command
)
app.command(
    "run", help=pipeline_cmd.HELP,
    short_help="Run a pipeline (pipelines/*.toml): stages in order, unchanged ones skipped.",
)(pipeline_cmd.run_command)
app.command(
    "export", help=export_cmd.HELP, short_help="Predictions parquet -> WOD submission file (metrics_pb2.Objects .bin)."
)(export_cmd.export_command)
app.command("configs", help=configs_cmd.HELP, short_help=configs_cmd.SHORT_HELP)(configs_cmd.configs_command)


def _fail(message: str, code: int) -> None:
    # The message is text, not markup: "[seed=0]" or "[...]" in it must print as written.
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True, markup=True, highlight=False)
    sys.exit(code)


def _is_cli_error(exc: BaseException) -> bool:
    """Usage / parameter errors of typer's (vendored or external) click, by their interface."""
    return hasattr(exc, "format_message") and isinstance(getattr(exc, "exit_code", None), int)


def hoist_global_flags(args: list[str], root) -> list[str]:
    """``args`` with the global flags given after the command name moved before it (click reads a group's
    options only there). Only exact tokens move: never an option's value (``--title -q``), nothing after
    ``--``, nor a flag the command defines itself."""
    i = next((k for k, a in enumerate(args) if not a.startswith("-") or a == "--"), len(args))
    command = root.commands.get(args[i]) if i < len(args) else None
    if command is None:
        return list(args)
    own = {o for p in command.params if p.param_type_name == "option" for o in (*p.opts, *p.secondary_opts)}
    takes_value = {o for p in command.params if p.param_type_name == "option" and not p.is_flag and not p.count
                   for o in p.opts}
    moved, rest = [], []
    k = i + 1
    while k < len(args):
        token = args[k]
        if token == "--":
            rest.extend(args[k:])
            break
        if token in GLOBAL_FLAGS and token not in own:
            moved.append(token)
        else:
            rest.append(token)
            if token in takes_value:  # its value is the next token, whatever it looks like
                rest.extend(args[k + 1:k + 2])
                k += 1
        k += 1
    return [*args[:i], *moved, args[i], *rest]


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: exit 0 ok, 1 the command failed, 2 bad usage, 130 Ctrl-C, 143
    SIGTERM (:data:`conquer_cli.exit_codes.EXIT_CODES`, the one table of them)."""
    try:
        root = typer.main.get_command(app)
        args = hoist_global_flags(sys.argv[1:] if argv is None else list(argv), root)
        rc = root.main(args=args, prog_name="conquer", standalone_mode=False)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        _fail("interrupted; finished work is kept, re-run the same command to resume", INTERRUPTED)
    except ConquerError as exc:
        if options.debug:
            traceback.print_exc()
        _fail(str(exc), FAILED)
    except Exception as exc:  # noqa: BLE001 - the one place that turns bugs into one line
        if world_error(exc) is not None:
            _fail(world_error(exc), FAILED)
        if _is_cli_error(exc):
            ctx = getattr(exc, "ctx", None)
            name = getattr(ctx, "command_path", None) or "conquer"
            code = exc.exit_code
            _fail(f"{exc.format_message()} (see '{name} --help')", USAGE if code == USAGE else code)
        if options.debug:
            traceback.print_exc()
            sys.exit(FAILED)
        _fail(f"internal error: {type(exc).__name__}: {exc} (re-run with --debug for the traceback)", FAILED)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
