//! The service, black box: the real binary on an ephemeral port, real SQLite files, real HTTP.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::Duration;

use common::service::{cli_dataset, same_dataset, serve, worker, Server};
use common::{bag, read_boxes, read_frames, scratch};
use serde_json::{json, Value};

/// The heavy tests share two cores: one at a time keeps their timing honest.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

const MIN: Duration = Duration::from_secs(60);

fn upload(s: &Server, file: &Path, name: &str) -> Value {
    let r = s.upload_file(file, name);
    assert!(
        r.status == 201 || r.status == 200,
        "{}: {}",
        r.status,
        String::from_utf8_lossy(&r.body)
    );
    r.json()
}

fn tar_of(dir: &Path, out: &Path, gzip: bool) -> PathBuf {
    let name = dir.file_name().unwrap().to_str().unwrap();
    let flag = if gzip { "-czf" } else { "-cf" };
    let st = std::process::Command::new("tar")
        .arg(flag)
        .arg(out)
        .arg("-C")
        .arg(dir.parent().unwrap())
        .arg(name)
        .status()
        .unwrap();
    assert!(st.success());
    out.to_path_buf()
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(files_under(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}

#[test]
fn upload_label_download_equals_the_cli() {
    let _g = serial();
    let dir = scratch("svc-e2e");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    assert_eq!(s.get("/healthz").json()["status"], "ok");

    // A bare .mcap, raw body.
    let mcap = bag("kitti_dev").join("kitti_dev.mcap");
    let r = s.upload_file(&mcap, "dev");
    assert_eq!(r.status, 201);
    let b = r.json();
    assert_eq!(b["format"], "mcap");
    assert_eq!(
        b["size_bytes"].as_u64().unwrap(),
        std::fs::metadata(&mcap).unwrap().len()
    );
    assert_eq!(b["sha256"].as_str().unwrap().len(), 64);
    let topics = b["topics"].as_array().unwrap();
    assert!(topics.iter().any(|t| t["name"] == "/kitti/velo/pointcloud"
        && t["type"] == "sensor_msgs/msg/PointCloud2"
        && t["count"] == 3));
    assert!((b["duration_s"].as_f64().unwrap() - 0.2069).abs() < 1e-6);
    // The same bytes again: the same bag.
    let again = s.upload_file(&mcap, "dev-again");
    assert_eq!(again.status, 200);
    assert_eq!(again.json()["id"], b["id"]);

    // The rosbag2 directory as .tar and .tar.gz.
    let tar = tar_of(
        &bag("kitti_dev_jpeg_zstd"),
        &dir.path().join("jz.tar"),
        false,
    );
    let bt = upload(&s, &tar, "jz");
    assert_eq!(bt["format"], "tar");
    assert!(bt["topics"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["type"] == "sensor_msgs/msg/CompressedImage"));
    let tgz = tar_of(&bag("kitti_dev"), &dir.path().join("dev.tar.gz"), true);
    let bz = upload(&s, &tgz, "dev-dir");
    assert_eq!(bz["format"], "tar.gz");
    assert_ne!(bz["id"], b["id"], "different bytes, different bag");
    assert_eq!(
        s.get("/api/v1/bags").json()["bags"]
            .as_array()
            .unwrap()
            .len(),
        3
    );

    let config = json!({"denoise": {"k": 3}});
    let jobs: Vec<(String, PathBuf)> = [
        (&b, bag("kitti_dev")),
        (&bt, bag("kitti_dev_jpeg_zstd")),
        (&bz, bag("kitti_dev")),
    ]
    .into_iter()
    .map(|(bg, path)| {
        (
            s.create_job(bg["id"].as_str().unwrap(), config.clone()),
            path,
        )
    })
    .collect();
    let queued = s.job(&jobs[0].0);
    assert!(matches!(
        queued["state"].as_str(),
        Some("queued" | "running" | "succeeded")
    ));
    for (id, path) in &jobs {
        let j = s.wait_final(id, MIN);
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 1);
        assert_eq!(j["progress"]["frames_done"], 3);
        assert_eq!(j["results"]["points"], 360269);
        assert!(j["frames_per_second"].as_f64().unwrap() > 0.0);
        assert!(j["stage_seconds"]["detect_s"].as_f64().unwrap() > 0.0);
        // ONNX Runtime's run apart from the work around it, and the larger of the two.
        let infer = j["stage_seconds"]["infer_s"].as_f64().unwrap();
        assert!(
            infer > j["stage_seconds"]["detect_s"].as_f64().unwrap(),
            "{j}"
        );
        let got = dir.path().join(format!("got-{id}"));
        s.download_dataset(id, &got);
        let want = dir.path().join(format!("want-{id}"));
        cli_dataset(path, &config, &want);
        same_dataset(&got, &want);

        // The queryable results agree with the files.
        let frames = s.get(&format!("/api/v1/jobs/{id}/frames")).json();
        let files = read_frames(&got);
        let fr = frames["frames"].as_array().unwrap();
        assert_eq!(fr.len(), 3);
        for (f, row) in fr.iter().zip(&files) {
            assert_eq!(f["num_points"].as_u64().unwrap() as u32, row.2);
            assert_eq!(f["num_labelled"].as_u64().unwrap() as u32, row.3);
            assert_eq!(f["cameras"], json!(["camera_color_left"]));
        }
        let boxes = read_boxes(&got);
        for f in 0..3 {
            let one = s.get(&format!("/api/v1/jobs/{id}/frames/{f}")).json();
            let want: Vec<_> = boxes.iter().filter(|b| b.frame == f).collect();
            let got_boxes = one["boxes"].as_array().unwrap();
            assert_eq!(got_boxes.len(), want.len());
            for (g, w) in got_boxes.iter().zip(want) {
                assert_eq!(g["label"], w.label.as_str());
                assert_eq!(g["num_points"].as_u64().unwrap() as u32, w.num_points);
                assert!((g["x"].as_f64().unwrap() - w.xyz[0] as f64).abs() < 1e-5);
            }
        }
        assert_eq!(s.get(&format!("/api/v1/jobs/{id}/frames/9")).status, 404);
        // The review queue: every box of the job, lowest quality first, as boxes.parquet
        // has them; a quality cap and a limit cut it.
        let quality = common::read_quality(&got);
        let q = s.get(&format!("/api/v1/jobs/{id}/boxes?limit=1000")).json();
        let listed = q["boxes"].as_array().unwrap();
        assert_eq!(q["total"].as_u64().unwrap() as usize, quality.len());
        assert_eq!(listed.len(), quality.len());
        let mut want: Vec<f32> = quality.values().map(|v| v.0).collect();
        want.sort_by(f32::total_cmp);
        for (b, w) in listed.iter().zip(&want) {
            let key = (
                b["frame"].as_u64().unwrap() as u32,
                b["instance"].as_u64().unwrap() as u32,
            );
            assert_eq!(b["quality"].as_f64().unwrap() as f32, quality[&key].0);
            assert_eq!(b["flags"], quality[&key].1.as_str());
            assert_eq!(
                b["quality"].as_f64().unwrap() as f32,
                *w,
                "in ascending order"
            );
        }
        let cut = (want[0] + want[want.len() - 1]) / 2.0;
        let under = want.iter().filter(|v| **v as f64 <= cut as f64).count();
        let q = s
            .get(&format!(
                "/api/v1/jobs/{id}/boxes?max_quality={cut}&limit=1"
            ))
            .json();
        assert_eq!(q["total"].as_u64().unwrap() as usize, under);
        assert_eq!(q["boxes"].as_array().unwrap().len(), 1.min(under));
        for bad in ["max_quality=2", "limit=0", "limit=1001"] {
            let r = s.get(&format!("/api/v1/jobs/{id}/boxes?{bad}"));
            assert_eq!(r.status, 400, "{bad}");
            assert!(r.json()["error"]["message"]
                .as_str()
                .unwrap()
                .contains(bad.split('=').next().unwrap()));
        }
        let summary = s.get(&format!("/api/v1/jobs/{id}/summary.json")).json();
        assert_eq!(summary["config"]["denoise"]["k"], 3);
    }
    // Listing, filtering, paging.
    let all = s.get("/api/v1/jobs?state=succeeded&limit=2").json();
    assert_eq!(all["total"], 3);
    assert_eq!(all["jobs"].as_array().unwrap().len(), 2);
    assert_eq!(s.get("/api/v1/jobs?state=failed").json()["total"], 0);
    assert_eq!(s.get("/api/v1/jobs?state=bogus").status, 400);

    // Metrics count what happened.
    let m = String::from_utf8(s.get("/metrics").body).unwrap();
    assert!(m.contains("lidarlabel_jobs{state=\"succeeded\"} 3"), "{m}");
    assert!(m.contains("lidarlabel_frames_processed_total 9"), "{m}");
    assert!(
        m.contains("lidarlabel_stage_latency_ms_count{stage=\"detect\"} 9"),
        "{m}"
    );
    assert!(m.contains("lidarlabel_upload_bytes_total "));

    // A bag a finished job uses is refused (the job named); a job can be deleted, and then
    // its bag.
    let r = s.delete(&format!("/api/v1/bags/{}", bz["id"].as_str().unwrap()));
    assert_eq!(r.status, 409);
    assert!(
        r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains(jobs[2].0.as_str()),
        "{}",
        String::from_utf8_lossy(&r.body)
    );
    assert_eq!(s.delete(&format!("/api/v1/jobs/{}", jobs[2].0)).status, 204);
    assert_eq!(s.get(&format!("/api/v1/jobs/{}", jobs[2].0)).status, 404);
    assert_eq!(
        s.delete(&format!("/api/v1/bags/{}", bz["id"].as_str().unwrap()))
            .status,
        204
    );
    assert!(!s
        .data
        .join("bags")
        .join(bz["id"].as_str().unwrap())
        .exists());
    assert!(!s.data.join("jobs").join(&jobs[2].0).exists());
}

#[test]
fn a_killed_worker_s_job_is_finished_by_another_and_equals_an_uninterrupted_run() {
    let _g = serial();
    let dir = scratch("svc-kill");
    let data = dir.path().join("data");
    let s = serve(
        &data,
        &[
            "--workers",
            "0",
            "--lease-secs",
            "2",
            "--heartbeat-secs",
            "0.3",
        ],
    );
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let config = json!({"threads": 1});
    let id = s.create_job(b["id"].as_str().unwrap(), config.clone());
    let mut w1 = worker(
        &data,
        &[
            "--workers",
            "1",
            "--lease-secs",
            "2",
            "--heartbeat-secs",
            "0.3",
        ],
    );
    s.wait_for(&id, MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 3
    });
    w1.kill9();
    let mid = s.job(&id);
    assert_eq!(mid["state"], "running", "{mid}");
    assert!(
        mid["progress"]["frames_done"].as_i64().unwrap() < 20,
        "killed mid-job: {mid}"
    );
    let _w2 = worker(
        &data,
        &[
            "--workers",
            "1",
            "--lease-secs",
            "2",
            "--heartbeat-secs",
            "0.3",
        ],
    );
    let j = s.wait_final(&id, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2);
    let got = dir.path().join("got");
    s.download_dataset(&id, &got);
    let want = dir.path().join("want");
    cli_dataset(&bag("kitti_raw_seq20"), &config, &want);
    same_dataset(&got, &want);
    // Only the finishing attempt's files remain.
    let attempts: Vec<String> = std::fs::read_dir(data.join("jobs").join(&id))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(attempts, vec!["attempt-2".to_string()]);
}

#[test]
fn a_bag_in_three_parts_on_three_workers_equals_a_whole_run() {
    let _g = serial();
    let dir = scratch("svc-split");
    let data = dir.path().join("data");
    let s = serve(&data, &["--workers", "0"]);
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let bag_id = b["id"].as_str().unwrap();
    let size = b["size_bytes"].as_u64().unwrap();
    for bad in [0, 65] {
        let r = s.post_json("/api/v1/jobs", &json!({"bag": bag_id, "parts": bad}));
        assert_eq!(r.status, 422, "parts {bad}");
        assert!(r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("parts"));
    }
    let workers: Vec<_> = (0..3).map(|_| worker(&data, &["--workers", "1"])).collect();
    let config = json!({"threads": 1});
    let r = s.post_json(
        "/api/v1/jobs",
        &json!({"bag": bag_id, "config": config, "parts": 3}),
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["parts"], 3);
    let id = r.json()["id"].as_str().unwrap().to_string();
    let j = s.wait_final(&id, 3 * MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["results"]["frames"], 20);
    assert_eq!(j["progress"]["frames_done"], 20);

    // Cut at sweeps 6 and 13, each part done once, by at least two of the three workers.
    let p = s.get(&format!("/api/v1/jobs/{id}/parts")).json();
    eprintln!("parts of {id}: {p}");
    assert_eq!(p["parts"], 3, "{p}");
    let items = p["items"].as_array().unwrap();
    let first: Vec<i64> = items
        .iter()
        .map(|i| i["first_frame"].as_i64().unwrap())
        .collect();
    assert_eq!(first, [0, 6, 13]);
    let done: Vec<i64> = items
        .iter()
        .map(|i| i["frames_done"].as_i64().unwrap())
        .collect();
    assert_eq!(done, [6, 7, 7]);
    for i in items {
        assert_eq!(i["state"], "succeeded", "{p}");
        assert_eq!(i["attempts"], 1, "{p}");
    }
    let by: std::collections::BTreeSet<&str> = items
        .iter()
        .map(|i| i["worker"].as_str().unwrap())
        .collect();
    assert!(by.len() >= 2, "one worker did every part: {p}");
    if std::env::var_os("LIDARLABEL_TEST_S3").is_some() {
        // Each part fetched its window of the bag, not the bag: at most 45 % of it; the cut
        // read the indexes and the calibration's chunks.
        for i in items {
            let n = i["fetched_bytes"].as_u64().unwrap();
            assert!(
                n > 0 && n * 100 < size * 45,
                "part fetched {n} of {size}: {p}"
            );
        }
        let cut = p["split_fetched_bytes"].as_u64().unwrap();
        assert!(cut * 100 < size * 12, "the cut fetched {cut} of {size}");
    } else {
        assert!(items.iter().all(|i| i["fetched_bytes"].is_null()), "{p}");
    }

    let frames = s.get(&format!("/api/v1/jobs/{id}/frames")).json();
    let numbers: Vec<i64> = frames["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame"].as_i64().unwrap())
        .collect();
    assert_eq!(numbers, (0..20).collect::<Vec<i64>>());
    let got = dir.path().join("got");
    s.download_dataset(&id, &got);
    let want = dir.path().join("want");
    cli_dataset(&bag("kitti_raw_seq20"), &config, &want);
    same_dataset(&got, &want);
    // The parts' datasets are gone once the job is assembled (right after the commit).
    let left = || -> Vec<String> {
        std::fs::read_dir(data.join("jobs").join(&id))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect()
    };
    let deadline = std::time::Instant::now() + MIN;
    while left() != ["attempt-2"] && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    assert_eq!(
        left(),
        ["attempt-2"],
        "the cut was attempt 1, the assembly 2"
    );

    // A bag that cannot be cut (a ROS 1 bag: no MCAP message indexes) is labelled whole.
    let ros1 = upload(&s, &bag("kitti_dev_ros1.bag"), "ros1");
    let r = s.post_json(
        "/api/v1/jobs",
        &json!({"bag": ros1["id"], "config": config, "parts": 3}),
    );
    let id = r.json()["id"].as_str().unwrap().to_string();
    let j = s.wait_final(&id, 3 * MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["parts"], 1, "{j}");
    assert_eq!(j["attempts"], 1, "{j}");
    assert_eq!(j["results"]["points"], 360269);
    let p = s.get(&format!("/api/v1/jobs/{id}/parts")).json();
    assert_eq!(p["items"].as_array().unwrap().len(), 0, "{p}");
    for mut w in workers {
        assert!(w.term().success());
    }
}

#[test]
fn three_workers_eight_jobs_each_done_exactly_once() {
    let _g = serial();
    let dir = scratch("svc-many");
    let data = dir.path().join("data");
    let s = serve(&data, &["--workers", "0"]);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let ids: Vec<String> = (0..8)
        .map(|i| {
            s.create_job(
                b["id"].as_str().unwrap(),
                json!({"threads": 1, "denoise": {"k": 2 + i % 3}}),
            )
        })
        .collect();
    let workers: Vec<_> = (0..3).map(|_| worker(&data, &["--workers", "1"])).collect();
    for id in &ids {
        let j = s.wait_final(id, 3 * MIN);
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 1, "run once: {j}");
        assert_eq!(j["results"]["points"], 360269);
        let attempts = std::fs::read_dir(data.join("jobs").join(id))
            .unwrap()
            .count();
        assert_eq!(attempts, 1);
    }
    // Every worker process took part or at least stayed healthy; none died.
    for mut w in workers {
        assert!(
            w.child.try_wait().unwrap().is_none(),
            "a worker exited: {}",
            std::fs::read_to_string(&w.log).unwrap_or_default()
        );
        let st = w.term();
        assert!(st.success(), "worker exit on SIGTERM: {st:?}");
    }
    let logs: usize = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains("worker-")
        })
        .count();
    assert_eq!(logs, 3);
    assert_eq!(s.get("/api/v1/jobs?state=succeeded").json()["total"], 8);
}

#[test]
fn bad_uploads_and_configs_are_4xx_and_leave_nothing() {
    let _g = serial();
    let dir = scratch("svc-bad");
    let data = dir.path().join("data");
    let s = serve(&data, &["--workers", "0", "--max-upload-bytes", "20000000"]);
    let check = |r: common::service::Reply, status: u16, code: &str| {
        assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
        let e = r.json();
        assert_eq!(e["error"]["code"], code, "{e}");
        assert!(!e["error"]["message"].as_str().unwrap().is_empty());
    };
    check(s.put_bytes("/api/v1/bags", b""), 400, "empty_body");
    let mut x = 99u64;
    let random: Vec<u8> = (0..200_000)
        .map(|_| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            (x >> 56) as u8
        })
        .collect();
    check(s.put_bytes("/api/v1/bags", &random), 415, "unknown_format");
    let dev = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let cut = s.put_bytes("/api/v1/bags", &dev[..dev.len() / 2]);
    let said = cut.json()["error"]["message"].as_str().unwrap().to_string();
    check(cut, 422, "invalid_bag");
    // Truncated, where it ends, and no path of the server's.
    assert!(
        said.contains("truncated") && said.contains(&format!("ends at byte {}", dev.len() / 2)),
        "{said}"
    );
    assert!(
        !said.contains(data.to_str().unwrap()) && !said.contains("/tmp"),
        "{said}"
    );
    let seq = std::fs::read(bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap")).unwrap();
    check(s.put_bytes("/api/v1/bags", &seq), 413, "too_large");

    // Archives with a path escaping the bag, and with a symlink.
    let evil = dir.path().join("evil");
    std::fs::create_dir_all(evil.join("bag")).unwrap();
    std::fs::copy(
        bag("kitti_dev").join("kitti_dev.mcap"),
        evil.join("bag/kitti_dev.mcap"),
    )
    .unwrap();
    std::fs::write(evil.join("outside.txt"), "x").unwrap();
    let dotdot = dir.path().join("dotdot.tar");
    // -P keeps the "../" that tar would otherwise strip.
    let st = std::process::Command::new("tar")
        .args([
            "-P",
            "-cf",
            dotdot.to_str().unwrap(),
            "-C",
            evil.join("bag").to_str().unwrap(),
            "kitti_dev.mcap",
            "../outside.txt",
        ])
        .status()
        .unwrap();
    assert!(st.success());
    check(s.upload_file(&dotdot, "evil"), 422, "invalid_archive");
    std::os::unix::fs::symlink("/etc/passwd", evil.join("bag/link")).unwrap();
    let link = dir.path().join("link.tar");
    let st = std::process::Command::new("tar")
        .args([
            "-cf",
            link.to_str().unwrap(),
            "-C",
            evil.to_str().unwrap(),
            "bag",
        ])
        .status()
        .unwrap();
    assert!(st.success());
    check(s.upload_file(&link, "link"), 422, "invalid_archive");
    // A tar without a bag.
    let nobag = dir.path().join("nobag.tar");
    let st = std::process::Command::new("tar")
        .args([
            "-cf",
            nobag.to_str().unwrap(),
            "-C",
            evil.to_str().unwrap(),
            "outside.txt",
        ])
        .status()
        .unwrap();
    assert!(st.success());
    check(s.upload_file(&nobag, "nobag"), 422, "invalid_archive");

    // Nothing stored, nothing left in the data directory.
    assert_eq!(s.get("/api/v1/bags").json()["bags"], json!([]));
    let left: Vec<PathBuf> = files_under(&data.join("tmp"))
        .into_iter()
        .chain(files_under(&data.join("bags")))
        .collect();
    assert!(left.is_empty(), "left on disk: {left:?}");

    // Job requests.
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let bid = b["id"].as_str().unwrap();
    let r = s.post_json(
        "/api/v1/jobs",
        &json!({"bag": bid, "config": {"detector": {"score_treshold": 0.5}}}),
    );
    check(r, 422, "invalid_config");
    let r = s
        .post_json(
            "/api/v1/jobs",
            &json!({"bag": bid, "config": {"detector": {"score_treshold": 0.5}}}),
        )
        .json();
    assert_eq!(r["error"]["field"], "/detector/score_treshold");
    let r = s
        .post_json(
            "/api/v1/jobs",
            &json!({"bag": bid, "config": {"sync": {"tolerance_ms": -1}}}),
        )
        .json();
    assert_eq!(r["error"]["field"], "/sync/tolerance_ms");
    let r = s
        .post_json(
            "/api/v1/jobs",
            &json!({"bag": bid, "config": {"denoise": {"method": "magic"}}}),
        )
        .json();
    assert_eq!(r["error"]["field"], "/denoise/method");
    let r = s
        .post_json(
            "/api/v1/jobs",
            &json!({"bag": bid, "config": {"detections": {"kitti_label2": "/etc"}}}),
        )
        .json();
    assert_eq!(
        r["error"]["field"], "/detections/kitti_label2",
        "server files are not for remote clients: {r}"
    );
    check(
        s.post_json("/api/v1/jobs", &json!({"bag": "bag_missing", "config": {}})),
        404,
        "not_found",
    );
    check(
        s.post_json("/api/v1/jobs", &json!({"bag": bid, "confg": {}})),
        422,
        "invalid_request",
    );
    assert_eq!(
        s.get("/api/v1/jobs").json()["total"],
        0,
        "no job was created"
    );
    check(s.get("/api/v1/jobs/job_nope"), 404, "not_found");
    check(s.get("/api/v1/bags/bag_nope"), 404, "not_found");

    // A queued job holds its bag; results of an unfinished job are refused.
    let id = s.create_job(bid, json!({}));
    check(s.delete(&format!("/api/v1/bags/{bid}")), 409, "conflict");
    check(
        s.get(&format!("/api/v1/jobs/{id}/points.parquet")),
        409,
        "not_finished",
    );
    check(
        s.get(&format!("/api/v1/jobs/{id}/secrets.txt")),
        404,
        "not_found",
    );
    let c = s.post(&format!("/api/v1/jobs/{id}/cancel")).json();
    assert_eq!(c["state"], "canceled");
    check(
        s.post(&format!("/api/v1/jobs/{id}/cancel")),
        409,
        "conflict",
    );
    let r = s.post(&format!("/api/v1/jobs/{id}/retry")).json();
    assert_eq!(r["state"], "queued");
}

/// The SHA-256 of a file as `sha256sum` prints it.
fn sha256sum(path: &Path) -> String {
    let o = Command::new("sha256sum").arg(path).output().unwrap();
    assert!(o.status.success());
    String::from_utf8(o.stdout).unwrap()[..64].to_string()
}

#[test]
fn job_configs_name_detectors_never_server_files() {
    let _g = serial();
    let dir = scratch("svc-detectors");
    // The operator's models directory: the shared model once more, under another name.
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let nano = common::shared().join("models/yolox_nano.onnx");
    std::os::unix::fs::symlink(&nano, models.join("nano_copy.onnx")).unwrap();
    let s = serve(
        &dir.path().join("data"),
        &["--workers", "1", "--models", models.to_str().unwrap()],
    );
    let offered = s.get("/api/v1/detectors").json();
    let sha = sha256sum(&nano);
    assert_eq!(
        offered,
        json!({"detectors": [
            {"name": "nano_copy", "sha256": sha},
            {"name": "yolox_nano", "sha256": sha},
        ]})
    );
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let bid = b["id"].as_str().unwrap();
    // A server file, by any field, is refused with the field named; so is a name no
    // worker offers.
    for (config, field, says) in [
        (
            json!({"detector": {"class_names": "/etc/passwd"}}),
            "/detector/class_names",
            "names no server file",
        ),
        (
            json!({"detector": {"model": "/etc/hostname"}}),
            "/detector/model",
            "not a detector name",
        ),
        (
            json!({"detector": {"model": "../models/nano_copy"}}),
            "/detector/model",
            "not a detector name",
        ),
        (
            json!({"detector": {"model": "yolov3"}}),
            "/detector/model",
            "no worker offers a detector named 'yolov3'",
        ),
        (
            json!({"calibration": {"files": [{"path": "/etc/passwd"}]}}),
            "/calibration/files",
            "names no server file",
        ),
        (
            json!({"detections": {"file": "/etc/passwd"}}),
            "/detections/file",
            "names no server file",
        ),
        // Topics the bag does not have, or of another type, at the door: the bag's listed.
        (
            json!({"lidar": "/velodyne_points"}),
            "/lidar",
            "the bag has no topic '/velodyne_points' (its PointCloud2 topics: /kitti/velo/pointcloud)",
        ),
        (
            json!({"cameras": ["/kitti/velo/pointcloud"]}),
            "/cameras/0",
            "PointCloud2, not image (its image topics: /kitti/camera_color_left/image_raw)",
        ),
        (
            json!({"calibration": {"cameras": [{"topic": "/cam_left/image_raw", "width": 1242,
                "height": 375, "K": [721.5, 0.0, 609.6, 0.0, 721.5, 172.9, 0.0, 0.0, 1.0]}]}}),
            "/calibration/cameras/0/topic",
            "the bag has no topic '/cam_left/image_raw' (its image topics: /kitti/camera_color_left/image_raw)",
        ),
        (
            json!({"camera_options": {"/cam_left/image_raw": {"mode": "rectified"}}}),
            "/camera_options/~1cam_left~1image_raw",
            "the bag has no topic '/cam_left/image_raw'",
        ),
    ] {
        let r = s.post_json("/api/v1/jobs", &json!({"bag": bid, "config": config}));
        assert_eq!(
            r.status,
            422,
            "{config}: {}",
            String::from_utf8_lossy(&r.body)
        );
        let e = &r.json()["error"];
        assert_eq!(e["field"], field, "{config}: {e}");
        assert!(
            e["message"].as_str().unwrap().contains(says),
            "{config}: {e}"
        );
    }
    assert_eq!(
        s.get("/api/v1/jobs").json()["total"],
        0,
        "nothing was queued"
    );

    // By name: the job runs the worker's file of that name and records the name and hash,
    // never a path of the worker.
    let id = s.create_job(bid, json!({"detector": {"model": "nano_copy"}}));
    let j = s.wait_final(&id, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(s.job(&id)["config"]["detector"]["model"], "nano_copy");
    let text = String::from_utf8(s.get(&format!("/api/v1/jobs/{id}/summary.json")).body).unwrap();
    let summary: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        summary["model"],
        json!({"name": "nano_copy", "sha256": sha})
    );
    assert_eq!(summary["config"]["detector"]["model"], "nano_copy");
    assert!(summary["detections_source"]
        .as_str()
        .unwrap()
        .starts_with(&format!("detector: nano_copy (sha256 {sha}")));
    assert!(!text.contains(".onnx"), "{text}");
    let got = dir.path().join("got");
    s.download_dataset(&id, &got);
    // The same labels as the CLI's run of the same model.
    let want = dir.path().join("want");
    cli_dataset(&bag("kitti_dev"), &json!({}), &want);
    same_dataset(&got, &want);
    for f in ["points.parquet", "boxes.parquet", "frames.parquet"] {
        let file = std::fs::File::open(got.join(f)).unwrap();
        let reader = parquet::file::reader::SerializedFileReader::new(file).unwrap();
        use parquet::file::reader::FileReader;
        let kv = reader
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .unwrap()
            .clone();
        let config = kv.iter().find(|k| k.key == "config").unwrap();
        let config = config.value.as_deref().unwrap();
        assert!(config.contains("\"model\":\"nano_copy\""), "{f}: {config}");
        assert!(!config.contains(".onnx"), "{f}: {config}");
    }
}

/// Workers with different models share one queue: a job naming a detector that one worker
/// offers waits for that worker, and the others take the jobs they can run instead of
/// failing it.
#[test]
fn a_worker_claims_only_jobs_of_a_detector_it_offers() {
    let _g = serial();
    let dir = scratch("svc-offered");
    let data = dir.path().join("data");
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let nano = common::shared().join("models/yolox_nano.onnx");
    std::os::unix::fs::symlink(&nano, models.join("nano_copy.onnx")).unwrap();
    // The server's worker offers only the default model.
    let s = serve(&data, &["--workers", "1"]);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let bid = b["id"].as_str().unwrap();
    let names = |s: &Server| -> Vec<String> {
        s.get("/api/v1/detectors").json()["detectors"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["name"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names(&s), ["yolox_nano"]);
    // A worker process with the operator's models registers nano_copy, then stops.
    let worker_args = ["--workers", "1", "--models", models.to_str().unwrap()];
    let mut other = worker(&data, &worker_args);
    let t0 = std::time::Instant::now();
    while !names(&s).contains(&"nano_copy".to_string()) {
        assert!(t0.elapsed() < MIN, "the worker never registered nano_copy");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(other.term().success());

    // The older job names nano_copy; the server's worker leaves it and runs the newer one.
    let named = s.create_job(bid, json!({"detector": {"model": "nano_copy"}}));
    let plain = s.create_job(bid, json!({"threads": 1}));
    let j = s.wait_final(&plain, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    let j = s.job(&named);
    assert_eq!(j["state"], "queued", "{j}");
    assert_eq!(j["attempts"], 0, "{j}");
    // The worker that has the model comes back and runs it.
    let _other = worker(&data, &worker_args);
    let j = s.wait_final(&named, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    let summary = s.get(&format!("/api/v1/jobs/{named}/summary.json")).json();
    assert_eq!(summary["model"]["name"], "nano_copy");
}

#[test]
fn cancel_stops_a_running_job_between_frames_and_retry_reruns_it() {
    let _g = serial();
    let dir = scratch("svc-cancel");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let id = s.create_job(b["id"].as_str().unwrap(), json!({"threads": 1}));
    s.wait_for(&id, MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 2
    });
    let c = s.post(&format!("/api/v1/jobs/{id}/cancel")).json();
    assert_eq!(c["cancel_requested"], true);
    let j = s.wait_final(&id, MIN);
    assert_eq!(j["state"], "canceled", "{j}");
    assert!(
        j["progress"]["frames_done"].as_i64().unwrap() < 20,
        "stopped early: {j}"
    );
    let r = s.post(&format!("/api/v1/jobs/{id}/retry")).json();
    assert_eq!(r["state"], "queued");
    let j = s.wait_final(&id, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["progress"]["frames_done"], 20);
}

#[test]
fn a_restarted_server_loses_nothing() {
    let _g = serial();
    let dir = scratch("svc-restart");
    let data = dir.path().join("data");
    let args = [
        "--workers",
        "1",
        "--lease-secs",
        "2",
        "--heartbeat-secs",
        "0.3",
    ];
    let mut s = serve(&data, &args);
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let ids: Vec<String> = (0..3)
        .map(|_| s.create_job(b["id"].as_str().unwrap(), json!({"threads": 1})))
        .collect();
    s.wait_for(&ids[0], MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 2
    });
    s.proc.kill9();
    let s = serve(&data, &args);
    assert_eq!(
        s.get("/api/v1/bags").json()["bags"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    for id in &ids {
        let j = s.wait_final(id, 2 * MIN);
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    assert_eq!(
        s.job(&ids[0])["attempts"],
        2,
        "the interrupted job ran again"
    );
    assert_eq!(s.job(&ids[2])["attempts"], 1);
}

#[test]
fn sigterm_hands_the_running_job_back() {
    let _g = serial();
    let dir = scratch("svc-term");
    let data = dir.path().join("data");
    let s = serve(&data, &["--workers", "0"]);
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let id = s.create_job(b["id"].as_str().unwrap(), json!({"threads": 1}));
    let mut w = worker(&data, &["--workers", "1"]);
    s.wait_for(&id, MIN, |j| {
        j["progress"]["frames_done"].as_i64().unwrap_or(0) >= 2
    });
    let st = w.term();
    assert!(st.success(), "{st:?}");
    let j = s.job(&id);
    assert_eq!(j["state"], "queued", "handed back at once: {j}");
    assert_eq!(
        j["attempts"], 0,
        "a handed-back job is not a failed attempt"
    );
    let _w = worker(&data, &["--workers", "1"]);
    assert_eq!(s.wait_final(&id, MIN)["state"], "succeeded");
}

#[test]
fn events_stream_job_progress_and_openapi_matches_the_routes() {
    let _g = serial();
    let dir = scratch("svc-events");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let resp = ureq::get(&s.url("/api/v1/events")).call().unwrap();
    assert_eq!(resp.header("content-type"), Some("text/event-stream"));
    let reader = std::io::BufReader::new(resp.into_reader());
    let id = s.create_job(b["id"].as_str().unwrap(), json!({}));
    let mut states = Vec::new();
    let mut progress = Vec::new();
    use std::io::BufRead;
    for line in reader.lines() {
        let line = line.unwrap();
        let Some(data) = line.strip_prefix("data:") else {
            continue;
        };
        let j: Value = serde_json::from_str(data.trim()).unwrap();
        if j["id"] != id.as_str() {
            continue;
        }
        states.push(j["state"].as_str().unwrap().to_string());
        progress.push(j["progress"]["frames_done"].as_i64().unwrap());
        if j["state"] == "succeeded" {
            break;
        }
    }
    assert_eq!(states.first().map(String::as_str), Some("queued"));
    assert_eq!(states.last().map(String::as_str), Some("succeeded"));
    assert!(states.iter().any(|s| s == "running"), "{states:?}");
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
    assert_eq!(*progress.last().unwrap(), 3);

    // Every documented operation is routed (a route miss is an empty 404 or a 405), and the
    // checked-in description is the one served.
    let api = s.get("/api/v1/openapi.json").json();
    let mut n = 0;
    for (path, ops) in api["paths"].as_object().unwrap() {
        let url = path
            .replace("{id}", "x")
            .replace("{frame}", "0")
            .replace("{file}", "points.parquet");
        for method in ops.as_object().unwrap().keys() {
            let r = match method.as_str() {
                "get" if path.ends_with("/events") => continue,
                "get" => s.get(&url),
                "delete" => s.delete(&url),
                "post" if path == "/api/v1/bags" => s.put_bytes(&url, b""),
                "post" => s.post(&url),
                "put" => s.put_bytes(&url, b""),
                m => panic!("undocumented method {m}"),
            };
            assert_ne!(r.status, 405, "{method} {path}");
            assert!(
                !(r.status == 404 && r.body.is_empty()),
                "{method} {path} is not routed"
            );
            n += 1;
        }
    }
    assert!(n >= 14, "{n} operations");
    let checked_in: Value = serde_json::from_str(
        &std::fs::read_to_string(common::root().join("schemas/openapi.json")).unwrap(),
    )
    .unwrap();
    if checked_in != api {
        std::fs::write(
            common::root().join("target/openapi.json"),
            serde_json::to_string_pretty(&api).unwrap(),
        )
        .unwrap();
        panic!("schemas/openapi.json is out of date: the served one is in target/openapi.json");
    }
}

#[test]
fn multipart_upload_as_the_dashboard_sends_it() {
    let _g = serial();
    let dir = scratch("svc-multipart");
    let s = serve(&dir.path().join("data"), &["--workers", "0"]);
    let file = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let boundary = "----lidarlabel-test-boundary";
    let mut body = Vec::new();
    body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"drive.mcap\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
    body.extend_from_slice(&file);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    let r = ureq::post(&s.url("/api/v1/bags"))
        .set(
            "content-type",
            &format!("multipart/form-data; boundary={boundary}"),
        )
        .send_bytes(&body)
        .unwrap();
    assert_eq!(r.status(), 201);
    let b: Value = serde_json::from_reader(r.into_reader()).unwrap();
    assert_eq!(b["name"], "drive.mcap");
    assert_eq!(b["size_bytes"].as_u64().unwrap(), file.len() as u64);
    // The same bytes as a raw body are the same bag.
    assert_eq!(
        s.upload_file(&bag("kitti_dev").join("kitti_dev.mcap"), "raw")
            .json()["id"],
        b["id"]
    );
}

#[test]
fn datasets_of_finished_jobs_export_as_streamed_tars() {
    let _g = serial();
    let dir = scratch("svc-datasets");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let bid = b["id"].as_str().unwrap();
    let jobs: Vec<String> = (0..2)
        .map(|i| s.create_job(bid, json!({"denoise": {"k": 2 + i}})))
        .collect();
    for j in &jobs {
        assert_eq!(s.wait_final(j, MIN)["state"], "succeeded");
    }
    let queued = s.create_job(bid, json!({"threads": 1}));
    let r = s.post_json(
        "/api/v1/datasets",
        &json!({"name": "early", "jobs": [jobs[0], queued]}),
    );
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    s.wait_final(&queued, MIN);
    let r = s.post_json("/api/v1/datasets", &json!({"name": "dev", "jobs": jobs, "split": {"by": "frame", "val_fraction": 0.5, "seed": 7}}));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let ds = r.json();
    assert_eq!(ds["frames"], 6);
    assert_eq!(
        ds["train_frames"].as_u64().unwrap() + ds["val_frames"].as_u64().unwrap(),
        6
    );
    assert_eq!(
        s.post_json("/api/v1/datasets", &json!({"name": "dev", "jobs": jobs}))
            .status,
        409
    );
    assert_eq!(
        s.post_json(
            "/api/v1/datasets",
            &json!({"name": "x", "jobs": ["job_nope"]})
        )
        .status,
        404
    );
    assert_eq!(
        s.get("/api/v1/datasets").json()["datasets"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    assert_eq!(
        s.get("/api/v1/datasets/dev").json()["id"],
        ds["id"],
        "by name as well as by id"
    );
    let id = ds["id"].as_str().unwrap();
    assert_eq!(
        s.get(&format!("/api/v1/datasets/{id}/export?format=coco"))
            .status,
        400
    );
    assert_eq!(
        s.get("/api/v1/datasets/ds_nope/export?format=kitti").status,
        404
    );
    let r = s.get(&format!(
        "/api/v1/datasets/{id}/export?format=kitti&min_quality=2"
    ));
    assert_eq!(r.status, 400);
    assert!(
        r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("min_quality"),
        "{:?}",
        r.json()
    );
    // A reference camera no job has is refused before anything is sent.
    let r = s.get(&format!(
        "/api/v1/datasets/{id}/export?format=kitti&reference_camera=CAM_NOPE"
    ));
    assert_eq!(r.status, 400);
    assert!(
        r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("no camera named 'CAM_NOPE'"),
        "{:?}",
        r.json()
    );

    for format in ["kitti", "parquet"] {
        let r = s.get(&format!("/api/v1/datasets/{id}/export?format={format}"));
        assert_eq!(r.status, 200);
        let tar = dir.path().join(format!("{format}.tar"));
        std::fs::write(&tar, &r.body).unwrap();
        let out = dir.path().join(format);
        std::fs::create_dir_all(&out).unwrap();
        assert!(Command::new("tar")
            .arg("-xf")
            .arg(&tar)
            .arg("-C")
            .arg(&out)
            .status()
            .unwrap()
            .success());
        let root = out.join(format!("dev-{format}"));
        if format == "kitti" {
            let bins = std::fs::read_dir(root.join("training/velodyne"))
                .unwrap()
                .count();
            assert_eq!(bins, 6);
            let train = std::fs::read_to_string(root.join("ImageSets/train.txt")).unwrap();
            let val = std::fs::read_to_string(root.join("ImageSets/val.txt")).unwrap();
            assert_eq!(
                train.lines().count() as u64,
                ds["train_frames"].as_u64().unwrap()
            );
            assert_eq!(
                val.lines().count() as u64,
                ds["val_frames"].as_u64().unwrap()
            );
            assert_eq!(
                std::fs::read_dir(root.join("training/image_2"))
                    .unwrap()
                    .count(),
                6
            );
        } else {
            let m: Value =
                serde_json::from_str(&std::fs::read_to_string(root.join("dataset.json")).unwrap())
                    .unwrap();
            assert_eq!(m["jobs"].as_array().unwrap().len(), 2);
            assert_eq!(m["jobs"][0]["bag"]["sha256"], b["sha256"]);
            assert_eq!(m["split"]["seed"], 7);
            for j in &jobs {
                let got = root.join(format!("points/job={j}/part-0.parquet"));
                let dir = s.data.join(format!("jobs/{j}/attempt-1"));
                assert_eq!(
                    std::fs::read(got).unwrap(),
                    std::fs::read(dir.join("points.parquet")).unwrap()
                );
            }
        }
    }
    // The same dataset exported twice is the same bytes (the split is seeded).
    let a = s
        .get(&format!("/api/v1/datasets/{id}/export?format=openpcdet"))
        .body;
    let b2 = s
        .get(&format!("/api/v1/datasets/{id}/export?format=openpcdet"))
        .body;
    assert_eq!(a, b2);

    // The bag of a dataset's jobs: refused with them and the dataset named, unless forced;
    // forced, the jobs and the dataset say what they lost, and the formats that need no bag
    // still export (the same bytes as before).
    let r = s.delete(&format!("/api/v1/bags/{bid}"));
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    let said = r.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(
        jobs.iter().all(|j| said.contains(j.as_str()))
            && said.contains("'dev'")
            && said.contains("force=true"),
        "{said}"
    );
    assert!(s.get(&format!("/api/v1/datasets/{id}")).json()["degraded"].is_null());
    assert_eq!(
        s.delete(&format!("/api/v1/bags/{bid}?force=true")).status,
        204
    );
    let job = s.job(&jobs[0]);
    assert!(
        job["degraded"].as_str().unwrap().contains("was deleted"),
        "{job}"
    );
    let ds = s.get(&format!("/api/v1/datasets/{id}")).json();
    assert_eq!(ds["formats"], json!(["openpcdet", "parquet"]), "{ds}");
    assert!(
        ds["degraded"].as_str().unwrap().contains(jobs[1].as_str()),
        "{ds}"
    );
    let r = s.get(&format!("/api/v1/datasets/{id}/export?format=kitti"));
    assert_eq!(r.status, 409);
    let e = &r.json()["error"];
    assert_eq!(e["code"], "bag_deleted", "{e}");
    assert!(e["message"].as_str().unwrap().contains("parquet"), "{e}");
    let r = s.get(&format!("/api/v1/datasets/{id}/export?format=openpcdet"));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.body, a, "the same OpenPCDet export without the bag");
    assert_eq!(
        s.get(&format!("/api/v1/datasets/{id}/export?format=parquet"))
            .status,
        200
    );
}

#[test]
fn settings_come_from_flags_then_environment_then_the_settings_file() {
    let _g = serial();
    let dir = scratch("svc-settings");
    let file = dir.path().join("settings.toml");
    std::fs::write(
        &file,
        "workers = 0\nmax_upload_bytes = 1000\nmax_attempts = 5\n",
    )
    .unwrap();
    let s = serve(
        &dir.path().join("data"),
        &["--settings", file.to_str().unwrap()],
    );
    // The file's limit applies...
    assert_eq!(s.put_bytes("/api/v1/bags", &[0u8; 5000]).status, 413);
    let b = s.get("/healthz");
    assert_eq!(b.status, 200);
    drop(s);
    // ...and a flag wins over it.
    let s = serve(
        &dir.path().join("data2"),
        &[
            "--settings",
            file.to_str().unwrap(),
            "--max-upload-bytes",
            "20000000",
        ],
    );
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let id = s.create_job(b["id"].as_str().unwrap(), json!({}));
    assert_eq!(s.job(&id)["max_attempts"], 5, "from the file");
    std::fs::write(&file, "workers = 0\nbogus = 1\n").unwrap();
    let o = common::lidarlabel(&[
        "serve",
        "--settings",
        file.to_str().unwrap(),
        "--listen",
        "127.0.0.1:0",
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("bogus"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `boxes.parquet` with the review's columns: (frame, instance) → (label, length, num_points,
/// source, review, camera).
type Reviewed = std::collections::BTreeMap<
    (u32, u32),
    (String, f32, u32, String, Option<String>, Option<String>),
>;

fn read_reviewed(path: &Path) -> Reviewed {
    use arrow_array::{Array, Float32Array, StringArray, UInt32Array};
    let mut out = Reviewed::new();
    for b in common::read_table(path) {
        let u = |n| common::col::<UInt32Array>(&b, n);
        let st = |n| common::col::<StringArray>(&b, n);
        let opt = |c: &StringArray, i: usize| (!c.is_null(i)).then(|| c.value(i).to_string());
        for i in 0..b.num_rows() {
            out.insert(
                (u("frame").value(i), u("instance").value(i)),
                (
                    st("label").value(i).to_string(),
                    common::col::<Float32Array>(&b, "length").value(i),
                    u("num_points").value(i),
                    st("source").value(i).to_string(),
                    opt(st("review"), i),
                    opt(st("camera"), i),
                ),
            );
        }
    }
    out
}

/// Review over the API: edits are stored as revisions over the machine labels, a write on a
/// stale revision or with a bad edit is refused whole, the corrected downloads and every export
/// carry the corrections (points follow a moved or added box), and a dataset that requires
/// review exports only once every frame is marked reviewed.
#[test]
fn review_edits_are_revisions_and_exports_use_them() {
    let _g = serial();
    let dir = scratch("svc-review");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let job = s.create_job(b["id"].as_str().unwrap(), json!({}));
    assert_eq!(s.wait_final(&job, MIN)["state"], "succeeded");
    let machine_dir = dir.path().join("machine");
    s.download_dataset(&job, &machine_dir);
    let machine = read_boxes(&machine_dir);
    let points = common::read_points(&machine_dir);
    let review = format!("/api/v1/jobs/{job}/review");
    let r = s.get(&review).json();
    assert_eq!(
        (
            &r["revision"],
            &r["frames"],
            &r["frames_left"],
            &r["reviewed"]
        ),
        (&json!(0), &json!(3), &json!(3), &json!(0)),
        "{r}"
    );

    // Frame 0 (KITTI 000001): the nearest box grows 1 m and becomes a truck, the next is
    // deleted, and a box is added on a cluster of points no box holds, in the camera's view
    // and 5 m from every box.
    let (a, d) = common::nearest_two(&machine);
    let size = [2.0f32, 2.0, 2.0];
    let centre = common::free_spot(&points, &machine, 0, size);
    let grown = [a.lwh[0] + 1.0, a.lwh[1], a.lwh[2]];
    let w = json!({"revision": 0, "author": "rev-a", "edits": [
        {"frame": 0, "instance": a.instance, "action": "change", "label": "truck", "length": grown[0]},
        {"frame": 0, "instance": d.instance, "action": "delete"},
        {"frame": 0, "action": "add", "label": "car", "x": centre[0], "y": centre[1], "z": centre[2],
         "length": size[0], "width": size[1], "height": size[2], "yaw": 0.0},
    ]});
    let r = s.post_json(&review, &w);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let st = r.json();
    assert_eq!(
        (
            &st["revision"],
            &st["changed"],
            &st["deleted"],
            &st["added"],
            &st["reviewed"]
        ),
        (&json!(1), &json!(1), &json!(1), &json!(1), &json!(2)),
        "{st}"
    );
    let edits = st["edits"].as_array().unwrap();
    assert_eq!(edits.len(), 3);
    assert!(edits
        .iter()
        .all(|e| e["author"] == "rev-a" && e["revision"] == 1));
    let added = edits[2]["instance"].as_u64().unwrap() as u32;
    let max_instance = machine
        .iter()
        .filter(|b| b.frame == 0)
        .map(|b| b.instance)
        .max()
        .unwrap();
    assert_eq!(
        added,
        max_instance + 1,
        "the added box is numbered above the frame's"
    );

    // A second reviewer who read revision 0 is refused, whole, and told the current one.
    let stale = s.post_json(
        &review,
        &json!({"revision": 0, "edits": [{"frame": 0, "instance": a.instance, "action": "delete"}]}),
    );
    assert_eq!(
        stale.status,
        409,
        "{}",
        String::from_utf8_lossy(&stale.body)
    );
    let e = stale.json();
    assert_eq!(e["error"]["code"], "stale_revision");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("revision 1, not 0"),
        "{e}"
    );
    // Bad edits: refused with the field named, nothing stored.
    for (edit, field) in [
        (
            json!({"frame": 3, "instance": 1, "action": "accept"}),
            "/edits/0/frame",
        ),
        (
            json!({"frame": 0, "instance": 999, "action": "delete"}),
            "/edits/0/instance",
        ),
        (
            json!({"frame": 0, "instance": a.instance, "action": "change", "width": -1.0}),
            "/edits/0/width",
        ),
        (
            json!({"frame": 0, "action": "add", "label": "car", "x": 1.0}),
            "/edits/0",
        ),
        (
            json!({"frame": 0, "instance": d.instance, "action": "change", "label": "car"}),
            "/edits/0/instance",
        ),
        (
            json!({"frame": 0, "instance": 0, "action": "accept"}),
            "/edits/0/instance",
        ),
    ] {
        let r = s.post_json(&review, &json!({"revision": 1, "edits": [edit]}));
        assert_eq!(
            r.status,
            422,
            "{edit}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.json()["error"]["field"], field, "{edit}");
    }
    let r = s.get(&review).json();
    assert_eq!(
        (&r["revision"], r["edits"].as_array().unwrap().len()),
        (&json!(1), 3)
    );
    // The review queue says what review did to each machine box.
    let queue = s
        .get(&format!("/api/v1/jobs/{job}/boxes?limit=1000"))
        .json();
    let state = |i: u32| {
        queue["boxes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|b| b["frame"] == 0 && b["instance"] == i)
            .map(|b| b["review"].clone())
    };
    assert_eq!(state(a.instance), Some(json!("changed")));
    assert_eq!(state(d.instance), Some(json!("deleted")));

    // What the corrections make of frame 0's points, computed here: inside the moved box →
    // it; inside the added box → it; of the moved or deleted box otherwise → nobody's.
    let want: Vec<u32> = points
        .iter()
        .map(|p| {
            if p.frame != 0 {
                p.instance
            } else if common::in_box(a.xyz, grown, a.yaw, p.xyz) {
                a.instance
            } else if common::in_box(centre, size, 0.0, p.xyz) {
                added
            } else if p.instance == a.instance || p.instance == d.instance {
                0
            } else {
                p.instance
            }
        })
        .collect();
    // Instances are per frame: counted in frame 0.
    let in_frame0 = |i: u32| {
        points
            .iter()
            .zip(&want)
            .filter(|(p, &w)| p.frame == 0 && w == i)
            .count() as u32
    };
    let n_added = in_frame0(added);
    assert!(n_added >= 5, "the added box holds {n_added} points");
    let corrected = dir.path().join("corrected");
    std::fs::create_dir_all(&corrected).unwrap();
    for f in ["points.parquet", "boxes.parquet"] {
        let r = s.get(&format!("/api/v1/jobs/{job}/{f}?corrected=true"));
        assert_eq!(r.status, 200, "{f}");
        std::fs::write(corrected.join(f), &r.body).unwrap();
    }
    let check = |points_file: &Path, boxes_file: &Path| {
        let got = common::read_points(points_file);
        assert_eq!(got.len(), points.len());
        let inst: Vec<u32> = got.iter().map(|p| p.instance).collect();
        assert!(inst == want, "points do not follow the corrected boxes");
        for p in got.iter().filter(|p| p.frame == 0) {
            let l = p.label.as_deref();
            if p.instance == added {
                assert_eq!(l, Some("car"));
            } else if p.instance == a.instance {
                assert_eq!(l, Some("truck"));
            }
        }
        let boxes = read_reviewed(boxes_file);
        assert_eq!(boxes.len(), machine.len(), "one deleted, one added");
        assert!(!boxes.contains_key(&(0, d.instance)));
        let ca = &boxes[&(0, a.instance)];
        assert_eq!((ca.0.as_str(), ca.4.as_deref()), ("truck", Some("changed")));
        assert!((ca.1 - grown[0]).abs() < 1e-4);
        assert_eq!(ca.2, in_frame0(a.instance));
        let cn = &boxes[&(0, added)];
        assert_eq!(
            (
                cn.0.as_str(),
                cn.2,
                cn.3.as_str(),
                cn.4.as_deref(),
                cn.5.as_deref()
            ),
            ("car", n_added, "review", Some("added"), None)
        );
        let untouched = machine.iter().find(|b| b.frame == 1).unwrap();
        assert_eq!(boxes[&(1, untouched.instance)].4, None);
    };
    check(&corrected, &corrected.join("boxes.parquet"));
    // The job's own downloads stay the machine's.
    assert!(read_boxes(&machine_dir) == machine);
    let again = dir.path().join("again");
    s.download(&job, "boxes.parquet", &again);
    assert!(read_boxes(&again) == machine);

    // A dataset that requires review refuses to export until every frame is marked reviewed.
    let r = s.post_json(
        "/api/v1/datasets",
        &json!({"name": "reviewed", "jobs": [job], "require_review": true}),
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let ds = r.json();
    assert_eq!(
        (&ds["require_review"], &ds["review"]["frames_left"]),
        (&json!(true), &json!(3))
    );
    let id = ds["id"].as_str().unwrap();
    let r = s.get(&format!("/api/v1/datasets/{id}/export?format=kitti"));
    assert_eq!(r.status, 409);
    let e = r.json();
    assert_eq!(e["error"]["code"], "review_incomplete");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("3 of its 3 frames"),
        "{e}"
    );
    let marks: Vec<Value> = (0..3)
        .map(|f| json!({"frame": f, "action": "mark_frame_reviewed"}))
        .collect();
    let r = s.post_json(&review, &json!({"revision": 1, "edits": marks}));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let done = r.json();
    assert_eq!(
        (
            &done["frames_left"],
            &done["frames_reviewed"],
            &done["reviewed_frames"]
        ),
        (&json!(0), &json!(3), &json!([0, 1, 2]))
    );
    assert_eq!(
        s.get(&format!("/api/v1/datasets/{id}")).json()["review"]["frames_left"],
        0
    );
    let untar = |format: &str| s.export_dataset(id, "reviewed", format, dir.path());
    let pq = untar("parquet");
    let part = |t: &str| pq.join(format!("{t}/job={job}/part-0.parquet"));
    std::fs::create_dir_all(dir.path().join("pq")).unwrap();
    std::fs::copy(part("points"), dir.path().join("pq/points.parquet")).unwrap();
    check(&dir.path().join("pq"), &part("boxes"));
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(pq.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(manifest["review"]["changed"], 1, "{manifest}");
    assert_eq!(manifest["jobs"][0]["review"]["revision"], 2);
    // KITTI: the truck at its new length, the added car, no line for the deleted box.
    let kitti = untar("kitti");
    let labels = std::fs::read_to_string(kitti.join("training/label_2/000000.txt")).unwrap();
    let lines: Vec<Vec<&str>> = labels.lines().map(|l| l.split(' ').collect()).collect();
    let hwl = |l: &Vec<&str>| -> [f32; 3] { [8, 9, 10].map(|k| l[k].parse().unwrap()) };
    let near = |x: [f32; 3], y: [f32; 3]| x.iter().zip(y).all(|(a, b)| (a - b).abs() < 1e-3);
    assert!(
        lines
            .iter()
            .any(|l| l[0] == "Truck" && near(hwl(l), [grown[2], grown[1], grown[0]])),
        "{labels}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l[0] == "Car" && near(hwl(l), [2.0, 2.0, 2.0])),
        "{labels}"
    );
    // The deleted box by its size and its detector score (the line's last field).
    assert!(
        !lines
            .iter()
            .any(|l| near(hwl(l), [d.lwh[2], d.lwh[1], d.lwh[0]])
                && (l[15].parse::<f32>().unwrap() - d.score).abs() < 1e-3),
        "the deleted box: {labels}"
    );
    let rj: Value =
        serde_json::from_slice(&std::fs::read(kitti.join("review.json")).unwrap()).unwrap();
    assert_eq!(rj["jobs"][0]["review"]["added"], 1, "{rj}");
}

#[test]
fn boxes_a_track_filled_are_stored_without_camera_or_2d_box() {
    let _g = serial();
    let dir = scratch("svc-fill");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let b = upload(
        &s,
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    let job = s.create_job(
        b["id"].as_str().unwrap(),
        json!({"tracking": {"fill_gaps": true}}),
    );
    let j = s.wait_final(&job, MIN);
    assert_eq!(j["state"], "succeeded", "{j}");
    let out = dir.path().join("out");
    s.download_dataset(&job, &out);
    // The dataset's track boxes: (frame, instance, track, points).
    let mut filled = Vec::new();
    for t in common::read_table(&out.join("boxes.parquet")) {
        use arrow_array::{StringArray, UInt32Array};
        let source = common::col::<StringArray>(&t, "source");
        let u = |n: &str| common::col::<UInt32Array>(&t, n);
        let (frame, instance, track, points) =
            (u("frame"), u("instance"), u("track"), u("num_points"));
        for i in 0..t.num_rows() {
            if source.value(i) == "track" {
                filled.push((
                    frame.value(i),
                    instance.value(i),
                    track.value(i),
                    points.value(i),
                ));
            }
        }
    }
    assert!(!filled.is_empty(), "YOLOX misses some of seq20's objects");
    for (frame, instance, track, points) in filled {
        let f = s.get(&format!("/api/v1/jobs/{job}/frames/{frame}")).json();
        let b = f["boxes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|b| b["instance"] == instance)
            .unwrap_or_else(|| panic!("frame {frame} has no box {instance}: {f}"));
        assert_eq!(
            (
                &b["source"],
                &b["camera"],
                &b["x1"],
                &b["y2"],
                &b["track"],
                &b["num_points"]
            ),
            (
                &json!("track"),
                &json!(null),
                &json!(null),
                &json!(null),
                &json!(track),
                &json!(points)
            ),
            "{b}"
        );
        let t = s.get(&format!("/api/v1/jobs/{job}/tracks/{track}")).json();
        assert!(t["boxes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|b| b["frame"] == frame && b["source"] == "track"));
    }
}

/// Makes the job store refuse every box (a trigger, as a full disk or a constraint would):
/// the commit of a job's results fails inside the store's own transaction.
fn refuse_boxes(data: &Path) {
    const WHY: &str = "no room for boxes (test)";
    let env = common::service::store_env(data);
    let o = match env.iter().find(|(k, _)| *k == "LIDARLABEL_DATABASE") {
        Some((_, url)) => Command::new("psql")
            .arg(url)
            .args(["-v", "ON_ERROR_STOP=1", "-qc"])
            .arg(format!(
                "CREATE FUNCTION refuse() RETURNS trigger AS $$ BEGIN RAISE EXCEPTION '{WHY}'; END $$ LANGUAGE plpgsql; \
                 CREATE TRIGGER refuse BEFORE INSERT ON boxes FOR EACH ROW EXECUTE FUNCTION refuse();"
            ))
            .output()
            .unwrap(),
        None => Command::new(common::python())
            .args(["-c", "import sqlite3, sys; c = sqlite3.connect(sys.argv[1]); c.execute(sys.argv[2]); c.commit()"])
            .arg(data.join("lidarlabel.db"))
            .arg(format!(
                "CREATE TRIGGER refuse BEFORE INSERT ON boxes BEGIN SELECT RAISE(ABORT, '{WHY}'); END"
            ))
            .output()
            .unwrap(),
    };
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A store that refuses a job's results fails the job on that attempt, with the store's own
/// words: not, after every retry, as "the worker stopped responding (lease expired)".
#[test]
fn a_refused_commit_fails_the_job_with_the_store_s_reason() {
    let _g = serial();
    let dir = scratch("svc-refused");
    let data = dir.path().join("data");
    let s = serve(&data, &["--workers", "1"]);
    refuse_boxes(&data);
    let b = upload(&s, &bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    let id = s.create_job(b["id"].as_str().unwrap(), json!({}));
    let j = s.wait_final(&id, 3 * MIN);
    assert_eq!(j["state"], "failed", "{j}");
    let error = j["error"].as_str().unwrap();
    assert!(error.starts_with("storing the results: "), "{error}");
    assert!(error.contains("no room for boxes (test)"), "{error}");
    assert_eq!(j["attempts"], 1, "{j}");
    // Nothing of the refused results is served.
    let r = s.get(&format!("/api/v1/jobs/{id}/boxes"));
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(s.get(&format!("/api/v1/jobs/{id}/frames")).status, 409);
    assert_eq!(
        s.get(&format!("/api/v1/jobs/{id}/boxes.parquet")).status,
        409
    );
}
