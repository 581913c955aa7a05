//! `lidarlabel run` on the real demo bag, checked against the KITTI files and ground truth.

use crate::common;

use common::{
    bag, kitti_point_counts, kitti_velodyne, lidarlabel, read_boxes, read_frames, read_points,
    scratch, PointRow,
};

const IDS: [&str; 3] = ["000001", "000002", "000003"];

fn run_cli(out: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let model = common::shared().join("models/yolox_nano.onnx");
    let bag = bag("kitti_dev");
    let mut args = vec!["run", bag.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend(["--model", model.to_str().unwrap()]);
    args.extend(extra);
    let o = lidarlabel(&args);
    assert!(
        o.status.success(),
        "lidarlabel failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("frames     3"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    // Per stage the median over the frames, which no frame's time can make exceed the sum
    // over the frames in `stage_seconds`; the detector's run is never free.
    let medians = summary["stage_ms_median"]
        .as_object()
        .expect("stage_ms_median");
    let names: Vec<&str> = medians.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        ["boxes", "decode", "denoise", "detect", "infer", "project", "track", "write"]
    );
    for (k, v) in medians {
        let median = v.as_f64().unwrap();
        let sum_ms = summary["stage_seconds"][format!("{k}_s")].as_f64().unwrap() * 1000.0;
        assert!(
            median >= 0.0 && median <= sum_ms + 1e-9,
            "{k}: {median} {sum_ms}"
        );
    }
    if summary["frames_without_images"] == 0 {
        assert!(medians["infer"].as_f64().unwrap() > 0.0, "{summary}");
    }
    summary
}

/// Contract invariants, and the values against the KITTI velodyne files.
fn check_dataset(out: &std::path::Path) -> Vec<PointRow> {
    let points = read_points(out);
    let counts = [120268usize, 126891, 113110];
    assert_eq!(points.len(), counts.iter().sum::<usize>());
    let mut at = 0;
    for (f, (&n, id)) in counts.iter().zip(IDS).enumerate() {
        let bin = kitti_velodyne(id);
        for (i, p) in points[at..at + n].iter().enumerate() {
            assert_eq!(
                (p.frame, p.point),
                (f as u32, i as u32),
                "every point once, in order"
            );
            assert_eq!(p.xyz, [bin[i][0], bin[i][1], bin[i][2]]);
            assert_eq!(p.intensity, bin[i][3]);
            assert_eq!(p.label.is_none(), p.instance == 0);
            assert_eq!(p.label.is_none(), p.score.is_none());
        }
        at += n;
    }
    let boxes = read_boxes(out);
    for b in &boxes {
        let members: Vec<&PointRow> = points
            .iter()
            .filter(|p| p.frame == b.frame && p.instance == b.instance)
            .collect();
        assert_eq!(members.len() as u32, b.num_points);
        assert!(members
            .iter()
            .all(|p| p.label.as_deref() == Some(b.label.as_str())));
        assert!(b.lwh.iter().all(|v| *v > 0.0));
        assert_eq!(b.camera, "camera_color_left");
        assert!(b.bbox[2] > b.bbox[0] && b.bbox[3] > b.bbox[1]);
        // The box holds its points (up to float rounding).
        let (s, c) = (b.yaw as f64).sin_cos();
        for p in members {
            let (dx, dy) = (
                p.xyz[0] as f64 - b.xyz[0] as f64,
                p.xyz[1] as f64 - b.xyz[1] as f64,
            );
            let (u, v) = (dx * c + dy * s, -dx * s + dy * c);
            assert!(
                u.abs() <= b.lwh[0] as f64 / 2.0 + 1e-3 && v.abs() <= b.lwh[1] as f64 / 2.0 + 1e-3,
                "{b:?} {p:?} {u} {v}"
            );
            assert!((p.xyz[2] - b.xyz[2]).abs() <= b.lwh[2] / 2.0 + 1e-3);
        }
    }
    let labelled_instances: std::collections::BTreeSet<(u32, u32)> = points
        .iter()
        .filter(|p| p.instance > 0)
        .map(|p| (p.frame, p.instance))
        .collect();
    assert_eq!(
        labelled_instances.len(),
        boxes.len(),
        "one box per instance"
    );
    let frames = read_frames(out);
    assert_eq!(frames.len(), 3);
    for (f, row) in frames.iter().enumerate() {
        assert_eq!(row.0, f as u32);
        assert_eq!(row.1, 1317042000000000000 + f as i64 * 100_000_000);
        assert_eq!(row.2 as usize, counts[f]);
        let labelled = points
            .iter()
            .filter(|p| p.frame == f as u32 && p.label.is_some())
            .count();
        assert_eq!(row.3 as usize, labelled);
    }
    points
}

fn precision(points: &[PointRow]) -> (f64, f64, u64) {
    let (mut tp, mut lab, mut gt) = (0, 0, 0);
    for (f, id) in IDS.iter().enumerate() {
        let rows: Vec<&PointRow> = points.iter().filter(|p| p.frame == f as u32).collect();
        let (a, b, c) = kitti_point_counts(id, &rows, 1242.0, 375.0);
        tp += a;
        lab += b;
        gt += c;
    }
    (
        tp as f64 / lab.max(1) as f64,
        tp as f64 / gt.max(1) as f64,
        lab,
    )
}

#[test]
fn kmeans_labels_are_more_precise_than_raw_frustums() {
    let dir = scratch("e2e");
    let km = dir.path().join("kmeans");
    let none = dir.path().join("none");
    let s_km = run_cli(&km, &["--denoise", "kmeans"]);
    let s_none = run_cli(&none, &["--denoise", "none"]);
    let p_km = check_dataset(&km);
    let p_none = check_dataset(&none);

    let (prec_km, rec_km, n_km) = precision(&p_km);
    let (prec_none, rec_none, n_none) = precision(&p_none);
    println!("method   labelled  precision  recall");
    println!("none     {n_none:8}  {prec_none:9.3}  {rec_none:6.3}");
    println!("kmeans   {n_km:8}  {prec_km:9.3}  {rec_km:6.3}");
    assert!(n_km > 0 && n_none > 0);
    assert!(prec_km > prec_none, "k-means {prec_km} vs none {prec_none}");

    // The summary agrees with the files and records the full config.
    for (s, pts, method) in [(&s_km, &p_km, "kmeans"), (&s_none, &p_none, "none")] {
        assert_eq!(s["frames"], 3);
        assert_eq!(s["points"], 360269);
        assert_eq!(
            s["points_labelled"].as_u64().unwrap() as usize,
            pts.iter().filter(|p| p.label.is_some()).count()
        );
        assert_eq!(s["config"]["denoise"]["method"], method);
        assert_eq!(
            s["config"]["detector"]["score_threshold"].as_f64().unwrap() as f32,
            0.3
        );
    }
    assert_eq!(s_none["points_removed"], 0);
    assert!(s_km["points_removed"].as_u64().unwrap() > 0);
    assert_eq!(s_km["points_in_frustums"], s_none["points_in_frustums"]);
}

#[test]
fn a_run_repeats_exactly_from_its_recorded_config() {
    let dir = scratch("repeat");
    let a = dir.path().join("a");
    let s = run_cli(&a, &["--k", "3"]);
    // Feed the recorded config back as a file: same dataset.
    let cfg = dir.path().join("config.json");
    std::fs::write(&cfg, serde_json::to_string(&s["config"]).unwrap()).unwrap();
    let b = dir.path().join("b");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(read_points(&a), read_points(&b));
    assert_eq!(read_boxes(&a), read_boxes(&b));
    let sb: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("summary.json")).unwrap()).unwrap();
    assert_eq!(sb["config"]["denoise"]["k"], 3);
}

#[test]
fn toml_config_and_flags_combine() {
    let dir = scratch("toml");
    let cfg = dir.path().join("run.toml");
    let model = common::shared().join("models/yolox_nano.onnx");
    std::fs::write(
        &cfg,
        format!("threads = 1\n[detector]\nmodel = {:?}\nscore_threshold = 0.5\n[denoise]\nmethod = \"none\"\n", model),
    )
    .unwrap();
    let out = dir.path().join("o");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--denoise",
        "kmeans",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["config"]["threads"], 1);
    assert_eq!(
        s["config"]["detector"]["score_threshold"].as_f64().unwrap() as f32,
        0.5
    );
    assert_eq!(
        s["config"]["denoise"]["method"], "kmeans",
        "the flag overrides the file"
    );
    assert_eq!(read_points(&out).len(), 360269);
}

#[test]
fn sweeps_without_an_image_in_tolerance_are_written_unlabelled() {
    let dir = scratch("sync");
    let out = dir.path().join("o");
    // The images are 4.6–5.9 ms after their sweeps.
    let s = run_cli(&out, &["--sync-tolerance-ms", "4"]);
    assert_eq!(s["frames_without_images"], 3);
    assert_eq!(s["cameras"][0]["frames_unmatched"], 3);
    assert_eq!(s["points_labelled"], 0);
    let points = read_points(&out);
    assert_eq!(points.len(), 360269);
    assert!(points.iter().all(|p| p.label.is_none()));
    assert!(read_boxes(&out).is_empty());
    let out = dir.path().join("o2");
    let s = run_cli(&out, &["--sync-tolerance-ms", "5.5"]);
    // Frames 0 and 1 (5.2 and 4.6 ms) pair, frame 2 (5.9 ms) does not.
    assert_eq!(s["frames_without_images"], 1);
    assert_eq!(s["cameras"][0]["frames_matched"], 2);
}

#[test]
fn the_papers_large_box_filter_drops_big_boxes() {
    let dir = scratch("bigbox");
    let (all, filtered) = (dir.path().join("all"), dir.path().join("filtered"));
    run_cli(&all, &[]);
    run_cli(&filtered, &["--max-box-fraction", "0.02"]);
    let area = |b: &common::BoxRowT| (b.bbox[2] - b.bbox[0]) * (b.bbox[3] - b.bbox[1]);
    let limit = 0.02 * 1242.0 * 375.0;
    let (a, f) = (read_boxes(&all), read_boxes(&filtered));
    assert!(
        a.iter().any(|b| area(b) > limit),
        "the demo has a big box (the near car of 000003)"
    );
    assert!(f.iter().all(|b| area(b) <= limit));
    assert!(!f.is_empty() && f.len() < a.len());
}
