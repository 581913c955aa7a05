//! The pipeline's job queue over the SQL store. Worker threads are plain threads (the
//! pipeline is CPU-bound and blocking); each call runs on the tokio runtime and waits.

use std::path::PathBuf;
use std::time::Duration;

use std::sync::Arc;

use lidarlabel_worker::{
    Claim, Config, Control, JobConfig, JobQueue, JobResult, Model, ModelRecord, Models, Part,
    QueueError, Work,
};

use crate::bucket::Fetch;
use crate::data_dir::Layout;
use crate::job_db::{Backend, ClaimKind, ClaimRow, FrameProgress, JobState, Store};

pub struct SqlQueue {
    pub store: Store,
    pub layout: Layout,
    pub rt: tokio::runtime::Handle,
    pub lease_ms: i64,
    /// The detectors this worker offers; a job names one or takes the default. `Err` says
    /// why there are none (the default model is missing): every job then fails with it.
    pub models: Result<std::sync::Arc<Models>, String>,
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

/// A part's dataset: `jobs/<id>/part-<k>/cut-<c>-attempt-<n>` (a retried job is cut again,
/// and its parts' attempts count from 1 again: the cut keeps their files apart).
fn part_dir(job: &str, part: &Part, attempt: u32) -> String {
    format!(
        "jobs/{job}/part-{}/cut-{}-attempt-{attempt}",
        part.index, part.cut
    )
}

/// The run config of a claimed job, with the file of the detector it names on this worker,
/// and the detector it records (name and sha256). A job that `detects` fails without its
/// model; one that does not takes the model when this worker has it (its class names) and
/// records none.
fn run_config(
    models: &Result<Arc<Models>, String>,
    job: JobConfig,
    detects: bool,
) -> Result<(Config, Option<ModelRecord>), String> {
    let name = job.detector.model.clone();
    let found = match models {
        Ok(models) => models.get(name.as_deref()).cloned().ok_or_else(|| {
            format!(
                "this worker offers no detector named '{}' (it has: {})",
                name.as_deref().unwrap_or_default(),
                models
                    .records()
                    .iter()
                    .map(|r| r.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }),
        Err(e) => Err(format!("this worker has no detector: {e}")),
    };
    match (found, detects) {
        (Ok(m), true) => Ok((job.into_config(&m), Some(m.record))),
        (Ok(m), false) => Ok((job.into_config(&m), None)),
        (Err(reason), true) => Err(reason),
        (Err(_), false) => Ok((job.into_config(&Model::none()), None)),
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
        self.with_lease_of(job, None, worker, attempt, fut)
    }

    /// As `with_lease`, of a part of the job when `part` is given.
    fn with_lease_of<T>(
        &self,
        job: &str,
        part: Option<u32>,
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
                    let _ = match part {
                        Some(p) => {
                            self.store
                                .part_control(job, p, worker, attempt, None, self.lease_ms)
                                .await
                        }
                        None => {
                            self.store
                                .heartbeat(job, worker, attempt, self.lease_ms)
                                .await
                        }
                    };
                }
            };
            tokio::select! {
                v = fut => v,
                _ = beat => unreachable!("the heartbeat loop never ends"),
            }
        })
    }
}

/// `bags/<id>` of a bag path, and the rest (the bag inside that directory).
fn bag_dir(bag_path: &str) -> (String, String) {
    let parts: Vec<&str> = bag_path.splitn(3, '/').collect();
    let dir = parts.iter().take(2).copied().collect::<Vec<_>>().join("/");
    (dir, parts.get(2).copied().unwrap_or("").to_string())
}

fn join_rest(root: PathBuf, rest: &str) -> PathBuf {
    if rest.is_empty() {
        root
    } else {
        root.join(rest)
    }
}

/// Where a part's window of the bag is fetched to (a part of a bag is not the bag: it must
/// never be taken for the cached whole one).
fn part_cache(job: &str, part: &Part, attempt: u32) -> String {
    format!("tmp/part-{job}-{}-{}-{attempt}", part.cut, part.index)
}

enum Fetched {
    Ok(PathBuf, u64),
    /// The job was failed or handed back; claim again.
    Done,
}

impl SqlQueue {
    /// Fetches `how` of a bag under the job's lease into `dest_rel`; a permanent failure
    /// fails the job, a passing one hands it back (`Err`).
    fn fetch_bag(
        &self,
        row: &ClaimRow,
        worker: &str,
        dest_rel: Option<&str>,
        how: Fetch,
    ) -> Result<Fetched, QueueError> {
        let (dir, rest) = bag_dir(&row.bag_path);
        let dest = dest_rel.unwrap_or(&dir);
        let part = match &row.kind {
            ClaimKind::Part { part, .. } => Some(*part),
            _ => None,
        };
        let fetched = self.with_lease_of(
            &row.job_id,
            part,
            worker,
            row.attempt,
            self.layout.blobs.local_as(&self.layout, &dir, dest, how),
        );
        match fetched {
            Ok((p, n)) => Ok(Fetched::Ok(join_rest(p, &rest), n)),
            Err(e) if e.is_permanent() => {
                // Not in the store, or its index lies: no retry will fetch it.
                let reason = format!("the bag cannot be read from the store: {e}");
                self.fail_row(row, worker, &reason)?;
                Ok(Fetched::Done)
            }
            Err(e) => {
                // The store is unreachable, not the job at fault: hand it back uncounted.
                let _ = self.rt.block_on(async {
                    match &row.kind {
                        ClaimKind::Part { part, .. } => {
                            self.store
                                .part_release(&row.job_id, *part, worker, row.attempt)
                                .await
                        }
                        _ => self.store.release(&row.job_id, worker, row.attempt).await,
                    }
                });
                Err(QueueError(format!("bag of job {}: {e}", row.job_id)))
            }
        }
    }

    fn fail_row(&self, row: &ClaimRow, worker: &str, reason: &str) -> Result<(), QueueError> {
        match &row.kind {
            ClaimKind::Part { part, .. } => self
                .rt
                .block_on(self.store.part_finish(
                    &row.job_id,
                    *part,
                    worker,
                    row.attempt,
                    JobState::Failed,
                    Some(reason),
                ))
                .map(|_| ())
                .map_err(q),
            _ => self.fail_claimed(&row.job_id, worker, row.attempt, reason),
        }
    }

    /// Cuts a claimed job into parts. False when the bag is labelled whole instead.
    fn split(
        &self,
        row: &ClaimRow,
        config: &Config,
        worker: &str,
        parts: u32,
    ) -> Result<Option<bool>, QueueError> {
        let dest = format!("tmp/split-{}-{}", row.job_id, row.attempt);
        let (path, bytes) = match self.fetch_bag(row, worker, Some(&dest), Fetch::Split)? {
            Fetched::Ok(p, n) => (p, n),
            Fetched::Done => return Ok(None),
        };
        let cut = lidarlabel_worker::Bag::open(&path)
            .map_err(|e| e.to_string())
            .and_then(|bag| lidarlabel_worker::split::plan_split(&bag, config, parts as usize));
        let _ = std::fs::remove_dir_all(self.layout.abs(&dest));
        let mut cut = match cut {
            Ok(c) => c,
            Err(reason) => {
                tracing::info!(job = %row.job_id, "labelled whole, not in {parts} parts: {reason}");
                let held = self
                    .rt
                    .block_on(self.store.set_whole(&row.job_id, worker, row.attempt))
                    .map_err(q)?;
                return Ok(held.then_some(false));
            }
        };
        // Unique per cut of this job: the clock of the cut.
        let id = crate::job_db::now_ms().max(0) as u64;
        for p in &mut cut {
            p.cut = id;
        }
        let specs: Vec<(u32, String)> = cut
            .iter()
            .map(|p| Ok((p.frame_offset, serde_json::to_string(p).map_err(q)?)))
            .collect::<Result<_, QueueError>>()?;
        let remote = self.layout.blobs.is_remote().then_some(bytes);
        let ok = self
            .rt
            .block_on(
                self.store
                    .split_job(&row.job_id, worker, row.attempt, &specs, remote),
            )
            .map_err(q)?;
        tracing::info!(job = %row.job_id, parts = specs.len(), "bag cut into parts");
        Ok(ok.then_some(true))
    }
}

impl JobQueue for SqlQueue {
    fn claim(&self, worker: &str) -> Result<Option<Claim>, QueueError> {
        // Only the jobs that name a detector this worker has (or none).
        let offered: Option<Vec<String>> = self
            .models
            .as_ref()
            .ok()
            .map(|m| m.records().into_iter().map(|r| r.name).collect());
        // Twice at most: a job cut into parts is followed by the claim of one of its parts.
        for _ in 0..2 {
            let Some(row) = self
                .rt
                .block_on(self.store.claim(worker, self.lease_ms, offered.as_deref()))
                .map_err(q)?
            else {
                return Ok(None);
            };
            let job: JobConfig = match serde_json::from_str(&row.config) {
                Ok(c) => c,
                Err(e) => {
                    // Checked at submission; a config the pipeline no longer reads fails the job.
                    let reason = format!("invalid config: {e}");
                    self.fail_row(&row, worker, &reason)?;
                    return Ok(None);
                }
            };
            // A job whose boxes come from the bag's topics, and the assembly of a split job,
            // run no detector: they need none of this worker's models.
            let detects =
                job.detections.is_none() && !matches!(row.kind, ClaimKind::Assemble { .. });
            let (config, record) = match run_config(&self.models, job, detects) {
                Ok(c) => c,
                Err(reason) => {
                    self.fail_row(&row, worker, &reason)?;
                    return Ok(None);
                }
            };
            let claim = |bag: PathBuf, out_rel: String, work: Work, fetched: Option<u64>| Claim {
                job_id: row.job_id.clone(),
                attempt: row.attempt,
                bag,
                config: config.clone(),
                model: record.clone(),
                out_dir: self.layout.abs(&out_rel),
                work,
                fetched_bytes: fetched,
            };
            let remote = self.layout.blobs.is_remote();
            match &row.kind {
                ClaimKind::Job { parts } if *parts > 1 => {
                    match self.split(&row, &config, worker, *parts)? {
                        None | Some(true) => continue,
                        Some(false) => {}
                    }
                }
                ClaimKind::Job { .. } => {}
                ClaimKind::Part { part, spec } => {
                    let p: Part = match serde_json::from_str(spec) {
                        Ok(p) => p,
                        Err(e) => {
                            self.fail_row(&row, worker, &format!("part {part}: {e}"))?;
                            return Ok(None);
                        }
                    };
                    let dest = part_cache(&row.job_id, &p, row.attempt);
                    let how = Fetch::Window(p.images.0, p.images.1);
                    let Fetched::Ok(bag, n) = self.fetch_bag(&row, worker, Some(&dest), how)?
                    else {
                        return Ok(None);
                    };
                    let out = part_dir(&row.job_id, &p, row.attempt);
                    return Ok(Some(claim(bag, out, Work::Part(p), remote.then_some(n))));
                }
                ClaimKind::Assemble { dirs, started_at } => {
                    let mut parts = Vec::with_capacity(dirs.len());
                    for d in dirs {
                        let local = self.with_lease(
                            &row.job_id,
                            worker,
                            row.attempt,
                            self.layout.local_dataset(d),
                        );
                        match local {
                            Ok(p) => parts.push(p),
                            Err(e) if e.is_permanent() => {
                                // A part's dataset is gone: label the bag whole instead.
                                tracing::warn!(job = %row.job_id, "a part's dataset cannot be read ({e}); labelled whole");
                                self.rt
                                    .block_on(self.store.unsplit(&row.job_id, worker, row.attempt))
                                    .map_err(q)?;
                                return Ok(None);
                            }
                            Err(e) => {
                                let _ = self.rt.block_on(self.store.release(
                                    &row.job_id,
                                    worker,
                                    row.attempt,
                                ));
                                return Err(QueueError(format!(
                                    "parts of job {}: {e}",
                                    row.job_id
                                )));
                            }
                        }
                    }
                    let wall =
                        Duration::from_millis((crate::job_db::now_ms() - started_at).max(0) as u64);
                    let out = self.layout.attempt_dir(&row.job_id, row.attempt);
                    // The bag's path as a whole run on this node would record it.
                    let bag = self.layout.abs(&row.bag_path);
                    return Ok(Some(claim(bag, out, Work::Assemble { parts, wall }, None)));
                }
            }
            // From the object store when there is one: ranged reads of what the pipeline
            // reads, under a renewed lease (a big bag takes longer than one).
            let Fetched::Ok(bag, n) = self.fetch_bag(&row, worker, None, Fetch::Bag)? else {
                return Ok(None);
            };
            let out = self.layout.attempt_dir(&row.job_id, row.attempt);
            return Ok(Some(claim(bag, out, Work::Run, remote.then_some(n))));
        }
        Ok(None)
    }

    fn heartbeat(&self, c: &Claim, worker: &str) -> Result<Control, QueueError> {
        self.rt
            .block_on(async {
                match &c.work {
                    Work::Part(p) => {
                        self.store
                            .part_control(
                                &c.job_id,
                                p.index,
                                worker,
                                c.attempt,
                                None,
                                self.lease_ms,
                            )
                            .await
                    }
                    _ => {
                        self.store
                            .heartbeat(&c.job_id, worker, c.attempt, self.lease_ms)
                            .await
                    }
                }
            })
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
        let p = FrameProgress {
            done: done as i64,
            total: total as i64,
            fps,
        };
        self.rt
            .block_on(async {
                match &c.work {
                    Work::Part(part) => {
                        self.store
                            .part_control(
                                &c.job_id,
                                part.index,
                                worker,
                                c.attempt,
                                Some(p),
                                self.lease_ms,
                            )
                            .await
                    }
                    _ => {
                        self.store
                            .progress(&c.job_id, worker, c.attempt, p, self.lease_ms)
                            .await
                    }
                }
            })
            .map_err(q)
    }

    fn complete(&self, c: &Claim, worker: &str, result: &JobResult) -> Result<(), QueueError> {
        if let Work::Part(p) = &c.work {
            return self.complete_part(c, p, worker);
        }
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
        // Earlier attempts' leftovers (a killed worker's) and the parts of a split job are
        // not needed any more.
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
        self.end(c, worker, JobState::Failed, Some(reason))
    }

    fn canceled(&self, c: &Claim, worker: &str) -> Result<(), QueueError> {
        self.end(c, worker, JobState::Canceled, None)
    }

    fn wait_for_work(&self, _idle: Duration) {
        self.rt.block_on(self.store.wait_for_work(self.poll));
    }

    fn release(&self, c: &Claim, worker: &str) -> Result<(), QueueError> {
        self.rt
            .block_on(async {
                match &c.work {
                    Work::Part(p) => {
                        self.store
                            .part_release(&c.job_id, p.index, worker, c.attempt)
                            .await
                    }
                    _ => self.store.release(&c.job_id, worker, c.attempt).await,
                }
            })
            .map_err(q)?;
        self.drop_part_cache(c);
        Ok(())
    }

    fn unsplit(&self, c: &Claim, worker: &str, reason: &str) -> Result<(), QueueError> {
        tracing::warn!(job = %c.job_id, "labelled again, whole: {reason}");
        let _ = std::fs::remove_dir_all(&c.out_dir);
        self.rt
            .block_on(self.store.unsplit(&c.job_id, worker, c.attempt))
            .map_err(q)?;
        Ok(())
    }
}

impl SqlQueue {
    fn end(
        &self,
        c: &Claim,
        worker: &str,
        state: JobState,
        reason: Option<&str>,
    ) -> Result<(), QueueError> {
        self.rt
            .block_on(async {
                match &c.work {
                    Work::Part(p) => {
                        let reason =
                            reason.map(|r| format!("part {} of {}: {r}", p.index + 1, p.count));
                        self.store
                            .part_finish(
                                &c.job_id,
                                p.index,
                                worker,
                                c.attempt,
                                state,
                                reason.as_deref(),
                            )
                            .await
                    }
                    _ => {
                        self.store
                            .finish(&c.job_id, worker, c.attempt, state, reason)
                            .await
                    }
                }
            })
            .map_err(q)?;
        self.drop_part_cache(c);
        Ok(())
    }

    /// A part's window of the bag is fetched for that part only.
    fn drop_part_cache(&self, c: &Claim) {
        if let Work::Part(p) = &c.work {
            let _ = std::fs::remove_dir_all(self.layout.abs(&part_cache(&c.job_id, p, c.attempt)));
        }
    }

    fn complete_part(&self, c: &Claim, p: &Part, worker: &str) -> Result<(), QueueError> {
        self.drop_part_cache(c);
        let part = p.index;
        let rel = part_dir(&c.job_id, p, c.attempt);
        self.with_lease_of(
            &c.job_id,
            Some(part),
            worker,
            c.attempt,
            self.layout.blobs.put_dir(&self.layout.abs(&rel), &rel),
        )
        .map_err(q)?;
        let ok = self
            .rt
            .block_on(self.store.part_complete(
                &c.job_id,
                part,
                worker,
                c.attempt,
                &rel,
                c.fetched_bytes,
            ))
            .map_err(q)?;
        if !ok {
            let _ = std::fs::remove_dir_all(self.layout.abs(&rel));
            let _ = self.rt.block_on(self.layout.blobs.delete_dir(&rel));
            return Err(QueueError(format!(
                "part {part} of job {} attempt {} was taken over; results dropped",
                c.job_id, c.attempt
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(v: serde_json::Value) -> JobConfig {
        serde_json::from_value(v).unwrap()
    }

    #[test]
    fn only_a_job_that_detects_needs_this_worker_s_model() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("nano.onnx"), b"weights").unwrap();
        let models: Result<Arc<Models>, String> = Ok(Arc::new(
            Models::new(Some(&dir.path().join("nano.onnx")), None).unwrap(),
        ));
        let missing: Result<Arc<Models>, String> = Err("cannot read model x.onnx".into());
        let topics = serde_json::json!({"detections": {"topics": {}}});

        // By name, or the default: the worker's file, recorded by name.
        let (c, r) = run_config(&models, job(serde_json::json!({})), true).unwrap();
        assert_eq!(c.detector.model, Some(dir.path().join("nano.onnx")));
        assert_eq!(r.unwrap().name, "nano");
        let e = run_config(
            &models,
            job(serde_json::json!({"detector": {"model": "yolov3"}})),
            true,
        )
        .unwrap_err();
        assert!(
            e.contains("no detector named 'yolov3'") && e.contains("nano"),
            "{e}"
        );
        let e = run_config(&missing, job(serde_json::json!({})), true).unwrap_err();
        assert!(e.contains("cannot read model x.onnx"), "{e}");

        // Boxes from topics (or an assembly) run no detector: no model needed, none recorded.
        let (c, r) = run_config(&missing, job(topics.clone()), false).unwrap();
        assert!(r.is_none());
        assert_eq!(c.detections.unwrap().topics, Some(Default::default()));
        let (_, r) = run_config(&models, job(topics), false).unwrap();
        assert!(r.is_none());
    }
}
