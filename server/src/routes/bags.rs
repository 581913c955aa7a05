//! `/api/v1/bags`: uploads (streamed, hashed, unpacked, sniffed), lists, deletion.

use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::api::content_length;
use crate::data_dir::{self, Receiver};
use crate::error::{ApiError, ErrorBody};
use crate::job_db::{Bag, NewBag};
use crate::state::{new_id, Shared};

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
pub(crate) async fn upload_bag_put(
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
pub(crate) async fn upload_bag_post(
    State(s): State<Shared>,
    Query(q): Query<UploadQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    upload(s, q, req).await
}

pub(crate) async fn upload(s: Shared, q: UploadQuery, req: Request) -> Result<Response, ApiError> {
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
            // The operator's setting is named here, not to the client, who cannot change it.
            tracing::info!(
                limit = s.limits.max_concurrent_uploads,
                "upload refused: too many in progress (--max-concurrent-uploads)"
            );
            let e = ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "too_many_uploads",
                format!(
                    "{} uploads are in progress, the server's limit; try again shortly",
                    s.limits.max_concurrent_uploads
                ),
            );
            return Ok(refuse(req, ([(header::RETRY_AFTER, "5")], e).into_response()).await);
        }
    };
    if !multipart && declared.is_some_and(|n| n > s.limits.max_upload_bytes) {
        let e = ApiError::from(data_dir::UploadError::TooLarge {
            limit: s.limits.max_upload_bytes,
        });
        return Ok(refuse(req, e.into_response()).await);
    }
    if let Err(e) = s.limits.disk.admit(declared.unwrap_or(0)) {
        return Ok(refuse(req, ApiError::from(e).into_response()).await);
    }
    let idle = s.limits.upload_idle_timeout;
    let idle_err = || ApiError::from(data_dir::UploadError::IdleTimeout(idle.as_secs()));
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
                chunk.map_err(|e| ApiError::from(data_dir::UploadError::Body(e.to_string())))?;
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
        let p = data_dir::prepare(&layout, &received, limits);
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
pub(crate) async fn store_bag(
    s: Shared,
    received: data_dir::Received,
    prepared: data_dir::Prepared,
    name: String,
) -> Result<Response, ApiError> {
    let id = new_id("bag");
    let dir_rel = format!("bags/{id}");
    let staged = prepared.staged.keep();
    if let Err(e) = data_dir::place(&s.layout, &staged, &dir_rel) {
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
pub(crate) async fn refuse(req: Request, resp: Response) -> Response {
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
pub(crate) async fn drain(body: &mut axum::body::BodyDataStream) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let mut left: i64 = 1 << 30;
    while left > 0 {
        match tokio::time::timeout_at(deadline, body.next()).await {
            Ok(Some(Ok(c))) => left -= c.len() as i64,
            _ => break,
        }
    }
}

#[derive(Serialize, ToSchema)]
pub(crate) struct BagList {
    bags: Vec<Bag>,
}

/// All stored bags, oldest first.
#[utoipa::path(get, path = "/api/v1/bags", responses((status = 200, body = BagList)), tag = "bags")]
pub(crate) async fn list_bags(State(s): State<Shared>) -> Result<Json<BagList>, ApiError> {
    Ok(Json(BagList {
        bags: s.store.bags().await?,
    }))
}

/// One bag with its topics.
#[utoipa::path(get, path = "/api/v1/bags/{id}", params(("id" = String, Path)), responses((status = 200, body = Bag), (status = 404, body = ErrorBody)), tag = "bags")]
pub(crate) async fn get_bag(
    State(s): State<Shared>,
    Path(id): Path<String>,
) -> Result<Json<Bag>, ApiError> {
    s.store
        .bag(&id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("no bag {id}")))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct DeleteBag {
    /// Delete a bag that succeeded jobs (and datasets) use: they are marked `degraded`, and
    /// their exports that need the bag (kitti, kitti_tracking, mcap) become unavailable.
    #[serde(default)]
    force: bool,
}

/// Delete a bag and its files; refused while a queued or running job uses it, and while a
/// succeeded job or a dataset does unless `force=true` (the 409 names them).
#[utoipa::path(delete, path = "/api/v1/bags/{id}", params(("id" = String, Path), DeleteBag), responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "in use: by a queued or running job, or (without force=true) by succeeded jobs or datasets, named")), tag = "bags")]
pub(crate) async fn delete_bag(
    State(s): State<Shared>,
    Path(id): Path<String>,
    Query(q): Query<DeleteBag>,
) -> Result<StatusCode, ApiError> {
    s.store.delete_bag(&id, q.force).await?;
    let _ = tokio::fs::remove_dir_all(s.layout.abs(&format!("bags/{id}"))).await;
    if let Err(e) = s.layout.blobs.delete_dir(&format!("bags/{id}")).await {
        tracing::warn!("bag {id}: its objects stay in the store: {e}");
    }
    Ok(StatusCode::NO_CONTENT)
}
