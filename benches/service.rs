//! Service benchmark: upload throughput on loopback with the server's memory sampled while a
//! 1 GB bag streams in, and status requests per second while a job runs.
//!
//! `cargo bench --bench service` (builds the release binary; writes scratch under target/).

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A ~1 GB MCAP: the 20 sweeps and images of kitti_raw_seq20 repeated with shifted times.
fn big_bag(path: &Path, target_bytes: u64) {
    if path.exists() && std::fs::metadata(path).map(|m| m.len()).unwrap_or(0) >= target_bytes {
        return;
    }
    let src =
        std::fs::read(root().join("../shared/bags/kitti_raw_seq20/kitti_raw_seq20.mcap")).unwrap();
    let msgs: Vec<mcap::Message> = mcap::MessageStream::new(&src)
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    let out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(out)
        .unwrap();
    let (mut written, mut rep) = (0u64, 0u64);
    while written < target_bytes {
        for m in &msgs {
            if m.channel.topic == "/tf_static" && rep > 0 {
                continue;
            }
            let mut m = m.clone();
            m.log_time += rep * 2_000_000_000;
            m.publish_time = m.log_time;
            w.write(&m).unwrap();
            written += m.data.len() as u64;
        }
        rep += 1;
    }
    w.finish().unwrap();
}

fn rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn main() {
    // `cargo bench` passes --bench; nothing else is read.
    let scratch = root().join("target/bench-service");
    let _ = std::fs::remove_dir_all(scratch.join("data"));
    std::fs::create_dir_all(&scratch).unwrap();
    let bag = scratch.join("big.mcap");
    let t = Instant::now();
    big_bag(&bag, 1 << 30);
    let size = std::fs::metadata(&bag).unwrap().len();
    eprintln!(
        "bag: {:.2} GB, made in {:.1} s",
        size as f64 / 1e9,
        t.elapsed().as_secs_f64()
    );

    let mut child = Command::new(env!("CARGO_BIN_EXE_lidarlabel"))
        .current_dir(root())
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--data",
        ])
        .arg(scratch.join("data"))
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr = loop {
        let l = lines.next().expect("server output").unwrap();
        if let Some(rest) = l.split("listening on http://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    let base = format!("http://{addr}");
    let idle_rss = rss_kb(pid).unwrap_or(0);

    // Upload, sampling the server's resident memory.
    let done = Arc::new(AtomicBool::new(false));
    let peak = Arc::new(AtomicU64::new(0));
    let sampler = {
        let (done, peak) = (done.clone(), peak.clone());
        std::thread::spawn(move || {
            let mut samples = Vec::new();
            while !done.load(Ordering::SeqCst) {
                if let Some(r) = rss_kb(pid) {
                    peak.fetch_max(r, Ordering::SeqCst);
                    samples.push(r);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            samples
        })
    };
    let t = Instant::now();
    let file = std::fs::File::open(&bag).unwrap();
    let resp = ureq::put(&format!("{base}/api/v1/bags?name=big"))
        .set("content-length", &size.to_string())
        .send(file)
        .unwrap();
    let upload_s = t.elapsed().as_secs_f64();
    let mut body = String::new();
    resp.into_reader().read_to_string(&mut body).unwrap();
    done.store(true, Ordering::SeqCst);
    let samples = sampler.join().unwrap();
    let b: serde_json::Value = serde_json::from_str(&body).unwrap();
    let q = |p: f64| {
        let mut s = samples.clone();
        s.sort();
        s.get(((s.len() as f64 - 1.0) * p) as usize)
            .copied()
            .unwrap_or(0)
    };

    // Status polling while a job runs.
    let small = root().join("../shared/bags/kitti_raw_seq20/kitti_raw_seq20.mcap");
    let r = ureq::put(&format!("{base}/api/v1/bags?name=seq20"))
        .send_bytes(&std::fs::read(small).unwrap())
        .unwrap();
    let sb: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
    let r = ureq::post(&format!("{base}/api/v1/jobs"))
        .send_json(serde_json::json!({"bag": sb["id"], "config": {"threads": 1}}))
        .unwrap();
    let job: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
    let url = format!("{base}/api/v1/jobs/{}", job["id"].as_str().unwrap());
    let clients = 4;
    let window = Duration::from_secs(3);
    let t = Instant::now();
    let lat: Vec<Vec<f64>> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..clients)
            .map(|_| {
                let url = url.clone();
                s.spawn(move || {
                    let agent = ureq::agent();
                    let mut lat = Vec::new();
                    while t.elapsed() < window {
                        let t0 = Instant::now();
                        let r = agent.get(&url).call().unwrap();
                        let mut v = Vec::new();
                        r.into_reader().read_to_end(&mut v).unwrap();
                        lat.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                    lat
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut all: Vec<f64> = lat.into_iter().flatten().collect();
    all.sort_by(f64::total_cmp);
    let state = {
        let r = ureq::get(&url).call().unwrap();
        let j: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
        j["state"].as_str().unwrap_or("").to_string()
    };

    // Export streaming: a dataset of 1 job and one of 8 jobs (20 and 160 frames); the server's
    // memory while each tar streams out should not grow with the dataset.
    let mut ids = vec![job["id"].as_str().unwrap().to_string()];
    for _ in 0..7 {
        let r = ureq::post(&format!("{base}/api/v1/jobs"))
            .send_json(serde_json::json!({"bag": sb["id"], "config": {}}))
            .unwrap();
        let j: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
        ids.push(j["id"].as_str().unwrap().to_string());
    }
    for id in &ids {
        loop {
            let r = ureq::get(&format!("{base}/api/v1/jobs/{id}"))
                .call()
                .unwrap();
            let j: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
            if j["state"] != "queued" && j["state"] != "running" {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let mut export_rows = Vec::new();
    for (name, jobs) in [("one", &ids[..1]), ("eight", &ids[..])] {
        let r = ureq::post(&format!("{base}/api/v1/datasets"))
            .send_json(serde_json::json!({"name": name, "jobs": jobs}))
            .unwrap();
        let ds: serde_json::Value = serde_json::from_reader(r.into_reader()).unwrap();
        let base_rss = rss_kb(pid).unwrap_or(0);
        let done = Arc::new(AtomicBool::new(false));
        let peak = Arc::new(AtomicU64::new(0));
        let sampler = {
            let (done, peak) = (done.clone(), peak.clone());
            std::thread::spawn(move || {
                while !done.load(Ordering::SeqCst) {
                    if let Some(r) = rss_kb(pid) {
                        peak.fetch_max(r, Ordering::SeqCst);
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            })
        };
        let t = Instant::now();
        let r = ureq::get(&format!(
            "{base}/api/v1/datasets/{}/export?format=kitti",
            ds["id"].as_str().unwrap()
        ))
        .call()
        .unwrap();
        let n = std::io::copy(&mut r.into_reader(), &mut std::io::sink()).unwrap();
        let secs = t.elapsed().as_secs_f64();
        done.store(true, Ordering::SeqCst);
        sampler.join().unwrap();
        export_rows.push((
            name,
            ds["frames"].as_u64().unwrap_or(0),
            n,
            secs,
            base_rss,
            peak.load(Ordering::SeqCst),
        ));
    }
    let _ = child.kill();
    let _ = child.wait();

    println!("| service benchmark (loopback, release build) | |");
    println!("|---|---|");
    println!(
        "| upload of a {:.2} GB MCAP (PUT, raw body) | {:.0} MB/s ({:.1} s, bag {}) |",
        size as f64 / 1e9,
        size as f64 / 1e6 / upload_s,
        upload_s,
        b["id"].as_str().map(|_| "stored").unwrap_or("refused")
    );
    println!(
        "| server RSS idle / median / peak during the upload | {} / {} / {} MB |",
        idle_rss / 1024,
        q(0.5) / 1024,
        peak.load(Ordering::SeqCst) / 1024
    );
    for (name, frames, bytes, secs, base_rss, peak) in &export_rows {
        println!("| KITTI export of dataset '{name}' ({frames} frames, {:.0} MB tar, {:.1} s) | server RSS before {} MB, peak {} MB |", *bytes as f64 / 1e6, secs, base_rss / 1024, peak / 1024);
    }
    println!("| status GETs while a job runs ({clients} clients, {:.0} s; job {state} after) | {:.0} req/s, p50 {:.2} ms, p99 {:.2} ms |", window.as_secs_f64(), all.len() as f64 / window.as_secs_f64(), all[all.len() / 2], all[(all.len() as f64 * 0.99) as usize]);
}
