//! Calibration from files, overriding (or supplying) the bag's CameraInfo and TF: the
//! project's JSON/YAML format (`schemas/calibration.schema.json`, also the inline form of a
//! job config), a KITTI object `calib.txt`, and ROS `camera_info` YAML
//! (camera_calibration_parsers). The kind is recognised from the content, not the name.
//!
//! Every value is checked before a run starts, and an error names the field it is in
//! (`calibration cameras[0].K: expected 9 numbers, got 8`).

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::calib::{check_rotation, nearest_rotation, CameraModel, FieldError};

/// Calibration files are a few kB; anything much larger is not one.
const MAX_FILE_BYTES: u64 = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum CalibFileError {
    #[error("cannot read calibration file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("calibration {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("calibration {field}: {message} ({origin})")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
    #[error("calibration {origin}: {message}")]
    Assign { origin: String, message: String },
}

/// Numbers given flat (`[a, b, c, ...]`) or as rows (`[[a, b], [c, d]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Numbers {
    Flat(Vec<f64>),
    Rows(Vec<Vec<f64>>),
}

impl Numbers {
    fn flat(&self) -> Vec<f64> {
        match self {
            Numbers::Flat(v) => v.clone(),
            Numbers::Rows(r) => r.iter().flatten().copied().collect(),
        }
    }
}

/// The LiDAR-to-camera transform: maps LiDAR coordinates into the camera's optical frame
/// (x right, y down, z forward), `p_cam = T · p_lidar`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extrinsic {
    /// 4×4 (or its top 3×4) row-major homogeneous matrix.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matrix: Option<Numbers>,
    /// Metres, with `quaternion`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub translation: Option<Vec<f64>>,
    /// x, y, z, w (ROS order), with `translation`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quaternion: Option<Vec<f64>>,
}

fn default_model() -> String {
    "plumb_bob".into()
}

/// One camera of a calibration file (`schemas/calibration.schema.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCalibration {
    /// Image topic this camera is; may be left out when the run has one camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
    pub width: u32,
    pub height: u32,
    #[serde(rename = "K")]
    pub k: Numbers,
    #[serde(rename = "D", default = "no_numbers")]
    pub d: Numbers,
    #[serde(default = "default_model")]
    pub distortion_model: String,
    /// Rectification rotation (3×3); default identity.
    #[serde(rename = "R", default, skip_serializing_if = "Option::is_none")]
    pub r: Option<Numbers>,
    /// Projection of the rectified image (3×4); default [K | 0].
    #[serde(rename = "P", default, skip_serializing_if = "Option::is_none")]
    pub p: Option<Numbers>,
    /// Absent: the transform comes from the bag's TF (the image frame_id).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_to_camera: Option<Extrinsic>,
}

fn no_numbers() -> Numbers {
    Numbers::Flat(Vec::new())
}

/// A calibration file of the project's format, and the inline `calibration` of a config.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationDoc {
    pub cameras: Vec<CameraCalibration>,
}

/// A value error at a path below the camera (`K`, `lidar_to_camera.matrix`).
#[derive(Debug, Clone, PartialEq)]
pub struct PathError {
    pub field: String,
    pub message: String,
}

fn sized<const N: usize>(field: &str, v: &[f64]) -> Result<[f64; N], PathError> {
    if v.len() != N {
        return Err(PathError {
            field: field.into(),
            message: format!("expected {N} numbers, got {}", v.len()),
        });
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(PathError {
            field: field.into(),
            message: format!("holds a non-finite value ({x})"),
        });
    }
    let mut a = [0.0; N];
    a.copy_from_slice(v);
    Ok(a)
}

fn from_field(e: FieldError, rename: &dyn Fn(&str) -> String) -> PathError {
    PathError {
        field: rename(e.field),
        message: e.message,
    }
}

/// A rotation and translation given as one matrix, checked and made a rigid transform.
fn rigid(field: &str, rot: &[f64; 9], t: [f64; 3]) -> Result<Isometry3<f64>, PathError> {
    check_rotation(rot).map_err(|message| PathError {
        field: field.into(),
        message,
    })?;
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        nearest_rotation(rot),
    ))
}

impl Extrinsic {
    pub fn isometry(&self) -> Result<Isometry3<f64>, PathError> {
        match (&self.matrix, &self.translation, &self.quaternion) {
            (Some(m), None, None) => {
                let v = m.flat();
                let field = "lidar_to_camera.matrix";
                if v.len() != 16 && v.len() != 12 {
                    return Err(PathError {
                        field: field.into(),
                        message: format!("expected 16 numbers (4×4) or 12 (3×4), got {}", v.len()),
                    });
                }
                let m: [f64; 16] = if v.len() == 16 {
                    sized(field, &v)?
                } else {
                    let a: [f64; 12] = sized(field, &v)?;
                    let mut m = [0.0; 16];
                    m[..12].copy_from_slice(&a);
                    m[15] = 1.0;
                    m
                };
                if (m[12], m[13], m[14], m[15]) != (0.0, 0.0, 0.0, 1.0) {
                    return Err(PathError {
                        field: field.into(),
                        message: format!(
                            "the last row is {} {} {} {}, expected 0 0 0 1",
                            m[12], m[13], m[14], m[15]
                        ),
                    });
                }
                let rot = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
                rigid(field, &rot, [m[3], m[7], m[11]])
            }
            (None, Some(t), Some(q)) => {
                let t: [f64; 3] = sized("lidar_to_camera.translation", t)?;
                let q: [f64; 4] = sized("lidar_to_camera.quaternion", q)?;
                let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
                let n = quat.norm();
                if !(0.9..=1.1).contains(&n) {
                    return Err(PathError {
                        field: "lidar_to_camera.quaternion".into(),
                        message: format!(
                            "norm {n:.4}, expected 1 (a rotation is a unit quaternion x, y, z, w)"
                        ),
                    });
                }
                Ok(Isometry3::from_parts(
                    Translation3::new(t[0], t[1], t[2]),
                    UnitQuaternion::from_quaternion(quat),
                ))
            }
            _ => Err(PathError {
                field: "lidar_to_camera".into(),
                message: "give either matrix, or translation and quaternion".into(),
            }),
        }
    }
}

impl CameraCalibration {
    /// The camera's model and, when given, its LiDAR-to-camera transform.
    pub fn resolve(&self) -> Result<(CameraModel, Option<Isometry3<f64>>), PathError> {
        let k: [f64; 9] = sized("K", &self.k.flat())?;
        let r: [f64; 9] = match &self.r {
            Some(r) => sized("R", &r.flat())?,
            None => [0.0; 9],
        };
        let p: [f64; 12] = match &self.p {
            Some(p) => sized("P", &p.flat())?,
            None => [0.0; 12],
        };
        let model = CameraModel::new(
            self.width,
            self.height,
            k,
            &self.d.flat(),
            &self.distortion_model,
            r,
            p,
        )
        .map_err(|e| from_field(e, &|f| f.to_string()))?;
        let ext = self
            .lidar_to_camera
            .as_ref()
            .map(|e| e.isometry())
            .transpose()?;
        Ok((model, ext))
    }
}

/// A camera's calibration from a file or inline, before it is matched to a camera topic.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The image topic it names (from the file or from `TOPIC=FILE`).
    pub topic: Option<String>,
    /// A camera_info YAML's `camera_name`, matched against frame ids and topic namespaces.
    pub camera_name: Option<String>,
    pub model: CameraModel,
    pub cam_from_lidar: Option<Isometry3<f64>>,
    /// What the summary reports: `file: PATH (kind)` or `inline: cameras[i]`.
    pub source: String,
    /// The file gives no image size (KITTI): take it from the camera's first image.
    pub size_from_image: bool,
}

/// What a file turned out to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Doc,
    Kitti,
    CameraInfo,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Doc => "calibration",
            Kind::Kitti => "KITTI calib.txt",
            Kind::CameraInfo => "camera_info YAML",
        }
    }
}

/// Recognises a calibration text by its content.
pub fn detect_kind(text: &str) -> Option<Kind> {
    let has_key = |k: &str| {
        text.lines().any(|l| {
            l.trim_start()
                .strip_prefix(k)
                .is_some_and(|r| r.starts_with(':'))
        })
    };
    if has_key("P2") && has_key("Tr_velo_to_cam") {
        return Some(Kind::Kitti);
    }
    let v: serde_yaml::Value = serde_yaml::from_str(text).ok()?;
    let m = v.as_mapping()?;
    if m.contains_key("cameras") {
        Some(Kind::Doc)
    } else if m.contains_key("camera_matrix") {
        Some(Kind::CameraInfo)
    } else {
        None
    }
}

/// The entries of one calibration file. `topic` is the `TOPIC=` of `--calibration`.
pub fn load_file(path: &Path, topic: Option<&str>) -> Result<Vec<Entry>, CalibFileError> {
    let io = |source| CalibFileError::Io {
        path: path.into(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    let origin = format!("file {}", path.display());
    if len > MAX_FILE_BYTES {
        return Err(CalibFileError::Parse {
            origin,
            message: format!("{len} bytes is too large for a calibration file"),
        });
    }
    let text = std::fs::read_to_string(path).map_err(io)?;
    let shown = std::fs::canonicalize(path).unwrap_or_else(|_| path.into());
    parse_text(&text, &origin, &format!("file: {}", shown.display()), topic)
}

/// The entries of a calibration text; `origin` names it in errors, `source` in the summary.
pub fn parse_text(
    text: &str,
    origin: &str,
    source: &str,
    topic: Option<&str>,
) -> Result<Vec<Entry>, CalibFileError> {
    let Some(kind) = detect_kind(text) else {
        return Err(CalibFileError::Parse {
            origin: origin.into(),
            message: "not a calibration: expected a `cameras` list (schemas/calibration.schema.json), a KITTI calib.txt (P2, R0_rect, Tr_velo_to_cam) or a ROS camera_info YAML (image_width, camera_matrix, ...)".into(),
        });
    };
    let invalid = |e: PathError| CalibFileError::Invalid {
        origin: origin.into(),
        field: e.field,
        message: e.message,
    };
    let parse = |e: serde_yaml::Error| CalibFileError::Parse {
        origin: origin.into(),
        message: e.to_string(),
    };
    let source = format!("{source} ({})", kind.name());
    match kind {
        Kind::Doc => {
            let doc: CalibrationDoc = serde_yaml::from_str(text).map_err(parse)?;
            doc_entries(&doc, topic, &source).map_err(|(i, e)| {
                invalid(PathError {
                    field: format!("cameras[{i}].{}", e.field),
                    message: e.message,
                })
            })
        }
        Kind::Kitti => {
            let (model, ext) = kitti(text).map_err(invalid)?;
            Ok(vec![Entry {
                topic: topic.map(String::from),
                camera_name: None,
                model,
                cam_from_lidar: Some(ext),
                source,
                size_from_image: true,
            }])
        }
        Kind::CameraInfo => {
            let ci: CameraInfoYaml = serde_yaml::from_str(text).map_err(parse)?;
            let model = ci.model().map_err(invalid)?;
            Ok(vec![Entry {
                topic: topic.map(String::from),
                camera_name: ci.camera_name.clone().filter(|n| !n.is_empty()),
                model,
                cam_from_lidar: None,
                source: format!("{source} + TF"),
                size_from_image: false,
            }])
        }
    }
}

/// The entries of a calibration document (a file's or a config's inline one).
pub fn doc_entries(
    doc: &CalibrationDoc,
    topic: Option<&str>,
    source: &str,
) -> Result<Vec<Entry>, (usize, PathError)> {
    let mut out = Vec::new();
    for (i, c) in doc.cameras.iter().enumerate() {
        let (model, ext) = c.resolve().map_err(|e| (i, e))?;
        let topic = c.topic.clone().or_else(|| {
            (doc.cameras.len() == 1)
                .then(|| topic.map(String::from))
                .flatten()
        });
        out.push(Entry {
            topic,
            camera_name: None,
            model,
            source: format!(
                "{source} cameras[{i}]{}",
                if ext.is_none() { " + TF" } else { "" }
            ),
            cam_from_lidar: ext,
            size_from_image: false,
        });
    }
    Ok(out)
}

/// KITTI object calib: camera 2 is `K = P2[:, :3]`, `P = [K | 0]`, no distortion, and the
/// P2 offset folds into the transform: `T = Trans(K⁻¹ P2[:, 3]) · R0_rect · Tr_velo_to_cam`,
/// so `P · T · x = P2 · R0_rect · Tr_velo_to_cam · x` (as the shared bags' TF is made).
fn kitti(text: &str) -> Result<(CameraModel, Isometry3<f64>), PathError> {
    let get = |key: &str| -> Result<Vec<f64>, PathError> {
        let line = text
            .lines()
            .find_map(|l| {
                l.trim_start()
                    .strip_prefix(key)
                    .and_then(|r| r.strip_prefix(':'))
            })
            .ok_or_else(|| PathError {
                field: key.into(),
                message: "is missing".into(),
            })?;
        line.split_whitespace()
            .map(|t| {
                t.parse::<f64>().map_err(|_| PathError {
                    field: key.into(),
                    message: format!("'{t}' is not a number"),
                })
            })
            .collect()
    };
    let p2: [f64; 12] = sized("P2", &get("P2")?)?;
    let r0: [f64; 9] = sized("R0_rect", &get("R0_rect")?)?;
    let tr: [f64; 12] = sized("Tr_velo_to_cam", &get("Tr_velo_to_cam")?)?;
    let k = [
        p2[0], p2[1], p2[2], p2[4], p2[5], p2[6], p2[8], p2[9], p2[10],
    ];
    let model = CameraModel::new(
        // KITTI calib files carry no image size: the plan takes it from the images
        // (`Entry::size_from_image`); without distortion the size only bounds the image.
        1,
        1,
        k,
        &[0.0; 5],
        "plumb_bob",
        [0.0; 9],
        [0.0; 12],
    )
    .map_err(|e| from_field(e, &|_| "P2".into()))?;
    check_rotation(&r0).map_err(|message| PathError {
        field: "R0_rect".into(),
        message,
    })?;
    let tr_rot = [
        tr[0], tr[1], tr[2], tr[4], tr[5], tr[6], tr[8], tr[9], tr[10],
    ];
    check_rotation(&tr_rot).map_err(|message| PathError {
        field: "Tr_velo_to_cam".into(),
        message,
    })?;
    let km = Matrix3::from_row_slice(&k);
    let shift = km
        .lu()
        .solve(&Vector3::new(p2[3], p2[7], p2[11]))
        .ok_or_else(|| PathError {
            field: "P2".into(),
            message: "its 3×3 part is not invertible".into(),
        })?;
    let r0m = Matrix3::from_row_slice(&r0);
    let trm = Matrix3::from_row_slice(&tr_rot);
    let rot = r0m * trm;
    let t = r0m * Vector3::new(tr[3], tr[7], tr[11]) + shift;
    let rot: [f64; 9] = std::array::from_fn(|i| rot[(i / 3, i % 3)]);
    let ext = rigid("Tr_velo_to_cam", &rot, [t.x, t.y, t.z])?;
    Ok((model, ext))
}

/// camera_calibration_parsers' YAML layout.
#[derive(Debug, Deserialize)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    #[serde(default)]
    camera_name: Option<String>,
    camera_matrix: YamlMatrix,
    #[serde(default = "default_model")]
    distortion_model: String,
    #[serde(default)]
    distortion_coefficients: Option<YamlMatrix>,
    #[serde(default)]
    rectification_matrix: Option<YamlMatrix>,
    #[serde(default)]
    projection_matrix: Option<YamlMatrix>,
}

#[derive(Debug, Deserialize)]
struct YamlMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl YamlMatrix {
    fn values<const N: usize>(&self, field: &str) -> Result<[f64; N], PathError> {
        let f = format!("{field}.data");
        if self.rows * self.cols != self.data.len() {
            return Err(PathError {
                field: f,
                message: format!(
                    "rows × cols is {}×{} but there are {} numbers",
                    self.rows,
                    self.cols,
                    self.data.len()
                ),
            });
        }
        sized(&f, &self.data)
    }
}

impl CameraInfoYaml {
    fn model(&self) -> Result<CameraModel, PathError> {
        let k: [f64; 9] = self.camera_matrix.values("camera_matrix")?;
        let r: [f64; 9] = match &self.rectification_matrix {
            Some(m) => m.values("rectification_matrix")?,
            None => [0.0; 9],
        };
        let p: [f64; 12] = match &self.projection_matrix {
            Some(m) => m.values("projection_matrix")?,
            None => [0.0; 12],
        };
        let d = match &self.distortion_coefficients {
            Some(m) => {
                if m.rows * m.cols != m.data.len() {
                    return Err(PathError {
                        field: "distortion_coefficients.data".into(),
                        message: format!(
                            "rows × cols is {}×{} but there are {} numbers",
                            m.rows,
                            m.cols,
                            m.data.len()
                        ),
                    });
                }
                m.data.clone()
            }
            None => Vec::new(),
        };
        CameraModel::new(
            self.image_width,
            self.image_height,
            k,
            &d,
            &self.distortion_model,
            r,
            p,
        )
        .map_err(|e| {
            from_field(e, &|f| {
                match f {
                    "K" => "camera_matrix.data",
                    "D" => "distortion_coefficients.data",
                    "R" => "rectification_matrix.data",
                    "P" => "projection_matrix.data",
                    "width" => "image_width",
                    "height" => "image_height",
                    o => o,
                }
                .to_string()
            })
        })
    }
}

/// One camera of the run, as the matcher sees it.
pub struct RunCamera<'a> {
    pub topic: &'a str,
    pub frame_id: &'a str,
}

/// Gives each entry to its camera: by topic, else the run's only camera, else a
/// camera_info's `camera_name` equal to a frame id or a topic namespace component. Later
/// entries override earlier ones. Returns, per camera, the entry that applies.
pub fn assign(
    entries: Vec<Entry>,
    cameras: &[RunCamera<'_>],
) -> Result<Vec<Option<Entry>>, CalibFileError> {
    let mut out: Vec<Option<Entry>> = vec![None; cameras.len()];
    let topics = || {
        cameras
            .iter()
            .map(|c| c.topic)
            .collect::<Vec<_>>()
            .join(", ")
    };
    for e in entries {
        let at = if let Some(t) = &e.topic {
            cameras
                .iter()
                .position(|c| c.topic == t)
                .ok_or_else(|| CalibFileError::Assign {
                    origin: e.source.clone(),
                    message: format!(
                        "topic {t} is not a camera of the run (cameras: {})",
                        topics()
                    ),
                })?
        } else if cameras.len() == 1 {
            0
        } else if let Some(i) = e.camera_name.as_deref().and_then(|n| {
            cameras
                .iter()
                .position(|c| c.frame_id == n || c.topic.split('/').any(|p| p == n))
        }) {
            i
        } else {
            return Err(CalibFileError::Assign {
                origin: e.source.clone(),
                message: format!(
                    "the run has {} cameras ({}): name the image topic (--calibration TOPIC=FILE, or `topic` in the file)",
                    cameras.len(),
                    topics()
                ),
            });
        };
        out[at] = Some(e);
    }
    Ok(out)
}
