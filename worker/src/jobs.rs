//! The job loop: claim a job from a queue, label its bag, report progress per frame, renew the
//! lease, and finish, fail or hand the job back. The queue is a trait: this crate knows nothing
//! of the database behind it (the server crate implements it over SQL).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::dataset::BoxRow;
use crate::pipeline::{FrameReport, Progress, RunOptions};
use crate::{Config, Error};

/// A job this worker holds the lease of.
#[derive(Debug, Clone)]
pub struct Claim {
    pub job_id: String,
    /// 1 for the first try; a lapsed lease gives the next claim attempt + 1.
    pub attempt: u32,
    pub bag: PathBuf,
    pub config: Config,
    /// Where this attempt writes its dataset; each attempt has its own directory, so a worker
    /// that lost its lease can never mix its files into another attempt's.
    pub out_dir: PathBuf,
}

/// What the queue says about a held job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// A user asked to cancel: stop between two frames.
    Cancel,
    /// The lease was lost (it lapsed and the job went to another worker): stop, write nothing.
    Lost,
}

#[derive(Debug, thiserror::Error)]
#[error("job queue: {0}")]
pub struct QueueError(pub String);

/// A finished job's results.
#[derive(Debug, Clone)]
pub struct JobResult {
    pub summary: serde_json::Value,
    pub frames: Vec<FrameReport>,
    pub boxes: Vec<BoxRow>,
}

pub trait JobQueue: Sync {
    fn claim(&self, worker: &str) -> Result<Option<Claim>, QueueError>;
    /// Renews the lease.
    fn heartbeat(&self, claim: &Claim, worker: &str) -> Result<Control, QueueError>;
    fn progress(
        &self,
        claim: &Claim,
        worker: &str,
        done: usize,
        total: usize,
        fps: f64,
    ) -> Result<Control, QueueError>;
    /// Commits the results, only if this worker still holds this attempt.
    fn complete(&self, claim: &Claim, worker: &str, result: &JobResult) -> Result<(), QueueError>;
    fn fail(&self, claim: &Claim, worker: &str, reason: &str) -> Result<(), QueueError>;
    fn canceled(&self, claim: &Claim, worker: &str) -> Result<(), QueueError>;
    /// Hands the job back to the queue untouched (the worker is shutting down).
    fn release(&self, claim: &Claim, worker: &str) -> Result<(), QueueError>;
}

#[derive(Debug, Clone)]
pub struct WorkerOptions {
    pub runtime: Option<PathBuf>,
    /// Time between lease renewals.
    pub heartbeat: Duration,
    /// Time between claims when the queue is empty.
    pub idle: Duration,
}

impl Default for WorkerOptions {
    fn default() -> Self {
        WorkerOptions {
            runtime: None,
            heartbeat: Duration::from_secs(2),
            idle: Duration::from_millis(250),
        }
    }
}

/// Why a run stopped early.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stop {
    Cancel,
    Lost,
    Shutdown,
}

struct JobProgress<'a> {
    queue: &'a dyn JobQueue,
    claim: &'a Claim,
    worker: &'a str,
    shutdown: &'a AtomicBool,
    stop: Mutex<Option<Stop>>,
    frames: Mutex<Vec<FrameReport>>,
    started: Instant,
}

impl JobProgress<'_> {
    fn stop_with(&self, s: Stop) -> bool {
        self.stop.lock().map(|mut g| *g.get_or_insert(s)).ok();
        false
    }
    fn control(&self, c: Result<Control, QueueError>) -> bool {
        match c {
            Ok(Control::Continue) => true,
            Ok(Control::Cancel) => self.stop_with(Stop::Cancel),
            Ok(Control::Lost) => self.stop_with(Stop::Lost),
            Err(e) => {
                // A queue hiccup is not a reason to drop the work; the heartbeat decides.
                tracing::warn!(job = %self.claim.job_id, "progress not recorded: {e}");
                true
            }
        }
    }
}

impl Progress for JobProgress<'_> {
    fn frame_done(&self, r: &FrameReport) -> bool {
        if let Ok(mut f) = self.frames.lock() {
            f.push(r.clone());
        }
        if self.shutdown.load(Ordering::SeqCst) {
            return self.stop_with(Stop::Shutdown);
        }
        if let Ok(g) = self.stop.lock() {
            if g.is_some() {
                return false;
            }
        }
        let fps = r.done as f64 / self.started.elapsed().as_secs_f64().max(1e-6);
        self.control(
            self.queue
                .progress(self.claim, self.worker, r.done, r.total, fps),
        )
    }
}

/// Runs one claimed job to its end state.
pub fn run_claim(
    queue: &dyn JobQueue,
    worker: &str,
    claim: &Claim,
    shutdown: &AtomicBool,
    opts: &WorkerOptions,
) -> Result<(), QueueError> {
    let span = tracing::info_span!("job", id = %claim.job_id, attempt = claim.attempt);
    let _enter = span.enter();
    tracing::info!(bag = %claim.bag.display(), "labelling");
    let progress = JobProgress {
        queue,
        claim,
        worker,
        shutdown,
        stop: Mutex::new(None),
        frames: Mutex::new(Vec::new()),
        started: Instant::now(),
    };
    let done = AtomicBool::new(false);
    let result = std::thread::scope(|s| {
        s.spawn(|| {
            let mut last = Instant::now();
            while !done.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(50));
                if last.elapsed() >= opts.heartbeat {
                    last = Instant::now();
                    if !progress.control(queue.heartbeat(claim, worker)) {
                        break;
                    }
                }
            }
        });
        let run_opts = RunOptions {
            runtime: opts.runtime.clone(),
            overwrite: true,
            ..Default::default()
        };
        let r = crate::run(
            &claim.bag,
            &claim.out_dir,
            &claim.config,
            &run_opts,
            &progress,
        );
        done.store(true, Ordering::SeqCst);
        r
    });
    let stop = progress.stop.lock().ok().and_then(|g| *g);
    match (result, stop) {
        (Ok(summary), _) => {
            let frames = progress.frames.into_inner().unwrap_or_default();
            let boxes = frames
                .iter()
                .flat_map(|f| f.boxes.iter().cloned())
                .collect();
            let summary = serde_json::to_value(&summary).map_err(|e| QueueError(e.to_string()))?;
            tracing::info!(frames = frames.len(), "succeeded");
            queue.complete(
                claim,
                worker,
                &JobResult {
                    summary,
                    frames,
                    boxes,
                },
            )
        }
        (Err(Error::Canceled), Some(Stop::Cancel)) => {
            tracing::info!("canceled");
            queue.canceled(claim, worker)
        }
        (Err(Error::Canceled), Some(Stop::Lost)) => {
            tracing::warn!("lease lost; another worker has the job");
            Ok(())
        }
        (Err(Error::Canceled), Some(Stop::Shutdown)) => {
            tracing::info!("shutting down: job handed back");
            queue.release(claim, worker)
        }
        (Err(e), _) => {
            let reason = e.to_string();
            tracing::warn!("failed: {reason}");
            queue.fail(claim, worker, &reason)
        }
    }
}

/// Claims and runs jobs until `shutdown` is set. Returns after the current job is finished
/// or handed back.
pub fn work(queue: &dyn JobQueue, worker: &str, shutdown: &AtomicBool, opts: &WorkerOptions) {
    while !shutdown.load(Ordering::SeqCst) {
        match queue.claim(worker) {
            Ok(Some(claim)) => {
                if let Err(e) = run_claim(queue, worker, &claim, shutdown, opts) {
                    tracing::warn!(job = %claim.job_id, "could not record the end of the job: {e}");
                }
            }
            Ok(None) => std::thread::sleep(opts.idle),
            Err(e) => {
                tracing::warn!("claim failed: {e}");
                std::thread::sleep(opts.idle * 4);
            }
        }
    }
}
