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

/// The job store and object storage of the data directory `data`, as environment variables
/// for every process of a test. With `LIDARLABEL_TEST_POSTGRES` set to a server
/// (`postgres://USER@HOST:PORT`), each data directory gets a PostgreSQL database of its own,
/// created here; with `LIDARLABEL_TEST_S3` set to an S3 endpoint (`http://HOST:PORT`, e.g.
/// moto's server), a prefix of its own in the bucket `lltest`. So the same tests run on
/// PostgreSQL and S3. Unset: the data directory's SQLite file and files.
pub fn store_env(data: &Path) -> Vec<(&'static str, String)> {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    data.hash(&mut h);
    let name = format!("lltest_{:016x}", h.finish());
    let mut env = Vec::new();
    if let Ok(base) = std::env::var("LIDARLABEL_TEST_POSTGRES") {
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
        env.push(("LIDARLABEL_DATABASE", format!("{base}/{name}")));
    }
    if let Ok(endpoint) = std::env::var("LIDARLABEL_TEST_S3") {
        create_bucket(&endpoint, "lltest");
        env.extend(s3_env(&endpoint));
        env.push(("LIDARLABEL_STORAGE", format!("s3://lltest/{name}")));
    }
    env
}

/// What a process needs to reach the S3 server at `endpoint` (moto takes any credentials).
pub fn s3_env(endpoint: &str) -> Vec<(&'static str, String)> {
    vec![
        ("AWS_ENDPOINT_URL", endpoint.to_string()),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "lidarlabel-test".into()),
        ("AWS_SECRET_ACCESS_KEY", "lidarlabel-test".into()),
        ("AWS_DEFAULT_REGION", "us-east-1".into()),
    ]
}

pub fn create_bucket(endpoint: &str, bucket: &str) {
    match ureq::put(&format!("{endpoint}/{bucket}")).call() {
        Ok(_) | Err(ureq::Error::Status(409, _)) => {}
        Err(e) => panic!("create bucket {bucket} at {endpoint}: {e}"),
    }
}

/// The keys under `prefix` in `bucket` (ListObjectsV2, every page).
pub fn s3_keys(endpoint: &str, bucket: &str, prefix: &str) -> Vec<String> {
    let mut keys = Vec::new();
    let mut token: Option<String> = None;
    loop {
        let mut req = ureq::get(&format!("{endpoint}/{bucket}"))
            .query("list-type", "2")
            .query("prefix", prefix);
        if let Some(t) = &token {
            req = req.query("continuation-token", t);
        }
        let xml = req.call().unwrap().into_string().unwrap();
        let tag = |t: &str| -> Vec<String> {
            xml.split(&format!("<{t}>"))
                .skip(1)
                .filter_map(|p| p.split(&format!("</{t}>")).next())
                .map(String::from)
                .collect()
        };
        keys.extend(tag("Key"));
        token = tag("NextContinuationToken").into_iter().next();
        if token.is_none() {
            return keys;
        }
    }
}

/// moto's S3 server on an ephemeral loopback port, for as long as this lives.
pub struct S3Server {
    pub proc: Proc,
    pub endpoint: String,
}

pub fn s3_server(log: &Path) -> S3Server {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let f = std::fs::File::create(log).unwrap();
    let child = Command::new(super::python())
        .args([
            "-m",
            "moto.server",
            "-H",
            "127.0.0.1",
            "-p",
            &port.to_string(),
        ])
        .stdout(Stdio::null())
        .stderr(f)
        .spawn()
        .expect("start moto's S3 server (pip install 'moto[server]')");
    let endpoint = format!("http://127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(60);
    while ureq::get(&format!("{endpoint}/")).call().is_err() {
        assert!(
            Instant::now() < deadline,
            "moto's S3 server did not start; log {}",
            log.display()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    S3Server {
        proc: Proc {
            child,
            log: log.to_path_buf(),
        },
        endpoint,
    }
}

/// Whether this run's store is PostgreSQL (see [`store_env`]).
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
    serve_with_env(data, args, &[])
}

/// [`serve`] with more environment variables for the process.
pub fn serve_with_env(data: &Path, args: &[&str], env: &[(&str, String)]) -> Server {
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
        .envs(store_env(data))
        .envs(env.iter().map(|(k, v)| (k, v)))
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
    worker_with_env(data, args, &[])
}

/// [`worker`] with more environment variables for the process.
pub fn worker_with_env(data: &Path, args: &[&str], env: &[(&str, String)]) -> Proc {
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
        .envs(store_env(data))
        .envs(env.iter().map(|(k, v)| (k, v)))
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
    /// Downloads a dataset's export in `format` and unpacks it under `dir`; returns the
    /// export's top directory (`<name>-<format>`).
    pub fn export_dataset(&self, id: &str, name: &str, format: &str, dir: &Path) -> PathBuf {
        let r = self.get(&format!("/api/v1/datasets/{id}/export?format={format}"));
        assert_eq!(
            r.status,
            200,
            "{format}: {}",
            String::from_utf8_lossy(&r.body)
        );
        let tar = dir.join(format!("{name}-{format}.tar"));
        std::fs::write(&tar, &r.body).unwrap();
        let out = dir.join(format!("{name}-{format}-unpacked"));
        std::fs::create_dir_all(&out).unwrap();
        let st = std::process::Command::new("tar")
            .arg("-xf")
            .arg(&tar)
            .arg("-C")
            .arg(&out)
            .status()
            .unwrap();
        assert!(st.success(), "tar -xf {}", tar.display());
        out.join(format!("{name}-{format}"))
    }
    pub fn download_dataset(&self, job: &str, dir: &Path) {
        for f in [
            "points.parquet",
            "boxes.parquet",
            "frames.parquet",
            "candidates.parquet",
        ] {
            self.download(job, f, dir);
        }
    }
}

/// The CLI's dataset of a bag with a config (the shared model), for comparison with a job's.
pub fn cli_dataset(bag: &Path, config: &Value, out: &Path) {
    let cfg = out.with_extension("json");
    let mut config = config.clone();
    config["detector"]["model"] = serde_json::json!(super::shared().join("models/yolox_nano.onnx"));
    std::fs::write(&cfg, config.to_string()).unwrap();
    let o = super::lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The Parquet tables of two datasets are equal.
pub fn same_dataset(a: &Path, b: &Path) {
    // Tracking's columns, beyond the contract's that the readers below compare.
    for (table, cols) in [
        ("points.parquet", &["track"][..]),
        ("boxes.parquet", &["track", "vx", "vy"]),
        (
            "frames.parquet",
            &[
                "segment", "pose_x", "pose_y", "pose_z", "pose_qx", "pose_qy", "pose_qz", "pose_qw",
            ],
        ),
    ] {
        for c in cols {
            assert_eq!(
                column_values(&a.join(table), c),
                column_values(&b.join(table), c),
                "{table} {c} differs"
            );
        }
    }
    assert_eq!(
        super::read_points(a),
        super::read_points(b),
        "points differ"
    );
    assert_eq!(super::read_boxes(a), super::read_boxes(b), "boxes differ");
    assert_eq!(
        super::read_frames(a),
        super::read_frames(b),
        "frames differ"
    );
    assert_eq!(
        super::read_candidates(a),
        super::read_candidates(b),
        "candidates differ"
    );
}

/// Every value of a numeric column, as bits (batch boundaries aside).
fn column_values(path: &Path, name: &str) -> Vec<Option<u64>> {
    use arrow_array::{Array, Float32Array, Float64Array, UInt32Array};
    let mut out = Vec::new();
    for b in super::read_table(path) {
        let c = b
            .column_by_name(name)
            .unwrap_or_else(|| panic!("{}: no column {name}", path.display()));
        let any = c.as_any();
        for i in 0..c.len() {
            out.push(c.is_valid(i).then(|| {
                if let Some(a) = any.downcast_ref::<UInt32Array>() {
                    a.value(i) as u64
                } else if let Some(a) = any.downcast_ref::<Float32Array>() {
                    a.value(i).to_bits() as u64
                } else if let Some(a) = any.downcast_ref::<Float64Array>() {
                    a.value(i).to_bits()
                } else {
                    panic!("{name}: {:?}", c.data_type())
                }
            }));
        }
    }
    out
}
