//! The application: every route of the API (`/api/v1`, one module per resource in
//! `routes/`), documented in the OpenAPI description it serves, and the bounds every request
//! passes.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::error::{ApiError, ErrorBody};
use crate::routes::bags::refuse;
use crate::routes::{bags, dashboard, datasets, detectors, events, jobs, results, review};
use crate::state::{Shared, MAX_REQUEST_BODY};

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
        .routes(routes!(bags::upload_bag_put, bags::upload_bag_post))
        .routes(routes!(bags::list_bags))
        .routes(routes!(detectors::list_detectors))
        .routes(routes!(bags::get_bag, bags::delete_bag))
        .routes(routes!(jobs::create_job, jobs::list_jobs))
        .routes(routes!(jobs::get_job, jobs::delete_job))
        .routes(routes!(jobs::cancel_job))
        .routes(routes!(jobs::retry_job))
        .routes(routes!(jobs::job_parts))
        .routes(routes!(results::job_frames))
        .routes(routes!(results::job_frame))
        .routes(routes!(results::job_track))
        .routes(routes!(results::job_boxes))
        .routes(routes!(results::job_file))
        .routes(routes!(review::get_review, review::post_review))
        .routes(routes!(datasets::create_dataset, datasets::list_datasets))
        .routes(routes!(datasets::get_dataset))
        .routes(routes!(datasets::export_dataset))
        .routes(routes!(events::events))
        .routes(routes!(events::healthz))
        .routes(routes!(events::metrics))
        .merge(dashboard::router())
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

pub(crate) fn content_length(headers: &HeaderMap) -> Option<u64> {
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
        Err(_) => {
            tracing::info!(
                limit_s = limit.as_secs_f64(),
                "request timed out (--request-timeout-secs)"
            );
            ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "timeout",
                format!(
                    "the request took longer than {} s, the server's limit",
                    limit.as_secs_f64()
                ),
            )
            .into_response()
        }
    }
}
