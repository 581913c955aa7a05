//! Recordings in every format the paper's users bring: ROS 1 bags (uncompressed, bz2 and lz4
//! chunks), rosbag2 SQLite3, rosbag2 directories split over several files, and bags whose
//! names lie. Each gives the dataset of the MCAP kitti_dev bag. The compressed and split bags
//! are written by `tests/python/write_bags.py` with the independent `rosbags` library.

use crate::common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use common::{bag, lidarlabel, read_boxes, read_frames, read_points, scratch, service};

use lidarlabel_worker::{
    msgs,
    msgs::{types, CameraInfo, Image, PointCloud2, TFMessage},
    Bag, BagError, MessageRef, Wire,
};
use serde_json::{json, Value};

const COUNTS: [usize; 3] = [120268, 126891, 113110];
const LIDAR: &str = "/kitti/velo/pointcloud";

fn kitti() -> PathBuf {
    common::shared().join("data/kitti/training")
}

/// A scratch directory for the whole test binary (bags written once, reference runs),
/// emptied when the binary starts.
fn work() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = common::root().join("target/test-scratch/recordings");
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

fn label2_run(bag: &Path, out: &Path) -> std::process::Output {
    let det = format!("kitti-label2:{}", kitti().display());
    lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--detections",
        &det,
        "--frames",
        "000001,000002,000003",
    ])
}

/// `lidarlabel run` with the KITTI label_2 boxes as detections (no detector: fast, and the
/// fusion is what differs between formats if anything does).
fn run_label2(bag: &Path, out: &Path) {
    let o = label2_run(bag, out);
    assert!(
        o.status.success(),
        "{}: {}",
        bag.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("frames     3"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

/// The label_2 dataset of the MCAP kitti_dev bag, computed once.
fn reference() -> &'static Path {
    static REF: OnceLock<PathBuf> = OnceLock::new();
    REF.get_or_init(|| {
        let out = work().join("reference");
        run_label2(&bag("kitti_dev"), &out);
        let points = read_points(&out);
        assert_eq!(points.len(), COUNTS.iter().sum::<usize>());
        assert!(
            // label_2 holds 844 points in its Car, Truck and Cyclist boxes (shared README).
            points.iter().filter(|p| p.label.is_some()).count() > 700,
            "the reference labels points"
        );
        assert!(!read_boxes(&out).is_empty());
        out
    })
}

fn same_dataset(a: &Path, b: &Path) {
    let (pa, pb) = (read_points(a), read_points(b));
    assert_eq!(pa.len(), pb.len(), "{} vs {}", a.display(), b.display());
    assert!(
        pa == pb,
        "points of {} differ from {}",
        b.display(),
        a.display()
    );
    assert_eq!(read_boxes(a), read_boxes(b), "boxes of {}", b.display());
    assert_eq!(read_frames(a), read_frames(b), "frames of {}", b.display());
}

fn python(args: &[&str]) {
    let o = Command::new(common::python())
        .arg(common::root().join("tests/python/write_bags.py"))
        .args(args)
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "write_bags.py {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The bags written by the Python script, once per test binary.
struct Written {
    bz2: PathBuf,
    lz4: PathBuf,
    split_mcap: PathBuf,
    split_db3: PathBuf,
}

fn written() -> &'static Written {
    static W: OnceLock<Written> = OnceLock::new();
    W.get_or_init(|| {
        let ros1 = bag("kitti_dev_ros1.bag");
        let src = ros1.to_str().unwrap();
        let dev = bag("kitti_dev");
        let w = Written {
            bz2: work().join("kitti_dev_bz2.bag"),
            lz4: work().join("kitti_dev_lz4.bag"),
            split_mcap: work().join("split_mcap"),
            split_db3: work().join("split_sqlite3"),
        };
        // Small chunks for bz2 (every message its own chunk), rosbag's default for lz4.
        python(&["ros1-bz2", src, w.bz2.to_str().unwrap(), "100000"]);
        python(&["ros1-lz4", src, w.lz4.to_str().unwrap()]);
        let d = dev.to_str().unwrap();
        python(&["split", "mcap", d, w.split_mcap.to_str().unwrap(), "3"]);
        python(&["split", "sqlite3", d, w.split_db3.to_str().unwrap(), "2"]);
        w
    })
}

/// Every message of a bag, decoded to what the pipeline sees, with its log time.
#[derive(Debug, PartialEq)]
enum Decoded {
    Cloud(u64, msgs::Header, u32, Vec<u8>),
    Image(u64, msgs::Header, String, Vec<u8>),
    Info(u64, Box<CameraInfo>),
    Tf(u64, TFMessage),
}

fn decode_all(b: &Bag) -> Vec<(String, Decoded)> {
    let topics: HashSet<String> = b.topics().unwrap().into_iter().map(|t| t.name).collect();
    let mut out = Vec::new();
    b.read(&topics, |m: MessageRef<'_>| -> Result<(), BagError> {
        assert_eq!(m.wire, Wire::Cdr, "{} reaches the pipeline as CDR", m.topic);
        let t = m.log_time;
        let d = match m.type_name {
            types::POINT_CLOUD2 => {
                let c: PointCloud2 = msgs::decode(types::POINT_CLOUD2, m.data).unwrap();
                Decoded::Cloud(t, c.header, c.width, c.data)
            }
            types::IMAGE => {
                let i: Image = msgs::decode(types::IMAGE, m.data).unwrap();
                Decoded::Image(t, i.header, i.encoding, i.data)
            }
            types::CAMERA_INFO => Decoded::Info(
                t,
                Box::new(msgs::decode(types::CAMERA_INFO, m.data).unwrap()),
            ),
            types::TF_MESSAGE => Decoded::Tf(t, msgs::decode(types::TF_MESSAGE, m.data).unwrap()),
            other => panic!("unexpected type {other} on {}", m.topic),
        };
        out.push((m.topic.to_string(), d));
        Ok(())
    })
    .unwrap();
    out
}

/// Same topics, types, counts, time range and decoded messages (in log-time order) as the
/// MCAP kitti_dev bag.
fn same_messages_as_kitti_dev(path: &Path) {
    let want = Bag::open(&bag("kitti_dev")).unwrap();
    let got = Bag::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(
        got.topics().unwrap(),
        want.topics().unwrap(),
        "{}",
        path.display()
    );
    assert_eq!(got.time_range(), want.time_range(), "{}", path.display());
    let (a, b) = (decode_all(&want), decode_all(&got));
    assert_eq!(a.len(), 10);
    let times: Vec<u64> = b
        .iter()
        .map(|(_, d)| match d {
            Decoded::Cloud(t, ..)
            | Decoded::Image(t, ..)
            | Decoded::Info(t, _)
            | Decoded::Tf(t, _) => *t,
        })
        .collect();
    assert!(
        times.windows(2).all(|w| w[0] <= w[1]),
        "log-time order: {times:?}"
    );
    assert!(
        a == b,
        "messages of {} differ from kitti_dev",
        path.display()
    );
    if let Some(Decoded::Cloud(_, _, w, data)) = b
        .iter()
        .map(|(_, d)| d)
        .find(|d| matches!(d, Decoded::Cloud(..)))
    {
        assert_eq!(*w as usize, COUNTS[0]);
        assert_eq!(data.len(), COUNTS[0] * 16);
    } else {
        panic!("no cloud in {}", path.display());
    }
}

#[test]
fn shared_ros1_and_sqlite3_bags_read_like_the_mcap_one() {
    same_messages_as_kitti_dev(&bag("kitti_dev_ros1.bag"));
    same_messages_as_kitti_dev(&bag("kitti_dev_sqlite3"));
    // The bare .db3, without its metadata.yaml.
    same_messages_as_kitti_dev(&bag("kitti_dev_sqlite3").join("kitti_dev_sqlite3.db3"));
    // Schemas for the MCAP export: the ROS 2 definitions, as the MCAP bag has them.
    let mcap = Bag::open(&bag("kitti_dev")).unwrap();
    for other in [bag("kitti_dev_ros1.bag"), bag("kitti_dev_sqlite3")] {
        let b = Bag::open(&other).unwrap();
        for t in b.topics().unwrap() {
            assert_eq!(b.schema_of(&t.name), mcap.schema_of(&t.name), "{}", t.name);
        }
    }
}

#[test]
fn written_compressed_and_split_bags_read_like_the_mcap_one() {
    let w = written();
    for p in [&w.bz2, &w.lz4, &w.split_mcap, &w.split_db3] {
        same_messages_as_kitti_dev(p);
    }
    // The split directories really are split.
    let files = |d: &Path| std::fs::read_dir(d).unwrap().count() - 1;
    assert_eq!(files(&w.split_mcap), 3);
    assert_eq!(files(&w.split_db3), 2);
    // The bz2 bag has several chunks (one per message at this threshold): count chunk headers.
    let data = std::fs::read(&w.bz2).unwrap();
    let chunks = data.windows(15).filter(|x| x == b"compression=bz2").count();
    assert!(chunks >= 2, "{chunks} bz2 chunks");
}

#[test]
fn shared_ros1_and_sqlite3_bags_give_the_kitti_dev_dataset() {
    let r = reference();
    for name in ["kitti_dev_ros1.bag", "kitti_dev_sqlite3"] {
        let out = work().join(format!("ds-{name}"));
        run_label2(&bag(name), &out);
        same_dataset(r, &out);
    }
}

#[test]
fn compressed_ros1_and_split_rosbag2_bags_give_the_kitti_dev_dataset() {
    let r = reference();
    let w = written();
    for (name, p) in [
        ("bz2", &w.bz2),
        ("lz4", &w.lz4),
        ("split-mcap", &w.split_mcap),
        ("split-db3", &w.split_db3),
    ] {
        let out = work().join(format!("ds-{name}"));
        run_label2(p, &out);
        same_dataset(r, &out);
    }
}

fn yolox_run(bag: &Path, out: &Path) {
    let model = common::shared().join("models/yolox_nano.onnx");
    let o = lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The YOLOX dataset of the MCAP kitti_dev bag, computed once.
fn yolox_reference() -> &'static Path {
    static REF: OnceLock<PathBuf> = OnceLock::new();
    REF.get_or_init(|| {
        let out = work().join("yolox-mcap");
        yolox_run(&bag("kitti_dev"), &out);
        assert!(!read_boxes(&out).is_empty(), "YOLOX finds the cars");
        out
    })
}

#[test]
fn yolox_on_the_ros1_bag_equals_yolox_on_the_mcap_bag() {
    let (a, b) = (yolox_reference(), work().join("yolox-ros1"));
    yolox_run(&bag("kitti_dev_ros1.bag"), &b);
    same_dataset(a, &b);
}

#[test]
fn bags_are_recognised_by_their_content_not_their_names() {
    let dir = work().join("misnamed");
    std::fs::create_dir_all(&dir).unwrap();
    let link = |target: PathBuf, name: &str| {
        let p = dir.join(name);
        let _ = std::fs::remove_file(&p);
        std::os::unix::fs::symlink(target, &p).unwrap();
        p
    };
    let ros1_as_mcap = link(bag("kitti_dev_ros1.bag"), "recording.mcap");
    let mcap_as_bag = link(bag("kitti_dev").join("kitti_dev.mcap"), "recording.bag");
    let db3_as_bag = link(
        bag("kitti_dev_sqlite3").join("kitti_dev_sqlite3.db3"),
        "recording_db3.bag",
    );
    for p in [&ros1_as_mcap, &mcap_as_bag, &db3_as_bag] {
        same_messages_as_kitti_dev(p);
    }
    // A directory without metadata.yaml: its files by content (a text file beside them is no bag).
    let plain = dir.join("plain");
    std::fs::create_dir_all(&plain).unwrap();
    std::fs::write(plain.join("README.txt"), "notes, not a bag").unwrap();
    let _ = std::fs::remove_file(plain.join("data"));
    std::os::unix::fs::symlink(bag("kitti_dev_ros1.bag"), plain.join("data")).unwrap();
    same_messages_as_kitti_dev(&plain);
    // And the whole run on the misnamed ROS 1 bag.
    let out = work().join("ds-misnamed");
    run_label2(&ros1_as_mcap, &out);
    same_dataset(reference(), &out);
    // Content that is no bag at all, whatever its name.
    let fake = dir.join("fake.bag");
    std::fs::write(&fake, b"#ROSBAG V1.2\nold format").unwrap();
    let e = Bag::open(&fake).err().expect("refused").to_string();
    assert!(e.contains("is not a bag"), "{e}");
}

#[test]
fn an_mcap_export_of_a_ros1_input_carries_its_images_and_tf() {
    let ds = work().join("ds-export-ros1");
    run_label2(&bag("kitti_dev_ros1.bag"), &ds);
    let mc = work().join("export-ros1-mcap");
    let _ = std::fs::remove_dir_all(&mc);
    let o = lidarlabel(&[
        "export",
        "--input",
        ds.to_str().unwrap(),
        "--format",
        "mcap",
        "--out",
        mc.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(common::python())
        .arg(common::root().join("tests/python/check_export.py"))
        .arg("mcap")
        .arg(&mc)
        .output()
        .expect("python3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let py: Value = serde_json::from_slice(&o.stdout).unwrap();
    let file = py.as_object().unwrap().values().next().unwrap();
    let topics = file["topics"].as_array().unwrap();
    for t in [
        LIDAR,
        "/tf_static",
        "/kitti/camera_color_left/image_raw",
        "/lidarlabel/boxes",
    ] {
        assert!(topics.iter().any(|x| x == t), "{t} in {topics:?}");
    }
    let frames = file["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    let points = read_points(&ds);
    for (f, fr) in frames.iter().enumerate() {
        assert_eq!(fr["points"].as_u64().unwrap() as usize, COUNTS[f]);
        let labelled = fr["label"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|v| v.as_u64() != Some(0))
            .count();
        let ours = points
            .iter()
            .filter(|p| p.frame == f as u32 && p.label.is_some())
            .count();
        assert_eq!(labelled, ours, "frame {f}");
    }
}

/// Reads every message of a bag through the pipeline's decoders; the first error.
fn read_everything(p: &Path) -> Result<usize, String> {
    let b = Bag::open(p).map_err(|e| e.to_string())?;
    let topics: HashSet<String> = b
        .topics()
        .map_err(|e| e.to_string())?
        .into_iter()
        .map(|t| t.name)
        .collect();
    let mut n = 0;
    b.read(&topics, |m| -> Result<(), BagError> {
        n += 1;
        if m.type_name == types::POINT_CLOUD2 {
            let _: PointCloud2 = msgs::decode(types::POINT_CLOUD2, m.data).map_err(|source| {
                BagError::Transcode {
                    topic: m.topic.into(),
                    source,
                }
            })?;
        }
        Ok(())
    })
    .map_err(|e| e.to_string())?;
    Ok(n)
}

fn find(hay: &[u8], needle: &[u8], from: usize) -> usize {
    from + hay[from..]
        .windows(needle.len())
        .position(|w| w == needle)
        .unwrap()
}

#[test]
fn truncated_and_corrupt_ros1_bags_are_clear_errors() {
    let dir = work().join("corrupt");
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read(bag("kitti_dev_ros1.bag")).unwrap();
    let write = |name: &str, data: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, data).unwrap();
        p
    };
    // Cut anywhere, in the chunks or in the index: an error naming the problem, never a panic.
    let cuts = (1..40).map(|k| good.len() * k / 40).chain([
        1,
        20,
        good.len() - 100,
        good.len() - 30,
        good.len() - 1,
    ]);
    for n in cuts {
        let p = write("cut.bag", &good[..n]);
        let e = read_everything(&p).expect_err("a truncated bag is refused");
        assert!(
            e.contains("truncated") || e.contains("past the end") || e.contains("is not a bag"),
            "cut at {n}: {e}"
        );
    }
    // The bag header's index_pos zeroed and the index cut off, as when a recorder dies before
    // closing the bag: the chunks are scanned and everything is still there.
    let index_pos_at = find(&good, b"index_pos=", 0) + 10;
    let index_pos = u64::from_le_bytes(good[index_pos_at..index_pos_at + 8].try_into().unwrap());
    let mut open = good[..index_pos as usize].to_vec();
    open[index_pos_at..index_pos_at + 8].fill(0);
    let p = write("unindexed.bag", &open);
    same_messages_as_kitti_dev(&p);
    // Such a bag cut short: what is whole is read, a partial record is an error.
    for k in 1..20 {
        let n = open.len() * k / 20;
        let p = write("unindexed-cut.bag", &open[..n]);
        match read_everything(&p) {
            Ok(count) => assert!(count < 10, "cut at {n}: {count} messages"),
            Err(e) => assert!(
                e.contains("truncated") || e.contains("past the end"),
                "cut at {n}: {e}"
            ),
        }
    }

    // A chunk declaring 4 GiB decompressed: refused before allocating.
    let mut huge = good.clone();
    let size_at = find(&huge, b"size=", find(&huge, b"compression=none", 0)) + 5;
    huge[size_at..size_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = read_everything(&write("huge.bag", &huge)).unwrap_err();
    assert!(e.contains("4294967295") && e.contains("limit"), "{e}");
    // An unknown compression.
    let mut zzz = good.clone();
    let c = find(&zzz, b"compression=none", 0) + 12;
    zzz[c..c + 4].copy_from_slice(b"zstd");
    let e = read_everything(&write("zstd.bag", &zzz)).unwrap_err();
    assert!(e.contains("compression 'zstd' is not supported"), "{e}");
    // A record length pointing past the end of the file.
    let mut long = good.clone();
    let first = ros1_magic_len();
    long[first..first + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = read_everything(&write("long.bag", &long)).unwrap_err();
    assert!(e.contains("past the end"), "{e}");
    // A PointCloud2 whose data length lies: the bounded decoder refuses it.
    let mut lie = good.clone();
    // row_step and the data length follow each other and are equal here.
    let len = ((COUNTS[0] * 16) as u32).to_le_bytes();
    let twice = [len, len].concat();
    let at = find(&lie, &twice, 0) + 4;
    lie[at..at + 4].copy_from_slice(&(u32::MAX - 1).to_le_bytes());
    let e = read_everything(&write("lie.bag", &lie)).unwrap_err();
    assert!(e.contains("exceeds"), "{e}");

    // Through the CLI: one line on stderr, exit 1, no dataset.
    let cut = write("cut-cli.bag", &good[..good.len() / 2]);
    let out = dir.join("cut-out");
    let o = label2_run(&cut, &out);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("cut-cli.bag") && err.contains("truncated"),
        "{err}"
    );
    assert!(!out.exists());
}

fn ros1_magic_len() -> usize {
    lidarlabel_worker::ROS1_MAGIC.len()
}

#[test]
fn a_ros1_upload_and_a_zipped_sqlite3_directory_become_done_jobs() {
    let dir = scratch("rec-svc");
    let s = service::serve(&dir.path().join("data"), &["--workers", "1"]);
    // The detector's boxes: server-side files (kitti-label2) are not a job's to name.
    let config = json!({});
    // A ROS 1 bag, raw body.
    let r = s.upload_file(&bag("kitti_dev_ros1.bag"), "ros1");
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let b = r.json();
    assert_eq!(b["format"], "ros1");
    let topics = b["topics"].as_array().unwrap();
    assert!(
        topics.iter().any(|t| t["name"] == LIDAR
            && t["type"] == "sensor_msgs/msg/PointCloud2"
            && t["count"] == 3),
        "{topics:?}"
    );
    assert!(
        (b["duration_s"].as_f64().unwrap() - 0.2069).abs() < 1e-6,
        "{b}"
    );
    // The sqlite3 rosbag2 directory as a zip.
    let zip = dir.path().join("sqlite3.zip");
    let o = Command::new(common::python())
        .args(["-c", "import shutil,sys; shutil.make_archive(sys.argv[1], 'zip', sys.argv[2], 'kitti_dev_sqlite3')"])
        .arg(zip.with_extension(""))
        .arg(common::shared().join("bags"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = s.upload_file(&zip, "sqlite3");
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let z = r.json();
    assert_eq!(z["format"], "zip");
    assert_eq!(z["topics"], b["topics"]);

    for (name, bg) in [("ros1", &b), ("sqlite3", &z)] {
        let id = s.create_job(bg["id"].as_str().unwrap(), config.clone());
        let j = s.wait_final(&id, Duration::from_secs(300));
        assert_eq!(j["state"], "succeeded", "{name}: {j}");
        let got = dir.path().join(format!("got-{name}"));
        s.download_dataset(&id, &got);
        same_dataset(yolox_reference(), &got);
    }
}

/// MCAP files with no summary (no chunk index, no statistics) are read from end to end by
/// `bag::linear_messages`: uncompressed, zstd and lz4 chunks and no chunks at all give the
/// messages of `kitti_dev`, in order, and the same topic counts.
#[test]
fn mcap_files_without_a_summary_read_as_the_indexed_bag() {
    let src = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let msgs: Vec<mcap::Message> = mcap::MessageStream::new(&src)
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    let want: Vec<(String, u64, Vec<u8>)> = msgs
        .iter()
        .map(|m| (m.channel.topic.clone(), m.log_time, m.data.to_vec()))
        .collect();
    let want_topics = Bag::open(&bag("kitti_dev")).unwrap().topics().unwrap();
    let variants: [(&str, Option<mcap::Compression>, bool); 4] = [
        ("plain", None, true),
        ("zstd", Some(mcap::Compression::Zstd), true),
        ("lz4", Some(mcap::Compression::Lz4), true),
        ("unchunked", None, false),
    ];
    for (name, compression, chunks) in variants {
        let path = work().join(format!("nosummary-{name}.mcap"));
        let out = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .use_chunks(chunks)
            .emit_summary_records(false)
            .emit_summary_offsets(false)
            .emit_statistics(false)
            .emit_chunk_indexes(false)
            .emit_message_indexes(false)
            .repeat_channels(false)
            .repeat_schemas(false)
            .create(out)
            .unwrap();
        for m in &msgs {
            w.write(m).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        let b = Bag::open(&path).unwrap();
        let mut topics = b.topics().unwrap();
        topics.sort_by(|a, b| a.name.cmp(&b.name));
        let mut expected = want_topics.clone();
        expected.sort_by(|a, b| a.name.cmp(&b.name));
        assert_eq!(topics, expected, "{name}");
        let names: HashSet<String> = topics.into_iter().map(|t| t.name).collect();
        let mut got = Vec::new();
        b.read::<BagError>(&names, |m| {
            got.push((m.topic.to_string(), m.log_time, m.data.to_vec()));
            Ok(())
        })
        .unwrap();
        assert_eq!(got.len(), want.len(), "{name}");
        assert!(got == want, "{name}: messages differ");
    }
}
