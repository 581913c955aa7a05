//! Who may do what, black box: the real `lidarlabel serve` over loopback (and on 0.0.0.0), API
//! tokens made by the real `lidarlabel token` against the same SQLite file, real HTTP.

use crate::common;

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::service::{serve, Proc, Reply, Server};
use common::{bag, scratch};
use serde_json::{json, Value};

fn token(data: &Path, args: &[&str]) -> std::process::Output {
    let o = Command::new(common::bin())
        .current_dir(common::root())
        .arg("token")
        .args(args)
        .arg("--data")
        .arg(data)
        .envs(common::service::store_env(data))
        .output()
        .expect("run lidarlabel token");
    assert!(
        o.status.success(),
        "token {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// `token create`: the secret on stdout, the id in the message on stderr.
fn create(data: &Path, scope: &str, name: &str) -> (String, String) {
    let o = token(data, &["create", "--scope", scope, "--name", name]);
    let secret = String::from_utf8(o.stdout).unwrap().trim().to_string();
    let msg = String::from_utf8(o.stderr).unwrap();
    let id = msg
        .split_whitespace()
        .find(|w| w.starts_with("tok_"))
        .unwrap_or_else(|| panic!("no id in {msg}"))
        .trim_end_matches(|c: char| !c.is_ascii_alphanumeric())
        .to_string();
    assert!(
        secret.starts_with("llt_") && secret.len() == 4 + 64,
        "{secret}"
    );
    (id, secret)
}

fn reply(r: Result<ureq::Response, ureq::Error>) -> (Reply, Vec<(String, String)>) {
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("request failed: {e}"),
    };
    let headers = resp
        .headers_names()
        .into_iter()
        .map(|n| (n.clone(), resp.header(&n).unwrap_or_default().to_string()))
        .collect();
    let status = resp.status();
    let mut body = Vec::new();
    resp.into_reader().read_to_end(&mut body).unwrap();
    (Reply { status, body }, headers)
}

fn req(s: &Server, method: &str, path: &str, tok: Option<&str>) -> ureq::Request {
    let r = ureq::request(method, &s.url(path));
    match tok {
        Some(t) => r.set("authorization", &format!("Bearer {t}")),
        None => r,
    }
}

fn call(s: &Server, method: &str, path: &str, tok: Option<&str>) -> Reply {
    reply(req(s, method, path, tok).call()).0
}

fn post_json(s: &Server, path: &str, tok: Option<&str>, v: &Value) -> Reply {
    reply(
        req(s, "POST", path, tok)
            .set("content-type", "application/json")
            .send_string(&v.to_string()),
    )
    .0
}

/// The error body every refusal has, with its code.
fn refused(r: &Reply, status: u16, code: &str) {
    assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
    let j = r.json();
    assert_eq!(j["error"]["code"], code, "{j}");
    assert!(!j["error"]["message"].as_str().unwrap().is_empty());
}

#[test]
fn tokens_gate_writes_and_reads_and_revocation_is_immediate() {
    let dir = scratch("access-tokens");
    let data = dir.path().join("data");
    let (admin_id, admin) = create(&data, "admin", "ci uploads");
    let (read_id, read) = create(&data, "read", "grafana");
    let s = serve(&data, &["--workers", "1", "--require-tokens"]);

    // No token: every write is 401 with the JSON error body, and so is every read (no
    // --public-read); what is open stays open.
    refused(
        &post_json(&s, "/api/v1/jobs", None, &json!({"bag": "x"})),
        401,
        "unauthorized",
    );
    let (r, headers) = reply(req(&s, "PUT", "/api/v1/bags", None).send_bytes(b"not a bag"));
    refused(&r, 401, "unauthorized");
    assert!(
        headers
            .iter()
            .any(|(k, v)| k.eq_ignore_ascii_case("www-authenticate") && v.starts_with("Bearer")),
        "{headers:?}"
    );
    refused(
        &call(&s, "POST", "/api/v1/jobs/x/cancel", None),
        401,
        "unauthorized",
    );
    refused(
        &call(&s, "DELETE", "/api/v1/bags/x", None),
        401,
        "unauthorized",
    );
    for path in [
        "/api/v1/jobs",
        "/api/v1/bags",
        "/api/v1/datasets",
        "/metrics",
        "/api/v1/events",
    ] {
        refused(&call(&s, "GET", path, None), 401, "unauthorized");
    }
    assert_eq!(call(&s, "GET", "/healthz", None).json()["status"], "ok");
    assert_eq!(call(&s, "GET", "/", None).status, 200);
    assert_eq!(call(&s, "GET", "/assets/js/api.js", None).status, 200);
    assert_eq!(call(&s, "GET", "/api/v1/openapi.json", None).status, 200);
    refused(
        &call(&s, "GET", "/api/v1/jobs", Some("llt_0000")),
        401,
        "invalid_token",
    );

    // A read token reads, and is refused every write with 403 (before the handler: an unknown
    // id is not a 404).
    let jobs = call(&s, "GET", "/api/v1/jobs", Some(&read));
    assert_eq!(jobs.status, 200);
    assert_eq!(jobs.json()["total"], 0);
    refused(
        &post_json(&s, "/api/v1/jobs", Some(&read), &json!({"bag": "x"})),
        403,
        "forbidden",
    );
    let (r, _) = reply(req(&s, "PUT", "/api/v1/bags", Some(&read)).send_bytes(b"not a bag"));
    refused(&r, 403, "forbidden");
    refused(
        &call(&s, "DELETE", "/api/v1/jobs/x", Some(&read)),
        403,
        "forbidden",
    );

    // An admin token uploads the real bag and queues a job; the read token follows it to the
    // end through the event stream and reads its results.
    let file = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let (up, _) = reply(req(&s, "PUT", "/api/v1/bags?name=dev", Some(&admin)).send_bytes(&file));
    assert_eq!(up.status, 201, "{}", String::from_utf8_lossy(&up.body));
    let bag_id = up.json()["id"].as_str().unwrap().to_string();
    assert_eq!(up.json()["size_bytes"], file.len() as u64);
    let events = req(&s, "GET", "/api/v1/events", Some(&read))
        .call()
        .unwrap();
    assert_eq!(events.header("content-type"), Some("text/event-stream"));
    let created = post_json(
        &s,
        "/api/v1/jobs",
        Some(&admin),
        &json!({"bag": bag_id, "config": {}}),
    );
    assert_eq!(
        created.status,
        201,
        "{}",
        String::from_utf8_lossy(&created.body)
    );
    let job = created.json()["id"].as_str().unwrap().to_string();
    let mut last = Value::Null;
    for line in BufReader::new(events.into_reader()).lines() {
        let line = line.unwrap();
        let Some(d) = line.strip_prefix("data:") else {
            continue;
        };
        let j: Value = serde_json::from_str(d.trim()).unwrap();
        if j["id"] == job.as_str() && j["state"] != "queued" && j["state"] != "running" {
            last = j;
            break;
        }
    }
    assert_eq!(last["state"], "succeeded", "{last}");
    let frames = call(
        &s,
        "GET",
        &format!("/api/v1/jobs/{job}/frames"),
        Some(&read),
    );
    assert_eq!(frames.status, 200);
    assert_eq!(frames.json()["frames"].as_array().unwrap().len(), 3);
    assert_eq!(
        call(
            &s,
            "GET",
            &format!("/api/v1/jobs/{job}/points.parquet"),
            Some(&read)
        )
        .status,
        200
    );

    // Review: a read token reads it and is refused an edit; an admin token's edit is recorded
    // under the token's name, whatever the body claims.
    let review = format!("/api/v1/jobs/{job}/review");
    assert_eq!(call(&s, "GET", &review, Some(&read)).json()["revision"], 0);
    let edit = json!({"revision": 0, "author": "somebody else",
        "edits": [{"frame": 0, "action": "mark_frame_reviewed"}]});
    refused(
        &post_json(&s, &review, Some(&read), &edit),
        403,
        "forbidden",
    );
    refused(&post_json(&s, &review, None, &edit), 401, "unauthorized");
    let r = post_json(&s, &review, Some(&admin), &edit);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["edits"][0]["author"], "ci uploads");

    // No CORS: a request from another origin gets no Access-Control-* header, preflight or not.
    let (r, headers) = reply(
        req(&s, "GET", "/api/v1/jobs", Some(&read))
            .set("origin", "https://elsewhere.example")
            .call(),
    );
    assert_eq!(r.status, 200);
    let (_, pre) = reply(
        req(&s, "OPTIONS", "/api/v1/jobs", None)
            .set("origin", "https://elsewhere.example")
            .set("access-control-request-method", "POST")
            .set("access-control-request-headers", "authorization")
            .call(),
    );
    for (k, v) in headers.iter().chain(&pre) {
        assert!(
            !k.to_ascii_lowercase().starts_with("access-control-"),
            "{k}: {v}"
        );
    }

    // `token list`: ids, scopes and names, never a secret; the database holds no token either
    // (its files, WAL included, are searched for the secrets' bytes).
    let list = String::from_utf8(token(&data, &["list"]).stdout).unwrap();
    for (id, scope, name) in [
        (&admin_id, "admin", "ci uploads"),
        (&read_id, "read", "grafana"),
    ] {
        let line = list
            .lines()
            .find(|l| l.starts_with(id.as_str()))
            .unwrap_or_else(|| panic!("{id} not listed:\n{list}"));
        assert!(line.contains(scope) && line.ends_with(name), "{line}");
    }
    for secret in [&admin, &read] {
        assert!(
            !list.contains(&secret[4..]),
            "token list shows a secret:\n{list}"
        );
        for e in std::fs::read_dir(&data).unwrap().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !name.starts_with("lidarlabel.db") {
                continue;
            }
            let bytes = std::fs::read(e.path()).unwrap();
            assert!(
                !bytes.windows(64).any(|w| w == &secret.as_bytes()[4..]),
                "{name} holds a token in plain text"
            );
        }
    }

    // Revoked from another process while the server runs: the very next request is refused,
    // and the other token still works.
    assert_eq!(call(&s, "GET", "/api/v1/bags", Some(&read)).status, 200);
    token(&data, &["revoke", &read_id]);
    refused(
        &call(&s, "GET", "/api/v1/bags", Some(&read)),
        401,
        "invalid_token",
    );
    assert_eq!(call(&s, "GET", "/api/v1/bags", Some(&admin)).status, 200);
    let list = String::from_utf8(token(&data, &["list"]).stdout).unwrap();
    let line = list.lines().find(|l| l.starts_with(&read_id)).unwrap();
    assert!(!line.contains(" - "), "revocation time not listed: {line}");
    let o = Command::new(common::bin())
        .args(["token", "revoke", "tok_nosuch", "--data"])
        .arg(&data)
        .envs(common::service::store_env(&data))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no token tok_nosuch"));
}

#[test]
fn public_read_opens_reads_only() {
    let dir = scratch("access-public-read");
    let data = dir.path().join("data");
    let (_, read) = create(&data, "read", "");
    let _ = create(&data, "admin", "");
    let s = serve(
        &data,
        &["--workers", "0", "--require-tokens", "--public-read"],
    );
    for path in ["/api/v1/jobs", "/api/v1/bags", "/metrics"] {
        assert_eq!(call(&s, "GET", path, None).status, 200, "{path}");
    }
    refused(
        &post_json(&s, "/api/v1/jobs", None, &json!({"bag": "x"})),
        401,
        "unauthorized",
    );
    refused(
        &post_json(
            &s,
            "/api/v1/datasets",
            Some(&read),
            &json!({"name": "x", "jobs": []}),
        ),
        403,
        "forbidden",
    );
}

/// Starts `serve` with `args` and returns the server once it listens, or its stderr when it
/// exits first.
fn try_serve(data: &Path, args: &[&str]) -> Result<Server, String> {
    let log = data.with_extension(format!("serve-{}.log", common::unique()));
    let mut child = Command::new(common::bin())
        .current_dir(common::root())
        .args(["serve", "--data", data.to_str().unwrap(), "--workers", "0"])
        .args(args)
        .envs(common::service::store_env(data))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            all.push_str(&line);
            all.push('\n');
            if let Some(rest) = line.split("listening on http://").nth(1) {
                let port = rest
                    .split_whitespace()
                    .next()
                    .unwrap()
                    .rsplit(':')
                    .next()
                    .unwrap();
                let _ = tx.send(Ok(port.to_string()));
            }
        }
        let _ = tx.send(Err(all));
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    match rx.recv_timeout(deadline - Instant::now()) {
        Ok(Ok(port)) => Ok(Server {
            proc: Proc { child, log },
            base: format!("http://127.0.0.1:{port}"),
            data: data.to_path_buf(),
        }),
        Ok(Err(stderr)) => {
            let st = child.wait().unwrap();
            assert!(!st.success(), "serve exited 0: {stderr}");
            Err(stderr)
        }
        Err(_) => {
            let _ = child.kill();
            panic!("serve neither listened nor exited");
        }
    }
}

#[test]
fn a_non_loopback_bind_needs_tokens_or_an_explicit_flag() {
    let dir = scratch("access-bind");
    let data = dir.path().join("data");
    let any = ["--listen", "0.0.0.0:0"];

    let err = match try_serve(&data, &any) {
        Err(e) => e,
        Ok(_) => panic!("serve on 0.0.0.0 without a token or --insecure-no-auth started"),
    };
    assert!(
        err.contains("API tokens are required")
            && err.contains("0.0.0.0:0")
            && err.contains("lidarlabel token create --scope admin")
            && err.contains("--insecure-no-auth"),
        "{err}"
    );

    // The explicit flag: open to anyone, and it says so.
    let s = try_serve(&data, &[&any[..], &["--insecure-no-auth"]].concat()).unwrap();
    let r = post_json(&s, "/api/v1/jobs", None, &json!({"bag": "bag_nosuch"}));
    assert_eq!(r.status, 404, "{}", String::from_utf8_lossy(&r.body));
    drop(s);
    let err = match try_serve(
        &data,
        &[&any[..], &["--insecure-no-auth", "--require-tokens"]].concat(),
    ) {
        Err(e) => e,
        Ok(_) => panic!("contradicting flags accepted"),
    };
    assert!(err.contains("contradict"), "{err}");

    // With an admin token in the database it starts, and tokens are on without being asked.
    let (_, admin) = create(&data, "admin", "");
    let s = try_serve(&data, &any).unwrap();
    refused(&call(&s, "GET", "/api/v1/jobs", None), 401, "unauthorized");
    refused(
        &post_json(&s, "/api/v1/jobs", None, &json!({"bag": "bag_nosuch"})),
        401,
        "unauthorized",
    );
    let r = post_json(
        &s,
        "/api/v1/jobs",
        Some(&admin),
        &json!({"bag": "bag_nosuch"}),
    );
    assert_eq!(r.status, 404, "{}", String::from_utf8_lossy(&r.body));
}

#[test]
fn loopback_default_needs_no_token() {
    let dir = scratch("access-default");
    let s = serve(&dir.path().join("data"), &["--workers", "0"]);
    assert_eq!(s.get("/api/v1/jobs").status, 200);
    let r = s.post_json("/api/v1/jobs", &json!({"bag": "bag_nosuch"}));
    assert_eq!(r.status, 404, "{}", String::from_utf8_lossy(&r.body));
}

/// The dashboard in real Chromium (tests/browser/token.mjs) against a server that requires
/// tokens: asked for one on the first 401, it sends it in the Authorization header on every
/// request, the event stream and the camera image included, and sets no cookie.
#[test]
fn the_dashboard_asks_for_a_token_and_sends_it_in_a_header() {
    let browser = common::root().join("tests/browser");
    assert!(
        browser.join("node_modules/playwright-core").exists(),
        "playwright-core is not installed in {}: run scripts/setup-browser.sh",
        browser.display()
    );
    let dir = scratch("access-dashboard");
    let data = dir.path().join("data");
    let (_, admin) = create(&data, "admin", "uploads");
    let (_, read) = create(&data, "read", "dashboard");
    let s = serve(&data, &["--workers", "1", "--require-tokens"]);
    let file = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let (up, _) = reply(req(&s, "PUT", "/api/v1/bags?name=dev", Some(&admin)).send_bytes(&file));
    assert_eq!(up.status, 201, "{}", String::from_utf8_lossy(&up.body));
    let created = post_json(
        &s,
        "/api/v1/jobs",
        Some(&admin),
        &json!({"bag": up.json()["id"], "config": {}}),
    );
    assert_eq!(created.status, 201);
    let job = created.json()["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let j = call(&s, "GET", &format!("/api/v1/jobs/{job}"), Some(&read)).json();
        if j["state"] == "succeeded" {
            break;
        }
        assert!(
            j["state"] == "queued" || j["state"] == "running",
            "job ended {j}"
        );
        assert!(Instant::now() < deadline, "job not done: {j}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let artefacts = common::root().join("target/dashboard-screenshots");
    let out = Command::new("node")
        .current_dir(common::root())
        .arg(browser.join("token.mjs"))
        .args([s.base.as_str(), artefacts.to_str().unwrap(), &read, &job])
        .output()
        .expect("run node tests/browser/token.mjs");
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let results: Value =
        serde_json::from_slice(&std::fs::read(artefacts.join("token-results.json")).unwrap())
            .unwrap();
    let checks = results["checks"].as_array().unwrap();
    assert!(checks.len() >= 12 && checks.iter().all(|c| c["ok"] == true));
    // And the job the read token could not delete is still there.
    assert_eq!(
        call(&s, "GET", &format!("/api/v1/jobs/{job}"), Some(&admin)).json()["state"],
        "succeeded"
    );
}
