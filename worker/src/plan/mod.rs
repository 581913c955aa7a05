//! The first pass over a bag: choose the topics, read the calibration, order the sweeps and
//! pair each with the nearest image of every camera. Only message headers are decoded here.

pub mod part;

use std::collections::{BTreeMap, HashSet};

use nalgebra::Isometry3;
use serde::Deserialize;

use crate::calib::file::{self as calib_file, Entry, RunCamera};
use crate::calib::{CameraCalib, CameraModel, TfTree};
use crate::config::{CameraMode, Config};
use crate::input::bag::{Bag, TopicInfo};
use crate::input::msgs::{self, types, CameraInfo, HeaderOnly, TFMessage};

/// One camera of the run.
#[derive(Debug, Clone)]
pub struct CameraPlan {
    /// The image `frame_id` (or the topic when it has none): the contract's `camera`.
    pub name: String,
    pub topic: String,
    pub info_topic: String,
    pub frame_id: String,
    pub compressed: bool,
    /// The model points are projected with: the lens as recorded in raw mode, the
    /// rectified pinhole in rectified mode.
    pub model: CameraModel,
    /// The lens as calibrated (K, D, R, P), what rectification undoes.
    pub raw_model: CameraModel,
    pub mode: CameraMode,
    /// Added to the header stamps before pairing, ns.
    pub time_offset_ns: i64,
    /// LiDAR → camera from a calibration file; `None` = the bag's TF.
    pub cam_from_lidar: Option<Isometry3<f64>>,
    /// Where the calibration came from: `bag: TOPIC + TF`, `file: PATH (kind)`, `inline: ...`.
    pub calibration_source: String,
    /// Header stamps of the images, in bag order (without the time offset).
    pub stamps: Vec<i64>,
    /// Log times of the images, in bag order.
    pub log_times: Vec<u64>,
}

impl CameraPlan {
    /// The stamp an image pairs with sweeps by: header stamp + the camera's time offset.
    pub fn pairing_stamp(&self, image: usize) -> i64 {
        self.stamps[image] + self.time_offset_ns
    }
}

/// Sizes of an Image message, read with its header (the pixels are not decoded).
#[derive(Deserialize)]
struct ImageSize {
    #[allow(dead_code)]
    header: msgs::Header,
    height: u32,
    width: u32,
}

/// One sweep of the run.
#[derive(Debug, Clone)]
pub struct FramePlan {
    pub frame: u32,
    pub stamp_ns: i64,
    /// Per camera: the bag-order index of the paired image, if one is within tolerance.
    pub images: Vec<Option<usize>>,
}

#[derive(Debug, Clone)]
pub struct Plan {
    pub lidar_topic: String,
    pub lidar_frame_id: String,
    pub cameras: Vec<CameraPlan>,
    pub tf: TfTree,
    /// Bag-order index of a cloud message → its frame number (header-stamp order).
    pub frame_of_cloud: Vec<u32>,
    pub frames: Vec<FramePlan>,
    pub topics: Vec<TopicInfo>,
    /// In a part of a split run: its window, read instead of the whole bag (`crate::run::split`).
    pub window: Option<Window>,
}

/// The messages a part of a split run reads: sweeps with log times in `clouds`, images in
/// `images` (both inclusive); its frames are numbered from `frame_offset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub clouds: (u64, u64),
    pub images: (u64, u64),
    pub frame_offset: u32,
}

impl Window {
    pub fn of(part: &crate::plan::part::Part) -> Window {
        Window {
            clouds: part.clouds,
            images: part.images,
            frame_offset: part.frame_offset,
        }
    }

    /// Whether a message of the read is one of the window's: a sweep in its sweeps' window.
    pub fn keeps(&self, lidar: bool, log_time: u64) -> bool {
        !lidar || (self.clouds.0..=self.clouds.1).contains(&log_time)
    }
}

fn list(topics: &[TopicInfo]) -> String {
    if topics.is_empty() {
        return "none".into();
    }
    topics
        .iter()
        .map(|t| format!("{} ({})", t.name, t.type_name))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `/ns/image_raw`, `/ns/image_raw/compressed`, `/ns/image_rect_compressed` → `/ns/camera_info`.
pub fn camera_info_topic_for(image_topic: &str) -> String {
    let t = image_topic
        .strip_suffix("/compressed")
        .unwrap_or(image_topic);
    match t.rfind('/') {
        Some(0) | None => "/camera_info".into(),
        Some(i) => format!("{}/camera_info", &t[..i]),
    }
}

/// Why a bag cannot be planned: what it lacks, or what of it cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error(transparent)]
    Bag(#[from] crate::input::bag::BagError),
    #[error("{topic}: {source}")]
    Decode {
        topic: String,
        #[source]
        source: msgs::DecodeError,
    },
    #[error(transparent)]
    Calib(#[from] crate::calib::CalibError),
    #[error(transparent)]
    CalibFile(#[from] calib_file::CalibFileError),
    /// The bag lacks what the run needs (no LiDAR topic, no camera, no CameraInfo, ...).
    #[error("{0}")]
    Topics(String),
}

type Error = PlanError;

fn decode_err(topic: &str) -> impl FnOnce(msgs::DecodeError) -> Error + '_ {
    move |source| Error::Decode {
        topic: topic.to_string(),
        source,
    }
}

impl Plan {
    /// Calibration of every camera at a sweep's stamp (TF may be time-varying).
    pub fn calibs_at(&self, stamp_ns: i64) -> Result<Vec<CameraCalib>, Error> {
        self.cameras
            .iter()
            .map(|c| {
                Ok(CameraCalib {
                    model: c.model.clone(),
                    cam_from_lidar: match c.cam_from_lidar {
                        Some(t) => t,
                        None => self
                            .tf
                            .lookup(&c.frame_id, &self.lidar_frame_id, stamp_ns)?,
                    },
                })
            })
            .collect()
    }
}

pub fn plan(bag: &Bag, cfg: &Config) -> Result<Plan, Error> {
    plan_part(bag, cfg, None)
}

/// The PointCloud2 topic to label: the configured one, else the bag's only one.
fn lidar_topic(cfg: &Config, topics: &[TopicInfo], clouds: &[&TopicInfo]) -> Result<String, Error> {
    Ok(match &cfg.lidar {
        Some(l) => {
            let Some(t) = clouds.iter().find(|t| &t.name == l) else {
                return Err(Error::Topics(format!(
                    "LiDAR topic {l} is not a PointCloud2 topic of the bag (PointCloud2 topics: {})",
                    list(&clouds.iter().map(|t| (*t).clone()).collect::<Vec<_>>())
                )));
            };
            t.name.clone()
        }
        None => match clouds {
            [] => {
                return Err(Error::Topics(format!(
                    "the bag has no sensor_msgs/msg/PointCloud2 topic (topics: {})",
                    list(topics)
                )))
            }
            [one] => one.name.clone(),
            many => {
                // Config keys, never CLI flags: a job's user reads the same message, and the
                // CLI's flags carry the keys' names.
                return Err(Error::Topics(format!(
                    "the bag has several PointCloud2 topics, choose one as `lidar` in the config: {}",
                    many.iter()
                        .map(|t| t.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        },
    })
}

/// The image topics that are the run's cameras: the configured ones, else every one.
fn camera_topics<'a>(
    cfg: &Config,
    topics: &[TopicInfo],
    images: &[&'a TopicInfo],
) -> Result<Vec<&'a TopicInfo>, Error> {
    let mut camera_topics: Vec<&TopicInfo> = Vec::new();
    if cfg.cameras.is_empty() {
        camera_topics = images.to_vec();
    } else {
        for c in &cfg.cameras {
            match images.iter().find(|t| &t.name == c) {
                Some(t) => camera_topics.push(t),
                None => {
                    return Err(Error::Topics(format!(
                        "camera topic {c} is not an Image or CompressedImage topic of the bag (image topics: {})",
                        list(&images.iter().map(|t| (*t).clone()).collect::<Vec<_>>())
                    )))
                }
            }
        }
    }
    if camera_topics.is_empty() {
        return Err(Error::Topics(format!(
            "the bag has no camera: no sensor_msgs/msg/Image or CompressedImage topic (topics: {})",
            list(topics)
        )));
    }
    Ok(camera_topics)
}

/// The calibration entries of the config: its files', then its inline cameras.
fn calibration_entries(cfg: &Config) -> Result<Vec<Entry>, Error> {
    let mut entries: Vec<Entry> = Vec::new();
    if let Some(c) = &cfg.calibration {
        for f in &c.files {
            entries.extend(calib_file::load_file(&f.path, f.topic.as_deref())?);
        }
        let doc = calib_file::CalibrationDoc {
            cameras: c.cameras.clone(),
        };
        entries.extend(
            calib_file::doc_entries(&doc, None, "inline:").map_err(|(i, e)| {
                calib_file::CalibFileError::Invalid {
                    origin: "inline".into(),
                    field: format!("cameras[{i}].{}", e.field),
                    message: e.message,
                }
            })?,
        );
    }
    Ok(entries)
}

/// The plan of one part of a split run (`None`: the whole bag). A part reads the split's
/// context messages (`/tf_static`, the first CameraInfo of each topic) and then only its
/// window of the bag.
pub fn plan_part(
    bag: &Bag,
    cfg: &Config,
    part: Option<&crate::plan::part::Part>,
) -> Result<Plan, Error> {
    let window = part.map(Window::of);
    let topics = bag.topics()?;
    let of_type = |ty: &[&str]| -> Vec<&TopicInfo> {
        topics
            .iter()
            .filter(|t| ty.contains(&t.type_name.as_str()))
            .collect()
    };
    let clouds = of_type(&[types::POINT_CLOUD2]);
    let lidar_topic = lidar_topic(cfg, &topics, &clouds)?;

    let images = of_type(&[types::IMAGE, types::COMPRESSED_IMAGE]);
    let camera_topics = camera_topics(cfg, &topics, &images)?;
    // Calibration files and inline cameras, each given to its camera.
    let entries = calibration_entries(cfg)?;
    let run_cams: Vec<RunCamera<'_>> = camera_topics
        .iter()
        .map(|t| RunCamera {
            topic: &t.name,
            frame_id: "",
        })
        .collect();
    let mut from_file = calib_file::assign(entries, &run_cams)?;

    let infos = of_type(&[types::CAMERA_INFO]);
    let mut info_topics = Vec::new();
    for (ci, cam) in camera_topics.iter().enumerate() {
        if from_file[ci].is_some() {
            info_topics.push(String::new());
            continue;
        }
        let want = cfg
            .camera_info
            .get(&cam.name)
            .cloned()
            .unwrap_or_else(|| camera_info_topic_for(&cam.name));
        let found = infos.iter().any(|t| t.name == want);
        let chosen = if found {
            want
        } else if !cfg.camera_info.contains_key(&cam.name)
            && infos.len() == 1
            && camera_topics.len() == 1
        {
            infos[0].name.clone()
        } else {
            return Err(Error::Topics(format!(
                "no CameraInfo for camera {}: topic {want} is not in the bag (CameraInfo topics: {}); name one in the config's `camera_info` ({} = TOPIC), or give the camera's calibration",
                cam.name,
                list(&infos.iter().map(|t| (*t).clone()).collect::<Vec<_>>()),
                cam.name
            )));
        };
        info_topics.push(chosen);
    }

    // One pass over headers, calibration and TF.
    let mut wanted: HashSet<String> = HashSet::new();
    wanted.insert(lidar_topic.clone());
    wanted.extend(camera_topics.iter().map(|t| t.name.clone()));
    wanted.extend(info_topics.iter().filter(|t| !t.is_empty()).cloned());
    for t in ["/tf", "/tf_static"] {
        if topics
            .iter()
            .any(|x| x.name == t && x.type_name == types::TF_MESSAGE)
        {
            wanted.insert(t.into());
        }
    }
    let cam_index: BTreeMap<&str, usize> = camera_topics
        .iter()
        .enumerate()
        .map(|(i, t)| (t.name.as_str(), i))
        .collect();
    let mut cloud_stamps: Vec<i64> = Vec::new();
    let mut lidar_frame_id = None;
    let mut img_stamps: Vec<Vec<i64>> = vec![Vec::new(); camera_topics.len()];
    let mut img_frame: Vec<Option<String>> = vec![None; camera_topics.len()];
    // The first image's size, for calibrations that give none (KITTI calib.txt).
    let mut img_size: Vec<Option<(u32, u32)>> = vec![None; camera_topics.len()];
    let need_size: Vec<bool> = from_file
        .iter()
        .map(|e| e.as_ref().is_some_and(|e| e.size_from_image))
        .collect();
    let mut cam_info: BTreeMap<String, CameraInfo> = BTreeMap::new();
    let mut tf = TfTree::default();
    let mut img_log: Vec<Vec<u64>> = vec![Vec::new(); camera_topics.len()];
    let mut handle = |m: crate::input::bag::MessageRef<'_>| -> Result<(), Error> {
        if m.topic == lidar_topic {
            let h: HeaderOnly =
                msgs::decode(types::POINT_CLOUD2, m.data).map_err(decode_err(m.topic))?;
            cloud_stamps.push(h.header.stamp.to_ns());
            lidar_frame_id.get_or_insert(h.header.frame_id);
        } else if let Some(&ci) = cam_index.get(m.topic) {
            let h: HeaderOnly = msgs::decode(types::IMAGE, m.data).map_err(decode_err(m.topic))?;
            img_stamps[ci].push(h.header.stamp.to_ns());
            img_log[ci].push(m.log_time);
            img_frame[ci].get_or_insert(h.header.frame_id);
            if need_size[ci] && img_size[ci].is_none() {
                img_size[ci] = Some(if m.type_name == types::COMPRESSED_IMAGE {
                    let c: msgs::CompressedImage = msgs::decode(types::COMPRESSED_IMAGE, m.data)
                        .map_err(decode_err(m.topic))?;
                    image::ImageReader::new(std::io::Cursor::new(&c.data[..]))
                        .with_guessed_format()
                        .ok()
                        .and_then(|r| r.into_dimensions().ok())
                        .ok_or_else(|| {
                            Error::Topics(format!(
                                "{}: cannot read the image size of the first image",
                                m.topic
                            ))
                        })?
                } else {
                    let s: ImageSize =
                        msgs::decode(types::IMAGE, m.data).map_err(decode_err(m.topic))?;
                    (s.width, s.height)
                });
            }
        } else if m.type_name == types::CAMERA_INFO {
            if !cam_info.contains_key(m.topic) {
                let info: CameraInfo =
                    msgs::decode(types::CAMERA_INFO, m.data).map_err(decode_err(m.topic))?;
                cam_info.insert(m.topic.to_string(), info);
            }
        } else if m.type_name == types::TF_MESSAGE {
            let tfm: TFMessage =
                msgs::decode(types::TF_MESSAGE, m.data).map_err(decode_err(m.topic))?;
            for t in &tfm.transforms {
                tf.add(t, m.topic == "/tf_static")?;
            }
        }
        Ok(())
    };
    match (part, window) {
        (Some(part), Some(w)) => {
            for c in &part.context {
                handle(crate::input::bag::MessageRef {
                    topic: &c.topic,
                    type_name: &c.type_name,
                    log_time: c.log_time,
                    data: &c.data,
                    wire: crate::input::bag::Wire::Cdr,
                })?;
            }
            let mut own: HashSet<String> = camera_topics.iter().map(|t| t.name.clone()).collect();
            own.insert(lidar_topic.clone());
            bag.read_window(&own, w.images.0, w.images.1, |m| {
                if w.keeps(m.topic == lidar_topic, m.log_time) {
                    handle(m)?;
                }
                Ok::<(), Error>(())
            })?;
        }
        _ => bag.read(&wanted, handle)?,
    }

    let mut cameras = Vec::new();
    for (ci, cam) in camera_topics.iter().enumerate() {
        let entry = from_file[ci].take();
        let info = match &entry {
            Some(_) => None,
            None => Some(cam_info.get(&info_topics[ci]).ok_or_else(|| {
                Error::Topics(format!(
                    "CameraInfo topic {} has no messages",
                    info_topics[ci]
                ))
            })?),
        };
        let frame_id = img_frame[ci]
            .clone()
            .filter(|f| !f.is_empty())
            .or_else(|| {
                info.map(|i| i.header.frame_id.clone())
                    .filter(|f| !f.is_empty())
            })
            .unwrap_or_default();
        let name = if frame_id.is_empty() {
            cam.name.clone()
        } else {
            frame_id.clone()
        };
        let (raw_model, cam_from_lidar, calibration_source) = match (entry, info) {
            (Some(mut e), _) => {
                if e.size_from_image {
                    let Some((w, h)) = img_size[ci] else {
                        return Err(Error::Topics(format!(
                            "{}: the calibration ({}) gives no image size and the topic has no image",
                            cam.name, e.source
                        )));
                    };
                    e.model.width = w;
                    e.model.height = h;
                }
                (e.model, e.cam_from_lidar, e.source)
            }
            (None, info) => {
                let Some(info) = info else {
                    return Err(Error::Topics(format!("{}: no calibration", cam.name)));
                };
                (
                    CameraModel::from_camera_info(&name, info)?,
                    None,
                    format!("bag: {} + TF", info_topics[ci]),
                )
            }
        };
        let opts = cfg.camera_options_for(&cam.name);
        let model = match opts.mode {
            CameraMode::Raw => raw_model.clone(),
            CameraMode::Rectified => raw_model.rectified(),
        };
        cameras.push(CameraPlan {
            name,
            topic: cam.name.clone(),
            info_topic: info_topics[ci].clone(),
            frame_id,
            compressed: cam.type_name == types::COMPRESSED_IMAGE,
            model,
            raw_model,
            mode: opts.mode,
            time_offset_ns: (opts.time_offset_ms * 1e6).round() as i64,
            cam_from_lidar,
            calibration_source,
            stamps: std::mem::take(&mut img_stamps[ci]),
            log_times: std::mem::take(&mut img_log[ci]),
        });
    }
    let lidar_frame_id = lidar_frame_id.unwrap_or_default();

    // Frames in header-stamp order; equal stamps keep bag order.
    let mut order: Vec<usize> = (0..cloud_stamps.len()).collect();
    order.sort_by_key(|&i| (cloud_stamps[i], i));
    let mut frame_of_cloud = vec![0u32; cloud_stamps.len()];
    let tol = (cfg.sync.tolerance_ms * 1e6) as i64;
    let sorted_imgs: Vec<Vec<(i64, usize)>> = cameras
        .iter()
        .map(|c| {
            let mut v: Vec<(i64, usize)> = c
                .stamps
                .iter()
                .map(|s| s + c.time_offset_ns)
                .zip(0..)
                .collect();
            v.sort();
            v
        })
        .collect();
    // Each camera pairs on its own: a sweep whose nearest image of one camera is beyond
    // the tolerance goes without that camera only.
    let mut frames = Vec::with_capacity(order.len());
    for (f, &ci) in order.iter().enumerate() {
        frame_of_cloud[ci] = f as u32;
        let stamp = cloud_stamps[ci];
        let images = sorted_imgs
            .iter()
            .map(|imgs| {
                let at = imgs.partition_point(|(s, _)| *s < stamp);
                [at.checked_sub(1), Some(at)]
                    .into_iter()
                    .flatten()
                    .filter_map(|i| imgs.get(i))
                    .map(|&(s, idx)| ((s - stamp).abs(), idx))
                    .filter(|(d, _)| *d <= tol)
                    .min()
                    .map(|(_, idx)| idx)
            })
            .collect();
        frames.push(FramePlan {
            frame: f as u32,
            stamp_ns: stamp,
            images,
        });
    }
    let plan = Plan {
        lidar_topic,
        lidar_frame_id,
        cameras,
        tf,
        frame_of_cloud,
        frames,
        topics,
        window,
    };
    // Fail before any work when a camera cannot be placed relative to the LiDAR.
    if let Some(first) = plan.frames.first() {
        plan.calibs_at(first.stamp_ns)?;
    }
    Ok(plan)
}
