//! The settings of `serve` and `worker`: their flags (clap; the CLI only parses them), the
//! `--settings` TOML file of the same names, and every default, resolved into [`Settings`].

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::Settings;

/// Settings of `serve` and `worker`. Each comes from its flag, else its environment
/// variable, else the `--settings` TOML file (same names, with underscores), else the default.
#[derive(clap::Args, Default, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceArgs {
    /// Address to listen on (serve only) [default: 127.0.0.1:8080]
    #[arg(long, env = "LIDARLABEL_LISTEN")]
    listen: Option<std::net::SocketAddr>,
    /// Data directory: the SQLite database, stored bags, job outputs [default: ./lidarlabel-data]
    #[arg(long = "data", env = "LIDARLABEL_DATA")]
    data: Option<PathBuf>,
    /// The job store: postgres://USER@HOST/DB for PostgreSQL, else an SQLite file
    /// [default: DATA/lidarlabel.db]. Not DATABASE_URL, which sqlx reads at build time.
    #[arg(long, env = "LIDARLABEL_DATABASE")]
    database: Option<String>,
    /// Object storage for bags and job outputs: s3://BUCKET[/PREFIX] (endpoint, region and
    /// credentials from AWS_* variables) [default: the data directory]
    #[arg(long, env = "LIDARLABEL_STORAGE")]
    storage: Option<String>,
    /// Worker threads labelling jobs (serve: in-process; 0 = API only) [default: 1]
    #[arg(long, env = "LIDARLABEL_WORKERS")]
    workers: Option<usize>,
    /// serve only: an API node with no worker threads (the same as --workers 0)
    #[arg(long, env = "LIDARLABEL_NO_WORKERS")]
    #[serde(default)]
    no_workers: bool,
    /// Largest accepted upload, bytes [default: 17179869184 = 16 GiB]
    #[arg(long, env = "LIDARLABEL_MAX_UPLOAD_BYTES")]
    max_upload_bytes: Option<u64>,
    /// Most entries of an uploaded archive [default: 10000]
    #[arg(long, env = "LIDARLABEL_MAX_ARCHIVE_ENTRIES")]
    max_archive_entries: Option<usize>,
    /// Largest unpacked size of an uploaded archive, bytes [default: 4 × max-upload-bytes]
    #[arg(long, env = "LIDARLABEL_MAX_UNPACKED_BYTES")]
    max_unpacked_bytes: Option<u64>,
    /// Attempts of a job whose worker dies before it fails [default: 3]
    #[arg(long, env = "LIDARLABEL_MAX_ATTEMPTS")]
    max_attempts: Option<i64>,
    /// Most queued jobs; more are refused with 409 [default: 10000]
    #[arg(long, env = "LIDARLABEL_MAX_QUEUED_JOBS")]
    max_queued_jobs: Option<i64>,
    /// Lease of a running job, seconds: a worker silent this long has its job requeued [default: 15]
    #[arg(long, env = "LIDARLABEL_LEASE_SECS")]
    lease_secs: Option<f64>,
    /// Time between lease renewals, seconds [default: lease / 5]
    #[arg(long, env = "LIDARLABEL_HEARTBEAT_SECS")]
    heartbeat_secs: Option<f64>,
    /// Longest wait of an idle worker before it looks at the queue again, seconds; on
    /// PostgreSQL a new job wakes it at once [default: 0.2 on SQLite, 2 on PostgreSQL]
    #[arg(long, env = "LIDARLABEL_CLAIM_POLL_SECS")]
    claim_poll_secs: Option<f64>,
    /// Detector model for jobs whose config names none, offered by its file stem too
    /// [default: the embedded YOLOX-Nano, offered as yolox_nano]
    #[arg(long, env = "LIDARLABEL_MODEL")]
    model: Option<PathBuf>,
    /// Directory of the other detectors the workers offer: each NAME.onnx is the detector
    /// NAME for jobs (`detector.model`), with NAME.names (one class name a line) when the
    /// model's metadata has none
    #[arg(long, env = "LIDARLABEL_MODELS")]
    models: Option<PathBuf>,
    /// libonnxruntime.so [default: $ORT_DYLIB_PATH, then .ort/]
    #[arg(long, env = "LIDARLABEL_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    // Access (see `lidarlabel token`). Off loopback, tokens are always required.
    /// Require API tokens on loopback too
    #[arg(long, env = "LIDARLABEL_REQUIRE_TOKENS")]
    require_tokens: bool,
    /// While tokens are required, answer GET requests (lists, jobs, results, events) without one
    #[arg(long, env = "LIDARLABEL_PUBLIC_READ")]
    public_read: bool,
    /// Serve a non-loopback address without any authentication (trusted networks only)
    #[arg(long, env = "LIDARLABEL_INSECURE_NO_AUTH")]
    insecure_no_auth: bool,
    /// Uploads in progress at once; more are refused with 503 and Retry-After [default: 4]
    #[arg(long, env = "LIDARLABEL_MAX_CONCURRENT_UPLOADS")]
    max_concurrent_uploads: Option<usize>,
    /// Time a request other than an upload may take until its response starts, seconds
    /// (event streams and downloads then stream on) [default: 60]
    #[arg(long, env = "LIDARLABEL_REQUEST_TIMEOUT_SECS")]
    request_timeout_secs: Option<f64>,
    /// Time an upload's body may send nothing before it is refused with 408, seconds [default: 60]
    #[arg(long, env = "LIDARLABEL_UPLOAD_IDLE_TIMEOUT_SECS")]
    upload_idle_timeout_secs: Option<f64>,
    /// Free space of the data directory's disk that uploads may not take, bytes; an upload that
    /// does not fit is refused with 507 [default: 1073741824 = 1 GiB]
    #[arg(long, env = "LIDARLABEL_DISK_RESERVE_BYTES")]
    disk_reserve_bytes: Option<u64>,
    /// Wall time a job may run before it fails, seconds; 0 = no limit [default: 86400]
    #[arg(long, env = "LIDARLABEL_JOB_TIME_BUDGET_SECS")]
    job_time_budget_secs: Option<f64>,
    /// Resident memory of the worker process a job may reach before it fails, MB (10^6 bytes);
    /// 0 = no limit [default: 3/4 of the physical memory]
    #[arg(long, env = "LIDARLABEL_JOB_MEMORY_BUDGET_MB")]
    job_memory_budget_mb: Option<u64>,
    /// worker only: hard cap on the process's address space (RLIMIT_AS), MB; 0 = none [default: 0]
    #[arg(long, env = "LIDARLABEL_ADDRESS_SPACE_LIMIT_MB")]
    address_space_limit_mb: Option<u64>,
    /// A TOML file with any of these settings
    #[arg(long, env = "LIDARLABEL_SETTINGS")]
    #[serde(skip)]
    settings: Option<PathBuf>,
}

impl ServiceArgs {
    /// The settings of a command that only opens a data directory (tokens, exports): its
    /// store and bucket, everything else the default.
    pub fn of_data(
        data: PathBuf,
        database: Option<String>,
        storage: Option<String>,
    ) -> ServiceArgs {
        ServiceArgs {
            data: Some(data),
            database,
            storage,
            ..Default::default()
        }
    }

    /// The settings these flags give, over the `--settings` file's, over the defaults.
    pub fn resolve(self) -> Result<Settings> {
        let a = self;
        let file: ServiceArgs = match &a.settings {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("settings file {}", p.display()))?;
                toml::from_str(&text).with_context(|| format!("settings file {}", p.display()))?
            }
            None => ServiceArgs::default(),
        };
        let max_upload = a
            .max_upload_bytes
            .or(file.max_upload_bytes)
            .unwrap_or(16 << 30);
        let lease = a.lease_secs.or(file.lease_secs).unwrap_or(15.0);
        anyhow::ensure!(
            lease > 0.0 && lease.is_finite(),
            "lease-secs must be a positive number"
        );
        let heartbeat = a
            .heartbeat_secs
            .or(file.heartbeat_secs)
            .unwrap_or(lease / 5.0);
        anyhow::ensure!(
            heartbeat > 0.0 && heartbeat < lease,
            "heartbeat-secs must be positive and shorter than the lease"
        );
        let model = a.model.or(file.model);
        let secs = |v: Option<f64>, default: f64, what: &str| -> Result<std::time::Duration> {
            let v = v.unwrap_or(default);
            anyhow::ensure!(
                v >= 0.0 && v.is_finite(),
                "{what} must be a number of seconds >= 0"
            );
            Ok(std::time::Duration::from_secs_f64(v))
        };
        let max_concurrent_uploads = a
            .max_concurrent_uploads
            .or(file.max_concurrent_uploads)
            .unwrap_or(4);
        anyhow::ensure!(
            max_concurrent_uploads >= 1,
            "max-concurrent-uploads must be at least 1"
        );
        let request_timeout = secs(
            a.request_timeout_secs.or(file.request_timeout_secs),
            60.0,
            "request-timeout-secs",
        )?;
        let upload_idle_timeout = secs(
            a.upload_idle_timeout_secs.or(file.upload_idle_timeout_secs),
            60.0,
            "upload-idle-timeout-secs",
        )?;
        let job_time = secs(
            a.job_time_budget_secs.or(file.job_time_budget_secs),
            86_400.0,
            "job-time-budget-secs",
        )?;
        let job_memory_mb = a
            .job_memory_budget_mb
            .or(file.job_memory_budget_mb)
            .or_else(|| physical_memory_bytes().map(|b| b / 4 * 3 / 1_000_000))
            .unwrap_or(0);
        let address_space_mb = a
            .address_space_limit_mb
            .or(file.address_space_limit_mb)
            .unwrap_or(0);
        Ok(Settings {
            listen: a
                .listen
                .or(file.listen)
                .unwrap_or_else(|| "127.0.0.1:8080".parse().expect("static")),
            data_dir: a
                .data
                .or(file.data)
                .unwrap_or_else(|| PathBuf::from("lidarlabel-data")),
            database: a
                .database
                .or(file.database)
                .map(|d| crate::job_db::Database::parse(&d))
                .transpose()?,
            storage: a.storage.or(file.storage),
            workers: if a.no_workers || file.no_workers {
                0
            } else {
                a.workers.or(file.workers).unwrap_or(1)
            },
            max_upload_bytes: max_upload,
            max_archive_entries: a
                .max_archive_entries
                .or(file.max_archive_entries)
                .unwrap_or(10_000),
            max_unpacked_bytes: a
                .max_unpacked_bytes
                .or(file.max_unpacked_bytes)
                .unwrap_or(max_upload.saturating_mul(4)),
            max_attempts: a.max_attempts.or(file.max_attempts).unwrap_or(3).max(1),
            max_queued_jobs: a.max_queued_jobs.or(file.max_queued_jobs).unwrap_or(10_000),
            lease: std::time::Duration::from_secs_f64(lease),
            heartbeat: std::time::Duration::from_secs_f64(heartbeat),
            claim_poll: a
                .claim_poll_secs
                .or(file.claim_poll_secs)
                .map(|v| {
                    anyhow::ensure!(
                        v > 0.0 && v.is_finite(),
                        "claim-poll-secs must be a positive number"
                    );
                    Ok(std::time::Duration::from_secs_f64(v))
                })
                .transpose()?,
            ort_lib: a.ort_lib.or(file.ort_lib),
            // Absolute, so worker processes started elsewhere find the same file.
            model: model.map(|m| std::fs::canonicalize(&m).unwrap_or(m)),
            models_dir: a.models.or(file.models),
            require_tokens: a.require_tokens || file.require_tokens,
            public_read: a.public_read || file.public_read,
            insecure_no_auth: a.insecure_no_auth || file.insecure_no_auth,
            max_concurrent_uploads,
            request_timeout,
            upload_idle_timeout,
            disk_reserve_bytes: a
                .disk_reserve_bytes
                .or(file.disk_reserve_bytes)
                .unwrap_or(1 << 30),
            job_budget: lidarlabel_worker::Budget {
                time: (!job_time.is_zero()).then_some(job_time),
                memory: (job_memory_mb > 0).then(|| job_memory_mb.saturating_mul(1_000_000)),
            },
            worker_address_space_bytes: (address_space_mb > 0)
                .then(|| address_space_mb.saturating_mul(1_000_000)),
        })
    }
}

/// MemTotal of /proc/meminfo, for the default memory budget.
fn physical_memory_bytes() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
