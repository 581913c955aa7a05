//! KITTI object layout: `training/{velodyne,label_2,calib,image_2}/NNNNNN.*` and
//! `ImageSets/{train,val}.txt`; and KITTI's tracking layout, one sequence per job:
//! `training/{velodyne,image_02}/SSSS/NNNNNN.*`, `training/label_02/SSSS.txt` (each line the
//! object line with its frame and track in front), `training/calib/SSSS.txt`.
//!
//! Labels are written as the exact inverse of what OpenPCDet and MMDetection3D do when they
//! read KITTI (`boxes3d_kitti_camera_to_lidar`: location to LiDAR through the calib, z += h/2,
//! heading = -(π/2 + rotation_y)), so their readers give back our boxes. The calib file is
//! that of the reference camera: P0..P3 = its P, R0_rect = I, Tr_velo_to_cam = the LiDAR →
//! camera transform, so `P2 · R0_rect · Tr_velo_to_cam` projects like the pipeline did.

use std::collections::HashSet;
use std::fmt::Write as _;

use nalgebra::Point3;

use super::{
    image_sets, mapped_boxes, numbering, ExportError, FrameReader, JobBag, Request, Sink, Stats,
};
use crate::calib::CameraCalib;

fn wrap_pi(mut a: f64) -> f64 {
    use std::f64::consts::PI;
    while a >= PI {
        a -= 2.0 * PI;
    }
    while a < -PI {
        a += 2.0 * PI;
    }
    a
}

fn row34(m: &[[f64; 4]; 3]) -> String {
    m.iter()
        .flatten()
        .map(|v| format!("{v:.12e}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The calib file of a reference camera.
pub fn calib_text(c: &CameraCalib, imu_to_velo: [[f64; 4]; 3]) -> String {
    let p = &c.model.p;
    let pm = [
        [p[0], p[1], p[2], p[3]],
        [p[4], p[5], p[6], p[7]],
        [p[8], p[9], p[10], p[11]],
    ];
    let r = c.cam_from_lidar.rotation.to_rotation_matrix();
    let t = c.cam_from_lidar.translation.vector;
    let tr = [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]]);
    let mut s = String::new();
    for k in ["P0", "P1", "P2", "P3"] {
        let _ = writeln!(s, "{k}: {}", row34(&pm));
    }
    let _ = writeln!(
        s,
        "R0_rect: {}",
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0f64]
            .map(|v| format!("{v:.12e}"))
            .join(" ")
    );
    let _ = writeln!(s, "Tr_velo_to_cam: {}", row34(&tr));
    let _ = writeln!(s, "Tr_imu_to_velo: {}", row34(&imu_to_velo));
    s
}

/// One KITTI label line of a box (LiDAR frame) for the reference camera.
pub fn label_line(
    kind: &str,
    b: &crate::dataset::BoxRow,
    c: &CameraCalib,
    ref_camera: &str,
) -> String {
    let (x, y, z) = (b.xyz[0] as f64, b.xyz[1] as f64, b.xyz[2] as f64);
    let [l, w, h] = b.lwh.map(|v| v as f64);
    let bottom = c.cam_from_lidar * Point3::new(x, y, z - h / 2.0);
    let ry = wrap_pi(-(b.yaw as f64) - std::f64::consts::FRAC_PI_2);
    let alpha = wrap_pi(-(-y).atan2(x) + ry);
    let bbox = if from_image(b, ref_camera) {
        b.bbox.map(|v| v as f64)
    } else {
        projected_bbox(b, c)
    };
    format!(
        "{kind} 0.00 0 {alpha:.6} {:.2} {:.2} {:.2} {:.2} {h:.6} {w:.6} {l:.6} {:.6} {:.6} {:.6} {ry:.6} {:.4}",
        bbox[0], bbox[1], bbox[2], bbox[3], bottom.x, bottom.y, bottom.z, b.score
    )
}

/// Whether a box's own 2D box is its KITTI one: it came from the reference camera and no
/// person changed it (a changed box may have moved: its projection is its 2D box then).
fn from_image(b: &crate::dataset::BoxRow, ref_camera: &str) -> bool {
    b.camera == ref_camera && b.review != Some(crate::dataset::Review::Changed)
}

/// The image rectangle of a box's corners that lie in front of the camera, clipped.
fn projected_bbox(b: &crate::dataset::BoxRow, c: &CameraCalib) -> [f64; 4] {
    let mut r = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in crate::fusion::quality::corners(&b.box3d()) {
        if let Some((uv, _)) = c.project_lidar_point(p, 0.1) {
            r = [
                r[0].min(uv[0]),
                r[1].min(uv[1]),
                r[2].max(uv[0]),
                r[3].max(uv[1]),
            ];
        }
    }
    if !r[0].is_finite() {
        return [0.0; 4];
    }
    let (wi, he) = (c.model.width as f64, c.model.height as f64);
    [
        r[0].clamp(0.0, wi),
        r[1].clamp(0.0, he),
        r[2].clamp(0.0, wi),
        r[3].clamp(0.0, he),
    ]
}

fn imu_to_velo(jb: &JobBag) -> [[f64; 4]; 3] {
    let lidar = &jb.plan.lidar_frame_id;
    match jb.plan.tf.lookup(
        lidar,
        "imu_link",
        jb.plan.frames.first().map(|f| f.stamp_ns).unwrap_or(0),
    ) {
        Ok(t) => {
            let r = t.rotation.to_rotation_matrix();
            let v = t.translation.vector;
            [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)], v[i]])
        }
        Err(_) => [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
    }
}

/// `--reference-camera all`: the cameras of the request's first job, each exported as a KITTI
/// tree of its own under the directory named by [`camera_dir`].
const ALL: &str = "all";

/// The directory of a camera's KITTI tree with `--reference-camera all`: its name, with the
/// characters a path cannot hold replaced.
pub fn camera_dir(name: &str) -> String {
    let s: String = name
        .trim_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.starts_with('.') {
        format!("camera_{s}")
    } else {
        s
    }
}

/// A sink writing under a directory of another.
struct Under<'a> {
    sink: &'a mut dyn Sink,
    dir: String,
}

impl Sink for Under<'_> {
    fn put(&mut self, path: &str, data: &[u8]) -> Result<(), ExportError> {
        self.sink.put(&format!("{}/{path}", self.dir), data)
    }
    fn put_file(&mut self, path: &str, src: &std::path::Path) -> Result<(), ExportError> {
        self.sink.put_file(&format!("{}/{path}", self.dir), src)
    }
}

/// With `all`, runs `one` once per camera of the first job, each under its camera's directory.
fn per_camera(
    req: &Request,
    sink: &mut dyn Sink,
    one: fn(&Request, &mut dyn Sink) -> Result<Stats, ExportError>,
) -> Result<Stats, ExportError> {
    if req.reference_camera.as_deref() != Some(ALL) {
        return one(req, sink);
    }
    let Some(first) = req.jobs.first() else {
        return one(req, sink);
    };
    let names: Vec<String> = JobBag::open(first)?
        .plan
        .cameras
        .iter()
        .map(|c| c.name.clone())
        .collect();
    let mut total = Stats::default();
    for name in names {
        let mut r = req.clone();
        r.reference_camera = Some(name.clone());
        let mut under = Under {
            sink: &mut *sink,
            dir: camera_dir(&name),
        };
        let s = one(&r, &mut under)?;
        total.files += s.files;
        total.frames = total.frames.max(s.frames);
        total.objects += s.objects;
    }
    Ok(total)
}

/// Whether the reference camera sees a box: its centre in front of the camera and its
/// projection on the image. KITTI labels only what its camera sees; a box of another camera
/// would get no 2D box and, behind this one, a negative depth.
fn seen_by(b: &crate::dataset::BoxRow, c: &CameraCalib, ref_camera: &str) -> bool {
    if from_image(b, ref_camera) {
        return true;
    }
    let centre = c.cam_from_lidar * Point3::new(b.xyz[0] as f64, b.xyz[1] as f64, b.xyz[2] as f64);
    let r = projected_bbox(b, c);
    centre.z > 0.1 && r[2] > r[0] && r[3] > r[1]
}

pub fn export(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    per_camera(req, sink, export_one)
}

pub fn export_tracking(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    per_camera(req, sink, export_tracking_one)
}

fn export_one(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let mut stats = Stats::default();
    let ids = numbering(req);
    let mut next_id = 0u64;
    let mut sets = Vec::with_capacity(ids.len());
    for job in &req.jobs {
        let jb = JobBag::open(job)?;
        let cam = jb.camera(&job.job, req.reference_camera.as_deref())?;
        let cam_name = jb.plan.cameras[cam].name.clone();
        let imu = imu_to_velo(&jb);
        let first_id = next_id;
        let mut reader = FrameReader::open(job, req.min_quality)?;
        while let Some(fd) = reader.next_frame()? {
            let id = first_id + fd.frame as u64;
            let calib = jb.calib(&job.job, fd.frame, cam)?;
            let mut bin = Vec::with_capacity(fd.xyzi.len() * 16);
            for p in fd.xyzi.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
                for v in p {
                    bin.extend_from_slice(&v.to_le_bytes());
                }
            }
            sink.put(&format!("training/velodyne/{id:06}.bin"), &bin)?;
            let mut labels = String::new();
            for (kind, b) in mapped_boxes(&req.classes, &fd.boxes) {
                if !seen_by(b, &calib, &cam_name) {
                    continue;
                }
                labels.push_str(&label_line(&kind, b, &calib, &cam_name));
                labels.push('\n');
                stats.objects += 1;
            }
            sink.put(&format!("training/label_2/{id:06}.txt"), labels.as_bytes())?;
            sink.put(
                &format!("training/calib/{id:06}.txt"),
                calib_text(&calib, imu).as_bytes(),
            )?;
            sets.push((
                id,
                job.subsets
                    .get(fd.frame as usize)
                    .copied()
                    .unwrap_or(super::Subset::Train),
            ));
            stats.frames += 1;
            stats.files += 3;
        }
        let cams: HashSet<usize> = [cam].into();
        jb.images(&job.job, &cams, |frame, _, img| {
            let png = super::encode_png(&img)?;
            sink.put(
                &format!("training/image_2/{:06}.png", first_id + frame as u64),
                &png,
            )?;
            stats.files += 1;
            Ok(())
        })?;
        next_id += job.frames as u64;
    }
    debug_assert!(ids.len() as u64 >= stats.frames);
    let (train, val) = image_sets(&sets);
    sink.put("ImageSets/train.txt", train.as_bytes())?;
    sink.put("ImageSets/val.txt", val.as_bytes())?;
    stats.files += 2;
    Ok(stats)
}

/// The KITTI tracking layout: each job a sequence (`SSSS`, in the request's job order), its
/// frames numbered from 0, one calib per sequence (its first frame's), and
/// `ImageSets/{train,val}.txt` listing the sequences by the subset of their first frame (KITTI
/// splits tracking data by sequence: a split by job keeps it).
fn export_tracking_one(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let mut stats = Stats::default();
    let mut sets = Vec::with_capacity(req.jobs.len());
    for (seq, job) in req.jobs.iter().enumerate() {
        let jb = JobBag::open(job)?;
        let cam = jb.camera(&job.job, req.reference_camera.as_deref())?;
        let cam_name = jb.plan.cameras[cam].name.clone();
        let imu = imu_to_velo(&jb);
        let mut labels = String::new();
        let mut reader = FrameReader::open(job, req.min_quality)?;
        let mut first = true;
        while let Some(fd) = reader.next_frame()? {
            let calib = jb.calib(&job.job, fd.frame, cam)?;
            if first {
                sink.put(
                    &format!("training/calib/{seq:04}.txt"),
                    calib_text(&calib, imu).as_bytes(),
                )?;
                stats.files += 1;
                first = false;
            }
            let mut bin = Vec::with_capacity(fd.xyzi.len() * 16);
            for p in fd.xyzi.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
                for v in p {
                    bin.extend_from_slice(&v.to_le_bytes());
                }
            }
            sink.put(
                &format!("training/velodyne/{seq:04}/{:06}.bin", fd.frame),
                &bin,
            )?;
            for (kind, b) in mapped_boxes(&req.classes, &fd.boxes) {
                if !seen_by(b, &calib, &cam_name) {
                    continue;
                }
                let _ = writeln!(
                    labels,
                    "{} {} {}",
                    fd.frame,
                    b.track,
                    label_line(&kind, b, &calib, &cam_name)
                );
                stats.objects += 1;
            }
            stats.frames += 1;
            stats.files += 1;
        }
        sink.put(
            &format!("training/label_02/{seq:04}.txt"),
            labels.as_bytes(),
        )?;
        stats.files += 1;
        let cams: HashSet<usize> = [cam].into();
        jb.images(&job.job, &cams, |frame, _, img| {
            let png = super::encode_png(&img)?;
            sink.put(&format!("training/image_02/{seq:04}/{frame:06}.png"), &png)?;
            stats.files += 1;
            Ok(())
        })?;
        sets.push((
            seq as u64,
            job.subsets.first().copied().unwrap_or(super::Subset::Train),
        ));
    }
    let (train, val) = image_sets(&sets);
    let four = |s: String| {
        s.lines()
            .map(|l| format!("{:04}\n", l.parse::<u64>().unwrap_or(0)))
            .collect::<String>()
    };
    sink.put("ImageSets/train.txt", four(train).as_bytes())?;
    sink.put("ImageSets/val.txt", four(val).as_bytes())?;
    stats.files += 2;
    Ok(stats)
}
