//! Job configs as the service receives them: a [`JobConfig`], which has no field that names
//! a file (a detector by name, calibration inline, boxes from the bag's topics), checked
//! against `schemas/job_config.schema.json` and then parsed, so the API refuses exactly what
//! the schema documents. A worker turns it into the pipeline's [`Config`] with the file of the
//! model it names ([`JobConfig::into_config`]). Here, not in the server, so that the fuzz
//! target reaches it without building the service; the server turns a [`JobConfigError`]
//! into its 422.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use jsonschema::error::ValidationErrorKind;
use serde::{Deserialize, Serialize};

use crate::calib::file::CameraCalibration;
use crate::config::{
    CalibrationConfig, CameraOptions, Config, ConfigError, DenoiseConfig, DetectionsConfig,
    DetectorConfig, DetectorFamily, FusionConfig, SyncConfig, Tiling, TrackingConfig,
};
use crate::detect::models::Model;

pub const JOB_CONFIG_SCHEMA: &str = include_str!("../../schemas/job_config.schema.json");

/// A job's config: the run config ([`Config`]) less everything that names a file on the
/// server. Unknown fields, the path fields of `Config` among them, are refused.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobConfig {
    pub lidar: Option<String>,
    pub cameras: Vec<String>,
    pub camera_info: BTreeMap<String, String>,
    pub sync: SyncConfig,
    pub detector: JobDetector,
    pub fusion: FusionConfig,
    pub denoise: DenoiseConfig,
    pub tracking: TrackingConfig,
    pub threads: usize,
    pub detections: Option<JobDetections>,
    pub calibration: Option<JobCalibration>,
    pub camera_options: BTreeMap<String, CameraOptions>,
}

/// [`DetectorConfig`] with the model chosen by name and no class-name file: the names are
/// the model's (its metadata, or the file the operator installed beside it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobDetector {
    /// A detector the workers offer (`crate::detect::models`); `None` = their default.
    pub model: Option<String>,
    pub family: DetectorFamily,
    pub anchors: Option<Vec<Vec<[f32; 2]>>>,
    pub input_size: u32,
    pub score_threshold: f32,
    pub nms_iou: f32,
    pub classes: Vec<String>,
    pub tiling: Tiling,
    pub tile_aspect: f32,
    pub tile_overlap: f32,
    pub max_shrink: Option<f32>,
    pub max_box_area_fraction: Option<f32>,
    pub max_border_fraction: Option<f32>,
    pub intra_threads: usize,
}

impl Default for JobDetector {
    fn default() -> Self {
        let d = DetectorConfig::default();
        JobDetector {
            model: None,
            family: d.family,
            anchors: d.anchors,
            input_size: d.input_size,
            score_threshold: d.score_threshold,
            nms_iou: d.nms_iou,
            classes: d.classes,
            tiling: d.tiling,
            tile_aspect: d.tile_aspect,
            tile_overlap: d.tile_overlap,
            max_shrink: d.max_shrink,
            max_box_area_fraction: d.max_box_area_fraction,
            max_border_fraction: d.max_border_fraction,
            intra_threads: d.intra_threads,
        }
    }
}

/// 2D boxes from the bag's own `Detection2DArray` topics (the only source a job may use).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobDetections {
    pub topics: BTreeMap<String, String>,
}

/// Calibration given inline (`schemas/calibration.schema.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobCalibration {
    pub cameras: Vec<CameraCalibration>,
}

impl JobConfig {
    /// The detector a worker must offer to run this job: the one it names (a job with boxes
    /// from topics takes its class names). `None` = any worker's default.
    pub fn detector_name(&self) -> Option<&str> {
        self.detector.model.as_deref()
    }

    /// The run config of this job with `model` (the file the worker has under the name the
    /// job gave).
    pub fn into_config(self, model: &Model) -> Config {
        let d = self.detector;
        Config {
            lidar: self.lidar,
            cameras: self.cameras,
            camera_info: self.camera_info,
            sync: self.sync,
            detector: DetectorConfig {
                model: model.path.clone(),
                family: d.family,
                anchors: d.anchors,
                class_names: model.class_names.clone(),
                input_size: d.input_size,
                score_threshold: d.score_threshold,
                nms_iou: d.nms_iou,
                classes: d.classes,
                tiling: d.tiling,
                tile_aspect: d.tile_aspect,
                tile_overlap: d.tile_overlap,
                max_shrink: d.max_shrink,
                max_box_area_fraction: d.max_box_area_fraction,
                max_border_fraction: d.max_border_fraction,
                intra_threads: d.intra_threads,
            },
            fusion: self.fusion,
            denoise: self.denoise,
            tracking: self.tracking,
            threads: self.threads,
            detections: self.detections.map(|d| DetectionsConfig {
                topics: Some(d.topics),
                ..Default::default()
            }),
            calibration: self.calibration.map(|c| CalibrationConfig {
                files: Vec::new(),
                cameras: c.cameras,
            }),
            camera_options: self.camera_options,
        }
    }
}

/// Why a job config is refused: the field as a JSON pointer (when one is to blame) and the
/// message, which names it too.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct JobConfigError {
    pub field: Option<String>,
    pub message: String,
}

fn refuse(field: Option<String>, message: impl Into<String>) -> JobConfigError {
    JobConfigError {
        field,
        message: message.into(),
    }
}

fn validator() -> &'static jsonschema::Validator {
    static V: OnceLock<jsonschema::Validator> = OnceLock::new();
    V.get_or_init(|| {
        let schema: serde_json::Value =
            serde_json::from_str(JOB_CONFIG_SCHEMA).expect("the job config schema is valid JSON");
        jsonschema::validator_for(&schema).expect("the job config schema is a valid JSON Schema")
    })
}

/// Fields of the run config that name server files, and what a job gives instead.
const FILE_FIELDS: [(&str, &str); 5] = [
    ("/detector/class_names", "the class names are the model's (its metadata, or the operator's NAME.names beside it)"),
    ("/detections/kitti_label2", "reading 2D boxes from server files is available on the command line (lidarlabel run --detections), not through the API; detections.topics (the bag's Detection2DArray topics) is"),
    ("/detections/file", "reading 2D boxes from server files is available on the command line (lidarlabel run --detections), not through the API; detections.topics (the bag's Detection2DArray topics) is"),
    ("/detections/frames", "KITTI ids belong to kitti_label2 boxes, which a job cannot read"),
    ("/calibration/files", "reading calibration files on the server is available on the command line (lidarlabel run --calibration); give the cameras inline in /calibration/cameras"),
];

/// Checks a submitted config; the error names the first offending field as a JSON pointer.
/// Whether a named model exists is the caller's to check (the workers' registry).
pub fn check(value: &serde_json::Value) -> Result<JobConfig, JobConfigError> {
    for (ptr, instead) in FILE_FIELDS {
        if value.pointer(ptr).is_some() {
            return Err(refuse(
                Some(ptr.into()),
                format!("{ptr}: a job config names no server file: {instead}"),
            ));
        }
    }
    if let Some(m) = value.pointer("/detector/model").and_then(|m| m.as_str()) {
        if !crate::detect::models::is_model_name(m) {
            return Err(refuse(
                Some("/detector/model".into()),
                format!("/detector/model: '{m}' is not a detector name: a job chooses a detector the workers offer by name (GET /api/v1/detectors), never a file"),
            ));
        }
    }
    if let Some(e) = validator().iter_errors(value).next() {
        let mut field = e.instance_path.to_string();
        if let ValidationErrorKind::AdditionalProperties { unexpected } = &e.kind {
            if let Some(u) = unexpected.first() {
                field = format!("{field}/{u}");
                return Err(refuse(
                    Some(field.clone()),
                    format!("unknown field {field}"),
                ));
            }
        }
        let field = if field.is_empty() {
            "/".to_string()
        } else {
            field
        };
        return Err(refuse(Some(field.clone()), format!("{field}: {e}")));
    }
    // What the schema lets through and serde still refuses (2.0 is an integer to JSON
    // Schema, not to a usize field) is named by its path like any schema error.
    let job: JobConfig = serde_path_to_error::deserialize(value).map_err(|e| {
        let field = pointer(e.path());
        let message = rustless(&e.inner().to_string());
        refuse(Some(field.clone()), format!("{field}: {message}"))
    })?;
    // The run config's own bounds, on the config this job becomes (any model: none is read).
    job.clone()
        .into_config(&Model::none())
        .validate()
        .map_err(|e| match e {
            ConfigError::Invalid { field, message } => {
                let ptr = format!("/{}", field.replace('.', "/"));
                refuse(Some(ptr.clone()), format!("{ptr}: {message}"))
            }
            e => refuse(None, e.to_string()),
        })?;
    Ok(job)
}

/// A serde path as the JSON pointer the schema errors use.
fn pointer(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    let mut out = String::new();
    for seg in path.iter() {
        out.push('/');
        match seg {
            Segment::Seq { index } => out.push_str(&index.to_string()),
            Segment::Map { key } => out.push_str(&key.replace('~', "~0").replace('/', "~1")),
            Segment::Enum { variant } => out.push_str(variant),
            Segment::Unknown => out.push('?'),
        }
    }
    if out.is_empty() {
        out.push('/');
    }
    out
}

/// serde names Rust types ("expected usize"); a client wrote JSON.
fn rustless(message: &str) -> String {
    let mut m = message.to_string();
    for (rust, json) in [
        ("expected usize", "expected a non-negative integer"),
        ("expected u64", "expected a non-negative integer"),
        ("expected u32", "expected a non-negative integer"),
        ("expected f32", "expected a number"),
        ("expected f64", "expected a number"),
    ] {
        m = m.replace(rust, json);
    }
    m
}
