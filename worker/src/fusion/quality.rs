//! How far to trust a box: `quality` (0–1) and the `flags` that name what looks wrong.
//!
//! A box is judged on how well it explains its evidence: the 2D box it came from (the
//! projected 3D box against it), how much of the box its points span, its size against the
//! class, its bottom against the local ground, and whether its 2D box was cut by the image
//! border or hidden behind a nearer object's. [`Evidence`] is gathered where the points,
//! the calibration and the ground are at hand (fusion); [`assess`] turns it and the final
//! box (a track's refined box, when tracking refined it) into the score.
//!
//! The score is a logistic model of "this box matches a ground-truth object at BEV IoU ≥ 0.5",
//! its weights ([`WEIGHTS`]) fitted by [`fit`] on the 14 KITTI dev frames, with YOLOX-Nano and
//! with ground-truth 2D boxes pooled (README "Label quality" has the reliability table and the
//! leave-one-frame-out check). Physics limits are not fitted: a box no object of its class can
//! have (a 5 m tall car) or one floating above or sunk into the ground gets `quality` 0 and a
//! flag, and is kept — the user decides, through `--min-quality`.

use crate::calib::CameraCalib;
use crate::fusion::boxfit::{size_prior, Box3d};
use crate::fusion::ground::Ground;
use crate::fusion::{CameraView, Instance};

/// What a box's quality is judged on, besides the box itself.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Evidence {
    /// IoU of the sweep's 3D box projected into its camera (the hull of its corners, both
    /// clipped to the image) with its 2D box; `None` when too few corners project.
    pub iou_2d: Option<f32>,
    /// The z of the local ground under the box centre; `None` without a ground fit.
    pub ground_z: Option<f32>,
    /// How much of the box's length and width the object's points span (0–1).
    pub cover: [f32; 2],
    /// The 2D box touches the image border.
    pub truncated: bool,
    /// A nearer object's 2D box covers much of this one's.
    pub occluded: bool,
}

/// A 2D box within this many pixels of the image edge was cut by it.
const BORDER_PX: f32 = 2.0;
/// Share of a 2D box that a nearer object's 2D box must cover for it to count as occluded.
const OCCLUDED_SHARE: f32 = 0.3;
/// Corners nearer the camera than this do not project (m).
const MIN_DEPTH: f64 = 0.1;

fn area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

fn intersection(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    area(&[
        a[0].max(b[0]),
        a[1].max(b[1]),
        a[2].min(b[2]),
        a[3].min(b[3]),
    ])
}

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let i = intersection(a, b);
    let u = area(a) + area(b) - i;
    if u > 0.0 {
        i / u
    } else {
        0.0
    }
}

/// The eight corners of a box, in the LiDAR frame.
pub fn corners(b: &Box3d) -> [[f64; 3]; 8] {
    let (s, c) = (b.yaw as f64).sin_cos();
    let (l, w, h) = (
        b.length as f64 / 2.0,
        b.width as f64 / 2.0,
        b.height as f64 / 2.0,
    );
    let [cx, cy, cz] = b.center.map(f64::from);
    let mut out = [[0.0; 3]; 8];
    let mut k = 0;
    for dl in [-l, l] {
        for dw in [-w, w] {
            for dh in [-h, h] {
                out[k] = [cx + dl * c - dw * s, cy + dl * s + dw * c, cz + dh];
                k += 1;
            }
        }
    }
    out
}

/// The image rectangle the projected box covers, clipped to the image.
pub fn projected_rect(b: &Box3d, calib: &CameraCalib) -> Option<[f32; 4]> {
    let (w, h) = (calib.model.width as f32, calib.model.height as f32);
    let mut r = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    let mut n = 0;
    for p in corners(b) {
        if let Some(([u, v], _)) = calib.project_lidar_point(p, MIN_DEPTH) {
            let (u, v) = (u as f32, v as f32);
            r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
            n += 1;
        }
    }
    // With half the corners behind the camera the hull says little about the box.
    if n < 4 {
        return None;
    }
    let c = [r[0].max(0.0), r[1].max(0.0), r[2].min(w), r[3].min(h)];
    (c[2] > c[0] && c[3] > c[1]).then_some(c)
}

/// How much of the box's length and width the points span.
pub(crate) fn cover(b: &Box3d, pts: &[[f32; 3]]) -> [f32; 2] {
    if pts.is_empty() {
        return [0.0, 0.0];
    }
    let (s, c) = b.yaw.sin_cos();
    let mut e = [
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    ];
    for p in pts {
        let (dx, dy) = (p[0] - b.center[0], p[1] - b.center[1]);
        let (a, o) = (dx * c + dy * s, -dx * s + dy * c);
        e = [e[0].min(a), e[1].max(a), e[2].min(o), e[3].max(o)];
    }
    let r = |span: f32, size: f32| {
        if size > 0.0 {
            (span / size).clamp(0.0, 1.0)
        } else {
            0.0
        }
    };
    [r(e[1] - e[0], b.length), r(e[3] - e[2], b.width)]
}

/// The evidence of every instance of a sweep. `instance` is the per-point instance (0 =
/// none); `ground` the sweep's ground fit, when the method made one.
pub fn evidence(
    xyz: &[[f32; 3]],
    instance: &[u32],
    instances: &[Instance],
    views: &[CameraView<'_>],
    ground: Option<&Ground>,
) -> Vec<Evidence> {
    let mut pts: Vec<Vec<[f32; 3]>> = vec![Vec::new(); instances.len()];
    for (p, &id) in xyz.iter().zip(instance) {
        if id > 0 {
            if let Some(v) = pts.get_mut(id as usize - 1) {
                v.push(*p);
            }
        }
    }
    let range = |b: &Box3d| b.center[0].hypot(b.center[1]);
    instances
        .iter()
        .enumerate()
        .map(|(k, inst)| {
            let b = &inst.box3d;
            let view = views.iter().find(|v| v.camera == inst.camera);
            let iou_2d = view
                .and_then(|v| projected_rect(b, v.calib))
                .map(|r| iou(&r, &inst.bbox2d));
            let truncated = view.is_some_and(|v| {
                let (w, h) = (v.calib.model.width as f32, v.calib.model.height as f32);
                let d = &inst.bbox2d;
                d[0] <= BORDER_PX
                    || d[1] <= BORDER_PX
                    || d[2] >= w - BORDER_PX
                    || d[3] >= h - BORDER_PX
            });
            let occluded = instances.iter().any(|o| {
                o.id != inst.id
                    && o.camera == inst.camera
                    && range(&o.box3d) < range(b)
                    && intersection(&o.bbox2d, &inst.bbox2d) >= OCCLUDED_SHARE * area(&inst.bbox2d)
            });
            Evidence {
                iou_2d,
                ground_z: ground.map(|g| g.z_at(b.center[0], b.center[1])),
                cover: cover(b, &pts[k]),
                truncated,
                occluded,
            }
        })
        .collect()
}

/// What [`assess`] found wrong with a box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flag {
    /// Larger than any object of its class can be (physics: `quality` 0).
    ImplausibleSize,
    /// Its bottom more than [`GROUND_LIMIT`] above the ground (`quality` 0).
    Floating,
    /// Its bottom more than [`GROUND_LIMIT`] below the ground (`quality` 0).
    Sunk,
    /// The projected box and its 2D box overlap at IoU below 0.5.
    Poor2dAgreement,
    /// Its points span under half the box's length and width: the rest is the class prior.
    PartlySeen,
    /// Far from the class's typical size (a factor 1.5 in some extent).
    AtypicalSize,
    /// Fewer than [`FEW_POINTS`] points.
    FewPoints,
    Truncated,
    Occluded,
}

impl Flag {
    pub fn as_str(self) -> &'static str {
        match self {
            Flag::ImplausibleSize => "implausible_size",
            Flag::Floating => "floating",
            Flag::Sunk => "sunk",
            Flag::Poor2dAgreement => "poor_2d_agreement",
            Flag::PartlySeen => "partly_seen",
            Flag::AtypicalSize => "atypical_size",
            Flag::FewPoints => "few_points",
            Flag::Truncated => "truncated",
            Flag::Occluded => "occluded",
        }
    }

    pub const ALL: [Flag; 9] = [
        Flag::ImplausibleSize,
        Flag::Floating,
        Flag::Sunk,
        Flag::Poor2dAgreement,
        Flag::PartlySeen,
        Flag::AtypicalSize,
        Flag::FewPoints,
        Flag::Truncated,
        Flag::Occluded,
    ];
}

/// A box's bottom this far from the local ground is not standing on it, m. Road users stand
/// on the road; the ground fit's error on a slope or a kerb is a few decimetres.
pub const GROUND_LIMIT: f32 = 1.0;
/// Under this many points a box's extent is mostly its prior.
pub const FEW_POINTS: u32 = 20;

/// The largest extents (length, width, height, m) a box of a class can have, measured: road
/// vehicles by the legal limits (width 2.55 m in the EU and the US, height about 4.3 m in the
/// US and none stricter than 5 m anywhere; a passenger car or van at most 7.5 m long and 3.2 m
/// tall, the largest high-roof vans), a tram in sections, people and riders by the tallest
/// humans (2.4 m with a raised arm or a helmet); widths with the mirrors and the fit's spread
/// of a few decimetres on top (a truck's fit is 3.1 m wide on the dev frames).
fn limits(label: &str) -> Option<[f32; 3]> {
    Some(match label {
        "car" => [7.5, 3.0, 3.2],
        "truck" | "bus" => [25.0, 3.5, 5.0],
        "train" => [60.0, 4.0, 5.5],
        "person" => [1.5, 1.5, 2.4],
        "bicycle" | "motorcycle" => [3.0, 1.5, 2.4],
        _ => return None,
    })
}

/// The names of [`features`], in order (the `eval` report and README use them).
///
/// Of what the evidence holds, the model weighs what predicted a match on the dev frames left
/// one out (README "Box quality"): the detector's confidence, the 2D agreement, the amount of
/// points, how much of the width they span (a vehicle seen end-on or side-on), the 2D box cut
/// by the image border (the beyond-the-frustum growth boxes those whole), the size against the
/// class's typical one, and the class being a large vehicle (truck, bus, tram: at the same
/// evidence the dev frames' large-vehicle boxes matched more often, the fit's weight +0.46). The
/// range, the ground gap, the length cover and occlusion added nothing there; they stay
/// flags, and the ground and size limits physics.
pub const FEATURES: [&str; 7] = [
    "score",
    "iou_2d",
    "log_points",
    "cover_width",
    "truncated",
    "size_dev",
    "large_vehicle",
];

pub const NUM_FEATURES: usize = FEATURES.len();

/// The box and its judged facts, as [`assess`] reads them.
#[derive(Debug, Clone, Copy)]
pub struct BoxFacts<'a> {
    pub label: &'a str,
    pub score: f32,
    pub box3d: Box3d,
    pub num_points: u32,
    pub evidence: Evidence,
}

/// How far the box's extents are from the class's typical ones: the largest |ln(extent /
/// typical)| (KITTI's class means), at most 1.5.
fn size_dev(f: &BoxFacts<'_>) -> f64 {
    let b = &f.box3d;
    size_prior(f.label, crate::config::SizePriors::Kitti).map_or(0.0, |p| {
        let d = |v: f32, p: f32| ((v.max(1e-3) / p) as f64).ln().abs();
        d(b.length, p.length)
            .max(d(b.width, p.width))
            .max(d(b.height, p.height))
            .min(1.5)
    })
}

/// The model's inputs, each scaled to about 0–1.
pub fn features(f: &BoxFacts<'_>) -> [f64; NUM_FEATURES] {
    let ev = &f.evidence;
    [
        f.score as f64,
        ev.iou_2d.unwrap_or(0.0) as f64,
        ((1.0 + f.num_points as f64).ln() / 1000f64.ln()).min(1.5),
        ev.cover[1] as f64,
        ev.truncated as u8 as f64,
        size_dev(f),
        matches!(f.label, "truck" | "bus" | "train") as u8 as f64,
    ]
}

/// The model: intercept, then one weight per feature of [`FEATURES`]. Fitted by [`fit`] on the
/// 14 KITTI dev frames (YOLOX-Nano and ground-truth 2D boxes pooled); printed by
/// `cargo test --test it -- quality::box_quality --nocapture`.
pub const WEIGHTS: [f64; NUM_FEATURES + 1] =
    [-2.682, 1.351, 1.155, 1.508, 1.306, 0.460, -0.115, 0.462];

/// The L2 penalty of [`fit`] on the weights: the features are all of order 1, and with some
/// 130 boxes a penalty of 1 keeps any one weight from chasing a handful of them.
pub const LAMBDA: f64 = 1.0;

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The model's probability for features `x` under weights `w`.
pub fn predict(w: &[f64; NUM_FEATURES + 1], x: &[f64; NUM_FEATURES]) -> f64 {
    sigmoid(w[0] + w[1..].iter().zip(x).map(|(w, x)| w * x).sum::<f64>())
}

/// The quality of a box and its flags.
pub fn assess(f: &BoxFacts<'_>) -> (f32, Vec<Flag>) {
    let b = &f.box3d;
    let ev = &f.evidence;
    let mut flags = Vec::new();
    let mut impossible = false;
    if let Some(m) = limits(f.label) {
        if b.length > m[0] || b.width > m[1] || b.height > m[2] {
            flags.push(Flag::ImplausibleSize);
            impossible = true;
        }
    }
    if let Some(g) = ev.ground_z {
        let bottom = b.center[2] - b.height / 2.0 - g;
        if bottom > GROUND_LIMIT {
            flags.push(Flag::Floating);
            impossible = true;
        } else if bottom < -GROUND_LIMIT {
            flags.push(Flag::Sunk);
            impossible = true;
        }
    }
    if !ev.iou_2d.is_some_and(|v| v >= 0.5) {
        flags.push(Flag::Poor2dAgreement);
    }
    if ev.cover[0] < 0.5 && ev.cover[1] < 0.5 {
        flags.push(Flag::PartlySeen);
    }
    if !flags.contains(&Flag::ImplausibleSize) && size_dev(f) > 1.5f64.ln() {
        flags.push(Flag::AtypicalSize);
    }
    if f.num_points < FEW_POINTS {
        flags.push(Flag::FewPoints);
    }
    if ev.truncated {
        flags.push(Flag::Truncated);
    }
    if ev.occluded {
        flags.push(Flag::Occluded);
    }
    let q = if impossible {
        0.0
    } else {
        predict(&WEIGHTS, &features(f))
    };
    (q as f32, flags)
}

/// Flags as stored: their names joined by commas ("" for none).
pub fn flag_string(flags: &[Flag]) -> String {
    flags
        .iter()
        .map(|f| f.as_str())
        .collect::<Vec<_>>()
        .join(",")
}

/// Fits the logistic model to features and outcomes (Newton's method on the log-likelihood
/// with an L2 penalty `lambda` on the weights, not the intercept).
pub fn fit(x: &[[f64; NUM_FEATURES]], y: &[bool], lambda: f64) -> [f64; NUM_FEATURES + 1] {
    use nalgebra::{DMatrix, DVector};
    const P: usize = NUM_FEATURES + 1;
    let mut w = DVector::<f64>::zeros(P);
    for _ in 0..50 {
        let mut grad = DVector::<f64>::zeros(P);
        let mut hess = DMatrix::<f64>::zeros(P, P);
        for (xi, &yi) in x.iter().zip(y) {
            let mut v = DVector::<f64>::zeros(P);
            v[0] = 1.0;
            for j in 0..NUM_FEATURES {
                v[j + 1] = xi[j];
            }
            let p = sigmoid(w.dot(&v));
            grad += &v * ((yi as u8 as f64) - p);
            hess -= &v * v.transpose() * (p * (1.0 - p)).max(1e-9);
        }
        for j in 1..P {
            grad[j] -= lambda * w[j];
            hess[(j, j)] -= lambda;
        }
        let Some(step) = hess.lu().solve(&grad) else {
            break;
        };
        w -= &step;
        if step.norm() < 1e-9 {
            break;
        }
    }
    let mut out = [0.0; P];
    out.copy_from_slice(w.as_slice());
    out
}

/// Area under the ROC curve of `scores` for the outcomes `y` (ties count half); `None` when
/// one class is empty.
pub fn auc(scores: &[f64], y: &[bool]) -> Option<f64> {
    let pos: Vec<f64> = scores
        .iter()
        .zip(y)
        .filter(|p| *p.1)
        .map(|p| *p.0)
        .collect();
    let neg: Vec<f64> = scores
        .iter()
        .zip(y)
        .filter(|p| !*p.1)
        .map(|p| *p.0)
        .collect();
    if pos.is_empty() || neg.is_empty() {
        return None;
    }
    let mut s = 0.0;
    for p in &pos {
        for n in &neg {
            s += if p > n {
                1.0
            } else if p == n {
                0.5
            } else {
                0.0
            };
        }
    }
    Some(s / (pos.len() * neg.len()) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(label: &str, lwh: [f32; 3], z: f32, ground: Option<f32>) -> BoxFacts<'_> {
        BoxFacts {
            label,
            score: 0.9,
            box3d: Box3d {
                center: [10.0, 0.0, z],
                length: lwh[0],
                width: lwh[1],
                height: lwh[2],
                yaw: 0.0,
            },
            num_points: 300,
            evidence: Evidence {
                iou_2d: Some(0.8),
                ground_z: ground,
                cover: [0.9, 0.9],
                truncated: false,
                occluded: false,
            },
        }
    }

    #[test]
    fn physics_limits_give_zero_and_a_flag() {
        let (q, f) = assess(&facts("car", [4.0, 1.7, 5.0], -1.0, Some(-3.5)));
        assert_eq!(q, 0.0);
        assert!(f.contains(&Flag::ImplausibleSize), "{f:?}");
        let (q, f) = assess(&facts("car", [4.0, 1.7, 1.5], 0.5, Some(-1.7)));
        assert_eq!(q, 0.0);
        assert!(f.contains(&Flag::Floating), "{f:?}");
        let (q, f) = assess(&facts("car", [4.0, 1.7, 1.5], -3.0, Some(-1.7)));
        assert_eq!(q, 0.0);
        assert!(f.contains(&Flag::Sunk), "{f:?}");
        let (q, f) = assess(&facts("car", [4.0, 1.7, 1.5], -0.95, Some(-1.7)));
        assert!(q > 0.0, "{q} {f:?}");
        assert!(f.is_empty(), "{f:?}");
    }

    #[test]
    fn the_fit_recovers_a_separable_rule_and_auc_counts_ties_half() {
        let mut x = Vec::new();
        let mut y = Vec::new();
        for i in 0..200 {
            let mut f = [0.0; NUM_FEATURES];
            f[1] = (i % 20) as f64 / 20.0;
            f[0] = ((i * 7) % 13) as f64 / 13.0;
            x.push(f);
            y.push(f[1] + 0.1 * f[0] > 0.5);
        }
        let w = fit(&x, &y, 0.01);
        assert!(w[2] > 5.0 && w[2] > 3.0 * w[1].abs(), "{w:?}");
        let s: Vec<f64> = x.iter().map(|f| predict(&w, f)).collect();
        assert!(auc(&s, &y).unwrap() > 0.98);
        assert_eq!(auc(&[0.5, 0.5], &[true, false]), Some(0.5));
        assert_eq!(auc(&[0.5], &[true]), None);
    }

    #[test]
    fn corners_span_the_box() {
        let b = Box3d {
            center: [1.0, 2.0, 0.0],
            length: 4.0,
            width: 2.0,
            height: 1.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        let c = corners(&b);
        let xs: Vec<f64> = c.iter().map(|p| p[0]).collect();
        let ys: Vec<f64> = c.iter().map(|p| p[1]).collect();
        let span = |v: &[f64]| {
            v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
        };
        assert!((span(&xs) - 2.0).abs() < 1e-5 && (span(&ys) - 4.0).abs() < 1e-5);
    }
}
