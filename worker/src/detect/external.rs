//! 2D boxes from outside the run, in place of the detector (the paper stored its boxes to
//! decouple detection from fusion): a sidecar file of boxes per image stamp (JSON or Parquet,
//! `schemas/detections.schema.json`), which `lidarlabel run --write-detections` writes with
//! every box the detector made, or the bag's own `vision_msgs/msg/Detection2DArray` topics.
//!
//! Boxes are matched to a camera's image by the image's header stamp, exactly (a detector node
//! stamps its array with the header of the image it saw). They are in the pixels of the image
//! the detector saw; they are taken as they are (no threshold, no NMS), only the classes of
//! `detector.classes` are kept, as the detector would.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{FixedSizeListBuilder, Float32Builder};
use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, UInt16Type, UInt32Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use crate::config::DetectionsConfig;
use crate::detect::Detection;
use crate::input::bag::Bag;
use crate::input::msgs::{self, Header};
use crate::plan::CameraPlan;

pub const DETECTION2D_ARRAY: &str = "vision_msgs/msg/Detection2DArray";

#[derive(Debug, thiserror::Error)]
pub enum ExternalError {
    #[error("cannot read detections {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("detections {path}: entry {index}: {message}")]
    Entry {
        path: PathBuf,
        index: usize,
        message: String,
    },
    #[error("Detection2DArray topic {topic}: message {index}: {message}")]
    Message {
        topic: String,
        index: usize,
        message: String,
    },
    #[error("detections.topics: {0}")]
    Topics(String),
    #[error("cannot write detections {path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error(transparent)]
    Bag(#[from] crate::input::bag::BagError),
}

// vision_msgs/msg/Detection2DArray (vision_msgs 4.x, ROS 2 Humble), fields in definition
// order: what CDR decoding needs. The export's encoder (export/mcap_out.rs) mirrors these.
#[derive(Debug, Clone, Deserialize)]
pub struct Point2D {
    pub x: f64,
    pub y: f64,
}
#[derive(Debug, Clone, Deserialize)]
pub struct Pose2D {
    pub position: Point2D,
    pub theta: f64,
}
#[derive(Debug, Clone, Deserialize)]
pub struct BoundingBox2D {
    pub center: Pose2D,
    pub size_x: f64,
    pub size_y: f64,
}
#[derive(Debug, Clone, Deserialize)]
pub struct ObjectHypothesis {
    pub class_id: String,
    pub score: f64,
}
#[derive(Debug, Clone, Deserialize)]
struct Point {
    _x: f64,
    _y: f64,
    _z: f64,
}
#[derive(Debug, Clone, Deserialize)]
struct Quaternion {
    _x: f64,
    _y: f64,
    _z: f64,
    _w: f64,
}
#[derive(Debug, Clone, Deserialize)]
struct Pose {
    _position: Point,
    _orientation: Quaternion,
}
/// `float64[36]`: serde derives arrays up to 32 only; a fixed CDR array is its elements in a
/// row, so 32 + 4 reads the same bytes.
#[derive(Debug, Clone, Deserialize)]
struct Covariance {
    _a: [f64; 32],
    _b: [f64; 4],
}
#[derive(Debug, Clone, Deserialize)]
struct PoseWithCovariance {
    _pose: Pose,
    _covariance: Covariance,
}
#[derive(Debug, Clone, Deserialize)]
pub struct ObjectHypothesisWithPose {
    pub hypothesis: ObjectHypothesis,
    _pose: PoseWithCovariance,
}
#[derive(Debug, Clone, Deserialize)]
pub struct Detection2D {
    // CDR is positional: the fields nobody reads are decoded to keep the layout.
    _header: Header,
    pub results: Vec<ObjectHypothesisWithPose>,
    pub bbox: BoundingBox2D,
    _id: String,
}
#[derive(Debug, Clone, Deserialize)]
pub struct Detection2DArray {
    pub header: Header,
    pub detections: Vec<Detection2D>,
}

/// One box of a sidecar file (`schemas/detections.schema.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SidecarEntry {
    /// Image topic (or camera name) of the image.
    pub camera: String,
    /// Header stamp of the image.
    pub stamp_ns: i64,
    /// x1, y1, x2, y2 in pixels of the image the detector saw.
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    /// Class name.
    pub class: String,
    pub score: f32,
}

/// A class as an entry gives it: a name or an index into the run's class names.
#[derive(Debug, Clone)]
enum ClassRef {
    Name(String),
    Id(i64),
}

/// An entry as read, before it is checked against the run's cameras and classes.
#[derive(Debug)]
struct RawEntry {
    camera: Option<String>,
    stamp_ns: Option<i64>,
    bbox: Option<Vec<Option<f64>>>,
    class: Option<ClassRef>,
    score: Option<f64>,
}

/// The cameras and classes boxes are checked against.
struct Checker<'a> {
    cameras: &'a [CameraPlan],
    stamps: Vec<HashSet<i64>>,
    class_names: &'a [String],
    keep: Vec<bool>,
}

impl<'a> Checker<'a> {
    fn new(cameras: &'a [CameraPlan], class_names: &'a [String], keep: &[String]) -> Self {
        Checker {
            cameras,
            stamps: cameras
                .iter()
                .map(|c| c.stamps.iter().copied().collect())
                .collect(),
            class_names,
            keep: class_names.iter().map(|n| keep.contains(n)).collect(),
        }
    }

    fn camera(&self, key: &str) -> Result<usize, String> {
        self.cameras
            .iter()
            .position(|c| c.topic == key || c.name == key)
            .ok_or_else(|| {
                format!(
                    "unknown camera '{key}' (the run's cameras: {})",
                    self.cameras
                        .iter()
                        .map(|c| c.topic.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
    }

    fn class(&self, c: &ClassRef) -> Result<usize, String> {
        match c {
            ClassRef::Name(n) => match self.class_names.iter().position(|x| x == n) {
                Some(i) => Ok(i),
                // A numeric class_id string (Detection2D carries strings) is an index.
                None => match n.trim().parse::<i64>() {
                    Ok(i) => self.class(&ClassRef::Id(i)),
                    Err(_) => Err(format!(
                        "unknown class '{n}' (not one of the run's {} class names; set detector.class_names)",
                        self.class_names.len()
                    )),
                },
            },
            ClassRef::Id(i) => usize::try_from(*i)
                .ok()
                .filter(|i| *i < self.class_names.len())
                .ok_or_else(|| {
                    format!(
                        "class id {i} is not in 0..{} (the run's class names)",
                        self.class_names.len()
                    )
                }),
        }
    }

    /// A checked detection of camera `cam`, clipped to its image; `None` when its class is
    /// not one the run keeps.
    fn detection(
        &self,
        cam: usize,
        stamp_ns: i64,
        bbox: &[Option<f64>],
        class: &ClassRef,
        score: f64,
    ) -> Result<Option<Detection>, String> {
        let c = &self.cameras[cam];
        if !self.stamps[cam].contains(&stamp_ns) {
            return Err(format!(
                "camera {} has no image stamped {stamp_ns}",
                c.topic
            ));
        }
        let b: Vec<f64> = bbox.iter().map(|v| v.unwrap_or(f64::NAN)).collect();
        if b.len() != 4 || b.iter().any(|v| !v.is_finite()) || b[2] <= b[0] || b[3] <= b[1] {
            return Err(format!(
                "box {bbox:?} is not [x1, y1, x2, y2] of finite numbers with x1 < x2 and y1 < y2"
            ));
        }
        let (w, h) = (c.model.width as f32, c.model.height as f32);
        let clipped = [
            (b[0] as f32).clamp(0.0, w),
            (b[1] as f32).clamp(0.0, h),
            (b[2] as f32).clamp(0.0, w),
            (b[3] as f32).clamp(0.0, h),
        ];
        if clipped[2] <= clipped[0] || clipped[3] <= clipped[1] {
            return Err(format!(
                "box {b:?} lies outside the {}x{} image",
                c.model.width, c.model.height
            ));
        }
        if !(0.0..=1.0).contains(&score) {
            return Err(format!("score {score} is not a number in [0, 1]"));
        }
        let class_id = self.class(class)?;
        Ok(self.keep[class_id].then_some(Detection {
            class_id,
            score: score as f32,
            bbox: clipped,
        }))
    }
}

/// The boxes of a run from a sidecar file or Detection2DArray topics, per (camera, stamp).
#[derive(Debug, Clone, Default)]
pub struct ExternalBoxes {
    boxes: HashMap<(usize, i64), Vec<Detection>>,
    /// What the boxes came from, for the summary and the log.
    pub source: String,
    /// Per camera of the run, the Detection2DArray topic its boxes came from.
    pub topics: Vec<String>,
}

impl ExternalBoxes {
    /// Loads the boxes `cfg` names (a file or topics; not kitti_label2) for `cameras`.
    pub fn load(
        cfg: &DetectionsConfig,
        bag: &Bag,
        cameras: &[CameraPlan],
        class_names: &[String],
        keep: &[String],
    ) -> Result<Self, ExternalError> {
        let checker = Checker::new(cameras, class_names, keep);
        match (&cfg.file, &cfg.topics) {
            (Some(path), _) => Self::from_file(path, &checker),
            (None, Some(map)) => Self::from_topics(bag, map, &checker),
            (None, None) => Err(ExternalError::Topics("no file and no topics".into())),
        }
    }

    /// The boxes of camera `camera`'s image stamped `stamp_ns`, in file or message order.
    pub fn get(&self, camera: usize, stamp_ns: i64) -> Vec<Detection> {
        self.boxes
            .get(&(camera, stamp_ns))
            .cloned()
            .unwrap_or_default()
    }

    fn from_file(path: &Path, checker: &Checker<'_>) -> Result<Self, ExternalError> {
        let read = |message: String| ExternalError::Read {
            path: path.to_path_buf(),
            message,
        };
        let entries = match extension(path) {
            Some(Format::Json) => {
                let text = std::fs::read_to_string(path).map_err(|e| read(e.to_string()))?;
                read_json(&text).map_err(read)?
            }
            Some(Format::Parquet) => read_parquet(path).map_err(read)?,
            None => return Err(read("the name ends in neither .json nor .parquet".into())),
        };
        let mut out = ExternalBoxes {
            source: format!("file: {}", path.display()),
            ..Default::default()
        };
        for (index, e) in entries.into_iter().enumerate() {
            let entry_err = |what: &str, message: String| ExternalError::Entry {
                path: path.to_path_buf(),
                index,
                message: if what.is_empty() {
                    message
                } else {
                    format!("{what}: {message}")
                },
            };
            let missing = |field: &str| entry_err("", format!("{field} is missing or not valid"));
            let camera = e.camera.ok_or_else(|| missing("camera"))?;
            let stamp_ns = e.stamp_ns.ok_or_else(|| missing("stamp_ns (an integer)"))?;
            let what = format!("camera {camera}, stamp {stamp_ns}");
            let bbox = e.bbox.ok_or_else(|| missing("box"))?;
            let class = e.class.ok_or_else(|| missing("class (a name or an id)"))?;
            let score = e.score.unwrap_or(f64::NAN);
            let cam = checker.camera(&camera).map_err(|m| entry_err(&what, m))?;
            if let Some(d) = checker
                .detection(cam, stamp_ns, &bbox, &class, score)
                .map_err(|m| entry_err(&what, m))?
            {
                out.boxes.entry((cam, stamp_ns)).or_default().push(d);
            }
        }
        Ok(out)
    }

    fn from_topics(
        bag: &Bag,
        map: &BTreeMap<String, String>,
        checker: &Checker<'_>,
    ) -> Result<Self, ExternalError> {
        let det_topics: Vec<String> = bag
            .topics()?
            .into_iter()
            .filter(|t| t.type_name == DETECTION2D_ARRAY)
            .map(|t| t.name)
            .collect();
        let cams = checker.cameras;
        let topics_err = ExternalError::Topics;
        if det_topics.is_empty() {
            return Err(topics_err(format!(
                "the bag has no {DETECTION2D_ARRAY} topic"
            )));
        }
        // Explicit pairs are checked before the bag is read.
        let mut chosen: Vec<Option<String>> = vec![None; cams.len()];
        for (key, topic) in map {
            let c = checker.camera(key).map_err(topics_err)?;
            if !det_topics.contains(topic) {
                return Err(topics_err(format!(
                    "{topic} (for {key}) is not a {DETECTION2D_ARRAY} topic of the bag ({})",
                    det_topics.join(", ")
                )));
            }
            chosen[c] = Some(topic.clone());
        }
        let wanted: HashSet<String> = if map.is_empty() {
            det_topics.iter().cloned().collect()
        } else {
            chosen.iter().flatten().cloned().collect()
        };
        let mut msgs_of: BTreeMap<String, Vec<Detection2DArray>> = BTreeMap::new();
        let mut counts: HashMap<String, usize> = HashMap::new();
        bag.read(&wanted, |m| -> Result<(), ExternalError> {
            let index = counts.entry(m.topic.to_string()).or_default();
            *index += 1;
            let a = msgs::decode::<Detection2DArray>("vision_msgs/msg/Detection2DArray", m.data)
                .map_err(|e| ExternalError::Message {
                    topic: m.topic.to_string(),
                    index: *index - 1,
                    message: e.to_string(),
                })?;
            msgs_of.entry(m.topic.to_string()).or_default().push(a);
            Ok(())
        })?;
        if map.is_empty() {
            // Pairing by convention: the topic whose arrays carry the image's frame_id, else
            // the one in the image topic's namespace.
            let frame_ids: BTreeMap<&str, BTreeSet<&str>> = msgs_of
                .iter()
                .map(|(t, v)| {
                    (
                        t.as_str(),
                        v.iter().map(|a| a.header.frame_id.as_str()).collect(),
                    )
                })
                .collect();
            for (c, cam) in cams.iter().enumerate() {
                let by_frame: Vec<&str> = frame_ids
                    .iter()
                    .filter(|(_, ids)| ids.len() == 1 && ids.contains(cam.frame_id.as_str()))
                    .map(|(t, _)| *t)
                    .collect();
                let ns = namespace(&cam.topic);
                let by_ns: Vec<&str> = det_topics
                    .iter()
                    .filter(|t| namespace(t) == ns)
                    .map(String::as_str)
                    .collect();
                chosen[c] = match (by_frame.as_slice(), by_ns.as_slice()) {
                    ([one], _) => Some(one.to_string()),
                    ([], [one]) => Some(one.to_string()),
                    ([], []) => None,
                    (many, _) if !many.is_empty() => {
                        return Err(topics_err(format!(
                            "camera {} (frame_id {}) matches several topics ({}); map them in detections.topics",
                            cam.topic,
                            cam.frame_id,
                            many.join(", ")
                        )))
                    }
                    (_, many) => {
                        return Err(topics_err(format!(
                            "camera {} matches several topics in its namespace ({}); map them in detections.topics",
                            cam.topic,
                            many.join(", ")
                        )))
                    }
                };
            }
        }
        let mut out = ExternalBoxes {
            source: String::new(),
            ..Default::default()
        };
        for (c, (cam, topic)) in cams.iter().zip(&chosen).enumerate() {
            let Some(topic) = topic else {
                return Err(topics_err(format!(
                    "camera {} (frame_id {}) has no {DETECTION2D_ARRAY} topic (the bag's: {}); pair them in detections.topics",
                    cam.topic,
                    cam.frame_id,
                    det_topics.join(", ")
                )));
            };
            let mut unmatched = 0usize;
            for (index, a) in msgs_of.get(topic).into_iter().flatten().enumerate() {
                let stamp = a.header.stamp.to_ns();
                if !checker.stamps[c].contains(&stamp) {
                    unmatched += 1;
                    continue;
                }
                let msg_err = |message: String| ExternalError::Message {
                    topic: topic.clone(),
                    index,
                    message,
                };
                for (j, d) in a.detections.iter().enumerate() {
                    let best = d
                        .results
                        .iter()
                        .max_by(|x, y| x.hypothesis.score.total_cmp(&y.hypothesis.score))
                        .ok_or_else(|| msg_err(format!("detection {j} has no results")))?;
                    if d.bbox.center.theta.abs() > 1e-6 {
                        return Err(msg_err(format!(
                            "detection {j}: rotated boxes (theta {}) are not supported",
                            d.bbox.center.theta
                        )));
                    }
                    let (cx, cy) = (d.bbox.center.position.x, d.bbox.center.position.y);
                    let (hw, hh) = (d.bbox.size_x / 2.0, d.bbox.size_y / 2.0);
                    let bbox = [Some(cx - hw), Some(cy - hh), Some(cx + hw), Some(cy + hh)];
                    let class = ClassRef::Name(best.hypothesis.class_id.clone());
                    if let Some(det) = checker
                        .detection(c, stamp, &bbox, &class, best.hypothesis.score)
                        .map_err(|m| msg_err(format!("detection {j}: {m}")))?
                    {
                        out.boxes.entry((c, stamp)).or_default().push(det);
                    }
                }
            }
            if unmatched > 0 {
                tracing::warn!(
                    "{topic}: {unmatched} Detection2DArray message(s) match no image stamp of {}",
                    cam.topic
                );
            }
            out.topics.push(topic.clone());
        }
        out.source = format!(
            "topics: {}",
            cams.iter()
                .zip(&out.topics)
                .map(|(c, t)| format!("{} <- {t}", c.topic))
                .collect::<Vec<_>>()
                .join(", ")
        );
        Ok(out)
    }
}

/// `/ns/image_raw`, `/ns/image_raw/compressed` → `/ns`; `/ns/detections` → `/ns`.
fn namespace(topic: &str) -> &str {
    let t = topic.strip_suffix("/compressed").unwrap_or(topic);
    match t.rfind('/') {
        Some(i) => &t[..i],
        None => "",
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Json,
    Parquet,
}

fn extension(path: &Path) -> Option<Format> {
    match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
        "json" => Some(Format::Json),
        "parquet" => Some(Format::Parquet),
        _ => None,
    }
}

fn read_json(text: &str) -> Result<Vec<RawEntry>, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let list = v
        .get("detections")
        .and_then(|d| d.as_array())
        .ok_or("expected an object with a \"detections\" array")?;
    if let Some(extra) = v
        .as_object()
        .and_then(|o| o.keys().find(|k| *k != "detections" && *k != "source"))
    {
        return Err(format!("unknown top-level field \"{extra}\""));
    }
    list.iter()
        .enumerate()
        .map(|(i, e)| {
            let o = e
                .as_object()
                .ok_or_else(|| format!("entry {i}: not an object"))?;
            if let Some(k) = o
                .keys()
                .find(|k| !["camera", "stamp_ns", "box", "class", "score"].contains(&k.as_str()))
            {
                return Err(format!("entry {i}: unknown field \"{k}\""));
            }
            Ok(RawEntry {
                camera: o.get("camera").and_then(|c| c.as_str()).map(String::from),
                stamp_ns: o.get("stamp_ns").and_then(|s| s.as_i64()),
                bbox: o
                    .get("box")
                    .and_then(|b| b.as_array())
                    .map(|b| b.iter().map(|x| x.as_f64()).collect()),
                class: match o.get("class") {
                    Some(serde_json::Value::String(s)) => Some(ClassRef::Name(s.clone())),
                    Some(n) => n.as_i64().map(ClassRef::Id),
                    None => None,
                },
                score: o.get("score").and_then(|s| s.as_f64()),
            })
        })
        .collect()
}

/// Float values of a Float32/Float64 array, `None` for nulls.
fn floats(a: &dyn Array) -> Option<Vec<Option<f64>>> {
    if let Some(f) = a.as_primitive_opt::<Float32Type>() {
        return Some(f.iter().map(|v| v.map(f64::from)).collect());
    }
    a.as_primitive_opt::<Float64Type>()
        .map(|f| f.iter().collect())
}

fn ints(a: &dyn Array) -> Option<Vec<Option<i64>>> {
    macro_rules! try_int {
        ($t:ty) => {
            if let Some(f) = a.as_primitive_opt::<$t>() {
                return Some(f.iter().map(|v| v.map(i64::from)).collect());
            }
        };
    }
    try_int!(Int64Type);
    try_int!(Int32Type);
    try_int!(UInt32Type);
    try_int!(UInt16Type);
    try_int!(UInt8Type);
    None
}

fn strings(a: &dyn Array) -> Option<Vec<Option<String>>> {
    if let Some(s) = a.as_string_opt::<i32>() {
        return Some(s.iter().map(|v| v.map(String::from)).collect());
    }
    a.as_string_opt::<i64>()
        .map(|s| s.iter().map(|v| v.map(String::from)).collect())
}

fn read_parquet(path: &Path) -> Result<Vec<RawEntry>, String> {
    let f = File::open(path).map_err(|e| e.to_string())?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| e.to_string())?
        .build()
        .map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| e.to_string())?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| format!("no column '{name}'"))
        };
        let bad = |name: &str, t: &DataType| format!("column '{name}' has type {t}");
        let cam = col("camera")?;
        let camera = strings(cam.as_ref()).ok_or_else(|| bad("camera", cam.data_type()))?;
        let st = col("stamp_ns")?;
        let stamp = ints(st.as_ref()).ok_or_else(|| bad("stamp_ns", st.data_type()))?;
        let sc = col("score")?;
        let score = floats(sc.as_ref()).ok_or_else(|| bad("score", sc.data_type()))?;
        let cl = col("class")?;
        let class: Vec<Option<ClassRef>> = if let Some(s) = strings(cl.as_ref()) {
            s.into_iter().map(|v| v.map(ClassRef::Name)).collect()
        } else if let Some(i) = ints(cl.as_ref()) {
            i.into_iter().map(|v| v.map(ClassRef::Id)).collect()
        } else {
            return Err(bad("class", cl.data_type()));
        };
        let bx = col("box")?;
        let list_values = |i: usize| -> Option<ArrayRef> {
            if bx.is_null(i) {
                return None;
            }
            if let Some(l) = bx.as_fixed_size_list_opt() {
                Some(l.value(i))
            } else if let Some(l) = bx.as_list_opt::<i32>() {
                Some(l.value(i))
            } else {
                bx.as_list_opt::<i64>().map(|l| l.value(i))
            }
        };
        if !matches!(
            bx.data_type(),
            DataType::FixedSizeList(..) | DataType::List(_) | DataType::LargeList(_)
        ) {
            return Err(bad("box", bx.data_type()));
        }
        for i in 0..batch.num_rows() {
            let bbox = match list_values(i) {
                Some(v) => Some(floats(v.as_ref()).ok_or_else(|| bad("box", bx.data_type()))?),
                None => None,
            };
            out.push(RawEntry {
                camera: camera[i].clone(),
                stamp_ns: stamp[i],
                bbox,
                class: class[i].clone(),
                score: score[i],
            });
        }
    }
    Ok(out)
}

/// Collects every box the detector made during a run, then writes them as a sidecar file
/// (format from the file name) beside its destination and renames it into place last.
pub struct SidecarWriter {
    path: PathBuf,
    format: Format,
    entries: Vec<SidecarEntry>,
}

impl SidecarWriter {
    /// Checks the destination before the run starts: a known extension, an existing folder.
    pub fn new(path: &Path) -> Result<Self, ExternalError> {
        let err = |message: String| ExternalError::Write {
            path: path.to_path_buf(),
            message,
        };
        let format =
            extension(path).ok_or_else(|| err("the name must end in .json or .parquet".into()))?;
        let dir = parent(path);
        if !dir.is_dir() {
            return Err(err(format!("{} is not a directory", dir.display())));
        }
        Ok(SidecarWriter {
            path: path.to_path_buf(),
            format,
            entries: Vec::new(),
        })
    }

    pub fn push(&mut self, camera: &str, stamp_ns: i64, dets: &[Detection], names: &[String]) {
        for d in dets {
            self.entries.push(SidecarEntry {
                camera: camera.to_string(),
                stamp_ns,
                bbox: d.bbox,
                class: names
                    .get(d.class_id)
                    .cloned()
                    .unwrap_or_else(|| d.class_id.to_string()),
                score: d.score,
            });
        }
    }

    /// Writes the file beside its destination; [`PendingSidecar::commit`] renames it there.
    pub fn write(self, source: &str) -> Result<PendingSidecar, ExternalError> {
        let err = |message: String| ExternalError::Write {
            path: self.path.clone(),
            message,
        };
        let mut tmp = tempfile::Builder::new()
            .prefix(".detections-")
            .tempfile_in(parent(&self.path))
            .map_err(|e| err(e.to_string()))?;
        match self.format {
            Format::Json => {
                // One entry per line: a reader's error "entry N" is easy to find.
                let mut w = std::io::BufWriter::new(tmp.as_file_mut());
                let src = serde_json::to_string(source).map_err(|e| err(e.to_string()))?;
                let mut text = format!("{{\n  \"source\": {src},\n  \"detections\": [");
                for (i, e) in self.entries.iter().enumerate() {
                    text.push_str(if i == 0 { "\n    " } else { ",\n    " });
                    text.push_str(&serde_json::to_string(e).map_err(|e| err(e.to_string()))?);
                }
                text.push_str("\n  ]\n}\n");
                w.write_all(text.as_bytes())
                    .and_then(|_| w.flush())
                    .map_err(|e| err(e.to_string()))?;
            }
            Format::Parquet => {
                let file = tmp.as_file().try_clone().map_err(|e| err(e.to_string()))?;
                let batch = sidecar_batch(&self.entries).map_err(|e| err(e.to_string()))?;
                let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None)
                    .map_err(|e| err(e.to_string()))?;
                w.write(&batch).map_err(|e| err(e.to_string()))?;
                w.close().map_err(|e| err(e.to_string()))?;
            }
        }
        tmp.as_file().sync_all().map_err(|e| err(e.to_string()))?;
        Ok(PendingSidecar {
            tmp,
            path: self.path,
        })
    }
}

/// A written sidecar not yet at its destination (dropped: removed).
pub struct PendingSidecar {
    tmp: tempfile::NamedTempFile,
    path: PathBuf,
}

impl PendingSidecar {
    pub fn commit(self) -> Result<PathBuf, ExternalError> {
        self.tmp
            .persist(&self.path)
            .map_err(|e| ExternalError::Write {
                path: self.path.clone(),
                message: e.to_string(),
            })?;
        Ok(self.path)
    }
}

fn parent(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The Parquet form of a sidecar: camera, stamp_ns, box (4 × float32), class, score.
pub fn sidecar_batch(entries: &[SidecarEntry]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let mut boxes = FixedSizeListBuilder::new(Float32Builder::new(), 4)
        .with_field(Arc::new(Field::new("item", DataType::Float32, false)));
    for e in entries {
        boxes.values().append_slice(&e.bbox);
        boxes.append(true);
    }
    let boxes = boxes.finish();
    let schema = Arc::new(Schema::new(vec![
        Field::new("camera", DataType::Utf8, false),
        Field::new("stamp_ns", DataType::Int64, false),
        Field::new("box", boxes.data_type().clone(), false),
        Field::new("class", DataType::Utf8, false),
        Field::new("score", DataType::Float32, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            entries.iter().map(|e| e.camera.as_str()),
        )),
        Arc::new(Int64Array::from_iter_values(
            entries.iter().map(|e| e.stamp_ns),
        )),
        Arc::new(boxes),
        Arc::new(StringArray::from_iter_values(
            entries.iter().map(|e| e.class.as_str()),
        )),
        Arc::new(Float32Array::from_iter_values(
            entries.iter().map(|e| e.score),
        )),
    ];
    RecordBatch::try_new(schema, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn detections_flags_parse_and_exactly_one_source_is_allowed() {
        let p = |s| DetectionsConfig::parse_flag(s).unwrap();
        assert_eq!(p("file:a/b.json").file, Some(PathBuf::from("a/b.json")));
        assert_eq!(p("topics").topics, Some(BTreeMap::new()));
        let t = p("topics:/a/image=/a/det,/b/image=/b/det").topics.unwrap();
        assert_eq!(t.get("/b/image").map(String::as_str), Some("/b/det"));
        assert_eq!(
            p("kitti-label2:dir").kitti_label2,
            Some(PathBuf::from("dir"))
        );
        for bad in ["file:", "topics:/a", "topics:=x", "csv:x", ""] {
            assert!(DetectionsConfig::parse_flag(bad).is_err(), "{bad}");
        }
        assert!(p("file:x.json").reads_files() && !p("topics").reads_files());
        let two = r#"{"detections": {"file": "x.json", "topics": {}}}"#;
        assert!(Config::from_json(two)
            .unwrap_err()
            .to_string()
            .contains("exactly one"));
        assert!(Config::from_json(r#"{"detections": {"topics": {}}}"#).is_ok());
        let anchors = r#"{"detector": {"anchors": [[[10, -1]]]}}"#;
        assert!(Config::from_json(anchors).is_err());
    }

    #[test]
    fn sidecar_json_reads_names_ids_and_reports_missing_fields() {
        let e = read_json(r#"{"detections": [{"camera": "c", "stamp_ns": 5, "box": [1, 2, 3, 4], "class": 2, "score": 0.5}]}"#).unwrap();
        assert_eq!(e.len(), 1);
        assert!(matches!(e[0].class, Some(ClassRef::Id(2))));
        assert_eq!(e[0].bbox.as_ref().unwrap().len(), 4);
        assert!(
            read_json(r#"{"detections": [{"camera": "c", "extra": 1}]}"#)
                .unwrap_err()
                .contains("entry 0: unknown field \"extra\"")
        );
        assert!(read_json(r#"[1, 2]"#).is_err());
        assert_eq!(namespace("/kitti/cam/image_raw/compressed"), "/kitti/cam");
        assert_eq!(namespace("/kitti/cam/detections"), "/kitti/cam");
    }
}
