//! Label quality of every denoising method, measured by `lidarlabel eval` against ground
//! truth: the 14 labelled KITTI dev frames (000001–000003, 000007, 000010–000019; 44
//! objects with ≥ 10 points), with ground-truth 2D boxes and with YOLOX-Nano, and the
//! nuScenes keyframe (YOLOX, six cameras). Prints the tables of README.md's "Label quality"
//! and holds the default method to its targets; the other tests each show one failure class
//! of the quality issue fixed.
//!
//! The dev frames are two bags written under target/ by the shared converter (000015 has a
//! calibration of its own; the other 13 share one), pooled into one report by giving
//! `eval` both.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::{lidarlabel, root, scratch, shared};
use lidarlabel_worker::eval::{quality_scores, QualityScores};
use lidarlabel_worker::quality::{fit, predict, FEATURES, LAMBDA, NUM_FEATURES, WEIGHTS};
use serde_json::Value;

const METHODS: [&str; 5] = ["none", "kmeans", "ground", "cluster", "geometric"];
const DEFAULT: &str = "geometric";
const DEV13: [&str; 13] = [
    "000001", "000002", "000003", "000007", "000010", "000011", "000012", "000013", "000014",
    "000016", "000017", "000018", "000019",
];

fn kitti() -> PathBuf {
    shared().join("data/kitti/training")
}

/// A bag of KITTI object frames that share one calibration, written once under target/ by
/// the shared converter from the KITTI folder `src`.
fn kitti_bag(name: &str, src: &Path, ids: &[&str]) -> PathBuf {
    let dir = root().join("target").join("test-data");
    let bag = dir.join(name);
    if bag.join("metadata.yaml").is_file() {
        return bag;
    }
    std::fs::create_dir_all(&dir).unwrap();
    // Another test may be writing it too: write aside, then rename into place.
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}-"))
        .tempdir_in(&dir)
        .unwrap();
    let out = tmp.path().join("bag");
    let o = Command::new(common::python())
        .arg(shared().join("tools/kitti_to_rosbag.py"))
        .arg(src)
        .arg(&out)
        .arg("--ids")
        .args(ids)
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

fn dev_bags() -> Vec<PathBuf> {
    vec![
        kitti_bag("kitti_dev13", &kitti(), &DEV13),
        kitti_bag("kitti_000015", &kitti(), &["000015"]),
    ]
}

/// Camera-FOV crops of the full scans 000010–000019 but 000015 (one calibration): only the
/// points that project into image 2, as KITTI's `velodyne_reduced` keeps them, in a KITTI
/// folder under target/ whose other files are links to the shared ones.
fn fov_crop_bag() -> PathBuf {
    let ids: Vec<&str> = DEV13[4..].to_vec();
    let dir = root()
        .join("target")
        .join("test-data")
        .join("kitti_fov_crop_src");
    if !dir
        .join("velodyne")
        .join(format!("{}.bin", ids[ids.len() - 1]))
        .is_file()
    {
        let tmp = root()
            .join("target")
            .join("test-data")
            .join(format!(".kitti_fov_crop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(tmp.join("velodyne")).unwrap();
        for sub in ["calib", "image_2", "label_2"] {
            std::os::unix::fs::symlink(kitti().join(sub), tmp.join(sub)).unwrap();
        }
        for id in &ids {
            let cal = common::KittiCalib::load(id);
            let mut bytes = Vec::new();
            for p in common::kitti_velodyne(id) {
                let [u, v, w] = cal.project([p[0] as f64, p[1] as f64, p[2] as f64]);
                if w > 0.0 && (0.0..1242.0).contains(&(u / w)) && (0.0..375.0).contains(&(v / w)) {
                    for c in p {
                        bytes.extend_from_slice(&c.to_le_bytes());
                    }
                }
            }
            std::fs::write(tmp.join("velodyne").join(format!("{id}.bin")), bytes).unwrap();
        }
        if std::fs::rename(&tmp, &dir).is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
    }
    kitti_bag("kitti_fov_crop", &dir, &ids)
}

/// `lidarlabel eval --json` over `bags` (pooled) with a denoising method.
fn report(bags: &[PathBuf], method: &str, extra: &[&str]) -> Value {
    let dir = scratch("quality");
    let model = shared().join("models/yolox_nano.onnx");
    let mut args: Vec<String> = ["eval", "--json", "--denoise", method, "--model"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.push(model.to_str().unwrap().into());
    for (k, b) in bags.iter().enumerate() {
        args.push("--bag".into());
        args.push(b.to_str().unwrap().into());
        args.push("--pred".into());
        args.push(dir.path().join(format!("d{k}")).to_str().unwrap().into());
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = lidarlabel(&refs);
    assert!(
        o.status.success(),
        "eval {method}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn gt_args() -> Vec<String> {
    let k = kitti().to_str().unwrap().to_string();
    vec![
        "--kitti".into(),
        k.clone(),
        "--detections".into(),
        format!("kitti-label2:{k}"),
    ]
}

fn yolox_args() -> Vec<String> {
    vec!["--kitti".into(), kitti().to_str().unwrap().into()]
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// The default method on the 14 dev frames with ground-truth 2D boxes, shared by the tests
/// of the failure classes.
fn default_gt() -> &'static Value {
    static R: OnceLock<Value> = OnceLock::new();
    R.get_or_init(|| report(&dev_bags(), DEFAULT, &refs(&gt_args())))
}

/// The default method on the 14 dev frames with YOLOX-Nano.
fn default_yolox() -> &'static Value {
    static R: OnceLock<Value> = OnceLock::new();
    R.get_or_init(|| report(&dev_bags(), DEFAULT, &refs(&yolox_args())))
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
    objects: u64,
}

fn row(r: &Value) -> Row {
    let (p, b) = (&r["points"]["all"], &r["boxes"]);
    let f = |v: &Value| v.as_f64().unwrap_or(0.0);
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
        objects: b["gt_objects"].as_u64().unwrap(),
    }
}

fn print_table(title: &str, rows: &[(&str, Value)]) {
    println!("\n{title}");
    println!("| method | point P | point R | point F1 | box R BEV≥0.5 | R BEV≥0.25 | R 3D≥0.5 | mean BEV IoU | box P | centre err m | yaw err ° |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let o = |v: Option<f64>, d: usize| v.map_or("–".to_string(), |x| format!("{x:.d$}"));
    for (m, r) in rows {
        let r = row(r);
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

/// The default method per class group: points, and boxes with the objects behind them.
fn print_groups(title: &str, r: &Value) {
    println!("\n{title}, `{DEFAULT}` per class group");
    println!("| group | point P | point R | point F1 | GT objects | box R BEV≥0.5 | mean BEV IoU | boxes predicted | box P |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let o = |v: &Value, d: usize| v.as_f64().map_or("–".to_string(), |x| format!("{x:.d$}"));
    for g in ["vehicle", "pedestrian", "cyclist"] {
        let (p, b) = (&r["points"][g], &r["box_groups"][g]);
        println!(
            "| {g} | {} | {} | {} | {} | {} ({} of {}) | {} | {} | {} |",
            o(&p["precision"], 3),
            o(&p["recall"], 3),
            o(&p["f1"], 3),
            b["gt_objects"],
            o(&b["recall_bev_50"], 2),
            b["matched_bev_50"],
            b["gt_objects"],
            o(&b["mean_bev_iou"], 3),
            b["predicted"],
            o(&b["precision"], 2),
        );
    }
}

fn get(rows: &[(&str, Value)], m: &str) -> Row {
    row(&rows.iter().find(|r| r.0 == m).unwrap().1)
}

/// The default beats the paper's k-means and the raw frustum on point F1 and box recall.
fn beats_the_paper(rows: &[(&str, Value)]) {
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
    let bags = dev_bags();
    // Every method's report; the default's is the one the other tests share.
    let all = |args: &[String], default: &Value| -> Vec<(&str, Value)> {
        METHODS
            .iter()
            .map(|m| {
                let r = if *m == DEFAULT {
                    default.clone()
                } else {
                    report(&bags, m, &refs(args))
                };
                (*m, r)
            })
            .collect()
    };
    let gt = all(&gt_args(), default_gt());
    let n = get(&gt, DEFAULT).objects;
    assert_eq!(n, 44, "the dev frames hold 44 objects with >= 10 points");
    let title =
        format!("KITTI dev frames (14), ground-truth 2D boxes ({n} objects with >= 10 points)");
    print_table(&title, &gt);
    print_groups(&title, &gt.iter().find(|r| r.0 == DEFAULT).unwrap().1);
    let yolox = all(&yolox_args(), default_yolox());
    let title = format!("KITTI dev frames (14), YOLOX-Nano ({n} objects)");
    print_table(&title, &yolox);
    print_groups(&title, &yolox.iter().find(|r| r.0 == DEFAULT).unwrap().1);
    let info = shared().join("data/nuscenes/sample_info.json");
    let nus: Vec<(&str, Value)> = METHODS
        .iter()
        .map(|m| {
            let r = report(
                &[shared().join("bags/nuscenes_6cam")],
                m,
                &["--nuscenes", info.to_str().unwrap()],
            );
            (*m, r)
        })
        .collect();
    print_table("nuScenes keyframe, YOLOX-Nano, six cameras", &nus);

    beats_the_paper(&gt);
    beats_the_paper(&yolox);

    // The targets where the default meets them (with GT boxes point F1 >= 0.97, box
    // recall >= 0.85, mean BEV IoU >= 0.68; with YOLOX box recall >= 0.75); elsewhere held a
    // little below what the default reaches (README "Label quality"), so that a change that
    // loses an object fails.
    let d = get(&gt, DEFAULT);
    assert!(d.f1 >= 0.97, "GT boxes: point F1 {}", d.f1);
    assert!(d.recall_50 >= 0.85, "GT boxes: box recall {}", d.recall_50);
    assert!(d.mean_iou >= 0.68, "GT boxes: mean BEV IoU {}", d.mean_iou);
    assert!(
        d.box_precision >= 0.95,
        "GT boxes: box precision {}",
        d.box_precision
    );
    let d = get(&yolox, DEFAULT);
    assert!(d.f1 >= 0.9, "YOLOX: point F1 {}", d.f1);
    assert!(d.recall_50 >= 0.75, "YOLOX: box recall {}", d.recall_50);
    assert!(
        d.box_precision >= 0.72,
        "YOLOX: box precision {}",
        d.box_precision
    );
    // nuScenes: tiling by scale (detector.max_shrink) found two more of its 7 objects, and two
    // "persons" on nothing nuScenes labels (8 of 10 boxes right).
    let d = get(&nus, DEFAULT);
    assert!(d.f1 >= 0.88, "nuScenes: point F1 {}", d.f1);
    assert!(d.recall_50 >= 0.7, "nuScenes: box recall {}", d.recall_50);
    assert!(d.mean_iou >= 0.48, "nuScenes: mean BEV IoU {}", d.mean_iou);
    assert!(
        d.box_precision >= 0.75,
        "nuScenes: box precision {}",
        d.box_precision
    );
}

/// Objects cut by the left or right image border (000010, 000011, 000015, 000016, 000019:
/// cars 4–6 m away and a truck, truncation 0.5–0.98): the scan is not cut, so the object
/// grows into the points beyond the frustum and its box is fitted to all of them. Before,
/// these boxes sat 1.2–1.5 m off centre (BEV IoU ≈ 0.4).
#[test]
fn objects_cut_by_the_image_border_are_boxed_whole() {
    let r = default_gt();
    let cut: Vec<&Value> = r["boxes"]["objects"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| {
            let b = &o["gt_bbox2d"];
            b[0].as_f64().unwrap() <= 1.0 || b[2].as_f64().unwrap() >= 1236.0
        })
        .collect();
    for o in &cut {
        println!(
            "{} {} {} points: BEV IoU {:.2}, centre error {:.2} m",
            o["frame_id"], o["name"], o["points_in_view"], o["bev_iou"], o["centre_error_m"]
        );
    }
    assert!(cut.len() >= 4, "{} objects at the border", cut.len());
    for o in &cut {
        assert!(
            o["bev_iou"].as_f64().unwrap() >= 0.5,
            "{} {}: BEV IoU {}",
            o["frame_id"],
            o["name"],
            o["bev_iou"]
        );
    }
}

/// Pedestrians: a person's points spread over the body (limbs, clothing, a bag), so the box
/// is centred on them and not grown away from the sensor as a vehicle's hull is.
#[test]
fn pedestrians_are_centred_on_their_points() {
    let r = default_gt();
    let g = &r["box_groups"]["pedestrian"];
    let peds: Vec<&Value> = r["boxes"]["objects"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["group"] == "pedestrian" && o["centre_error_m"].is_number())
        .collect();
    let mut err: Vec<f64> = peds
        .iter()
        .map(|o| o["centre_error_m"].as_f64().unwrap())
        .collect();
    err.sort_by(f64::total_cmp);
    let median = err[err.len() / 2];
    println!("pedestrians: {g}, median centre error {median:.2} m");
    assert_eq!(g["gt_objects"], 9);
    assert!(median <= 0.2, "median centre error {median}");
    assert!(g["matched_bev_50"].as_u64().unwrap() >= 5, "{g}");
}

/// Camera-FOV-cropped clouds (only the points in the image, as KITTI `velodyne_reduced`):
/// the nine full scans 000010–000019 but 000015 cropped give the same labels in view as the
/// full scans, within a few points: nothing in the method needs the points the camera
/// does not see, except the growth of objects cut by the border.
#[test]
fn camera_fov_crops_label_like_full_scans() {
    let crop = report(&[fov_crop_bag()], DEFAULT, &refs(&gt_args()));
    let full = report(
        &[kitti_bag("kitti_dev9", &kitti(), &DEV13[4..])],
        DEFAULT,
        &refs(&gt_args()),
    );
    let (c, f) = (row(&crop), row(&full));
    println!(
        "crop: point P {:.3} R {:.3} box R {:.2}; full: point P {:.3} R {:.3} box R {:.2}",
        c.precision, c.recall, c.recall_50, f.precision, f.recall, f.recall_50
    );
    assert!(c.precision >= 0.93, "crop point precision {}", c.precision);
    assert!(
        (c.f1 - f.f1).abs() <= 0.02,
        "crop F1 {} vs full {}",
        c.f1,
        f.f1
    );
}

/// The fate of every 2D box (`candidates.parquet`), on the 13 dev frames that share a
/// calibration with their ground-truth 2D boxes: each box of `boxes.parquet` is led by one
/// 2D box, the 2D boxes' labelled points add up to the frame's, and every ground-truth object
/// with points has its 2D box there with a fate, so none vanishes without a reason.
#[test]
fn every_2d_box_has_a_fate_and_no_object_vanishes_silently() {
    let dir = scratch("candidates");
    let pred = dir.path().join("dev13");
    let bag = dev_bags().remove(0);
    let mut args = vec![
        "eval".to_string(),
        "--json".into(),
        "--bag".into(),
        bag.to_str().unwrap().into(),
        "--pred".into(),
        pred.to_str().unwrap().into(),
    ];
    args.extend(gt_args());
    let o = lidarlabel(&refs(&args));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();

    let cands = common::read_candidates(&pred);
    let boxes = common::read_boxes(&pred);
    let frames = common::read_frames(&pred);
    assert_eq!(frames.len(), 13);
    for b in &boxes {
        let leads: Vec<_> = cands
            .iter()
            .filter(|c| c.frame == b.frame && c.instance == Some(b.instance) && c.fate == "object")
            .collect();
        assert_eq!(leads.len(), 1, "frame {} instance {}", b.frame, b.instance);
        let c = leads[0];
        assert_eq!((&c.label, &c.camera, c.bbox), (&b.label, &b.camera, b.bbox));
        // The highest-scoring box leads, even one that added no point of its own.
        assert!(c.num_points <= b.num_points);
    }
    for c in &cands {
        match c.fate.as_str() {
            "rejected" => {
                assert!(
                    c.reason.is_some() && c.instance.is_none() && c.num_points == 0,
                    "{c:?}"
                )
            }
            "object" | "second_detection" => {
                assert!(c.reason.is_none(), "{c:?}");
                let i = c.instance.expect("an instance");
                assert!(boxes.iter().any(|b| b.frame == c.frame && b.instance == i));
            }
            f => panic!("fate {f}"),
        }
        assert!(c.num_points <= c.num_in_box || c.fate != "rejected");
    }
    // One camera: every labelled point was labelled by exactly one 2D box.
    for &(f, _, _, labelled, _) in &frames {
        let by_boxes: u32 = cands
            .iter()
            .filter(|c| c.frame == f)
            .map(|c| c.num_points)
            .sum();
        assert_eq!(by_boxes, labelled, "frame {f}");
    }
    // Every object with points has its own 2D box, and a missed one says what became of it.
    let objects = r["boxes"]["objects"].as_array().unwrap();
    println!("{} GT objects", objects.len());
    assert_eq!(objects.len(), 39);
    for o in objects {
        let b = &o["box2d"];
        assert!(
            b["iou_2d"].as_f64().unwrap_or(0.0) > 0.99,
            "{} {}: {b}",
            o["frame_id"],
            o["name"]
        );
    }
    let missed = objects
        .iter()
        .filter(|o| o["bev_iou"].as_f64().unwrap() < 0.5)
        .count() as u64;
    let by_fate: u64 = r["missed"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    println!(
        "2D boxes: {}\nmissed by fate: {}",
        r["candidates"], r["missed"]
    );
    assert_eq!(by_fate, missed);
    assert!(r["missed"].get("no 2D box").is_none());
    let total: u64 = r["candidates"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total as usize, cands.len());
}

/// A ground-truth object's 2D box in the eval report.
fn gt_bbox2d(o: &Value) -> Vec<f64> {
    o["gt_bbox2d"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

fn iou_2d(a: &[f64], c: &[f64]) -> f64 {
    let w = (a[2].min(c[2]) - a[0].max(c[0])).max(0.0);
    let h = (a[3].min(c[3]) - a[1].max(c[1])).max(0.0);
    let area = |r: &[f64]| (r[2] - r[0]) * (r[3] - r[1]);
    w * h / (area(a) + area(c) - w * h)
}

/// Objects partly hidden behind another: a box over a labelled object that is not a second
/// box of the same object (its 2D box overlaps the front one's by IoU 0.3–0.35 and ends a
/// quarter of its height higher in the image: it stands farther away) makes an object of its
/// own. The two cars behind other cars in 000010 were taken as second detections of the cars
/// in front, and lost.
#[test]
fn objects_behind_others_are_not_taken_for_second_detections() {
    let r = default_gt();
    let objects = r["boxes"]["objects"].as_array().unwrap();
    let hidden: Vec<&Value> = objects
        .iter()
        .filter(|o| {
            let a = gt_bbox2d(o);
            objects.iter().any(|p| {
                let c = gt_bbox2d(p);
                p["frame"] == o["frame"]
                    && iou_2d(&a, &c) >= 0.25
                    && c[3] - a[3] >= 0.25 * (a[3] - a[1])
            })
        })
        .collect();
    for o in &hidden {
        println!(
            "{} {} {} points: BEV IoU {:.2}, its 2D box: {}",
            o["frame_id"], o["name"], o["points_in_view"], o["bev_iou"], o["box2d"]["fate"]
        );
    }
    assert_eq!(hidden.len(), 2);
    for o in &hidden {
        assert_eq!(o["box2d"]["fate"], "object", "{o}");
        assert!(o["bev_iou"].as_f64().unwrap() >= 0.5, "{o}");
    }
}

/// 000011: a pedestrian 1 m behind another, their ground-truth 2D boxes at IoU 0.72 on the
/// same image row. Two boxes of one class that overlap so much are two objects (a detector's
/// NMS keeps no such pair of one object), so the second is no second detection of the first;
/// and boxes come front to back, so what it finds lies behind the front pedestrian: before,
/// it was taken for a second detection of the front one (no object), and, made its own, it
/// took a low cluster in front of the front pedestrian (BEV IoU 0).
#[test]
fn an_object_right_behind_another_of_its_class_is_its_own() {
    let r = default_gt();
    let objects = r["boxes"]["objects"].as_array().unwrap();
    let mut pairs = Vec::new();
    for (i, o) in objects.iter().enumerate() {
        for p in &objects[i + 1..] {
            if p["frame"] == o["frame"]
                && p["name"] == o["name"]
                && iou_2d(&gt_bbox2d(o), &gt_bbox2d(p)) >= 0.5
            {
                pairs.push((o, p));
            }
        }
    }
    assert_eq!(pairs.len(), 1, "the dev frames hold one such pair (000011)");
    let (o, p) = pairs[0];
    let range = |o: &Value| {
        let c = &o["pred_box"]["center"];
        c[0].as_f64().unwrap().hypot(c[1].as_f64().unwrap())
    };
    let gt_range = |o: &Value| {
        let c = &o["gt_box"]["center"];
        c[0].as_f64().unwrap().hypot(c[1].as_f64().unwrap())
    };
    for x in [o, p] {
        println!(
            "{} {} {} points: BEV IoU {:.2}, its 2D box: {}",
            x["frame_id"], x["name"], x["points_in_view"], x["bev_iou"], x["box2d"]["fate"]
        );
        assert_eq!(x["box2d"]["fate"], "object", "{x}");
        assert!(x["bev_iou"].as_f64().unwrap() >= 0.25, "{x}");
    }
    assert_ne!(o["instance"], p["instance"]);
    // The one behind is boxed behind.
    assert_eq!(range(o) < range(p), gt_range(o) < gt_range(p), "{o}\n{p}");
}

/// A cyclist is a rider on a cycle: whichever of the rider's `person` box and the cycle's box
/// is resolved first and whichever leads the object (the higher score names it), the box
/// takes the cycle's extent, not a person's footprint (a third of a bicycle's length). Built
/// from dev data: YOLOX boxes 000007's cyclist as a person only (BEV IoU 0.49 with a
/// person's prior); here the bicycle box it missed is added to YOLOX's own boxes of the 13
/// frames, through a sidecar file: the lower part of the cyclist's ground-truth 2D box, as
/// tall as a bicycle is of a cyclist (1.1 of KITTI's 1.74 m), scored below the rider; once
/// down to the wheels (the cycle's box first, front to back, taking the whole cyclist), once
/// ending above the rider's feet (the rider's first, taking it all), once down to the wheels
/// with the rider's box ending at the pedals.
#[test]
fn a_rider_and_the_cycle_under_them_are_one_cyclist_boxed_as_a_cyclist() {
    let yolox = default_yolox();
    let cyclist = |r: &Value| -> Value {
        r["boxes"]["objects"]
            .as_array()
            .unwrap()
            .iter()
            .find(|o| o["frame_id"] == "000007" && o["group"] == "cyclist")
            .expect("000007's cyclist")
            .clone()
    };
    let alone = cyclist(yolox);
    assert_eq!(alone["box2d"]["label"], "person", "{alone}");
    let rider_score = alone["box2d"]["score"].as_f64().unwrap();
    let gt = gt_bbox2d(&alone);

    let dir = scratch("quality-rider");
    let bag = &dev_bags()[0];
    let sidecar = dir.path().join("yolox.json");
    let model = shared().join("models/yolox_nano.onnx");
    let o = lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        dir.path().join("run").to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--write-detections",
        sidecar.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: Value = serde_json::from_slice(&std::fs::read(&sidecar).unwrap()).unwrap();
    // The image of 000007: the one holding the rider's box.
    let rider = doc["detections"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| {
            e["class"] == "person" && (e["score"].as_f64().unwrap() - rider_score).abs() < 1e-4
        })
        .expect("the rider's box in the sidecar")
        .clone();
    let rider_bottom = rider["box"][3].as_f64().unwrap();
    let top = gt[3] - (1.1 / 1.74) * (gt[3] - gt[1]);
    // The third case: the rider's box ends at the pedals, a quarter of the cycle's height
    // above its wheels (not on the cycle's image row, so no second box of one object by
    // the row test), yet over the cycle: one cyclist.
    let pedals = gt[3] - 0.25 * (gt[3] - top);
    for (case, bottom, feet) in [
        ("down to the wheels", gt[3], rider_bottom),
        (
            "ending above the rider's feet",
            rider_bottom - 1.0,
            rider_bottom,
        ),
        (
            "down to the wheels, the rider's feet on the pedals",
            gt[3],
            pedals,
        ),
    ] {
        let mut cycle = rider.clone();
        cycle["class"] = "bicycle".into();
        cycle["box"] = serde_json::json!([gt[0], top, gt[2], bottom]);
        cycle["score"] = (rider_score * 0.9).into();
        let mut paired = doc.clone();
        let entries = paired["detections"].as_array_mut().unwrap();
        for e in entries.iter_mut() {
            if *e == rider {
                e["box"][3] = feet.into();
            }
        }
        entries.push(cycle);
        let file = dir.path().join("paired.json");
        std::fs::write(&file, serde_json::to_vec(&paired).unwrap()).unwrap();
        let r = report(
            std::slice::from_ref(bag),
            DEFAULT,
            &[
                "--kitti",
                kitti().to_str().unwrap(),
                "--detections",
                &format!("file:{}", file.display()),
            ],
        );
        let both = cyclist(&r);
        let inst = both["instance"].as_u64().expect("boxed");
        let label = r["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["frame_id"] == "000007" && p["instance"].as_u64() == Some(inst))
            .unwrap()["label"]
            .clone();
        let length = both["pred_box"]["lwh"][0].as_f64().unwrap();
        println!(
            "000007 cyclist, bicycle box {case}: {label}, BEV IoU {:.2}, length {length:.2} m (the person box alone: {:.2}, {:.2} m)",
            both["bev_iou"], alone["bev_iou"], alone["pred_box"]["lwh"][0]
        );
        assert!(length >= 1.5, "{case}: a cyclist's length: {length}");
        assert!(both["bev_iou"].as_f64().unwrap() >= 0.5, "{case}: {both}");
        // The rider names the object (it scores higher), also where the cycle's box came
        // first and took the whole cyclist, leaving it no point to add; the box is still a
        // cyclist's.
        assert_eq!(label, "person", "{case}");
    }
}

/// Parked bicycles and a scooter in 000015 (KITTI labels no cyclist there) were labelled
/// cyclists by YOLOX's `bicycle` and `motorcycle` boxes: 712 cyclist points of which 20 were
/// right. A cyclist is a rider on a cycle: a cycle box whose points stay below a rider's
/// height with no person box on it is rejected (`no_rider`), and its points go to no one.
#[test]
fn cycles_nobody_rides_are_not_cyclists() {
    let r = default_yolox();
    let cyc = &r["points"]["cyclist"];
    let labelled = cyc["labelled"].as_u64().unwrap();
    let correct = cyc["correct"].as_u64().unwrap();
    println!("YOLOX cyclist points: {correct} right of {labelled}");
    assert!(
        correct >= 15,
        "the 000001 and 000007 cyclists keep their points"
    );
    assert!(
        correct as f64 >= 0.9 * labelled as f64,
        "cyclist point precision {correct}/{labelled}"
    );
    let no_rider = r["candidates"]["rejected: no_rider"].as_u64().unwrap_or(0);
    assert!(no_rider >= 2, "{}", r["candidates"]);
    // The parked cycles' points went to no pedestrian either.
    let ped = &r["points"]["pedestrian"];
    assert!(ped["precision"].as_f64().unwrap() >= 0.85, "{ped}");
}

/// 000017's car, 48 m ahead, shows a few rings of its rear; a hedge 58-70 m away, 13 m
/// long, covers more of its 2D box, and took it (a 13 m "car", BEV IoU 0). No car is twice
/// the class's length: such a cluster is not the object.
#[test]
fn background_larger_than_the_class_is_not_the_object() {
    let r = default_gt();
    let car = r["boxes"]["objects"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["frame_id"] == "000017" && o["name"] == "Car")
        .expect("000017 has one car");
    println!("{car}");
    let pred = &car["pred_box"];
    let lwh = pred["lwh"].as_array().unwrap();
    assert!(lwh[0].as_f64().unwrap() < 6.0, "{pred}");
    assert!(car["bev_iou"].as_f64().unwrap() >= 0.25, "{car}");
    assert!(car["centre_error_m"].as_f64().unwrap() < 1.5, "{car}");
}

/// A box of a report, as the quality model sees it.
struct Judged {
    frame: String,
    features: [f64; NUM_FEATURES],
    quality: f64,
    score: f64,
    physics: bool,
    matched: bool,
}

/// The judged boxes of a report that count (not ignored).
fn judged(r: &Value) -> Vec<Judged> {
    r["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["verdict"] != "ignored")
        .map(|p| {
            let j = &p["judged"];
            assert!(j.is_object(), "a box without quality: {p}");
            let flags = j["flags"].as_str().unwrap();
            let features: Vec<f64> = j["features"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            Judged {
                frame: p["frame_id"].as_str().unwrap().to_string(),
                features: features.try_into().unwrap(),
                quality: j["quality"].as_f64().unwrap(),
                score: j["score"].as_f64().unwrap(),
                physics: ["implausible_size", "floating", "sunk"]
                    .iter()
                    .any(|f| flags.split(',').any(|x| x == *f)),
                matched: p["bev_iou"].as_f64().unwrap() >= 0.5,
            }
        })
        .collect()
}

fn print_bins(title: &str, q: &QualityScores) {
    println!(
        "\n{title}: {} boxes, {} match at BEV IoU >= 0.5; ROC AUC quality {:.3}, detector score {}",
        q.boxes,
        q.matched_bev_50,
        q.auc_quality.unwrap_or(0.0),
        q.auc_score.map_or("-".into(), |a| format!("{a:.3}"))
    );
    println!("| quality bin | boxes | match at BEV IoU ≥ 0.5 | share | mean quality |");
    println!("|---|---|---|---|---|");
    for b in &q.bins {
        println!(
            "| {:.2}–{:.2} | {} | {} | {:.2} | {:.2} |",
            b.min_quality, b.max_quality, b.boxes, b.matched_bev_50, b.share, b.mean_quality
        );
    }
}

fn scores(boxes: &[&Judged], quality: impl Fn(&Judged) -> f64) -> QualityScores {
    let q: Vec<(f64, f64, bool)> = boxes
        .iter()
        .map(|b| (quality(b), b.score, b.matched))
        .collect();
    quality_scores(&q, 5)
}

#[test]
fn box_quality_is_calibrated_and_beats_the_detector_score() {
    let (gt, yolox) = (judged(default_gt()), judged(default_yolox()));
    let all: Vec<&Judged> = gt.iter().chain(&yolox).collect();
    // The model as shipped, pooled over both detectors, by five bins of equal count.
    let pooled = scores(&all, |b| b.quality);
    print_bins(
        "quality, GT 2D boxes and YOLOX-Nano pooled (in-sample)",
        &pooled,
    );
    let y = scores(&yolox.iter().collect::<Vec<_>>(), |b| b.quality);
    print_bins("quality, YOLOX-Nano (in-sample)", &y);
    let g = scores(&gt.iter().collect::<Vec<_>>(), |b| b.quality);
    print_bins("quality, GT 2D boxes (in-sample)", &g);

    // Leave one frame out: each frame's boxes judged by weights fitted without that frame
    // (physics limits are not fitted: those boxes stay at 0).
    let frames: std::collections::BTreeSet<&str> = all.iter().map(|b| b.frame.as_str()).collect();
    let mut lofo: std::collections::HashMap<*const Judged, f64> = Default::default();
    for f in &frames {
        let train: Vec<&&Judged> = all.iter().filter(|b| b.frame != *f && !b.physics).collect();
        let x: Vec<[f64; NUM_FEATURES]> = train.iter().map(|b| b.features).collect();
        let yv: Vec<bool> = train.iter().map(|b| b.matched).collect();
        let w = fit(&x, &yv, LAMBDA);
        for b in all.iter().filter(|b| b.frame == *f) {
            let q = if b.physics {
                0.0
            } else {
                predict(&w, &b.features)
            };
            lofo.insert(*b as *const Judged, q);
        }
    }
    let lq = |b: &Judged| lofo[&(b as *const Judged)];
    let lofo_pooled = scores(&all, lq);
    print_bins("quality, leave-one-frame-out, pooled", &lofo_pooled);
    let lofo_y = scores(&yolox.iter().collect::<Vec<_>>(), lq);
    print_bins("quality, leave-one-frame-out, YOLOX-Nano", &lofo_y);
    let lofo_g = scores(&gt.iter().collect::<Vec<_>>(), lq);
    print_bins("quality, leave-one-frame-out, GT 2D boxes", &lofo_g);

    // The weights of all frames, for `quality::WEIGHTS`.
    let train: Vec<&&Judged> = all.iter().filter(|b| !b.physics).collect();
    let w = fit(
        &train.iter().map(|b| b.features).collect::<Vec<_>>(),
        &train.iter().map(|b| b.matched).collect::<Vec<_>>(),
        LAMBDA,
    );
    println!(
        "\nfitted on all 14 frames (intercept, then {FEATURES:?}):\n{w:?}\nshipped: {WEIGHTS:?}"
    );

    // The score is calibrated on the final boxes: a change to the pipeline that moves them
    // must refit it.
    let drift = w
        .iter()
        .zip(&WEIGHTS)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        drift < 0.01,
        "the boxes changed since quality::WEIGHTS was fitted: paste the weights printed above"
    );
    for b in &pooled.bins {
        assert!(b.boxes >= 10, "{:?}", pooled.bins);
    }
    for pair in pooled.bins.windows(2) {
        assert!(
            pair[1].share > pair[0].share || pair[1].share == 1.0,
            "the match share must rise from bin to bin (or stay at 1): {:?}",
            pooled.bins
        );
    }
    let (aq, asc) = (y.auc_quality.unwrap(), y.auc_score.unwrap());
    assert!(
        aq > asc,
        "YOLOX: quality's AUC {aq:.3} must beat the score's {asc:.3}"
    );
    let lq_auc = lofo_y.auc_quality.unwrap();
    assert!(
        lq_auc > asc,
        "YOLOX, leave-one-frame-out: quality's AUC {lq_auc:.3} must beat the score's {asc:.3}"
    );
    assert!(g.auc_quality.unwrap() > 0.5 && lofo_g.auc_quality.unwrap() > 0.5);
    assert!(
        lofo_pooled.auc_quality.unwrap() > pooled.auc_quality.unwrap() - 0.1,
        "the model overfits: {lofo_pooled:?}"
    );
}
