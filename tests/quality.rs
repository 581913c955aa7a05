//! Label quality of every denoising method on every shared labelled set, measured by
//! `lidarlabel eval` against ground truth: the KITTI dev frames 000001, 000002, 000003 and
//! 000007 (with ground-truth 2D boxes and with YOLOX-Nano) and the nuScenes keyframe (YOLOX,
//! six cameras). Prints the table of README.md's "Label quality" and holds the default
//! method to the targets of the quality issue.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::{lidarlabel, root, scratch, shared};

const METHODS: [&str; 5] = ["none", "kmeans", "ground", "cluster", "geometric"];
const DEFAULT: &str = "geometric";

/// A bag of the four labelled KITTI dev frames (000007 is in no shared bag; all four share
/// one calibration), written once under target/ by the shared converter.
fn kitti_dev4() -> PathBuf {
    let dir = root().join("target").join("test-data");
    let bag = dir.join("kitti_dev4");
    if bag.join("metadata.yaml").is_file() {
        return bag;
    }
    std::fs::create_dir_all(&dir).unwrap();
    // Another test binary may be writing it too: write aside, then rename into place.
    let tmp = tempfile::Builder::new()
        .prefix(".kitti_dev4-")
        .tempdir_in(&dir)
        .unwrap();
    let out = tmp.path().join("bag");
    let o = Command::new("python3")
        .arg(shared().join("tools/kitti_to_rosbag.py"))
        .arg(shared().join("data/kitti/training"))
        .arg(&out)
        .args(["--ids", "000001", "000002", "000003", "000007"])
        .output()
        .expect("python3 (pip install -r ../shared/tools/requirements.txt)");
    assert!(
        o.status.success(),
        "kitti_to_rosbag.py: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    if std::fs::rename(&out, &bag).is_err() {
        assert!(bag.join("metadata.yaml").is_file());
    }
    bag
}

#[derive(Debug, Clone)]
struct Row {
    f1: f64,
    precision: f64,
    recall: f64,
    recall_50: f64,
    recall_25: f64,
    recall_3d: f64,
    mean_iou: f64,
    box_precision: f64,
    centre: Option<f64>,
    yaw: Option<f64>,
}

fn eval(bag: &std::path::Path, method: &str, extra: &[&str]) -> Row {
    let dir = scratch("quality");
    let out = dir.path().join("d");
    let model = shared().join("models/yolox_nano.onnx");
    let mut args = vec![
        "eval",
        "--json",
        "--bag",
        bag.to_str().unwrap(),
        "--pred",
        out.to_str().unwrap(),
        "--denoise",
        method,
        "--model",
        model.to_str().unwrap(),
    ];
    args.extend(extra);
    let o = lidarlabel(&args);
    assert!(
        o.status.success(),
        "eval {method}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (p, b) = (&r["points"]["all"], &r["boxes"]);
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
    Row {
        f1: f(&p["f1"]),
        precision: f(&p["precision"]),
        recall: f(&p["recall"]),
        recall_50: f(&b["recall_bev_50"]),
        recall_25: f(&b["recall_bev_25"]),
        recall_3d: f(&b["recall_3d_50"]),
        mean_iou: f(&b["mean_bev_iou"]),
        box_precision: f(&b["precision"]),
        centre: b["median_centre_error_m"].as_f64(),
        yaw: b["median_yaw_error_deg"].as_f64(),
    }
}

fn print_table(title: &str, rows: &[(&str, Row)]) {
    println!("\n{title}");
    println!("| method | point P | point R | point F1 | box R BEV≥0.5 | R BEV≥0.25 | R 3D≥0.5 | mean BEV IoU | box P | centre err m | yaw err ° |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let o = |v: Option<f64>, d: usize| v.map_or("–".to_string(), |x| format!("{x:.d$}"));
    for (m, r) in rows {
        println!(
            "| {m} | {:.3} | {:.3} | {:.3} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} | {} | {} |",
            r.precision,
            r.recall,
            r.f1,
            r.recall_50,
            r.recall_25,
            r.recall_3d,
            r.mean_iou,
            r.box_precision,
            o(r.centre, 2),
            o(r.yaw, 1)
        );
    }
}

fn get<'a>(rows: &'a [(&str, Row)], m: &str) -> &'a Row {
    &rows.iter().find(|r| r.0 == m).unwrap().1
}

/// The default beats the paper's k-means and the raw frustum on point F1 and box recall.
fn beats_the_paper(rows: &[(&str, Row)]) {
    let d = get(rows, DEFAULT);
    for base in ["none", "kmeans"] {
        let b = get(rows, base);
        assert!(d.f1 > b.f1, "{DEFAULT} F1 {} vs {base} {}", d.f1, b.f1);
        assert!(
            d.recall_50 > b.recall_50,
            "{DEFAULT} box recall {} vs {base} {}",
            d.recall_50,
            b.recall_50
        );
    }
}

#[test]
fn the_default_beats_kmeans_and_the_frustum_and_meets_the_targets() {
    let bag = kitti_dev4();
    let kitti = shared().join("data/kitti/training");
    let label2 = format!("kitti-label2:{}", kitti.display());
    let kitti_args = ["--kitti", kitti.to_str().unwrap()];

    let gt: Vec<(&str, Row)> = METHODS
        .iter()
        .map(|m| {
            let extra = [&kitti_args[..], &["--detections", label2.as_str()]].concat();
            (*m, eval(&bag, m, &extra))
        })
        .collect();
    print_table(
        "KITTI 000001 000002 000003 000007, ground-truth 2D boxes (7 objects with >= 10 points)",
        &gt,
    );
    let yolox: Vec<(&str, Row)> = METHODS
        .iter()
        .map(|m| (*m, eval(&bag, m, &kitti_args)))
        .collect();
    print_table("KITTI 000001 000002 000003 000007, YOLOX-Nano", &yolox);
    let info = shared().join("data/nuscenes/sample_info.json");
    let nus: Vec<(&str, Row)> = METHODS
        .iter()
        .map(|m| {
            (
                *m,
                eval(
                    &shared().join("bags/nuscenes_6cam"),
                    m,
                    &["--nuscenes", info.to_str().unwrap()],
                ),
            )
        })
        .collect();
    print_table("nuScenes keyframe, YOLOX-Nano, six cameras", &nus);

    beats_the_paper(&gt);
    beats_the_paper(&yolox);

    // The targets of the quality issue.
    let d = get(&gt, DEFAULT);
    assert!(d.f1 >= 0.96, "GT boxes: point F1 {}", d.f1);
    assert!(d.recall_50 >= 0.85, "GT boxes: box recall {}", d.recall_50);
    assert!(d.mean_iou >= 0.65, "GT boxes: mean BEV IoU {}", d.mean_iou);
    let d = get(&yolox, DEFAULT);
    assert!(d.f1 >= 0.93, "YOLOX: point F1 {}", d.f1);
    assert!(d.recall_50 >= 0.75, "YOLOX: box recall {}", d.recall_50);
    assert!(
        d.box_precision >= 0.8,
        "YOLOX: box precision {}",
        d.box_precision
    );
    let d = get(&nus, DEFAULT);
    assert!(d.f1 >= 0.80, "nuScenes: point F1 {}", d.f1);
    assert!(
        d.box_precision >= 0.9,
        "nuScenes: box precision {}",
        d.box_precision
    );
}
