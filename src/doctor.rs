//! `lidarlabel doctor`: what a run or the service would use here, found the way they find it
//! (ONNX Runtime, the default detector, the data directory, PostgreSQL and S3 settings), so a
//! user sees what is missing before the first job fails on it.

use std::path::Path;

use anyhow::Result;
use lidarlabel_server::job_db::Database;
use lidarlabel_server::settings::ServiceArgs;
use serde_json::{json, Value};

#[derive(clap::Args)]
pub struct DoctorArgs {
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
    /// The settings of `serve`/`worker` to check (the same flags, variables and file)
    #[command(flatten)]
    service: ServiceArgs,
}

/// `postgres://user:secret@host/db` with the password hidden.
fn without_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((creds, host)) if creds.contains(':') => {
            let user = creds.split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***@{host}")
        }
        _ => url.to_string(),
    }
}

fn data_dir_state(dir: &Path) -> String {
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => {
            if m.permissions().readonly() {
                "exists, read-only".into()
            } else {
                "exists".into()
            }
        }
        Ok(_) => "is not a directory".into(),
        Err(_) => "not there yet: serve creates it".into(),
    }
}

/// Runs the checks and prints them; fails when a run could not detect (no ONNX Runtime, or a
/// default model that does not load).
pub fn run(args: DoctorArgs) -> Result<()> {
    let settings = args.service.resolve()?;
    let mut problems = Vec::new();

    let ort = match lidarlabel_worker::init_runtime(settings.ort_lib.as_deref()) {
        Ok(_) => {
            let (at, info) = lidarlabel_worker::loaded_runtime().expect("just loaded");
            json!({"ok": true, "path": at.path, "found_by": at.how, "version": at.version, "build": info})
        }
        Err(e) => {
            problems.push(format!("ONNX Runtime: {e}"));
            json!({"ok": false, "error": e.to_string()})
        }
    };

    let model = match lidarlabel_worker::Models::new(
        settings.model.as_deref(),
        settings.models_dir.as_deref(),
    ) {
        Ok(m) => {
            let d = m.default_model();
            let others: Vec<String> = m
                .records()
                .into_iter()
                .map(|r| r.name)
                .filter(|n| *n != d.record.name)
                .collect();
            json!({
                "ok": true,
                "name": d.record.name,
                "sha256": d.record.sha256,
                "file": d.path,
                "embedded": d.path.is_none(),
                "others": others,
            })
        }
        Err(e) => {
            problems.push(format!("detector: {e}"));
            json!({"ok": false, "error": e.to_string()})
        }
    };

    let store = match &settings.database {
        Some(Database::Postgres(url)) => {
            json!({"kind": "postgres", "url": without_password(url)})
        }
        Some(Database::Sqlite(p)) => json!({"kind": "sqlite", "file": p}),
        None => json!({"kind": "sqlite", "file": settings.data_dir.join("lidarlabel.db")}),
    };
    let storage = match &settings.storage {
        Some(url) => {
            let env = |k: &str| std::env::var(k).ok();
            json!({
                "kind": "s3",
                "url": url,
                "endpoint": env("AWS_ENDPOINT_URL").or_else(|| env("AWS_ENDPOINT")),
                "region": env("AWS_REGION").or_else(|| env("AWS_DEFAULT_REGION")),
                "credentials": env("AWS_ACCESS_KEY_ID").is_some(),
            })
        }
        None => json!({"kind": "data directory"}),
    };
    let report = json!({
        "version": env!("CARGO_PKG_VERSION"),
        "onnx_runtime": ort,
        "default_model": model,
        "data_dir": {"path": settings.data_dir, "state": data_dir_state(&settings.data_dir)},
        "job_store": store,
        "storage": storage,
        "optimized_models": {"dir": lidarlabel_worker::optimized_models_dir()},
    });

    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    anyhow::ensure!(problems.is_empty(), "{}", problems.join("; "));
    Ok(())
}

fn s(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Null => "-".into(),
        v => v.to_string(),
    }
}

fn print_table(r: &Value) {
    println!("lidarlabel {}", s(&r["version"]));
    let o = &r["onnx_runtime"];
    if o["ok"] == true {
        println!(
            "ONNX Runtime    {} (found by {}{})",
            s(&o["path"]),
            s(&o["found_by"]),
            o["version"]
                .as_str()
                .map(|v| format!(", version {v}"))
                .unwrap_or_default()
        );
        println!("                {}", s(&o["build"]));
    } else {
        println!("ONNX Runtime    MISSING: {}", s(&o["error"]));
    }
    let m = &r["default_model"];
    if m["ok"] == true {
        let from = if m["embedded"] == true {
            "built in".to_string()
        } else {
            s(&m["file"])
        };
        println!(
            "default model   {} ({from}, sha256 {})",
            s(&m["name"]),
            s(&m["sha256"])
        );
        if let Some(o) = m["others"].as_array().filter(|o| !o.is_empty()) {
            let names: Vec<String> = o.iter().map(s).collect();
            println!("other models    {}", names.join(", "));
        }
    } else {
        println!("default model   UNREADABLE: {}", s(&m["error"]));
    }
    println!(
        "data directory  {} ({})",
        s(&r["data_dir"]["path"]),
        s(&r["data_dir"]["state"])
    );
    let j = &r["job_store"];
    match j["kind"].as_str() {
        Some("postgres") => println!("job store       PostgreSQL {}", s(&j["url"])),
        _ => println!("job store       SQLite {}", s(&j["file"])),
    }
    let st = &r["storage"];
    match st["kind"].as_str() {
        Some("s3") => println!(
            "storage         {} (endpoint {}, region {}, credentials {})",
            s(&st["url"]),
            s(&st["endpoint"]),
            s(&st["region"]),
            if st["credentials"] == true {
                "set"
            } else {
                "from the environment's defaults"
            }
        ),
        _ => println!("storage         the data directory"),
    }
    match r["optimized_models"]["dir"].as_str() {
        Some(d) => {
            println!("model cache     {d} (ONNX Runtime's optimised graphs, kept between runs)")
        }
        None => println!("model cache     none (LIDARLABEL_CACHE_DIR=off, or no HOME)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_hidden() {
        assert_eq!(
            without_password("postgres://u:secret@localhost:5432/db"),
            "postgres://u:***@localhost:5432/db"
        );
        assert_eq!(
            without_password("postgres://u@localhost/db"),
            "postgres://u@localhost/db"
        );
    }
}
