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
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use crate::job_db::Topic;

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
    /// What unpacking refused ([`ArchiveError`], never its `Io`, which is [`UploadError::Io`]).
    #[error(transparent)]
    Archive(ArchiveError),
    #[error("the archive holds no bag (no metadata.yaml and no MCAP, ROS 1 or SQLite3 file)")]
    NoBagInArchive,
    #[error("invalid bag: {0}")]
    Bag(String),
    #[error("upload interrupted: {0}")]
    Body(String),
    #[error("not enough free disk space for the upload: it needs {needed} bytes, {free} bytes are free and {reserve} bytes are kept in reserve by the server; nothing was stored")]
    InsufficientStorage {
        needed: u64,
        free: u64,
        reserve: u64,
    },
    #[error("free disk space fell to {free} bytes during the upload, below the reserve of {reserve} bytes the server keeps; nothing was stored")]
    DiskFull { free: u64, reserve: u64 },
    #[error("the upload sent nothing for {0} s, the server's limit; nothing was stored")]
    IdleTimeout(u64),
    #[error("storage: {0}")]
    Io(#[from] std::io::Error),
}

#[derive(Debug, Clone)]
pub struct Layout {
    pub root: PathBuf,
    /// The object store behind `bags/` and `jobs/`, when there is one (then the directory is
    /// this node's cache of it).
    pub blobs: crate::bucket::Blobs,
}

impl Layout {
    pub fn new(root: &Path) -> std::io::Result<Layout> {
        for d in ["bags", "jobs", "tmp"] {
            std::fs::create_dir_all(root.join(d))?;
        }
        Ok(Layout {
            root: root.to_path_buf(),
            blobs: Default::default(),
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
    /// The local path of a stored bag (`bags/<id>/...`), fetched from the object store into
    /// this node's cache first where there is one.
    pub async fn local_bag(&self, bag_path: &str) -> Result<PathBuf, crate::bucket::BlobError> {
        let dir: Vec<&str> = bag_path.splitn(3, '/').take(2).collect();
        self.blobs
            .local(self, &dir.join("/"), crate::bucket::Fetch::Bag)
            .await?;
        Ok(self.abs(bag_path))
    }
    /// The local path of a committed dataset directory (`jobs/<id>/attempt-N`), likewise.
    pub async fn local_dataset(&self, rel: &str) -> Result<PathBuf, crate::bucket::BlobError> {
        self.blobs
            .local(self, rel, crate::bucket::Fetch::Whole)
            .await
    }
    pub fn attempt_dir(&self, job: &str, attempt: u32) -> String {
        format!("jobs/{job}/attempt-{attempt}")
    }
    /// Clears uploads left by a crash.
    /// Removes the leftovers in `tmp/` not modified for `grace` (zero: all of them).
    pub fn clear_tmp(&self, grace: std::time::Duration) -> std::io::Result<()> {
        for e in std::fs::read_dir(self.tmp())? {
            let e = e?;
            if !is_stale(&e, grace) {
                continue;
            }
            let p = e.path();
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
        Ok(())
    }
}

/// Whether a directory entry was last modified more than `grace` ago (always, for zero).
pub fn is_stale(e: &std::fs::DirEntry, grace: std::time::Duration) -> bool {
    grace.is_zero()
        || e.metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|age| age > grace)
}

/// Flushes a directory's entries, so that a rename into it survives a power cut.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// Flushes every file and directory under `dir` (a staged bag is a few files at most).
pub fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let ft = e.file_type()?;
        if ft.is_dir() {
            sync_tree(&e.path())?;
        } else if ft.is_file() {
            std::fs::File::open(e.path())?.sync_all()?;
        }
    }
    sync_dir(dir)
}

/// Moves a staged bag to `DATA/<dir_rel>` durably: its files first, then the rename, then the
/// directory that now names it. The database row is written only after this, so a crash
/// leaves at worst an unrecorded directory, which the next start removes.
pub fn place(layout: &Layout, staged: &Path, dir_rel: &str) -> std::io::Result<()> {
    sync_tree(staged)?;
    let dest = layout.abs(dir_rel);
    std::fs::rename(staged, &dest)?;
    sync_dir(dest.parent().unwrap_or(&layout.root))
}

/// A finished, hashed upload in `DATA/tmp`, deleted on drop unless moved into place.
pub struct Received {
    pub file: tempfile::TempPath,
    pub size: u64,
    pub sha256: String,
}

/// Free space of the filesystem holding a directory, as an unprivileged process may use it.
pub fn free_bytes(dir: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes())
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `c` is a NUL-terminated path and `st` is a valid out-pointer; statvfs fills it
    // completely when it returns 0.
    let rc = unsafe { libc::statvfs(c.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: initialised by the successful call above.
    let st = unsafe { st.assume_init() };
    #[allow(clippy::unnecessary_cast)] // the field types differ between platforms
    Ok((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

/// Keeps `reserve` bytes of the data directory's filesystem free, so that a big upload
/// cannot starve the database (which needs room to commit) or the job outputs.
#[derive(Debug, Clone)]
pub struct DiskGuard {
    pub dir: PathBuf,
    pub reserve: u64,
}

impl DiskGuard {
    /// Refuses an upload of `needed` bytes unless it fits above the reserve.
    pub fn admit(&self, needed: u64) -> Result<(), UploadError> {
        let free = free_bytes(&self.dir)?;
        if free < needed.saturating_add(self.reserve) {
            return Err(UploadError::InsufficientStorage {
                needed,
                free,
                reserve: self.reserve,
            });
        }
        Ok(())
    }
    /// Fails once the free space is below the reserve (others write to the same disk).
    pub fn still_free(&self) -> Result<(), UploadError> {
        let free = free_bytes(&self.dir)?;
        if free < self.reserve {
            return Err(UploadError::DiskFull {
                free,
                reserve: self.reserve,
            });
        }
        Ok(())
    }
}

/// How many bytes are written between two looks at the free space.
const DISK_CHECK_EVERY: u64 = 8 << 20;

/// Streams chunks into a temporary file, hashing them, refusing more than `limit` bytes, and
/// stopping when the disk's free space falls below the guard's reserve.
pub struct Receiver {
    file: tokio::fs::File,
    path: tempfile::TempPath,
    hasher: Sha256,
    size: u64,
    limit: u64,
    disk: DiskGuard,
    next_check: u64,
}

impl Receiver {
    pub async fn new(
        layout: &Layout,
        limit: u64,
        disk: DiskGuard,
    ) -> Result<Receiver, UploadError> {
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
            disk,
            next_check: 0,
        })
    }
    pub async fn push(&mut self, chunk: &[u8]) -> Result<(), UploadError> {
        self.size += chunk.len() as u64;
        if self.size > self.limit {
            return Err(UploadError::TooLarge { limit: self.limit });
        }
        if self.size >= self.next_check {
            self.disk.still_free()?;
            self.next_check = self.size + DISK_CHECK_EVERY;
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
    use lidarlabel_worker::FileKind;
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

pub use lidarlabel_worker::ArchiveLimits;
use lidarlabel_worker::{ArchiveError, ArchiveKind};

impl From<ArchiveError> for UploadError {
    fn from(e: ArchiveError) -> Self {
        match e {
            ArchiveError::Io(e) => UploadError::Io(e),
            other => UploadError::Archive(other),
        }
    }
}

/// Unpacks a .tar, .tar.gz or .zip upload into `dest` (an empty directory), within `lim`
/// ([`lidarlabel_worker::unpack_archive`]); a bag file is no archive.
pub fn unpack_archive(
    format: Format,
    src: &Path,
    dest: &Path,
    lim: ArchiveLimits,
) -> Result<(), UploadError> {
    let kind = match format {
        Format::Mcap | Format::Ros1 | Format::Sqlite3 => return Err(UploadError::UnknownFormat),
        Format::Tar => ArchiveKind::Tar,
        Format::TarGz => ArchiveKind::TarGz,
        Format::Zip => ArchiveKind::Zip,
    };
    Ok(lidarlabel_worker::unpack_archive(kind, src, dest, lim)?)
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
                } else if lidarlabel_worker::FileKind::of(&p)?.is_some() {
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
        Format::Tar | Format::TarGz | Format::Zip => {
            unpack_archive(format, &upload.file, staged.path(), lim)?;
            find_bag_root(staged.path())?
                .strip_prefix(staged.path())
                .map(Path::to_path_buf)
                .unwrap_or_default()
        }
    };
    // The message names the bag's files as the upload holds them, never where the server
    // staged them.
    let staged_prefix = format!("{}/", staged.path().display());
    let bad = |e: lidarlabel_worker::BagError| {
        UploadError::Bag(e.to_string().replace(&staged_prefix, ""))
    };
    let bag = lidarlabel_worker::Bag::open(&staged.path().join(&root_rel)).map_err(bad)?;
    let topics = bag
        .topics()
        .map_err(bad)?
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_bytes_is_the_filesystem_s() {
        let dir = tempfile::tempdir().unwrap();
        let free = free_bytes(dir.path()).unwrap();
        assert!(free > 0);
        // A file of 4 MB, synced, takes about that much of it (other writers aside).
        let after = {
            let f = std::fs::File::create(dir.path().join("x")).unwrap();
            std::io::Write::write_all(&mut &f, &vec![7u8; 4 << 20]).unwrap();
            f.sync_all().unwrap();
            free_bytes(dir.path()).unwrap()
        };
        assert!(after < free, "{after} >= {free}");
        assert!(free_bytes(&dir.path().join("missing")).is_err());
    }

    #[tokio::test]
    async fn an_upload_stops_when_the_disk_falls_below_the_reserve_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout::new(dir.path()).unwrap();
        let guard = DiskGuard {
            dir: dir.path().to_path_buf(),
            reserve: 0,
        };
        assert!(guard.admit(1 << 20).is_ok());
        let mut rx = Receiver::new(&layout, u64::MAX, guard).await.unwrap();
        let chunk = vec![1u8; 1 << 20];
        for _ in 0..9 {
            rx.push(&chunk).await.unwrap();
        }
        assert_eq!(std::fs::read_dir(layout.tmp()).unwrap().count(), 1);
        // Someone else fills the disk: seen at the next look (every 8 MB written).
        rx.disk.reserve = u64::MAX;
        let mut err = None;
        for _ in 0..9 {
            if let Err(e) = rx.push(&chunk).await {
                err = Some(e);
                break;
            }
        }
        let err = err.expect("the upload went on with the disk below the reserve");
        assert!(
            matches!(
                err,
                UploadError::DiskFull {
                    reserve: u64::MAX,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("nothing was stored"));
        drop(rx);
        assert_eq!(std::fs::read_dir(layout.tmp()).unwrap().count(), 0);
        let refused = DiskGuard {
            dir: dir.path().to_path_buf(),
            reserve: u64::MAX / 2,
        }
        .admit(10);
        assert!(
            matches!(
                refused,
                Err(UploadError::InsufficientStorage { needed: 10, .. })
            ),
            "{refused:?}"
        );
    }
}
