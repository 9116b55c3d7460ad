"""The ``ecsv-recon`` command line: a thin layer over :mod:`ecsv_recon`.

User errors (:class:`ecsv_recon.errors.UserError`) print one line and exit with code 2;
``--debug`` (anywhere on the command line) shows the traceback instead.
"""

from __future__ import annotations

import sys

import typer

app = typer.Typer(
    name="ecsv-recon",
    help="Metric, temporally consistent depth, poses and meshes from stereo video.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)



def _version(value: bool) -> None:
    if value:
        from ecsv_recon import __version__

        typer.echo(f"ecsv-recon {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Metric, temporally consistent depth, poses and meshes from stereo video.

    Add --debug anywhere to see tracebacks of user errors.
    """


# Each module adds its commands to ``app`` on import (heavy imports stay inside commands).
from . import commands_io  # noqa: E402,F401
from . import commands_poses  # noqa: E402,F401
from . import commands_traj  # noqa: E402,F401
from . import commands_backbone  # noqa: E402,F401
from . import commands_depth  # noqa: E402,F401
from . import commands_fuse  # noqa: E402,F401
from . import commands_batch  # noqa: E402,F401


def _usage_error_classes() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """(usage errors, aborts) of click and of the copy of click that typer >= 0.24 bundles
    (``typer._click``): its exceptions are not subclasses of click's."""
    import click

    usage: list[type] = [click.exceptions.ClickException]
    abort: list[type] = [click.exceptions.Abort]
    try:
        from typer import _click as bundled  # typer >= 0.24
        from typer import exceptions as typer_exceptions
    except ImportError:
        pass
    else:
        usage.append(bundled.exceptions.ClickException)
        abort.append(typer_exceptions.Abort)
    return tuple(usage), tuple(abort)


def _command_name(args: list[str]) -> str | None:
    """The subcommand on the command line (its first argument not starting with '-')."""
    return next((a for a in args if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turning user errors into one-line messages.

    SIGINT and SIGTERM end the command with status 130 / 143 and one line saying which
    stage stopped where (:mod:`ecsv_recon_cli.interrupt`). Warnings of third-party
    libraries (numpy's overflow, ...) are not printed: they are turned into our own
    messages where they matter (:mod:`ecsv_recon_cli.quiet`).
    """
    from ecsv_recon.errors import UserError, as_user_error

    from . import interrupt
    from .quiet import quiet_third_party

    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    interrupt.install()
    try:
        with quiet_third_party(enabled=not debug):
            rc = app(args=args, prog_name="ecsv-recon", standalone_mode=False)
    except (UserError, PermissionError) as exc:  # PermissionError: a file the user may not read or write
        user = as_user_error(exc)
        if debug or user is None:  # a PermissionError without a path to name: not the user's to fix
            raise
        if interrupt.received() is not None:  # e.g. a child process that died of the same Ctrl-C
            print(f"ecsv-recon: {interrupt.message(_command_name(args), interrupt.received())}", file=sys.stderr)
            sys.exit(interrupt.exit_code(interrupt.received()))
        print(f"ecsv-recon: error: {user}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:  # typer turns most into a returned 130 (below); this catches the rest
        rc = 130
    except Exception as exc:  # click's own usage errors
        usage_errors, aborts = _usage_error_classes()
        if isinstance(exc, usage_errors):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, aborts):
            rc = 130
        elif interrupt.received() is not None and not debug:  # a Ctrl-C that a library turned into
            rc = 130  # its own error (Open3D's import raises ImportError): still an interruption
        else:
            raise
    finally:
        interrupt.uninstall()
    # typer, with standalone_mode=False, *returns* the status of typer.Exit and of a
    # KeyboardInterrupt (as 130) instead of exiting: never drop it
    signum = interrupt.received()
    if signum is not None or rc == 130:
        print(f"ecsv-recon: {interrupt.message(_command_name(args), signum)}", file=sys.stderr)
        sys.exit(interrupt.exit_code(signum))
    if isinstance(rc, int) and rc != 0:
        sys.exit(rc)


if __name__ == "__main__":
    main()
