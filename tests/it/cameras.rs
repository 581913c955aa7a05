//! Lens models, rectification, calibration files and per-camera time on the shared bags:
//! projections against the models' equations written out here, datasets of a bag without
//! calibration plus a file against the bag with it, and bad calibration refused by field.

use crate::common;

use std::path::{Path, PathBuf};

use common::{bag, lidarlabel, read_boxes, read_frames, read_points, scratch, shared};
use lidarlabel_worker::{
    load_calibration_file, plan, project, Bag, CalibrationConfig, CalibrationFileRef,
    CameraCalibration, CameraMode, CameraModel, Config, Plan, Projected, Rectifier,
};
use serde_json::{json, Value};

const KITTI_IMAGE: &str = "/kitti/camera_color_left/image_raw";

fn pjlab_json(name: &str) -> Value {
    let p = shared().join("data/pjlab").join(name);
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// K (rows), D (4), E (rows, p_cam = E · [p_lidar, 1]) of the PJLab files.
fn pjlab_calib() -> (Vec<Vec<f64>>, Vec<f64>, Vec<Vec<f64>>) {
    let i = pjlab_json("center_camera-intrinsic.json");
    let p = &i["center_camera-intrinsic"]["param"];
    let rows = |v: &Value| -> Vec<Vec<f64>> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect()
    };
    let k = rows(&p["cam_K"]["data"]);
    let d = rows(&p["cam_dist"]["data"]).concat();
    let e = pjlab_json("top_center_lidar-to-center_camera-extrinsic.json");
    let e =
        rows(&e["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"]);
    (k, d, e)
}

/// The PJLab cloud from its ASCII PCD, parsed to float32 as the bag holds it.
fn pjlab_points() -> Vec<[f32; 3]> {
    let text = std::fs::read_to_string(shared().join("data/pjlab/0.pcd")).unwrap();
    let data = text.split("DATA ascii\n").nth(1).unwrap();
    data.lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            [v[0], v[1], v[2]]
        })
        .collect()
}

/// OpenCV's plumb_bob model written out: (u, v, undistorted u, undistorted v) or None
/// behind the camera.
fn plumb_bob(k: &[Vec<f64>], d: &[f64], e: &[Vec<f64>], p: [f32; 3]) -> Option<[f64; 4]> {
    let q = [p[0] as f64, p[1] as f64, p[2] as f64, 1.0];
    let c: Vec<f64> = (0..3)
        .map(|i| (0..4).map(|j| e[i][j] * q[j]).sum())
        .collect();
    if c[2] <= 0.0 {
        return None;
    }
    let (x, y) = (c[0] / c[2], c[1] / c[2]);
    let (k1, k2, p1, p2) = (d[0], d[1], d[2], d[3]);
    let r2 = x * x + y * y;
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    Some([
        k[0][0] * xd + k[0][2],
        k[1][1] * yd + k[1][2],
        k[0][0] * x + k[0][2],
        k[1][1] * y + k[1][2],
    ])
}

fn plan_of(bag_name: &str, cfg: &Config) -> Plan {
    let b = Bag::open(&bag(bag_name)).unwrap();
    plan(&b, cfg).unwrap()
}

fn projected(plan: &Plan, xyz: &[[f32; 3]]) -> Vec<Projected> {
    let calib = plan.calibs_at(plan.frames[0].stamp_ns).unwrap();
    project(xyz, &calib[0], 0.0)
}

/// The pipeline's projections against the equations: same points, same pixels.
fn check_against_equations(got: &[Projected], tol: f64) {
    let (k, d, e) = pjlab_calib();
    let xyz = pjlab_points();
    let mut want = Vec::new();
    let mut moved: f64 = 0.0;
    for (i, p) in xyz.iter().enumerate() {
        if let Some([u, v, u0, v0]) = plumb_bob(&k, &d, &e, *p) {
            if (0.0..1920.0).contains(&u) && (0.0..1200.0).contains(&v) {
                want.push((i as u32, u, v));
                moved = moved.max((u - u0).hypot(v - v0));
            }
        }
    }
    assert_eq!(want.len(), 9962, "the README's count");
    // The distortion matters: tens of pixels at the rim. (shared/README.md says up to
    // 28.7 px; these equations give 32.7 px over the points in the distorted image, 31.3 px
    // over those in both the distorted and the undistorted one.)
    assert!(
        (moved - 32.745).abs() < 0.01,
        "distortion moves points by {moved} px"
    );
    assert_eq!(got.len(), want.len());
    for (g, (i, u, v)) in got.iter().zip(&want) {
        assert_eq!(g.index, *i);
        let err = (g.u as f64 - u).hypot(g.v as f64 - v);
        assert!(err < tol, "point {i}: ({}, {}) vs ({u}, {v})", g.u, g.v);
    }
}

/// Shepperd's method: a rotation matrix (rows) → x, y, z, w.
fn quaternion(r: &[Vec<f64>]) -> [f64; 4] {
    let t = r[0][0] + r[1][1] + r[2][2];
    let w = (1.0 + t).sqrt() / 2.0;
    [
        (r[2][1] - r[1][2]) / (4.0 * w),
        (r[0][2] - r[2][0]) / (4.0 * w),
        (r[1][0] - r[0][1]) / (4.0 * w),
        w,
    ]
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn with_files(files: &[&Path]) -> Config {
    let mut cfg = common::config();
    cfg.calibration = Some(CalibrationConfig {
        files: files
            .iter()
            .map(|p| CalibrationFileRef {
                path: p.to_path_buf(),
                topic: None,
            })
            .collect(),
        cameras: Vec::new(),
    });
    cfg
}

#[test]
fn pjlab_projections_follow_the_plumb_bob_equations() {
    let xyz = pjlab_points();
    // The bag's CameraInfo and TF.
    let p = plan_of("pjlab_distorted", &common::config());
    assert_eq!(
        p.cameras[0].calibration_source,
        "bag: /center_camera/camera_info + TF"
    );
    check_against_equations(&projected(&p, &xyz), 2e-3);

    // The same calibration from a file: the PJLab JSON values as rows, the extrinsic as a
    // 4×4 matrix, and again as translation + quaternion in YAML.
    let dir = scratch("pjlab-calib");
    let (k, d, e) = pjlab_calib();
    let doc = json!({"cameras": [{"width": 1920, "height": 1200, "K": k, "D": d,
        "distortion_model": "plumb_bob", "lidar_to_camera": {"matrix": e}}]});
    let f = write(dir.path(), "calib.json", &doc.to_string());
    let p = plan_of("pjlab_distorted", &with_files(&[&f]));
    assert!(
        p.cameras[0].calibration_source.starts_with("file: ")
            && p.cameras[0]
                .calibration_source
                .ends_with("calib.json (calibration) cameras[0]"),
        "{}",
        p.cameras[0].calibration_source
    );
    check_against_equations(&projected(&p, &xyz), 2e-3);

    let q = quaternion(&e);
    let yaml = format!(
        "cameras:\n  - topic: /center_camera/image_raw/compressed\n    width: 1920\n    height: 1200\n    K: {:?}\n    D: {:?}\n    lidar_to_camera:\n      translation: [{}, {}, {}]\n      quaternion: {:?}\n",
        k.concat(),
        d,
        e[0][3],
        e[1][3],
        e[2][3],
        q
    );
    let f = write(dir.path(), "calib.yaml", &yaml);
    // The file's rotation is rounded to 6 digits: the quaternion is a rigid approximation.
    check_against_equations(
        &projected(&plan_of("pjlab_distorted", &with_files(&[&f])), &xyz),
        0.05,
    );
}

#[test]
fn raw_and_rectified_projections_map_onto_each_other_through_the_rectification() {
    let xyz = pjlab_points();
    let raw = plan_of("pjlab_distorted", &common::config());
    let mut cfg = common::config();
    cfg.camera_options.entry("*".into()).or_default().mode = CameraMode::Rectified;
    let rect = plan_of("pjlab_distorted", &cfg);
    let cam = &rect.cameras[0];
    assert_eq!(cam.mode, CameraMode::Rectified);
    assert_eq!(cam.model.distortion, lidarlabel_worker::Distortion::None);
    let table = Rectifier::new(&cam.raw_model).unwrap();

    let a = projected(&raw, &xyz);
    let b = projected(&rect, &xyz);
    let by_index: std::collections::HashMap<u32, &Projected> =
        a.iter().map(|p| (p.index, p)).collect();
    let mut compared = 0;
    let mut worst: f64 = 0.0;
    for r in &b {
        let Some(w) = by_index.get(&r.index) else {
            continue;
        };
        let Some([x, y]) = table.raw_of(r.u as f64, r.v as f64) else {
            continue;
        };
        worst = worst.max((x - w.u as f64).hypot(y - w.v as f64));
        compared += 1;
    }
    assert!(compared > 9500, "{compared} points compared");
    assert!(worst < 0.5, "worst {worst} px");
    // And the rectified pixel is the pinhole of K: the undistorted position.
    let (k, d, e) = pjlab_calib();
    for r in b.iter().take(500) {
        let [_, _, u0, v0] = plumb_bob(&k, &d, &e, xyz[r.index as usize]).unwrap();
        assert!((r.u as f64 - u0).hypot(r.v as f64 - v0) < 2e-3);
    }
}

/// Lens equations of the other two models, written out as OpenCV documents them.
fn rational(d: &[f64; 8], x: f64, y: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3, k4, k5, k6] = *d;
    let r2 = x * x + y * y;
    let radial = (1.0 + k1 * r2 + k2 * r2.powi(2) + k3 * r2.powi(3))
        / (1.0 + k4 * r2 + k5 * r2.powi(2) + k6 * r2.powi(3));
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

fn fisheye(d: &[f64; 4], x: f64, y: f64) -> (f64, f64) {
    let r = (x * x + y * y).sqrt();
    let th = r.atan();
    let thd =
        th * (1.0 + d[0] * th.powi(2) + d[1] * th.powi(4) + d[2] * th.powi(6) + d[3] * th.powi(8));
    if r == 0.0 {
        (x, y)
    } else {
        (x * thd / r, y * thd / r)
    }
}

#[test]
fn rational_and_fisheye_cameras_follow_their_equations_and_rectify() {
    // A Luxonis OAK-D colour preview as its ROS driver publishes it (rational_polynomial),
    // and a Kalibr fisheye (equidistant) calibration of a 752x480 camera, read from files.
    let dir = scratch("lenses");
    let oak_k = [
        196.50531005859375,
        0.0,
        126.86713409423828,
        0.0,
        196.50531005859375,
        125.84786987304688,
        0.0,
        0.0,
        1.0,
    ];
    let oak_d = [
        -4.860828876495361,
        17.2819766998291,
        0.00020376102474983782,
        0.0010251018684357405,
        -25.172250747680664,
        -4.943647384643555,
        17.51442527770996,
        -25.290760040283203,
    ];
    let fe_k = [
        461.487246372674,
        0.0,
        356.39105303227853,
        0.0,
        460.1113992557959,
        231.15719697054647,
        0.0,
        0.0,
        1.0,
    ];
    let fe_d = [
        -0.0016509958435871643,
        0.02437222940989351,
        -0.03582816956989852,
        0.019860839087717054,
    ];
    let oak = write(
        dir.path(),
        "oak.yaml",
        &format!(
            "image_width: 250\nimage_height: 250\ncamera_name: oak\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {oak_k:?}\ndistortion_model: rational_polynomial\ndistortion_coefficients:\n  rows: 1\n  cols: 8\n  data: {oak_d:?}\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}, 0, {}, 0, 0, {}, {}, 0, 0, 0, 1, 0]\n",
            oak_k[0], oak_k[2], oak_k[4], oak_k[5]
        ),
    );
    let fe = write(
        dir.path(),
        "fisheye.json",
        &json!({"cameras": [{"width": 752, "height": 480, "K": fe_k, "D": fe_d, "distortion_model": "equidistant"}]}).to_string(),
    );
    let load = |p: &Path| -> CameraModel {
        let mut e = load_calibration_file(p, None).unwrap();
        assert_eq!(e.len(), 1);
        e.remove(0).model
    };
    type Lens<'a> = Box<dyn Fn(f64, f64) -> (f64, f64) + 'a>;
    let cases: [(CameraModel, [f64; 9], Lens); 2] = [
        (load(&oak), oak_k, Box::new(|x, y| rational(&oak_d, x, y))),
        (load(&fe), fe_k, Box::new(|x, y| fisheye(&fe_d, x, y))),
    ];
    for (m, k, lens) in &cases {
        let table = Rectifier::new(m).unwrap();
        let rect = m.rectified();
        let (mut compared, mut worst) = (0, 0.0f64);
        for i in 0..=20 {
            for j in 0..=20 {
                let (x, y) = (-0.8 + 0.08 * i as f64, -0.6 + 0.06 * j as f64);
                let p = [x * 5.0, y * 5.0, 5.0];
                let Some([u, v]) = m.project(p) else { continue };
                let (xd, yd) = lens(x, y);
                let (ue, ve) = (k[0] * xd + k[2], k[4] * yd + k[5]);
                assert!((u - ue).abs() < 1e-9 && (v - ve).abs() < 1e-9, "{x} {y}");
                let inside = |u: f64, v: f64| {
                    u >= 0.0 && v >= 0.0 && u <= (m.width - 1) as f64 && v <= (m.height - 1) as f64
                };
                let [ur, vr] = rect.project(p).unwrap();
                if inside(u, v) && inside(ur, vr) {
                    if let Some([xr, yr]) = table.raw_of(ur, vr) {
                        worst = worst.max((xr - u).hypot(yr - v));
                        compared += 1;
                    }
                }
            }
        }
        assert!(compared > 20, "{compared}");
        assert!(worst < 0.5, "worst {worst} px");
    }
}

fn label2() -> String {
    format!(
        "kitti-label2:{}",
        shared().join("data/kitti/training").display()
    )
}

fn run_ok(bag_path: &Path, out: &Path, extra: &[&str]) -> Value {
    let model = shared().join("models/yolox_nano.onnx");
    let mut args = vec![
        "run",
        bag_path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ];
    args.extend(extra);
    let o = lidarlabel(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

fn assert_same_dataset(a: &Path, b: &Path) {
    let (pa, pb) = (read_points(a), read_points(b));
    assert_eq!(pa.len(), 360269);
    assert!(
        pa.iter().any(|p| p.label.is_some()),
        "something is labelled"
    );
    assert!(
        pa == pb,
        "points of {} and {} differ",
        a.display(),
        b.display()
    );
    assert_eq!(read_boxes(a), read_boxes(b));
    assert_eq!(read_frames(a), read_frames(b));
}

/// KITTI calib values: P2, R0_rect, Tr_velo_to_cam.
fn kitti_values() -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let c = common::kitti_calib("000001");
    (
        c["P2"].clone(),
        c["R0_rect"].clone(),
        c["Tr_velo_to_cam"].clone(),
    )
}

/// T = Trans(K⁻¹ P2[:, 3]) · R0_rect · Tr_velo_to_cam (row-major 4×4) and K = P2[:, :3].
fn kitti_transform() -> ([f64; 16], [f64; 9]) {
    let (p2, r0, tr) = kitti_values();
    let k = [
        p2[0], p2[1], p2[2], p2[4], p2[5], p2[6], p2[8], p2[9], p2[10],
    ];
    let tz = p2[11] / k[8];
    let ty = (p2[7] - k[5] * tz) / k[4];
    let tx = (p2[3] - k[1] * ty - k[2] * tz) / k[0];
    let mut t = [0.0; 16];
    for i in 0..3 {
        for j in 0..4 {
            let mut v: f64 = (0..3).map(|l| r0[i * 3 + l] * tr[l * 4 + j]).sum();
            if j == 3 {
                v += [tx, ty, tz][i];
            }
            t[i * 4 + j] = v;
        }
    }
    t[15] = 1.0;
    (t, k)
}

#[test]
fn a_bag_without_calibration_plus_a_file_gives_the_dataset_of_the_bag_with_it() {
    let dir = scratch("nocalib");
    let base = dir.path().join("base");
    let s = run_ok(&bag("kitti_dev"), &base, &["--detections", &label2()]);
    assert_eq!(
        s["cameras"][0]["calibration_source"],
        "bag: /kitti/camera_color_left/camera_info + TF"
    );
    let nocalib = bag("kitti_dev_nocalib");

    // 1. KITTI calib.txt as the user has it.
    let kitti_txt = nocalib.join("calib_kitti.txt");
    let out = dir.path().join("kitti");
    let s = run_ok(
        &nocalib,
        &out,
        &[
            "--detections",
            &label2(),
            "--calibration",
            kitti_txt.to_str().unwrap(),
        ],
    );
    let src = s["cameras"][0]["calibration_source"].as_str().unwrap();
    assert!(src.ends_with("calib_kitti.txt (KITTI calib.txt)"), "{src}");
    let recorded = s["config"]["calibration"]["files"][0]["path"]
        .as_str()
        .unwrap();
    assert!(
        Path::new(recorded).is_absolute() && recorded.ends_with("calib_kitti.txt"),
        "{recorded}"
    );
    assert_eq!(s["cameras"][0]["width"], 1242);
    assert_eq!(s["cameras"][0]["height"], 375);
    assert_same_dataset(&base, &out);

    // 2. The project's format as JSON: flat K, the transform as a flat 4×4, topic named.
    let (t, k) = kitti_transform();
    let doc = json!({"cameras": [{"topic": KITTI_IMAGE, "width": 1242, "height": 375,
        "K": k, "D": [0, 0, 0, 0, 0], "distortion_model": "plumb_bob",
        "lidar_to_camera": {"matrix": t}}]});
    let f = write(dir.path(), "calib.json", &doc.to_string());
    let out = dir.path().join("json");
    run_ok(
        &nocalib,
        &out,
        &[
            "--detections",
            &label2(),
            "--calibration",
            f.to_str().unwrap(),
        ],
    );
    assert_same_dataset(&base, &out);

    // 3. ... as YAML with matrices as rows, given to the topic on the command line.
    let rows = |m: &[f64], n: usize| -> String {
        m.chunks(n)
            .map(|r| format!("      - {r:?}"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    let yaml = format!(
        "cameras:\n  - width: 1242\n    height: 375\n    K:\n{}\n    lidar_to_camera:\n      matrix:\n{}\n",
        rows(&k, 3),
        rows(&t, 4).replace("      -", "        -")
    );
    let f = write(dir.path(), "calib.yaml", &yaml);
    let out = dir.path().join("yaml");
    let flag = format!("{KITTI_IMAGE}={}", f.display());
    run_ok(
        &nocalib,
        &out,
        &["--detections", &label2(), "--calibration", &flag],
    );
    assert_same_dataset(&base, &out);

    // 4. A ROS camera_info YAML overriding the bag's CameraInfo, the transform from its TF.
    let ci = format!(
        "image_width: 1242\nimage_height: 375\ncamera_name: camera_color_left\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {k:?}\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}, 0, {}, 0, 0, {}, {}, 0, 0, 0, 1, 0]\n",
        k[0], k[2], k[4], k[5]
    );
    let f = write(dir.path(), "camera_info.yaml", &ci);
    let out = dir.path().join("camera_info");
    let s = run_ok(
        &bag("kitti_dev"),
        &out,
        &[
            "--detections",
            &label2(),
            "--calibration",
            f.to_str().unwrap(),
        ],
    );
    let src = s["cameras"][0]["calibration_source"].as_str().unwrap();
    assert!(
        src.ends_with("camera_info.yaml (camera_info YAML) + TF"),
        "{src}"
    );
    assert_same_dataset(&base, &out);

    // Without a file the bag without calibration cannot be labelled, and says why.
    let o = lidarlabel(&[
        "run",
        nocalib.to_str().unwrap(),
        "--out",
        dir.path().join("none").to_str().unwrap(),
        "--detections",
        &label2(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1));
    assert!(err.contains("no CameraInfo"), "{err}");
}

#[test]
fn with_the_detector_the_kitti_file_reproduces_the_bag_and_the_service_takes_it_inline() {
    use common::service::serve;
    let dir = scratch("nocalib-yolox");
    let base = dir.path().join("base");
    run_ok(&bag("kitti_dev"), &base, &[]);
    let nocalib = bag("kitti_dev_nocalib");
    let out = dir.path().join("kitti");
    let kitti_txt = nocalib.join("calib_kitti.txt");
    run_ok(
        &nocalib,
        &out,
        &["--calibration", kitti_txt.to_str().unwrap()],
    );
    assert_same_dataset(&base, &out);

    // The service: the calibration inline in the job config, checked by field.
    let data = dir.path().join("data");
    let srv = serve(&data, &["--workers", "1"]);
    let (t, k) = kitti_transform();
    let camera = json!({"width": 1242, "height": 375, "K": k, "lidar_to_camera": {"matrix": t}});
    let bad = |cam: Value, field: &str, says: &str| {
        let r = srv.post_json(
            "/api/v1/jobs",
            &json!({"bag": "none", "config": {"calibration": {"cameras": [cam]}}}),
        );
        assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
        let e = &r.json()["error"];
        assert_eq!(e["field"], field, "{e}");
        assert!(e["message"].as_str().unwrap().contains(says), "{e}");
    };
    let mut c = camera.clone();
    c["K"] = json!(k[..8]);
    bad(c, "/calibration/cameras/0/K", "expected 9 numbers, got 8");
    let mut c = camera.clone();
    c["distortion_model"] = json!("fisheye62");
    bad(c, "/calibration/cameras/0/distortion_model", "fisheye62");
    let mut c = camera.clone();
    let mut singular = t;
    singular[0..3].copy_from_slice(&[0.0, 0.0, 0.0]);
    c["lidar_to_camera"]["matrix"] = json!(singular);
    bad(
        c,
        "/calibration/cameras/0/lidar_to_camera/matrix",
        "not invertible",
    );
    let mut c = camera.clone();
    c["K"][0] = json!(0.0);
    c["D"] = json!([0.1, 0, 0, 0, 0]);
    bad(c, "/calibration/cameras/0/K", "zero focal length");
    let r = srv.post_json(
        "/api/v1/jobs",
        &json!({"bag": "none", "config": {"calibration": {"files": [{"path": "/etc/passwd"}]}}}),
    );
    assert_eq!(r.status, 422);
    assert_eq!(r.json()["error"]["field"], "/calibration/files");

    let up = srv.upload_file(&nocalib.join("kitti_dev_nocalib.mcap"), "nocalib.mcap");
    assert_eq!(up.status, 201, "{}", String::from_utf8_lossy(&up.body));
    let bag_id = up.json()["id"].as_str().unwrap().to_string();
    let job = srv.create_job(&bag_id, json!({"calibration": {"cameras": [camera]}}));
    let j = srv.wait_final(&job, std::time::Duration::from_secs(300));
    assert_eq!(j["state"], "succeeded", "{j}");
    let got = dir.path().join("job");
    srv.download_dataset(&job, &got);
    assert_same_dataset(&base, &got);
}

#[test]
fn rectified_mode_end_to_end_keeps_boxes_in_the_rectified_image_off_the_border() {
    let dir = scratch("rectified");
    let out = dir.path().join("o");
    let s = run_ok(&bag("pjlab_distorted"), &out, &["--rectify", "--json"]);
    let cam = &s["cameras"][0];
    assert_eq!(cam["mode"], "rectified");
    assert_eq!(cam["distortion"]["model"], "none");
    assert_eq!(s["config"]["camera_options"]["*"]["mode"], "rectified");
    let boxes = read_boxes(&out);
    assert!(!boxes.is_empty(), "the PJLab street has cars");
    let p = plan_of("pjlab_distorted", &common::config());
    let table = Rectifier::new(&p.cameras[0].raw_model).unwrap();
    for b in &boxes {
        assert!(b.bbox[0] >= 0.0 && b.bbox[1] >= 0.0 && b.bbox[2] <= 1920.0 && b.bbox[3] <= 1200.0);
        assert!(table.border_fraction(&b.bbox) <= 0.5, "{b:?}");
    }
    let points = read_points(&out);
    assert_eq!(points.len(), 78238);
    assert_eq!(
        points.iter().filter(|p| p.label.is_some()).count() as u64,
        s["points_labelled"].as_u64().unwrap()
    );
    // The frame viewer shows the image the boxes belong to: the rectified one.
    let viewer = lidarlabel_worker::FrameViewer::open(&out, Some(&bag("pjlab_distorted"))).unwrap();
    let shown = viewer
        .image(0, 0)
        .unwrap()
        .expect("the sweep has its image");
    let pj = lidarlabel_worker::Bag::open(&bag("pjlab_distorted")).unwrap();
    let mut raw = None;
    let topics = ["/center_camera/image_raw/compressed".to_string()].into();
    pj.read(&topics, |m| -> Result<(), lidarlabel_worker::BagError> {
        let msg: lidarlabel_worker::msgs::CompressedImage = lidarlabel_worker::msgs::decode(
            lidarlabel_worker::msgs::types::COMPRESSED_IMAGE,
            m.data,
        )
        .unwrap();
        raw = Some(lidarlabel_worker::decode_compressed(&msg).unwrap());
        Ok(())
    })
    .unwrap();
    let raw = raw.expect("the PJLab image");
    assert_eq!(shown.data, table.apply(&raw).data);
    assert_ne!(shown.data, raw.data);
    // ... and so does the KITTI export, whose calib is the rectified camera's.
    let kitti = dir.path().join("kitti");
    let o = lidarlabel(&[
        "export",
        "--input",
        out.to_str().unwrap(),
        "--format",
        "kitti",
        "--out",
        kitti.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = std::fs::read_dir(kitti.join("training/image_2"))
        .unwrap()
        .next()
        .expect("one image")
        .unwrap()
        .path();
    let exported = lidarlabel_worker::load_image(&png).unwrap();
    assert_eq!(exported.data, shown.data);
}

#[test]
fn time_offsets_shift_pairing_per_camera_and_the_summary_reports_skew() {
    let dir = scratch("time");
    // KITTI images are 5.2, 4.6, 5.9 ms after their sweeps: with −5 ms they are 0.2, 0.4, 0.9 ms.
    let out = dir.path().join("offset");
    let flag = format!("{KITTI_IMAGE}=-5");
    let s = run_ok(
        &bag("kitti_dev"),
        &out,
        &[
            "--detections",
            &label2(),
            "--sync-tolerance-ms",
            "1",
            "--time-offset-ms",
            &flag,
        ],
    );
    let c = &s["cameras"][0];
    assert_eq!(c["frames_matched"], 3);
    assert_eq!(c["time_offset_ms"], -5.0);
    assert!(
        (c["max_skew_ms"].as_f64().unwrap() - 0.9).abs() < 1e-9,
        "{c}"
    );
    assert!(
        (c["mean_skew_ms"].as_f64().unwrap() - 0.5).abs() < 1e-9,
        "{c}"
    );
    let out = dir.path().join("plain");
    let s = run_ok(
        &bag("kitti_dev"),
        &out,
        &["--detections", &label2(), "--sync-tolerance-ms", "1"],
    );
    assert_eq!(s["cameras"][0]["frames_matched"], 0);
    assert!((s["cameras"][0]["max_skew_ms"].as_f64().unwrap()).abs() < 1e-12);

    // Six cameras: pushing one past the tolerance drops only that camera from the sweep.
    let mut cfg = common::config();
    cfg.camera_options
        .entry("/CAM_BACK/image_rect_compressed".into())
        .or_default()
        .time_offset_ms = 80.0;
    let p = plan_of("nuscenes_6cam", &cfg);
    assert_eq!(p.cameras.len(), 6);
    let unpaired: Vec<&str> = p
        .cameras
        .iter()
        .zip(&p.frames[0].images)
        .filter(|(_, i)| i.is_none())
        .map(|(c, _)| c.topic.as_str())
        .collect();
    assert_eq!(unpaired, vec!["/CAM_BACK/image_rect_compressed"]);
}

#[test]
fn bad_calibration_files_fail_with_one_line_naming_the_field() {
    let dir = scratch("badcalib");
    let nocalib = bag("kitti_dev_nocalib");
    let kitti = std::fs::read_to_string(nocalib.join("calib_kitti.txt")).unwrap();
    let (t, k) = kitti_transform();
    let doc = |cam: Value| json!({"cameras": [cam]}).to_string();
    let cam = json!({"width": 1242, "height": 375, "K": k, "lidar_to_camera": {"matrix": t}});
    let with = |key: &str, v: Value| {
        let mut c = cam.clone();
        c[key] = v;
        doc(c)
    };
    let r0 = kitti
        .lines()
        .find(|l| l.starts_with("R0_rect:"))
        .unwrap()
        .to_string();
    let mut shear = t;
    shear[1] += 0.3;
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "singular.txt",
            kitti.replace(&r0, "R0_rect: 1 0 0 0 1 0 0 0 0"),
            "calibration R0_rect: rotation is not invertible",
        ),
        (
            "nan.yaml",
            "cameras:\n  - width: 1242\n    height: 375\n    K: [.nan, 0, 609.5593, 0, 721.5377, 172.854, 0, 0, 1]\n"
                .to_string(),
            "calibration cameras[0].K: holds a non-finite value (NaN)",
        ),
        ("short.json", with("K", json!(k[..8])), "calibration cameras[0].K: expected 9 numbers, got 8"),
        (
            "model.json",
            with("distortion_model", json!("fisheye62")),
            "calibration cameras[0].distortion_model: 'fisheye62' is not a supported distortion model",
        ),
        (
            "shear.json",
            with("lidar_to_camera", json!({"matrix": shear})),
            "calibration cameras[0].lidar_to_camera.matrix: rotation is not orthonormal",
        ),
        (
            "size.json",
            with("lidar_to_camera", json!({"matrix": t[..9]})),
            "calibration cameras[0].lidar_to_camera.matrix: expected 16 numbers (4×4) or 12 (3×4), got 9",
        ),
        (
            "camera_info.yaml",
            format!(
                "image_width: 1242\nimage_height: 375\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {k:?}\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n"
            ),
            "calibration projection_matrix.data: rows × cols is 3×4 but there are 11 numbers",
        ),
        ("garbage.txt", "hello: world\n".into(), "not a calibration"),
    ];
    for (name, text, says) in cases {
        let f = write(dir.path(), name, &text);
        let out = dir.path().join(format!("out-{name}"));
        let o = lidarlabel(&[
            "run",
            nocalib.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--detections",
            &label2(),
            "--calibration",
            f.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{name}: one line: {err}");
        assert!(err.contains(says), "{name}: {err}");
        assert!(!out.exists(), "{name}: nothing is left behind");
    }
    // Two cameras and a file that does not say which: the topic must be named.
    let f = write(dir.path(), "k.txt", &kitti);
    let mut cfg = common::config();
    cfg.calibration = Some(CalibrationConfig {
        files: vec![CalibrationFileRef {
            path: f,
            topic: None,
        }],
        cameras: Vec::new(),
    });
    let b = Bag::open(&bag("nuscenes_6cam")).unwrap();
    let e = plan(&b, &cfg).unwrap_err().to_string();
    assert!(e.contains("name the image topic"), "{e}");
}

#[test]
fn the_calibration_schema_is_the_one_in_the_config_schema() {
    let load = |n: &str| -> Value {
        serde_json::from_str(
            &std::fs::read_to_string(common::root().join("schemas").join(n)).unwrap(),
        )
        .unwrap()
    };
    let (cal, cfg) = (load("calibration.schema.json"), load("config.schema.json"));
    for def in [
        "calibration_camera",
        "calibration_numbers",
        "calibration_extrinsic",
    ] {
        assert_eq!(cal["$defs"][def], cfg["$defs"][def], "{def}");
    }
    // Every field of a camera is in the schema, and the schema's names are the code's.
    let props: Vec<&String> = cal["$defs"]["calibration_camera"]["properties"]
        .as_object()
        .unwrap()
        .keys()
        .collect();
    let full = json!({"topic": "/a", "width": 1, "height": 1, "K": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "D": [], "distortion_model": "none", "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "P": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], "lidar_to_camera": {"translation": [0, 0, 0], "quaternion": [0, 0, 0, 1]}});
    let parsed: CameraCalibration = serde_json::from_value(full.clone()).unwrap();
    let back = serde_json::to_value(&parsed).unwrap();
    let mut keys: Vec<&String> = back.as_object().unwrap().keys().collect();
    keys.sort();
    let mut p = props.clone();
    p.sort();
    assert_eq!(keys, p);
    assert_eq!(
        cal["$defs"]["calibration_camera"]["properties"]["distortion_model"]["enum"],
        json!(lidarlabel_worker::DISTORTION_MODELS)
    );
}
