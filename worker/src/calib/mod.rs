//! Calibration: the TF tree (extrinsics) and camera models (intrinsics + lens distortion).

pub mod file;
pub mod rectify;

use std::collections::{HashMap, HashSet};

use nalgebra::{Isometry3, Matrix3x4, Point3, Quaternion, Translation3, UnitQuaternion};

use crate::input::msgs::{CameraInfo, TransformStamped};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibError {
    #[error(
        "no transform from '{source_frame}' to '{target_frame}' in the TF tree (frames: {frames})"
    )]
    NoPath {
        source_frame: String,
        target_frame: String,
        frames: String,
    },
    #[error("transform {parent} -> {child} is invalid: {reason}")]
    BadTransform {
        parent: String,
        child: String,
        reason: String,
    },
    #[error("camera_info of {camera}: {reason}")]
    BadCameraInfo { camera: String, reason: String },
}

#[derive(Debug, Clone)]
struct Edge {
    parent: String,
    /// (stamp ns, pose of child in parent), sorted by stamp; one entry for static transforms.
    samples: Vec<(i64, Isometry3<f64>)>,
    is_static: bool,
}

/// Transforms from `/tf_static` and `/tf`. Each child frame has one parent, as in tf2.
#[derive(Debug, Clone, Default)]
pub struct TfTree {
    edges: HashMap<String, Edge>,
}

fn to_iso(t: &TransformStamped) -> Result<Isometry3<f64>, CalibError> {
    let tr = &t.transform.translation;
    let q = &t.transform.rotation;
    let bad = |reason: &str| CalibError::BadTransform {
        parent: t.header.frame_id.clone(),
        child: t.child_frame_id.clone(),
        reason: reason.into(),
    };
    let vals = [tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w];
    if vals.iter().any(|v| !v.is_finite()) {
        return Err(bad("non-finite value"));
    }
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !(0.9..=1.1).contains(&norm) {
        return Err(bad(&format!(
            "rotation quaternion has norm {norm:.4}, expected 1"
        )));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(tr.x, tr.y, tr.z),
        UnitQuaternion::from_quaternion(quat),
    ))
}

impl TfTree {
    pub fn add(&mut self, t: &TransformStamped, is_static: bool) -> Result<(), CalibError> {
        let pose = to_iso(t)?;
        let stamp = t.header.stamp.to_ns();
        let e = self
            .edges
            .entry(t.child_frame_id.clone())
            .or_insert_with(|| Edge {
                parent: t.header.frame_id.clone(),
                samples: Vec::new(),
                is_static,
            });
        if is_static || e.is_static {
            // A static transform replaces any earlier one, as /tf_static latching does.
            e.parent = t.header.frame_id.clone();
            e.samples = vec![(stamp, pose)];
            e.is_static = true;
        } else {
            e.parent = t.header.frame_id.clone();
            let at = e.samples.partition_point(|(s, _)| *s <= stamp);
            e.samples.insert(at, (stamp, pose));
        }
        Ok(())
    }

    pub fn frames(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .edges
            .iter()
            .flat_map(|(c, e)| [c.clone(), e.parent.clone()])
            .collect::<HashSet<_>>()
            .into_iter()
            .collect();
        f.sort();
        f
    }

    /// The pose of `child` in its parent at `stamp`: static, interpolated between the two
    /// samples around it, or the nearest sample outside the recorded range.
    fn edge_pose(e: &Edge, stamp: i64) -> Isometry3<f64> {
        let s = &e.samples;
        if e.is_static || s.len() == 1 {
            return s[0].1;
        }
        let i = s.partition_point(|(t, _)| *t <= stamp);
        if i == 0 {
            return s[0].1;
        }
        if i == s.len() {
            return s[s.len() - 1].1;
        }
        let (t0, p0) = s[i - 1];
        let (t1, p1) = s[i];
        if t1 == t0 {
            return p1;
        }
        let a = (stamp - t0) as f64 / (t1 - t0) as f64;
        p0.lerp_slerp(&p1, a)
    }

    /// Chain from `frame` up to its root: (frame, pose of frame in root).
    fn to_root(&self, frame: &str, stamp: i64) -> Vec<(String, Isometry3<f64>)> {
        let mut chain = vec![(frame.to_string(), Isometry3::identity())];
        let mut cur = frame.to_string();
        let mut pose = Isometry3::identity();
        let mut seen = HashSet::new();
        while let Some(e) = self.edges.get(&cur) {
            if !seen.insert(cur.clone()) {
                break; // a cycle in a malformed tree: stop rather than loop
            }
            pose = Self::edge_pose(e, stamp) * pose;
            cur = e.parent.clone();
            chain.push((cur.clone(), pose));
        }
        chain
    }

    /// The transform that maps coordinates in `source` into `target` at `stamp`.
    pub fn lookup(
        &self,
        target: &str,
        source: &str,
        stamp: i64,
    ) -> Result<Isometry3<f64>, CalibError> {
        if target == source {
            return Ok(Isometry3::identity());
        }
        let a = self.to_root(source, stamp);
        let b = self.to_root(target, stamp);
        let b_map: HashMap<&str, &Isometry3<f64>> =
            b.iter().map(|(f, p)| (f.as_str(), p)).collect();
        for (f, root_from_source) in &a {
            if let Some(anc_from_target) = b_map.get(f.as_str()) {
                // a: pose of source in ancestor f; b: pose of target in f.
                return Ok(anc_from_target.inverse() * root_from_source);
            }
        }
        Err(CalibError::NoPath {
            source_frame: source.into(),
            target_frame: target.into(),
            frames: self.frames().join(", "),
        })
    }
}

/// Lens distortion of a raw image. `None` means the image is rectified (or the lens ideal)
/// and points are projected with the projection matrix P.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "model", content = "coefficients", rename_all = "snake_case")]
pub enum Distortion {
    None,
    /// k1, k2, p1, p2, k3 (OpenCV's five-coefficient model, ROS `plumb_bob`).
    PlumbBob([f64; 5]),
    /// k1, k2, p1, p2, k3, k4, k5, k6 (OpenCV's rational model, ROS `rational_polynomial`).
    RationalPolynomial([f64; 8]),
    /// k1, k2, k3, k4 (OpenCV's fisheye model, ROS `equidistant`).
    Equidistant([f64; 4]),
}

/// The distortion model names a calibration may give.
pub const DISTORTION_MODELS: [&str; 4] =
    ["plumb_bob", "rational_polynomial", "equidistant", "none"];

/// A calibration value that is wrong, with the field it is in (`K`, `D`, `P`, ...).
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: &'static str,
    pub message: String,
}

fn field_err(field: &'static str, message: impl Into<String>) -> FieldError {
    FieldError {
        field,
        message: message.into(),
    }
}

impl Distortion {
    /// The model of a calibration's `distortion_model` and `D`; all-zero coefficients are
    /// an ideal lens, whatever the model.
    pub fn from_coefficients(model: &str, d: &[f64]) -> Result<Distortion, FieldError> {
        if let Some(v) = d.iter().find(|v| !v.is_finite()) {
            return Err(field_err("D", format!("holds a non-finite value ({v})")));
        }
        // Drivers without a lens model publish an empty name and no coefficients.
        if model.is_empty() && d.iter().all(|v| *v == 0.0) {
            return Ok(Distortion::None);
        }
        if !DISTORTION_MODELS.contains(&model) {
            return Err(field_err(
                "distortion_model",
                format!(
                    "'{model}' is not a supported distortion model ({})",
                    DISTORTION_MODELS.join(", ")
                ),
            ));
        }
        if d.iter().all(|v| *v == 0.0) {
            return Ok(Distortion::None);
        }
        // Fewer coefficients than the model has are the leading ones (OpenCV accepts 4, 5,
        // 8 for the polynomial models); more than it has would be silently ignored terms.
        let take = |n: usize, min: usize| -> Result<Vec<f64>, FieldError> {
            if d.len() < min || d.len() > n {
                return Err(field_err(
                    "D",
                    format!(
                        "{model} takes {} coefficients, got {}",
                        if min == n {
                            n.to_string()
                        } else {
                            format!("{min} to {n}")
                        },
                        d.len()
                    ),
                ));
            }
            let mut c = d.to_vec();
            c.resize(n, 0.0);
            Ok(c)
        };
        Ok(match model {
            "plumb_bob" => {
                let c = take(5, 4)?;
                Distortion::PlumbBob([c[0], c[1], c[2], c[3], c[4]])
            }
            "rational_polynomial" => {
                // Ten or more (thin prism, tilt) are OpenCV's further models, not this one.
                let c = take(8, 4)?;
                let mut a = [0.0; 8];
                a.copy_from_slice(&c);
                Distortion::RationalPolynomial(a)
            }
            "equidistant" => {
                let c = take(4, 4)?;
                Distortion::Equidistant([c[0], c[1], c[2], c[3]])
            }
            _ => {
                return Err(field_err(
                    "D",
                    format!("distortion_model none with non-zero coefficients {d:?}"),
                ))
            }
        })
    }

    /// Normalised image coordinates (x/z, y/z) → distorted normalised coordinates; `None` at
    /// a pole of the rational model.
    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        match *self {
            Distortion::None => Some((x, y)),
            Distortion::PlumbBob([k1, k2, p1, p2, k3]) => {
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                Some(tangential(x, y, r2, radial, p1, p2))
            }
            Distortion::RationalPolynomial([k1, k2, p1, p2, k3, k4, k5, k6]) => {
                let r2 = x * x + y * y;
                let num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                let den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6));
                if den.abs() < 1e-12 {
                    return None;
                }
                Some(tangential(x, y, r2, num / den, p1, p2))
            }
            Distortion::Equidistant([k1, k2, k3, k4]) => {
                let r = (x * x + y * y).sqrt();
                if r < 1e-12 {
                    return Some((x, y));
                }
                let th = r.atan();
                let t2 = th * th;
                let thd = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
                let s = thd / r;
                Some((x * s, y * s))
            }
        }
    }

    /// The distorted radius of an undistorted normalised radius `r` (tangential terms aside):
    /// what must keep growing with `r` for the model to be one-to-one.
    fn radius(&self, r: f64) -> f64 {
        match self {
            Distortion::Equidistant(_) => {
                let (x, _) = self.apply(r, 0.0).unwrap_or((f64::NAN, 0.0));
                x
            }
            _ => {
                let (x, _) = self.apply(r, 0.0).unwrap_or((f64::NAN, 0.0));
                // Tangential terms at y = 0 add p2·3r²; take them out.
                let p2 = match self {
                    Distortion::PlumbBob(c) => c[3],
                    Distortion::RationalPolynomial(c) => c[3],
                    _ => 0.0,
                };
                x - 3.0 * p2 * r * r
            }
        }
    }
}

#[inline]
fn tangential(x: f64, y: f64, r2: f64, radial: f64, p1: f64, p2: f64) -> (f64, f64) {
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// Intrinsics of one camera.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    /// 3×3 camera matrix K (row-major).
    pub k: [f64; 9],
    /// 3×3 rectification rotation R (row-major): raw optical frame → rectified frame.
    pub r: [f64; 9],
    /// 3×4 projection matrix P (row-major), used for rectified images.
    pub p: [f64; 12],
    pub distortion: Distortion,
    /// The distortion model name and coefficients as recorded, kept for exports.
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// Largest squared normalised radius for which the distortion polynomial is trusted;
    /// beyond it a polynomial can fold far-off points back into the image.
    max_r2: f64,
}

/// Checks that a row-major 3×3 matrix is a rotation (calibration files are rounded, so
/// orthonormal to 1e-3); the message says what is wrong.
pub fn check_rotation(r: &[f64; 9]) -> Result<(), String> {
    let m = nalgebra::Matrix3::from_row_slice(r);
    let det = m.determinant();
    if det.abs() < 1e-6 {
        return Err(format!(
            "rotation is not invertible (determinant {det:.3e})"
        ));
    }
    let err = (m.transpose() * m - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if err > 1e-3 || det < 0.0 {
        return Err(format!(
            "rotation is not orthonormal (|RᵀR − I| = {err:.3e}, determinant {det:.4})"
        ));
    }
    Ok(())
}

/// The nearest rotation to a rounded calibration matrix (polar decomposition by SVD), as a
/// unit quaternion; `check_rotation` first.
pub fn nearest_rotation(r: &[f64; 9]) -> UnitQuaternion<f64> {
    let m = nalgebra::Matrix3::from_row_slice(r);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.expect("asked for"), svd.v_t.expect("asked for"));
    let mut q = u * vt;
    if q.determinant() < 0.0 {
        q = u * nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, -1.0)) * vt;
    }
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(q))
}

const IDENTITY3: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

impl CameraModel {
    pub fn from_camera_info(camera: &str, info: &CameraInfo) -> Result<Self, CalibError> {
        CameraModel::new(
            info.width,
            info.height,
            info.k,
            &info.d,
            &info.distortion_model,
            info.r,
            info.p,
        )
        .map_err(|e| CalibError::BadCameraInfo {
            camera: camera.into(),
            reason: format!("{}: {}", e.field, e.message),
        })
    }

    /// A camera from its calibration values, checked: the error names the field. A zero P
    /// (or R) means none was given: P = [K | 0], R = I.
    pub fn new(
        width: u32,
        height: u32,
        k: [f64; 9],
        d: &[f64],
        distortion_model: &str,
        r: [f64; 9],
        p: [f64; 12],
    ) -> Result<Self, FieldError> {
        if width == 0 || height == 0 {
            return Err(field_err(
                if width == 0 { "width" } else { "height" },
                format!("image size {width}x{height} is empty"),
            ));
        }
        for (field, vals) in [("K", &k[..]), ("R", &r[..]), ("P", &p[..])] {
            if let Some(v) = vals.iter().find(|v| !v.is_finite()) {
                return Err(field_err(field, format!("holds a non-finite value ({v})")));
            }
        }
        let distortion = Distortion::from_coefficients(distortion_model, d)?;
        let (fx, fy) = (k[0], k[4]);
        let p_valid = p[0] != 0.0 && p[5] != 0.0 && p[10] != 0.0;
        let k_valid = fx != 0.0 && fy != 0.0 && k[8] != 0.0;
        // Raw images project through K; rectified ones through P, which falls back to K.
        if (distortion != Distortion::None || !p_valid) && !k_valid {
            return Err(field_err(
                "K",
                format!(
                    "has a zero focal length (fx {fx}, fy {fy}, K[2][2] {})",
                    k[8]
                ),
            ));
        }
        if p.iter().any(|v| *v != 0.0) && !p_valid {
            return Err(field_err(
                "P",
                "has a zero focal length (P[0][0], P[1][1] or P[2][2] is 0)",
            ));
        }
        let r = if r.iter().all(|v| *v == 0.0) {
            IDENTITY3
        } else {
            check_rotation(&r).map_err(|m| field_err("R", m))?;
            r
        };
        let p = if p_valid {
            p
        } else {
            [
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ]
        };
        let mut m = CameraModel {
            width,
            height,
            k,
            r,
            p,
            distortion,
            distortion_model: distortion_model.to_string(),
            d: d.to_vec(),
            max_r2: f64::INFINITY,
        };
        if m.distortion != Distortion::None {
            m.max_r2 = m.trusted_r2();
        }
        Ok(m)
    }

    /// How far out the lens model is trusted: to twice the squared normalised radius of
    /// the image corners (polynomials are fitted inside the image), and never past the
    /// radius where the distorted radius stops growing (there the model folds back).
    fn trusted_r2(&self) -> f64 {
        let (fx, fy, cx, cy) = (self.k[0], self.k[4], self.k[2], self.k[5]);
        let (w, h) = (self.width as f64, self.height as f64);
        let corner_r2 = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
            .iter()
            .map(|(u, v)| ((u - cx) / fx).powi(2) + ((v - cy) / fy).powi(2))
            .fold(0.0, f64::max);
        let mut limit = match self.distortion {
            // The corners' distorted radius is an angle for a fisheye lens; allow half as
            // much again, and stay in front of the camera.
            Distortion::Equidistant(_) => (1.5 * corner_r2.sqrt())
                .min(89f64.to_radians())
                .tan()
                .powi(2),
            _ => corner_r2 * 2.0,
        };
        let r_max = limit.sqrt();
        let steps = 2000;
        let mut prev = 0.0;
        for i in 1..=steps {
            let r = r_max * i as f64 / steps as f64;
            let rd = self.distortion.radius(r);
            if rd.is_nan() || rd <= prev {
                limit = (r_max * (i - 1) as f64 / steps as f64).powi(2);
                break;
            }
            prev = rd;
        }
        limit
    }

    /// Projects a point in the camera's optical frame (x right, y down, z forward) to pixels.
    /// The caller checks depth; this returns `None` only where the lens model is not trusted.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        match &self.distortion {
            Distortion::None => {
                let m = &self.p;
                let w = m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11];
                let u = (m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]) / w;
                let v = (m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7]) / w;
                Some([u, v])
            }
            d => {
                let (x, y) = (p[0] / p[2], p[1] / p[2]);
                if x * x + y * y > self.max_r2 {
                    return None;
                }
                let (xd, yd) = d.apply(x, y)?;
                Some(self.pixel_of_normalised(xd, yd))
            }
        }
    }

    /// K applied to distorted normalised coordinates.
    #[inline]
    pub fn pixel_of_normalised(&self, xd: f64, yd: f64) -> [f64; 2] {
        let k = &self.k;
        [k[0] * xd + k[1] * yd + k[2], k[4] * yd + k[5]]
    }

    /// Whether normalised coordinates are inside the region the lens model is trusted.
    #[inline]
    pub fn trusted(&self, x: f64, y: f64) -> bool {
        x * x + y * y <= self.max_r2
    }

    /// The model of this camera's rectified image: no distortion, projection P · [R | 0]
    /// from the raw optical frame (R takes it into the rectified frame, P projects there).
    pub fn rectified(&self) -> CameraModel {
        let (p, r) = (&self.p, &self.r);
        let mut q = [0.0; 12];
        for i in 0..3 {
            for j in 0..3 {
                q[i * 4 + j] = (0..3).map(|l| p[i * 4 + l] * r[l * 3 + j]).sum();
            }
            q[i * 4 + 3] = p[i * 4 + 3];
        }
        CameraModel {
            width: self.width,
            height: self.height,
            k: [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]],
            r: IDENTITY3,
            p: q,
            distortion: Distortion::None,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            max_r2: f64::INFINITY,
        }
    }

    pub fn p_matrix(&self) -> Matrix3x4<f64> {
        Matrix3x4::from_row_slice(&self.p)
    }
}

/// A camera's full calibration relative to the LiDAR.
#[derive(Debug, Clone)]
pub struct CameraCalib {
    pub model: CameraModel,
    /// Maps LiDAR-frame coordinates into the camera's optical frame.
    pub cam_from_lidar: Isometry3<f64>,
}

impl CameraCalib {
    /// Pixel of a LiDAR-frame point, with its depth; `None` behind the camera or off-model.
    pub fn project_lidar_point(&self, p: [f64; 3], min_depth: f64) -> Option<([f64; 2], f64)> {
        let c = self.cam_from_lidar * Point3::new(p[0], p[1], p[2]);
        if c.z <= min_depth {
            return None;
        }
        self.model.project([c.x, c.y, c.z]).map(|uv| (uv, c.z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::msgs::{Header, Quaternion as Q, Time, Transform, Vector3};

    fn tf(parent: &str, child: &str, stamp: i64, t: [f64; 3], yaw: f64) -> TransformStamped {
        let (s, c) = (yaw / 2.0).sin_cos();
        TransformStamped {
            header: Header {
                stamp: Time::from_ns(stamp),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 {
                    x: t[0],
                    y: t[1],
                    z: t[2],
                },
                rotation: Q {
                    x: 0.0,
                    y: 0.0,
                    z: s,
                    w: c,
                },
            },
        }
    }

    fn apply(iso: &Isometry3<f64>, p: [f64; 3]) -> [f64; 3] {
        let q = iso * Point3::new(p[0], p[1], p[2]);
        [q.x, q.y, q.z]
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    #[test]
    fn chains_resolve_through_a_common_ancestor() {
        let mut t = TfTree::default();
        // base -> lidar (1 m up), base -> cam (0.5 m forward, turned 90° left)
        t.add(&tf("base", "lidar", 0, [0.0, 0.0, 1.0], 0.0), true)
            .unwrap();
        t.add(&tf("base", "mid", 0, [0.5, 0.0, 0.0], 0.0), true)
            .unwrap();
        t.add(
            &tf(
                "mid",
                "cam",
                0,
                [0.0, 0.0, 0.0],
                std::f64::consts::FRAC_PI_2,
            ),
            true,
        )
        .unwrap();
        let cam_from_lidar = t.lookup("cam", "lidar", 0).unwrap();
        // The lidar origin is at base (0, 0, 1): in cam, (-0.5, 0, 1) rotated by -90° → (0, 0.5, 1).
        assert!(close(
            apply(&cam_from_lidar, [0.0, 0.0, 0.0]),
            [0.0, 0.5, 1.0]
        ));
        let back = t.lookup("lidar", "cam", 0).unwrap();
        assert!(close(
            apply(&(back * cam_from_lidar), [1.0, 2.0, 3.0]),
            [1.0, 2.0, 3.0]
        ));
        let e = t.lookup("cam", "nowhere", 0).unwrap_err();
        assert!(
            e.to_string().contains("'nowhere'") && e.to_string().contains("base, cam, lidar, mid"),
            "{e}"
        );
    }

    #[test]
    fn dynamic_transforms_interpolate_and_hold_at_the_ends() {
        let mut t = TfTree::default();
        t.add(&tf("odom", "lidar", 1_000, [0.0, 0.0, 0.0], 0.0), false)
            .unwrap();
        t.add(&tf("odom", "lidar", 3_000, [2.0, 0.0, 0.0], 0.0), false)
            .unwrap();
        t.add(&tf("odom", "cam", 0, [0.0, 0.0, 0.0], 0.0), true)
            .unwrap();
        let at = |s| apply(&t.lookup("cam", "lidar", s).unwrap(), [0.0, 0.0, 0.0]);
        assert!(close(at(2_000), [1.0, 0.0, 0.0]));
        assert!(close(at(2_500), [1.5, 0.0, 0.0]));
        assert!(close(at(0), [0.0, 0.0, 0.0]));
        assert!(close(at(9_000), [2.0, 0.0, 0.0]));
    }

    #[test]
    fn bad_calibration_is_refused_with_the_reason() {
        let mut t = TfTree::default();
        let mut bad = tf("a", "b", 0, [0.0, 0.0, f64::NAN], 0.0);
        assert!(t
            .add(&bad, true)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        bad = tf("a", "b", 0, [0.0; 3], 0.0);
        bad.transform.rotation = Q {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
        assert!(t.add(&bad, true).unwrap_err().to_string().contains("norm"));

        let mut info = CameraInfo {
            header: Header::default(),
            height: 375,
            width: 1242,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [721.5, 0.0, 609.6, 0.0, 721.5, 172.9, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                721.5, 0.0, 609.6, 0.0, 0.0, 721.5, 172.9, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: Default::default(),
        };
        let m = CameraModel::from_camera_info("cam", &info).unwrap();
        assert_eq!(m.distortion, Distortion::None);
        let [u, v] = m.project([1.0, -0.5, 10.0]).unwrap();
        assert!(
            (u - (721.5 * 0.1 + 609.6)).abs() < 1e-9 && (v - (721.5 * -0.05 + 172.9)).abs() < 1e-9
        );
        info.k[2] = f64::NAN;
        assert!(CameraModel::from_camera_info("cam", &info)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        info.k[2] = 609.6;
        info.d = vec![0.1, 0.0, 0.0, 0.0];
        info.distortion_model = "fisheye_unknown".into();
        let e = CameraModel::from_camera_info("cam", &info)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("fisheye_unknown") && e.contains("camera_info of cam"),
            "{e}"
        );
    }

    #[test]
    fn plumb_bob_follows_the_opencv_equations() {
        let k = [2109.75, 0.0, 949.828, 0.0, 2071.72, 576.237, 0.0, 0.0, 1.0];
        let d = [-0.108145, 0.138668, -0.00379757, -0.00484127, 0.0];
        let info = CameraInfo {
            header: Header::default(),
            height: 1200,
            width: 1920,
            distortion_model: "plumb_bob".into(),
            d: d.to_vec(),
            k,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: Default::default(),
        };
        let m = CameraModel::from_camera_info("center_camera", &info).unwrap();
        let (x, y) = (0.3, -0.2);
        let r2: f64 = x * x + y * y;
        let radial = 1.0 + d[0] * r2 + d[1] * r2 * r2;
        let xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x);
        let yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y;
        let [u, v] = m.project([x * 5.0, y * 5.0, 5.0]).unwrap();
        assert!((u - (k[0] * xd + k[2])).abs() < 1e-9 && (v - (k[4] * yd + k[5])).abs() < 1e-9);
        // Far outside the field of view the polynomial is not trusted.
        assert!(m.project([50.0, 0.0, 1.0]).is_none());
    }
    fn model(w: u32, h: u32, k: [f64; 9], d: &[f64], name: &str) -> CameraModel {
        CameraModel::new(w, h, k, d, name, [0.0; 9], [0.0; 12]).unwrap()
    }

    #[test]
    fn rational_polynomial_follows_the_opencv_equations() {
        // A Luxonis OAK-D colour preview (250x250) as its ROS driver publishes it.
        let k = [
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
        let d = [
            -4.860828876495361,
            17.2819766998291,
            0.00020376102474983782,
            0.0010251018684357405,
            -25.172250747680664,
            -4.943647384643555,
            17.51442527770996,
            -25.290760040283203,
        ];
        let m = model(250, 250, k, &d, "rational_polynomial");
        assert_eq!(m.distortion, Distortion::RationalPolynomial(d));
        let [k1, k2, p1, p2, k3, k4, k5, k6] = d;
        for (x, y) in [(0.3, -0.2), (-0.5, 0.4), (0.05, 0.6)] {
            let r2: f64 = x * x + y * y;
            let radial = (1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2)
                / (1.0 + k4 * r2 + k5 * r2 * r2 + k6 * r2 * r2 * r2);
            let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            let [u, v] = m.project([x * 4.0, y * 4.0, 4.0]).unwrap();
            assert!((u - (k[0] * xd + k[2])).abs() < 1e-9, "{x} {y}: {u}");
            assert!((v - (k[4] * yd + k[5])).abs() < 1e-9, "{x} {y}: {v}");
        }
        assert!(m.project([40.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn equidistant_follows_the_opencv_fisheye_equations() {
        // A Kalibr calibration of a 752x480 global-shutter camera (EuRoC-style rig), in
        // OpenCV's fisheye (equidistant) model.
        let (fx, fy, cx, cy) = (
            461.487246372674,
            460.1113992557959,
            356.39105303227853,
            231.15719697054647,
        );
        let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
        let d = [
            -0.0016509958435871643,
            0.02437222940989351,
            -0.03582816956989852,
            0.019860839087717054,
        ];
        let m = model(752, 480, k, &d, "equidistant");
        assert_eq!(m.distortion, Distortion::Equidistant(d));
        for (x, y) in [(0.3, -0.2), (-0.7, 0.4), (0.0, 0.0), (1.2, 0.5)] {
            let r = f64::hypot(x, y);
            let th = r.atan();
            let thd = th
                * (1.0
                    + d[0] * th.powi(2)
                    + d[1] * th.powi(4)
                    + d[2] * th.powi(6)
                    + d[3] * th.powi(8));
            let s = if r > 0.0 { thd / r } else { 1.0 };
            let [u, v] = m.project([x * 3.0, y * 3.0, 3.0]).unwrap();
            assert!((u - (fx * x * s + cx)).abs() < 1e-9, "{x} {y}: {u}");
            assert!((v - (fy * y * s + cy)).abs() < 1e-9, "{x} {y}: {v}");
        }
    }

    #[test]
    fn bad_models_name_the_field() {
        let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
        let e =
            CameraModel::new(640, 480, k, &[0.1; 5], "kannala", [0.0; 9], [0.0; 12]).unwrap_err();
        assert_eq!(e.field, "distortion_model");
        assert!(e.message.contains("'kannala'"), "{}", e.message);
        let e =
            CameraModel::new(640, 480, k, &[0.1; 6], "plumb_bob", [0.0; 9], [0.0; 12]).unwrap_err();
        assert_eq!(
            (e.field, e.message.as_str()),
            ("D", "plumb_bob takes 4 to 5 coefficients, got 6")
        );
        let e = CameraModel::new(640, 480, k, &[0.1; 5], "equidistant", [0.0; 9], [0.0; 12])
            .unwrap_err();
        assert_eq!(e.field, "D");
        let mut z = k;
        z[0] = 0.0;
        let e =
            CameraModel::new(640, 480, z, &[0.1; 5], "plumb_bob", [0.0; 9], [0.0; 12]).unwrap_err();
        assert_eq!(e.field, "K");
        assert!(e.message.contains("zero focal length"));
        let mut n = k;
        n[4] = f64::NAN;
        assert_eq!(
            CameraModel::new(640, 480, n, &[0.0; 5], "plumb_bob", [0.0; 9], [0.0; 12])
                .unwrap_err()
                .field,
            "K"
        );
        let e = CameraModel::new(
            640,
            480,
            k,
            &[f64::INFINITY, 0.0, 0.0, 0.0, 0.0],
            "plumb_bob",
            [0.0; 9],
            [0.0; 12],
        )
        .unwrap_err();
        assert_eq!(e.field, "D");
        // A singular R (rank 2), and a shear.
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let e = CameraModel::new(640, 480, k, &[0.0; 5], "plumb_bob", r, [0.0; 12]).unwrap_err();
        assert_eq!(e.field, "R");
        assert!(e.message.contains("not invertible"), "{}", e.message);
        let r = [1.0, 0.2, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let e = CameraModel::new(640, 480, k, &[0.0; 5], "plumb_bob", r, [0.0; 12]).unwrap_err();
        assert!(e.message.contains("not orthonormal"), "{}", e.message);
        // Through CameraInfo the camera is named too.
        let info = CameraInfo {
            header: Header::default(),
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, 0.0, 0.0, 0.0, 0.0],
            k: z,
            r: [0.0; 9],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: Default::default(),
        };
        let e = CameraModel::from_camera_info("front", &info)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("camera_info of front: K: has a zero focal length"),
            "{e}"
        );
    }
}
