//! A real `lidarlabel serve` / `lidarlabel worker` on loopback, and a small HTTP client.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

pub struct Proc {
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
    pub fn term(&mut self) -> std::process::ExitStatus {
        Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                Instant::now() < deadline,
                "process did not exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The store of the data directory `data`. With `LIDARLABEL_TEST_POSTGRES` set to a server
/// (`postgres://USER@HOST:PORT`), each data directory gets a PostgreSQL database of its own,
/// created here, and every process of a test is pointed at it through `LIDARLABEL_DATABASE`;
/// so the same tests run on PostgreSQL. Unset: the data directory's SQLite file.
pub fn db_env(data: &Path) -> Vec<(&'static str, String)> {
    let Ok(base) = std::env::var("LIDARLABEL_TEST_POSTGRES") else {
        return Vec::new();
    };
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    data.hash(&mut h);
    let name = format!("lltest_{:016x}", h.finish());
    let base = base.trim_end_matches('/');
    let o = Command::new("psql")
        .arg(format!("{base}/postgres"))
        .args([
            "-v",
            "ON_ERROR_STOP=1",
            "-qc",
            &format!("CREATE DATABASE {name}"),
        ])
        .output()
        .expect("run psql");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() || err.contains("already exists"),
        "create database {name}: {err}"
    );
    vec![("LIDARLABEL_DATABASE", format!("{base}/{name}"))]
}

/// Whether this run's store is PostgreSQL (see [`db_env`]).
pub fn on_postgres() -> bool {
    std::env::var_os("LIDARLABEL_TEST_POSTGRES").is_some()
}

pub struct Server {
    pub proc: Proc,
    pub base: String,
    pub data: PathBuf,
}

fn model() -> String {
    super::shared()
        .join("models/yolox_nano.onnx")
        .display()
        .to_string()
}

/// Starts `lidarlabel serve` on an ephemeral port.
pub fn serve(data: &Path, args: &[&str]) -> Server {
    let log = data.with_extension("serve.log");
    let mut child = Command::new(super::bin())
        .current_dir(super::root())
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--data",
            data.to_str().unwrap(),
            "--model",
            &model(),
        ])
        .args(args)
        .envs(db_env(data))
        .env("LIDARLABEL_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start lidarlabel serve");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let log2 = log.clone();
    std::thread::spawn(move || {
        let mut out = std::fs::File::create(&log2).unwrap();
        let mut sent = false;
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            use std::io::Write;
            let _ = writeln!(out, "{line}");
            if !sent {
                if let Some(rest) = line.split("listening on http://").nth(1) {
                    let addr = rest.split_whitespace().next().unwrap().to_string();
                    let _ = tx.send(addr);
                    sent = true;
                }
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("server did not start; log {}", log.display()));
    Server {
        proc: Proc { child, log },
        base: format!("http://{addr}"),
        data: data.to_path_buf(),
    }
}

/// Starts `lidarlabel worker` processes' worth of threads on `data`.
pub fn worker(data: &Path, args: &[&str]) -> Proc {
    let log = data.with_extension(format!("worker-{}.log", super::unique()));
    let f = std::fs::File::create(&log).unwrap();
    let child = Command::new(super::bin())
        .current_dir(super::root())
        .args([
            "worker",
            "--data",
            data.to_str().unwrap(),
            "--model",
            &model(),
        ])
        .args(args)
        .envs(db_env(data))
        .env("LIDARLABEL_LOG", "info")
        .stdout(Stdio::null())
        .stderr(f)
        .spawn()
        .expect("start lidarlabel worker");
    Proc { child, log }
}

pub struct Reply {
    pub status: u16,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
}

fn reply(r: Result<ureq::Response, ureq::Error>) -> Reply {
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("request failed: {e}"),
    };
    let status = resp.status();
    let mut body = Vec::new();
    resp.into_reader().read_to_end(&mut body).unwrap();
    Reply { status, body }
}

impl Server {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }
    pub fn get(&self, path: &str) -> Reply {
        reply(ureq::get(&self.url(path)).call())
    }
    pub fn delete(&self, path: &str) -> Reply {
        reply(ureq::delete(&self.url(path)).call())
    }
    pub fn post_json(&self, path: &str, v: &Value) -> Reply {
        reply(
            ureq::post(&self.url(path))
                .set("content-type", "application/json")
                .send_string(&v.to_string()),
        )
    }
    pub fn post(&self, path: &str) -> Reply {
        reply(ureq::post(&self.url(path)).call())
    }
    pub fn put_bytes(&self, path: &str, data: &[u8]) -> Reply {
        reply(ureq::put(&self.url(path)).send_bytes(data))
    }
    pub fn upload_file(&self, file: &Path, name: &str) -> Reply {
        let data = std::fs::read(file).unwrap();
        self.put_bytes(&format!("/api/v1/bags?name={name}"), &data)
    }
    pub fn create_job(&self, bag: &str, config: Value) -> String {
        let r = self.post_json(
            "/api/v1/jobs",
            &serde_json::json!({"bag": bag, "config": config}),
        );
        assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
        r.json()["id"].as_str().unwrap().to_string()
    }
    pub fn job(&self, id: &str) -> Value {
        let r = self.get(&format!("/api/v1/jobs/{id}"));
        assert_eq!(r.status, 200);
        r.json()
    }
    /// Polls until the job reaches a final state.
    pub fn wait_final(&self, id: &str, timeout: Duration) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let j = self.job(id);
            if matches!(
                j["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                return j;
            }
            assert!(
                Instant::now() < deadline,
                "job {id} not finished in {timeout:?}: {j}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    /// Polls until `pred` holds for the job.
    pub fn wait_for(&self, id: &str, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let j = self.job(id);
            if pred(&j) {
                return j;
            }
            assert!(
                Instant::now() < deadline,
                "job {id}: condition not reached in {timeout:?}: {j}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    /// Downloads a dataset file into `dir`.
    pub fn download(&self, job: &str, file: &str, dir: &Path) {
        let r = self.get(&format!("/api/v1/jobs/{job}/{file}"));
        assert_eq!(
            r.status,
            200,
            "{file}: {}",
            String::from_utf8_lossy(&r.body)
        );
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(file), &r.body).unwrap();
    }
    pub fn download_dataset(&self, job: &str, dir: &Path) {
        for f in ["points.parquet", "boxes.parquet", "frames.parquet"] {
            self.download(job, f, dir);
        }
    }
}
