//! `lidarlabel eval` on datasets whose right answer is known: the ground truth itself, the
//! ground truth with every label removed, and a hand-computed two-box case.

use crate::common;

use std::path::Path;

use common::{kitti_labels, kitti_velodyne, lidarlabel, scratch, shared, KittiCalib, KittiObject};
use lidarlabel_worker::{
    Box3d, Cloud, DatasetWriter, FrameLabels, FrameTracks, Instance, COCO_CLASSES,
};

const KITTI: [&str; 4] = ["000001", "000002", "000003", "000007"];

/// One labelled object of a hand-made dataset: its COCO name, its box, and a test that says
/// which points are its.
struct Object {
    class: &'static str,
    box3d: Box3d,
    contains: Box<dyn Fn([f64; 3]) -> bool>,
}

/// Writes a dataset of `frames` (cloud, objects). A point goes to the first object that
/// holds it; every object gets a box row, as the contract asks of instances with points.
fn write_dataset(out: &Path, frames: &[(Vec<[f32; 3]>, Vec<Object>)], labelled: bool) {
    let names: Vec<String> = COCO_CLASSES.iter().map(|c| c.to_string()).collect();
    let mut w = DatasetWriter::create(out, false, vec![]).unwrap();
    for (f, (xyz, objects)) in frames.iter().enumerate() {
        let cloud = Cloud {
            stamp_ns: f as i64 * 100_000_000,
            frame_id: "lidar".into(),
            xyz: xyz.clone(),
            intensity: vec![0.0; xyz.len()],
        };
        let mut instance = vec![0u32; xyz.len()];
        let mut instances = Vec::new();
        if labelled {
            for (k, o) in objects.iter().enumerate() {
                let id = k as u32 + 1;
                let mut n = 0;
                for (i, p) in xyz.iter().enumerate() {
                    if instance[i] == 0 && (o.contains)([p[0] as f64, p[1] as f64, p[2] as f64]) {
                        instance[i] = id;
                        n += 1;
                    }
                }
                instances.push(Instance {
                    id,
                    class_id: names.iter().position(|c| c == o.class).unwrap(),
                    score: 1.0,
                    camera: 0,
                    bbox2d: [0.0, 0.0, 1.0, 1.0],
                    box3d: o.box3d,
                    num_points: n,
                    evidence: Default::default(),
                });
            }
        }
        let num_labelled = instance.iter().filter(|i| **i > 0).count() as u32;
        let labels = FrameLabels {
            instance,
            instances,
            num_candidates: num_labelled,
            num_labelled,
            num_removed: 0,
            candidates: Vec::new(),
            timings: Default::default(),
        };
        let tracks = FrameTracks::alone(f as u32, 1 + 100 * f as u32, labels.instances.len());
        w.write_frame(
            f as u32,
            &cloud,
            &labels,
            &tracks,
            &[],
            &names,
            &["cam".to_string()],
        )
        .unwrap();
    }
    w.finish(&serde_json::json!({})).unwrap();
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
    // Cramer's rule: the 3×3 systems here are rotations, far from singular.
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    [0, 1, 2].map(|c| {
        let mut m = a;
        for r in 0..3 {
            m[r][c] = b[r];
        }
        det(m) / d
    })
}

/// The velodyne point whose rectified-camera coordinates are `rect`.
fn velo_of(calib: &KittiCalib, rect: [f64; 3]) -> [f64; 3] {
    // rect = R0 (T_rot x + T_t): solve the linear part for x.
    let r0t: Vec<[f64; 3]> = (0..3)
        .map(|i| [0, 1, 2].map(|j| (0..3).map(|k| calib.r0[i][k] * calib.tr[k][j]).sum::<f64>()))
        .collect();
    let t: Vec<f64> = (0..3)
        .map(|i| (0..3).map(|k| calib.r0[i][k] * calib.tr[k][3]).sum::<f64>())
        .collect();
    solve3(
        [r0t[0], r0t[1], r0t[2]],
        [rect[0] - t[0], rect[1] - t[1], rect[2] - t[2]],
    )
}

fn coco(kind: &str) -> Option<&'static str> {
    match kind {
        "Car" | "Van" => Some("car"),
        "Truck" => Some("truck"),
        "Tram" => Some("train"),
        "Pedestrian" | "Person_sitting" => Some("person"),
        "Cyclist" => Some("bicycle"),
        _ => None,
    }
}

/// The KITTI dev frames with every labelled object as a perfect prediction.
fn kitti_frames() -> Vec<(Vec<[f32; 3]>, Vec<Object>)> {
    KITTI
        .iter()
        .map(|id| {
            let calib = std::rc::Rc::new(KittiCalib::load(id));
            let xyz: Vec<[f32; 3]> = kitti_velodyne(id)
                .iter()
                .map(|p| [p[0], p[1], p[2]])
                .collect();
            let objects = kitti_labels(id)
                .into_iter()
                .filter_map(|o: KittiObject| {
                    let class = coco(&o.kind)?;
                    let [h, w, l] = o.hwl;
                    let c = velo_of(&calib, [o.loc[0], o.loc[1] - h / 2.0, o.loc[2]]);
                    let (s, co) = o.ry.sin_cos();
                    let tip = velo_of(&calib, [o.loc[0] + co, o.loc[1] - h / 2.0, o.loc[2] - s]);
                    let cal = calib.clone();
                    Some(Object {
                        class,
                        box3d: Box3d {
                            center: c.map(|v| v as f32),
                            length: l as f32,
                            width: w as f32,
                            height: h as f32,
                            yaw: (tip[1] - c[1]).atan2(tip[0] - c[0]) as f32,
                        },
                        contains: Box::new(move |p| o.contains_rect(cal.rect(p))),
                    })
                })
                .collect();
            (xyz, objects)
        })
        .collect()
}

fn nuscenes_info() -> serde_json::Value {
    let p = shared().join("data/nuscenes/sample_info.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn nuscenes_points() -> Vec<[f32; 3]> {
    let dir = shared().join("data/nuscenes");
    let bin = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".pcd.bin"))
        .unwrap();
    std::fs::read(bin)
        .unwrap()
        .chunks_exact(20)
        .map(|c| [0, 1, 2].map(|i| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap())))
        .collect()
}

fn nus_box(b: &[f64]) -> (Box3d, impl Fn([f64; 3]) -> bool) {
    let (c, lwh, yaw) = ([b[0], b[1], b[2]], [b[3], b[4], b[5]], b[6]);
    let contains = move |p: [f64; 3]| {
        let (s, co) = yaw.sin_cos();
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        (d[0] * co + d[1] * s).abs() <= lwh[0] / 2.0
            && (-d[0] * s + d[1] * co).abs() <= lwh[1] / 2.0
            && d[2].abs() <= lwh[2] / 2.0
    };
    (
        Box3d {
            center: c.map(|v| v as f32),
            length: lwh[0] as f32,
            width: lwh[1] as f32,
            height: lwh[2] as f32,
            yaw: yaw as f32,
        },
        contains,
    )
}

/// The nuScenes keyframe with every vehicle, pedestrian and cyclist as a perfect prediction.
fn nuscenes_frames() -> Vec<(Vec<[f32; 3]>, Vec<Object>)> {
    let info = nuscenes_info();
    let objects = info["instances"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|inst| {
            let class = match inst["bbox_label_3d"].as_i64().unwrap() {
                0 => "car",
                1 | 2 | 4 => "truck",
                3 => "bus",
                5 => "bicycle",
                6 => "motorcycle",
                7 => "person",
                _ => return None,
            };
            let b: Vec<f64> = inst["bbox_3d"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let (box3d, contains) = nus_box(&b);
            Some(Object {
                class,
                box3d,
                contains: Box::new(contains),
            })
        })
        .collect();
    vec![(nuscenes_points(), objects)]
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let o = lidarlabel(&[&["eval", "--json"], args].concat());
    assert!(
        o.status.success(),
        "lidarlabel eval failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn kitti_args(pred: &Path) -> Vec<String> {
    vec![
        "--pred".into(),
        pred.display().to_string(),
        "--kitti".into(),
        shared().join("data/kitti/training").display().to_string(),
        "--frames".into(),
        KITTI.join(","),
    ]
}

fn nuscenes_args(pred: &Path) -> Vec<String> {
    vec![
        "--pred".into(),
        pred.display().to_string(),
        "--nuscenes".into(),
        shared()
            .join("data/nuscenes/sample_info.json")
            .display()
            .to_string(),
    ]
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn assert_perfect(r: &serde_json::Value, gt_points: u64, gt_objects: u64) {
    let all = &r["points"]["all"];
    assert_eq!(all["precision"], 1.0, "{all}");
    assert_eq!(all["recall"], 1.0, "{all}");
    assert_eq!(all["f1"], 1.0, "{all}");
    assert_eq!(all["gt"], gt_points, "{all}");
    let b = &r["boxes"];
    assert_eq!(b["gt_objects"], gt_objects, "{b}");
    for k in [
        "recall_bev_50",
        "recall_bev_25",
        "recall_3d_50",
        "precision",
    ] {
        assert_eq!(b[k], 1.0, "{k}: {b}");
    }
    // The boxes went through float32: IoU 1 and errors 0 up to that rounding.
    assert!(b["mean_bev_iou"].as_f64().unwrap() > 0.9999, "{b}");
    assert!(b["median_centre_error_m"].as_f64().unwrap() < 1e-4, "{b}");
    assert!(b["median_yaw_error_deg"].as_f64().unwrap() < 1e-3, "{b}");
}

#[test]
fn the_ground_truth_itself_scores_perfectly_and_nothing_scores_zero_recall() {
    let dir = scratch("eval-gt");
    let (gt, empty) = (dir.path().join("gt"), dir.path().join("empty"));
    let frames = kitti_frames();
    write_dataset(&gt, &frames, true);
    write_dataset(&empty, &frames, false);
    let r = eval_json(&strs(&kitti_args(&gt)));
    // The point counts of shared/README.md (KITTI convention), Misc excluded; the box-level
    // objects are those with at least 10 points in view.
    assert_perfect(&r, 70 + 9 + 18 + 67 + 680 + 191 + 19 + 5 + 25, 7);
    assert_eq!(r["points"]["cyclist"]["gt"], 18 + 25);
    let r = eval_json(&strs(&kitti_args(&empty)));
    assert_eq!(r["points"]["all"]["recall"], 0.0);
    assert_eq!(r["points"]["all"]["labelled"], 0);
    assert!(r["points"]["all"]["precision"].is_null());
    assert_eq!(r["boxes"]["recall_bev_25"], 0.0);
    assert_eq!(r["boxes"]["mean_bev_iou"], 0.0);
    assert_eq!(r["boxes"]["predicted"], 0);

    let (gt, empty) = (dir.path().join("nus-gt"), dir.path().join("nus-empty"));
    let frames = nuscenes_frames();
    write_dataset(&gt, &frames, true);
    write_dataset(&empty, &frames, false);
    let r = eval_json(&strs(&nuscenes_args(&gt)));
    let b = &r["boxes"];
    assert_eq!(r["points"]["all"]["precision"], 1.0);
    assert_eq!(r["points"]["all"]["recall"], 1.0);
    assert!(b["gt_objects"].as_u64().unwrap() >= 5, "{b}");
    assert_eq!(b["recall_bev_50"], 1.0);
    assert!(b["mean_bev_iou"].as_f64().unwrap() > 0.9999);
    let r = eval_json(&strs(&nuscenes_args(&empty)));
    assert_eq!(r["points"]["all"]["recall"], 0.0);
    assert_eq!(r["boxes"]["recall_bev_25"], 0.0);
}

#[test]
fn a_box_shifted_along_its_heading_has_the_hand_computed_iou() {
    // The nuScenes truck (10.20 m × 2.88 m, 495 points) predicted 2 m ahead of where it is:
    // the rectangles overlap in (l − 2) × w, so BEV IoU = (l − 2) / (l + 2), and with equal
    // z and height the 3D IoU is the same; the centre error is 2 m, the yaw error 0.
    let info = nuscenes_info();
    let truck = info["instances"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["category"] == "truck" && i["num_lidar_pts"].as_u64().unwrap() > 400)
        .unwrap();
    let b: Vec<f64> = truck["bbox_3d"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let (gt_box, contains) = nus_box(&b);
    let (l, yaw) = (b[3], b[6]);
    let mut shifted = gt_box;
    shifted.center[0] += (2.0 * yaw.cos()) as f32;
    shifted.center[1] += (2.0 * yaw.sin()) as f32;
    let dir = scratch("eval-shift");
    let out = dir.path().join("d");
    write_dataset(
        &out,
        &[(
            nuscenes_points(),
            vec![Object {
                class: "truck",
                box3d: shifted,
                contains: Box::new(contains),
            }],
        )],
        true,
    );
    let r = eval_json(&strs(&nuscenes_args(&out)));
    let objects = r["boxes"]["objects"].as_array().unwrap();
    let m = objects
        .iter()
        .find(|o| o["name"] == "truck" && o["points_in_view"].as_u64().unwrap() > 400)
        .unwrap();
    let want = (l - 2.0) / (l + 2.0);
    // l = 10.204 m: (8.204 / 12.204) = 0.672.
    assert!((want - 0.672).abs() < 1e-3, "{want}");
    // float32 box values: a few 1e-7 relative.
    assert!((m["bev_iou"].as_f64().unwrap() - want).abs() < 1e-5, "{m}");
    assert!((m["iou_3d"].as_f64().unwrap() - want).abs() < 1e-5, "{m}");
    assert!(
        (m["centre_error_m"].as_f64().unwrap() - 2.0).abs() < 1e-5,
        "{m}"
    );
    assert!(m["yaw_error_deg"].as_f64().unwrap() < 1e-3, "{m}");
    // Every other object has no box of its group: IoU 0. The one box matches at 0.67.
    assert!(objects
        .iter()
        .filter(|o| o != &m && o["group"] != "vehicle")
        .all(|o| o["bev_iou"] == 0.0));
    assert_eq!(r["boxes"]["predicted_correct"], 1);
    assert_eq!(r["boxes"]["precision"], 1.0);
}

#[test]
fn bad_eval_input_is_one_line_of_error() {
    let dir = scratch("eval-bad");
    let out = dir.path().join("d");
    write_dataset(&out, &kitti_frames()[..1], true);
    let kitti = shared().join("data/kitti/training");
    // One frame, two ids.
    let o = lidarlabel(&[
        "eval",
        "--pred",
        out.to_str().unwrap(),
        "--kitti",
        kitti.to_str().unwrap(),
        "--frames",
        "000001,000002",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("1 frame(s) but the ground truth 2"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // An id without a label file.
    let o = lidarlabel(&[
        "eval",
        "--pred",
        out.to_str().unwrap(),
        "--kitti",
        kitti.to_str().unwrap(),
        "--frames",
        "000006",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("label_2/000006.txt"), "{err}");
    // No ground truth named.
    let o = lidarlabel(&["eval", "--pred", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    // Not a dataset.
    let o = lidarlabel(&[
        "eval",
        "--pred",
        dir.path().to_str().unwrap(),
        "--kitti",
        kitti.to_str().unwrap(),
        "--frames",
        "000001",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("frames.parquet"), "{err}");
}

#[test]
fn ground_truth_boxes_replace_the_detector_and_are_recorded() {
    let dir = scratch("eval-label2");
    let out = dir.path().join("d");
    let kitti = shared().join("data/kitti/training");
    let label2 = format!("kitti-label2:{}", kitti.display());
    let bag = common::bag("kitti_dev");
    // No model at all: with ground-truth boxes no ONNX session is built.
    let missing = dir.path().join("no-such-model.onnx");
    let r = eval_json(&[
        "--bag",
        bag.to_str().unwrap(),
        "--pred",
        out.to_str().unwrap(),
        "--detections",
        &label2,
        "--model",
        missing.to_str().unwrap(),
        "--kitti",
        kitti.to_str().unwrap(),
    ]);
    assert!(r["points"]["all"]["f1"].as_f64().unwrap() > 0.9, "{r}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    // The ids came from the bag's kitti_frame_ids and are recorded, with the folder absolute.
    assert_eq!(
        s["config"]["detections"]["frames"],
        serde_json::json!(["000001", "000002", "000003"])
    );
    let recorded = s["config"]["detections"]["kitti_label2"].as_str().unwrap();
    assert!(Path::new(recorded).is_absolute(), "{recorded}");
    // Truck, Car, Cyclist / Misc dropped, Car / Car: 5 boxes, every one with score 1.
    assert_eq!(s["cameras"][0]["detections"], 5);
    let boxes = common::read_boxes(&out);
    let mut labels: Vec<&str> = boxes.iter().map(|b| b.label.as_str()).collect();
    labels.sort();
    labels.dedup();
    assert_eq!(labels, ["bicycle", "car", "truck"]);

    // Fewer ids than sweeps is refused, naming the problem.
    let o = lidarlabel(&[
        "eval",
        "--bag",
        bag.to_str().unwrap(),
        "--pred",
        dir.path().join("e").to_str().unwrap(),
        "--detections",
        &label2,
        "--frames",
        "000001",
        "--kitti",
        kitti.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("3 sweeps but only 1 KITTI ids"), "{err}");
    assert!(!dir.path().join("e").exists());
}
