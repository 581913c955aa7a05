//! Review: a person's edits of a job's boxes, stored as revisions over the machine labels.
//!
//! The server checks an edit against the job store (the frame exists, the box exists, the
//! numbers are sane), numbers added boxes and stores the edits; what they do to points and
//! boxes is the worker crate's (`export::review`), which every export and the frame view use.

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::Json;
use lidarlabel_worker::export::review::{fold, Action, Corrections, Edit};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::{ApiError, ErrorBody};
use crate::routes::results::succeeded;
use crate::state::Shared;

/// What a person did to a box (or a frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReviewAction {
    /// The box is right.
    Accept,
    /// The box is no object: gone from every export, its points nobody's.
    Delete,
    /// Replace the fields given (label, x, y, z, length, width, height, yaw).
    Change,
    /// A box the machine missed: label and every geometry field.
    Add,
    /// Every box of `frame` was looked at.
    MarkFrameReviewed,
}

impl From<ReviewAction> for Action {
    fn from(a: ReviewAction) -> Action {
        match a {
            ReviewAction::Accept => Action::Accept,
            ReviewAction::Delete => Action::Delete,
            ReviewAction::Change => Action::Change,
            ReviewAction::Add => Action::Add,
            ReviewAction::MarkFrameReviewed => Action::MarkFrameReviewed,
        }
    }
}

impl From<Action> for ReviewAction {
    fn from(a: Action) -> ReviewAction {
        match a {
            Action::Accept => ReviewAction::Accept,
            Action::Delete => ReviewAction::Delete,
            Action::Change => ReviewAction::Change,
            Action::Add => ReviewAction::Add,
            Action::MarkFrameReviewed => ReviewAction::MarkFrameReviewed,
        }
    }
}

/// One edit. Geometry is the LiDAR frame's: centre x, y, z (m), size (m), yaw (rad).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EditIn {
    pub frame: i64,
    /// The box (its `instance` in the frame); not given for `add` (the server numbers it)
    /// and `mark_frame_reviewed`.
    pub instance: Option<i64>,
    pub action: ReviewAction,
    pub label: Option<String>,
    pub x: Option<f32>,
    pub y: Option<f32>,
    pub z: Option<f32>,
    pub length: Option<f32>,
    pub width: Option<f32>,
    pub height: Option<f32>,
    pub yaw: Option<f32>,
    /// Apply to every box of the box's track: `accept` and `delete` as they are, `change`
    /// with its label and size only (each box keeps its own position and heading).
    #[serde(default)]
    pub whole_track: bool,
}

/// A write of edits on the revision the writer read.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewWrite {
    /// The job's review revision the edits were made on; a write on any other is refused
    /// with 409 `stale_revision`, and nothing of it is stored.
    pub revision: i64,
    /// Who, when the request carries no token (a token's name is used when it does).
    pub author: Option<String>,
    pub edits: Vec<EditIn>,
}

/// A stored edit: what, by whom, when.
#[derive(Debug, Serialize, ToSchema)]
pub struct EditOut {
    pub revision: i64,
    pub author: String,
    /// RFC 3339.
    pub at: String,
    pub frame: u32,
    pub instance: u32,
    pub action: ReviewAction,
    pub label: Option<String>,
    pub x: Option<f32>,
    pub y: Option<f32>,
    pub z: Option<f32>,
    pub length: Option<f32>,
    pub width: Option<f32>,
    pub height: Option<f32>,
    pub yaw: Option<f32>,
    /// An added box's track.
    pub track: Option<u32>,
}

/// Counts of a job's review.
#[derive(Debug, Default, Clone, Serialize, ToSchema)]
pub struct ReviewCounts {
    /// The machine's boxes a person accepted, changed or deleted.
    pub reviewed: u64,
    pub accepted: u64,
    pub changed: u64,
    pub deleted: u64,
    /// Boxes a person drew.
    pub added: u64,
    pub frames: u64,
    pub frames_reviewed: u64,
    /// Frames not yet marked reviewed.
    pub frames_left: u64,
}

/// A job's review: its revision, counts, reviewed frames and every edit in order.
#[derive(Debug, Serialize, ToSchema)]
pub struct ReviewState {
    /// How many writes the review has had; a write names the one it was made on.
    pub revision: i64,
    #[serde(flatten)]
    pub counts: ReviewCounts,
    /// The frames marked reviewed.
    pub reviewed_frames: Vec<u32>,
    pub edits: Vec<EditOut>,
}

/// The counts of a job's folded corrections over `frames` frames.
pub fn counts(c: &Corrections, frames: u64) -> ReviewCounts {
    let n = c.counts();
    ReviewCounts {
        reviewed: n.reviewed,
        accepted: n.accepted,
        changed: n.changed,
        deleted: n.deleted,
        added: n.added,
        frames,
        frames_reviewed: n.frames_reviewed,
        frames_left: frames.saturating_sub(n.frames_reviewed),
    }
}

fn rfc3339(ms: i64) -> String {
    time::OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000)
        .ok()
        .and_then(|t| {
            t.format(&time::format_description::well_known::Rfc3339)
                .ok()
        })
        .unwrap_or_default()
}

async fn state(s: &Shared, id: &str, frames: u64) -> Result<ReviewState, ApiError> {
    let (revision, log) = s.store.review_at(id).await?;
    let edits: Vec<Edit> = log.iter().map(|e| e.edit.clone()).collect();
    let c = fold(&edits);
    Ok(ReviewState {
        revision,
        counts: counts(&c, frames),
        reviewed_frames: c.frames_reviewed.iter().copied().collect(),
        edits: log
            .into_iter()
            .map(|r| {
                let g = r.edit.geometry;
                EditOut {
                    revision: r.revision,
                    author: r.author,
                    at: rfc3339(r.created_at),
                    frame: r.edit.frame,
                    instance: r.edit.instance,
                    action: r.edit.action.into(),
                    label: r.edit.label,
                    x: g[0],
                    y: g[1],
                    z: g[2],
                    length: g[3],
                    width: g[4],
                    height: g[5],
                    yaw: g[6],
                    track: r.edit.track,
                }
            })
            .collect(),
    })
}

/// A job's review: revision, counts, the frames marked reviewed and every edit with who and when.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/review", params(("id" = String, Path)),
    responses((status = 200, body = ReviewState), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)), tag = "review")]
pub async fn get_review(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<ReviewState>, ApiError> {
    let job = succeeded(&s, &id).await?;
    let frames = job.progress.frames_total.unwrap_or(0).max(0) as u64;
    Ok(Json(state(&s, &id, frames).await?))
}

fn invalid(k: usize, field: &str, message: impl Into<String>) -> ApiError {
    ApiError {
        status: StatusCode::UNPROCESSABLE_ENTITY,
        code: "invalid_edit",
        message: format!("edits[{k}]: {}", message.into()),
        field: Some(format!(
            "/edits/{k}{}",
            if field.is_empty() {
                String::new()
            } else {
                format!("/{field}")
            }
        )),
    }
}

const NAMES: [&str; 7] = ["x", "y", "z", "length", "width", "height", "yaw"];

/// Save edits as the job's next review revision. A write made on an older revision than
/// the job's is refused whole (409 `stale_revision`): reload, look, and apply again.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/review", params(("id" = String, Path)), request_body = ReviewWrite,
    responses((status = 200, body = ReviewState), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "the job has not succeeded, or the write was made on a stale revision"), (status = 422, body = ErrorBody)), tag = "review")]
pub async fn post_review(
    State(s): State<Shared>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<ReviewState>, ApiError> {
    let w: ReviewWrite = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_request",
            format!("review write: {e}"),
        )
    })?;
    let job = succeeded(&s, &id).await?;
    let frames = job.progress.frames_total.unwrap_or(0).max(0);
    if w.edits.is_empty() || w.edits.len() > 1000 {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_edit",
            format!("a write holds 1 to 1000 edits, not {}", w.edits.len()),
        ));
    }
    let author = match token_name(&s, &headers).await? {
        Some(name) => name,
        None => w
            .author
            .as_deref()
            .map(str::trim)
            .filter(|a| !a.is_empty())
            .unwrap_or("anonymous")
            .chars()
            .take(100)
            .collect(),
    };
    // Checked against the review as it is now; the revision check at the write makes sure
    // it is still that.
    let (revision, log) = s.store.review_at(&id).await?;
    if revision != w.revision {
        // Checked here too, so that nothing is judged against a state the writer did not see.
        return Err(crate::job_db::StoreError::StaleRevision {
            job: id.clone(),
            base: w.revision,
            current: revision,
        }
        .into());
    }
    if frames == 0 {
        return Err(invalid(0, "frame", format!("job {id} has no frames")));
    }
    let history: Vec<Edit> = log.into_iter().map(|e| e.edit).collect();
    // The review as each edit finds it: the stored one, then this write's edits before it.
    let mut current = fold(&history);
    let mut out: Vec<Edit> = Vec::new();
    for (k, e) in w.edits.iter().enumerate() {
        let start = out.len();
        if !(0..frames).contains(&e.frame) {
            return Err(invalid(
                k,
                "frame",
                format!("job {id} has frames 0 to {}, not {}", frames - 1, e.frame),
            ));
        }
        let geometry = [e.x, e.y, e.z, e.length, e.width, e.height, e.yaw];
        for (g, name) in geometry.iter().zip(NAMES) {
            if let Some(v) = g {
                let ok = v.is_finite()
                    && match name {
                        "length" | "width" | "height" => *v > 0.0 && *v <= 50.0,
                        _ => v.abs() <= 1000.0,
                    };
                if !ok {
                    return Err(invalid(
                        k,
                        name,
                        format!("{name} {v} is out of range (sizes in (0, 50] m, positions within 1 km, yaw finite)"),
                    ));
                }
            }
        }
        if let Some(l) = &e.label {
            if l.trim().is_empty() || l.len() > 64 {
                return Err(invalid(k, "label", "label must be 1 to 64 characters"));
            }
        }
        let frame = e.frame as u32;
        let action: Action = e.action.into();
        let mut edit = Edit {
            frame,
            instance: 0,
            action,
            label: e.label.clone(),
            geometry,
            track: None,
        };
        match action {
            Action::MarkFrameReviewed => {}
            Action::Add => {
                if e.label.is_none() || geometry.iter().any(Option::is_none) {
                    return Err(invalid(
                        k,
                        "",
                        "add needs label, x, y, z, length, width, height and yaw",
                    ));
                }
                let (inst, track) = s.store.box_numbering(&id, e.frame).await?;
                let added = |f: &dyn Fn(&(u32, u32)) -> bool| {
                    current
                        .boxes
                        .iter()
                        .filter(|(key, _)| f(key))
                        .map(|(key, st)| (key.1, st.track.unwrap_or(0)))
                        .collect::<Vec<_>>()
                };
                let in_frame = added(&|key| key.0 == frame);
                let in_job = added(&|_| true);
                edit.instance = in_frame
                    .iter()
                    .map(|a| a.0)
                    .chain([inst as u32])
                    .max()
                    .unwrap_or(0)
                    + 1;
                edit.track = Some(
                    in_job
                        .iter()
                        .map(|a| a.1)
                        .chain([track as u32])
                        .max()
                        .unwrap_or(0)
                        + 1,
                );
            }
            Action::Accept | Action::Delete | Action::Change => {
                let Some(instance) = e.instance.filter(|i| (1..=u32::MAX as i64).contains(i))
                else {
                    return Err(invalid(k, "instance", "names no box (instance, 1 or more)"));
                };
                let machine = s.store.machine_box(&id, e.frame, instance).await?;
                let mine = current
                    .boxes
                    .get(&(frame, instance as u32))
                    .is_some_and(|b| b.review == Some(lidarlabel_worker::Review::Added));
                if machine.is_none() && !mine {
                    return Err(invalid(
                        k,
                        "instance",
                        format!("frame {} of job {id} has no box {instance}", e.frame),
                    ));
                }
                if action == Action::Change
                    && e.label.is_none()
                    && geometry.iter().all(Option::is_none)
                {
                    return Err(invalid(k, "", "change gives no field to change"));
                }
                let deleted = |f: u32, i: u32| {
                    current
                        .boxes
                        .get(&(f, i))
                        .is_some_and(|b| b.review.is_none())
                };
                if action == Action::Change && deleted(frame, instance as u32) {
                    return Err(invalid(
                        k,
                        "instance",
                        format!(
                            "box {instance} of frame {} was deleted: accept it first to restore it",
                            e.frame
                        ),
                    ));
                }
                edit.instance = instance as u32;
                if e.whole_track {
                    let track = machine.map(|b| b.track).unwrap_or(0);
                    if track > 0 {
                        for b in s.store.track(&id, track).await? {
                            // The box itself comes last; a box deleted on its own stays so.
                            if (b.frame == e.frame && b.instance == instance)
                                || deleted(b.frame as u32, b.instance as u32)
                            {
                                continue;
                            }
                            let mut g = [None; 7];
                            g[3..6].copy_from_slice(&geometry[3..6]);
                            let e2 = Edit {
                                frame: b.frame as u32,
                                instance: b.instance as u32,
                                action,
                                label: e.label.clone(),
                                geometry: g,
                                track: None,
                            };
                            if action != Action::Change
                                || e2.label.is_some()
                                || g.iter().any(Option::is_some)
                            {
                                out.push(e2);
                            }
                        }
                    }
                }
            }
        }
        out.push(edit);
        for e in &out[start..] {
            current.push(e);
        }
    }
    s.store.append_edits(&id, w.revision, &out, &author).await?;
    tracing::info!(job = %id, author = %author, edits = out.len(), "review saved");
    Ok(Json(state(&s, &id, frames as u64).await?))
}

/// The name of the token the request carries, if it carries a valid one.
async fn token_name(s: &Shared, headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(token) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, t)| t.trim())
        .filter(|t| !t.is_empty())
    else {
        return Ok(None);
    };
    Ok(crate::auth::token_name(s.store.pool(), token).await?)
}
