//! The data directory: uploads streamed to disk with their sha256, archives unpacked safely,
//! bags and job outputs in their places.
//!
//! ```text
//! DATA/lidarlabel.db            the job store (SQLite, WAL)
//! DATA/bags/<bag id>/           one uploaded bag (bag.mcap, or an unpacked rosbag2 tree)
//! DATA/jobs/<job id>/attempt-N/ the dataset of attempt N of a job
//! DATA/tmp/                     uploads and unpacking in progress (cleared at start)
//! ```

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use crate::store::Topic;

#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    #[error("the request body is empty: send the bag as the body (curl -T bag.mcap) or as a multipart form field")]
    Empty,
    #[error("the upload exceeds the limit of {limit} bytes")]
    TooLarge { limit: u64 },
    #[error(
        "not a bag: expected an MCAP file, or a rosbag2 directory packed as .tar, .tar.gz or .zip"
    )]
    UnknownFormat,
    #[error("unsafe archive entry '{0}': absolute paths, '..' and links are refused")]
    UnsafeEntry(String),
    #[error("the archive has more than {0} entries")]
    TooManyEntries(usize),
    #[error("the archive unpacks to more than {0} bytes")]
    UnpackedTooLarge(u64),
    #[error("bad archive: {0}")]
    Archive(String),
    #[error("the archive holds no bag (no metadata.yaml and no .mcap file)")]
    NoBagInArchive,
    #[error("invalid bag: {0}")]
    Bag(String),
    #[error("upload interrupted: {0}")]
    Body(String),
    #[error("storage: {0}")]
    Io(#[from] std::io::Error),
}

#[derive(Debug, Clone)]
pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    pub fn new(root: &Path) -> std::io::Result<Layout> {
        for d in ["bags", "jobs", "tmp"] {
            std::fs::create_dir_all(root.join(d))?;
        }
        Ok(Layout {
            root: root.to_path_buf(),
        })
    }
    pub fn db(&self) -> PathBuf {
        self.root.join("lidarlabel.db")
    }
    pub fn tmp(&self) -> PathBuf {
        self.root.join("tmp")
    }
    pub fn abs(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }
    pub fn attempt_dir(&self, job: &str, attempt: u32) -> String {
        format!("jobs/{job}/attempt-{attempt}")
    }
    /// Clears uploads left by a crash.
    pub fn clear_tmp(&self) -> std::io::Result<()> {
        for e in std::fs::read_dir(self.tmp())? {
            let p = e?.path();
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
        Ok(())
    }
}

/// A finished, hashed upload in `DATA/tmp`, deleted on drop unless moved into place.
pub struct Received {
    pub file: tempfile::TempPath,
    pub size: u64,
    pub sha256: String,
}

/// Streams chunks into a temporary file, hashing them, refusing more than `limit` bytes.
pub struct Receiver {
    file: tokio::fs::File,
    path: tempfile::TempPath,
    hasher: Sha256,
    size: u64,
    limit: u64,
}

impl Receiver {
    pub async fn new(layout: &Layout, limit: u64) -> Result<Receiver, UploadError> {
        let tmp = tempfile::Builder::new()
            .prefix("upload-")
            .suffix(".part")
            .tempfile_in(layout.tmp())?;
        let (f, path) = tmp.into_parts();
        Ok(Receiver {
            file: tokio::fs::File::from_std(f),
            path,
            hasher: Sha256::new(),
            size: 0,
            limit,
        })
    }
    pub async fn push(&mut self, chunk: &[u8]) -> Result<(), UploadError> {
        self.size += chunk.len() as u64;
        if self.size > self.limit {
            return Err(UploadError::TooLarge { limit: self.limit });
        }
        self.hasher.update(chunk);
        self.file.write_all(chunk).await?;
        Ok(())
    }
    pub async fn finish(mut self) -> Result<Received, UploadError> {
        self.file.flush().await?;
        self.file.sync_all().await?;
        if self.size == 0 {
            return Err(UploadError::Empty);
        }
        Ok(Received {
            file: self.path,
            size: self.size,
            sha256: hex::encode(self.hasher.finalize()),
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Mcap,
    Tar,
    TarGz,
    Zip,
}

impl Format {
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Mcap => "mcap",
            Format::Tar => "tar",
            Format::TarGz => "tar.gz",
            Format::Zip => "zip",
        }
    }
}

/// Recognises the upload by its content, not its name.
pub fn sniff(path: &Path) -> Result<Format, UploadError> {
    let mut head = [0u8; 512];
    let mut f = std::fs::File::open(path)?;
    let mut n = 0;
    while n < head.len() {
        let k = f.read(&mut head[n..])?;
        if k == 0 {
            break;
        }
        n += k;
    }
    let head = &head[..n];
    if head.starts_with(b"\x89MCAP") {
        Ok(Format::Mcap)
    } else if head.starts_with(&[0x1f, 0x8b]) {
        Ok(Format::TarGz)
    } else if head.starts_with(b"PK\x03\x04") {
        Ok(Format::Zip)
    } else if n >= 262 && &head[257..262] == b"ustar" {
        Ok(Format::Tar)
    } else {
        Err(UploadError::UnknownFormat)
    }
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
fn safe_path(name: &str) -> Result<PathBuf, UploadError> {
    if name.len() > MAX_NAME || name.contains('\0') {
        return Err(UploadError::Archive(format!(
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
                return Err(UploadError::Archive(format!(
                    "entry '{name}' has a name component longer than 255 bytes"
                )))
            }
            Component::CurDir => {}
            _ => return Err(UploadError::UnsafeEntry(name.into())),
        }
    }
    Ok(out)
}

/// Where a file entry goes: its parents created, refused if it names the archive root.
fn file_target(dest: &Path, rel: &Path, name: &str) -> Result<std::fs::File, UploadError> {
    if rel.as_os_str().is_empty() {
        return Err(UploadError::Archive(format!(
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
fn entry_conflict(e: std::io::Error, name: &str) -> UploadError {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotADirectory | IsADirectory | AlreadyExists => {
            UploadError::Archive(format!("entry '{name}' clashes with another entry: {e}"))
        }
        _ => UploadError::Io(e),
    }
}

/// Copies at most `budget` bytes; a read error is the archive's (corrupt or truncated), a
/// write error the disk's. Returns the bytes copied, or `None` past the budget.
fn copy_bounded(
    from: &mut impl Read,
    to: &mut std::fs::File,
    budget: u64,
    name: &str,
) -> Result<Option<u64>, UploadError> {
    use std::io::Write;
    let mut buf = vec![0u8; 64 * 1024];
    let mut copied = 0u64;
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) => return Ok(Some(copied)),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                return Err(UploadError::Archive(format!(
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

fn read_meta(entry: &mut impl Read, size: u64, what: &str) -> Result<Vec<u8>, UploadError> {
    if size > MAX_TAR_META {
        return Err(UploadError::Archive(format!(
            "a tar {what} record of {size} bytes (more than {MAX_TAR_META})"
        )));
    }
    let mut v = Vec::with_capacity(size as usize);
    entry
        .take(size)
        .read_to_end(&mut v)
        .map_err(|e| UploadError::Archive(format!("tar {what} record: {e}")))?;
    Ok(v)
}

/// Unpacks a tar stream. Entries are read raw, with GNU long names and pax headers applied
/// here: the tar crate would otherwise read an extension record of any declared size into
/// memory (a few kilobytes of gzip can declare gigabytes of pax header).
fn unpack_tar<R: Read>(r: R, dest: &Path, lim: ArchiveLimits) -> Result<(), UploadError> {
    let arch = |e: std::io::Error| UploadError::Archive(e.to_string());
    let mut ar = tar::Archive::new(r);
    let (mut count, mut total) = (0usize, 0u64);
    let mut long_name: Option<Vec<u8>> = None;
    let mut pax_path: Option<Vec<u8>> = None;
    let mut pax_size: Option<u64> = None;
    for entry in ar.entries().map_err(arch)?.raw(true) {
        let mut entry = entry.map_err(arch)?;
        count += 1;
        if count > lim.max_entries {
            return Err(UploadError::TooManyEntries(lim.max_entries));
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
                                .ok_or_else(|| UploadError::Archive("malformed pax size".into()))?,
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
                return Err(UploadError::Archive(format!(
                    "entry '{name}' has a pax size of {ps} bytes and a header size of {size}: pack files over 8 GiB with GNU tar"
                )));
            }
        }
        let rel = safe_path(&name)?;
        total = total.saturating_add(size);
        if total > lim.max_bytes {
            return Err(UploadError::UnpackedTooLarge(lim.max_bytes));
        }
        if kind.is_dir() {
            std::fs::create_dir_all(dest.join(&rel)).map_err(|e| entry_conflict(e, &name))?;
            continue;
        }
        if !(kind.is_file() || kind.is_contiguous()) {
            return Err(UploadError::UnsafeEntry(name));
        }
        let mut out = file_target(dest, &rel, &name)?;
        // The entry reader stops at the declared size, which is within the budget; it stops
        // short, without an error, when the archive is cut off.
        let copied = copy_bounded(&mut entry, &mut out, size, &name)?;
        if copied != Some(size) {
            return Err(UploadError::Archive(format!(
                "entry '{name}' is truncated: {} of {size} bytes",
                copied.unwrap_or(0)
            )));
        }
    }
    if long_name.is_some() || pax_path.is_some() || pax_size.is_some() {
        return Err(UploadError::Archive(
            "the archive ends with a header describing no entry".into(),
        ));
    }
    Ok(())
}

fn unpack_zip(path: &Path, dest: &Path, lim: ArchiveLimits) -> Result<(), UploadError> {
    let arch = |e: zip::result::ZipError| UploadError::Archive(e.to_string());
    let f = std::fs::File::open(path)?;
    let mut z = zip::ZipArchive::new(f).map_err(arch)?;
    if z.len() > lim.max_entries {
        return Err(UploadError::TooManyEntries(lim.max_entries));
    }
    // The declared sizes first, from the central directory: an archive that says it is a
    // bomb is refused before anything is inflated or written.
    let mut declared = 0u64;
    for i in 0..z.len() {
        let e = z.by_index_raw(i).map_err(arch)?;
        declared = declared.saturating_add(e.size());
        if declared > lim.max_bytes {
            return Err(UploadError::UnpackedTooLarge(lim.max_bytes));
        }
    }
    let mut total = 0u64;
    for i in 0..z.len() {
        let mut e = z.by_index(i).map_err(arch)?;
        let name = e.name().to_string();
        let rel = safe_path(&name)?;
        if e.is_symlink() {
            return Err(UploadError::UnsafeEntry(name));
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
            None => return Err(UploadError::UnpackedTooLarge(lim.max_bytes)),
        }
    }
    Ok(())
}

/// Unpacks a .tar, .tar.gz or .zip upload into `dest` (an empty directory), within `lim`.
/// Every failure caused by the archive's content is a typed error naming the entry; nothing
/// is written outside `dest`.
pub fn unpack_archive(
    format: Format,
    src: &Path,
    dest: &Path,
    lim: ArchiveLimits,
) -> Result<(), UploadError> {
    match format {
        Format::Mcap => Err(UploadError::UnknownFormat),
        Format::Tar => unpack_tar(std::fs::File::open(src)?, dest, lim),
        Format::TarGz => unpack_tar(
            flate2::read::GzDecoder::new(std::fs::File::open(src)?),
            dest,
            lim,
        ),
        Format::Zip => unpack_zip(src, dest, lim),
    }
}

/// The bag inside an unpacked tree: the directory holding metadata.yaml, else the one
/// .mcap file, else the one directory of .mcap files.
fn find_bag_root(dir: &Path) -> Result<PathBuf, UploadError> {
    let mut metas = Vec::new();
    let mut mcaps = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), 0)];
    while let Some((d, depth)) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let e = e?;
            let p = e.path();
            let ft = e.file_type()?;
            if ft.is_dir() && depth < 4 {
                stack.push((p, depth + 1));
            } else if ft.is_file() {
                if p.file_name().is_some_and(|n| n == "metadata.yaml") {
                    metas.push(d.clone());
                } else if p.extension().is_some_and(|x| x == "mcap") {
                    mcaps.push(p);
                }
            }
        }
    }
    match (metas.as_slice(), mcaps.as_slice()) {
        ([one], _) => Ok(one.clone()),
        ([], [one]) => Ok(one.clone()),
        ([], [first, ..]) if mcaps.iter().all(|m| m.parent() == first.parent()) => {
            Ok(first.parent().unwrap_or(dir).to_path_buf())
        }
        _ => Err(UploadError::NoBagInArchive),
    }
}

/// A bag checked and ready to move into `DATA/bags/<id>`.
pub struct Prepared {
    /// Directory to move into place (everything under it belongs to the bag).
    pub staged: tempfile::TempDir,
    /// The bag root, relative to `staged`.
    pub root_rel: PathBuf,
    pub format: Format,
    pub topics: Vec<Topic>,
    pub time_range: Option<(u64, u64)>,
}

/// Unpacks (if needed) and opens the upload as a bag; blocking.
pub fn prepare(
    layout: &Layout,
    upload: &Received,
    lim: ArchiveLimits,
) -> Result<Prepared, UploadError> {
    let format = sniff(&upload.file)?;
    let staged = tempfile::Builder::new()
        .prefix("bag-")
        .tempdir_in(layout.tmp())?;
    let root_rel = match format {
        Format::Mcap => {
            // Same filesystem: a rename, not a second copy of a large bag. The upload's temp
            // path is then gone, which its drop tolerates.
            std::fs::rename(&upload.file, staged.path().join("bag.mcap"))?;
            PathBuf::from("bag.mcap")
        }
        Format::Tar => {
            unpack_tar(std::fs::File::open(&upload.file)?, staged.path(), lim)?;
            find_bag_root(staged.path())?
                .strip_prefix(staged.path())
                .map(Path::to_path_buf)
                .unwrap_or_default()
        }
        Format::TarGz => {
            let gz = flate2::read::GzDecoder::new(std::fs::File::open(&upload.file)?);
            unpack_tar(gz, staged.path(), lim)?;
            find_bag_root(staged.path())?
                .strip_prefix(staged.path())
                .map(Path::to_path_buf)
                .unwrap_or_default()
        }
        Format::Zip => {
            unpack_zip(&upload.file, staged.path(), lim)?;
            find_bag_root(staged.path())?
                .strip_prefix(staged.path())
                .map(Path::to_path_buf)
                .unwrap_or_default()
        }
    };
    let bag = lidarlabel_worker::bag::Bag::open(&staged.path().join(&root_rel))
        .map_err(|e| UploadError::Bag(e.to_string()))?;
    let topics = bag
        .topics()
        .map_err(|e| UploadError::Bag(e.to_string()))?
        .into_iter()
        .map(|t| Topic {
            name: t.name,
            type_name: t.type_name,
            count: t.count,
        })
        .collect();
    let time_range = bag.time_range();
    drop(bag);
    Ok(Prepared {
        staged,
        root_rel,
        format,
        topics,
        time_range,
    })
}
