//! Per-frame 3D work on KITTI 000001 (120,268 points) with the 2D boxes held fixed: projection,
//! frustums, denoising and box fitting, without decoding or detection; for the default
//! method also on 000003, whose car 13 m ahead (680 points) is the densest object of the
//! shared frames.
//!
//! The write stage too: one such frame appended to the dataset's Parquet files.
//!
//! `cargo bench -p lidarlabel-worker --bench frame3d`

use std::collections::HashSet;
use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use lidarlabel_worker::{
    decode_cloud, label_frame,
    msgs::{decode, types, PointCloud2},
    plan, project, Bag, BagError, CameraView, Cloud, Config, DatasetWriter, DenoiseMethod,
    Detection, FrameTracks, COCO_CLASSES,
};

fn shared() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared")
}

/// Frame `index` of the demo bag (000001, 000002, 000003) and its calibration.
fn frame(index: usize) -> (Cloud, lidarlabel_worker::CameraCalib) {
    let bag = Bag::open(&shared().join("bags/kitti_dev")).unwrap();
    let p = plan(&bag, &Config::default()).unwrap();
    let mut clouds = Vec::new();
    let topics: HashSet<String> = [p.lidar_topic.clone()].into();
    bag.read(&topics, |m| -> Result<(), BagError> {
        let msg: PointCloud2 = decode(types::POINT_CLOUD2, m.data).unwrap();
        clouds.push(decode_cloud(&msg).unwrap());
        Ok(())
    })
    .unwrap();
    let calib = p.calibs_at(p.frames[index].stamp_ns).unwrap().remove(0);
    (clouds.swap_remove(index), calib)
}

/// The ground-truth 2D boxes of a frame (000001: Truck, Car, Cyclist) as detections of their
/// COCO class.
fn boxes(id: &str) -> Vec<Detection> {
    let text =
        std::fs::read_to_string(shared().join(format!("data/kitti/training/label_2/{id}.txt")))
            .unwrap();
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let class = match f[0] {
                "Car" => "car",
                "Truck" => "truck",
                "Cyclist" => "bicycle",
                _ => return None,
            };
            let n = |i: usize| f[i].parse::<f32>().unwrap();
            Some(Detection {
                class_id: COCO_CLASSES.iter().position(|c| *c == class).unwrap(),
                score: 0.9,
                bbox: [n(4), n(5), n(6), n(7)],
            })
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let (cloud, calib) = frame(0);
    let dets = boxes("000001");
    assert_eq!(cloud.len(), 120_268);
    assert_eq!(dets.len(), 3);
    let cfg = Config::default();
    c.bench_function("project 120k points", |b| {
        b.iter(|| project(&cloud.xyz, &calib, cfg.fusion.min_depth))
    });
    let names: Vec<String> = COCO_CLASSES.iter().map(|c| c.to_string()).collect();
    for method in [
        DenoiseMethod::None,
        DenoiseMethod::Kmeans,
        DenoiseMethod::Geometric,
    ] {
        let mut dn = cfg.denoise.clone();
        dn.method = method;
        let views = [CameraView {
            camera: 0,
            calib: &calib,
            detections: &dets,
        }];
        c.bench_function(&format!("frame 3D work, denoise {method:?}"), |b| {
            b.iter(|| label_frame(&cloud.xyz, &views, &cfg.fusion, &dn, &names))
        });
    }
    let (cloud, calib) = frame(2);
    let dets = boxes("000003");
    assert_eq!(dets.len(), 1);
    let views = [CameraView {
        camera: 0,
        calib: &calib,
        detections: &dets,
    }];
    c.bench_function("frame 3D work on 000003, denoise Geometric", |b| {
        b.iter(|| label_frame(&cloud.xyz, &views, &cfg.fusion, &cfg.denoise, &names))
    });

    // The write stage: one labelled 120k-point frame appended to points.parquet (and its
    // boxes and candidates kept for the end), as the run's writer does it.
    let (cloud, calib) = frame(0);
    let dets = boxes("000001");
    let views = [CameraView {
        camera: 0,
        calib: &calib,
        detections: &dets,
    }];
    let labels = label_frame(&cloud.xyz, &views, &cfg.fusion, &cfg.denoise, &names);
    let out = std::env::temp_dir().join(format!("lidarlabel-bench-write-{}", std::process::id()));
    let mut w = DatasetWriter::create(&out, true, Vec::new()).unwrap();
    let cameras = vec!["camera".to_string()];
    let tracks = FrameTracks::alone(0, 1, labels.instances.len());
    let mut frame_no = 0;
    c.bench_function("write a 120k-point frame", |b| {
        b.iter(|| {
            frame_no += 1;
            w.write_frame(frame_no, &cloud, &labels, &tracks, &[], &names, &cameras)
                .unwrap()
        })
    });
    drop(w);
    let _ = std::fs::remove_dir_all(&out);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(50);
    targets = bench
}
criterion_main!(benches);
