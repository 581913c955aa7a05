//! The web dashboard: its page and assets, built into the binary (`server/assets/`), and the
//! two endpoints of its frame viewer. What a frame shows (projection, labels, images) is the
//! worker's [`lidarlabel_worker::FrameViewer`]; this module only finds the job's dataset and bag,
//! keeps a few opened viewers and sends what they return.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use lidarlabel_worker::{FrameViewer, ViewError};
use serde::{Deserialize, Serialize};
use tokio::sync::OnceCell;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::error::{ApiError, ErrorBody};
use crate::job_db::{Box3, JobState};
use crate::state::Shared;

/// The dashboard's routes: `/`, `/assets/...` and the frame viewer's endpoints.
pub fn router() -> OpenApiRouter<Shared> {
    OpenApiRouter::new()
        .routes(routes!(frame_view))
        .routes(routes!(camera_image))
        .route("/", axum::routing::get(index))
        .route("/assets/{*path}", axum::routing::get(asset))
}

// ---------------------------------------------------------------- page and assets

/// The files of `server/assets/`, served under `/assets/`.
const ASSETS: &[(&str, &str, &[u8])] = &[
    (
        "app.css",
        "text/css",
        include_bytes!("../../assets/app.css"),
    ),
    ("js/app.js", JS, include_bytes!("../../assets/js/app.js")),
    ("js/api.js", JS, include_bytes!("../../assets/js/api.js")),
    ("js/dom.js", JS, include_bytes!("../../assets/js/dom.js")),
    (
        "js/chart.js",
        JS,
        include_bytes!("../../assets/js/chart.js"),
    ),
    (
        "js/colors.js",
        JS,
        include_bytes!("../../assets/js/colors.js"),
    ),
    (
        "js/schema.js",
        JS,
        include_bytes!("../../assets/js/schema.js"),
    ),
    ("js/jobs.js", JS, include_bytes!("../../assets/js/jobs.js")),
    (
        "js/upload.js",
        JS,
        include_bytes!("../../assets/js/upload.js"),
    ),
    ("js/job.js", JS, include_bytes!("../../assets/js/job.js")),
    (
        "js/review.js",
        JS,
        include_bytes!("../../assets/js/review.js"),
    ),
    (
        "js/frame.js",
        JS,
        include_bytes!("../../assets/js/frame.js"),
    ),
    (
        "js/datasets.js",
        JS,
        include_bytes!("../../assets/js/datasets.js"),
    ),
    (
        "job_config.schema.json",
        "application/json",
        crate::config_check::JOB_CONFIG_SCHEMA.as_bytes(),
    ),
];
const JS: &str = "text/javascript";
const INDEX: &str = include_str!("../../assets/index.html");

/// Nothing but this server: no inline script, no other origin.
const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'";

fn page_headers(content_type: &'static str) -> [(header::HeaderName, HeaderValue); 4] {
    [
        (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        // Assets change with the binary; revalidating them is cheap on loopback and keeps an
        // upgraded server from running yesterday's scripts.
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ]
}

async fn index() -> Response {
    (page_headers("text/html; charset=utf-8"), INDEX).into_response()
}

async fn asset(Path(path): Path<String>) -> Response {
    match ASSETS.iter().find(|(p, _, _)| *p == path) {
        Some((_, ty, body)) => (page_headers(ty), *body).into_response(),
        None => ApiError::not_found(format!("no asset {path}")).into_response(),
    }
}

// ---------------------------------------------------------------- frame viewer

/// Opened viewers of the most recently viewed jobs: opening one plans the bag (a pass over
/// its headers), stepping through frames then costs one frame's rows.
const CACHED_VIEWERS: usize = 4;

type ViewerCell = Arc<OnceCell<Arc<FrameViewer>>>;
static VIEWERS: Mutex<Vec<(String, ViewerCell)>> = Mutex::new(Vec::new());

/// The job's viewer, and why it has no bag when the bag was deleted.
async fn viewer(s: &Shared, job_id: &str) -> Result<(Arc<FrameViewer>, Option<String>), ApiError> {
    let job = s
        .store
        .job(job_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {job_id}")))?;
    if job.state != JobState::Succeeded {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "not_finished",
            format!(
                "job {job_id} is {}; frames can be viewed once it has succeeded",
                job.state.as_str()
            ),
        ));
    }
    let dir = job
        .result_dir
        .ok_or_else(|| ApiError::internal(format!("job {job_id} has no result directory")))?;
    let dataset = s
        .layout
        .local_dataset(&dir)
        .await
        .map_err(ApiError::internal)?;
    let bag: Option<PathBuf> = match s.store.bag(&job.bag).await? {
        Some(b) => Some(
            s.layout
                .local_bag(&b.path)
                .await
                .map_err(ApiError::internal)?,
        ),
        None => None,
    };
    let deleted = bag.is_none().then(|| {
        format!(
            "bag {} of job {job_id} was deleted; its labels remain, its images are gone",
            job.bag
        )
    });
    // A deleted bag gives a new viewer (labels only), not the one still holding its files.
    let key = format!("{job_id}\n{dir}\n{}", bag.is_some());
    let cell = {
        let mut cache = VIEWERS.lock().unwrap_or_else(|e| e.into_inner());
        let cell = match cache.iter().position(|(k, _)| *k == key) {
            Some(i) => cache.remove(i).1,
            None => Arc::new(OnceCell::new()),
        };
        cache.insert(0, (key, cell.clone()));
        cache.truncate(CACHED_VIEWERS);
        cell
    };
    let v = cell
        .get_or_try_init(|| async move {
            tokio::task::spawn_blocking(move || FrameViewer::open(&dataset, bag.as_deref()))
                .await
                .map_err(ApiError::internal)?
                .map(Arc::new)
                .map_err(view_error)
        })
        .await?;
    Ok((v.clone(), deleted))
}

fn view_error(e: ViewError) -> ApiError {
    match e {
        ViewError::NoFrame { .. } | ViewError::NoCamera { .. } => {
            ApiError::not_found(e.to_string())
        }
        ViewError::NoBag(_) => ApiError::new(StatusCode::GONE, "bag_deleted", e.to_string()),
        e => ApiError::internal(e),
    }
}

fn parse_index<T: std::str::FromStr>(what: &str, s: &str) -> Result<T, ApiError> {
    s.parse()
        .map_err(|_| ApiError::bad_request(format!("{what} '{s}' is not a number")))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct ViewQuery {
    /// Thin the unlabelled points of the bird's-eye view to one per square of this side,
    /// metres (default 0.1; 0 = every point). Labelled points are always all there.
    bev_cell: Option<f32>,
}

/// Points of the sweep inside one camera's image.
#[derive(Serialize, ToSchema)]
struct ProjectedPoints {
    count: usize,
    /// Pixel column of each point, 0.1 px.
    u: Vec<f32>,
    /// Pixel row of each point, 0.1 px.
    v: Vec<f32>,
    /// Depth in the camera, m (0.1 m).
    depth: Vec<f32>,
    /// 0 = unlabelled, else 1 + an index into `labels`.
    label: Vec<u16>,
}

#[derive(Serialize, ToSchema)]
struct CameraView {
    /// The camera's index in the run; the `{camera}` of its image URL.
    index: usize,
    /// The contract's camera name (the image frame id); boxes name their camera by it.
    name: String,
    topic: String,
    width: u32,
    height: u32,
    /// URL of the image paired with the sweep (PNG); null when no image was within tolerance.
    image: Option<String>,
    image_stamp_ns: Option<i64>,
    points: ProjectedPoints,
}

/// The sweep from above, in the LiDAR frame (x forward, y left).
#[derive(Serialize, ToSchema)]
struct BevView {
    /// Points in the sweep.
    total: u32,
    /// Unlabelled points are thinned to one per square of this side (m); labelled ones are all here.
    cell_m: f32,
    count: usize,
    /// m, 0.01 m.
    x: Vec<f32>,
    y: Vec<f32>,
    /// 0 = unlabelled, else 1 + an index into `labels`.
    label: Vec<u16>,
}

/// One frame as the dashboard's frame viewer draws it.
#[derive(Serialize, ToSchema)]
struct FrameView {
    frame: u32,
    /// Frames in the job.
    frames: usize,
    stamp_ns: i64,
    num_points: u32,
    num_labelled: u32,
    /// Class names of the frame's labelled points; point labels index into this list (from 1).
    labels: Vec<String>,
    cameras: Vec<CameraView>,
    /// Why there are no camera views (the bag was deleted, ...), when there are none.
    cameras_unavailable: Option<String>,
    bev: BevView,
    /// The frame's labelled objects, with the review's corrections: 3D boxes in the LiDAR
    /// frame and the 2D boxes they came from (none for a box a person drew).
    boxes: Vec<Box3>,
    /// The machine's boxes of the frame that review deleted, as the machine left them.
    deleted: Vec<Box3>,
    /// The job's review revision (what an edit of this view is made on) and whether this
    /// frame is marked reviewed.
    review_revision: i64,
    reviewed: bool,
    /// Every 2D box of the frame and what became of it (`candidates.parquet`); empty for
    /// datasets written before that table.
    candidates: Vec<Candidate2d>,
}

/// A 2D box of the frame and its fate.
#[derive(Serialize, ToSchema)]
struct Candidate2d {
    /// The camera's name, as `boxes[].camera`.
    camera: String,
    label: String,
    score: f32,
    x1: f32,
    y1: f32,
    x2: f32,
    y2: f32,
    /// `object`, `second_detection` or `rejected`.
    fate: String,
    /// Why it was rejected (see `schemas/dataset.schema.json`); null otherwise.
    reason: Option<String>,
    /// The instance it went to; null when rejected.
    instance: Option<u32>,
    /// LiDAR points whose pixel lies in the box.
    num_in_box: u32,
    /// Points it labelled.
    num_points: u32,
}

/// Values to `1 / per_unit` (10 = 0.1), as the nearest f32, so they print short.
fn round_to(v: Vec<f32>, per_unit: f32) -> Vec<f32> {
    v.into_iter()
        .map(|x| (x * per_unit).round() / per_unit)
        .collect()
}

/// What the frame viewer draws of one frame: per camera the projected points with their
/// labels and the image URL, the sweep from above, and the frame's boxes.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames/{frame}/view", params(("id" = String, Path), ("frame" = u32, Path), ViewQuery),
    responses((status = 200, body = FrameView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "the job has not succeeded")), tag = "dashboard")]
async fn frame_view(
    State(s): State<Shared>,
    Path((id, frame)): Path<(String, String)>,
    Query(q): Query<ViewQuery>,
) -> Result<Response, ApiError> {
    let t0 = Instant::now();
    let frame: u32 = parse_index("frame", &frame)?;
    let cell = q.bev_cell.unwrap_or(0.1);
    if !(cell.is_finite() && (0.0..=10.0).contains(&cell)) {
        return Err(ApiError::bad_request("bev_cell must be in 0..=10 m"));
    }
    let (v, deleted) = viewer(&s, &id).await?;
    let frames = v.num_frames();
    // The edits up to one revision, and that revision: a write made on it is refused if
    // anything was saved since, so nobody edits over what they did not see.
    let (review_revision, log) = s.store.review_at(&id).await?;
    let edits: Vec<_> = log.into_iter().map(|e| e.edit).collect();
    let corrections = lidarlabel_worker::export::review::fold(&edits);
    let reviewed = corrections.frames_reviewed.contains(&frame);
    let mut view = tokio::task::spawn_blocking(move || v.frame(frame, cell, &corrections))
        .await
        .map_err(ApiError::internal)?
        .map_err(view_error)?;
    let boxes = std::mem::take(&mut view.boxes)
        .into_iter()
        .map(Box3::from)
        .collect();
    let deleted_boxes = std::mem::take(&mut view.deleted)
        .into_iter()
        .map(|b| Box3 {
            review: Some("deleted".into()),
            ..Box3::from(b)
        })
        .collect();
    let candidates = std::mem::take(&mut view.candidates)
        .into_iter()
        .map(|c| Candidate2d {
            camera: c.camera,
            label: c.label,
            score: c.score,
            x1: c.bbox[0],
            y1: c.bbox[1],
            x2: c.bbox[2],
            y2: c.bbox[3],
            fate: c.fate,
            reason: c.reason,
            instance: c.instance,
            num_in_box: c.num_in_box,
            num_points: c.num_points,
        })
        .collect();
    let cameras = view
        .cameras
        .into_iter()
        .map(|c| CameraView {
            image: c.image_stamp_ns.map(|_| {
                format!(
                    "/api/v1/jobs/{id}/frames/{frame}/cameras/{}/image.png",
                    c.index
                )
            }),
            index: c.index,
            name: c.name,
            topic: c.topic,
            width: c.width,
            height: c.height,
            image_stamp_ns: c.image_stamp_ns,
            points: ProjectedPoints {
                count: c.u.len(),
                u: round_to(c.u, 10.0),
                v: round_to(c.v, 10.0),
                depth: round_to(c.depth, 10.0),
                label: c.label,
            },
        })
        .collect();
    let body = FrameView {
        frame,
        frames,
        stamp_ns: view.stamp_ns,
        num_points: view.num_points,
        num_labelled: view.num_labelled,
        labels: view.labels,
        cameras,
        cameras_unavailable: deleted.or(view.cameras_unavailable),
        bev: BevView {
            total: view.bev.total,
            cell_m: view.bev.cell_m,
            count: view.bev.x.len(),
            x: round_to(view.bev.x, 100.0),
            y: round_to(view.bev.y, 100.0),
            label: view.bev.label,
        },
        boxes,
        deleted: deleted_boxes,
        review_revision,
        reviewed,
        candidates,
    };
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let timing = HeaderValue::from_str(&format!("view;dur={ms:.1}")).map_err(ApiError::internal)?;
    Ok((
        [(header::HeaderName::from_static("server-timing"), timing)],
        Json(body),
    )
        .into_response())
}

/// The image of a camera paired with a frame's sweep, as PNG. `{camera}` is the camera's
/// index in the run (`cameras[].index` of the frame view).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/frames/{frame}/cameras/{camera}/image.png", params(("id" = String, Path), ("frame" = u32, Path), ("camera" = usize, Path)),
    responses((status = 200, content_type = "image/png"), (status = 404, body = ErrorBody, description = "no such frame or camera, or no image of the camera within the sync tolerance"), (status = 409, body = ErrorBody), (status = 410, body = ErrorBody, description = "the job's bag was deleted")), tag = "dashboard")]
async fn camera_image(
    State(s): State<Shared>,
    Path((id, frame, camera)): Path<(String, String, String)>,
) -> Result<Response, ApiError> {
    let t0 = Instant::now();
    let frame: u32 = parse_index("frame", &frame)?;
    let camera: usize = parse_index("camera", &camera)?;
    let (v, deleted) = viewer(&s, &id).await?;
    if let Some(why) = deleted {
        return Err(ApiError::new(StatusCode::GONE, "bag_deleted", why));
    }
    let png = tokio::task::spawn_blocking(move || {
        v.image(frame, camera)
            .map_err(view_error)?
            .map(|img| lidarlabel_worker::encode_png(&img).map_err(ApiError::internal))
            .transpose()
    })
    .await
    .map_err(ApiError::internal)??;
    let png = png.ok_or_else(|| {
        ApiError::not_found(format!(
            "frame {frame} has no image of camera {camera} within the sync tolerance"
        ))
    })?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let timing =
        HeaderValue::from_str(&format!("image;dur={ms:.1}")).map_err(ApiError::internal)?;
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
            // A job's frames never change: the same bag and config give the same image.
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static("private, max-age=86400"),
            ),
            (header::HeaderName::from_static("server-timing"), timing),
        ],
        png,
    )
        .into_response())
}
