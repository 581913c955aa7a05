//! Tracks through a sequence with ground truth that the test builds, since no shared bag has
//! labelled tracks: KITTI 000019 (a car 10 m ahead and 3 m to the right, front and left side in
//! view) seen from ten poses of an ego that drives forward and to the right past it, by a known
//! motion. Each sweep is the real scan moved into the ego's frame then, keeping alternate
//! points (no return repeats between real sweeps) and, of the car, only the points on faces
//! the ego can see from where it is (from the last sweeps, nearly straight ahead of it, only
//! its front face). The 2D box of each sweep is the ground-truth box projected through the
//! calibration, given as a sidecar, since the image does not move.
//!
//! Also: bags of unrelated frames (the KITTI object bags) label exactly as with tracking off.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

use crate::common::{self, kitti_velodyne, lidarlabel, read_table, scratch, shared};
use arrow_array::{Array, Float32Array, Float64Array, UInt32Array};
use lidarlabel_worker::eval::{bev_iou, kitti_ground_truth, Obb};

const ID: &str = "000019";
const SWEEPS: usize = 10;
const START_NS: i64 = 1_317_042_000_000_000_000;

/// The ego's pose at sweep `k` in the first sweep's LiDAR frame: 0.4 m forward and 0.3 m to
/// the right a sweep (5 m/s), turning right by 0.3° a sweep.
fn pose(k: usize) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.4 * k as f64, -0.3 * k as f64, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, -(0.3 * k as f64).to_radians()),
    )
}

fn kitti() -> PathBuf {
    shared().join("data/kitti/training")
}

/// The car of 000019 (its only object 9–10 m ahead) and the camera.
fn ground_truth() -> (Obb, lidarlabel_worker::eval::GtCamera) {
    let gt = kitti_ground_truth(&kitti(), &[ID.to_string()]).unwrap();
    let car = gt[0]
        .objects
        .iter()
        .find(|o| o.name == "Car" && o.lidar_box.center[0] < 15.0)
        .expect("the near car of 000019")
        .lidar_box;
    (car, gt[0].cameras[0].clone())
}

fn in_sweep(b: &Obb, k: usize) -> Obb {
    let p = pose(k).inverse();
    let c = p * Point3::from(b.center);
    Obb {
        center: [c.x, c.y, c.z],
        lwh: b.lwh,
        yaw: b.yaw + p.rotation.euler_angles().2,
    }
}

/// Whether `q` (a point of the car, first sweep's frame) is on a face the ego sees from `eye`:
/// the face nearest to it faces the eye (the roof always does: the sensor is above the car).
fn visible(b: &Obb, q: [f64; 3], eye: [f64; 2]) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let (dx, dy) = (q[0] - b.center[0], q[1] - b.center[1]);
    let (u, v) = (dx * c + dy * s, -dx * s + dy * c);
    let (du, dv, dz) = (
        b.lwh[0] / 2.0 - u.abs(),
        b.lwh[1] / 2.0 - v.abs(),
        b.lwh[2] / 2.0 - (q[2] - b.center[2]),
    );
    let normal = if dz <= du.min(dv) {
        return true;
    } else if du <= dv {
        [c * u.signum(), s * u.signum()]
    } else {
        [-s * v.signum(), c * v.signum()]
    };
    normal[0] * (eye[0] - q[0]) + normal[1] * (eye[1] - q[1]) > 0.0
}

/// The sequence as a raw-layout KITTI drive and its bag, plus the sidecar of 2D boxes.
fn sequence(dir: &Path) -> (PathBuf, PathBuf) {
    let (car, cam) = ground_truth();
    let scan = kitti_velodyne(ID);
    let src = dir.join("drive");
    std::fs::create_dir_all(src.join("velodyne_points/data")).unwrap();
    std::fs::create_dir_all(src.join("image_02/data")).unwrap();
    // A little larger than the label, for the returns on its surface.
    let near_car = Obb {
        lwh: [car.lwh[0] + 0.3, car.lwh[1] + 0.3, car.lwh[2] + 0.3],
        ..car
    };
    let mut entries = Vec::new();
    for k in 0..SWEEPS {
        let (to_sweep, eye) = (pose(k).inverse(), pose(k).translation.vector);
        let mut bytes = Vec::new();
        for (i, p) in scan.iter().enumerate() {
            if i % 2 != k % 2 {
                continue;
            }
            let q = [p[0] as f64, p[1] as f64, p[2] as f64];
            if near_car.contains(q) && !visible(&car, q, [eye.x, eye.y]) {
                continue;
            }
            let r = to_sweep * Point3::from(q);
            for v in [r.x as f32, r.y as f32, r.z as f32, p[3]] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let name = format!("{k:010}");
        std::fs::write(src.join(format!("velodyne_points/data/{name}.bin")), bytes).unwrap();
        std::os::unix::fs::symlink(
            kitti().join(format!("image_2/{ID}.png")),
            src.join(format!("image_02/data/{name}.png")),
        )
        .unwrap();
        // The label's corners in this sweep, through the camera.
        let b = in_sweep(&car, k);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for [x, y] in b.corners() {
            for z in [b.center[2] - b.lwh[2] / 2.0, b.center[2] + b.lwh[2] / 2.0] {
                let m = &cam.image_from_lidar;
                let r: Vec<f64> = (0..3)
                    .map(|i| m[i][0] * x + m[i][1] * y + m[i][2] * z + m[i][3])
                    .collect();
                let (u, v) = (r[0] / r[2], r[1] / r[2]);
                lo = [lo[0].min(u), lo[1].min(v)];
                hi = [hi[0].max(u), hi[1].max(v)];
            }
        }
        let bbox = [
            lo[0].max(0.0),
            lo[1].max(0.0),
            hi[0].min(cam.width - 1.0),
            hi[1].min(cam.height - 1.0),
        ];
        assert!(
            bbox[2] - bbox[0] > 50.0,
            "the car left the image at sweep {k}"
        );
        entries.push(serde_json::json!({
            "camera": "camera_color_left",
            "stamp_ns": START_NS + k as i64 * 100_000_000,
            "box": bbox,
            "class": "car",
            "score": 0.9,
        }));
    }
    let sidecar = dir.join("boxes.json");
    std::fs::write(
        &sidecar,
        serde_json::to_vec(&serde_json::json!({ "detections": entries })).unwrap(),
    )
    .unwrap();
    let bag = dir.join("bag");
    let o = Command::new(common::python())
        .arg(shared().join("tools/kitti_to_rosbag.py"))
        .arg(&src)
        .arg(&bag)
        .args(["--layout", "raw", "--cam-offset-ms", "0", "--start-ns"])
        .arg(START_NS.to_string())
        .arg("--calib")
        .arg(kitti().join(format!("calib/{ID}.txt")))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "kitti_to_rosbag.py: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    (bag, sidecar)
}

struct Box_ {
    frame: u32,
    track: u32,
    obb: Obb,
}

fn boxes(out: &Path) -> Vec<Box_> {
    let mut v = Vec::new();
    for b in read_table(&out.join("boxes.parquet")) {
        let f = |n: &str| {
            b.column_by_name(n)
                .unwrap()
                .as_any()
                .downcast_ref::<Float32Array>()
                .unwrap()
                .clone()
        };
        let u = |n: &str| {
            b.column_by_name(n)
                .unwrap()
                .as_any()
                .downcast_ref::<UInt32Array>()
                .unwrap()
                .clone()
        };
        let (x, y, z, l, w, h, yaw) = (
            f("x"),
            f("y"),
            f("z"),
            f("length"),
            f("width"),
            f("height"),
            f("yaw"),
        );
        for i in 0..b.num_rows() {
            v.push(Box_ {
                frame: u("frame").value(i),
                track: u("track").value(i),
                obb: Obb {
                    center: [x.value(i) as f64, y.value(i) as f64, z.value(i) as f64],
                    lwh: [l.value(i) as f64, w.value(i) as f64, h.value(i) as f64],
                    yaw: yaw.value(i) as f64,
                },
            });
        }
    }
    v
}

fn run(bag: &Path, sidecar: &Path, out: &Path, config: Option<&Path>) {
    let det = format!("file:{}", sidecar.display());
    let mut args = vec![
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--detections",
        &det,
    ];
    if let Some(c) = config {
        args.extend(["--config", c.to_str().unwrap()]);
    }
    let o = lidarlabel(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_car_passed_by_is_one_track_with_one_box_fitted_from_all_sweeps() {
    let dir = scratch("tracks");
    let (bag, sidecar) = sequence(dir.path());
    let (car, _) = ground_truth();
    let tracked = dir.path().join("tracked");
    run(&bag, &sidecar, &tracked, None);
    let off = dir.path().join("off.toml");
    std::fs::write(&off, "[tracking]\nenabled = false\n").unwrap();
    let alone = dir.path().join("alone");
    run(&bag, &sidecar, &alone, Some(&off));

    // The ego motion, registered sweep to sweep: each step against the known one, and the
    // poses chained from them (their error adds up over the steps).
    let mut poses = Vec::new();
    for b in read_table(&tracked.join("frames.parquet")) {
        let g = |n: &str| {
            b.column_by_name(n)
                .unwrap()
                .as_any()
                .downcast_ref::<Float64Array>()
                .unwrap()
                .clone()
        };
        let seg = b.column_by_name("segment").unwrap();
        let seg = seg.as_any().downcast_ref::<UInt32Array>().unwrap();
        for i in 0..b.num_rows() {
            assert_eq!(seg.value(i), 0, "sweep {i} registered onto the one before");
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                g("pose_qw").value(i),
                g("pose_qx").value(i),
                g("pose_qy").value(i),
                g("pose_qz").value(i),
            ));
            let t = Translation3::new(
                g("pose_x").value(i),
                g("pose_y").value(i),
                g("pose_z").value(i),
            );
            poses.push(Isometry3::from_parts(t, q));
        }
    }
    assert_eq!(poses.len(), SWEEPS);
    let (mut worst_step, mut worst_yaw, mut worst_pose) = (0f64, 0f64, 0f64);
    for k in 1..SWEEPS {
        let got = poses[k - 1].inverse() * poses[k];
        let want = pose(k - 1).inverse() * pose(k);
        let d = got.inverse() * want;
        worst_step = worst_step.max(d.translation.vector.norm());
        worst_yaw = worst_yaw.max(d.rotation.angle().to_degrees());
        worst_pose =
            worst_pose.max((poses[k].translation.vector - pose(k).translation.vector).norm());
    }
    eprintln!("ego: worst step error {worst_step:.3} m, {worst_yaw:.3}°; worst chained pose {worst_pose:.3} m");
    assert!(
        worst_step < 0.03,
        "a step of the ego motion is off by {worst_step:.3} m"
    );
    assert!(
        worst_yaw < 0.2,
        "a step of the ego motion is off by {worst_yaw:.3}°"
    );
    assert!(
        worst_pose < 0.15,
        "a chained pose is off by {worst_pose:.3} m"
    );

    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tracked.join("summary.json")).unwrap()).unwrap();
    eprintln!("tracking: {}", summary["tracking"]);
    let (tb, ab) = (boxes(&tracked), boxes(&alone));
    eprintln!(
        "yaw alone {:.3?}, tracked {:.3?}, label {:.3}",
        ab.iter().map(|b| b.obb.yaw).collect::<Vec<_>>(),
        tb.iter().map(|b| b.obb.yaw).collect::<Vec<_>>(),
        car.yaw
    );
    assert_eq!(tb.len(), SWEEPS, "one box a sweep");
    assert_eq!(ab.len(), SWEEPS, "one box a sweep");
    assert!(tb.iter().all(|b| b.track == tb[0].track), "one track");
    assert_eq!(
        ab.iter()
            .map(|b| b.track)
            .collect::<std::collections::HashSet<_>>()
            .len(),
        SWEEPS,
        "with tracking off, every box is its own track"
    );
    let iou = |bs: &[Box_]| -> Vec<f64> {
        bs.iter()
            .map(|b| bev_iou(&b.obb, &in_sweep(&car, b.frame as usize)))
            .collect()
    };
    let (ti, ai) = (iou(&tb), iou(&ab));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let lengths: Vec<f64> = ab.iter().map(|b| b.obb.lwh[0]).collect();
    eprintln!(
        "BEV IoU per sweep alone {ai:.3?} (mean {:.3}), tracked {ti:.3?} (mean {:.3}); lengths alone {lengths:.2?}, tracked {:.2}, label {:.2}",
        mean(&ai),
        mean(&ti),
        tb[0].obb.lwh[0],
        car.lwh[0]
    );
    assert!(
        tb.iter().all(|b| b.obb.lwh == tb[0].obb.lwh),
        "one size for the track"
    );
    assert!(
        (tb[0].obb.lwh[0] - car.lwh[0]).abs() < 0.2,
        "length {} against the label's {}",
        tb[0].obb.lwh[0],
        car.lwh[0]
    );
    // The sweeps' own boxes vary with what each sweep saw; the track's do not: one heading over
    // the ground (each sweep's turned by the known ego motion), within the ego's own error.
    let over_ground = |bs: &[Box_]| -> f64 {
        let y: Vec<f64> = bs
            .iter()
            .map(|b| (b.obb.yaw + pose(b.frame as usize).rotation.euler_angles().2).to_degrees())
            .collect();
        y.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - y.iter().copied().fold(f64::INFINITY, f64::min)
    };
    eprintln!(
        "heading over the ground: spread alone {:.2}°, tracked {:.2}°",
        over_ground(&ab),
        over_ground(&tb)
    );
    assert!(
        over_ground(&tb) < 0.5 && over_ground(&tb) < over_ground(&ab),
        "the track's headings over the ground spread by {:.2}° (the sweeps' own {:.2}°)",
        over_ground(&tb),
        over_ground(&ab)
    );
    let worst = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        worst(&ti) >= worst(&ai),
        "the track's worst box ({:.3}) is worse than the sweeps' own worst ({:.3})",
        worst(&ti),
        worst(&ai)
    );
    // Not "better on average": every sweep's box here already has the prior's length, 0.17 m
    // over the label's (the car's rear is hidden from every pose), and the points put its
    // heading 3° from the label's in each sweep and in the aggregate alike, so a sweep's own
    // heading is as often nearer the label as not (README "Tracks" gives the figures).
    assert!(
        mean(&ti) > mean(&ai) - 0.02,
        "the track's boxes (mean BEV IoU {:.3}) are worse than the sweeps' own ({:.3})",
        mean(&ti),
        mean(&ai)
    );
}

#[test]
fn unrelated_frames_are_scene_cuts_and_label_as_without_tracking() {
    // The shared KITTI object bag: frames of different drives played at 10 Hz.
    let dir = scratch("tracks-cut");
    let bag = common::bag("kitti_dev");
    let model = shared().join("models/yolox_nano.onnx");
    let (on, off) = (dir.path().join("on"), dir.path().join("off"));
    let cfg = dir.path().join("off.toml");
    std::fs::write(&cfg, "[tracking]\nenabled = false\n").unwrap();
    for (out, extra) in [(&on, None), (&off, Some(&cfg))] {
        let mut args = vec![
            "run",
            bag.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--model",
            model.to_str().unwrap(),
        ];
        if let Some(c) = extra {
            args.extend(["--config", c.to_str().unwrap()]);
        }
        let o = lidarlabel(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let frames = read_table(&on.join("frames.parquet"));
    let seg = frames[0].column_by_name("segment").unwrap();
    let seg = seg.as_any().downcast_ref::<UInt32Array>().unwrap();
    let n = frames[0].num_rows();
    assert!(n >= 3);
    assert_eq!(
        (0..n).map(|i| seg.value(i)).collect::<Vec<_>>(),
        (0..n as u32).collect::<Vec<_>>(),
        "every frame is a scene cut"
    );
    let (a, b) = (common::read_boxes(&on), common::read_boxes(&off));
    assert!(!a.is_empty());
    assert_eq!(a, b, "tracking changed the labels of unrelated frames");
    let (pa, pb) = (common::read_points(&on), common::read_points(&off));
    assert_eq!(pa, pb);
    let tracks: Vec<u32> = boxes(&on).iter().map(|b| b.track).collect();
    let mut unique = tracks.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), tracks.len(), "one track per object and frame");
}

/// Review of a track, on the service: kitti_raw_seq20's objects are tracked over its sweeps.
/// A change with `whole_track` gives every box of the track the new class and size while each
/// keeps its own position; without it only the one box changes.
#[test]
fn a_review_of_a_whole_track_changes_class_and_size_in_every_frame() {
    use serde_json::json;
    use std::time::Duration;
    let dir = scratch("review-track");
    let s = common::service::serve(&dir.path().join("data"), &["--workers", "1"]);
    let r = s.upload_file(
        &common::bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let job = s.create_job(r.json()["id"].as_str().unwrap(), json!({}));
    assert_eq!(
        s.wait_final(&job, Duration::from_secs(300))["state"],
        "succeeded"
    );
    let all = s
        .get(&format!("/api/v1/jobs/{job}/boxes?limit=1000"))
        .json();
    let boxes = all["boxes"].as_array().unwrap();
    let mut by_track: std::collections::BTreeMap<i64, Vec<&serde_json::Value>> = Default::default();
    for b in boxes {
        by_track
            .entry(b["track"].as_i64().unwrap())
            .or_default()
            .push(b);
    }
    let (track, members) = by_track
        .iter()
        .max_by_key(|(t, m)| (m.len(), -**t))
        .map(|(t, m)| (*t, m.clone()))
        .unwrap();
    assert!(members.len() >= 3, "no track over three sweeps");
    let lone = boxes
        .iter()
        .find(|b| b["track"] != track)
        .expect("a box of another track");
    let one = members[0];
    let f = |b: &serde_json::Value, k: &str| b[k].as_f64().unwrap() as f32;
    let length = f(one, "length") + 0.5;
    let r = s.post_json(
        &format!("/api/v1/jobs/{job}/review"),
        &json!({"revision": 0, "edits": [
            {"frame": one["frame"], "instance": one["instance"], "action": "change",
             "label": "truck", "length": length, "x": f(one, "x") + 0.3, "whole_track": true},
            {"frame": lone["frame"], "instance": lone["instance"], "action": "change", "height": 1.9},
        ]}),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["changed"], members.len() + 1);
    let out = dir.path().join("corrected");
    std::fs::create_dir_all(&out).unwrap();
    let got = s.get(&format!("/api/v1/jobs/{job}/boxes.parquet?corrected=true"));
    assert_eq!(got.status, 200);
    std::fs::write(out.join("boxes.parquet"), &got.body).unwrap();
    let corrected = common::read_boxes(&out);
    let find = |b: &serde_json::Value| {
        corrected
            .iter()
            .find(|c| {
                c.frame as i64 == b["frame"].as_i64().unwrap()
                    && c.instance as i64 == b["instance"].as_i64().unwrap()
            })
            .unwrap()
    };
    for m in &members {
        let c = find(m);
        assert_eq!(c.label, "truck", "frame {}", m["frame"]);
        assert!((c.lwh[0] - length).abs() < 1e-4, "frame {}", m["frame"]);
        let dx = if m["frame"] == one["frame"] { 0.3 } else { 0.0 };
        assert!(
            (c.xyz[0] - (f(m, "x") + dx)).abs() < 1e-4,
            "frame {}",
            m["frame"]
        );
        assert!((c.xyz[1] - f(m, "y")).abs() < 1e-4);
    }
    let c = find(lone);
    assert!((c.lwh[2] - 1.9).abs() < 1e-4 && c.label == lone["label"].as_str().unwrap());
    // The others of that box's track are as the machine left them.
    for b in boxes
        .iter()
        .filter(|b| b["track"] == lone["track"] && b["frame"] != lone["frame"])
    {
        assert!((find(b).lwh[2] - f(b, "height")).abs() < 1e-4);
    }
}

/// The source, camera and first 2D corner of every box, in the table's order.
fn provenance(out: &Path) -> Vec<(String, Option<String>, Option<f32>)> {
    use arrow_array::StringArray;
    let mut v = Vec::new();
    for b in read_table(&out.join("boxes.parquet")) {
        let (src, cam) = (
            common::col::<StringArray>(&b, "source"),
            common::col::<StringArray>(&b, "camera"),
        );
        let x1 = common::col::<Float32Array>(&b, "x1");
        for i in 0..b.num_rows() {
            v.push((
                src.value(i).to_string(),
                cam.is_valid(i).then(|| cam.value(i).to_string()),
                x1.is_valid(i).then(|| x1.value(i)),
            ));
        }
    }
    v
}

#[test]
fn a_gap_in_the_detections_is_filled_by_the_track() {
    use lidarlabel_worker::{run, DetectionsConfig, Quiet, RunOptions};
    let dir = scratch("tracks-gap");
    let (bag, sidecar) = sequence(dir.path());
    let (car, _) = ground_truth();
    // The detector misses the car in sweeps 4 and 5 (max_gap is 2).
    let gap = [4usize, 5];
    let mut side: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&sidecar).unwrap()).unwrap();
    side["detections"].as_array_mut().unwrap().retain(|e| {
        !gap.iter()
            .any(|&k| e["stamp_ns"] == START_NS + k as i64 * 100_000_000)
    });
    let missing = dir.path().join("boxes-gap.json");
    std::fs::write(&missing, serde_json::to_vec(&side).unwrap()).unwrap();
    let cfg = |fill: bool| {
        let mut c = common::config();
        c.detections = Some(DetectionsConfig {
            file: Some(missing.clone()),
            ..Default::default()
        });
        c.tracking.fill_gaps = fill;
        c
    };
    let whole = |fill: bool, name: &str| {
        let out = dir.path().join(name);
        run(&bag, &out, &cfg(fill), &RunOptions::default(), &Quiet).expect("run");
        out
    };
    let (filled, plain) = (whole(true, "filled"), whole(false, "plain"));

    // Without filling, the sweeps of the gap have no box and the car's points no label.
    let pb = boxes(&plain);
    assert_eq!(pb.len(), SWEEPS - gap.len());
    assert!(pb.iter().all(|b| !gap.contains(&(b.frame as usize))));
    let plain_points = common::read_points(&plain);
    for &k in &gap {
        assert!(plain_points
            .iter()
            .filter(|p| p.frame == k as u32)
            .all(|p| p.instance == 0));
    }

    // Filled: one box a sweep, one track, the gap's boxes from the track (no camera, no 2D
    // box), as near the label as the detected sweeps' and of the track's one size.
    let fb = boxes(&filled);
    let prov = provenance(&filled);
    assert_eq!(fb.len(), SWEEPS, "one box a sweep");
    assert!(fb.iter().all(|b| b.track == fb[0].track), "one track");
    for (b, (source, camera, x1)) in fb.iter().zip(&prov) {
        if gap.contains(&(b.frame as usize)) {
            assert_eq!((source.as_str(), camera, x1), ("track", &None, &None));
        } else {
            assert_eq!(source, "detector");
            assert!(camera.is_some() && x1.is_some());
        }
    }
    assert!(
        fb.iter().all(|b| b.obb.lwh == fb[0].obb.lwh),
        "one size for the track"
    );
    let iou = |b: &Box_| bev_iou(&b.obb, &in_sweep(&car, b.frame as usize));
    let detected: Vec<f64> = fb
        .iter()
        .filter(|b| !gap.contains(&(b.frame as usize)))
        .map(iou)
        .collect();
    let worst_detected = detected.iter().copied().fold(f64::INFINITY, f64::min);
    for b in fb.iter().filter(|b| gap.contains(&(b.frame as usize))) {
        eprintln!(
            "sweep {}: filled box BEV IoU {:.3} (detected sweeps' worst {worst_detected:.3})",
            b.frame,
            iou(b)
        );
        assert!(
            iou(b) >= worst_detected - 0.05 && iou(b) > 0.6,
            "the filled box of sweep {} has BEV IoU {:.3}",
            b.frame,
            iou(b)
        );
    }
    // The gap's points inside the filled box are the car's, of its track.
    let points = common::read_points(&filled);
    let tracks_of_points = column_u32(&filled.join("points.parquet"), "track");
    let rows = common::read_boxes(&filled);
    for &k in &gap {
        let r = rows.iter().find(|r| r.frame == k as u32).unwrap();
        let mine: Vec<usize> = (0..points.len())
            .filter(|&i| points[i].frame == k as u32 && points[i].instance == r.instance)
            .collect();
        assert_eq!(mine.len() as u32, r.num_points);
        assert!(r.num_points > 100, "sweep {k}: {} points", r.num_points);
        assert!(mine
            .iter()
            .all(|&i| points[i].label.as_deref() == Some("car")
                && tracks_of_points[i] == fb[0].track));
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(filled.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["tracking"]["filled"], 2);
    assert_eq!(summary["objects"], SWEEPS);
}

fn column_u32(path: &Path, name: &str) -> Vec<u32> {
    read_table(path)
        .iter()
        .flat_map(|b| common::col::<UInt32Array>(b, name).values().to_vec())
        .collect()
}
