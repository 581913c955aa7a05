//! The one config of a run: what `--config` files, CLI flags and the service's job JSON fill in.
//! Every field has a default, so `{}` is a valid config; unknown fields are rejected.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// PointCloud2 topic to label; `None` = the bag's only one.
    pub lidar: Option<String>,
    /// Image topics to use as cameras; empty = every Image/CompressedImage topic.
    pub cameras: Vec<String>,
    /// CameraInfo topic per image topic, where it is not `<namespace>/camera_info`.
    pub camera_info: BTreeMap<String, String>,
    pub sync: SyncConfig,
    pub detector: DetectorConfig,
    pub fusion: FusionConfig,
    pub denoise: DenoiseConfig,
    pub tracking: TrackingConfig,
    /// Worker threads for decode/detect/fuse; 0 = one per core.
    pub threads: usize,
    /// 2D boxes from files instead of the detector (`None` = run the detector).
    pub detections: Option<DetectionsConfig>,
    /// Calibration overriding (or supplying) the bag's CameraInfo and TF.
    pub calibration: Option<CalibrationConfig>,
    /// Per image topic (`*` = every camera without its own entry): raw or rectified
    /// detection, and a time offset.
    pub camera_options: BTreeMap<String, CameraOptions>,
}

/// Calibration from files (`--calibration [TOPIC=]FILE`) and inline (the job API's form,
/// `schemas/calibration.schema.json`); inline cameras override files, a later file an earlier.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    pub files: Vec<CalibrationFileRef>,
    pub cameras: Vec<crate::calib::file::CameraCalibration>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFileRef {
    /// JSON/YAML calibration, KITTI calib.txt or ROS camera_info YAML (told apart by content).
    pub path: PathBuf,
    /// The image topic a one-camera file applies to; needed when the run has several.
    #[serde(default)]
    pub topic: Option<String>,
}

impl CalibrationFileRef {
    /// Parses the command-line form `[TOPIC=]FILE` (topics start with `/`).
    pub fn parse_flag(s: &str) -> CalibrationFileRef {
        match s.split_once('=') {
            Some((t, f)) if t.starts_with('/') && !f.is_empty() => CalibrationFileRef {
                path: PathBuf::from(f),
                topic: Some(t.into()),
            },
            _ => CalibrationFileRef {
                path: PathBuf::from(s),
                topic: None,
            },
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraMode {
    /// Detect on the image as recorded; project through the lens model.
    #[default]
    Raw,
    /// Undistort (and rectify with R, P) first; project with the rectified intrinsics.
    Rectified,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraOptions {
    pub mode: CameraMode,
    /// Added to the image header stamps before pairing with sweeps, ms.
    pub time_offset_ms: f64,
}

impl Config {
    /// The options of an image topic: its own entry, else `*`, else the defaults.
    pub fn camera_options_for(&self, topic: &str) -> CameraOptions {
        self.camera_options
            .get(topic)
            .or_else(|| self.camera_options.get("*"))
            .cloned()
            .unwrap_or_default()
    }
}

/// 2D boxes from elsewhere in place of the detector (exactly one source): ground truth
/// (`kitti-label2:DIR`, so that the 3D step can be measured on its own), a sidecar file of a
/// detector run (`file:PATH`, see `schemas/detections.schema.json`) or the bag's own
/// `vision_msgs/msg/Detection2DArray` topics (`topics`). Paths name local files, so the
/// service accepts only `topics` in a job config.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectionsConfig {
    /// A KITTI object folder with `label_2/ID.txt`; its boxes, score 1, go to the first
    /// camera (KITTI camera 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitti_label2: Option<PathBuf>,
    /// KITTI id of each sweep, in order; empty = the bag's `kitti_frame_ids` metadata.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub frames: Vec<String>,
    /// A sidecar file of 2D boxes per image stamp: JSON (`.json`) or Parquet (`.parquet`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
    /// `Detection2DArray` topic per camera (image topic or camera name → topic); an empty map
    /// pairs each camera with the topic whose messages carry its image `frame_id`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topics: Option<BTreeMap<String, String>>,
}

impl DetectionsConfig {
    /// Parses the command-line form: `kitti-label2:DIR`, `file:PATH`, `topics` or
    /// `topics:IMAGE_TOPIC=DETECTION_TOPIC,...`.
    pub fn parse_flag(s: &str) -> Result<Self, ConfigError> {
        let bad = || ConfigError::Invalid {
            field: "detections".into(),
            message: format!(
                "'{s}' is not kitti-label2:DIR, file:PATH, topics or topics:IMAGE=DETECTIONS,..."
            ),
        };
        if s == "topics" {
            return Ok(DetectionsConfig {
                topics: Some(BTreeMap::new()),
                ..Default::default()
            });
        }
        match s.split_once(':') {
            Some(("kitti-label2", dir)) if !dir.is_empty() => Ok(DetectionsConfig {
                kitti_label2: Some(PathBuf::from(dir)),
                ..Default::default()
            }),
            Some(("file", path)) if !path.is_empty() => Ok(DetectionsConfig {
                file: Some(PathBuf::from(path)),
                ..Default::default()
            }),
            Some(("topics", pairs)) if !pairs.is_empty() => {
                let mut map = BTreeMap::new();
                for p in pairs.split(',') {
                    match p.split_once('=') {
                        Some((i, d)) if !i.is_empty() && !d.is_empty() => {
                            map.insert(i.to_string(), d.to_string());
                        }
                        _ => return Err(bad()),
                    }
                }
                Ok(DetectionsConfig {
                    topics: Some(map),
                    ..Default::default()
                })
            }
            _ => Err(bad()),
        }
    }

    /// Whether the boxes come from local files (refused in job configs of the service).
    pub fn reads_files(&self) -> bool {
        self.kitti_label2.is_some() || self.file.is_some()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyncConfig {
    /// Largest |image stamp − sweep stamp| for a pair, milliseconds.
    pub tolerance_ms: f64,
}

impl Default for SyncConfig {
    fn default() -> Self {
        SyncConfig { tolerance_ms: 50.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tiling {
    /// Tile images whose width/height ratio exceeds `tile_aspect`.
    Auto,
    On,
    Off,
}

/// The output layout (and preprocessing) of a detector model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectorFamily {
    /// Recognised from the model's output shapes.
    Auto,
    /// `[1, grid cells, 5 + classes]`, boxes not decoded, scores sigmoid-ed in the graph.
    Yolox,
    /// Darknet heads `[1, anchors × (5 + classes), H, W]` of raw logits.
    Yolov3,
    /// Ultralytics YOLOv5: the exported `[1, 3 × grid cells, 5 + classes]` (decoded) or raw
    /// heads as `yolov3` with YOLOv5's box decoding.
    Yolov5,
    /// Ultralytics YOLOv8 / YOLO11: `[1, 4 + classes, N]`, no objectness.
    Yolov8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorConfig {
    /// ONNX model file; `None` = the embedded YOLOX-Nano.
    pub model: Option<PathBuf>,
    /// Output layout; `auto` recognises it from the output shapes.
    pub family: DetectorFamily,
    /// Anchors (w, h in input pixels) of each output of an anchor-based model, in the
    /// model's output order; `None` = the defaults of the family.
    pub anchors: Option<Vec<Vec<[f32; 2]>>>,
    /// Class names, one per line, in model order; `None` = the model's `names` metadata,
    /// else the 80 COCO names.
    pub class_names: Option<PathBuf>,
    /// Network input side, pixels.
    pub input_size: u32,
    /// Keep detections with score strictly above this.
    pub score_threshold: f32,
    /// Per-class NMS IoU threshold.
    pub nms_iou: f32,
    /// COCO class names to keep.
    pub classes: Vec<String>,
    pub tiling: Tiling,
    /// Aspect ratio (width / height) above which `auto` tiles.
    pub tile_aspect: f32,
    /// Smallest overlap between neighbouring tiles, as a share of the tile side.
    pub tile_overlap: f32,
    /// `auto` also tiles an image the input would shrink more than this many times (objects
    /// a few pixels tall), into squares of `input_size × max_shrink`; `None` = by aspect only.
    pub max_shrink: Option<f32>,
    /// The paper's large-box filter: drop boxes covering more than this share of the image
    /// (the paper used 0.25). `None` = off.
    pub max_box_area_fraction: Option<f32>,
    /// The large-box filter on rectified views: drop boxes with more than this share of
    /// their pixels on the black border. `None` = off.
    pub max_border_fraction: Option<f32>,
    /// ONNX Runtime intra-op threads per session; 0 = 1 (we parallelise across frames).
    pub intra_threads: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            model: None,
            family: DetectorFamily::Auto,
            anchors: None,
            class_names: None,
            input_size: 416,
            score_threshold: 0.3,
            nms_iou: 0.45,
            classes: ["car", "truck", "bus", "person", "bicycle", "motorcycle"]
                .map(String::from)
                .to_vec(),
            tiling: Tiling::Auto,
            tile_aspect: 2.0,
            tile_overlap: 0.2,
            max_shrink: Some(2.0),
            max_box_area_fraction: None,
            max_border_fraction: Some(0.5),
            intra_threads: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionConfig {
    /// Points nearer than this to the camera plane (m) are not projected.
    pub min_depth: f64,
    /// Objects of different cameras whose points come this close (m) are one object seen
    /// twice, when their union still fits the class (see `fusion::merge_across_cameras`);
    /// 0 = never merge.
    pub merge_distance: f32,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            min_depth: 0.1,
            merge_distance: 0.5,
        }
    }
}

/// Tracks across sweeps (`crate::track`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    /// Register consecutive sweeps and follow objects across them; off, every sweep is its own
    /// segment and every object its own track.
    pub enabled: bool,
    /// Sweeps a track is carried without a detection before it ends.
    pub max_gap: u32,
    /// Give a track a box in the sweeps (at most `max_gap` in a row) where the detector missed
    /// it between two detections: interpolated between them, `source` "track", the points
    /// inside it that no detection took labelled. Writing then waits `max_gap` sweeps.
    pub fill_gaps: bool,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        TrackingConfig {
            enabled: true,
            max_gap: 2,
            fill_gaps: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DenoiseMethod {
    /// Every frustum point is a label (the paper's "without k-means").
    None,
    /// The paper's method: k-means on the frustum points, keep the largest cluster.
    Kmeans,
    /// Ground removal only: every frustum point above the local ground.
    Ground,
    /// Ground removal, then the range-adaptive Euclidean cluster that best explains the 2D
    /// box; boxes as `kmeans` (minimum-area rectangle).
    Cluster,
    /// `cluster`, with overlapping boxes resolved front to back and L-shape boxes grown to
    /// class size priors, standing on the local ground.
    Geometric,
}

/// Whose class statistics the size priors are ([`crate::fusion::boxfit::size_prior`]): boxes follow
/// the convention (and the vehicles) of the dataset the labels will train beside. KITTI's
/// European cars are 0.75 m shorter than nuScenes' (3.88 against 4.63 m).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SizePriors {
    /// KITTI's class means (bus and motorcycle, which KITTI lacks, from nuScenes).
    Kitti,
    /// nuScenes' class means (train, which nuScenes lacks, KITTI's tram).
    Nuscenes,
    /// The mean of the two.
    Mean,
}

impl DenoiseMethod {
    pub const ALL: [DenoiseMethod; 5] = [
        DenoiseMethod::None,
        DenoiseMethod::Kmeans,
        DenoiseMethod::Ground,
        DenoiseMethod::Cluster,
        DenoiseMethod::Geometric,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DenoiseMethod::None => "none",
            DenoiseMethod::Kmeans => "kmeans",
            DenoiseMethod::Ground => "ground",
            DenoiseMethod::Cluster => "cluster",
            DenoiseMethod::Geometric => "geometric",
        }
    }
}

impl std::str::FromStr for DenoiseMethod {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, ConfigError> {
        DenoiseMethod::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| ConfigError::Invalid {
                field: "denoise.method".into(),
                message: format!(
                    "'{s}' is not one of {}",
                    DenoiseMethod::ALL.map(|m| m.name()).join(", ")
                ),
            })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenoiseConfig {
    pub method: DenoiseMethod,
    /// k of k-means.
    pub k: usize,
    /// Seed of k-means++ initialisation (and of the ground RANSAC).
    pub seed: u64,
    pub max_iterations: usize,
    /// Points less than this above the local ground are ground, m.
    pub ground_threshold: f32,
    /// Clustering radius near the sensor, m.
    pub cluster_radius: f32,
    /// Growth of the clustering radius with range, m per m.
    pub cluster_radius_per_m: f32,
    /// The clustering also sees the points just outside the 2D box, this share of its
    /// size on every side: the background runs on past the box, the object does not.
    pub box_margin: f32,
    /// Smallest cluster (points inside the 2D box) that can be an object.
    pub min_points: usize,
    /// Clusters this close to the object join it (nearest first, while the whole fits the
    /// class size prior), m.
    pub merge_gap: f32,
    /// ... when at least this share of their points is inside the 2D box.
    pub merge_inside: f32,
    /// Under the object's footprint, points this far above the local ground are the
    /// object's (tyres, sills), m; below `ground_threshold` elsewhere they are ground.
    pub object_ground_threshold: f32,
    /// `geometric`: label bicycles and motorcycles nobody rides too. Off, a cyclist is a
    /// rider on a cycle, as KITTI's `Cyclist` (and the KITTI and OpenPCDet exports) mean it.
    pub riderless_cycles: bool,
    /// `geometric`: the class size priors the boxes are grown to.
    pub size_priors: SizePriors,
}

impl Default for DenoiseConfig {
    fn default() -> Self {
        DenoiseConfig {
            method: DenoiseMethod::Geometric,
            k: 2,
            seed: 0x5eed,
            max_iterations: 100,
            ground_threshold: 0.2,
            cluster_radius: 0.3,
            cluster_radius_per_m: 0.015,
            box_margin: 0.2,
            min_points: 3,
            merge_gap: 2.0,
            merge_inside: 0.7,
            object_ground_threshold: 0.05,
            riderless_cycles: false,
            size_priors: SizePriors::Kitti,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid config: {field}: {message}")]
    Invalid { field: String, message: String },
}

impl Config {
    /// Reads a JSON (`.json`) or TOML (anything else) config file.
    pub fn from_file(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.into(),
            source,
        })?;
        let parse = |message: String| ConfigError::Parse {
            path: path.into(),
            message,
        };
        let cfg: Config = if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| parse(e.to_string()))?
        } else {
            toml::from_str(&text).map_err(|e| parse(e.to_string()))?
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn from_json(text: &str) -> Result<Config, ConfigError> {
        let cfg: Config = serde_json::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<json>".into(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &str, message: String| {
            Err(ConfigError::Invalid {
                field: field.into(),
                message,
            })
        };
        let d = &self.detector;
        if !(d.score_threshold >= 0.0 && d.score_threshold < 1.0) {
            return bad(
                "detector.score_threshold",
                format!("{} is not in [0, 1)", d.score_threshold),
            );
        }
        if !(d.nms_iou > 0.0 && d.nms_iou <= 1.0) {
            return bad(
                "detector.nms_iou",
                format!("{} is not in (0, 1]", d.nms_iou),
            );
        }
        if d.input_size < 32 || d.input_size % 32 != 0 || d.input_size > 4096 {
            return bad(
                "detector.input_size",
                format!("{} is not a multiple of 32 in 32..4096", d.input_size),
            );
        }
        if !(d.tile_overlap >= 0.0 && d.tile_overlap < 0.9) {
            return bad(
                "detector.tile_overlap",
                format!("{} is not in [0, 0.9)", d.tile_overlap),
            );
        }
        if d.tile_aspect.is_nan() || d.tile_aspect < 1.0 {
            return bad(
                "detector.tile_aspect",
                format!("{} is below 1", d.tile_aspect),
            );
        }
        if let Some(m) = d.max_shrink {
            if !(1.0..=16.0).contains(&m) {
                return bad("detector.max_shrink", format!("{m} is not in [1, 16]"));
            }
        }
        if let Some(f) = d.max_box_area_fraction {
            if !(f > 0.0 && f <= 1.0) {
                return bad(
                    "detector.max_box_area_fraction",
                    format!("{f} is not in (0, 1]"),
                );
            }
        }
        if let Some(f) = d.max_border_fraction {
            if !(0.0..=1.0).contains(&f) {
                return bad(
                    "detector.max_border_fraction",
                    format!("{f} is not in [0, 1]"),
                );
            }
        }
        for (topic, o) in &self.camera_options {
            if !(o.time_offset_ms.is_finite() && o.time_offset_ms.abs() <= 3.6e6) {
                return bad(
                    &format!("camera_options.{topic}.time_offset_ms"),
                    format!("{} is not a number within ±1 h", o.time_offset_ms),
                );
            }
        }
        if let Some(c) = &self.calibration {
            for (i, cam) in c.cameras.iter().enumerate() {
                cam.resolve().map_err(|e| ConfigError::Invalid {
                    field: format!("calibration.cameras.{i}.{}", e.field),
                    message: e.message,
                })?;
            }
            for (i, f) in c.files.iter().enumerate() {
                if f.path.as_os_str().is_empty() {
                    return bad(&format!("calibration.files.{i}.path"), "is empty".into());
                }
            }
        }
        if d.classes.is_empty() {
            return bad(
                "detector.classes",
                "is empty: nothing would be labelled".into(),
            );
        }
        if !(self.sync.tolerance_ms >= 0.0 && self.sync.tolerance_ms.is_finite()) {
            return bad(
                "sync.tolerance_ms",
                format!("{} is not a non-negative number", self.sync.tolerance_ms),
            );
        }
        if !(self.fusion.min_depth >= 0.0 && self.fusion.min_depth.is_finite()) {
            return bad(
                "fusion.min_depth",
                format!("{} is not a non-negative number", self.fusion.min_depth),
            );
        }
        let md = self.fusion.merge_distance;
        if !(0.0..=10.0).contains(&md) {
            return bad("fusion.merge_distance", format!("{md} is not in 0..=10 m"));
        }
        // A track that coasts longer holds its aggregated points longer (memory per track).
        if self.tracking.max_gap > 50 {
            return bad(
                "tracking.max_gap",
                format!("{} is not in 0..=50", self.tracking.max_gap),
            );
        }
        if self.denoise.k == 0 || self.denoise.k > 64 {
            return bad("denoise.k", format!("{} is not in 1..=64", self.denoise.k));
        }
        // k-means runs per 2D box per frame: a bound keeps a hostile job from pinning a
        // worker for hours (convergence usually stops it within a few dozen).
        if self.denoise.max_iterations == 0 || self.denoise.max_iterations > 10_000 {
            return bad(
                "denoise.max_iterations",
                format!("{} is not in 1..=10000", self.denoise.max_iterations),
            );
        }
        let dn = &self.denoise;
        for (field, v, lo, hi) in [
            ("denoise.ground_threshold", dn.ground_threshold, 0.0, 2.0),
            ("denoise.cluster_radius", dn.cluster_radius, 0.01, 5.0),
            (
                "denoise.cluster_radius_per_m",
                dn.cluster_radius_per_m,
                0.0,
                0.5,
            ),
            ("denoise.box_margin", dn.box_margin, 0.0, 1.0),
            ("denoise.merge_gap", dn.merge_gap, 0.0, 5.0),
            ("denoise.merge_inside", dn.merge_inside, 0.0, 1.0),
            (
                "denoise.object_ground_threshold",
                dn.object_ground_threshold,
                -1.0,
                2.0,
            ),
        ] {
            if !(v >= lo && v <= hi) {
                return bad(field, format!("{v} is not in [{lo}, {hi}]"));
            }
        }
        if dn.min_points == 0 {
            return bad("denoise.min_points", "must be at least 1".into());
        }
        if let Some(anchors) = &d.anchors {
            if anchors.is_empty() || anchors.iter().any(|h| h.is_empty()) {
                return bad(
                    "detector.anchors",
                    "needs at least one (w, h) pair per output".into(),
                );
            }
            if let Some(a) = anchors
                .iter()
                .flatten()
                .find(|a| !(a[0] > 0.0 && a[1] > 0.0 && a[0].is_finite() && a[1].is_finite()))
            {
                return bad(
                    "detector.anchors",
                    format!("{a:?} is not a positive finite size"),
                );
            }
        }
        if let Some(d) = &self.detections {
            let sources = [
                d.kitti_label2.is_some(),
                d.file.is_some(),
                d.topics.is_some(),
            ];
            if sources.iter().filter(|s| **s).count() != 1 {
                return bad(
                    "detections",
                    "needs exactly one of kitti_label2, file and topics".into(),
                );
            }
            if d.kitti_label2
                .as_ref()
                .is_some_and(|p| p.as_os_str().is_empty())
            {
                return bad("detections.kitti_label2", "is empty".into());
            }
            if d.file.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
                return bad("detections.file", "is empty".into());
            }
            if !d.frames.is_empty() && d.kitti_label2.is_none() {
                return bad(
                    "detections.frames",
                    "KITTI ids belong to kitti_label2 boxes only".into(),
                );
            }
        }
        if self.threads > 256 {
            return bad("threads", format!("{} is more than 256", self.threads));
        }
        // Each session of each worker thread spawns this many threads.
        if d.intra_threads > 256 {
            return bad(
                "detector.intra_threads",
                format!("{} is more than 256", d.intra_threads),
            );
        }
        Ok(())
    }
}
