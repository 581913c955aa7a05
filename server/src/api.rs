//! The HTTP API (`/api/v1`), health, metrics and the event stream.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;
use utoipa::{IntoParams, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::error::{ApiError, ErrorBody};
use crate::storage::{self, ArchiveLimits, Layout, Receiver};
use crate::store::{Bag, Box3, Frame, Job, JobState, NewBag, Store};

/// What every handler shares.
pub struct AppState {
    pub store: Store,
    pub layout: Layout,
    pub limits: Limits,
    pub events: broadcast::Sender<Job>,
    pub upload_bytes: AtomicU64,
    pub uploads_total: AtomicU64,
    /// Who may do what (auth.rs), checked by the outermost layer of [`router`].
    pub auth: crate::auth::Policy,
}

#[derive(Debug, Clone)]
pub struct Limits {
    pub max_upload_bytes: u64,
    pub archive: ArchiveLimits,
    pub max_attempts: i64,
    pub max_queued_jobs: i64,
    /// Permits of the uploads in progress; none left = 503 with Retry-After.
    pub uploads: Arc<tokio::sync::Semaphore>,
    pub max_concurrent_uploads: usize,
    /// Longest a request other than an upload may take to produce its response.
    pub request_timeout: Duration,
    /// Longest an upload's body may send nothing.
    pub upload_idle_timeout: Duration,
    pub disk: storage::DiskGuard,
}

/// Largest body of a request that is not an upload (job requests, dataset definitions).
pub const MAX_REQUEST_BODY: usize = 4 << 20;

pub type Shared = Arc<AppState>;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "lidarlabel",
        description = "Automatic LiDAR labelling: upload bags, run labelling jobs, download datasets."
    ),
    components(schemas(ErrorBody))
)]
struct ApiDoc;

/// The application: every route, documented in the OpenAPI description it serves.
pub fn router(state: Shared) -> axum::Router {
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(upload_bag_put, upload_bag_post))
        .routes(routes!(list_bags))
        .routes(routes!(list_detectors))
        .routes(routes!(get_bag, delete_bag))
        .routes(routes!(create_job, list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(cancel_job))
        .routes(routes!(retry_job))
        .routes(routes!(job_parts))
        .routes(routes!(job_frames))
        .routes(routes!(job_frame))
        .routes(routes!(job_file))
        .routes(routes!(
            crate::datasets::create_dataset,
            crate::datasets::list_datasets
        ))
        .routes(routes!(crate::datasets::get_dataset))
        .routes(routes!(crate::datasets::export_dataset))
        .routes(routes!(events))
        .routes(routes!(healthz))
        .routes(routes!(metrics))
        .merge(crate::dashboard::router())
        .split_for_parts();
    let mut api = api;
    crate::auth::document(&mut api);
    let api = Arc::new(api);
    router
        .route(
            "/api/v1/openapi.json",
            axum::routing::get(move || {
                let api = api.clone();
                async move { Json(api.as_ref().clone()) }
            }),
        )
        // Uploads are streamed and limited by `max_upload_bytes`, not by axum's buffer limit;
        // every other body is bounded by `bound_requests`.
        .layer(axum::extract::DefaultBodyLimit::disable())
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            bound_requests,
        ))
        // Outermost: a request without the right token is answered before its body is read.
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            crate::auth::layer,
        ))
        .with_state(state)
}

fn is_upload(req: &Request) -> bool {
    req.uri().path() == "/api/v1/bags"
        && matches!(
            *req.method(),
            axum::http::Method::PUT | axum::http::Method::POST
        )
}

fn content_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
}

/// Requests other than uploads get a total time limit and a bounded body. Uploads have their
/// own limits (size, disk, idle body) in `upload`, since a big one legitimately takes long.
/// The limit covers the time until the response starts, so streamed bodies (the event stream,
/// downloads, exports) are not cut.
async fn bound_requests(
    State(s): State<Shared>,
    req: Request,
    next: axum::middleware::Next,
) -> Response {
    if is_upload(&req) {
        return next.run(req).await;
    }
    if content_length(req.headers()).is_some_and(|n| n > MAX_REQUEST_BODY as u64) {
        let e = ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            format!("request bodies are limited to {MAX_REQUEST_BODY} bytes (bags go to PUT /api/v1/bags)"),
        );
        return refuse(req, e.into_response()).await;
    }
    let req = req.map(|b| Body::new(http_body_util::Limited::new(b, MAX_REQUEST_BODY)));
    let limit = s.limits.request_timeout;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "timeout",
            format!(
                "the request took longer than {} s (--request-timeout-secs)",
                limit.as_secs_f64()
            ),
        )
        .into_response(),
    }
}

// ---------------------------------------------------------------- bags

#[derive(Debug, Deserialize, IntoParams)]
pub struct UploadQuery {
    /// A name for the bag (default: the file name of a multipart upload, else "bag").
    name: Option<String>,
}

/// Upload a bag as the raw request body (what `curl -T` sends): a bare .mcap, or a rosbag2
/// directory packed as .tar, .tar.gz or .zip. Streamed to disk; the same bytes twice give the
/// same bag.
#[utoipa::path(put, path = "/api/v1/bags", params(UploadQuery), request_body(content = Vec<u8>, content_type = "application/octet-stream"),
    responses((status = 201, body = Bag, description = "stored"), (status = 200, body = Bag, description = "already stored"), (status = 400, body = ErrorBody), (status = 408, body = ErrorBody, description = "the body sent nothing for the idle timeout"), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody), (status = 503, body = ErrorBody, description = "too many uploads in progress; see Retry-After"), (status = 507, body = ErrorBody, description = "not enough free disk space")), tag = "bags")]
async fn upload_bag_put(
    State(s): State<Shared>,
    Query(q): Query<UploadQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    upload(s, q, req).await
}

/// Upload a bag: the raw body as with PUT, or a multipart form with one file field (what the
/// dashboard sends).
#[utoipa::path(post, path = "/api/v1/bags", params(UploadQuery), request_body(content = Vec<u8>, content_type = "application/octet-stream"),
    responses((status = 201, body = Bag), (status = 200, body = Bag), (status = 400, body = ErrorBody), (status = 408, body = ErrorBody, description = "the body sent nothing for the idle timeout"), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody), (status = 503, body = ErrorBody, description = "too many uploads in progress; see Retry-After"), (status = 507, body = ErrorBody, description = "not enough free disk space")), tag = "bags")]
async fn upload_bag_post(
    State(s): State<Shared>,
    Query(q): Query<UploadQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    upload(s, q, req).await
}

async fn upload(s: Shared, q: UploadQuery, req: Request) -> Result<Response, ApiError> {
    let multipart = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"));
    let declared = content_length(req.headers());
    // Refused before anything is written: too many uploads at once, a declared size over the
    // limit (multipart framing adds a little, so only raw bodies), or not enough disk.
    let permit = match s.limits.uploads.clone().try_acquire_owned() {
        Ok(p) => p,
        Err(_) => {
            let e = ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "too_many_uploads",
                format!(
                    "{} uploads are in progress, the limit (--max-concurrent-uploads); try again shortly",
                    s.limits.max_concurrent_uploads
                ),
            );
            return Ok(refuse(req, ([(header::RETRY_AFTER, "5")], e).into_response()).await);
        }
    };
    if !multipart && declared.is_some_and(|n| n > s.limits.max_upload_bytes) {
        let e = ApiError::from(storage::UploadError::TooLarge {
            limit: s.limits.max_upload_bytes,
        });
        return Ok(refuse(req, e.into_response()).await);
    }
    if let Err(e) = s.limits.disk.admit(declared.unwrap_or(0)) {
        return Ok(refuse(req, ApiError::from(e).into_response()).await);
    }
    let idle = s.limits.upload_idle_timeout;
    let idle_err = || ApiError::from(storage::UploadError::IdleTimeout(idle.as_secs()));
    let mut rx = Receiver::new(&s.layout, s.limits.max_upload_bytes, s.limits.disk.clone()).await?;
    let mut name = q.name.clone();
    if multipart {
        let mut mp = Multipart::from_request(req, &())
            .await
            .map_err(|e| ApiError::bad_request(e.to_string()))?;
        let mut got_file = false;
        while let Some(mut field) = tokio::time::timeout(idle, mp.next_field())
            .await
            .map_err(|_| idle_err())?
            .map_err(|e| ApiError::bad_request(e.to_string()))?
        {
            if field.file_name().is_none() && got_file {
                continue;
            }
            if let Some(f) = field.file_name() {
                if name.is_none() {
                    name = Some(f.to_string());
                }
            } else if field.name() == Some("name") {
                let text = tokio::time::timeout(idle, field.text())
                    .await
                    .map_err(|_| idle_err())?
                    .map_err(|e| ApiError::bad_request(e.to_string()))?;
                name.get_or_insert(text);
                continue;
            }
            while let Some(chunk) = tokio::time::timeout(idle, field.chunk())
                .await
                .map_err(|_| idle_err())?
                .map_err(|e| ApiError::bad_request(e.to_string()))?
            {
                rx.push(&chunk).await?;
                s.upload_bytes
                    .fetch_add(chunk.len() as u64, Ordering::Relaxed);
            }
            got_file = true;
        }
    } else {
        let mut body = req.into_body().into_data_stream();
        // A body that stalls is cut after `idle` without data; a slow but steady one is not.
        while let Some(chunk) = tokio::time::timeout(idle, body.next())
            .await
            .map_err(|_| idle_err())?
        {
            let chunk =
                chunk.map_err(|e| ApiError::from(storage::UploadError::Body(e.to_string())))?;
            s.upload_bytes
                .fetch_add(chunk.len() as u64, Ordering::Relaxed);
            if let Err(e) = rx.push(&chunk).await {
                drain(&mut body).await;
                return Err(e.into());
            }
        }
    }
    // Held until the bag is stored: unpacking and hashing are part of the upload's cost.
    let _permit = permit;
    let received = rx.finish().await?;
    s.uploads_total.fetch_add(1, Ordering::Relaxed);
    if let Some(b) = s.store.bag_by_sha(&received.sha256).await? {
        return Ok((StatusCode::OK, Json(b)).into_response());
    }
    let (layout, limits) = (s.layout.clone(), s.limits.archive);
    let (received, prepared) = tokio::task::spawn_blocking(move || {
        let p = storage::prepare(&layout, &received, limits);
        (received, p)
    })
    .await
    .map_err(ApiError::internal)?;
    let prepared = prepared?;
    let name = name.unwrap_or_else(|| "bag".into());
    // Its own task: a client that goes away now does not cancel the upload into the object
    // store and the insert halfway (a bag whose objects exist and whose row never will).
    tokio::spawn(store_bag(s.clone(), received, prepared, name))
        .await
        .map_err(ApiError::internal)?
}

/// Moves a prepared upload into `bags/`, into the object store when there is one, and makes it
/// a listed bag.
async fn store_bag(
    s: Shared,
    received: storage::Received,
    prepared: storage::Prepared,
    name: String,
) -> Result<Response, ApiError> {
    let id = new_id("bag");
    let dir_rel = format!("bags/{id}");
    let staged = prepared.staged.keep();
    if let Err(e) = storage::place(&s.layout, &staged, &dir_rel) {
        let _ = std::fs::remove_dir_all(&staged);
        return Err(ApiError::internal(e));
    }
    // With object storage the bag goes up before its row exists: a bag is listed only once
    // every node can read it. The local copy stays as this node's cache.
    if let Err(e) = s
        .layout
        .blobs
        .put_dir(&s.layout.abs(&dir_rel), &dir_rel)
        .await
    {
        let _ = std::fs::remove_dir_all(s.layout.abs(&dir_rel));
        let _ = s.layout.blobs.delete_dir(&dir_rel).await;
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "storage_unavailable",
            format!("{e}; nothing was stored"),
        ));
    }
    let rel_path = format!("{dir_rel}/{}", prepared.root_rel.display());
    let new = NewBag {
        id: id.clone(),
        name,
        sha256: received.sha256.clone(),
        size_bytes: received.size as i64,
        format: prepared.format.as_str().into(),
        path: rel_path.trim_end_matches('/').to_string(),
        start_ns: prepared.time_range.map(|r| r.0 as i64),
        end_ns: prepared.time_range.map(|r| r.1 as i64),
        topics: prepared.topics,
    };
    match s.store.insert_bag(&new).await {
        Ok(b) => Ok((StatusCode::CREATED, Json(b)).into_response()),
        Err(e) => {
            let _ = std::fs::remove_dir_all(s.layout.abs(&dir_rel));
            let _ = s.layout.blobs.delete_dir(&dir_rel).await;
            // The same bytes uploaded concurrently: the other upload won.
            if let Some(b) = s.store.bag_by_sha(&received.sha256).await? {
                return Ok((StatusCode::OK, Json(b)).into_response());
            }
            Err(e.into())
        }
    }
}

/// A refusal sent before the body was read. A client that waits for `100 Continue` gets it at
/// once and never sends the body; any other client's body is drained first (bounded), so that
/// it reads the refusal instead of a broken pipe.
async fn refuse(req: Request, resp: Response) -> Response {
    let waits = req
        .headers()
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("100-continue"));
    if !waits {
        drain(&mut req.into_body().into_data_stream()).await;
    }
    resp
}

/// Reads and drops the rest of a refused body (bounded), so that a client which sends the
/// whole body before reading the response still gets the error instead of a broken pipe.
async fn drain(body: &mut axum::body::BodyDataStream) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let mut left: i64 = 1 << 30;
    while left > 0 {
        match tokio::time::timeout_at(deadline, body.next()).await {
            Ok(Some(Ok(c))) => left -= c.len() as i64,
            _ => break,
        }
    }
}

pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{}", uuid::Uuid::new_v4().simple())
}

#[derive(Serialize, ToSchema)]
struct BagList {
    bags: Vec<Bag>,
}

/// A detector the workers offer: jobs choose it by name (`detector.model`).
#[derive(Debug, Serialize, ToSchema)]
struct Detector {
    name: String,
    /// SHA-256 of the model file, hex.
    sha256: String,
}

#[derive(Debug, Serialize, ToSchema)]
struct DetectorList {
    detectors: Vec<Detector>,
}

/// The detectors the workers have registered, by name: what `detector.model` of a job config
/// may name (none = the workers' default).
#[utoipa::path(get, path = "/api/v1/detectors", responses((status = 200, body = DetectorList)), tag = "jobs")]
async fn list_detectors(State(s): State<Shared>) -> Result<Json<DetectorList>, ApiError> {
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

/// All stored bags, oldest first.
#[utoipa::path(get, path = "/api/v1/bags", responses((status = 200, body = BagList)), tag = "bags")]
async fn list_bags(State(s): State<Shared>) -> Result<Json<BagList>, ApiError> {
    Ok(Json(BagList {
        bags: s.store.bags().await?,
    }))
}

/// One bag with its topics.
#[utoipa::path(get, path = "/api/v1/bags/{id}", params(("id" = String, Path)), responses((status = 200, body = Bag), (status = 404, body = ErrorBody)), tag = "bags")]
async fn get_bag(State(s): State<Shared>, Path(id): Path<String>) -> Result<Json<Bag>, ApiError> {
    s.store
        .bag(&id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("no bag {id}")))
}

/// Delete a bag and its files; refused while a queued or running job uses it.
#[utoipa::path(delete, path = "/api/v1/bags/{id}", params(("id" = String, Path)), responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "bags")]
async fn delete_bag(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    s.store.delete_bag(&id).await?;
    let _ = tokio::fs::remove_dir_all(s.layout.abs(&format!("bags/{id}"))).await;
    if let Err(e) = s.layout.blobs.delete_dir(&format!("bags/{id}")).await {
        tracing::warn!("bag {id}: its objects stay in the store: {e}");
    }
    Ok(StatusCode::NO_CONTENT)
}

// ---------------------------------------------------------------- jobs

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
    responses((status = 201, body = Job), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "too many queued jobs"), (status = 422, body = ErrorBody, description = "invalid config: `field` names the field")), tag = "jobs")]
async fn create_job(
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
    let parts = req.parts.unwrap_or(1);
    let max = lidarlabel_worker::plan::part::MAX_PARTS as i64;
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
            &new_id("job"),
            &req.bag,
            &config,
            parts,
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
struct JobList {
    jobs: Vec<Job>,
    total: i64,
    limit: i64,
    offset: i64,
}

/// Jobs, newest first.
#[utoipa::path(get, path = "/api/v1/jobs", params(JobQuery), responses((status = 200, body = JobList), (status = 400, body = ErrorBody)), tag = "jobs")]
async fn list_jobs(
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

async fn job_or_404(s: &Shared, id: &str) -> Result<Job, ApiError> {
    s.store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))
}

/// A job: state, progress, frames/s, stage timings, attempts, error, result counts.
#[utoipa::path(get, path = "/api/v1/jobs/{id}", params(("id" = String, Path)), responses((status = 200, body = Job), (status = 404, body = ErrorBody)), tag = "jobs")]
async fn get_job(State(s): State<Shared>, Path(id): Path<String>) -> Result<Json<Job>, ApiError> {
    Ok(Json(job_or_404(&s, &id).await?))
}

/// How a job was cut into parts, and each part's state, worker and bytes read from the
/// object store (no parts for a job labelled whole).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/parts", params(("id" = String, Path)), responses((status = 200, body = crate::store::JobParts), (status = 404, body = ErrorBody)), tag = "jobs")]
async fn job_parts(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<crate::store::JobParts>, ApiError> {
    Ok(Json(s.store.job_parts(&id).await?))
}

/// Delete a job that is not running, with its results.
#[utoipa::path(delete, path = "/api/v1/jobs/{id}", params(("id" = String, Path)), responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "jobs")]
async fn delete_job(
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
async fn cancel_job(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    let job = s.store.cancel(&id).await?;
    let _ = s.events.send(job.clone());
    Ok(Json(job))
}

/// Queue a failed or canceled job again.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/retry", params(("id" = String, Path)), responses((status = 200, body = Job), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "jobs")]
async fn retry_job(State(s): State<Shared>, Path(id): Path<String>) -> Result<Json<Job>, ApiError> {
    let job = s.store.retry(&id).await?;
    let _ = s.events.send(job.clone());
    Ok(Json(job))
}

// ---------------------------------------------------------------- results

#[derive(Serialize, ToSchema)]
struct FrameList {
    frames: Vec<Frame>,
}

/// Per-frame statistics of a succeeded job.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames", params(("id" = String, Path)), responses((status = 200, body = FrameList), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
async fn job_frames(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<FrameList>, ApiError> {
    succeeded(&s, &id).await?;
    Ok(Json(FrameList {
        frames: s.store.frames(&id).await?,
    }))
}

#[derive(Serialize, ToSchema)]
struct FrameDetail {
    #[serde(flatten)]
    frame: Frame,
    boxes: Vec<Box3>,
}

/// One frame of a succeeded job: its counts, cameras and boxes.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames/{frame}", params(("id" = String, Path), ("frame" = i64, Path)), responses((status = 200, body = FrameDetail), (status = 404, body = ErrorBody)), tag = "results")]
async fn job_frame(
    State(s): State<Shared>,
    Path((id, frame)): Path<(String, i64)>,
) -> Result<Json<FrameDetail>, ApiError> {
    succeeded(&s, &id).await?;
    let (frame, boxes) = s
        .store
        .frame(&id, frame)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("job {id} has no frame {frame}")))?;
    Ok(Json(FrameDetail { frame, boxes }))
}

async fn succeeded(s: &Shared, id: &str) -> Result<Job, ApiError> {
    let job = job_or_404(s, id).await?;
    if job.state != JobState::Succeeded {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "not_finished",
            format!(
                "job {id} is {}; results exist once it has succeeded",
                job.state.as_str()
            ),
        ));
    }
    Ok(job)
}

/// Download a file of the dataset: points.parquet, boxes.parquet, frames.parquet, candidates.parquet (the fate of every 2D box) or summary.json.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/{file}", params(("id" = String, Path), ("file" = String, Path, description = "points.parquet | boxes.parquet | frames.parquet | candidates.parquet | summary.json")),
    responses((status = 200, content_type = "application/vnd.apache.parquet"), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
async fn job_file(
    State(s): State<Shared>,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let content_type = match file.as_str() {
        "points.parquet" | "boxes.parquet" | "frames.parquet" | "candidates.parquet" => {
            "application/vnd.apache.parquet"
        }
        "summary.json" => "application/json",
        _ => {
            return Err(ApiError::not_found(format!(
                "no file {file}: points.parquet, boxes.parquet, frames.parquet, candidates.parquet or summary.json"
            )))
        }
    };
    let job = succeeded(&s, &id).await?;
    let dir = job
        .result_dir
        .ok_or_else(|| ApiError::internal(format!("job {id} has no result directory")))?;
    let local = s
        .layout
        .local_dataset(&dir)
        .await
        .map_err(ApiError::internal)?;
    let f = match tokio::fs::File::open(local.join(&file)).await {
        Ok(f) => f,
        // Datasets of earlier versions have no candidates.parquet.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && file == "candidates.parquet" => {
            return Err(ApiError::not_found(format!(
                "job {id}'s dataset has no {file}: it was made by a lidarlabel that did not write it"
            )))
        }
        Err(e) => return Err(ApiError::internal(format!("{file}: {e}"))),
    };
    let len = f.metadata().await.map(|m| m.len()).ok();
    let mut headers = HeaderMap::new();
    headers.insert(header::CONTENT_TYPE, content_type.parse().expect("static"));
    if let Some(len) = len {
        headers.insert(header::CONTENT_LENGTH, len.into());
    }
    let disposition = format!("attachment; filename=\"{id}-{file}\"");
    headers.insert(
        header::CONTENT_DISPOSITION,
        disposition.parse().map_err(ApiError::internal)?,
    );
    Ok((
        headers,
        Body::from_stream(tokio_util::io::ReaderStream::new(f)),
    )
        .into_response())
}

// ---------------------------------------------------------------- events, health, metrics

/// Server-sent events: `job` events carry the job object whenever its state or progress
/// changes, in any process that shares the database.
#[utoipa::path(get, path = "/api/v1/events", responses((status = 200, content_type = "text/event-stream")), tag = "events")]
async fn events(State(s): State<Shared>) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let rx = s.events.subscribe();
    let stream = tokio_stream::wrappers::BroadcastStream::new(rx).filter_map(|j| async move {
        let j = j.ok()?;
        Some(Ok(Event::default()
            .event("job")
            .id(j.id.clone())
            .data(serde_json::to_string(&j).ok()?)))
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}

/// Watches the job table and broadcasts changes. The database drives it, so progress made
/// by worker processes and other API nodes shows up too.
pub async fn watch_jobs(s: Shared) {
    let mut seen: HashMap<String, (JobState, i64, bool, i64)> = HashMap::new();
    let mut since = 0i64;
    loop {
        if let Ok(jobs) = s.store.jobs_changed_since(since).await {
            for j in jobs {
                // Stamps come from the writers' clocks, which on several machines differ
                // by a little: the window re-reads the last 10 s (deduplicated by `seen`).
                since = since.max(j.updated_at - 10_000);
                let key = (
                    j.state,
                    j.progress.frames_done,
                    j.cancel_requested,
                    j.attempts,
                );
                if seen.get(&j.id) != Some(&key) {
                    seen.insert(j.id.clone(), key);
                    let _ = s.events.send(j);
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[derive(Serialize, ToSchema)]
struct Health {
    status: String,
}

/// Liveness: the server answers and its database does.
#[utoipa::path(get, path = "/healthz", responses((status = 200, body = Health), (status = 503, body = ErrorBody)), tag = "ops")]
async fn healthz(State(s): State<Shared>) -> Result<Json<Health>, ApiError> {
    sqlx::query("SELECT 1")
        .execute(s.store.pool())
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                e.to_string(),
            )
        })?;
    Ok(Json(Health {
        status: "ok".into(),
    }))
}

/// Prometheus metrics: jobs by state, frames processed, per-frame stage latency histograms,
/// upload bytes.
#[utoipa::path(get, path = "/metrics", responses((status = 200, content_type = "text/plain")), tag = "ops")]
async fn metrics(State(s): State<Shared>) -> Result<Response, ApiError> {
    use std::fmt::Write;
    let mut out = String::new();
    let counts = s.store.job_counts().await?;
    let _ = writeln!(
        out,
        "# HELP lidarlabel_jobs Jobs by state.\n# TYPE lidarlabel_jobs gauge"
    );
    for st in JobState::ALL {
        let n = counts
            .iter()
            .find(|(k, _)| k == st.as_str())
            .map_or(0, |(_, n)| *n);
        let _ = writeln!(out, "lidarlabel_jobs{{state=\"{}\"}} {n}", st.as_str());
    }
    let _ = writeln!(out, "# HELP lidarlabel_frames_processed_total Frames labelled by running and succeeded jobs.\n# TYPE lidarlabel_frames_processed_total counter");
    let _ = writeln!(
        out,
        "lidarlabel_frames_processed_total {}",
        s.store.frames_processed().await?
    );
    let buckets = [1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0];
    let _ = writeln!(out, "# HELP lidarlabel_stage_latency_ms Per-frame latency of a pipeline stage, ms.\n# TYPE lidarlabel_stage_latency_ms histogram");
    for (stage, col) in [
        ("decode", "decode_ms"),
        ("detect", "detect_ms"),
        ("fuse", "fuse_ms"),
    ] {
        let (cum, sum, n) = s.store.stage_histogram(col, &buckets).await?;
        for (b, c) in buckets.iter().zip(&cum) {
            let _ = writeln!(
                out,
                "lidarlabel_stage_latency_ms_bucket{{stage=\"{stage}\",le=\"{b}\"}} {c}"
            );
        }
        let _ = writeln!(
            out,
            "lidarlabel_stage_latency_ms_bucket{{stage=\"{stage}\",le=\"+Inf\"}} {n}"
        );
        let _ = writeln!(
            out,
            "lidarlabel_stage_latency_ms_sum{{stage=\"{stage}\"}} {sum}"
        );
        let _ = writeln!(
            out,
            "lidarlabel_stage_latency_ms_count{{stage=\"{stage}\"}} {n}"
        );
    }
    let _ = writeln!(out, "# HELP lidarlabel_upload_bytes_total Bytes received by bag uploads on this node.\n# TYPE lidarlabel_upload_bytes_total counter");
    let _ = writeln!(
        out,
        "lidarlabel_upload_bytes_total {}",
        s.upload_bytes.load(Ordering::Relaxed)
    );
    let _ = writeln!(out, "# HELP lidarlabel_uploads_total Completed bag uploads on this node.\n# TYPE lidarlabel_uploads_total counter");
    let _ = writeln!(
        out,
        "lidarlabel_uploads_total {}",
        s.uploads_total.load(Ordering::Relaxed)
    );
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}
