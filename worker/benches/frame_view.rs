//! The dashboard's frame viewer on KITTI 000001 (frame 0 of kitti_dev, 120,268 points): what
//! `GET /api/v1/jobs/{id}/frames/{frame}/view` and `.../cameras/{camera}/image.png` cost on
//! the server, from the job's dataset and bag. The dataset is labelled once before measuring.
//!
//! `cargo bench -p lidarlabel-worker --bench frame_view`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use lidarlabel_worker::{encode_png, run, Config, FrameViewer, Quiet, RunOptions};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// kitti_dev labelled with the default config, as a job would have it.
fn dataset() -> (PathBuf, PathBuf) {
    let bag = root().join("../shared/bags/kitti_dev");
    let out = root().join("target/bench-scratch/frame_view");
    let mut cfg = Config::default();
    cfg.detector.model = Some(root().join("../shared/models/yolox_nano.onnx"));
    let opts = RunOptions {
        overwrite: true,
        ..Default::default()
    };
    run(&bag, &out, &cfg, &opts, &Quiet).expect("label kitti_dev");
    (out, bag)
}

fn bench(c: &mut Criterion) {
    let (out, bag) = dataset();
    let viewer = FrameViewer::open(&out, Some(&bag)).unwrap();
    let view = viewer.frame(0, 0.1, &Default::default()).unwrap();
    assert_eq!(view.num_points, 120_268);
    println!(
        "frame 0: {} points, {} in camera 0, {} from above, JSON {} bytes",
        view.num_points,
        view.cameras[0].u.len(),
        view.bev.x.len(),
        serde_json::to_vec(&view).unwrap().len()
    );

    let mut g = c.benchmark_group("frame view, 120,268 points");
    g.sample_size(20);
    g.bench_function("open (plan the bag, index the dataset)", |b| {
        b.iter(|| FrameViewer::open(&out, Some(&bag)).unwrap())
    });
    g.bench_function("frame: labels + projection + bird's-eye", |b| {
        b.iter(|| viewer.frame(0, 0.1, &Default::default()).unwrap())
    });
    g.bench_function("frame as JSON", |b| {
        b.iter(|| serde_json::to_vec(&viewer.frame(0, 0.1, &Default::default()).unwrap()).unwrap())
    });
    g.bench_function("camera image as PNG", |b| {
        b.iter(|| encode_png(&viewer.image(0, 0).unwrap().unwrap()).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
