//! LiDAR–camera fusion: project the sweep into each camera, gather each 2D box's frustum,
//! denoise it, give every point to at most one object and fit the 3D boxes.
//!
//! Everything here is a pure function over in-memory data: the cloud, the calibration and
//! the detections in, per-point instances and boxes out.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use crate::boxfit::{fit_box, fit_lshape, size_prior, Box3d};
use crate::calib::{CameraCalib, Distortion};
use crate::config::{DenoiseConfig, DenoiseMethod, FusionConfig};
use crate::denoise::{denoise, in_footprint, object_points, ContextPoints, Explanation, Seed};
use crate::detect::Detection;
use crate::ground::{Ground, GroundParams};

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

/// Labels one sweep from its camera views. `class_names` name the detections' class ids
/// (the class size priors of the box fit go by name).
///
/// `none` and `kmeans` look at each frustum alone; a point kept by several objects then goes
/// to the **nearer** one, where an object's distance is the median range (from the LiDAR
/// origin) of its kept points, and equal distances go to the higher detection score: a
/// nearer object occludes what is behind it, so a point both could explain is far more
/// likely on the front one. `ground`, `cluster` and `geometric` first fit the ground of the
/// whole sweep; `geometric` resolves the boxes front to back (see [`label_scene`]).
pub fn label_frame(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
    class_names: &[String],
) -> FrameLabels {
    match dn.method {
        DenoiseMethod::None | DenoiseMethod::Kmeans => label_per_frustum(xyz, views, fusion, dn),
        DenoiseMethod::Ground | DenoiseMethod::Cluster | DenoiseMethod::Geometric => {
            label_scene(xyz, views, fusion, dn, class_names)
        }
    }
}

/// A claim on points by one detection: (kept point indices, view, detection).
type Claim = (Vec<u32>, usize, usize);

/// Claims resolved: per point its instance (0 = none), each instance's points, and the
/// (view, detection) of each.
type Resolved = (Vec<u32>, Vec<Vec<u32>>, Vec<(usize, usize)>);

/// The overlap rule of `none` and `kmeans`: every point to the nearest claim.
fn resolve_by_range(xyz: &[[f32; 3]], views: &[CameraView<'_>], claims: Vec<Claim>) -> Resolved {
    let mut ranged: Vec<(Claim, f32)> = claims
        .into_iter()
        .map(|c| {
            let mut ranges: Vec<f32> =
                c.0.iter()
                    .map(|&i| {
                        let p = xyz[i as usize];
                        (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
                    })
                    .collect();
            let mid = ranges.len() / 2;
            let median = *ranges.select_nth_unstable_by(mid, f32::total_cmp).1;
            (c, median)
        })
        .collect();
    ranged.sort_by(|a, b| {
        let sa = views[a.0 .1].detections[a.0 .2].score;
        let sb = views[b.0 .1].detections[b.0 .2].score;
        a.1.total_cmp(&b.1).then(sb.total_cmp(&sa))
    });
    let mut instance = vec![0u32; xyz.len()];
    let mut members: Vec<Vec<u32>> = Vec::new();
    let mut owners: Vec<(usize, usize)> = Vec::new();
    for ((kept, vi, di), _) in &ranged {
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
    (instance, members, owners)
}

fn label_per_frustum(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
) -> FrameLabels {
    let n = xyz.len();
    let mut timings = FusionTimings::default();
    let t0 = Instant::now();
    let mut candidate = vec![false; n];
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
    let mut claims: Vec<Claim> = Vec::new();
    for (vi, di, f) in frustums {
        if f.is_empty() {
            continue;
        }
        let pts: Vec<[f32; 3]> = f.iter().map(|&i| xyz[i as usize]).collect();
        let kept: Vec<u32> = denoise(&pts, dn).into_iter().map(|k| f[k]).collect();
        if !kept.is_empty() {
            claims.push((kept, vi, di));
        }
    }
    let (instance, members, owners) = resolve_by_range(xyz, views, claims);
    timings.denoise = t1.elapsed();

    let t2 = Instant::now();
    let instances = members
        .iter()
        .zip(&owners)
        .enumerate()
        .map(|(k, (pts_idx, &(vi, di)))| {
            let pts: Vec<[f32; 3]> = pts_idx.iter().map(|&i| xyz[i as usize]).collect();
            instance_of(k, views, vi, di, fit_box(&pts), pts.len())
        })
        .collect();
    timings.boxes = t2.elapsed();
    finish(instance, instances, &candidate, timings)
}

fn instance_of(
    k: usize,
    views: &[CameraView<'_>],
    vi: usize,
    di: usize,
    box3d: Box3d,
    num_points: usize,
) -> Instance {
    let det = &views[vi].detections[di];
    Instance {
        id: k as u32 + 1,
        class_id: det.class_id,
        score: det.score,
        camera: views[vi].camera,
        bbox2d: det.bbox,
        box3d,
        num_points: num_points as u32,
    }
}

fn finish(
    instance: Vec<u32>,
    instances: Vec<Instance>,
    candidate: &[bool],
    timings: FusionTimings,
) -> FrameLabels {
    FrameLabels {
        num_labelled: instances.iter().map(|i| i.num_points).sum(),
        num_candidates: candidate.iter().filter(|c| **c).count() as u32,
        instance,
        instances,
        timings,
    }
}

/// One detection's context: the points whose pixel lies in its 2D box grown by the margin.
struct Context {
    view: usize,
    det: usize,
    idx: Vec<u32>,
    uv: Vec<[f32; 2]>,
    depth: Vec<f32>,
    in_box: Vec<bool>,
}

/// An object of the scene being built.
struct SceneObject {
    points: Vec<u32>,
    view: usize,
    det: usize,
    box3d: Box3d,
}

/// `ground`, `cluster`, `geometric`.
///
/// The ground of the sweep is fitted once, over every point in view of a camera with
/// detections (a RANSAC plane refined by a local grid, [`Ground`]); ground points never
/// take a label. `ground` keeps the rest of each frustum. `cluster` and `geometric` cluster
/// each box's non-ground context points (the box and a margin around it) with a
/// range-adaptive radius and keep the cluster that best explains the box, with the
/// fragments that belong to it ([`object_points`]).
///
/// `geometric` resolves the boxes front to back: sorted by the bottom edge of their 2D box,
/// lowest first (on flat ground the nearer object's foot is lower in the image), each box
/// sees only the points no box before it took, so a car seen through a gap cannot take the
/// points of the car in front. A box that an object already labelled explains better than
/// any free cluster is a second detection of it (YOLOX often calls one vehicle both car and
/// truck): it adds to that object what it alone sees, and makes none of its own; the
/// object's highest-scoring box names it. Its boxes are L-shape fits grown to class size
/// priors on the local ground ([`fit_lshape`]).
fn label_scene(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
    class_names: &[String],
) -> FrameLabels {
    let n = xyz.len();
    let mut timings = FusionTimings::default();
    let t0 = Instant::now();
    let mut candidate = vec![false; n];
    let mut in_view = vec![false; n];
    let mut contexts: Vec<Context> = Vec::new();
    let m = dn.box_margin;
    for (vi, view) in views.iter().enumerate() {
        if view.detections.is_empty() {
            continue;
        }
        let projected = project(xyz, view.calib, fusion.min_depth);
        for p in &projected {
            in_view[p.index as usize] = true;
        }
        for (di, det) in view.detections.iter().enumerate() {
            let b = &det.bbox;
            let (mw, mh) = ((b[2] - b[0]) * m, (b[3] - b[1]) * m);
            let grown = [b[0] - mw, b[1] - mh, b[2] + mw, b[3] + mh];
            let mut c = Context {
                view: vi,
                det: di,
                idx: Vec::new(),
                uv: Vec::new(),
                depth: Vec::new(),
                in_box: Vec::new(),
            };
            for p in &projected {
                if p.u >= grown[0] && p.u <= grown[2] && p.v >= grown[1] && p.v <= grown[3] {
                    let inside = p.u >= b[0] && p.u <= b[2] && p.v >= b[1] && p.v <= b[3];
                    if inside {
                        candidate[p.index as usize] = true;
                    }
                    c.idx.push(p.index);
                    c.uv.push([p.u, p.v]);
                    c.depth.push(p.depth);
                    c.in_box.push(inside);
                }
            }
            contexts.push(c);
        }
    }
    timings.project = t0.elapsed();

    let t1 = Instant::now();
    let view_idx: Vec<u32> = (0..n as u32).filter(|&i| in_view[i as usize]).collect();
    let params = GroundParams {
        seed: dn.seed,
        ..GroundParams::default()
    };
    let ground = Ground::fit(xyz, &view_idx, &params);
    let geometric = dn.method == DenoiseMethod::Geometric;
    let prior_of = |vi: usize, di: usize| {
        class_names
            .get(views[vi].detections[di].class_id)
            .and_then(|n| size_prior(n))
    };
    let fit = |points: &[u32], vi: usize, di: usize| -> Box3d {
        let obj: Vec<[f32; 3]> = points.iter().map(|&i| xyz[i as usize]).collect();
        if !geometric {
            return fit_box(&obj);
        }
        let nn = obj.len().max(1) as f32;
        let (cx, cy) = obj
            .iter()
            .fold((0f32, 0f32), |a, p| (a.0 + p[0] / nn, a.1 + p[1] / nn));
        let gz = ground.as_ref().map(|g| g.z_at(cx, cy));
        fit_lshape(&obj, prior_of(vi, di), gz)
    };
    if geometric {
        // Front to back: the lowest bottom edge first; then the larger box.
        contexts.sort_by(|a, b| {
            let (da, db) = (
                &views[a.view].detections[a.det].bbox,
                &views[b.view].detections[b.det].bbox,
            );
            let area = |d: &[f32; 4]| (d[2] - d[0]) * (d[3] - d[1]);
            db[3].total_cmp(&da[3]).then(area(db).total_cmp(&area(da)))
        });
    }
    let mut instance = vec![0u32; n];
    let mut objects: Vec<SceneObject> = Vec::new();
    let mut box_time = Duration::ZERO;
    for c in &contexts {
        // The context points still free (front to back) and their height above the ground.
        let free: Vec<usize> = (0..c.idx.len())
            .filter(|&k| !geometric || instance[c.idx[k] as usize] == 0)
            .collect();
        let pts: Vec<[f32; 3]> = free.iter().map(|&k| xyz[c.idx[k] as usize]).collect();
        let height: Vec<f32> = pts
            .iter()
            .map(|p| ground.as_ref().map_or(f32::INFINITY, |g| g.height(p)))
            .collect();
        let in_box: Vec<bool> = free.iter().map(|&k| c.in_box[k]).collect();
        let det = &views[c.view].detections[c.det];
        let prior = prior_of(c.view, c.det);
        let (found, extends): (Vec<usize>, Option<usize>) = if dn.method == DenoiseMethod::Ground {
            let found = (0..free.len())
                .filter(|&j| in_box[j] && height[j] >= dn.ground_threshold)
                .collect();
            (found, None)
        } else {
            let uv: Vec<[f32; 2]> = free.iter().map(|&k| c.uv[k]).collect();
            let depth: Vec<f32> = free.iter().map(|&k| c.depth[k]).collect();
            let model = &views[c.view].calib.model;
            let fy = match model.distortion {
                Distortion::None => model.p[5],
                _ => model.k[4],
            } as f32;
            let box_h = det.bbox[3] - det.bbox[1];
            let expected_depth = prior
                .filter(|_| box_h > 1.0 && fy > 0.0)
                .map(|p| fy * p.height / box_h);
            // The objects labelled so far, as they explain this box: every point of an
            // object counts towards its total, not only those near this box.
            let mut taken: Vec<(usize, Explanation)> = Vec::new();
            for k in 0..c.idx.len() {
                let id = instance[c.idx[k] as usize] as usize;
                if id == 0 || !c.in_box[k] {
                    continue;
                }
                let at = match taken.iter().position(|t| t.0 == id - 1) {
                    Some(at) => at,
                    None => {
                        taken.push((id - 1, Explanation::empty()));
                        taken.len() - 1
                    }
                };
                taken[at].1.add(true, c.uv[k], c.depth[k]);
            }
            let seeds: Vec<Seed> = taken
                .into_iter()
                .map(|(o, mut e)| {
                    e.total = objects[o].points.len();
                    Seed {
                        object: o,
                        explanation: e,
                        points: objects[o].points.iter().map(|&i| xyz[i as usize]).collect(),
                    }
                })
                .collect();
            let ctx = ContextPoints {
                xyz: &pts,
                uv: &uv,
                in_box: &in_box,
                height: &height,
                depth: &depth,
                expected_depth,
            };
            match object_points(&ctx, &det.bbox, prior, dn, &seeds) {
                None => (Vec::new(), None),
                Some(found) => (found.points, found.extends),
            }
        };
        if found.is_empty() {
            continue;
        }
        let tb = Instant::now();
        // The detection that leads an object is its highest-scoring one (the contract's
        // rule for one object seen in several boxes); it names the class and its prior.
        let (ov, od) = match extends {
            Some(o) if views[objects[o].view].detections[objects[o].det].score >= det.score => {
                (objects[o].view, objects[o].det)
            }
            _ => (c.view, c.det),
        };
        let mut all: Vec<u32> = found.iter().map(|&j| c.idx[free[j]]).collect();
        if let Some(o) = extends {
            all.extend_from_slice(&objects[o].points);
        }
        let box3d = fit(&all, ov, od);
        // Under the object's footprint, next to its own points (0.5 m cells: the point's
        // and its 8 neighbours), the low points are its own (tyres, sills) down to
        // `object_ground_threshold`; elsewhere they are ground.
        let mut added = found;
        if dn.method != DenoiseMethod::Ground && dn.object_ground_threshold < dn.ground_threshold {
            let cell = |p: &[f32; 3]| ((p[0] / 0.5).floor() as i32, (p[1] / 0.5).floor() as i32);
            let near: HashSet<(i32, i32)> = all.iter().map(|&i| cell(&xyz[i as usize])).collect();
            added.extend((0..free.len()).filter(|&j| {
                let (cx, cy) = cell(&pts[j]);
                in_box[j]
                    && height[j] >= dn.object_ground_threshold
                    && height[j] < dn.ground_threshold
                    && in_footprint(&box3d, &pts[j])
                    && (-1..=1).any(|dx| (-1..=1).any(|dy| near.contains(&(cx + dx, cy + dy))))
            }));
        }
        let mut added: Vec<u32> = added.iter().map(|&j| c.idx[free[j]]).collect();
        added.sort_unstable();
        added.dedup();
        // The box holds all its points: lower its bottom to the lowest one added.
        let mut box3d = box3d;
        let bottom = box3d.center[2] - box3d.height / 2.0;
        let low = added
            .iter()
            .map(|&i| xyz[i as usize][2])
            .fold(bottom, f32::min);
        if low < bottom {
            let top = bottom + box3d.height;
            box3d.center[2] = (low + top) / 2.0;
            box3d.height = top - low;
        }
        box_time += tb.elapsed();
        let o = match extends {
            Some(o) => {
                objects[o].box3d = box3d;
                (objects[o].view, objects[o].det) = (ov, od);
                o
            }
            None => {
                objects.push(SceneObject {
                    points: Vec::new(),
                    view: c.view,
                    det: c.det,
                    box3d,
                });
                objects.len() - 1
            }
        };
        if geometric {
            for &i in &added {
                instance[i as usize] = o as u32 + 1;
            }
        }
        let obj = &mut objects[o];
        obj.points.extend(added);
        obj.points.sort_unstable();
    }
    timings.denoise = t1.elapsed().saturating_sub(box_time);

    let t2 = Instant::now();
    let instances: Vec<Instance>;
    let instance = if geometric {
        instances = objects
            .iter()
            .enumerate()
            .map(|(k, o)| instance_of(k, views, o.view, o.det, o.box3d, o.points.len()))
            .collect();
        instance
    } else {
        // The overlap rule takes points away from some claims: refit every box.
        let claims = objects
            .into_iter()
            .map(|o| (o.points, o.view, o.det))
            .collect();
        let (instance, members, owners) = resolve_by_range(xyz, views, claims);
        instances = members
            .iter()
            .zip(&owners)
            .enumerate()
            .map(|(k, (pts_idx, &(vi, di)))| {
                let pts: Vec<[f32; 3]> = pts_idx.iter().map(|&i| xyz[i as usize]).collect();
                instance_of(k, views, vi, di, fit_box(&pts), pts.len())
            })
            .collect();
        instance
    };
    timings.boxes = t2.elapsed() + box_time;
    finish(instance, instances, &candidate, timings)
}
