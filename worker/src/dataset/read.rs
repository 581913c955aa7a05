//! The reader of our own datasets, beside their writer: the split assembly, the exports and
//! the frame view read `frames`, `boxes` and `candidates` here, and the frame view's points
//! go through [`column`], so a column changes in one place. `eval` keeps a reader of its own
//! on purpose: it scores any producer's dataset by the contract (utf8 or large_utf8, columns
//! by name), not by what this writer happens to write.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, BooleanArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
    UInt32Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::{BoxRow, CandidateRow, FrameRow, Review, Source};

/// A table of a dataset that cannot be read as the writer wrote it.
#[derive(Debug, thiserror::Error)]
#[error("reading {path}: {message}")]
pub struct ReadError {
    pub path: PathBuf,
    pub message: String,
}

fn read_err(path: &Path, e: impl std::fmt::Display) -> ReadError {
    ReadError {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Every row of a table of the dataset in `dir`, batch by batch.
pub fn batches(dir: &Path, name: &str) -> Result<Vec<RecordBatch>, ReadError> {
    let path = dir.join(name);
    let file = File::open(&path).map_err(|e| read_err(&path, e))?;
    ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| read_err(&path, e))?
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| read_err(&path, e))
}

/// Column `name` of `b` as its Arrow type `T`, or why not.
pub fn column<'a, T: 'static>(
    b: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'a T, ReadError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| read_err(path, format!("no column {name} of the expected type")))
}

/// Column `name` of `b` where the dataset has it (a column later versions added), or why its
/// type is wrong.
fn optional<'a, T: 'static>(
    b: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<Option<&'a T>, ReadError> {
    match b.column_by_name(name) {
        None => Ok(None),
        Some(_) => column(b, name, path).map(Some),
    }
}

/// `frames.parquet`, in file order.
pub fn read_frames(dir: &Path) -> Result<Vec<FrameRow>, ReadError> {
    let path = dir.join("frames.parquet");
    let mut out = Vec::new();
    for b in batches(dir, "frames.parquet")? {
        let frame = column::<UInt32Array>(&b, "frame", &path)?;
        let stamp = column::<Int64Array>(&b, "stamp_ns", &path)?;
        let np = column::<UInt32Array>(&b, "num_points", &path)?;
        let nl = column::<UInt32Array>(&b, "num_labelled", &path)?;
        let nr = column::<UInt32Array>(&b, "num_removed", &path)?;
        // Datasets from before tracks have no segments: every sweep is its own.
        let segment = optional::<UInt32Array>(&b, "segment", &path)?;
        let pose = [
            "pose_x", "pose_y", "pose_z", "pose_qx", "pose_qy", "pose_qz", "pose_qw",
        ]
        .into_iter()
        .map(|n| optional::<Float64Array>(&b, n, &path))
        .collect::<Result<Option<Vec<_>>, _>>()?;
        for i in 0..b.num_rows() {
            out.push(FrameRow {
                frame: frame.value(i),
                stamp_ns: stamp.value(i),
                num_points: np.value(i),
                num_labelled: nl.value(i),
                num_removed: nr.value(i),
                segment: segment.map_or(frame.value(i), |s| s.value(i)),
                pose: match &pose {
                    Some(p) => std::array::from_fn(|k| p[k].value(i)),
                    None => [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                },
            });
        }
    }
    Ok(out)
}

/// `boxes.parquet`, in file order.
pub fn read_boxes(dir: &Path) -> Result<Vec<BoxRow>, ReadError> {
    let path = dir.join("boxes.parquet");
    let mut out = Vec::new();
    for b in batches(dir, "boxes.parquet")? {
        let u = |n| column::<UInt32Array>(&b, n, &path);
        let f = |n| column::<Float32Array>(&b, n, &path);
        let s = |n| column::<StringArray>(&b, n, &path);
        let (frame, instance, num_points) = (u("frame")?, u("instance")?, u("num_points")?);
        let (label, camera) = (s("label")?, s("camera")?);
        let source = optional::<StringArray>(&b, "source", &path)?;
        let review = optional::<StringArray>(&b, "review", &path)?;
        let fs: Vec<&Float32Array> = [
            "score", "x", "y", "z", "length", "width", "height", "yaw", "x1", "y1", "x2", "y2",
        ]
        .into_iter()
        .map(f)
        .collect::<Result<_, _>>()?;
        let track = optional::<UInt32Array>(&b, "track", &path)?;
        let (vx, vy) = (
            optional::<Float32Array>(&b, "vx", &path)?,
            optional::<Float32Array>(&b, "vy", &path)?,
        );
        let quality = optional::<Float32Array>(&b, "quality", &path)?;
        let flags = optional::<StringArray>(&b, "flags", &path)?;
        let (iou_2d, ground_z, cover_l, cover_w) = (
            optional::<Float32Array>(&b, "iou_2d", &path)?,
            optional::<Float32Array>(&b, "ground_z", &path)?,
            optional::<Float32Array>(&b, "cover_length", &path)?,
            optional::<Float32Array>(&b, "cover_width", &path)?,
        );
        let (truncated, occluded) = (
            optional::<BooleanArray>(&b, "truncated", &path)?,
            optional::<BooleanArray>(&b, "occluded", &path)?,
        );
        let opt =
            |c: Option<&Float32Array>, i: usize| c.filter(|c| c.is_valid(i)).map(|c| c.value(i));
        for i in 0..b.num_rows() {
            let v = |k: usize| fs[k].value(i);
            // A person's box has no 2D box: NaN, never a plausible pixel.
            let px = |k: usize| if fs[k].is_valid(i) { v(k) } else { f32::NAN };
            out.push(BoxRow {
                frame: frame.value(i),
                instance: instance.value(i),
                label: label.value(i).to_string(),
                score: v(0),
                xyz: [v(1), v(2), v(3)],
                lwh: [v(4), v(5), v(6)],
                yaw: v(7),
                num_points: num_points.value(i),
                camera: if camera.is_valid(i) {
                    camera.value(i).to_string()
                } else {
                    String::new()
                },
                bbox: [px(8), px(9), px(10), px(11)],
                // Before tracks every box was its own object.
                track: track.map_or(0, |t| t.value(i)),
                velocity: match (vx, vy) {
                    (Some(x), Some(y)) if x.is_valid(i) && y.is_valid(i) => {
                        Some([x.value(i), y.value(i)])
                    }
                    _ => None,
                },
                quality: 0.0,
                flags: String::new(),
                evidence: crate::fusion::quality::Evidence {
                    iou_2d: opt(iou_2d, i),
                    ground_z: opt(ground_z, i),
                    cover: [
                        opt(cover_l, i).unwrap_or(0.0),
                        opt(cover_w, i).unwrap_or(0.0),
                    ],
                    truncated: truncated.is_some_and(|c| c.value(i)),
                    occluded: occluded.is_some_and(|c| c.value(i)),
                },
                // Datasets from before review hold only the pipeline's boxes.
                source: match source.filter(|c| c.is_valid(i)).map(|c| c.value(i)) {
                    Some("review") => Source::Review,
                    Some("track") => Source::Track,
                    _ => Source::Detector,
                },
                review: match review.filter(|c| c.is_valid(i)).map(|c| c.value(i)) {
                    Some("accepted") => Some(Review::Accepted),
                    Some("changed") => Some(Review::Changed),
                    Some("added") => Some(Review::Added),
                    _ => None,
                },
            });
            let row = out.last_mut().expect("just pushed");
            match (quality, flags) {
                (Some(q), Some(f)) => {
                    row.quality = q.value(i);
                    row.flags = f.value(i).to_string();
                }
                // A dataset from before quality scores: judged on what it has.
                _ => row.assess(),
            }
        }
    }
    Ok(out)
}

/// `candidates.parquet`, in file order.
pub fn read_candidates(dir: &Path) -> Result<Vec<CandidateRow>, ReadError> {
    let path = dir.join("candidates.parquet");
    let mut out = Vec::new();
    for b in batches(dir, "candidates.parquet")? {
        let u = |n| column::<UInt32Array>(&b, n, &path);
        let f = |n| column::<Float32Array>(&b, n, &path);
        let s = |n| column::<StringArray>(&b, n, &path);
        let (frame, instance, num_in_box, num_points) = (
            u("frame")?,
            u("instance")?,
            u("num_in_box")?,
            u("num_points")?,
        );
        let (camera, label, fate, reason) = (s("camera")?, s("label")?, s("fate")?, s("reason")?);
        let (score, x1, y1, x2, y2) = (f("score")?, f("x1")?, f("y1")?, f("x2")?, f("y2")?);
        for i in 0..b.num_rows() {
            out.push(CandidateRow {
                frame: frame.value(i),
                camera: camera.value(i).to_string(),
                label: label.value(i).to_string(),
                score: score.value(i),
                bbox: [x1.value(i), y1.value(i), x2.value(i), y2.value(i)],
                fate: fate.value(i).to_string(),
                reason: reason.is_valid(i).then(|| reason.value(i).to_string()),
                instance: instance.is_valid(i).then(|| instance.value(i)),
                num_in_box: num_in_box.value(i),
                num_points: num_points.value(i),
            });
        }
    }
    Ok(out)
}
