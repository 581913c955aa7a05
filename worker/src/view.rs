//! What the dashboard's frame viewer shows of one frame of a labelled dataset: each camera's
//! image, the sweep's points projected into it with their labels, and the sweep from above.
//!
//! A [`FrameViewer`] opens a dataset directory (as `lidarlabel run` or a job wrote it) and,
//! when it is still there, the bag it came from. The labels come from the dataset's
//! `points.parquet` (one frame's rows, found from `frames.parquet`'s point counts); the
//! calibration, the image pairing and the images come from the bag through the same
//! [`plan`](crate::plan::plan) the run used, with the run's recorded config. Points are
//! projected with [`fusion::project`](crate::fusion::project), as the run projected them.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, Float32Array, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::{
    ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection, RowSelector,
};
use parquet::arrow::ProjectionMask;

use crate::calib::rectify::Rectifier;
use crate::config::CameraMode;
use crate::config::Config;
use crate::dataset::read::read_candidates;
use crate::dataset::{BoxRow, CandidateRow};
use crate::export::review::Corrections;
use crate::fusion::project;
use crate::input::bag::{Bag, BagError};
use crate::input::image::{decode_compressed, decode_raw, RgbImage};
use crate::input::msgs::{self, types, CompressedImage, Image};
use crate::num::floor_i32;
use crate::plan::{plan, Plan};

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("dataset {path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error("frame {frame} is not in the dataset ({frames} frames)")]
    NoFrame { frame: u32, frames: usize },
    #[error("camera {camera} is not a camera of the run ({cameras} cameras)")]
    NoCamera { camera: usize, cameras: usize },
    #[error("the bag is not available: {0}")]
    NoBag(String),
    #[error(transparent)]
    Bag(#[from] BagError),
    #[error(transparent)]
    Pipeline(#[from] crate::Error),
    #[error(transparent)]
    Plan(#[from] crate::plan::PlanError),
    #[error("{topic}: {message}")]
    Image { topic: String, message: String },
}

fn ds_err(path: &Path, message: impl std::fmt::Display) -> ViewError {
    ViewError::Dataset {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// The points of one camera's view: those that project inside its image.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct CameraPoints {
    /// Index of the camera in the run (the order of `summary.json`'s cameras).
    pub index: usize,
    /// The contract's `camera`: the image frame id (boxes name their camera by it).
    pub name: String,
    pub topic: String,
    pub width: u32,
    pub height: u32,
    /// Header stamp of the image paired with the sweep; `None` when none was in tolerance.
    pub image_stamp_ns: Option<i64>,
    /// Pixel coordinates, depth (m) and label (0 = unlabelled, else 1 + an index into
    /// [`FrameView::labels`]) of every point inside the image, in point order.
    pub u: Vec<f32>,
    pub v: Vec<f32>,
    pub depth: Vec<f32>,
    pub label: Vec<u16>,
}

/// The sweep from above: x forward, y left, in the LiDAR frame.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BevPoints {
    /// Points of the sweep (finite or not).
    pub total: u32,
    /// Every labelled point; of the unlabelled ones, one per `cell_m` square.
    pub cell_m: f32,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    /// 0 = unlabelled, else 1 + an index into [`FrameView::labels`].
    pub label: Vec<u16>,
}

/// One frame as the viewer shows it.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FrameView {
    pub frame: u32,
    pub stamp_ns: i64,
    pub num_points: u32,
    pub num_labelled: u32,
    /// Class names of the frame's labelled points, sorted.
    pub labels: Vec<String>,
    /// One entry per camera of the run; empty when the bag is gone (only the labels remain).
    pub cameras: Vec<CameraPoints>,
    /// Why there are no camera views, when there are none.
    pub cameras_unavailable: Option<String>,
    pub bev: BevPoints,
    /// Every 2D box of the frame and its fate (`candidates.parquet`; empty for a dataset
    /// written before that table).
    pub candidates: Vec<CandidateRow>,
    /// The frame's boxes with the review's corrections, counted on the points they now hold.
    pub boxes: Vec<BoxRow>,
    /// The machine's boxes a person deleted, as the machine left them.
    pub deleted: Vec<BoxRow>,
}

/// One frame's rows of `points.parquet`.
struct FramePoints {
    xyz: Vec<[f32; 3]>,
    /// 0 = nobody's, else the instance.
    instance: Vec<u32>,
    /// 0 = unlabelled, else 1 + an index into `labels`.
    label: Vec<u16>,
    labels: Vec<String>,
}

/// The run's view of a bag: its plan and where each image is.
struct BagView {
    bag: Bag,
    plan: Plan,
    /// Per camera, per image in bag order: its log time and how many earlier images of the
    /// same topic share that log time.
    images: Vec<Vec<(u64, u32)>>,
}

/// An opened dataset (and its bag), ready to show any of its frames.
pub struct FrameViewer {
    dataset: PathBuf,
    /// Per frame: first row in points.parquet, number of points, header stamp.
    frames: Vec<(u64, u32, i64)>,
    min_depth: f64,
    bag: Result<BagView, String>,
    /// `candidates.parquet` by frame.
    candidates: HashMap<u32, Vec<CandidateRow>>,
    /// `boxes.parquet` by frame.
    boxes: HashMap<u32, Vec<BoxRow>>,
}

/// The parts of the recorded config that decide topics, pairing and projection. Read
/// leniently, so that a dataset written by an older or newer version still shows.
fn recorded_config(summary: &serde_json::Value) -> Config {
    let mut cfg = Config::default();
    let c = &summary["config"];
    if let Ok(full) = serde_json::from_value::<Config>(c.clone()) {
        return full;
    }
    if let Some(l) = c["lidar"].as_str() {
        cfg.lidar = Some(l.to_string());
    }
    if let Some(cams) = c["cameras"].as_array() {
        cfg.cameras = cams
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect();
    }
    if let Some(m) = c["camera_info"].as_object() {
        cfg.camera_info = m
            .iter()
            .filter_map(|(k, v)| v.as_str().map(|v| (k.clone(), v.to_string())))
            .collect();
    }
    if let Some(t) = c["sync"]["tolerance_ms"].as_f64() {
        cfg.sync.tolerance_ms = t;
    }
    if let Some(d) = c["fusion"]["min_depth"].as_f64() {
        cfg.fusion.min_depth = d;
    }
    cfg
}

fn read_frame_index(dataset: &Path) -> Result<Vec<(u64, u32, i64)>, ViewError> {
    let path = dataset.join("frames.parquet");
    let mut out = Vec::new();
    let mut row = 0u64;
    for f in crate::dataset::read::read_frames(dataset).map_err(|e| ds_err(&e.path, e.message))? {
        if f.frame as usize != out.len() {
            return Err(ds_err(&path, "frames are not numbered 0, 1, 2, ..."));
        }
        out.push((row, f.num_points, f.stamp_ns));
        row += f.num_points as u64;
    }
    Ok(out)
}

fn column<'a, T: 'static>(
    batch: &'a arrow_array::RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'a T, ViewError> {
    crate::dataset::read::column(batch, name, path).map_err(|e| ds_err(path, e.message))
}

impl BagView {
    fn open(bag_path: &Path, cfg: &Config) -> Result<BagView, ViewError> {
        let bag = Bag::open(bag_path)?;
        let plan = plan(&bag, cfg)?;
        let cam_of: HashMap<&str, usize> = plan
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| (c.topic.as_str(), i))
            .collect();
        let topics: HashSet<String> = plan.cameras.iter().map(|c| c.topic.clone()).collect();
        let mut images: Vec<Vec<(u64, u32)>> = vec![Vec::new(); plan.cameras.len()];
        let mut same_time: Vec<HashMap<u64, u32>> = vec![HashMap::new(); plan.cameras.len()];
        bag.read(&topics, |m| -> Result<(), ViewError> {
            if let Some(&c) = cam_of.get(m.topic) {
                let n = same_time[c].entry(m.log_time).or_default();
                images[c].push((m.log_time, *n));
                *n += 1;
            }
            Ok(())
        })?;
        Ok(BagView { bag, plan, images })
    }
}

impl FrameViewer {
    /// Opens the dataset at `dataset` and, if given and still there, the bag it came from.
    /// A missing or unreadable bag is no error: the viewer then shows only the labels.
    pub fn open(dataset: &Path, bag_path: Option<&Path>) -> Result<FrameViewer, ViewError> {
        let summary_path = dataset.join("summary.json");
        let summary: serde_json::Value = std::fs::read(&summary_path)
            .map_err(|e| ds_err(&summary_path, e))
            .and_then(|b| serde_json::from_slice(&b).map_err(|e| ds_err(&summary_path, e)))?;
        let cfg = recorded_config(&summary);
        let frames = read_frame_index(dataset)?;
        let bag = match bag_path {
            None => Err("the dataset names no bag".to_string()),
            Some(p) if !p.exists() => Err(format!("{} no longer exists", p.display())),
            Some(p) => BagView::open(p, &cfg).map_err(|e| e.to_string()),
        };
        // The same plan as the run: a different sweep count means a different bag.
        let bag = bag.and_then(|b| {
            if b.plan.frames.len() == frames.len() {
                Ok(b)
            } else {
                Err(format!(
                    "the bag has {} sweeps but the dataset {} frames",
                    b.plan.frames.len(),
                    frames.len()
                ))
            }
        });
        let mut candidates: HashMap<u32, Vec<CandidateRow>> = HashMap::new();
        if dataset.join("candidates.parquet").exists() {
            for c in read_candidates(dataset).map_err(|e| ds_err(dataset, e))? {
                candidates.entry(c.frame).or_default().push(c);
            }
        }
        let mut boxes: HashMap<u32, Vec<BoxRow>> = HashMap::new();
        // Only the labels of the points: a dataset of points alone still shows.
        if dataset.join("boxes.parquet").exists() {
            for b in crate::dataset::read::read_boxes(dataset).map_err(|e| ds_err(dataset, e))? {
                boxes.entry(b.frame).or_default().push(b);
            }
        }
        Ok(FrameViewer {
            dataset: dataset.to_path_buf(),
            frames,
            min_depth: cfg.fusion.min_depth,
            bag,
            candidates,
            boxes,
        })
    }

    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    /// Names of the run's cameras (empty without the bag).
    pub fn cameras(&self) -> Vec<String> {
        match &self.bag {
            Ok(b) => b.plan.cameras.iter().map(|c| c.name.clone()).collect(),
            Err(_) => Vec::new(),
        }
    }

    fn frame_entry(&self, frame: u32) -> Result<(u64, u32, i64), ViewError> {
        self.frames
            .get(frame as usize)
            .copied()
            .ok_or(ViewError::NoFrame {
                frame,
                frames: self.frames.len(),
            })
    }

    /// One frame's rows of points.parquet: xyz and labels.
    fn points(&self, frame: u32) -> Result<FramePoints, ViewError> {
        let (first, n, _) = self.frame_entry(frame)?;
        let path = self.dataset.join("points.parquet");
        let f = File::open(&path).map_err(|e| ds_err(&path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new_with_options(
            f,
            ArrowReaderOptions::new().with_page_index(true),
        )
        .map_err(|e| ds_err(&path, e))?;
        // Only the row groups that hold the frame, and in them only its rows.
        let mut groups = Vec::new();
        let mut selectors = Vec::new();
        let (lo, hi) = (first, first + n as u64);
        let mut start = 0u64;
        for (i, rg) in builder.metadata().row_groups().iter().enumerate() {
            let end = start + rg.num_rows() as u64;
            if end > lo && start < hi {
                groups.push(i);
                let (a, b) = (lo.max(start), hi.min(end));
                if a > start {
                    selectors.push(RowSelector::skip((a - start) as usize));
                }
                selectors.push(RowSelector::select((b - a) as usize));
                if end > b {
                    selectors.push(RowSelector::skip((end - b) as usize));
                }
            }
            start = end;
        }
        let mask = ProjectionMask::columns(
            builder.parquet_schema(),
            ["frame", "x", "y", "z", "label", "instance"],
        );
        let reader = builder
            .with_projection(mask)
            .with_row_groups(groups)
            .with_row_selection(RowSelection::from(selectors))
            .with_batch_size(64 * 1024)
            .build()
            .map_err(|e| ds_err(&path, e))?;
        let mut xyz = Vec::with_capacity(n as usize);
        let mut instance = Vec::with_capacity(n as usize);
        let mut label = Vec::with_capacity(n as usize);
        let mut labels: Vec<String> = Vec::new();
        let mut label_of: HashMap<String, u16> = HashMap::new();
        for batch in reader {
            let batch = batch.map_err(|e| ds_err(&path, e))?;
            let fr = column::<UInt32Array>(&batch, "frame", &path)?;
            let (x, y, z) = (
                column::<Float32Array>(&batch, "x", &path)?,
                column::<Float32Array>(&batch, "y", &path)?,
                column::<Float32Array>(&batch, "z", &path)?,
            );
            let lab = column::<StringArray>(&batch, "label", &path)?;
            let inst = column::<UInt32Array>(&batch, "instance", &path)?;
            for i in 0..batch.num_rows() {
                if fr.value(i) != frame {
                    return Err(ds_err(
                        &path,
                        format!("row of frame {} where frame {frame} was expected: frames.parquet and points.parquet disagree", fr.value(i)),
                    ));
                }
                xyz.push([x.value(i), y.value(i), z.value(i)]);
                instance.push(inst.value(i));
                label.push(if lab.is_null(i) {
                    0
                } else {
                    let name = lab.value(i);
                    match label_of.get(name) {
                        Some(&k) => k,
                        None => {
                            labels.push(name.to_string());
                            let k = labels.len() as u16;
                            label_of.insert(name.to_string(), k);
                            k
                        }
                    }
                });
            }
        }
        if xyz.len() != n as usize {
            return Err(ds_err(
                &path,
                format!(
                    "frame {frame} has {} rows, frames.parquet says {n}",
                    xyz.len()
                ),
            ));
        }
        // Sorted names, so a class keeps its colour from frame to frame of a run.
        let mut order: Vec<usize> = (0..labels.len()).collect();
        order.sort_by(|&a, &b| labels[a].cmp(&labels[b]));
        let mut remap = vec![0u16; labels.len() + 1];
        for (new, &old) in order.iter().enumerate() {
            remap[old + 1] = new as u16 + 1;
        }
        for l in &mut label {
            *l = remap[*l as usize];
        }
        labels.sort();
        Ok(FramePoints {
            xyz,
            instance,
            label,
            labels,
        })
    }

    /// The frame's points and boxes with a review's corrections: its points follow the
    /// boxes a person placed, and take their boxes' labels.
    fn corrected(
        &self,
        frame: u32,
        mut pts: FramePoints,
        corrections: &Corrections,
    ) -> (FramePoints, Vec<BoxRow>, Vec<BoxRow>) {
        let machine = self.boxes.get(&frame).cloned().unwrap_or_default();
        let touched = corrections
            .boxes
            .range((frame, 0)..=(frame, u32::MAX))
            .next()
            .is_some();
        if !touched {
            return (pts, machine, Vec::new());
        }
        let deleted: Vec<BoxRow> = machine
            .iter()
            .filter(|b| {
                corrections
                    .boxes
                    .get(&(frame, b.instance))
                    .is_some_and(|s| s.review.is_none())
            })
            .cloned()
            .collect();
        let (mut boxes, fix) = corrections.apply(frame, machine);
        let label_of: HashMap<u32, String> = boxes
            .iter()
            .map(|b| (b.instance, b.label.clone()))
            .collect();
        for (p, inst) in pts.xyz.iter().zip(pts.instance.iter_mut()) {
            let id = fix.owner(*p, *inst);
            *inst = if label_of.contains_key(&id) { id } else { 0 };
        }
        crate::export::review::recount(&mut boxes, &pts.instance);
        let mut labels: Vec<String> = pts
            .instance
            .iter()
            .filter_map(|i| label_of.get(i).cloned())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        labels.sort();
        let index: HashMap<&str, u16> = labels
            .iter()
            .enumerate()
            .map(|(k, l)| (l.as_str(), k as u16 + 1))
            .collect();
        pts.label = pts
            .instance
            .iter()
            .map(|i| label_of.get(i).map_or(0, |l| index[l.as_str()]))
            .collect();
        pts.labels = labels;
        (pts, boxes, deleted)
    }

    /// The frame: points in every camera and from above. `bev_cell_m` thins unlabelled
    /// points from above to one per square of that side (0 = every point).
    /// `corrections` are the job's review (empty: the machine's labels).
    pub fn frame(
        &self,
        frame: u32,
        bev_cell_m: f32,
        corrections: &Corrections,
    ) -> Result<FrameView, ViewError> {
        let (_, n, stamp_ns) = self.frame_entry(frame)?;
        let (pts, boxes, deleted) = self.corrected(frame, self.points(frame)?, corrections);
        let mut view = FrameView {
            boxes,
            deleted,
            frame,
            stamp_ns,
            num_points: n,
            num_labelled: pts.label.iter().filter(|&&l| l > 0).count() as u32,
            labels: pts.labels.clone(),
            candidates: self.candidates.get(&frame).cloned().unwrap_or_default(),
            ..Default::default()
        };
        match &self.bag {
            Err(why) => view.cameras_unavailable = Some(why.clone()),
            Ok(b) => {
                let fp = &b.plan.frames[frame as usize];
                let calibs = b.plan.calibs_at(fp.stamp_ns)?;
                for (c, (cam, calib)) in b.plan.cameras.iter().zip(&calibs).enumerate() {
                    let proj = project(&pts.xyz, calib, self.min_depth);
                    let mut cp = CameraPoints {
                        index: c,
                        name: cam.name.clone(),
                        topic: cam.topic.clone(),
                        width: cam.model.width,
                        height: cam.model.height,
                        image_stamp_ns: fp.images[c].map(|i| cam.stamps[i]),
                        u: Vec::with_capacity(proj.len()),
                        v: Vec::with_capacity(proj.len()),
                        depth: Vec::with_capacity(proj.len()),
                        label: Vec::with_capacity(proj.len()),
                    };
                    for p in &proj {
                        cp.u.push(p.u);
                        cp.v.push(p.v);
                        cp.depth.push(p.depth);
                        cp.label.push(pts.label[p.index as usize]);
                    }
                    view.cameras.push(cp);
                }
            }
        }
        view.bev = bev(&pts, bev_cell_m);
        Ok(view)
    }

    /// The image of `camera` paired with the sweep of `frame`; `None` when the sweep had no
    /// image of that camera within the sync tolerance.
    pub fn image(&self, frame: u32, camera: usize) -> Result<Option<RgbImage>, ViewError> {
        self.frame_entry(frame)?;
        let b = self
            .bag
            .as_ref()
            .map_err(|why| ViewError::NoBag(why.clone()))?;
        let cam = b.plan.cameras.get(camera).ok_or(ViewError::NoCamera {
            camera,
            cameras: b.plan.cameras.len(),
        })?;
        let Some(idx) = b.plan.frames[frame as usize].images[camera] else {
            return Ok(None);
        };
        let (t, nth) = b.images[camera][idx];
        let topics: HashSet<String> = [cam.topic.clone()].into();
        let mut seen = 0u32;
        let mut data: Option<Vec<u8>> = None;
        b.bag
            .read_window(&topics, t, t, |m| -> Result<(), ViewError> {
                if m.topic == cam.topic && m.log_time == t {
                    if seen == nth && data.is_none() {
                        data = Some(m.data.to_vec());
                    }
                    seen += 1;
                }
                Ok(())
            })?;
        let data = data.ok_or_else(|| ViewError::Image {
            topic: cam.topic.clone(),
            message: format!("image {idx} (log time {t}) is not in the bag"),
        })?;
        let err = |message: String| ViewError::Image {
            topic: cam.topic.clone(),
            message,
        };
        let img = if cam.compressed {
            let m: CompressedImage =
                msgs::decode(types::COMPRESSED_IMAGE, &data).map_err(|e| err(e.to_string()))?;
            decode_compressed(&m).map_err(|e| err(e.to_string()))?
        } else {
            let m: Image = msgs::decode(types::IMAGE, &data).map_err(|e| err(e.to_string()))?;
            decode_raw(&m).map_err(|e| err(e.to_string()))?
        };
        // In rectified mode the points and boxes are in the rectified image: show that one.
        let img = match cam.mode {
            CameraMode::Raw => img,
            CameraMode::Rectified => match Rectifier::new(&cam.raw_model) {
                Some(r) => r.apply(&img),
                None => return Err(err("P · R is not invertible".into())),
            },
        };
        Ok(Some(img))
    }
}

/// Every labelled point, and one unlabelled point per `cell` square (all with `cell` 0).
fn bev(pts: &FramePoints, cell: f32) -> BevPoints {
    let mut out = BevPoints {
        total: pts.xyz.len() as u32,
        cell_m: cell.max(0.0),
        ..Default::default()
    };
    let mut taken: HashSet<(i32, i32)> = HashSet::new();
    for (p, &l) in pts.xyz.iter().zip(&pts.label) {
        if !(p[0].is_finite() && p[1].is_finite()) {
            continue;
        }
        if l == 0 && cell > 0.0 {
            let key = (floor_i32(p[0] / cell), floor_i32(p[1] / cell));
            if !taken.insert(key) {
                continue;
            }
        }
        out.x.push(p[0]);
        out.y.push(p[1]);
        out.label.push(l);
    }
    out
}

/// PNG of an image, fast compression (the viewer asks for one image per camera and frame).
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut out = Vec::with_capacity(img.data.len() / 2);
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(
        &img.data,
        img.width,
        img.height,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bev_keeps_labelled_points_and_thins_the_rest() {
        let pts = FramePoints {
            xyz: vec![
                [1.01, 1.01, 0.0],
                [1.02, 1.03, 0.0],
                [1.04, 1.04, 0.0],
                [5.0, -2.0, 0.0],
                [f32::NAN, 0.0, 0.0],
            ],
            instance: vec![0, 0, 1, 1, 0],
            label: vec![0, 0, 1, 1, 0],
            labels: vec!["car".into()],
        };
        let b = bev(&pts, 0.1);
        assert_eq!(b.total, 5);
        // Two unlabelled points share a 10 cm cell; both labelled ones stay; NaN is dropped.
        assert_eq!(b.x.len(), 3);
        assert_eq!(b.label, vec![0, 1, 1]);
        assert_eq!(bev(&pts, 0.0).x.len(), 4);
    }

    /// A dataset whose frames straddle row groups of points.parquet (4 rows each) is read
    /// frame by frame, and without a bag only the labels are shown.
    #[test]
    fn frames_are_read_across_row_groups() {
        use arrow_array::{Float64Array, Int64Array, RecordBatch};
        use parquet::arrow::ArrowWriter;
        use parquet::file::properties::WriterProperties;
        use std::sync::Arc;

        let dir = tempfile::tempdir().unwrap();
        // Frames of 3, 6 and 5 points; point i of frame f at x = 10 f + i.
        let counts = [3u32, 6, 5];
        let (mut frame, mut point, mut x, mut label) = (vec![], vec![], vec![], vec![]);
        for (f, &n) in counts.iter().enumerate() {
            for i in 0..n {
                frame.push(f as u32);
                point.push(i);
                x.push((10 * f as u32 + i) as f32);
                label.push(match i % 3 {
                    0 => None,
                    1 => Some("truck"),
                    _ => Some("car"),
                });
            }
        }
        let n = frame.len();
        let points = RecordBatch::try_new(
            crate::dataset::points_schema(),
            vec![
                Arc::new(UInt32Array::from(frame)),
                Arc::new(UInt32Array::from(point)),
                Arc::new(Float32Array::from(x)),
                Arc::new(Float32Array::from(vec![1.0f32; n])),
                Arc::new(Float32Array::from(vec![0.0f32; n])),
                Arc::new(Float32Array::from(vec![0.0f32; n])),
                Arc::new(StringArray::from(label.clone())),
                Arc::new(UInt32Array::from(
                    label.iter().map(|l| l.is_some() as u32).collect::<Vec<_>>(),
                )),
                Arc::new(Float32Array::from(
                    label.iter().map(|l| l.map(|_| 0.5f32)).collect::<Vec<_>>(),
                )),
                // The track: the instance's, here one track per labelled point's instance.
                Arc::new(UInt32Array::from(
                    label.iter().map(|l| l.is_some() as u32).collect::<Vec<_>>(),
                )),
            ],
        )
        .unwrap();
        let props = WriterProperties::builder()
            .set_max_row_group_size(4)
            .build();
        let f = File::create(dir.path().join("points.parquet")).unwrap();
        let mut w = ArrowWriter::try_new(f, points.schema(), Some(props)).unwrap();
        w.write(&points).unwrap();
        w.close().unwrap();
        let frames = RecordBatch::try_new(
            crate::dataset::frames_schema(),
            vec![
                Arc::new(UInt32Array::from(vec![0u32, 1, 2])),
                Arc::new(Int64Array::from(vec![100i64, 200, 300])),
                Arc::new(UInt32Array::from(counts.to_vec())),
                Arc::new(UInt32Array::from(vec![2u32, 4, 3])),
                Arc::new(UInt32Array::from(vec![0u32, 0, 0])),
                // One segment, the ego at rest: the pose is the identity.
                Arc::new(UInt32Array::from(vec![0u32, 0, 0])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![0.0; 3])),
                Arc::new(Float64Array::from(vec![1.0; 3])),
            ],
        )
        .unwrap();
        let f = File::create(dir.path().join("frames.parquet")).unwrap();
        let mut w = ArrowWriter::try_new(f, frames.schema(), None).unwrap();
        w.write(&frames).unwrap();
        w.close().unwrap();
        std::fs::write(dir.path().join("summary.json"), r#"{"config": {}}"#).unwrap();
        let groups = ParquetRecordBatchReaderBuilder::try_new(
            File::open(dir.path().join("points.parquet")).unwrap(),
        )
        .unwrap()
        .metadata()
        .num_row_groups();
        assert_eq!(groups, 4, "14 rows in groups of 4");

        let v = FrameViewer::open(dir.path(), None).unwrap();
        assert_eq!(v.num_frames(), 3);
        for (f, &n) in counts.iter().enumerate() {
            let view = v.frame(f as u32, 0.0, &Default::default()).unwrap();
            assert_eq!(view.num_points, n);
            assert_eq!(view.stamp_ns, 100 * (f as i64 + 1));
            assert_eq!(view.labels, vec!["car".to_string(), "truck".to_string()]);
            let want_x: Vec<f32> = (0..n).map(|i| (10 * f as u32 + i) as f32).collect();
            assert_eq!(view.bev.x, want_x, "frame {f}");
            // Sorted names: car = 1, truck = 2.
            let want_label: Vec<u16> = (0..n).map(|i| [0, 2, 1][i as usize % 3]).collect();
            assert_eq!(view.bev.label, want_label);
            assert!(view.cameras.is_empty());
            assert!(view.cameras_unavailable.is_some());
        }
        assert!(matches!(
            v.frame(3, 0.0, &Default::default()),
            Err(ViewError::NoFrame { frame: 3, .. })
        ));
        assert!(matches!(v.image(0, 0), Err(ViewError::NoBag(_))));
    }

    #[test]
    fn png_round_trips() {
        let img = RgbImage {
            width: 3,
            height: 2,
            data: (0..18).collect(),
        };
        let png = encode_png(&img).unwrap();
        let back = decode_compressed(&CompressedImage {
            header: Default::default(),
            format: "png".into(),
            data: png,
        })
        .unwrap();
        assert_eq!(back, img);
    }
}
