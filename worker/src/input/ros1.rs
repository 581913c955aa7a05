//! ROS 1 bags, format 2.0 (the paper's recordings).
//!
//! A bag is `#ROSBAG V2.0\n` followed by records, each `header_len, header, data_len, data`;
//! the header is `field_len, name=value` fields, among them `op`: 0x03 the bag header (where
//! the index starts), 0x05 a chunk (compressed `none`, `bz2` or `lz4` — the LZ4 frame format)
//! of 0x07 connection and 0x02 message records, 0x04 a chunk's index data (not needed: a
//! chunk is scanned whole once decompressed), and after the last
//! chunk 0x07 connections and 0x06 chunk infos (time range and per-connection counts).
//!
//! With an index (the bag was closed) topics, counts and time range come from it without
//! touching a chunk, and reads decompress only the chunks that hold wanted connections in the
//! wanted window. A bag without one (index position 0: the recorder stopped before closing it)
//! is scanned once at open. Messages come in log-time order across chunks: chunks are merged
//! by their start times, so only the chunks overlapping the message being emitted are held.
//!
//! Bounds: every record length is checked against the bytes left in the file (or the chunk),
//! a chunk's decompressed size is the one its header declares, capped at [`MAX_CHUNK`], and
//! decompression stops at that size.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use memmap2::Mmap;

use crate::input::bag::BagError;

pub const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

/// The largest decompressed chunk accepted (rosbag's default chunk is 768 KiB; recorders
/// with huge chunk thresholds stay well below this).
pub const MAX_CHUNK: u64 = 1 << 30;

const OP_MSG_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// A connection: one topic with its ROS 1 message type.
#[derive(Debug, Clone)]
pub struct Connection {
    pub id: u32,
    pub topic: String,
    /// As recorded, e.g. `sensor_msgs/PointCloud2`.
    pub ros1_type: String,
}

#[derive(Debug, Clone)]
struct ChunkInfo {
    pos: u64,
    start: u64,
    end: u64,
    counts: HashMap<u32, u32>,
}

pub struct Ros1Bag {
    path: PathBuf,
    map: Mmap,
    connections: BTreeMap<u32, Connection>,
    /// In start-time order.
    chunks: Vec<ChunkInfo>,
}

struct Record<'a> {
    fields: Vec<(&'a [u8], &'a [u8])>,
    data: &'a [u8],
    /// Offset just past the record.
    next: usize,
}

impl Record<'_> {
    fn field(&self, name: &str) -> Option<&[u8]> {
        self.fields
            .iter()
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| *v)
    }
    fn op(&self) -> Option<u8> {
        match self.field("op") {
            Some([op]) => Some(*op),
            _ => None,
        }
    }
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn fields(mut h: &[u8]) -> Option<Vec<(&[u8], &[u8])>> {
    let mut out = Vec::new();
    while !h.is_empty() {
        let n = u32_at(h, 0)? as usize;
        let f = h.get(4..4usize.checked_add(n)?)?;
        let eq = f.iter().position(|&c| c == b'=')?;
        out.push((&f[..eq], &f[eq + 1..]));
        h = &h[4 + n..];
    }
    Some(out)
}

/// The record at `at` of `buf`, every length checked against `buf`.
fn record(buf: &[u8], at: usize) -> Result<Record<'_>, String> {
    let bad = |what: &str| format!("{what} at offset {at}");
    let hlen = u32_at(buf, at).ok_or_else(|| bad("truncated record header length"))? as usize;
    let hstart = at + 4;
    let hend = hstart
        .checked_add(hlen)
        .filter(|&e| e <= buf.len())
        .ok_or_else(|| {
            bad(&format!(
                "record header of {hlen} bytes past the end ({} bytes)",
                buf.len()
            ))
        })?;
    let dlen = u32_at(buf, hend).ok_or_else(|| bad("truncated record data length"))? as usize;
    let dstart = hend + 4;
    let dend = dstart
        .checked_add(dlen)
        .filter(|&e| e <= buf.len())
        .ok_or_else(|| {
            bad(&format!(
                "record data of {dlen} bytes past the end ({} bytes)",
                buf.len()
            ))
        })?;
    let fields = fields(&buf[hstart..hend]).ok_or_else(|| bad("malformed record header"))?;
    Ok(Record {
        fields,
        data: &buf[dstart..dend],
        next: dend,
    })
}

fn u32_field(r: &Record<'_>, name: &str) -> Result<u32, String> {
    match r.field(name) {
        Some(v) if v.len() == 4 => Ok(u32::from_le_bytes(v.try_into().unwrap_or_default())),
        _ => Err(format!("record without a 4-byte '{name}' field")),
    }
}

fn u64_field(r: &Record<'_>, name: &str) -> Result<u64, String> {
    match r.field(name) {
        Some(v) if v.len() == 8 => Ok(u64::from_le_bytes(v.try_into().unwrap_or_default())),
        _ => Err(format!("record without an 8-byte '{name}' field")),
    }
}

/// A ROS time field (u32 seconds, u32 nanoseconds) as nanoseconds.
fn time_field(r: &Record<'_>, name: &str) -> Result<u64, String> {
    let v = u64_field(r, name)?;
    Ok((v & 0xffff_ffff) * 1_000_000_000 + (v >> 32))
}

fn str_field(r: &Record<'_>, name: &str) -> Result<String, String> {
    r.field(name)
        .map(|v| String::from_utf8_lossy(v).into_owned())
        .ok_or_else(|| format!("record without a '{name}' field"))
}

fn connection(r: &Record<'_>) -> Result<Connection, String> {
    let id = u32_field(r, "conn")?;
    let topic = str_field(r, "topic")?;
    // The data is a second header with type, md5sum, message_definition, ...
    let inner = Record {
        fields: fields(r.data).ok_or("malformed connection header")?,
        data: &[],
        next: 0,
    };
    Ok(Connection {
        id,
        topic,
        ros1_type: str_field(&inner, "type")?,
    })
}

/// One message record inside a chunk: connection, log time, payload range in the chunk.
struct Msg {
    time: u64,
    conn: u32,
    start: usize,
    end: usize,
}

/// Connections and messages of a decompressed chunk, in record order.
fn scan_chunk(data: &[u8], conns: &mut BTreeMap<u32, Connection>) -> Result<Vec<Msg>, String> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < data.len() {
        let r = record(data, at).map_err(|e| format!("in chunk: {e}"))?;
        match r.op() {
            Some(OP_MSG_DATA) => {
                let start = r.next - r.data.len();
                out.push(Msg {
                    time: time_field(&r, "time")?,
                    conn: u32_field(&r, "conn")?,
                    start,
                    end: r.next,
                });
            }
            Some(OP_CONNECTION) => {
                let c = connection(&r)?;
                conns.entry(c.id).or_insert(c);
            }
            _ => {}
        }
        at = r.next;
    }
    Ok(out)
}

impl Ros1Bag {
    pub fn open(path: &Path) -> Result<Ros1Bag, BagError> {
        let file = std::fs::File::open(path).map_err(|source| BagError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // SAFETY: read-only map; a file changed under us gives wrong bytes, which every
        // length check below treats as corrupt input.
        let map = unsafe { Mmap::map(&file) }.map_err(|source| BagError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut bag = Ros1Bag {
            path: path.to_path_buf(),
            map,
            connections: BTreeMap::new(),
            chunks: Vec::new(),
        };
        bag.index().map_err(|message| BagError::Ros1 {
            path: path.to_path_buf(),
            message,
        })?;
        bag.chunks.sort_by_key(|c| (c.start, c.pos));
        Ok(bag)
    }

    fn index(&mut self) -> Result<(), String> {
        let buf: &[u8] = &self.map;
        if !buf.starts_with(MAGIC) {
            return Err("not a ROS 1 bag 2.0 (no '#ROSBAG V2.0' line)".into());
        }
        let head = record(buf, MAGIC.len()).map_err(|e| format!("bag header: {e}"))?;
        if head.op() != Some(OP_BAG_HEADER) {
            return Err("the first record is not the bag header".into());
        }
        let index_pos = u64_field(&head, "index_pos")?;
        let chunk_count = u32_field(&head, "chunk_count")?;
        if index_pos > buf.len() as u64 {
            return Err(format!(
                "truncated: the index is at offset {index_pos} but the file has {} bytes \
                 (`rosbag reindex` can rebuild it)",
                buf.len()
            ));
        }
        if index_pos != 0 {
            let mut at = index_pos as usize;
            let mut chunks = Vec::new();
            while at < buf.len() {
                let r = record(buf, at).map_err(|e| format!("index: {e}"))?;
                match r.op() {
                    Some(OP_CONNECTION) => {
                        let c = connection(&r)?;
                        self.connections.insert(c.id, c);
                    }
                    Some(OP_CHUNK_INFO) => {
                        let n = u32_field(&r, "count")? as usize;
                        if n.saturating_mul(8) > r.data.len() {
                            return Err(format!("chunk info at {at} declares {n} connections"));
                        }
                        let counts = (0..n)
                            .filter_map(|i| {
                                Some((u32_at(r.data, 8 * i)?, u32_at(r.data, 8 * i + 4)?))
                            })
                            .collect();
                        let pos = u64_field(&r, "chunk_pos")?;
                        if pos >= index_pos {
                            return Err(format!("chunk info at {at} points past the chunks"));
                        }
                        chunks.push(ChunkInfo {
                            pos,
                            start: time_field(&r, "start_time")?,
                            end: time_field(&r, "end_time")?,
                            counts,
                        });
                    }
                    _ => {}
                }
                at = r.next;
            }
            if chunks.len() != chunk_count as usize {
                return Err(format!(
                    "the index lists {} chunks, the bag header {chunk_count}",
                    chunks.len()
                ));
            }
            self.chunks = chunks;
            return Ok(());
        }
        // No index: one pass over every chunk.
        let mut at = head.next;
        let mut conns = BTreeMap::new();
        let mut chunks = Vec::new();
        while at < buf.len() {
            let r = record(buf, at)?;
            match r.op() {
                Some(OP_CHUNK) => {
                    let data = chunk_data(&r)?;
                    let msgs = scan_chunk(&data, &mut conns)?;
                    let mut counts: HashMap<u32, u32> = HashMap::new();
                    for m in &msgs {
                        *counts.entry(m.conn).or_default() += 1;
                    }
                    chunks.push(ChunkInfo {
                        pos: at as u64,
                        start: msgs.iter().map(|m| m.time).min().unwrap_or(0),
                        end: msgs.iter().map(|m| m.time).max().unwrap_or(0),
                        counts,
                    });
                }
                Some(OP_CONNECTION) => {
                    let c = connection(&r)?;
                    conns.insert(c.id, c);
                }
                _ => {}
            }
            at = r.next;
        }
        self.connections = conns;
        self.chunks = chunks;
        Ok(())
    }

    pub fn connection_of(&self, topic: &str) -> Option<&Connection> {
        self.connections.values().find(|c| c.topic == topic)
    }

    /// (topic, ROS 1 type, message count) of every connection, merged by topic.
    pub fn topics(&self) -> Vec<(String, String, u64)> {
        let mut by_topic: BTreeMap<&str, (&str, u64)> = BTreeMap::new();
        for c in self.connections.values() {
            let n: u64 = self
                .chunks
                .iter()
                .map(|ch| ch.counts.get(&c.id).copied().unwrap_or(0) as u64)
                .sum();
            by_topic.entry(&c.topic).or_insert((&c.ros1_type, 0)).1 += n;
        }
        by_topic
            .into_iter()
            .map(|(t, (ty, n))| (t.to_string(), ty.to_string(), n))
            .collect()
    }

    pub fn time_range(&self) -> Option<(u64, u64)> {
        let mut it = self
            .chunks
            .iter()
            .filter(|c| c.counts.values().any(|&n| n > 0));
        let first = it.next()?;
        Some(it.fold((first.start, first.end), |(a, b), c| {
            (a.min(c.start), b.max(c.end))
        }))
    }

    fn err(&self, message: String) -> BagError {
        BagError::Ros1 {
            path: self.path.clone(),
            message,
        }
    }

    /// Calls `f(connection, log_time, payload)` for every message of `topics` with
    /// `first <= log_time <= last`, in log-time order (ties in file order).
    pub fn read<E: From<BagError>>(
        &self,
        topics: &HashSet<String>,
        first: u64,
        last: u64,
        mut f: impl FnMut(&Connection, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let wanted: HashSet<u32> = self
            .connections
            .values()
            .filter(|c| topics.contains(&c.topic))
            .map(|c| c.id)
            .collect();
        let chunks: Vec<&ChunkInfo> = self
            .chunks
            .iter()
            .filter(|c| c.end >= first && c.start <= last)
            .filter(|c| c.counts.iter().any(|(id, &n)| n > 0 && wanted.contains(id)))
            .collect();
        struct Loaded<'m> {
            data: Cow<'m, [u8]>,
            msgs: Vec<Msg>,
            next: usize,
        }
        let mut loaded: Vec<(usize, Loaded<'_>)> = Vec::new();
        let mut to_load = 0usize;
        let mut conns = self.connections.clone();
        loop {
            // The earliest pending message among the chunks held.
            let head = loaded
                .iter()
                .enumerate()
                .map(|(i, (seq, l))| ((l.msgs[l.next].time, *seq), i))
                .min();
            // A chunk that starts before it may hold earlier messages: load it first.
            if to_load < chunks.len() && head.is_none_or(|((t, _), _)| chunks[to_load].start <= t) {
                let ci = chunks[to_load];
                let r = record(&self.map, ci.pos as usize)
                    .map_err(|e| self.err(format!("chunk: {e}")))?;
                if r.op() != Some(OP_CHUNK) {
                    return Err(self
                        .err(format!(
                            "the index points at offset {}, not a chunk",
                            ci.pos
                        ))
                        .into());
                }
                let data = chunk_data(&r).map_err(|e| self.err(e))?;
                let mut msgs: Vec<Msg> = scan_chunk(&data, &mut conns)
                    .map_err(|e| self.err(e))?
                    .into_iter()
                    .filter(|m| wanted.contains(&m.conn) && m.time >= first && m.time <= last)
                    .collect();
                // Stable: equal times keep their record order.
                msgs.sort_by_key(|m| m.time);
                if !msgs.is_empty() {
                    loaded.push((
                        to_load,
                        Loaded {
                            data,
                            msgs,
                            next: 0,
                        },
                    ));
                }
                to_load += 1;
                continue;
            }
            let Some((_, i)) = head else { break };
            let (_, l) = &mut loaded[i];
            let m = &l.msgs[l.next];
            let Some(c) = self.connections.get(&m.conn).or_else(|| conns.get(&m.conn)) else {
                return Err(self
                    .err(format!("message of unknown connection {}", m.conn))
                    .into());
            };
            f(c, m.time, &l.data[m.start..m.end])?;
            l.next += 1;
            if l.next == l.msgs.len() {
                loaded.swap_remove(i);
            }
        }
        Ok(())
    }
}

/// The decompressed content of a chunk record, at most its declared size.
fn chunk_data<'a>(r: &Record<'a>) -> Result<Cow<'a, [u8]>, String> {
    let compression = str_field(r, "compression")?;
    let size = u32_field(r, "size")? as u64;
    if size > MAX_CHUNK {
        return Err(format!(
            "a chunk declares {size} bytes, more than the limit of {MAX_CHUNK}"
        ));
    }
    let inflate = |rd: &mut dyn Read| -> Result<Vec<u8>, String> {
        let mut out = Vec::with_capacity(size.min(64 << 20) as usize);
        rd.take(size + 1)
            .read_to_end(&mut out)
            .map_err(|e| format!("{compression} chunk: {e}"))?;
        if out.len() as u64 != size {
            return Err(format!(
                "{compression} chunk decompresses to {}{} bytes, its header says {size}",
                if out.len() as u64 > size {
                    "more than "
                } else {
                    ""
                },
                out.len().min(size as usize)
            ));
        }
        Ok(out)
    };
    match compression.as_str() {
        "none" => {
            if r.data.len() as u64 != size {
                return Err(format!(
                    "uncompressed chunk of {} bytes, its header says {size}",
                    r.data.len()
                ));
            }
            Ok(Cow::Borrowed(r.data))
        }
        "bz2" => Ok(Cow::Owned(inflate(&mut bzip2::read::BzDecoder::new(
            r.data,
        ))?)),
        "lz4" => {
            let mut d = lz4::Decoder::new(r.data).map_err(|e| format!("lz4 chunk: {e}"))?;
            Ok(Cow::Owned(inflate(&mut d)?))
        }
        other => Err(format!(
            "chunk compression '{other}' is not supported (none, bz2, lz4)"
        )),
    }
}
