"""Run every benchmarks/bench_*.py module and write BENCHMARKS.md.

Each module exposes `run(quick: bool = False) -> dict` with keys: title, command, rows (from
benchmarks.common.row), and optional notes. Figures are medians; ratios are against a
baseline measured in the same run, on the machine described at the top of the file.
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib
import os
import pkgutil
import platform
import sys
import traceback

import numpy

import benchmarks


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            mem = f"{int(f.readline().split()[1]) / 2**20:.0f} GiB RAM"
    except OSError:
        pass
    # torch only for its version: spawned benchmark workers re-run this module's top level
    # (multiprocessing's spawn imports the parent's __main__), and most of them need no torch
    import torch

    return (f"{cpu}, {os.cpu_count()} logical cores, {mem}; Python {platform.python_version()}, "
            f"numpy {numpy.__version__}, torch {torch.__version__}; {platform.platform()}")


def fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="BENCHMARKS.md")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    ap.add_argument("--only", nargs="*", help="module names, e.g. bench_dsp")
    args = ap.parse_args()
    names = sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_"))
    if args.only:
        names = [n for n in names if n in args.only]
    lines = ["# Benchmarks", "",
             f"Written by `make bench` on {dt.date.today().isoformat()}.", "",
             f"Machine: {machine()}.", "",
             "Each figure is a median over repeated runs. *ratio* is how many times better the figure is "
             "than the baseline measured in the same run (above 1 means faster/better).", ""]
    failed = 0
    for name in names:
        print(f"bench: {name}", file=sys.stderr, flush=True)
        try:
            res = importlib.import_module(f"benchmarks.{name}").run(quick=args.quick)
        except Exception:  # noqa: BLE001 - a broken benchmark is reported, the others still run
            failed += 1
            lines += [f"## {name}", "", "FAILED:", "```", traceback.format_exc(), "```", ""]
            continue
        lines += [f"## {res['title']}", "", f"Command: `{res['command']}`", "",
                  "| what | value | unit | baseline | ratio |", "|---|---|---|---|---|"]
        for r in res["rows"]:
            base = "–" if r.get("baseline") is None else f"{fmt(r['baseline'])} ({r.get('baseline_what', '')})"
            ratio = "–" if r.get("ratio") is None else f"{r['ratio']:.2f}x"
            lines.append(f"| {r['what']} | {fmt(r['value'])} | {r['unit']} | {base} | {ratio} |")
        if res.get("notes"):
            lines += ["", res["notes"]]
        lines.append("")
    with open(args.out + ".tmp", "w") as f:
        f.write("\n".join(lines))
    os.replace(args.out + ".tmp", args.out)
    print(f"bench: wrote {args.out}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
