//! What every handler shares: the job store, the data layout, the limits, the event channel
//! and the access policy.

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::broadcast;

use crate::data_dir::{self, ArchiveLimits, Layout};
use crate::job_db::{Job, Store};

/// What every handler shares.
pub struct AppState {
    pub store: Store,
    pub layout: Layout,
    pub limits: Limits,
    pub events: broadcast::Sender<Job>,
    pub upload_bytes: AtomicU64,
    pub uploads_total: AtomicU64,
    /// Who may do what (auth.rs), checked by the outermost layer of [`crate::api::router`].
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
    pub disk: data_dir::DiskGuard,
}

/// Largest body of a request that is not an upload (job requests, dataset definitions).
pub const MAX_REQUEST_BODY: usize = 4 << 20;

pub type Shared = Arc<AppState>;

/// A new id: `prefix_` and 32 hex digits.
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{}", uuid::Uuid::new_v4().simple())
}
