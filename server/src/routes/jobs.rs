//! `/api/v1/jobs`: submission (the job config checked), lists, cancel, retry, parts, deletion.

use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::error::{ApiError, ErrorBody};
use crate::job_db::{Job, JobState};
use crate::state::{new_id, Shared};

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewJob {
    /// Bag id.
    bag: String,
    /// The job config (schemas/job_config.schema.json): the run config less every field that
    /// names a server file, the detector chosen by name; `{}` = all defaults.
    #[serde(default)]
    #[schema(value_type = Object)]
    config: serde_json::Value,
    /// Label the bag in this many parts (by the log times of its sweeps), by as many workers
    /// at once, assembled into one dataset equal to a whole run's (default 1, at most 64).
    /// A bag that cannot be split (not one indexed MCAP file, /tf, detections from outside)
    /// is labelled whole.
    #[serde(default)]
    parts: Option<i64>,
}

/// Queue a labelling job of a bag.
#[utoipa::path(post, path = "/api/v1/jobs", request_body = NewJob,
    responses((status = 201, body = Job), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "too many queued jobs"), (status = 422, body = ErrorBody, description = "invalid config: `field` names the field; a topic the bag lacks is refused here, listing the bag's topics of its kind")), tag = "jobs")]
pub(crate) async fn create_job(
    State(s): State<Shared>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<Job>), ApiError> {
    let req: NewJob = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_request",
            format!("job request: {e}"),
        )
    })?;
    let config = if req.config.is_null() {
        serde_json::json!({})
    } else {
        req.config
    };
    let job = crate::config_check::check(&config)?;
    crate::config_check::check_detector(&job, &s.store.detectors().await?)?;
    // A bag that is not there is the store's 404 below.
    if let Some(bag) = s.store.bag(&req.bag).await? {
        crate::config_check::check_topics(&job, &bag.topics)?;
    }
    let parts = req.parts.unwrap_or(1);
    let max = lidarlabel_worker::MAX_PARTS as i64;
    if !(1..=max).contains(&parts) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_request",
            format!("parts: {parts} is not within 1..={max}"),
        ));
    }
    let job = s
        .store
        .create_job(
            &crate::job_db::NewJobRow {
                id: &new_id("job"),
                bag: &req.bag,
                config: &config,
                model: job.detector_name(),
                parts,
            },
            s.limits.max_attempts,
            s.limits.max_queued_jobs,
        )
        .await?;
    // Announced at once: a worker may claim the job before the watcher's next look.
    let _ = s.events.send(job.clone());
    Ok((StatusCode::CREATED, Json(job)))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct JobQuery {
    /// Only jobs in this state.
    state: Option<String>,
    /// Page size (default 50, at most 500).
    limit: Option<i64>,
    offset: Option<i64>,
}

#[derive(Serialize, ToSchema)]
pub(crate) struct JobList {
    jobs: Vec<Job>,
    total: i64,
    limit: i64,
    offset: i64,
}

/// Jobs, newest first.
#[utoipa::path(get, path = "/api/v1/jobs", params(JobQuery), responses((status = 200, body = JobList), (status = 400, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn list_jobs(
    State(s): State<Shared>,
    Query(q): Query<JobQuery>,
) -> Result<Json<JobList>, ApiError> {
    let state = q
        .state
        .as_deref()
        .map(str::parse::<JobState>)
        .transpose()
        .map_err(ApiError::bad_request)?;
    let limit = q.limit.unwrap_or(50).clamp(1, 500);
    let offset = q.offset.unwrap_or(0).max(0);
    let (jobs, total) = s.store.jobs(state, limit, offset).await?;
    Ok(Json(JobList {
        jobs,
        total,
        limit,
        offset,
    }))
}

pub(crate) async fn job_or_404(s: &Shared, id: &str) -> Result<Job, ApiError> {
    s.store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))
}

/// A job: state, progress, frames/s, stage timings, attempts, error, result counts.
#[utoipa::path(get, path = "/api/v1/jobs/{id}", params(("id" = String, Path)), responses((status = 200, body = Job), (status = 404, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn get_job(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    Ok(Json(job_or_404(&s, &id).await?))
}

/// How a job was cut into parts, and each part's state, worker and bytes read from the
/// object store (no parts for a job labelled whole).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/parts", params(("id" = String, Path)), responses((status = 200, body = crate::job_db::JobParts), (status = 404, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn job_parts(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<crate::job_db::JobParts>, ApiError> {
    Ok(Json(s.store.job_parts(&id).await?))
}

/// Delete a job that is not running, with its results.
#[utoipa::path(delete, path = "/api/v1/jobs/{id}", params(("id" = String, Path)), responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn delete_job(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    s.store.delete_job(&id).await?;
    let _ = tokio::fs::remove_dir_all(s.layout.abs(&format!("jobs/{id}"))).await;
    if let Err(e) = s.layout.blobs.delete_dir(&format!("jobs/{id}")).await {
        tracing::warn!("job {id}: its objects stay in the store: {e}");
    }
    Ok(StatusCode::NO_CONTENT)
}

/// Cancel: a queued job at once, a running one between two frames.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", params(("id" = String, Path)), responses((status = 200, body = Job), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn cancel_job(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    let job = s.store.cancel(&id).await?;
    let _ = s.events.send(job.clone());
    Ok(Json(job))
}

/// Queue a failed or canceled job again.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/retry", params(("id" = String, Path)), responses((status = 200, body = Job), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "jobs")]
pub(crate) async fn retry_job(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    let job = s.store.retry(&id).await?;
    let _ = s.events.send(job.clone());
    Ok(Json(job))
}
