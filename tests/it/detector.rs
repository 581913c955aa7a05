//! The Rust YOLOX port against the reference detections of shared/models/MODELS.md.

use crate::common;

use common::shared;
use lidarlabel_worker::{iou, letterbox, load_image, Detection, Detector, COCO_CLASSES};
use serde_json::Value;

fn reference() -> Value {
    let p = shared().join("models/reference_detections.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn detector_all_classes() -> Detector {
    detector_of(common::config().detector.model)
}

/// The YOLOX-Nano detector of `model`, `None` = the one built into the binary.
fn detector_of(model: Option<std::path::PathBuf>) -> Detector {
    let mut cfg = common::config().detector;
    cfg.model = model;
    cfg.classes = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
    Detector::new(&cfg, None).expect("ONNX Runtime and the model load (run scripts/setup.sh)")
}

/// Every reference detection is found (same class, box within `box_tol` px, score within
/// `score_tol`), except one whose score is within `score_tol` of the threshold; nothing else
/// is found unless it is such a near-threshold box.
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
                    "{image}: {} {:.4} {:?} ~ ref {score:.4} {rb:?}",
                    COCO_CLASSES[cls], d.score, d.bbox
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

#[test]
fn reference_canvases_give_reference_detections() {
    // The shared file, and the copy built into the binary: the default detector is this model.
    for model in [common::config().detector.model, None] {
        reference_canvases_of(detector_of(model));
    }
}

fn reference_canvases_of(mut det: Detector) {
    let refs = reference();
    let mut checked = 0;
    for (path, r) in refs["results"]["yolox_nano.onnx"].as_object().unwrap() {
        let stem = std::path::Path::new(path)
            .file_stem()
            .unwrap()
            .to_str()
            .unwrap();
        let canvas =
            load_image(&shared().join(format!("models/reference/{stem}_yolox_nano_letterbox.png")))
                .unwrap();
        assert_eq!((canvas.width, canvas.height), (416, 416));
        let (w, h) = r["image"].as_str().unwrap().split_once('x').unwrap();
        let size = (w.parse().unwrap(), h.parse().unwrap());
        let ours = det
            .detect_canvas(&canvas.data, r["r"].as_f64().unwrap(), size)
            .unwrap();
        check(stem, &ours, r["detections"].as_array().unwrap(), 1.0, 0.01);
        checked += 1;
    }
    assert_eq!(checked, 4);
}

#[test]
fn letterbox_of_the_png_matches_the_reference_canvas_and_detections() {
    let refs = reference();
    let mut det = detector_all_classes();
    for (path, r) in refs["results"]["yolox_nano.onnx"].as_object().unwrap() {
        let img = load_image(&shared().join(path)).unwrap();
        let stem = std::path::Path::new(path)
            .file_stem()
            .unwrap()
            .to_str()
            .unwrap();
        let canvas =
            load_image(&shared().join(format!("models/reference/{stem}_yolox_nano_letterbox.png")))
                .unwrap();
        let lb = letterbox(&img, [0, 0, img.width, img.height], 416);
        assert!((lb.scale - r["r"].as_f64().unwrap()).abs() < 1e-12);
        let max_diff = lb
            .rgb
            .iter()
            .zip(&canvas.data)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        // The exact rule gives the same bytes; a JPEG decoder may differ by a grey level or so.
        let jpeg = path.ends_with(".jpg");
        assert!(
            max_diff <= if jpeg { 3 } else { 1 },
            "{stem}: letterbox differs by {max_diff}"
        );
        let ours = det
            .detect_canvas(&lb.rgb, lb.scale, (img.width, img.height))
            .unwrap();
        println!("{stem}: letterbox max difference {max_diff}");
        // MODELS.md: resampling differences moved scores by up to 0.0081 and boxes by 0.82 px;
        // a different JPEG decoder (its chroma upsampling) adds about as much again.
        let (box_tol, score_tol) = if jpeg { (2.0, 0.02) } else { (1.0, 0.01) };
        check(
            stem,
            &ours,
            r["detections"].as_array().unwrap(),
            box_tol,
            score_tol,
        );
    }
}

#[test]
fn tiled_default_finds_the_labelled_car_of_000003() {
    let cfg = common::config().detector;
    let mut det = Detector::new(&cfg, None).unwrap();
    let img = load_image(&shared().join("data/kitti/training/image_2/000003.png")).unwrap();
    let dets = det.detect(&img).unwrap();
    for d in &dets {
        println!("{} {:.3} {:?}", COCO_CLASSES[d.class_id], d.score, d.bbox);
    }
    let gt = [614.24, 181.78, 727.31, 284.77];
    let best = dets
        .iter()
        .filter(|d| COCO_CLASSES[d.class_id] == "car")
        .map(|d| iou(&d.bbox, &gt))
        .fold(0.0, f32::max);
    assert!(best >= 0.6, "best IoU with the GT car {best}");
    // Only the configured classes come out.
    assert!(dets
        .iter()
        .all(|d| cfg.classes.iter().any(|c| c == COCO_CLASSES[d.class_id])));
}

/// ONNX Runtime's optimised graph is kept by the first session for the next
/// (`detect::optimized`): the next loads it and finds exactly what a fresh one finds, on a
/// real image; a damaged file is replaced, and a directory that cannot be written keeps
/// nothing and stops nothing.
#[test]
fn a_kept_optimised_graph_gives_the_same_detections() {
    let mut cfg = common::config().detector;
    cfg.model = None;
    cfg.classes = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
    let img = load_image(&shared().join("data/kitti/training/image_2/000003.png")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let kept = || -> Vec<std::path::PathBuf> {
        let mut v: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    let open = |cache: &std::path::Path| Detector::with_cache(&cfg, None, Some(cache)).unwrap();

    let mut fresh = open(dir.path());
    assert_eq!(fresh.optimized_from(), None);
    let files = kept();
    assert_eq!(files.len(), 1, "{files:?}");
    assert!(files[0].to_string_lossy().ends_with(".optimized.onnx"));
    let want = fresh.detect(&img).unwrap();
    assert!(
        want.iter().any(|d| COCO_CLASSES[d.class_id] == "car"),
        "{want:?}"
    );

    let mut again = open(dir.path());
    assert_eq!(again.optimized_from(), Some(files[0].as_path()));
    assert_eq!(again.detect(&img).unwrap(), want);
    assert_eq!(again.class_names(), fresh.class_names());
    assert_eq!(again.class_names_source(), fresh.class_names_source());
    assert_eq!(again.head(), fresh.head());

    std::fs::write(&files[0], b"not a model").unwrap();
    let mut mended = open(dir.path());
    assert_eq!(mended.optimized_from(), None);
    assert_eq!(mended.detect(&img).unwrap(), want);
    assert_eq!(kept(), files);
    assert_eq!(open(dir.path()).optimized_from(), Some(files[0].as_path()));

    // Beneath a file: no directory can be made there.
    let blocked = files[0].join("below");
    let mut plain = open(&blocked);
    assert_eq!(plain.optimized_from(), None);
    assert_eq!(plain.detect(&img).unwrap(), want);
    assert_eq!(kept(), files);
}
