//! Bad input: each gets a non-zero exit with a one-line reason, and nothing at --out.

use crate::common;

use std::path::{Path, PathBuf};

use common::{bag, lidarlabel, scratch};

/// Copies an MCAP, keeping the messages whose topic passes `keep`.
fn copy_mcap(src: &Path, dst: &Path, keep: impl Fn(&str) -> bool) {
    let data = std::fs::read(src).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    for m in mcap::MessageStream::new(&data).unwrap() {
        let m = m.unwrap();
        if keep(&m.channel.topic) {
            w.write(&m).unwrap();
        }
    }
    w.finish().unwrap();
}

/// Runs the CLI and checks the failure contract; returns the reason.
fn fails(bag: &Path, dir: &Path) -> String {
    let out = dir.join("out");
    let model = common::shared().join("models/yolox_nano.onnx");
    let o = lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert!(!o.status.success(), "{} should fail", bag.display());
    assert_eq!(
        o.status.code(),
        Some(1),
        "an error exit, not a crash: {stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "one-line reason, got: {stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(!out.exists(), "nothing at --out");
    let leftovers: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(".lidarlabel")
        })
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    println!("{}: {stderr}", bag.file_name().unwrap().to_string_lossy());
    stderr
}

fn dev_mcap() -> PathBuf {
    bag("kitti_dev").join("kitti_dev.mcap")
}

#[test]
fn truncated_mcap() {
    let dir = scratch("truncated");
    let data = std::fs::read(dev_mcap()).unwrap();
    for cut in [data.len() / 2, data.len() - 30, 100] {
        let p = dir.path().join(format!("cut{cut}.mcap"));
        std::fs::write(&p, &data[..cut]).unwrap();
        let e = fails(&p, dir.path());
        // Says so, says where the file ends, and says it once.
        assert!(
            e.contains("is truncated") && e.contains(&format!("the file ends at byte {cut}")),
            "{e}"
        );
        assert_eq!(e.matches("the file ends").count(), 1, "{e}");
    }
}

#[test]
fn random_bytes() {
    let dir = scratch("random");
    let mut x = 0x1234_5678_9abc_def0u64;
    let bytes: Vec<u8> = (0..100_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let p = dir.path().join("random.mcap");
    std::fs::write(&p, &bytes).unwrap();
    let e = fails(&p, dir.path());
    assert!(e.contains("not a bag"), "{e}");
    // An MCAP magic followed by garbage is a corrupt MCAP, not a panic.
    let mut with_magic = b"\x89MCAP0\r\n".to_vec();
    with_magic.extend_from_slice(&bytes);
    let p = dir.path().join("garbage.mcap");
    std::fs::write(&p, &with_magic).unwrap();
    fails(&p, dir.path());
    // An empty file and a missing path.
    let p = dir.path().join("empty.mcap");
    std::fs::write(&p, b"").unwrap();
    fails(&p, dir.path());
    let e = fails(&dir.path().join("missing.mcap"), dir.path());
    assert!(e.contains("cannot open bag"), "{e}");
}

#[test]
fn bag_without_point_cloud() {
    let dir = scratch("nocloud");
    let p = dir.path().join("nocloud.mcap");
    copy_mcap(&dev_mcap(), &p, |t| t != "/kitti/velo/pointcloud");
    let e = fails(&p, dir.path());
    assert!(e.contains("no sensor_msgs/msg/PointCloud2 topic"), "{e}");
    // The reason lists what the bag does have.
    assert!(
        e.contains("/kitti/camera_color_left/image_raw (sensor_msgs/msg/Image)"),
        "{e}"
    );
}

#[test]
fn bag_without_the_cameras_transform() {
    let dir = scratch("notf");
    let p = dir.path().join("notf.mcap");
    copy_mcap(&dev_mcap(), &p, |t| t != "/tf_static");
    let e = fails(&p, dir.path());
    assert!(
        e.contains("no transform from 'velo_link' to 'camera_color_left'"),
        "{e}"
    );
}

#[test]
fn bag_without_camera_info() {
    let dir = scratch("nocalib");
    let e = fails(&bag("kitti_dev_nocalib"), dir.path());
    assert!(
        e.contains("no CameraInfo for camera /kitti/camera_color_left/image_raw"),
        "{e}"
    );
}

#[test]
fn several_clouds_need_a_choice() {
    let dir = scratch("twoclouds");
    let data = std::fs::read(dev_mcap()).unwrap();
    let p = dir.path().join("two.mcap");
    {
        let mut w =
            mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&p).unwrap())).unwrap();
        for m in mcap::MessageStream::new(&data).unwrap() {
            let m = m.unwrap();
            w.write(&m).unwrap();
            if m.channel.topic == "/kitti/velo/pointcloud" {
                let mut ch = (*m.channel).clone();
                ch.topic = "/second/points".into();
                ch.id = 1000;
                let m2 = mcap::Message {
                    channel: std::sync::Arc::new(ch),
                    ..m.clone()
                };
                w.write(&m2).unwrap();
            }
        }
        w.finish().unwrap();
    }
    let e = fails(&p, dir.path());
    assert!(
        e.contains("`lidar`")
            && e.contains("/second/points")
            && e.contains("/kitti/velo/pointcloud"),
        "{e}"
    );
    // Naming one works.
    let out = dir.path().join("ok");
    let model = common::shared().join("models/yolox_nano.onnx");
    let o = lidarlabel(&[
        "run",
        p.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--lidar",
        "/second/points",
        "--model",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(common::read_frames(&out).len(), 3);
}

#[test]
fn bad_config_and_existing_output() {
    let dir = scratch("badcfg");
    let cfg = dir.path().join("c.json");
    std::fs::write(&cfg, r#"{"detector": {"score_treshold": 0.5}}"#).unwrap();
    let out = dir.path().join("out");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("score_treshold"), "{e}");
    std::fs::write(&cfg, r#"{"denoise": {"k": 0}}"#).unwrap();
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("denoise.k"), "{e}");
    assert!(!out.exists());

    // An existing dataset is not overwritten without --overwrite, and survives the refusal.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "mine").unwrap();
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--overwrite"), "{e}");
    assert_eq!(
        std::fs::read_to_string(out.join("keep.txt")).unwrap(),
        "mine"
    );
}

#[test]
fn missing_model_is_a_clear_error() {
    let dir = scratch("nomodel");
    let out = dir.path().join("out");
    let o = lidarlabel(&[
        "run",
        bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        "/nonexistent/model.onnx",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("/nonexistent/model.onnx") && e.contains("not found"),
        "{e}"
    );
    assert!(!out.exists());
}

#[test]
fn missing_onnx_runtime_tells_how_to_get_it() {
    let dir = scratch("noort");
    let out = dir.path().join("out");
    let o = std::process::Command::new(common::bin())
        .current_dir(dir.path())
        .env(
            "ORT_DYLIB_PATH",
            dir.path().join("missing/libonnxruntime.so"),
        )
        .args([
            "run",
            bag("kitti_dev").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args([
            "--model",
            common::shared()
                .join("models/yolox_nano.onnx")
                .to_str()
                .unwrap(),
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("ONNX Runtime library not found")
            && e.contains("scripts/setup.sh")
            && e.contains("missing/libonnxruntime.so"),
        "{e}"
    );
    assert!(!out.exists());
}
