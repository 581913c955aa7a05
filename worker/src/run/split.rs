//! One long bag labelled by several workers at once: the bag is cut into parts by the log
//! times of its sweeps, each part is an ordinary run over its own window of the bag (with the
//! frame numbers of the whole bag), and the parts' datasets are assembled into one.
//!
//! A part reads only the chunks of its window, so a worker fetching the bag from object
//! storage fetches only those. What every part needs from outside its window (`/tf_static`
//! and the first CameraInfo of each topic: the calibration) is read once by [`plan_split`]
//! and handed to each part as its [`ContextMessage`]s.
//!
//! A split run gives the dataset of a whole run when the sweeps' header stamps are in the
//! order of their log times across part boundaries and every sweep pairs with an image that
//! its part saw. [`assemble`] checks both from what each part recorded (`part.json`) and
//! refuses ([`AssembleError::Mismatch`]) otherwise, so that the caller can run the bag whole.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Duration;

use arrow_array::builder::{Float32Builder, StringBuilder, UInt32Builder};
use arrow_array::{Array, Float32Array, RecordBatch, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Deserialize;

use crate::config::Config;
use crate::dataset::read::{column, read_boxes, read_candidates, read_frames};
use crate::dataset::{fill_row, pose_row, refine_boxes, BoxRow, DatasetWriter, FrameRow};
use crate::fusion::boxfit::Box3d;
use crate::fusion::{FrameLabels, Instance};
use crate::input::bag::Bag;
use crate::input::msgs::types;
use crate::plan::part::{ContextMessage, Part, PartRecord, MAX_PARTS, PART_RECORD};
use crate::run::pipeline::FrameReport;
use crate::track::ego::EgoParams;
use crate::track::{fill_of, label_fills, Fill, Tracker};

/// Cuts `bag` into at most `parts` parts of about as many sweeps each. `Err` says why the
/// bag is labelled whole instead (the caller runs it as one job).
pub fn plan_split(bag: &Bag, cfg: &Config, parts: usize) -> Result<Vec<Part>, String> {
    if cfg.detections.is_some() {
        return Err("2D boxes from outside the run (detections) are read for the whole bag".into());
    }
    if !bag.is_indexed_mcap() {
        return Err(
            "only a bag of one MCAP file whose summary indexes every message is split".into(),
        );
    }
    let parts = parts.clamp(1, MAX_PARTS);
    let topics = bag.topics().map_err(|e| e.to_string())?;
    if topics
        .iter()
        .any(|t| t.name == "/tf" && t.type_name == types::TF_MESSAGE && t.count > 0)
    {
        return Err("the bag has /tf (time-varying transforms), read for the whole bag".into());
    }
    let clouds: Vec<&str> = topics
        .iter()
        .filter(|t| t.type_name == types::POINT_CLOUD2)
        .map(|t| t.name.as_str())
        .collect();
    let lidar = match (&cfg.lidar, clouds.as_slice()) {
        (Some(l), _) => l.clone(),
        (None, [one]) => one.to_string(),
        _ => return Err("the LiDAR topic is not known before the run".into()),
    };
    let Some(times) = bag.indexed_log_times(&lidar).map_err(|e| e.to_string())? else {
        return Err("not an MCAP file with a chunk index".into());
    };
    // Boundaries where the log time steps, so that a log-time window holds exactly its sweeps.
    let n = times.len();
    let mut starts: Vec<usize> = vec![0];
    for k in 1..parts {
        let mut a = k * n / parts;
        while a < n && a > 0 && times[a] == times[a - 1] {
            a += 1;
        }
        if a < n && a > *starts.last().expect("one") {
            starts.push(a);
        }
    }
    if starts.len() < 2 {
        return Err(format!("{n} sweep(s) make one part"));
    }
    // Images pair with a sweep within the tolerance of its stamp, after their offset.
    let max_offset = cfg
        .camera_options
        .values()
        .map(|o| o.time_offset_ms.abs())
        .fold(0.0, f64::max);
    let margin = ((cfg.sync.tolerance_ms + max_offset) * 1e6).ceil() as u64;

    let mut context = Vec::new();
    let mut keep =
        |m: crate::input::bag::MessageRef<'_>| -> Result<(), crate::input::bag::BagError> {
            context.push(ContextMessage {
                topic: m.topic.to_string(),
                type_name: m.type_name.to_string(),
                log_time: m.log_time,
                data: m.data.to_vec(),
            });
            Ok(())
        };
    if topics.iter().any(|t| t.name == "/tf_static") {
        bag.read(&HashSet::from(["/tf_static".to_string()]), &mut keep)
            .map_err(|e| e.to_string())?;
    }
    for t in topics.iter().filter(|t| t.type_name == types::CAMERA_INFO) {
        let mut first = None;
        bag.read_window(
            &HashSet::from([t.name.clone()]),
            0,
            bag.first_message_bound(&t.name),
            |m| -> Result<(), crate::input::bag::BagError> {
                if first.is_none() {
                    first = Some(ContextMessage {
                        topic: m.topic.to_string(),
                        type_name: m.type_name.to_string(),
                        log_time: m.log_time,
                        data: m.data.to_vec(),
                    });
                }
                Ok(())
            },
        )
        .map_err(|e| e.to_string())?;
        context.extend(first);
    }
    // In log-time order, as a whole run reads them.
    context.sort_by_key(|m| m.log_time);

    let count = starts.len() as u32;
    let first_image = |k: usize| -> u64 {
        if k == 0 {
            0
        } else {
            times[starts[k]].saturating_sub(margin)
        }
    };
    Ok(starts
        .iter()
        .enumerate()
        .map(|(k, &a)| {
            let last = k + 1 == starts.len();
            let b = if last { n - 1 } else { starts[k + 1] - 1 };
            Part {
                index: k as u32,
                count,
                frame_offset: a as u32,
                clouds: (
                    if k == 0 { 0 } else { times[a] },
                    if last { u64::MAX } else { times[b + 1] - 1 },
                ),
                // Up to where the next part's images begin: between two sweeps further apart
                // than twice the margin lie images no sweep's margin reaches, and a whole run
                // sees those too (`assemble` checks the pairing against every image).
                images: (
                    first_image(k),
                    if last {
                        u64::MAX
                    } else {
                        times[b]
                            .saturating_add(margin)
                            .max(first_image(k + 1).saturating_sub(1))
                    },
                ),
                context: context.clone(),
                cut: 0,
            }
        })
        .collect())
}

#[derive(Debug, thiserror::Error)]
pub enum AssembleError {
    /// The parts do not add up to the whole run's dataset: run the bag whole.
    #[error("the parts differ from a whole run: {0}")]
    Mismatch(String),
    #[error("part {path}: {message}")]
    Part { path: PathBuf, message: String },
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Read(#[from] crate::dataset::read::ReadError),
}

fn part_err(path: &Path, e: impl std::fmt::Display) -> AssembleError {
    AssembleError::Part {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, AssembleError> {
    let text = std::fs::read_to_string(path).map_err(|e| part_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| part_err(path, e))
}

/// Checks that the parts' numbering and pairing are the whole run's (see the module docs).
fn check(records: &[PartRecord]) -> Result<(), AssembleError> {
    let mismatch = |m: String| Err(AssembleError::Mismatch(m));
    let mut next = 0u32;
    let mut last_stamp = i64::MIN;
    for (k, r) in records.iter().enumerate() {
        if r.index as usize != k || r.count as usize != records.len() {
            return mismatch(format!("part {k} says it is {} of {}", r.index, r.count));
        }
        if r.frame_offset != next {
            return mismatch(format!(
                "part {k} starts at frame {} but the parts before it hold {next}",
                r.frame_offset
            ));
        }
        if let Some(f) = r.frames.first() {
            if f.stamp_ns < last_stamp {
                return mismatch(format!(
                    "frame {} (part {k}) is stamped before the frame ahead of it: sweep stamps are out of log-time order",
                    f.frame
                ));
            }
        }
        if let Some(f) = r.frames.last() {
            last_stamp = f.stamp_ns;
        }
        next += r.frames.len() as u32;
        if r.cameras.len() != records[0].cameras.len()
            || r.cameras
                .iter()
                .zip(&records[0].cameras)
                .any(|(a, b)| a.topic != b.topic || a.time_offset_ns != b.time_offset_ns)
        {
            return mismatch(format!("part {k} has other cameras than part 0"));
        }
    }
    let tol = records[0].tolerance_ns;
    for c in 0..records[0].cameras.len() {
        // Every image of the bag (the parts' windows tile it), by log time: the order a whole
        // run numbers them in.
        let mut seen: BTreeMap<u64, i64> = BTreeMap::new();
        for r in records {
            for &(t, s) in &r.cameras[c].seen {
                if *seen.entry(t).or_insert(s) != s {
                    return mismatch(format!(
                        "{}: two images at log time {t}",
                        r.cameras[c].topic
                    ));
                }
            }
        }
        let offset = records[0].cameras[c].time_offset_ns;
        let mut by_stamp: Vec<(i64, usize, u64)> = seen
            .iter()
            .enumerate()
            .map(|(i, (&t, &s))| (s + offset, i, t))
            .collect();
        by_stamp.sort();
        for r in records {
            for f in &r.frames {
                let at = by_stamp.partition_point(|(s, _, _)| *s < f.stamp_ns);
                let best = [at.checked_sub(1), Some(at)]
                    .into_iter()
                    .flatten()
                    .filter_map(|i| by_stamp.get(i))
                    .map(|&(s, i, t)| ((s - f.stamp_ns).abs(), i, t))
                    .filter(|(d, _, _)| *d <= tol)
                    .min()
                    .map(|(_, _, t)| t);
                if best != f.images.get(c).copied().flatten().map(|(t, _)| t) {
                    return mismatch(format!(
                        "frame {} pairs with another image of {} than a whole run would",
                        f.frame, r.cameras[c].topic
                    ));
                }
            }
        }
    }
    Ok(())
}

/// The tracking of an assembly, a sweep at a time.
struct Retrack<'a> {
    tracker: &'a mut Tracker,
    /// Register the sweeps (tracking on).
    statics: bool,
    frames: &'a mut [FrameRow],
    boxes: &'a mut [BoxRow],
    frame_at: &'a HashMap<u32, usize>,
    boxes_of: &'a HashMap<u32, Vec<usize>>,
    /// The class names met so far: the tracker knows classes by index.
    names: Vec<String>,
    /// Sweeps tracked and not yet written, as a whole run's writer holds them
    /// (`tracking.fill_gaps`); at most `delay`.
    pending: VecDeque<Delayed>,
    delay: usize,
    /// The boxes the tracks gave sweeps where the detector missed them.
    filled: Vec<BoxRow>,
}

/// A sweep tracked, waiting to be written.
struct Delayed {
    frame: u32,
    path: PathBuf,
    batches: Vec<RecordBatch>,
    xyz: Vec<[f32; 3]>,
    instance: Vec<u32>,
    track: Vec<u32>,
    fills: Vec<Fill>,
}

impl Retrack<'_> {
    /// Tracks sweep `frame` (its rows of `points.parquet` in `batches`), sets its frame row's
    /// segment and pose and its boxes' tracks, and writes its points with their tracks.
    fn sweep(
        &mut self,
        frame: u32,
        batches: Vec<RecordBatch>,
        path: &Path,
        writer: &mut DatasetWriter,
    ) -> Result<(), AssembleError> {
        let &fi = self
            .frame_at
            .get(&frame)
            .ok_or_else(|| part_err(path, format!("frame {frame} is not in frames.parquet")))?;
        let mut xyz = Vec::new();
        let mut instance = Vec::new();
        for b in &batches {
            let c = |n: &str| column::<Float32Array>(b, n, path);
            let (x, y, z) = (c("x")?, c("y")?, c("z")?);
            let id = column::<UInt32Array>(b, "instance", path)?;
            for i in 0..b.num_rows() {
                xyz.push([x.value(i), y.value(i), z.value(i)]);
                instance.push(id.value(i));
            }
        }
        let mut rows: Vec<usize> = self.boxes_of.get(&frame).cloned().unwrap_or_default();
        rows.sort_by_key(|&i| self.boxes[i].instance);
        let mut instances = Vec::with_capacity(rows.len());
        for (k, &i) in rows.iter().enumerate() {
            let b = &self.boxes[i];
            if b.instance as usize != k + 1 {
                return Err(part_err(
                    path,
                    format!("frame {frame}: instances are not 1..=n"),
                ));
            }
            let class_id = match self.names.iter().position(|n| *n == b.label) {
                Some(c) => c,
                None => {
                    self.names.push(b.label.clone());
                    self.names.len() - 1
                }
            };
            instances.push(Instance {
                id: b.instance,
                class_id,
                score: b.score,
                camera: 0,
                bbox2d: b.bbox,
                box3d: Box3d {
                    center: b.xyz,
                    length: b.lwh[0],
                    width: b.lwh[1],
                    height: b.lwh[2],
                    yaw: b.yaw,
                },
                num_points: b.num_points,
                evidence: b.evidence,
            });
        }
        let labels = FrameLabels {
            instance,
            instances,
            ..Default::default()
        };
        let statics = self
            .statics
            .then(|| crate::track::ego::static_points(&xyz, &EgoParams::default()));
        let row = &mut self.frames[fi];
        let t = self
            .tracker
            .update(frame, row.stamp_ns, &xyz, statics, &labels, &self.names);
        row.segment = t.segment;
        row.pose = pose_row(&t.pose);
        for (k, &i) in rows.iter().enumerate() {
            self.boxes[i].track = t.track[k];
            self.boxes[i].velocity = t.velocity[k];
        }
        for f in t.fills {
            if let Some(d) = self.pending.iter_mut().find(|d| d.frame == f.frame) {
                d.fills.push(f);
            }
        }
        self.pending.push_back(Delayed {
            frame,
            path: path.to_path_buf(),
            batches,
            xyz,
            instance: labels.instance,
            track: t.track,
            fills: Vec::new(),
        });
        while self.pending.len() > self.delay {
            if let Some(d) = self.pending.pop_front() {
                self.write(d, writer)?;
            }
        }
        Ok(())
    }

    /// Writes the sweeps still pending at the end.
    fn flush(&mut self, writer: &mut DatasetWriter) -> Result<(), AssembleError> {
        while let Some(d) = self.pending.pop_front() {
            self.write(d, writer)?;
        }
        Ok(())
    }

    /// Writes a sweep's points with their tracks and, where a track filled a gap, the points
    /// its box took (as the whole run's `DatasetWriter::write_frame` labels them).
    fn write(&mut self, d: Delayed, writer: &mut DatasetWriter) -> Result<(), AssembleError> {
        let path = &d.path;
        let mut ids = d.instance;
        let taken = label_fills(&d.xyz, &mut ids, &d.fills);
        if !d.fills.is_empty() {
            if let Some(&fi) = self.frame_at.get(&d.frame) {
                self.frames[fi].num_labelled += taken.iter().map(|p| p.len() as u32).sum::<u32>();
            }
            for (f, pts) in d.fills.iter().zip(&taken) {
                self.filled.push(fill_row(f, pts));
            }
        }
        let detected = d.track.len() as u32;
        // A point of an instance the frame has no box for: the part's tables disagree.
        let unknown = |v: u32| {
            part_err(
                path,
                format!(
                    "frame {}: a point of instance {v}, which has no box",
                    d.frame
                ),
            )
        };
        let mut at = 0;
        for b in d.batches {
            let n = b.num_rows();
            let rows = ids.get(at..at + n).ok_or_else(|| unknown(0))?;
            at += n;
            let track = rows
                .iter()
                .map(|&v| match v {
                    0 => Ok(0),
                    v if v <= detected => Ok(d.track[v as usize - 1]),
                    v => fill_of(&d.fills, detected, v)
                        .map(|f| f.track)
                        .ok_or_else(|| unknown(v)),
                })
                .collect::<Result<Vec<u32>, _>>()?;
            let track = UInt32Array::from(track);
            let index = |name: &str| b.schema().index_of(name).map_err(|e| part_err(path, e));
            let mut cols = b.columns().to_vec();
            cols[index("track")?] = std::sync::Arc::new(track);
            if !d.fills.is_empty() {
                let label = column::<StringArray>(&b, "label", path)?;
                let score = column::<Float32Array>(&b, "score", path)?;
                let (mut l, mut s, mut i) = (
                    StringBuilder::new(),
                    Float32Builder::with_capacity(n),
                    UInt32Builder::with_capacity(n),
                );
                for (r, &v) in rows.iter().enumerate() {
                    i.append_value(v);
                    if let Some(f) = (v > detected)
                        .then(|| fill_of(&d.fills, detected, v))
                        .flatten()
                    {
                        l.append_value(&f.class);
                        s.append_value(f.score);
                    } else {
                        l.append_option(label.is_valid(r).then(|| label.value(r)));
                        s.append_option(score.is_valid(r).then(|| score.value(r)));
                    }
                }
                cols[index("label")?] = std::sync::Arc::new(l.finish());
                cols[index("score")?] = std::sync::Arc::new(s.finish());
                cols[index("instance")?] = std::sync::Arc::new(i.finish());
            }
            let b = RecordBatch::try_new(b.schema(), cols).map_err(|e| part_err(path, e))?;
            writer.write_points(&b)?;
        }
        Ok(())
    }
}

/// Adds up the parts' summaries: counts summed, skews weighted by matched frames.
fn merge_summaries(parts: &[serde_json::Value], wall: Duration) -> serde_json::Value {
    use serde_json::Value;
    let mut out = parts[0].clone();
    let sum = |key: &str| -> u64 { parts.iter().filter_map(|p| p[key].as_u64()).sum() };
    for key in [
        "frames",
        "frames_without_images",
        "points",
        "points_in_frustums",
        "points_labelled",
        "points_removed",
        "objects",
    ] {
        out[key] = Value::from(sum(key));
    }
    let mut per_class: BTreeMap<String, u64> = BTreeMap::new();
    for p in parts {
        if let Some(m) = p["objects_per_class"].as_object() {
            for (k, v) in m {
                *per_class.entry(k.clone()).or_default() += v.as_u64().unwrap_or(0);
            }
        }
    }
    out["objects_per_class"] = serde_json::to_value(per_class).unwrap_or_default();
    // Medians do not add up; the parts' summaries keep theirs.
    if let Some(o) = out.as_object_mut() {
        o.remove("stage_ms_median");
    }
    if let Some(stages) = out["stage_seconds"].as_object_mut() {
        for (k, v) in stages.iter_mut() {
            *v = Value::from(
                parts
                    .iter()
                    .filter_map(|p| p["stage_seconds"][k].as_f64())
                    .sum::<f64>(),
            );
        }
    }
    if let Some(cams) = out["cameras"].as_array_mut() {
        for (c, cam) in cams.iter_mut().enumerate() {
            let of = |key: &'static str| parts.iter().map(move |p| &p["cameras"][c][key]);
            let matched: u64 = of("frames_matched").filter_map(Value::as_u64).sum();
            let skew: f64 = parts
                .iter()
                .map(|p| {
                    p["cameras"][c]["mean_skew_ms"].as_f64().unwrap_or(0.0)
                        * p["cameras"][c]["frames_matched"].as_f64().unwrap_or(0.0)
                })
                .sum();
            cam["frames_matched"] = Value::from(matched);
            cam["frames_unmatched"] = Value::from(
                of("frames_unmatched")
                    .filter_map(Value::as_u64)
                    .sum::<u64>(),
            );
            cam["detections"] =
                Value::from(of("detections").filter_map(Value::as_u64).sum::<u64>());
            cam["mean_skew_ms"] = Value::from(if matched > 0 {
                skew / matched as f64
            } else {
                0.0
            });
            cam["max_skew_ms"] = Value::from(
                of("max_skew_ms")
                    .filter_map(Value::as_f64)
                    .fold(0.0, f64::max),
            );
        }
    }
    let frames = sum("frames") as f64;
    let wall = wall.as_secs_f64();
    out["wall_seconds"] = Value::from(wall);
    out["frames_per_second"] = Value::from(if wall > 0.0 { frames / wall } else { 0.0 });
    out["parts"] = Value::from(parts.len());
    out
}

/// The assembled dataset's summary and its frames as a run reports them.
pub struct Assembled {
    pub summary: serde_json::Value,
    pub frames: Vec<FrameReport>,
}

/// Assembles the parts' datasets (in part order) into one dataset at `out`, after checking
/// that they add up to a whole run. `wall` is the time the split run took, for the summary.
pub fn assemble(
    parts: &[PathBuf],
    bag: &Path,
    out: &Path,
    wall: Duration,
) -> Result<Assembled, AssembleError> {
    if parts.is_empty() {
        return Err(AssembleError::Mismatch("no parts".into()));
    }
    let records: Vec<PartRecord> = parts
        .iter()
        .map(|p| read_json(&p.join(PART_RECORD)))
        .collect::<Result<_, _>>()?;
    check(&records)?;
    let summaries: Vec<serde_json::Value> = parts
        .iter()
        .map(|p| read_json(&p.join("summary.json")))
        .collect::<Result<_, _>>()?;
    for (p, s) in parts.iter().zip(&summaries) {
        if !s.is_object() || !s["cameras"].is_array() {
            return Err(part_err(p, "summary.json is not a run's summary"));
        }
    }
    // What each part read from its own first messages must be the same for all.
    let same = |s: &serde_json::Value| {
        let cams: Vec<serde_json::Value> = s["cameras"]
            .as_array()
            .map(|c| {
                c.iter()
                    .map(|c| {
                        serde_json::json!([
                            c["name"],
                            c["topic"],
                            c["width"],
                            c["height"],
                            c["calibration_source"],
                            c["distortion"]
                        ])
                    })
                    .collect()
            })
            .unwrap_or_default();
        (s["lidar_topic"].clone(), s["lidar_frame_id"].clone(), cams)
    };
    if let Some(k) = summaries
        .iter()
        .position(|s| same(s) != same(&summaries[0]))
    {
        return Err(AssembleError::Mismatch(format!(
            "part {k} has another LiDAR frame or other camera models than part 0"
        )));
    }
    // The Parquet metadata of the first part: the run's topic, frame and config.
    let first = parts[0].join("points.parquet");
    let meta = ParquetRecordBatchReaderBuilder::try_new(
        File::open(&first).map_err(|e| part_err(&first, e))?,
    )
    .map_err(|e| part_err(&first, e))?
    .metadata()
    .file_metadata()
    .key_value_metadata()
    .map(|kv| {
        kv.iter()
            .map(|k| {
                // The bag, not the part's fetched window of it.
                let v = match k.key.as_str() {
                    "source" => bag.display().to_string(),
                    _ => k.value.clone().unwrap_or_default(),
                };
                (k.key.clone(), v)
            })
            .collect()
    })
    .unwrap_or_default();
    let mut writer = DatasetWriter::create(out, true, meta)?;
    // Tracking runs here, over the whole bag in frame order, as a whole run's writing thread
    // runs it (the parts track nothing): the same sweeps' points and the same per-sweep boxes
    // give the same registrations, tracks and refined boxes.
    let cfg: Config = serde_json::from_value(summaries[0]["config"].clone())
        .map_err(|e| part_err(&parts[0], format!("summary.json config: {e}")))?;
    let mut tracker = Tracker::new(
        &cfg.tracking,
        cfg.denoise.size_priors,
        cfg.denoise.method == crate::config::DenoiseMethod::Geometric,
    );
    let (mut frames, mut boxes, mut candidates) = (Vec::new(), Vec::new(), Vec::new());
    for (dir, record) in parts.iter().zip(&records) {
        let f = read_frames(dir)?;
        if f.len() != record.frames.len() {
            return Err(part_err(dir, "frames.parquet and part.json disagree"));
        }
        frames.extend(f);
        boxes.extend(read_boxes(dir)?);
        candidates.extend(read_candidates(dir)?);
    }
    let frame_at: HashMap<u32, usize> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| (f.frame, i))
        .collect();
    let mut boxes_of: HashMap<u32, Vec<usize>> = HashMap::new();
    for (i, b) in boxes.iter().enumerate() {
        boxes_of.entry(b.frame).or_default().push(i);
    }
    let mut retrack = Retrack {
        tracker: &mut tracker,
        statics: cfg.tracking.enabled,
        frames: &mut frames,
        boxes: &mut boxes,
        frame_at: &frame_at,
        boxes_of: &boxes_of,
        names: Vec::new(),
        pending: VecDeque::new(),
        delay: if cfg.tracking.enabled && cfg.tracking.fill_gaps {
            cfg.tracking.max_gap as usize
        } else {
            0
        },
        filled: Vec::new(),
    };
    for dir in parts {
        // Row group by row group, a sweep at a time: memory stays at one sweep (`max_gap` + 1
        // with `fill_gaps`) however long the bag.
        let path = dir.join("points.parquet");
        let file = File::open(&path).map_err(|e| part_err(&path, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .map_err(|e| part_err(&path, e))?;
        let mut pending: Vec<RecordBatch> = Vec::new();
        let mut current: Option<u32> = None;
        for b in reader {
            let b = b.map_err(|e| part_err(&path, e))?;
            let fc = column::<UInt32Array>(&b, "frame", &path)?.clone();
            let mut start = 0;
            for i in 1..=b.num_rows() {
                if i < b.num_rows() && fc.value(i) == fc.value(start) {
                    continue;
                }
                let f = fc.value(start);
                if current != Some(f) {
                    if let Some(c) = current {
                        retrack.sweep(c, std::mem::take(&mut pending), &path, &mut writer)?;
                    }
                    current = Some(f);
                }
                pending.push(b.slice(start, i - start));
                start = i;
            }
        }
        if let Some(c) = current {
            retrack.sweep(c, pending, &path, &mut writer)?;
        }
    }
    retrack.flush(&mut writer)?;
    let filled = std::mem::take(&mut retrack.filled);
    // The parts' summaries count what the parts labelled; the fills are the assembly's.
    let fill_counts: Vec<(String, u64)> = filled
        .iter()
        .map(|b| (b.label.clone(), b.num_points as u64))
        .collect();
    boxes.extend(filled);
    boxes.sort_by_key(|b| (b.frame, b.instance));
    let (refined, tracking) = tracker.finish();
    refine_boxes(&mut boxes, &refined);
    let mut by_frame: BTreeMap<u32, Vec<BoxRow>> = BTreeMap::new();
    for b in &boxes {
        by_frame.entry(b.frame).or_default().push(b.clone());
    }
    let mut reports = Vec::new();
    let part_frames = records.iter().flat_map(|r| &r.frames);
    for (row, f) in frames.iter().zip(part_frames) {
        reports.push(FrameReport {
            done: reports.len() + 1,
            total: 0,
            row: *row,
            boxes: by_frame.remove(&row.frame).unwrap_or_default(),
            cameras: f.cameras.clone(),
            decode: Duration::from_secs_f64(f.decode_ms.max(0.0) / 1e3),
            detect: Duration::from_secs_f64(f.detect_ms.max(0.0) / 1e3),
            fuse: Duration::from_secs_f64(f.fuse_ms.max(0.0) / 1e3),
        });
    }
    writer.push_rows(frames, boxes, candidates);
    let total = reports.len();
    for r in &mut reports {
        r.total = total;
    }
    let mut summary = merge_summaries(&summaries, wall);
    summary["tracking"] = serde_json::to_value(&tracking).unwrap_or_default();
    for (label, points) in fill_counts {
        let add = |v: &mut serde_json::Value, k: u64| {
            *v = serde_json::Value::from(v.as_u64().unwrap_or(0) + k);
        };
        add(&mut summary["objects"], 1);
        add(&mut summary["points_labelled"], points);
        add(&mut summary["objects_per_class"][label.as_str()], 1);
    }
    summary["output"] = serde_json::Value::from(out.display().to_string());
    summary["bag"] = serde_json::Value::from(bag.display().to_string());
    writer.finish(&summary)?;
    Ok(Assembled {
        summary,
        frames: reports,
    })
}
