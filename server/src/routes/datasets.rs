//! Datasets: named sets of succeeded jobs with a reproducible train/val split, exported as a
//! streamed tar in the formats of `lidarlabel_worker::export`.

use std::io::Write;

use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use lidarlabel_worker::{
    export,
    export::{ClassMap, Format, JobInput, Request, Subset},
};
use serde::{Deserialize, Serialize};
use sqlx::Row;
use utoipa::{IntoParams, ToSchema};

use crate::data_dir::Layout;
use crate::error::{ApiError, ErrorBody};
use crate::job_db::{now_ms, JobState, Store, StoreError};
use crate::routes::review::{counts, ReviewCounts};
use crate::state::{new_id, Shared};
use lidarlabel_worker::export::review::fold;

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Split {
    /// Split whole jobs or single frames.
    #[serde(default = "default_by")]
    pub by: SplitBy,
    /// Share of frames (or jobs) in `val`, 0..1.
    #[serde(default = "default_fraction")]
    pub val_fraction: f64,
    #[serde(default)]
    pub seed: u64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SplitBy {
    Frame,
    Job,
}

fn default_by() -> SplitBy {
    SplitBy::Frame
}
fn default_fraction() -> f64 {
    0.2
}

impl Default for Split {
    fn default() -> Self {
        Split {
            by: SplitBy::Frame,
            val_fraction: 0.2,
            seed: 0,
        }
    }
}

impl Split {
    pub fn subsets(&self, job: &str, frames: u32) -> Vec<Subset> {
        match self.by {
            SplitBy::Job => {
                vec![export::split_of(self.seed, job, self.val_fraction); frames as usize]
            }
            SplitBy::Frame => (0..frames)
                .map(|f| export::split_of(self.seed, &format!("{job}/{f}"), self.val_fraction))
                .collect(),
        }
    }
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Dataset {
    pub id: String,
    pub name: String,
    pub jobs: Vec<String>,
    pub split: Split,
    pub frames: u64,
    pub train_frames: u64,
    pub val_frames: u64,
    /// Export formats it can be exported in now: kitti, kitti_tracking, openpcdet, parquet,
    /// mcap, less those that need a bag one of its jobs lost.
    pub formats: Vec<String>,
    /// What it lost, when it did: the jobs whose bag was deleted and the formats that went
    /// with it.
    pub degraded: Option<String>,
    /// Exports only once every frame of every job is marked reviewed (409 until then).
    pub require_review: bool,
    /// The review of its jobs, summed: every export uses the corrections.
    pub review: ReviewCounts,
    pub created_at: String,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDataset {
    pub name: String,
    /// Ids of succeeded jobs.
    pub jobs: Vec<String>,
    #[serde(default)]
    pub split: Split,
    /// Refuse exports (409) while any frame of its jobs is not marked reviewed.
    #[serde(default)]
    pub require_review: bool,
}

async fn dataset_from_row(store: &Store, r: &sqlx::any::AnyRow) -> Result<Dataset, StoreError> {
    let jobs: Vec<String> = serde_json::from_str(r.get::<&str, _>("jobs")).unwrap_or_default();
    let split: Split = serde_json::from_str(r.get::<&str, _>("split")).unwrap_or_default();
    let (mut train, mut val) = (0u64, 0u64);
    let mut lost = Vec::new();
    let mut review = ReviewCounts::default();
    for j in &jobs {
        let job = store.job(j).await?;
        let n = counts(
            &fold(&store.edits(j).await?),
            job.as_ref()
                .and_then(|j| j.progress.frames_total)
                .unwrap_or(0)
                .max(0) as u64,
        );
        review.reviewed += n.reviewed;
        review.accepted += n.accepted;
        review.changed += n.changed;
        review.deleted += n.deleted;
        review.added += n.added;
        review.frames += n.frames;
        review.frames_reviewed += n.frames_reviewed;
        review.frames_left += n.frames_left;
        if job.as_ref().is_some_and(|j| j.degraded.is_some()) {
            lost.push(j.clone());
        }
        let frames = job.and_then(|j| j.progress.frames_total).unwrap_or(0) as u32;
        for s in split.subsets(j, frames) {
            match s {
                Subset::Train => train += 1,
                Subset::Val => val += 1,
            }
        }
    }
    let created: i64 = r.get("created_at");
    Ok(Dataset {
        id: r.get("id"),
        name: r.get("name"),
        jobs,
        split,
        frames: train + val,
        train_frames: train,
        val_frames: val,
        formats: Format::ALL
            .iter()
            .filter(|f| lost.is_empty() || !f.needs_bag())
            .map(|f| f.as_str().to_string())
            .collect(),
        degraded: (!lost.is_empty()).then(|| {
            format!(
                "the bag of job(s) {} was deleted: it exports as {} only",
                lost.join(", "),
                Format::ALL
                    .iter()
                    .filter(|f| !f.needs_bag())
                    .map(|f| f.as_str())
                    .collect::<Vec<_>>()
                    .join(" and ")
            )
        }),
        require_review: r.get::<i64, _>("require_review") != 0,
        review,
        created_at: time::OffsetDateTime::from_unix_timestamp_nanos(created as i128 * 1_000_000)
            .ok()
            .and_then(|t| {
                t.format(&time::format_description::well_known::Rfc3339)
                    .ok()
            })
            .unwrap_or_default(),
    })
}

/// A dataset by id or by name.
pub async fn find(store: &Store, key: &str) -> Result<Option<Dataset>, StoreError> {
    let r = sqlx::query("SELECT * FROM datasets WHERE id = $1 OR name = $2")
        .bind(key)
        .bind(key)
        .fetch_optional(store.pool())
        .await?;
    match r {
        Some(r) => Ok(Some(dataset_from_row(store, &r).await?)),
        None => Ok(None),
    }
}

pub async fn create(store: &Store, req: NewDataset) -> Result<Dataset, ApiError> {
    if req.name.trim().is_empty() || req.name.len() > 200 {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_dataset",
            "name must be 1 to 200 characters",
        ));
    }
    if req.jobs.is_empty() {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_dataset",
            "jobs is empty",
        ));
    }
    if !(0.0..=1.0).contains(&req.split.val_fraction) {
        return Err(ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "invalid_dataset",
            message: format!(
                "split.val_fraction {} is not in [0, 1]",
                req.split.val_fraction
            ),
            field: Some("/split/val_fraction".into()),
        });
    }
    for j in &req.jobs {
        let job = store
            .job(j)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no job {j}")))?;
        if job.state != JobState::Succeeded {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "not_finished",
                format!(
                    "job {j} is {}; a dataset holds succeeded jobs only",
                    job.state.as_str()
                ),
            ));
        }
    }
    let id = new_id("ds");
    let r = sqlx::query(
        "INSERT INTO datasets (id, name, jobs, split, require_review, created_at) VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(&id)
    .bind(&req.name)
    .bind(serde_json::to_string(&req.jobs).unwrap_or_default())
    .bind(serde_json::to_string(&req.split).unwrap_or_default())
    .bind(req.require_review as i64)
    .bind(now_ms())
    .execute(store.pool())
    .await;
    if let Err(sqlx::Error::Database(e)) = &r {
        if e.is_unique_violation() {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                format!("a dataset named '{}' exists", req.name),
            ));
        }
    }
    r.map_err(StoreError::from)?;
    find(store, &id)
        .await?
        .ok_or_else(|| ApiError::internal("dataset vanished"))
}

/// The export request of a dataset: every job's dataset directory, bag, config and split.
pub async fn request(
    store: &Store,
    layout: &Layout,
    ds: &Dataset,
    format: Format,
) -> Result<Request, ApiError> {
    if ds.require_review && ds.review.frames_left > 0 {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "review_incomplete",
            format!(
                "dataset {} requires review: {} of its {} frames are not marked reviewed yet",
                ds.name, ds.review.frames_left, ds.review.frames
            ),
        ));
    }
    let mut jobs = Vec::new();
    let mut manifest_jobs = Vec::new();
    for id in &ds.jobs {
        let job = store
            .job(id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("dataset job {id} no longer exists")))?;
        if job.state != JobState::Succeeded {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "not_finished",
                format!("job {id} is {}", job.state.as_str()),
            ));
        }
        let bag = match store.bag(&job.bag).await? {
            Some(b) => Some(b),
            None if !format.needs_bag() => None,
            None => {
                return Err(ApiError::new(
                    StatusCode::CONFLICT,
                    "bag_deleted",
                    format!(
                        "the bag of job {id} was deleted, and the {} export needs it (its images, calibration or messages); the parquet and openpcdet exports do not",
                        format.as_str()
                    ),
                ))
            }
        };
        let dir = job
            .result_dir
            .clone()
            .ok_or_else(|| ApiError::internal(format!("job {id} has no result directory")))?;
        let frames = job.progress.frames_total.unwrap_or(0) as u32;
        let config: lidarlabel_worker::Config =
            serde_json::from_value(job.config.clone()).map_err(ApiError::internal)?;
        let (revision, log) = store.review_at(id).await?;
        let edits: Vec<_> = log.into_iter().map(|e| e.edit).collect();
        let corrections = fold(&edits);
        manifest_jobs.push(serde_json::json!({
            "id": id, "frames": frames, "config": job.config,
            "review": {"revision": revision, "counts": counts(&corrections, frames as u64)},
            "bag": match &bag {
                Some(bag) => serde_json::json!({"id": bag.id, "name": bag.name, "sha256": bag.sha256}),
                None => serde_json::json!({"id": job.bag, "deleted": true}),
            },
        }));
        jobs.push(JobInput {
            job: id.clone(),
            dir: layout
                .local_dataset(&dir)
                .await
                .map_err(ApiError::internal)?,
            // A format that needs no bag never opens it.
            bag: match &bag {
                Some(bag) => layout
                    .local_bag(&bag.path)
                    .await
                    .map_err(ApiError::internal)?,
                None => std::path::PathBuf::new(),
            },
            config,
            subsets: ds.split.subsets(id, frames),
            frames,
            corrections,
        });
    }
    let mut req = Request {
        name: ds.name.clone(),
        format,
        jobs,
        reference_camera: None,
        classes: ClassMap::default(),
        min_quality: 0.0,
        manifest: serde_json::Value::Null,
    };
    let classes = tokio::task::block_in_place(|| export::mcap_class_list(&req))
        .map_err(ApiError::internal)?;
    req.manifest = serde_json::json!({"name": ds.name, "id": ds.id, "jobs": manifest_jobs, "classes": classes, "split": ds.split, "review": ds.review});
    Ok(req)
}

// ---------------------------------------------------------------- routes

#[derive(Serialize, ToSchema)]
pub struct DatasetList {
    pub datasets: Vec<Dataset>,
}

/// Create a dataset from succeeded jobs.
#[utoipa::path(post, path = "/api/v1/datasets", request_body = NewDataset,
    responses((status = 201, body = Dataset), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)), tag = "datasets")]
pub async fn create_dataset(
    State(s): State<Shared>,
    body: Bytes,
) -> Result<(StatusCode, Json<Dataset>), ApiError> {
    let req: NewDataset = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_request",
            format!("dataset request: {e}"),
        )
    })?;
    Ok((StatusCode::CREATED, Json(create(&s.store, req).await?)))
}

/// All datasets.
#[utoipa::path(get, path = "/api/v1/datasets", responses((status = 200, body = DatasetList)), tag = "datasets")]
pub async fn list_datasets(State(s): State<Shared>) -> Result<Json<DatasetList>, ApiError> {
    let rows = sqlx::query("SELECT * FROM datasets ORDER BY created_at, id")
        .fetch_all(s.store.pool())
        .await
        .map_err(StoreError::from)?;
    let mut out = Vec::new();
    for r in &rows {
        out.push(dataset_from_row(&s.store, r).await?);
    }
    Ok(Json(DatasetList { datasets: out }))
}

/// One dataset, by id or name.
#[utoipa::path(get, path = "/api/v1/datasets/{id}", params(("id" = String, Path)), responses((status = 200, body = Dataset), (status = 404, body = ErrorBody)), tag = "datasets")]
pub async fn get_dataset(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Dataset>, ApiError> {
    find(&s.store, &id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("no dataset {id}")))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct ExportQuery {
    /// kitti, kitti_tracking, openpcdet, parquet or mcap
    format: String,
    /// Leave out the boxes of lower `quality` (0-1), their points unlabelled; default 0 (all)
    min_quality: Option<f32>,
    /// KITTI formats: the camera whose frame the labels use (default: the one looking most
    /// nearly forward), or `all` for one KITTI tree per camera
    reference_camera: Option<String>,
}

/// A `std::io::Write` that hands full chunks to the HTTP body; it blocks when the client reads
/// slowly, so the export never runs ahead of the network by more than a few chunks.
struct ChannelWriter {
    tx: tokio::sync::mpsc::Sender<Result<Bytes, std::io::Error>>,
    buf: Vec<u8>,
}

impl Write for ChannelWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= 1 << 16 {
            self.flush()?;
        }
        Ok(data.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        if !self.buf.is_empty() {
            let chunk = Bytes::from(std::mem::take(&mut self.buf));
            self.tx.blocking_send(Ok(chunk)).map_err(|_| {
                std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client went away")
            })?;
        }
        Ok(())
    }
}

/// Download a dataset as a .tar in a training format, streamed as it is produced.
#[utoipa::path(get, path = "/api/v1/datasets/{id}/export", params(("id" = String, Path), ExportQuery),
    responses((status = 200, content_type = "application/x-tar"), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "datasets")]
pub async fn export_dataset(
    State(s): State<Shared>,
    Path(id): Path<String>,
    Query(q): Query<ExportQuery>,
) -> Result<Response, ApiError> {
    let format: Format = q
        .format
        .parse()
        .map_err(|e: export::ExportError| ApiError::bad_request(e.to_string()))?;
    let ds = find(&s.store, &id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no dataset {id}")))?;
    let min_quality = q.min_quality.unwrap_or(0.0);
    if !(0.0..=1.0).contains(&min_quality) {
        return Err(ApiError::bad_request(format!(
            "min_quality must be in [0, 1], not {min_quality}"
        )));
    }
    let mut req = request(&s.store, &s.layout, &ds, format).await?;
    req.min_quality = min_quality;
    req.reference_camera = q.reference_camera.clone();
    if min_quality > 0.0 {
        req.manifest["min_quality"] = serde_json::Value::from(min_quality);
    }
    if req.reference_camera.is_some() {
        // Refused before the status line: a camera no job has is the caller's mistake.
        let r = req.clone();
        // Anything else it meets, the export itself reports, as it always has.
        if let Ok(Err(e @ export::ExportError::NoCamera { .. })) =
            tokio::task::spawn_blocking(move || export::check_reference_camera(&r)).await
        {
            return Err(ApiError::bad_request(e.to_string()));
        }
    }
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let prefix = format!("{}-{}", ds.name.replace(['/', '\\', ' '], "_"), q.format);
    let name = prefix.clone();
    tokio::task::spawn_blocking(move || {
        let w = ChannelWriter {
            tx: tx.clone(),
            buf: Vec::new(),
        };
        let mut sink = export::TarSink::new(w, &prefix);
        let r = export::export(&req, &mut sink)
            .and_then(|_| sink.finish())
            .and_then(|mut w| {
                w.flush().map_err(|e| export::ExportError::Io {
                    path: "tar".into(),
                    message: e.to_string(),
                })
            });
        if let Err(e) = r {
            tracing::warn!("export of dataset {} failed: {e}", req.name);
            // The status line is gone already: end the body with an error, so the client sees
            // a truncated download rather than a tar that looks complete.
            let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
        }
    });
    let stream = tokio_stream::wrappers::ReceiverStream::new(rx);
    let disposition = format!("attachment; filename=\"{name}.tar\"");
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}
