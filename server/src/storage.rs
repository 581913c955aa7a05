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
        "not a bag: expected an MCAP file, a ROS 1 bag, a rosbag2 SQLite3 file, or a rosbag2 directory packed as .tar, .tar.gz or .zip"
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
    #[error("the archive holds no bag (no metadata.yaml and no MCAP, ROS 1 or SQLite3 file)")]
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
    /// A ROS 1 bag (format 2.0).
    Ros1,
    /// A bare rosbag2 SQLite3 file.
    Sqlite3,
    Tar,
    TarGz,
    Zip,
}

impl Format {
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Mcap => "mcap",
            Format::Ros1 => "ros1",
            Format::Sqlite3 => "sqlite3",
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
    use lidarlabel_worker::bag::FileKind;
    match FileKind::sniff(head) {
        Some(FileKind::Mcap) => return Ok(Format::Mcap),
        Some(FileKind::Ros1) => return Ok(Format::Ros1),
        Some(FileKind::Sqlite3) => return Ok(Format::Sqlite3),
        None => {}
    }
    if head.starts_with(&[0x1f, 0x8b]) {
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

/// A relative path with only normal components, or the reason it is refused.
fn safe_path(name: &str) -> Result<PathBuf, UploadError> {
    let p = Path::new(name);
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::Normal(x) => out.push(x),
            Component::CurDir => {}
            _ => return Err(UploadError::UnsafeEntry(name.into())),
        }
    }
    Ok(out)
}

fn unpack_tar<R: Read>(r: R, dest: &Path, lim: ArchiveLimits) -> Result<(), UploadError> {
    let mut ar = tar::Archive::new(r);
    let (mut count, mut total) = (0usize, 0u64);
    for entry in ar
        .entries()
        .map_err(|e| UploadError::Archive(e.to_string()))?
    {
        let mut entry = entry.map_err(|e| UploadError::Archive(e.to_string()))?;
        count += 1;
        if count > lim.max_entries {
            return Err(UploadError::TooManyEntries(lim.max_entries));
        }
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        let rel = safe_path(&name)?;
        let kind = entry.header().entry_type();
        if kind.is_dir() {
            std::fs::create_dir_all(dest.join(&rel))?;
            continue;
        }
        if kind.is_pax_global_extensions()
            || kind.is_pax_local_extensions()
            || kind.is_gnu_longname()
        {
            continue;
        }
        if !kind.is_file() {
            return Err(UploadError::UnsafeEntry(name));
        }
        total += entry.header().size().unwrap_or(0);
        if total > lim.max_bytes {
            return Err(UploadError::UnpackedTooLarge(lim.max_bytes));
        }
        let target = dest.join(&rel);
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent)?;
        }
        let mut out = std::fs::File::create(&target)?;
        // Copy at most the declared size, so a lying header cannot write more.
        let copied = std::io::copy(&mut (&mut entry).take(lim.max_bytes), &mut out)?;
        if copied > lim.max_bytes {
            return Err(UploadError::UnpackedTooLarge(lim.max_bytes));
        }
    }
    Ok(())
}

fn unpack_zip(path: &Path, dest: &Path, lim: ArchiveLimits) -> Result<(), UploadError> {
    let f = std::fs::File::open(path)?;
    let mut z = zip::ZipArchive::new(f).map_err(|e| UploadError::Archive(e.to_string()))?;
    if z.len() > lim.max_entries {
        return Err(UploadError::TooManyEntries(lim.max_entries));
    }
    let mut total = 0u64;
    for i in 0..z.len() {
        let mut e = z
            .by_index(i)
            .map_err(|e| UploadError::Archive(e.to_string()))?;
        let name = e.name().to_string();
        let rel = safe_path(&name)?;
        if e.is_symlink() {
            return Err(UploadError::UnsafeEntry(name));
        }
        if e.is_dir() {
            std::fs::create_dir_all(dest.join(&rel))?;
            continue;
        }
        let target = dest.join(&rel);
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent)?;
        }
        let mut out = std::fs::File::create(&target)?;
        // The declared size can lie (zip bombs): count what is actually inflated.
        let budget = lim.max_bytes - total;
        let copied = std::io::copy(&mut (&mut e).take(budget + 1), &mut out)?;
        total += copied;
        if total > lim.max_bytes {
            return Err(UploadError::UnpackedTooLarge(lim.max_bytes));
        }
    }
    Ok(())
}

/// The bag inside an unpacked tree: the directory holding metadata.yaml, else the one bag
/// file (MCAP, ROS 1 or SQLite3, recognised by content), else the one directory of them.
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
                } else if lidarlabel_worker::bag::FileKind::of(&p)?.is_some() {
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
        Format::Mcap | Format::Ros1 | Format::Sqlite3 => {
            // Same filesystem: a rename, not a second copy of a large bag. The upload's temp
            // path is then gone, which its drop tolerates.
            let name = match format {
                Format::Ros1 => "bag.bag",
                Format::Sqlite3 => "bag.db3",
                _ => "bag.mcap",
            };
            std::fs::rename(&upload.file, staged.path().join(name))?;
            PathBuf::from(name)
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
