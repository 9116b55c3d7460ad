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


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turning user errors into one-line messages."""
    from ecsv_recon.errors import UserError

    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    try:
        app(args=args, prog_name="ecsv-recon", standalone_mode=False)
    except UserError as exc:
        if debug:
            raise
        print(f"ecsv-recon: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("ecsv-recon: interrupted; completed outputs are kept, rerun to resume", file=sys.stderr)
        sys.exit(130)
    except Exception as exc:  # click's own usage errors
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, click.exceptions.Abort):
            sys.exit(130)
        raise


if __name__ == "__main__":
    main()
