"""The bad-input property tests (tests/test_properties.py) at a larger example count: how many
cases each property tried, how they came out, and whether any failed.

pytest runs in a subprocess with RADARLABEL_PROPERTY_SCALE (x10, x2 with --quick) multiplying every
max_examples, RADARLABEL_PROPERTY_COUNTS naming the JSON file the test module writes its per-property
case counts to, and --junitxml for the pass/fail of each test. A failing property is reported here
(row "failing" = 1 and the falsifying example in the notes), not raised: the other benchmarks go on.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from benchmarks.common import row

REPO = Path(__file__).resolve().parents[1]
TEST_FILE = "tests/test_properties.py"


def _outcomes(junit: Path) -> dict[str, str]:
    """test function name -> passed / failed / error / skipped (parametrised ids folded)."""
    out: dict[str, str] = {}
    if not junit.is_file():
        return out
    for case in ET.parse(junit).getroot().iter("testcase"):
        name = case.get("name", "").split("[")[0]
        state = "passed"
        for tag in ("failure", "error", "skipped"):
            if case.find(tag) is not None:
                state = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
        if out.get(name, "passed") == "passed":
            out[name] = state
    return out


def run(quick: bool = False) -> dict:
    scale = 2 if quick else 10
    with tempfile.TemporaryDirectory(prefix="rl-bench-props-") as tmp:
        counts_path, junit = Path(tmp) / "counts.json", Path(tmp) / "junit.xml"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "RADARLABEL_PROPERTY_SCALE": str(scale),
               "RADARLABEL_PROPERTY_COUNTS": str(counts_path), "RADARLABEL_TEST_PG": "0"}
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}",
                            TEST_FILE], cwd=REPO, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        counts = json.loads(counts_path.read_text()) if counts_path.is_file() else {}
        outcomes = _outcomes(junit)
    rows, notes = [], []
    for prop in sorted(counts):
        c = dict(counts[prop])
        test, cases = c.pop("test", ""), int(c.pop("cases", 0))
        state = outcomes.get(test, "not run")
        rows.append(row(f"{prop}: cases tried", cases, "cases"))
        rows.append(row(f"{prop}: failing", 0 if state == "passed" else 1, "tests"))
        notes.append(f"- `{prop}` ({test}, {state}): " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    for test, state in sorted(outcomes.items()):
        if test not in {counts[k].get("test") for k in counts}:
            rows.append(row(f"{test}: failing", 0 if state == "passed" else 1, "tests"))
    rows.append(row("total cases tried", sum(int(v.get("cases", 0)) for v in counts.values()), "cases"))
    rows.append(row("wall time", wall, "s"))
    text = (f"Each property's `max_examples` x{scale} (RADARLABEL_PROPERTY_SCALE); outcomes per property:\n\n"
            + "\n".join(notes))
    if p.returncode != 0:
        tail = "\n".join((p.stdout + p.stderr).splitlines()[-40:])
        text += f"\n\npytest exit code {p.returncode}; last lines:\n\n```\n{tail}\n```"
    return {"title": "Bad-input property tests (hypothesis)",
            "command": f"RADARLABEL_PROPERTY_SCALE={scale} RADARLABEL_PROPERTY_COUNTS=counts.json "
                       f"pytest {TEST_FILE}",
            "rows": rows, "notes": text}


if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for r in res["rows"]:
        print(f"{r['what']}: {r['value']} {r['unit']}")
    print(res["notes"])
