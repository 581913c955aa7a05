//! A part of a split run (`crate::run::split`), as data: what a part reads (its window of the
//! bag and the context messages from outside it) and what it records beside its dataset
//! (`part.json`). Here, below the run, so that planning a part's window needs nothing of the
//! run that labels it.

use serde::{Deserialize, Serialize};

/// The most parts one bag is cut into.
pub const MAX_PARTS: usize = 64;

/// A message every part reads before its window (stored with the part, CDR).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContextMessage {
    pub topic: String,
    pub type_name: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// One part of a split run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Part {
    pub index: u32,
    pub count: u32,
    /// The number of the part's first frame: sweeps of the bag before its window.
    pub frame_offset: u32,
    /// Log times of the part's sweeps, inclusive.
    pub clouds: (u64, u64),
    /// Log times of the images the part reads, inclusive: its sweeps' ± the pairing margin,
    /// and up to the next part's, so that the parts together read every image of the bag.
    pub images: (u64, u64),
    pub context: Vec<ContextMessage>,
    /// Which cut of the job this part is of (a retried job is cut again): set by the caller,
    /// so that the files of parts of different cuts never share a name.
    #[serde(default)]
    pub cut: u64,
}

/// What a part records beside its dataset (`part.json`), for `crate::run::split::assemble`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartRecord {
    pub index: u32,
    pub count: u32,
    pub frame_offset: u32,
    pub tolerance_ns: i64,
    pub cameras: Vec<PartCamera>,
    pub frames: Vec<PartFrame>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartCamera {
    pub topic: String,
    pub time_offset_ns: i64,
    /// (log time, header stamp) of every image the part read.
    pub seen: Vec<(u64, i64)>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartFrame {
    pub frame: u32,
    pub stamp_ns: i64,
    /// Per camera, (log time, header stamp) of the paired image.
    pub images: Vec<Option<(u64, i64)>>,
    pub cameras: Vec<String>,
    pub decode_ms: f64,
    pub detect_ms: f64,
    pub fuse_ms: f64,
}

pub const PART_RECORD: &str = "part.json";
