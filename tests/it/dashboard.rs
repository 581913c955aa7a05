//! The web dashboard in a real browser: headless Chromium (Debian's package) driven by
//! playwright-core (`tests/browser/dashboard.mjs`) against the real `lidarlabel serve`, on the
//! real bags. The browser uploads kitti_dev through the form and walks every page; this test
//! then checks what it measured on screen against the job's Parquet files. Screenshots of each
//! page are left in `target/dashboard-screenshots/`.
//!
//! Needs /usr/bin/chromium and tests/browser/node_modules (`scripts/setup-browser.sh`, which
//! `scripts/test.sh` runs); without them the test fails and says so.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use common::service::serve;
use common::{
    bag, kitti_velodyne, read_boxes, read_candidates, read_frames, root, scratch, KittiCalib,
};
use serde_json::{json, Value};

/// A topic name no ROS tool would allow; the dashboard must show it as text, in the bag's
/// topics and in the error of a job that quotes it.
const MARKUP_TOPIC: &str =
    "/kitti/<script>window.__xss=1</script><img src=x onerror=\"window.__xss=2\">/image_raw";

fn chromium() -> PathBuf {
    PathBuf::from(std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()))
}

/// kitti_dev.mcap with the camera's image topic renamed.
fn with_renamed_topic(src: &Path, dst: &Path, from: &str, to: &str) {
    let data = std::fs::read(src).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    let mut renamed: Option<Arc<mcap::Channel>> = None;
    for m in mcap::MessageStream::new(&data).unwrap() {
        let mut m = m.unwrap();
        if m.channel.topic == from {
            let ch = renamed
                .get_or_insert_with(|| {
                    let mut c = (*m.channel).clone();
                    c.topic = to.to_string();
                    Arc::new(c)
                })
                .clone();
            m.channel = ch;
        }
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
}

fn within(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn the_dashboard_in_a_real_browser() {
    let chromium = chromium();
    assert!(
        chromium.exists(),
        "Chromium is not installed at {}: the dashboard test needs a real browser. Run scripts/setup-browser.sh (apt-get install chromium), or set CHROMIUM to a Chromium binary.",
        chromium.display()
    );
    let browser_dir = root().join("tests/browser");
    assert!(
        browser_dir.join("node_modules/playwright-core").exists(),
        "playwright-core is not installed in {}: run scripts/setup-browser.sh (npm ci there).",
        browser_dir.display()
    );
    let node = Command::new("node").arg("--version").output();
    assert!(
        node.as_ref().is_ok_and(|o| o.status.success()),
        "node is not installed: the dashboard test drives Chromium from Node.js 20 or newer"
    );

    let dir = scratch("dashboard");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);

    // A bag without calibration: its job fails, and the jobs page must show why.
    let r = s.upload_file(
        &bag("kitti_dev_nocalib").join("kitti_dev_nocalib.mcap"),
        "nocalib",
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let nocalib = s.create_job(r.json()["id"].as_str().unwrap(), json!({}));
    // A bag with markup in a topic name, and a job whose config names a LiDAR topic that is
    // markup too: the job fails with an error that quotes it.
    let markup_bag = dir.path().join("markup.mcap");
    with_renamed_topic(
        &bag("kitti_dev").join("kitti_dev.mcap"),
        &markup_bag,
        "/kitti/camera_color_left/image_raw",
        MARKUP_TOPIC,
    );
    let r = s.upload_file(&markup_bag, "markup");
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let b = r.json();
    assert!(b["topics"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["name"] == MARKUP_TOPIC));
    // A calibration of the markup-named camera at the wrong size: the topic is the bag's, so
    // the job is accepted, and the run fails with an error that quotes the topic.
    let markup_job = s.create_job(
        b["id"].as_str().unwrap(),
        json!({"calibration": {"cameras": [{"topic": MARKUP_TOPIC, "width": 1000, "height": 375,
            "K": [721.5, 0.0, 609.6, 0.0, 721.5, 172.9, 0.0, 0.0, 1.0]}]}}),
    );
    // A drive: kitti_raw_seq20's objects are tracked over its 20 sweeps. The track seen in
    // the most frames, for the browser to follow.
    let r = s.upload_file(
        &bag("kitti_raw_seq20").join("kitti_raw_seq20.mcap"),
        "seq20",
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let drive = s.create_job(r.json()["id"].as_str().unwrap(), json!({}));
    let j = s.wait_final(&nocalib, Duration::from_secs(120));
    assert_eq!(j["state"], "failed", "{j}");
    let nocalib_error = j["error"].as_str().unwrap().to_string();
    assert!(nocalib_error.contains("CameraInfo"), "{nocalib_error}");
    let j = s.wait_final(&markup_job, Duration::from_secs(120));
    assert_eq!(j["state"], "failed", "{j}");
    assert!(j["error"].as_str().unwrap().contains(MARKUP_TOPIC), "{j}");

    let j = s.wait_final(&drive, Duration::from_secs(300));
    assert_eq!(j["state"], "succeeded", "{j}");
    let mut seen: std::collections::BTreeMap<i64, Vec<i64>> = Default::default();
    for f in 0..20 {
        let fr = s.get(&format!("/api/v1/jobs/{drive}/frames/{f}")).json();
        for b in fr["boxes"].as_array().unwrap() {
            seen.entry(b["track"].as_i64().unwrap())
                .or_default()
                .push(f);
        }
    }
    let (track, track_frames) = seen
        .iter()
        .max_by_key(|(t, f)| (f.len(), -**t))
        .map(|(t, f)| (*t, f.clone()))
        .unwrap();
    assert!(
        track_frames.len() >= 5,
        "no track over five sweeps: {seen:?}"
    );

    // The browser.
    let artefacts = root().join("target/dashboard-screenshots");
    let _ = std::fs::remove_dir_all(&artefacts);
    std::fs::create_dir_all(&artefacts).unwrap();
    let out = Command::new("node")
        .arg(browser_dir.join("dashboard.mjs"))
        .arg(&s.base)
        .arg(&artefacts)
        .current_dir(root())
        .env("CHROMIUM", &chromium)
        .env("KITTI_DEV", bag("kitti_dev"))
        .env("TRACK_JOB", &drive)
        .env("TRACK_ID", track.to_string())
        .env("TRACK_FRAME", track_frames[0].to_string())
        .output()
        .expect("run node tests/browser/dashboard.mjs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    std::fs::write(artefacts.join("browser.log"), stdout.as_bytes()).unwrap();
    assert!(
        out.status.success(),
        "the browser run failed ({}); see the checks above and the screenshots in {}",
        out.status,
        artefacts.display()
    );
    let res: Value =
        serde_json::from_slice(&std::fs::read(artefacts.join("results.json")).unwrap()).unwrap();
    let failed: Vec<&Value> = res["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["ok"] != true)
        .collect();
    assert!(failed.is_empty(), "failed checks: {failed:?}");
    for name in [
        "the job's progress bar moved to done by itself",
        "the page was not reloaded",
        "→ steps to frame 1",
        "a track's boxes are listed across its frames, with one size",
        "a track keeps its colour from frame to frame",
        "no request left this server",
        "the dataset says so and offers only what exports without the bag",
    ] {
        assert!(
            res["checks"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c["name"] == name && c["ok"] == true),
            "check '{name}' did not run"
        );
    }
    for png in [
        "upload-empty",
        "jobs",
        "job",
        "frame-0",
        "frame-1",
        "track",
        "datasets",
    ] {
        assert!(
            artefacts.join(format!("{png}.png")).exists(),
            "no screenshot {png}.png"
        );
    }

    // The track the browser listed is the job store's.
    let listed: Vec<i64> = res["track"]["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_i64().unwrap())
        .collect();
    assert_eq!(listed, track_frames, "track {track}");
    let api = s
        .get(&format!("/api/v1/jobs/{drive}/tracks/{track}"))
        .json();
    assert_eq!(api["boxes"].as_array().unwrap().len(), track_frames.len());
    assert_eq!(
        s.get(&format!("/api/v1/jobs/{drive}/tracks/999999")).status,
        404
    );

    // Both failed jobs showed their errors in full, markup as text.
    let shown: Vec<(&str, &str)> = res["failed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["id"].as_str().unwrap(), f["shown"].as_str().unwrap()))
        .collect();
    assert!(
        shown.contains(&(nocalib.as_str(), nocalib_error.as_str())),
        "{shown:?}"
    );
    assert!(shown
        .iter()
        .any(|(id, text)| *id == markup_job && text.contains(MARKUP_TOPIC)));

    // What the browser drew, against the job's Parquet files.
    let job = res["job"].as_str().unwrap();
    assert_eq!(s.job(job)["state"], "succeeded");
    let ds = dir.path().join("dataset");
    s.download_dataset(job, &ds);
    let boxes = read_boxes(&ds);
    let frames = read_frames(&ds);
    assert_eq!(frames.len(), 3, "kitti_dev has three sweeps");

    // Figures 13 and 14: one point per frame, at the frame's values.
    let plot = |key: &str| -> Vec<(i64, Option<f64>)> {
        res["plots"][key]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p["frame"].as_i64().unwrap(), p["value"].as_f64()))
            .collect()
    };
    let (with, without, removed) = (plot("with"), plot("without"), plot("removed"));
    for (i, &(f, _, _, labelled, rem)) in frames.iter().enumerate() {
        assert_eq!(with[i], (f as i64, Some(labelled as f64)), "with denoising");
        assert_eq!(
            without[i],
            (f as i64, Some((labelled + rem) as f64)),
            "without denoising"
        );
        let share = 100.0 * rem as f64 / (labelled + rem) as f64;
        assert!(
            removed[i].0 == f as i64 && within(removed[i].1.unwrap(), share, 1e-6),
            "removed share of frame {f}: {:?} vs {share}",
            removed[i]
        );
    }
    assert_eq!(with.len(), frames.len());

    // Frame 0: each 2D box of boxes.parquet where the browser drew it (image pixels, 2 px),
    // and one box from above per 3D box, at its centre.
    let f0: Vec<_> = boxes.iter().filter(|b| b.frame == 0).collect();
    assert!(!f0.is_empty(), "frame 0 has boxes");
    let cameras = res["frame0"]["cameras"].as_array().unwrap();
    let drawn: usize = cameras
        .iter()
        .map(|c| c["boxes"].as_array().unwrap().len())
        .sum();
    assert_eq!(drawn, f0.len(), "one drawn 2D box per box of frame 0");
    for b in &f0 {
        let cam = cameras
            .iter()
            .find(|c| c["name"] == b.camera.as_str())
            .unwrap_or_else(|| panic!("no camera view {}", b.camera));
        let d = cam["boxes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["instance"] == b.instance)
            .unwrap_or_else(|| panic!("box {} not drawn", b.instance));
        assert_eq!(d["label"], b.label.as_str());
        for (k, want) in ["x1", "y1", "x2", "y2"].iter().zip(b.bbox) {
            let got = d[*k].as_f64().unwrap();
            assert!(
                within(got, want as f64, 2.0),
                "box {} {k}: drawn at {got:.2} px, boxes.parquet says {want:.2}",
                b.instance
            );
        }
    }
    // Every 2D box of frame 0 that made no object of its own is drawn too, dashed, with its
    // fate and reason (frame 0, KITTI 000001, has a far car with no LiDAR point in its box).
    let others: Vec<_> = read_candidates(&ds)
        .into_iter()
        .filter(|c| c.frame == 0 && c.fate != "object")
        .collect();
    assert!(
        others.iter().any(|c| c.fate == "rejected"),
        "frame 0 has a rejected 2D box: {others:?}"
    );
    let drawn: Vec<&Value> = cameras
        .iter()
        .flat_map(|c| c["others"].as_array().unwrap())
        .collect();
    assert_eq!(drawn.len(), others.len(), "{drawn:?}");
    for c in &others {
        let d = drawn
            .iter()
            .find(|d| {
                ["x1", "y1", "x2", "y2"]
                    .iter()
                    .zip(c.bbox)
                    .all(|(k, want)| within(d[*k].as_f64().unwrap(), want as f64, 2.0))
            })
            .unwrap_or_else(|| panic!("{c:?} not drawn: {drawn:?}"));
        assert_eq!(d["fate"], c.fate.as_str());
        assert_eq!(d["reason"], c.reason.clone().unwrap_or_default().as_str());
        assert_eq!(d["label"], c.label.as_str());
        assert_eq!(d["dashed"], true);
        if let Some(r) = &c.reason {
            let text = d["text"].as_str().unwrap();
            assert!(text.contains(&r.replace('_', " ")), "{text}");
        }
    }
    let bev = res["frame0"]["bev"]["boxes"].as_array().unwrap();
    assert_eq!(bev.len(), f0.len(), "one box from above per 3D box");
    for b in &f0 {
        let d = bev
            .iter()
            .find(|d| d["instance"] == b.instance)
            .unwrap_or_else(|| panic!("3D box {} not drawn from above", b.instance));
        let (x, y) = (d["x"].as_f64().unwrap(), d["y"].as_f64().unwrap());
        assert!(
            within(x, b.xyz[0] as f64, 0.25) && within(y, b.xyz[1] as f64, 0.25),
            "3D box {} drawn at ({x:.2}, {y:.2}), boxes.parquet says ({}, {})",
            b.instance,
            b.xyz[0],
            b.xyz[1]
        );
        assert_eq!(d["heading"], true);
    }
    // Stepping to the next frame drew frame 1's boxes.
    assert_eq!(res["frame1"]["frame"], 1);
    let f1 = boxes.iter().filter(|b| b.frame == 1).count();
    assert_eq!(res["frame1"]["bev"]["boxes"].as_array().unwrap().len(), f1);
    // A 120k-point frame shows in well under a second.
    // The Objects table: each box's quality as boxes.parquet has it, red under 0.5, its
    // flags on hover.
    let rows = res["frame0"]["objects"].as_array().unwrap();
    assert_eq!(rows.len(), f0.len(), "one table row per box");
    let quality = common::read_quality(&ds);
    for b in &f0 {
        let r = rows
            .iter()
            .find(|r| r["instance"] == b.instance)
            .unwrap_or_else(|| panic!("box {} not in the Objects table", b.instance));
        let (q, flags) = &quality[&(b.frame, b.instance)];
        assert_eq!(
            r["quality"],
            format!("{q:.2}").as_str(),
            "box {}",
            b.instance
        );
        assert_eq!(r["low"], *q < 0.5, "box {}", b.instance);
        let want = if flags.is_empty() {
            "nothing found wrong".to_string()
        } else {
            flags.replace(',', ", ")
        };
        assert_eq!(r["flags"], want.as_str(), "box {}", b.instance);
    }
    for f in ["frame0", "frame1"] {
        let ms = res[f]["renderMs"].as_f64().unwrap();
        assert!(ms < 1000.0, "{f} took {ms} ms to draw");
        println!("{f}: drawn in {ms:.0} ms");
    }
}

/// The frame viewer's endpoints, without a browser, against KITTI itself: frame 0 of
/// kitti_dev is KITTI object 000001, so its projected points are the KITTI calibration's and
/// its image is image_2/000001.png.
#[test]
fn the_frame_view_is_kitti_000001_projected() {
    let dir = scratch("frame-view");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let r = s.upload_file(&bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    assert_eq!(r.status, 201);
    let bag_id = r.json()["id"].as_str().unwrap().to_string();
    let job = s.create_job(&bag_id, json!({}));
    assert_eq!(
        s.wait_final(&job, Duration::from_secs(120))["state"],
        "succeeded"
    );
    let ds = dir.path().join("dataset");
    s.download_dataset(&job, &ds);
    let frames = read_frames(&ds);
    let boxes = read_boxes(&ds);

    let r = s.get(&format!("/api/v1/jobs/{job}/frames/0/view"));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["frames"], 3);
    assert_eq!(v["num_points"], 120_268);
    assert_eq!(v["num_labelled"], frames[0].3);
    let cam = &v["cameras"][0];
    assert_eq!(cam["name"], "camera_color_left");
    assert_eq!(
        (cam["width"].as_u64(), cam["height"].as_u64()),
        (Some(1242), Some(375))
    );

    // Every point KITTI's P2 · R0_rect · Tr_velo_to_cam puts in the image, in point order,
    // at its pixel (the view rounds to 0.1 px).
    let calib = KittiCalib::load("000001");
    let want: Vec<(f64, f64)> = kitti_velodyne("000001")
        .iter()
        .filter_map(|p| {
            let [u, v, w] = calib.project([p[0] as f64, p[1] as f64, p[2] as f64]);
            let (u, v) = (u / w, v / w);
            (w > 0.0 && (0.0..1242.0).contains(&u) && (0.0..375.0).contains(&v)).then_some((u, v))
        })
        .collect();
    assert_eq!(want.len(), 18_630, "the shared facts' count for 000001");
    let pts = &cam["points"];
    assert_eq!(pts["count"], 18_630);
    let (us, vs) = (pts["u"].as_array().unwrap(), pts["v"].as_array().unwrap());
    for (i, (u, v)) in want.iter().enumerate() {
        let (gu, gv) = (us[i].as_f64().unwrap(), vs[i].as_f64().unwrap());
        assert!(
            within(gu, *u, 0.06) && within(gv, *v, 0.06),
            "point {i}: view ({gu}, {gv}), KITTI ({u:.3}, {v:.3})"
        );
    }
    // From above: every labelled point is there, the rest thinned.
    let labels = v["bev"]["label"].as_array().unwrap();
    let labelled = labels.iter().filter(|l| l.as_u64() != Some(0)).count();
    assert_eq!(
        labelled as u32, frames[0].3,
        "every labelled point from above"
    );
    assert_eq!(v["bev"]["total"], 120_268);
    assert!(v["bev"]["count"].as_u64().unwrap() < 120_268);
    let all = s
        .get(&format!("/api/v1/jobs/{job}/frames/0/view?bev_cell=0"))
        .json();
    assert_eq!(all["bev"]["count"], 120_268, "bev_cell=0 keeps every point");
    // The frame's boxes are boxes.parquet's.
    let f0: Vec<_> = boxes.iter().filter(|b| b.frame == 0).collect();
    let vb = v["boxes"].as_array().unwrap();
    assert_eq!(vb.len(), f0.len());
    for (a, b) in vb.iter().zip(&f0) {
        assert_eq!(a["instance"], b.instance);
        assert!(within(a["x1"].as_f64().unwrap(), b.bbox[0] as f64, 1e-4));
        assert!(within(a["x"].as_f64().unwrap(), b.xyz[0] as f64, 1e-4));
    }
    // And its 2D boxes' fates are candidates.parquet's, in order.
    let c0: Vec<_> = read_candidates(&ds)
        .into_iter()
        .filter(|c| c.frame == 0)
        .collect();
    let vc = v["candidates"].as_array().unwrap();
    assert_eq!(vc.len(), c0.len());
    assert!(c0.len() > f0.len(), "frame 0 has a box that made no object");
    for (a, c) in vc.iter().zip(&c0) {
        assert_eq!(a["fate"], c.fate.as_str());
        assert_eq!(a["reason"].as_str(), c.reason.as_deref());
        assert_eq!(a["instance"].as_u64(), c.instance.map(u64::from));
        assert_eq!(a["num_in_box"], c.num_in_box);
        assert!(within(a["y2"].as_f64().unwrap(), c.bbox[3] as f64, 1e-4));
    }

    // The camera image is KITTI's image_2/000001.png, pixel for pixel.
    let url = cam["image"].as_str().unwrap();
    let r = s.get(url);
    assert_eq!(r.status, 200);
    let png = lidarlabel_worker::decode_compressed(&lidarlabel_worker::msgs::CompressedImage {
        header: Default::default(),
        format: "png".into(),
        data: r.body,
    })
    .unwrap();
    let kitti = lidarlabel_worker::load_image(
        &common::shared().join("data/kitti/training/image_2/000001.png"),
    )
    .unwrap();
    assert!(png == kitti, "the served image is not image_2/000001.png");

    // Bad requests are JSON errors with the right status.
    assert_eq!(
        s.get(&format!("/api/v1/jobs/{job}/frames/3/view")).status,
        404
    );
    assert_eq!(
        s.get(&format!("/api/v1/jobs/{job}/frames/x/view")).status,
        400
    );
    assert_eq!(
        s.get(&format!("/api/v1/jobs/{job}/frames/0/cameras/1/image.png"))
            .status,
        404
    );
    assert_eq!(s.get("/api/v1/jobs/job_none/frames/0/view").status, 404);
    let r = s.get(&format!("/api/v1/jobs/{job}/frames/0/view?bev_cell=-1"));
    assert_eq!(r.status, 400);
    assert!(r.json()["error"]["message"].as_str().is_some());

    // With the bag deleted the labels still show; the images are gone (410).
    assert_eq!(s.delete(&format!("/api/v1/bags/{bag_id}")).status, 409);
    assert_eq!(
        s.delete(&format!("/api/v1/bags/{bag_id}?force=true"))
            .status,
        204
    );
    let restarted = s;
    let v = restarted
        .get(&format!("/api/v1/jobs/{job}/frames/1/view"))
        .json();
    assert_eq!(v["cameras"].as_array().unwrap().len(), 0);
    let why = v["cameras_unavailable"].as_str().unwrap();
    assert!(why.contains("was deleted"), "{why}");
    assert_eq!(v["bev"]["total"], frames[1].2);
    let r = restarted.get(&format!("/api/v1/jobs/{job}/frames/1/cameras/0/image.png"));
    assert_eq!(r.status, 410, "{}", String::from_utf8_lossy(&r.body));

    // The page and its assets come from the binary, with a strict policy.
    let page = ureq::get(&restarted.url("/")).call().unwrap();
    assert!(page
        .header("content-security-policy")
        .unwrap()
        .contains("default-src 'self'"));
    assert!(page.into_string().unwrap().contains("/assets/js/app.js"));
    assert_eq!(restarted.get("/assets/js/frame.js").status, 200);
    assert_eq!(
        restarted.get("/assets/job_config.schema.json").json()["type"],
        "object"
    );
    assert_eq!(restarted.get("/assets/nope.js").status, 404);
}

/// Review in Chromium (`tests/browser/review.mjs`): a person edits a box, deletes one, adds
/// one and marks frame 0 reviewed with the keyboard and a click from above, reloads and sees
/// it all, and a second reviewer's save in between is not lost; then the KITTI and Parquet
/// exports carry exactly those corrections, points included.
#[test]
fn review_in_a_real_browser() {
    let chromium = chromium();
    assert!(
        chromium.exists(),
        "Chromium is not installed at {}: run scripts/setup-browser.sh",
        chromium.display()
    );
    let dir = scratch("review-browser");
    let s = serve(&dir.path().join("data"), &["--workers", "1"]);
    let r = s.upload_file(&bag("kitti_dev").join("kitti_dev.mcap"), "dev");
    assert_eq!(r.status, 201);
    let job = s.create_job(r.json()["id"].as_str().unwrap(), json!({}));
    assert_eq!(
        s.wait_final(&job, Duration::from_secs(120))["state"],
        "succeeded"
    );
    let machine_dir = dir.path().join("machine");
    s.download_dataset(&job, &machine_dir);
    let machine = read_boxes(&machine_dir);
    let points = common::read_points(&machine_dir);
    let (a, d) = common::nearest_two(&machine);
    let size = [2.0f32, 2.0, 2.0];
    let spot = common::free_spot(&points, &machine, 0, size);
    // Typed as the page shows them: 3 decimals.
    let spot = spot.map(|v| (v * 1000.0).round() / 1000.0);
    let new_length = ((a.lwh[0] + 1.0) * 1000.0).round() / 1000.0;

    let artefacts = root().join("target/dashboard-screenshots");
    std::fs::create_dir_all(&artefacts).unwrap();
    let out = Command::new("node")
        .arg(root().join("tests/browser/review.mjs"))
        .arg(&s.base)
        .arg(&artefacts)
        .current_dir(root())
        .env("CHROMIUM", &chromium)
        .env("JOB", &job)
        .env("EDIT", a.instance.to_string())
        .env("DELETE", d.instance.to_string())
        .env("NEW_LENGTH", new_length.to_string())
        .env("ADD_X", spot[0].to_string())
        .env("ADD_Y", spot[1].to_string())
        .env("ADD_Z", spot[2].to_string())
        .output()
        .expect("run node tests/browser/review.mjs");
    println!("{}", String::from_utf8_lossy(&out.stdout));
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "the browser's review failed; see above and {}",
        artefacts.display()
    );
    let res: Value =
        serde_json::from_slice(&std::fs::read(artefacts.join("review.json")).unwrap()).unwrap();
    let added = res["added_instance"].as_u64().unwrap() as u32;
    // The second reviewer made it taller.
    let size = [2.0f32, 2.0, 2.5];

    // The store holds both reviewers' edits, with who made them.
    let review = s.get(&format!("/api/v1/jobs/{job}/review")).json();
    assert_eq!(review["revision"], 5, "{review}");
    let authors: std::collections::BTreeSet<&str> = review["edits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["author"].as_str().unwrap())
        .collect();
    assert!(
        authors.contains("second reviewer") && authors.contains("anonymous"),
        "{authors:?}"
    );
    // The page's edit holds what the reviewer typed and nothing it only showed.
    let first = &review["edits"][0];
    assert_eq!(
        (
            &first["action"],
            &first["label"],
            &first["x"],
            &first["width"]
        ),
        (
            &json!("change"),
            &json!("truck"),
            &Value::Null,
            &Value::Null
        ),
        "{first}"
    );
    assert!((first["length"].as_f64().unwrap() - new_length as f64).abs() < 1e-3);

    // The exports: every frame of the job in the dataset, its corrections applied.
    let r = s.post_json(
        "/api/v1/datasets",
        &json!({"name": "reviewed", "jobs": [job]}),
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let untar = |format: &str| s.export_dataset(&id, "reviewed", format, dir.path());
    let pq = untar("parquet");
    let part = |t: &str| pq.join(format!("{t}/job={job}/part-0.parquet"));
    let got_dir = dir.path().join("got");
    std::fs::create_dir_all(&got_dir).unwrap();
    std::fs::copy(part("points"), got_dir.join("points.parquet")).unwrap();
    std::fs::copy(part("boxes"), got_dir.join("boxes.parquet")).unwrap();
    let boxes = read_boxes(&got_dir);
    let by = |i: u32| boxes.iter().find(|b| b.frame == 0 && b.instance == i);
    let ea = by(a.instance).expect("the edited box");
    assert_eq!(ea.label, "truck");
    assert!((ea.lwh[0] - new_length).abs() < 1e-3, "{ea:?}");
    assert!(by(d.instance).is_none(), "the deleted box is gone");
    let na = by(added).expect("the added box");
    assert!(
        na.xyz.iter().zip(spot).all(|(g, w)| (g - w).abs() < 1e-3),
        "{na:?}"
    );
    // Its points: those inside it, unless inside the edited box, which came first.
    let grown = [new_length, a.lwh[1], a.lwh[2]];
    let want = points
        .iter()
        .filter(|p| p.frame == 0)
        .filter(|p| {
            common::in_box(spot, size, 0.0, p.xyz) && !common::in_box(a.xyz, grown, a.yaw, p.xyz)
        })
        .count() as u32;
    let got_points = common::read_points(&got_dir);
    let labelled: Vec<_> = got_points
        .iter()
        .filter(|p| p.frame == 0 && p.instance == added)
        .collect();
    assert!(want >= 5, "the added box holds {want} points");
    assert_eq!(labelled.len() as u32, want);
    assert_eq!(na.num_points, want);
    assert!(labelled.iter().all(|p| p.label.as_deref() == Some("car")));
    assert!(!got_points
        .iter()
        .any(|p| p.frame == 0 && p.instance == d.instance));
    // KITTI: the truck at its new length and the added car, as label_2 lines.
    let kitti = untar("kitti");
    let labels = std::fs::read_to_string(kitti.join("training/label_2/000000.txt")).unwrap();
    let hwl = |l: &str| -> Vec<f32> {
        l.split(' ')
            .skip(8)
            .take(3)
            .map(|v| v.parse().unwrap())
            .collect()
    };
    assert!(
        labels
            .lines()
            .any(|l| l.starts_with("Truck ") && (hwl(l)[2] - new_length).abs() < 1e-3),
        "{labels}"
    );
    assert!(
        labels
            .lines()
            .any(|l| l.starts_with("Car ") && hwl(l) == vec![2.5, 2.0, 2.0]),
        "{labels}"
    );
    let rj: Value =
        serde_json::from_slice(&std::fs::read(kitti.join("review.json")).unwrap()).unwrap();
    assert_eq!(
        (
            &rj["jobs"][0]["review"]["changed"],
            &rj["jobs"][0]["review"]["added"]
        ),
        (&json!(1), &json!(1)),
        "{rj}"
    );
}
