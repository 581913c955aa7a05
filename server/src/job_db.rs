//! The job store: bags, jobs with leases, results of finished jobs and API tokens, on SQLite
//! (WAL, the embedded default) or PostgreSQL. One set of SQL serves both through sqlx's `Any`
//! driver (runtime-checked queries with `$N` placeholders, which SQLite reads too); the few
//! statements that differ (how a write transaction starts, how a job is claimed) branch on
//! [`Backend`]. Every state change is one statement or one transaction, so any number of
//! processes, on any number of machines for PostgreSQL, can share the database.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use lidarlabel_worker::export::review::{Action, Edit};
use lidarlabel_worker::{Control, JobResult};
use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};
use sqlx::{AnyPool, Executor, Row};
use utoipa::ToSchema;

/// ` AND (COL IS NULL OR COL IN ($FIRST, ...))`: the rows whose detector is one of `models`
/// or none; nothing when `models` is `None`. Bind the names with [`bind_all`].
fn offered(col: &str, first: usize, models: Option<&[String]>) -> String {
    match models {
        None => String::new(),
        Some([]) => format!(" AND {col} IS NULL"),
        Some(ms) => {
            let marks: Vec<String> = (first..first + ms.len()).map(|i| format!("${i}")).collect();
            format!(" AND ({col} IS NULL OR {col} IN ({}))", marks.join(", "))
        }
    }
}

fn bind_all<'q>(
    mut q: sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>>,
    models: Option<&'q [String]>,
) -> sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>> {
    for m in models.unwrap_or_default() {
        q = q.bind(m.as_str());
    }
    q
}

/// A job to queue: its id, bag, checked config, the detector it needs by name (see
/// `JobConfig::detector_name`) and its parts.
#[derive(Debug, Clone, Copy)]
pub struct NewJobRow<'a> {
    pub id: &'a str,
    pub bag: &'a str,
    pub config: &'a serde_json::Value,
    pub model: Option<&'a str>,
    pub parts: i64,
}

/// `migrations/<backend>/` as (file name, SQL), embedded in the binary. This is what
/// `sqlx::migrate!` does, without sqlx's proc-macro crate: that one builds a second sqlx, with
/// its own SQLite, for the compiler. The names and SQL are the files', so the checksums in
/// existing databases match.
macro_rules! embedded {
    ($dir:literal: $($file:literal),+ $(,)?) => {
        &[$(($file, include_str!(concat!("../../migrations/", $dir, "/", $file)))),+]
    };
}

const SQLITE_MIGRATIONS: &[(&str, &str)] = embedded!("sqlite":
    "20261212000001_init.sql",
    "20261212000002_datasets.sql",
    "20261212000003_tokens.sql",
    "20261212000004_parts.sql",
    "20261218000001_detectors.sql",
    "20261218000002_job_model.sql",
    "20261222000001_tracks.sql",
    "20261223000001_bag_deleted.sql",
    "20261223000002_quality.sql",
    "20261223000003_review.sql",
    "20261224000001_track_boxes.sql",
);

const POSTGRES_MIGRATIONS: &[(&str, &str)] = embedded!("postgres":
    "20261212000001_init.sql",
    "20261212000002_datasets.sql",
    "20261212000003_tokens.sql",
    "20261212000004_parts.sql",
    "20261218000001_detectors.sql",
    "20261218000002_job_model.sql",
    "20261222000001_tracks.sql",
    "20261223000001_bag_deleted.sql",
    "20261223000002_quality.sql",
    "20261223000003_review.sql",
    "20261224000001_track_boxes.sql",
);

/// Embedded migrations as sqlx reads a directory of `VERSION_DESCRIPTION.sql` files.
#[derive(Debug)]
struct Embedded(&'static [(&'static str, &'static str)]);

impl MigrationSource<'static> for Embedded {
    fn resolve(
        self,
    ) -> futures_util::future::BoxFuture<'static, Result<Vec<Migration>, sqlx::error::BoxDynError>>
    {
        Box::pin(async move {
            let mut out = Vec::new();
            for (name, sql) in self.0 {
                let (version, rest) = name
                    .split_once('_')
                    .ok_or_else(|| format!("migration {name}: not VERSION_DESCRIPTION.sql"))?;
                let description = rest.trim_end_matches(".sql").replace('_', " ");
                out.push(Migration::new(
                    version.parse()?,
                    description.into(),
                    MigrationType::Simple,
                    (*sql).into(),
                    sql.starts_with("-- no-transaction"),
                ));
            }
            Ok(out)
        })
    }
}

/// A job read through `ex` (the pool, or a transaction that has just written it).
async fn job_in<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(
    ex: E,
    id: &str,
) -> Result<Option<Job>, StoreError> {
    let r = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
        .bind(id)
        .fetch_optional(ex)
        .await?;
    Ok(r.as_ref().map(job_from_row))
}

async fn migrator(files: &'static [(&'static str, &'static str)]) -> Result<Migrator, StoreError> {
    Ok(Migrator::new(Embedded(files)).await?)
}

/// The lease guard of a job: the row is still this worker's attempt, running. `$first` is the
/// job id, then the worker and the attempt; every write of a leased job goes through it, so a
/// worker that lost its lease changes nothing.
fn job_held(first: usize) -> String {
    format!(
        "id = ${first} AND worker = ${} AND attempts = ${} AND state = 'running'",
        first + 1,
        first + 2
    )
}

/// [`job_held`] of a part: job id, part, worker, attempt from `$first` on.
fn part_held(first: usize) -> String {
    format!(
        "job_id = ${first} AND part = ${} AND worker = ${} AND attempts = ${} AND state = 'running'",
        first + 1,
        first + 2,
        first + 3
    )
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

pub fn rfc3339(ms: i64) -> String {
    time::OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000)
        .ok()
        .and_then(|t| {
            t.format(&time::format_description::well_known::Rfc3339)
                .ok()
        })
        .unwrap_or_default()
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Config(String),
    #[error("job {job}'s review is at revision {current}, not {base}: someone else saved edits since it was read; reload and apply yours again")]
    StaleRevision {
        job: String,
        base: i64,
        current: i64,
    },
}

#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct Topic {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub count: u64,
}

/// An uploaded bag.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Bag {
    pub id: String,
    pub name: String,
    pub sha256: String,
    pub size_bytes: i64,
    /// How it was uploaded: mcap, tar, tar.gz or zip.
    pub format: String,
    /// Seconds between the first and the last message.
    pub duration_s: Option<f64>,
    pub start_ns: Option<i64>,
    pub end_ns: Option<i64>,
    pub topics: Vec<Topic>,
    pub created_at: String,
    #[serde(skip)]
    pub path: String,
}

/// A bag about to be recorded.
pub struct NewBag {
    pub id: String,
    pub name: String,
    pub sha256: String,
    pub size_bytes: i64,
    pub format: String,
    pub path: String,
    pub start_ns: Option<i64>,
    pub end_ns: Option<i64>,
    pub topics: Vec<Topic>,
}

#[derive(Debug, Clone, Copy, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Canceled => "canceled",
        }
    }
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Canceled,
    ];
}

impl FromStr for JobState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JobState::ALL
            .into_iter()
            .find(|j| j.as_str() == s)
            .ok_or_else(|| {
                format!("unknown state '{s}' (queued, running, succeeded, failed, canceled)")
            })
    }
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobProgress {
    pub frames_done: i64,
    pub frames_total: Option<i64>,
    /// 0..1
    pub fraction: f64,
}

/// A labelling job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Job {
    pub id: String,
    pub bag: String,
    pub state: JobState,
    /// The run config as submitted (`{}` = defaults).
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
    /// Parts the bag is labelled in, by as many workers at once (1: whole).
    pub parts: i64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub cancel_requested: bool,
    pub progress: JobProgress,
    pub frames_per_second: Option<f64>,
    /// Seconds per stage of the succeeded run (summary.json's stage_seconds).
    #[schema(value_type = Option<Object>)]
    pub stage_seconds: Option<serde_json::Value>,
    /// Why the job failed.
    pub error: Option<String>,
    /// What the job lost, when it did: its bag was deleted (`DELETE /api/v1/bags/{id}?force=true`),
    /// so its exports that need the bag and the frame view's images are unavailable.
    pub degraded: Option<String>,
    /// Counts of the succeeded run.
    #[schema(value_type = Option<Object>)]
    pub results: Option<serde_json::Value>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    #[serde(skip)]
    pub updated_at: i64,
    #[serde(skip)]
    pub result_dir: Option<String>,
}

/// One processed sweep of a job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Frame {
    pub frame: i64,
    pub stamp_ns: i64,
    pub num_points: i64,
    pub num_labelled: i64,
    pub num_removed: i64,
    pub num_boxes: i64,
    /// Cameras with an image paired to the sweep.
    pub cameras: Vec<String>,
    pub decode_ms: f64,
    pub detect_ms: f64,
    pub fuse_ms: f64,
}

/// A labelled object: the 3D box in the LiDAR frame and the 2D box it came from.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Box3 {
    pub frame: i64,
    pub instance: i64,
    pub label: String,
    pub score: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub yaw: f64,
    pub num_points: i64,
    /// The camera of the 2D box it came from; null for a box a person drew (`source` review)
    /// or a track gave a sweep where the detector missed it (`source` track).
    pub camera: Option<String>,
    pub x1: Option<f64>,
    pub y1: Option<f64>,
    pub x2: Option<f64>,
    pub y2: Option<f64>,
    /// The object's track, unique over the bag (0: labelled before tracks).
    pub track: i64,
    /// Velocity over the ground in the sweep's LiDAR frame, m/s; null until the track was
    /// seen twice.
    pub vx: Option<f64>,
    pub vy: Option<f64>,
    /// How far to trust the box, 0-1 (null: labelled before quality scores).
    pub quality: Option<f64>,
    /// What the quality assessment found wrong, comma-separated.
    pub flags: String,
    /// `detector` (from a 2D box), `track` (a track's, where the detector missed it) or
    /// `review` (drawn by a person).
    pub source: String,
    /// What review did to it: `accepted`, `changed`, `added`, `deleted`; null: not reviewed.
    /// The job store's boxes are the machine's; reviewed values come with the frame view and
    /// `?corrected=true`.
    pub review: Option<String>,
}

/// Progress of a running job: frames done of total, and the rate so far.
#[derive(Debug, Clone, Copy)]
pub struct FrameProgress {
    pub done: i64,
    pub total: i64,
    pub fps: f64,
}

/// A claimed job, as the store hands it to a worker.
#[derive(Debug, Clone)]
pub struct ClaimRow {
    pub job_id: String,
    pub attempt: u32,
    pub bag_path: String,
    pub config: String,
    pub kind: ClaimKind,
}

/// What a claim is for.
#[derive(Debug, Clone, PartialEq)]
pub enum ClaimKind {
    /// A job: labelled whole, or cut into `parts` first when that is more than 1.
    Job { parts: u32 },
    /// One part of a split job (`attempt` is the part's); `spec` is its JSON.
    Part { part: u32, spec: String },
    /// A split job whose parts have all succeeded: their datasets, in part order, and
    /// when the job started (Unix ms).
    Assemble { dirs: Vec<String>, started_at: i64 },
}

/// One part of a split job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobPart {
    pub part: i64,
    pub state: String,
    pub first_frame: i64,
    pub attempts: i64,
    /// The holder while running; the worker that did it once succeeded.
    pub worker: Option<String>,
    pub frames_done: i64,
    pub frames_total: Option<i64>,
    /// Bytes the worker read from the object store for this part (none without one).
    pub fetched_bytes: Option<i64>,
}

/// How a split job was cut, and its parts.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobParts {
    pub parts: i64,
    /// The worker that cut the bag, and what it read from the object store for it.
    pub split_by: Option<String>,
    pub split_fetched_bytes: Option<i64>,
    pub items: Vec<JobPart>,
}

/// The database engine behind a [`Store`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// Where the store lives: an SQLite file (the default, in the data directory) or a
/// PostgreSQL server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Database {
    Sqlite(std::path::PathBuf),
    Postgres(String),
}

impl Database {
    /// `postgres://…` / `postgresql://…`, `sqlite://PATH`, or a plain file path.
    pub fn parse(s: &str) -> Result<Database, StoreError> {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(Database::Postgres(s.to_string()))
        } else if let Some(p) = s
            .strip_prefix("sqlite://")
            .or_else(|| s.strip_prefix("sqlite:"))
        {
            Ok(Database::Sqlite(p.into()))
        } else if s.contains("://") {
            Err(StoreError::Config(format!(
                "database {s:?}: only postgres:// and sqlite:// (or a file path) are supported"
            )))
        } else {
            Ok(Database::Sqlite(s.into()))
        }
    }

    /// The URL without its password, for logs and messages.
    pub fn display(&self) -> String {
        match self {
            Database::Sqlite(p) => p.display().to_string(),
            Database::Postgres(url) => match url.split_once("://") {
                Some((scheme, rest)) => match rest.rsplit_once('@') {
                    Some((user, host)) => {
                        let user = user.split(':').next().unwrap_or_default();
                        format!("{scheme}://{user}@{host}")
                    }
                    None => url.clone(),
                },
                None => url.clone(),
            },
        }
    }
}

/// The NOTIFY channel that tells waiting workers a job may be claimable.
const JOBS_CHANNEL: &str = "lidarlabel_jobs";

#[derive(Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
    /// Woken by NOTIFY on PostgreSQL (see [`Store::wait_for_work`]).
    work: std::sync::Arc<tokio::sync::Notify>,
}

/// `sqlite://` URL of a file path, percent-encoding what the URL syntax would misread.
fn sqlite_url(path: &Path) -> Result<String, StoreError> {
    let p = path.to_str().ok_or_else(|| {
        StoreError::Config(format!("database path {} is not UTF-8", path.display()))
    })?;
    let mut url = String::from("sqlite://");
    for b in p.bytes() {
        if b.is_ascii_alphanumeric() || b"/._-~".contains(&b) {
            url.push(b as char);
        } else {
            url.push_str(&format!("%{b:02X}"));
        }
    }
    url.push_str("?mode=rwc");
    Ok(url)
}

/// A job (the row of `jobs` in scope) that has been cut into parts.
const HAS_PARTS: &str = "EXISTS (SELECT 1 FROM job_parts p WHERE p.job_id = jobs.id)";
/// A running split job that no worker holds: no part running and no assembler.
const IDLE_SPLIT: &str = "state = 'running' AND worker IS NULL AND EXISTS (SELECT 1 FROM job_parts p WHERE p.job_id = jobs.id) AND NOT EXISTS (SELECT 1 FROM job_parts p WHERE p.job_id = jobs.id AND p.state = 'running')";

const JOB_COLUMNS: &str = "id, bag_id, config, state, parts, attempts, max_attempts, cancel_requested, bag_deleted, frames_done, frames_total, frames_per_second, error, summary, result_dir, created_at, started_at, finished_at, updated_at";

/// The export formats that read a job's bag, as a list for messages.
pub fn needs_bag_formats() -> String {
    lidarlabel_worker::export::Format::ALL
        .iter()
        .filter(|f| f.needs_bag())
        .map(|f| f.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

fn job_from_row(r: &AnyRow) -> Job {
    let state: String = r.get("state");
    let summary: Option<String> = r.get("summary");
    let summary: Option<serde_json::Value> = summary.and_then(|s| serde_json::from_str(&s).ok());
    let done: i64 = r.get("frames_done");
    let total: Option<i64> = r.get("frames_total");
    let results = summary.as_ref().map(|s| {
        serde_json::json!({
            "frames": s["frames"],
            "frames_without_images": s["frames_without_images"],
            "points": s["points"],
            "points_in_frustums": s["points_in_frustums"],
            "points_labelled": s["points_labelled"],
            "points_removed": s["points_removed"],
            "objects": s["objects"],
            "objects_per_class": s["objects_per_class"],
            "cameras": s["cameras"],
        })
    });
    Job {
        id: r.get("id"),
        bag: r.get("bag_id"),
        state: state.parse().unwrap_or(JobState::Failed),
        config: serde_json::from_str(r.get::<&str, _>("config")).unwrap_or_default(),
        parts: r.get("parts"),
        attempts: r.get("attempts"),
        max_attempts: r.get("max_attempts"),
        cancel_requested: r.get::<i64, _>("cancel_requested") != 0,
        progress: JobProgress {
            frames_done: done,
            frames_total: total,
            fraction: match total {
                Some(t) if t > 0 => done as f64 / t as f64,
                _ if state == "succeeded" => 1.0,
                _ => 0.0,
            },
        },
        frames_per_second: r.get("frames_per_second"),
        stage_seconds: summary.as_ref().map(|s| s["stage_seconds"].clone()),
        error: r.get("error"),
        degraded: (r.get::<i64, _>("bag_deleted") != 0).then(|| {
            format!(
                "its bag {} was deleted: the exports that need it ({}) and the frame view's images are unavailable",
                r.get::<String, _>("bag_id"),
                needs_bag_formats()
            )
        }),
        results,
        created_at: rfc3339(r.get("created_at")),
        started_at: r.get::<Option<i64>, _>("started_at").map(rfc3339),
        finished_at: r.get::<Option<i64>, _>("finished_at").map(rfc3339),
        updated_at: r.get("updated_at"),
        result_dir: r.get("result_dir"),
    }
}

fn bag_from_row(r: &AnyRow) -> Bag {
    let topics: Vec<serde_json::Value> =
        serde_json::from_str(r.get::<&str, _>("topics")).unwrap_or_default();
    let start: Option<i64> = r.get("start_ns");
    let end: Option<i64> = r.get("end_ns");
    Bag {
        id: r.get("id"),
        name: r.get("name"),
        sha256: r.get("sha256"),
        size_bytes: r.get("size_bytes"),
        format: r.get("format"),
        duration_s: start.zip(end).map(|(s, e)| (e - s) as f64 / 1e9),
        start_ns: start,
        end_ns: end,
        topics: topics
            .iter()
            .map(|t| Topic {
                name: t["name"].as_str().unwrap_or_default().into(),
                type_name: t["type"].as_str().unwrap_or_default().into(),
                count: t["count"].as_u64().unwrap_or(0),
            })
            .collect(),
        created_at: rfc3339(r.get("created_at")),
        path: r.get("path"),
    }
}

impl Store {
    /// Opens (creating if needed) the SQLite database file and applies the migrations.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        Store::connect(&Database::Sqlite(path.to_path_buf())).await
    }

    /// Connects to the database (creating an SQLite file if needed) and applies the
    /// migrations of its engine. Several processes may start at once: sqlx's migrator takes
    /// an advisory lock on PostgreSQL, and SQLite serialises the writes.
    pub async fn connect(db: &Database) -> Result<Store, StoreError> {
        sqlx::any::install_default_drivers();
        let work = std::sync::Arc::new(tokio::sync::Notify::new());
        match db {
            Database::Sqlite(path) => {
                let pool = AnyPoolOptions::new()
                    .max_connections(8)
                    .after_connect(|conn, _| {
                        Box::pin(async move {
                            // What SqliteConnectOptions would set, which the Any driver's
                            // URL cannot carry.
                            for pragma in [
                                "PRAGMA busy_timeout = 30000",
                                "PRAGMA journal_mode = WAL",
                                "PRAGMA synchronous = NORMAL",
                                "PRAGMA foreign_keys = ON",
                            ] {
                                conn.execute(pragma).await?;
                            }
                            Ok(())
                        })
                    })
                    .connect(&sqlite_url(path)?)
                    .await?;
                migrator(SQLITE_MIGRATIONS).await?.run(&pool).await?;
                Ok(Store {
                    pool,
                    backend: Backend::Sqlite,
                    work,
                })
            }
            Database::Postgres(url) => {
                let pool = AnyPoolOptions::new()
                    .max_connections(8)
                    .acquire_timeout(Duration::from_secs(30))
                    .connect(url)
                    .await?;
                migrator(POSTGRES_MIGRATIONS).await?.run(&pool).await?;
                // One listening connection per process wakes its idle workers when a job is
                // queued anywhere, instead of every worker polling the table.
                let mut listener = sqlx::postgres::PgListener::connect(url).await?;
                listener.listen(JOBS_CHANNEL).await?;
                let notify = work.clone();
                tokio::spawn(async move {
                    loop {
                        match listener.recv().await {
                            Ok(_) => notify.notify_waiters(),
                            Err(e) => {
                                // recv reconnects on the next call; wake the workers so that
                                // nothing waits on a notification that was lost meanwhile.
                                tracing::warn!("job notifications: {e}");
                                notify.notify_waiters();
                                tokio::time::sleep(Duration::from_secs(1)).await;
                            }
                        }
                    }
                });
                Ok(Store {
                    pool,
                    backend: Backend::Postgres,
                    work,
                })
            }
        }
    }

    pub fn pool(&self) -> &AnyPool {
        &self.pool
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Waits until a job may have become claimable or `timeout` passes. On PostgreSQL a
    /// NOTIFY (sent when a job is queued or handed back) ends the wait at once; SQLite has
    /// no notifications, so its workers poll at the timeout.
    pub async fn wait_for_work(&self, timeout: Duration) {
        let _ = tokio::time::timeout(timeout, self.work.notified()).await;
    }

    /// Tells every waiting worker, in every process, that a job may be claimable.
    async fn notify_work<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(
        &self,
        ex: E,
    ) -> Result<(), StoreError> {
        if self.backend == Backend::Postgres {
            sqlx::query("SELECT pg_notify($1, '')")
                .bind(JOBS_CHANNEL)
                .execute(ex)
                .await?;
        }
        Ok(())
    }

    /// A row-lock clause for a read that a write of the same transaction depends on. SQLite's
    /// `BEGIN IMMEDIATE` already holds the database's one write lock; PostgreSQL reads at READ
    /// COMMITTED, so the rows must be locked.
    fn lock_rows(&self, clause: &'static str) -> &'static str {
        match self.backend {
            Backend::Sqlite => "",
            Backend::Postgres => clause,
        }
    }

    /// A transaction that takes the write lock at its start. A deferred one that reads and
    /// then writes fails at once with "database is locked" (SQLITE_BUSY, no busy wait) when
    /// another connection wrote after its read: found by tests/crash.rs under load.
    /// On PostgreSQL a plain transaction, whose reads lock what they depend on (`lock_rows`).
    async fn write_tx(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>, StoreError> {
        Ok(match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.pool.begin().await?,
        })
    }

    // ---- detectors ----

    /// Records the detectors a worker offers; a name registered again takes the newer file's
    /// hash (the operator replaced the model).
    pub async fn register_detectors(
        &self,
        models: &[lidarlabel_worker::ModelRecord],
    ) -> Result<(), StoreError> {
        let now = now_ms();
        for m in models {
            sqlx::query("INSERT INTO detectors (name, sha256, registered_at) VALUES ($1, $2, $3) ON CONFLICT (name) DO UPDATE SET sha256 = excluded.sha256, registered_at = excluded.registered_at")
                .bind(&m.name)
                .bind(&m.sha256)
                .bind(now)
                .execute(&self.pool)
                .await?;
        }
        Ok(())
    }

    /// The detectors the workers have registered, by name.
    pub async fn detectors(&self) -> Result<Vec<lidarlabel_worker::ModelRecord>, StoreError> {
        let rows: Vec<(String, String)> =
            sqlx::query_as("SELECT name, sha256 FROM detectors ORDER BY name")
                .fetch_all(&self.pool)
                .await?;
        Ok(rows
            .into_iter()
            .map(|(name, sha256)| lidarlabel_worker::ModelRecord { name, sha256 })
            .collect())
    }

    // ---- bags ----

    pub async fn insert_bag(&self, b: &NewBag) -> Result<Bag, StoreError> {
        let topics = serde_json::to_string(&b.topics).unwrap_or_else(|_| "[]".into());
        sqlx::query("INSERT INTO bags (id, name, sha256, size_bytes, format, path, start_ns, end_ns, topics, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)")
            .bind(&b.id)
            .bind(&b.name)
            .bind(&b.sha256)
            .bind(b.size_bytes)
            .bind(&b.format)
            .bind(&b.path)
            .bind(b.start_ns)
            .bind(b.end_ns)
            .bind(topics)
            .bind(now_ms())
            .execute(&self.pool)
            .await?;
        self.bag(&b.id)
            .await?
            .ok_or_else(|| StoreError::NotFound(b.id.clone()))
    }

    pub async fn bag(&self, id: &str) -> Result<Option<Bag>, StoreError> {
        let r = sqlx::query("SELECT * FROM bags WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.as_ref().map(bag_from_row))
    }

    pub async fn bag_by_sha(&self, sha: &str) -> Result<Option<Bag>, StoreError> {
        let r = sqlx::query("SELECT * FROM bags WHERE sha256 = $1")
            .bind(sha)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.as_ref().map(bag_from_row))
    }

    pub async fn bags(&self) -> Result<Vec<Bag>, StoreError> {
        let rows = sqlx::query("SELECT * FROM bags ORDER BY created_at, id")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.iter().map(bag_from_row).collect())
    }

    pub async fn bag_paths(&self) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar("SELECT path FROM bags")
            .fetch_all(&self.pool)
            .await?)
    }

    /// Deletes a bag's row and returns its path. Refused while a queued or running job uses
    /// it, and, unless `force`, while a succeeded job or a dataset does: their exports that
    /// need the bag would break. A forced delete marks every job of the bag as having lost it.
    pub async fn delete_bag(&self, id: &str, force: bool) -> Result<String, StoreError> {
        let mut tx = self.write_tx().await?;
        let q = format!(
            "SELECT path FROM bags WHERE id = $1{}",
            self.lock_rows(" FOR UPDATE")
        );
        let path: Option<String> = sqlx::query_scalar(&q)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(path) = path else {
            return Err(StoreError::NotFound(format!("no bag {id}")));
        };
        let active: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE bag_id = $1 AND state IN ('queued', 'running')",
        )
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        if active > 0 {
            return Err(StoreError::Conflict(format!(
                "bag {id} is used by {active} queued or running job(s); cancel them first"
            )));
        }
        let succeeded: Vec<String> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE bag_id = $1 AND state = 'succeeded' ORDER BY created_at, id",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        if !force && !succeeded.is_empty() {
            let rows = sqlx::query("SELECT name, jobs FROM datasets ORDER BY created_at, id")
                .fetch_all(&mut *tx)
                .await?;
            let datasets: Vec<String> = rows
                .iter()
                .filter(|r| {
                    let jobs: Vec<String> =
                        serde_json::from_str(r.get::<&str, _>("jobs")).unwrap_or_default();
                    jobs.iter().any(|j| succeeded.contains(j))
                })
                .map(|r| format!("'{}'", r.get::<String, _>("name")))
                .collect();
            let used = if datasets.is_empty() {
                String::new()
            } else {
                format!(" and dataset(s) {}", datasets.join(", "))
            };
            return Err(StoreError::Conflict(format!(
                "bag {id} is used by succeeded job(s) {}{used}: their exports that need the bag ({}) and the frame view's images would be lost; delete with ?force=true to do it anyway (their Parquet and OpenPCDet exports stay)",
                succeeded.join(", "),
                needs_bag_formats()
            )));
        }
        sqlx::query("UPDATE jobs SET bag_deleted = 1, updated_at = $1 WHERE bag_id = $2")
            .bind(now_ms())
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM bags WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(path)
    }

    // ---- jobs ----

    pub async fn create_job(
        &self,
        new: &NewJobRow<'_>,
        max_attempts: i64,
        max_queued: i64,
    ) -> Result<Job, StoreError> {
        let NewJobRow {
            id,
            bag,
            config,
            model,
            parts,
        } = *new;
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        // The bag's row stays locked until the job is in, so a concurrent delete_bag either
        // runs first (no bag) or waits and then sees the job (conflict).
        let q = format!(
            "SELECT id FROM bags WHERE id = $1{}",
            self.lock_rows(" FOR SHARE")
        );
        let exists: Option<String> = sqlx::query_scalar(&q)
            .bind(bag)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Err(StoreError::NotFound(format!("no bag {bag}")));
        }
        let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
            .fetch_one(&mut *tx)
            .await?;
        if queued >= max_queued {
            return Err(StoreError::Conflict(format!(
                "{queued} jobs are queued, the limit is {max_queued}; try again later"
            )));
        }
        sqlx::query("INSERT INTO jobs (id, bag_id, config, model, state, parts, max_attempts, created_at, updated_at) VALUES ($1, $2, $3, $4, 'queued', $5, $6, $7, $8)")
            .bind(id)
            .bind(bag)
            .bind(config.to_string())
            .bind(model)
            .bind(parts)
            .bind(max_attempts)
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        // The job as created, read before any worker can claim it.
        let job = job_in(&mut *tx, id).await?;
        self.notify_work(&mut *tx).await?;
        tx.commit().await?;
        job.ok_or_else(|| StoreError::NotFound(id.into()))
    }

    pub async fn job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        job_in(&self.pool, id).await
    }

    async fn job_or_not_found(&self, id: &str) -> Result<Job, StoreError> {
        self.job(id)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))
    }

    /// Jobs, newest first; with the total count for paging.
    pub async fn jobs(
        &self,
        state: Option<JobState>,
        limit: i64,
        offset: i64,
    ) -> Result<(Vec<Job>, i64), StoreError> {
        let (rows, total) = match state {
            Some(s) => (
                sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE state = $1 ORDER BY created_at DESC, id LIMIT $2 OFFSET $3"))
                    .bind(s.as_str())
                    .bind(limit)
                    .bind(offset)
                    .fetch_all(&self.pool)
                    .await?,
                sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = $1").bind(s.as_str()).fetch_one(&self.pool).await?,
            ),
            None => (
                sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs ORDER BY created_at DESC, id LIMIT $1 OFFSET $2"))
                    .bind(limit)
                    .bind(offset)
                    .fetch_all(&self.pool)
                    .await?,
                sqlx::query_scalar("SELECT COUNT(*) FROM jobs").fetch_one(&self.pool).await?,
            ),
        };
        Ok((rows.iter().map(job_from_row).collect(), total))
    }

    /// Jobs changed at or after `since_ms` (for the event stream).
    pub async fn jobs_changed_since(&self, since_ms: i64) -> Result<Vec<Job>, StoreError> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE updated_at >= $1 ORDER BY updated_at"
        ))
        .bind(since_ms)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.iter().map(job_from_row).collect())
    }

    pub async fn job_ids(&self) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar("SELECT id FROM jobs")
            .fetch_all(&self.pool)
            .await?)
    }

    /// Jobs in a final state with the dataset directory each keeps (succeeded ones only).
    pub async fn finished_job_dirs(&self) -> Result<Vec<(String, Option<String>)>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, CASE WHEN state = 'succeeded' THEN result_dir END AS keep FROM jobs WHERE state IN ('succeeded', 'failed', 'canceled')",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.iter().map(|r| (r.get("id"), r.get("keep"))).collect())
    }

    /// Queued → canceled at once; running → asked to stop between two frames.
    pub async fn cancel(&self, id: &str) -> Result<Job, StoreError> {
        let now = now_ms();
        // A split job nobody works on right now (its parts queued or done) has nobody to
        // see the request: it ends at once.
        let r = sqlx::query(&format!("UPDATE jobs SET state = 'canceled', finished_at = $1, updated_at = $2 WHERE id = $3 AND (state = 'queued' OR ({IDLE_SPLIT}))"))
            .bind(now)
            .bind(now)
            .bind(id)
            .execute(&self.pool)
            .await?;
        if r.rows_affected() == 0 {
            let r = sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = $1 WHERE id = $2 AND state = 'running'")
                .bind(now)
                .bind(id)
                .execute(&self.pool)
                .await?;
            if r.rows_affected() == 0 {
                let job = self.job_or_not_found(id).await?;
                return Err(StoreError::Conflict(format!(
                    "job {id} is {} and cannot be canceled",
                    job.state.as_str()
                )));
            }
        }
        self.job_or_not_found(id).await
    }

    /// A failed or canceled job goes back to the queue with a fresh set of attempts.
    pub async fn retry(&self, id: &str) -> Result<Job, StoreError> {
        let mut tx = self.write_tx().await?;
        // A retried split job is cut again.
        sqlx::query("DELETE FROM job_parts WHERE job_id = $1 AND EXISTS (SELECT 1 FROM jobs WHERE id = $1 AND state IN ('failed', 'canceled'))")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let r = sqlx::query("UPDATE jobs SET state = 'queued', attempts = 0, error = NULL, cancel_requested = 0, worker = NULL, lease_until = NULL, frames_done = 0, frames_per_second = NULL, started_at = NULL, finished_at = NULL, updated_at = $1 WHERE id = $2 AND state IN ('failed', 'canceled')")
            .bind(now_ms())
            .bind(id)
            .execute(&mut *tx)
            .await?;
        if r.rows_affected() == 0 {
            tx.rollback().await?;
            let job = self.job_or_not_found(id).await?;
            return Err(StoreError::Conflict(format!(
                "job {id} is {}; only failed or canceled jobs can be retried",
                job.state.as_str()
            )));
        }
        // The job as the retry left it (queued), read before any worker can claim it: with
        // PostgreSQL's NOTIFY an idle worker claimed it before a read after the commit.
        let job = job_in(&mut *tx, id).await?;
        self.notify_work(&mut *tx).await?;
        tx.commit().await?;
        job.ok_or_else(|| StoreError::NotFound(format!("no job {id}")))
    }

    /// Deletes a job that is not running, with its results.
    pub async fn delete_job(&self, id: &str) -> Result<(), StoreError> {
        let mut tx = self.write_tx().await?;
        // Locked, so that a claim (which skips locked rows) cannot start it meanwhile.
        let q = format!(
            "SELECT state FROM jobs WHERE id = $1{}",
            self.lock_rows(" FOR UPDATE")
        );
        let state: Option<String> = sqlx::query_scalar(&q)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        match state.as_deref() {
            None => return Err(StoreError::NotFound(format!("no job {id}"))),
            Some("running") => {
                return Err(StoreError::Conflict(format!(
                    "job {id} is running; cancel it first"
                )))
            }
            _ => {}
        }
        sqlx::query("DELETE FROM boxes WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM frames WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM job_parts WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM corrections WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM jobs WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Running jobs whose lease lapsed go back to the queue, or fail once out of attempts.
    /// A split job's parts likewise; a split job whose assembler stopped waits for the next
    /// one, and one canceled while none of its parts ran ends canceled.
    pub async fn requeue_expired(&self) -> Result<u64, StoreError> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let failed = sqlx::query(&format!("UPDATE jobs SET state = 'failed', error = 'the worker stopped responding (lease expired) on attempt ' || attempts || ' of ' || max_attempts, worker = NULL, lease_until = NULL, finished_at = $1, updated_at = $2 WHERE state = 'running' AND lease_until < $3 AND attempts >= max_attempts + (CASE WHEN {HAS_PARTS} THEN 1 ELSE 0 END)"))
            .bind(now)
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let requeued = sqlx::query(&format!("UPDATE jobs SET state = 'queued', worker = NULL, lease_until = NULL, frames_done = 0, updated_at = $1 WHERE state = 'running' AND lease_until < $2 AND NOT {HAS_PARTS}"))
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let reassemble = sqlx::query(&format!("UPDATE jobs SET worker = NULL, lease_until = NULL, updated_at = $1 WHERE state = 'running' AND lease_until < $2 AND {HAS_PARTS}"))
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let parts_failed = sqlx::query("UPDATE jobs SET state = 'failed', error = 'the worker of a part stopped responding (lease expired) on its last attempt', worker = NULL, lease_until = NULL, finished_at = $1, updated_at = $2 WHERE state = 'running' AND EXISTS (SELECT 1 FROM job_parts p WHERE p.job_id = jobs.id AND p.state = 'running' AND p.lease_until < $3 AND p.attempts >= jobs.max_attempts)")
            .bind(now)
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let parts = sqlx::query("UPDATE job_parts SET state = 'queued', worker = NULL, lease_until = NULL, frames_done = 0, updated_at = $1 WHERE state = 'running' AND lease_until < $2")
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        sqlx::query(&format!("UPDATE jobs SET state = 'canceled', finished_at = $1, updated_at = $2 WHERE cancel_requested = 1 AND {IDLE_SPLIT}"))
            .bind(now)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        if requeued.rows_affected() + reassemble.rows_affected() + parts.rows_affected() > 0 {
            self.notify_work(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(failed.rows_affected()
            + requeued.rows_affected()
            + reassemble.rows_affected()
            + parts_failed.rows_affected()
            + parts.rows_affected())
    }

    /// Takes work, atomically, with a lease of `lease_ms`: first a queued part of a split
    /// job, then a split job ready to be assembled, then the oldest queued job. `models`: the
    /// detectors this worker offers; a job or part that names another is left to a worker
    /// that has it (`None`: take any, as a worker without its default model does, to fail
    /// the job with the reason).
    pub async fn claim(
        &self,
        worker: &str,
        lease_ms: i64,
        models: Option<&[String]>,
    ) -> Result<Option<ClaimRow>, StoreError> {
        self.requeue_expired().await?;
        let now = now_ms();
        // SQLite runs one writer at a time, so the subquery's pick cannot be taken between
        // the select and the update; PostgreSQL needs the row lock, and SKIP LOCKED lets
        // concurrent claims take different jobs instead of queueing behind one.
        let skip = |clause: &'static str| self.lock_rows(clause);
        let q = format!("UPDATE job_parts SET state = 'running', worker = $1, lease_until = $2, attempts = attempts + 1, frames_done = 0, updated_at = $3 WHERE (job_id, part) = (SELECT p.job_id, p.part FROM job_parts p JOIN jobs j ON j.id = p.job_id WHERE p.state = 'queued' AND j.state = 'running' AND j.cancel_requested = 0{} ORDER BY j.created_at, p.job_id, p.part LIMIT 1{}) AND state = 'queued' RETURNING job_id, part, attempts, spec", offered("j.model", 4, models), skip(" FOR UPDATE OF p SKIP LOCKED"));
        let part = bind_all(
            sqlx::query(&q).bind(worker).bind(now + lease_ms).bind(now),
            models,
        )
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = part {
            let job: String = row.get("job_id");
            sqlx::query("UPDATE jobs SET updated_at = $1 WHERE id = $2")
                .bind(now)
                .bind(&job)
                .execute(&self.pool)
                .await?;
            let (bag_path, config) = self.bag_and_config(&job).await?;
            return Ok(Some(ClaimRow {
                job_id: job,
                attempt: row.get::<i64, _>("attempts") as u32,
                bag_path,
                config,
                kind: ClaimKind::Part {
                    part: row.get::<i64, _>("part") as u32,
                    spec: row.get("spec"),
                },
            }));
        }
        let q = format!("UPDATE jobs SET worker = $1, lease_until = $2, attempts = attempts + 1, updated_at = $3 WHERE id = (SELECT id FROM jobs WHERE state = 'running' AND worker IS NULL AND cancel_requested = 0 AND {HAS_PARTS} AND NOT EXISTS (SELECT 1 FROM job_parts p WHERE p.job_id = jobs.id AND p.state <> 'succeeded') ORDER BY created_at, id LIMIT 1{}) AND worker IS NULL RETURNING id, attempts, bag_id, config, started_at", skip(" FOR UPDATE SKIP LOCKED"));
        let assemble = sqlx::query(&q)
            .bind(worker)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(&self.pool)
            .await?;
        if let Some(row) = assemble {
            let job: String = row.get("id");
            let dirs: Vec<Option<String>> = sqlx::query_scalar(
                "SELECT result_dir FROM job_parts WHERE job_id = $1 ORDER BY part",
            )
            .bind(&job)
            .fetch_all(&self.pool)
            .await?;
            let (bag_path, _) = self.bag_and_config(&job).await?;
            return Ok(Some(ClaimRow {
                job_id: job,
                attempt: row.get::<i64, _>("attempts") as u32,
                bag_path,
                config: row.get("config"),
                kind: ClaimKind::Assemble {
                    dirs: dirs.into_iter().flatten().collect(),
                    started_at: row.get::<Option<i64>, _>("started_at").unwrap_or(now),
                },
            }));
        }
        let pick = format!(
            "SELECT id FROM jobs WHERE state = 'queued'{} ORDER BY created_at, id LIMIT 1{}",
            offered("model", 5, models),
            skip(" FOR UPDATE SKIP LOCKED")
        );
        let q = format!("UPDATE jobs SET state = 'running', worker = $1, lease_until = $2, attempts = attempts + 1, started_at = $3, frames_done = 0, cancel_requested = 0, updated_at = $4 WHERE id = ({pick}) AND state = 'queued' RETURNING id, attempts, bag_id, config, parts");
        let row = bind_all(
            sqlx::query(&q)
                .bind(worker)
                .bind(now + lease_ms)
                .bind(now)
                .bind(now),
            models,
        )
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let bag_id: String = row.get("bag_id");
        let bag_path: Option<String> = sqlx::query_scalar("SELECT path FROM bags WHERE id = $1")
            .bind(&bag_id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(Some(ClaimRow {
            job_id: row.get("id"),
            attempt: row.get::<i64, _>("attempts") as u32,
            bag_path: bag_path.unwrap_or_default(),
            config: row.get("config"),
            kind: ClaimKind::Job {
                parts: row.get::<i64, _>("parts").clamp(1, u32::MAX as i64) as u32,
            },
        }))
    }

    async fn bag_and_config(&self, job: &str) -> Result<(String, String), StoreError> {
        let row = sqlx::query("SELECT b.path AS path, j.config AS config FROM jobs j LEFT JOIN bags b ON b.id = j.bag_id WHERE j.id = $1")
            .bind(job)
            .fetch_one(&self.pool)
            .await?;
        Ok((
            row.get::<Option<String>, _>("path").unwrap_or_default(),
            row.get("config"),
        ))
    }

    // ---- split jobs ----

    /// Cuts a job this worker holds into parts (`(first frame, spec JSON)` each), recording
    /// what the cut read from the object store; the job stays running and nobody holds it
    /// until its parts are done. False when the worker lost the job meanwhile.
    pub async fn split_job(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        parts: &[(u32, String)],
        fetched_bytes: Option<u64>,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let r = sqlx::query(&format!("UPDATE jobs SET worker = NULL, lease_until = NULL, parts = $1, split_by = $2, split_fetched_bytes = $3, updated_at = $4 WHERE {}", job_held(5)))
            .persistent(false)
            .bind(parts.len() as i64)
            .bind(worker)
            .bind(fetched_bytes.map(|b| b as i64))
            .bind(now)
            .bind(id)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await?;
        if r.rows_affected() == 0 {
            return Ok(false);
        }
        sqlx::query("DELETE FROM job_parts WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        for (k, (first, spec)) in parts.iter().enumerate() {
            sqlx::query("INSERT INTO job_parts (job_id, part, spec, first_frame, state, updated_at) VALUES ($1, $2, $3, $4, 'queued', $5)")
                .bind(id)
                .bind(k as i64)
                .bind(spec)
                .bind(*first as i64)
                .bind(now)
                .execute(&mut *tx)
                .await?;
        }
        self.notify_work(&mut *tx).await?;
        tx.commit().await?;
        Ok(true)
    }

    /// A job this worker holds that cannot be split: labelled whole from here on. False when
    /// the worker lost the job meanwhile.
    pub async fn set_whole(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
    ) -> Result<bool, StoreError> {
        let r = sqlx::query(&format!(
            "UPDATE jobs SET parts = 1, updated_at = $1 WHERE {}",
            job_held(2)
        ))
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .bind(attempt as i64)
        .execute(&self.pool)
        .await?;
        Ok(r.rows_affected() > 0)
    }

    /// A split job whose parts do not add up to a whole run (held by its assembler): its
    /// parts are dropped and it is queued again, to be labelled whole, with its attempts
    /// afresh (the cut and the assembly were not tries of a whole run).
    pub async fn unsplit(&self, id: &str, worker: &str, attempt: u32) -> Result<bool, StoreError> {
        let mut tx = self.write_tx().await?;
        let r = sqlx::query(&format!("UPDATE jobs SET parts = 1, state = 'queued', attempts = 0, worker = NULL, lease_until = NULL, frames_done = 0, updated_at = $1 WHERE {}", job_held(2)))
            .bind(now_ms())
            .bind(id)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await?;
        if r.rows_affected() > 0 {
            sqlx::query("DELETE FROM job_parts WHERE job_id = $1")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            self.notify_work(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(r.rows_affected() > 0)
    }

    /// Renews a part's lease (and records its progress, and the job's sum of its parts').
    pub async fn part_control(
        &self,
        id: &str,
        part: u32,
        worker: &str,
        attempt: u32,
        progress: Option<FrameProgress>,
        lease_ms: i64,
    ) -> Result<Control, StoreError> {
        let now = now_ms();
        let q = match progress {
            Some(_) => format!("UPDATE job_parts SET lease_until = $1, updated_at = $2, frames_done = $3, frames_total = $4 WHERE {} RETURNING job_id", part_held(5)),
            None => format!("UPDATE job_parts SET lease_until = $1, updated_at = $2 WHERE {} RETURNING job_id", part_held(3)),
        };
        let mut query = sqlx::query(&q).bind(now + lease_ms).bind(now);
        if let Some(p) = progress {
            query = query.bind(p.done).bind(p.total);
        }
        let held = query
            .bind(id)
            .bind(part as i64)
            .bind(worker)
            .bind(attempt as i64)
            .fetch_optional(&self.pool)
            .await?;
        if held.is_none() {
            return Ok(Control::Lost);
        }
        if progress.is_some() {
            let sums = sqlx::query("SELECT CAST(SUM(frames_done) AS BIGINT) AS done, CAST(SUM(frames_total) AS BIGINT) AS total, COUNT(frames_total) AS known, COUNT(*) AS n FROM job_parts WHERE job_id = $1")
                .bind(id)
                .fetch_one(&self.pool)
                .await?;
            let done: i64 = sums.get::<Option<i64>, _>("done").unwrap_or(0);
            let total = if sums.get::<i64, _>("known") == sums.get::<i64, _>("n") {
                sums.get::<Option<i64>, _>("total")
            } else {
                None
            };
            let started: Option<i64> =
                sqlx::query_scalar("SELECT started_at FROM jobs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(&self.pool)
                    .await?
                    .flatten();
            let secs = started.map_or(0.0, |s| (now - s) as f64 / 1e3);
            let fps = if secs > 0.0 { done as f64 / secs } else { 0.0 };
            sqlx::query("UPDATE jobs SET frames_done = $1, frames_total = $2, frames_per_second = $3, updated_at = $4 WHERE id = $5 AND state = 'running'")
                .persistent(false)
                .bind(done)
                .bind(total)
                .bind(fps)
                .bind(now)
                .bind(id)
                .execute(&self.pool)
                .await?;
        }
        let job: Option<AnyRow> =
            sqlx::query("SELECT state, cancel_requested FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
        Ok(match job {
            Some(r) if r.get::<String, _>("state") != "running" => Control::Lost,
            Some(r) if r.get::<i64, _>("cancel_requested") != 0 => Control::Cancel,
            Some(_) => Control::Continue,
            None => Control::Lost,
        })
    }

    /// Records a part as done (its dataset under `result_dir`), only if `worker` still holds
    /// this attempt of it. The job becomes ready to assemble with its last part.
    pub async fn part_complete(
        &self,
        id: &str,
        part: u32,
        worker: &str,
        attempt: u32,
        result_dir: &str,
        fetched_bytes: Option<u64>,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let r = sqlx::query(&format!("UPDATE job_parts SET state = 'succeeded', lease_until = NULL, result_dir = $1, fetched_bytes = $2, frames_done = COALESCE(frames_total, frames_done), updated_at = $3 WHERE {}", part_held(4)))
            .persistent(false)
            .bind(result_dir)
            .bind(fetched_bytes.map(|b| b as i64))
            .bind(now)
            .bind(id)
            .bind(part as i64)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await?;
        if r.rows_affected() == 0 {
            return Ok(false);
        }
        sqlx::query("UPDATE jobs SET updated_at = $1 WHERE id = $2")
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        self.notify_work(&mut *tx).await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Ends a split job from one of its parts (failed with `error`, or canceled), only if
    /// `worker` holds that part.
    pub async fn part_finish(
        &self,
        id: &str,
        part: u32,
        worker: &str,
        attempt: u32,
        state: JobState,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let r = sqlx::query(&format!("UPDATE job_parts SET state = 'queued', worker = NULL, lease_until = NULL, updated_at = $1 WHERE {}", part_held(2)))
            .bind(now)
            .bind(id)
            .bind(part as i64)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await?;
        if r.rows_affected() == 0 {
            return Ok(false);
        }
        sqlx::query("UPDATE jobs SET state = $1, error = $2, worker = NULL, lease_until = NULL, finished_at = $3, updated_at = $4 WHERE id = $5 AND state = 'running'")
            .bind(state.as_str())
            .bind(error)
            .bind(now)
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Hands a held part back to the queue without counting the attempt.
    pub async fn part_release(
        &self,
        id: &str,
        part: u32,
        worker: &str,
        attempt: u32,
    ) -> Result<bool, StoreError> {
        let r = sqlx::query(&format!("UPDATE job_parts SET state = 'queued', attempts = attempts - 1, worker = NULL, lease_until = NULL, frames_done = 0, updated_at = $1 WHERE {}", part_held(2)))
            .bind(now_ms())
            .bind(id)
            .bind(part as i64)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&self.pool)
            .await?;
        if r.rows_affected() > 0 {
            self.notify_work(&self.pool).await?;
        }
        Ok(r.rows_affected() > 0)
    }

    /// How a job was split, and its parts (none for a job labelled whole).
    pub async fn job_parts(&self, id: &str) -> Result<JobParts, StoreError> {
        let job =
            sqlx::query("SELECT parts, split_by, split_fetched_bytes FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?
                .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))?;
        let rows = sqlx::query("SELECT part, state, first_frame, attempts, worker, frames_done, frames_total, fetched_bytes FROM job_parts WHERE job_id = $1 ORDER BY part")
            .bind(id)
            .fetch_all(&self.pool)
            .await?;
        Ok(JobParts {
            parts: job.get("parts"),
            split_by: job.get("split_by"),
            split_fetched_bytes: job.get("split_fetched_bytes"),
            items: rows
                .iter()
                .map(|r| JobPart {
                    part: r.get("part"),
                    state: r.get("state"),
                    first_frame: r.get("first_frame"),
                    attempts: r.get("attempts"),
                    worker: r.get("worker"),
                    frames_done: r.get("frames_done"),
                    frames_total: r.get("frames_total"),
                    fetched_bytes: r.get("fetched_bytes"),
                })
                .collect(),
        })
    }

    async fn control(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        binds: (Option<i64>, Option<i64>, Option<f64>),
        lease_ms: i64,
    ) -> Result<Control, StoreError> {
        let now = now_ms();
        // Two statements, not one with NULLs for "unchanged": sqlx's PostgreSQL driver
        // prepares a statement with the types of its first binds, and a NULL f64 is sent as
        // float4, so the same statement later refused every real frames/s ("incorrect binary
        // data format in bind parameter 5").
        let r = match binds {
            (Some(done), Some(total), Some(fps)) => {
                sqlx::query(&format!("UPDATE jobs SET lease_until = $1, updated_at = $2, frames_done = $3, frames_total = $4, frames_per_second = $5 WHERE {} RETURNING cancel_requested", job_held(6)))
                    .bind(now + lease_ms)
                    .bind(now)
                    .bind(done)
                    .bind(total)
                    .bind(fps)
                    .bind(id)
                    .bind(worker)
                    .bind(attempt as i64)
                    .fetch_optional(&self.pool)
                    .await?
            }
            _ => {
                sqlx::query(&format!("UPDATE jobs SET lease_until = $1, updated_at = $2 WHERE {} RETURNING cancel_requested", job_held(3)))
                    .bind(now + lease_ms)
                    .bind(now)
                    .bind(id)
                    .bind(worker)
                    .bind(attempt as i64)
                    .fetch_optional(&self.pool)
                    .await?
            }
        };
        Ok(match r {
            None => Control::Lost,
            Some(r) if r.get::<i64, _>("cancel_requested") != 0 => Control::Cancel,
            Some(_) => Control::Continue,
        })
    }

    pub async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        lease_ms: i64,
    ) -> Result<Control, StoreError> {
        self.control(id, worker, attempt, (None, None, None), lease_ms)
            .await
    }

    pub async fn progress(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        p: FrameProgress,
        lease_ms: i64,
    ) -> Result<Control, StoreError> {
        self.control(
            id,
            worker,
            attempt,
            (Some(p.done), Some(p.total), Some(p.fps)),
            lease_ms,
        )
        .await
    }

    /// Records a finished attempt's results and marks the job succeeded, in one transaction,
    /// only if `worker` still holds `attempt`. Returns false when it does not.
    pub async fn complete(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        result_dir: &str,
        r: &JobResult,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let fps = r.summary["frames_per_second"].as_f64();
        let total = r.summary["frames"].as_i64();
        // Not a prepared statement: `fps` may be NULL, which sqlx would fix the statement's
        // parameter type to float4 with (see `control`).
        let updated = sqlx::query(&format!("UPDATE jobs SET state = 'succeeded', worker = NULL, lease_until = NULL, summary = $1, result_dir = $2, error = NULL, frames_done = COALESCE($3, frames_done), frames_total = $4, frames_per_second = $5, finished_at = $6, updated_at = $7 WHERE {}", job_held(8)))
            .persistent(false)
            .bind(r.summary.to_string())
            .bind(result_dir)
            .bind(total)
            .bind(total)
            .bind(fps)
            .bind(now)
            .bind(now)
            .bind(id)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await?;
        if updated.rows_affected() == 0 {
            return Ok(false);
        }
        sqlx::query("DELETE FROM frames WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM boxes WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        for f in &r.frames {
            let nboxes = f.boxes.len() as i64;
            sqlx::query("INSERT INTO frames (job_id, frame, stamp_ns, num_points, num_labelled, num_removed, num_boxes, cameras, decode_ms, detect_ms, fuse_ms) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)")
                .bind(id)
                .bind(f.row.frame as i64)
                .bind(f.row.stamp_ns)
                .bind(f.row.num_points as i64)
                .bind(f.row.num_labelled as i64)
                .bind(f.row.num_removed as i64)
                .bind(nboxes)
                .bind(serde_json::to_string(&f.cameras).unwrap_or_else(|_| "[]".into()))
                .bind(f.decode.as_secs_f64() * 1e3)
                .bind(f.detect.as_secs_f64() * 1e3)
                .bind(f.fuse.as_secs_f64() * 1e3)
                .execute(&mut *tx)
                .await?;
        }
        for b in &r.boxes {
            // No NULL is bound, as in `control`: the statement is prepared with its first
            // binds' types, a NULL f64 goes as float4, and every later box's velocity was
            // refused ("incorrect binary data format in bind parameter 20"). What a box lacks
            // (a velocity; a track's box: its camera and 2D box) is a NULL literal instead.
            let from_image = b.from_image();
            let mut cols = vec![
                "job_id",
                "frame",
                "instance",
                "label",
                "score",
                "x",
                "y",
                "z",
                "length",
                "width",
                "height",
                "yaw",
                "num_points",
                "track",
                "quality",
                "flags",
                "source",
            ];
            let mut values: Vec<String> = (1..=cols.len()).map(|k| format!("${k}")).collect();
            let mut binds = cols.len();
            let mut optional = |names: &[&'static str], present: bool| {
                for n in names {
                    cols.push(n);
                    values.push(if present {
                        binds += 1;
                        format!("${binds}")
                    } else {
                        "NULL".into()
                    });
                }
            };
            optional(&["camera", "x1", "y1", "x2", "y2"], from_image);
            optional(&["vx", "vy"], b.velocity.is_some());
            let sql = format!(
                "INSERT INTO boxes ({}) VALUES ({})",
                cols.join(", "),
                values.join(", ")
            );
            let mut q = sqlx::query(&sql)
                .bind(id)
                .bind(b.frame as i64)
                .bind(b.instance as i64)
                .bind(&b.label)
                .bind(b.score as f64)
                .bind(b.xyz[0] as f64)
                .bind(b.xyz[1] as f64)
                .bind(b.xyz[2] as f64)
                .bind(b.lwh[0] as f64)
                .bind(b.lwh[1] as f64)
                .bind(b.lwh[2] as f64)
                .bind(b.yaw as f64)
                .bind(b.num_points as i64)
                .bind(b.track as i64)
                .bind(b.quality as f64)
                .bind(&b.flags)
                .bind(b.source.as_str());
            if from_image {
                q = q
                    .bind(&b.camera)
                    .bind(b.bbox[0] as f64)
                    .bind(b.bbox[1] as f64)
                    .bind(b.bbox[2] as f64)
                    .bind(b.bbox[3] as f64);
            }
            if let Some(v) = b.velocity {
                q = q.bind(v[0] as f64).bind(v[1] as f64);
            }
            q.execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Ends a held attempt in `state` (failed or canceled) with an optional reason.
    pub async fn finish(
        &self,
        id: &str,
        worker: &str,
        attempt: u32,
        state: JobState,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let r = sqlx::query(&format!("UPDATE jobs SET state = $1, error = $2, worker = NULL, lease_until = NULL, finished_at = $3, updated_at = $4 WHERE {}", job_held(5)))
            .bind(state.as_str())
            .bind(error)
            .bind(now)
            .bind(now)
            .bind(id)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() > 0)
    }

    /// Hands a held job back to the queue without counting the attempt.
    pub async fn release(&self, id: &str, worker: &str, attempt: u32) -> Result<bool, StoreError> {
        // A split job's assembler hands back only the assembly: the parts stay done.
        let r = sqlx::query(&format!("UPDATE jobs SET state = CASE WHEN {HAS_PARTS} THEN 'running' ELSE 'queued' END, attempts = attempts - 1, worker = NULL, lease_until = NULL, frames_done = CASE WHEN {HAS_PARTS} THEN frames_done ELSE 0 END, updated_at = $1 WHERE {}", job_held(2)))
            .bind(now_ms())
            .bind(id)
            .bind(worker)
            .bind(attempt as i64)
            .execute(&self.pool)
            .await?;
        if r.rows_affected() > 0 {
            self.notify_work(&self.pool).await?;
        }
        Ok(r.rows_affected() > 0)
    }

    // ---- results ----

    pub async fn frames(&self, job: &str) -> Result<Vec<Frame>, StoreError> {
        let rows = sqlx::query("SELECT * FROM frames WHERE job_id = $1 ORDER BY frame")
            .bind(job)
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.iter().map(frame_from_row).collect())
    }

    pub async fn frame(
        &self,
        job: &str,
        frame: i64,
    ) -> Result<Option<(Frame, Vec<Box3>)>, StoreError> {
        let r = sqlx::query("SELECT * FROM frames WHERE job_id = $1 AND frame = $2")
            .bind(job)
            .bind(frame)
            .fetch_optional(&self.pool)
            .await?;
        let Some(r) = r else { return Ok(None) };
        let boxes =
            sqlx::query("SELECT * FROM boxes WHERE job_id = $1 AND frame = $2 ORDER BY instance")
                .bind(job)
                .bind(frame)
                .fetch_all(&self.pool)
                .await?;
        Ok(Some((
            frame_from_row(&r),
            boxes.iter().map(box_from_row).collect(),
        )))
    }

    /// The boxes of a job to doubt first: by ascending `quality` (boxes labelled before
    /// quality scores last), at most `limit`, those of at most `max_quality`; and how many
    /// boxes that is in all.
    pub async fn doubtful_boxes(
        &self,
        job: &str,
        max_quality: f64,
        limit: i64,
    ) -> Result<(Vec<Box3>, i64), StoreError> {
        let boxes = sqlx::query(
            "SELECT * FROM boxes WHERE job_id = $1 AND (quality IS NULL OR quality <= $2) \
             ORDER BY quality IS NULL, quality, frame, instance LIMIT $3",
        )
        .bind(job)
        .bind(max_quality)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        let total: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM boxes WHERE job_id = $1 AND (quality IS NULL OR quality <= $2)",
        )
        .bind(job)
        .bind(max_quality)
        .fetch_one(&self.pool)
        .await?;
        Ok((boxes.iter().map(box_from_row).collect(), total))
    }

    // ---- review ----

    /// A job's review edits in the order they were made, with their revision, author and
    /// time (ms).
    pub async fn edit_log(&self, job: &str) -> Result<Vec<EditRecord>, StoreError> {
        let rows =
            sqlx::query("SELECT * FROM corrections WHERE job_id = $1 ORDER BY revision, seq")
                .bind(job)
                .fetch_all(&self.pool)
                .await?;
        Ok(rows.iter().map(edit_from_row).collect())
    }

    /// A job's review edits, in order, as the worker crate folds them.
    pub async fn edits(&self, job: &str) -> Result<Vec<Edit>, StoreError> {
        Ok(self
            .review_at(job)
            .await?
            .1
            .into_iter()
            .map(|e| e.edit)
            .collect())
    }

    /// The job's review revision and its edits up to it: one state, even while another
    /// writer commits (the revision is read first, and only edits up to it are kept).
    pub async fn review_at(&self, job: &str) -> Result<(i64, Vec<EditRecord>), StoreError> {
        let revision = self.review_revision(job).await?;
        let mut log = self.edit_log(job).await?;
        log.retain(|e| e.revision <= revision);
        Ok((revision, log))
    }

    /// The job's review revision: how many writes its review has had.
    pub async fn review_revision(&self, job: &str) -> Result<i64, StoreError> {
        let r: Option<i64> = sqlx::query_scalar("SELECT review_revision FROM jobs WHERE id = $1")
            .bind(job)
            .fetch_optional(&self.pool)
            .await?;
        r.ok_or_else(|| StoreError::NotFound(format!("no job {job}")))
    }

    /// Appends `edits` as the job's next review revision, only if the job is still at `base`:
    /// a reviewer who did not see the latest write gets [`StoreError::StaleRevision`] and
    /// loses nothing that was stored.
    pub async fn append_edits(
        &self,
        job: &str,
        base: i64,
        edits: &[Edit],
        author: &str,
    ) -> Result<i64, StoreError> {
        let mut tx = self.write_tx().await?;
        let bumped = sqlx::query(
            "UPDATE jobs SET review_revision = review_revision + 1 WHERE id = $1 AND review_revision = $2",
        )
        .bind(job)
        .bind(base)
        .execute(&mut *tx)
        .await?;
        if bumped.rows_affected() == 0 {
            drop(tx);
            let current = self.review_revision(job).await?;
            return Err(StoreError::StaleRevision {
                job: job.into(),
                base,
                current,
            });
        }
        let revision = base + 1;
        let now = now_ms();
        for (seq, e) in edits.iter().enumerate() {
            // Absent fields are written as NULL literals: sqlx's Any driver binds a null
            // float to PostgreSQL in a format it rejects (the boxes insert avoids it too).
            let mut values = vec!["$1", "$2", "$3", "$4", "$5", "$6", "$7", "$8"]
                .into_iter()
                .map(String::from)
                .collect::<Vec<_>>();
            let mut n = values.len();
            let mut slot = |present: bool| {
                if present {
                    n += 1;
                    format!("${n}")
                } else {
                    "NULL".to_string()
                }
            };
            let label = slot(e.label.is_some());
            let geometry: Vec<String> = e.geometry.iter().map(|g| slot(g.is_some())).collect();
            let track = slot(e.track.is_some());
            values.push(label);
            values.extend(geometry);
            values.push(track);
            let sql = format!(
                "INSERT INTO corrections (job_id, revision, seq, frame, instance, action, author, created_at, label, x, y, z, length, width, height, yaw, track) VALUES ({})",
                values.join(", ")
            );
            let mut q = sqlx::query(&sql)
                .bind(job)
                .bind(revision)
                .bind(seq as i64)
                .bind(e.frame as i64)
                .bind(e.instance as i64)
                .bind(action_str(e.action))
                .bind(author)
                .bind(now);
            if let Some(l) = &e.label {
                q = q.bind(l.clone());
            }
            for g in e.geometry.iter().flatten() {
                q = q.bind(f64::from(*g));
            }
            if let Some(t) = e.track {
                q = q.bind(i64::from(t));
            }
            q.execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(revision)
    }

    /// The highest instance of a frame's machine boxes and the highest track of the job: an
    /// added box is numbered above both.
    pub async fn box_numbering(&self, job: &str, frame: i64) -> Result<(i64, i64), StoreError> {
        let instance: Option<i64> = sqlx::query_scalar(
            "SELECT CAST(MAX(instance) AS BIGINT) FROM boxes WHERE job_id = $1 AND frame = $2",
        )
        .bind(job)
        .bind(frame)
        .fetch_one(&self.pool)
        .await?;
        let track: Option<i64> =
            sqlx::query_scalar("SELECT CAST(MAX(track) AS BIGINT) FROM boxes WHERE job_id = $1")
                .bind(job)
                .fetch_one(&self.pool)
                .await?;
        Ok((instance.unwrap_or(0), track.unwrap_or(0)))
    }

    /// One machine box of a job.
    pub async fn machine_box(
        &self,
        job: &str,
        frame: i64,
        instance: i64,
    ) -> Result<Option<Box3>, StoreError> {
        let r =
            sqlx::query("SELECT * FROM boxes WHERE job_id = $1 AND frame = $2 AND instance = $3")
                .bind(job)
                .bind(frame)
                .bind(instance)
                .fetch_optional(&self.pool)
                .await?;
        Ok(r.as_ref().map(box_from_row))
    }

    /// The boxes of one track of a job, in frame order.
    pub async fn track(&self, job: &str, track: i64) -> Result<Vec<Box3>, StoreError> {
        let boxes =
            sqlx::query("SELECT * FROM boxes WHERE job_id = $1 AND track = $2 ORDER BY frame")
                .bind(job)
                .bind(track)
                .fetch_all(&self.pool)
                .await?;
        Ok(boxes.iter().map(box_from_row).collect())
    }

    // ---- metrics ----

    pub async fn job_counts(&self) -> Result<Vec<(String, i64)>, StoreError> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.iter().map(|r| (r.get("state"), r.get("n"))).collect())
    }

    pub async fn frames_processed(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar("SELECT CAST(COALESCE(SUM(frames_done), 0) AS BIGINT) FROM jobs WHERE state IN ('running', 'succeeded')").fetch_one(&self.pool).await?)
    }

    /// Cumulative counts of per-frame stage latencies at or below each bucket (ms), with
    /// the sum and count, over all recorded frames.
    pub async fn stage_histogram(
        &self,
        column: &str,
        buckets: &[f64],
    ) -> Result<(Vec<i64>, f64, i64), StoreError> {
        let mut counts = Vec::with_capacity(buckets.len());
        for b in buckets {
            let n: i64 =
                sqlx::query_scalar(&format!("SELECT COUNT(*) FROM frames WHERE {column} <= $1"))
                    .bind(b)
                    .fetch_one(&self.pool)
                    .await?;
            counts.push(n);
        }
        let r = sqlx::query(&format!(
            "SELECT COALESCE(SUM({column}), 0.0) AS s, COUNT(*) AS n FROM frames"
        ))
        .fetch_one(&self.pool)
        .await?;
        Ok((counts, r.get("s"), r.get("n")))
    }
}

fn frame_from_row(r: &AnyRow) -> Frame {
    Frame {
        frame: r.get("frame"),
        stamp_ns: r.get("stamp_ns"),
        num_points: r.get("num_points"),
        num_labelled: r.get("num_labelled"),
        num_removed: r.get("num_removed"),
        num_boxes: r.get("num_boxes"),
        cameras: serde_json::from_str(r.get::<&str, _>("cameras")).unwrap_or_default(),
        decode_ms: r.get("decode_ms"),
        detect_ms: r.get("detect_ms"),
        fuse_ms: r.get("fuse_ms"),
    }
}

impl From<lidarlabel_worker::BoxRow> for Box3 {
    fn from(b: lidarlabel_worker::BoxRow) -> Box3 {
        let from_image = b.from_image();
        let px = |k: usize| from_image.then_some(b.bbox[k] as f64);
        Box3 {
            frame: b.frame as i64,
            instance: b.instance as i64,
            score: b.score as f64,
            x: b.xyz[0] as f64,
            y: b.xyz[1] as f64,
            z: b.xyz[2] as f64,
            length: b.lwh[0] as f64,
            width: b.lwh[1] as f64,
            height: b.lwh[2] as f64,
            yaw: b.yaw as f64,
            num_points: b.num_points as i64,
            x1: px(0),
            y1: px(1),
            x2: px(2),
            y2: px(3),
            camera: from_image.then_some(b.camera),
            track: b.track as i64,
            vx: b.velocity.map(|v| v[0] as f64),
            vy: b.velocity.map(|v| v[1] as f64),
            quality: Some(b.quality as f64),
            flags: b.flags,
            source: b.source.as_str().into(),
            review: b.review.map(|r| r.as_str().into()),
            label: b.label,
        }
    }
}

/// A stored review edit: what, by whom, when.
#[derive(Debug, Clone)]
pub struct EditRecord {
    pub revision: i64,
    pub author: String,
    pub created_at: i64,
    pub edit: Edit,
}

fn action_str(a: Action) -> &'static str {
    match a {
        Action::Accept => "accept",
        Action::Delete => "delete",
        Action::Change => "change",
        Action::Add => "add",
        Action::MarkFrameReviewed => "mark_frame_reviewed",
    }
}

fn edit_from_row(r: &AnyRow) -> EditRecord {
    let g = |c: &str| r.get::<Option<f64>, _>(c).map(|v| v as f32);
    EditRecord {
        revision: r.get("revision"),
        author: r.get("author"),
        created_at: r.get("created_at"),
        edit: Edit {
            frame: r.get::<i64, _>("frame") as u32,
            instance: r.get::<i64, _>("instance") as u32,
            action: match r.get::<&str, _>("action") {
                "accept" => Action::Accept,
                "delete" => Action::Delete,
                "change" => Action::Change,
                "add" => Action::Add,
                _ => Action::MarkFrameReviewed,
            },
            label: r.get("label"),
            geometry: [
                g("x"),
                g("y"),
                g("z"),
                g("length"),
                g("width"),
                g("height"),
                g("yaw"),
            ],
            track: r.get::<Option<i64>, _>("track").map(|t| t as u32),
        },
    }
}

fn box_from_row(r: &AnyRow) -> Box3 {
    Box3 {
        frame: r.get("frame"),
        instance: r.get("instance"),
        label: r.get("label"),
        score: r.get("score"),
        x: r.get("x"),
        y: r.get("y"),
        z: r.get("z"),
        length: r.get("length"),
        width: r.get("width"),
        height: r.get("height"),
        yaw: r.get("yaw"),
        num_points: r.get("num_points"),
        camera: r.get("camera"),
        x1: r.get("x1"),
        y1: r.get("y1"),
        x2: r.get("x2"),
        y2: r.get("y2"),
        track: r.get("track"),
        vx: r.get("vx"),
        vy: r.get("vy"),
        quality: r.get("quality"),
        flags: r.get("flags"),
        source: r.get("source"),
        review: None,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_migration_file_is_embedded() {
        for (dir, embedded) in [
            ("sqlite", super::SQLITE_MIGRATIONS),
            ("postgres", super::POSTGRES_MIGRATIONS),
        ] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../migrations")
                .join(dir);
            let mut files: Vec<(String, String)> = std::fs::read_dir(&path)
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| p.extension().is_some_and(|e| e == "sql"))
                .map(|p| {
                    let name = p.file_name().unwrap().to_string_lossy().into_owned();
                    (name, std::fs::read_to_string(&p).unwrap())
                })
                .collect();
            files.sort();
            let embedded: Vec<(String, String)> = embedded
                .iter()
                .map(|(n, s)| (n.to_string(), s.to_string()))
                .collect();
            assert_eq!(embedded, files, "migrations/{dir}");
        }
    }

    use super::*;

    #[test]
    fn database_settings_parse_and_hide_passwords() {
        assert_eq!(
            Database::parse("postgres://u:secret@db:5432/ll").unwrap(),
            Database::Postgres("postgres://u:secret@db:5432/ll".into())
        );
        assert_eq!(
            Database::parse("postgres://u:secret@db:5432/ll")
                .unwrap()
                .display(),
            "postgres://u@db:5432/ll"
        );
        assert_eq!(
            Database::parse("sqlite:///tmp/x.db").unwrap(),
            Database::Sqlite("/tmp/x.db".into())
        );
        assert_eq!(
            Database::parse("data/x.db").unwrap(),
            Database::Sqlite("data/x.db".into())
        );
        let e = Database::parse("mysql://root@db/ll")
            .unwrap_err()
            .to_string();
        assert!(e.contains("only postgres:// and sqlite://"), "{e}");
    }

    #[test]
    fn sqlite_urls_escape_what_a_url_would_misread() {
        assert_eq!(
            sqlite_url(Path::new("/data dir/a#b?c%.db")).unwrap(),
            "sqlite:///data%20dir/a%23b%3Fc%25.db?mode=rwc"
        );
    }

    #[tokio::test]
    async fn a_data_directory_with_odd_characters_opens() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd #1? 100%").join("lidarlabel.db");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let store = Store::open(&path).await.unwrap();
        assert_eq!(store.backend(), Backend::Sqlite);
        assert!(path.exists());
        assert_eq!(store.job_counts().await.unwrap(), vec![]);
    }
}
