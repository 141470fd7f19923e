"""One module per subcommand group; each does `from radarlabel.app import app` and registers."""
