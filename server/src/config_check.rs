//! Job configs are checked by the pipeline crate's [`lidarlabel_worker::check_job_config`] (JSON
//! Schema, then the typed `JobConfig`); here the refusal becomes the API's 422, and a named
//! detector is checked against those the workers have registered.

use lidarlabel_worker::{JobConfig, ModelRecord};

use crate::error::ApiError;

pub use lidarlabel_worker::JOB_CONFIG_SCHEMA;

/// Checks a submitted config; the error names the first offending field as a JSON pointer.
pub fn check(value: &serde_json::Value) -> Result<JobConfig, ApiError> {
    lidarlabel_worker::check_job_config(value)
        .map_err(|e| ApiError::invalid_config(e.field, e.message))
}

/// Refuses a job whose detector no worker offers (`offered`: the job store's registry).
pub fn check_detector(job: &JobConfig, offered: &[ModelRecord]) -> Result<(), ApiError> {
    match &job.detector.model {
        Some(name) if !offered.iter().any(|m| &m.name == name) => {
            let names: Vec<&str> = offered.iter().map(|m| m.name.as_str()).collect();
            Err(ApiError::invalid_config(
                Some("/detector/model".into()),
                format!(
                    "/detector/model: no worker offers a detector named '{name}' (offered: {}; GET /api/v1/detectors)",
                    if names.is_empty() { "none yet".to_string() } else { names.join(", ") }
                ),
            ))
        }
        _ => Ok(()),
    }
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
