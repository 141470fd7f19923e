"""Human actions: one transaction each, audited, row-version checked, leases honoured, edits validated."""
from __future__ import annotations

import datetime as dt
import math

import db_fixtures
import pytest
from db_fixtures import add_drive, auto_box
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.errors import HumanLabelsExistError, InvalidEditError, LeaseHeldError, StaleEditError
from db.models import Annotator, AuditLog, Box

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine


def _audit_rows(engine, frame_id=None):
    with session_scope(engine) as s:
        qy = select(AuditLog).order_by(AuditLog.id)
        if frame_id is not None:
            qy = qy.where(AuditLog.frame_id == frame_id)
        return list(s.scalars(qy))


def test_second_edit_of_the_same_box_is_refused_by_row_version(engine):
    [fid] = add_drive(engine, "d", 1, 2)
    # Two clients read the same frame.
    with session_scope(engine) as s1:
        seen_by_alice = {b.id: b.version for b in q.frame_with_boxes(s1, fid).boxes}
    with session_scope(engine) as s2:
        seen_by_bob = {b.id: b.version for b in q.frame_with_boxes(s2, fid).boxes}
    box_id = min(seen_by_alice)
    run_write(engine, q.accept_box, box_id, annotator="alice", expected_version=seen_by_alice[box_id])
    with pytest.raises(StaleEditError) as err:
        run_write(engine, q.edit_box, box_id, annotator="bob", expected_version=seen_by_bob[box_id], cx=12.0)
    msg = str(err.value)
    assert "changed since you read it" in msg and "alice" in msg and "reload" in msg
    with session_scope(engine) as s:
        box = q.get_box(s, box_id)
        assert (box.review, box.cx, box.version) == ("accepted", 5.0, 2)
        assert s.scalar(select(func.count()).select_from(Box).where(Box.source == "human")) == 0
    assert [r.action for r in _audit_rows(engine)] == ["accept_box"]  # the refused edit left no trace
    with pytest.raises(StaleEditError, match="not seen|changed since"):
        run_write(engine, q.accept_all, fid, annotator="bob", expected_versions=seen_by_bob)


def test_orm_version_column_refuses_a_write_based_on_a_stale_row(engine):
    [fid] = add_drive(engine, "d", 1, 1)
    stale = Session(engine, expire_on_commit=False)
    box = stale.scalars(select(Box).where(Box.frame_id == fid)).one()
    box_id = box.id
    stale.commit()  # the row stays loaded (version 1) outside any transaction
    run_write(engine, q.accept_box, box.id, annotator="alice", expected_version=1)
    box.review = "rejected"
    with pytest.raises(Exception) as err:  # UPDATE ... WHERE version = 1 matches no row
        stale.commit()
    assert "expected to update 1 row" in str(err.value) or "StaleData" in type(err.value).__name__
    stale.close()
    with session_scope(engine) as s:
        assert q.get_box(s, box_id).review == "accepted"


def test_edit_keeps_the_auto_box_measurable_and_undo_paths(engine):
    [fid] = add_drive(engine, "d", 1, 1)
    with session_scope(engine) as s:
        auto = q.frame_with_boxes(s, fid).boxes[0]
    human = run_write(engine, q.edit_box, auto.id, annotator="alice", expected_version=1, cx=10.6, yaw=0.05)
    with session_scope(engine) as s:
        a, h = q.get_box(s, auto.id), q.get_box(s, human.id)
        assert (a.cx, a.yaw, a.review, a.deleted_reason) == (auto.cx, auto.yaw, "edited", "superseded")
        assert (h.source, h.review, h.corrects_box_id, h.cx, h.yaw) == ("human", "edited", auto.id, 10.6, 0.05)
        assert [b.id for b in q.frame_with_boxes(s, fid).boxes] == [human.id]
        assert q.get_frame(s, fid).verification == "in_progress"
    with pytest.raises(InvalidEditError, match=f"corrected by box {human.id}"):
        run_write(engine, q.accept_box, auto.id, annotator="alice", expected_version=2)
    # A second edit updates the human box in place; width > length is stored canonically.
    h2 = run_write(engine, q.edit_box, human.id, annotator="alice", expected_version=1, length=1.9, width=4.8)
    assert h2.id == human.id and h2.version == 2
    assert (h2.length, h2.width) == (4.8, 1.9) and h2.yaw == pytest.approx(0.05 + math.pi / 2 - math.pi)
    # Deleting the correction: the human box is soft-deleted, the auto box counts as rejected.
    run_write(engine, q.delete_box, human.id, annotator="alice", expected_version=2)
    with session_scope(engine) as s:
        a, h = q.get_box(s, auto.id), q.get_box(s, human.id)
        assert (h.deleted_reason, a.review, a.deleted_at) == ("deleted", "rejected", None)
    # Undo the delete, then revert the whole correction.
    run_write(engine, q.restore_box, human.id, annotator="alice", expected_version=3)
    back = run_write(engine, q.revert_box, human.id, annotator="alice", expected_version=4)
    with session_scope(engine) as s:
        assert back.id == auto.id and q.get_box(s, auto.id).review == "pending"
        assert q.get_box(s, human.id).deleted_reason == "deleted"
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
    actions = [(r.action, r.box_id) for r in _audit_rows(engine, fid)]
    assert actions == [("edit_box", human.id), ("edit_box", human.id), ("delete_box", human.id),
                       ("restore_box", human.id), ("revert_box", human.id)]
    first = _audit_rows(engine, fid)[0]
    assert first.before["boxes"][0]["cx"] == auto.cx and first.after["boxes"][0]["cx"] == 10.6


@pytest.mark.parametrize("field,value,message", [
    ("length", float("nan"), "finite"), ("cx", float("inf"), "finite"), ("width", 0.2, "outside the allowed"),
    ("length", 31.0, "outside the allowed"), ("yaw", "north", "finite"), ("cy", True, "finite"),
    ("cx", 250.0, "outside"), ("height", 0.0, "outside")])
def test_invalid_edits_are_refused_and_change_nothing(engine, field, value, message):
    [fid] = add_drive(engine, "d", 1, 1)
    with session_scope(engine) as s:
        box = q.frame_with_boxes(s, fid).boxes[0]
    with pytest.raises(InvalidEditError, match=message) as err:
        run_write(engine, q.edit_box, box.id, annotator="ann", expected_version=1, **{field: value})
    assert field in str(err.value)
    with pytest.raises(InvalidEditError, match=message):
        run_write(engine, q.add_box, fid, annotator="ann",
                  **dict(dict(cx=5.0, cy=0.0, length=4.0, width=2.0, yaw=0.0), **{field: value}))
    with session_scope(engine) as s:
        assert q.get_box(s, box.id).version == 1
        assert s.scalar(select(func.count()).select_from(Box)) == 1
    assert _audit_rows(engine) == []


def test_mark_frame_rules_and_scene_history(engine):
    ids = add_drive(engine, "d", 4, 2)
    with pytest.raises(InvalidEditError, match="2 pending"):
        run_write(engine, q.mark_frame, ids[0], "verified", annotator="ann")
    with pytest.raises(InvalidEditError, match="needs a note"):
        run_write(engine, q.mark_frame, ids[0], "flagged", annotator="ann", note="  ")
    with pytest.raises(InvalidEditError, match="not one of"):
        run_write(engine, q.mark_frame, ids[0], "done", annotator="ann")
    accepted = run_write(engine, q.accept_all, ids[0], annotator="ann")
    assert len(accepted) == 2 and run_write(engine, q.accept_all, ids[0], annotator="ann") == []
    f = run_write(engine, q.mark_frame, ids[0], "verified", annotator="ann", expected_version=1)
    assert (f.verification, f.version) == ("verified", 2)
    with pytest.raises(StaleEditError, match="frame"):
        run_write(engine, q.mark_frame, ids[0], "skipped", annotator="other", expected_version=1)
    run_write(engine, q.mark_frame, ids[1], "skipped", annotator="ann", note="too dark")
    changed = run_write(engine, q.set_scene, ids[:3], "local", annotator="ann")
    assert [x.id for x in changed] == ids[:3]
    assert run_write(engine, q.set_scene, ids[:3], "local", annotator="ann") == []   # no change, no audit
    run_write(engine, q.set_scene, [ids[0]], "highway", annotator="bob")
    with pytest.raises(InvalidEditError, match="scene"):
        run_write(engine, q.set_scene, [ids[0]], "desert", annotator="bob")
    rows = [r for r in _audit_rows(engine) if r.action == "set_scene"]
    assert len(rows) == 4 and len({r.action_id for r in rows[:3]}) == 1 and rows[3].action_id != rows[0].action_id
    with session_scope(engine) as s:
        history = [(r.action, r.after.get("frame", {}).get("scene")) for r in q.audit_history(s, ids[0])]
        assert history[:2] == [("set_scene", "highway"), ("set_scene", "local")]
        names = set(s.scalars(select(Annotator.name)))
        assert names == {"ann", "bob"}  # created on first use ("other" never got past the version check)


def test_lease_expiry(engine):
    ids = add_drive(engine, "d", 2, 1)
    run_write(engine, q.add_to_subset, ids)
    t0 = dt.datetime(2025, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    lease = run_write(engine, q.acquire_lease, ids[0], annotator="alice", ttl_s=60, now=t0)
    assert lease.annotator == "alice" and lease.expires_at == t0 + dt.timedelta(seconds=60)
    later = t0 + dt.timedelta(seconds=30)
    with pytest.raises(LeaseHeldError, match="alice"):
        run_write(engine, q.acquire_lease, ids[0], annotator="bob", now=later)
    with session_scope(engine) as s:
        box = q.frame_with_boxes(s, ids[0]).boxes[0]
        assert q.lease_holder(s, ids[0], now=later).annotator == "alice"
        assert q.next_unverified_frame(s, annotator="bob", now=later).id == ids[1]
    with pytest.raises(LeaseHeldError, match="being reviewed by alice"):
        run_write(engine, q.accept_box, box.id, annotator="bob", expected_version=1, now=later)
    run_write(engine, q.accept_box, box.id, annotator="alice", expected_version=1, now=later)  # the holder may
    renewed = run_write(engine, q.acquire_lease, ids[0], annotator="alice", ttl_s=60, now=later)
    assert renewed.expires_at == later + dt.timedelta(seconds=60)
    expired = later + dt.timedelta(seconds=61)
    with session_scope(engine) as s:
        assert q.lease_holder(s, ids[0], now=expired) is None
    taken = run_write(engine, q.acquire_lease, ids[0], annotator="bob", ttl_s=120, now=expired)
    assert taken.annotator == "bob"
    assert run_write(engine, q.release_lease, ids[0], annotator="alice") is False
    assert run_write(engine, q.release_lease, ids[0], annotator="bob") is True
    with session_scope(engine) as s:
        f = q.get_frame(s, ids[0])
        assert f.lease_annotator_id is None and f.version == 1  # leases never bump the row version
    with pytest.raises(InvalidEditError, match="lease time"):
        run_write(engine, q.acquire_lease, ids[0], annotator="bob", ttl_s=0)


def test_predictions_are_not_reviewable_and_drive_removal_guard(engine):
    ids = add_drive(engine, "d", 2, 1)
    run_id = run_write(engine, lambda s: q.upsert_model_run(s, "net").id)
    run_write(engine, q.replace_predictions, run_id, ids[1], [auto_box(var_x=0.1, cov_xy=0.0, var_y=0.1)])
    with session_scope(engine) as s:
        pred = q.frame_with_boxes(s, ids[1], sources=("prediction",)).boxes[0]
        auto = q.frame_with_boxes(s, ids[0]).boxes[0]
        drive_id = q.get_drive(s, "d").id
    with pytest.raises(InvalidEditError, match="prediction"):
        run_write(engine, q.accept_box, pred.id, annotator="ann", expected_version=1)
    run_write(engine, q.accept_box, auto.id, annotator="ann", expected_version=1)
    with pytest.raises(HumanLabelsExistError, match="1 human-reviewed"):
        run_write(engine, q.delete_drive, drive_id)
    assert run_write(engine, q.delete_drive, drive_id, force=True) == 2
    with session_scope(engine) as s:
        assert s.scalar(select(func.count()).select_from(Box)) == 0
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
    assert [r.action for r in _audit_rows(engine)] == ["accept_box"]  # the log outlives the rows


def test_concurrent_annotators_lose_no_update(engine, db_url):
    """Four annotators at once, each with its own engine (its own connections, as separate label-tool
    processes would have), on SQLite and PostgreSQL: every action on a box of one's own lands; of the
    writers racing for the same box version exactly one wins and the others are refused by the row
    version, not overwritten. The audit log holds exactly the acknowledged actions."""
    import threading

    n_workers = 4
    ids = add_drive(engine, "d", 4, 3)
    with session_scope(engine) as s:
        boxes = [b for fid in ids for b in q.frame_with_boxes(s, fid).boxes]
    contested, free = boxes[:3], boxes[3:]
    errors: list[BaseException] = []
    acked: list[tuple[str, str, int, int, float | None]] = []  # (annotator, action, box, audited box, cx)
    refused: list[tuple[str, int, str]] = []
    lock = threading.Lock()
    barrier = threading.Barrier(n_workers, timeout=30)
    engines = [open_db(db_url) for _ in range(n_workers)]

    def act(eng, who: str, action: str, box, cx: float) -> None:
        if action == "edit_box":  # the edit lands on a new human box, which the audit row names
            audited = run_write(eng, q.edit_box, box.id, annotator=who, expected_version=box.version, cx=cx).id
        else:
            audited = run_write(eng, q.accept_box, box.id, annotator=who, expected_version=box.version).id
        with lock:
            acked.append((who, action, box.id, audited, cx if action == "edit_box" else None))

    def worker(k: int) -> None:
        eng, who = engines[k], f"ann{k}"
        try:
            for j, b in enumerate(free[k::n_workers]):   # boxes of one's own: accepts and edits
                act(eng, who, "edit_box" if j % 2 else "accept_box", b, 20.0 + k + 0.1 * j)
            for c in contested:                          # everyone at once on the same version
                barrier.wait()
                try:
                    act(eng, who, "edit_box" if k % 2 == 0 else "accept_box", c, 12.0 + k)
                except StaleEditError as exc:
                    with lock:
                        refused.append((who, c.id, str(exc)))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(n_workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for eng in engines:
        eng.dispose()
    assert not errors, errors
    # one winner per contested box; every loser was refused by the row version
    for c in contested:
        won = [a for a in acked if a[2] == c.id]
        lost = [r for r in refused if r[1] == c.id]
        assert len(won) == 1 and len(lost) == n_workers - 1, (won, lost)
        assert all("changed since you read it" in r[2] or "changed by someone else" in r[2] for r in lost)
    assert len(acked) == len(free) + len(contested)
    # every acknowledged action is in the audit log, under its annotator, and nothing else is
    with session_scope(engine) as s:
        logged = sorted(s.execute(select(Annotator.name, AuditLog.action, AuditLog.box_id)
                                  .join(Annotator, Annotator.id == AuditLog.annotator_id)).all())
        assert logged == sorted((who, action, audited) for who, action, _bid, audited, _cx in acked)
        # and the database holds what the winners wrote, nothing a refused writer sent
        for who, action, bid, audited, cx in acked:
            box = q.get_box(s, bid)
            assert box.version == 2 and box.updated_by_id == q.find_annotator_id(s, who)
            if action == "accept_box":
                assert box.review == "accepted" and box.deleted_at is None
            else:
                assert (box.review, box.deleted_reason) == ("edited", "superseded")
                corr = s.scalars(select(Box).where(Box.corrects_box_id == bid)).one()
                assert corr.id == audited and corr.cx == pytest.approx(cx)
                assert corr.created_by_id == q.find_annotator_id(s, who)
        n_edits = sum(a[1] == "edit_box" for a in acked)
        assert s.scalar(select(func.count()).select_from(Box).where(Box.source == "human")) == n_edits
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
