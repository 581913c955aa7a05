//! The event stream of job changes (`/api/v1/events`), health and metrics.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::{Stream, StreamExt};
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::{ApiError, ErrorBody};
use crate::job_db::JobState;
use crate::state::Shared;

/// Server-sent events: `job` events carry the job object whenever its state or progress
/// changes, in any process that shares the database.
#[utoipa::path(get, path = "/api/v1/events", responses((status = 200, content_type = "text/event-stream")), tag = "events")]
pub(crate) async fn events(
    State(s): State<Shared>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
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
pub(crate) struct Health {
    status: String,
}

/// Liveness: the server answers and its database does.
#[utoipa::path(get, path = "/healthz", responses((status = 200, body = Health), (status = 503, body = ErrorBody)), tag = "ops")]
pub(crate) async fn healthz(State(s): State<Shared>) -> Result<Json<Health>, ApiError> {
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
pub(crate) async fn metrics(State(s): State<Shared>) -> Result<Response, ApiError> {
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
