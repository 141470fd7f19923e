"""`radarlabel sample`: choose the verification subset (docs/labeltool.md, "The subset")."""
from __future__ import annotations

import typer

from radarlabel.app import app

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


@app.command("sample")
def sample(db_url: str = typer.Option(..., "--db", help=DB_HELP),
           fraction: float = typer.Option(0.25, "--fraction", help="Share of all frames the subset should hold "
                                          "(the paper verified 25 %)."),
           seed: int = typer.Option(0, "--seed", help="Seed of the draw; the same seed gives the same subset."),
           doubtful_first: bool = typer.Option(False, "--doubtful-first", help="Queue frames with doubtful auto "
                                               "labels first (low fused score, low radar response, LiDAR "
                                               "detectors disagreeing)."),
           as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Grow the verification subset to --fraction of the frames, stratified over drives and time,
    avoiding adjacent frames. Frames already in the subset keep their place."""
    from db.engine import open_db
    from radarlabel.output import emit_json, log
    from review.sampling import sample_subset

    engine = open_db(db_url)
    try:
        rep = sample_subset(engine, fraction, seed=seed, doubtful_first=doubtful_first)
    finally:
        engine.dispose()
    for w in rep.warnings:
        log(f"warning: {w}")
    if as_json:
        emit_json(rep.as_dict())
        return
    typer.echo(f"subset: {rep.after} of {rep.frames} frames ({100.0 * rep.after / rep.frames:.1f} %), "
               f"{rep.added} added now ({rep.doubtful_added} doubtful), {rep.adjacent_pairs} adjacent pairs")
