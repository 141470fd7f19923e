"""docs/img/architecture.png: the layers and the imports between packages, read from the source.

Reproduce: .venv/bin/python scripts/figure_architecture.py [--out docs/img/architecture.png]
The graph is tests/test_layers.py's (every import, inside functions too); an arrow's number is how
many module-to-module imports run from one package to the other. Arrows only run downward, or
sideways where tests/test_layers.py lists a reason.
"""
from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # after the backend is chosen
from matplotlib.patches import FancyBboxPatch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from test_layers import LAYERS, import_edges  # noqa: E402 - tests/ is not a package

ROLE = {
    "geometry": "boxes, IoU, NMS,\nframes, angles",
    "radar": "FFT, MUSIC,\npolar <-> BEV",
    "store": "drive + data folders,\natomic, checksums",
    "db": "models, queries,\nmigrations, runs",
    "sim": "synthetic drives",
    "autolabel": "buildup,\nauto labels",
    "detector": "network, training,\ninference, metrics",
    "review": "sampling, queries,\nexport, fit, oracle",
    "labeltool": "the viser app",
    "radarlabel": "the CLI",
}


# x of each package: staggered so that arrows between single-package layers do not overlap
X = {"geometry": 5.0, "radar": 2.6, "store": 7.4, "db": 5.0, "sim": 1.6, "autolabel": 5.0, "detector": 8.4,
     "review": 2.6, "labeltool": 7.4, "radarlabel": 5.0}


def positions() -> dict[str, tuple[float, float]]:
    return {pkg: (X[pkg], float(layer)) for pkg, layer in LAYERS.items()}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs/img/architecture.png"))
    args = ap.parse_args()
    counts: collections.Counter[tuple[str, str]] = collections.Counter()
    for e in import_edges(ROOT):
        a, b = e.src.split(".")[0], e.dst.split(".")[0]
        if a != b:
            counts[(a, b)] += 1
    pos = positions()
    fig, ax = plt.subplots(figsize=(11, 9))
    for layer in sorted(set(LAYERS.values())):
        ax.axhspan(layer - 0.42, layer + 0.42, color="#f2f2f2" if layer % 2 else "#e6e6e6", zorder=0)
        ax.text(0.05, layer, f"layer {layer}", va="center", fontsize=9, color="#555")
    for (a, b), n in counts.items():
        (xa, ya), (xb, yb) = pos[a], pos[b]
        rad = 0.25 if ya == yb else 0.08
        ax.annotate("", xy=(xb, yb + (0.28 if yb < ya else 0)), xytext=(xa, ya - (0.28 if yb < ya else 0)),
                    arrowprops=dict(arrowstyle="-|>", color="#4477aa", lw=0.6 + 0.12 * min(n, 20),
                                    connectionstyle=f"arc3,rad={rad}", alpha=0.7), zorder=1)
        tx, ty = xa + 0.3 * (xb - xa), ya + 0.3 * (yb - ya)
        ax.text(tx, ty, str(n), fontsize=7, color="#224466", zorder=3,
                bbox=dict(fc="white", ec="none", pad=0.5, alpha=0.8))
    for pkg, (x, y) in pos.items():
        ax.add_patch(FancyBboxPatch((x - 1.0, y - 0.27), 2.0, 0.54, boxstyle="round,pad=0.02",
                                    fc="white", ec="#333", lw=1.2, zorder=2))
        ax.text(x, y + 0.09, pkg + "/", ha="center", va="center", fontsize=11, weight="bold", zorder=4)
        ax.text(x, y - 0.13, ROLE.get(pkg, ""), ha="center", va="center", fontsize=7, color="#444", zorder=4)
    ax.set_xlim(0, 10)
    ax.set_ylim(0.4, max(LAYERS.values()) + 0.6)
    ax.axis("off")
    ax.set_title("radarlabel: layers (bottom up) and imports between packages (arrow: module imports)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
