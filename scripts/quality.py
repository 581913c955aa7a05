#!/usr/bin/env python3
"""Label quality on the 14 KITTI dev frames, and the leave-one-frame-out check of the
method's tuned constants.

Every figure comes from `lidarlabel eval --json` (the same metric as `tests/quality.rs`):
the dev frames are two bags (000015 has its own calibration), labelled with ground-truth 2D
boxes and with YOLOX-Nano, pooled into one report.

Leave-one-frame-out: for every tuned constant, each value of its grid is run over all 14
frames; then each frame is scored with the value that does best on the *other* 13 frames
(objective: the mean of point F1, box recall at BEV IoU 0.5 and mean BEV IoU, over both
kinds of 2D boxes). The pooled figures of those held-out frames are compared with the
in-sample figures of the default values.

    scripts/quality.sh [--quick] [--only denoise.merge_gap]   (builds, then runs this)
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
KITTI = os.path.join(SHARED, "data/kitti/training")
DATA = os.path.join(ROOT, "target/test-data")
# One bag per calibration.
BAGS = {
    "kitti_dev13": ["000001", "000002", "000003", "000007", "000010", "000011", "000012",
                    "000013", "000014", "000016", "000017", "000018", "000019"],
    "kitti_000015": ["000015"],
}

# The constants of `geometric` that were chosen by looking at data, with the grid each is
# checked over (the default first). Constants fixed by physics or class statistics (the
# size priors, the clustering radius's growth with the beam spacing) are not here: README
# "Label quality" gives their reasons.
GRIDS = {
    "denoise.ground_threshold": [0.2, 0.1, 0.15, 0.25, 0.3],
    "denoise.cluster_radius": [0.3, 0.2, 0.25, 0.4, 0.5],
    "denoise.box_margin": [0.2, 0.1, 0.15, 0.3],
    "denoise.merge_gap": [2.0, 1.0, 1.5, 2.5, 3.0],
    "denoise.merge_inside": [0.7, 0.3, 0.5, 0.6, 0.8, 0.9],
    "denoise.object_ground_threshold": [0.05, 0.0, 0.1, 0.15],
    "denoise.min_points": [3, 1, 5, 8],
    # Each set is dataset-wide class statistics, but which one is the default was chosen
    # looking at these frames: checked like the tuned constants.
    "denoise.size_priors": ["kitti", "nuscenes", "mean"],
}


def ensure_bags():
    os.makedirs(DATA, exist_ok=True)
    for name, ids in BAGS.items():
        out = os.path.join(DATA, name)
        if os.path.isfile(os.path.join(out, "metadata.yaml")):
            continue
        tmp = tempfile.mkdtemp(prefix="." + name + "-", dir=DATA)
        subprocess.run([sys.executable, os.path.join(SHARED, "tools/kitti_to_rosbag.py"),
                        KITTI, os.path.join(tmp, "bag"), "--ids", *ids], check=True,
                       stdout=subprocess.DEVNULL)
        os.rename(os.path.join(tmp, "bag"), out)
        os.rmdir(tmp)


def run_eval(binary, source, config):
    """One pooled report over the dev frames; `source` is 'gt' or 'yolox'."""
    with tempfile.TemporaryDirectory() as d:
        cfg = os.path.join(d, "config.json")
        with open(cfg, "w") as f:
            json.dump(config, f)
        args = [binary, "eval", "--json", "--kitti", KITTI, "--config", cfg,
                "--model", os.path.join(SHARED, "models/yolox_nano.onnx")]
        for name in BAGS:
            args += ["--bag", os.path.join(DATA, name)]
        if source == "gt":
            args += ["--detections", "kitti-label2:" + KITTI]
        o = subprocess.run(args, capture_output=True, text=True)
        if o.returncode != 0:
            sys.exit(f"eval failed: {o.stderr}")
        return json.loads(o.stdout)


def nested(key, value):
    out = {}
    cur = out
    parts = key.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def pooled(report, frames):
    """Figures of `report` restricted to the frame ids in `frames`."""
    pts = {"labelled": 0, "gt": 0, "correct": 0}
    for f in report["per_frame"]:
        if f["frame_id"] in frames:
            for k in pts:
                pts[k] += f["points"]["all"][k]
    p = pts["correct"] / pts["labelled"] if pts["labelled"] else 0.0
    r = pts["correct"] / pts["gt"] if pts["gt"] else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    objs = [o for o in report["boxes"]["objects"] if o["frame_id"] in frames]
    preds = [b for b in report["predictions"] if b["frame_id"] in frames]
    n = len(objs)
    scored = [b for b in preds if b["verdict"] != "ignored"]
    return {
        "f1": f1,
        "recall_50": sum(o["bev_iou"] >= 0.5 for o in objs) / n if n else 0.0,
        "mean_iou": sum(o["bev_iou"] for o in objs) / n if n else 0.0,
        "precision": (sum(b["verdict"] == "correct" for b in scored) / len(scored)
                      if scored else 0.0),
        "objects": n,
    }


def objective(reports, frames):
    s = 0.0
    for rep in reports.values():
        q = pooled(rep, frames)
        s += (q["f1"] + q["recall_50"] + q["mean_iou"]) / 3
    return s / len(reports)


def lofo(binary, grids):
    all_ids = [i for ids in BAGS.values() for i in ids]
    rows = []
    for key, grid in grids.items():
        runs = {v: {s: run_eval(binary, s, nested(key, v)) for s in ("gt", "yolox")}
                for v in grid}
        chosen = {}
        for f in all_ids:
            rest = set(all_ids) - {f}
            chosen[f] = max(grid, key=lambda v: (objective(runs[v], rest), v == grid[0]))
        row = {"key": key, "default": grid[0], "grid": grid,
               "chosen": sorted(set(chosen.values()), key=grid.index),
               "frames_moved": sum(chosen[f] != grid[0] for f in all_ids)}
        for s in ("gt", "yolox"):
            ins = pooled(runs[grid[0]][s], set(all_ids))
            # Each frame under its own held-out choice, pooled: per-frame reports merged.
            merged = {"per_frame": [], "boxes": {"objects": []}, "predictions": []}
            for f in all_ids:
                r = runs[chosen[f]][s]
                merged["per_frame"] += [x for x in r["per_frame"] if x["frame_id"] == f]
                merged["boxes"]["objects"] += [x for x in r["boxes"]["objects"]
                                               if x["frame_id"] == f]
                merged["predictions"] += [x for x in r["predictions"] if x["frame_id"] == f]
            out = pooled(merged, set(all_ids))
            row[s] = {"in": ins, "lofo": out}
        rows.append(row)
        print(f"{key}: {row['chosen']}", file=sys.stderr)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/debug/lidarlabel"))
    ap.add_argument("--quick", action="store_true", help="only the in-sample table")
    ap.add_argument("--only", help="one constant of the grid")
    a = ap.parse_args()
    ensure_bags()
    if a.quick:
        for s in ("gt", "yolox"):
            q = pooled(run_eval(a.bin, s, {}), {i for ids in BAGS.values() for i in ids})
            print(s, json.dumps(q))
        return
    grids = {a.only: GRIDS[a.only]} if a.only else GRIDS
    rows = lofo(a.bin, grids)
    print("| constant | default | grid | held-out choices | frames moved "
          "| GT F1 in / LOFO | GT R@0.5 in / LOFO | GT mIoU in / LOFO "
          "| YOLOX F1 in / LOFO | YOLOX R@0.5 in / LOFO | YOLOX P in / LOFO |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        g, y = r["gt"], r["yolox"]
        c = lambda d, k: f"{d['in'][k]:.3f} / {d['lofo'][k]:.3f}"
        print(f"| `{r['key']}` | {r['default']} | {', '.join(map(str, r['grid']))} "
              f"| {', '.join(map(str, r['chosen']))} | {r['frames_moved']} of 14 "
              f"| {c(g, 'f1')} | {c(g, 'recall_50')} | {c(g, 'mean_iou')} "
              f"| {c(y, 'f1')} | {c(y, 'recall_50')} | {c(y, 'precision')} |")
    worst = max(abs(r[s]["in"][k] - r[s]["lofo"][k]) for r in rows for s in ("gt", "yolox")
                for k in ("f1", "recall_50", "mean_iou", "precision"))
    print(f"\nlargest in-sample vs leave-one-frame-out difference: {worst:.3f}")


if __name__ == "__main__":
    main()
