"""The Typer application object every subcommand module registers on.

Subcommands live in radarlabel/commands/, one module per job; radarlabel.cli imports them all.
Commands import their heavy implementation lazily so `radarlabel --help` stays fast.
"""
import typer

app = typer.Typer(
    name="radarlabel",
    help="Annotation, review and training pipeline for probabilistic oriented vehicle detection "
    "on raw corner-radar data. Add --debug to any command to see tracebacks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
