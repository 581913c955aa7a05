//! Exports read back by independent readers: OpenPCDet's KITTI convention written out here,
//! numpy, pyarrow and rosbags (Python).

use crate::common;

use std::path::Path;
use std::process::Command;

use arrow_array::Array;
use common::{bag, lidarlabel, read_boxes, read_points, scratch, BoxRowT};
use serde_json::Value;

fn labelled(dir: &Path) {
    let model = common::shared().join("models/yolox_nano.onnx");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Runs `lidarlabel export` with more arguments; its output, whatever it did.
fn export_with(input: &Path, format: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "export",
        "--input",
        input.to_str().unwrap(),
        "--format",
        format,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    lidarlabel(&args)
}

/// Runs the export; what it printed.
fn export(input: &Path, format: &str, out: &Path) -> String {
    let o = export_with(input, format, out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn python(kind: &str, dir: &Path) -> Value {
    let o = Command::new(common::python())
        .arg(common::root().join("tests/python/check_export.py"))
        .arg(kind)
        .arg(dir)
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "python check {kind}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn calib(path: &Path) -> ([[f64; 3]; 3], [[f64; 4]; 3]) {
    let text = std::fs::read_to_string(path).unwrap();
    let get = |k: &str| -> Vec<f64> {
        text.lines()
            .find(|l| l.starts_with(&format!("{k}:")))
            .unwrap()
            .split_whitespace()
            .skip(1)
            .map(|v| v.parse().unwrap())
            .collect()
    };
    let r = get("R0_rect");
    let t = get("Tr_velo_to_cam");
    (
        [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
        [
            [t[0], t[1], t[2], t[3]],
            [t[4], t[5], t[6], t[7]],
            [t[8], t[9], t[10], t[11]],
        ],
    )
}

/// OpenPCDet's `boxes3d_kitti_camera_to_lidar`: the rect location back to LiDAR through
/// (R0_rect · Tr_velo_to_cam)⁻¹, z += h/2, heading = -(π/2 + ry). Solved here by hand.
fn kitti_to_lidar(
    loc: [f64; 3],
    hwl: [f64; 3],
    ry: f64,
    r0: [[f64; 3]; 3],
    tr: [[f64; 4]; 3],
) -> ([f64; 3], [f64; 3], f64) {
    // M = R0 · R_tr, c = R0 · t_tr; lidar = Mᵀ (rect − c) for a rotation M.
    let mut m = [[0.0; 3]; 3];
    let mut c = [0.0; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| r0[i][k] * tr[k][j]).sum();
        }
        c[i] = (0..3).map(|k| r0[i][k] * tr[k][3]).sum();
    }
    let d = [loc[0] - c[0], loc[1] - c[1], loc[2] - c[2]];
    let mut p = [0.0; 3];
    for (j, pj) in p.iter_mut().enumerate() {
        *pj = (0..3).map(|i| m[i][j] * d[i]).sum();
    }
    let [h, w, l] = hwl;
    p[2] += h / 2.0;
    (p, [l, w, h], -(std::f64::consts::FRAC_PI_2 + ry))
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

#[test]
fn kitti_export_reads_back_through_openpcdet_s_convention() {
    let dir = scratch("export-kitti");
    let ds = dir.path().join("ds");
    labelled(&ds);
    let out = dir.path().join("kitti");
    export(&ds, "kitti", &out);
    let boxes = read_boxes(&ds);
    let points = read_points(&ds);
    let kitti_class = |l: &str| match l {
        "car" => "Car",
        "truck" | "bus" => "Truck",
        _ => panic!("unexpected class {l} in the demo"),
    };
    let mut matched = 0;
    for f in 0..3u32 {
        let id = format!("{f:06}");
        let (r0, tr) = calib(&out.join(format!("training/calib/{id}.txt")));
        let text = std::fs::read_to_string(out.join(format!("training/label_2/{id}.txt"))).unwrap();
        let ours: Vec<&BoxRowT> = boxes.iter().filter(|b| b.frame == f).collect();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), ours.len(), "frame {f}");
        for (line, b) in lines.iter().zip(&ours) {
            let v: Vec<&str> = line.split_whitespace().collect();
            assert_eq!(v.len(), 16, "{line}");
            assert_eq!(v[0], kitti_class(&b.label));
            let n = |i: usize| v[i].parse::<f64>().unwrap();
            let (xyz, lwh, heading) =
                kitti_to_lidar([n(11), n(12), n(13)], [n(8), n(9), n(10)], n(14), r0, tr);
            for k in 0..3 {
                assert!((xyz[k] - b.xyz[k] as f64).abs() < 1e-3, "{line} vs {b:?}");
                assert!((lwh[k] - b.lwh[k] as f64).abs() < 1e-3, "{line} vs {b:?}");
            }
            assert!(angle_diff(heading, b.yaw as f64) < 1e-3, "{line} vs {b:?}");
            // The 2D box is the source box (the reference camera is the only camera).
            for k in 0..4 {
                assert!(
                    (n(4 + k) - b.bbox[k] as f64).abs() <= 0.006,
                    "{line} vs {b:?}"
                );
            }
            matched += 1;
        }
        // The image is the bag's, the calib projects like the KITTI file does.
        let png =
            lidarlabel_worker::load_image(&out.join(format!("training/image_2/{id}.png"))).unwrap();
        let orig = lidarlabel_worker::load_image(
            &common::shared().join(format!("data/kitti/training/image_2/{:06}.png", f + 1)),
        )
        .unwrap();
        assert_eq!(png, orig);
    }
    assert!(matched > 0);
    let py = python("kitti", &out);
    let counts: Vec<u64> = (0..3)
        .map(|f| points.iter().filter(|p| p.frame == f).count() as u64)
        .collect();
    assert_eq!(py["frames"], 3);
    assert_eq!(py["points"], serde_json::json!(counts));
    let train = std::fs::read_to_string(out.join("ImageSets/train.txt")).unwrap();
    let val = std::fs::read_to_string(out.join("ImageSets/val.txt")).unwrap();
    let mut ids: Vec<&str> = train.lines().chain(val.lines()).collect();
    ids.sort();
    assert_eq!(ids, ["000000", "000001", "000002"]);
}

#[test]
fn openpcdet_parquet_and_mcap_exports_read_with_numpy_pyarrow_and_rosbags() {
    let dir = scratch("export-misc");
    let ds = dir.path().join("ds");
    labelled(&ds);
    let points = read_points(&ds);
    let boxes = read_boxes(&ds);

    let opc = dir.path().join("opc");
    export(&ds, "openpcdet", &opc);
    let py = python("openpcdet", &opc);
    let counts: Vec<u64> = (0..3)
        .map(|f| points.iter().filter(|p| p.frame == f).count() as u64)
        .collect();
    assert_eq!(py["points"], serde_json::json!(counts));
    let lab = std::fs::read_to_string(opc.join("labels/000002.txt")).unwrap();
    let f2: Vec<&BoxRowT> = boxes.iter().filter(|b| b.frame == 2).collect();
    assert_eq!(lab.lines().count(), f2.len());
    let first: Vec<f32> = lab
        .lines()
        .next()
        .unwrap()
        .split_whitespace()
        .take(7)
        .map(|v| v.parse().unwrap())
        .collect();
    assert!((first[0] - f2[0].xyz[0]).abs() < 1e-5 && (first[6] - f2[0].yaw).abs() < 1e-5);
    assert!(std::fs::read_to_string(opc.join("custom_dataset.yaml"))
        .unwrap()
        .contains("CLASS_NAMES"));

    let pq = dir.path().join("pq");
    let said = export(&ds, "parquet", &pq);
    // It counts the objects it copied.
    assert!(said.contains(&format!("{} objects", boxes.len())), "{said}");
    let py = python("parquet", &pq);
    assert_eq!(
        py["points"]["rows"].as_u64().unwrap() as usize,
        points.len()
    );
    assert_eq!(py["boxes"]["rows"].as_u64().unwrap() as usize, boxes.len());
    let schema: Vec<(String, String, bool)> = py["points"]["schema"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c[0].as_str().unwrap().into(),
                c[1].as_str().unwrap().into(),
                c[2].as_bool().unwrap(),
            )
        })
        .collect();
    let want = [
        ("frame", "uint32", false),
        ("point", "uint32", false),
        ("x", "float", false),
        ("y", "float", false),
        ("z", "float", false),
        ("intensity", "float", false),
        ("label", "string", true),
        ("instance", "uint32", false),
        ("score", "float", true),
    ];
    for (w, g) in want.iter().zip(&schema) {
        assert_eq!(
            (w.0, w.1, w.2),
            (g.0.as_str(), g.1.as_str(), g.2),
            "{schema:?}"
        );
    }
    assert_eq!(schema.last().unwrap().0, "job", "partitioned by job");
    assert_eq!(
        py["manifest"]["classes"],
        serde_json::json!(["bus", "car", "truck"])
    );

    let mc = dir.path().join("mcap");
    export(&ds, "mcap", &mc);
    let py = python("mcap", &mc);
    let file = py.as_object().unwrap().values().next().unwrap();
    let classes = ["bus", "car", "truck"];
    let frames = file["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    for (f, fr) in frames.iter().enumerate() {
        let ours: Vec<&common::PointRow> = points.iter().filter(|p| p.frame == f as u32).collect();
        let label: Vec<u64> = fr["label"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        let inst: Vec<u64> = fr["instance"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(label.len(), ours.len());
        for ((p, l), i) in ours.iter().zip(&label).zip(&inst) {
            let want = p.label.as_deref().map_or(0, |n| {
                1 + classes.iter().position(|c| *c == n).unwrap() as u64
            });
            assert_eq!(*l, want);
            assert_eq!(*i, p.instance as u64);
        }
        assert!(fr["fields"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n == "intensity"));
    }
    let cubes: Vec<u64> = file["cubes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(
        cubes,
        (0..3)
            .map(|f| boxes.iter().filter(|b| b.frame == f).count() as u64)
            .collect::<Vec<_>>()
    );
    // Each frame's 2D boxes, as vision_msgs/Detection2DArray on the camera's topic.
    let dets = file["detections"].as_array().unwrap();
    assert_eq!(dets.len(), 3);
    for (f, d) in dets.iter().enumerate() {
        let ours: Vec<&BoxRowT> = boxes.iter().filter(|b| b.frame == f as u32).collect();
        let d = d.as_array().unwrap();
        assert_eq!(d.len(), ours.len());
        for (x, b) in d.iter().zip(ours) {
            assert_eq!(x[0], b.label.as_str());
            assert!((x[1].as_f64().unwrap() - (b.bbox[0] + b.bbox[2]) as f64 / 2.0).abs() < 1e-3);
            assert!((x[3].as_f64().unwrap() - (b.bbox[2] - b.bbox[0]) as f64).abs() < 1e-3);
        }
    }
    let topics = file["topics"].as_array().unwrap();
    for t in [
        "/kitti/velo/pointcloud",
        "/lidarlabel/boxes",
        "/tf_static",
        "/kitti/camera_color_left/image_raw",
    ] {
        assert!(topics.iter().any(|x| x == t), "{t} in {topics:?}");
    }
}

#[test]
fn kitti_tracking_export_names_every_box_by_frame_and_track() {
    let dir = scratch("export-tracking");
    let ds = dir.path().join("ds");
    let o = lidarlabel(&[
        "run",
        bag("kitti_raw_seq20").to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = dir.path().join("tracking");
    export(&ds, "kitti_tracking", &out);
    // (frame, track) -> the box, from boxes.parquet.
    let mut by_track = std::collections::HashMap::new();
    for b in common::read_table(&ds.join("boxes.parquet")) {
        let u = |n: &str| {
            b.column_by_name(n)
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::UInt32Array>()
                .unwrap()
                .clone()
        };
        let f = |n: &str| {
            b.column_by_name(n)
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::Float32Array>()
                .unwrap()
                .clone()
        };
        let (frame, track, x, y, z) = (u("frame"), u("track"), f("x"), f("y"), f("z"));
        for i in 0..b.num_rows() {
            let old = by_track.insert(
                (frame.value(i), track.value(i)),
                [x.value(i), y.value(i), z.value(i)],
            );
            assert!(old.is_none(), "two boxes of one track in one frame");
        }
    }
    let (r0, tr) = calib(&out.join("training/calib/0000.txt"));
    let text = std::fs::read_to_string(out.join("training/label_02/0000.txt")).unwrap();
    let mut tracks = std::collections::HashSet::new();
    let mut lines = 0;
    for line in text.lines() {
        let v: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(v.len(), 18, "{line}");
        let n = |i: usize| v[i].parse::<f64>().unwrap();
        let (frame, track) = (v[0].parse::<u32>().unwrap(), v[1].parse::<u32>().unwrap());
        let want = by_track
            .get(&(frame, track))
            .unwrap_or_else(|| panic!("{line}: no box of track {track} in frame {frame}"));
        let (xyz, _, _) =
            kitti_to_lidar([n(13), n(14), n(15)], [n(10), n(11), n(12)], n(16), r0, tr);
        for k in 0..3 {
            assert!((xyz[k] - want[k] as f64).abs() < 1e-3, "{line} vs {want:?}");
        }
        tracks.insert(track);
        lines += 1;
    }
    // Cars, trucks and a bus, all mapped to KITTI classes; a drive's tracks span frames.
    assert!(
        lines as f64 >= 0.9 * by_track.len() as f64,
        "{lines} of {}",
        by_track.len()
    );
    assert!(tracks.len() < lines, "no track is seen in two frames");
    for sub in ["velodyne/0000", "image_02/0000"] {
        let n = std::fs::read_dir(out.join("training").join(sub))
            .unwrap()
            .count();
        assert_eq!(n, 20, "{sub}");
    }
    let sets = std::fs::read_to_string(out.join("ImageSets/train.txt")).unwrap()
        + &std::fs::read_to_string(out.join("ImageSets/val.txt")).unwrap();
    assert_eq!(sets, "0000\n");
}

#[test]
fn export_refuses_unknown_formats_and_missing_inputs() {
    let dir = scratch("export-bad");
    let o = lidarlabel(&[
        "export",
        "--input",
        dir.path().to_str().unwrap(),
        "--format",
        "kitti",
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a lidarlabel dataset"));
    let o = lidarlabel(&[
        "export",
        "--input",
        dir.path().to_str().unwrap(),
        "--format",
        "coco",
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown export format 'coco'"));
    assert!(!dir.path().join("o").exists());
}

#[test]
fn min_quality_leaves_out_low_quality_boxes_and_unlabels_their_points() {
    let dir = scratch("export-quality");
    let ds = dir.path().join("ds");
    labelled(&ds);
    let points = read_points(&ds);
    let boxes = read_boxes(&ds);
    let quality: Vec<f32> = common::read_table(&ds.join("boxes.parquet"))
        .iter()
        .flat_map(|b| {
            let a = b
                .column_by_name("quality")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::Float32Array>()
                .unwrap();
            (0..a.len()).map(|i| a.value(i)).collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(quality.len(), boxes.len());
    let boxes: Vec<(&BoxRowT, f32)> = boxes.iter().zip(quality).collect();
    // A threshold between two of the run's own qualities, so that some boxes go and some stay.
    let mut q: Vec<f32> = boxes.iter().map(|b| b.1).collect();
    q.sort_by(f32::total_cmp);
    q.dedup();
    assert!(q.len() >= 2, "qualities {q:?}");
    let cut = (q[q.len() / 2 - 1] + q[q.len() / 2]) / 2.0;
    let kept: Vec<&BoxRowT> = boxes.iter().filter(|b| b.1 >= cut).map(|b| b.0).collect();
    assert!(!kept.is_empty() && kept.len() < boxes.len());
    let cut_s = cut.to_string();

    let pq = dir.path().join("pq");
    let o = export_with(&ds, "parquet", &pq, &["--min-quality", &cut_s]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let py = python("parquet", &pq);
    assert_eq!(py["boxes"]["rows"].as_u64().unwrap() as usize, kept.len());
    assert_eq!(
        py["points"]["rows"].as_u64().unwrap() as usize,
        points.len()
    );
    assert!((py["manifest"]["min_quality"].as_f64().unwrap() - cut as f64).abs() < 1e-6);
    // The rewritten tables keep the dataset's key-value metadata (the LiDAR frame, the source).
    let kv = |p: &Path| -> Vec<(String, Option<String>)> {
        let f = std::fs::File::open(p).unwrap();
        let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
        let mut kv: Vec<_> = b
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .unwrap()
            .iter()
            .filter(|k| k.key != "ARROW:schema")
            .map(|k| (k.key.clone(), k.value.clone()))
            .collect();
        kv.sort();
        kv
    };
    for t in ["points", "boxes"] {
        let part = std::fs::read_dir(pq.join(t))
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        let want = kv(&ds.join(format!("{t}.parquet")));
        assert!(want.iter().any(|(k, _)| k == "lidar_frame_id"), "{want:?}");
        assert_eq!(kv(&part.join("part-0.parquet")), want, "{t}");
    }
    // The points of the boxes left out are nobody's; every other point is as labelled.
    let part = std::fs::read_dir(pq.join("points"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let label: Vec<Option<String>> = common::read_table(&part.join("part-0.parquet"))
        .iter()
        .flat_map(|b| {
            let a = b
                .column_by_name("label")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::StringArray>()
                .unwrap()
                .clone();
            (0..a.len())
                .map(|i| a.is_valid(i).then(|| a.value(i).to_string()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(label.len(), points.len());
    let mut unlabelled = 0;
    for (p, l) in points.iter().zip(&label) {
        let stays = p.instance > 0
            && kept
                .iter()
                .any(|b| b.frame == p.frame && b.instance == p.instance);
        if stays {
            assert_eq!(l, &p.label);
        } else {
            assert_eq!(l, &None);
            unlabelled += p.label.is_some() as usize;
        }
    }
    let dropped: u32 = boxes
        .iter()
        .filter(|b| b.1 < cut)
        .map(|b| b.0.num_points)
        .sum();
    assert_eq!(unlabelled, dropped as usize);

    // The label files have the kept boxes only.
    let opc = dir.path().join("opc");
    let o = export_with(&ds, "openpcdet", &opc, &["--min-quality", &cut_s]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in 0..3u32 {
        let lab = std::fs::read_to_string(opc.join(format!("labels/{f:06}.txt"))).unwrap();
        assert_eq!(
            lab.lines().count(),
            kept.iter().filter(|b| b.frame == f).count()
        );
    }

    let o = export_with(
        &ds,
        "kitti",
        &dir.path().join("bad"),
        &["--min-quality", "2"],
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--min-quality must be in [0, 1]"));
    assert!(!dir.path().join("bad").exists());
}

/// A label line's 2D box and location (camera frame).
fn kitti_line(l: &str) -> ([f64; 4], [f64; 3]) {
    let v: Vec<f64> = l
        .split_whitespace()
        .skip(4)
        .take(10)
        .map(|x| x.parse().unwrap())
        .collect();
    ([v[0], v[1], v[2], v[3]], [v[7], v[8], v[9]])
}

#[test]
fn multi_camera_kitti_export_writes_what_each_camera_sees_and_mcap_carries_camera_info() {
    let dir = scratch("export-6cam");
    let ds = dir.path().join("ds");
    let o = lidarlabel(&[
        "run",
        bag("nuscenes_6cam").to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let boxes = read_boxes(&ds);
    let cameras = [
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT",
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_FRONT_RIGHT",
    ];

    // One KITTI tree per camera: each holds every box of its camera, and only boxes in front
    // of it and on its image (no `0 0 0 0` 2D box, no negative depth).
    let all = dir.path().join("all");
    let said = export_with(&ds, "kitti", &all, &["--reference-camera", "all"]);
    assert!(
        said.status.success(),
        "{}",
        String::from_utf8_lossy(&said.stderr)
    );
    let mut written = 0;
    for cam in cameras {
        let text = std::fs::read_to_string(all.join(cam).join("training/label_2/000000.txt"))
            .unwrap_or_else(|e| panic!("{cam}: {e}"));
        let own = boxes.iter().filter(|b| b.camera == cam).count();
        assert!(text.lines().count() >= own, "{cam}: {text}");
        for l in text.lines() {
            let (bb, loc) = kitti_line(l);
            assert!(bb[2] > bb[0] && bb[3] > bb[1], "{cam}: {l}");
            assert!(loc[2] > 0.0, "{cam}: behind the camera: {l}");
        }
        written += text.lines().count();
    }
    assert!(written >= boxes.len());
    assert!(
        String::from_utf8_lossy(&said.stdout).contains(&format!("{written} objects")),
        "{}",
        String::from_utf8_lossy(&said.stdout)
    );

    // By default the camera looking forward (base_link's +x), whatever it is called: its
    // tree, exactly.
    let def = dir.path().join("default");
    export(&ds, "kitti", &def);
    for f in ["training/calib/000000.txt", "training/label_2/000000.txt"] {
        assert_eq!(
            std::fs::read_to_string(def.join(f)).unwrap(),
            std::fs::read_to_string(all.join("CAM_FRONT").join(f)).unwrap(),
            "{f}"
        );
    }
    let o = export_with(
        &ds,
        "kitti",
        &dir.path().join("bad"),
        &["--reference-camera", "CAM_NOPE"],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no camera named 'CAM_NOPE'") && err.contains("CAM_FRONT_LEFT"),
        "{err}"
    );
    assert!(!dir.path().join("bad").exists());

    // The MCAP carries each camera's CameraInfo as recorded.
    let mc = dir.path().join("mcap");
    export(&ds, "mcap", &mc);
    let py = python("mcap", &mc);
    let file = py.as_object().unwrap().values().next().unwrap();
    for cam in cameras {
        let info = &file["camera_info"][format!("/{cam}/camera_info")];
        assert_eq!(info.as_array().map(|a| a.len()), Some(1), "{cam}: {info}");
        assert_eq!(info[0]["frame_id"], cam);
        assert_eq!(
            (info[0]["width"].as_u64(), info[0]["height"].as_u64()),
            (Some(1600), Some(900))
        );
    }
}

#[test]
fn mcap_export_of_a_bag_calibrated_from_a_file_carries_that_camera_info() {
    let dir = scratch("export-calib-file");
    let ds = dir.path().join("ds");
    let calib = common::shared().join("data/kitti/training/calib/000001.txt");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev_nocalib").to_str().unwrap(),
        "--calibration",
        calib.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mc = dir.path().join("mcap");
    export(&ds, "mcap", &mc);
    let py = python("mcap", &mc);
    let file = py.as_object().unwrap().values().next().unwrap();
    let info = file["camera_info"]["/kitti/camera_color_left/camera_info"]
        .as_array()
        .unwrap_or_else(|| panic!("{}", file["camera_info"]));
    assert_eq!(info.len(), 3, "one per frame");
    // KITTI's P2 of 000001: fx = fy = 721.5377, cx = 609.5593, cy = 172.854.
    let k: Vec<f64> = info[0]["k"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    for (got, want) in k.iter().zip([
        721.5377, 0.0, 609.5593, 0.0, 721.5377, 172.854, 0.0, 0.0, 1.0,
    ]) {
        assert!((got - want).abs() < 1e-6, "{k:?}");
    }
    assert_eq!(
        (info[0]["width"].as_u64(), info[0]["height"].as_u64()),
        (Some(1242), Some(375))
    );
}
