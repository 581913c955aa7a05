//! API errors: a status and `{ "error": { "code", "message", "field"? } }`.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::data_dir::UploadError;
use crate::job_db::StoreError;
use lidarlabel_worker::ArchiveError;

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: not_found, conflict, invalid_config, invalid_bag, too_large, ...
    pub code: String,
    pub message: String,
    /// JSON pointer of the offending field of a config, when there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub field: Option<String>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            field: None,
        }
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }
    pub fn invalid_config(field: Option<String>, message: impl Into<String>) -> Self {
        ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "invalid_config",
            message: message.into(),
            field,
        }
    }
    pub fn internal(message: impl std::fmt::Display) -> Self {
        tracing::error!("internal error: {message}");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            message.to_string(),
        )
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.into(),
                message: self.message,
                field: self.field,
            },
        };
        (self.status, axum::Json(body)).into_response()
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(m) => ApiError::not_found(m),
            StoreError::Conflict(m) => ApiError::new(StatusCode::CONFLICT, "conflict", m),
            e @ StoreError::StaleRevision { .. } => {
                ApiError::new(StatusCode::CONFLICT, "stale_revision", e.to_string())
            }
            e => ApiError::internal(e),
        }
    }
}

impl From<UploadError> for ApiError {
    fn from(e: UploadError) -> Self {
        use UploadError::*;
        let (status, code) = match &e {
            Empty => (StatusCode::BAD_REQUEST, "empty_body"),
            TooLarge { .. }
            | Archive(ArchiveError::UnpackedTooLarge(_) | ArchiveError::TooManyEntries(_)) => {
                (StatusCode::PAYLOAD_TOO_LARGE, "too_large")
            }
            UnknownFormat => (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unknown_format"),
            Archive(_) | NoBagInArchive => (StatusCode::UNPROCESSABLE_ENTITY, "invalid_archive"),
            Bag(_) => (StatusCode::UNPROCESSABLE_ENTITY, "invalid_bag"),
            Body(_) => (StatusCode::BAD_REQUEST, "bad_body"),
            InsufficientStorage { .. } | DiskFull { .. } => {
                (StatusCode::INSUFFICIENT_STORAGE, "insufficient_storage")
            }
            IdleTimeout(_) => (StatusCode::REQUEST_TIMEOUT, "timeout"),
            Io(_) => return ApiError::internal(e),
        };
        ApiError::new(status, code, e.to_string())
    }
}
