"""radarlabel: the command-line front of the pipeline (one console script, a subcommand per job)."""
__version__ = "0.1.0"
