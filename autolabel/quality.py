"""Quality of the LiDAR auto labels against simulator truth, and the choice of the filter
thresholds on held-out drives (evaluation and oracle code: reads db.eval_truth and the truth
scene segments of simulated drives; the auto-labelling pipeline never imports this module).

Truth (issue 4): the vehicles that are radar-visible and centred in the BEV grid. Every other
truth vehicle is ignored: missing it is no miss, and an auto box matching it (IoU >= the
threshold) is no false positive. Matching: detector.metrics (greedy by score, rotated IoU).

Stages (`stages` of the report), all in the radar frame, from the per-frame stage files that
`radarlabel autolabel` writes (autolabel/run.py), so they are exactly the sets the run had:
  geometric          the geometric detector alone (one run)
  geometric+tta      its 8 (identical, by invariance) TTA sets fused: the same boxes
  bev                the learned BEV detector on the original sweep (TTA variant 0)
  bev+tta            its 8 TTA sets fused (soft-NMS 0.9, the run's fusion settings)
  ensemble           both detectors' 16 sets fused: every fused object, before any filter
  ensemble+auc       the radar-response filter alone (AUC >= the run's threshold)
  ensemble+score     the fused-score cut alone (fused score >= the run's min_fused_score)
  ensemble+filter    both, the false-positive filter: what was written to the DB
No stage but the last two applies a score threshold: every box a detector (or a fusion)
returns counts.
`overall`, `per_scene` and `per_range` score the auto boxes stored in the DB (source auto,
live or superseded by a human correction, i.e. what the auto-labeller wrote), which equal the
last stage unless the DB was changed since.

Scene of a frame: the simulator's segment at its radar time (truth/meta.json of the drive's
source folder), else the frame's human scene tag, else "unknown". Range bands: the box centre's
range from the radar (detector.metrics.RANGE_BANDS).

Radar-invisible objects: truth vehicles centred in the grid that the radar cannot see (not
radar_visible: fully occluded, or too weak) but the LiDAR does (>= 10 returns). The report
counts how many the LiDAR ensemble found (IoU >= 0.3 with a fused box) and of those how many
the filter dropped and kept: a radar dataset should not ask the radar detector for them.

Threshold procedure (`choose_thresholds`): on DBs of drives held out for it (seeds disjoint
from the detector's training drives and the evaluation drives), built and auto-labelled, the
fused boxes of every frame (all of them, before the filter) are matched against truth at
IoU 0.5; for each radar format (img-music, img-fft), each weight of the geometric detector's
evidence in the label score (0, 0.1, .., 1; the BEV detector's is 1), each minimum label score
(77 quantiles of the scores) and every AUC threshold, F1 of the kept boxes is computed
(autolabel.radar_response.f1_curve, misses included), and the (format, weight, score, AUC)
with the highest F1 wins.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from sqlalchemy import or_, select

from autolabel.config import DEFAULT_CONFIG_PATH, load_autolabel_config
from autolabel.fusion import FusionConfig, fuse_detections
from autolabel.radar_response import f1_curve, radar_response_auc
from autolabel.run import stage_path
from db.engine import open_db, session_scope
from db.eval_truth import is_scored, iter_truth
from db.models import Box, Drive, Frame, ModelRun
from detector.metrics import RANGE_BANDS, evaluate_pr, match_frame, precision_recall_iou, threshold_key
from geometry.boxes import rotated_iou
from radar.grid import BEVGrid
from store.data_folder import load_array

__all__ = ["IOU_THRESHOLDS", "STAGES", "quality_report", "format_report", "markdown_tables",
           "choose_thresholds", "write_thresholds", "load_eval_frames"]

IOU_THRESHOLDS = (0.3, 0.5, 0.7)
STAGES = ("geometric", "geometric+tta", "bev", "bev+tta", "ensemble", "ensemble+auc", "ensemble+score",
          "ensemble+filter")
INVISIBLE_MIN_LIDAR_POINTS = 10


def _scene_lookup(source_path: str | None):
    """radar time -> scene of the simulated drive (None when the source has no truth)."""
    if not source_path:
        return None
    f = Path(source_path) / "truth" / "meta.json"
    if not f.is_file():
        return None
    segs = json.loads(f.read_text()).get("segments", [])

    def at(t: float) -> str | None:
        for s in segs:
            if s["t_start"] <= t < s["t_end"]:
                return s["scene"]
        return segs[-1]["scene"] if segs else None
    return at


def _seed_of(source_path: str | None) -> int | None:
    f = Path(source_path) / "truth" / "meta.json" if source_path else None
    if f is None or not f.is_file():
        return None
    return json.loads(f.read_text()).get("generator", {}).get("seed")


def load_eval_frames(db_url: str, drives: Sequence[str] | None = None, need_stages: bool = True) -> list[dict]:
    """Per auto-labelled frame: truth (gt, ignore, invisible), DB auto boxes, stage arrays, scene."""

    engine = open_db(db_url)
    out = []
    try:
        with session_scope(engine) as s:
            q = (select(Frame.id, Frame.index, Frame.radar_t, Frame.scene, Frame.img_music_path, Frame.img_fft_path,
                        Frame.sweep_path, Drive.name, Drive.data_dir, Drive.source_path)
                 .join(Drive, Drive.id == Frame.drive_id).order_by(Drive.id, Frame.index))
            if drives:
                q = q.where(Drive.name.in_(list(drives)))
            frames = s.execute(q).all()
            scenes = {}
            ids = [int(f.id) for f in frames]
            truth = dict(iter_truth(s, ids))
            auto: dict[int, list] = {i: [] for i in ids}
            for i in range(0, len(ids), 500):
                chunk = ids[i:i + 500]
                for b in s.scalars(select(Box).where(
                        Box.frame_id.in_(chunk), Box.source == "auto",
                        or_(Box.deleted_at.is_(None), Box.deleted_reason == "superseded"))):
                    auto[b.frame_id].append([b.cx, b.cy, b.length, b.width, b.yaw,
                                             b.score if b.score is not None else 1.0])
            for f in frames:
                index = int(f._mapping["index"])   # to a type checker, f.index is the tuple method
                sp = stage_path(f.data_dir, index) if f.data_dir else None
                if need_stages and (sp is None or not sp.is_file()):
                    continue
                if f.name not in scenes:
                    scenes[f.name] = _scene_lookup(f.source_path)
                look = scenes[f.name]
                scene = (look(float(f.radar_t)) if look else None) or f.scene or "unknown"
                tb = truth.get(int(f.id), [])
                arr = np.array([[t.cx, t.cy, t.length, t.width, t.yaw] for t in tb]).reshape(-1, 5)
                vis = np.array([is_scored(t) for t in tb], dtype=bool)
                inv = np.array([bool(t.in_grid and not t.radar_visible and (t.lidar_points or 0)
                                     >= INVISIBLE_MIN_LIDAR_POINTS) for t in tb], dtype=bool)
                st = {}
                if sp is not None and sp.is_file():
                    with np.load(sp, allow_pickle=False) as z:
                        st = {k: z[k] for k in z.files}
                out.append({"frame_id": int(f.id), "index": index, "drive": f.name, "scene": scene,
                            "seed": _seed_of(f.source_path),
                            "data_dir": f.data_dir, "img_music_path": f.img_music_path,
                            "img_fft_path": f.img_fft_path, "sweep_path": f.sweep_path, "gt": arr[vis],
                            "ignore": arr[~vis],
                            "invisible": arr[inv], "auto": np.array(auto[int(f.id)]).reshape(-1, 6), "stages": st})
    finally:
        engine.dispose()
    return out


def _shape(pr: dict) -> tuple[dict, dict]:
    """evaluate_pr-like {thr: summary} -> ({thr: precision/recall/mean_iou}, {thr: tp/fp/fn})."""
    vals = {k: {m: v[m] for m in ("precision", "recall", "mean_iou")} for k, v in pr.items()}
    cnts = {k: {m: v[m] for m in ("tp", "fp", "fn")} for k, v in pr.items()}
    return vals, cnts


def _pr(gts: list[np.ndarray], preds: list[np.ndarray], ign: list[np.ndarray]) -> dict:
    return {threshold_key(t): precision_recall_iou(gts, preds, t, ign) for t in IOU_THRESHOLDS}


def _stage_sets(fr: dict, fusion_cfg: FusionConfig, min_score: float, auc_threshold: float) -> dict[str, np.ndarray]:
    """The boxes (M, 6) of every stage of one frame; ensemble stages carry the label score."""
    st = fr["stages"]
    geo = st.get("geometric", np.zeros((0, 6))).reshape(-1, 6)
    bev = st.get("bev", np.zeros((0, 6))).reshape(-1, 6)
    bset = st.get("bev_set", np.zeros(0)).astype(int)
    sets = [bev[bset == k] for k in range(8)]
    fused = st.get("fused", np.zeros((0, 6))).reshape(-1, 6)
    label = st.get("label_score", fused[:, 5])
    ens = np.c_[fused[:, :5], label].reshape(-1, 6)
    auc = st.get("auc", np.zeros(len(fused)))
    kept = st.get("kept", np.zeros(len(fused), bool)).astype(bool)
    return {"geometric": geo,
            "geometric+tta": fuse_detections({"geometric": [geo] * 8}, fusion_cfg).as_array(),
            "bev": sets[0], "bev+tta": fuse_detections({"bev": sets}, fusion_cfg).as_array(),
            "ensemble": ens, "ensemble+auc": ens[auc >= auc_threshold],
            "ensemble+score": ens[label >= min_score], "ensemble+filter": ens[kept]}


def _run_config(db_url: str) -> tuple:
    """(fusion config, min label score, AUC threshold) of the newest auto-labelling run (else
    of the committed config)."""


    engine = open_db(db_url)
    try:
        with session_scope(engine) as s:
            cfg = s.scalar(select(ModelRun.config).where(ModelRun.kind == "autolabel").order_by(ModelRun.id.desc()))
    finally:
        engine.dispose()
    try:
        fusion = FusionConfig(**cfg["fusion"])
        return (replace(fusion, min_fused_score=0.0), float(cfg["pipeline"]["min_score"]),
                float(cfg["radar_filter"]["auc_threshold"]))
    except (TypeError, KeyError, ValueError):
        c = load_autolabel_config()
        return replace(c.fusion, min_fused_score=0.0), c.pipeline.min_score, c.radar_filter.auc_threshold


def quality_report(db_url: str, drives: Sequence[str] | None = None) -> dict:
    """The report object (module docstring); NaN where a ratio is undefined (JSON null)."""
    frames = load_eval_frames(db_url, drives)
    if not frames:
        raise ValueError("no auto-labelled frame with a stage file in the database; run `radarlabel autolabel` first")
    fusion_cfg, min_score, auc_thr = _run_config(db_url)
    gts = [f["gt"] for f in frames]
    ign = [f["ignore"] for f in frames]
    auto = [f["auto"] for f in frames]
    ev = evaluate_pr(gts, auto, IOU_THRESHOLDS, ign)
    overall, c_overall = _shape(ev["overall"])
    per_range, c_range = {}, {}
    for band in (b[0] for b in RANGE_BANDS):
        per_range[band], c_range[band] = _shape(ev["per_range"][band])
    per_scene, c_scene = {}, {}
    for sc in sorted({f["scene"] for f in frames}):
        sel = [i for i, f in enumerate(frames) if f["scene"] == sc]
        per_scene[sc], c_scene[sc] = _shape(_pr([gts[i] for i in sel], [auto[i] for i in sel], [ign[i] for i in sel]))
    stage_sets = [_stage_sets(f, fusion_cfg, min_score, auc_thr) for f in frames]
    stages, c_stages = {}, {}
    for name in STAGES:
        stages[name], c_stages[name] = _shape(_pr(gts, [s[name] for s in stage_sets], ign))
    # radar-invisible, LiDAR-visible vehicles: found by the ensemble? dropped or kept by the filter?
    inv = {"vehicles": 0, "found_by_lidar": 0, "dropped_by_filter": 0, "kept_by_filter": 0}
    for f in frames:
        b = f["invisible"]
        if not len(b):
            continue
        inv["vehicles"] += len(b)
        fused = f["stages"].get("fused", np.zeros((0, 6))).reshape(-1, 6)
        kept = f["stages"].get("kept", np.zeros(len(fused), bool)).astype(bool)
        if not len(fused):
            continue
        iou = rotated_iou(b, fused[:, :5])
        for k in range(len(b)):
            j = int(np.argmax(iou[k]))
            if iou[k, j] >= 0.3:
                inv["found_by_lidar"] += 1
                inv["kept_by_filter" if kept[j] else "dropped_by_filter"] += 1
    n_fused = int(sum(len(s["ensemble"]) for s in stage_sets))
    n_kept = int(sum(len(s["ensemble+filter"]) for s in stage_sets))
    return {"overall": overall, "per_scene": per_scene, "per_range": per_range, "stages": stages,
            "radar_invisible": inv,
            "counts": {"overall": c_overall, "per_scene": c_scene, "per_range": c_range, "stages": c_stages,
                       "frames": len(frames), "truth_vehicles": int(sum(len(g) for g in gts)),
                       "ignored_vehicles": int(sum(len(i) for i in ign)), "auto_boxes": int(sum(len(a) for a in auto)),
                       "fused_boxes": n_fused, "kept_boxes": n_kept},
            "drives": sorted({f["drive"] for f in frames}), "iou_thresholds": list(IOU_THRESHOLDS)}


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def markdown_tables(rep: dict) -> str:
    """The report as markdown tables (docs/RESULTS.md)."""
    lines = []

    def table(title: str, rows: dict, counts: dict | None) -> None:
        lines.append(f"**{title}**\n")
        head = "| | " + " | ".join(f"P@{t} | R@{t} | mIoU@{t}" for t in ("0.3", "0.5", "0.7")) + " | TP/FP/FN @0.5 |"
        lines.append(head)
        lines.append("|---" * (1 + 3 * 3 + 1) + "|")
        for name, v in rows.items():
            cells = []
            for t in ("0.3", "0.5", "0.7"):
                cells += [_fmt(v[t]["precision"]), _fmt(v[t]["recall"]), _fmt(v[t]["mean_iou"])]
            c = (counts or {}).get(name, {}).get("0.5")
            cells.append(f"{c['tp']}/{c['fp']}/{c['fn']}" if c else "")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")

    c = rep["counts"]
    table("Overall (auto boxes in the DB)", {"overall": rep["overall"]}, {"overall": c["overall"]})
    table("Per stage", rep["stages"], c["stages"])
    table("Per scene", rep["per_scene"], c["per_scene"])
    table("Per range band (m from the radar)", rep["per_range"], c["per_range"])
    inv = rep["radar_invisible"]
    lines.append(f"Radar-invisible, LiDAR-visible vehicles (>= {INVISIBLE_MIN_LIDAR_POINTS} returns, centred in "
                 f"the grid): {inv['vehicles']}; found by the LiDAR ensemble {inv['found_by_lidar']}; the filter "
                 f"dropped {inv['dropped_by_filter']} and kept {inv['kept_by_filter']}.\n")
    lines.append(f"{c['frames']} frames, {c['truth_vehicles']} truth vehicles (radar-visible, in the grid), "
                 f"{c['ignored_vehicles']} ignored; {c['fused_boxes']} fused boxes, {c['kept_boxes']} kept.")
    return "\n".join(lines)


def format_report(rep: dict) -> str:
    return f"Auto-label quality on {', '.join(rep['drives'])}\n\n" + markdown_tables(rep)


# ----------------------------------------------------------------------------- thresholds

def _match_candidates(frames: list[dict]) -> tuple[list, int]:
    """Per fused box: (frame, row, geometric score, BEV score, is_true) for the boxes that do not
    only match an ignored vehicle; and the truth vehicles no fused box matched (IoU 0.5)."""
    cands, missed = [], 0
    for fi, f in enumerate(frames):
        st = f["stages"]
        fused = st.get("fused", np.zeros((0, 6))).reshape(-1, 6)
        ds = st.get("detector_score", np.zeros((len(fused), 2))).reshape(-1, 2)
        m = match_frame(f["gt"], fused, 0.5, f["ignore"])
        missed += int(m.fn_mask.sum())
        for j in range(len(fused)):
            if m.ignored[j]:
                continue
            cands.append((fi, j, float(ds[j, 0]), float(ds[j, 1]), bool(m.tp[j])))
    return cands, missed


WEIGHT_GRID = tuple(round(0.1 * k, 1) for k in range(0, 11))


def _best_cut(score: np.ndarray, auc: np.ndarray, true: np.ndarray, missed: int) -> dict | None:
    """Best F1 of "score >= s and AUC >= t" over s (score quantiles) and every t."""
    levels = np.unique(np.quantile(score, np.linspace(0.0, 0.95, 77)))
    best = None
    for s_min in levels:
        sel = score >= s_min
        if not (sel & true).any():
            continue
        curve = f1_curve(auc[sel], true[sel], missed + int((true & ~sel).sum()))
        j = int(np.argmax(curve["f1"]))
        t = curve["thresholds"]
        below = score[score < s_min]
        rec = {"min_score": float(0.5 * (s_min + below.max())) if len(below) else 0.0,
               "auc_threshold": 0.0 if j == 0 else float(0.5 * (t[j] + t[j - 1])),
               "f1": float(curve["f1"][j]), "precision": float(curve["precision"][j]),
               "recall": float(curve["recall"][j]), "tp": int(curve["tp"][j]), "fp": int(curve["fp"][j])}
        if best is None or rec["f1"] > best["f1"] + 1e-12:
            best = rec
    return best


def choose_thresholds(db_url: str, config_path: str | os.PathLike | None = None,
                      formats: Sequence[str] = ("img-music", "img-fft")) -> dict:
    """The F1-maximising (radar format, geometric weight, minimum label score, AUC threshold)
    on held-out drives (module docstring)."""

    cfg = load_autolabel_config(config_path)
    rf = cfg.radar_filter
    frames = load_eval_frames(db_url)
    if not frames:
        raise ValueError("no auto-labelled frame with a stage file in the database; build and auto-label the "
                         "held-out drives first")
    cands, missed_all = _match_candidates(frames)
    if not any(c[4] for c in cands):
        raise ValueError("no fused box matches a truth vehicle; cannot choose a threshold")
    by_frame: dict[int, list[int]] = {}
    for ci, c in enumerate(cands):
        by_frame.setdefault(c[0], []).append(ci)
    ds = np.array([[c[2], c[3]] for c in cands]).reshape(-1, 2)
    true = np.array([c[4] for c in cands], dtype=bool)
    results: dict[str, dict[str, Any]] = {}
    for fmt in formats:
        key = "img_music_path" if fmt == "img-music" else "img_fft_path"
        auc = np.zeros(len(cands))
        for fi, cis in by_frame.items():
            f = frames[fi]
            img = load_array(Path(f["data_dir"]) / f[key])
            fused = f["stages"]["fused"].reshape(-1, 6)
            rows = [cands[ci][1] for ci in cis]
            auc[cis] = radar_response_auc(img, BEVGrid(40.0 / img.shape[0]), fused[rows, :5], rf.enlarge,
                                          rf.frame_floor_db(img))
        best = None
        for w in WEIGHT_GRID:
            pipe = replace(cfg.pipeline, weight_geometric=w, weight_bev=1.0)
            score = pipe.label_score(ds, ("geometric", "bev"))
            rec = _best_cut(score, auc, true, missed_all)
            if rec is not None and (best is None or rec["f1"] > best["f1"] + 1e-12):
                best = dict(rec, weight_geometric=w)
        curve0 = f1_curve(auc, true, missed_all)              # the radar filter alone
        j0 = int(np.argmax(curve0["f1"]))
        results[fmt] = {"best": best,
                        "auc_only": {"f1": float(curve0["f1"][j0]), "precision": float(curve0["precision"][j0]),
                                     "recall": float(curve0["recall"][j0])},
                        "no_filter": {"f1": float(curve0["f1"][0]), "precision": float(curve0["precision"][0]),
                                      "recall": float(curve0["recall"][0])}}
    fmt_best = max(formats, key=lambda f: (results[f]["best"]["f1"], f == "img-music"))
    return {"best": results[fmt_best]["best"], "radar_format": fmt_best, "formats": results,
            "frames": len(frames), "candidates": len(cands), "truth_missed_by_fusion": missed_all,
            "drives": sorted({f["drive"] for f in frames}),
            "seeds": sorted({f["seed"] for f in frames if f["seed"] is not None}),
            "floor_reference": rf.floor_reference, "noise_offset_db": rf.noise_offset_db}


def write_thresholds(rep: dict, config_path: str | os.PathLike | None = None, command: str = "") -> Path:
    """Rewrite the config's auc_threshold, min_score, weight_geometric and radar_format lines in place
    (comments and the rest of the file kept), with a comment naming the drives and command."""
    p = Path(config_path) if config_path else DEFAULT_CONFIG_PATH
    text = p.read_text()
    b = rep["best"]
    seeds = ", ".join(str(x) for x in rep.get("seeds", [])) or "unknown"
    note = (f"# chosen by `{command}` (F1 {b['f1']:.3f}, P {b['precision']:.3f}, R {b['recall']:.3f} at IoU 0.5) "
            f"on {rep['frames']} frames of held-out drives {', '.join(rep['drives'])} (simulator seeds {seeds})")

    def sub(key: str, value: str, text: str) -> str:
        pat = re.compile(rf"^(\s*){re.escape(key)}:[^\n]*$", re.M)
        if not pat.search(text):
            raise ValueError(f"{p} has no `{key}:` line to update")
        return pat.sub(lambda m: f"{m.group(1)}{key}: {value}", text, count=1)

    text = sub("auc_threshold", f"{b['auc_threshold']:.5f}", text)
    text = sub("min_score", f"{b['min_score']:.4f}", text)
    text = sub("weight_geometric", f"{b['weight_geometric']:.2f}", text)
    text = sub("radar_format", rep["radar_format"], text)
    text = re.sub(r"^\s*# chosen by `radarlabel autolabel-threshold[^\n]*\n", "", text, flags=re.M)
    text = re.sub(r"^(\s*)auc_threshold:", lambda m: f"{m.group(1)}{note}\n{m.group(1)}auc_threshold:", text,
                  count=1, flags=re.M)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text)
    load_autolabel_config(tmp)        # refuse to commit a file that does not load
    tmp.replace(p)
    return p
