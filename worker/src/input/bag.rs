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

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use memmap2::Mmap;

use crate::input::msgs::{self, DecodeError};
pub use crate::input::wire::Wire;
use crate::input::{db3, ros1};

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

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BagError + '_ {
    move |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Every message of an MCAP file in file order, without its summary: what `mcap::MessageStream`
/// does, done here because mcap 0.26 panics on hostile input there: it reads the records
/// inside a chunk with no length limit, so a record declaring a length near 2^64 overflows its
/// arithmetic, and it parses every record, of which a short attachment slices out of bounds
/// (both found by `fuzz/bag`; `tests/regressions/bag/`). File records are read with the file's length as the
/// limit, a chunk's records with its decompressed length; a chunk's declared size is capped
/// at [`ros1::MAX_CHUNK`] before anything is allocated.
fn linear_messages<E: From<BagError>>(
    path: &Path,
    buf: &[u8],
    mut f: impl FnMut(&Arc<mcap::Channel<'static>>, u64, &[u8]) -> Result<(), E>,
) -> Result<(), E> {
    use mcap::records::Record;
    use std::borrow::Cow;
    let err = |source: mcap::McapError| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let mut schemas: HashMap<u16, Arc<mcap::Schema<'static>>> = HashMap::new();
    let mut channels: HashMap<u16, Arc<mcap::Channel<'static>>> = HashMap::new();
    let mut handle = |rec: Record<'_>| -> Result<(), E> {
        match rec {
            Record::Schema { header, data } => {
                schemas.insert(
                    header.id,
                    Arc::new(mcap::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: Cow::Owned(data.into_owned()),
                    }),
                );
            }
            Record::Channel(c) => {
                let schema =
                    match c.schema_id {
                        0 => None,
                        id => Some(schemas.get(&id).cloned().ok_or_else(|| {
                            err(mcap::McapError::UnknownSchema(c.topic.clone(), id))
                        })?),
                    };
                channels.insert(
                    c.id,
                    Arc::new(mcap::Channel {
                        id: c.id,
                        topic: c.topic,
                        schema,
                        message_encoding: c.message_encoding,
                        metadata: c.metadata,
                    }),
                );
            }
            Record::Message { header, data } => {
                let c = channels.get(&header.channel_id).ok_or_else(|| {
                    err(mcap::McapError::UnknownChannel(
                        header.sequence,
                        header.channel_id,
                    ))
                })?;
                f(c, header.log_time, &data)?;
            }
            _ => {}
        }
        Ok(())
    };
    use mcap::records::op;
    use mcap::sans_io::LinearReaderOptions;
    // Only the records read here are parsed: mcap's parser panics on some others (an
    // attachment shorter than its own header slices out of bounds; fuzz/bag again).
    let wanted = |opcode: u8| matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE);
    let file = LinearReaderOptions::default()
        .with_record_length_limit(buf.len())
        .with_emit_chunks(true);
    raw_records::<E>(path, buf, file, |opcode, body| {
        match opcode {
            op::CHUNK => {
                let Record::Chunk { header, data } =
                    mcap::parse_record(opcode, body).map_err(err)?
                else {
                    return Ok(true);
                };
                let raw = decompress_chunk(&header, &data).map_err(err)?;
                // A chunk inside a chunk is emitted whole (and skipped), never read as one.
                let inner = LinearReaderOptions::default()
                    .with_skip_start_magic(true)
                    .with_skip_end_magic(true)
                    .with_emit_chunks(true)
                    .with_record_length_limit(raw.len());
                raw_records::<E>(path, &raw, inner, |opcode, body| {
                    if wanted(opcode) {
                        handle(mcap::parse_record(opcode, body).map_err(err)?)?;
                    }
                    Ok(true)
                })?;
            }
            // The summary repeats schemas and channels; nothing after it is a message.
            op::DATA_END => return Ok(false),
            o if wanted(o) => handle(mcap::parse_record(opcode, body).map_err(err)?)?,
            _ => {}
        }
        Ok(true)
    })?;
    Ok(())
}

/// Checks that an MCAP's summary section holds only summary records, each within the section,
/// before `mcap::Summary::read` parses it: mcap 0.26 reads a chunk record found there as a
/// chunk and underflows its arithmetic on one whose record runs past the chunk (a panic, found
/// by `fuzz/bag`). Files without a footer or summary are left to mcap's own errors.
fn plain_summary(map: &[u8]) -> Result<(), String> {
    use mcap::records::op;
    const FOOTER: usize = 1 + 8 + 8 + 8 + 4 + 8;
    let n = map.len();
    if n < 8 + FOOTER || map[n - FOOTER] != op::FOOTER {
        return Ok(());
    }
    let u64_at = |i: usize| u64::from_le_bytes(map[i..i + 8].try_into().expect("8 bytes"));
    let start = u64_at(n - FOOTER + 9);
    let end = (n - FOOTER) as u64;
    if start == 0 {
        return Ok(());
    }
    if start < 8 || start > end {
        return Err(format!(
            "summary section starts at {start}, outside the file"
        ));
    }
    let mut pos = start;
    while pos < end {
        if end - pos < 9 {
            return Err(format!("summary record at {pos} is cut off"));
        }
        let opcode = map[pos as usize];
        let len = u64_at(pos as usize + 1);
        if len > end - pos - 9 {
            return Err(format!(
                "summary record at {pos} runs past the summary section"
            ));
        }
        let summary_kind = matches!(
            opcode,
            op::SCHEMA
                | op::CHANNEL
                | op::CHUNK_INDEX
                | op::ATTACHMENT_INDEX
                | op::METADATA_INDEX
                | op::STATISTICS
                | op::SUMMARY_OFFSET
        ) || opcode >= 0x80;
        if !summary_kind {
            return Err(format!(
                "record with opcode {opcode:#04x} in the summary section"
            ));
        }
        pos += 9 + len;
    }
    Ok(())
}

/// Calls `f` with the opcode and body of each record of `buf`, read by mcap's sans-io reader
/// (bounded by `opts`' record length limit), until `f` returns false.
fn raw_records<E: From<BagError>>(
    path: &Path,
    buf: &[u8],
    opts: mcap::sans_io::LinearReaderOptions,
    mut f: impl FnMut(u8, &[u8]) -> Result<bool, E>,
) -> Result<(), E> {
    use mcap::sans_io::LinearReadEvent;
    let mut reader = mcap::sans_io::LinearReader::new_with_options(opts);
    let mut rest = buf;
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|source| BagError::Mcap {
            path: path.to_path_buf(),
            source,
        })?;
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { data, opcode } => {
                if !f(opcode, data)? {
                    break;
                }
            }
        }
    }
    Ok(())
}

/// A chunk's records, decompressed to exactly the size its header declares.
fn decompress_chunk<'a>(
    header: &mcap::records::ChunkHeader,
    data: &'a [u8],
) -> Result<std::borrow::Cow<'a, [u8]>, mcap::McapError> {
    use std::io::Read;
    let size = header.uncompressed_size;
    if size > ros1::MAX_CHUNK {
        return Err(mcap::McapError::ChunkBufferTooLarge(size));
    }
    let out = match header.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(data),
        "zstd" => std::borrow::Cow::Owned(
            zstd::bulk::decompress(data, size as usize)
                .map_err(|e| mcap::McapError::DecompressionError(e.to_string()))?,
        ),
        "lz4" => {
            let mut out = Vec::new();
            lz4::Decoder::new(data)
                .map_err(|e| mcap::McapError::DecompressionError(e.to_string()))?
                .take(size)
                .read_to_end(&mut out)
                .map_err(|e| mcap::McapError::DecompressionError(e.to_string()))?;
            std::borrow::Cow::Owned(out)
        }
        other => return Err(mcap::McapError::UnsupportedCompression(other.into())),
    };
    if out.len() as u64 != size {
        return Err(mcap::McapError::DecompressionError(format!(
            "chunk declares {size} bytes, decompresses to {}",
            out.len()
        )));
    }
    Ok(out)
}

/// The byte ranges of an MCAP file that [`Bag::read`] touches besides its head, summary and
/// footer: the chunk records its chunk index lists, as (offset, length). `path` needs only its
/// first 8 bytes, its summary section and its footer to be there (the rest may be a hole of a
/// sparse file), so a bag in object storage can be fetched by ranges: those parts first, then
/// these. `None` when the file has no chunk index or no statistics (it is then read from end
/// to end).
pub fn mcap_chunk_records(path: &Path) -> Result<Option<Vec<(u64, u64)>>, BagError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    // SAFETY: read-only map of a file this process just wrote; see `Bag::open`.
    let map = unsafe { Mmap::map(&file) }.map_err(io_err(path))?;
    let summary = mcap::Summary::read(&map).map_err(|source| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    })?;
    // Without statistics `Bag::topics` counts messages by reading the file from end to end,
    // so such a file must be fetched whole.
    Ok(summary
        .filter(|s| !s.chunk_indexes.is_empty() && s.stats.is_some())
        .map(|s| {
            s.chunk_indexes
                .iter()
                .map(|c| (c.chunk_start_offset, c.chunk_length))
                .collect()
        }))
}

/// A chunk's message index records (every channel's), as (offset, length): they lie right
/// after the chunk and give each message's log time without reading the chunk.
fn message_index_range(c: &mcap::records::ChunkIndex) -> Option<(u64, u64)> {
    let start = c.message_index_offsets.values().min()?;
    Some((*start, c.message_index_length))
}

/// The chunks a part of a split run reads (see `crate::run::split`): those whose log times overlap
/// `first..=last`, as (offset, length). `None` as for [`mcap_chunk_records`].
pub fn mcap_window_records(
    path: &Path,
    first: u64,
    last: u64,
) -> Result<Option<Vec<(u64, u64)>>, BagError> {
    Ok(indexed_summary(path)?.map(|s| {
        s.chunk_indexes
            .iter()
            .filter(|c| c.message_end_time >= first && c.message_start_time <= last)
            .map(|c| (c.chunk_start_offset, c.chunk_length))
            .collect()
    }))
}

/// What splitting a bag reads (see `crate::run::split`), as (offset, length): every chunk's message
/// index records, the chunks holding `/tf_static`, and for each CameraInfo topic the chunks
/// that can hold its first message. `None` as for [`mcap_chunk_records`].
pub fn mcap_split_records(path: &Path) -> Result<Option<Vec<(u64, u64)>>, BagError> {
    let Some(s) = indexed_summary(path)? else {
        return Ok(None);
    };
    // A chunk without message indexes cannot be cut from the index: the bag is labelled whole.
    if s.chunk_indexes
        .iter()
        .any(|c| c.message_index_offsets.is_empty())
    {
        return Ok(None);
    }
    let mut out: Vec<(u64, u64)> = s
        .chunk_indexes
        .iter()
        .filter_map(message_index_range)
        .collect();
    for c in s.channels.values() {
        let info = c.schema.as_ref().map(|s| s.name.as_str()) == Some(msgs::types::CAMERA_INFO)
            || c.schema.as_ref().map(|s| s.name.as_str()) == Some("sensor_msgs/CameraInfo");
        if c.topic == "/tf_static" {
            out.extend(chunks_with(&s, c.id, u64::MAX));
        } else if info {
            if let Some(bound) = first_bound(&s, c.id) {
                out.extend(chunks_with(&s, c.id, bound));
            }
        }
    }
    Ok(Some(out))
}

/// The summary of an MCAP file read by ranges: `None` without a chunk index or statistics.
fn indexed_summary(path: &Path) -> Result<Option<mcap::Summary>, BagError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    // SAFETY: read-only map of a file this process just wrote; see `Bag::open`.
    let map = unsafe { Mmap::map(&file) }.map_err(io_err(path))?;
    plain_summary(&map).map_err(|message| BagError::McapSummary {
        path: path.to_path_buf(),
        message,
    })?;
    let summary = mcap::Summary::read(&map).map_err(|source| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(summary.filter(|s| !s.chunk_indexes.is_empty() && s.stats.is_some()))
}

/// The chunks holding channel `id` that start at or before `until`.
fn chunks_with(s: &mcap::Summary, id: u16, until: u64) -> Vec<(u64, u64)> {
    s.chunk_indexes
        .iter()
        .filter(|c| c.message_index_offsets.contains_key(&id) && c.message_start_time <= until)
        .map(|c| (c.chunk_start_offset, c.chunk_length))
        .collect()
}

/// A log time no earlier than channel `id`'s first message: the earliest end of a chunk
/// holding it (every such chunk has one of its messages at or before its end).
fn first_bound(s: &mcap::Summary, id: u16) -> Option<u64> {
    s.chunk_indexes
        .iter()
        .filter(|c| c.message_index_offsets.contains_key(&id))
        .map(|c| c.message_end_time)
        .min()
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
fn ros1_type_name(ros1_type: &str) -> String {
    let ros2 = msgs::ros2_type_name(ros1_type);
    if msgs::ros2_definition(&ros2).is_some() {
        ros2
    } else {
        ros1_type.to_string()
    }
}

fn mcap_type_name(c: &mcap::Channel<'_>) -> String {
    let name = c.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
    if c.message_encoding == "ros1" {
        ros1_type_name(name)
    } else {
        name.to_string()
    }
}

/// Hands a ROS 1 message on: re-encoded as CDR for the types the pipeline reads, as it is
/// (with its ROS 1 type name) for the others.
fn emit_ros1<E: From<BagError>>(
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

fn read_mcap<E: From<BagError>>(
    path: &Path,
    file: &McapFile,
    topics: &HashSet<String>,
    first: u64,
    last: u64,
    f: &mut impl FnMut(MessageRef<'_>) -> Result<(), E>,
) -> Result<(), E> {
    let mcap_err = |source| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let mut emit = |c: &mcap::Channel<'_>, log_time: u64, data: &[u8]| -> Result<(), E> {
        let type_name = c.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
        match c.message_encoding.as_str() {
            "cdr" => f(MessageRef {
                topic: &c.topic,
                type_name,
                log_time,
                data,
                wire: Wire::Cdr,
            }),
            // MCAP's ros1 profile (e.g. a ROS 1 bag converted by `mcap convert`).
            "ros1" => emit_ros1(&c.topic, type_name, log_time, data, f),
            other => Err(BagError::Encoding {
                topic: c.topic.clone(),
                encoding: other.to_string(),
            }
            .into()),
        }
    };
    match &file.summary {
        Some(summary) if !summary.chunk_indexes.is_empty() => {
            let opts = IndexedReaderOptions::new()
                .include_topics(topics.iter().cloned())
                .starting_at(first)
                .ending_at(last)
                .with_record_length_limit(file.map.len());
            let mut reader = IndexedReader::new_with_options(summary, opts).map_err(mcap_err)?;
            while let Some(event) = reader.next_event() {
                match event.map_err(mcap_err)? {
                    IndexedReadEvent::ReadChunkRequest { offset, length } => {
                        let start = offset as usize;
                        let end = start.checked_add(length).filter(|&e| e <= file.map.len());
                        let Some(end) = end else {
                            return Err(mcap_err(mcap::McapError::BadIndex).into());
                        };
                        reader
                            .insert_chunk_record_data(offset, &file.map[start..end])
                            .map_err(mcap_err)?;
                    }
                    IndexedReadEvent::Message { header, data } => {
                        let Some(c) = summary.channels.get(&header.channel_id) else {
                            return Err(mcap_err(mcap::McapError::UnknownChannel(
                                header.sequence,
                                header.channel_id,
                            ))
                            .into());
                        };
                        emit(c, header.log_time, data)?;
                    }
                }
            }
        }
        _ => {
            linear_messages(path, &file.map, |c, log_time, data| {
                if !topics.contains(&c.topic) || log_time < first || log_time > last {
                    return Ok(());
                }
                emit(c, log_time, data)
            })?;
        }
    }
    Ok(())
}
