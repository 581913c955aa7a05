//! Real-world PointCloud2 layouts and image encodings label the same points as the plain bag.
//!
//! The shared `kitti_dev` bag (x, y, z, intensity FLOAT32, point_step 16, little-endian, rgb8
//! images) is rewritten into variants the way real drivers publish: FLOAT64 coordinates,
//! big-endian data, an organised cloud with NaN padding, Velodyne and Ouster field layouts
//! with extra fields and gaps, lz4 chunks, bgr8, rgb8 with padded rows, and mono8 images.
//! Every other message (TF, CameraInfo, and the images where only the cloud changes) is
//! copied byte for byte with the same log times, schemas and channels. Each variant is run
//! through the library and its dataset compared with the plain bag's, point by point.

// tests/common/mod.rs is shared by every test binary; its `!(w > 0.0)` (NaN-aware) trips this lint.
use crate::common;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use common::{BoxRowT, PointRow};
use lidarlabel_worker::{
    msgs::{datatype, decode, encode, Image, PointCloud2, PointField},
    Quiet, RunOptions,
};
use mcap::records::MessageHeader;
use mcap::{Compression, MessageStream, WriteOptions};

const CLOUD_TOPIC: &str = "/kitti/velo/pointcloud";
const IMAGE_TOPIC: &str = "/kitti/camera_color_left/image_raw";
const CLOUD_TYPE: &str = "sensor_msgs/msg/PointCloud2";
const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";

fn source() -> PathBuf {
    common::bag("kitti_dev").join("kitti_dev.mcap")
}

// ---------------------------------------------------------------------------------------------
// Cloud layouts

/// The points of a plain KITTI cloud: x, y, z, intensity FLOAT32 at 0, 4, 8, 12, step 16, LE.
fn plain_points(c: &PointCloud2) -> Vec<[f32; 4]> {
    let names: Vec<(&str, u32, u8, u32)> = c
        .fields
        .iter()
        .map(|f| (f.name.as_str(), f.offset, f.datatype, f.count))
        .collect();
    assert_eq!(
        names,
        [
            ("x", 0, datatype::FLOAT32, 1),
            ("y", 4, datatype::FLOAT32, 1),
            ("z", 8, datatype::FLOAT32, 1),
            ("intensity", 12, datatype::FLOAT32, 1)
        ],
        "the source cloud has the documented layout"
    );
    assert!(!c.is_bigendian);
    assert_eq!((c.height, c.point_step), (1, 16));
    assert_eq!(c.data.len(), c.width as usize * 16);
    c.data
        .chunks_exact(16)
        .map(|p| {
            let f = |i: usize| f32::from_le_bytes(p[i * 4..i * 4 + 4].try_into().unwrap());
            [f(0), f(1), f(2), f(3)]
        })
        .collect()
}

fn field(name: &str, offset: u32, dt: u8) -> PointField {
    PointField {
        name: name.into(),
        offset,
        datatype: dt,
        count: 1,
    }
}

/// A cloud of `width * height` points of `point_step` bytes, row-major, where `put` writes
/// point `i` (an index past the source's points is padding) into its slot.
fn build_cloud(
    orig: &PointCloud2,
    fields: Vec<PointField>,
    point_step: u32,
    width: u32,
    height: u32,
    is_bigendian: bool,
    put: impl Fn(usize, &mut [u8]),
) -> PointCloud2 {
    let n = width as usize * height as usize;
    let ps = point_step as usize;
    let mut data = vec![0u8; n * ps];
    for (i, slot) in data.chunks_exact_mut(ps).enumerate() {
        put(i, slot);
    }
    PointCloud2 {
        header: orig.header.clone(),
        height,
        width,
        fields,
        is_bigendian,
        point_step,
        row_step: width * point_step,
        data,
        is_dense: n == orig.width as usize * orig.height as usize && orig.is_dense,
    }
}

/// (a) x, y, z FLOAT64, intensity FLOAT32, point_step 32.
fn cloud_float64(c: &PointCloud2) -> PointCloud2 {
    let pts = plain_points(c);
    let fields = vec![
        field("x", 0, datatype::FLOAT64),
        field("y", 8, datatype::FLOAT64),
        field("z", 16, datatype::FLOAT64),
        field("intensity", 24, datatype::FLOAT32),
    ];
    build_cloud(c, fields, 32, c.width, 1, false, |i, s| {
        let p = pts[i];
        for k in 0..3 {
            s[k * 8..k * 8 + 8].copy_from_slice(&(p[k] as f64).to_le_bytes());
        }
        s[24..28].copy_from_slice(&p[3].to_le_bytes());
    })
}

/// (b) The plain layout, big-endian.
fn cloud_big_endian(c: &PointCloud2) -> PointCloud2 {
    let pts = plain_points(c);
    build_cloud(c, c.fields.clone(), 16, c.width, 1, true, |i, s| {
        for (k, v) in pts[i].iter().enumerate() {
            s[k * 4..k * 4 + 4].copy_from_slice(&v.to_be_bytes());
        }
    })
}

/// Rows of the organised variant: the HDL-64E's 64 lasers.
const ROWS: u32 = 64;

/// (c) Organised: 64 rows of ceil(N / 64) points, row-major in the source order, NaN
/// padding points at the end; is_dense false.
fn cloud_organised(c: &PointCloud2) -> PointCloud2 {
    let pts = plain_points(c);
    let width = (pts.len() as u32).div_ceil(ROWS);
    build_cloud(c, c.fields.clone(), 16, width, ROWS, false, |i, s| {
        let p = pts
            .get(i)
            .copied()
            .unwrap_or([f32::NAN, f32::NAN, f32::NAN, 0.0]);
        for (k, v) in p.iter().enumerate() {
            s[k * 4..k * 4 + 4].copy_from_slice(&v.to_le_bytes());
        }
    })
}

/// A laser ring and a time offset for point `i` of `n` (KITTI scans run laser by laser).
fn ring_and_time(i: usize, n: usize) -> (u16, f64) {
    ((i * 64 / n) as u16, i as f64 / n as f64 * 0.1)
}

/// (d1) velodyne_pointcloud's PointXYZIRT: x, y, z, intensity FLOAT32, ring UINT16 at 16,
/// time FLOAT32 at 18, point_step 22 (unaligned).
fn cloud_velodyne(c: &PointCloud2) -> PointCloud2 {
    let pts = plain_points(c);
    let n = pts.len();
    let mut fields = c.fields.clone();
    fields.push(field("ring", 16, datatype::UINT16));
    fields.push(field("time", 18, datatype::FLOAT32));
    build_cloud(c, fields, 22, c.width, 1, false, |i, s| {
        for (k, v) in pts[i].iter().enumerate() {
            s[k * 4..k * 4 + 4].copy_from_slice(&v.to_le_bytes());
        }
        let (ring, t) = ring_and_time(i, n);
        s[16..18].copy_from_slice(&ring.to_le_bytes());
        s[18..22].copy_from_slice(&(t as f32).to_le_bytes());
    })
}

/// (d2) ouster_ros's point: x, y, z FLOAT32, a 4-byte gap, intensity FLOAT32 at 16, t UINT32
/// at 20, reflectivity UINT16 at 24, ring UINT16 at 26, ambient UINT16 at 28, a 2-byte gap,
/// range UINT32 at 32, point_step 48; fields listed in the driver's order, not by offset.
fn cloud_ouster(c: &PointCloud2) -> PointCloud2 {
    let pts = plain_points(c);
    let n = pts.len();
    let fields = vec![
        field("x", 0, datatype::FLOAT32),
        field("y", 4, datatype::FLOAT32),
        field("z", 8, datatype::FLOAT32),
        field("intensity", 16, datatype::FLOAT32),
        field("t", 20, datatype::UINT32),
        field("reflectivity", 24, datatype::UINT16),
        field("ring", 26, datatype::UINT16),
        field("ambient", 28, datatype::UINT16),
        field("range", 32, datatype::UINT32),
    ];
    build_cloud(c, fields, 48, c.width, 1, false, |i, s| {
        let [x, y, z, it] = pts[i];
        s[0..4].copy_from_slice(&x.to_le_bytes());
        s[4..8].copy_from_slice(&y.to_le_bytes());
        s[8..12].copy_from_slice(&z.to_le_bytes());
        s[12..16].copy_from_slice(&[0xAB; 4]); // garbage in the gap
        s[16..20].copy_from_slice(&it.to_le_bytes());
        let (ring, t) = ring_and_time(i, n);
        s[20..24].copy_from_slice(&((t * 1e9) as u32).to_le_bytes());
        // A reflectivity unlike the intensity: it must not replace it.
        s[24..26].copy_from_slice(&(1000 + (i % 7) as u16).to_le_bytes());
        s[26..28].copy_from_slice(&ring.to_le_bytes());
        s[28..30].copy_from_slice(&((i % 4096) as u16).to_le_bytes());
        s[30..32].copy_from_slice(&[0xCD; 2]);
        let range_mm = ((x * x + y * y + z * z).sqrt() * 1000.0) as u32;
        s[32..36].copy_from_slice(&range_mm.to_le_bytes());
        s[36..48].copy_from_slice(&[0xEF; 12]);
    })
}

// ---------------------------------------------------------------------------------------------
// Image encodings

/// (f1) rgb8 → bgr8.
fn image_bgr8(m: &Image) -> Image {
    assert_eq!((m.encoding.as_str(), m.step), ("rgb8", m.width * 3));
    let mut data = m.data.clone();
    for px in data.chunks_exact_mut(3) {
        px.swap(0, 2);
    }
    Image {
        encoding: "bgr8".into(),
        data,
        ..m.clone()
    }
}

/// (f2) rgb8 with rows padded to a multiple of 64 bytes (step > width * 3), padding non-zero.
fn image_rgb8_padded(m: &Image) -> Image {
    assert_eq!((m.encoding.as_str(), m.step), ("rgb8", m.width * 3));
    let row = m.width as usize * 3;
    let step = row.div_ceil(64) * 64;
    assert!(step > row);
    let mut data = vec![0x5Au8; step * m.height as usize];
    for (dst, src) in data.chunks_exact_mut(step).zip(m.data.chunks_exact(row)) {
        dst[..row].copy_from_slice(src);
    }
    Image {
        step: step as u32,
        data,
        ..m.clone()
    }
}

/// (g) rgb8 → mono8 (BT.601 luma).
fn image_mono8(m: &Image) -> Image {
    assert_eq!((m.encoding.as_str(), m.step), ("rgb8", m.width * 3));
    let data = m
        .data
        .chunks_exact(3)
        .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32).round() as u8)
        .collect();
    Image {
        encoding: "mono8".into(),
        step: m.width,
        data,
        ..m.clone()
    }
}

// ---------------------------------------------------------------------------------------------
// Rewriting the bag

type CloudFn = fn(&PointCloud2) -> PointCloud2;
type ImageFn = fn(&Image) -> Image;

/// What a variant's clouds look like: (width, height) per cloud, in bag order.
struct Written {
    clouds: Vec<(u32, u32)>,
}

/// Copies `src` to `dst`, passing every cloud through `cloud` and every image through
/// `image`; everything else stays byte-identical. Then reads `dst` back and checks that.
fn write_variant(
    src: &Path,
    dst: &Path,
    compression: Option<Compression>,
    cloud: Option<CloudFn>,
    image: Option<ImageFn>,
) -> Written {
    let bytes = std::fs::read(src).unwrap();
    let out = BufWriter::new(File::create(dst).unwrap());
    let mut w = WriteOptions::new()
        .compression(compression)
        .chunk_size(Some(WriteOptions::DEFAULT_CHUNK_SIZE))
        .library("lidarlabel tests/layouts.rs")
        .profile("ros2")
        .create(out)
        .unwrap();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut clouds = Vec::new();
    for m in MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let ch = &m.channel;
        let id = match channels.get(&ch.id) {
            Some(&id) => id,
            None => {
                let schema_id = match &ch.schema {
                    Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).unwrap(),
                    None => 0,
                };
                let id = w
                    .add_channel(schema_id, &ch.topic, &ch.message_encoding, &ch.metadata)
                    .unwrap();
                channels.insert(ch.id, id);
                id
            }
        };
        let data: Vec<u8> = match ch.topic.as_str() {
            CLOUD_TOPIC => {
                let msg: PointCloud2 = decode(CLOUD_TYPE, &m.data).unwrap();
                let msg = match cloud {
                    Some(f) => f(&msg),
                    None => msg,
                };
                clouds.push((msg.width, msg.height));
                encode(&msg)
            }
            IMAGE_TOPIC if image.is_some() => {
                let msg: Image = decode(IMAGE_TYPE, &m.data).unwrap();
                encode(&image.expect("checked")(&msg))
            }
            _ => m.data.to_vec(),
        };
        let header = MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    }
    w.finish().unwrap();
    drop(w);
    check_copy(&bytes, dst, cloud.is_none(), image.is_none());
    let out = std::fs::read(dst).unwrap();
    let summary = mcap::Summary::read(&out)
        .unwrap()
        .expect("a summary section");
    let want = match compression {
        Some(Compression::Lz4) => "lz4",
        Some(Compression::Zstd) => "zstd",
        None => "",
    };
    assert!(!summary.chunk_indexes.is_empty());
    for c in &summary.chunk_indexes {
        assert_eq!(c.compression, want, "{}: chunk compression", dst.display());
    }
    Written { clouds }
}

/// The variant has the source's messages in the same order with the same log times, schemas
/// and channels; messages not transformed are byte-identical.
fn check_copy(src: &[u8], dst: &Path, same_clouds: bool, same_images: bool) {
    let out = std::fs::read(dst).unwrap();
    let a: Vec<_> = MessageStream::new(src)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    let b: Vec<_> = MessageStream::new(&out)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(a.len(), b.len(), "{}: message count", dst.display());
    for (x, y) in a.iter().zip(&b) {
        let (cx, cy) = (&x.channel, &y.channel);
        assert_eq!(cx.topic, cy.topic);
        assert_eq!(cx.message_encoding, "cdr");
        assert_eq!(cy.message_encoding, "cdr");
        assert_eq!(cx.metadata, cy.metadata);
        let (sx, sy) = (cx.schema.as_ref().unwrap(), cy.schema.as_ref().unwrap());
        assert_eq!(
            (&sx.name, &sx.encoding, &sx.data),
            (&sy.name, &sy.encoding, &sy.data)
        );
        assert_eq!(sy.encoding, "ros2msg");
        assert_eq!(
            (x.log_time, x.publish_time, x.sequence),
            (y.log_time, y.publish_time, y.sequence)
        );
        let changed =
            (cx.topic == CLOUD_TOPIC && !same_clouds) || (cx.topic == IMAGE_TOPIC && !same_images);
        if !changed {
            assert!(
                x.data == y.data,
                "{}: {} at {} is not byte-identical",
                dst.display(),
                cx.topic,
                x.log_time
            );
        }
    }
    if let Some(s) = a.iter().find(|m| m.channel.topic == CLOUD_TOPIC) {
        assert_eq!(s.channel.schema.as_ref().unwrap().name, CLOUD_TYPE);
    }
}

// ---------------------------------------------------------------------------------------------
// Running and comparing

struct Output {
    points: Vec<PointRow>,
    boxes: Vec<BoxRowT>,
    frames: Vec<(u32, i64, u32, u32, u32)>,
}

fn run(bag: &Path, out: &Path) -> Result<Output, String> {
    let mut cfg = common::config();
    cfg.threads = 2;
    lidarlabel_worker::run(bag, out, &cfg, &RunOptions::default(), &Quiet)
        .map_err(|e| e.to_string())?;
    Ok(Output {
        points: common::read_points(out),
        boxes: common::read_boxes(out),
        frames: common::read_frames(out),
    })
}

fn rows_per_frame(points: &[PointRow]) -> BTreeMap<u32, usize> {
    let mut m = BTreeMap::new();
    for p in points {
        *m.entry(p.frame).or_insert(0) += 1;
    }
    m
}

fn labelled(points: &[PointRow]) -> usize {
    points.iter().filter(|p| p.label.is_some()).count()
}

/// How a variant must compare with the plain bag.
#[derive(Clone, Copy, PartialEq)]
enum Expect {
    /// Same points in the same order (plus trailing NaN padding), same labels, same boxes.
    SameLabels,
    /// Same clouds; the detections are the image's own (mono8).
    SameClouds,
}

struct Variant {
    name: &'static str,
    what: &'static str,
    compression: Option<Compression>,
    cloud: Option<CloudFn>,
    image: Option<ImageFn>,
    expect: Expect,
}

/// Problems found comparing a variant with the plain output (empty = it matches).
fn compare(v: &Variant, plain: &Output, var: &Output, written: &Written) -> Vec<String> {
    let mut bad = Vec::new();
    let mut note = |s: String| {
        if bad.len() < 20 {
            bad.push(s)
        }
    };
    // Rows per frame: width × height of the variant's cloud.
    let rows = rows_per_frame(&var.points);
    let want: BTreeMap<u32, usize> = written
        .clouds
        .iter()
        .enumerate()
        .map(|(i, (w, h))| (i as u32, *w as usize * *h as usize))
        .collect();
    if rows != want {
        note(format!("rows per frame {rows:?}, clouds have {want:?}"));
    }
    if var.frames.len() != plain.frames.len() {
        note(format!(
            "{} frames, plain has {}",
            var.frames.len(),
            plain.frames.len()
        ));
    }
    for (f, want) in var.frames.iter().zip(&want) {
        if f.2 as usize != *want.1 {
            note(format!(
                "frames.parquet frame {} num_points {}, cloud has {}",
                f.0, f.2, want.1
            ));
        }
    }
    let mut by_frame: BTreeMap<u32, Vec<&PointRow>> = BTreeMap::new();
    for p in &var.points {
        by_frame.entry(p.frame).or_default().push(p);
    }
    let plain_rows = rows_per_frame(&plain.points);
    match v.expect {
        Expect::SameLabels => {
            let mut start = 0usize;
            for (&frame, &n) in &plain_rows {
                let ours = &plain.points[start..start + n];
                start += n;
                let theirs = by_frame.get(&frame).map(Vec::as_slice).unwrap_or(&[]);
                if theirs.len() < n {
                    note(format!(
                        "frame {frame}: {} rows, plain has {n}",
                        theirs.len()
                    ));
                    continue;
                }
                let mut mismatched = 0usize;
                for (a, b) in ours.iter().zip(theirs) {
                    let same_xyz = a.point == b.point
                        && a.xyz.iter().zip(&b.xyz).all(|(p, q)| (p - q).abs() <= 1e-6);
                    let same = same_xyz
                        && a.label == b.label
                        && a.instance == b.instance
                        && a.score == b.score
                        && a.intensity == b.intensity;
                    if !same {
                        if mismatched < 3 {
                            note(format!(
                                "frame {frame} point {}: plain {a:?}, variant {b:?}",
                                a.point
                            ));
                        }
                        mismatched += 1;
                    }
                }
                if mismatched > 0 {
                    note(format!("frame {frame}: {mismatched} of {n} points differ"));
                }
                // Padding rows: NaN coordinates, unlabelled.
                for b in &theirs[n..] {
                    if !(b.xyz.iter().all(|c| c.is_nan())
                        && b.label.is_none()
                        && b.instance == 0
                        && b.score.is_none())
                    {
                        note(format!(
                            "frame {frame}: padding row {b:?} is not a NaN, unlabelled point"
                        ));
                        break;
                    }
                }
            }
            if var.boxes != plain.boxes {
                note(format!(
                    "boxes differ: plain {} {:?}, variant {} {:?}",
                    plain.boxes.len(),
                    plain
                        .boxes
                        .iter()
                        .map(|b| (b.frame, &b.label, b.num_points))
                        .collect::<Vec<_>>(),
                    var.boxes.len(),
                    var.boxes
                        .iter()
                        .map(|b| (b.frame, &b.label, b.num_points))
                        .collect::<Vec<_>>()
                ));
            }
        }
        Expect::SameClouds => {
            let theirs = rows_per_frame(&var.points);
            if theirs != plain_rows {
                note(format!(
                    "rows per frame {theirs:?}, plain has {plain_rows:?}"
                ));
            }
            if let Some(p) = var
                .points
                .iter()
                .find(|p| !p.xyz.iter().all(|c| c.is_finite()))
            {
                note(format!("non-finite point {p:?}"));
            }
            let differ = plain
                .points
                .iter()
                .zip(&var.points)
                .filter(|(a, b)| {
                    (a.frame, a.point, a.xyz, a.intensity) != (b.frame, b.point, b.xyz, b.intensity)
                })
                .count();
            if differ > 0 {
                note(format!(
                    "{differ} points differ in frame/index/xyz/intensity"
                ));
            }
            for b in &var.boxes {
                let members = var
                    .points
                    .iter()
                    .filter(|p| p.frame == b.frame && p.instance == b.instance)
                    .count();
                if members != b.num_points as usize {
                    note(format!(
                        "box {}/{} has num_points {} but {members} points",
                        b.frame, b.instance, b.num_points
                    ));
                }
            }
        }
    }
    bad
}

fn variants() -> Vec<Variant> {
    let v = |name, what, cloud, image, expect| Variant {
        name,
        what,
        compression: None,
        cloud,
        image,
        expect,
    };
    vec![
        v(
            "a_float64",
            "x/y/z FLOAT64, step 32",
            Some(cloud_float64 as CloudFn),
            None,
            Expect::SameLabels,
        ),
        v(
            "b_bigendian",
            "big-endian FLOAT32",
            Some(cloud_big_endian as CloudFn),
            None,
            Expect::SameLabels,
        ),
        v(
            "c_organised",
            "64 rows, NaN padding",
            Some(cloud_organised as CloudFn),
            None,
            Expect::SameLabels,
        ),
        v(
            "d1_velodyne",
            "XYZIRT, step 22",
            Some(cloud_velodyne as CloudFn),
            None,
            Expect::SameLabels,
        ),
        v(
            "d2_ouster",
            "ouster_ros, gaps, step 48",
            Some(cloud_ouster as CloudFn),
            None,
            Expect::SameLabels,
        ),
        Variant {
            compression: Some(Compression::Lz4),
            ..v("e_lz4", "lz4 chunks", None, None, Expect::SameLabels)
        },
        v(
            "f1_bgr8",
            "image bgr8",
            None,
            Some(image_bgr8 as ImageFn),
            Expect::SameLabels,
        ),
        v(
            "f2_rgb8_step",
            "image rgb8, padded step",
            None,
            Some(image_rgb8_padded as ImageFn),
            Expect::SameLabels,
        ),
        v(
            "g_mono8",
            "image mono8",
            None,
            Some(image_mono8 as ImageFn),
            Expect::SameClouds,
        ),
    ]
}

#[test]
fn layouts_and_encodings_label_like_the_plain_bag() {
    let dir = common::scratch("layouts");
    let src = source();

    // The plain bag, copied the same way (uncompressed, nothing transformed): the rewrite
    // itself must not change anything.
    let plain_bag = dir.path().join("plain.mcap");
    let plain_written = write_variant(&src, &plain_bag, None, None, None);
    let plain = run(&plain_bag, &dir.path().join("plain-out")).expect("plain run");
    let original = run(&src, &dir.path().join("original-out")).expect("run of the shared bag");
    assert_eq!(
        plain.points, original.points,
        "rewritten plain bag labels like the shared bag"
    );
    assert_eq!(plain.boxes, original.boxes);
    assert_eq!(
        plain_written.clouds,
        [(120268, 1), (126891, 1), (113110, 1)]
    );
    assert_eq!(plain.points.len(), 120268 + 126891 + 113110);
    assert!(
        labelled(&plain.points) > 0 && !plain.boxes.is_empty(),
        "the plain bag labels something"
    );

    let mut table = vec![(
        "plain".to_string(),
        "shared kitti_dev".to_string(),
        plain.points.len(),
        labelled(&plain.points),
        plain.boxes.len(),
        "reference".to_string(),
    )];
    let mut failures = Vec::new();
    for v in variants() {
        let bag = dir.path().join(format!("{}.mcap", v.name));
        let written = write_variant(&src, &bag, v.compression, v.cloud, v.image);
        let (rows, lab, boxes, verdict) =
            match run(&bag, &dir.path().join(format!("{}-out", v.name))) {
                Err(e) => {
                    failures.push(format!("{}: the run failed: {e}", v.name));
                    (0, 0, 0, "RUN FAILED".to_string())
                }
                Ok(out) => {
                    let bad = compare(&v, &plain, &out, &written);
                    let verdict = match (bad.is_empty(), v.expect) {
                        (true, Expect::SameLabels) => "same labels".to_string(),
                        (true, Expect::SameClouds) => "same clouds".to_string(),
                        (false, _) => {
                            failures.push(format!(
                                "{} ({}):\n    {}",
                                v.name,
                                v.what,
                                bad.join("\n    ")
                            ));
                            "MISMATCH".to_string()
                        }
                    };
                    (
                        out.points.len(),
                        labelled(&out.points),
                        out.boxes.len(),
                        verdict,
                    )
                }
            };
        table.push((
            v.name.to_string(),
            v.what.to_string(),
            rows,
            lab,
            boxes,
            verdict,
        ));
    }

    println!(
        "\n{:<14} {:<28} {:>8} {:>9} {:>6}  result",
        "variant", "layout", "rows", "labelled", "boxes"
    );
    for (name, what, rows, lab, boxes, verdict) in &table {
        println!("{name:<14} {what:<28} {rows:>8} {lab:>9} {boxes:>6}  {verdict}");
    }
    assert!(
        failures.is_empty(),
        "variants that differ from the plain bag:\n{}",
        failures.join("\n")
    );
}
