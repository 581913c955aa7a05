//! Scoring a labelled dataset against ground truth: KITTI `label_2` files or a nuScenes
//! `sample_info.json`. Point level: precision, recall and F1 per class group over the points
//! that project into a camera image, counts summed over frames. Box level: every ground-truth
//! object with at least [`MIN_POINTS`] points in view is matched to the predicted box of its
//! group with the best bird's-eye-view IoU (rotated rectangles).
//!
//! The class groups and the ignore rules are those of `shared/dataset-contract.md`.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, Float32Array, LargeStringArray, RecordBatch, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use serde::Serialize;

use crate::dataset::read::read_candidates;
use crate::dataset::CandidateRow;
use crate::detect::kitti::{self, Affine, KittiCalib, KittiError};

/// Ground-truth objects with fewer points in view are not counted at box level.
pub const MIN_POINTS: usize = 10;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error("cannot read {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{0}")]
    Mismatch(String),
}

fn read_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Read {
        path: path.into(),
        message: e.to_string(),
    }
}

fn format_err(path: &Path, message: impl Into<String>) -> EvalError {
    EvalError::Format {
        path: path.into(),
        message: message.into(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    Vehicle,
    Pedestrian,
    Cyclist,
}

pub const GROUPS: [Group; 3] = [Group::Vehicle, Group::Pedestrian, Group::Cyclist];

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Group::Vehicle => "vehicle",
            Group::Pedestrian => "pedestrian",
            Group::Cyclist => "cyclist",
        }
    }
}

/// The group of a predicted COCO name; any other name is never right.
pub fn pred_group(label: &str) -> Option<Group> {
    match label {
        "car" | "truck" | "bus" | "train" => Some(Group::Vehicle),
        "person" => Some(Group::Pedestrian),
        "bicycle" | "motorcycle" => Some(Group::Cyclist),
        _ => None,
    }
}

/// Whether a prediction of `label` is right on a ground-truth object of `gt`: its own group,
/// or `person` on a cyclist, because detectors box the rider.
pub fn label_fits(label: &str, gt: Group) -> bool {
    pred_group(label) == Some(gt) || (gt == Group::Cyclist && label == "person")
}

/// What a ground-truth box means for scoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// An object of a group: its points should carry that group's label.
    Object(Group),
    /// Neither right nor wrong (KITTI Misc, nuScenes boxes of other categories).
    Ignore,
    /// Like no box at all: a label there is wrong (nuScenes barriers and traffic cones).
    Background,
}

pub fn kitti_role(kind: &str) -> Role {
    match kind {
        "Car" | "Van" | "Truck" | "Tram" => Role::Object(Group::Vehicle),
        "Pedestrian" | "Person_sitting" => Role::Object(Group::Pedestrian),
        "Cyclist" => Role::Object(Group::Cyclist),
        _ => Role::Ignore,
    }
}

pub fn nuscenes_role(category: Option<&str>) -> Role {
    match category {
        Some("car" | "truck" | "bus" | "trailer" | "construction_vehicle") => {
            Role::Object(Group::Vehicle)
        }
        Some("pedestrian") => Role::Object(Group::Pedestrian),
        Some("bicycle" | "motorcycle") => Role::Object(Group::Cyclist),
        Some("barrier" | "traffic_cone") => Role::Background,
        _ => Role::Ignore,
    }
}

/// A gravity-aligned box in the LiDAR frame: geometric centre, extents along the heading,
/// across it and along +z, heading counter-clockwise about +z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Obb {
    pub center: [f64; 3],
    pub lwh: [f64; 3],
    pub yaw: f64,
}

impl Obb {
    /// The four ground-plane corners, counter-clockwise.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.lwh[0] / 2.0, self.lwh[1] / 2.0);
        [(hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)].map(|(u, v)| {
            [
                self.center[0] + u * c - v * s,
                self.center[1] + u * s + v * c,
            ]
        })
    }

    /// Inside test, boundaries included: `R_z(-yaw) (p - centre)` within the half extents.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy, dz) = (
            p[0] - self.center[0],
            p[1] - self.center[1],
            p[2] - self.center[2],
        );
        (dx * c + dy * s).abs() <= self.lwh[0] / 2.0
            && (-dx * s + dy * c).abs() <= self.lwh[1] / 2.0
            && dz.abs() <= self.lwh[2] / 2.0
    }
}

fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f64>()
        / 2.0
}

/// Intersection of two convex polygons, both counter-clockwise (Sutherland–Hodgman).
pub fn convex_intersection(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = subject.to_vec();
    let n = clip.len();
    for i in 0..n {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % n]);
        // > 0: left of the edge a→b, i.e. inside a counter-clockwise polygon.
        let side = |p: [f64; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

/// Area of the intersection of two boxes' ground-plane rectangles.
pub fn bev_intersection(a: &Obb, b: &Obb) -> f64 {
    let poly = convex_intersection(&a.corners(), &b.corners());
    if poly.len() < 3 {
        0.0
    } else {
        polygon_area(&poly).max(0.0)
    }
}

/// Bird's-eye-view IoU of two rotated rectangles.
pub fn bev_iou(a: &Obb, b: &Obb) -> f64 {
    let inter = bev_intersection(a, b);
    let union = a.lwh[0] * a.lwh[1] + b.lwh[0] * b.lwh[1] - inter;
    if union <= 0.0 {
        0.0
    } else {
        (inter / union).clamp(0.0, 1.0)
    }
}

/// 3D IoU of two gravity-aligned boxes: ground-plane intersection times z overlap.
pub fn iou_3d(a: &Obb, b: &Obb) -> f64 {
    let z0 = (a.center[2] - a.lwh[2] / 2.0).max(b.center[2] - b.lwh[2] / 2.0);
    let z1 = (a.center[2] + a.lwh[2] / 2.0).min(b.center[2] + b.lwh[2] / 2.0);
    let inter = bev_intersection(a, b) * (z1 - z0).max(0.0);
    let vol = |o: &Obb| o.lwh[0] * o.lwh[1] * o.lwh[2];
    let union = vol(a) + vol(b) - inter;
    if union <= 0.0 {
        0.0
    } else {
        (inter / union).clamp(0.0, 1.0)
    }
}

/// |a − b| modulo π, in [0, π/2]: front and back of a box are rarely observable.
pub fn yaw_error(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::PI);
    d.min(std::f64::consts::PI - d)
}

/// Where a ground-truth box is, for the inside test.
#[derive(Debug, Clone)]
pub enum Region {
    /// A KITTI label tested in rectified camera coordinates, as KITTI defines it.
    Kitti {
        rect_from_lidar: Affine,
        object: kitti::KittiObject,
    },
    /// A box in the LiDAR frame (nuScenes).
    Lidar(Obb),
}

#[derive(Debug, Clone)]
pub struct GtObject {
    /// The dataset's own class name (KITTI type, nuScenes category).
    pub name: String,
    pub role: Role,
    pub region: Region,
    /// The box in the LiDAR frame, for IoU.
    pub lidar_box: Obb,
}

impl GtObject {
    /// The 2D box of the annotation, where the dataset has one.
    pub fn bbox2d(&self) -> Option<[f64; 4]> {
        match &self.region {
            Region::Kitti { object, .. } => Some(object.bbox),
            Region::Lidar(_) => None,
        }
    }

    pub fn contains(&self, p: [f64; 3]) -> bool {
        match &self.region {
            Region::Kitti {
                rect_from_lidar,
                object,
            } => object.contains_rect(kitti::apply(rect_from_lidar, p)),
            Region::Lidar(b) => b.contains(p),
        }
    }
}

/// A camera of the ground truth: a point is in view when it projects into the image.
#[derive(Debug, Clone)]
pub struct GtCamera {
    pub name: String,
    /// LiDAR → `(u·w, v·w, w)`.
    pub image_from_lidar: Affine,
    pub width: f64,
    pub height: f64,
}

impl GtCamera {
    /// The pixel of a point, if it is in front of the camera and inside the image.
    pub fn pixel(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let [a, b, w] = kitti::apply(&self.image_from_lidar, p);
        if w.is_nan() || w <= 0.0 {
            return None;
        }
        let (u, v) = (a / w, b / w);
        (u >= 0.0 && u < self.width && v >= 0.0 && v < self.height).then_some([u, v])
    }
}

/// The ground truth of one frame.
#[derive(Debug, Clone)]
pub struct FrameGt {
    pub id: String,
    pub objects: Vec<GtObject>,
    pub cameras: Vec<GtCamera>,
    /// KITTI DontCare 2D boxes, in the pixels of `cameras[0]`.
    pub dont_care: Vec<[f64; 4]>,
}

fn image_size(path: &Path) -> Result<(f64, f64), EvalError> {
    let (w, h) = image::image_dimensions(path).map_err(|e| read_err(path, e))?;
    Ok((w as f64, h as f64))
}

/// KITTI ground truth of `ids` under `dir` (`calib/`, `label_2/`, `image_2/`).
pub fn kitti_ground_truth(dir: &Path, ids: &[String]) -> Result<Vec<FrameGt>, EvalError> {
    ids.iter()
        .map(|id| {
            let calib = KittiCalib::read(&dir.join("calib").join(format!("{id}.txt")))?;
            let labels = kitti::read_labels(&dir.join("label_2").join(format!("{id}.txt")))?;
            let (width, height) = image_size(&dir.join("image_2").join(format!("{id}.png")))?;
            let rect = calib.rect_from_velo();
            let lidar_from_rect = kitti::invert(&rect).ok_or_else(|| {
                format_err(
                    &dir.join("calib").join(format!("{id}.txt")),
                    "R0_rect · Tr_velo_to_cam is singular",
                )
            })?;
            let mut objects = Vec::new();
            let mut dont_care = Vec::new();
            for o in labels {
                if o.kind == "DontCare" {
                    dont_care.push(o.bbox);
                    continue;
                }
                let [h, w, l] = o.hwl;
                // `loc` is the bottom centre; the camera y axis points down.
                let c = kitti::apply(&lidar_from_rect, [o.loc[0], o.loc[1] - h / 2.0, o.loc[2]]);
                let (s, co) = o.rotation_y.sin_cos();
                // The length axis is R_y(ry)·x̂ = (cos ry, 0, −sin ry) in camera coordinates.
                let tip = kitti::apply(
                    &lidar_from_rect,
                    [o.loc[0] + co, o.loc[1] - h / 2.0, o.loc[2] - s],
                );
                let yaw = (tip[1] - c[1]).atan2(tip[0] - c[0]);
                objects.push(GtObject {
                    name: o.kind.clone(),
                    role: kitti_role(&o.kind),
                    lidar_box: Obb {
                        center: c,
                        lwh: [l, w, h],
                        yaw,
                    },
                    region: Region::Kitti {
                        rect_from_lidar: rect,
                        object: o,
                    },
                });
            }
            Ok(FrameGt {
                id: id.clone(),
                objects,
                cameras: vec![GtCamera {
                    name: "image_2".into(),
                    image_from_lidar: calib.image_from_velo(),
                    width,
                    height,
                }],
                dont_care,
            })
        })
        .collect()
}

fn json_f64s(v: &serde_json::Value, n: usize) -> Option<Vec<f64>> {
    let a = v.as_array()?;
    let out: Option<Vec<f64>> = a.iter().map(serde_json::Value::as_f64).collect();
    out.filter(|o| o.len() == n && o.iter().all(|x| x.is_finite()))
}

fn json_matrix(v: &serde_json::Value, rows: usize, cols: usize) -> Option<Vec<Vec<f64>>> {
    let a = v.as_array()?;
    if a.len() != rows {
        return None;
    }
    a.iter().map(|r| json_f64s(r, cols)).collect()
}

/// The nuScenes keyframe of an mmdetection3d info record written as JSON
/// (`shared/data/nuscenes/sample_info.json`); the camera JPEGs beside it give the image sizes.
pub fn nuscenes_ground_truth(path: &Path) -> Result<Vec<FrameGt>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| read_err(path, e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format_err(path, e.to_string()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let images = v["images"]
        .as_object()
        .ok_or_else(|| format_err(path, "no 'images' object"))?;
    let mut cameras = Vec::new();
    for (name, cam) in images {
        let bad = |what: &str| format_err(path, format!("images.{name}: {what}"));
        let k = json_matrix(&cam["cam2img"], 3, 3).ok_or_else(|| bad("cam2img is not 3x3"))?;
        let t = json_matrix(&cam["lidar2cam"], 4, 4).ok_or_else(|| bad("lidar2cam is not 4x4"))?;
        let img = cam["img_path"].as_str().ok_or_else(|| bad("no img_path"))?;
        let (width, height) = image_size(&dir.join(img))?;
        let mut m = [[0.0; 4]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, val) in row.iter_mut().enumerate() {
                *val = (0..3).map(|q| k[i][q] * t[q][j]).sum();
            }
        }
        cameras.push(GtCamera {
            name: name.clone(),
            image_from_lidar: m,
            width,
            height,
        });
    }
    let categories: BTreeMap<i64, String> = v["metainfo"]["categories"]
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, i)| Some((i.as_i64()?, k.clone())))
                .collect()
        })
        .unwrap_or_default();
    let instances = v["instances"]
        .as_array()
        .ok_or_else(|| format_err(path, "no 'instances' array"))?;
    let mut objects = Vec::new();
    for (i, inst) in instances.iter().enumerate() {
        let b = json_f64s(&inst["bbox_3d"], 7)
            .ok_or_else(|| format_err(path, format!("instances[{i}].bbox_3d is not 7 numbers")))?;
        let label = inst["bbox_label_3d"].as_i64().unwrap_or(-1);
        let category = categories.get(&label).map(String::as_str);
        let obb = Obb {
            center: [b[0], b[1], b[2]],
            lwh: [b[3], b[4], b[5]],
            yaw: b[6],
        };
        objects.push(GtObject {
            name: category.unwrap_or("other").to_string(),
            role: nuscenes_role(category),
            region: Region::Lidar(obb),
            lidar_box: obb,
        });
    }
    Ok(vec![FrameGt {
        id: v["token"].as_str().unwrap_or("nuscenes").to_string(),
        objects,
        cameras,
        dont_care: Vec::new(),
    }])
}

/// A predicted box as stored in `boxes.parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct PredBox {
    pub instance: u32,
    pub label: String,
    pub obb: Obb,
    /// The box's quality judgement, when the dataset is lidarlabel's and has one.
    pub judged: Option<Judged>,
}

/// A box's detector score and quality (`crate::quality`), with the model's inputs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Judged {
    pub score: f32,
    pub quality: f32,
    pub flags: String,
    pub features: [f64; crate::fusion::quality::NUM_FEATURES],
}

/// One frame of a labelled dataset: every point with its label, and the boxes.
#[derive(Debug, Clone, Default)]
pub struct PredFrame {
    pub xyz: Vec<[f32; 3]>,
    /// Per point: index into `labels`, or `u32::MAX` when unlabelled.
    pub label: Vec<u32>,
    /// Per point: the instance (0 = none).
    pub instance: Vec<u32>,
    pub labels: Vec<String>,
    pub boxes: Vec<PredBox>,
    /// The frame's 2D boxes and their fates (`candidates.parquet`, when the dataset has it).
    pub candidates: Vec<CandidateRow>,
}

fn batches(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>, EvalError> {
    let f = File::open(path).map_err(|e| read_err(path, e))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| read_err(path, e))?;
    let schema = b.parquet_schema();
    let mut idx = Vec::new();
    for c in columns {
        let i = (0..schema.num_columns())
            .find(|&i| schema.column(i).name() == *c)
            .ok_or_else(|| format_err(path, format!("no column '{c}'")))?;
        idx.push(i);
    }
    let mask = ProjectionMask::leaves(schema, idx);
    b.with_projection(mask)
        .build()
        .map_err(|e| read_err(path, e))?
        .map(|r| r.map_err(|e| read_err(path, e)))
        .collect()
}

fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, EvalError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| {
            format_err(
                path,
                format!(
                    "column '{name}' is {:?}, not the contract's type",
                    b.column_by_name(name).map(|c| c.data_type().clone())
                ),
            )
        })
}

/// A string column as utf8 or large_utf8 (the contract accepts both).
fn strings(b: &RecordBatch, name: &str, path: &Path) -> Result<Vec<Option<String>>, EvalError> {
    let c = b
        .column_by_name(name)
        .ok_or_else(|| format_err(path, format!("no column '{name}'")))?;
    if let Some(s) = c.as_any().downcast_ref::<StringArray>() {
        return Ok((0..s.len())
            .map(|i| (!s.is_null(i)).then(|| s.value(i).to_string()))
            .collect());
    }
    if let Some(s) = c.as_any().downcast_ref::<LargeStringArray>() {
        return Ok((0..s.len())
            .map(|i| (!s.is_null(i)).then(|| s.value(i).to_string()))
            .collect());
    }
    Err(format_err(
        path,
        format!("column '{name}' is {:?}, not utf8", c.data_type()),
    ))
}

/// Reads a dataset directory (`points.parquet`, `boxes.parquet`, `frames.parquet`).
pub fn read_dataset(dir: &Path) -> Result<Vec<PredFrame>, EvalError> {
    let fpath = dir.join("frames.parquet");
    let mut nframes = 0usize;
    for b in batches(&fpath, &["frame"])? {
        let f = column::<UInt32Array>(&b, "frame", &fpath)?;
        for i in 0..f.len() {
            nframes = nframes.max(f.value(i) as usize + 1);
        }
    }
    let mut frames: Vec<PredFrame> = vec![PredFrame::default(); nframes];
    let mut names: Vec<BTreeMap<String, u32>> = vec![BTreeMap::new(); nframes];
    let ppath = dir.join("points.parquet");
    for b in batches(&ppath, &["frame", "x", "y", "z", "label", "instance"])? {
        let f = column::<UInt32Array>(&b, "frame", &ppath)?;
        let inst = column::<UInt32Array>(&b, "instance", &ppath)?;
        let x = column::<Float32Array>(&b, "x", &ppath)?;
        let y = column::<Float32Array>(&b, "y", &ppath)?;
        let z = column::<Float32Array>(&b, "z", &ppath)?;
        let label = strings(&b, "label", &ppath)?;
        for (i, l) in label.into_iter().enumerate() {
            let fi = f.value(i) as usize;
            let Some(frame) = frames.get_mut(fi) else {
                return Err(format_err(
                    &ppath,
                    format!("frame {fi} is not in frames.parquet ({nframes} frames)"),
                ));
            };
            frame.xyz.push([x.value(i), y.value(i), z.value(i)]);
            frame.instance.push(inst.value(i));
            frame.label.push(match l {
                None => u32::MAX,
                Some(l) => {
                    let n = names[fi].len() as u32;
                    let id = *names[fi].entry(l.clone()).or_insert(n);
                    if id == n {
                        frame.labels.push(l);
                    }
                    id
                }
            });
        }
    }
    let bpath = dir.join("boxes.parquet");
    let cols = [
        "frame", "instance", "label", "x", "y", "z", "length", "width", "height", "yaw",
    ];
    for b in batches(&bpath, &cols)? {
        let f = column::<UInt32Array>(&b, "frame", &bpath)?;
        let inst = column::<UInt32Array>(&b, "instance", &bpath)?;
        let label = strings(&b, "label", &bpath)?;
        let g = |n: &str| column::<Float32Array>(&b, n, &bpath);
        let (x, y, z) = (g("x")?, g("y")?, g("z")?);
        let (l, w, h, yaw) = (g("length")?, g("width")?, g("height")?, g("yaw")?);
        for (i, lab) in label.into_iter().enumerate() {
            let fi = f.value(i) as usize;
            let frame = frames.get_mut(fi).ok_or_else(|| {
                format_err(&bpath, format!("frame {fi} is not in frames.parquet"))
            })?;
            frame.boxes.push(PredBox {
                instance: inst.value(i),
                label: lab.unwrap_or_default(),
                obb: Obb {
                    center: [x.value(i) as f64, y.value(i) as f64, z.value(i) as f64],
                    lwh: [l.value(i) as f64, w.value(i) as f64, h.value(i) as f64],
                    yaw: yaw.value(i) as f64,
                },
                judged: None,
            });
        }
    }
    // lidarlabel's own datasets carry a quality per box (`crate::quality`).
    let has_quality = batches(&bpath, &["quality"]).is_ok();
    if has_quality {
        let rows =
            crate::dataset::read::read_boxes(dir).map_err(|e| format_err(dir, e.to_string()))?;
        for r in rows {
            let Some(b) = frames
                .get_mut(r.frame as usize)
                .and_then(|f| f.boxes.iter_mut().find(|b| b.instance == r.instance))
            else {
                continue;
            };
            b.judged = Some(Judged {
                score: r.score,
                quality: r.quality,
                flags: r.flags.clone(),
                features: crate::fusion::quality::features(&crate::fusion::quality::BoxFacts {
                    label: &r.label,
                    score: r.score,
                    box3d: r.box3d(),
                    num_points: r.num_points,
                    evidence: r.evidence,
                }),
            });
        }
    }
    if dir.join("candidates.parquet").exists() {
        for c in read_candidates(dir).map_err(|e| format_err(dir, e.to_string()))? {
            let fi = c.frame as usize;
            let frame = frames.get_mut(fi).ok_or_else(|| {
                format_err(
                    dir,
                    format!("candidates.parquet: frame {fi} is not in frames.parquet"),
                )
            })?;
            frame.candidates.push(c);
        }
    }
    Ok(frames)
}

/// Point-level counts and scores of one group (or of all together).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PointScore {
    /// Points labelled as the group (scored points only).
    pub labelled: u64,
    /// Ground-truth points of the group.
    pub gt: u64,
    /// Points labelled as the group inside a ground-truth box of the group.
    pub correct: u64,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f1: Option<f64>,
}

impl PointScore {
    fn finish(&mut self) {
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        self.precision = ratio(self.correct, self.labelled);
        self.recall = ratio(self.correct, self.gt);
        self.f1 = match (self.precision, self.recall) {
            (Some(p), Some(r)) if p + r > 0.0 => Some(2.0 * p * r / (p + r)),
            (Some(_), Some(_)) => Some(0.0),
            // Nothing labelled and nothing to find is perfect; either alone is not.
            _ if self.gt == 0 && self.labelled == 0 => None,
            _ => Some(0.0),
        };
    }
}

/// How one ground-truth object was matched.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectMatch {
    pub frame: u32,
    pub frame_id: String,
    pub name: String,
    pub group: Group,
    pub points_in_view: usize,
    /// Best BEV IoU over the predicted boxes of its group (0 without any).
    pub bev_iou: f64,
    /// 3D IoU of that best box.
    pub iou_3d: f64,
    /// Distance between the centres, m (when a box matched at BEV IoU > 0).
    pub centre_error_m: Option<f64>,
    pub yaw_error_deg: Option<f64>,
    /// The matched predicted box (frame-local instance id).
    pub instance: Option<u32>,
    /// The ground-truth box in the LiDAR frame.
    pub gt_box: Obb,
    /// The ground-truth 2D box (KITTI: in image 2), x1 y1 x2 y2.
    pub gt_bbox2d: Option<[f64; 4]>,
    /// The matched predicted box.
    pub pred_box: Option<Obb>,
    /// The run's 2D box that best overlaps the ground-truth 2D box (IoU ≥ 0.3), and what
    /// became of it: why an object was missed (`candidates.parquet`; KITTI only).
    pub box2d: Option<Box2dFate>,
}

/// A 2D box of the run and its fate, as matched to a ground-truth object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Box2dFate {
    pub label: String,
    pub score: f32,
    pub iou_2d: f64,
    pub fate: String,
    pub reason: Option<String>,
    pub instance: Option<u32>,
}

/// 2D IoU at which a run's 2D box is taken as a ground-truth object's.
const BOX2D_IOU: f64 = 0.3;

fn iou_2d(a: &[f64; 4], b: &[f32; 4]) -> f64 {
    let b = b.map(f64::from);
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f64; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(&b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// The candidate that best overlaps `gt` in 2D (on the object's camera: KITTI's one camera).
fn box2d_fate(candidates: &[CandidateRow], gt: Option<[f64; 4]>) -> Option<Box2dFate> {
    let gt = gt?;
    candidates
        .iter()
        .map(|c| (iou_2d(&gt, &c.bbox), c))
        .filter(|(iou, _)| *iou >= BOX2D_IOU)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(iou, c)| Box2dFate {
            label: c.label.clone(),
            score: c.score,
            iou_2d: iou,
            fate: c.fate.clone(),
            reason: c.reason.clone(),
            instance: c.instance,
        })
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoxScores {
    /// Ground-truth objects with at least `MIN_POINTS` points in view.
    pub gt_objects: usize,
    pub predicted: usize,
    /// Predicted boxes that match a ground-truth object of their group at BEV IoU ≥ 0.25.
    pub predicted_correct: usize,
    /// Predicted boxes neither right nor wrong: most of their points in view are ignored
    /// (in Misc / other-category boxes, or only in a DontCare region), or they overlap an
    /// ignored box at BEV IoU ≥ 0.25.
    pub predicted_ignored: usize,
    pub recall_bev_50: Option<f64>,
    pub recall_bev_25: Option<f64>,
    pub recall_3d_50: Option<f64>,
    pub mean_bev_iou: Option<f64>,
    /// predicted_correct / (predicted − predicted_ignored).
    pub precision: Option<f64>,
    /// Medians over the objects matched at BEV IoU ≥ 0.25.
    pub median_centre_error_m: Option<f64>,
    pub median_yaw_error_deg: Option<f64>,
    pub objects: Vec<ObjectMatch>,
}

/// Box-level figures of one class group.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GroupBoxScores {
    pub gt_objects: usize,
    /// Ground-truth objects matched at BEV IoU ≥ 0.5.
    pub matched_bev_50: usize,
    pub recall_bev_50: Option<f64>,
    pub mean_bev_iou: Option<f64>,
    /// Predicted boxes of the group (by the group their label claims, or matched).
    pub predicted: usize,
    pub predicted_correct: usize,
    pub predicted_ignored: usize,
    pub precision: Option<f64>,
}

/// What one predicted box was judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Matches a ground-truth object of its group at BEV IoU ≥ [`MATCH_IOU`].
    Correct,
    /// On what the ground truth leaves out: counts neither way.
    Ignored,
    /// A false positive.
    Wrong,
}

/// How one predicted box was judged.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PredMatch {
    pub frame: u32,
    pub frame_id: String,
    pub instance: u32,
    pub label: String,
    /// The group it is scored in: the one it matched, else the one its label claims.
    pub group: Option<Group>,
    /// Best BEV IoU with a ground-truth object its label fits (0 without any).
    pub bev_iou: f64,
    pub verdict: Verdict,
    /// Its score and quality, when the dataset has them.
    pub judged: Option<Judged>,
}

impl PredMatch {
    /// What the quality score predicts: a box on a ground-truth object at BEV IoU ≥ 0.5.
    pub fn matches_50(&self) -> bool {
        self.bev_iou >= 0.5
    }
}

/// How well the boxes' `quality` predicts a match (BEV IoU ≥ 0.5), over the boxes that are
/// not ignored.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityScores {
    pub boxes: usize,
    pub matched_bev_50: usize,
    /// ROC AUC of `quality`, and of the detector's `score`, for a match.
    pub auc_quality: Option<f64>,
    pub auc_score: Option<f64>,
    /// Five bins of (about) equal count by ascending quality.
    pub bins: Vec<QualityBin>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityBin {
    pub min_quality: f64,
    pub max_quality: f64,
    pub boxes: usize,
    pub matched_bev_50: usize,
    pub share: f64,
    pub mean_quality: f64,
}

/// The reliability of `(quality, matched)` pairs: AUC and `nbins` bins of equal count.
pub fn quality_scores(q: &[(f64, f64, bool)], nbins: usize) -> QualityScores {
    let quality: Vec<f64> = q.iter().map(|x| x.0).collect();
    let score: Vec<f64> = q.iter().map(|x| x.1).collect();
    let y: Vec<bool> = q.iter().map(|x| x.2).collect();
    let mut order: Vec<usize> = (0..q.len()).collect();
    order.sort_by(|&a, &b| quality[a].total_cmp(&quality[b]));
    let mut bins = Vec::new();
    let n = q.len();
    for k in 0..nbins.min(n) {
        let idx = &order[k * n / nbins.min(n)..(k + 1) * n / nbins.min(n)];
        let m = idx.iter().filter(|&&i| y[i]).count();
        bins.push(QualityBin {
            min_quality: quality[idx[0]],
            max_quality: quality[idx[idx.len() - 1]],
            boxes: idx.len(),
            matched_bev_50: m,
            share: m as f64 / idx.len() as f64,
            mean_quality: idx.iter().map(|&i| quality[i]).sum::<f64>() / idx.len() as f64,
        });
    }
    QualityScores {
        boxes: n,
        matched_bev_50: y.iter().filter(|v| **v).count(),
        auc_quality: crate::fusion::quality::auc(&quality, &y),
        auc_score: crate::fusion::quality::auc(&score, &y),
        bins,
    }
}

/// The counts of one frame, so that frames can be pooled in other ways (leave one out).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameScore {
    pub frame: u32,
    pub frame_id: String,
    /// vehicle, pedestrian, cyclist and all: labelled, gt and correct counts.
    pub points: BTreeMap<String, PointScore>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub frames: usize,
    /// vehicle, pedestrian, cyclist and all.
    pub points: BTreeMap<String, PointScore>,
    pub boxes: BoxScores,
    /// Box figures per class group.
    pub box_groups: BTreeMap<String, GroupBoxScores>,
    /// Every predicted box and its verdict.
    pub predictions: Vec<PredMatch>,
    /// How well `quality` predicts a match, when every box has one.
    pub quality: Option<QualityScores>,
    /// Point counts per frame.
    pub per_frame: Vec<FrameScore>,
    /// The run's 2D boxes by fate: `object`, `second_detection`, `rejected: REASON`
    /// (empty without `candidates.parquet`).
    pub candidates: BTreeMap<String, usize>,
    /// The ground-truth objects missed at BEV IoU 0.5, by the fate of their 2D box
    /// (`no 2D box` when no run box overlaps theirs; KITTI only).
    pub missed: BTreeMap<String, usize>,
}

/// A candidate's fate as one word: `object`, `second_detection`, `rejected: REASON`.
fn fate_key(fate: &str, reason: Option<&str>) -> String {
    match reason {
        Some(r) => format!("{fate}: {r}"),
        None => fate.to_string(),
    }
}

/// BEV IoU at which a predicted box counts as matching (box precision, errors).
pub const MATCH_IOU: f64 = 0.25;

/// Scores predicted frames against ground-truth frames (frame i against `gt[i]`).
pub fn evaluate(pred: &[PredFrame], gt: &[FrameGt]) -> Result<EvalReport, EvalError> {
    if pred.len() != gt.len() {
        return Err(EvalError::Mismatch(format!(
            "the dataset has {} frame(s) but the ground truth {} ({})",
            pred.len(),
            gt.len(),
            gt.iter()
                .map(|g| g.id.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let mut groups: BTreeMap<Group, PointScore> =
        GROUPS.iter().map(|g| (*g, PointScore::default())).collect();
    let mut all = PointScore::default();
    let mut objects = Vec::new();
    let mut predictions = Vec::new();
    let mut per_frame = Vec::new();
    let (mut predicted, mut predicted_correct, mut predicted_ignored) = (0, 0, 0);
    for (fi, (pf, g)) in pred.iter().zip(gt).enumerate() {
        let before: Vec<PointScore> = GROUPS
            .iter()
            .map(|gr| groups[gr].clone())
            .chain([all.clone()])
            .collect();
        let mut in_view = vec![0usize; g.objects.len()];
        // Per instance: (scored points, ignored points), for the box precision.
        let mut inst_points: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
        let mut inside: Vec<usize> = Vec::new();
        for (pi, p) in pf.xyz.iter().enumerate() {
            let p = [p[0] as f64, p[1] as f64, p[2] as f64];
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                continue;
            }
            let pixels: Vec<Option<[f64; 2]>> = g.cameras.iter().map(|c| c.pixel(p)).collect();
            if pixels.iter().all(Option::is_none) {
                continue;
            }
            inside.clear();
            inside.extend((0..g.objects.len()).filter(|&k| g.objects[k].contains(p)));
            for &k in &inside {
                in_view[k] += 1;
            }
            let inst = pf.instance.get(pi).copied().unwrap_or(0);
            if inside.iter().any(|&k| g.objects[k].role == Role::Ignore) {
                if inst > 0 {
                    inst_points.entry(inst).or_default().1 += 1;
                }
                continue;
            }
            let in_dont_care = || {
                pixels[0].is_some_and(|[u, v]| {
                    g.dont_care
                        .iter()
                        .any(|b| u >= b[0] && u <= b[2] && v >= b[1] && v <= b[3])
                })
            };
            let gt_groups: Vec<Group> = inside
                .iter()
                .filter_map(|&k| match g.objects[k].role {
                    Role::Object(gr) => Some(gr),
                    _ => None,
                })
                .collect();
            if gt_groups.is_empty() && in_dont_care() {
                if inst > 0 {
                    inst_points.entry(inst).or_default().1 += 1;
                }
                continue;
            }
            if inst > 0 {
                inst_points.entry(inst).or_default().0 += 1;
            }
            let label = pf
                .label
                .get(pi)
                .and_then(|&l| pf.labels.get(l as usize))
                .map(String::as_str);
            // The group the label claims here: `person` on a cyclist claims the cyclist.
            let claimed = label.and_then(|l| {
                if l == "person" && gt_groups.contains(&Group::Cyclist) {
                    Some(Group::Cyclist)
                } else {
                    pred_group(l)
                }
            });
            for gr in &gt_groups {
                if let Some(s) = groups.get_mut(gr) {
                    s.gt += 1;
                }
            }
            if !gt_groups.is_empty() {
                all.gt += 1;
            }
            if label.is_some() {
                all.labelled += 1;
                if claimed.is_some_and(|c| gt_groups.contains(&c)) {
                    all.correct += 1;
                }
            }
            if let Some(c) = claimed {
                let s = groups.get_mut(&c).expect("every group has a score");
                s.labelled += 1;
                if gt_groups.contains(&c) {
                    s.correct += 1;
                }
            }
        }

        // Box level.
        for (k, o) in g.objects.iter().enumerate() {
            let Role::Object(group) = o.role else {
                continue;
            };
            if in_view[k] < MIN_POINTS {
                continue;
            }
            let best = pf
                .boxes
                .iter()
                .filter(|b| label_fits(&b.label, group))
                .map(|b| (bev_iou(&o.lidar_box, &b.obb), b))
                .max_by(|a, b| a.0.total_cmp(&b.0));
            let m = match best {
                Some((iou, b)) if iou > 0.0 => {
                    let c = &o.lidar_box.center;
                    let d = (0..3)
                        .map(|i| (b.obb.center[i] - c[i]).powi(2))
                        .sum::<f64>();
                    ObjectMatch {
                        frame: fi as u32,
                        frame_id: g.id.clone(),
                        name: o.name.clone(),
                        group,
                        points_in_view: in_view[k],
                        bev_iou: iou,
                        iou_3d: iou_3d(&o.lidar_box, &b.obb),
                        centre_error_m: Some(d.sqrt()),
                        yaw_error_deg: Some(yaw_error(b.obb.yaw, o.lidar_box.yaw).to_degrees()),
                        instance: Some(b.instance),
                        gt_box: o.lidar_box,
                        gt_bbox2d: o.bbox2d(),
                        pred_box: Some(b.obb),
                        box2d: box2d_fate(&pf.candidates, o.bbox2d()),
                    }
                }
                _ => ObjectMatch {
                    frame: fi as u32,
                    frame_id: g.id.clone(),
                    name: o.name.clone(),
                    group,
                    points_in_view: in_view[k],
                    bev_iou: 0.0,
                    iou_3d: 0.0,
                    centre_error_m: None,
                    yaw_error_deg: None,
                    instance: None,
                    gt_box: o.lidar_box,
                    gt_bbox2d: o.bbox2d(),
                    pred_box: None,
                    box2d: box2d_fate(&pf.candidates, o.bbox2d()),
                },
            };
            objects.push(m);
        }
        let mut frame_points = BTreeMap::new();
        for (k, name) in GROUPS.iter().map(|g| g.name()).chain(["all"]).enumerate() {
            let now = if k < GROUPS.len() {
                &groups[&GROUPS[k]]
            } else {
                &all
            };
            let mut d = PointScore {
                labelled: now.labelled - before[k].labelled,
                gt: now.gt - before[k].gt,
                correct: now.correct - before[k].correct,
                ..Default::default()
            };
            d.finish();
            frame_points.insert(name.to_string(), d);
        }
        per_frame.push(FrameScore {
            frame: fi as u32,
            frame_id: g.id.clone(),
            points: frame_points,
        });
        for b in &pf.boxes {
            predicted += 1;
            // The best object its label fits (any IoU), for the verdict and its group.
            let best = g
                .objects
                .iter()
                .filter_map(|o| match o.role {
                    Role::Object(gr) if label_fits(&b.label, gr) => {
                        Some((bev_iou(&o.lidar_box, &b.obb), gr))
                    }
                    _ => None,
                })
                .max_by(|a, b| a.0.total_cmp(&b.0));
            let mut m = PredMatch {
                frame: fi as u32,
                frame_id: g.id.clone(),
                instance: b.instance,
                label: b.label.clone(),
                group: pred_group(&b.label),
                bev_iou: best.map_or(0.0, |x| x.0),
                verdict: Verdict::Wrong,
                judged: b.judged.clone(),
            };
            if let Some((iou, gr)) = best.filter(|x| x.0 >= MATCH_IOU) {
                predicted_correct += 1;
                m.group = Some(gr);
                m.bev_iou = iou;
                m.verdict = Verdict::Correct;
                predictions.push(m);
                continue;
            }
            // A box on what the ground truth leaves out (most of its points in ignored
            // boxes or DontCare regions, or over an ignored box) is neither right nor wrong.
            let on_ignored = g
                .objects
                .iter()
                .any(|o| o.role == Role::Ignore && bev_iou(&o.lidar_box, &b.obb) >= MATCH_IOU);
            let (scored, ignored) = inst_points.get(&b.instance).copied().unwrap_or((0, 0));
            if on_ignored || ignored > scored {
                predicted_ignored += 1;
                m.verdict = Verdict::Ignored;
            }
            predictions.push(m);
        }
    }
    let mut points = BTreeMap::new();
    for (g, mut s) in groups {
        s.finish();
        points.insert(g.name().to_string(), s);
    }
    all.finish();
    points.insert("all".to_string(), all);

    let n = objects.len();
    let frac = |f: &dyn Fn(&ObjectMatch) -> bool| {
        (n > 0).then(|| objects.iter().filter(|o| f(o)).count() as f64 / n as f64)
    };
    let matched: Vec<&ObjectMatch> = objects.iter().filter(|o| o.bev_iou >= MATCH_IOU).collect();
    let scored = predicted - predicted_ignored;
    let boxes = BoxScores {
        gt_objects: n,
        predicted,
        predicted_correct,
        predicted_ignored,
        recall_bev_50: frac(&|o| o.bev_iou >= 0.5),
        recall_bev_25: frac(&|o| o.bev_iou >= MATCH_IOU),
        recall_3d_50: frac(&|o| o.iou_3d >= 0.5),
        mean_bev_iou: (n > 0).then(|| objects.iter().map(|o| o.bev_iou).sum::<f64>() / n as f64),
        precision: (scored > 0).then(|| predicted_correct as f64 / scored as f64),
        median_centre_error_m: crate::run::pipeline::median(
            matched.iter().filter_map(|o| o.centre_error_m).collect(),
        ),
        median_yaw_error_deg: crate::run::pipeline::median(
            matched.iter().filter_map(|o| o.yaw_error_deg).collect(),
        ),
        objects,
    };
    let mut box_groups = BTreeMap::new();
    for gr in GROUPS {
        let objs: Vec<&ObjectMatch> = boxes.objects.iter().filter(|o| o.group == gr).collect();
        let preds: Vec<&PredMatch> = predictions.iter().filter(|p| p.group == Some(gr)).collect();
        let n = objs.len();
        let count = |v: Verdict| preds.iter().filter(|p| p.verdict == v).count();
        let (correct, ignored) = (count(Verdict::Correct), count(Verdict::Ignored));
        let matched = objs.iter().filter(|o| o.bev_iou >= 0.5).count();
        let scored = preds.len() - ignored;
        box_groups.insert(
            gr.name().to_string(),
            GroupBoxScores {
                gt_objects: n,
                matched_bev_50: matched,
                recall_bev_50: (n > 0).then(|| matched as f64 / n as f64),
                mean_bev_iou: (n > 0)
                    .then(|| objs.iter().map(|o| o.bev_iou).sum::<f64>() / n as f64),
                predicted: preds.len(),
                predicted_correct: correct,
                predicted_ignored: ignored,
                precision: (scored > 0).then(|| correct as f64 / scored as f64),
            },
        );
    }
    let mut candidates = BTreeMap::new();
    for c in pred.iter().flat_map(|f| &f.candidates) {
        *candidates
            .entry(fate_key(&c.fate, c.reason.as_deref()))
            .or_insert(0) += 1;
    }
    let mut missed = BTreeMap::new();
    if !candidates.is_empty() {
        for o in boxes.objects.iter().filter(|o| o.bev_iou < 0.5) {
            let key = match (&o.box2d, o.gt_bbox2d) {
                (Some(b), _) => fate_key(&b.fate, b.reason.as_deref()),
                (None, Some(_)) => "no 2D box".to_string(),
                (None, None) => continue,
            };
            *missed.entry(key).or_insert(0) += 1;
        }
    }
    let judged: Option<Vec<(f64, f64, bool)>> = predictions
        .iter()
        .filter(|p| p.verdict != Verdict::Ignored)
        .map(|p| {
            p.judged
                .as_ref()
                .map(|j| (j.quality as f64, j.score as f64, p.matches_50()))
        })
        .collect();
    let quality = judged
        .filter(|j| !j.is_empty())
        .map(|j| quality_scores(&j, 5));
    Ok(EvalReport {
        frames: pred.len(),
        points,
        boxes,
        box_groups,
        quality,
        predictions,
        per_frame,
        candidates,
        missed,
    })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) => format!("{x:.digits$}"),
        None => "-".into(),
    }
}

impl EvalReport {
    /// The report as a plain-text table.
    pub fn table(&self) -> String {
        let mut s = format!("{} frame(s)\n", self.frames);
        s += "points      labelled      gt  correct  precision  recall     F1\n";
        for name in ["vehicle", "pedestrian", "cyclist", "all"] {
            if let Some(p) = self.points.get(name) {
                s += &format!(
                    "{:<10} {:>9} {:>7} {:>8} {:>10} {:>7} {:>6}\n",
                    name,
                    p.labelled,
                    p.gt,
                    p.correct,
                    fmt(p.precision, 3),
                    fmt(p.recall, 3),
                    fmt(p.f1, 3)
                );
            }
        }
        let b = &self.boxes;
        s += &format!(
            "boxes       {} GT objects (>= {MIN_POINTS} points in view), {} predicted ({} correct, {} ignored)\n",
            b.gt_objects, b.predicted, b.predicted_correct, b.predicted_ignored
        );
        s += &format!(
            "  recall BEV@0.5 {}  BEV@0.25 {}  3D@0.5 {}  mean BEV IoU {}  precision {}\n",
            fmt(b.recall_bev_50, 3),
            fmt(b.recall_bev_25, 3),
            fmt(b.recall_3d_50, 3),
            fmt(b.mean_bev_iou, 3),
            fmt(b.precision, 3)
        );
        s += &format!(
            "  median centre error {} m, median yaw error {} deg\n",
            fmt(b.median_centre_error_m, 2),
            fmt(b.median_yaw_error_deg, 1)
        );
        let counts = |m: &BTreeMap<String, usize>| {
            m.iter()
                .map(|(k, n)| format!("{n} {k}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if !self.candidates.is_empty() {
            let n: usize = self.candidates.values().sum();
            s += &format!("2D boxes    {n}: {}\n", counts(&self.candidates));
        }
        if !self.missed.is_empty() {
            let n: usize = self.missed.values().sum();
            s += &format!(
                "  {n} GT objects below BEV IoU 0.5, by their 2D box: {}\n",
                counts(&self.missed)
            );
        }
        if let Some(q) = &self.quality {
            s += &format!(
                "quality     {} boxes, {} at BEV IoU >= 0.5; ROC AUC of quality {}, of the detector score {}\n",
                q.boxes,
                q.matched_bev_50,
                fmt(q.auc_quality, 3),
                fmt(q.auc_score, 3)
            );
            for bin in &q.bins {
                s += &format!(
                    "  quality {:.2}-{:.2}: {:>3} boxes, {:>3} matched ({:.2})\n",
                    bin.min_quality, bin.max_quality, bin.boxes, bin.matched_bev_50, bin.share
                );
            }
        }
        for o in &b.objects {
            let fate = o.box2d.as_ref().map_or(String::new(), |f| {
                format!("  2D box: {}", fate_key(&f.fate, f.reason.as_deref()))
            });
            s += &format!(
                "  frame {} ({}) {:<12} {:>5} pts  BEV IoU {:.3}  3D IoU {:.3}  centre {} m  yaw {} deg{fate}\n",
                o.frame,
                o.frame_id,
                o.name,
                o.points_in_view,
                o.bev_iou,
                o.iou_3d,
                fmt(o.centre_error_m, 2),
                fmt(o.yaw_error_deg, 1)
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obb(x: f64, y: f64, l: f64, w: f64, yaw: f64) -> Obb {
        Obb {
            center: [x, y, 0.0],
            lwh: [l, w, 1.0],
            yaw,
        }
    }

    #[test]
    fn bev_iou_of_hand_computed_pairs() {
        // Two 2×2 squares shifted by 1 m: intersection 2, union 6.
        let a = obb(0.0, 0.0, 2.0, 2.0, 0.0);
        let b = obb(1.0, 0.0, 2.0, 2.0, 0.0);
        assert!((bev_iou(&a, &b) - 1.0 / 3.0).abs() < 1e-12);
        // A square and itself turned by 45°: the intersection is a regular octagon of
        // area 8(√2 − 1); the union is 8 minus that.
        let c = obb(0.0, 0.0, 2.0, 2.0, std::f64::consts::FRAC_PI_4);
        let oct = 8.0 * (2f64.sqrt() - 1.0);
        assert!((bev_iou(&a, &c) - oct / (8.0 - oct)).abs() < 1e-12);
        // Heading is undirected for IoU: yaw and yaw + π are the same rectangle.
        let d = obb(0.3, 0.2, 4.0, 1.5, 0.4);
        let e = obb(0.3, 0.2, 4.0, 1.5, 0.4 + std::f64::consts::PI);
        assert!((bev_iou(&d, &e) - 1.0).abs() < 1e-12);
        // Disjoint.
        assert_eq!(bev_iou(&a, &obb(5.0, 0.0, 2.0, 2.0, 0.3)), 0.0);
        // A box inside another: area ratio.
        assert!(
            (bev_iou(&obb(0.0, 0.0, 4.0, 2.0, 0.0), &obb(0.5, 0.0, 2.0, 1.0, 0.0)) - 0.25).abs()
                < 1e-12
        );
    }

    #[test]
    fn iou_3d_multiplies_in_the_z_overlap() {
        let a = Obb {
            center: [0.0, 0.0, 0.0],
            lwh: [2.0, 2.0, 2.0],
            yaw: 0.0,
        };
        let mut b = a;
        b.center = [1.0, 0.0, 1.0];
        // Intersection 2 (BEV) × 1 (z) = 2; union 8 + 8 − 2 = 14.
        assert!((iou_3d(&a, &b) - 2.0 / 14.0).abs() < 1e-12);
        assert!((iou_3d(&a, &a) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn yaw_error_is_modulo_half_a_turn() {
        use std::f64::consts::PI;
        assert!((yaw_error(0.1, PI + 0.1)).abs() < 1e-12);
        assert!((yaw_error(0.0, PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert!((yaw_error(-0.1, 0.1) - 0.2).abs() < 1e-12);
        assert!((yaw_error(3.1, -3.1) - (2.0 * PI - 6.2)).abs() < 1e-9);
    }

    #[test]
    fn groups_follow_the_contract() {
        assert!(label_fits("person", Group::Cyclist));
        assert!(label_fits("bicycle", Group::Cyclist));
        assert!(!label_fits("person", Group::Vehicle));
        assert!(!label_fits("traffic light", Group::Vehicle));
        assert_eq!(nuscenes_role(Some("barrier")), Role::Background);
        assert_eq!(nuscenes_role(None), Role::Ignore);
        assert_eq!(kitti_role("Misc"), Role::Ignore);
        assert_eq!(kitti_role("Van"), Role::Object(Group::Vehicle));
    }
}
