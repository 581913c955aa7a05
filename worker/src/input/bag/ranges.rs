//! The byte ranges of an MCAP file that a reader, a part's window or a cut touch, from its
//! summary alone: what a worker fetches of a bag in object storage.

use std::path::Path;

use memmap2::Mmap;

use super::mcap_file::plain_summary;
use super::{io_err, BagError};
use crate::input::msgs;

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
pub(super) fn first_bound(s: &mcap::Summary, id: u16) -> Option<u64> {
    s.chunk_indexes
        .iter()
        .filter(|c| c.message_index_offsets.contains_key(&id))
        .map(|c| c.message_end_time)
        .min()
}
