//! Job configs as the service receives them: checked against `schemas/config.schema.json`,
//! then parsed by the pipeline's own `Config`, so the API refuses exactly what the schema
//! documents. Here, not in the server, so that the fuzz target reaches it without building
//! the service; the server turns a [`JobConfigError`] into its 422.

use std::sync::OnceLock;

use jsonschema::error::ValidationErrorKind;

use crate::config::{Config, ConfigError};

pub const CONFIG_SCHEMA: &str = include_str!("../../schemas/config.schema.json");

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
            serde_json::from_str(CONFIG_SCHEMA).expect("the config schema is valid JSON");
        jsonschema::validator_for(&schema).expect("the config schema is a valid JSON Schema")
    })
}

/// Checks a submitted config; the error names the first offending field as a JSON pointer.
pub fn check(value: &serde_json::Value) -> Result<Config, JobConfigError> {
    // Boxes from files (kitti_label2, file) name a path on the server: a command-line
    // setting, not something a remote client may point at. The bag's own Detection2DArray
    // topics (`topics`) are safe.
    if let Some(d) = value.get("detections").and_then(|d| d.as_object()) {
        if let Some(k) = ["kitti_label2", "file"]
            .iter()
            .find(|k| d.contains_key(**k))
        {
            return Err(refuse(Some("/detections".into()), format!("/detections/{k}: reading 2D boxes from server files is available on the command line (lidarlabel run --detections), not through the API; detections.topics (the bag's Detection2DArray topics) is")));
        }
    }
    // Calibration files are server paths too; a job gives its calibration inline.
    if value
        .pointer("/calibration/files")
        .and_then(|f| f.as_array())
        .is_some_and(|f| !f.is_empty())
    {
        return Err(refuse(Some("/calibration/files".into()), "/calibration/files: reading calibration files on the server is available on the command line (lidarlabel run --calibration); give the cameras inline in /calibration/cameras"));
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
    let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
        let field = pointer(e.path());
        let message = rustless(&e.inner().to_string());
        refuse(Some(field.clone()), format!("{field}: {message}"))
    })?;
    cfg.validate().map_err(|e| match e {
        ConfigError::Invalid { field, message } => {
            let ptr = format!("/{}", field.replace('.', "/"));
            refuse(Some(ptr.clone()), format!("{ptr}: {message}"))
        }
        e => refuse(None, e.to_string()),
    })?;
    Ok(cfg)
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
