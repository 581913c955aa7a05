//! The stages' order, checked: a module imports only its own folder and the folders below it
//! (`LAYERS`), so there is no import circle between stages and no stage reaches up into the
//! run or the dataset. A `crate::` path in code (not in comments) is an import.

/// Bottom first. A top-level file is its own unit; `lib` (the crate root's re-exports and
/// `Error`) belongs to the run.
const LAYERS: &[&[&str]] = &[
    &["cputime", "num"],
    &["input"],
    &["calib"],
    &["config"],
    &["plan"],
    &["detect"],
    &["fusion"],
    &["track"],
    &["dataset"],
    &["run", "job_config", "lib"],
    &["export", "view", "eval"],
];

fn rank(unit: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&unit))
}

/// The unit a `crate::X` path names: a module, or a root re-export (`Config` is the
/// config's, the rest the run's).
fn unit_of_root(name: &str) -> &str {
    match name {
        "Config" => "config",
        n if n.starts_with(char::is_uppercase) => "lib",
        n => n,
    }
}

fn imports(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in code.lines() {
        let line = line.trim_start();
        if line.starts_with("//") {
            continue;
        }
        let mut rest = line;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let names: Vec<&str> = if let Some(group) = rest.strip_prefix('{') {
                let end = group.find('}').unwrap_or(group.len());
                group[..end]
                    .split(',')
                    .map(|s| s.trim().split("::").next().unwrap_or(""))
                    .collect()
            } else {
                vec![rest
                    .split(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .next()
                    .unwrap_or("")]
            };
            out.extend(
                names
                    .into_iter()
                    .filter(|n| !n.is_empty() && *n != "self")
                    .map(|n| unit_of_root(n).to_string()),
            );
        }
    }
    out
}

#[test]
fn every_stage_imports_only_itself_and_the_stages_below() {
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    let mut dirs = vec![src.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|e| e == "rs") {
                files.push(p);
            }
        }
    }
    let mut bad = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        if rel == std::path::Path::new("layers.rs") {
            continue;
        }
        let unit = match rel.components().count() {
            1 => rel.file_stem().unwrap().to_str().unwrap().to_string(),
            _ => rel
                .components()
                .next()
                .unwrap()
                .as_os_str()
                .to_str()
                .unwrap()
                .to_string(),
        };
        let Some(own) = rank(&unit) else {
            bad.push(format!(
                "{}: {unit} is in no layer of LAYERS",
                rel.display()
            ));
            continue;
        };
        for to in imports(&std::fs::read_to_string(f).unwrap()) {
            if to == unit {
                continue;
            }
            match rank(&to) {
                // The units of one layer may use each other (the run and its error).
                Some(r) if r <= own => {}
                Some(_) => bad.push(format!("{}: {unit} imports {to}", rel.display())),
                None => bad.push(format!(
                    "{}: imports crate::{to}, in no layer",
                    rel.display()
                )),
            }
        }
    }
    assert!(
        bad.is_empty(),
        "imports against the stages' order:\n{}",
        bad.join("\n")
    );
}
