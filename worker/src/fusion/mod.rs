//! LiDAR–camera fusion: project the sweep into each camera, gather each 2D box's frustum,
//! denoise it, give every point to at most one object and fit the 3D boxes.
//!
//! Everything here is a pure function over in-memory data: the cloud, the calibration and
//! the detections in, per-point instances and boxes out.

pub mod beyond;
pub mod boxfit;
pub mod cluster;
pub mod denoise;
pub mod ground;
pub mod quality;

use std::collections::{HashMap, HashSet};
use std::time::Duration;

use crate::calib::{CameraCalib, Distortion};
use crate::config::{DenoiseConfig, DenoiseMethod, FusionConfig, SizePriors};
use crate::cputime::ThreadTime;
use crate::detect::candidates::{self, Candidate, Reject, Tallies, Tally};
use crate::detect::Detection;
use crate::fusion::beyond::{at_border, grow_out_of_view, Pool};
use crate::fusion::boxfit::{fit_box, fit_lshape, size_prior, Box3d, SizePrior, PRIOR_SLACK};
use crate::fusion::cluster::Radius;
use crate::fusion::denoise::{
    denoise, in_footprint, object_points, ContextPoints, Explanation, Seed,
};
use crate::fusion::ground::{Ground, GroundParams};
use crate::num::floor_i32;

/// A 2D box this close to the image edge may be cut by it, px.
const BORDER_PX: f32 = 2.0;

/// Boxes of one class overlapping at least this much are two objects ([`same_object`]).
const SAME_CLASS_DISTINCT_IOU: f32 = 0.5;

/// Whether two boxes of one image can be one object detected twice (YOLOX calls a vehicle
/// car and truck, each box a little different): the usual test of detection, IoU ≥ 0.5, or
/// boxes that still overlap (IoU ≥ 0.25) and stand on the same image row (bottom edges
/// within a tenth of the smaller box's height). On flat ground the foot's row gives the
/// depth, so overlapping boxes at one depth are one object; the box of an object hidden
/// behind another ends higher in the image (KITTI's dev frames: a quarter of its height or
/// more).
///
/// Two boxes of one class that overlap that much are two objects, one behind the other: a
/// detector's per-class NMS (`detector.nms_iou`, 0.45) never keeps two boxes of one class
/// and object at IoU ≥ 0.5, and an annotator does not label one object twice. Only boxes of
/// different classes (car and truck) or a partial box (a tile's) are one object's twice.
fn same_object(a: &[f32; 4], b: &[f32; 4], same_class: bool) -> bool {
    let iou = iou_2d(a, b);
    if same_class && iou >= SAME_CLASS_DISTINCT_IOU {
        return false;
    }
    let h = (a[3] - a[1]).min(b[3] - b[1]).max(1.0);
    iou >= 0.5 || (iou >= 0.25 && (a[3] - b[3]).abs() <= 0.1 * h)
}

fn iou_2d(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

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
    /// What the box's quality is judged on ([`quality`]).
    pub evidence: crate::fusion::quality::Evidence,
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
    /// Frustum points that took no label (the object of a box cut by the image border may
    /// also take points outside every frustum, so this is not candidates − labelled).
    pub num_removed: u32,
    /// Every 2D box of the views and its fate, per view in detection order.
    pub candidates: Vec<Candidate>,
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
///
/// Every method ends with the same rule for overlapping cameras: the objects two cameras
/// made of one thing are merged into one instance with one box when their points form one
/// cluster and their union still fits the class ([`merge_groups`]); otherwise they stay
/// apart and the points both claimed went to the nearer one, as within one camera.
pub fn label_frame(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
    class_names: &[String],
) -> FrameLabels {
    match dn.method {
        DenoiseMethod::None | DenoiseMethod::Kmeans => {
            label_per_frustum(xyz, views, fusion, dn, class_names)
        }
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
    class_names: &[String],
) -> FrameLabels {
    let n = xyz.len();
    let mut timings = FusionTimings::default();
    let t0 = ThreadTime::now();
    let mut candidate = vec![false; n];
    let mut tallies = new_tallies(views);
    let mut frustums: Vec<(usize, usize, Vec<u32>)> = Vec::new();
    for (vi, view) in views.iter().enumerate() {
        if view.detections.is_empty() {
            continue;
        }
        let projected = project(xyz, view.calib, fusion.min_depth);
        for (di, det) in view.detections.iter().enumerate() {
            let f = frustum(&projected, &det.bbox);
            tallies[vi][di].in_box = f.len() as u32;
            for &i in &f {
                candidate[i as usize] = true;
            }
            frustums.push((vi, di, f));
        }
    }
    timings.project = t0.elapsed();

    let t1 = ThreadTime::now();
    let mut claims: Vec<Claim> = Vec::new();
    for (vi, di, f) in frustums {
        if f.is_empty() {
            continue;
        }
        let pts: Vec<[f32; 3]> = f.iter().map(|&i| xyz[i as usize]).collect();
        let kept: Vec<u32> = denoise(&pts, dn).into_iter().map(|k| f[k]).collect();
        if !kept.is_empty() {
            tallies[vi][di].reason = None;
            claims.push((kept, vi, di));
        }
    }
    let resolved = resolve_by_range(xyz, views, claims);
    settle(&mut tallies, &resolved);
    let (instance, members, owners, groups) =
        merge_resolved(xyz, views, fusion, class_names, dn.size_priors, resolved);
    let candidates = candidates::resolve(&cameras(views), &tallies, &groups, &owners);
    timings.denoise = t1.elapsed();

    let t2 = ThreadTime::now();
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
    let evidence = EvidenceFrom {
        xyz,
        views,
        ground: None,
    };
    finish(
        instance, instances, &candidate, candidates, timings, evidence,
    )
}

fn new_tallies(views: &[CameraView<'_>]) -> Tallies {
    views
        .iter()
        .map(|v| vec![Tally::default(); v.detections.len()])
        .collect()
}

fn cameras<'a>(views: &[CameraView<'a>]) -> Vec<(usize, &'a [Detection])> {
    views.iter().map(|v| (v.camera, v.detections)).collect()
}

/// After the overlap rule: each box's object is the resolved claim it leads; a box whose
/// claim lost every point has none.
fn settle(tallies: &mut Tallies, (_, members, owners): &Resolved) {
    for t in tallies.iter_mut().flatten() {
        t.member = None;
    }
    for (r, &(vi, di)) in owners.iter().enumerate() {
        let t = &mut tallies[vi][di];
        t.member = Some(r);
        t.labelled = members[r].len() as u32;
    }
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
        evidence: Default::default(),
    }
}

/// What the boxes' quality evidence is gathered from.
struct EvidenceFrom<'a, 'v> {
    xyz: &'a [[f32; 3]],
    views: &'a [CameraView<'v>],
    ground: Option<&'a Ground>,
}

fn finish(
    instance: Vec<u32>,
    mut instances: Vec<Instance>,
    candidate: &[bool],
    candidates: Vec<Candidate>,
    timings: FusionTimings,
    ev: EvidenceFrom<'_, '_>,
) -> FrameLabels {
    let evidence =
        crate::fusion::quality::evidence(ev.xyz, &instance, &instances, ev.views, ev.ground);
    for (i, e) in instances.iter_mut().zip(evidence) {
        i.evidence = e;
    }
    FrameLabels {
        num_labelled: instances.iter().map(|i| i.num_points).sum(),
        num_candidates: candidate.iter().filter(|c| **c).count() as u32,
        num_removed: candidate
            .iter()
            .zip(&instance)
            .filter(|(c, i)| **c && **i == 0)
            .count() as u32,
        instance,
        instances,
        candidates,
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
#[derive(Clone)]
struct SceneObject {
    points: Vec<u32>,
    view: usize,
    det: usize,
    box3d: Box3d,
    /// The (view, detection) of a bicycle or motorcycle box among the object's boxes: with
    /// its rider's box it is one cyclist, whose extent is the cycle's, not a person's.
    cycle: Option<(usize, usize)>,
}

/// The sweep as the cameras with detections see it.
struct Projection {
    /// Per detection, in view and detection order.
    contexts: Vec<Context>,
    /// Per point: inside some detection's box.
    candidate: Vec<bool>,
    /// Per point: in the image of some camera with detections.
    in_view: Vec<bool>,
    /// Per view, which points its image shows: only for views with a box at the image
    /// border, whose object may go on past it (see `beyond`).
    in_image: Vec<Option<Vec<bool>>>,
}

fn project_views(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    dn: &DenoiseConfig,
) -> Projection {
    let n = xyz.len();
    let mut candidate = vec![false; n];
    let mut in_view = vec![false; n];
    let mut contexts: Vec<Context> = Vec::new();
    let mut in_image: Vec<Option<Vec<bool>>> = vec![None; views.len()];
    let m = dn.box_margin;
    for (vi, view) in views.iter().enumerate() {
        if view.detections.is_empty() {
            continue;
        }
        let projected = project(xyz, view.calib, fusion.min_depth);
        for p in &projected {
            in_view[p.index as usize] = true;
        }
        let (w, h) = (view.calib.model.width, view.calib.model.height);
        if dn.method == DenoiseMethod::Geometric
            && view
                .detections
                .iter()
                .any(|d| at_border(&d.bbox, w, h, BORDER_PX))
        {
            let mut mask = vec![false; n];
            for p in &projected {
                mask[p.index as usize] = true;
            }
            in_image[vi] = Some(mask);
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
    Projection {
        contexts,
        candidate,
        in_view,
        in_image,
    }
}

/// What every step after the projection reads: the sweep, its views, the config and the
/// ground.
struct Scene<'a, 'v> {
    xyz: &'a [[f32; 3]],
    views: &'a [CameraView<'v>],
    fusion: &'a FusionConfig,
    dn: &'a DenoiseConfig,
    class_names: &'a [String],
    ground: Option<Ground>,
    geometric: bool,
}

/// The scene as the boxes, front to back, label it.
struct Labelling {
    instance: Vec<u32>,
    /// The points of cycles nobody rides (`Reject::NoRider`): unlabelled, and no one's.
    parked: Vec<bool>,
    objects: Vec<SceneObject>,
    tallies: Tallies,
    box_time: Duration,
}

/// The context points of one box that are still free (front to back), as indices into the
/// context, with their coordinates and their height above the ground.
struct Free {
    free: Vec<usize>,
    pts: Vec<[f32; 3]>,
    height: Vec<f32>,
    in_box: Vec<bool>,
}

impl Scene<'_, '_> {
    fn detection(&self, vi: usize, di: usize) -> &Detection {
        &self.views[vi].detections[di]
    }

    fn class_name(&self, vi: usize, di: usize) -> Option<&str> {
        self.class_names
            .get(self.detection(vi, di).class_id)
            .map(String::as_str)
    }

    fn prior_of(&self, vi: usize, di: usize) -> Option<SizePrior> {
        self.class_name(vi, di)
            .and_then(|n| size_prior(n, self.dn.size_priors))
    }

    /// The ground under an object and the prior its box is fitted to: a road vehicle's by
    /// its measured height, else its class's.
    fn shape(&self, obj: &[[f32; 3]], vi: usize, di: usize) -> (Option<f32>, Option<SizePrior>) {
        let nn = obj.len().max(1) as f32;
        let (cx, cy) = obj
            .iter()
            .fold((0f32, 0f32), |a, p| (a.0 + p[0] / nn, a.1 + p[1] / nn));
        let gz = self.ground.as_ref().map(|g| g.z_at(cx, cy));
        let prior = match self.class_name(vi, di) {
            Some(name) if vehicle(name) => {
                let measured = measured_height(obj, &self.views[vi], di, gz);
                Some(vehicle_prior(name, measured, self.dn.size_priors))
            }
            _ => self.prior_of(vi, di),
        };
        (gz, prior)
    }

    fn fit(&self, points: &[u32], vi: usize, di: usize) -> Box3d {
        let obj: Vec<[f32; 3]> = points.iter().map(|&i| self.xyz[i as usize]).collect();
        if !self.geometric {
            return fit_box(&obj);
        }
        let (gz, prior) = self.shape(&obj, vi, di);
        fit_lshape(&obj, prior, gz)
    }

    /// [`Scene::fit`] over all of an object's points, its bottom lowered to the lowest
    /// (the fit leaves out the low points under the object, which are its own).
    /// Whether the boxes of detections (va, da) and (vb, db), one image's, are one object's:
    /// [`same_object`], or a rider's and the cycle under them (one cyclist, whose feet may
    /// end well above the wheels).
    fn one_object(&self, (va, da): (usize, usize), (vb, db): (usize, usize)) -> bool {
        let (a, b) = (self.detection(va, da), self.detection(vb, db));
        let (na, nb) = (self.class_name(va, da), self.class_name(vb, db));
        let rider_on = |p: &Detection, np: Option<&str>, c: &Detection, nc: Option<&str>| {
            np == Some("person") && nc.is_some_and(is_cycle) && rides(&p.bbox, &c.bbox)
        };
        same_object(&a.bbox, &b.bbox, a.class_id == b.class_id)
            || rider_on(a, na, b, nb)
            || rider_on(b, nb, a, na)
    }

    /// `c`'s detection when it is a bicycle's or motorcycle's.
    fn cycle_box(&self, c: &Context) -> Option<(usize, usize)> {
        self.class_name(c.view, c.det)
            .is_some_and(is_cycle)
            .then_some((c.view, c.det))
    }

    /// The detection whose class prior shapes an object led by `lead`: a rider and the cycle
    /// under them are one cyclist, whose box takes the cycle's prior (length along the
    /// bicycle; a person's footprint is a third of it).
    fn shaped_by(&self, lead: (usize, usize), cycle: Option<(usize, usize)>) -> (usize, usize) {
        match cycle {
            Some(cy) if self.class_name(lead.0, lead.1) == Some("person") => cy,
            _ => lead,
        }
    }

    fn fit_down_to_lowest(&self, points: &[u32], vi: usize, di: usize) -> Box3d {
        let mut b = self.fit(points, vi, di);
        let bottom = b.center[2] - b.height / 2.0;
        let low = points
            .iter()
            .map(|&i| self.xyz[i as usize][2])
            .fold(bottom, f32::min);
        let top = bottom + b.height;
        b.center[2] = (low + top) / 2.0;
        b.height = top - low;
        b
    }

    fn free_points(&self, c: &Context, l: &Labelling) -> Free {
        let floor = if self.geometric {
            self.depth_floor(c, l)
        } else {
            f32::NEG_INFINITY
        };
        let free: Vec<usize> = (0..c.idx.len())
            .filter(|&k| {
                let i = c.idx[k] as usize;
                !self.geometric || (l.instance[i] == 0 && !l.parked[i] && c.depth[k] >= floor)
            })
            .collect();
        let pts: Vec<[f32; 3]> = free.iter().map(|&k| self.xyz[c.idx[k] as usize]).collect();
        let height: Vec<f32> = pts
            .iter()
            .map(|p| self.ground.as_ref().map_or(f32::INFINITY, |g| g.height(p)))
            .collect();
        let in_box: Vec<bool> = free.iter().map(|&k| c.in_box[k]).collect();
        Free {
            free,
            pts,
            height,
            in_box,
        }
    }

    /// How near the object of `c` can be: boxes come front to back, so another object of
    /// this image already labelled in the box's pixels stands in front of it, and what the
    /// box shows lies behind that object's nearest point there (points nearer would have
    /// hidden it). `-inf` when no other object is in the box.
    fn depth_floor(&self, c: &Context, l: &Labelling) -> f32 {
        let mut floor = f32::NEG_INFINITY;
        let mut in_front: Vec<(usize, bool)> = Vec::new();
        for k in 0..c.idx.len() {
            let id = l.instance[c.idx[k] as usize] as usize;
            if id == 0 || !c.in_box[k] {
                continue;
            }
            let front = match in_front.iter().find(|(o, _)| *o == id - 1) {
                Some(&(_, front)) => front,
                None => {
                    let ob = &l.objects[id - 1];
                    let front =
                        ob.view == c.view && !self.one_object((ob.view, ob.det), (c.view, c.det));
                    in_front.push((id - 1, front));
                    front
                }
            };
            if front && (floor == f32::NEG_INFINITY || c.depth[k] < floor) {
                floor = c.depth[k];
            }
        }
        floor
    }

    /// The points of `c` its object keeps (indices into `f`), and the object it is a
    /// second detection of; the box's tally says why when it keeps none.
    fn find(&self, c: &Context, f: &Free, l: &mut Labelling) -> (Vec<usize>, Option<usize>) {
        let dn = self.dn;
        let det = self.detection(c.view, c.det);
        let n_in_box = c.in_box.iter().filter(|&&b| b).count() as u32;
        let n_free = f.in_box.iter().filter(|&&b| b).count();
        // Why the box has no object, where the points in it already tell.
        let emptied = if n_in_box == 0 {
            Some(Reject::NoPoints)
        } else if n_free == 0 {
            Some(Reject::Occluded)
        } else {
            None
        };
        l.tallies[c.view][c.det].in_box = n_in_box;
        if dn.method == DenoiseMethod::Ground {
            let found: Vec<usize> = (0..f.free.len())
                .filter(|&j| f.in_box[j] && f.height[j] >= dn.ground_threshold)
                .collect();
            l.tallies[c.view][c.det].reason = emptied.or(Some(Reject::OnlyGround));
            return (found, None);
        }
        let uv: Vec<[f32; 2]> = f.free.iter().map(|&k| c.uv[k]).collect();
        let depth: Vec<f32> = f.free.iter().map(|&k| c.depth[k]).collect();
        let prior = self.prior_of(c.view, c.det);
        let model = &self.views[c.view].calib.model;
        let fy = match model.distortion {
            Distortion::None => model.p[5],
            _ => model.k[4],
        } as f32;
        let box_h = det.bbox[3] - det.bbox[1];
        let expected_depth = prior
            .filter(|_| box_h > 1.0 && fy > 0.0)
            .map(|p| fy * p.height / box_h);
        let seeds = self.seeds(c, l);
        let ctx = ContextPoints {
            xyz: &f.pts,
            uv: &uv,
            in_box: &f.in_box,
            height: &f.height,
            depth: &depth,
            expected_depth,
        };
        match object_points(&ctx, &det.bbox, prior, dn, &seeds) {
            Err(why) => {
                l.tallies[c.view][c.det].reason = emptied.or(Some(why));
                (Vec::new(), None)
            }
            Ok(found) => {
                // A second detection that adds no point still counts for its object;
                // a box that makes or grows an object is tallied again below.
                let t = &mut l.tallies[c.view][c.det];
                t.member = found.extends;
                t.reason = match found.extends {
                    Some(_) => None,
                    None => Some(Reject::NoCluster),
                };
                (found.points, found.extends)
            }
        }
    }

    /// The objects labelled so far, as they explain the box of `c`: every point of an
    /// object counts towards its total, not only those near this box.
    fn seeds(&self, c: &Context, l: &Labelling) -> Vec<Seed> {
        let mut taken: Vec<(usize, Explanation)> = Vec::new();
        for k in 0..c.idx.len() {
            let id = l.instance[c.idx[k] as usize] as usize;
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
        // Only a box of the same object can be a second detection of it ([`same_object`]);
        // another box over a labelled object is another object, partly hidden behind it.
        // Objects of other cameras stay candidates (their boxes are in another image;
        // the cross-camera merge decides).
        taken.retain(|(o, _)| {
            let ob = &l.objects[*o];
            ob.view != c.view || self.one_object((ob.view, ob.det), (c.view, c.det))
        });
        taken
            .into_iter()
            .map(|(o, mut e)| {
                e.total = l.objects[o].points.len();
                Seed {
                    object: o,
                    explanation: e,
                    points: l.objects[o]
                        .points
                        .iter()
                        .map(|&i| self.xyz[i as usize])
                        .collect(),
                }
            })
            .collect()
    }

    /// Whether the points `found` of `c` are a cycle nobody rides: then no later box may
    /// take them for a person.
    fn riderless(&self, c: &Context, f: &Free, found: &[usize]) -> bool {
        let top = found
            .iter()
            .map(|&j| f.height[j])
            .fold(f32::NEG_INFINITY, f32::max);
        matches!(
            self.class_name(c.view, c.det),
            Some("bicycle" | "motorcycle")
        ) && top < RIDDEN_HEIGHT
            && !has_rider(
                self.views[c.view].detections,
                self.class_names,
                &self.detection(c.view, c.det).bbox,
            )
    }

    /// The box of an object of points `all`, shaped by the class of (ov, od), and the points
    /// of `c` it takes: `found`, the low points under its footprint and, for a box at the
    /// image border, the points of it the camera does not see (added to `all`).
    #[allow(clippy::too_many_arguments)]
    fn object_box(
        &self,
        c: &Context,
        f: &Free,
        found: Vec<usize>,
        all: &mut Vec<u32>,
        (ov, od): (usize, usize),
        in_image: Option<&Vec<bool>>,
        instance: &[u32],
    ) -> (Box3d, Vec<u32>) {
        let (xyz, dn) = (self.xyz, self.dn);
        let box3d = self.fit(all, ov, od);
        // Under the object's footprint, next to its own points (0.5 m cells: the point's
        // and its 8 neighbours), the low points are its own (tyres, sills) down to
        // `object_ground_threshold`; elsewhere they are ground.
        let mut added = found;
        if dn.method != DenoiseMethod::Ground && dn.object_ground_threshold < dn.ground_threshold {
            let cell = |p: &[f32; 3]| (floor_i32(p[0] / 0.5), floor_i32(p[1] / 0.5));
            let near: rustc_hash::FxHashSet<(i32, i32)> =
                all.iter().map(|&i| cell(&xyz[i as usize])).collect();
            added.extend((0..f.free.len()).filter(|&j| {
                let (cx, cy) = cell(&f.pts[j]);
                f.in_box[j]
                    && f.height[j] >= dn.object_ground_threshold
                    && f.height[j] < dn.ground_threshold
                    && in_footprint(&box3d, &f.pts[j])
                    && (-1..=1).any(|dx| (-1..=1).any(|dy| near.contains(&(cx + dx, cy + dy))))
            }));
        }
        let mut added: Vec<u32> = added.iter().map(|&j| c.idx[f.free[j]]).collect();
        // A box at the image border: the object goes on past it, in points the camera does
        // not see; refit with them.
        let model = &self.views[c.view].calib.model;
        let det = self.detection(c.view, c.det);
        let mut box3d = box3d;
        if let Some(mask) =
            in_image.filter(|_| at_border(&det.bbox, model.width, model.height, BORDER_PX))
        {
            let obj: Vec<[f32; 3]> = all.iter().map(|&i| xyz[i as usize]).collect();
            if let (_, Some(p)) = self.shape(&obj, ov, od) {
                let pool = Pool {
                    xyz,
                    in_image: mask,
                    instance,
                    ground: self.ground.as_ref(),
                    ground_threshold: dn.ground_threshold,
                    radius: Radius {
                        min: dn.cluster_radius,
                        per_m: dn.cluster_radius_per_m,
                        max: dn.cluster_radius.max(2.0),
                    },
                };
                let beyond = grow_out_of_view(&pool, all, p, PRIOR_SLACK);
                if !beyond.is_empty() {
                    all.extend_from_slice(&beyond);
                    added.extend_from_slice(&beyond);
                    box3d = self.fit(all, ov, od);
                }
            }
        }
        added.sort_unstable();
        added.dedup();
        // The box holds all its points: lower its bottom to the lowest one added.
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
        (box3d, added)
    }

    /// One box, in front-to-back order: its object made, grown, or none (with the reason).
    fn label_box(&self, c: &Context, in_image: Option<&Vec<bool>>, l: &mut Labelling) {
        let dn = self.dn;
        let f = self.free_points(c, l);
        let (found, extends) = self.find(c, &f, l);
        if found.is_empty() {
            if let Some(o) = extends.filter(|_| self.geometric) {
                self.join_without_points(c, o, l);
            }
            return;
        }
        let det = self.detection(c.view, c.det);
        // Two vehicles cannot stand in one place: a vehicle box whose points lie mostly in
        // the footprint of a vehicle already boxed found a part of that vehicle (a second,
        // smaller box of it that the same-object test let through), and grows it.
        let is_vehicle = self.class_name(c.view, c.det).is_some_and(vehicle);
        let extends = match extends {
            None if self.geometric && is_vehicle => {
                inside_vehicle(&l.objects, self.views, self.class_names, &f.pts, &found)
            }
            e => e,
        };
        if let Some(o) = extends {
            l.tallies[c.view][c.det].member = Some(o);
            l.tallies[c.view][c.det].reason = None;
        }
        if self.geometric
            && extends.is_none()
            && !dn.riderless_cycles
            && self.riderless(c, &f, &found)
        {
            for &j in &found {
                l.parked[c.idx[f.free[j]] as usize] = true;
            }
            l.tallies[c.view][c.det].reason = Some(Reject::NoRider);
            return;
        }
        let tb = ThreadTime::now();
        // The detection that leads an object is its highest-scoring one (the contract's
        // rule for one object seen in several boxes); it names the class and its prior.
        let objects = &l.objects;
        let (ov, od) = match extends {
            Some(o) if self.detection(objects[o].view, objects[o].det).score >= det.score => {
                (objects[o].view, objects[o].det)
            }
            _ => (c.view, c.det),
        };
        let mut all: Vec<u32> = found.iter().map(|&j| c.idx[f.free[j]]).collect();
        if let Some(o) = extends {
            all.extend_from_slice(&objects[o].points);
        }
        let cycle = extends.and_then(|o| objects[o].cycle).or(self.cycle_box(c));
        let shaped_by = self.shaped_by((ov, od), cycle);
        let n_in_box = l.tallies[c.view][c.det].in_box;
        let (box3d, added) =
            self.object_box(c, &f, found, &mut all, shaped_by, in_image, &l.instance);
        l.box_time += tb.elapsed();
        let o = match extends {
            Some(o) => {
                l.objects[o].box3d = box3d;
                (l.objects[o].view, l.objects[o].det) = (ov, od);
                l.objects[o].cycle = cycle;
                o
            }
            None => {
                l.objects.push(SceneObject {
                    points: Vec::new(),
                    view: c.view,
                    det: c.det,
                    box3d,
                    cycle,
                });
                l.objects.len() - 1
            }
        };
        if self.geometric {
            for &i in &added {
                l.instance[i as usize] = o as u32 + 1;
            }
        }
        l.tallies[c.view][c.det] = Tally {
            reason: None,
            member: Some(o),
            in_box: n_in_box,
            labelled: added.len() as u32,
        };
        let obj = &mut l.objects[o];
        obj.points.extend(added);
        obj.points.sort_unstable();
    }

    /// A second detection of object `o` that adds no point to it still counts: the object's
    /// highest-scoring box names it (the contract's rule), and a cycle's box under a rider
    /// makes it a cyclist. When either changes the class its box is shaped by, the box is
    /// refitted, down to its lowest point.
    fn join_without_points(&self, c: &Context, o: usize, l: &mut Labelling) {
        let ob = &l.objects[o];
        let (ov, od) =
            if self.detection(c.view, c.det).score > self.detection(ob.view, ob.det).score {
                (c.view, c.det)
            } else {
                (ob.view, ob.det)
            };
        let cycle = ob.cycle.or(self.cycle_box(c));
        let before = self.shaped_by((ob.view, ob.det), ob.cycle);
        let after = self.shaped_by((ov, od), cycle);
        let refit = (self.class_name(before.0, before.1) != self.class_name(after.0, after.1))
            .then(|| self.fit_down_to_lowest(&ob.points, after.0, after.1));
        let ob = &mut l.objects[o];
        (ob.view, ob.det) = (ov, od);
        ob.cycle = cycle;
        if let Some(b) = refit {
            ob.box3d = b;
        }
    }

    /// `geometric`'s objects as instances: merged across cameras, each with its box (one box
    /// over all the points of an object several cameras saw).
    fn geometric_instances(&self, l: Labelling) -> (Vec<u32>, Vec<Instance>, Vec<Candidate>) {
        let (xyz, views) = (self.xyz, self.views);
        let boxes: Vec<Box3d> = l.objects.iter().map(|o| o.box3d).collect();
        let cycles: Vec<Option<(usize, usize)>> = l.objects.iter().map(|o| o.cycle).collect();
        let members = l.objects.into_iter().map(|o| (o.points, (o.view, o.det)));
        let (members, owners): (Vec<_>, Vec<_>) = members.unzip();
        let (instance, members, owners, groups) = merge_resolved(
            xyz,
            views,
            self.fusion,
            self.class_names,
            self.dn.size_priors,
            (l.instance, members, owners),
        );
        let candidates = candidates::resolve(&cameras(views), &l.tallies, &groups, &owners);
        let instances = members
            .iter()
            .zip(&owners)
            .zip(&groups)
            .enumerate()
            .map(|(k, ((pts, &(vi, di)), group))| {
                let box3d = match group.as_slice() {
                    [one] => boxes[*one],
                    // Seen by several cameras: one box over all its points, down to the
                    // lowest (each part's box was lowered to its own lowest point).
                    _ => {
                        let (sv, sd) =
                            self.shaped_by((vi, di), group.iter().find_map(|&g| cycles[g]));
                        self.fit_down_to_lowest(pts, sv, sd)
                    }
                };
                instance_of(k, views, vi, di, box3d, pts.len())
            })
            .collect();
        (instance, instances, candidates)
    }

    /// `ground` and `cluster`: the overlap rule takes points away from some claims, so
    /// every box is refitted.
    fn ranged_instances(&self, mut l: Labelling) -> (Vec<u32>, Vec<Instance>, Vec<Candidate>) {
        let (xyz, views) = (self.xyz, self.views);
        let claims = l
            .objects
            .into_iter()
            .map(|o| (o.points, o.view, o.det))
            .collect();
        let resolved = resolve_by_range(xyz, views, claims);
        settle(&mut l.tallies, &resolved);
        let (instance, members, owners, groups) = merge_resolved(
            xyz,
            views,
            self.fusion,
            self.class_names,
            self.dn.size_priors,
            resolved,
        );
        let candidates = candidates::resolve(&cameras(views), &l.tallies, &groups, &owners);
        let instances = members
            .iter()
            .zip(&owners)
            .enumerate()
            .map(|(k, (pts_idx, &(vi, di)))| {
                let pts: Vec<[f32; 3]> = pts_idx.iter().map(|&i| xyz[i as usize]).collect();
                instance_of(k, views, vi, di, fit_box(&pts), pts.len())
            })
            .collect();
        (instance, instances, candidates)
    }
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
    let mut timings = FusionTimings::default();
    let t0 = ThreadTime::now();
    let Projection {
        mut contexts,
        candidate,
        in_view,
        in_image,
    } = project_views(xyz, views, fusion, dn);
    timings.project = t0.elapsed();

    let t1 = ThreadTime::now();
    let view_idx: Vec<u32> = (0..xyz.len() as u32)
        .filter(|&i| in_view[i as usize])
        .collect();
    let params = GroundParams {
        seed: dn.seed,
        ..GroundParams::default()
    };
    let scene = Scene {
        xyz,
        views,
        fusion,
        dn,
        class_names,
        ground: Ground::fit(xyz, &view_idx, &params),
        geometric: dn.method == DenoiseMethod::Geometric,
    };
    if scene.geometric {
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
    let mut l = Labelling {
        instance: vec![0u32; xyz.len()],
        parked: vec![false; xyz.len()],
        objects: Vec::new(),
        tallies: new_tallies(views),
        box_time: Duration::ZERO,
    };
    for c in &contexts {
        scene.label_box(c, in_image[c.view].as_ref(), &mut l);
    }
    let box_time = l.box_time;
    timings.denoise = t1.elapsed().saturating_sub(box_time);

    let t2 = ThreadTime::now();
    let (instance, instances, candidates) = if scene.geometric {
        scene.geometric_instances(l)
    } else {
        scene.ranged_instances(l)
    };
    timings.boxes = t2.elapsed() + box_time;
    let evidence = EvidenceFrom {
        xyz,
        views,
        ground: scene.ground.as_ref(),
    };
    finish(
        instance, instances, &candidate, candidates, timings, evidence,
    )
}

/// The vehicle already boxed whose footprint holds most of `found` (indices into `pts`).
fn inside_vehicle(
    objects: &[SceneObject],
    views: &[CameraView<'_>],
    class_names: &[String],
    pts: &[[f32; 3]],
    found: &[usize],
) -> Option<usize> {
    objects
        .iter()
        .enumerate()
        .filter(|(_, o)| {
            let id = views[o.view].detections[o.det].class_id;
            class_names.get(id).is_some_and(|n| vehicle(n))
        })
        .map(|(k, o)| {
            let n = found
                .iter()
                .filter(|&&j| in_footprint(&o.box3d, &pts[j]))
                .count();
            (k, n)
        })
        .filter(|&(_, n)| 2 * n > found.len())
        .max_by_key(|&(_, n)| n)
        .map(|(k, _)| k)
}

/// A cycle with its rider reaches higher than this above the ground, m; one nobody rides
/// does not: halfway between KITTI's cyclist mean height (1.74 m, rider included) and a
/// bicycle's or motorcycle's own (about 1.1 m: a 0.7 m wheel, the frame, the bars).
const RIDDEN_HEIGHT: f32 = 1.42;

fn is_cycle(name: &str) -> bool {
    matches!(name, "bicycle" | "motorcycle")
}

/// Whether the person box `b` sits on the cycle box `cycle`: its centre over the cycle, its
/// top above the cycle's, its bottom in the cycle's lower half (the feet on the pedals).
fn rides(b: &[f32; 4], cycle: &[f32; 4]) -> bool {
    let cu = (b[0] + b[2]) / 2.0;
    cu >= cycle[0] && cu <= cycle[2] && b[1] < cycle[1] && b[3] > (cycle[1] + cycle[3]) / 2.0
}

/// Whether a person box in the same image sits on the cycle box `cycle` ([`rides`]). A
/// detector boxes the rider apart from the bicycle, so the cycle's own points stop at the
/// bars.
fn has_rider(detections: &[Detection], class_names: &[String], cycle: &[f32; 4]) -> bool {
    detections.iter().any(|d| {
        class_names.get(d.class_id).is_some_and(|n| n == "person") && rides(&d.bbox, cycle)
    })
}

/// Resolved claims after the cross-camera merge, with the objects each one was made of.
type Merged = (
    Vec<u32>,
    Vec<Vec<u32>>,
    Vec<(usize, usize)>,
    Vec<Vec<usize>>,
);

/// How tall an object is, m: the larger of what its 2D box says at the depth of its points
/// (box height × depth / f_y; not for a box cut by the top or bottom of the image) and what
/// its points say (highest point above the ground). The box sees the whole height even far
/// away, where few rings reach the object and the ground under it is uncertain; the points
/// see it when the box is cut or occluded.
fn measured_height(
    obj: &[[f32; 3]],
    view: &CameraView<'_>,
    det: usize,
    ground_z: Option<f32>,
) -> Option<f32> {
    let d = &view.detections[det];
    let model = &view.calib.model;
    let fy = match model.distortion {
        Distortion::None => model.p[5],
        _ => model.k[4],
    } as f32;
    let from_points = ground_z.map(|g| {
        obj.iter()
            .map(|p| p[2] - g)
            .fold(f32::NEG_INFINITY, f32::max)
    });
    let cut = d.bbox[1] <= BORDER_PX || d.bbox[3] >= model.height as f32 - BORDER_PX;
    let from_box = (!cut && fy > 0.0 && !obj.is_empty()).then(|| {
        let iso = &view.calib.cam_from_lidar;
        let mut depth: Vec<f32> = obj
            .iter()
            .map(|p| {
                let q = iso * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                q.z as f32
            })
            .collect();
        let mid = depth.len() / 2;
        let z = *depth.select_nth_unstable_by(mid, f32::total_cmp).1;
        (d.bbox[3] - d.bbox[1]) * z / fy
    });
    match (from_box, from_points) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b).filter(|h| h.is_finite()),
    }
}

/// The size prior of a road vehicle, from its class and its measured height. Detectors
/// confuse vans, trucks and buses (a van called `truck` or `bus` would get a box 8–11 m
/// long), but height tells them apart: the prior is the vehicle size class whose mean
/// height is nearest the measured one, with the boundaries halfway between the class means
/// of the prior set (KITTI: car 1.53 m, van 2.21 m, truck 3.25 m). Buses and trucks are alike in height, so a
/// vehicle taller than a van keeps the detector's `truck` or `bus`.
fn vehicle_prior(
    name: &str,
    height: Option<f32>,
    set: SizePriors,
) -> crate::fusion::boxfit::SizePrior {
    let car = size_prior("car", set).expect("car has a prior");
    let own = size_prior(name, set).unwrap_or(car);
    let Some(h) = height else {
        return own;
    };
    let van = van_prior();
    let truck = size_prior("truck", set).expect("truck has a prior");
    if h < (car.height + van.height) / 2.0 {
        car
    } else if h < (van.height + truck.height) / 2.0 {
        van
    } else if name == "car" {
        truck
    } else {
        own
    }
}

/// KITTI's `Van` class mean (5.06 × 1.90 × 2.21 m): no COCO class, but a third of the
/// vehicles a detector calls `truck` or `bus` on European streets.
fn van_prior() -> crate::fusion::boxfit::SizePrior {
    crate::fusion::boxfit::SizePrior {
        length: 5.06,
        width: 1.90,
        height: 2.21,
        compact: false,
    }
}

/// Road vehicles: a detector often calls one vehicle `car` in one view and `truck` in the
/// other, so these merge with each other across cameras.
fn vehicle(name: &str) -> bool {
    matches!(name, "car" | "truck" | "bus")
}

/// Applies the cross-camera merge rule ([`merge_groups`]) to resolved claims: instance ids
/// are renumbered in the order of each group's first member, and each group is led by its
/// highest-scoring detection. Also returns, per merged object, the indices of the objects
/// it was made of.
fn merge_resolved(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    class_names: &[String],
    priors: SizePriors,
    (mut instance, members, owners): Resolved,
) -> Merged {
    let groups = merge_groups(xyz, views, fusion, class_names, priors, &members, &owners);
    if groups.len() == members.len() {
        let singles = (0..members.len()).map(|k| vec![k]).collect();
        return (instance, members, owners, singles);
    }
    let score = |(vi, di): (usize, usize)| views[vi].detections[di].score;
    let mut new_members = Vec::with_capacity(groups.len());
    let mut new_owners = Vec::with_capacity(groups.len());
    for (g, group) in groups.iter().enumerate() {
        let mut pts: Vec<u32> = group
            .iter()
            .flat_map(|&k| members[k].iter().copied())
            .collect();
        pts.sort_unstable();
        pts.dedup();
        for &i in &pts {
            instance[i as usize] = g as u32 + 1;
        }
        let lead = group
            .iter()
            .map(|&k| owners[k])
            .max_by(|a, b| score(*a).total_cmp(&score(*b)))
            .expect("a group has a member");
        new_members.push(pts);
        new_owners.push(lead);
    }
    (instance, new_members, new_owners, groups)
}

/// The rule for one object seen by several cameras, given the objects each camera's boxes
/// made (after points claimed twice went to the nearer object). Two objects from
/// **different** cameras are one object when
/// 1. their classes agree (the same class, or both road vehicles),
/// 2. their points form one cluster: a point of one lies within `fusion.merge_distance` of
///    a point of the other, and
/// 3. the union still fits the leading class: its fitted box is at most 1.25 × the class's
///    prior length and 1.5 × its prior width (plus the merge distance), or, for a class with
///    no size prior, the two footprints overlap.
///
/// Otherwise they stay two objects. The rule is transitive (an object seen by three cameras
/// becomes one); objects of the same camera never merge here: one camera's boxes are
/// resolved by the denoising already. Returns the groups in the order of their first member.
fn merge_groups(
    xyz: &[[f32; 3]],
    views: &[CameraView<'_>],
    fusion: &FusionConfig,
    class_names: &[String],
    priors: SizePriors,
    members: &[Vec<u32>],
    owners: &[(usize, usize)],
) -> Vec<Vec<usize>> {
    let n = members.len();
    let md = fusion.merge_distance;
    let singles = || (0..n).map(|k| vec![k]).collect();
    if md <= 0.0 || n < 2 {
        return singles();
    }
    let det = |k: usize| &views[owners[k].0].detections[owners[k].1];
    let camera = |k: usize| views[owners[k].0].camera;
    let names = |k: usize| det(k).class_id;
    let bounds: Vec<([f32; 3], [f32; 3])> = members
        .iter()
        .map(|m| {
            m.iter().fold(
                ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]),
                |(lo, hi), &i| {
                    let p = xyz[i as usize];
                    (
                        [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                        [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
                    )
                },
            )
        })
        .collect();
    let near = |a: usize, b: usize| {
        let ((la, ha), (lb, hb)) = (bounds[a], bounds[b]);
        (0..3).all(|d| la[d] <= hb[d] + md && lb[d] <= ha[d] + md)
    };
    let mut pairs = Vec::new();
    for (a, ma) in members.iter().enumerate() {
        for b in a + 1..n {
            if camera(a) != camera(b) && !ma.is_empty() && near(a, b) {
                pairs.push((a, b));
            }
        }
    }
    if pairs.is_empty() {
        return singles();
    }
    let cell = |p: [f32; 3]| {
        [
            floor_i32(p[0] / md),
            floor_i32(p[1] / md),
            floor_i32(p[2] / md),
        ]
    };
    let mut grids: HashMap<usize, HashMap<[i32; 3], Vec<u32>>> = HashMap::new();
    let mut touching = |a: usize, b: usize| {
        // Look up the smaller object's points in a grid of the larger.
        let (small, large) = if members[a].len() <= members[b].len() {
            (a, b)
        } else {
            (b, a)
        };
        let grid = grids.entry(large).or_insert_with(|| {
            let mut g: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
            for &i in &members[large] {
                g.entry(cell(xyz[i as usize])).or_default().push(i);
            }
            g
        });
        let md2 = md * md;
        members[small].iter().any(|&i| {
            let p = xyz[i as usize];
            let c = cell(p);
            (-1..=1).any(|dx| {
                (-1..=1).any(|dy| {
                    (-1..=1).any(|dz| {
                        grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                            .is_some_and(|v| {
                                v.iter().any(|&j| {
                                    let q = xyz[j as usize];
                                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                                    d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= md2
                                })
                            })
                    })
                })
            })
        })
    };
    // Union-find over the objects; a group keeps its members and its leader.
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut k: usize) -> usize {
        while parent[k] != k {
            parent[k] = parent[parent[k]];
            k = parent[k];
        }
        k
    }
    let mut group: Vec<Vec<usize>> = (0..n).map(|k| vec![k]).collect();
    let mut leader: Vec<usize> = (0..n).collect();
    let class_name = |k: usize| class_names.get(names(k)).map(|s| s.as_str());
    for (a, b) in pairs {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        if ra == rb {
            continue;
        }
        let (la, lb) = (leader[ra], leader[rb]);
        let compatible = names(la) == names(lb)
            || matches!((class_name(la), class_name(lb)), (Some(x), Some(y)) if vehicle(x) && vehicle(y));
        // Cameras of one group may not repeat: a camera's own objects stay apart.
        let cams_a: HashSet<usize> = group[ra].iter().map(|&k| camera(k)).collect();
        if !compatible || group[rb].iter().any(|&k| cams_a.contains(&camera(k))) {
            continue;
        }
        if !touching(a, b) {
            continue;
        }
        let lead = if det(la).score >= det(lb).score {
            la
        } else {
            lb
        };
        let fits = match class_name(lead).and_then(|n| size_prior(n, priors)) {
            Some(prior) => {
                let pts: Vec<[f32; 3]> = group[ra]
                    .iter()
                    .chain(&group[rb])
                    .flat_map(|&k| members[k].iter().map(|&i| xyz[i as usize]))
                    .collect();
                let b = fit_box(&pts);
                b.length <= PRIOR_SLACK * prior.length + md && b.width <= 1.5 * prior.width + md
            }
            None => {
                let foot = |g: &[usize]| {
                    g.iter().fold(
                        [
                            f32::INFINITY,
                            f32::INFINITY,
                            f32::NEG_INFINITY,
                            f32::NEG_INFINITY,
                        ],
                        |f, &k| {
                            let (lo, hi) = bounds[k];
                            [
                                f[0].min(lo[0]),
                                f[1].min(lo[1]),
                                f[2].max(hi[0]),
                                f[3].max(hi[1]),
                            ]
                        },
                    )
                };
                let (fa, fb) = (foot(&group[ra]), foot(&group[rb]));
                fa[0] <= fb[2] && fb[0] <= fa[2] && fa[1] <= fb[3] && fb[1] <= fa[3]
            }
        };
        if !fits {
            continue;
        }
        let (keep, gone) = (ra.min(rb), ra.max(rb));
        parent[gone] = keep;
        let moved = std::mem::take(&mut group[gone]);
        group[keep].extend(moved);
        group[keep].sort_unstable();
        leader[keep] = lead;
    }
    group.into_iter().filter(|g| !g.is_empty()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::candidates::Fate;
    use crate::input::msgs::{CameraInfo, Header, RegionOfInterest};
    use nalgebra::Isometry3;

    fn calib() -> CameraCalib {
        let info = CameraInfo {
            header: Header::default(),
            height: 100,
            width: 100,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [50.0, 0.0, 50.0, 0.0, 50.0, 50.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                50.0, 0.0, 50.0, 0.0, 0.0, 50.0, 50.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        };
        CameraCalib {
            model: crate::calib::CameraModel::from_camera_info("c", &info).unwrap(),
            cam_from_lidar: Isometry3::identity(),
        }
    }

    /// A block of points every 0.2 m over `[x0, x1] × [y0, y1] × [0, 1.4]`.
    fn block(xyz: &mut Vec<[f32; 3]>, x: [f32; 2], y: [f32; 2]) -> Vec<u32> {
        let mut idx = Vec::new();
        let steps = |a: f32, b: f32| ((b - a) / 0.2).round() as i32;
        for i in 0..=steps(x[0], x[1]) {
            for j in 0..=steps(y[0], y[1]) {
                for k in 0..=7 {
                    idx.push(xyz.len() as u32);
                    xyz.push([x[0] + 0.2 * i as f32, y[0] + 0.2 * j as f32, 0.2 * k as f32]);
                }
            }
        }
        idx
    }

    fn det(class_id: usize, score: f32) -> Detection {
        Detection {
            class_id,
            score,
            bbox: [0.0, 0.0, 10.0, 10.0],
        }
    }

    fn names() -> Vec<String> {
        ["person", "car", "truck", "chair"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }

    #[test]
    fn one_car_seen_by_two_cameras_becomes_one_object() {
        let c = calib();
        let (d0, d1) = ([det(1, 0.9)], [det(2, 0.6)]);
        let views = [
            CameraView {
                camera: 0,
                calib: &c,
                detections: &d0,
            },
            CameraView {
                camera: 1,
                calib: &c,
                detections: &d1,
            },
        ];
        let mut xyz = Vec::new();
        // Front and back half of a 4.2 m car, 0.2 m apart: one cluster.
        let front = block(&mut xyz, [10.0, 12.0], [0.0, 1.8]);
        let back = block(&mut xyz, [12.2, 14.2], [0.0, 1.8]);
        let fusion = FusionConfig::default();
        let groups = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[front.clone(), back.clone()],
            &[(0, 0), (1, 0)],
        );
        assert_eq!(groups, vec![vec![0, 1]]);

        let mut instance = vec![0u32; xyz.len()];
        front.iter().for_each(|&i| instance[i as usize] = 1);
        back.iter().for_each(|&i| instance[i as usize] = 2);
        let (instance, members, owners, groups) = merge_resolved(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            (
                instance,
                vec![front.clone(), back.clone()],
                vec![(0, 0), (1, 0)],
            ),
        );
        assert_eq!(members.len(), 1);
        assert_eq!(members[0].len(), front.len() + back.len());
        assert!(instance.iter().all(|&i| i == 1));
        // The higher-scoring detection (car, camera 0) leads.
        assert_eq!(owners, vec![(0, 0)]);
        assert_eq!(groups, vec![vec![0, 1]]);

        // Switched off, they stay two.
        let off = FusionConfig {
            merge_distance: 0.0,
            ..fusion
        };
        let groups = merge_groups(
            &xyz,
            &views,
            &off,
            &names(),
            SizePriors::Kitti,
            &[front, back],
            &[(0, 0), (1, 0)],
        );
        assert_eq!(groups.len(), 2);
    }

    #[test]
    fn objects_stay_apart_when_far_too_big_same_camera_or_other_class() {
        let c = calib();
        let (d0, d1) = ([det(1, 0.9), det(1, 0.8)], [det(1, 0.7), det(0, 0.7)]);
        let views = [
            CameraView {
                camera: 0,
                calib: &c,
                detections: &d0,
            },
            CameraView {
                camera: 1,
                calib: &c,
                detections: &d1,
            },
        ];
        let fusion = FusionConfig::default();
        let mut xyz = Vec::new();
        let a = block(&mut xyz, [10.0, 14.0], [0.0, 1.8]);
        // 1 m away: two cars.
        let far = block(&mut xyz, [15.0, 19.0], [0.0, 1.8]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[a.clone(), far],
            &[(0, 0), (1, 0)],
        );
        assert_eq!(g.len(), 2, "1 m apart");
        // Bumper to bumper: touching, but 8.4 m long is no car.
        let behind = block(&mut xyz, [14.2, 18.4], [0.0, 1.8]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[a.clone(), behind.clone()],
            &[(0, 0), (1, 0)],
        );
        assert_eq!(g.len(), 2, "two cars in a row");
        // Same camera: never merged here.
        let half = block(&mut xyz, [14.2, 15.0], [0.0, 1.8]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[a.clone(), half.clone()],
            &[(0, 0), (0, 1)],
        );
        assert_eq!(g.len(), 2, "one camera");
        // A person next to a car.
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[a, half],
            &[(0, 0), (1, 1)],
        );
        assert_eq!(g.len(), 2, "other class");
    }

    #[test]
    fn a_second_box_of_the_same_object_is_nearly_the_same_box() {
        // YOLOX's car and truck boxes of one van.
        assert!(same_object(
            &[100., 50., 200., 120.],
            &[95., 40., 205., 121.],
            false
        ));
        // The same boxes of one class: NMS would have merged them, so they are two objects
        // (000011's pedestrian 1 m behind another, their boxes at IoU 0.72).
        assert!(!same_object(
            &[100., 50., 200., 120.],
            &[95., 40., 205., 121.],
            true
        ));
        // A partial box of one class (a tile's), on the same row: one object.
        assert!(same_object(
            &[100., 50., 200., 120.],
            &[100., 50., 140., 121.],
            true
        ));
        // Wider and taller, but on the same row: one object.
        assert!(same_object(
            &[100., 50., 200., 120.],
            &[100., 30., 260., 122.],
            false
        ));
        // 000010: a car behind a car, its box ending 21 px (0.4 of its height) higher.
        assert!(!same_object(
            &[600., 170., 660., 200.],
            &[570., 160., 670., 221.],
            true
        ));
        // Side by side, barely overlapping.
        assert!(!same_object(
            &[100., 50., 200., 120.],
            &[180., 50., 280., 120.],
            true
        ));
    }

    #[test]
    fn every_box_has_a_fate() {
        // A camera looking along the LiDAR's +x (camera x right, y down, z forward).
        let rot = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0,
        ));
        let c = CameraCalib {
            cam_from_lidar: Isometry3::from_parts(Default::default(), rot.into()),
            ..calib()
        };
        let mut xyz = Vec::new();
        // Flat ground 1.7 m below the sensor, and a car 10-14 m ahead.
        for i in 0..=135 {
            for j in 0..=100 {
                xyz.push([3.0 + 0.2 * i as f32, -10.0 + 0.2 * j as f32, -1.7]);
            }
        }
        let car: Vec<u32> = {
            let first = xyz.len() as u32;
            for i in 0..=20 {
                for j in 0..=9 {
                    for k in 0..=7 {
                        let p = [10.0 + 0.2 * i as f32, -0.9 + 0.2 * j as f32];
                        xyz.push([p[0], p[1], -1.5 + 0.2 * k as f32]);
                    }
                }
            }
            (first..xyz.len() as u32).collect()
        };
        let boxed = |class_id: usize, score: f32, bbox: [f32; 4]| Detection {
            class_id,
            score,
            bbox,
        };
        let dets = [
            boxed(1, 0.9, [44.0, 49.0, 56.0, 60.0]), // the car
            boxed(2, 0.6, [44.0, 49.0, 56.0, 60.0]), // the same car called a truck
            boxed(1, 0.8, [10.0, 5.0, 30.0, 20.0]),  // sky
            boxed(1, 0.7, [20.0, 66.0, 40.0, 75.0]), // road
        ];
        let views = [CameraView {
            camera: 3,
            calib: &c,
            detections: &dets,
        }];
        let fates = |method: DenoiseMethod| {
            let dn = DenoiseConfig {
                method,
                ..DenoiseConfig::default()
            };
            let labels = label_frame(&xyz, &views, &FusionConfig::default(), &dn, &names());
            assert_eq!(labels.instances.len(), 1, "{method:?}");
            let inst = &labels.instances[0];
            let on_car = car.iter().filter(|&&i| labels.instance[i as usize] == 1);
            assert!(
                on_car.count() as u32 > inst.num_points * 9 / 10,
                "{method:?}"
            );
            assert_eq!(labels.candidates.len(), 4);
            assert!(labels.candidates.iter().all(|c| c.camera == 3));
            for (c, d) in labels.candidates.iter().zip(&dets) {
                assert_eq!(&c.detection, d);
            }
            let lead = &labels.candidates[0];
            assert_eq!((lead.fate, lead.instance), (Fate::Object, 1));
            assert!(lead.num_in_box >= lead.num_points && lead.num_points > 0);
            labels
                .candidates
                .iter()
                .map(|c| (c.fate, c.instance))
                .collect::<Vec<_>>()
        };
        let rejected = |r| (Fate::Rejected(r), 0);
        assert_eq!(
            fates(DenoiseMethod::Geometric),
            vec![
                (Fate::Object, 1),
                (Fate::SecondDetection, 1),
                rejected(Reject::NoPoints),
                rejected(Reject::OnlyGround),
            ]
        );
        // Boxes resolved each alone: the truck's claim loses every point to the car's.
        assert_eq!(
            fates(DenoiseMethod::Cluster),
            vec![
                (Fate::Object, 1),
                rejected(Reject::Occluded),
                rejected(Reject::NoPoints),
                rejected(Reject::OnlyGround),
            ]
        );
    }

    #[test]
    fn vehicles_merge_across_class_names_and_classes_without_prior_need_overlap() {
        let c = calib();
        let (d0, d1) = ([det(1, 0.9), det(3, 0.9)], [det(2, 0.5), det(3, 0.8)]);
        let views = [
            CameraView {
                camera: 0,
                calib: &c,
                detections: &d0,
            },
            CameraView {
                camera: 1,
                calib: &c,
                detections: &d1,
            },
        ];
        let fusion = FusionConfig::default();
        let mut xyz = Vec::new();
        let car = block(&mut xyz, [10.0, 12.0], [0.0, 1.8]);
        let truck = block(&mut xyz, [12.2, 14.2], [0.0, 1.8]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[car, truck],
            &[(0, 0), (1, 0)],
        );
        assert_eq!(g, vec![vec![0, 1]], "car + truck halves");
        // Chairs (no size prior) side by side: touching but not overlapping → two.
        let c1 = block(&mut xyz, [30.0, 30.4], [0.0, 0.4]);
        let c2 = block(&mut xyz, [30.6, 31.0], [0.0, 0.4]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[c1.clone(), c2],
            &[(0, 1), (1, 1)],
        );
        assert_eq!(g.len(), 2);
        // Overlapping footprints → one chair.
        let c3 = block(&mut xyz, [30.2, 30.6], [0.2, 0.6]);
        let g = merge_groups(
            &xyz,
            &views,
            &fusion,
            &names(),
            SizePriors::Kitti,
            &[c1, c3],
            &[(0, 1), (1, 1)],
        );
        assert_eq!(g, vec![vec![0, 1]]);
    }

    /// A camera looking along the LiDAR's +x (camera x right, y down, z forward), 100 × 100
    /// pixels, f = 50: pixel (50 − 50 y/x, 50 − 50 z/x).
    fn forward() -> CameraCalib {
        let rot = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0,
        ));
        CameraCalib {
            cam_from_lidar: Isometry3::from_parts(Default::default(), rot.into()),
            ..calib()
        }
    }

    #[test]
    fn a_cycle_nobody_rides_is_no_cyclist() {
        let c = forward();
        let names: Vec<String> = ["person", "bicycle"].map(String::from).to_vec();
        // Flat ground 1.7 m below the sensor; a bicycle 10 m ahead, 1.6 m long across the
        // view, its points up to `top` above the ground.
        let scene = |top: f32| {
            let mut xyz = Vec::new();
            for i in 0..=60 {
                for j in 0..=40 {
                    xyz.push([5.0 + 0.2 * i as f32, -4.0 + 0.2 * j as f32, -1.7]);
                }
            }
            let first = xyz.len();
            for j in 0..=16 {
                for k in 0..=((top - 0.2) / 0.1).round() as usize {
                    xyz.push([10.0, -0.8 + 0.1 * j as f32, -1.5 + 0.1 * k as f32]);
                }
            }
            (xyz, first)
        };
        let bicycle = Detection {
            class_id: 1,
            score: 0.8,
            bbox: [44.0, 47.0, 56.0, 59.0],
        };
        let rider = Detection {
            class_id: 0,
            score: 0.7,
            bbox: [47.0, 38.0, 53.0, 57.0],
        };
        let run = |top: f32, dets: &[Detection], riderless: bool| {
            let (xyz, first) = scene(top);
            let views = [CameraView {
                camera: 0,
                calib: &c,
                detections: dets,
            }];
            let dn = DenoiseConfig {
                riderless_cycles: riderless,
                ..DenoiseConfig::default()
            };
            let labels = label_frame(&xyz, &views, &FusionConfig::default(), &dn, &names);
            let on_bicycle = labels.instance[first..].iter().filter(|&&i| i > 0).count();
            (labels, on_bicycle)
        };
        // Parked (its points stop at 1.0 m, nobody on it): rejected, its points no one's.
        let (labels, on) = run(1.0, std::slice::from_ref(&bicycle), false);
        assert!(labels.instances.is_empty());
        assert_eq!(on, 0);
        assert_eq!(labels.candidates[0].fate, Fate::Rejected(Reject::NoRider));
        // ... unless the config asks for cycles nobody rides.
        let (labels, on) = run(1.0, std::slice::from_ref(&bicycle), true);
        assert_eq!(labels.instances.len(), 1);
        assert!(on > 100, "{on}");
        // A rider's points reach 1.6 m: a cyclist.
        let (labels, _) = run(1.6, std::slice::from_ref(&bicycle), false);
        assert_eq!(labels.candidates[0].fate, Fate::Object);
        assert_eq!(labels.instances[0].class_id, 1);
        // A detector boxes the rider apart from the bicycle: a person box on it says ridden.
        let (labels, on) = run(1.0, &[bicycle.clone(), rider.clone()], false);
        assert_eq!(
            labels.candidates[0].fate,
            Fate::Object,
            "{:?}",
            labels.candidates
        );
        assert!(on > 100, "{on}");
        // A person beside it is no rider.
        let beside = Detection {
            bbox: [60.0, 38.0, 66.0, 57.0],
            ..rider
        };
        let (labels, _) = run(1.0, &[bicycle, beside], false);
        assert_eq!(labels.candidates[0].fate, Fate::Rejected(Reject::NoRider));
    }

    #[test]
    fn a_vehicle_box_on_a_vehicle_already_boxed_grows_it() {
        let c = forward();
        let dets = [Detection {
            class_id: 1,
            score: 0.9,
            bbox: [40.0, 45.0, 60.0, 60.0],
        }];
        let views = [CameraView {
            camera: 0,
            calib: &c,
            detections: &dets,
        }];
        let car = SceneObject {
            points: vec![0],
            view: 0,
            det: 0,
            cycle: None,
            box3d: Box3d {
                center: [12.0, 0.0, -0.9],
                length: 4.2,
                width: 1.8,
                height: 1.6,
                yaw: 0.0,
            },
        };
        // Points 11-13 m ahead are in its footprint; points at 15-16 m are not.
        let pts: Vec<[f32; 3]> = (0..10)
            .map(|i| [11.0 + 0.2 * i as f32, 0.5, -0.5])
            .chain((0..10).map(|i| [15.0 + 0.1 * i as f32, 0.5, -0.5]))
            .collect();
        let names = names();
        let inside: Vec<usize> = (0..10).collect();
        let car = [car];
        assert_eq!(inside_vehicle(&car, &views, &names, &pts, &inside), Some(0));
        let outside: Vec<usize> = (10..20).collect();
        assert_eq!(inside_vehicle(&car, &views, &names, &pts, &outside), None);
        // Half in and half out is not "mostly".
        let half: Vec<usize> = (5..15).collect();
        assert_eq!(inside_vehicle(&car, &views, &names, &pts, &half), None);
    }
}
