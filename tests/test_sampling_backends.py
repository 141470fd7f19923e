"""`radarlabel sample` draws the same subset on SQLite and PostgreSQL (same frames, same order,
same stored doubt scores for the same seed), writes each frame's documented doubt score, and
keeps the trigger counters equal to a recount; with more frames than one SQLite IN list holds
(db.engine.SQLITE_IN_CHUNK), so the chunked reads and the set-based writes of a real draw run."""
from __future__ import annotations

from typing import Any

import db_fixtures
import pytest
from db_fixtures import BACKENDS, add_drive, auto_box, pg_create_database, pg_drop_database
from sqlalchemy import select

from autolabel.config import load_autolabel_config
from db import queries as q
from db.engine import SQLITE_IN_CHUNK, open_db, run_write, session_scope
from db.ingest import upsert_model_run
from db.models import Drive, Frame
from review.sampling import AUC_MARGIN, SCORE_MARGIN, Cuts, sample_subset

pg_schema_template = db_fixtures.pg_schema_template
DRIVES = (("a", 450), ("b", 350), ("c", 200))   # 1,000 frames: a 95 % draw reads 950 ids
YAML = Cuts.of_config(load_autolabel_config())
CUTS = {"a": Cuts(0.6, 0.4), "b": YAML, "c": Cuts(0.05, 0.0)}   # drive b's boxes have no run: the YAML's


def _plan(drive: str, i: int) -> tuple[dict | None, float]:
    """Frame i's first box and its documented doubt score: +1 per reason (score, AUC within the
    margin above its run's cut, the detectors disagree), + (1 - lowest label score) / 2; every
    third frame only (the others have no auto box: doubt 0)."""
    if i % 3:
        return None, 0.0
    c = CUTS[drive]
    near_score, near_auc, disagree = i % 7 == 0, i % 5 == 0, i % 4 == 0
    score = c.min_score + 0.5 * SCORE_MARGIN if near_score else 0.9 - 0.0001 * i
    auc = c.auc_threshold + 0.5 * AUC_MARGIN if near_auc else 0.95
    prov = {"detectors": ["geometric", "bev"], "variants": {"geometric": 3, "bev": 0 if disagree else 2}}
    box = dict(auto_box(provenance=prov), score=score, auc=auc)
    return box, float(near_score + near_auc + disagree) + 0.5 * (1.0 - score)


def _fill(engine) -> None:
    ids = {name: add_drive(engine, name, n) for name, n in DRIVES}

    def boxes(s):
        runs = {d: upsert_model_run(s, f"autolabel-{d}", kind="autolabel",
                                    config={"pipeline": {"min_score": c.min_score},
                                            "radar_filter": {"auc_threshold": c.auc_threshold}}).id
                for d, c in CUTS.items() if d != "b"}
        for d, fids in ids.items():
            for i, fid in enumerate(fids):
                if i % 3:
                    continue
                second = dict(auto_box(cx=30.0), score=0.97, auc=0.99)   # far above every cut: never the reason
                q.replace_pending_auto_boxes(s, fid, [_plan(d, i)[0], second], model_run_id=runs.get(d))

    run_write(engine, boxes)


def _subset(engine) -> list[tuple[Any, ...]]:
    with session_scope(engine) as s:
        return [tuple(r) for r in s.execute(
            select(Drive.name, Frame.index, Frame.subset_order, Frame.subset_priority).join(Drive)
            .where(Frame.in_subset.is_(True)).order_by(Frame.subset_order))]


def _draws(url: str) -> dict:
    engine = open_db(url, create=True)
    try:
        _fill(engine)
        first = sample_subset(engine, 0.95, seed=5, doubtful_first=True)
        after_first = _subset(engine)
        second = sample_subset(engine, 1.0, seed=6)
        with session_scope(engine) as s:
            counters_ok = q.progress_summary(s) == q.progress_summary(s, exact=True)
        return {"first": first.as_dict(), "after_first": after_first, "second": second.as_dict(),
                "subset": _subset(engine), "counters_ok": counters_ok}
    finally:
        engine.dispose()


@pytest.fixture(scope="module")
def draws(tmp_path_factory, request) -> dict:
    out = {"sqlite": _draws(str(tmp_path_factory.mktemp("draw") / "s.db"))}
    if "postgresql" in BACKENDS:
        url = pg_create_database(request.getfixturevalue("pg_schema_template"))
        try:
            out["postgresql"] = _draws(url)
        finally:
            pg_drop_database(url)
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_draw_stores_the_documented_doubt_and_keeps_the_counters(draws, backend):
    d = draws[backend]
    assert 950 > SQLITE_IN_CHUNK
    assert (d["first"]["added"], d["first"]["after"], d["second"]["added"], d["second"]["after"]) == \
        (950, 950, 50, 1000)
    assert d["second"]["adjacent_pairs"] == 1000 - len(DRIVES)
    want = {(drive, i): _plan(drive, i)[1] for drive, n in DRIVES for i in range(n)}
    assert [o for _d, _i, o, _p in d["subset"]] == list(range(1, 1001))
    assert all(p == pytest.approx(want[(drive, i)], abs=1e-12) for drive, i, _o, p in d["subset"])
    prio = [p for _d, _i, _o, p in d["after_first"]]
    assert prio == sorted(prio, reverse=True)          # doubtful first: the queue is by doubt
    assert d["first"]["doubtful_added"] == sum(1 for p in prio if p >= 1.0) > 0
    assert d["subset"][:950] == d["after_first"]      # the second draw appended, nothing moved
    assert d["counters_ok"]


@pytest.mark.skipif("postgresql" not in BACKENDS, reason="PostgreSQL switched off (RADARLABEL_TEST_PG=0)")
def test_both_backends_draw_the_same_subset(draws):
    assert draws["postgresql"]["subset"] == draws["sqlite"]["subset"]
    assert draws["postgresql"]["first"] == draws["sqlite"]["first"]
    assert draws["postgresql"]["second"] == draws["sqlite"]["second"]
