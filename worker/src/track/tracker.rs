//! Tracks across sweeps: each sweep's objects associated with the live tracks (constant-
//! velocity Kalman filter on the ground plane of the segment's frame, Hungarian assignment on
//! the predicted centre distance, as AB3DMOT does), in frame order, on the writing thread.
//!
//! A segment is a stretch of sweeps with a continuous ego motion; its frame is the LiDAR frame
//! of its first sweep. A scene cut ends every track, so a bag of unrelated sweeps (the shared
//! KITTI object bags) gives one track per object and sweep, and its labels are what per-sweep
//! labelling gives.

use std::collections::{HashMap, VecDeque};

use nalgebra::{Matrix2, Matrix2x4, Matrix4, Point3, Vector2, Vector4};
use pathfinding::prelude::{kuhn_munkres, Matrix};

use super::ego::{register, EgoMotion, EgoParams, Motion};
use super::fill::{interpolate, Fill, Placed};
use super::refine::{refine_track, Obs, Refined};
use crate::config::{SizePriors, TrackingConfig};
use crate::fusion::FrameLabels;
use crate::num::floor_i32;

/// Which objects may be one track: a detector calls a van a car in one sweep and a truck in the
/// next, but never a person.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Group {
    Vehicle,
    Person,
    Cycle,
    Other,
}

fn group(class: &str) -> Group {
    match class {
        "car" | "truck" | "bus" | "train" => Group::Vehicle,
        "person" => Group::Person,
        "bicycle" | "motorcycle" => Group::Cycle,
        _ => Group::Other,
    }
}

/// How far (m) a detection may be from a track's predicted centre to continue it: a sweep's
/// box centre moves with the part of the object in view (up to half a car's length between an
/// end-on and a side view), and a first prediction has no velocity yet (30 m/s is 3 m a sweep
/// at 10 Hz; the gate grows with the time since the track was last seen).
fn gate(g: Group, dt: f64) -> f64 {
    let (base, speed) = match g {
        Group::Vehicle => (2.0, 20.0),
        Group::Cycle => (1.2, 8.0),
        Group::Person | Group::Other => (1.0, 3.0),
    };
    base + speed * dt.max(0.0)
}

/// A track being followed.
struct Live {
    id: u32,
    group: Group,
    /// x, y, vx, vy in the segment's frame, at `stamp_ns`.
    x: Vector4<f64>,
    p: Matrix4<f64>,
    stamp_ns: i64,
    /// Sweeps since it was last seen.
    missed: u32,
    obs: Vec<Obs>,
    /// Its points in the segment's frame, one per voxel (bounded by [`MAX_TRACK_POINTS`]).
    points: HashMap<[i32; 3], [f32; 3]>,
    /// Its boxes in the sweeps where the detector missed it, with those sweeps' poses and
    /// stamps (refined again when the track ends).
    fills: Vec<(Fill, Motion, i64)>,
}

/// A sweep of the current segment that a gap may still fill.
struct Recent {
    frame: u32,
    stamp_ns: i64,
    pose: Motion,
    /// The instance the sweep's next fill takes.
    next_instance: u32,
    /// Its detected boxes: a gap's box on one of them is that object, which another track
    /// took in this sweep.
    detected: Vec<crate::fusion::boxfit::Box3d>,
}

/// Side of the voxels a track's aggregated points are kept in, m: finer than the beam spacing
/// on a near car, so aggregation never loses the extent.
const TRACK_VOXEL: f32 = 0.05;
/// A track keeps at most this many aggregated voxels: a car's faces at 5 cm are ~10⁴.
const MAX_TRACK_POINTS: usize = 30_000;

/// What a sweep's tracking found, per instance of its labels in their order.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTracks {
    /// The continuous stretch of the ego motion this sweep belongs to.
    pub segment: u32,
    /// This sweep's LiDAR pose in the segment's frame (`p_segment = pose * p_sweep`).
    pub pose: Motion,
    /// Per instance: its track (≥ 1, unique over the bag).
    pub track: Vec<u32>,
    /// Per instance: its velocity over the ground in this sweep's LiDAR frame, m/s; `None`
    /// until the track has been seen twice.
    pub velocity: Vec<Option<[f32; 2]>>,
    /// Boxes for earlier sweeps (at most `max_gap` back) where the detector missed a track
    /// that this sweep saw again (`tracking.fill_gaps`).
    pub fills: Vec<Fill>,
}

impl FrameTracks {
    /// A sweep labelled alone, with tracking off: its own segment, identity pose, and tracks
    /// `first_track`, `first_track + 1`, … for its `instances` objects.
    pub fn alone(segment: u32, first_track: u32, instances: usize) -> FrameTracks {
        FrameTracks {
            segment,
            pose: Motion::identity(),
            track: (0..instances as u32).map(|k| first_track + k).collect(),
            velocity: vec![None; instances],
            fills: Vec::new(),
        }
    }
}

/// How tracking went over a run, for `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrackingSummary {
    pub enabled: bool,
    /// Segments of continuous ego motion (1 + scene cuts).
    pub segments: u32,
    pub tracks: u32,
    /// Tracks seen in more than one sweep.
    pub multi_sweep_tracks: u32,
    /// The longest track, in sweeps.
    pub longest: u32,
    /// Tracks whose boxes were refined from all their sweeps, static and moving.
    pub refined_static: u32,
    pub refined_moving: u32,
    /// Boxes given to sweeps where the detector missed a track (`tracking.fill_gaps`).
    #[serde(default)]
    pub filled: u32,
}

pub struct Tracker {
    cfg: TrackingConfig,
    ego: EgoParams,
    priors: SizePriors,
    /// Refine boxes (the `geometric` method's boxes only: the others keep the paper's).
    refine: bool,
    prev_static: Option<Vec<[f32; 3]>>,
    last_motion: Motion,
    segment: Option<u32>,
    pose: Motion,
    live: Vec<Live>,
    /// The segment's last `max_gap` sweeps, oldest first.
    recent: VecDeque<Recent>,
    next_id: u32,
    refined: HashMap<(u32, u32), Refined>,
    summary: TrackingSummary,
}

impl Tracker {
    pub fn new(cfg: &TrackingConfig, priors: SizePriors, refine: bool) -> Tracker {
        Tracker {
            cfg: cfg.clone(),
            ego: EgoParams::default(),
            priors,
            refine,
            prev_static: None,
            last_motion: Motion::identity(),
            segment: None,
            pose: Motion::identity(),
            live: Vec::new(),
            recent: VecDeque::new(),
            next_id: 1,
            refined: HashMap::new(),
            summary: TrackingSummary {
                enabled: cfg.enabled,
                ..Default::default()
            },
        }
    }

    /// Tracks one sweep: `statics` are its static points (`None` when tracking is off: every
    /// sweep is then its own segment).
    pub fn update(
        &mut self,
        frame: u32,
        stamp_ns: i64,
        xyz: &[[f32; 3]],
        statics: Option<Vec<[f32; 3]>>,
        labels: &FrameLabels,
        class_names: &[String],
    ) -> FrameTracks {
        self.advance_ego(statics);
        let segment = self.segment.unwrap_or(0);
        let pose = self.pose;
        let n = labels.instances.len();
        // Detections' centres in the segment's frame.
        let centres: Vec<Vector2<f64>> = labels
            .instances
            .iter()
            .map(|inst| {
                let c = inst.box3d.center;
                let w = pose * Point3::new(c[0] as f64, c[1] as f64, c[2] as f64);
                Vector2::new(w.x, w.y)
            })
            .collect();
        let groups: Vec<Group> = labels
            .instances
            .iter()
            .map(|i| group(class_names.get(i.class_id).map_or("", String::as_str)))
            .collect();
        let predicted: Vec<(Vector4<f64>, Matrix4<f64>)> = self
            .live
            .iter()
            .map(|t| predict(&t.x, &t.p, dt_s(t.stamp_ns, stamp_ns)))
            .collect();
        let assigned = self.assign(&centres, &groups, &predicted, stamp_ns);

        // Each instance's points, for the tracks' aggregates.
        let mut members: Vec<Vec<u32>> = vec![Vec::new(); n];
        for (i, &id) in labels.instance.iter().enumerate() {
            if id > 0 && (id as usize) <= n {
                members[id as usize - 1].push(i as u32);
            }
        }
        let mut track = vec![0u32; n];
        let mut velocity = vec![None; n];
        let mut seen = vec![false; self.live.len()];
        let mut fills = Vec::new();
        for (d, inst) in labels.instances.iter().enumerate() {
            let class = class_names.get(inst.class_id).cloned().unwrap_or_default();
            let t = match assigned[d] {
                Some(t) => {
                    seen[t] = true;
                    let (x, p) = predicted[t];
                    let (x, p) = kalman_update(&x, &p, &centres[d]);
                    let live = &mut self.live[t];
                    live.x = x;
                    live.p = p;
                    live.stamp_ns = stamp_ns;
                    let missed = std::mem::take(&mut live.missed) as usize;
                    let gap = self.cfg.fill_gaps && missed > 0 && missed <= self.recent.len();
                    if let (true, Some(before)) = (gap, live.obs.last()) {
                        let start = self.recent.len() - missed;
                        let (a, b) = (
                            Placed {
                                box3d: &before.box3d,
                                pose: &before.pose,
                                stamp_ns: before.stamp_ns,
                            },
                            Placed {
                                box3d: &inst.box3d,
                                pose: &pose,
                                stamp_ns,
                            },
                        );
                        // The class of the surer detection: a van is a car in one sweep and a
                        // truck in the next.
                        let class = if before.score >= inst.score {
                            before.class.clone()
                        } else {
                            class.clone()
                        };
                        for r in self.recent.range_mut(start..) {
                            let (box3d, velocity) = interpolate(a, b, &r.pose, r.stamp_ns);
                            if r.detected.iter().any(|d| overlaps(d, &box3d)) {
                                continue;
                            }
                            let f = Fill {
                                frame: r.frame,
                                instance: r.next_instance,
                                track: live.id,
                                class: class.clone(),
                                score: before.score.min(inst.score),
                                box3d,
                                velocity,
                            };
                            r.next_instance += 1;
                            fills.push(f.clone());
                            live.fills.push((f, r.pose, r.stamp_ns));
                        }
                    }
                    t
                }
                None => {
                    let id = self.next_id;
                    self.next_id += 1;
                    self.live.push(Live {
                        id,
                        group: groups[d],
                        x: Vector4::new(centres[d].x, centres[d].y, 0.0, 0.0),
                        p: initial_covariance(),
                        stamp_ns,
                        missed: 0,
                        obs: Vec::new(),
                        points: HashMap::new(),
                        fills: Vec::new(),
                    });
                    seen.push(true);
                    self.live.len() - 1
                }
            };
            let live = &mut self.live[t];
            track[d] = live.id;
            if !live.obs.is_empty() {
                // In this sweep's axes: v_sweep = Rᵀ v_segment.
                let v = pose.rotation.inverse() * nalgebra::Vector3::new(live.x[2], live.x[3], 0.0);
                velocity[d] = Some([v.x as f32, v.y as f32]);
            }
            live.obs.push(Obs {
                frame,
                instance: inst.id,
                stamp_ns,
                pose,
                class,
                box3d: inst.box3d,
                num_points: inst.num_points,
                score: inst.score,
            });
            if self.refine {
                for &i in &members[d] {
                    if live.points.len() >= MAX_TRACK_POINTS {
                        break;
                    }
                    let p = xyz[i as usize];
                    let w = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                    let w = [w.x as f32, w.y as f32, w.z as f32];
                    live.points
                        .entry(w.map(|v| floor_i32(v / TRACK_VOXEL)))
                        .or_insert(w);
                }
            }
        }
        // Tracks not seen: coast, and end after `max_gap` sweeps without a detection.
        let max_gap = self.cfg.max_gap;
        let mut k = 0;
        while k < self.live.len() {
            if !seen[k] {
                self.live[k].missed += 1;
                if self.live[k].missed > max_gap {
                    let t = self.live.swap_remove(k);
                    seen.swap_remove(k);
                    self.end(t);
                    continue;
                }
            }
            k += 1;
        }
        if self.cfg.fill_gaps {
            self.recent.push_back(Recent {
                frame,
                stamp_ns,
                pose,
                next_instance: n as u32 + 1,
                detected: labels.instances.iter().map(|i| i.box3d).collect(),
            });
            while self.recent.len() > max_gap as usize {
                self.recent.pop_front();
            }
        }
        self.summary.filled += fills.len() as u32;
        FrameTracks {
            segment,
            pose,
            track,
            velocity,
            fills,
        }
    }

    /// The ego motion up to this sweep: registration onto the previous sweep, or a new segment.
    fn advance_ego(&mut self, statics: Option<Vec<[f32; 3]>>) {
        let moved = match (&self.prev_static, &statics) {
            (Some(prev), Some(cur)) => match register(prev, cur, self.last_motion, &self.ego) {
                EgoMotion::Moved { motion, .. } => Some(motion),
                EgoMotion::SceneCut { .. } => None,
            },
            _ => None,
        };
        match moved {
            Some(m) => {
                self.pose *= m;
                self.last_motion = m;
            }
            None => {
                self.end_all();
                // A gap never spans a scene cut: every track ended at it.
                self.recent.clear();
                self.segment = Some(self.segment.map_or(0, |s| s + 1));
                self.summary.segments += 1;
                self.pose = Motion::identity();
                self.last_motion = Motion::identity();
            }
        }
        self.prev_static = statics;
    }

    /// Hungarian assignment of detections to tracks on the predicted centre distance, within
    /// each pair's gate and group.
    fn assign(
        &self,
        centres: &[Vector2<f64>],
        groups: &[Group],
        predicted: &[(Vector4<f64>, Matrix4<f64>)],
        stamp_ns: i64,
    ) -> Vec<Option<usize>> {
        let (nd, nt) = (centres.len(), self.live.len());
        if nd == 0 || nt == 0 {
            return vec![None; nd];
        }
        // kuhn_munkres maximises a sum of integer weights over a matrix with no more rows than
        // columns: weights are minus millimetres, and a pair outside its gate weighs so little
        // that any assignment with one more allowed pair is better.
        const FORBIDDEN: i64 = -1_000_000_000_000;
        let n = nd.max(nt);
        let mut m = Matrix::new(n, n, FORBIDDEN);
        for d in 0..nd {
            for t in 0..nt {
                let live = &self.live[t];
                if live.group != groups[d] {
                    continue;
                }
                let x = &predicted[t].0;
                let dist = (Vector2::new(x[0], x[1]) - centres[d]).norm();
                if dist <= gate(groups[d], dt_s(live.stamp_ns, stamp_ns)) {
                    m[(d, t)] = -(dist * 1000.0).round() as i64;
                }
            }
        }
        let (_, cols) = kuhn_munkres(&m);
        (0..nd)
            .map(|d| {
                let t = cols[d];
                (t < nt && m[(d, t)] > FORBIDDEN).then_some(t)
            })
            .collect()
    }

    fn end(&mut self, t: Live) {
        self.summary.tracks += 1;
        let len = t.obs.len() as u32;
        self.summary.longest = self.summary.longest.max(len);
        if len > 1 {
            self.summary.multi_sweep_tracks += 1;
        }
        if !self.refine || t.obs.len() < 2 {
            return;
        }
        // In voxel order: a HashMap's order changes from process to process, and the box fit
        // samples the points by stride, so a run would not repeat exactly.
        let mut voxels: Vec<([i32; 3], [f32; 3])> = t.points.into_iter().collect();
        voxels.sort_unstable_by_key(|v| v.0);
        let points: Vec<[f32; 3]> = voxels.into_iter().map(|v| v.1).collect();
        let (refined, moving) = refine_track(&t.obs, &points, self.priors);
        if moving {
            self.summary.refined_moving += 1;
        } else {
            self.summary.refined_static += 1;
        }
        for (o, r) in t.obs.iter().zip(refined) {
            self.refined.insert((o.frame, o.instance), r);
        }
        // A fill lies between the refined boxes either side of its gap, as it lay between
        // the sweeps' own ones: the track's one size, and its heading.
        for (f, pose, stamp_ns) in &t.fills {
            let before = t.obs.iter().rev().find(|o| o.frame < f.frame);
            let after = t.obs.iter().find(|o| o.frame > f.frame);
            let (Some(a), Some(b)) = (before, after) else {
                continue;
            };
            let (Some(ra), Some(rb)) = (
                self.refined.get(&(a.frame, a.instance)),
                self.refined.get(&(b.frame, b.instance)),
            ) else {
                continue;
            };
            let (box3d, velocity) = interpolate(
                Placed {
                    box3d: &ra.box3d,
                    pose: &a.pose,
                    stamp_ns: a.stamp_ns,
                },
                Placed {
                    box3d: &rb.box3d,
                    pose: &b.pose,
                    stamp_ns: b.stamp_ns,
                },
                pose,
                *stamp_ns,
            );
            self.refined
                .insert((f.frame, f.instance), Refined { box3d, velocity });
        }
    }

    fn end_all(&mut self) {
        for t in std::mem::take(&mut self.live) {
            self.end(t);
        }
    }

    /// Ends every track: the refined boxes by (frame, instance), and the run's tally.
    pub fn finish(mut self) -> (HashMap<(u32, u32), Refined>, TrackingSummary) {
        self.end_all();
        (self.refined, self.summary)
    }
}

/// Whether two boxes are one object from above: either's centre in the other's footprint.
fn overlaps(a: &crate::fusion::boxfit::Box3d, b: &crate::fusion::boxfit::Box3d) -> bool {
    use crate::fusion::denoise::in_footprint;
    in_footprint(a, &b.center) || in_footprint(b, &a.center)
}

fn dt_s(from_ns: i64, to_ns: i64) -> f64 {
    (to_ns - from_ns) as f64 / 1e9
}

/// A new track's uncertainty: its position as measured, its velocity unknown (±10 m/s).
fn initial_covariance() -> Matrix4<f64> {
    Matrix4::from_diagonal(&Vector4::new(0.25, 0.25, 100.0, 100.0))
}

/// Constant velocity over `dt` s, with a white-noise acceleration of 3 m/s² (a car braking
/// or turning; a walker's changes are smaller).
fn predict(x: &Vector4<f64>, p: &Matrix4<f64>, dt: f64) -> (Vector4<f64>, Matrix4<f64>) {
    let dt = dt.max(0.0);
    let mut f = Matrix4::identity();
    f[(0, 2)] = dt;
    f[(1, 3)] = dt;
    let q = 9.0;
    let (d2, d3, d4) = (dt * dt, dt * dt * dt / 2.0, dt.powi(4) / 4.0);
    let mut qm = Matrix4::zeros();
    for a in 0..2 {
        qm[(a, a)] = d4 * q;
        qm[(a, a + 2)] = d3 * q;
        qm[(a + 2, a)] = d3 * q;
        qm[(a + 2, a + 2)] = d2 * q;
    }
    (f * x, f * p * f.transpose() + qm)
}

/// The measurement is the box centre on the ground plane; a sweep's box centre is good to
/// about 0.3 m (the part of the object in view moves it).
fn kalman_update(
    x: &Vector4<f64>,
    p: &Matrix4<f64>,
    z: &Vector2<f64>,
) -> (Vector4<f64>, Matrix4<f64>) {
    let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
    let r = Matrix2::from_diagonal(&Vector2::new(0.09, 0.09));
    let s = h * p * h.transpose() + r;
    let Some(si) = s.try_inverse() else {
        return (*x, *p);
    };
    let k = p * h.transpose() * si;
    let x = x + k * (z - h * x);
    let p = (Matrix4::identity() - k * h) * p;
    (x, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_velocity_is_learnt_from_positions() {
        let (mut x, mut p) = (Vector4::new(0.0, 0.0, 0.0, 0.0), initial_covariance());
        for k in 1..=10 {
            (x, p) = predict(&x, &p, 0.1);
            (x, p) = kalman_update(&x, &p, &Vector2::new(k as f64 * 1.0, 0.5 * k as f64 * 0.1));
        }
        // 10 m/s along x, 0.5 m/s along y.
        assert!((x[2] - 10.0).abs() < 0.5, "{x:?}");
        assert!((x[3] - 0.5).abs() < 0.3, "{x:?}");
    }

    /// Three sweeps of a standing ego (the same static scene: walls on three sides) with
    /// `dets` per sweep as (class id, x, y): what the tracker filled.
    fn fills_of(dets: &[Vec<(usize, f32, f32)>]) -> Vec<Fill> {
        use crate::fusion::boxfit::Box3d;
        use crate::fusion::Instance;
        let mut walls = Vec::new();
        for i in 0..40 {
            for j in 0..10 {
                let (a, h) = (i as f32 * 0.5 - 10.0, j as f32 * 0.3 + 0.5);
                walls.push([a, 15.0, h]);
                walls.push([a, -15.0, h]);
                walls.push([20.0, a * 0.7, h]);
            }
        }
        let cfg = TrackingConfig {
            fill_gaps: true,
            ..Default::default()
        };
        let names = ["car".to_string(), "person".to_string()];
        let mut t = Tracker::new(&cfg, SizePriors::Kitti, false);
        let mut fills = Vec::new();
        for (k, d) in dets.iter().enumerate() {
            let labels = FrameLabels {
                instances: d
                    .iter()
                    .enumerate()
                    .map(|(i, &(class_id, x, y))| Instance {
                        id: i as u32 + 1,
                        class_id,
                        score: 0.8,
                        camera: 0,
                        bbox2d: [0.0; 4],
                        box3d: Box3d {
                            center: [x, y, -0.9],
                            length: 4.0,
                            width: 1.8,
                            height: 1.5,
                            yaw: 0.0,
                        },
                        num_points: 50,
                        evidence: Default::default(),
                    })
                    .collect(),
                ..Default::default()
            };
            let ft = t.update(
                k as u32,
                k as i64 * 100_000_000,
                &[],
                Some(walls.clone()),
                &labels,
                &names,
            );
            assert_eq!(ft.segment, 0, "sweep {k} registered");
            fills.extend(ft.fills);
        }
        fills
    }

    #[test]
    fn a_gap_is_filled_but_not_on_an_object_another_track_saw() {
        // A car missed in sweep 1 is filled there, after the sweep's own objects.
        let f = fills_of(&[
            vec![(0, 10.0, 0.0)],
            vec![(1, 5.0, 6.0)],
            vec![(0, 10.0, 0.0)],
        ]);
        assert_eq!(f.len(), 1, "{f:?}");
        assert_eq!((f[0].frame, f[0].instance, f[0].track), (1, 2, 1));
        assert!((f[0].box3d.center[0] - 10.0).abs() < 1e-3, "{f:?}");
        // Where sweep 1 saw something else there (a "person", so another track), no fill.
        let f = fills_of(&[
            vec![(0, 10.0, 0.0)],
            vec![(1, 10.2, 0.1)],
            vec![(0, 10.0, 0.0)],
        ]);
        assert!(f.is_empty(), "{f:?}");
    }

    #[test]
    fn gates_grow_with_the_time_unseen() {
        assert!(gate(Group::Vehicle, 0.1) < gate(Group::Vehicle, 0.3));
        assert!(gate(Group::Person, 0.1) < gate(Group::Vehicle, 0.1));
    }
}
