//! Scale-out benchmark on PostgreSQL: jobs per minute and frames per second with 1, 2 and 4
//! worker processes (one labelling thread each) behind one API node, and the latency of a
//! claim while 1,000 jobs are queued (one claimer, then four at once).
//!
//! `cargo bench --bench scaleout` (release build); needs PostgreSQL at
//! `LIDARLABEL_BENCH_POSTGRES` (default postgres://postgres@127.0.0.1:5432) and makes its own
//! databases there. `JOBS` sets the jobs per run (default 12).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use lidarlabel_server::job_db::{Database, NewJobRow, Store};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn pg_base() -> String {
    std::env::var("LIDARLABEL_BENCH_POSTGRES")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432".into())
        .trim_end_matches('/')
        .to_string()
}

fn fresh_database(name: &str) -> String {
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
            "{sql}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    format!("{}/{name}", pg_base())
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn lidarlabel(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lidarlabel"));
    c.current_dir(root()).args(args);
    c
}

fn get(url: &str) -> serde_json::Value {
    ureq::get(url).call().unwrap().into_json().unwrap()
}

/// Wall seconds for `jobs` kitti_dev jobs with `workers` worker processes.
fn run(workers: usize, jobs: usize) -> f64 {
    run_bag(workers, jobs, "kitti_dev/kitti_dev.mcap", 1)
}

/// Wall seconds for `jobs` jobs of `bag` (under ../shared/bags) in `parts` parts each.
fn run_bag(workers: usize, jobs: usize, bag: &str, parts: usize) -> f64 {
    let scratch = root().join(format!("target/bench-scaleout/w{workers}-p{parts}"));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).unwrap();
    let data = scratch.join("data");
    let db = fresh_database(&format!("llbench_w{workers}_p{parts}"));
    let mut serve = lidarlabel(&["serve", "--listen", "127.0.0.1:0", "--no-workers"])
        .arg("--data")
        .arg(&data)
        .args(["--database", &db])
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(serve.stderr.take().unwrap()).lines();
    let addr = loop {
        let l = lines.next().expect("server output").unwrap();
        if let Some(rest) = l.split("listening on http://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    let _serve = Kill(serve);
    let base = format!("http://{addr}");
    let bag = std::fs::read(root().join("../shared/bags").join(bag)).unwrap();
    let b: serde_json::Value = ureq::put(&format!("{base}/api/v1/bags?name=dev"))
        .send_bytes(&bag)
        .unwrap()
        .into_json()
        .unwrap();
    let bag_id = b["id"].as_str().unwrap().to_string();
    // Workers up and idle first, so that the clock measures labelling, not start-up.
    let procs: Vec<Kill> = (0..workers)
        .map(|i| {
            let log = std::fs::File::create(scratch.join(format!("worker-{i}.log"))).unwrap();
            Kill(
                lidarlabel(&["worker", "--workers", "1", "--database", &db])
                    .arg("--data")
                    .arg(&data)
                    .stderr(log)
                    .stdout(Stdio::null())
                    .spawn()
                    .unwrap(),
            )
        })
        .collect();
    std::thread::sleep(Duration::from_secs(3));
    let t = Instant::now();
    for _ in 0..jobs {
        let r: serde_json::Value = ureq::post(&format!("{base}/api/v1/jobs"))
            .send_json(serde_json::json!({"bag": bag_id, "config": {"threads": 1}, "parts": parts}))
            .unwrap()
            .into_json()
            .unwrap();
        // Often "running" already: an idle worker is woken by the job's NOTIFY at once.
        assert!(r["id"].is_string(), "{r}");
    }
    loop {
        let done = get(&format!("{base}/api/v1/jobs?state=succeeded"))["total"]
            .as_u64()
            .unwrap();
        let failed = get(&format!("{base}/api/v1/jobs?state=failed"))["total"]
            .as_u64()
            .unwrap();
        assert_eq!(failed, 0, "a job failed");
        if done as usize == jobs {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = t.elapsed().as_secs_f64();
    drop(procs);
    s
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Claim latencies (ms) with `claimers` concurrent claimers while `queued` jobs wait.
async fn claims(store: &Store, claimers: usize, per: usize) -> Vec<f64> {
    let mut tasks = Vec::new();
    for c in 0..claimers {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let mut ms = Vec::new();
            // As a worker claims: only jobs of a detector it offers.
            let offered = ["yolox_nano".to_string()];
            for _ in 0..per {
                let t = Instant::now();
                let row = store
                    .claim(&format!("bench-{c}"), 60_000, Some(&offered))
                    .await
                    .unwrap();
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                assert!(row.is_some(), "the queue ran dry");
            }
            ms
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    all
}

fn main() {
    let jobs: usize = std::env::var("JOBS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    println!(
        "machine: {} cores, {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(
                |c| c.lines().find(|l| l.starts_with("model name")).map(|l| l
                    .split(':')
                    .nth(1)
                    .unwrap_or("")
                    .trim()
                    .to_string())
            )
            .unwrap_or_default()
    );
    println!("PostgreSQL job store, kitti_dev (3 frames) per job, {jobs} jobs per run");
    println!("| worker processes | wall s | jobs/min | frames/s |");
    println!("|---|---|---|---|");
    for w in [1, 2, 4] {
        let s = run(w, jobs);
        println!(
            "| {w} | {s:.1} | {:.1} | {:.2} |",
            jobs as f64 / s * 60.0,
            (jobs * 3) as f64 / s
        );
    }

    println!();
    println!(
        "one kitti_raw_seq20 job (20 frames) in 1, 2 or 3 parts, 3 worker processes (median of 3)"
    );
    println!("| parts | wall s | frames/s |");
    println!("|---|---|---|");
    for parts in [1, 2, 3] {
        let mut t: Vec<f64> = (0..3)
            .map(|_| run_bag(3, 1, "kitti_raw_seq20/kitti_raw_seq20.mcap", parts))
            .collect();
        let s = quantile(&mut t, 0.5);
        println!("| {parts} | {s:.2} | {:.1} |", 20.0 / s);
    }

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let url = fresh_database("llbench_claims");
        let store = Store::connect(&Database::Postgres(url)).await.unwrap();
        let bag = lidarlabel_server::job_db::NewBag {
            id: "bag_bench".into(),
            name: "bench".into(),
            sha256: "0".repeat(64),
            size_bytes: 0,
            format: "mcap".into(),
            path: "bags/bag_bench".into(),
            start_ns: None,
            end_ns: None,
            topics: Vec::new(),
        };
        store.insert_bag(&bag).await.unwrap();
        let config = serde_json::json!({});
        // 1,000 queued, plus the ones each round takes, so that 1,000 stay queued.
        for i in 0..1400 {
            store
                .create_job(
                    &NewJobRow {
                        id: &format!("job_{i:05}"),
                        bag: "bag_bench",
                        config: &config,
                        model: None,
                        parts: 1,
                    },
                    3,
                    100_000,
                )
                .await
                .unwrap();
        }
        println!();
        println!("claim latency with 1,000+ jobs queued (PostgreSQL, FOR UPDATE SKIP LOCKED)");
        println!("| concurrent claimers | claims | p50 ms | p99 ms |");
        println!("|---|---|---|---|");
        for (claimers, per) in [(1, 200), (4, 50)] {
            let mut ms = claims(&store, claimers, per).await;
            let n = ms.len();
            println!(
                "| {claimers} | {n} | {:.2} | {:.2} |",
                quantile(&mut ms, 0.5),
                quantile(&mut ms, 0.99)
            );
        }
    });
}
