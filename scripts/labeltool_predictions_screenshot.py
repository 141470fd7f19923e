"""Screenshot of the label tool with the predictions layer on (docs/img/labeltool-predictions.png).

    .venv/bin/python scripts/labeltool_predictions_screenshot.py --model RUN/model.pt
        [--score-threshold 0.3] [--drive SIMULATED_DRIVE] [--work /tmp/labeltool-pred-shot]
        [--out docs/img/labeltool-predictions.png]

The project is the one scripts/labeltool_screenshot.py makes (a simulated 6 s local drive, built,
with geometric-detector auto boxes and a sampled subset; --drive reuses a drive that script
simulated). `radarlabel predict` of the checkpoint then stores real predictions with their
uncertainty as a model run. The frame shown is the subset frame with the most predictions that
match a label, then the most predictions. The label tool is served in this process and
photographed in Debian's headless chromium after Shift+B (show the layer) and B (select the
highest-scoring prediction), with the Predictions folder open.
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

from labeltool_screenshot import ROOT, make_project, photograph  # scripts/, this script's folder
from sqlalchemy import select

from db.engine import session_scope
from db.models import Frame
from detector.predict import predict
from labeltool.controller import Controller


def pick_frame(engine, run_id: int) -> int:
    c = Controller(engine)
    s = c.session("screenshot")
    best = None
    with session_scope(engine) as db:
        ids = list(db.scalars(select(Frame.id).where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))
    for fid in ids:
        s.open_frame(fid)
        s.set_run(run_id)
        counts = s.prediction_layer().counts
        key = (counts["TP"], len(s.predictions), -fid)
        if best is None or key > best[0]:
            best = (key, fid)
    s.close()
    if best is None:
        raise SystemExit("the project has no subset frame")
    return best[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="a detector checkpoint (radarlabel train's model.pt)")
    ap.add_argument("--score-threshold", type=float, default=None, help="predict's threshold (default: the model's)")
    ap.add_argument("--drive", default=None, help="a drive simulated before (default: simulate one)")
    ap.add_argument("--work", default="/tmp/labeltool-pred-shot")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "labeltool-predictions.png"))
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    work = Path(args.work)
    engine, db = make_project(work, Path(args.drive) if args.drive else None, args.seed)
    res = predict(str(db), args.model, run_name="screenshot-run", threads=1, device="cpu", progress=False,
                  score_threshold=args.score_threshold)
    print(f"predictions: {res['predictions']} on {res['frames']} frames", file=sys.stderr)
    fid = pick_frame(engine, res["run_id"])

    def act(page, app) -> None:
        ui = next(iter(app.clients.values()))
        ui._do(lambda: ui.session.open_frame(fid))
        time.sleep(2)
        for folder in ("Box", "Frame", "View"):          # fold these so the Predictions folder shows
            page.get_by_text(folder, exact=True).first.click()
        page.get_by_text("Predictions", exact=True).click()
        page.keyboard.press("Shift+B")                 # show the layer
        page.get_by_text("predictions:").first.wait_for(timeout=20_000)
        page.keyboard.press("b")                       # the highest-scoring prediction
        page.get_by_text(re.compile(r"^Prediction \d+")).first.wait_for(timeout=20_000)
        time.sleep(4)

    photograph(engine, args.out, act)
    return 0


if __name__ == "__main__":
    sys.exit(main())
