//! LiDAR–camera fusion: project the sweep into each camera, gather each 2D box's frustum,
//! denoise it, give every point to at most one object and fit the 3D boxes.
//!
//! Everything here is a pure function over in-memory data: the cloud, the calibration and
//! the detections in, per-point instances and boxes out.

use std::time::{Duration, Instant};

use crate::boxfit::{fit_box, Box3d};
use crate::calib::{CameraCalib, Distortion};
use crate::config::{DenoiseConfig, FusionConfig};
use crate::denoise::denoise;
use crate::detect::Detection;

/// A point that lands inside a camera image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    pub index: u32,
    pub u: f32,
    pub v: f32,
    pub depth: f32,
}

/// Projects every finite point into the camera; returns those inside the image.
pub fn project(xyz: &[[f32; 3]], calib: &CameraCalib, min_depth: f64) -> Vec<Projected> {
    let (w, h) = (calib.model.width as f32, calib.model.height as f32);
    let r = calib.cam_from_lidar.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = calib.cam_from_lidar.translation.vector;
    // Rows of [R | t]: LiDAR → camera.
    let ext: [[f64; 4]; 3] = [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)], t[i]]);
    let mut out = Vec::with_capacity(xyz.len() / 4);
    if calib.model.distortion == Distortion::None {
        // Pinhole: fold P · [R | t] into one 3×4 matrix, applied in f32 (0.1 mm at 100 m,
        // far below a pixel); the depth row stays separate for the min-depth test.
        let p = &calib.model.p;
        let pm: [[f32; 4]; 3] = [0, 1, 2].map(|i| {
            [0, 1, 2, 3].map(|j| {
                let v: f64 = (0..3).map(|k| p[i * 4 + k] * ext[k][j]).sum();
                (v + if j == 3 { p[i * 4 + 3] } else { 0.0 }) as f32
            })
        });
        let dz: [f32; 4] = ext[2].map(|v| v as f32);
        let min_depth = min_depth as f32;
        let dot = |r: &[f32; 4], p: &[f32; 3]| r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + r[3];
        for (i, p) in xyz.iter().enumerate() {
            let depth = dot(&dz, p);
            // NaN fails every comparison, so non-finite points drop out here.
            if depth.is_nan() || depth <= min_depth {
                continue;
            }
            let wz = dot(&pm[2], p);
            let u = dot(&pm[0], p) / wz;
            let v = dot(&pm[1], p) / wz;
            if u >= 0.0 && u < w && v >= 0.0 && v < h {
                out.push(Projected {
                    index: i as u32,
                    u,
                    v,
                    depth,
                });
            }
        }
        return out;
    }
    for (i, p) in xyz.iter().enumerate() {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let c = ext.map(|r| r[0] * x + r[1] * y + r[2] * z + r[3]);
        if c[2] <= min_depth {
            continue;
        }
        let Some([u, v]) = calib.model.project(c) else {
            continue;
        };
        let (u, v) = (u as f32, v as f32);
        if u >= 0.0 && u < w && v >= 0.0 && v < h {
            out.push(Projected {
                index: i as u32,
                u,
                v,
                depth: c[2] as f32,
            });
        }
    }
    out
}

/// Indices of the projected points inside a 2D box (edges included).
pub fn frustum(projected: &[Projected], bbox: &[f32; 4]) -> Vec<u32> {
    projected
        .iter()
        .filter(|p| p.u >= bbox[0] && p.u <= bbox[2] && p.v >= bbox[1] && p.v <= bbox[3])
        .map(|p| p.index)
        .collect()
}

/// One camera's view of a sweep.
pub struct CameraView<'a> {
    pub camera: usize,
    pub calib: &'a CameraCalib,
    pub detections: &'a [Detection],
}

/// A labelled object of a sweep.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Instance {
    /// ≥ 1, unique within the frame.
    pub id: u32,
    pub class_id: usize,
    pub score: f32,
    pub camera: usize,
    pub bbox2d: [f32; 4],
    pub box3d: Box3d,
    pub num_points: u32,
}

/// Labels of one sweep.
#[derive(Debug, Clone, Default)]
pub struct FrameLabels {
    /// Per point: 0 = unlabelled, else the `id` of its instance.
    pub instance: Vec<u32>,
    pub instances: Vec<Instance>,
    /// Points inside at least one frustum.
    pub num_candidates: u32,
    pub num_labelled: u32,
    pub timings: FusionTimings,
}

#[derive(Debug, Clone, Copy, Default)]
pub struct FusionTimings {
    pub project: Duration,
    pub denoise: Duration,
    pub boxes: Duration,
}

/// Labels one sweep from its camera views.
///
/// Overlap rule: a point inside the kept set of several objects goes to the **nearer** one,
/// where an object's distance is the median range (from the LiDAR origin) of its kept
/// points; equal distances go to the higher detection score. A nearer object occludes what
/// is behind it, so a point both could explain is far more likely on the front one.
pub fn label_frame(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
) -> FrameLabels {
    let n = xyz.len();
    let mut timings = FusionTimings::default();
    let t0 = Instant::now();
    let mut candidate = vec![false; n];
    // (kept point indices, median range, view, detection)
    let mut claims: Vec<(Vec<u32>, f32, usize, usize)> = Vec::new();
    let mut frustums: Vec<(usize, usize, Vec<u32>)> = Vec::new();
    for (vi, view) in views.iter().enumerate() {
        if view.detections.is_empty() {
            continue;
        }
        let projected = project(xyz, view.calib, fusion.min_depth);
        for (di, det) in view.detections.iter().enumerate() {
            let f = frustum(&projected, &det.bbox);
            for &i in &f {
                candidate[i as usize] = true;
            }
            frustums.push((vi, di, f));
        }
    }
    timings.project = t0.elapsed();

    let t1 = Instant::now();
    for (vi, di, f) in frustums {
        if f.is_empty() {
            continue;
        }
        let pts: Vec<[f32; 3]> = f.iter().map(|&i| xyz[i as usize]).collect();
        let kept: Vec<u32> = denoise(&pts, dn).into_iter().map(|k| f[k]).collect();
        if kept.is_empty() {
            continue;
        }
        let mut ranges: Vec<f32> = kept
            .iter()
            .map(|&i| {
                let p = xyz[i as usize];
                (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
            })
            .collect();
        let mid = ranges.len() / 2;
        let median = *ranges.select_nth_unstable_by(mid, f32::total_cmp).1;
        claims.push((kept, median, vi, di));
    }
    claims.sort_by(|a, b| {
        let sa = views[a.2].detections[a.3].score;
        let sb = views[b.2].detections[b.3].score;
        a.1.total_cmp(&b.1).then(sb.total_cmp(&sa))
    });
    let mut instance = vec![0u32; n];
    let mut members: Vec<Vec<u32>> = Vec::new();
    let mut owners: Vec<(usize, usize)> = Vec::new();
    for (kept, _, vi, di) in &claims {
        let id = members.len() as u32 + 1;
        let mine: Vec<u32> = kept
            .iter()
            .copied()
            .filter(|&i| instance[i as usize] == 0)
            .collect();
        if mine.is_empty() {
            continue;
        }
        for &i in &mine {
            instance[i as usize] = id;
        }
        members.push(mine);
        owners.push((*vi, *di));
    }
    timings.denoise = t1.elapsed();

    let t2 = Instant::now();
    let mut instances = Vec::with_capacity(members.len());
    let mut num_labelled = 0u32;
    for (k, (pts_idx, (vi, di))) in members.iter().zip(&owners).enumerate() {
        let det = &views[*vi].detections[*di];
        let pts: Vec<[f32; 3]> = pts_idx.iter().map(|&i| xyz[i as usize]).collect();
        num_labelled += pts.len() as u32;
        instances.push(Instance {
            id: k as u32 + 1,
            class_id: det.class_id,
            score: det.score,
            camera: views[*vi].camera,
            bbox2d: det.bbox,
            box3d: fit_box(&pts),
            num_points: pts.len() as u32,
        });
    }
    timings.boxes = t2.elapsed();
    FrameLabels {
        instance,
        instances,
        num_candidates: candidate.iter().filter(|c| **c).count() as u32,
        num_labelled,
        timings,
    }
}
