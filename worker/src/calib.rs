//! Calibration: the TF tree (extrinsics) and camera models (intrinsics + lens distortion).

use std::collections::{HashMap, HashSet};

use nalgebra::{Isometry3, Matrix3x4, Point3, Quaternion, Translation3, UnitQuaternion};

use crate::msgs::{CameraInfo, TransformStamped};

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
    /// k1, k2, p1, p2, k3
    PlumbBob([f64; 5]),
}

/// Intrinsics of one camera.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    /// 3×3 camera matrix K (row-major).
    pub k: [f64; 9],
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

impl CameraModel {
    pub fn from_camera_info(camera: &str, info: &CameraInfo) -> Result<Self, CalibError> {
        let bad = |reason: String| CalibError::BadCameraInfo {
            camera: camera.into(),
            reason,
        };
        if info.width == 0 || info.height == 0 {
            return Err(bad(format!(
                "image size {}x{} is empty",
                info.width, info.height
            )));
        }
        if info
            .k
            .iter()
            .chain(info.p.iter())
            .chain(info.d.iter())
            .any(|v| !v.is_finite())
        {
            return Err(bad("K, P or D holds a non-finite value".into()));
        }
        let d_nonzero = info.d.iter().any(|v| *v != 0.0);
        let distortion = if !d_nonzero {
            Distortion::None
        } else {
            match info.distortion_model.as_str() {
                "plumb_bob" | "rational_polynomial" if info.d.len() >= 4 => {
                    if info.distortion_model == "rational_polynomial"
                        && info.d.iter().skip(5).any(|v| *v != 0.0)
                    {
                        return Err(bad(
                            "rational_polynomial with k4..k6 is not supported yet".into(),
                        ));
                    }
                    let mut c = [0.0; 5];
                    for (i, v) in info.d.iter().take(5).enumerate() {
                        c[i] = *v;
                    }
                    Distortion::PlumbBob(c)
                }
                m => {
                    return Err(bad(format!(
                        "distortion_model '{m}' with {} coefficients is not supported (supported: plumb_bob)",
                        info.d.len()
                    )))
                }
            }
        };
        let (fx, fy) = (info.k[0], info.k[4]);
        let p_valid = info.p[0] != 0.0 && info.p[5] != 0.0 && info.p[10] != 0.0;
        if distortion == Distortion::None && !p_valid && (fx == 0.0 || fy == 0.0) {
            return Err(bad("both K and P are empty".into()));
        }
        if distortion != Distortion::None && (fx == 0.0 || fy == 0.0) {
            return Err(bad("K has a zero focal length".into()));
        }
        let p = if p_valid {
            info.p
        } else {
            let k = info.k;
            [
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ]
        };
        let mut m = CameraModel {
            width: info.width,
            height: info.height,
            k: info.k,
            p,
            distortion,
            distortion_model: info.distortion_model.clone(),
            d: info.d.clone(),
            max_r2: f64::INFINITY,
        };
        if m.distortion != Distortion::None {
            let (cx, cy) = (info.k[2], info.k[5]);
            let corners = [
                (0.0, 0.0),
                (m.width as f64, 0.0),
                (0.0, m.height as f64),
                (m.width as f64, m.height as f64),
            ];
            let r2 = corners
                .iter()
                .map(|(u, v)| ((u - cx) / fx).powi(2) + ((v - cy) / fy).powi(2))
                .fold(0.0, f64::max);
            m.max_r2 = r2 * 2.0;
        }
        Ok(m)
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
            Distortion::PlumbBob([k1, k2, p1, p2, k3]) => {
                let (x, y) = (p[0] / p[2], p[1] / p[2]);
                let r2 = x * x + y * y;
                if r2 > self.max_r2 {
                    return None;
                }
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
                let k = &self.k;
                Some([k[0] * xd + k[1] * yd + k[2], k[4] * yd + k[5]])
            }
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
    use crate::msgs::{Header, Quaternion as Q, Time, Transform, Vector3};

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
}
