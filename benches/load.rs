//! Load benchmark: many concurrent clients against the real `lidarlabel serve` on loopback
//! while its workers label real bags. 64 clients poll job status back to back and 16 hold the
//! event stream open, for a fixed time; then the same again with API tokens required, so the
//! cost of the per-request token lookup shows. Prints requests/s, latency percentiles and
//! failures (any non-200, I/O error, timeout or early end of a stream), which must be 0.
//!
//! `cargo bench --bench load` (release), or `cargo bench --profile dev --bench load` to reuse
//! the dev build. LOAD_SECS (default 20), LOAD_POLLERS (64), LOAD_STREAMS (16),
//! LOAD_WORKERS (2) change the shape. Scratch data goes under target/bench-load/.
//!
//! The client is a minimal HTTP/1.1 keep-alive client over tokio's TcpStream: the server's
//! responses are all Content-Length JSON or a chunked event stream, and a hand-rolled client
//! costs the measured machine less than a general one.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

struct Server {
    child: Child,
    addr: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn lidarlabel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lidarlabel"))
        .current_dir(root())
        .args(args)
        .output()
        .expect("run lidarlabel")
}

fn start(data: &std::path::Path, workers: u64, extra: &[&str]) -> Server {
    let model = root().join("../shared/models/yolox_nano.onnx");
    let mut child = Command::new(env!("CARGO_BIN_EXE_lidarlabel"))
        .current_dir(root())
        .args(["serve", "--listen", "127.0.0.1:0", "--workers"])
        .arg(workers.to_string())
        .arg("--data")
        .arg(data)
        .arg("--model")
        .arg(model)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start lidarlabel serve");
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr = loop {
        let l = lines
            .next()
            .expect("the server exited before listening")
            .unwrap();
        if let Some(rest) = l.split("listening on http://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    Server { child, addr }
}

/// One keep-alive connection.
struct Conn {
    stream: TcpStream,
    buf: Vec<u8>,
    host: String,
    auth: String,
}

#[derive(Debug)]
struct HttpError(String);

impl Conn {
    async fn open(addr: &str, token: Option<&str>) -> Result<Conn, HttpError> {
        let stream = TcpStream::connect(addr)
            .await
            .map_err(|e| HttpError(format!("connect: {e}")))?;
        stream.set_nodelay(true).ok();
        Ok(Conn {
            stream,
            buf: Vec::with_capacity(16 << 10),
            host: addr.to_string(),
            auth: token.map_or(String::new(), |t| format!("authorization: Bearer {t}\r\n")),
        })
    }

    async fn send(&mut self, method: &str, path: &str, body: &[u8]) -> Result<(), HttpError> {
        let head = format!(
            "{method} {path} HTTP/1.1\r\nhost: {}\r\n{}content-type: application/json\r\ncontent-length: {}\r\n\r\n",
            self.host,
            self.auth,
            body.len()
        );
        let mut req = head.into_bytes();
        req.extend_from_slice(body);
        self.stream
            .write_all(&req)
            .await
            .map_err(|e| HttpError(format!("write: {e}")))
    }

    /// Reads until the end of the response head; returns (status, content-length, head length).
    async fn head(&mut self) -> Result<(u16, Option<usize>, usize), HttpError> {
        loop {
            if let Some(end) = find(&self.buf, b"\r\n\r\n") {
                let text = std::str::from_utf8(&self.buf[..end])
                    .map_err(|_| HttpError("response head is not UTF-8".into()))?;
                let status = text
                    .split_whitespace()
                    .nth(1)
                    .and_then(|s| s.parse().ok())
                    .ok_or_else(|| HttpError(format!("bad status line: {text:.40}")))?;
                let len = text.lines().find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse().ok())?
                });
                return Ok((status, len, end + 4));
            }
            self.fill().await?;
        }
    }

    async fn fill(&mut self) -> Result<(), HttpError> {
        let mut chunk = [0u8; 16 << 10];
        let n = self
            .stream
            .read(&mut chunk)
            .await
            .map_err(|e| HttpError(format!("read: {e}")))?;
        if n == 0 {
            return Err(HttpError("connection closed".into()));
        }
        self.buf.extend_from_slice(&chunk[..n]);
        Ok(())
    }

    /// A request with a Content-Length response; returns its status and body.
    async fn request(
        &mut self,
        method: &str,
        path: &str,
        body: &[u8],
    ) -> Result<(u16, Vec<u8>), HttpError> {
        self.send(method, path, body).await?;
        let (status, len, head) = self.head().await?;
        let len = len.ok_or_else(|| HttpError(format!("{path}: no content-length")))?;
        while self.buf.len() < head + len {
            self.fill().await?;
        }
        let body = self.buf[head..head + len].to_vec();
        self.buf.drain(..head + len);
        Ok((status, body))
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[derive(Default)]
struct Tally {
    lat_us: Vec<u32>,
    failures: u64,
    first_failure: Option<String>,
}

impl Tally {
    fn fail(&mut self, why: String) {
        self.failures += 1;
        self.first_failure.get_or_insert(why);
    }
}

/// Polls one job after another, back to back, until `stop`.
async fn poller(
    addr: String,
    token: Option<String>,
    jobs: Arc<Vec<String>>,
    offset: usize,
    stop: Arc<AtomicBool>,
) -> Tally {
    let mut t = Tally::default();
    let mut conn = None;
    let mut i = offset;
    while !stop.load(Ordering::Relaxed) {
        if conn.is_none() {
            match Conn::open(&addr, token.as_deref()).await {
                Ok(c) => conn = Some(c),
                Err(e) => {
                    t.fail(e.0);
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            }
        }
        let c = conn.as_mut().expect("opened above");
        let path = format!("/api/v1/jobs/{}", jobs[i % jobs.len()]);
        i += 1;
        let t0 = Instant::now();
        match tokio::time::timeout(Duration::from_secs(10), c.request("GET", &path, b"")).await {
            Ok(Ok((200, body))) if body.starts_with(b"{\"id\":") => t
                .lat_us
                .push(t0.elapsed().as_micros().min(u32::MAX as u128) as u32),
            Ok(Ok((status, body))) => {
                t.fail(format!(
                    "{path}: {status} {}",
                    String::from_utf8_lossy(&body[..body.len().min(200)])
                ));
                conn = None;
            }
            Ok(Err(e)) => {
                t.fail(format!("{path}: {}", e.0));
                conn = None;
            }
            Err(_) => {
                t.fail(format!("{path}: no answer in 10 s"));
                conn = None;
            }
        }
    }
    t
}

struct StreamTally {
    first_byte_us: Option<u32>,
    events: u64,
    failure: Option<String>,
}

/// Holds the event stream open until `stop`, counting `job` events.
async fn stream(addr: String, token: Option<String>, stop: Arc<AtomicBool>) -> StreamTally {
    let mut out = StreamTally {
        first_byte_us: None,
        events: 0,
        failure: None,
    };
    let t0 = Instant::now();
    let mut c = match Conn::open(&addr, token.as_deref()).await {
        Ok(c) => c,
        Err(e) => {
            out.failure = Some(e.0);
            return out;
        }
    };
    let r = async {
        c.send("GET", "/api/v1/events", b"").await?;
        let (status, _, head) = c.head().await?;
        out.first_byte_us = Some(t0.elapsed().as_micros() as u32);
        if status != 200 {
            return Err(HttpError(format!("events: {status}")));
        }
        c.buf.drain(..head);
        let needle = b"event: job";
        loop {
            while let Some(p) = find(&c.buf, needle) {
                out.events += 1;
                c.buf.drain(..p + needle.len());
            }
            // Keep a tail that may hold the start of a split needle.
            let keep = c.buf.len().saturating_sub(needle.len());
            c.buf.drain(..keep);
            tokio::select! {
                r = c.fill() => r?,
                _ = wait(&stop) => return Ok(()),
            }
        }
    }
    .await;
    if let Err(e) = r {
        out.failure = Some(e.0);
    }
    out
}

async fn wait(stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn pct(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i] as f64 / 1000.0
}

struct Shape {
    secs: u64,
    pollers: u64,
    streams: u64,
    workers: u64,
}

/// One run: a fresh data directory, the bag, queued jobs, the clients for `secs`.
fn run(shape: &Shape, tokens: bool) -> bool {
    let scratch = root().join(format!(
        "target/bench-load/{}",
        if tokens { "tokens" } else { "open" }
    ));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).unwrap();
    let data = scratch.join("data");
    let (admin, read) = if tokens {
        let mk = |scope: &str| {
            let o = lidarlabel(&[
                "token",
                "create",
                "--scope",
                scope,
                "--data",
                data.to_str().unwrap(),
            ]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            String::from_utf8(o.stdout).unwrap().trim().to_string()
        };
        (Some(mk("admin")), Some(mk("read")))
    } else {
        (None, None)
    };
    let server = start(
        &data,
        shape.workers,
        if tokens { &["--require-tokens"] } else { &[] },
    );
    let addr = server.addr.clone();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        // Real work for the workers: kitti_dev queued many times over, so jobs run for the
        // whole window (the ones left are canceled at the end).
        let bag = std::fs::read(root().join("../shared/bags/kitti_dev/kitti_dev.mcap")).unwrap();
        let mut c = Conn::open(&addr, admin.as_deref()).await.unwrap();
        let (st, body) = c.request("PUT", "/api/v1/bags?name=kitti_dev", &bag).await.unwrap();
        assert!(st == 201 || st == 200, "upload: {st}");
        let b: serde_json::Value = serde_json::from_slice(&body).unwrap();
        let req = serde_json::json!({"bag": b["id"], "config": {"threads": 1}}).to_string();
        let n_jobs = (shape.secs * shape.workers).max(8);
        let mut jobs = Vec::new();
        for _ in 0..n_jobs {
            let (st, body) = c.request("POST", "/api/v1/jobs", req.as_bytes()).await.unwrap();
            assert_eq!(st, 201, "{}", String::from_utf8_lossy(&body));
            let j: serde_json::Value = serde_json::from_slice(&body).unwrap();
            jobs.push(j["id"].as_str().unwrap().to_string());
        }
        let jobs = Arc::new(jobs);
        let stop = Arc::new(AtomicBool::new(false));
        let streams: Vec<_> = (0..shape.streams)
            .map(|_| tokio::spawn(stream(addr.clone(), read.clone(), stop.clone())))
            .collect();
        let t0 = Instant::now();
        let pollers: Vec<_> = (0..shape.pollers as usize)
            .map(|i| {
                tokio::spawn(poller(
                    addr.clone(),
                    read.clone(),
                    jobs.clone(),
                    i,
                    stop.clone(),
                ))
            })
            .collect();
        tokio::time::sleep(Duration::from_secs(shape.secs)).await;
        stop.store(true, Ordering::Relaxed);
        let mut lat = Vec::new();
        let (mut failures, mut first) = (0u64, None);
        for p in pollers {
            let t = p.await.unwrap();
            lat.extend(t.lat_us);
            failures += t.failures;
            first = first.or(t.first_failure);
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let (mut events, mut fb, mut stream_failures) = (0u64, Vec::new(), 0u64);
        for s in streams {
            let s = s.await.unwrap();
            events += s.events;
            fb.extend(s.first_byte_us);
            if let Some(f) = s.failure {
                stream_failures += 1;
                first = first.or(Some(f));
            }
        }
        lat.sort_unstable();
        fb.sort_unstable();
        let mut done = 0;
        for id in jobs.iter() {
            let (_, body) = c.request("GET", &format!("/api/v1/jobs/{id}"), b"").await.unwrap();
            let j: serde_json::Value = serde_json::from_slice(&body).unwrap();
            match j["state"].as_str() {
                Some("succeeded") => done += 1,
                Some("queued" | "running") => {
                    let _ = c.request("POST", &format!("/api/v1/jobs/{id}/cancel"), b"").await;
                }
                s => panic!("job {id} ended {s:?}: {}", j["error"]),
            }
        }
        println!(
            "\n## tokens {}: {} pollers + {} event streams for {:.1} s, {} in-process workers",
            if tokens { "required (read token per request)" } else { "off (loopback default)" },
            shape.pollers,
            shape.streams,
            elapsed,
            shape.workers
        );
        println!(
            "| {:<26} | {:>9} | {:>9} | {:>8} | {:>8} | {:>8} | {:>8} |",
            "client", "requests", "req/s", "p50 ms", "p99 ms", "max ms", "failures"
        );
        println!("|{:-<28}|{:->11}|{:->11}|{:->10}|{:->10}|{:->10}|{:->10}|", "", "", "", "", "", "", "");
        println!(
            "| {:<26} | {:>9} | {:>9.0} | {:>8.2} | {:>8.2} | {:>8.2} | {:>8} |",
            "GET /api/v1/jobs/{id}",
            lat.len(),
            lat.len() as f64 / elapsed,
            pct(&lat, 0.5),
            pct(&lat, 0.99),
            pct(&lat, 1.0),
            failures
        );
        println!(
            "| {:<26} | {:>9} | {:>9.1} | {:>8.2} | {:>8.2} | {:>8.2} | {:>8} |",
            "GET /api/v1/events (open)",
            shape.streams,
            events as f64 / elapsed,
            pct(&fb, 0.5),
            pct(&fb, 0.99),
            pct(&fb, 1.0),
            stream_failures
        );
        println!(
            "events: {events} received over all streams (req/s column: events/s; latency columns: time to the stream's head)"
        );
        println!(
            "workers meanwhile: {done} kitti_dev jobs succeeded ({} frames)",
            done * 3
        );
        if let Some(f) = &first {
            println!("first failure: {f}");
        }
        failures == 0 && stream_failures == 0 && !lat.is_empty()
    })
}

fn main() {
    // `cargo bench` passes --bench; nothing else is read.
    let shape = Shape {
        secs: env_or("LOAD_SECS", 20),
        pollers: env_or("LOAD_POLLERS", 64),
        streams: env_or("LOAD_STREAMS", 16),
        workers: env_or("LOAD_WORKERS", 2),
    };
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    println!(
        "load benchmark on {cpu}, {} cores",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    // Both runs, even when the first fails.
    let results: Vec<bool> = [false, true].map(|tokens| run(&shape, tokens)).into();
    let ok = results.iter().all(|&r| r);
    if !ok {
        eprintln!("some requests failed");
        std::process::exit(1);
    }
}
