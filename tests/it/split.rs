//! A bag cut into parts (`lidarlabel_worker::split`), each labelled on its own window of the
//! bag, assembles into the dataset of one whole run; the parts read a fraction of the bag;
//! parts that do not add up are refused.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use lidarlabel_worker::{
    mcap_split_records, mcap_window_records, run, split, split::AssembleError, Bag, Config, Part,
    PartRecord, RunOptions, PART_RECORD,
};

fn seq20() -> PathBuf {
    common::bag("kitti_raw_seq20")
}

fn cfg() -> Config {
    let mut c = common::config();
    c.threads = 2;
    c
}

fn run_parts(parts: &[Part], out: &Path) -> Vec<PathBuf> {
    run_parts_with(parts, out, &cfg())
}

fn run_parts_with(parts: &[Part], out: &Path, cfg: &Config) -> Vec<PathBuf> {
    parts
        .iter()
        .map(|p| {
            let dir = out.join(format!("part-{}", p.index));
            let opts = RunOptions {
                part: Some(p.clone()),
                ..Default::default()
            };
            let s = run(&seq20(), &dir, cfg, &opts, &lidarlabel_worker::Quiet)
                .unwrap_or_else(|e| panic!("part {}: {e}", p.index));
            assert!(s.frames > 0, "part {} labelled nothing", p.index);
            dir
        })
        .collect()
}

#[test]
fn three_parts_assemble_into_the_whole_run_and_read_a_third_of_the_bag_each() {
    let tmp = common::scratch("split");
    let whole = tmp.path().join("whole");
    let summary = run(
        &seq20(),
        &whole,
        &cfg(),
        &RunOptions::default(),
        &lidarlabel_worker::Quiet,
    )
    .expect("whole run");
    assert_eq!(summary.frames, 20);

    let b = Bag::open(&seq20()).unwrap();
    let parts = split::plan_split(&b, &cfg(), 3).expect("kitti_raw_seq20 splits");
    assert_eq!(parts.len(), 3);
    // 20 sweeps in 3: 0..6, 6..13, 13..20, numbered as in the whole run.
    let offsets: Vec<u32> = parts.iter().map(|p| p.frame_offset).collect();
    assert_eq!(offsets, [0, 6, 13]);
    // The sweeps' windows tile the log-time axis; the images' overlap by the margin.
    assert_eq!(parts[0].clouds.0, 0);
    assert_eq!(parts[2].clouds.1, u64::MAX);
    for w in parts.windows(2) {
        assert_eq!(w[0].clouds.1 + 1, w[1].clouds.0);
        assert!(w[0].images.1 >= w[0].clouds.0 && w[1].images.0 <= w[1].clouds.0);
        // Together the parts read every image: no image lies between two windows.
        assert!(
            w[0].images.1 + 1 >= w[1].images.0,
            "{:?} {:?}",
            w[0].images,
            w[1].images
        );
    }
    // The calibration every part needs: /tf_static and the one CameraInfo topic's first.
    let ctx: Vec<&str> = parts[1].context.iter().map(|c| c.topic.as_str()).collect();
    assert_eq!(ctx, ["/tf_static", "/kitti/camera_color_left/camera_info"]);

    let dirs = run_parts(&parts, tmp.path());
    let assembled = tmp.path().join("assembled");
    let a = split::assemble(&dirs, &seq20(), &assembled, Duration::from_secs(1)).expect("assemble");
    common::service::same_dataset(&assembled, &whole);
    assert_eq!(a.frames.len(), 20);
    assert_eq!(
        a.frames.iter().map(|f| f.row.frame).collect::<Vec<_>>(),
        (0..20).collect::<Vec<_>>()
    );
    let whole_boxes: usize = common::read_boxes(&whole).len();
    assert_eq!(
        a.frames.iter().map(|f| f.boxes.len()).sum::<usize>(),
        whole_boxes
    );
    assert_eq!(a.summary["frames"], 20);
    assert_eq!(a.summary["points"], summary.points);
    assert_eq!(a.summary["objects"], summary.objects);
    assert_eq!(a.summary["parts"], 3);
    assert_eq!(a.summary["bag"], seq20().display().to_string());
    assert_eq!(
        a.summary["cameras"][0]["frames_matched"],
        summary.cameras[0].frames_matched
    );

    // What a part reads of the file: its window's chunks. What cutting reads: the message
    // indexes and the chunks of the calibration.
    let file = seq20().join("kitti_raw_seq20.mcap");
    let size = std::fs::metadata(&file).unwrap().len();
    let sum = |r: Vec<(u64, u64)>| r.iter().map(|(_, l)| l).sum::<u64>();
    for p in &parts {
        let read = sum(mcap_window_records(&file, p.images.0, p.images.1)
            .unwrap()
            .unwrap());
        eprintln!("part {}: {read} of {size} bytes", p.index);
        assert!(
            read * 100 < size * 45,
            "part {} reads {read} of {size} bytes",
            p.index
        );
    }
    let cut = sum(mcap_split_records(&file).unwrap().unwrap());
    eprintln!("cut: {cut} of {size} bytes");
    assert!(cut * 100 < size * 12, "cutting reads {cut} of {size} bytes");
}

#[test]
fn gaps_the_tracks_fill_are_filled_alike_whole_and_in_parts() {
    // YOLOX misses some of seq20's cars for a sweep or two; with `tracking.fill_gaps` their
    // tracks fill those sweeps, at the assembly for a split run, across part boundaries too.
    let tmp = common::scratch("split-fill");
    let mut c = cfg();
    c.tracking.fill_gaps = true;
    let whole = tmp.path().join("whole");
    let summary = run(
        &seq20(),
        &whole,
        &c,
        &RunOptions::default(),
        &lidarlabel_worker::Quiet,
    )
    .expect("whole run");
    let filled = summary.tracking.filled;
    assert!(filled > 0, "seq20 has gaps to fill: {:?}", summary.tracking);
    let b = Bag::open(&seq20()).unwrap();
    let parts = split::plan_split(&b, &c, 4).expect("kitti_raw_seq20 splits");
    let offsets: Vec<u32> = parts.iter().map(|p| p.frame_offset).collect();
    assert_eq!(offsets, [0, 5, 10, 15]);
    // A gap that a later part closes: the filled sweep is written by the assembly only once
    // the next part's first sweep has been tracked.
    let rows = source_rows(&whole);
    let across = rows.iter().filter(|(f, t, s)| {
        s == "track"
            && offsets.contains(&(f + 1))
            && rows.contains(&(f + 1, *t, "detector".to_string()))
    });
    assert!(
        across.count() > 0,
        "no gap across a part boundary: {rows:?}"
    );
    let dirs = run_parts_with(&parts, tmp.path(), &c);
    let assembled = tmp.path().join("assembled");
    let a = split::assemble(&dirs, &seq20(), &assembled, Duration::from_secs(1)).expect("assemble");
    common::service::same_dataset(&assembled, &whole);
    assert_eq!(a.summary["tracking"]["filled"], filled);
    assert_eq!(a.summary["objects"], summary.objects);
    assert_eq!(a.summary["points_labelled"], summary.points_labelled);
    assert_eq!(
        a.summary["objects_per_class"],
        serde_json::to_value(&summary.objects_per_class).unwrap()
    );
}

/// (frame, track, source) of every box of a dataset.
fn source_rows(dir: &Path) -> Vec<(u32, u32, String)> {
    use arrow_array::{StringArray, UInt32Array};
    let mut v = Vec::new();
    for b in common::read_table(&dir.join("boxes.parquet")) {
        let (f, t) = (
            common::col::<UInt32Array>(&b, "frame"),
            common::col::<UInt32Array>(&b, "track"),
        );
        let s = common::col::<StringArray>(&b, "source");
        for i in 0..b.num_rows() {
            v.push((f.value(i), t.value(i), s.value(i).to_string()));
        }
    }
    v
}

#[test]
fn parts_that_do_not_add_up_are_refused() {
    let tmp = common::scratch("split-bad");
    let b = Bag::open(&seq20()).unwrap();
    let parts = split::plan_split(&b, &cfg(), 2).unwrap();
    let dirs = run_parts(&parts, tmp.path());
    let mismatch = |dirs: &[PathBuf], what: &str| match split::assemble(
        dirs,
        &seq20(),
        &tmp.path().join("out"),
        Duration::ZERO,
    ) {
        Err(AssembleError::Mismatch(m)) => m,
        Err(e) => panic!("{what}: {e}"),
        Ok(_) => panic!("{what}: assembled"),
    };
    // Out of order.
    let m = mismatch(&[dirs[1].clone(), dirs[0].clone()], "swapped");
    assert!(m.contains("part 0 says it is 1 of 2"), "{m}");
    // A part missing.
    let m = mismatch(&dirs[..1], "one of two");
    assert!(
        m.contains("1 of 2") || m.contains("says it is 0 of 2"),
        "{m}"
    );
    // A sweep paired with an image the whole run would not pair it with: part 1's first
    // frame said to use the image part 0's last frame used.
    let record = |d: &Path| -> PartRecord {
        serde_json::from_str(&std::fs::read_to_string(d.join(PART_RECORD)).unwrap()).unwrap()
    };
    let last_of_0 = record(&dirs[0]).frames.last().unwrap().images[0];
    let mut r1 = record(&dirs[1]);
    r1.frames[0].images[0] = last_of_0;
    std::fs::write(dirs[1].join(PART_RECORD), serde_json::to_vec(&r1).unwrap()).unwrap();
    let m = mismatch(&dirs, "repaired");
    assert!(m.contains("pairs with another image"), "{m}");
    assert!(
        !tmp.path().join("out").exists(),
        "nothing is written on a refusal"
    );
}

#[test]
fn bags_that_cannot_be_cut_say_why() {
    let ros1 = Bag::open(&common::bag("kitti_dev_ros1.bag")).unwrap();
    let e = split::plan_split(&ros1, &cfg(), 3).unwrap_err();
    assert!(e.contains("MCAP"), "{e}");
    let mut with_boxes = cfg();
    with_boxes.detections = Some(Default::default());
    let seq = Bag::open(&seq20()).unwrap();
    let e = split::plan_split(&seq, &with_boxes, 3).unwrap_err();
    assert!(e.contains("detections"), "{e}");
    // One part asked: nothing to cut.
    let e = split::plan_split(&seq, &cfg(), 1).unwrap_err();
    assert!(e.contains("one part"), "{e}");
}
