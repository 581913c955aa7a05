//! Detector families (YOLOv3-tiny against MODELS.md's references, families recognised from
//! the shared models' shapes, batching) and 2D boxes from outside the run (sidecar JSON and
//! Parquet, Detection2DArray topics) reproducing the detector run they were made from.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::{bag, lidarlabel, read_boxes, read_points, root, scratch, shared};
use lidarlabel_worker::{
    letterbox_with, load_image, push_planes, sidecar_batch, Detection, Detector, DetectorFamily,
    Head, Preprocess, SidecarEntry, COCO_CLASSES,
};
use serde_json::Value;

const V3: &str = "yolov3-tiny-416.onnx";
const CAMERA: &str = "/kitti/camera_color_left/image_raw";

fn reference() -> Value {
    let p = shared().join("models/reference_detections.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn detector(model: &Path, family: DetectorFamily) -> Detector {
    let mut cfg = common::config().detector;
    cfg.model = Some(model.to_path_buf());
    cfg.family = family;
    cfg.classes = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
    Detector::new(&cfg, None).expect("ONNX Runtime and the model load (run scripts/setup.sh)")
}

fn model(name: &str) -> PathBuf {
    shared().join("models").join(name)
}

/// As tests/detector.rs: every reference detection is found (class, box within `box_tol`,
/// score within `score_tol`) unless its score is that near the threshold; nothing else is.
fn check(image: &str, ours: &[Detection], refs: &[Value], box_tol: f32, score_tol: f32) {
    let near = |s: f32| (s - 0.3).abs() <= score_tol;
    let mut used = vec![false; ours.len()];
    for r in refs {
        let cls = r["cls"].as_u64().unwrap() as usize;
        let score = r["score"].as_f64().unwrap() as f32;
        let rb: Vec<f32> = r["box"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let hit = ours.iter().enumerate().find(|(i, d)| {
            !used[*i]
                && d.class_id == cls
                && (d.score - score).abs() <= score_tol
                && d.bbox
                    .iter()
                    .zip(&rb)
                    .all(|(a, b)| (a - b).abs() <= box_tol)
        });
        match hit {
            Some((i, d)) => {
                used[i] = true;
                println!(
                    "{image}: {:.4} {:?} ~ ref {score:.4} {rb:?}",
                    d.score, d.bbox
                );
            }
            None => assert!(
                near(score),
                "{image}: reference {} {score} {rb:?} not found in {ours:?}",
                COCO_CLASSES[cls]
            ),
        }
    }
    for (d, u) in ours.iter().zip(&used) {
        assert!(*u || near(d.score), "{image}: extra detection {d:?}");
    }
}

fn stem(path: &str) -> String {
    Path::new(path)
        .file_stem()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string()
}

#[test]
fn yolov3_tiny_reference_canvases_give_reference_detections() {
    let refs = reference();
    let mut det = detector(&model(V3), DetectorFamily::Auto);
    let mut checked = 0;
    for (path, r) in refs["results"][V3].as_object().unwrap() {
        let stem = stem(path);
        let canvas = load_image(&shared().join(format!(
            "models/reference/{stem}_yolov3-tiny-416_letterbox.png"
        )))
        .unwrap();
        // The exact input tensor: its sum is in the reference.
        let mut planes = Vec::new();
        push_planes(&canvas.data, 416, &det.preprocess(), &mut planes);
        let sum: f64 = planes.iter().map(|v| *v as f64).sum();
        let want = r["input_sum"].as_f64().unwrap();
        assert!(
            (sum - want).abs() < 1e-3,
            "{stem}: input sum {sum} != {want}"
        );
        let (w, h) = r["image"].as_str().unwrap().split_once('x').unwrap();
        let size = (w.parse().unwrap(), h.parse().unwrap());
        let ours = det
            .detect_canvas(&canvas.data, r["r"].as_f64().unwrap(), size)
            .unwrap();
        check(&stem, &ours, r["detections"].as_array().unwrap(), 1.0, 0.01);
        checked += 1;
    }
    assert_eq!(checked, 4);
}

#[test]
fn yolov3_tiny_letterbox_of_the_image_matches_the_reference() {
    let refs = reference();
    let mut det = detector(&model(V3), DetectorFamily::Yolov3);
    assert_eq!(det.preprocess(), Preprocess::DARKNET);
    for (path, r) in refs["results"][V3].as_object().unwrap() {
        let img = load_image(&shared().join(path)).unwrap();
        let stem = stem(path);
        let canvas = load_image(&shared().join(format!(
            "models/reference/{stem}_yolov3-tiny-416_letterbox.png"
        )))
        .unwrap();
        let lb = letterbox_with(
            &img,
            [0, 0, img.width, img.height],
            416,
            &Preprocess::DARKNET,
        );
        assert!((lb.scale - r["r"].as_f64().unwrap()).abs() < 1e-12);
        assert_eq!(
            (lb.dx as u64, lb.dy as u64),
            (r["dx"].as_u64().unwrap(), r["dy"].as_u64().unwrap())
        );
        let max_diff = lb
            .rgb
            .iter()
            .zip(&canvas.data)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        let jpeg = path.ends_with(".jpg");
        assert!(
            max_diff <= if jpeg { 3 } else { 1 },
            "{stem}: letterbox differs by {max_diff}"
        );
        let ours = det
            .detect_canvas(&lb.rgb, lb.scale, (img.width, img.height))
            .unwrap();
        let (box_tol, score_tol) = if jpeg { (2.0, 0.02) } else { (1.0, 0.01) };
        check(
            &stem,
            &ours,
            r["detections"].as_array().unwrap(),
            box_tol,
            score_tol,
        );
    }
}

/// A copy of a shared model with a symbolic batch dimension, under target/.
fn dynamic_copy(name: &str) -> PathBuf {
    let dir = root().join("target/test-data");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join(format!("dynamic-batch-{name}"));
    if !out.is_file() {
        let tmp = dir.join(format!(".dynamic-batch-{}-{name}", std::process::id()));
        let o = Command::new(common::python())
            .arg(root().join("tests/python/dynamic_batch.py"))
            .arg(model(name))
            .arg(&tmp)
            .output()
            .expect("python3 with onnx (pip install -r ../shared/tools/requirements.txt)");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::rename(&tmp, &out).unwrap();
    }
    out
}

#[test]
fn families_are_recognised_from_the_shared_models_and_batches_equal_single_runs() {
    let x = detector(&model("yolox_nano.onnx"), DetectorFamily::Auto);
    assert_eq!(x.head(), &Head::Yolox { classes: 80 });
    assert_eq!(x.preprocess(), Preprocess::YOLOX);
    assert!(!x.batch_dynamic());
    let v3 = detector(&model(V3), DetectorFamily::Auto);
    assert_eq!(v3.family(), DetectorFamily::Yolov3);
    assert_eq!(v3.preprocess(), Preprocess::DARKNET);
    assert_eq!(v3.class_names().len(), 80);
    // A family that does not fit the shapes is refused with them named.
    let mut cfg = common::config().detector;
    cfg.model = Some(model(V3));
    cfg.family = DetectorFamily::Yolox;
    let e = Detector::new(&cfg, None).err().unwrap().to_string();
    assert!(e.contains("[1, 255, 13, 13]") && e.contains(V3), "{e}");
    cfg.family = DetectorFamily::Yolov8;
    cfg.model = Some(model("yolox_nano.onnx"));
    cfg.class_names = None;
    let e = Detector::new(&cfg, None).err().unwrap().to_string();
    assert!(e.contains("84") || e.contains("classes"), "{e}");

    // Batching: the sweep's images and all their tiles in one call give what one by one does.
    let imgs: Vec<_> = ["000001.png", "000003.png", "000006.png"]
        .iter()
        .map(|f| load_image(&shared().join("data/kitti/training/image_2").join(f)).unwrap())
        .collect();
    let refs: Vec<&_> = imgs.iter().collect();
    for name in ["yolox_nano.onnx", V3] {
        let mut one = detector(&model(name), DetectorFamily::Auto);
        let mut many = detector(&dynamic_copy(name), DetectorFamily::Auto);
        assert!(many.batch_dynamic() && !one.batch_dynamic());
        let batched = many.detect_many(&refs).unwrap();
        let mut found = 0;
        for (img, b) in imgs.iter().zip(&batched) {
            let single = one.detect(img).unwrap();
            assert_eq!(single.len(), b.len(), "{name}: {single:?} vs {b:?}");
            for (s, d) in single.iter().zip(b) {
                assert_eq!(s.class_id, d.class_id);
                assert!((s.score - d.score).abs() < 1e-4, "{s:?} {d:?}");
                assert!(s
                    .bbox
                    .iter()
                    .zip(&d.bbox)
                    .all(|(a, b)| (a - b).abs() < 1e-2));
            }
            found += single.len();
        }
        println!("{name}: {found} detections over 3 images (5 passes each)");
        assert!(found > 0, "{name} found nothing on KITTI 000001/3/6");
    }
}

/// A detector (YOLOX) run of kitti_dev writing its boxes to a sidecar (`ext`), once per
/// test binary and format.
fn detector_run(ext: &'static str) -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static JSON: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    static PARQUET: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    let cell = if ext == "json" { &JSON } else { &PARQUET };
    cell.get_or_init(|| {
        let dir = scratch(&format!("detector-run-{ext}"));
        let out = dir.path().join("ds");
        let sidecar = dir.path().join(format!("detections.{ext}"));
        let m = model("yolox_nano.onnx");
        let o = lidarlabel(&[
            "run",
            bag("kitti_dev").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--model",
            m.to_str().unwrap(),
            "--write-detections",
            sidecar.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
        let made = summary["cameras"][0]["detections"].as_u64().unwrap();
        assert!(made > 0, "the detector found nothing on kitti_dev");
        assert!(summary["detections_source"]
            .as_str()
            .unwrap()
            .contains("Yolox"));
        (dir, out, sidecar)
    })
}

/// Runs kitti_dev with `--detections SPEC` and checks the dataset equals the detector run's.
fn same_as_detector_run(run: &(tempfile::TempDir, PathBuf, PathBuf), bag_path: &Path, spec: &str) {
    let dir = scratch("external-run");
    let out = dir.path().join("ds");
    let o = lidarlabel(&[
        "run",
        bag_path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--detections",
        spec,
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (want_p, got_p) = (read_points(&run.1), read_points(&out));
    assert_eq!(want_p.len(), got_p.len());
    let labelled = want_p.iter().filter(|p| p.label.is_some()).count();
    assert!(
        labelled > 100,
        "the detector run labelled only {labelled} points"
    );
    assert!(want_p == got_p, "{spec}: per-point labels differ");
    let (want_b, got_b) = (read_boxes(&run.1), read_boxes(&out));
    assert!(!want_b.is_empty());
    assert_eq!(want_b, got_b, "{spec}: boxes differ");
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    println!(
        "{spec}: {labelled} labelled points, {} boxes; {}",
        want_b.len(),
        summary["detections_source"]
    );
}

fn sidecar_entries(path: &Path) -> Vec<Value> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["detections"].as_array().unwrap().clone()
}

#[test]
fn a_sidecar_json_run_reproduces_the_detector_run() {
    let run = detector_run("json");
    let entries = sidecar_entries(&run.2);
    // Every box the detector made, not only those that got points.
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(run.1.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(
        entries.len() as u64,
        summary["cameras"][0]["detections"].as_u64().unwrap()
    );
    assert!(entries.len() >= read_boxes(&run.1).len());
    assert!(entries.iter().all(|e| e["camera"] == CAMERA));
    same_as_detector_run(run, &bag("kitti_dev"), &format!("file:{}", run.2.display()));
}

#[test]
fn a_sidecar_parquet_run_reproduces_the_detector_run() {
    let run = detector_run("parquet");
    let rows: usize = common::read_table(&run.2)
        .iter()
        .map(|b| b.num_rows())
        .sum();
    assert!(rows >= read_boxes(&run.1).len() && rows > 0);
    same_as_detector_run(run, &bag("kitti_dev"), &format!("file:{}", run.2.display()));
}

#[test]
fn a_detection2darray_topic_run_reproduces_the_detector_run() {
    let run = detector_run("json");
    let dir = scratch("d2d-bag");
    let out = dir.path().join("bag");
    let o = Command::new(common::python())
        .arg(root().join("tests/python/detections_bag.py"))
        .arg(bag("kitti_dev"))
        .arg(&run.2)
        .arg(&out)
        .output()
        .expect("python3 with rosbags (pip install -r tests/python/requirements.txt)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    println!("{}", String::from_utf8_lossy(&o.stdout));
    // Paired by frame_id, and named explicitly.
    same_as_detector_run(run, &out, "topics");
    same_as_detector_run(
        run,
        &out,
        &format!("topics:{CAMERA}=/kitti/camera_color_left/detections"),
    );
    // A camera mapped to a topic the bag lacks: the error names both.
    let o = lidarlabel(&[
        "run",
        out.to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
        "--detections",
        &format!("topics:{CAMERA}=/nope"),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("/nope")
            && err.contains("/kitti/camera_color_left/detections"),
        "{err}"
    );
}

fn entry(camera: &str, stamp_ns: i64, bbox: [f32; 4], score: f32) -> SidecarEntry {
    SidecarEntry {
        camera: camera.into(),
        stamp_ns,
        bbox,
        class: "car".into(),
        score,
    }
}

/// A bad sidecar fails the run with one line naming the entry, and leaves no output.
fn refused(sidecar: &Path, wants: &[&str]) {
    let dir = scratch("bad-sidecar");
    let out = dir.path().join("ds");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--detections",
        &format!("file:{}", sidecar.display()),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    for w in wants {
        assert!(err.contains(w), "'{w}' not in: {err}");
    }
    assert!(!out.exists());
}

#[test]
fn bad_sidecars_are_refused_naming_the_entry() {
    let run = detector_run("json");
    let good = sidecar_entries(&run.2);
    let stamp = good[0]["stamp_ns"].as_i64().unwrap();
    let dir = scratch("bad-sidecars");
    let write_json = |name: &str, entries: Value| {
        let p = dir.path().join(name);
        std::fs::write(
            &p,
            serde_json::to_string(&serde_json::json!({ "detections": entries })).unwrap(),
        )
        .unwrap();
        p
    };
    let ok = serde_json::json!({"camera": CAMERA, "stamp_ns": stamp, "box": [10.0, 20.0, 50.0, 60.0], "class": "car", "score": 0.5});
    let mut unknown = ok.clone();
    unknown["camera"] = "/front/image_raw".into();
    refused(
        &write_json("unknown.json", serde_json::json!([ok, unknown])),
        &["entry 1", "unknown camera '/front/image_raw'", CAMERA],
    );
    let mut flipped = ok.clone();
    flipped["box"] = serde_json::json!([50.0, 20.0, 10.0, 60.0]);
    refused(
        &write_json("flipped.json", serde_json::json!([ok, ok, flipped])),
        &["entry 2", "x1 < x2"],
    );
    let mut short = ok.clone();
    short["box"] = serde_json::json!([1.0, 2.0, 3.0]);
    refused(
        &write_json("short.json", serde_json::json!([short])),
        &["entry 0", "[x1, y1, x2, y2]"],
    );
    let mut no_image = ok.clone();
    no_image["stamp_ns"] = (stamp + 1).into();
    refused(
        &write_json("stamp.json", serde_json::json!([no_image])),
        &["entry 0", &format!("no image stamped {}", stamp + 1)],
    );
    let mut class = ok.clone();
    class["class"] = "spaceship".into();
    refused(
        &write_json("class.json", serde_json::json!([class])),
        &["entry 0", "unknown class 'spaceship'"],
    );
    // NaN has no JSON form: a Parquet file carries it.
    let p = dir.path().join("nan.parquet");
    let batch = sidecar_batch(&[
        entry(CAMERA, stamp, [10.0, 20.0, 50.0, 60.0], 0.5),
        entry(CAMERA, stamp, [10.0, 20.0, 50.0, 60.0], f32::NAN),
    ])
    .unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(&p).unwrap(),
        batch.schema(),
        None,
    )
    .unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    refused(&p, &["entry 1", "score NaN"]);
    // A NaN coordinate is a malformed box.
    let p = dir.path().join("nan-box.parquet");
    let batch = sidecar_batch(&[entry(CAMERA, stamp, [f32::NAN, 20.0, 50.0, 60.0], 0.5)]).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(&p).unwrap(),
        batch.schema(),
        None,
    )
    .unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    refused(&p, &["entry 0", "finite"]);
    // An unreadable file and a wrong extension.
    refused(&dir.path().join("missing.json"), &["missing.json"]);
    let csv = dir.path().join("boxes.csv");
    std::fs::write(&csv, "x").unwrap();
    refused(&csv, &[".json nor .parquet"]);
}

#[test]
fn job_configs_may_name_topics_but_not_files() {
    use lidarlabel_server::config_check::check;
    let ok = check(&serde_json::json!({"detections": {"topics": {}}})).unwrap();
    assert_eq!(ok.detections.unwrap().topics, Default::default());
    for (bad, field) in [
        (
            serde_json::json!({"detections": {"file": "/etc/passwd"}}),
            "/detections/file",
        ),
        (
            serde_json::json!({"detections": {"kitti_label2": "/etc"}}),
            "/detections/kitti_label2",
        ),
    ] {
        let e = check(&bad).err().unwrap();
        let body = format!("{e:?}");
        assert!(
            body.contains(field) && body.contains("command line"),
            "{body}"
        );
    }
    // Two sources at once, or none, is a config error.
    let e = check(&serde_json::json!({"detections": {"topics": {}, "frames": ["1"]}})).err();
    assert!(e.is_some());
    let e = check(&serde_json::json!({"detections": {}})).err();
    assert!(format!("{e:?}").contains("topics"), "{e:?}");
}
