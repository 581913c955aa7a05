//! Exports of labelled datasets into the formats training frameworks and viewers read:
//! KITTI, OpenPCDet's custom format, partitioned Parquet, and an MCAP for Foxglove / RViz 2.
//!
//! An export is a sequence of files handed one at a time to a [`Sink`]: a directory for the
//! CLI, a streamed tar for the service. Frames are read one at a time from the job's
//! `points.parquet` and its bag, so memory does not grow with the dataset.

mod kitti;
mod mcap_out;
pub(crate) mod openpcdet;
pub mod review;

use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use arrow_array::{Array, Float32Array, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};

use crate::calib::CameraCalib;
use crate::config::Config;
use crate::input::bag::Bag;
use crate::input::image::RgbImage;
use crate::input::msgs::{self, types};
use crate::plan::{plan, Plan};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("unknown export format '{0}' (kitti, kitti_tracking, openpcdet, parquet, mcap)")]
    UnknownFormat(String),
    #[error("export {path}: {message}")]
    Io { path: String, message: String },
    #[error("reading the dataset of job {job}: {message}")]
    Dataset { job: String, message: String },
    #[error("job {job}: {source}")]
    Pipeline {
        job: String,
        #[source]
        source: Box<crate::Error>,
    },
    #[error("job {job} has no camera named '{camera}' (cameras: {cameras})")]
    NoCamera {
        job: String,
        camera: String,
        cameras: String,
    },
    #[error("class map: {0}")]
    ClassMap(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    Kitti,
    /// KITTI's tracking layout (`label_02/SSSS.txt` with frame and track).
    KittiTracking,
    Openpcdet,
    Parquet,
    Mcap,
}

impl std::str::FromStr for Format {
    type Err = ExportError;
    fn from_str(s: &str) -> Result<Self, ExportError> {
        Format::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| ExportError::UnknownFormat(s.into()))
    }
}

impl Format {
    pub const ALL: [Format; 5] = [
        Format::Kitti,
        Format::KittiTracking,
        Format::Openpcdet,
        Format::Parquet,
        Format::Mcap,
    ];
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Kitti => "kitti",
            Format::KittiTracking => "kitti_tracking",
            Format::Openpcdet => "openpcdet",
            Format::Parquet => "parquet",
            Format::Mcap => "mcap",
        }
    }
    /// Whether the export reads the job's bag (images, calibration, the recorded messages), or
    /// only the job's dataset: a job whose bag was deleted still exports in the others.
    pub fn needs_bag(self) -> bool {
        matches!(self, Format::Kitti | Format::KittiTracking | Format::Mcap)
    }
}

/// Where export files go.
pub trait Sink {
    /// Adds a file of `len` bytes whose content `write` produces.
    fn put(&mut self, path: &str, data: &[u8]) -> Result<(), ExportError>;
    /// Adds a file copied from disk (streamed, not read into memory).
    fn put_file(&mut self, path: &str, src: &Path) -> Result<(), ExportError>;
}

fn io(path: &str) -> impl Fn(std::io::Error) -> ExportError + '_ {
    move |e| ExportError::Io {
        path: path.into(),
        message: e.to_string(),
    }
}

/// Files under a directory.
pub struct DirSink {
    pub root: PathBuf,
}

impl Sink for DirSink {
    fn put(&mut self, path: &str, data: &[u8]) -> Result<(), ExportError> {
        let p = self.root.join(path);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(io(path))?;
        }
        std::fs::write(&p, data).map_err(io(path))
    }
    fn put_file(&mut self, path: &str, src: &Path) -> Result<(), ExportError> {
        let p = self.root.join(path);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(io(path))?;
        }
        std::fs::copy(src, &p).map(|_| ()).map_err(io(path))
    }
}

/// A tar stream: each file is appended as it is produced.
pub struct TarSink<W: Write> {
    pub builder: tar::Builder<W>,
    prefix: String,
}

impl<W: Write> TarSink<W> {
    pub fn new(w: W, prefix: &str) -> Self {
        let mut builder = tar::Builder::new(w);
        builder.mode(tar::HeaderMode::Deterministic);
        TarSink {
            builder,
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }
    fn name(&self, path: &str) -> String {
        if self.prefix.is_empty() {
            path.to_string()
        } else {
            format!("{}/{path}", self.prefix)
        }
    }
    pub fn finish(mut self) -> Result<W, ExportError> {
        self.builder.finish().map_err(io("tar"))?;
        self.builder.into_inner().map_err(io("tar"))
    }
}

impl<W: Write> Sink for TarSink<W> {
    fn put(&mut self, path: &str, data: &[u8]) -> Result<(), ExportError> {
        let mut h = tar::Header::new_gnu();
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_entry_type(tar::EntryType::Regular);
        let name = self.name(path);
        self.builder
            .append_data(&mut h, &name, data)
            .map_err(io(path))
    }
    fn put_file(&mut self, path: &str, src: &Path) -> Result<(), ExportError> {
        let f = std::fs::File::open(src).map_err(io(path))?;
        let len = f.metadata().map_err(io(path))?.len();
        let mut h = tar::Header::new_gnu();
        h.set_size(len);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_entry_type(tar::EntryType::Regular);
        let name = self.name(path);
        self.builder.append_data(&mut h, &name, f).map_err(io(path))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Subset {
    Train,
    Val,
}

/// One finished job of a dataset.
#[derive(Debug, Clone)]
pub struct JobInput {
    pub job: String,
    /// The job's dataset directory (points/boxes/frames.parquet, summary.json).
    pub dir: PathBuf,
    pub bag: PathBuf,
    pub config: Config,
    /// Subset of each frame (index = frame).
    pub subsets: Vec<Subset>,
    /// Frame count of the job.
    pub frames: u32,
    /// A person's corrections of its boxes ([`review`]): every export uses them.
    pub corrections: review::Corrections,
}

/// COCO → KITTI class names; unmapped classes are dropped unless `keep_unmapped`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassMap {
    pub map: BTreeMap<String, String>,
    pub keep_unmapped: bool,
    /// A person whose box centre lies this close (m, bird's-eye view) to a bicycle or
    /// motorcycle is its rider: the pair is one Cyclist.
    pub rider_radius: f32,
}

impl Default for ClassMap {
    fn default() -> Self {
        let map = [
            ("car", "Car"),
            ("truck", "Truck"),
            ("bus", "Truck"),
            ("train", "Tram"),
            ("person", "Pedestrian"),
            ("bicycle", "Cyclist"),
            ("motorcycle", "Cyclist"),
        ]
        .into_iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
        ClassMap {
            map,
            keep_unmapped: false,
            rider_radius: 1.0,
        }
    }
}

/// What to export.
#[derive(Debug, Clone)]
pub struct Request {
    pub name: String,
    pub format: Format,
    pub jobs: Vec<JobInput>,
    /// The camera whose frame KITTI labels use; `None` = each job's camera looking most nearly
    /// forward ([`JobBag::camera`]); `all` = one KITTI tree per camera.
    pub reference_camera: Option<String>,
    pub classes: ClassMap,
    /// Boxes of lower `quality` are left out, and their points unlabelled (0: every box).
    pub min_quality: f32,
    /// `dataset.json` of the Parquet export (name, jobs, bags, configs, split).
    pub manifest: serde_json::Value,
}

/// One frame of a job, as the exporters see it.
pub struct FrameData {
    pub frame: u32,
    pub stamp_ns: i64,
    pub xyzi: Vec<[f32; 4]>,
    /// Per point: 0 = none, else the box's instance.
    pub instance: Vec<u32>,
    pub label_of_instance: BTreeMap<u32, String>,
    pub boxes: Vec<crate::dataset::BoxRow>,
}

/// Reads `points.parquet` and `boxes.parquet` of a job frame by frame.
pub struct FrameReader {
    job: String,
    batches: parquet::arrow::arrow_reader::ParquetRecordBatchReader,
    pending: Option<FrameData>,
    boxes: BTreeMap<u32, Vec<crate::dataset::BoxRow>>,
    fixes: BTreeMap<u32, review::FrameFix>,
    done: bool,
}

fn ds_err(job: &str, e: impl std::fmt::Display) -> ExportError {
    ExportError::Dataset {
        job: job.into(),
        message: e.to_string(),
    }
}

/// `boxes.parquet` of a job's dataset with its corrections, less the boxes under
/// `min_quality`, its errors named by the job; and how each frame's points follow the
/// corrected boxes.
pub fn read_boxes(
    j: &JobInput,
    min_quality: f32,
) -> Result<(Vec<crate::dataset::BoxRow>, BTreeMap<u32, review::FrameFix>), ExportError> {
    let all = crate::dataset::read::read_boxes(&j.dir).map_err(|e| ds_err(&j.job, e))?;
    let mut fixes = BTreeMap::new();
    let boxes = if j.corrections.is_empty() {
        all
    } else {
        let mut by_frame: BTreeMap<u32, Vec<crate::dataset::BoxRow>> = BTreeMap::new();
        for b in all {
            by_frame.entry(b.frame).or_default().push(b);
        }
        // Frames whose only boxes a person added.
        for &(f, _) in j.corrections.boxes.keys() {
            by_frame.entry(f).or_default();
        }
        let mut out = Vec::new();
        for (f, boxes) in by_frame {
            let (b, fix) = j.corrections.apply(f, boxes);
            if !fix.is_empty() {
                fixes.insert(f, fix);
            }
            out.extend(b);
        }
        out
    };
    Ok((
        boxes
            .into_iter()
            .filter(|b| b.quality >= min_quality)
            .collect(),
        fixes,
    ))
}

impl FrameReader {
    /// A job's frames with its corrections and the boxes of at least `min_quality`; the
    /// points of the boxes left out are unlabelled, and points follow the boxes a person
    /// placed.
    pub fn open(j: &JobInput, min_quality: f32) -> Result<Self, ExportError> {
        let mut boxes: BTreeMap<u32, Vec<crate::dataset::BoxRow>> = BTreeMap::new();
        let (rows, fixes) = read_boxes(j, min_quality)?;
        for b in rows {
            boxes.entry(b.frame).or_default().push(b);
        }
        let job = j.job.as_str();
        let f = std::fs::File::open(j.dir.join("points.parquet")).map_err(|e| ds_err(job, e))?;
        let batches = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(|e| ds_err(job, e))?
            .with_batch_size(65536)
            .build()
            .map_err(|e| ds_err(job, e))?;
        Ok(FrameReader {
            job: job.into(),
            batches,
            pending: None,
            boxes,
            fixes,
            done: false,
        })
    }

    fn new_frame(&mut self, frame: u32) -> FrameData {
        let boxes = self.boxes.remove(&frame).unwrap_or_default();
        FrameData {
            frame,
            stamp_ns: 0,
            xyzi: Vec::new(),
            instance: Vec::new(),
            label_of_instance: boxes
                .iter()
                .map(|b| (b.instance, b.label.clone()))
                .collect(),
            boxes,
        }
    }

    /// A whole frame's points follow its corrected boxes, and the boxes count them again.
    fn finish(&mut self, mut fd: FrameData) -> FrameData {
        if let Some(fix) = self.fixes.remove(&fd.frame) {
            for (p, inst) in fd.xyzi.iter().zip(fd.instance.iter_mut()) {
                let id = fix.owner([p[0], p[1], p[2]], *inst);
                *inst = if fd.label_of_instance.contains_key(&id) {
                    id
                } else {
                    0
                };
            }
            review::recount(&mut fd.boxes, &fd.instance);
        }
        fd
    }

    /// The next frame, in file order (frames are sorted).
    pub fn next_frame(&mut self) -> Result<Option<FrameData>, ExportError> {
        loop {
            if self.done {
                let last = self.pending.take();
                return Ok(last.map(|f| self.finish(f)));
            }
            let Some(b) = self.batches.next() else {
                self.done = true;
                continue;
            };
            let b = b.map_err(|e| ds_err(&self.job, e))?;
            let job = self.job.clone();
            let get = |n: &str| {
                b.column_by_name(n)
                    .ok_or_else(|| ds_err(&job, format!("points.parquet has no column {n}")))
            };
            let frame = get("frame")?
                .as_any()
                .downcast_ref::<UInt32Array>()
                .cloned()
                .ok_or_else(|| ds_err(&job, "frame is not uint32"))?;
            let inst = get("instance")?
                .as_any()
                .downcast_ref::<UInt32Array>()
                .cloned()
                .ok_or_else(|| ds_err(&job, "instance is not uint32"))?;
            let f = |n: &str| -> Result<Float32Array, ExportError> {
                get(n)?
                    .as_any()
                    .downcast_ref::<Float32Array>()
                    .cloned()
                    .ok_or_else(|| ds_err(&job, format!("{n} is not float32")))
            };
            let (x, y, z, it) = (f("x")?, f("y")?, f("z")?, f("intensity")?);
            let mut finished = None;
            for i in 0..b.num_rows() {
                let fr = frame.value(i);
                if self.pending.as_ref().map(|p| p.frame) != Some(fr) {
                    let next = self.new_frame(fr);
                    if let Some(prev) = self.pending.replace(next) {
                        if finished.is_some() {
                            return Err(ds_err(&self.job, "a batch holds more than two frames' worth of boundaries; frames must be sorted"));
                        }
                        finished = Some(prev);
                    }
                }
                let p = self.pending.as_mut().expect("set above");
                p.xyzi
                    .push([x.value(i), y.value(i), z.value(i), it.value(i)]);
                // A point of a box left out (`min_quality`) is nobody's.
                let id = inst.value(i);
                let kept = id == 0 || p.label_of_instance.contains_key(&id);
                p.instance.push(if kept { id } else { 0 });
            }
            if let Some(done) = finished {
                return Ok(Some(self.finish(done)));
            }
        }
    }
}

/// Checks, before anything is written, that every job has the request's reference camera
/// (`all` and the default always exist).
pub fn check_reference_camera(req: &Request) -> Result<(), ExportError> {
    let Some(name) = req.reference_camera.as_deref() else {
        return Ok(());
    };
    if name == "all" || !matches!(req.format, Format::Kitti | Format::KittiTracking) {
        return Ok(());
    }
    for job in &req.jobs {
        JobBag::open(job)?.camera(&job.job, Some(name))?;
    }
    Ok(())
}

/// The camera whose optical axis (its +z) points most nearly along `forward` (LiDAR frame);
/// the first of equals.
pub fn forward_camera(calibs: &[CameraCalib], forward: nalgebra::Vector3<f64>) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (k, c) in calibs.iter().enumerate() {
        let axis = c.cam_from_lidar.rotation.inverse() * nalgebra::Vector3::z();
        let cos = axis.dot(&forward);
        if cos > best.1 + 1e-9 {
            best = (k, cos);
        }
    }
    best.0
}

/// The job's bag, re-planned with its config: calibration and the image of each frame.
pub struct JobBag {
    pub bag: Bag,
    pub plan: Plan,
}

impl JobBag {
    pub fn open(job: &JobInput) -> Result<Self, ExportError> {
        let perr = |e: crate::Error| ExportError::Pipeline {
            job: job.job.clone(),
            source: Box::new(e),
        };
        let bag = Bag::open(&job.bag).map_err(|e| perr(e.into()))?;
        let plan = plan(&bag, &job.config).map_err(|e| perr(e.into()))?;
        Ok(JobBag { bag, plan })
    }
    /// The camera named `name`, or by default the one looking most nearly forward: on a 360°
    /// rig the front camera, whatever the rig calls it. Forward is `base_link`'s +x where TF
    /// has it (REP 103 and 105: x forward in the body frame; nuScenes' LiDAR frame has +y
    /// forward), else the LiDAR frame's own +x.
    pub fn camera(&self, job: &str, name: Option<&str>) -> Result<usize, ExportError> {
        match name {
            None => {
                let calibs = (0..self.plan.cameras.len())
                    .map(|k| self.calib(job, 0, k))
                    .collect::<Result<Vec<_>, _>>()?;
                let stamp = self.plan.frames.first().map_or(0, |f| f.stamp_ns);
                let forward = self
                    .plan
                    .tf
                    .lookup(&self.plan.lidar_frame_id, "base_link", stamp)
                    .map_or(nalgebra::Vector3::x(), |t| {
                        t.rotation * nalgebra::Vector3::x()
                    });
                Ok(forward_camera(&calibs, forward))
            }
            Some(n) => self
                .plan
                .cameras
                .iter()
                .position(|c| c.name == n)
                .ok_or_else(|| ExportError::NoCamera {
                    job: job.into(),
                    camera: n.into(),
                    cameras: self
                        .plan
                        .cameras
                        .iter()
                        .map(|c| c.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                }),
        }
    }
    pub fn calib(&self, job: &str, frame: u32, cam: usize) -> Result<CameraCalib, ExportError> {
        let stamp = self
            .plan
            .frames
            .get(frame as usize)
            .map(|f| f.stamp_ns)
            .unwrap_or(0);
        let mut c = self
            .plan
            .calibs_at(stamp)
            .map_err(|e| ExportError::Pipeline {
                job: job.into(),
                source: Box::new(e.into()),
            })?;
        Ok(c.swap_remove(cam))
    }

    /// Calls `f(frame, camera, image)` for every paired image of the cameras in `cams`, in bag
    /// order. An image paired to several frames is reported once per frame.
    pub fn images(
        &self,
        job: &str,
        cams: &HashSet<usize>,
        mut f: impl FnMut(u32, usize, RgbImage) -> Result<(), ExportError>,
    ) -> Result<(), ExportError> {
        let topics: HashSet<String> = cams
            .iter()
            .map(|c| self.plan.cameras[*c].topic.clone())
            .collect();
        let mut count = vec![0usize; self.plan.cameras.len()];
        // A rectified-mode camera's labels and calibration are those of the rectified image.
        let mut rectifiers: Vec<Option<crate::calib::rectify::Rectifier>> = Vec::new();
        for (c, cam) in self.plan.cameras.iter().enumerate() {
            let r = match cam.mode {
                crate::config::CameraMode::Rectified if cams.contains(&c) => Some(
                    crate::calib::rectify::Rectifier::new(&cam.raw_model).ok_or_else(|| {
                        ExportError::Pipeline {
                            job: job.into(),
                            source: Box::new(crate::Error::Topics(format!(
                                "{}: P · R is not invertible, the image cannot be rectified",
                                cam.topic
                            ))),
                        }
                    })?,
                ),
                _ => None,
            };
            rectifiers.push(r);
        }
        let mut out_err = None;
        let r = self.bag.read(&topics, |m| -> Result<(), crate::Error> {
            let Some(c) = self.plan.cameras.iter().position(|c| c.topic == m.topic) else {
                return Ok(());
            };
            let idx = count[c];
            count[c] += 1;
            let frames: Vec<u32> = self
                .plan
                .frames
                .iter()
                .filter(|fp| fp.images[c] == Some(idx))
                .map(|fp| fp.frame)
                .collect();
            if frames.is_empty() {
                return Ok(());
            }
            let img = if self.plan.cameras[c].compressed {
                let msg: msgs::CompressedImage = msgs::decode(types::COMPRESSED_IMAGE, m.data)
                    .map_err(|source| crate::Error::Decode {
                        topic: m.topic.into(),
                        source,
                    })?;
                crate::input::image::decode_compressed(&msg).map_err(|source| {
                    crate::Error::Image {
                        topic: m.topic.into(),
                        source,
                    }
                })?
            } else {
                let msg: msgs::Image =
                    msgs::decode(types::IMAGE, m.data).map_err(|source| crate::Error::Decode {
                        topic: m.topic.into(),
                        source,
                    })?;
                crate::input::image::decode_raw(&msg).map_err(|source| crate::Error::Image {
                    topic: m.topic.into(),
                    source,
                })?
            };
            let img = match &rectifiers[c] {
                Some(r) => r.apply(&img),
                None => img,
            };
            for fr in frames {
                if let Err(e) = f(fr, c, img.clone()) {
                    out_err = Some(e);
                    return Err(crate::Error::Canceled);
                }
            }
            Ok(())
        });
        if let Some(e) = out_err {
            return Err(e);
        }
        r.map_err(|e| ExportError::Pipeline {
            job: job.into(),
            source: Box::new(e),
        })
    }
}

pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, ExportError> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(
        enc,
        &img.data,
        img.width,
        img.height,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| ExportError::Io {
        path: "png".into(),
        message: e.to_string(),
    })?;
    Ok(out)
}

/// Statistics of a finished export.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    pub files: u64,
    pub frames: u64,
    pub objects: u64,
}

/// The dataset's class list (every label of every job, sorted), as the MCAP export records it.
pub fn mcap_class_list(req: &Request) -> Result<Vec<String>, ExportError> {
    mcap_out::class_list(req)
}

/// Writes the export into `sink`.
pub fn export(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let mut stats = match req.format {
        Format::Kitti => kitti::export(req, sink),
        Format::KittiTracking => kitti::export_tracking(req, sink),
        Format::Openpcdet => openpcdet::export(req, sink),
        Format::Parquet => export_parquet(req, sink),
        Format::Mcap => mcap_out::export(req, sink),
    }?;
    // What a person changed, beside the labels it changed (Parquet's dataset.json has it).
    if req.format != Format::Parquet && req.jobs.iter().any(|j| !j.corrections.is_empty()) {
        let jobs: Vec<serde_json::Value> = req
            .jobs
            .iter()
            .map(|j| serde_json::json!({"id": j.job, "frames": j.frames, "review": j.corrections.counts()}))
            .collect();
        let body =
            serde_json::to_vec_pretty(&serde_json::json!({ "jobs": jobs })).map_err(|e| {
                ExportError::Io {
                    path: "review.json".into(),
                    message: e.to_string(),
                }
            })?;
        sink.put("review.json", &body)?;
        stats.files += 1;
    }
    Ok(stats)
}

/// The contract's tables of every job, partitioned by job (`points/job=ID/part-0.parquet`, ...),
/// copied as written, and `dataset.json`.
fn export_parquet(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let mut stats = Stats::default();
    for j in &req.jobs {
        let put = |sink: &mut dyn Sink, t: &str, path: &Path| {
            sink.put_file(&format!("{t}/job={}/part-0.parquet", j.job), path)
        };
        if req.min_quality > 0.0 || !j.corrections.is_empty() {
            let f = corrected_tables(j, req.min_quality, true)?;
            if let Some(p) = &f.points {
                put(sink, "points", p.path())?;
            }
            put(sink, "boxes", f.boxes.path())?;
            stats.objects += f.objects;
        } else {
            put(sink, "points", &j.dir.join("points.parquet"))?;
            put(sink, "boxes", &j.dir.join("boxes.parquet"))?;
            // The objects copied: boxes.parquet's rows, from its footer.
            let boxes = j.dir.join("boxes.parquet");
            let rows = std::fs::File::open(&boxes)
                .map_err(|e| e.to_string())
                .and_then(|f| {
                    parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
                        .map(|b| b.metadata().file_metadata().num_rows())
                        .map_err(|e| e.to_string())
                })
                .map_err(|message| ExportError::Io {
                    path: boxes.display().to_string(),
                    message,
                })?;
            stats.objects += rows.max(0) as u64;
        }
        put(sink, "frames", &j.dir.join("frames.parquet"))?;
        stats.files += 3;
        stats.frames += j.frames as u64;
    }
    let manifest = serde_json::to_vec_pretty(&req.manifest).map_err(|e| ExportError::Io {
        path: "dataset.json".into(),
        message: e.to_string(),
    })?;
    sink.put("dataset.json", &manifest)?;
    stats.files += 1;
    Ok(stats)
}

/// A job's `points` and `boxes` tables with its corrections and less the boxes under a
/// quality, in temporary files beside its dataset (removed when dropped).
pub struct Corrected {
    /// `None` when only the boxes were asked for.
    pub points: Option<tempfile::NamedTempFile>,
    pub boxes: tempfile::NamedTempFile,
    pub objects: u64,
}

/// Writes [`Corrected`] tables: the points relabelled as [`FrameReader`] relabels them, then
/// the boxes, counted again where a person moved one. Without `with_points` the points are
/// relabelled only to count the boxes', and not written.
pub fn corrected_tables(
    j: &JobInput,
    min_quality: f32,
    with_points: bool,
) -> Result<Corrected, ExportError> {
    use arrow_array::builder::{Float32Builder, StringBuilder};
    use arrow_array::{ArrayRef, RecordBatch};
    use std::sync::Arc;
    let job = j.job.as_str();
    let (mut kept, fixes) = read_boxes(j, min_quality)?;
    let owner: std::collections::HashMap<(u32, u32), usize> = kept
        .iter()
        .enumerate()
        .map(|(k, b)| ((b.frame, b.instance), k))
        .collect();
    let temp = || tempfile::NamedTempFile::new_in(&j.dir).map_err(|e| ds_err(job, e));
    // The source table's key-value metadata (`lidar_frame_id`, `source`, ...), for the copy;
    // the writer adds its own Arrow schema.
    let metadata = |table: &str| -> Result<Vec<parquet::file::metadata::KeyValue>, ExportError> {
        let f = std::fs::File::open(j.dir.join(table)).map_err(|e| ds_err(job, e))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| ds_err(job, e))?;
        Ok(b.metadata()
            .file_metadata()
            .key_value_metadata()
            .map(|kv| {
                kv.iter()
                    .filter(|k| k.key != "ARROW:schema")
                    .cloned()
                    .collect()
            })
            .unwrap_or_default())
    };
    let write = |file: &std::fs::File,
                 table: &str,
                 batches: &mut dyn Iterator<Item = Result<RecordBatch, ExportError>>|
     -> Result<(), ExportError> {
        let props = crate::dataset::props(&metadata(table)?);
        let mut w: Option<parquet::arrow::ArrowWriter<std::fs::File>> = None;
        for b in batches {
            let b = b?;
            if w.is_none() {
                let f = file.try_clone().map_err(|e| ds_err(job, e))?;
                w = Some(
                    parquet::arrow::ArrowWriter::try_new(f, b.schema(), Some(props.clone()))
                        .map_err(|e| ds_err(job, e))?,
                );
            }
            if let Some(w) = w.as_mut() {
                w.write(&b).map_err(|e| ds_err(job, e))?;
            }
        }
        if let Some(w) = w {
            w.close().map_err(|e| ds_err(job, e))?;
        }
        Ok(())
    };
    let f = std::fs::File::open(j.dir.join("points.parquet")).map_err(|e| ds_err(job, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| ds_err(job, e))?
        .with_batch_size(65536)
        .build()
        .map_err(|e| ds_err(job, e))?;
    let mut counts: std::collections::HashMap<(u32, u32), u32> = Default::default();
    let mut relabelled = reader.map(|b| -> Result<RecordBatch, ExportError> {
        let b = b.map_err(|e| ds_err(job, e))?;
        let col = |n: &str| {
            b.schema()
                .index_of(n)
                .map_err(|_| ds_err(job, format!("points.parquet has no column {n}")))
        };
        let u32s = |n: &str| -> Result<UInt32Array, ExportError> {
            b.column(col(n)?)
                .as_any()
                .downcast_ref::<UInt32Array>()
                .cloned()
                .ok_or_else(|| ds_err(job, format!("{n} is not uint32")))
        };
        let f32s = |n: &str| -> Result<Float32Array, ExportError> {
            b.column(col(n)?)
                .as_any()
                .downcast_ref::<Float32Array>()
                .cloned()
                .ok_or_else(|| ds_err(job, format!("{n} is not float32")))
        };
        let (frame, inst) = (u32s("frame")?, u32s("instance")?);
        let (x, y, z) = (f32s("x")?, f32s("y")?, f32s("z")?);
        let new: Vec<u32> = (0..b.num_rows())
            .map(|i| {
                let (fr, id) = (frame.value(i), inst.value(i));
                let id = match fixes.get(&fr) {
                    Some(fix) => fix.owner([x.value(i), y.value(i), z.value(i)], id),
                    None => id,
                };
                if id != 0 && owner.contains_key(&(fr, id)) {
                    id
                } else {
                    0
                }
            })
            .collect();
        for (i, &id) in new.iter().enumerate() {
            if id != 0 && fixes.contains_key(&frame.value(i)) {
                *counts.entry((frame.value(i), id)).or_default() += 1;
            }
        }
        if j.corrections.is_empty() && new.iter().zip(inst.values().iter()).all(|(a, b)| a == b) {
            return Ok(b);
        }
        let (mut l, mut s) = (StringBuilder::new(), Float32Builder::new());
        let mut tracks = Vec::with_capacity(new.len());
        for (i, &id) in new.iter().enumerate() {
            match owner.get(&(frame.value(i), id)).filter(|_| id != 0) {
                Some(&k) => {
                    l.append_value(&kept[k].label);
                    s.append_value(kept[k].score);
                    tracks.push(kept[k].track);
                }
                None => {
                    l.append_null();
                    s.append_null();
                    tracks.push(0);
                }
            }
        }
        let mut cols: Vec<ArrayRef> = b.columns().to_vec();
        cols[col("label")?] = Arc::new(l.finish());
        cols[col("score")?] = Arc::new(s.finish());
        cols[col("instance")?] = Arc::new(UInt32Array::from(new));
        if let Ok(t) = col("track") {
            cols[t] = Arc::new(UInt32Array::from(tracks));
        }
        RecordBatch::try_new(b.schema(), cols).map_err(|e| ds_err(job, e))
    });
    let points = if with_points {
        let points = temp()?;
        write(points.as_file(), "points.parquet", &mut relabelled)?;
        Some(points)
    } else {
        for b in relabelled {
            b?;
        }
        None
    };
    for b in kept.iter_mut().filter(|b| fixes.contains_key(&b.frame)) {
        b.num_points = counts.get(&(b.frame, b.instance)).copied().unwrap_or(0);
    }
    let boxes = temp()?;
    let batch = crate::dataset::boxes_batch(&kept).map_err(|e| ds_err(job, e))?;
    write(
        boxes.as_file(),
        "boxes.parquet",
        &mut std::iter::once(Ok(batch)),
    )?;
    Ok(Corrected {
        points,
        boxes,
        objects: kept.len() as u64,
    })
}

/// Boxes of a frame after the class map: (KITTI/OpenPCDet class, box), riders merged into
/// their bicycle or motorcycle.
pub fn mapped_boxes<'a>(
    classes: &ClassMap,
    boxes: &'a [crate::dataset::BoxRow],
) -> Vec<(String, &'a crate::dataset::BoxRow)> {
    let two_wheel = |l: &str| l == "bicycle" || l == "motorcycle";
    let near_bike = |b: &crate::dataset::BoxRow| {
        boxes.iter().any(|o| {
            two_wheel(&o.label)
                && (o.xyz[0] - b.xyz[0]).hypot(o.xyz[1] - b.xyz[1]) <= classes.rider_radius
        })
    };
    boxes
        .iter()
        .filter(|b| !(b.label == "person" && near_bike(b)))
        .filter_map(|b| match classes.map.get(&b.label) {
            Some(k) => Some((k.clone(), b)),
            None if classes.keep_unmapped => Some((b.label.clone(), b)),
            None => None,
        })
        .collect()
}

/// Frame ids of an export: jobs in order, frames in order, numbered from 0.
pub fn numbering(req: &Request) -> Vec<(usize, u32, Subset)> {
    let mut out = Vec::new();
    for (ji, j) in req.jobs.iter().enumerate() {
        for f in 0..j.frames {
            out.push((
                ji,
                f,
                j.subsets.get(f as usize).copied().unwrap_or(Subset::Train),
            ));
        }
    }
    out
}

/// `ImageSets/train.txt` and `val.txt` contents for ids `NNNNNN`.
pub fn image_sets(ids: &[(u64, Subset)]) -> (String, String) {
    let mut train = String::new();
    let mut val = String::new();
    for (id, s) in ids {
        let line = format!("{id:06}\n");
        match s {
            Subset::Train => train.push_str(&line),
            Subset::Val => val.push_str(&line),
        }
    }
    (train, val)
}

/// Deterministic split: a frame (or a whole job) is in `val` when the SplitMix64 hash of
/// (seed, key) falls below the fraction.
pub fn split_of(seed: u64, key: &str, val_fraction: f64) -> Subset {
    let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^= h >> 31;
    if ((h >> 11) as f64 / (1u64 << 53) as f64) < val_fraction {
        Subset::Val
    } else {
        Subset::Train
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::BoxRow;

    fn b(label: &str, x: f32, instance: u32) -> BoxRow {
        BoxRow {
            frame: 0,
            instance,
            label: label.into(),
            score: 0.9,
            xyz: [x, 0.0, 0.0],
            lwh: [1.0; 3],
            yaw: 0.0,
            num_points: 5,
            camera: "c".into(),
            bbox: [0.0, 0.0, 1.0, 1.0],
            track: instance,
            velocity: None,
            quality: 0.5,
            flags: String::new(),
            evidence: Default::default(),
            source: crate::dataset::Source::Detector,
            review: None,
        }
    }

    #[test]
    fn coco_names_map_to_kitti_and_a_rider_joins_its_bicycle() {
        let boxes = vec![
            b("car", 10.0, 1),
            b("bicycle", 20.0, 2),
            b("person", 20.4, 3),
            b("person", 30.0, 4),
            b("dog", 5.0, 5),
        ];
        let m = mapped_boxes(&ClassMap::default(), &boxes);
        let got: Vec<(String, u32)> = m.iter().map(|(k, b)| (k.clone(), b.instance)).collect();
        assert_eq!(
            got,
            vec![
                ("Car".into(), 1),
                ("Cyclist".into(), 2),
                ("Pedestrian".into(), 4)
            ]
        );
        let keep = ClassMap {
            keep_unmapped: true,
            ..ClassMap::default()
        };
        assert!(mapped_boxes(&keep, &boxes).iter().any(|(k, _)| k == "dog"));
    }

    #[test]
    fn splits_are_seeded_and_near_the_asked_fraction() {
        let n = 2000;
        let val = (0..n)
            .filter(|i| split_of(7, &format!("job/{i}"), 0.2) == Subset::Val)
            .count();
        assert!((300..500).contains(&val), "{val}");
        let again = (0..n)
            .filter(|i| split_of(7, &format!("job/{i}"), 0.2) == Subset::Val)
            .count();
        assert_eq!(val, again);
        assert_ne!(
            val,
            (0..n)
                .filter(|i| split_of(8, &format!("job/{i}"), 0.2) == Subset::Val)
                .count()
        );
        assert!((0..100).all(|i| split_of(1, &i.to_string(), 0.0) == Subset::Train));
    }

    #[test]
    fn npy_header_is_what_numpy_writes() {
        let npy = openpcdet::npy_f32_n4(&[[1.0, 2.0, 3.0, 4.0]]);
        assert_eq!(&npy[..8], b"\x93NUMPY\x01\x00");
        let hlen = u16::from_le_bytes([npy[8], npy[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&npy[10..10 + hlen]).unwrap();
        assert!(header.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4), }"));
        assert_eq!(npy.len(), 10 + hlen + 16);
    }
}
