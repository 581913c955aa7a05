//! Beyond one machine: API nodes and worker processes that share nothing but one PostgreSQL
//! database and one S3 bucket (moto's server on loopback); each process has a data directory
//! of its own, its cache. Needs a PostgreSQL server: `LIDARLABEL_TEST_POSTGRES` (default
//! `postgres://postgres@127.0.0.1:5432`, the one `.ci/run` uses) and moto (`pip install
//! 'moto[server]'`); each test makes a database and a bucket of its own.

use crate::common;

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::service::{
    cli_dataset, create_bucket, s3_env, s3_keys, s3_server, same_dataset, serve, serve_with_env,
    worker, worker_with_env, Proc, S3Server, Server,
};
use common::{bag, scratch};
use serde_json::{json, Value};

const MIN: Duration = Duration::from_secs(60);

fn pg_base() -> String {
    std::env::var("LIDARLABEL_TEST_POSTGRES")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432".into())
        .trim_end_matches('/')
        .to_string()
}

/// A new, empty database on the test server; its URL.
fn fresh_database(name: &str) -> String {
    let name = format!("lltest_{name}_{}", common::unique());
    for sql in [
        format!("DROP DATABASE IF EXISTS {name}"),
        format!("CREATE DATABASE {name}"),
    ] {
        let o = Command::new("psql")
            .arg(format!("{}/postgres", pg_base()))
            .args(["-v", "ON_ERROR_STOP=1", "-qc", &sql])
            .output()
            .expect("run psql");
        assert!(
            o.status.success(),
            "{sql}: {} (is PostgreSQL running at {}?)",
            String::from_utf8_lossy(&o.stderr),
            pg_base()
        );
    }
    format!("{}/{name}", pg_base())
}

fn upload(s: &Server, file: &Path, name: &str) -> String {
    let r = s.upload_file(file, name);
    assert!(
        r.status == 201 || r.status == 200,
        "{}: {}",
        r.status,
        String::from_utf8_lossy(&r.body)
    );
    r.json()["id"].as_str().unwrap().to_string()
}

/// Reads `node`'s event stream in the background: every (job, state, frames_done) it sends.
fn record_events(node: &Server) -> Arc<Mutex<Vec<(String, String, i64)>>> {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let resp = ureq::get(&node.url("/api/v1/events")).call().unwrap();
    assert_eq!(resp.header("content-type"), Some("text/event-stream"));
    let reader = std::io::BufReader::new(resp.into_reader());
    let out = seen.clone();
    std::thread::spawn(move || {
        for line in reader.lines() {
            let Ok(line) = line else { return };
            let Some(data) = line.strip_prefix("data:") else {
                continue;
            };
            let Ok(j) = serde_json::from_str::<Value>(data.trim()) else {
                continue;
            };
            out.lock().unwrap().push((
                j["id"].as_str().unwrap_or_default().to_string(),
                j["state"].as_str().unwrap_or_default().to_string(),
                j["progress"]["frames_done"].as_i64().unwrap_or(-1),
            ));
        }
    });
    seen
}

/// A machine of the fleet: `serve` or `worker` with its own data directory, the shared
/// database and the bucket.
struct Fleet {
    dir: PathBuf,
    db: String,
    s3: String,
    storage: String,
    /// moto's server, stopped when the fleet is dropped (a static would never be).
    _s3: S3Server,
}

impl Fleet {
    fn new(dir: &Path, name: &str) -> Fleet {
        let s3 = s3_server(&dir.join("moto.log"));
        create_bucket(&s3.endpoint, "fleet");
        Fleet {
            dir: dir.to_path_buf(),
            db: fresh_database(name),
            s3: s3.endpoint.clone(),
            storage: "s3://fleet/lidarlabel".into(),
            _s3: s3,
        }
    }
    fn args<'a>(&'a self, extra: &[&'a str]) -> Vec<&'a str> {
        let mut v = vec!["--database", &self.db, "--storage", &self.storage];
        v.extend_from_slice(extra);
        v
    }
    fn node(&self, name: &str, extra: &[&str]) -> Server {
        serve_with_env(
            &self.dir.join(name),
            &self.args(&[&["--no-workers"], extra].concat()),
            &s3_env(&self.s3),
        )
    }
    fn worker(&self, name: &str, extra: &[&str]) -> Proc {
        worker_with_env(
            &self.dir.join(name),
            &self.args(&[&["--workers", "1"], extra].concat()),
            &s3_env(&self.s3),
        )
    }
    /// The attempt directories of a job in the bucket.
    fn attempts_in_store(&self, job: &str) -> Vec<String> {
        let mut v: Vec<String> = s3_keys(&self.s3, "fleet", &format!("lidarlabel/jobs/{job}/"))
            .iter()
            .filter_map(|k| k.split('/').nth(3).map(String::from))
            .collect();
        v.dedup();
        v
    }
}

#[test]
fn two_api_nodes_and_three_workers_share_only_postgres_and_s3() {
    let dir = scratch("scale-nodes");
    let fleet = Fleet::new(dir.path(), "nodes");
    let lease = ["--lease-secs", "2", "--heartbeat-secs", "0.3"];
    let a = fleet.node("node-a", &lease);
    let b = fleet.node("node-b", &lease);
    assert_ne!(a.base, b.base);

    // What one node stored the other lists.
    let seq20 = upload(
        &a,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let dev = upload(&b, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    for node in [&a, &b] {
        let bags = node.get("/api/v1/bags").json();
        let ids: Vec<&str> = bags["bags"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b["id"].as_str().unwrap())
            .collect();
        assert_eq!(ids.len(), 2, "{bags}");
        assert!(ids.contains(&seq20.as_str()) && ids.contains(&dev.as_str()));
    }

    // Node b's event stream, opened before any job exists.
    let events = record_events(&b);
    let config = json!({"threads": 1});
    // The long job first, through node a; nine short ones alternately through both nodes.
    let first = a.create_job(&seq20, config.clone());
    let rest: Vec<String> = (0..9)
        .map(|i| {
            let node = if i % 2 == 0 { &b } else { &a };
            node.create_job(&dev, config.clone())
        })
        .collect();

    // One worker process takes the long job and dies in the middle of it.
    let mut doomed = fleet.worker("worker-doomed", &lease);
    let mid = a.wait_for(&first, MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 3
    });
    assert_eq!(mid["state"], "running", "{mid}");
    doomed.kill9();
    let killed_at = a.job(&first);
    assert_eq!(killed_at["state"], "running", "killed mid-job: {killed_at}");
    assert!(killed_at["progress"]["frames_done"].as_i64().unwrap() < 20);

    // Three worker processes finish everything, the lapsed job included.
    let workers: Vec<_> = (0..3)
        .map(|i| fleet.worker(&format!("worker-{i}"), &lease))
        .collect();
    let j = b.wait_final(&first, 3 * MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "requeued once after the kill: {j}");
    assert_eq!(fleet.attempts_in_store(&first), vec!["attempt-2"]);
    for id in &rest {
        let j = a.wait_final(id, 3 * MIN);
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 1, "run once: {j}");
        assert_eq!(j["results"]["points"], 360269);
        // One attempt in the store: no other worker ever finished it.
        assert_eq!(fleet.attempts_in_store(id), vec!["attempt-1"], "job {id}");
    }
    for node in [&a, &b] {
        assert_eq!(node.get("/api/v1/jobs?state=succeeded").json()["total"], 10);
    }

    // The API nodes had no job output on disk until asked: what they serve below comes from
    // the bucket.
    for node in ["node-a", "node-b"] {
        let jobs = dir.path().join(node).join("jobs");
        let n = std::fs::read_dir(&jobs).map(|d| d.count()).unwrap_or(0);
        assert_eq!(n, 0, "{node} holds job outputs before any download");
    }
    // Each of the three took part, and none died.
    let mut took_part = 0;
    for mut w in workers {
        assert!(
            w.child.try_wait().unwrap().is_none(),
            "a worker exited: {}",
            std::fs::read_to_string(&w.log).unwrap_or_default()
        );
        assert!(w.term().success());
        let log = std::fs::read_to_string(&w.log).unwrap();
        if log.contains("succeeded") {
            took_part += 1;
        }
    }
    // Which worker gets which job is a race; with ten jobs at least two of the three share them.
    assert!(
        took_part >= 2,
        "{took_part} worker process(es) labelled the jobs"
    );

    // Node b streamed the progress of a job created through node a and run by workers that
    // neither node started.
    let deadline = Instant::now() + MIN;
    loop {
        let ev = events.lock().unwrap().clone();
        let of_first: Vec<_> = ev.iter().filter(|(id, _, _)| *id == first).collect();
        let progressed = of_first
            .iter()
            .any(|(_, st, done)| st == "running" && *done >= 1);
        let finished = of_first.iter().any(|(_, st, _)| st == "succeeded");
        if progressed && finished {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "node b's stream did not follow job {first}: {of_first:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // The datasets equal a single-machine run's.
    let want_seq20 = dir.path().join("want-seq20");
    cli_dataset(&bag("kitti_raw_seq20"), &config, &want_seq20);
    let got = dir.path().join("got-first");
    b.download_dataset(&first, &got);
    same_dataset(&got, &want_seq20);
    let want_dev = dir.path().join("want-dev");
    cli_dataset(&bag("kitti_dev"), &config, &want_dev);
    for (i, id) in rest.iter().enumerate() {
        let got = dir.path().join(format!("got-{i}"));
        let node = if i % 2 == 0 { &a } else { &b };
        node.download_dataset(id, &got);
        same_dataset(&got, &want_dev);
    }
}

#[test]
fn a_bag_split_across_three_workers_equals_one_worker_and_each_fetches_a_fraction() {
    let dir = scratch("scale-split");
    let fleet = Fleet::new(dir.path(), "split");
    let a = fleet.node("node-a", &[]);
    let b = fleet.node("node-b", &[]);
    let file = bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap");
    let size = std::fs::metadata(&file).unwrap().len();
    let seq20 = upload(&a, &file, "seq20");
    let workers: Vec<_> = (0..3)
        .map(|i| fleet.worker(&format!("worker-{i}"), &[]))
        .collect();
    let events = record_events(&b);
    let config = json!({"threads": 1});
    let r = a.post_json(
        "/api/v1/jobs",
        &json!({"bag": seq20, "config": config, "parts": 3}),
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let j = b.wait_final(&id, 3 * MIN);
    assert_eq!(j["state"], "succeeded", "{j}");

    // Bytes each worker process read from the bucket: its parts' windows, and for the one
    // that cut the bag, the indexes and calibration chunks the cut read.
    let p = b.get(&format!("/api/v1/jobs/{id}/parts")).json();
    eprintln!("parts of {id}: {p}");
    let items = p["items"].as_array().unwrap();
    assert_eq!(items.len(), 3, "{p}");
    let mut per_worker: std::collections::BTreeMap<String, u64> = Default::default();
    for i in items {
        assert_eq!(i["state"], "succeeded", "{p}");
        let n = i["fetched_bytes"].as_u64().unwrap();
        assert!(
            n * 100 < size * 45,
            "a part fetched {n} of {size} bytes: {p}"
        );
        *per_worker
            .entry(i["worker"].as_str().unwrap().to_string())
            .or_default() += n;
    }
    *per_worker
        .entry(p["split_by"].as_str().unwrap().to_string())
        .or_default() += p["split_fetched_bytes"].as_u64().unwrap();
    assert!(per_worker.len() >= 2, "one worker did it all: {p}");
    for (w, n) in &per_worker {
        assert!(
            n * 100 < size * 55,
            "{w} fetched {n} of {size} bytes of the bag"
        );
    }
    // Of the job, only the assembled dataset stays in the bucket (the parts' keys are deleted
    // right after the commit).
    let deadline = Instant::now() + MIN;
    while fleet.attempts_in_store(&id) != ["attempt-2"] && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    assert_eq!(fleet.attempts_in_store(&id), vec!["attempt-2"]);

    // Node b streamed the parts' progress as the job's, summed.
    let ev = events.lock().unwrap().clone();
    let done: Vec<i64> = ev
        .iter()
        .filter(|(j, st, _)| *j == id && st == "running")
        .map(|(_, _, d)| *d)
        .collect();
    assert!(
        done.iter().any(|&d| d > 0 && d < 20),
        "no progress of the parts streamed: {done:?}"
    );

    let want = dir.path().join("want");
    cli_dataset(&bag("kitti_raw_seq20"), &config, &want);
    let got = dir.path().join("got");
    b.download_dataset(&id, &got);
    same_dataset(&got, &want);
    for mut w in workers {
        assert!(w.term().success());
    }
}

#[test]
fn a_part_whose_worker_is_killed_is_done_again_by_another() {
    let dir = scratch("scale-split-kill");
    let fleet = Fleet::new(dir.path(), "splitkill");
    let lease = ["--lease-secs", "2", "--heartbeat-secs", "0.3"];
    let a = fleet.node("node-a", &lease);
    let seq20 = upload(
        &a,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    // One worker alone cuts the job and takes its first part; it dies two frames into it.
    let mut doomed = fleet.worker("worker-doomed", &lease);
    let config = json!({"threads": 1});
    let r = a.post_json(
        "/api/v1/jobs",
        &json!({"bag": seq20, "config": config, "parts": 3}),
    );
    let id = r.json()["id"].as_str().unwrap().to_string();
    a.wait_for(&id, MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 2
    });
    doomed.kill9();
    let p = a.get(&format!("/api/v1/jobs/{id}/parts")).json();
    let held: Vec<i64> = p["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|i| i["state"] == "running")
        .map(|i| i["part"].as_i64().unwrap())
        .collect();
    assert_eq!(held.len(), 1, "the killed worker held one part: {p}");

    let workers: Vec<_> = (0..2)
        .map(|i| fleet.worker(&format!("worker-{i}"), &lease))
        .collect();
    let j = a.wait_final(&id, 3 * MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    let p = a.get(&format!("/api/v1/jobs/{id}/parts")).json();
    for i in p["items"].as_array().unwrap() {
        let again = i["part"].as_i64() == Some(held[0]);
        assert_eq!(i["attempts"], if again { 2 } else { 1 }, "{p}");
        assert_eq!(i["state"], "succeeded", "{p}");
        if again {
            assert_ne!(i["worker"], p["split_by"], "done again by another: {p}");
        }
    }
    let want = dir.path().join("want");
    cli_dataset(&bag("kitti_raw_seq20"), &config, &want);
    let got = dir.path().join("got");
    a.download_dataset(&id, &got);
    same_dataset(&got, &want);
    for mut w in workers {
        assert!(w.term().success());
    }
}

#[test]
fn an_idle_worker_on_postgres_is_woken_by_a_new_job_not_by_polling() {
    let dir = scratch("scale-notify");
    let data = dir.path().join("data");
    let db = fresh_database("notify");
    let s = serve(&data, &["--no-workers", "--database", &db]);
    let dev = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    // Between notifications the worker looks at the queue once a minute: a job claimed well
    // within that was announced to it.
    let _w = worker(
        &data,
        &[
            "--workers",
            "1",
            "--database",
            &db,
            "--claim-poll-secs",
            "60",
        ],
    );
    std::thread::sleep(Duration::from_secs(3));
    for _ in 0..2 {
        let t0 = Instant::now();
        let id = s.create_job(&dev, json!({"threads": 1}));
        let j = s.wait_for(&id, MIN, |j| j["state"] != "queued");
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "claimed after {:?}, as by polling: {j}",
            t0.elapsed()
        );
        assert_eq!(s.wait_final(&id, MIN)["state"], "succeeded");
        // Back to waiting before the next job.
        std::thread::sleep(Duration::from_secs(1));
    }
}
