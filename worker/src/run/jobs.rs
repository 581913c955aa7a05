//! The job loop: claim a job from a queue, label its bag, report progress per frame, renew the
//! lease, and finish, fail or hand the job back. The queue is a trait: this crate knows nothing
//! of the database behind it (the server crate implements it over SQL).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::dataset::BoxRow;
use crate::run::pipeline::{FrameReport, Progress, RunOptions};
use crate::{Config, Error};

/// A job this worker holds the lease of.
#[derive(Debug, Clone)]
pub struct Claim {
    pub job_id: String,
    /// 1 for the first try; a lapsed lease gives the next claim attempt + 1.
    pub attempt: u32,
    pub bag: PathBuf,
    pub config: Config,
    /// The named detector of `config` (the service's), recorded in place of its file.
    pub model: Option<crate::detect::models::ModelRecord>,
    /// Where this attempt writes its dataset; each attempt has its own directory, so a worker
    /// that lost its lease can never mix its files into another attempt's.
    pub out_dir: PathBuf,
    pub work: Work,
    /// Bytes read from an object store to make the claim (none without one).
    pub fetched_bytes: Option<u64>,
}

/// What a claim asks for.
#[derive(Debug, Clone)]
pub enum Work {
    /// Label the bag.
    Run,
    /// Label one part of the bag (`crate::run::split`); `attempt` is the part's.
    Part(crate::plan::part::Part),
    /// Assemble a split job from its parts' datasets (in part order); the job has taken
    /// `wall` so far. The claim's `bag` is the bag's path as a whole run would record it.
    Assemble { parts: Vec<PathBuf>, wall: Duration },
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
    /// An assembly found that the parts do not add up to a whole run: label the bag whole.
    fn unsplit(&self, claim: &Claim, worker: &str, reason: &str) -> Result<(), QueueError> {
        self.fail(claim, worker, reason)
    }
    /// Waits after a claim found nothing: `idle` by default; a queue that can be told of new
    /// jobs may return as soon as one is queued and wait longer otherwise.
    fn wait_for_work(&self, idle: Duration) {
        std::thread::sleep(idle);
    }
}

#[derive(Debug, Clone)]
pub struct WorkerOptions {
    pub runtime: Option<PathBuf>,
    /// Time between lease renewals.
    pub heartbeat: Duration,
    /// Time between claims when the queue is empty.
    pub idle: Duration,
    /// What one job may use before it is failed.
    pub budget: Budget,
}

impl Default for WorkerOptions {
    fn default() -> Self {
        WorkerOptions {
            runtime: None,
            heartbeat: Duration::from_secs(2),
            idle: Duration::from_millis(250),
            budget: Budget::default(),
        }
    }
}

/// Limits on one job: wall time since it was claimed, and the resident memory of the worker
/// process (with several worker threads in one process, the memory of them all).
#[derive(Debug, Clone, Copy, Default)]
pub struct Budget {
    pub time: Option<Duration>,
    /// Bytes of resident memory.
    pub memory: Option<u64>,
}

impl Budget {
    /// Why a job that started at `started` is over its budget, if it is.
    pub fn exceeded(&self, started: Instant) -> Option<String> {
        if let Some(t) = self.time {
            if started.elapsed() > t {
                return Some(format!("exceeded time budget of {} s", t.as_secs_f64()));
            }
        }
        if let Some(m) = self.memory {
            if let Some(rss) = rss_bytes().filter(|&r| r > m) {
                return Some(format!(
                    "exceeded memory budget of {} MB (RSS {} MB)",
                    m / 1_000_000,
                    rss.div_ceil(1_000_000)
                ));
            }
        }
        None
    }
}

/// The resident set size of this process. `VmRSS` of /proc/self/status is in kB, so no page
/// size has to be known (statm counts pages). None where /proc is not there.
pub fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Why a run stopped early.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stop {
    Cancel,
    Lost,
    Shutdown,
    /// Over its time or memory budget; the job has been failed with the reason.
    Budget,
}

struct JobProgress<'a> {
    queue: &'a dyn JobQueue,
    claim: &'a Claim,
    worker: &'a str,
    shutdown: &'a AtomicBool,
    stop: Mutex<Option<Stop>>,
    frames: Mutex<Vec<FrameReport>>,
    started: Instant,
    budget: Budget,
}

impl JobProgress<'_> {
    fn stop_with(&self, s: Stop) -> bool {
        self.stop.lock().map(|mut g| *g.get_or_insert(s)).ok();
        false
    }
    /// Fails the job at once when it is over budget, from whichever thread notices first:
    /// the pipeline between two frames, or the watchdog while a frame takes long. The run
    /// itself stops at its next frame.
    fn within_budget(&self) -> bool {
        let Some(reason) = self.budget.exceeded(self.started) else {
            return true;
        };
        let first = self
            .stop
            .lock()
            .map(|mut g| {
                let first = g.is_none();
                g.get_or_insert(Stop::Budget);
                first
            })
            .unwrap_or(false);
        if first {
            tracing::warn!("failed: {reason}");
            if let Err(e) = self.queue.fail(self.claim, self.worker, &reason) {
                tracing::warn!("could not record the failure: {e}");
            }
        }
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
        if !self.keep_going() {
            return false;
        }
        let fps = r.done as f64 / self.started.elapsed().as_secs_f64().max(1e-6);
        self.control(
            self.queue
                .progress(self.claim, self.worker, r.done, r.total, fps),
        )
    }

    fn keep_going(&self) -> bool {
        if self.shutdown.load(Ordering::SeqCst) {
            return self.stop_with(Stop::Shutdown);
        }
        if !self.within_budget() {
            return false;
        }
        self.stop.lock().map_or(true, |g| g.is_none())
    }
}

enum Ran {
    Run(Box<crate::Summary>),
    Assembled(crate::run::split::Assembled),
}

enum Failure {
    Run(Error),
    Assemble(crate::run::split::AssembleError),
}

impl From<crate::run::split::AssembleError> for Failure {
    fn from(e: crate::run::split::AssembleError) -> Self {
        Failure::Assemble(e)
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
        budget: opts.budget,
    };
    let done = AtomicBool::new(false);
    let result = std::thread::scope(|s| {
        s.spawn(|| {
            let mut last = Instant::now();
            while !done.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(50));
                // The watchdog: a single frame can be long (or hang), and memory can grow
                // within one.
                if !progress.within_budget() {
                    break;
                }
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
            model: claim.model.clone(),
            ..Default::default()
        };
        let r = match &claim.work {
            Work::Assemble { parts, wall } => {
                crate::run::split::assemble(parts, &claim.bag, &claim.out_dir, *wall)
                    .map(Ran::Assembled)
                    .map_err(Failure::from)
            }
            work => {
                let run_opts = RunOptions {
                    part: match work {
                        Work::Part(p) => Some(p.clone()),
                        _ => None,
                    },
                    ..run_opts
                };
                crate::run(
                    &claim.bag,
                    &claim.out_dir,
                    &claim.config,
                    &run_opts,
                    &progress,
                )
                .map(|s| Ran::Run(Box::new(s)))
                .map_err(Failure::Run)
            }
        };
        done.store(true, Ordering::SeqCst);
        r
    });
    let stop = progress.stop.lock().ok().and_then(|g| *g);
    match (result, stop) {
        (_, Some(Stop::Budget)) => {
            // Failed with the reason when it was noticed; whatever the run wrote is dropped.
            let _ = std::fs::remove_dir_all(&claim.out_dir);
            Ok(())
        }
        (Ok(Ran::Assembled(a)), _) => {
            let boxes = a
                .frames
                .iter()
                .flat_map(|f| f.boxes.iter().cloned())
                .collect();
            tracing::info!(frames = a.frames.len(), "assembled");
            complete_or_fail(
                queue,
                claim,
                worker,
                &JobResult {
                    summary: a.summary,
                    frames: a.frames,
                    boxes,
                },
            )
        }
        (Err(Failure::Assemble(crate::run::split::AssembleError::Mismatch(m))), _) => {
            tracing::warn!("parts do not add up ({m}); the bag is labelled whole");
            queue.unsplit(claim, worker, &m)
        }
        (Err(Failure::Assemble(e)), _) => {
            let reason = format!("assembling the parts: {e}");
            tracing::warn!("failed: {reason}");
            queue.fail(claim, worker, &reason)
        }
        (Ok(Ran::Run(summary)), _) => {
            let frames = progress.frames.into_inner().unwrap_or_default();
            // The dataset's boxes, not the frames' reports: a track's boxes are refined from
            // all its sweeps when the run ends, after its frames were reported.
            let boxes = match crate::dataset::read::read_boxes(&claim.out_dir) {
                Ok(b) => b,
                Err(e) => {
                    let reason = format!("reading the run's boxes back: {e}");
                    tracing::warn!("failed: {reason}");
                    return queue.fail(claim, worker, &reason);
                }
            };
            let summary = serde_json::to_value(&summary).map_err(|e| QueueError(e.to_string()))?;
            tracing::info!(frames = frames.len(), "succeeded");
            complete_or_fail(
                queue,
                claim,
                worker,
                &JobResult {
                    summary,
                    frames,
                    boxes,
                },
            )
        }
        (Err(Failure::Run(Error::Canceled)), Some(Stop::Cancel)) => {
            tracing::info!("canceled");
            queue.canceled(claim, worker)
        }
        (Err(Failure::Run(Error::Canceled)), Some(Stop::Lost)) => {
            tracing::warn!("lease lost; another worker has the job");
            Ok(())
        }
        (Err(Failure::Run(Error::Canceled)), Some(Stop::Shutdown)) => {
            tracing::info!("shutting down: job handed back");
            queue.release(claim, worker)
        }
        (Err(Failure::Run(e)), _) => {
            let reason = e.to_string();
            tracing::warn!("failed: {reason}");
            queue.fail(claim, worker, &reason)
        }
    }
}

/// Commits the results; when the store refuses them, fails the job with the store's reason.
/// Left to its lease, the job would run again on every attempt and end as a worker that
/// stopped responding. A job another attempt took over stays that attempt's: the store fails
/// only the attempt this worker holds.
fn complete_or_fail(
    queue: &dyn JobQueue,
    claim: &Claim,
    worker: &str,
    result: &JobResult,
) -> Result<(), QueueError> {
    queue.complete(claim, worker, result).or_else(|e| {
        let reason = format!("storing the results: {e}");
        tracing::warn!("failed: {reason}");
        queue
            .fail(claim, worker, &reason)
            .map_err(|f| QueueError(format!("{reason}; recording the failure: {f}")))
    })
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
            Ok(None) => queue.wait_for_work(opts.idle),
            Err(e) => {
                tracing::warn!("claim failed: {e}");
                std::thread::sleep(opts.idle * 4);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_name_what_was_exceeded() {
        let started = Instant::now() - Duration::from_millis(2500);
        let none = Budget::default();
        assert_eq!(none.exceeded(started), None);
        let time = Budget {
            time: Some(Duration::from_secs(2)),
            memory: None,
        };
        assert_eq!(
            time.exceeded(started).as_deref(),
            Some("exceeded time budget of 2 s")
        );
        assert_eq!(time.exceeded(Instant::now()), None);
        let rss = rss_bytes().expect("/proc/self/status");
        // A test binary with its allocator and threads is more than a megabyte resident.
        assert!(rss > 1_000_000, "{rss}");
        let memory = Budget {
            time: None,
            memory: Some(1_000_000),
        };
        let reason = memory.exceeded(Instant::now()).unwrap();
        let named: u64 = reason
            .strip_prefix("exceeded memory budget of 1 MB (RSS ")
            .and_then(|r| r.strip_suffix(" MB)"))
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{reason}"));
        assert!(
            named.abs_diff(rss.div_ceil(1_000_000)) <= 2,
            "{reason} vs {rss}"
        );
        let roomy = Budget {
            time: None,
            memory: Some(rss * 100),
        };
        assert_eq!(roomy.exceeded(Instant::now()), None);
    }
}
