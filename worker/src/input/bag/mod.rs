//! Bag access: a rosbag2 directory (metadata.yaml + MCAP or SQLite3 files, possibly split over
//! several), a bare `.mcap`, `.db3` or ROS 1 `.bag`, or a directory of such files. Formats are
//! recognised by their content (magic bytes), never by file names.
//!
//! MCAP and ROS 1 files are memory-mapped, so the resident memory is bounded by the chunks
//! being decoded, not by the bag. MCAP: with a summary section messages come in log-time order
//! through the chunk index; without one (an unindexed or streamed file) in file order. ROS 1:
//! see [`crate::input::ros1`]; SQLite3: see [`crate::input::db3`].
//!
//! Every message reaches the rest of the crate as the same types: ROS 1 messages of the types
//! the pipeline reads (PointCloud2, Image, CompressedImage, CameraInfo, TFMessage) are
//! re-encoded as CDR here and named as in ROS 2 (`sensor_msgs/msg/PointCloud2`); other ROS 1
//! messages keep their ROS 1 type name and payload, marked [`Wire::Ros1`] in
//! [`MessageRef::wire`], for [`crate::input::msgs::decode_wire`].

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::Mmap;

use crate::input::msgs::{self, DecodeError};
pub use crate::input::wire::Wire;
use crate::input::{db3, ros1};

mod mcap_file;
mod ranges;

use self::mcap_file::{linear_messages, mcap_type_name, plain_summary, read_mcap};
use self::ranges::first_bound;
pub use self::ranges::{mcap_chunk_records, mcap_split_records, mcap_window_records};

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("cannot open bag {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path} is not a bag: expected MCAP, ROS 1 bag 2.0 or SQLite3 (rosbag2) content, or a \
         directory of them (with or without metadata.yaml)"
    )]
    NotABag { path: PathBuf },
    #[error("cannot read rosbag2 metadata {path}: {message}")]
    Metadata { path: PathBuf, message: String },
    #[error("bag storage '{0}' is not supported (supported: mcap, sqlite3)")]
    UnsupportedStorage(String),
    #[error("{path} is not a valid ROS 1 bag: {message}")]
    Ros1 { path: PathBuf, message: String },
    #[error("{path} is not a readable rosbag2 SQLite3 file: {message}")]
    Sqlite { path: PathBuf, message: String },
    #[error("{topic}: {source}")]
    Transcode {
        topic: String,
        #[source]
        source: DecodeError,
    },
    #[error("{path} is not a valid MCAP file: {message}")]
    McapSummary { path: PathBuf, message: String },
    /// An MCAP file without its closing magic: cut off (an upload or a copy interrupted, a
    /// recorder that never closed the file).
    #[error("{path} is truncated: {message}")]
    McapTruncated { path: PathBuf, message: String },
    #[error("{path} is not a valid MCAP file: {source}")]
    Mcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error("topic {topic} uses message encoding '{encoding}'; only ROS 2 'cdr' is supported")]
    Encoding { topic: String, encoding: String },
}

/// A topic of the bag with its message type and count.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct TopicInfo {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub count: u64,
}

/// One message, borrowed for the duration of a read callback.
pub struct MessageRef<'a> {
    pub topic: &'a str,
    pub type_name: &'a str,
    pub log_time: u64,
    pub data: &'a [u8],
    /// How `data` is serialized: CDR for every type the pipeline reads, whatever the bag.
    pub wire: Wire,
}

/// What a file is, from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Mcap,
    Ros1,
    Sqlite3,
}

impl FileKind {
    /// Recognises a bag file by its magic bytes.
    pub fn sniff(head: &[u8]) -> Option<FileKind> {
        if head.starts_with(mcap::MAGIC) {
            Some(FileKind::Mcap)
        } else if head.starts_with(ros1::MAGIC) {
            Some(FileKind::Ros1)
        } else if head.starts_with(db3::MAGIC) {
            Some(FileKind::Sqlite3)
        } else {
            None
        }
    }

    /// The kind of the file at `path`, `None` for anything else (or a file too short).
    pub fn of(path: &Path) -> std::io::Result<Option<FileKind>> {
        use std::io::Read;
        let mut head = [0u8; 16];
        let mut f = std::fs::File::open(path)?;
        let mut n = 0;
        while n < head.len() {
            let k = f.read(&mut head[n..])?;
            if k == 0 {
                break;
            }
            n += k;
        }
        Ok(FileKind::sniff(&head[..n]))
    }
}

struct McapFile {
    map: Mmap,
    summary: Option<mcap::Summary>,
}

enum Storage {
    Mcap(McapFile),
    Ros1(ros1::Ros1Bag),
    Db3(db3::Db3),
}

struct BagFile {
    path: PathBuf,
    storage: Storage,
}

/// An opened bag.
pub struct Bag {
    path: PathBuf,
    files: Vec<BagFile>,
    /// rosbag2 `custom_data` (e.g. `kitti_frame_ids`); empty for a bare .mcap.
    pub custom_data: BTreeMap<String, String>,
}

#[derive(serde::Deserialize)]
struct Rosbag2Metadata {
    rosbag2_bagfile_information: Rosbag2Info,
}

#[derive(serde::Deserialize)]
struct Rosbag2Info {
    #[serde(default)]
    storage_identifier: String,
    #[serde(default)]
    relative_file_paths: Vec<String>,
    #[serde(default)]
    custom_data: Option<BTreeMap<String, String>>,
}

pub(super) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BagError + '_ {
    move |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Bag {
    pub fn open(path: &Path) -> Result<Bag, BagError> {
        let meta = std::fs::metadata(path).map_err(io_err(path))?;
        let (files, custom_data) = if meta.is_dir() {
            let md_path = path.join("metadata.yaml");
            if md_path.exists() {
                let text = std::fs::read_to_string(&md_path).map_err(io_err(&md_path))?;
                let md: Rosbag2Metadata =
                    serde_yaml::from_str(&text).map_err(|e| BagError::Metadata {
                        path: md_path.clone(),
                        message: e.to_string(),
                    })?;
                let info = md.rosbag2_bagfile_information;
                let ext = match info.storage_identifier.as_str() {
                    "" | "mcap" => "mcap",
                    "sqlite3" => "db3",
                    other => return Err(BagError::UnsupportedStorage(other.to_string())),
                };
                if info.relative_file_paths.is_empty() {
                    return Err(BagError::Metadata {
                        path: md_path,
                        message: "relative_file_paths is empty".into(),
                    });
                }
                let mut files = Vec::with_capacity(info.relative_file_paths.len());
                for rel in &info.relative_file_paths {
                    let rp = Path::new(rel);
                    if rp.is_absolute()
                        || rp
                            .components()
                            .any(|c| matches!(c, std::path::Component::ParentDir))
                    {
                        return Err(BagError::Metadata {
                            path: md_path,
                            message: format!("relative_file_paths entry '{rel}' leaves the bag"),
                        });
                    }
                    let p = path.join(rp);
                    // Early rosbag2 versions listed the files without their extension.
                    let with_ext = p.with_extension(ext);
                    files.push(if !p.exists() && with_ext.exists() {
                        with_ext
                    } else {
                        p
                    });
                }
                (files, info.custom_data.unwrap_or_default())
            } else {
                // A directory of bag files without metadata: those whose content is a bag, in
                // name order.
                let mut files = Vec::new();
                for e in std::fs::read_dir(path).map_err(io_err(path))? {
                    let p = e.map_err(io_err(path))?.path();
                    if p.is_file() && FileKind::of(&p).map_err(io_err(&p))?.is_some() {
                        files.push(p);
                    }
                }
                files.sort();
                if files.is_empty() {
                    return Err(BagError::NotABag {
                        path: path.to_path_buf(),
                    });
                }
                (files, BTreeMap::new())
            }
        } else {
            (vec![path.to_path_buf()], BTreeMap::new())
        };

        let mut out = Vec::with_capacity(files.len());
        for f in files {
            let storage = match FileKind::of(&f).map_err(io_err(&f))? {
                None => return Err(BagError::NotABag { path: f }),
                Some(FileKind::Ros1) => Storage::Ros1(ros1::Ros1Bag::open(&f)?),
                Some(FileKind::Sqlite3) => Storage::Db3(db3::Db3::open(&f)?),
                Some(FileKind::Mcap) => {
                    let file = std::fs::File::open(&f).map_err(io_err(&f))?;
                    // SAFETY: the map is read-only; a bag changed under us can give wrong
                    // bytes, which the MCAP reader treats as corrupt input (CRCs, bounds),
                    // not UB in our code.
                    let map = unsafe { Mmap::map(&file) }.map_err(io_err(&f))?;
                    if let Some(message) = mcap_file::cut_off(&map) {
                        return Err(BagError::McapTruncated { path: f, message });
                    }
                    plain_summary(&map).map_err(|message| BagError::McapSummary {
                        path: f.clone(),
                        message,
                    })?;
                    let summary = mcap::Summary::read(&map).map_err(|source| BagError::Mcap {
                        path: f.clone(),
                        source,
                    })?;
                    Storage::Mcap(McapFile { map, summary })
                }
            };
            out.push(BagFile { path: f, storage });
        }
        Ok(Bag {
            path: path.to_path_buf(),
            files: out,
            custom_data,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The schema (name, encoding, data) and message encoding of a topic: an MCAP file's own,
    /// else for the types the pipeline reads (which every backend hands out as CDR) their
    /// ROS 2 definition.
    pub fn schema_of(&self, topic: &str) -> Option<(String, String, Vec<u8>, String)> {
        let known = |type_name: String| {
            let def = msgs::ros2_definition(&type_name)?;
            Some((
                type_name,
                "ros2msg".to_string(),
                def.as_bytes().to_vec(),
                "cdr".to_string(),
            ))
        };
        for f in &self.files {
            match &f.storage {
                Storage::Mcap(m) => {
                    if let Some(s) = &m.summary {
                        if let Some(c) = s.channels.values().find(|c| c.topic == topic) {
                            let sc = c.schema.as_ref()?;
                            if c.message_encoding == "ros1" {
                                return known(msgs::ros2_type_name(&sc.name));
                            }
                            return Some((
                                sc.name.clone(),
                                sc.encoding.clone(),
                                sc.data.to_vec(),
                                c.message_encoding.clone(),
                            ));
                        }
                    }
                }
                Storage::Ros1(b) => {
                    if let Some(c) = b.connection_of(topic) {
                        return known(msgs::ros2_type_name(&c.ros1_type));
                    }
                }
                Storage::Db3(d) => {
                    if let Some(t) = d.topic_named(topic) {
                        return known(t.type_name.clone());
                    }
                }
            }
        }
        None
    }

    /// Log times of the first and the last message, ns, from the files' summaries (MCAP),
    /// indexes (ROS 1) or tables (SQLite3).
    pub fn time_range(&self) -> Option<(u64, u64)> {
        let mut range: Option<(u64, u64)> = None;
        for f in &self.files {
            let r = match &f.storage {
                Storage::Mcap(m) => {
                    let s = m.summary.as_ref()?.stats.as_ref()?;
                    if s.message_count == 0 {
                        continue;
                    }
                    Some((s.message_start_time, s.message_end_time))
                }
                Storage::Ros1(b) => b.time_range(),
                Storage::Db3(d) => d.time_range(),
            };
            let Some((a, b)) = r else { continue };
            range = Some(match range {
                None => (a, b),
                Some((x, y)) => (x.min(a), y.max(b)),
            });
        }
        range
    }

    /// Log times of every message of `topic`, ascending, from the MCAP message indexes alone
    /// (no chunk is read). `None` unless every file is an MCAP with a chunk index.
    pub fn indexed_log_times(&self, topic: &str) -> Result<Option<Vec<u64>>, BagError> {
        use mcap::records::{op, Record};
        let mut out = Vec::new();
        for f in &self.files {
            let Storage::Mcap(m) = &f.storage else {
                return Ok(None);
            };
            let Some(s) = m.summary.as_ref().filter(|s| !s.chunk_indexes.is_empty()) else {
                return Ok(None);
            };
            let bad = |message: String| BagError::McapSummary {
                path: f.path.clone(),
                message,
            };
            for c in s.channels.values().filter(|c| c.topic == topic) {
                for chunk in &s.chunk_indexes {
                    let Some(&at) = chunk.message_index_offsets.get(&c.id) else {
                        continue;
                    };
                    let head = at
                        .checked_add(9)
                        .filter(|&e| e <= m.map.len() as u64)
                        .ok_or_else(|| bad(format!("message index at {at} is past the end")))?;
                    let at = at as usize;
                    if m.map[at] != op::MESSAGE_INDEX {
                        return Err(bad(format!("no message index at {at}")));
                    }
                    let len = u64::from_le_bytes(m.map[at + 1..at + 9].try_into().expect("8"));
                    let end = head
                        .checked_add(len)
                        .filter(|&e| e <= m.map.len() as u64)
                        .ok_or_else(|| bad(format!("message index at {at} runs past the end")))?;
                    let body = &m.map[head as usize..end as usize];
                    match mcap::parse_record(op::MESSAGE_INDEX, body) {
                        Ok(Record::MessageIndex(ix)) => {
                            out.extend(ix.records.iter().map(|e| e.log_time))
                        }
                        Ok(_) => return Err(bad(format!("no message index at {at}"))),
                        Err(source) => {
                            return Err(BagError::Mcap {
                                path: f.path.clone(),
                                source,
                            })
                        }
                    }
                }
            }
        }
        out.sort_unstable();
        Ok(Some(out))
    }

    /// Whether the bag is one MCAP file whose summary indexes every message: a chunk index
    /// with message index offsets in every chunk, and statistics. Only such a bag is cut into
    /// parts from its index alone.
    pub fn is_indexed_mcap(&self) -> bool {
        let [f] = self.files.as_slice() else {
            return false;
        };
        let Storage::Mcap(m) = &f.storage else {
            return false;
        };
        m.summary.as_ref().is_some_and(|s| {
            s.stats.is_some()
                && !s.chunk_indexes.is_empty()
                && s.chunk_indexes
                    .iter()
                    .all(|c| !c.message_index_offsets.is_empty())
        })
    }

    /// A log time at or after the first message of `topic` in a bag of one MCAP file with a
    /// chunk index (`u64::MAX` otherwise): reading up to it is enough to see that message.
    pub fn first_message_bound(&self, topic: &str) -> u64 {
        let [f] = self.files.as_slice() else {
            return u64::MAX;
        };
        let Storage::Mcap(m) = &f.storage else {
            return u64::MAX;
        };
        let Some(s) = m.summary.as_ref() else {
            return u64::MAX;
        };
        s.channels
            .values()
            .filter(|c| c.topic == topic)
            .filter_map(|c| first_bound(s, c.id))
            .min()
            .unwrap_or(u64::MAX)
    }

    /// Topics with their types and message counts, in name order.
    pub fn topics(&self) -> Result<Vec<TopicInfo>, BagError> {
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let mut add = |name: &str, type_name: String, n: u64| {
            let t = topics.entry(name.to_string()).or_insert_with(|| TopicInfo {
                name: name.to_string(),
                type_name,
                count: 0,
            });
            // Counts come from the file's statistics: a hostile one may sum past u64.
            t.count = t.count.saturating_add(n);
        };
        for f in &self.files {
            let m = match &f.storage {
                Storage::Mcap(m) => m,
                Storage::Ros1(b) => {
                    for (topic, ros1_type, n) in b.topics() {
                        add(&topic, ros1_type_name(&ros1_type), n);
                    }
                    continue;
                }
                Storage::Db3(d) => {
                    for (t, n) in d.topics()? {
                        add(&t.name, t.type_name, n);
                    }
                    continue;
                }
            };
            let counted = m.summary.as_ref().and_then(|s| {
                let stats = s.stats.as_ref()?;
                Some(
                    s.channels
                        .values()
                        .map(|c| {
                            let n = stats
                                .channel_message_counts
                                .get(&c.id)
                                .copied()
                                .unwrap_or(0);
                            (c.clone(), n)
                        })
                        .collect::<Vec<_>>(),
                )
            });
            let counted = match counted {
                Some(c) => c,
                None => {
                    let mut by_id: HashMap<u16, (Arc<mcap::Channel<'static>>, u64)> =
                        HashMap::new();
                    linear_messages::<BagError>(&f.path, &m.map, |c, _, _| {
                        by_id.entry(c.id).or_insert((c.clone(), 0)).1 += 1;
                        Ok(())
                    })?;
                    by_id.into_values().collect()
                }
            };
            for (c, n) in counted {
                add(&c.topic, mcap_type_name(&c), n);
            }
        }
        Ok(topics.into_values().collect())
    }

    /// Calls `f` for every message of `topics`, file by file, in log-time order within a file.
    pub fn read<E: From<BagError>>(
        &self,
        topics: &HashSet<String>,
        f: impl FnMut(MessageRef<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        self.read_window(topics, 0, u64::MAX, f)
    }

    /// As [`Bag::read`], only the messages with `first <= log_time <= last`; with a chunk
    /// index, chunks outside the window are not read at all.
    pub fn read_window<E: From<BagError>>(
        &self,
        topics: &HashSet<String>,
        first: u64,
        last: u64,
        mut f: impl FnMut(MessageRef<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        for file in &self.files {
            match &file.storage {
                Storage::Mcap(m) => read_mcap(&file.path, m, topics, first, last, &mut f)?,
                Storage::Ros1(b) => b.read(topics, first, last, |c, log_time, data| {
                    emit_ros1(&c.topic, &c.ros1_type, log_time, data, &mut f)
                })?,
                Storage::Db3(d) => d.read(topics, first, last, |t, log_time, data| {
                    if t.serialization_format != "cdr" {
                        return Err(BagError::Encoding {
                            topic: t.name.clone(),
                            encoding: t.serialization_format.clone(),
                        }
                        .into());
                    }
                    f(MessageRef {
                        topic: &t.name,
                        type_name: &t.type_name,
                        log_time,
                        data,
                        wire: Wire::Cdr,
                    })
                })?,
            }
        }
        Ok(())
    }
}

/// The name a ROS 1 type is handed out under: the ROS 2 name for the types that are
/// re-encoded as CDR, the ROS 1 name for the others (whose payload stays ROS 1).
pub(super) fn ros1_type_name(ros1_type: &str) -> String {
    let ros2 = msgs::ros2_type_name(ros1_type);
    if msgs::ros2_definition(&ros2).is_some() {
        ros2
    } else {
        ros1_type.to_string()
    }
}

/// Hands a ROS 1 message on: re-encoded as CDR for the types the pipeline reads, as it is
/// (with its ROS 1 type name) for the others.
pub(super) fn emit_ros1<E: From<BagError>>(
    topic: &str,
    ros1_type: &str,
    log_time: u64,
    data: &[u8],
    f: &mut impl FnMut(MessageRef<'_>) -> Result<(), E>,
) -> Result<(), E> {
    let ros2 = msgs::ros2_type_name(ros1_type);
    match msgs::ros1_to_cdr(&ros2, data) {
        Some(cdr) => {
            let cdr = cdr.map_err(|source| BagError::Transcode {
                topic: topic.to_string(),
                source,
            })?;
            f(MessageRef {
                topic,
                type_name: &ros2,
                log_time,
                data: &cdr,
                wire: Wire::Cdr,
            })
        }
        None => f(MessageRef {
            topic,
            type_name: ros1_type,
            log_time,
            data,
            wire: Wire::Ros1,
        }),
    }
}
