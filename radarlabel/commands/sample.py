"""`radarlabel sample`: choose the verification subset (docs/labeltool.md, "The subset")."""
from __future__ import annotations

import typer

from radarlabel.app import app
from radarlabel.database import with_engine
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION, JSON_OPTION

output = lazy_import("radarlabel.output")
sampling = lazy_import("review.sampling")


@app.command("sample")
def sample(db_url: str = DB_OPTION,
           fraction: float = typer.Option(0.25, "--fraction", help="Share of all frames the subset should hold "
                                          "(the paper verified 25 %)."),
           seed: int = typer.Option(0, "--seed", help="Seed of the draw; the same seed gives the same subset."),
           doubtful_first: bool = typer.Option(False, "--doubtful-first", help="Queue frames with doubtful auto "
                                               "labels first (label score or radar response just above the "
                                               "auto-labeller's cut, LiDAR detectors disagreeing)."),
           as_json: bool = JSON_OPTION) -> None:
    """Grow the verification subset to --fraction of the frames, stratified over drives and time,
    avoiding adjacent frames. Frames already in the subset keep their place."""
    rep = with_engine(db_url, lambda engine: sampling.sample_subset(engine, fraction, seed=seed,
                                                                    doubtful_first=doubtful_first))
    if output.emit_report(rep, as_json):
        return
    typer.echo(f"subset: {rep.after} of {rep.frames} frames ({100.0 * rep.after / rep.frames:.1f} %), "
               f"{rep.added} added now ({rep.doubtful_added} doubtful), {rep.adjacent_pairs} adjacent pairs")
