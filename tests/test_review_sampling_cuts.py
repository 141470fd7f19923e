"""`sample --doubtful-first` ranks frames by the auto-labeller's own cuts: a box is doubtful when
its label score (not the fused score) or its AUC lies within the documented margin above the cut
of the auto-label run that wrote it (its stored config), or of autolabel/config.yaml for a box
without such a run."""
from __future__ import annotations

import pytest
from db_fixtures import add_drive, auto_box
from sqlalchemy import select

from autolabel.config import load_autolabel_config
from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.ingest import upsert_model_run
from db.models import Frame, ModelRun
from review.sampling import AUC_MARGIN, SCORE_MARGIN, Cuts, run_cuts, sample_subset

YAML = Cuts.of_config(load_autolabel_config())


def _run(s, name: str, min_score: float, auc_threshold: float, kind: str = "autolabel") -> int:
    """A model run whose stored config is the committed one with other cuts (as autolabel/run.py stores it)."""
    cfg = load_autolabel_config().to_dict()
    cfg["pipeline"]["min_score"] = min_score
    cfg["radar_filter"]["auc_threshold"] = auc_threshold
    return upsert_model_run(s, name, kind=kind, config=cfg).id


def _box(score: float, auc: float, fused: float) -> dict:
    box = auto_box(provenance={"detectors": ["geometric", "bev"], "variants": {"geometric": 8, "bev": 8},
                               "fused_score": fused, "label_score": score, "auc": auc})
    box.update(score=score, auc=auc)
    return box


@pytest.fixture
def planted(tmp_path):
    """30 frames of plain boxes (far above every cut) and five planted frames:
    near_score / near_auc: just above the cuts of a strict run (min_score 0.6, AUC 0.4);
    clear: low numbers (below the old fixed 0.5 / 0.3) but far above a loose run's cuts;
    yaml_near / yaml_clear: no run, near / far above autolabel/config.yaml's cuts."""
    eng = open_db(tmp_path / "cuts.db", create=True)
    ids = add_drive(eng, "a", 30, boxes_per_frame=2)
    frames = {"near_score": ids[4], "near_auc": ids[11], "clear": ids[17], "yaml_near": ids[22],
              "yaml_clear": ids[27]}

    def plant(s):
        strict = _run(s, "autolabel-strict", 0.6, 0.4)
        loose = _run(s, "autolabel-loose", 0.05, 0.0)
        plan = {
            "near_score": (strict, _box(0.6 + 0.5 * SCORE_MARGIN, 0.9, fused=0.95)),
            "near_auc": (strict, _box(0.9, 0.4 + 0.5 * AUC_MARGIN, fused=0.9)),
            "clear": (loose, _box(0.45, 0.2, fused=0.3)),
            "yaml_near": (None, _box(YAML.min_score + 0.5 * SCORE_MARGIN, 0.9, fused=0.95)),
            "yaml_clear": (None, _box(0.45, 0.2, fused=0.3)),
        }
        for key, (run_id, box) in plan.items():
            q.replace_pending_auto_boxes(s, frames[key], [box], model_run_id=run_id)
        return strict

    strict = run_write(eng, plant)
    yield eng, frames, strict
    eng.dispose()


def _order(eng) -> list[int]:
    with session_scope(eng) as s:
        return list(s.scalars(select(Frame.id).where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))


def test_doubtful_first_follows_the_runs_cuts_and_the_label_score(planted):
    eng, frames, _ = planted
    rep = sample_subset(eng, 1.0, seed=3, doubtful_first=True)
    order = _order(eng)
    near = {frames["near_score"], frames["near_auc"], frames["yaml_near"]}
    assert set(order[:3]) == near and rep.doubtful_added == 3
    with session_scope(eng) as s:
        assert s.get(Frame, frames["clear"]).subset_priority < 1.0
        assert s.get(Frame, frames["yaml_clear"]).subset_priority < 1.0


def test_the_ranking_moves_with_the_stored_config(planted):
    eng, frames, strict = planted

    def relax(s):
        run = s.get(ModelRun, strict)
        cfg = dict(run.config)
        cfg["pipeline"] = {**cfg["pipeline"], "min_score": 0.3}
        run.config = cfg

    run_write(eng, relax)
    rep = sample_subset(eng, 1.0, seed=3, doubtful_first=True)
    order = _order(eng)
    assert set(order[:2]) == {frames["near_auc"], frames["yaml_near"]} and rep.doubtful_added == 2


def test_run_cuts_reads_the_stored_config_and_falls_back_to_the_yaml(tmp_path):
    eng = open_db(tmp_path / "runs.db", create=True)

    def runs(s):
        full = _run(s, "autolabel-full", 0.7, 0.2)
        partial = upsert_model_run(s, "autolabel-partial", kind="autolabel", config={"pipeline": {"min_score": 0.4}}).id
        other = _run(s, "detector", 0.9, 0.9, kind="radar_detector")
        return full, partial, other

    full, partial, other = run_write(eng, runs)
    with session_scope(eng) as s:
        cuts = run_cuts(s, [full, partial, other, None])
    eng.dispose()
    assert cuts[full] == Cuts(0.7, 0.2)
    assert cuts[partial] == Cuts(0.4, YAML.auc_threshold)
    assert cuts[other] == YAML and cuts[None] == YAML
