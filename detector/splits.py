"""Train / val / test splits by drive, stored in the frames table (db.ingest.set_split).

Every frame of a drive is in the same split, so no test scene leaks into training through its
neighbouring frames. The rule is deterministic and incremental:

1. Drives named with `--test/--val/--train PATTERN` (fnmatch globs on drive names) go there.
2. A drive that already has a split keeps it; frames added to it later inherit it.
3. Remaining drives, in the order of sha256(f"{seed}:{name}"), each go to the split that is
   furthest below its target share of frames (default 70/15/15 %); ties prefer test, then val.
   So one drive is train, a second is train too (70 % target), a third goes to test, a fourth
   to val, and so on; drives already assigned are never moved (use reset=True to start over).
"""
from __future__ import annotations

import fnmatch
import hashlib
from dataclasses import dataclass, field
from typing import Any, Sequence

from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db.engine import run_write, session_scope
from db.ingest import set_split
from db.models import SPLITS, Drive, Frame

__all__ = ["DEFAULT_SHARES", "SplitReport", "make_splits", "show_splits", "test_drive_ids", "drive_splits"]

DEFAULT_SHARES = {"train": 0.70, "val": 0.15, "test": 0.15}
_TIE_ORDER = ("test", "val", "train")


@dataclass
class SplitReport:
    drives: dict[str, dict[str, Any]] = field(default_factory=dict)   # name -> {split, frames}
    splits: dict[str, dict[str, int]] = field(default_factory=dict)   # split -> {drives, frames}
    changed: list[str] = field(default_factory=list)                  # drives assigned by this call
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"splits": self.splits, "drives": self.drives, "changed": self.changed, "warnings": self.warnings}


def drive_splits(session: Session) -> dict[int, tuple[str, dict[str | None, int]]]:
    """{drive id: (name, {split or None: frame count})}."""
    out: dict[int, tuple[str, dict[str | None, int]]] = {}
    names = dict(session.execute(select(Drive.id, Drive.name)).all())
    for did in names:
        out[did] = (names[did], {})
    for did, split, n in session.execute(select(Frame.drive_id, Frame.split, func.count())
                                         .group_by(Frame.drive_id, Frame.split)):
        out[did][1][split] = int(n)
    return out


def test_drive_ids(session: Session) -> set[int]:
    """Drives with at least one test frame: none of their frames may ever be trained on."""
    return set(session.scalars(select(Frame.drive_id).where(Frame.split == "test").distinct()))


def _report(session: Session, changed: list[str], warnings: list[str]) -> SplitReport:
    rep = SplitReport(changed=changed, warnings=warnings)
    rep.splits = {s: {"drives": 0, "frames": 0} for s in (*SPLITS, "none")}
    for _did, (name, counts) in sorted(drive_splits(session).items(), key=lambda kv: kv[1][0]):
        assigned = [s for s in counts if s is not None]
        split = assigned[0] if len(assigned) == 1 and None not in counts else (
            "mixed" if len(assigned) > 1 else (assigned[0] + "+none" if assigned else "none"))
        total = sum(counts.values())
        rep.drives[name] = {"split": split, "frames": total}
        for s, n in counts.items():
            rep.splits[s or "none"]["frames"] += n
        for s in set(counts):
            rep.splits[s or "none"]["drives"] += 1
    if rep.splits["none"]["frames"] == 0:
        rep.splits.pop("none")
    return rep


def show_splits(engine: Engine) -> SplitReport:
    with session_scope(engine) as s:
        return _report(s, [], [])


def _order_key(name: str, seed: int) -> str:
    return hashlib.sha256(f"{seed}:{name}".encode()).hexdigest()


def make_splits(engine: Engine, *, seed: int = 0, shares: dict[str, float] | None = None,
                test: Sequence[str] = (), val: Sequence[str] = (), train: Sequence[str] = (),
                reset: bool = False) -> SplitReport:
    """Assign every drive (all its frames) to a split by the rule of the module docstring."""
    shares = dict(DEFAULT_SHARES if shares is None else shares)
    if set(shares) != set(SPLITS) or any(v < 0 for v in shares.values()) or sum(shares.values()) <= 0:
        raise ValueError(f"split shares must give a non-negative value for each of {', '.join(SPLITS)}")
    total_share = sum(shares.values())
    shares = {k: v / total_share for k, v in shares.items()}
    patterns = [("test", p) for p in test] + [("val", p) for p in val] + [("train", p) for p in train]

    def work(session: Session) -> SplitReport:
        info = drive_splits(session)
        if not info:
            raise ValueError("the database holds no drives: nothing to split (run `radarlabel build` first)")
        warnings: list[str] = []
        used = {p: False for _, p in patterns}
        target: dict[int, str] = {}
        for did, (name, _counts) in info.items():
            hits = {s for s, p in patterns if fnmatch.fnmatchcase(name, p)}
            for _s, p in patterns:
                if fnmatch.fnmatchcase(name, p):
                    used[p] = True
            if len(hits) > 1:
                raise ValueError(f"drive {name} matches patterns of several splits ({', '.join(sorted(hits))})")
            if hits:
                target[did] = hits.pop()
        for p, ok in used.items():
            if not ok:
                raise ValueError(f"no drive matches the split pattern {p!r}")
        have = {s: 0 for s in SPLITS}
        pending = []
        for did, (name, counts) in info.items():
            n = sum(counts.values())
            if did in target:
                have[target[did]] += n
                continue
            assigned = [s for s in counts if s is not None]
            if assigned and not reset:
                if len(assigned) > 1:  # frames of one drive in several splits: keep the strictest
                    keep = "test" if "test" in assigned else ("val" if "val" in assigned else "train")
                    warnings.append(f"drive {name} had frames in {', '.join(sorted(assigned))}; all set to {keep}")
                else:
                    keep = assigned[0]
                target[did] = keep
                have[keep] += n
            else:
                pending.append((did, name, n))
        pending.sort(key=lambda t: _order_key(t[1], seed))
        for did, _name, n in pending:
            total = sum(have.values()) + n
            deficit = {s: shares[s] * total - have[s] for s in SPLITS}
            best = max(_TIE_ORDER, key=lambda s: (round(deficit[s], 9), -_TIE_ORDER.index(s)))
            target[did] = best
            have[best] += n
        changed = []
        for did, split in target.items():
            name, counts = info[did]
            if set(counts) != {split}:
                ids = list(session.scalars(select(Frame.id).where(Frame.drive_id == did)))
                set_split(session, ids, split)
                changed.append(name)
        session.flush()
        if have["test"] == 0:
            warnings.append("no drive is in the test split (too few drives)")
        if have["val"] == 0:
            warnings.append("no drive is in the val split (too few drives)")
        return _report(session, sorted(changed), warnings)

    return run_write(engine, work)
