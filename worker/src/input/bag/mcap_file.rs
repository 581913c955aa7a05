//! MCAP files: every message in log-time order through the chunk index, or in file order
//! (bounded, record by record) when a file has no summary.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};

use super::{emit_ros1, ros1_type_name, BagError, McapFile, MessageRef};
use crate::input::ros1;
use crate::input::wire::Wire;

/// Every message of an MCAP file in file order, without its summary: what `mcap::MessageStream`
/// does, done here because mcap 0.26 panics on hostile input there: it reads the records
/// inside a chunk with no length limit, so a record declaring a length near 2^64 overflows its
/// arithmetic, and it parses every record, of which a short attachment slices out of bounds
/// (both found by `fuzz/bag`; `tests/regressions/bag/`). File records are read with the file's length as the
/// limit, a chunk's records with its decompressed length; a chunk's declared size is capped
/// at [`ros1::MAX_CHUNK`] before anything is allocated.
pub(super) fn linear_messages<E: From<BagError>>(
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

/// Where an MCAP file that lacks its closing magic was cut off, `None` for one that has it:
/// the records from the start, walked by their lengths, to the last one that is whole.
pub(super) fn cut_off(map: &[u8]) -> Option<String> {
    let magic = mcap::MAGIC;
    let n = map.len();
    if n >= 2 * magic.len() && map.ends_with(magic) {
        return None;
    }
    let mut pos = magic.len().min(n);
    loop {
        if n - pos < 9 {
            break;
        }
        let len = u64::from_le_bytes(map[pos + 1..pos + 9].try_into().expect("8 bytes"));
        if len > (n - pos - 9) as u64 {
            return Some(format!(
                "the file ends at byte {n}, inside a record (opcode 0x{:02x}) that starts at byte {pos} and needs {} bytes more; it has no footer or closing magic (an interrupted upload or copy, or a recording that was never closed)",
                map[pos],
                len - (n - pos - 9) as u64
            ));
        }
        pos += 9 + len as usize;
    }
    Some(format!(
        "the file ends at byte {n}, after its last whole record (which ends at byte {pos}), with no footer or closing magic (an interrupted upload or copy, or a recording that was never closed)"
    ))
}

/// Checks that an MCAP's summary section holds only summary records, each within the section,
/// before `mcap::Summary::read` parses it: mcap 0.26 reads a chunk record found there as a
/// chunk and underflows its arithmetic on one whose record runs past the chunk (a panic, found
/// by `fuzz/bag`). Files without a footer or summary are left to mcap's own errors.
pub(super) fn plain_summary(map: &[u8]) -> Result<(), String> {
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
pub(super) fn raw_records<E: From<BagError>>(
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
pub(super) fn decompress_chunk<'a>(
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

pub(super) fn mcap_type_name(c: &mcap::Channel<'_>) -> String {
    let name = c.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
    if c.message_encoding == "ros1" {
        ros1_type_name(name)
    } else {
        name.to_string()
    }
}

pub(super) fn read_mcap<E: From<BagError>>(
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
