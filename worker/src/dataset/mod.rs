//! The dataset on disk: `points.parquet`, `boxes.parquet`, `frames.parquet` (the layout of
//! `shared/dataset-contract.md`, schema in `schemas/dataset.schema.json`), the fate of every
//! 2D box in `candidates.parquet`, and `summary.json`.
//!
//! Everything is written into a hidden temporary directory beside the output and renamed
//! into place by [`DatasetWriter::finish`]; dropping the writer (an error, a cancel, a
//! panic unwinding) removes the temporary directory, so `--out` never holds half a dataset.

pub mod read;

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
    UInt32Array,
};
use arrow_buffer::{BooleanBuffer, Buffer, NullBuffer, OffsetBuffer, ScalarBuffer};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::fusion::FrameLabels;
use crate::input::cloud::Cloud;
use crate::track::{fill_of, label_fills, Fill, FrameTracks, Refined};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("output {path}: {message}")]
    Output { path: PathBuf, message: String },
    #[error("writing {file}: {source}")]
    Parquet {
        file: &'static str,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("building {file} rows: {source}")]
    Arrow {
        file: &'static str,
        #[source]
        source: arrow_schema::ArrowError,
    },
}

pub fn points_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("frame", DataType::UInt32, false),
        Field::new("point", DataType::UInt32, false),
        Field::new("x", DataType::Float32, false),
        Field::new("y", DataType::Float32, false),
        Field::new("z", DataType::Float32, false),
        Field::new("intensity", DataType::Float32, false),
        Field::new("label", DataType::Utf8, true),
        Field::new("instance", DataType::UInt32, false),
        Field::new("score", DataType::Float32, true),
        // Beyond the contract (extra columns are allowed): the track of the point's instance.
        Field::new("track", DataType::UInt32, false),
    ]))
}

pub fn boxes_schema() -> SchemaRef {
    let f = |n: &str| Field::new(n, DataType::Float32, false);
    Arc::new(Schema::new(vec![
        Field::new("frame", DataType::UInt32, false),
        Field::new("instance", DataType::UInt32, false),
        Field::new("label", DataType::Utf8, false),
        f("score"),
        f("x"),
        f("y"),
        f("z"),
        f("length"),
        f("width"),
        f("height"),
        f("yaw"),
        Field::new("num_points", DataType::UInt32, false),
        // Null only for a box a person drew or a track gave (`source` "review", "track"): it
        // came from no image.
        Field::new("camera", DataType::Utf8, true),
        Field::new("x1", DataType::Float32, true),
        Field::new("y1", DataType::Float32, true),
        Field::new("x2", DataType::Float32, true),
        Field::new("y2", DataType::Float32, true),
        Field::new("track", DataType::UInt32, false),
        Field::new("vx", DataType::Float32, true),
        Field::new("vy", DataType::Float32, true),
        // How far to trust the box (`crate::quality`): the score, what it found wrong, and the
        // evidence it was judged on.
        f("quality"),
        Field::new("flags", DataType::Utf8, false),
        Field::new("iou_2d", DataType::Float32, true),
        Field::new("ground_z", DataType::Float32, true),
        f("cover_length"),
        f("cover_width"),
        Field::new("truncated", DataType::Boolean, false),
        Field::new("occluded", DataType::Boolean, false),
        // Who made the box, and what a person's review did to it (null: nobody looked).
        Field::new("source", DataType::Utf8, false),
        Field::new("review", DataType::Utf8, true),
    ]))
}

/// The fate of every 2D box ([`crate::detect::candidates`]): beside the contract's three tables.
pub fn candidates_schema() -> SchemaRef {
    let f = |n: &str| Field::new(n, DataType::Float32, false);
    Arc::new(Schema::new(vec![
        Field::new("frame", DataType::UInt32, false),
        Field::new("camera", DataType::Utf8, false),
        Field::new("label", DataType::Utf8, false),
        f("score"),
        f("x1"),
        f("y1"),
        f("x2"),
        f("y2"),
        Field::new("fate", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, true),
        Field::new("instance", DataType::UInt32, true),
        Field::new("num_in_box", DataType::UInt32, false),
        Field::new("num_points", DataType::UInt32, false),
    ]))
}

pub fn frames_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("frame", DataType::UInt32, false),
        Field::new("stamp_ns", DataType::Int64, false),
        Field::new("num_points", DataType::UInt32, false),
        Field::new("num_labelled", DataType::UInt32, false),
        Field::new("num_removed", DataType::UInt32, false),
        Field::new("segment", DataType::UInt32, false),
        Field::new("pose_x", DataType::Float64, false),
        Field::new("pose_y", DataType::Float64, false),
        Field::new("pose_z", DataType::Float64, false),
        Field::new("pose_qx", DataType::Float64, false),
        Field::new("pose_qy", DataType::Float64, false),
        Field::new("pose_qz", DataType::Float64, false),
        Field::new("pose_qw", DataType::Float64, false),
    ]))
}

/// One box row, as stored.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BoxRow {
    pub frame: u32,
    pub instance: u32,
    pub label: String,
    pub score: f32,
    pub xyz: [f32; 3],
    pub lwh: [f32; 3],
    pub yaw: f32,
    pub num_points: u32,
    pub camera: String,
    pub bbox: [f32; 4],
    /// The object's track, unique over the bag (≥ 1).
    pub track: u32,
    /// Over the ground, in this sweep's LiDAR frame, m/s; `None` until the track was seen twice.
    pub velocity: Option<[f32; 2]>,
    /// 0–1: how far to trust the box ([`crate::fusion::quality::assess`]).
    pub quality: f32,
    /// What the assessment found wrong, comma-separated ("" for nothing).
    pub flags: String,
    pub evidence: crate::fusion::quality::Evidence,
    pub source: Source,
    /// What a person's review did to the box; `None` in the pipeline's own output.
    pub review: Option<Review>,
}

/// Who made a box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// The pipeline, from a 2D box (`camera`, `x1..y2`).
    Detector,
    /// A person, in review: drawn from above, so it has no camera and no 2D box.
    Review,
    /// A track, in a sweep where the detector missed its object (`tracking.fill_gaps`): no
    /// camera and no 2D box either.
    Track,
}

/// What a person's review did to a box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Review {
    Accepted,
    Changed,
    Added,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Detector => "detector",
            Source::Review => "review",
            Source::Track => "track",
        }
    }
}

impl Review {
    pub fn as_str(self) -> &'static str {
        match self {
            Review::Accepted => "accepted",
            Review::Changed => "changed",
            Review::Added => "added",
        }
    }
}

impl BoxRow {
    /// Whether it came from a 2D box (and so has a camera and `x1..y2`).
    pub fn from_image(&self) -> bool {
        self.source == Source::Detector
    }

    pub fn box3d(&self) -> crate::fusion::boxfit::Box3d {
        crate::fusion::boxfit::Box3d {
            center: self.xyz,
            length: self.lwh[0],
            width: self.lwh[1],
            height: self.lwh[2],
            yaw: self.yaw,
        }
    }

    /// Sets `quality` and `flags` from the box as it now is and its evidence.
    pub fn assess(&mut self) {
        let (q, flags) = crate::fusion::quality::assess(&crate::fusion::quality::BoxFacts {
            label: &self.label,
            score: self.score,
            box3d: self.box3d(),
            num_points: self.num_points,
            evidence: self.evidence,
        });
        self.quality = q;
        self.flags = crate::fusion::quality::flag_string(&flags);
    }
}

/// One row of `candidates.parquet`, as stored.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CandidateRow {
    pub frame: u32,
    pub camera: String,
    pub label: String,
    pub score: f32,
    pub bbox: [f32; 4],
    /// `object`, `second_detection` or `rejected`.
    pub fate: String,
    /// Why it was rejected ([`crate::detect::candidates::Reject::as_str`]).
    pub reason: Option<String>,
    /// The instance of `boxes.parquet` it went to.
    pub instance: Option<u32>,
    pub num_in_box: u32,
    pub num_points: u32,
}

/// One frame row, as stored.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameRow {
    pub frame: u32,
    pub stamp_ns: i64,
    pub num_points: u32,
    pub num_labelled: u32,
    pub num_removed: u32,
    /// The stretch of continuous ego motion the sweep is in (`crate::track`).
    pub segment: u32,
    /// The sweep's LiDAR pose in its segment's frame (the segment's first sweep): x, y, z,
    /// then the rotation's quaternion qx, qy, qz, qw.
    pub pose: [f64; 7],
}

/// A pose as `FrameRow::pose` stores it.
pub fn pose_row(m: &crate::track::ego::Motion) -> [f64; 7] {
    let (t, q) = (&m.translation.vector, &m.rotation);
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

/// The row of a box a track gave a sweep where the detector missed it, holding `points`.
pub fn fill_row(f: &Fill, points: &[[f32; 3]]) -> BoxRow {
    let b = &f.box3d;
    let mut row = BoxRow {
        frame: f.frame,
        instance: f.instance,
        label: f.class.clone(),
        score: f.score,
        xyz: b.center,
        lwh: [b.length, b.width, b.height],
        yaw: b.yaw,
        num_points: points.len() as u32,
        camera: String::new(),
        bbox: [0.0; 4],
        track: f.track,
        velocity: Some(f.velocity),
        quality: 0.0,
        flags: String::new(),
        // No image agreed with it and no ground fit was made for it: judged on the rest.
        evidence: crate::fusion::quality::Evidence {
            iou_2d: None,
            ground_z: None,
            cover: crate::fusion::quality::cover(b, points),
            truncated: false,
            occluded: false,
        },
        source: Source::Track,
        review: None,
    };
    row.assess();
    row
}

/// Replaces the boxes of tracks refined from all their sweeps, found by (frame, instance).
pub fn refine_boxes(boxes: &mut [BoxRow], refined: &HashMap<(u32, u32), Refined>) {
    for b in boxes {
        if let Some(r) = refined.get(&(b.frame, b.instance)) {
            let x = &r.box3d;
            b.xyz = x.center;
            b.lwh = [x.length, x.width, x.height];
            b.yaw = x.yaw;
            b.velocity = Some(r.velocity);
            // Judged again on the refined box (the evidence is the sweep's own).
            b.assess();
        }
    }
}

/// `boxes.parquet`'s rows as one batch.
pub fn boxes_batch(b: &[BoxRow]) -> Result<RecordBatch, DatasetError> {
    let f32col = |f: &dyn Fn(&BoxRow) -> f32| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(b.iter().map(f)))
    };
    let bbox = |k: usize| -> ArrayRef {
        Arc::new(Float32Array::from_iter(
            b.iter().map(|r| r.from_image().then_some(r.bbox[k])),
        ))
    };
    RecordBatch::try_new(
        boxes_schema(),
        vec![
            Arc::new(UInt32Array::from_iter_values(b.iter().map(|r| r.frame))),
            Arc::new(UInt32Array::from_iter_values(b.iter().map(|r| r.instance))),
            Arc::new(StringArray::from_iter_values(
                b.iter().map(|r| r.label.as_str()),
            )),
            f32col(&|r| r.score),
            f32col(&|r| r.xyz[0]),
            f32col(&|r| r.xyz[1]),
            f32col(&|r| r.xyz[2]),
            f32col(&|r| r.lwh[0]),
            f32col(&|r| r.lwh[1]),
            f32col(&|r| r.lwh[2]),
            f32col(&|r| r.yaw),
            Arc::new(UInt32Array::from_iter_values(
                b.iter().map(|r| r.num_points),
            )),
            Arc::new(StringArray::from_iter(
                b.iter()
                    .map(|r| r.from_image().then_some(r.camera.as_str())),
            )),
            bbox(0),
            bbox(1),
            bbox(2),
            bbox(3),
            Arc::new(UInt32Array::from_iter_values(b.iter().map(|r| r.track))),
            Arc::new(Float32Array::from_iter(
                b.iter().map(|r| r.velocity.map(|v| v[0])),
            )),
            Arc::new(Float32Array::from_iter(
                b.iter().map(|r| r.velocity.map(|v| v[1])),
            )),
            f32col(&|r| r.quality),
            Arc::new(StringArray::from_iter_values(
                b.iter().map(|r| r.flags.as_str()),
            )),
            Arc::new(Float32Array::from_iter(b.iter().map(|r| r.evidence.iou_2d))),
            Arc::new(Float32Array::from_iter(
                b.iter().map(|r| r.evidence.ground_z),
            )),
            f32col(&|r| r.evidence.cover[0]),
            f32col(&|r| r.evidence.cover[1]),
            Arc::new(BooleanArray::from_iter(
                b.iter().map(|r| Some(r.evidence.truncated)),
            )),
            Arc::new(BooleanArray::from_iter(
                b.iter().map(|r| Some(r.evidence.occluded)),
            )),
            Arc::new(StringArray::from_iter_values(
                b.iter().map(|r| r.source.as_str()),
            )),
            Arc::new(StringArray::from_iter(
                b.iter().map(|r| r.review.map(Review::as_str)),
            )),
        ],
    )
    .map_err(|source| DatasetError::Arrow {
        file: "boxes.parquet",
        source,
    })
}

/// The rows of one sweep in `points.parquet`. Each column is made in one pass over the points
/// from a table of what every instance id stands for (its track, label and score), rather than
/// by deciding it point by point through Arrow's builders, which was a fifth of the writer.
fn points_batch(
    frame: u32,
    cloud: &Cloud,
    ids: &[u32],
    labels: &FrameLabels,
    tracks: &FrameTracks,
    fills: &[Fill],
    class_names: &[String],
) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let n = cloud.len();
    let detected = labels.instances.len() as u32;
    // What an id stands for: its track and, when labelled, its label and score. An id beyond
    // the detected instances that no fill has is no object (track 0, no label).
    struct Meaning<'a> {
        track: u32,
        label: Option<&'a str>,
        score: f32,
    }
    const NONE: Meaning<'static> = Meaning {
        track: 0,
        label: None,
        score: 0.0,
    };
    let top = fills.iter().map(|f| f.instance).fold(detected, u32::max) as usize;
    let meaning: Vec<Meaning<'_>> = (0..=top as u32)
        .map(|id| {
            if id == 0 {
                NONE
            } else if id > detected {
                fill_of(fills, detected, id).map_or(NONE, |f| Meaning {
                    track: f.track,
                    label: Some(&f.class),
                    score: f.score,
                })
            } else {
                let inst = &labels.instances[id as usize - 1];
                Meaning {
                    track: tracks.track.get(id as usize - 1).copied().unwrap_or(0),
                    label: Some(&class_names[inst.class_id]),
                    score: inst.score,
                }
            }
        })
        .collect();
    let of = |id: u32| meaning.get(id as usize).unwrap_or(&NONE);
    // Points past the end of `ids` are no object's.
    let instance: Vec<u32> = (0..n).map(|i| ids.get(i).copied().unwrap_or(0)).collect();
    let labelled = NullBuffer::new(BooleanBuffer::collect_bool(n, |i| {
        of(instance[i]).label.is_some()
    }));
    let mut offsets: Vec<i32> = Vec::with_capacity(n + 1);
    let mut bytes: Vec<u8> = Vec::with_capacity(labels.num_labelled as usize * 4);
    offsets.push(0);
    for &id in &instance {
        if let Some(l) = of(id).label {
            bytes.extend_from_slice(l.as_bytes());
        }
        offsets.push(bytes.len() as i32);
    }
    let label = StringArray::try_new(
        OffsetBuffer::new(ScalarBuffer::from(offsets)),
        Buffer::from_vec(bytes),
        Some(labelled.clone()),
    )?;
    let score = Float32Array::try_new(
        instance.iter().map(|&id| of(id).score).collect(),
        Some(labelled),
    )?;
    let track = UInt32Array::from_iter_values(instance.iter().map(|&id| of(id).track));
    let (mut x, mut y, mut z) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for p in &cloud.xyz {
        x.push(p[0]);
        y.push(p[1]);
        z.push(p[2]);
    }
    RecordBatch::try_new(
        points_schema(),
        vec![
            Arc::new(UInt32Array::from(vec![frame; n])),
            Arc::new(UInt32Array::from_iter_values(0..n as u32)),
            Arc::new(Float32Array::from(x)),
            Arc::new(Float32Array::from(y)),
            Arc::new(Float32Array::from(z)),
            Arc::new(Float32Array::from(cloud.intensity.clone())),
            Arc::new(label),
            Arc::new(UInt32Array::from(instance)),
            Arc::new(score),
            Arc::new(track),
        ],
    )
}

pub struct DatasetWriter {
    out: PathBuf,
    tmp: Option<tempfile::TempDir>,
    points: Option<ArrowWriter<File>>,
    boxes: Vec<BoxRow>,
    frames: Vec<FrameRow>,
    candidates: Vec<CandidateRow>,
    metadata: Vec<KeyValue>,
    overwrite: bool,
    /// Further files of the dataset (a split run's `part.json`), written by `finish`.
    extra: Vec<(String, Vec<u8>)>,
}

fn out_err(path: &Path, message: impl std::fmt::Display) -> DatasetError {
    DatasetError::Output {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// The writer settings of every table of a dataset, with its key-value metadata; exports that
/// rewrite a table (`min_quality`) use them too, so that the copy reads like the original.
pub fn props(metadata: &[KeyValue]) -> WriterProperties {
    let col = |n: &str| ColumnPath::from(n);
    // Measured on kitti_raw_seq20 and KITTI 000001 (README "Benchmarks"): zstd over the
    // coordinates took a third of the writer's time and saved a quarter of their size, as
    // nearly all of them are distinct. `point` (0, 1, 2, …) delta-encodes to almost nothing;
    // `frame` (one value per sweep) and `instance` (mostly 0) are plain, which zstd squeezes to
    // as little as a delta or a dictionary would, for less work than either. Only `label`
    // (a few class names) keeps a dictionary: dictionary pages elsewhere would be built and
    // thrown away for every column chunk of distinct values.
    //
    // Pages end at their size (1 MiB) only, not at the default 20,000 rows: a page of floats
    // is then about two sweeps, not a sixth of one, and the writer compresses (and starts a
    // zstd context for) a twelfth as many pages. The frame view, which reads one sweep,
    // decodes more rows than it keeps: 7.8 ms a view instead of 5.2 on kitti_raw_seq20, for
    // 2-3 ms less of every sweep's writing.
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap_or_default()))
        .set_data_page_row_count_limit(usize::MAX)
        .set_dictionary_enabled(false)
        .set_column_dictionary_enabled(col("label"), true)
        .set_column_dictionary_enabled(col("camera"), true)
        .set_column_encoding(col("point"), Encoding::DELTA_BINARY_PACKED);
    for n in ["x", "y", "z"] {
        b = b.set_column_compression(col(n), Compression::UNCOMPRESSED);
    }
    // Every page of a sweep spans the whole range of a coordinate or an intensity: their
    // min/max would let no reader skip anything, and computing them is a comparison per value.
    // `frame`'s statistics stay, for readers that look for one frame.
    for n in ["x", "y", "z", "intensity", "score"] {
        b = b.set_column_statistics_enabled(col(n), EnabledStatistics::None);
    }
    b.set_key_value_metadata(Some(metadata.to_vec())).build()
}

impl DatasetWriter {
    /// Prepares a dataset at `out`. Refuses an existing non-empty `out` unless `overwrite`.
    pub fn create(
        out: &Path,
        overwrite: bool,
        metadata: Vec<(String, String)>,
    ) -> Result<Self, DatasetError> {
        if out.exists() {
            let empty_dir = out.is_dir()
                && std::fs::read_dir(out)
                    .map_err(|e| out_err(out, e))?
                    .next()
                    .is_none();
            if !empty_dir && !overwrite {
                return Err(out_err(
                    out,
                    "already exists and is not empty (use --overwrite to replace it)",
                ));
            }
        }
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| out_err(&parent, e))?;
        let tmp = tempfile::Builder::new()
            .prefix(".lidarlabel-partial-")
            .tempdir_in(&parent)
            .map_err(|e| out_err(&parent, e))?;
        let metadata: Vec<KeyValue> = metadata
            .into_iter()
            .map(|(k, v)| KeyValue::new(k, v))
            .collect();
        let file =
            File::create(tmp.path().join("points.parquet")).map_err(|e| out_err(tmp.path(), e))?;
        let points = ArrowWriter::try_new(file, points_schema(), Some(props(&metadata))).map_err(
            |source| DatasetError::Parquet {
                file: "points.parquet",
                source,
            },
        )?;
        Ok(DatasetWriter {
            out: out.to_path_buf(),
            tmp: Some(tmp),
            points: Some(points),
            boxes: Vec::new(),
            frames: Vec::new(),
            candidates: Vec::new(),
            metadata,
            overwrite,
            extra: Vec::new(),
        })
    }

    /// Appends one frame; frames must come in order. `fills` are the frame's boxes from its
    /// tracks (`tracking.fill_gaps`), numbered after its instances. Returns the frame's rows
    /// of `frames.parquet` and `boxes.parquet` (before [`DatasetWriter::refine_boxes`]).
    #[allow(clippy::too_many_arguments)]
    pub fn write_frame(
        &mut self,
        frame: u32,
        cloud: &Cloud,
        labels: &FrameLabels,
        tracks: &FrameTracks,
        fills: &[Fill],
        class_names: &[String],
        camera_names: &[String],
    ) -> Result<(FrameRow, Vec<BoxRow>), DatasetError> {
        let n = cloud.len();
        let perr = |source| DatasetError::Arrow {
            file: "points.parquet",
            source,
        };
        // Only a frame with fills pays for a copy of its instances.
        let (filled_ids, filled) = if fills.is_empty() {
            (None, Vec::new())
        } else {
            let mut ids = labels.instance.clone();
            ids.resize(n, 0);
            let taken = label_fills(&cloud.xyz, &mut ids, fills);
            (Some(ids), taken)
        };
        let ids: &[u32] = filled_ids.as_deref().unwrap_or(&labels.instance);
        let batch =
            points_batch(frame, cloud, ids, labels, tracks, fills, class_names).map_err(perr)?;
        if let Some(w) = self.points.as_mut() {
            w.write(&batch).map_err(|source| DatasetError::Parquet {
                file: "points.parquet",
                source,
            })?;
        }
        let first_box = self.boxes.len();
        for (k, inst) in labels.instances.iter().enumerate() {
            let b = &inst.box3d;
            self.boxes.push(BoxRow {
                frame,
                instance: inst.id,
                label: class_names[inst.class_id].clone(),
                score: inst.score,
                xyz: b.center,
                lwh: [b.length, b.width, b.height],
                yaw: b.yaw,
                num_points: inst.num_points,
                camera: camera_names[inst.camera].clone(),
                bbox: inst.bbox2d,
                track: tracks.track.get(k).copied().unwrap_or(0),
                velocity: tracks.velocity.get(k).copied().flatten(),
                quality: 0.0,
                flags: String::new(),
                evidence: inst.evidence,
                source: Source::Detector,
                review: None,
            });
            if let Some(b) = self.boxes.last_mut() {
                b.assess();
            }
        }
        for (f, pts) in fills.iter().zip(&filled) {
            self.boxes.push(fill_row(f, pts));
        }
        for c in &labels.candidates {
            let d = &c.detection;
            self.candidates.push(CandidateRow {
                frame,
                camera: camera_names[c.camera].clone(),
                label: class_names
                    .get(d.class_id)
                    .cloned()
                    .unwrap_or_else(|| d.class_id.to_string()),
                score: d.score,
                bbox: d.bbox,
                fate: c.fate.as_str().to_string(),
                reason: c.fate.reason().map(|r| r.as_str().to_string()),
                instance: (c.instance > 0).then_some(c.instance),
                num_in_box: c.num_in_box,
                num_points: c.num_points,
            });
        }
        let row = FrameRow {
            frame,
            stamp_ns: cloud.stamp_ns,
            num_points: n as u32,
            num_labelled: labels.num_labelled + filled.iter().map(|p| p.len() as u32).sum::<u32>(),
            num_removed: labels.num_removed,
            segment: tracks.segment,
            pose: pose_row(&tracks.pose),
        };
        self.frames.push(row);
        Ok((row, self.boxes[first_box..].to_vec()))
    }

    /// Replaces the boxes of tracks refined from all their sweeps ([`crate::track`]).
    pub fn refine_boxes(&mut self, refined: &HashMap<(u32, u32), Refined>) {
        refine_boxes(&mut self.boxes, refined);
    }

    /// Appends rows of `points.parquet` as they are (assembling a split run's parts).
    pub fn write_points(&mut self, batch: &RecordBatch) -> Result<(), DatasetError> {
        if let Some(w) = self.points.as_mut() {
            w.write(batch).map_err(|source| DatasetError::Parquet {
                file: "points.parquet",
                source,
            })?;
        }
        Ok(())
    }

    /// Appends rows of `frames.parquet`, `boxes.parquet` and `candidates.parquet`, in frame
    /// order.
    pub fn push_rows(
        &mut self,
        frames: Vec<FrameRow>,
        boxes: Vec<BoxRow>,
        candidates: Vec<CandidateRow>,
    ) {
        self.frames.extend(frames);
        self.boxes.extend(boxes);
        self.candidates.extend(candidates);
    }

    /// One more file of the dataset, written beside the tables by `finish`.
    pub fn add_file(&mut self, name: &str, data: Vec<u8>) {
        self.extra.push((name.to_string(), data));
    }

    fn write_table(&self, name: &'static str, batch: RecordBatch) -> Result<(), DatasetError> {
        let dir = self
            .tmp
            .as_ref()
            .map(|t| t.path().to_path_buf())
            .unwrap_or_default();
        let file = File::create(dir.join(name)).map_err(|e| out_err(&dir, e))?;
        let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props(&self.metadata)))
            .map_err(|source| DatasetError::Parquet { file: name, source })?;
        w.write(&batch)
            .map_err(|source| DatasetError::Parquet { file: name, source })?;
        w.close()
            .map_err(|source| DatasetError::Parquet { file: name, source })?;
        Ok(())
    }

    /// Writes the remaining tables and `summary.json`, then moves the dataset into place.
    pub fn finish(mut self, summary: &serde_json::Value) -> Result<PathBuf, DatasetError> {
        if let Some(w) = self.points.take() {
            w.close().map_err(|source| DatasetError::Parquet {
                file: "points.parquet",
                source,
            })?;
        }
        let boxes = boxes_batch(&self.boxes)?;
        self.write_table("boxes.parquet", boxes)?;
        let f = &self.frames;
        let pose = |k: usize| -> ArrayRef {
            Arc::new(Float64Array::from_iter_values(f.iter().map(|r| r.pose[k])))
        };
        let frames = RecordBatch::try_new(
            frames_schema(),
            vec![
                Arc::new(UInt32Array::from_iter_values(f.iter().map(|r| r.frame))),
                Arc::new(Int64Array::from_iter_values(f.iter().map(|r| r.stamp_ns))),
                Arc::new(UInt32Array::from_iter_values(
                    f.iter().map(|r| r.num_points),
                )),
                Arc::new(UInt32Array::from_iter_values(
                    f.iter().map(|r| r.num_labelled),
                )),
                Arc::new(UInt32Array::from_iter_values(
                    f.iter().map(|r| r.num_removed),
                )),
                Arc::new(UInt32Array::from_iter_values(f.iter().map(|r| r.segment))),
                pose(0),
                pose(1),
                pose(2),
                pose(3),
                pose(4),
                pose(5),
                pose(6),
            ],
        )
        .map_err(|source| DatasetError::Arrow {
            file: "frames.parquet",
            source,
        })?;
        self.write_table("frames.parquet", frames)?;
        let c = &self.candidates;
        let f32col = |f: &dyn Fn(&CandidateRow) -> f32| -> ArrayRef {
            Arc::new(Float32Array::from_iter_values(c.iter().map(f)))
        };
        let strcol = |f: &dyn Fn(&CandidateRow) -> Option<&str>| -> ArrayRef {
            Arc::new(c.iter().map(f).collect::<StringArray>())
        };
        let candidates = RecordBatch::try_new(
            candidates_schema(),
            vec![
                Arc::new(UInt32Array::from_iter_values(c.iter().map(|r| r.frame))),
                strcol(&|r| Some(r.camera.as_str())),
                strcol(&|r| Some(r.label.as_str())),
                f32col(&|r| r.score),
                f32col(&|r| r.bbox[0]),
                f32col(&|r| r.bbox[1]),
                f32col(&|r| r.bbox[2]),
                f32col(&|r| r.bbox[3]),
                strcol(&|r| Some(r.fate.as_str())),
                strcol(&|r| r.reason.as_deref()),
                Arc::new(c.iter().map(|r| r.instance).collect::<UInt32Array>()),
                Arc::new(UInt32Array::from_iter_values(
                    c.iter().map(|r| r.num_in_box),
                )),
                Arc::new(UInt32Array::from_iter_values(
                    c.iter().map(|r| r.num_points),
                )),
            ],
        )
        .map_err(|source| DatasetError::Arrow {
            file: "candidates.parquet",
            source,
        })?;
        self.write_table("candidates.parquet", candidates)?;

        let tmp = self.tmp.take().expect("finish runs once");
        let text = serde_json::to_string_pretty(summary).map_err(|e| out_err(tmp.path(), e))?;
        std::fs::write(tmp.path().join("summary.json"), text + "\n")
            .map_err(|e| out_err(tmp.path(), e))?;
        for (name, data) in &self.extra {
            std::fs::write(tmp.path().join(name), data).map_err(|e| out_err(tmp.path(), e))?;
        }
        let names = [
            "points.parquet",
            "boxes.parquet",
            "frames.parquet",
            "candidates.parquet",
            "summary.json",
        ];
        for name in names
            .into_iter()
            .chain(self.extra.iter().map(|(n, _)| n.as_str()))
        {
            File::open(tmp.path().join(name))
                .and_then(|f| f.sync_all())
                .map_err(|e| out_err(tmp.path(), e))?;
        }
        // The files' names too: a power cut after the rename must not leave the dataset's
        // directory without them.
        sync_dir(tmp.path()).map_err(|e| out_err(tmp.path(), e))?;
        // Move the old dataset aside first, so a failed rename leaves it intact.
        let mut old = None;
        if self.out.exists() {
            let parent = tmp
                .path()
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_default();
            let aside = tempfile::Builder::new()
                .prefix(".lidarlabel-old-")
                .tempdir_in(&parent)
                .map_err(|e| out_err(&parent, e))?;
            let aside_path = aside.path().join("old");
            std::fs::rename(&self.out, &aside_path).map_err(|e| out_err(&self.out, e))?;
            debug_assert!(
                self.overwrite
                    || std::fs::read_dir(&aside_path)
                        .map(|mut d| d.next().is_none())
                        .unwrap_or(true)
            );
            old = Some(aside);
        }
        let tmp_path = tmp.keep();
        if let Err(e) = std::fs::rename(&tmp_path, &self.out) {
            let _ = std::fs::remove_dir_all(&tmp_path);
            if let Some(old) = &old {
                let _ = std::fs::rename(old.path().join("old"), &self.out);
            }
            return Err(out_err(&self.out, e));
        }
        // The rename itself is durable only once the directory holding it is flushed.
        let parent = match self.out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        sync_dir(&parent).map_err(|e| out_err(&parent, e))?;
        drop(old);
        Ok(self.out.clone())
    }
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}
