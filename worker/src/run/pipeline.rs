//! The run: a reader thread streams sweeps and their paired images out of the bag, worker
//! threads (one ONNX session each) decode, detect and fuse different frames at once, and the
//! calling thread writes the frames in order. Queues are bounded, so memory stays flat.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender};
use serde::Serialize;

use crate::calib::rectify::Rectifier;
use crate::config::Config;
use crate::cputime::ThreadTime;
use crate::dataset::{BoxRow, DatasetWriter, FrameRow};
use crate::detect::candidates::Candidate;
use crate::detect::external::{ExternalBoxes, SidecarWriter};
use crate::detect::filter::large_box_filter;
use crate::detect::kitti::Label2Boxes;
use crate::detect::{Detection, Detector, COCO_CLASSES};
use crate::fusion::{label_frame, CameraView, FrameLabels};
use crate::input::bag::Bag;
use crate::input::cloud::{decode_cloud, Cloud};
use crate::input::image::{decode_compressed, decode_raw};
use crate::input::msgs::{self, types, CompressedImage, Image, PointCloud2};
use crate::plan::Plan;
use crate::track::ego::EgoParams;
use crate::track::{Fill, FrameTracks, Tracker, TrackingSummary};
use crate::Error;

/// What a run needs besides the config.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// libonnxruntime.so; `None` = the default search (see [`crate::detect::runtime::locate`]).
    pub runtime: Option<PathBuf>,
    /// Replace an existing dataset at the output.
    pub overwrite: bool,
    /// Also write every 2D box of the run (the detector's, before fusion) to this sidecar
    /// file (`.json` or `.parquet`, `schemas/detections.schema.json`), to replace the
    /// detector later with `detections.file`.
    pub write_detections: Option<PathBuf>,
    /// Label only this part of the bag (a split run, `crate::run::split`): its frames keep the
    /// whole bag's numbers and the dataset gets the part's record (`part.json`).
    pub part: Option<crate::plan::part::Part>,
    /// The detector as the service names it (`crate::detect::models`): recorded in place of the
    /// model's file, so that nothing a job returns names a path of the worker.
    pub model: Option<crate::detect::models::ModelRecord>,
}

/// What a finished frame reports, in frame order.
#[derive(Debug, Clone)]
pub struct FrameReport {
    /// Frames written so far, this one included, and the run's total.
    pub done: usize,
    pub total: usize,
    pub row: FrameRow,
    pub boxes: Vec<BoxRow>,
    /// Names of the cameras with an image paired to this sweep.
    pub cameras: Vec<String>,
    pub decode: Duration,
    pub detect: Duration,
    /// Projection, denoising and boxes.
    pub fuse: Duration,
}

/// Progress of a run. `frame_done` returning `false` cancels the run between two frames.
pub trait Progress: Sync {
    fn started(&self, _total_frames: usize) {}
    fn frame_done(&self, _report: &FrameReport) -> bool {
        true
    }
    /// Asked after every frame tracked, written or not (with `tracking.fill_gaps` frames wait
    /// `max_gap` sweeps): false stops the run as a false `frame_done` does.
    fn keep_going(&self) -> bool {
        true
    }
}

/// No progress reporting.
pub struct Quiet;
impl Progress for Quiet {}

/// Seconds spent per stage, summed over frames (stages of different frames overlap in time).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct StageTimes {
    pub plan_s: f64,
    pub read_s: f64,
    pub decode_s: f64,
    /// The work around the detector: letterbox, tiling, decoding, NMS, the large-box filter
    /// (and reading boxes from elsewhere).
    pub detect_s: f64,
    /// ONNX Runtime's own `run`.
    pub infer_s: f64,
    pub project_s: f64,
    pub denoise_s: f64,
    pub boxes_s: f64,
    /// Tracking: the sweep's static points (worker threads), its registration onto the
    /// previous sweep and the association (the writing thread).
    pub track_s: f64,
    pub write_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CameraSummary {
    pub name: String,
    pub topic: String,
    pub camera_info_topic: String,
    pub width: u32,
    pub height: u32,
    pub distortion: crate::calib::Distortion,
    pub calibration_source: String,
    /// `raw` (detect on the recorded image) or `rectified` (detect on the undistorted one).
    pub mode: crate::config::CameraMode,
    /// Added to the image stamps before pairing, ms.
    pub time_offset_ms: f64,
    pub frames_matched: u32,
    pub frames_unmatched: u32,
    pub detections: u64,
    /// Mean |image stamp + offset − sweep stamp| over matched frames, ms.
    pub mean_skew_ms: f64,
    /// Largest |image stamp + offset − sweep stamp| over matched frames, ms.
    pub max_skew_ms: f64,
}

/// The one-screen result of a run, also written as `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub bag: String,
    pub output: String,
    pub lidar_topic: String,
    pub lidar_frame_id: String,
    pub cameras: Vec<CameraSummary>,
    pub frames: u32,
    pub frames_without_images: u32,
    pub points: u64,
    pub points_in_frustums: u64,
    pub points_labelled: u64,
    pub points_removed: u64,
    pub objects: u64,
    pub objects_per_class: BTreeMap<String, u64>,
    pub class_names: Vec<String>,
    /// Where the 2D boxes came from: the detector (model, family) or a file / topics.
    pub detections_source: String,
    pub stage_seconds: StageTimes,
    /// Per frame stage, the median over the frames of one frame's time, ms, on the thread that
    /// did it (`stage_seconds` holds the sums). Absent from a split job's merged summary,
    /// whose parts' frames are not kept.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage_ms_median: Option<BTreeMap<String, f64>>,
    pub wall_seconds: f64,
    pub frames_per_second: f64,
    /// The named detector of a service job (its file is not recorded).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<crate::detect::models::ModelRecord>,
    /// Segments, tracks and refined tracks (`crate::track`).
    pub tracking: TrackingSummary,
    pub config: Config,
}

/// A sweep ready for the workers: its cloud and paired images, still encoded.
struct FrameJob {
    frame: u32,
    cloud: Arc<Vec<u8>>,
    images: Vec<Option<Arc<Vec<u8>>>>,
}

struct FrameResult {
    frame: u32,
    cloud: Cloud,
    labels: FrameLabels,
    detections: Vec<usize>,
    /// The 2D boxes per camera, for `--write-detections`.
    boxes2d: Vec<Vec<Detection>>,
    decode: Duration,
    /// Detecting, ONNX Runtime's run included.
    detect: Duration,
    /// ONNX Runtime's run alone.
    infer: Duration,
    /// The sweep's static points, for its registration (`None`: tracking is off).
    statics: Option<Vec<[f32; 3]>>,
    /// Finding them.
    track: Duration,
}

struct Abort(AtomicBool);
impl Abort {
    fn set(&self) {
        self.0.store(true, Ordering::SeqCst)
    }
    fn is_set(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// Streams the bag in order and emits each frame once its cloud and images have arrived.
fn read_frames(
    bag: &Bag,
    plan: &Plan,
    tx: &Sender<FrameJob>,
    abort: &Abort,
) -> Result<Duration, Error> {
    let t0 = Instant::now();
    let ncam = plan.cameras.len();
    let cam_of: HashMap<&str, usize> = plan
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| (c.topic.as_str(), i))
        .collect();
    // How many frames still need each (camera, image index).
    let mut need: HashMap<(usize, usize), u32> = HashMap::new();
    for f in &plan.frames {
        for (c, img) in f.images.iter().enumerate() {
            if let Some(i) = img {
                *need.entry((c, *i)).or_default() += 1;
            }
        }
    }
    let mut buffered: HashMap<(usize, usize), Arc<Vec<u8>>> = HashMap::new();
    let mut pending: BTreeMap<u32, FrameJob> = BTreeMap::new();
    let mut cloud_count = 0usize;
    let mut img_count = vec![0usize; ncam];
    let mut topics: HashSet<String> = plan.cameras.iter().map(|c| c.topic.clone()).collect();
    topics.insert(plan.lidar_topic.clone());

    // Time blocked on a full queue is the workers' time, not the reader's.
    let blocked = std::cell::Cell::new(Duration::ZERO);
    let try_send = |pending: &mut BTreeMap<u32, FrameJob>,
                    buffered: &mut HashMap<(usize, usize), Arc<Vec<u8>>>,
                    need: &mut HashMap<(usize, usize), u32>,
                    frame: u32|
     -> Result<(), Error> {
        let Some(job) = pending.get_mut(&frame) else {
            return Ok(());
        };
        let fp = &plan.frames[frame as usize];
        for (c, img) in fp.images.iter().enumerate() {
            if let (Some(i), None) = (img, &job.images[c]) {
                if let Some(b) = buffered.get(&(c, *i)) {
                    job.images[c] = Some(b.clone());
                }
            }
        }
        let complete = fp
            .images
            .iter()
            .zip(&job.images)
            .all(|(want, have)| want.is_none() || have.is_some());
        if complete {
            let job = pending.remove(&frame).expect("present");
            for (c, img) in fp.images.iter().enumerate() {
                if let Some(i) = img {
                    let n = need.get_mut(&(c, *i)).expect("counted");
                    *n -= 1;
                    if *n == 0 {
                        buffered.remove(&(c, *i));
                    }
                }
            }
            let t = Instant::now();
            tx.send(job).map_err(|_| Error::Canceled)?;
            blocked.set(blocked.get() + t.elapsed());
        }
        Ok(())
    };

    let (first, last) = plan.window.map_or((0, u64::MAX), |w| w.images);
    bag.read_window(&topics, first, last, |m| -> Result<(), Error> {
        if abort.is_set() {
            return Err(Error::Canceled);
        }
        if let Some(w) = &plan.window {
            // The plan's own filter, so that the n-th sweep read is the plan's n-th.
            if !w.keeps(m.topic == plan.lidar_topic, m.log_time) {
                return Ok(());
            }
        }
        if m.topic == plan.lidar_topic {
            let frame = plan.frame_of_cloud[cloud_count];
            cloud_count += 1;
            pending.insert(
                frame,
                FrameJob {
                    frame,
                    cloud: Arc::new(m.data.to_vec()),
                    images: vec![None; ncam],
                },
            );
            try_send(&mut pending, &mut buffered, &mut need, frame)?;
        } else if let Some(&c) = cam_of.get(m.topic) {
            let idx = img_count[c];
            img_count[c] += 1;
            if need.get(&(c, idx)).copied().unwrap_or(0) > 0 {
                buffered.insert((c, idx), Arc::new(m.data.to_vec()));
                let waiting: Vec<u32> = pending
                    .keys()
                    .copied()
                    .filter(|f| plan.frames[*f as usize].images[c] == Some(idx))
                    .collect();
                for f in waiting {
                    try_send(&mut pending, &mut buffered, &mut need, f)?;
                }
            }
        }
        Ok(())
    })?;
    if !pending.is_empty() {
        return Err(Error::Topics(format!(
            "the bag ended before the images of {} frame(s) arrived (the index and the data disagree)",
            pending.len()
        )));
    }
    Ok(t0.elapsed().saturating_sub(blocked.get()))
}

/// What every frame of a run shares, read-only, across the worker threads.
#[derive(Clone, Copy)]
struct RunContext<'a> {
    plan: &'a Plan,
    cfg: &'a Config,
    /// Ground-truth boxes (kitti-label2) in place of the detector.
    label2: Option<&'a Label2Boxes>,
    /// Boxes from a sidecar file or Detection2DArray topics in place of the detector.
    external: Option<&'a ExternalBoxes>,
    class_names: &'a [String],
    /// Per camera, its remap table in rectified mode.
    rectifiers: &'a [Option<Rectifier>],
}

fn process(
    job: FrameJob,
    ctx: &RunContext<'_>,
    detector: &mut Option<Detector>,
) -> Result<FrameResult, Error> {
    let RunContext {
        plan,
        cfg,
        label2,
        external,
        class_names,
        rectifiers,
    } = *ctx;
    let t0 = ThreadTime::now();
    let msg: PointCloud2 =
        msgs::decode(types::POINT_CLOUD2, &job.cloud).map_err(|source| Error::Decode {
            topic: plan.lidar_topic.clone(),
            source,
        })?;
    let cloud = decode_cloud(&msg).map_err(|source| Error::Cloud {
        frame: job.frame,
        topic: plan.lidar_topic.clone(),
        source,
    })?;
    drop(msg);
    let mut images = Vec::with_capacity(job.images.len());
    for (c, data) in job.images.iter().enumerate() {
        let cam = &plan.cameras[c];
        let img_err = |source| Error::Image {
            topic: cam.topic.clone(),
            source,
        };
        let dec_err = |source| Error::Decode {
            topic: cam.topic.clone(),
            source,
        };
        images.push(match data {
            None => None,
            Some(d) if cam.compressed => {
                let m: CompressedImage =
                    msgs::decode(types::COMPRESSED_IMAGE, d).map_err(dec_err)?;
                Some(decode_compressed(&m).map_err(img_err)?)
            }
            Some(d) => {
                let m: Image = msgs::decode(types::IMAGE, d).map_err(dec_err)?;
                Some(decode_raw(&m).map_err(img_err)?)
            }
        });
    }
    // Rectified cameras: the detector sees the undistorted image, and its boxes are in it.
    for (img, r) in images.iter_mut().zip(rectifiers) {
        if let (Some(i), Some(r)) = (img.as_mut(), r) {
            if i.width == r.width && i.height == r.height {
                *i = r.apply(i);
            }
        }
    }
    let decode = t0.elapsed();

    let t1 = ThreadTime::now();
    let mut dets: Vec<Vec<Detection>> = vec![Vec::new(); images.len()];
    let fp = &plan.frames[job.frame as usize];
    let mut to_detect: Vec<(usize, &crate::input::image::RgbImage)> = Vec::new();
    for (c, img) in images.iter().enumerate() {
        let Some(img) = img else { continue };
        let cam = &plan.cameras[c];
        if img.width != cam.model.width || img.height != cam.model.height {
            return Err(Error::Topics(format!(
                "{}: image is {}x{} but its CameraInfo says {}x{}",
                cam.topic, img.width, img.height, cam.model.width, cam.model.height
            )));
        }
        // Ground-truth boxes (kitti-label2) or external boxes replace the detector.
        match (label2, external, fp.images[c]) {
            (Some(l), _, _) => dets[c] = l.frame(job.frame, class_names)?,
            (None, Some(x), Some(i)) => dets[c] = x.get(c, cam.stamps[i]),
            _ => to_detect.push((c, img)),
        }
    }
    let mut infer = Duration::ZERO;
    if !to_detect.is_empty() {
        let d = detector
            .as_mut()
            .ok_or_else(|| Error::Thread("no detector".into()))?;
        let before = d.run_time();
        // All of the sweep's images (and their tiles) in one session call where the model
        // allows it.
        let imgs: Vec<&crate::input::image::RgbImage> = to_detect.iter().map(|(_, i)| *i).collect();
        for ((c, _), found) in to_detect.iter().zip(d.detect_many(&imgs)?) {
            dets[*c] = found;
        }
        infer = d.run_time() - before;
    }
    // The paper's large-box filter, on every camera's boxes whatever their source.
    let mut filtered = Vec::new();
    for (c, img) in images.iter().enumerate() {
        let Some(img) = img else { continue };
        let border = rectifiers[c].as_ref().zip(cfg.detector.max_border_fraction);
        let removed = large_box_filter(
            &mut dets[c],
            img.width,
            img.height,
            cfg.detector.max_box_area_fraction,
            border,
        );
        filtered.extend(
            removed
                .into_iter()
                .map(|(d, why)| Candidate::filtered(c, d, why)),
        );
    }
    let detect = t1.elapsed();

    let calibs = plan.calibs_at(cloud.stamp_ns)?;
    let views: Vec<CameraView<'_>> = calibs
        .iter()
        .zip(&dets)
        .enumerate()
        .map(|(c, (calib, d))| CameraView {
            camera: c,
            calib,
            detections: d,
        })
        .collect();
    let mut labels = label_frame(&cloud.xyz, &views, &cfg.fusion, &cfg.denoise, class_names);
    // Per camera, the boxes fusion saw and then those the filter removed.
    labels.candidates.extend(filtered);
    labels.candidates.sort_by_key(|c| c.camera);
    let t2 = ThreadTime::now();
    // Here rather than on the writing thread, which registers the sweeps one after another.
    // A split run's part tracks nothing: the assembly tracks the whole bag.
    let statics = (cfg.tracking.enabled && plan.window.is_none())
        .then(|| crate::track::ego::static_points(&cloud.xyz, &EgoParams::default()));
    let track = t2.elapsed();
    Ok(FrameResult {
        frame: job.frame,
        cloud,
        labels,
        detections: dets.iter().map(Vec::len).collect(),
        boxes2d: dets,
        decode,
        detect,
        infer,
        statics,
        track,
    })
}

/// The plan of the bag and `sessions` ONNX sessions, built at once: sessions take a while,
/// and they exist before any frame is read, so a missing runtime or model fails the run at
/// once.
fn plan_and_sessions(
    bag: &Bag,
    cfg: &Config,
    opts: &RunOptions,
    sessions: usize,
) -> Result<(Plan, Vec<Detector>), Error> {
    let (plan, detectors) = std::thread::scope(|s| {
        let builders: Vec<_> = (0..sessions)
            .map(|_| s.spawn(|| Detector::new(&cfg.detector, opts.runtime.as_deref())))
            .collect();
        let plan = crate::plan::plan_part(bag, cfg, opts.part.as_ref());
        let detectors: Result<Vec<Detector>, Error> = builders
            .into_iter()
            .map(|b| {
                b.join()
                    .map_err(|_| Error::Thread("building an ONNX session panicked".into()))?
                    .map_err(Error::from)
            })
            .collect();
        (plan, detectors)
    });
    // The session's failure first: a missing runtime or model says more than the bag does.
    let detectors = detectors?;
    Ok((plan?, detectors))
}

/// The config as recorded: file paths made absolute, so the run repeats from anywhere; a
/// service job's detector by name (its files are the worker's, not the job's).
fn recorded_config(cfg: &Config, label2: Option<&Label2Boxes>, opts: &RunOptions) -> Config {
    let mut recorded = cfg.clone();
    let absolute = |p: &Option<PathBuf>| p.as_ref().and_then(|p| std::fs::canonicalize(p).ok());
    if let Some(p) = absolute(&cfg.detector.model) {
        recorded.detector.model = Some(p);
    }
    if let Some(p) = absolute(&cfg.detector.class_names) {
        recorded.detector.class_names = Some(p);
    }
    recorded.detections = match (label2, &cfg.detections) {
        (Some(l), _) => Some(l.recorded()),
        (None, Some(d)) => {
            let mut d = d.clone();
            if let Some(p) = d.file.as_ref().and_then(|p| std::fs::canonicalize(p).ok()) {
                d.file = Some(p);
            }
            Some(d)
        }
        (None, None) => None,
    };
    if let Some(c) = recorded.calibration.as_mut() {
        for f in &mut c.files {
            if let Ok(p) = std::fs::canonicalize(&f.path) {
                f.path = p;
            }
        }
    }
    if let Some(m) = &opts.model {
        recorded.detector.model = Some(m.name.clone().into());
        recorded.detector.class_names = None;
    }
    recorded
}

/// The remap table of every rectified camera (`None` for a raw one).
fn rectifiers(plan: &Plan) -> Result<Vec<Option<Rectifier>>, Error> {
    plan.cameras
        .iter()
        .map(|c| match c.mode {
            crate::config::CameraMode::Raw => Ok(None),
            crate::config::CameraMode::Rectified => {
                Rectifier::new(&c.raw_model).map(Some).ok_or_else(|| {
                    Error::Topics(format!(
                        "{}: P · R is not invertible, the image cannot be rectified",
                        c.topic
                    ))
                })
            }
        })
        .collect()
}

/// Every camera's summary before any frame: its calibration and mode, no counts yet.
fn camera_summaries(plan: &Plan) -> Vec<CameraSummary> {
    plan.cameras
        .iter()
        .map(|c| CameraSummary {
            name: c.name.clone(),
            topic: c.topic.clone(),
            camera_info_topic: c.info_topic.clone(),
            width: c.model.width,
            height: c.model.height,
            distortion: c.model.distortion.clone(),
            calibration_source: c.calibration_source.clone(),
            mode: c.mode,
            time_offset_ms: c.time_offset_ns as f64 / 1e6,
            frames_matched: 0,
            frames_unmatched: 0,
            detections: 0,
            mean_skew_ms: 0.0,
            max_skew_ms: 0.0,
        })
        .collect()
}

/// The class names of the run's boxes and where the boxes came from, for the summary: the
/// detector (by file, or by name and hash in a service job), a sidecar file or topics, or
/// KITTI's labels.
fn boxes_source(
    detector: Option<&Detector>,
    cfg: &Config,
    opts: &RunOptions,
    external_names: Vec<String>,
    external: Option<&ExternalBoxes>,
    label2: Option<&Label2Boxes>,
) -> (Vec<String>, String) {
    match detector {
        Some(d) => (
            d.class_names().to_vec(),
            match &opts.model {
                Some(m) => format!(
                    "detector: {} (sha256 {}, {:?}, class names: {})",
                    m.name,
                    m.sha256,
                    d.family(),
                    match (&cfg.detector.class_names, d.class_names_source()) {
                        (Some(_), _) => "the model's names file",
                        (None, "COCO") => "COCO",
                        (None, _) => "the model's metadata",
                    }
                ),
                None => match &cfg.detector.model {
                    Some(p) => format!(
                        "detector: {} ({:?}, class names: {})",
                        p.display(),
                        d.family(),
                        d.class_names_source()
                    ),
                    None => {
                        let m = crate::detect::models::embedded_record();
                        format!(
                            "detector: {} (embedded, sha256 {}, {:?}, class names: {})",
                            m.name,
                            m.sha256,
                            d.family(),
                            d.class_names_source()
                        )
                    }
                },
            },
        ),
        _ => (
            external_names,
            match (external, label2) {
                (Some(x), _) => x.source.clone(),
                (None, Some(l)) => format!("kitti-label2: {}", l.dir.display()),
                (None, None) => String::new(),
            },
        ),
    }
}

/// Boxes from outside the detector, loaded before any frame.
struct OutsideBoxes {
    /// KITTI's labels.
    label2: Option<Label2Boxes>,
    /// The class names of boxes from outside: the configured file's, else COCO's.
    names: Vec<String>,
    /// A sidecar file's or topics' boxes.
    external: Option<ExternalBoxes>,
}

fn outside_boxes(bag: &Bag, cfg: &Config, plan: &Plan) -> Result<OutsideBoxes, Error> {
    let label2 = match &cfg.detections {
        Some(d) if d.kitti_label2.is_some() => {
            if plan.cameras.len() != 1 {
                return Err(Error::Config(crate::config::ConfigError::Invalid {
                    field: "detections".into(),
                    message: format!(
                        "kitti-label2 boxes belong to one camera (KITTI camera 2) but the run has {}; choose it with cameras / --camera",
                        plan.cameras.len()
                    ),
                }));
            }
            Some(Label2Boxes::new(d, &bag.custom_data, plan.frames.len())?)
        }
        _ => None,
    };
    let external_names: Vec<String> = match &cfg.detector.class_names {
        Some(p) if cfg.detections.is_some() => std::fs::read_to_string(p)
            .map_err(|e| crate::detect::DetectError::ClassNames {
                path: p.clone(),
                message: e.to_string(),
            })?
            .lines()
            .map(|l| l.trim().to_string())
            .filter(|l| !l.is_empty())
            .collect(),
        _ => COCO_CLASSES.iter().map(|c| c.to_string()).collect(),
    };
    let external = match &cfg.detections {
        Some(d) if d.kitti_label2.is_none() => Some(ExternalBoxes::load(
            d,
            bag,
            &plan.cameras,
            &external_names,
            &cfg.detector.classes,
        )?),
        _ => None,
    };
    Ok(OutsideBoxes {
        label2,
        names: external_names,
        external,
    })
}

/// What the writer side of a run adds up, in frame order.
#[derive(Default)]
struct Totals {
    times: StageTimes,
    cameras: Vec<CameraSummary>,
    points: u64,
    in_frustums: u64,
    labelled: u64,
    removed: u64,
    without_images: u64,
    per_class: BTreeMap<String, u64>,
    /// A split part's frames, for its part record.
    part_frames: Vec<crate::plan::part::PartFrame>,
    /// Frames written.
    done: u32,
    /// Per frame, its times of [`FRAME_STAGES`], ms.
    per_frame: Vec<[f64; FRAME_STAGES.len()]>,
}

/// The stages timed per frame, as `stage_ms_median` names them.
const FRAME_STAGES: [&str; 8] = [
    "decode", "detect", "infer", "project", "denoise", "boxes", "track", "write",
];

/// The median of `v`; of an even count, the mean of the middle two.
pub(crate) fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

/// From the frames' own times: per stage the sum over the frames, s, into `times`, and the
/// median over the frames, ms (`None` without frames).
fn frame_stage_times(
    per_frame: &[[f64; FRAME_STAGES.len()]],
    times: &mut StageTimes,
) -> Option<BTreeMap<String, f64>> {
    let column = |k: usize| per_frame.iter().map(move |f| f[k]);
    for (k, sum) in [
        &mut times.decode_s,
        &mut times.detect_s,
        &mut times.infer_s,
        &mut times.project_s,
        &mut times.denoise_s,
        &mut times.boxes_s,
        &mut times.track_s,
        &mut times.write_s,
    ]
    .into_iter()
    .enumerate()
    {
        *sum = column(k).sum::<f64>() / 1000.0;
    }
    FRAME_STAGES
        .iter()
        .enumerate()
        .map(|(k, name)| Some((name.to_string(), median(column(k).collect())?)))
        .collect()
}

/// Where the frames of a run go, in order.
struct Output<'a> {
    writer: DatasetWriter,
    tracker: Tracker,
    sidecar: Option<SidecarWriter>,
    plan: &'a Plan,
    class_names: &'a [String],
    camera_names: Vec<String>,
    frame_offset: u32,
    /// Split parts keep a record of their frames.
    part: bool,
    total: usize,
    /// Frames tracked and not yet written: a gap the next sweeps close may still give them
    /// boxes (`tracking.fill_gaps`); at most `delay` of them.
    pending: VecDeque<Pending>,
    delay: usize,
    /// The next frame (of this run's) to track.
    next: u32,
}

/// A frame tracked, waiting to be written.
struct Pending {
    frame: u32,
    res: FrameResult,
    tracks: FrameTracks,
    /// Its time tracking.
    track: Duration,
    fills: Vec<Fill>,
}

impl Output<'_> {
    /// Tracks the next frame and writes the frames no gap can reach any more, adding them to
    /// the totals: what the progress reports say of them.
    fn write(
        &mut self,
        mut res: FrameResult,
        totals: &mut Totals,
    ) -> Result<Vec<FrameReport>, Error> {
        self.next += 1;
        let frame = res.frame + self.frame_offset;
        let tt = ThreadTime::now();
        let mut tracks = self.tracker.update(
            frame,
            res.cloud.stamp_ns,
            &res.cloud.xyz,
            res.statics.take(),
            &res.labels,
            self.class_names,
        );
        for f in std::mem::take(&mut tracks.fills) {
            // A gap is at most `max_gap` = `delay` sweeps back: its frames are all pending.
            if let Some(p) = self.pending.iter_mut().find(|p| p.frame == f.frame) {
                p.fills.push(f);
            }
        }
        let track = res.track + tt.elapsed();
        self.pending.push_back(Pending {
            frame,
            res,
            tracks,
            track,
            fills: Vec::new(),
        });
        let mut reports = Vec::new();
        while self.pending.len() > self.delay {
            if let Some(p) = self.pending.pop_front() {
                reports.push(self.emit(p, totals)?);
            }
        }
        Ok(reports)
    }

    /// Writes the frames still pending at the end of the run.
    fn flush(&mut self, totals: &mut Totals) -> Result<Vec<FrameReport>, Error> {
        let mut reports = Vec::new();
        while let Some(p) = self.pending.pop_front() {
            reports.push(self.emit(p, totals)?);
        }
        Ok(reports)
    }

    fn emit(&mut self, p: Pending, totals: &mut Totals) -> Result<FrameReport, Error> {
        let (plan, class_names) = (self.plan, self.class_names);
        let Pending {
            frame,
            res,
            tracks,
            track,
            fills,
        } = p;
        let t = ThreadTime::now();
        let (row, boxes) = self.writer.write_frame(
            frame,
            &res.cloud,
            &res.labels,
            &tracks,
            &fills,
            class_names,
            &self.camera_names,
        )?;
        let tm = &res.labels.timings;
        // In FRAME_STAGES' order, ms.
        let frame_ms = [
            res.decode,
            res.detect.saturating_sub(res.infer),
            res.infer,
            tm.project,
            tm.denoise,
            tm.boxes,
            track,
            t.elapsed(),
        ]
        .map(|d| d.as_secs_f64() * 1000.0);
        // `stage_seconds` and `stage_ms_median` are both made from these at the end.
        totals.per_frame.push(frame_ms);
        let fp = &plan.frames[res.frame as usize];
        for (c, img) in fp.images.iter().enumerate() {
            let cs = &mut totals.cameras[c];
            match img {
                Some(i) => {
                    cs.frames_matched += 1;
                    let skew = (plan.cameras[c].pairing_stamp(*i) - fp.stamp_ns).abs() as f64 / 1e6;
                    cs.mean_skew_ms += skew;
                    cs.max_skew_ms = cs.max_skew_ms.max(skew);
                }
                None => cs.frames_unmatched += 1,
            }
            cs.detections += res.detections[c] as u64;
            if let (Some(w), Some(i)) = (self.sidecar.as_mut(), img) {
                let cam = &plan.cameras[c];
                w.push(&cam.topic, cam.stamps[*i], &res.boxes2d[c], class_names);
            }
        }
        if fp.images.iter().all(Option::is_none) {
            totals.without_images += 1;
        }
        // Names of the cameras paired with this sweep.
        let cameras: Vec<String> = fp
            .images
            .iter()
            .zip(&self.camera_names)
            .filter(|(img, _)| img.is_some())
            .map(|(_, n)| n.clone())
            .collect();
        let t = &res.labels.timings;
        let fuse = t.project + t.denoise + t.boxes;
        if self.part {
            totals.part_frames.push(crate::plan::part::PartFrame {
                frame: row.frame,
                stamp_ns: fp.stamp_ns,
                images: fp
                    .images
                    .iter()
                    .zip(&plan.cameras)
                    .map(|(i, c)| i.map(|i| (c.log_times[i], c.stamps[i])))
                    .collect(),
                cameras: cameras.clone(),
                decode_ms: res.decode.as_secs_f64() * 1e3,
                detect_ms: res.detect.as_secs_f64() * 1e3,
                fuse_ms: fuse.as_secs_f64() * 1e3,
            });
        }
        totals.points += res.cloud.len() as u64;
        totals.in_frustums += res.labels.num_candidates as u64;
        totals.labelled += row.num_labelled as u64;
        totals.removed += res.labels.num_removed as u64;
        for inst in &res.labels.instances {
            *totals
                .per_class
                .entry(class_names[inst.class_id].clone())
                .or_default() += 1;
        }
        for f in &fills {
            *totals.per_class.entry(f.class.clone()).or_default() += 1;
        }
        totals.done += 1;
        Ok(FrameReport {
            done: totals.done as usize,
            total: self.total,
            row,
            boxes,
            cameras,
            decode: res.decode,
            detect: res.detect,
            fuse,
        })
    }
}

/// The frames of `plan`: read on one thread, labelled on one per detector, written here in
/// order. The first error (or a canceled progress) stops every thread.
fn label_frames(
    bag: &Bag,
    ctx: &RunContext<'_>,
    detectors: Vec<Option<Detector>>,
    output: &mut Output<'_>,
    totals: &mut Totals,
    progress: &dyn Progress,
) -> Result<(), Error> {
    let plan = ctx.plan;
    let threads = detectors.len();
    let abort = Abort(AtomicBool::new(false));
    let (job_tx, job_rx): (Sender<FrameJob>, Receiver<FrameJob>) = bounded(threads * 2);
    let (res_tx, res_rx) = bounded::<Result<FrameResult, Error>>(threads * 2);
    std::thread::scope(|s| {
        let reader = {
            let abort = &abort;
            s.spawn(move || {
                let r = read_frames(bag, plan, &job_tx, abort);
                if r.is_err() {
                    abort.set();
                }
                r
            })
        };
        let mut workers = Vec::new();
        for mut det in detectors {
            let (rx, tx, abort) = (job_rx.clone(), res_tx.clone(), &abort);
            workers.push(s.spawn(move || {
                for job in rx.iter() {
                    if abort.is_set() {
                        break;
                    }
                    let r = process(job, ctx, &mut det);
                    let failed = r.is_err();
                    if tx.send(r).is_err() || failed {
                        abort.set();
                        break;
                    }
                }
            }));
        }
        drop(job_rx);
        drop(res_tx);

        let mut first_err: Option<Error> = None;
        let mut reorder: BTreeMap<u32, FrameResult> = BTreeMap::new();
        for r in res_rx.iter() {
            match r {
                Err(e) => {
                    abort.set();
                    first_err.get_or_insert(e);
                    break;
                }
                Ok(res) => {
                    reorder.insert(res.frame, res);
                }
            }
            while let Some(res) = reorder.remove(&output.next) {
                match output.write(res, totals) {
                    Ok(reports) => {
                        if !reports.iter().all(|r| progress.frame_done(r)) || !progress.keep_going()
                        {
                            abort.set();
                            first_err.get_or_insert(Error::Canceled);
                        }
                    }
                    Err(e) => {
                        abort.set();
                        first_err.get_or_insert(e);
                        break;
                    }
                }
            }
            if first_err.is_some() {
                break;
            }
        }
        drop(res_rx);
        let read = reader
            .join()
            .map_err(|_| Error::Thread("reader panicked".into()))?;
        for w in workers {
            w.join()
                .map_err(|_| Error::Thread("worker panicked".into()))?;
        }
        if let Some(e) = first_err {
            return Err(e);
        }
        totals.times.read_s = read?.as_secs_f64();
        for r in output.flush(totals)? {
            if !progress.frame_done(&r) {
                return Err(Error::Canceled);
            }
        }
        if (totals.done as usize) != output.total {
            return Err(Error::Thread(format!(
                "only {} of {} frames were processed",
                totals.done, output.total
            )));
        }
        Ok(())
    })
}

/// A split part's record of what it saw, for the assembly.
fn part_record(
    part: &crate::plan::part::Part,
    cfg: &Config,
    plan: &Plan,
    frames: Vec<crate::plan::part::PartFrame>,
) -> crate::plan::part::PartRecord {
    crate::plan::part::PartRecord {
        index: part.index,
        count: part.count,
        frame_offset: part.frame_offset,
        tolerance_ns: (cfg.sync.tolerance_ms * 1e6) as i64,
        cameras: plan
            .cameras
            .iter()
            .map(|c| crate::plan::part::PartCamera {
                topic: c.topic.clone(),
                time_offset_ns: c.time_offset_ns,
                seen: c
                    .log_times
                    .iter()
                    .copied()
                    .zip(c.stamps.iter().copied())
                    .collect(),
            })
            .collect(),
        frames,
    }
}

/// Labels `bag` into a dataset at `out`. On any error nothing is left at `out`.
pub fn run(
    bag_path: &Path,
    out: &Path,
    cfg: &Config,
    opts: &RunOptions,
    progress: &dyn Progress,
) -> Result<Summary, Error> {
    cfg.validate()?;
    if opts.part.is_some() && cfg.detections.is_some() {
        return Err(Error::Topics(
            "a run with detections from outside is not split into parts".into(),
        ));
    }
    let wall = Instant::now();
    let bag = Bag::open(bag_path)?;
    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        cfg.threads
    };
    // ONNX sessions take a while to build: build them, one per worker, while the bag is
    // indexed. They exist before any frame is processed, so a missing runtime or model fails
    // the run at once.
    // With ground-truth 2D boxes no detector runs, so no session is built.
    let sessions = if cfg.detections.is_some() { 0 } else { threads };
    // A bad sidecar destination fails before any work.
    let sidecar = match &opts.write_detections {
        Some(p) => Some(SidecarWriter::new(p)?),
        None => None,
    };
    let (plan, detectors) = plan_and_sessions(&bag, cfg, opts, sessions)?;
    let OutsideBoxes {
        label2,
        names: external_names,
        external,
    } = outside_boxes(&bag, cfg, &plan)?;
    let mut detectors: Vec<Option<Detector>> = if cfg.detections.is_some() {
        (0..threads).map(|_| None).collect()
    } else {
        detectors.into_iter().map(Some).collect()
    };
    let plan_s = wall.elapsed().as_secs_f64();
    let total = plan.frames.len();
    progress.started(total);
    detectors.truncate(total.max(1));
    let embedded_detector = detectors.iter().any(Option::is_some) && cfg.detector.model.is_none();
    let (class_names, detections_source) = boxes_source(
        detectors.first().and_then(Option::as_ref),
        cfg,
        opts,
        external_names,
        external.as_ref(),
        label2.as_ref(),
    );
    // One remap table per rectified camera, shared by the workers.
    let rectifiers = rectifiers(&plan)?;

    let recorded = recorded_config(cfg, label2.as_ref(), opts);
    let method = serde_json::to_string(&cfg.denoise).unwrap_or_default();
    let writer = DatasetWriter::create(
        out,
        opts.overwrite,
        vec![
            ("lidar_frame_id".into(), plan.lidar_frame_id.clone()),
            ("lidar_topic".into(), plan.lidar_topic.clone()),
            ("source".into(), bag_path.display().to_string()),
            ("method".into(), method),
            (
                "config".into(),
                serde_json::to_string(if opts.model.is_some() { &recorded } else { cfg })
                    .unwrap_or_default(),
            ),
        ],
    )?;
    let mut output = Output {
        writer,
        // A split run's part tracks nothing (each sweep its own track): the assembly tracks
        // the whole bag from the parts' points and boxes (`split::assemble`).
        tracker: match &opts.part {
            None => Tracker::new(
                &cfg.tracking,
                cfg.denoise.size_priors,
                cfg.denoise.method == crate::config::DenoiseMethod::Geometric,
            ),
            Some(_) => Tracker::new(
                &crate::config::TrackingConfig {
                    enabled: false,
                    ..cfg.tracking.clone()
                },
                cfg.denoise.size_priors,
                false,
            ),
        },
        sidecar,
        plan: &plan,
        class_names: &class_names,
        camera_names: plan.cameras.iter().map(|c| c.name.clone()).collect(),
        frame_offset: plan.window.map_or(0, |w| w.frame_offset),
        part: opts.part.is_some(),
        total,
        pending: VecDeque::new(),
        // A part tracks nothing, so it fills nothing: the assembly does.
        delay: if cfg.tracking.enabled && cfg.tracking.fill_gaps && opts.part.is_none() {
            cfg.tracking.max_gap as usize
        } else {
            0
        },
        next: 0,
    };
    let mut totals = Totals {
        times: StageTimes {
            plan_s,
            ..Default::default()
        },
        cameras: camera_summaries(&plan),
        ..Default::default()
    };
    let ctx = RunContext {
        plan: &plan,
        cfg,
        label2: label2.as_ref(),
        external: external.as_ref(),
        class_names: &class_names,
        rectifiers: &rectifiers,
    };
    label_frames(&bag, &ctx, detectors, &mut output, &mut totals, progress)?;

    for c in &mut totals.cameras {
        if c.frames_matched > 0 {
            c.mean_skew_ms /= c.frames_matched as f64;
        }
    }
    let Output {
        mut writer,
        sidecar,
        tracker,
        ..
    } = output;
    // Tracks end with the run: their boxes are refined now that all their sweeps are in.
    let t = Instant::now();
    let (refined, tracking) = tracker.finish();
    writer.refine_boxes(&refined);
    let stage_ms_median = frame_stage_times(&totals.per_frame, &mut totals.times);
    totals.times.track_s += t.elapsed().as_secs_f64();
    let wall_seconds = wall.elapsed().as_secs_f64();
    let mut summary = Summary {
        bag: bag_path.display().to_string(),
        output: out.display().to_string(),
        lidar_topic: plan.lidar_topic.clone(),
        lidar_frame_id: plan.lidar_frame_id.clone(),
        cameras: totals.cameras,
        frames: total as u32,
        frames_without_images: totals.without_images as u32,
        points: totals.points,
        points_in_frustums: totals.in_frustums,
        points_labelled: totals.labelled,
        points_removed: totals.removed,
        objects: totals.per_class.values().sum(),
        objects_per_class: totals.per_class,
        class_names,
        detections_source,
        stage_ms_median,
        tracking,
        stage_seconds: totals.times,
        wall_seconds,
        frames_per_second: if wall_seconds > 0.0 {
            total as f64 / wall_seconds
        } else {
            0.0
        },
        // A run with the embedded detector records it by name and hash too.
        model: opts.model.clone().or_else(|| {
            embedded_detector.then(|| crate::detect::models::embedded_record().clone())
        }),
        config: recorded,
    };
    let json = serde_json::to_value(&summary).map_err(|e| Error::Thread(e.to_string()))?;
    // The sidecar is written beside its destination first and renamed after the dataset.
    let pending = match sidecar {
        Some(w) => Some(w.write(&format!("lidarlabel run of {}", bag_path.display()))?),
        None => None,
    };
    if let Some(part) = &opts.part {
        let record = part_record(part, cfg, &plan, totals.part_frames);
        let data = serde_json::to_vec(&record).map_err(|e| Error::Thread(e.to_string()))?;
        writer.add_file(crate::plan::part::PART_RECORD, data);
    }
    writer.finish(&json)?;
    if let Some(p) = pending {
        p.commit()?;
    }
    summary.wall_seconds = wall.elapsed().as_secs_f64();
    Ok(summary)
}
