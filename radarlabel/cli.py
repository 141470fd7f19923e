"""Entry point of the `radarlabel` console script.

Errors follow the CLI conventions in docs/cli.md: bad input ends with one line naming the
problem on stderr and a non-zero exit code; `--debug` anywhere on the line shows the traceback.
"""
from __future__ import annotations

import importlib
import pkgutil
import sys

import typer

import radarlabel.commands as pkg

try:  # typer >= 0.29 vendors its own copy of click
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer uses click itself
    from click import ClickException  # type: ignore[assignment]

from radarlabel.app import app


def load_commands() -> None:
    """Import every module in radarlabel.commands; each registers its subcommands on `app`."""
    for mod in sorted(m.name for m in pkgutil.iter_modules(pkg.__path__)):
        importlib.import_module(f"radarlabel.commands.{mod}")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    try:
        load_commands()
        command = typer.main.get_command(app)
        rc = command.main(args=args, prog_name="radarlabel", standalone_mode=False)
        return int(rc or 0)
    except typer.Exit as exc:
        return int(exc.exit_code)
    except ClickException as exc:
        exc.show()
        return int(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        print("radarlabel: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the one place that turns errors into a message
        if debug:
            raise
        name = type(exc).__name__
        msg = str(exc) or name
        if not isinstance(exc, (ValueError, OSError, RuntimeError, LookupError)):
            msg = f"{name}: {msg}"
        print(f"radarlabel: error: {msg.splitlines()[0]}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
