//! Bag access: a rosbag2 directory (metadata.yaml + MCAP files) or a bare `.mcap`.
//!
//! Files are memory-mapped, so the resident memory is bounded by the chunks being decoded,
//! not by the bag. With a summary section messages come in log-time order through the
//! chunk index; without one (an unindexed or streamed file) in file order.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use memmap2::Mmap;

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("cannot open bag {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path} is not a bag: expected a rosbag2 directory with metadata.yaml or an .mcap file"
    )]
    NotABag { path: PathBuf },
    #[error("cannot read rosbag2 metadata {path}: {message}")]
    Metadata { path: PathBuf, message: String },
    #[error("bag storage '{0}' is not supported (supported: mcap)")]
    UnsupportedStorage(String),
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
}

struct BagFile {
    path: PathBuf,
    map: Mmap,
    summary: Option<mcap::Summary>,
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
                if !info.storage_identifier.is_empty() && info.storage_identifier != "mcap" {
                    return Err(BagError::UnsupportedStorage(info.storage_identifier));
                }
                if info.relative_file_paths.is_empty() {
                    return Err(BagError::Metadata {
                        path: md_path,
                        message: "relative_file_paths is empty".into(),
                    });
                }
                let files = info
                    .relative_file_paths
                    .iter()
                    .map(|rel| path.join(rel))
                    .collect::<Vec<_>>();
                (files, info.custom_data.unwrap_or_default())
            } else {
                // A directory of MCAP files without metadata: take them in name order.
                let mut files = std::fs::read_dir(path)
                    .map_err(io_err(path))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                    .collect::<Vec<_>>();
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
            let file = std::fs::File::open(&f).map_err(io_err(&f))?;
            // SAFETY: the map is read-only; a bag changed under us can give wrong bytes,
            // which the MCAP reader treats as corrupt input (CRCs, bounds), not UB in our code.
            let map = unsafe { Mmap::map(&file) }.map_err(io_err(&f))?;
            if !map.starts_with(mcap::MAGIC) {
                return Err(BagError::NotABag { path: f });
            }
            let summary = mcap::Summary::read(&map).map_err(|source| BagError::Mcap {
                path: f.clone(),
                source,
            })?;
            out.push(BagFile {
                path: f,
                map,
                summary,
            });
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

    /// The schema (name, encoding, data) and message encoding of a topic, from the summary.
    pub fn schema_of(&self, topic: &str) -> Option<(String, String, Vec<u8>, String)> {
        for f in &self.files {
            if let Some(s) = &f.summary {
                if let Some(c) = s.channels.values().find(|c| c.topic == topic) {
                    let sc = c.schema.as_ref()?;
                    return Some((
                        sc.name.clone(),
                        sc.encoding.clone(),
                        sc.data.to_vec(),
                        c.message_encoding.clone(),
                    ));
                }
            }
        }
        None
    }

    /// Log times of the first and the last message, ns, from the files' summaries.
    pub fn time_range(&self) -> Option<(u64, u64)> {
        let mut range: Option<(u64, u64)> = None;
        for f in &self.files {
            let s = f.summary.as_ref()?.stats.as_ref()?;
            if s.message_count == 0 {
                continue;
            }
            let (a, b) = (s.message_start_time, s.message_end_time);
            range = Some(match range {
                None => (a, b),
                Some((x, y)) => (x.min(a), y.max(b)),
            });
        }
        range
    }

    /// Topics with their types and message counts, in name order.
    pub fn topics(&self) -> Result<Vec<TopicInfo>, BagError> {
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        for f in &self.files {
            let counted = f.summary.as_ref().and_then(|s| {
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
                    for m in mcap::MessageStream::new(&f.map).map_err(|source| BagError::Mcap {
                        path: f.path.clone(),
                        source,
                    })? {
                        let m = m.map_err(|source| BagError::Mcap {
                            path: f.path.clone(),
                            source,
                        })?;
                        by_id
                            .entry(m.channel.id)
                            .or_insert((m.channel.clone(), 0))
                            .1 += 1;
                    }
                    by_id.into_values().collect()
                }
            };
            for (c, n) in counted {
                let t = topics.entry(c.topic.clone()).or_insert_with(|| TopicInfo {
                    name: c.topic.clone(),
                    type_name: c
                        .schema
                        .as_ref()
                        .map(|s| s.name.clone())
                        .unwrap_or_default(),
                    count: 0,
                });
                t.count += n;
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
            let mcap_err = |source| BagError::Mcap {
                path: file.path.clone(),
                source,
            };
            let check = |c: &mcap::Channel<'_>| -> Result<(), BagError> {
                if c.message_encoding != "cdr" {
                    return Err(BagError::Encoding {
                        topic: c.topic.clone(),
                        encoding: c.message_encoding.clone(),
                    });
                }
                Ok(())
            };
            match &file.summary {
                Some(summary) if !summary.chunk_indexes.is_empty() => {
                    let opts = IndexedReaderOptions::new()
                        .include_topics(topics.iter().cloned())
                        .starting_at(first)
                        .ending_at(last)
                        .with_record_length_limit(file.map.len());
                    let mut reader =
                        IndexedReader::new_with_options(summary, opts).map_err(mcap_err)?;
                    while let Some(event) = reader.next_event() {
                        match event.map_err(mcap_err)? {
                            IndexedReadEvent::ReadChunkRequest { offset, length } => {
                                let start = offset as usize;
                                let end =
                                    start.checked_add(length).filter(|&e| e <= file.map.len());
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
                                check(c)?;
                                let type_name =
                                    c.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
                                f(MessageRef {
                                    topic: &c.topic,
                                    type_name,
                                    log_time: header.log_time,
                                    data,
                                })?;
                            }
                        }
                    }
                }
                _ => {
                    for m in mcap::MessageStream::new(&file.map).map_err(mcap_err)? {
                        let m = m.map_err(mcap_err)?;
                        if !topics.contains(&m.channel.topic)
                            || m.log_time < first
                            || m.log_time > last
                        {
                            continue;
                        }
                        check(&m.channel)?;
                        let type_name = m
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.name.as_str())
                            .unwrap_or("");
                        f(MessageRef {
                            topic: &m.channel.topic,
                            type_name,
                            log_time: m.log_time,
                            data: &m.data,
                        })?;
                    }
                }
            }
        }
        Ok(())
    }
}
