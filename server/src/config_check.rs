//! Job configs are checked against `schemas/config.schema.json`, then parsed by the pipeline's
//! own `Config`, so the API refuses exactly what the schema documents.

use std::sync::OnceLock;

use jsonschema::error::ValidationErrorKind;
use lidarlabel_worker::Config;

use crate::error::ApiError;

pub const CONFIG_SCHEMA: &str = include_str!("../../schemas/config.schema.json");

fn validator() -> &'static jsonschema::Validator {
    static V: OnceLock<jsonschema::Validator> = OnceLock::new();
    V.get_or_init(|| {
        let schema: serde_json::Value =
            serde_json::from_str(CONFIG_SCHEMA).expect("the config schema is valid JSON");
        jsonschema::validator_for(&schema).expect("the config schema is a valid JSON Schema")
    })
}

/// Checks a submitted config; the error names the first offending field as a JSON pointer.
pub fn check(value: &serde_json::Value) -> Result<Config, ApiError> {
    // Boxes from files (kitti_label2, file) name a path on the server: a command-line
    // setting, not something a remote client may point at. The bag's own Detection2DArray
    // topics (`topics`) are safe.
    if let Some(d) = value.get("detections").and_then(|d| d.as_object()) {
        if let Some(k) = ["kitti_label2", "file"]
            .iter()
            .find(|k| d.contains_key(**k))
        {
            return Err(ApiError::invalid_config(Some("/detections".into()), format!("/detections/{k}: reading 2D boxes from server files is available on the command line (lidarlabel run --detections), not through the API; detections.topics (the bag's Detection2DArray topics) is")));
        }
    }
    // Calibration files are server paths too; a job gives its calibration inline.
    if value
        .pointer("/calibration/files")
        .and_then(|f| f.as_array())
        .is_some_and(|f| !f.is_empty())
    {
        return Err(ApiError::invalid_config(Some("/calibration/files".into()), "/calibration/files: reading calibration files on the server is available on the command line (lidarlabel run --calibration); give the cameras inline in /calibration/cameras"));
    }
    if let Some(e) = validator().iter_errors(value).next() {
        let mut field = e.instance_path.to_string();
        if let ValidationErrorKind::AdditionalProperties { unexpected } = &e.kind {
            if let Some(u) = unexpected.first() {
                field = format!("{field}/{u}");
                return Err(ApiError::invalid_config(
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
        return Err(ApiError::invalid_config(
            Some(field.clone()),
            format!("{field}: {e}"),
        ));
    }
    // What the schema lets through and serde still refuses (2.0 is an integer to JSON
    // Schema, not to a usize field) is named by its path like any schema error.
    let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
        let field = pointer(e.path());
        let message = rustless(&e.inner().to_string());
        ApiError::invalid_config(Some(field.clone()), format!("{field}: {message}"))
    })?;
    cfg.validate().map_err(|e| match e {
        lidarlabel_worker::config::ConfigError::Invalid { field, message } => {
            let ptr = format!("/{}", field.replace('.', "/"));
            ApiError::invalid_config(Some(ptr.clone()), format!("{ptr}: {message}"))
        }
        e => ApiError::invalid_config(None, e.to_string()),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(v: serde_json::Value) -> (Option<String>, String) {
        let e = check(&v).unwrap_err();
        (e.field, e.message)
    }

    #[test]
    fn an_integral_float_where_an_integer_goes_names_its_field() {
        let (field, message) = refused(serde_json::json!({"denoise": {"k": 2.0}}));
        assert_eq!(field.as_deref(), Some("/denoise/k"), "{message}");
        assert!(
            message.contains("/denoise/k") && message.contains("non-negative integer"),
            "{message}"
        );
        let (field, _) = refused(serde_json::json!({"detector": {"intra_threads": 1.0}}));
        assert_eq!(field.as_deref(), Some("/detector/intra_threads"));
        // An integer is fine, and validate()'s own bounds keep their field.
        assert_eq!(
            check(&serde_json::json!({"denoise": {"k": 3}}))
                .unwrap()
                .denoise
                .k,
            3
        );
        let (field, _) = refused(serde_json::json!({"denoise": {"max_iterations": 1_000_000}}));
        assert_eq!(field.as_deref(), Some("/denoise/max_iterations"));
    }
}
