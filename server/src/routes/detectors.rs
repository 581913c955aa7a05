//! `/api/v1/detectors`: the detectors the workers registered, by name.

use axum::extract::State;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::ApiError;
use crate::state::Shared;

/// A detector the workers offer: jobs choose it by name (`detector.model`).
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct Detector {
    name: String,
    /// SHA-256 of the model file, hex.
    sha256: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct DetectorList {
    detectors: Vec<Detector>,
}

/// The detectors the workers have registered, by name: what `detector.model` of a job config
/// may name (none = the workers' default).
#[utoipa::path(get, path = "/api/v1/detectors", responses((status = 200, body = DetectorList)), tag = "jobs")]
pub(crate) async fn list_detectors(
    State(s): State<Shared>,
) -> Result<Json<DetectorList>, ApiError> {
    Ok(Json(DetectorList {
        detectors: s
            .store
            .detectors()
            .await?
            .into_iter()
            .map(|m| Detector {
                name: m.name,
                sha256: m.sha256,
            })
            .collect(),
    }))
}
