//! Crash consistency, black box: `kill -9` the server or a worker process at random moments
//! (an upload half sent or being stored, jobs being claimed, labelled, written and committed,
//! job requests in flight), restart it, and check the data directory through the API and on
//! disk: no half-stored bag is listed, no job is lost, every job reaches a final state, and
//! every succeeded job's dataset is whole and equals an uninterrupted run's.
//!
//! Seeded: the seed is printed; `LIDARLABEL_CRASH_SEED=N` replays a run and
//! `LIDARLABEL_CRASH_ITERATIONS=N` sets its length (default 8; `scripts/kill-loop.sh N`).

use crate::common;

use std::collections::BTreeSet;
use std::io::Write;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::service::{serve, worker, Proc, Server};
use common::{bag, read_boxes, read_frames, read_points, scratch};
use serde_json::{json, Value};

/// splitmix64: small, seedable, good enough to pick kill moments.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn millis(&mut self, max: Duration) -> Duration {
        Duration::from_millis(self.below(max.as_millis() as u64 + 1))
    }
}

const LEASE: &[&str] = &[
    "--lease-secs",
    "1.5",
    "--heartbeat-secs",
    "0.3",
    // Killed attempts count; a job killed often must still be finished, not failed.
    "--max-attempts",
    "1000",
];

struct Cluster {
    data: PathBuf,
    server: Server,
    worker: Proc,
    /// Every job the API answered 201 for.
    jobs: BTreeSet<String>,
    job_bag: String,
}

impl Cluster {
    fn start_server(data: &Path) -> Server {
        let mut args = vec!["--workers", "1"];
        args.extend_from_slice(LEASE);
        serve(data, &args)
    }
    fn start_worker(data: &Path) -> Proc {
        let mut args = vec!["--workers", "1"];
        args.extend_from_slice(LEASE);
        worker(data, &args)
    }
    fn restart_server(&mut self) {
        self.server.proc.kill9();
        self.server = Self::start_server(&self.data);
    }
    fn restart_worker(&mut self) {
        self.worker.kill9();
        self.worker = Self::start_worker(&self.data);
    }
    fn create_jobs(&mut self, n: usize) {
        for _ in 0..n {
            let id = self.server.create_job(&self.job_bag, json!({"threads": 1}));
            self.jobs.insert(id);
        }
    }
    fn listed_jobs(&self) -> Vec<Value> {
        let r = self.server.get("/api/v1/jobs?limit=500").json();
        r["jobs"].as_array().unwrap().clone()
    }
    fn wait_all_final(&self, timeout: Duration) -> Vec<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let jobs = self.listed_jobs();
            let open: Vec<&Value> = jobs
                .iter()
                .filter(|j| {
                    !matches!(
                        j["state"].as_str(),
                        Some("succeeded" | "failed" | "canceled")
                    )
                })
                .collect();
            if open.is_empty() {
                return jobs;
            }
            assert!(
                Instant::now() < deadline,
                "jobs not final after {timeout:?}: {open:?}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

fn sha256_of(path: &Path) -> String {
    let o = std::process::Command::new("sha256sum")
        .arg(path)
        .output()
        .unwrap();
    assert!(o.status.success());
    String::from_utf8_lossy(&o.stdout)
        .split_whitespace()
        .next()
        .unwrap()
        .to_string()
}

fn entries(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// What a freshly started server must show: only whole bags listed, each matching its bytes;
/// no bag directory without its row; nothing left in tmp/; every created job listed.
fn check_after_restart(c: &Cluster, seed: u64, it: usize) {
    let ctx = format!("seed {seed}, iteration {it}");
    let bags = c.server.get("/api/v1/bags").json()["bags"]
        .as_array()
        .unwrap()
        .clone();
    let mut ids = BTreeSet::new();
    for b in &bags {
        let id = b["id"].as_str().unwrap();
        ids.insert(id.to_string());
        // Every upload of this test is a bare .mcap, stored as bags/<id>/bag.mcap.
        let file = c.data.join("bags").join(id).join("bag.mcap");
        let meta = std::fs::metadata(&file)
            .unwrap_or_else(|e| panic!("{ctx}: listed bag {id} has no file: {e}"));
        assert_eq!(meta.len(), b["size_bytes"].as_u64().unwrap(), "{ctx}: {b}");
        assert_eq!(
            sha256_of(&file),
            b["sha256"].as_str().unwrap(),
            "{ctx}: {b}"
        );
    }
    assert_eq!(
        entries(&c.data.join("bags")),
        ids,
        "{ctx}: bag directories without a row (or rows without a directory)"
    );
    let tmp = entries(&c.data.join("tmp"));
    assert!(tmp.is_empty(), "{ctx}: tmp/ not cleared: {tmp:?}");
    let listed: BTreeSet<String> = c
        .listed_jobs()
        .iter()
        .map(|j| j["id"].as_str().unwrap().to_string())
        .collect();
    let lost: Vec<&String> = c.jobs.difference(&listed).collect();
    assert!(lost.is_empty(), "{ctx}: jobs lost: {lost:?}");
}

/// Every job final and succeeded, its files the reference's, nothing else in its directory.
fn check_datasets(c: &Cluster, reference: &Path, scratch_dir: &Path, seed: u64, it: usize) {
    let ctx = format!("seed {seed}, iteration {it}");
    let jobs = c.wait_all_final(Duration::from_secs(300));
    let want = (
        read_points(reference),
        read_boxes(reference),
        read_frames(reference),
    );
    for j in &jobs {
        let id = j["id"].as_str().unwrap();
        assert_eq!(j["state"], "succeeded", "{ctx}: {j}");
        let got = scratch_dir.join(format!("got-{id}"));
        if got.exists() {
            continue; // checked in an earlier iteration
        }
        c.server.download_dataset(id, &got);
        c.server.download(id, "summary.json", &got);
        let summary: Value =
            serde_json::from_slice(&std::fs::read(got.join("summary.json")).unwrap()).unwrap();
        assert_eq!(
            summary["frames"], j["progress"]["frames_total"],
            "{ctx}: {id}"
        );
        assert!(
            read_points(&got) == want.0,
            "{ctx}: job {id}: points differ"
        );
        assert!(read_boxes(&got) == want.1, "{ctx}: job {id}: boxes differ");
        assert!(
            read_frames(&got) == want.2,
            "{ctx}: job {id}: frames differ"
        );
        // Only the committed attempt is kept: no partial or superseded attempts.
        let attempt = format!("attempt-{}", j["attempts"]);
        assert_eq!(
            entries(&c.data.join("jobs").join(id)),
            BTreeSet::from([attempt.clone()]),
            "{ctx}: job {id}"
        );
        let files = entries(&c.data.join("jobs").join(id).join(&attempt));
        assert_eq!(
            files,
            BTreeSet::from(
                [
                    "boxes.parquet",
                    "candidates.parquet",
                    "frames.parquet",
                    "points.parquet",
                    "summary.json"
                ]
                .map(String::from)
            ),
            "{ctx}: job {id}"
        );
    }
}

/// Sends the head and `sent` bytes of `data` as an upload declaring all of it.
fn partial_upload(s: &Server, data: &[u8], sent: usize) -> Option<TcpStream> {
    let addr = s.base.trim_start_matches("http://");
    let mut t = TcpStream::connect(addr).ok()?;
    let head = format!(
        "PUT /api/v1/bags?name=crash HTTP/1.1\r\nHost: test\r\nContent-Type: application/octet-stream\r\nContent-Length: {}\r\n\r\n",
        data.len()
    );
    t.write_all(head.as_bytes()).ok()?;
    for piece in data[..sent].chunks(256 << 10) {
        t.write_all(piece).ok()?;
    }
    t.flush().ok()?;
    Some(t)
}

#[test]
fn kill_9_at_random_moments_loses_nothing_and_half_stores_nothing() {
    let seed = std::env::var("LIDARLABEL_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    let iterations: usize = std::env::var("LIDARLABEL_CRASH_ITERATIONS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    eprintln!("crash seed {seed} (replay: LIDARLABEL_CRASH_SEED={seed}), {iterations} iterations");
    let mut rng = Rng(seed);
    let dir = scratch("crash");
    let data = dir.path().join("data");
    let server = Cluster::start_server(&data);
    let worker = Cluster::start_worker(&data);
    let dev = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let r = server.put_bytes("/api/v1/bags?name=dev", &dev);
    assert_eq!(r.status, 201);
    let job_bag = r.json()["id"].as_str().unwrap().to_string();
    let mut c = Cluster {
        data: data.clone(),
        server,
        worker,
        jobs: BTreeSet::new(),
        job_bag,
    };
    // The uninterrupted run every job must equal, and how long a job takes here.
    let t0 = Instant::now();
    c.create_jobs(1);
    let first = c.jobs.iter().next().unwrap().clone();
    let j = c.server.wait_final(&first, Duration::from_secs(300));
    assert_eq!(j["state"], "succeeded", "{j}");
    let job_time = t0.elapsed();
    let reference = dir.path().join("reference");
    c.server.download_dataset(&first, &reference);
    eprintln!("one job takes {job_time:?}");

    let upload =
        std::fs::read(bag("kitti_dev_jpeg_zstd").join("kitti_dev_jpeg_zstd.mcap")).unwrap();
    for it in 0..iterations {
        let scenario = rng.below(4);
        match scenario {
            // The server dies during an upload: part of the body sent, or all of it and the
            // server storing it (hash, rename, row).
            0 => {
                let listed = c.server.get("/api/v1/bags").json()["bags"].clone();
                for b in listed.as_array().unwrap() {
                    if b["id"] != c.job_bag.as_str() {
                        c.server
                            .delete(&format!("/api/v1/bags/{}", b["id"].as_str().unwrap()));
                    }
                }
                let sent = if rng.below(2) == 0 {
                    rng.below(upload.len() as u64) as usize
                } else {
                    upload.len()
                };
                let wait = rng.millis(Duration::from_millis(400));
                eprintln!(
                    "[{it}] kill the server {wait:?} after sending {sent} of {} upload bytes",
                    upload.len()
                );
                let t = partial_upload(&c.server, &upload, sent);
                std::thread::sleep(wait);
                c.restart_server();
                drop(t);
            }
            // A worker process dies while labelling, writing or committing.
            1 | 2 => {
                c.create_jobs(2);
                let wait = if scenario == 1 {
                    rng.millis(job_time.mul_f64(1.3))
                } else {
                    // Near the end: the dataset being written and the commit.
                    job_time.mul_f64(0.6) + rng.millis(job_time.mul_f64(0.6))
                };
                eprintln!("[{it}] kill the worker process {wait:?} into two jobs");
                std::thread::sleep(wait);
                c.restart_worker();
            }
            // The server dies with its in-process worker busy and job requests in flight.
            _ => {
                let wait = rng.millis(job_time);
                eprintln!(
                    "[{it}] kill the server {wait:?} into a job, with job requests in flight"
                );
                c.create_jobs(1);
                let base = c.server.base.clone();
                let bag_id = c.job_bag.clone();
                let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
                let stop2 = stop.clone();
                let requests = std::thread::spawn(move || {
                    let agent = ureq::AgentBuilder::new()
                        .timeout(Duration::from_secs(10))
                        .build();
                    let (mut created, mut cut) = (Vec::new(), false);
                    while !stop2.load(std::sync::atomic::Ordering::SeqCst) && created.len() < 3 {
                        let r = agent
                            .post(&format!("{base}/api/v1/jobs"))
                            .send_json(json!({"bag": bag_id, "config": {"threads": 1}}));
                        match r {
                            Ok(r) if r.status() == 201 => {
                                let v: Value = r.into_json().unwrap();
                                created.push(v["id"].as_str().unwrap().to_string());
                            }
                            _ => {
                                cut = true;
                                break;
                            }
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                    (created, cut)
                });
                std::thread::sleep(wait);
                c.server.proc.kill9();
                stop.store(true, std::sync::atomic::Ordering::SeqCst);
                let (created, cut) = requests.join().unwrap();
                c.jobs.extend(created);
                c.server = Cluster::start_server(&c.data);
                // The request the kill cut off may have been committed before its reply was
                // sent: that job exists though its client never heard of it. At most that
                // one, and it must then run like the others.
                let unknown: Vec<String> = c
                    .listed_jobs()
                    .iter()
                    .map(|j| j["id"].as_str().unwrap().to_string())
                    .filter(|id| !c.jobs.contains(id))
                    .collect();
                assert!(
                    unknown.len() <= usize::from(cut),
                    "seed {seed}, iteration {it}: jobs no request created: {unknown:?}"
                );
                c.jobs.extend(unknown);
            }
        }
        check_after_restart(&c, seed, it);
        check_datasets(&c, &reference, dir.path(), seed, it);
    }
    // A last restart with everything final: the store and the disk agree.
    c.restart_server();
    check_after_restart(&c, seed, iterations);
    check_datasets(&c, &reference, dir.path(), seed, iterations);
    let jobs = c.listed_jobs();
    assert_eq!(jobs.len(), c.jobs.len(), "seed {seed}: {jobs:?}");
    let attempts: i64 = jobs.iter().map(|j| j["attempts"].as_i64().unwrap()).sum();
    eprintln!(
        "seed {seed}: {} jobs, all succeeded, {attempts} attempts in all",
        jobs.len()
    );
}
