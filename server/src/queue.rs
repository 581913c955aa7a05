//! The pipeline's job queue over the SQL store. Worker threads are plain threads (the
//! pipeline is CPU-bound and blocking); each call runs on the tokio runtime and waits.

use std::path::PathBuf;
use std::time::Duration;

use lidarlabel_worker::jobs::{Claim, Control, JobQueue, JobResult, QueueError};
use lidarlabel_worker::Config;

use crate::storage::Layout;
use crate::store::{Backend, FrameProgress, JobState, Store};

pub struct SqlQueue {
    pub store: Store,
    pub layout: Layout,
    pub rt: tokio::runtime::Handle,
    pub lease_ms: i64,
    /// The detector model used when a job's config names none.
    pub default_model: Option<PathBuf>,
    /// Longest wait of an idle worker before it looks at the queue again.
    pub poll: Duration,
}

/// How long an idle worker waits before it claims again, unless told of a job. SQLite has no
/// notifications, so its workers poll; PostgreSQL wakes them with NOTIFY, and the wait only
/// bounds the delay when a notification is missed (sent while the worker was claiming): with
/// 100 idle workers that is 50 claims a second, not 500.
pub fn default_poll(backend: Backend) -> Duration {
    match backend {
        Backend::Sqlite => Duration::from_millis(200),
        Backend::Postgres => Duration::from_secs(2),
    }
}

fn q<E: std::fmt::Display>(e: E) -> QueueError {
    QueueError(e.to_string())
}

impl SqlQueue {
    /// Fails a job this worker has just claimed, before any pipeline run, with `reason`.
    fn fail_claimed(
        &self,
        job: &str,
        worker: &str,
        attempt: u32,
        reason: &str,
    ) -> Result<(), QueueError> {
        self.rt
            .block_on(
                self.store
                    .finish(job, worker, attempt, JobState::Failed, Some(reason)),
            )
            .map_err(q)?;
        Ok(())
    }

    /// Runs `fut` to its end while renewing the job's lease, so that a long fetch or upload
    /// outside the pipeline's own heartbeats does not look like a dead worker.
    fn with_lease<T>(
        &self,
        job: &str,
        worker: &str,
        attempt: u32,
        fut: impl std::future::Future<Output = T>,
    ) -> T {
        self.rt.block_on(async {
            let every = Duration::from_millis((self.lease_ms / 4).max(50) as u64);
            let beat = async {
                let mut t = tokio::time::interval(every);
                t.tick().await;
                loop {
                    t.tick().await;
                    let _ = self
                        .store
                        .heartbeat(job, worker, attempt, self.lease_ms)
                        .await;
                }
            };
            tokio::select! {
                v = fut => v,
                _ = beat => unreachable!("the heartbeat loop never ends"),
            }
        })
    }
}

impl JobQueue for SqlQueue {
    fn claim(&self, worker: &str) -> Result<Option<Claim>, QueueError> {
        let Some(row) = self
            .rt
            .block_on(self.store.claim(worker, self.lease_ms))
            .map_err(q)?
        else {
            return Ok(None);
        };
        let raw: serde_json::Value = serde_json::from_str(&row.config).map_err(q)?;
        let mut config: Config = match serde_json::from_value(raw.clone()) {
            Ok(c) => c,
            Err(e) => {
                // Checked at submission; a config the pipeline no longer reads fails the job.
                let reason = format!("invalid config: {e}");
                self.fail_claimed(&row.job_id, worker, row.attempt, &reason)?;
                return Ok(None);
            }
        };
        let names_model = raw.get("detector").and_then(|d| d.get("model")).is_some();
        if let (false, Some(m)) = (names_model, &self.default_model) {
            config.detector.model = m.clone();
        }
        let out_dir = self
            .layout
            .abs(&self.layout.attempt_dir(&row.job_id, row.attempt));
        // From the object store when there is one: ranged reads of what the pipeline reads,
        // under a renewed lease (a big bag takes longer than one).
        let fetched = self.with_lease(
            &row.job_id,
            worker,
            row.attempt,
            self.layout.local_bag(&row.bag_path),
        );
        let bag = match fetched {
            Ok(p) => p,
            Err(e) if e.is_permanent() => {
                // Not in the store, or its index lies: no retry will fetch it.
                let reason = format!("the bag cannot be read from the store: {e}");
                self.fail_claimed(&row.job_id, worker, row.attempt, &reason)?;
                return Ok(None);
            }
            Err(e) => {
                // The store is unreachable, not the job at fault: hand it back uncounted.
                let _ = self
                    .rt
                    .block_on(self.store.release(&row.job_id, worker, row.attempt));
                return Err(QueueError(format!("bag of job {}: {e}", row.job_id)));
            }
        };
        Ok(Some(Claim {
            job_id: row.job_id,
            attempt: row.attempt,
            bag,
            config,
            out_dir,
        }))
    }

    fn heartbeat(&self, c: &Claim, worker: &str) -> Result<Control, QueueError> {
        self.rt
            .block_on(
                self.store
                    .heartbeat(&c.job_id, worker, c.attempt, self.lease_ms),
            )
            .map_err(q)
    }

    fn progress(
        &self,
        c: &Claim,
        worker: &str,
        done: usize,
        total: usize,
        fps: f64,
    ) -> Result<Control, QueueError> {
        self.rt
            .block_on(self.store.progress(
                &c.job_id,
                worker,
                c.attempt,
                FrameProgress {
                    done: done as i64,
                    total: total as i64,
                    fps,
                },
                self.lease_ms,
            ))
            .map_err(q)
    }

    fn complete(&self, c: &Claim, worker: &str, result: &JobResult) -> Result<(), QueueError> {
        let rel = self.layout.attempt_dir(&c.job_id, c.attempt);
        // Up to the store under the attempt's own keys, which nobody reads until the commit
        // below names them.
        self.with_lease(
            &c.job_id,
            worker,
            c.attempt,
            self.layout.blobs.put_dir(&self.layout.abs(&rel), &rel),
        )
        .map_err(q)?;
        let ok = self
            .rt
            .block_on(
                self.store
                    .complete(&c.job_id, worker, c.attempt, &rel, result),
            )
            .map_err(q)?;
        if !ok {
            // Another attempt owns the job now: this attempt's files are not the dataset.
            let _ = std::fs::remove_dir_all(self.layout.abs(&rel));
            let _ = self.rt.block_on(self.layout.blobs.delete_dir(&rel));
            return Err(QueueError(format!(
                "job {} attempt {} was taken over; results dropped",
                c.job_id, c.attempt
            )));
        }
        // Earlier attempts' leftovers (a killed worker's) are not needed any more.
        if let Err(e) = self
            .rt
            .block_on(self.layout.blobs.delete_other_attempts(&c.job_id, &rel))
        {
            tracing::warn!(job = %c.job_id, "earlier attempts stay in the store: {e}");
        }
        if let Ok(entries) = std::fs::read_dir(self.layout.abs(&format!("jobs/{}", c.job_id))) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy() != format!("attempt-{}", c.attempt) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        Ok(())
    }

    fn fail(&self, c: &Claim, worker: &str, reason: &str) -> Result<(), QueueError> {
        self.rt
            .block_on(self.store.finish(
                &c.job_id,
                worker,
                c.attempt,
                JobState::Failed,
                Some(reason),
            ))
            .map_err(q)?;
        Ok(())
    }

    fn canceled(&self, c: &Claim, worker: &str) -> Result<(), QueueError> {
        self.rt
            .block_on(
                self.store
                    .finish(&c.job_id, worker, c.attempt, JobState::Canceled, None),
            )
            .map_err(q)?;
        Ok(())
    }

    fn wait_for_work(&self, _idle: Duration) {
        self.rt.block_on(self.store.wait_for_work(self.poll));
    }

    fn release(&self, c: &Claim, worker: &str) -> Result<(), QueueError> {
        self.rt
            .block_on(self.store.release(&c.job_id, worker, c.attempt))
            .map_err(q)?;
        Ok(())
    }
}
