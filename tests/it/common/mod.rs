//! Helpers shared by the end-to-end tests: paths into ../shared, the dataset reader and the
//! KITTI ground truth. Each test module uses a different subset.
#![allow(dead_code)]

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow_array::{Array, Float32Array, Int64Array, RecordBatch, StringArray, UInt32Array};
use lidarlabel_worker::Config;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn shared() -> PathBuf {
    root().join("..").join("shared")
}

pub fn bag(name: &str) -> PathBuf {
    shared().join("bags").join(name)
}

/// A fresh scratch directory under target/ (the shared folder is read-only in CI).
pub fn scratch(name: &str) -> tempfile::TempDir {
    let base = root().join("target").join("test-scratch");
    std::fs::create_dir_all(&base).unwrap();
    tempfile::Builder::new()
        .prefix(&format!("{name}-"))
        .tempdir_in(base)
        .unwrap()
}

/// The python3 the tests start: the project's virtual environment's (`scripts/setup.sh
/// --tests` installs the tools and readers there), else the one on PATH.
pub fn python() -> PathBuf {
    let venv = root().join(".venv").join("bin").join("python3");
    if venv.is_file() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_lidarlabel")
}

pub fn lidarlabel(args: &[&str]) -> Output {
    Command::new(bin())
        .current_dir(root())
        .args(args)
        .output()
        .expect("run lidarlabel")
}

/// The default config with the shared model given by absolute path.
pub fn config() -> Config {
    let mut c = Config::default();
    c.detector.model = Some(shared().join("models").join("yolox_nano.onnx"));
    c
}

pub fn read_table(path: &Path) -> Vec<RecordBatch> {
    let f = File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}

pub fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap_or_else(|| panic!("column {name}"))
        .as_any()
        .downcast_ref::<T>()
        .unwrap_or_else(|| panic!("column {name} type"))
}

#[derive(Debug, Clone, PartialEq)]
pub struct PointRow {
    pub frame: u32,
    pub point: u32,
    pub xyz: [f32; 3],
    pub intensity: f32,
    pub label: Option<String>,
    pub instance: u32,
    pub score: Option<f32>,
}

pub fn read_points(dir: &Path) -> Vec<PointRow> {
    let mut out = Vec::new();
    for b in read_table(&dir.join("points.parquet")) {
        let frame = col::<UInt32Array>(&b, "frame");
        let point = col::<UInt32Array>(&b, "point");
        let (x, y, z) = (
            col::<Float32Array>(&b, "x"),
            col::<Float32Array>(&b, "y"),
            col::<Float32Array>(&b, "z"),
        );
        let it = col::<Float32Array>(&b, "intensity");
        let label = col::<StringArray>(&b, "label");
        let inst = col::<UInt32Array>(&b, "instance");
        let score = col::<Float32Array>(&b, "score");
        for i in 0..b.num_rows() {
            out.push(PointRow {
                frame: frame.value(i),
                point: point.value(i),
                xyz: [x.value(i), y.value(i), z.value(i)],
                intensity: it.value(i),
                label: (!label.is_null(i)).then(|| label.value(i).to_string()),
                instance: inst.value(i),
                score: (!score.is_null(i)).then(|| score.value(i)),
            });
        }
    }
    out
}

#[derive(Debug, Clone, PartialEq)]
pub struct BoxRowT {
    pub frame: u32,
    pub instance: u32,
    pub label: String,
    pub num_points: u32,
    pub camera: String,
    pub xyz: [f32; 3],
    pub lwh: [f32; 3],
    pub yaw: f32,
    pub bbox: [f32; 4],
    pub score: f32,
}

pub fn read_boxes(dir: &Path) -> Vec<BoxRowT> {
    let mut out = Vec::new();
    for b in read_table(&dir.join("boxes.parquet")) {
        let f = |n| col::<Float32Array>(&b, n);
        for i in 0..b.num_rows() {
            out.push(BoxRowT {
                frame: col::<UInt32Array>(&b, "frame").value(i),
                instance: col::<UInt32Array>(&b, "instance").value(i),
                label: col::<StringArray>(&b, "label").value(i).to_string(),
                num_points: col::<UInt32Array>(&b, "num_points").value(i),
                camera: col::<StringArray>(&b, "camera").value(i).to_string(),
                xyz: [f("x").value(i), f("y").value(i), f("z").value(i)],
                lwh: [
                    f("length").value(i),
                    f("width").value(i),
                    f("height").value(i),
                ],
                yaw: f("yaw").value(i),
                bbox: [
                    f("x1").value(i),
                    f("y1").value(i),
                    f("x2").value(i),
                    f("y2").value(i),
                ],
                score: f("score").value(i),
            });
        }
    }
    out
}

#[derive(Debug, Clone, PartialEq)]
pub struct CandidateRowT {
    pub frame: u32,
    pub camera: String,
    pub label: String,
    pub score: f32,
    pub bbox: [f32; 4],
    pub fate: String,
    pub reason: Option<String>,
    pub instance: Option<u32>,
    pub num_in_box: u32,
    pub num_points: u32,
}

pub fn read_candidates(dir: &Path) -> Vec<CandidateRowT> {
    let mut out = Vec::new();
    for b in read_table(&dir.join("candidates.parquet")) {
        let f = |n| col::<Float32Array>(&b, n);
        let u = |n| col::<UInt32Array>(&b, n);
        let s = |n| col::<StringArray>(&b, n);
        for i in 0..b.num_rows() {
            out.push(CandidateRowT {
                frame: u("frame").value(i),
                camera: s("camera").value(i).to_string(),
                label: s("label").value(i).to_string(),
                score: f("score").value(i),
                bbox: [
                    f("x1").value(i),
                    f("y1").value(i),
                    f("x2").value(i),
                    f("y2").value(i),
                ],
                fate: s("fate").value(i).to_string(),
                reason: (!s("reason").is_null(i)).then(|| s("reason").value(i).to_string()),
                instance: (!u("instance").is_null(i)).then(|| u("instance").value(i)),
                num_in_box: u("num_in_box").value(i),
                num_points: u("num_points").value(i),
            });
        }
    }
    out
}

/// (frame, stamp_ns, num_points, num_labelled, num_removed)
pub fn read_frames(dir: &Path) -> Vec<(u32, i64, u32, u32, u32)> {
    let mut out = Vec::new();
    for b in read_table(&dir.join("frames.parquet")) {
        for i in 0..b.num_rows() {
            out.push((
                col::<UInt32Array>(&b, "frame").value(i),
                col::<Int64Array>(&b, "stamp_ns").value(i),
                col::<UInt32Array>(&b, "num_points").value(i),
                col::<UInt32Array>(&b, "num_labelled").value(i),
                col::<UInt32Array>(&b, "num_removed").value(i),
            ));
        }
    }
    out
}

/// A KITTI velodyne .bin as xyz + reflectance.
pub fn kitti_velodyne(id: &str) -> Vec<[f32; 4]> {
    let p = shared().join(format!("data/kitti/training/velodyne/{id}.bin"));
    std::fs::read(p)
        .unwrap()
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap());
            [f(0), f(1), f(2), f(3)]
        })
        .collect()
}

/// KITTI calib file values by key (P2, R0_rect, Tr_velo_to_cam, ...).
pub fn kitti_calib(id: &str) -> HashMap<String, Vec<f64>> {
    let p = shared().join(format!("data/kitti/training/calib/{id}.txt"));
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| {
            (
                k.trim().to_string(),
                v.split_whitespace().map(|x| x.parse().unwrap()).collect(),
            )
        })
        .collect()
}

/// rect = R0_rect · Tr_velo_to_cam · [x y z 1] and the P2 pixel of a velodyne point.
pub struct KittiCalib {
    pub p2: [[f64; 4]; 3],
    pub r0: [[f64; 3]; 3],
    pub tr: [[f64; 4]; 3],
}

impl KittiCalib {
    pub fn load(id: &str) -> Self {
        let c = kitti_calib(id);
        let m34 = |v: &[f64]| {
            [
                [v[0], v[1], v[2], v[3]],
                [v[4], v[5], v[6], v[7]],
                [v[8], v[9], v[10], v[11]],
            ]
        };
        let r = &c["R0_rect"];
        KittiCalib {
            p2: m34(&c["P2"]),
            r0: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            tr: m34(&c["Tr_velo_to_cam"]),
        }
    }
    pub fn rect(&self, p: [f64; 3]) -> [f64; 3] {
        let t = &self.tr;
        let c: Vec<f64> = (0..3)
            .map(|i| t[i][0] * p[0] + t[i][1] * p[1] + t[i][2] * p[2] + t[i][3])
            .collect();
        let r = &self.r0;
        [0, 1, 2].map(|i| r[i][0] * c[0] + r[i][1] * c[1] + r[i][2] * c[2])
    }
    /// (u, v, w) before the division.
    pub fn project(&self, p: [f64; 3]) -> [f64; 3] {
        let r = self.rect(p);
        let m = &self.p2;
        [0, 1, 2].map(|i| m[i][0] * r[0] + m[i][1] * r[1] + m[i][2] * r[2] + m[i][3])
    }
}

#[derive(Debug, Clone)]
pub struct KittiObject {
    pub kind: String,
    pub bbox: [f64; 4],
    pub hwl: [f64; 3],
    pub loc: [f64; 3],
    pub ry: f64,
}

pub fn kitti_labels(id: &str) -> Vec<KittiObject> {
    let p = shared().join(format!("data/kitti/training/label_2/{id}.txt"));
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let n = |i: usize| f[i].parse::<f64>().unwrap();
            KittiObject {
                kind: f[0].to_string(),
                bbox: [n(4), n(5), n(6), n(7)],
                hwl: [n(8), n(9), n(10)],
                loc: [n(11), n(12), n(13)],
                ry: n(14),
            }
        })
        .collect()
}

impl KittiObject {
    /// The KITTI convention of shared/README.md, in the rectified camera frame.
    pub fn contains_rect(&self, rect: [f64; 3]) -> bool {
        let d = [
            rect[0] - self.loc[0],
            rect[1] - self.loc[1],
            rect[2] - self.loc[2],
        ];
        let (s, c) = self.ry.sin_cos();
        let lx = c * d[0] - s * d[2];
        let lz = s * d[0] + c * d[2];
        let [h, w, l] = self.hwl;
        lx.abs() <= l / 2.0 && lz.abs() <= w / 2.0 && d[1] >= -h && d[1] <= 0.0
    }
    pub fn group(&self) -> Option<&'static str> {
        match self.kind.as_str() {
            "Car" | "Van" | "Truck" | "Tram" => Some("vehicle"),
            "Pedestrian" | "Person_sitting" => Some("pedestrian"),
            "Cyclist" => Some("cyclist"),
            _ => None,
        }
    }
}

pub fn pred_group(label: &str) -> Option<&'static str> {
    match label {
        "car" | "truck" | "bus" | "train" => Some("vehicle"),
        "person" => Some("pedestrian"),
        "bicycle" | "motorcycle" => Some("cyclist"),
        _ => None,
    }
}

/// Point-level precision/recall counts of one KITTI frame: (true positives, labelled, GT points).
/// Only points that project into the image count; Misc and DontCare points are ignored.
pub fn kitti_point_counts(
    id: &str,
    rows: &[&PointRow],
    width: f64,
    height: f64,
) -> (u64, u64, u64) {
    let calib = KittiCalib::load(id);
    let objs = kitti_labels(id);
    let (mut tp, mut labelled, mut gt) = (0, 0, 0);
    for r in rows {
        let p = [r.xyz[0] as f64, r.xyz[1] as f64, r.xyz[2] as f64];
        let [u, v, w] = calib.project(p);
        if w.is_nan() || w <= 0.0 {
            continue;
        }
        let (u, v) = (u / w, v / w);
        if !(u >= 0.0 && u < width && v >= 0.0 && v < height) {
            continue;
        }
        let rect = calib.rect(p);
        let inside: Vec<&KittiObject> = objs
            .iter()
            .filter(|o| o.kind != "DontCare" && o.contains_rect(rect))
            .collect();
        if inside.iter().any(|o| o.kind == "Misc") {
            continue;
        }
        if inside.is_empty()
            && objs.iter().any(|o| {
                o.kind == "DontCare"
                    && u >= o.bbox[0]
                    && u <= o.bbox[2]
                    && v >= o.bbox[1]
                    && v <= o.bbox[3]
            })
        {
            continue;
        }
        let gt_groups: Vec<&str> = inside.iter().filter_map(|o| o.group()).collect();
        let is_gt = !gt_groups.is_empty();
        if is_gt {
            gt += 1;
        }
        if let Some(label) = &r.label {
            labelled += 1;
            let right = gt_groups
                .iter()
                .any(|g| pred_group(label) == Some(*g) || (*g == "cyclist" && label == "person"));
            if right {
                tp += 1;
            }
        }
    }
    (tp, labelled, gt)
}

pub mod service;

/// A process-unique counter for file names.
pub fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::SeqCst) * 1000 + std::process::id() as u64 % 1000
}

/// `quality` and `flags` of every box of a dataset, by (frame, instance).
pub fn read_quality(ds: &Path) -> HashMap<(u32, u32), (f32, String)> {
    let mut out = std::collections::HashMap::new();
    for b in read_table(&ds.join("boxes.parquet")) {
        let c = |n: &str| b.column_by_name(n).unwrap().clone();
        let (frame, inst, q, flags) = (c("frame"), c("instance"), c("quality"), c("flags"));
        let frame = frame.as_any().downcast_ref::<UInt32Array>().unwrap();
        let inst = inst.as_any().downcast_ref::<UInt32Array>().unwrap();
        let q = q.as_any().downcast_ref::<Float32Array>().unwrap();
        let flags = flags.as_any().downcast_ref::<StringArray>().unwrap();
        for i in 0..b.num_rows() {
            out.insert(
                (frame.value(i), inst.value(i)),
                (q.value(i), flags.value(i).to_string()),
            );
        }
    }
    out
}

/// A point inside an oriented box (centre, l w h, yaw), written here again so that the tests
/// do not check the pipeline with its own geometry.
pub fn in_box(c: [f32; 3], lwh: [f32; 3], yaw: f32, p: [f32; 3]) -> bool {
    let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
    let along = yaw.cos() * dx + yaw.sin() * dy;
    let across = -yaw.sin() * dx + yaw.cos() * dy;
    along.abs() <= lwh[0] / 2.0
        && across.abs() <= lwh[1] / 2.0
        && (p[2] - c[2]).abs() <= lwh[2] / 2.0
}

/// The two boxes of frame 0 nearest the LiDAR, nearest first: what the review tests change
/// and delete.
pub fn nearest_two(boxes: &[BoxRowT]) -> (&BoxRowT, &BoxRowT) {
    let mut f0: Vec<_> = boxes.iter().filter(|b| b.frame == 0).collect();
    f0.sort_by(|a, b| {
        a.xyz[0]
            .hypot(a.xyz[1])
            .total_cmp(&b.xyz[0].hypot(b.xyz[1]))
    });
    assert!(f0.len() >= 2, "frame 0 has two boxes: {f0:?}");
    (f0[0], f0[1])
}

/// Where a reviewer would add a box of `size` to `frame`: on the unlabelled point ahead (6 to
/// 30 m, in a forward camera's view, 0.3 to 2 m up) whose box holds the most points, 5 m from
/// every box.
pub fn free_spot(points: &[PointRow], boxes: &[BoxRowT], frame: u32, size: [f32; 3]) -> [f32; 3] {
    let p: Vec<&PointRow> = points.iter().filter(|p| p.frame == frame).collect();
    let far = |c: [f32; 3]| {
        boxes
            .iter()
            .filter(|b| b.frame == frame)
            .all(|b| (b.xyz[0] - c[0]).hypot(b.xyz[1] - c[1]) > 5.0)
    };
    let near: Vec<[f32; 3]> = p
        .iter()
        .filter(|q| q.xyz[0] > 4.0 && q.xyz[0] < 32.0)
        .map(|q| q.xyz)
        .collect();
    // Every 5th candidate: the best of a few hundred is spot enough.
    p.iter()
        .filter(|q| q.instance == 0 && q.xyz[0] > 6.0 && q.xyz[0] < 30.0)
        .filter(|q| q.xyz[1].abs() < 0.5 * q.xyz[0])
        // Above the ground (the KITTI LiDAR is 1.73 m up): something standing, not the road.
        .filter(|q| q.xyz[2] > 0.3 && q.xyz[2] < 2.0)
        .map(|q| q.xyz)
        .filter(|&c| far(c))
        .step_by(5)
        .max_by_key(|&c| near.iter().filter(|q| in_box(c, size, 0.0, **q)).count())
        .expect("an unlabelled point in view")
}
