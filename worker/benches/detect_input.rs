//! The detector's input on KITTI 000001 (1242 × 375): the passes the default config detects
//! an image with (four square tiles and the full image) letterboxed into the input tensor.
//! This is most of the detector's pre/post-processing; ONNX Runtime's run is not in it.
//!
//! `cargo bench -p lidarlabel-worker --bench detect_input`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use lidarlabel_worker::{letterbox_planes, load_image, passes, Config, Preprocess};

fn bench(c: &mut Criterion) {
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    let img = load_image(&shared.join("data/kitti/training/image_2/000001.png")).unwrap();
    let cfg = Config::default().detector;
    let regions = passes(img.width, img.height, &cfg);
    assert_eq!(regions.len(), 5);
    let size = cfg.input_size;
    let per = 3 * size as usize * size as usize;
    let mut tensor = vec![0f32; regions.len() * per];
    c.bench_function("detector input: 5 passes of a KITTI image", |b| {
        b.iter(|| {
            for (r, planes) in regions.iter().zip(tensor.chunks_mut(per)) {
                letterbox_planes(&img, *r, size, &Preprocess::YOLOX, planes);
            }
            std::hint::black_box(&tensor);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
