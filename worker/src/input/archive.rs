//! Unpacking an uploaded archive (a rosbag2 directory as .tar, .tar.gz or .zip) within
//! limits: every failure the archive's content causes is a typed error naming the entry, and
//! nothing is written outside the destination. Here, not in the server, so that the fuzz
//! target reaches it without building the service.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("unsafe archive entry '{0}': absolute paths, '..' and links are refused")]
    UnsafeEntry(String),
    #[error("the archive has more than {0} entries")]
    TooManyEntries(usize),
    #[error("the archive unpacks to more than {0} bytes")]
    UnpackedTooLarge(u64),
    #[error("bad archive: {0}")]
    Bad(String),
    #[error("storage: {0}")]
    Io(#[from] std::io::Error),
}

/// The archive formats an upload may come in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveKind {
    Tar,
    TarGz,
    Zip,
}

/// Limits on unpacking an archive.
#[derive(Debug, Clone, Copy)]
pub struct ArchiveLimits {
    pub max_entries: usize,
    pub max_bytes: u64,
}

/// Longest entry name accepted, bytes: far beyond any bag layout, short of PATH_MAX.
const MAX_NAME: usize = 1024;
/// Largest tar extension record (GNU long name, pax header) read into memory.
const MAX_TAR_META: u64 = 64 * 1024;

/// A relative path with only normal components, or the reason it is refused.
fn safe_path(name: &str) -> Result<PathBuf, ArchiveError> {
    if name.len() > MAX_NAME || name.contains('\0') {
        return Err(ArchiveError::Bad(format!(
            "entry name of {} bytes is longer than {MAX_NAME} or holds a NUL",
            name.len()
        )));
    }
    let p = Path::new(name);
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::Normal(x) if x.len() <= 255 => out.push(x),
            Component::Normal(_) => {
                return Err(ArchiveError::Bad(format!(
                    "entry '{name}' has a name component longer than 255 bytes"
                )))
            }
            Component::CurDir => {}
            _ => return Err(ArchiveError::UnsafeEntry(name.into())),
        }
    }
    Ok(out)
}

/// Where a file entry goes: its parents created, refused if it names the archive root.
fn file_target(dest: &Path, rel: &Path, name: &str) -> Result<std::fs::File, ArchiveError> {
    if rel.as_os_str().is_empty() {
        return Err(ArchiveError::Bad(format!(
            "file entry '{name}' has no name"
        )));
    }
    let target = dest.join(rel);
    let placed = (|| {
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::File::create(&target)
    })();
    placed.map_err(|e| entry_conflict(e, name))
}

/// A file where the archive also has a directory (or the reverse) is the archive's fault,
/// not the server's: 422, not 500. Disk errors stay I/O errors.
fn entry_conflict(e: std::io::Error, name: &str) -> ArchiveError {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotADirectory | IsADirectory | AlreadyExists => {
            ArchiveError::Bad(format!("entry '{name}' clashes with another entry: {e}"))
        }
        _ => ArchiveError::Io(e),
    }
}

/// Copies at most `budget` bytes; a read error is the archive's (corrupt or truncated), a
/// write error the disk's. Returns the bytes copied, or `None` past the budget.
fn copy_bounded(
    from: &mut impl Read,
    to: &mut std::fs::File,
    budget: u64,
    name: &str,
) -> Result<Option<u64>, ArchiveError> {
    use std::io::Write;
    let mut buf = vec![0u8; 64 * 1024];
    let mut copied = 0u64;
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) => return Ok(Some(copied)),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                return Err(ArchiveError::Bad(format!(
                    "entry '{name}' cannot be read: {e}"
                )))
            }
        };
        copied += n as u64;
        if copied > budget {
            return Ok(None);
        }
        to.write_all(&buf[..n])?;
    }
}

fn read_meta(entry: &mut impl Read, size: u64, what: &str) -> Result<Vec<u8>, ArchiveError> {
    if size > MAX_TAR_META {
        return Err(ArchiveError::Bad(format!(
            "a tar {what} record of {size} bytes (more than {MAX_TAR_META})"
        )));
    }
    let mut v = Vec::with_capacity(size as usize);
    entry
        .take(size)
        .read_to_end(&mut v)
        .map_err(|e| ArchiveError::Bad(format!("tar {what} record: {e}")))?;
    Ok(v)
}

/// Unpacks a tar stream. Entries are read raw, with GNU long names and pax headers applied
/// here: the tar crate would otherwise read an extension record of any declared size into
/// memory (a few kilobytes of gzip can declare gigabytes of pax header).
fn unpack_tar<R: Read>(r: R, dest: &Path, lim: ArchiveLimits) -> Result<(), ArchiveError> {
    let arch = |e: std::io::Error| ArchiveError::Bad(e.to_string());
    let mut ar = tar::Archive::new(r);
    let (mut count, mut total) = (0usize, 0u64);
    let mut long_name: Option<Vec<u8>> = None;
    let mut pax_path: Option<Vec<u8>> = None;
    let mut pax_size: Option<u64> = None;
    for entry in ar.entries().map_err(arch)?.raw(true) {
        let mut entry = entry.map_err(arch)?;
        count += 1;
        if count > lim.max_entries {
            return Err(ArchiveError::TooManyEntries(lim.max_entries));
        }
        let kind = entry.header().entry_type();
        // The raw size is what the reader skips to reach the next header: it counts against
        // the limit whatever the entry is, so no entry makes the unpacker read unboundedly.
        let size = entry.size();
        if kind.is_gnu_longname() {
            let mut n = read_meta(&mut entry, size, "long name")?;
            while n.last() == Some(&0) {
                n.pop();
            }
            long_name = Some(n);
            continue;
        }
        if kind.is_gnu_longlink() || kind.is_pax_global_extensions() {
            // Link targets are refused with their entry; global headers carry nothing we use.
            read_meta(&mut entry, size, "extension")?;
            continue;
        }
        if kind.is_pax_local_extensions() {
            let data = read_meta(&mut entry, size, "pax header")?;
            for ext in tar::PaxExtensions::new(&data) {
                let ext = ext.map_err(arch)?;
                match ext.key_bytes() {
                    b"path" => pax_path = Some(ext.value_bytes().to_vec()),
                    b"size" => {
                        pax_size = Some(
                            ext.value()
                                .ok()
                                .and_then(|v| v.parse().ok())
                                .ok_or_else(|| ArchiveError::Bad("malformed pax size".into()))?,
                        )
                    }
                    _ => {}
                }
            }
            continue;
        }
        let name_bytes = pax_path
            .take()
            .or(long_name.take())
            .unwrap_or_else(|| entry.path_bytes().into_owned());
        let name = String::from_utf8_lossy(&name_bytes).into_owned();
        if let Some(ps) = pax_size.take() {
            // Read raw, the entry spans its header's size; a pax size that differs (files
            // over 8 GiB in pax format) would desynchronise the stream.
            if ps != size {
                return Err(ArchiveError::Bad(format!(
                    "entry '{name}' has a pax size of {ps} bytes and a header size of {size}: pack files over 8 GiB with GNU tar"
                )));
            }
        }
        let rel = safe_path(&name)?;
        total = total.saturating_add(size);
        if total > lim.max_bytes {
            return Err(ArchiveError::UnpackedTooLarge(lim.max_bytes));
        }
        if kind.is_dir() {
            std::fs::create_dir_all(dest.join(&rel)).map_err(|e| entry_conflict(e, &name))?;
            continue;
        }
        if !(kind.is_file() || kind.is_contiguous()) {
            return Err(ArchiveError::UnsafeEntry(name));
        }
        let mut out = file_target(dest, &rel, &name)?;
        // The entry reader stops at the declared size, which is within the budget; it stops
        // short, without an error, when the archive is cut off.
        let copied = copy_bounded(&mut entry, &mut out, size, &name)?;
        if copied != Some(size) {
            return Err(ArchiveError::Bad(format!(
                "entry '{name}' is truncated: {} of {size} bytes",
                copied.unwrap_or(0)
            )));
        }
    }
    if long_name.is_some() || pax_path.is_some() || pax_size.is_some() {
        return Err(ArchiveError::Bad(
            "the archive ends with a header describing no entry".into(),
        ));
    }
    Ok(())
}

fn unpack_zip(path: &Path, dest: &Path, lim: ArchiveLimits) -> Result<(), ArchiveError> {
    let arch = |e: zip::result::ZipError| ArchiveError::Bad(e.to_string());
    let f = std::fs::File::open(path)?;
    let mut z = zip::ZipArchive::new(f).map_err(arch)?;
    if z.len() > lim.max_entries {
        return Err(ArchiveError::TooManyEntries(lim.max_entries));
    }
    // The declared sizes first, from the central directory: an archive that says it is a
    // bomb is refused before anything is inflated or written.
    let mut declared = 0u64;
    for i in 0..z.len() {
        let e = z.by_index_raw(i).map_err(arch)?;
        declared = declared.saturating_add(e.size());
        if declared > lim.max_bytes {
            return Err(ArchiveError::UnpackedTooLarge(lim.max_bytes));
        }
    }
    let mut total = 0u64;
    for i in 0..z.len() {
        let mut e = z.by_index(i).map_err(arch)?;
        let name = e.name().to_string();
        let rel = safe_path(&name)?;
        if e.is_symlink() {
            return Err(ArchiveError::UnsafeEntry(name));
        }
        if e.is_dir() {
            std::fs::create_dir_all(dest.join(&rel)).map_err(|e| entry_conflict(e, &name))?;
            continue;
        }
        let mut out = file_target(dest, &rel, &name)?;
        // The declared size can lie (zip bombs): count what is actually inflated.
        let budget = lim.max_bytes - total;
        match copy_bounded(&mut e, &mut out, budget, &name)? {
            Some(n) => total += n,
            None => return Err(ArchiveError::UnpackedTooLarge(lim.max_bytes)),
        }
    }
    Ok(())
}

/// Unpacks a .tar, .tar.gz or .zip file into `dest` (an empty directory), within `lim`.
pub fn unpack(
    kind: ArchiveKind,
    src: &Path,
    dest: &Path,
    lim: ArchiveLimits,
) -> Result<(), ArchiveError> {
    match kind {
        ArchiveKind::Tar => unpack_tar(std::fs::File::open(src)?, dest, lim),
        ArchiveKind::TarGz => unpack_tar(
            flate2::read::GzDecoder::new(std::fs::File::open(src)?),
            dest,
            lim,
        ),
        ArchiveKind::Zip => unpack_zip(src, dest, lim),
    }
}
