//! Resource limits of the service, black box: the real binary on loopback, real uploads of the
//! shared bags, raw TCP where a client has to misbehave (hold a body open, stall, lie).

use crate::common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::service::{serve, Server};
use common::{bag, scratch};
use serde_json::{json, Value};

/// The tests that run jobs share two cores with the rest: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn dev_mcap() -> Vec<u8> {
    std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap()
}

fn addr(s: &Server) -> String {
    s.base.trim_start_matches("http://").to_string()
}

/// A raw request: the head as given, then `body` (which may be shorter than declared).
fn raw(s: &Server, head: &str, body: &[u8]) -> TcpStream {
    let mut t = TcpStream::connect(addr(s)).unwrap();
    t.write_all(head.as_bytes()).unwrap();
    t.write_all(body).unwrap();
    t.flush().unwrap();
    t
}

fn put_head(len: Option<usize>, extra: &str) -> String {
    let framing = match len {
        Some(n) => format!("Content-Length: {n}\r\n"),
        None => "Transfer-Encoding: chunked\r\n".into(),
    };
    format!("PUT /api/v1/bags?name=raw HTTP/1.1\r\nHost: test\r\nContent-Type: application/octet-stream\r\n{framing}{extra}\r\n")
}

fn chunked(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for c in data.chunks(64 << 10) {
        out.extend_from_slice(format!("{:x}\r\n", c.len()).as_bytes());
        out.extend_from_slice(c);
        out.extend_from_slice(b"\r\n");
    }
    out
}

struct RawReply {
    status: u16,
    headers: String,
    body: Value,
}

/// Reads one response (with a Content-Length, as every error of the API has).
fn read_reply(t: &mut TcpStream, timeout: Duration) -> RawReply {
    t.set_read_timeout(Some(timeout)).unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let (head_end, len) = loop {
        let n = t.read(&mut chunk).expect("a reply before the timeout");
        assert!(
            n > 0,
            "connection closed without a reply: {:?}",
            String::from_utf8_lossy(&buf)
        );
        buf.extend_from_slice(&chunk[..n]);
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..i]).to_ascii_lowercase();
            let len = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map(|v| v.trim().parse::<usize>().unwrap())
                .expect("content-length");
            break (i + 4, len);
        }
    };
    while buf.len() < head_end + len {
        let n = t.read(&mut chunk).unwrap();
        assert!(n > 0, "short body");
        buf.extend_from_slice(&chunk[..n]);
    }
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let body = serde_json::from_slice(&buf[head_end..head_end + len])
        .unwrap_or_else(|e| panic!("not JSON ({e}): {head}"));
    RawReply {
        status,
        headers: head.to_ascii_lowercase(),
        body,
    }
}

fn error_code(v: &Value) -> &str {
    v["error"]["code"].as_str().unwrap_or_default()
}

fn entries(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// Nothing of a refused upload is anywhere: not listed, not in bags/, not in tmp/.
fn nothing_stored(s: &Server) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let listed = s.get("/api/v1/bags").json()["bags"]
            .as_array()
            .unwrap()
            .len();
        let (bags, tmp) = (entries(&s.data.join("bags")), entries(&s.data.join("tmp")));
        if listed == 0 && bags.is_empty() && tmp.is_empty() {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "left behind: {listed} listed, bags/ {bags:?}, tmp/ {tmp:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn metric(s: &Server, name: &str) -> u64 {
    let text = String::from_utf8(s.get("/metrics").body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no metric {name}"))
}

#[test]
fn uploads_over_the_size_limit_are_413_and_store_nothing() {
    let dir = scratch("lim-size");
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "0", "--max-upload-bytes", "1000000"],
    );
    let dev = dev_mcap();
    assert!(dev.len() > 1_000_000);
    // Declared too large: refused from the header, the body drained so the client reads it.
    let r = s.put_bytes("/api/v1/bags", &dev);
    assert_eq!(r.status, 413, "{}", String::from_utf8_lossy(&r.body));
    let e = r.json();
    assert_eq!(error_code(&e), "too_large");
    assert_eq!(
        e["error"]["message"],
        "the upload exceeds the limit of 1000000 bytes"
    );
    // A client waiting for 100 Continue gets the refusal without sending a byte of the body.
    let mut t = raw(
        &s,
        &put_head(Some(dev.len()), "Expect: 100-continue\r\n"),
        b"",
    );
    let r = read_reply(&mut t, Duration::from_secs(20));
    assert_eq!(r.status, 413);
    assert!(!r.headers.contains("100 continue"), "{}", r.headers);
    // No length declared: cut when the limit is passed.
    let mut t = raw(&s, &put_head(None, ""), &chunked(&dev[..2_000_000]));
    t.write_all(b"0\r\n\r\n").unwrap();
    let r = read_reply(&mut t, Duration::from_secs(20));
    assert_eq!(r.status, 413, "{}", r.body);
    assert_eq!(error_code(&r.body), "too_large");
    // Just under the limit is not refused for its size (it is half a bag: 422).
    let r = s.put_bytes("/api/v1/bags", &dev[..999_000]);
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    nothing_stored(&s);
}

#[test]
fn uploads_beyond_the_concurrent_limit_are_503_with_retry_after() {
    let dir = scratch("lim-conc");
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "0", "--max-concurrent-uploads", "1"],
    );
    let dev = dev_mcap();
    // One upload held open: 100 kB of the 10 MB it declares.
    let held = raw(&s, &put_head(Some(dev.len()), ""), &dev[..100_000]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while metric(&s, "lidarlabel_upload_bytes_total") < 100_000 {
        assert!(Instant::now() < deadline, "the held upload never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    let second = ureq::put(&s.url("/api/v1/bags?name=second")).send_bytes(&dev);
    let Err(ureq::Error::Status(status, resp)) = second else {
        panic!("the second upload was not refused");
    };
    assert_eq!(status, 503);
    assert_eq!(resp.header("retry-after"), Some("5"));
    let e: Value = resp.into_json().unwrap();
    assert_eq!(error_code(&e), "too_many_uploads", "{e}");
    assert!(e["error"]["message"]
        .as_str()
        .unwrap()
        .contains("1 uploads are in progress, the server's limit"));
    // The client is not told the operator's flags.
    assert!(
        !e["error"]["message"].as_str().unwrap().contains("--"),
        "{e}"
    );
    assert_eq!(s.get("/api/v1/bags").json()["bags"], json!([]));
    // The held client goes away: its permit and its partial file with it.
    drop(held);
    let deadline = Instant::now() + Duration::from_secs(30);
    let stored = loop {
        let r = s.put_bytes("/api/v1/bags?name=dev", &dev);
        if r.status != 503 {
            break r;
        }
        assert!(Instant::now() < deadline, "the permit was never released");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(
        stored.status,
        201,
        "{}",
        String::from_utf8_lossy(&stored.body)
    );
    let bags = s.get("/api/v1/bags").json();
    assert_eq!(bags["bags"].as_array().unwrap().len(), 1);
    assert_eq!(bags["bags"][0]["size_bytes"], dev.len());
    assert!(entries(&s.data.join("tmp")).is_empty());
}

#[test]
fn an_upload_that_does_not_fit_above_the_disk_reserve_is_507() {
    let dir = scratch("lim-disk");
    // A reserve no disk has free: every upload must be refused, and nothing written.
    let reserve = (1u64 << 62).to_string();
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "0", "--disk-reserve-bytes", &reserve],
    );
    let dev = dev_mcap();
    let r = s.put_bytes("/api/v1/bags", &dev);
    assert_eq!(r.status, 507, "{}", String::from_utf8_lossy(&r.body));
    let e = r.json();
    assert_eq!(error_code(&e), "insufficient_storage");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.starts_with(&format!(
            "not enough free disk space for the upload: it needs {} bytes, ",
            dev.len()
        )),
        "{msg}"
    );
    assert!(
        msg.contains(&format!(
            "{reserve} bytes are kept in reserve by the server"
        )) && !msg.contains("--"),
        "{msg}"
    );
    // The free space it names is the disk's (here far below the reserve, above zero).
    let free: u64 = msg
        .split(", ")
        .nth(1)
        .and_then(|p| p.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no free bytes in: {msg}"));
    assert!(free > 0 && free < 1 << 62, "{msg}");
    // Without a declared length, the first look at the disk refuses it.
    let mut t = raw(&s, &put_head(None, ""), &chunked(&dev[..500_000]));
    t.write_all(b"0\r\n\r\n").unwrap();
    let r = read_reply(&mut t, Duration::from_secs(20));
    assert_eq!(r.status, 507, "{}", r.body);
    assert_eq!(error_code(&r.body), "insufficient_storage");
    nothing_stored(&s);
}

#[test]
fn a_stalled_body_times_out_and_stores_nothing() {
    let dir = scratch("lim-loris");
    let s = serve(
        &dir.path().join("data"),
        &[
            "--workers",
            "0",
            "--upload-idle-timeout-secs",
            "1",
            "--request-timeout-secs",
            "1",
        ],
    );
    let dev = dev_mcap();
    // An upload that sends 200 kB of its 10 MB and then nothing.
    let t0 = Instant::now();
    let mut t = raw(&s, &put_head(Some(dev.len()), ""), &dev[..200_000]);
    let r = read_reply(&mut t, Duration::from_secs(30));
    assert_eq!(r.status, 408, "{}", r.body);
    assert_eq!(error_code(&r.body), "timeout");
    assert_eq!(
        r.body["error"]["message"],
        "the upload sent nothing for 1 s, the server's limit; nothing was stored"
    );
    assert!(t0.elapsed() >= Duration::from_secs(1));
    nothing_stored(&s);
    // A slow but steady upload is not cut: 10 pieces, 0.3 s apart (3 s in all, 3× the idle
    // timeout and the request timeout).
    let mut t = raw(&s, &put_head(Some(dev.len()), ""), b"");
    for piece in dev.chunks(dev.len().div_ceil(10)) {
        t.write_all(piece).unwrap();
        std::thread::sleep(Duration::from_millis(300));
    }
    let r = read_reply(&mut t, Duration::from_secs(30));
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(r.body["size_bytes"], dev.len());
    // Any other request has a total time limit: a job request whose body never ends.
    let mut t = raw(
        &s,
        "POST /api/v1/jobs HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n",
        b"{\"bag\": ",
    );
    let r = read_reply(&mut t, Duration::from_secs(30));
    assert_eq!(r.status, 408, "{}", r.body);
    assert_eq!(
        r.body["error"]["message"],
        "the request took longer than 1 s, the server's limit"
    );
    // ... and a bounded body.
    let r = s.post_json(
        "/api/v1/jobs",
        &json!({"bag": "x", "config": {"pad": "x".repeat(5 << 20)}}),
    );
    assert_eq!(r.status, 413, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(error_code(&r.json()), "too_large");
    assert_eq!(s.get("/api/v1/jobs").json()["total"], 0);
}

#[test]
fn the_queued_job_cap_refuses_more_with_409() {
    let dir = scratch("lim-queue");
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "0", "--max-queued-jobs", "2"],
    );
    let b = s.put_bytes("/api/v1/bags?name=dev", &dev_mcap()).json();
    let bag_id = b["id"].as_str().unwrap();
    let a = s.create_job(bag_id, json!({}));
    s.create_job(bag_id, json!({}));
    let r = s.post_json("/api/v1/jobs", &json!({"bag": bag_id, "config": {}}));
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    let e = r.json();
    assert_eq!(error_code(&e), "conflict");
    assert_eq!(
        e["error"]["message"],
        "2 jobs are queued, the limit is 2; try again later"
    );
    assert_eq!(s.get("/api/v1/jobs").json()["total"], 2);
    // A canceled job leaves the queue, and makes room.
    assert_eq!(s.post(&format!("/api/v1/jobs/{a}/cancel")).status, 200);
    s.create_job(bag_id, json!({}));
    assert_eq!(s.get("/api/v1/jobs?state=queued").json()["total"], 2);
}

fn upload_seq20(s: &Server) -> String {
    let data = std::fs::read(bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap")).unwrap();
    let r = s.put_bytes("/api/v1/bags?name=seq20", &data);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    r.json()["id"].as_str().unwrap().to_string()
}

/// Files under the job's directory (a failed job's partial output must go).
fn job_files(s: &Server, job: &str) -> Vec<String> {
    fn walk(d: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                walk(&e.path(), out);
            } else {
                out.push(e.path().display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(&s.data.join("jobs").join(job), &mut out);
    out
}

fn no_files_left(s: &Server, job: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !job_files(s, job).is_empty() {
        assert!(
            Instant::now() < deadline,
            "left behind: {:?}",
            job_files(s, job)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_job_over_its_time_budget_fails_with_the_reason() {
    let _g = serial();
    let dir = scratch("lim-time");
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "1", "--job-time-budget-secs", "0.4"],
    );
    let bag_id = upload_seq20(&s);
    let id = s.create_job(&bag_id, json!({"threads": 1}));
    let t0 = Instant::now();
    let j = s.wait_final(&id, Duration::from_secs(120));
    assert_eq!(j["state"], "failed", "{j}");
    assert_eq!(j["error"], "exceeded time budget of 0.4 s");
    assert_eq!(j["attempts"], 1, "a budget failure is not retried: {j}");
    // Stopped early: the bag has 20 sweeps, and one thread labels them in 1.5 s on an idle
    // two-core machine (13 frames/s), 4 s on a busy one: a budget between the two was met,
    // or not, by the machine's load.
    let done = j["progress"]["frames_done"].as_i64().unwrap();
    assert!(done < 20, "{j}");
    assert!(t0.elapsed() >= Duration::from_millis(400));
    no_files_left(&s, &id);
    // The worker is free again: the same bag without a budget problem succeeds.
    drop(s);
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "1", "--job-time-budget-secs", "600"],
    );
    let id = s.create_job(&bag_id, json!({"threads": 1}));
    let j = s.wait_final(&id, Duration::from_secs(300));
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["progress"]["frames_done"], 20);
}

/// VmRSS of a process, bytes.
fn rss_of(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb * 1024
}

#[test]
fn a_job_over_its_memory_budget_fails_with_the_reason() {
    let _g = serial();
    let dir = scratch("lim-mem");
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "1", "--job-memory-budget-mb", "5"],
    );
    let bag_id = upload_seq20(&s);
    let before_mb = rss_of(s.proc.child.id()) / 1_000_000;
    let id = s.create_job(&bag_id, json!({"threads": 1}));
    let j = s.wait_final(&id, Duration::from_secs(120));
    assert_eq!(j["state"], "failed", "{j}");
    assert_eq!(j["attempts"], 1, "{j}");
    let err = j["error"].as_str().unwrap();
    let rss_mb: u64 = err
        .strip_prefix("exceeded memory budget of 5 MB (RSS ")
        .and_then(|r| r.strip_suffix(" MB)"))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("not the reason: {err}"));
    // The RSS named is the worker process's (here the server's, its workers are threads),
    // measured independently before the job and after it.
    let after_mb = rss_of(s.proc.child.id()) / 1_000_000;
    assert!(rss_mb > 5, "{err}");
    assert!(
        rss_mb * 2 + 2 >= before_mb && rss_mb <= after_mb * 2 + 2,
        "{err}: the process had {before_mb} MB before the job, {after_mb} MB after"
    );
    assert!(j["progress"]["frames_done"].as_i64().unwrap() < 20, "{j}");
    no_files_left(&s, &id);
}
