//! A job's results: per-frame statistics, one frame with its boxes, one track's boxes across
//! frames, the dataset's files.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::{ApiError, ErrorBody};
use crate::job_db::{Box3, Frame, Job, JobState};
use crate::routes::jobs::job_or_404;
use crate::state::Shared;

#[derive(Serialize, ToSchema)]
pub(crate) struct FrameList {
    frames: Vec<Frame>,
}

/// Per-frame statistics of a succeeded job.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames", params(("id" = String, Path)), responses((status = 200, body = FrameList), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
pub(crate) async fn job_frames(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<FrameList>, ApiError> {
    succeeded(&s, &id).await?;
    Ok(Json(FrameList {
        frames: s.store.frames(&id).await?,
    }))
}

#[derive(Serialize, ToSchema)]
pub(crate) struct FrameDetail {
    #[serde(flatten)]
    frame: Frame,
    boxes: Vec<Box3>,
}

/// One frame of a succeeded job: its counts, cameras and boxes.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames/{frame}", params(("id" = String, Path), ("frame" = i64, Path)), responses((status = 200, body = FrameDetail), (status = 404, body = ErrorBody)), tag = "results")]
pub(crate) async fn job_frame(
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

#[derive(Serialize, ToSchema)]
pub(crate) struct TrackDetail {
    track: i64,
    /// Its boxes, one per frame it was seen in, in frame order.
    boxes: Vec<Box3>,
}

/// One track of a succeeded job: its boxes across the frames (`track` of the boxes).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/tracks/{track}", params(("id" = String, Path), ("track" = i64, Path)), responses((status = 200, body = TrackDetail), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
pub(crate) async fn job_track(
    State(s): State<Shared>,
    Path((id, track)): Path<(String, i64)>,
) -> Result<Json<TrackDetail>, ApiError> {
    succeeded(&s, &id).await?;
    let boxes = s.store.track(&id, track).await?;
    if boxes.is_empty() {
        return Err(ApiError::not_found(format!(
            "job {id} has no track {track}"
        )));
    }
    Ok(Json(TrackDetail { track, boxes }))
}

#[derive(Serialize, ToSchema)]
pub(crate) struct BoxList {
    /// By ascending `quality`, then frame and instance: the machine's boxes, each with what
    /// review did to it (`review`).
    boxes: Vec<Box3>,
    /// Boxes of the job at or under `max_quality`, listed or not.
    total: i64,
}

#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
pub(crate) struct BoxQuery {
    /// Only boxes of at most this quality (0-1); default 1 (all)
    max_quality: Option<f64>,
    /// How many to list (1-1000); default 50
    limit: Option<i64>,
}

/// The boxes of a succeeded job to doubt first: by ascending `quality` (the review queue).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/boxes", params(("id" = String, Path), BoxQuery), responses((status = 200, body = BoxList), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
pub(crate) async fn job_boxes(
    State(s): State<Shared>,
    Path(id): Path<String>,
    axum::extract::Query(q): axum::extract::Query<BoxQuery>,
) -> Result<Json<BoxList>, ApiError> {
    let max_quality = q.max_quality.unwrap_or(1.0);
    if !(0.0..=1.0).contains(&max_quality) {
        return Err(ApiError::bad_request(format!(
            "max_quality must be in [0, 1], not {max_quality}"
        )));
    }
    let limit = q.limit.unwrap_or(50);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::bad_request(format!(
            "limit must be in [1, 1000], not {limit}"
        )));
    }
    succeeded(&s, &id).await?;
    let (mut boxes, total) = s.store.doubtful_boxes(&id, max_quality, limit).await?;
    // What review did to each: a reviewer works down the queue and sees where they are.
    let review = lidarlabel_worker::export::review::fold(&s.store.edits(&id).await?);
    for b in &mut boxes {
        if let Some(st) = review.boxes.get(&(b.frame as u32, b.instance as u32)) {
            b.review = Some(st.review.map_or("deleted", |r| r.as_str()).to_string());
        }
    }
    Ok(Json(BoxList { boxes, total }))
}

pub(crate) async fn succeeded(s: &Shared, id: &str) -> Result<Job, ApiError> {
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

#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
pub(crate) struct FileQuery {
    /// points.parquet and boxes.parquet with the review's corrections applied (deleted boxes
    /// gone, changed and added ones as the reviewer left them, points inside a box a person
    /// placed take its label); default false: the machine's output as written
    #[serde(default)]
    corrected: bool,
}

/// Download a file of the dataset: points.parquet, boxes.parquet, frames.parquet, candidates.parquet (the fate of every 2D box) or summary.json.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/{file}", params(("id" = String, Path), ("file" = String, Path, description = "points.parquet | boxes.parquet | frames.parquet | candidates.parquet | summary.json"), FileQuery),
    responses((status = 200, content_type = "application/vnd.apache.parquet"), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "results")]
pub(crate) async fn job_file(
    State(s): State<Shared>,
    Path((id, file)): Path<(String, String)>,
    axum::extract::Query(q): axum::extract::Query<FileQuery>,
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
    // Held until the response is built: the opened file stays readable after the temporary
    // name is gone.
    let mut corrected_tables = None;
    let path = if q.corrected && (file == "points.parquet" || file == "boxes.parquet") {
        let edits = s.store.edits(&id).await?;
        let input = lidarlabel_worker::export::JobInput {
            job: id.clone(),
            dir: local.clone(),
            bag: Default::default(),
            config: Default::default(),
            subsets: Vec::new(),
            frames: 0,
            corrections: lidarlabel_worker::export::review::fold(&edits),
        };
        let with_points = file == "points.parquet";
        let t = tokio::task::spawn_blocking(move || {
            lidarlabel_worker::export::corrected_tables(&input, 0.0, with_points)
        })
        .await
        .map_err(ApiError::internal)?
        .map_err(ApiError::internal)?;
        let p = match &t.points {
            Some(points) => points.path().to_path_buf(),
            None => t.boxes.path().to_path_buf(),
        };
        corrected_tables = Some(t);
        p
    } else {
        local.join(&file)
    };
    let f = match tokio::fs::File::open(&path).await {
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
    drop(corrected_tables);
    let disposition = format!(
        "attachment; filename=\"{id}-{}{file}\"",
        if q.corrected { "corrected-" } else { "" }
    );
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
