//! The lidarlabel service: an HTTP API over a job store, with workers that run the pipeline.
//! This crate knows nothing of point geometry: it stores bags, queues jobs and serves what
//! the pipeline wrote.

pub mod api;
pub mod auth;
pub mod bucket;
pub mod config_check;
pub mod data_dir;
pub mod error;
pub mod job_db;
pub mod queue;
pub mod routes;
pub mod settings;
pub mod state;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use lidarlabel_worker::WorkerOptions;

use crate::data_dir::{ArchiveLimits, Layout};
use crate::job_db::{Database, Store};
use crate::state::{AppState, Limits};

/// Settings of `serve` and `worker`.
#[derive(Debug, Clone)]
pub struct Settings {
    pub listen: SocketAddr,
    pub data_dir: PathBuf,
    /// The job store: `None` is the SQLite file in the data directory.
    pub database: Option<job_db::Database>,
    /// Object storage for bags and outputs (`s3://…`): `None` is the data directory.
    pub storage: Option<String>,
    /// In-process worker threads (`serve`), or worker threads of a `worker` process.
    pub workers: usize,
    pub max_upload_bytes: u64,
    pub max_archive_entries: usize,
    pub max_unpacked_bytes: u64,
    pub max_attempts: i64,
    pub max_queued_jobs: i64,
    pub lease: Duration,
    pub heartbeat: Duration,
    /// Longest wait of an idle worker between claims (`None`: the store's default).
    pub claim_poll: Option<Duration>,
    pub ort_lib: Option<PathBuf>,
    /// The workers' default detector (jobs that name none; `None` = the embedded one), and
    /// the directory of the other models they offer by name (`NAME.onnx`, with `NAME.names`
    /// for class names).
    pub model: Option<PathBuf>,
    pub models_dir: Option<PathBuf>,
    // Access (auth.rs): tokens are on off loopback unless `insecure_no_auth`, and wherever
    // `require_tokens`; `public_read` opens GET requests while they are on.
    pub require_tokens: bool,
    pub public_read: bool,
    pub insecure_no_auth: bool,
    // Resource limits: uploads, requests, disk, and each job's budget.
    pub max_concurrent_uploads: usize,
    /// Total time of a request other than an upload, until its response starts.
    pub request_timeout: Duration,
    /// Longest an upload's body may send nothing.
    pub upload_idle_timeout: Duration,
    /// Free bytes of the data directory's disk that an upload may not take.
    pub disk_reserve_bytes: u64,
    pub job_budget: lidarlabel_worker::Budget,
    /// RLIMIT_AS of a `worker` process: a hard backstop behind the memory budget.
    pub worker_address_space_bytes: Option<u64>,
}

/// An opened data directory: layout and store, with crash leftovers cleared.
pub async fn open_data(settings: &Settings) -> anyhow::Result<(Layout, Store)> {
    let mut layout = Layout::new(&settings.data_dir)
        .with_context(|| format!("data directory {}", settings.data_dir.display()))?;
    if let Some(url) = &settings.storage {
        layout.blobs = bucket::Blobs::parse(url).with_context(|| format!("storage {url}"))?;
        layout
            .blobs
            .check()
            .await
            .with_context(|| format!("storage {url}"))?;
    }
    let db = settings
        .database
        .clone()
        .unwrap_or_else(|| Database::Sqlite(layout.db()));
    let store = Store::connect(&db)
        .await
        .with_context(|| format!("database {}", db.display()))?;
    Ok((layout, store))
}

/// Bag directories with no database row are leftovers of a crash between the move and the
/// insert; they are not listed and are removed at start. With `grace`, only those untouched
/// for that long: another API node on the same data directory may be between the two.
async fn remove_orphans(layout: &Layout, store: &Store, grace: Duration) -> anyhow::Result<()> {
    let known: std::collections::HashSet<String> = store
        .bag_paths()
        .await?
        .into_iter()
        .filter_map(|p| p.split('/').nth(1).map(String::from))
        .collect();
    for e in std::fs::read_dir(layout.root.join("bags"))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !known.contains(&name) && data_dir::is_stale(&e, grace) {
            tracing::info!("removing unrecorded bag directory {name}");
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    let jobs: std::collections::HashSet<String> = store.job_ids().await?.into_iter().collect();
    for e in std::fs::read_dir(layout.root.join("jobs"))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !jobs.contains(&name) && data_dir::is_stale(&e, grace) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    // A job in a final state keeps only its dataset: attempts of killed workers and their
    // half-written temporary directories are removed. Queued and running jobs are left to
    // their workers (which may live in other processes).
    for (id, keep) in store.finished_job_dirs().await? {
        let Ok(entries) = std::fs::read_dir(layout.abs(&format!("jobs/{id}"))) else {
            continue;
        };
        for e in entries.flatten() {
            let rel = format!("jobs/{id}/{}", e.file_name().to_string_lossy());
            if keep.as_deref() != Some(rel.as_str()) {
                tracing::info!("removing leftover {rel}");
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}

/// Caps this process's address space, so that a job whose memory runs away between two
/// budget checks fails its allocations (and the process, whose job's lease then lapses)
/// instead of taking the machine down.
fn limit_address_space(bytes: u64) -> anyhow::Result<()> {
    let lim = libc::rlimit {
        rlim_cur: bytes as libc::rlim_t,
        rlim_max: bytes as libc::rlim_t,
    };
    // SAFETY: a plain syscall on a valid, initialised struct.
    if unsafe { libc::setrlimit(libc::RLIMIT_AS, &lim) } != 0 {
        return Err(std::io::Error::last_os_error()).context("setrlimit(RLIMIT_AS)");
    }
    Ok(())
}

/// Starts `n` worker threads on the store; they stop when `shutdown` is set.
pub async fn spawn_workers(
    settings: &Settings,
    layout: &Layout,
    store: &Store,
    shutdown: Arc<AtomicBool>,
) -> Vec<std::thread::JoinHandle<()>> {
    if settings.workers == 0 {
        // An API node: the detectors are its workers' to offer.
        return Vec::new();
    }
    let models =
        lidarlabel_worker::Models::new(settings.model.as_deref(), settings.models_dir.as_deref())
            .map(Arc::new)
            .map_err(|e| e.to_string());
    match &models {
        Ok(m) => {
            let records = m.records();
            let names: Vec<&str> = records.iter().map(|r| r.name.as_str()).collect();
            tracing::info!(detectors = ?names, default = %m.default_model().record.name, "detectors offered");
            if let Err(e) = store.register_detectors(&records).await {
                tracing::error!("cannot register the detectors in the job store: {e}");
            }
        }
        Err(e) => tracing::error!("no detector: {e}; every job this worker claims fails"),
    }
    let queue = Arc::new(queue::SqlQueue {
        store: store.clone(),
        layout: layout.clone(),
        rt: tokio::runtime::Handle::current(),
        lease_ms: settings.lease.as_millis() as i64,
        models,
        poll: settings
            .claim_poll
            .unwrap_or_else(|| queue::default_poll(store.backend())),
    });
    let opts = WorkerOptions {
        runtime: settings.ort_lib.clone(),
        heartbeat: settings.heartbeat,
        idle: Duration::from_millis(200),
        budget: settings.job_budget,
    };
    let host = std::process::id();
    (0..settings.workers)
        .map(|i| {
            let (queue, shutdown, opts) = (queue.clone(), shutdown.clone(), opts.clone());
            let name = format!(
                "worker-{host}-{i}-{}",
                &uuid::Uuid::new_v4().simple().to_string()[..8]
            );
            std::thread::Builder::new()
                .name(name.clone())
                .spawn(move || lidarlabel_worker::work(queue.as_ref(), &name, &shutdown, &opts))
                .expect("spawn a worker thread")
        })
        .collect()
}

/// Resolves when SIGTERM or Ctrl-C arrives.
pub async fn shutdown_signal() {
    let term = async {
        #[cfg(unix)]
        {
            if let Ok(mut s) =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            {
                s.recv().await;
                return;
            }
        }
        std::future::pending::<()>().await
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {},
        _ = term => {},
    }
}

/// Runs the API server (and its in-process workers) until SIGTERM or Ctrl-C.
pub async fn serve(settings: Settings) -> anyhow::Result<()> {
    let auth = auth::Policy::resolve(
        settings.listen,
        settings.require_tokens,
        settings.public_read,
        settings.insecure_no_auth,
    )?;
    let (layout, store) = open_data(&settings).await?;
    auth::check_startup(store.pool(), auth, settings.listen, &settings.data_dir).await?;
    // On PostgreSQL other API nodes may share this data directory and be mid-upload: only
    // what no upload has touched for a while is a crash's leftover. An SQLite data directory
    // has one API server.
    let grace = match store.backend() {
        job_db::Backend::Sqlite => Duration::ZERO,
        job_db::Backend::Postgres => {
            (settings.upload_idle_timeout * 2).max(Duration::from_secs(600))
        }
    };
    layout.clear_tmp(grace)?;
    remove_orphans(&layout, &store, grace).await?;
    let (events, _) = tokio::sync::broadcast::channel(1024);
    let state = Arc::new(AppState {
        store: store.clone(),
        layout: layout.clone(),
        limits: Limits {
            max_upload_bytes: settings.max_upload_bytes,
            archive: ArchiveLimits {
                max_entries: settings.max_archive_entries,
                max_bytes: settings.max_unpacked_bytes,
            },
            max_attempts: settings.max_attempts,
            max_queued_jobs: settings.max_queued_jobs,
            uploads: Arc::new(tokio::sync::Semaphore::new(settings.max_concurrent_uploads)),
            max_concurrent_uploads: settings.max_concurrent_uploads,
            request_timeout: settings.request_timeout,
            upload_idle_timeout: settings.upload_idle_timeout,
            disk: data_dir::DiskGuard {
                dir: layout.root.clone(),
                reserve: settings.disk_reserve_bytes,
            },
        },
        events,
        upload_bytes: AtomicU64::new(0),
        uploads_total: AtomicU64::new(0),
        auth,
    });
    tokio::spawn(routes::events::watch_jobs(state.clone()));
    // Leases of jobs whose worker died are returned even when no worker is claiming.
    let reaper = store.clone();
    tokio::spawn(async move {
        loop {
            let _ = reaper.requeue_expired().await;
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    });
    let shutdown = Arc::new(AtomicBool::new(false));
    let workers = spawn_workers(&settings, &layout, &store, shutdown.clone()).await;
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .with_context(|| format!("listen on {}", settings.listen))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, data = %settings.data_dir.display(), workers = settings.workers, "serving");
    eprintln!(
        "lidarlabel listening on http://{addr} (data in {}, {} worker(s))",
        settings.data_dir.display(),
        settings.workers
    );
    let app = api::router(state);
    let sd = shutdown.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            tracing::info!("shutting down: no new jobs are claimed");
            sd.store(true, Ordering::SeqCst);
        })
        .await?;
    shutdown.store(true, Ordering::SeqCst);
    let joined =
        tokio::task::spawn_blocking(move || workers.into_iter().for_each(|w| drop(w.join())));
    let _ = joined.await;
    Ok(())
}

/// Runs worker threads on a data directory until SIGTERM or Ctrl-C.
pub async fn work(settings: Settings) -> anyhow::Result<()> {
    anyhow::ensure!(
        settings.workers >= 1,
        "a worker process needs at least one worker thread (--workers)"
    );
    if let Some(bytes) = settings.worker_address_space_bytes {
        limit_address_space(bytes)?;
    }
    let (layout, store) = open_data(&settings).await?;
    let shutdown = Arc::new(AtomicBool::new(false));
    let workers = spawn_workers(&settings, &layout, &store, shutdown.clone()).await;
    eprintln!(
        "lidarlabel worker on {} ({} thread(s))",
        settings.data_dir.display(),
        settings.workers
    );
    shutdown_signal().await;
    tracing::info!("shutting down: finishing or handing back the current jobs");
    shutdown.store(true, Ordering::SeqCst);
    let joined =
        tokio::task::spawn_blocking(move || workers.into_iter().for_each(|w| drop(w.join())));
    let _ = joined.await;
    Ok(())
}
