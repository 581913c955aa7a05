//! KITTI object-benchmark files: `calib/ID.txt` and `label_2/ID.txt`.
//!
//! The evaluation reads them as ground truth, and `detections = kitti-label2:DIR` feeds the
//! `label_2` 2D boxes to the pipeline in place of the detector, so that the 3D step can be
//! measured on its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::config::{ConfigError, DetectionsConfig};
use crate::detect::Detection;

#[derive(Debug, thiserror::Error)]
pub enum KittiError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// A 3×4 affine map `x ↦ M · [x, 1]`.
pub type Affine = [[f64; 4]; 3];

/// Applies a 3×4 matrix to `[p, 1]`.
pub fn apply(m: &Affine, p: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
}

/// `a · b` for 3×4 matrices read as 4×4 with a last row of `[0, 0, 0, 1]`.
pub fn compose(a: &Affine, b: &Affine) -> Affine {
    let mut out = [[0.0; 4]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v =
                (0..3).map(|k| a[i][k] * b[k][j]).sum::<f64>() + if j == 3 { a[i][3] } else { 0.0 };
        }
    }
    out
}

/// The inverse of an affine map; `None` when its 3×3 part is singular.
pub fn invert(m: &Affine) -> Option<Affine> {
    let a = |i: usize, j: usize| m[i][j];
    let det = a(0, 0) * (a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1))
        - a(0, 1) * (a(1, 0) * a(2, 2) - a(1, 2) * a(2, 0))
        + a(0, 2) * (a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0));
    if !det.is_finite() || det.abs() < 1e-12 {
        return None;
    }
    // Adjugate / determinant.
    let inv3 = [
        [
            (a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1)) / det,
            (a(0, 2) * a(2, 1) - a(0, 1) * a(2, 2)) / det,
            (a(0, 1) * a(1, 2) - a(0, 2) * a(1, 1)) / det,
        ],
        [
            (a(1, 2) * a(2, 0) - a(1, 0) * a(2, 2)) / det,
            (a(0, 0) * a(2, 2) - a(0, 2) * a(2, 0)) / det,
            (a(0, 2) * a(1, 0) - a(0, 0) * a(1, 2)) / det,
        ],
        [
            (a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0)) / det,
            (a(0, 1) * a(2, 0) - a(0, 0) * a(2, 1)) / det,
            (a(0, 0) * a(1, 1) - a(0, 1) * a(1, 0)) / det,
        ],
    ];
    let t = [m[0][3], m[1][3], m[2][3]];
    let mut out = [[0.0; 4]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = inv3[i][j];
        }
        out[i][3] = -(0..3).map(|k| inv3[i][k] * t[k]).sum::<f64>();
    }
    Some(out)
}

/// The matrices of a KITTI object calib file that map velodyne points into image 2.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiCalib {
    pub p2: Affine,
    pub r0_rect: [[f64; 3]; 3],
    pub tr_velo_to_cam: Affine,
}

impl KittiCalib {
    pub fn read(path: &Path) -> Result<Self, KittiError> {
        let text = std::fs::read_to_string(path).map_err(|source| KittiError::Io {
            path: path.into(),
            source,
        })?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, KittiError> {
        let get = |key: &str, n: usize| -> Result<Vec<f64>, KittiError> {
            for (i, line) in text.lines().enumerate() {
                let Some((k, v)) = line.split_once(':') else {
                    continue;
                };
                if k.trim() != key {
                    continue;
                }
                let vals: Result<Vec<f64>, _> = v.split_whitespace().map(str::parse).collect();
                let err = |message: String| KittiError::Parse {
                    path: path.into(),
                    line: i + 1,
                    message,
                };
                let vals = vals.map_err(|e| err(format!("{key}: {e}")))?;
                if vals.len() != n || vals.iter().any(|v| !v.is_finite()) {
                    return Err(err(format!(
                        "{key} has {} values, expected {n} finite numbers",
                        vals.len()
                    )));
                }
                return Ok(vals);
            }
            Err(KittiError::Parse {
                path: path.into(),
                line: 0,
                message: format!("no '{key}:' line"),
            })
        };
        let m34 = |v: &[f64]| -> Affine {
            [
                [v[0], v[1], v[2], v[3]],
                [v[4], v[5], v[6], v[7]],
                [v[8], v[9], v[10], v[11]],
            ]
        };
        let r = get("R0_rect", 9)?;
        Ok(KittiCalib {
            p2: m34(&get("P2", 12)?),
            r0_rect: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            tr_velo_to_cam: m34(&get("Tr_velo_to_cam", 12)?),
        })
    }

    /// `R0_rect · Tr_velo_to_cam`: velodyne → rectified camera coordinates.
    pub fn rect_from_velo(&self) -> Affine {
        let r = &self.r0_rect;
        let r0: Affine = [
            [r[0][0], r[0][1], r[0][2], 0.0],
            [r[1][0], r[1][1], r[1][2], 0.0],
            [r[2][0], r[2][1], r[2][2], 0.0],
        ];
        compose(&r0, &self.tr_velo_to_cam)
    }

    /// `P2 · R0_rect · Tr_velo_to_cam`: velodyne → `(u·w, v·w, w)` of image 2.
    pub fn image_from_velo(&self) -> Affine {
        compose(&self.p2, &self.rect_from_velo())
    }
}

/// One line of a KITTI `label_2` file.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiObject {
    pub kind: String,
    /// x1, y1, x2, y2 in image 2, pixels.
    pub bbox: [f64; 4],
    /// h, w, l in metres.
    pub hwl: [f64; 3],
    /// Bottom centre of the box in rectified camera coordinates.
    pub loc: [f64; 3],
    pub rotation_y: f64,
}

impl KittiObject {
    /// The KITTI inside test, in rectified camera coordinates: within the box rotated by
    /// `rotation_y` about the camera y axis, from the bottom (`loc`) up `h` (−y).
    pub fn contains_rect(&self, rect: [f64; 3]) -> bool {
        let d = [
            rect[0] - self.loc[0],
            rect[1] - self.loc[1],
            rect[2] - self.loc[2],
        ];
        let (s, c) = self.rotation_y.sin_cos();
        let lx = c * d[0] - s * d[2];
        let lz = s * d[0] + c * d[2];
        let [h, w, l] = self.hwl;
        lx.abs() <= l / 2.0 && lz.abs() <= w / 2.0 && d[1] >= -h && d[1] <= 0.0
    }
}

pub fn read_labels(path: &Path) -> Result<Vec<KittiObject>, KittiError> {
    let text = std::fs::read_to_string(path).map_err(|source| KittiError::Io {
        path: path.into(),
        source,
    })?;
    parse_labels(&text, path)
}

pub fn parse_labels(text: &str, path: &Path) -> Result<Vec<KittiObject>, KittiError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        let err = |message: String| KittiError::Parse {
            path: path.into(),
            line: i + 1,
            message,
        };
        // 15 fields, or 16 with a detection score.
        if f.len() != 15 && f.len() != 16 {
            return Err(err(format!("{} fields, expected 15 or 16", f.len())));
        }
        let mut n = [0f64; 14];
        for (k, v) in n.iter_mut().enumerate() {
            *v = f[k + 1]
                .parse()
                .map_err(|e| err(format!("field {}: '{}': {e}", k + 2, f[k + 1])))?;
            if !v.is_finite() {
                return Err(err(format!("field {} is not finite", k + 2)));
            }
        }
        out.push(KittiObject {
            kind: f[0].to_string(),
            bbox: [n[3], n[4], n[5], n[6]],
            hwl: [n[7], n[8], n[9]],
            loc: [n[10], n[11], n[12]],
            rotation_y: n[13],
        });
    }
    Ok(out)
}

/// The COCO name a detector would give a KITTI type; `None` for DontCare, Misc and unknown
/// types, which no detector is asked to find.
pub fn coco_class(kind: &str) -> Option<&'static str> {
    match kind {
        "Car" | "Van" => Some("car"),
        "Truck" => Some("truck"),
        "Tram" => Some("train"),
        "Pedestrian" | "Person_sitting" => Some("person"),
        "Cyclist" => Some("bicycle"),
        _ => None,
    }
}

/// The `label_2` boxes of frame `id` under `dir` as detections of score 1, with class ids
/// into `class_names`. A type whose COCO name is not in `class_names` is dropped.
pub fn label2_detections(
    dir: &Path,
    id: &str,
    class_names: &[String],
) -> Result<Vec<Detection>, KittiError> {
    let path = dir.join("label_2").join(format!("{id}.txt"));
    Ok(read_labels(&path)?
        .iter()
        .filter_map(|o| {
            let name = coco_class(&o.kind)?;
            let class_id = class_names.iter().position(|c| c == name)?;
            let b = o.bbox.map(|v| v as f32);
            // A degenerate box has no frustum; skipping it keeps the contract's x2 > x1.
            (b[2] > b[0] && b[3] > b[1]).then_some(Detection {
                class_id,
                score: 1.0,
                bbox: b,
            })
        })
        .collect())
}

/// The `label_2` boxes of a run (`detections = kitti-label2:DIR`): sweep i takes the i-th
/// KITTI id, from the config or from the bag's `kitti_frame_ids` metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Label2Boxes {
    pub dir: PathBuf,
    pub ids: Vec<String>,
}

impl Label2Boxes {
    pub fn new(
        cfg: &DetectionsConfig,
        bag_metadata: &BTreeMap<String, String>,
        frames: usize,
    ) -> Result<Self, ConfigError> {
        let ids: Vec<String> = if cfg.frames.is_empty() {
            bag_metadata
                .get("kitti_frame_ids")
                .map(|s| s.split_whitespace().map(String::from).collect())
                .unwrap_or_default()
        } else {
            cfg.frames.clone()
        };
        let bad = |message: String| ConfigError::Invalid {
            field: "detections".into(),
            message,
        };
        if ids.is_empty() {
            return Err(bad(
                "kitti-label2 needs the KITTI id of every sweep: give them (--frames) or use a \
                 bag with kitti_frame_ids metadata"
                    .into(),
            ));
        }
        if ids.len() < frames {
            return Err(bad(format!(
                "the bag has {frames} sweeps but only {} KITTI ids are given ({})",
                ids.len(),
                ids.join(" ")
            )));
        }
        let given = cfg.kitti_label2.clone().unwrap_or_default();
        let dir = std::fs::canonicalize(&given).unwrap_or(given);
        if !dir.join("label_2").is_dir() {
            return Err(bad(format!("{} has no label_2 folder", dir.display())));
        }
        Ok(Label2Boxes { dir, ids })
    }

    /// The boxes of sweep `frame`, with class ids into `class_names`.
    pub fn frame(&self, frame: u32, class_names: &[String]) -> Result<Vec<Detection>, ConfigError> {
        let id = self
            .ids
            .get(frame as usize)
            .ok_or_else(|| ConfigError::Invalid {
                field: "detections".into(),
                message: format!("no KITTI id for sweep {frame}"),
            })?;
        label2_detections(&self.dir, id, class_names).map_err(|e| ConfigError::Invalid {
            field: "detections".into(),
            message: e.to_string(),
        })
    }

    /// The config as it was resolved, to be recorded.
    pub fn recorded(&self) -> DetectionsConfig {
        DetectionsConfig {
            kitti_label2: Some(self.dir.clone()),
            frames: self.ids.clone(),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affine_inverse_round_trips() {
        let m: Affine = [
            [0.0, -1.0, 0.0, 0.5],
            [0.0, 0.0, -1.0, -0.2],
            [1.0, 0.0, 0.0, 1.5],
        ];
        let inv = invert(&m).unwrap();
        let p = [3.0, -2.0, 0.7];
        let q = apply(&inv, apply(&m, p));
        assert!((0..3).all(|i| (p[i] - q[i]).abs() < 1e-12));
        assert!(invert(&[[0.0; 4]; 3]).is_none());
    }

    #[test]
    fn label_lines_parse_and_map_to_coco() {
        let text =
            "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n\
                    DontCare -1 -1 -10 0.00 190.00 20.00 210.00 -1 -1 -1 -1000 -1000 -1000 -10\n";
        let objs = parse_labels(text, Path::new("x.txt")).unwrap();
        assert_eq!(objs.len(), 2);
        assert_eq!(objs[0].hwl, [1.65, 1.67, 3.64]);
        assert_eq!(objs[0].loc, [-0.65, 1.71, 46.70]);
        assert_eq!(coco_class(&objs[0].kind), Some("car"));
        assert_eq!(coco_class(&objs[1].kind), None);
        let bad = parse_labels("Car 0 0\n", Path::new("x.txt")).unwrap_err();
        assert!(bad.to_string().contains("line 1"), "{bad}");
    }
}
