//! Object storage for bags and job outputs: an S3-compatible bucket through `object_store`
//! (`--storage s3://BUCKET[/PREFIX]`), or none, when the data directory is the storage.
//!
//! With a bucket the objects are the truth and each node's data directory is a cache of them.
//! Bags and committed datasets never change once written (a bag is its id's bytes, a dataset
//! is one attempt's directory), so a cached copy is never stale, and a copy appears by rename
//! only once complete. Keys mirror the data directory: `PREFIX/bags/<id>/…`,
//! `PREFIX/jobs/<id>/attempt-N/…`. A job's attempt keys are visible to nobody until the
//! database row that names them commits, so a half-uploaded attempt is never read.

use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::{StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as Key;
use object_store::{ObjectStore, WriteMultipart};

use crate::data_dir::Layout;

#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    #[error("storage {0:?}: only s3://BUCKET[/PREFIX] is supported (credentials and endpoint from AWS_* variables)")]
    Url(String),
    #[error("object storage: {0}")]
    Store(#[from] object_store::Error),
    #[error("object storage: {0}")]
    Io(#[from] std::io::Error),
    #[error("object storage: {key}: {message}")]
    Object { key: String, message: String },
}

impl BlobError {
    /// An error no retry mends: the object is not there, or what it holds is inconsistent.
    pub fn is_permanent(&self) -> bool {
        matches!(
            self,
            BlobError::Object { .. } | BlobError::Store(object_store::Error::NotFound { .. })
        )
    }
}

/// Files at least this large go up as multipart uploads, in parts of this size.
const PART: usize = 8 << 20;
/// Ranged reads in flight at once per fetched file.
const CONCURRENT_RANGES: usize = 4;
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
/// Files up to this size are fetched whole whatever is asked.
const SMALL: u64 = 1 << 20;
/// Footer record (opcode, length, summary start, summary offset start, CRC) + magic.
const MCAP_FOOTER: u64 = 1 + 8 + 8 + 8 + 4 + 8;

/// How a directory is fetched into the cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fetch {
    /// Every file whole (datasets: small, read whole).
    Whole,
    /// A bag: each indexed MCAP file by ranges into a sparse file (head, summary, footer, then
    /// the chunk records its index lists); any other file whole.
    Bag,
    /// What cutting a bag into parts reads: as `Bag`, but of the chunks only their message
    /// indexes and the chunks of the calibration (`bag::mcap_split_records`).
    Split,
    /// One part of a split bag: as `Bag`, only the chunks overlapping these log times
    /// (inclusive; `bag::mcap_window_records`).
    Window(u64, u64),
}

#[derive(Clone, Default)]
pub struct Blobs {
    remote: Option<Arc<Remote>>,
}

struct Remote {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    url: String,
    fetched: AtomicU64,
}

impl std::fmt::Debug for Blobs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.remote {
            Some(r) => write!(f, "Blobs({})", r.url),
            None => write!(f, "Blobs(data directory)"),
        }
    }
}

impl Blobs {
    /// `s3://BUCKET[/PREFIX]`; endpoint, region and credentials come from the usual `AWS_*`
    /// environment variables (`AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP=true` for a local server).
    pub fn parse(url: &str) -> Result<Blobs, BlobError> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| BlobError::Url(url.into()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(BlobError::Url(url.into()));
        }
        let store = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .build()?;
        Ok(Blobs {
            remote: Some(Arc::new(Remote {
                store: Arc::new(store),
                prefix: prefix.trim_matches('/').to_string(),
                url: url.into(),
                fetched: AtomicU64::new(0),
            })),
        })
    }

    pub fn is_remote(&self) -> bool {
        self.remote.is_some()
    }

    /// Bytes this process has read from the store so far.
    pub fn bytes_fetched(&self) -> u64 {
        self.remote
            .as_ref()
            .map_or(0, |r| r.fetched.load(Ordering::Relaxed))
    }

    /// Checks that the bucket answers (a list of the prefix), so that a wrong endpoint or
    /// credentials stop the process at start instead of failing the first upload.
    pub async fn check(&self) -> Result<(), BlobError> {
        if let Some(r) = &self.remote {
            let mut l = r.store.list(Some(&r.key("bags")));
            l.next().await.transpose()?;
        }
        Ok(())
    }

    /// Uploads every file under `local` to the keys of `rel` (multipart for large files).
    /// Returns the bytes sent. A no-op without a store.
    pub async fn put_dir(&self, local: &Path, rel: &str) -> Result<u64, BlobError> {
        let Some(r) = &self.remote else { return Ok(0) };
        let mut sent = 0;
        for (file, sub) in files_under(local)? {
            let key = r.key(&format!("{rel}/{sub}"));
            let len = std::fs::metadata(&file)?.len();
            if len < PART as u64 {
                let data = tokio::fs::read(&file).await?;
                r.store.put(&key, data.into()).await?;
            } else {
                let mut w =
                    WriteMultipart::new_with_chunk_size(r.store.put_multipart(&key).await?, PART);
                let sent = async {
                    let mut f = tokio::fs::File::open(&file).await?;
                    let mut buf = vec![0u8; PART];
                    loop {
                        use tokio::io::AsyncReadExt;
                        let n = f.read(&mut buf).await?;
                        if n == 0 {
                            return Ok::<_, BlobError>(());
                        }
                        w.wait_for_capacity(2).await?;
                        w.write(&buf[..n]);
                    }
                }
                .await;
                match sent {
                    // An unfinished multipart upload costs storage until it is aborted.
                    Err(e) => {
                        let _ = w.abort().await;
                        return Err(e);
                    }
                    Ok(()) => {
                        w.finish().await?;
                    }
                }
            }
            sent += len;
        }
        Ok(sent)
    }

    /// Deletes every key under `rel`. A no-op without a store.
    pub async fn delete_dir(&self, rel: &str) -> Result<(), BlobError> {
        let Some(r) = &self.remote else { return Ok(()) };
        let keys: Vec<_> = r
            .store
            .list(Some(&r.key(rel)))
            .map_ok(|m| m.location)
            .try_collect()
            .await?;
        for k in keys {
            r.store.delete(&k).await?;
        }
        Ok(())
    }

    /// The attempt directories of a job in the store other than `keep` (killed workers'
    /// partial uploads), deleted.
    pub async fn delete_other_attempts(&self, job: &str, keep: &str) -> Result<(), BlobError> {
        let Some(r) = &self.remote else { return Ok(()) };
        let keep = r.key(keep);
        let keys: Vec<_> = r
            .store
            .list(Some(&r.key(&format!("jobs/{job}"))))
            .map_ok(|m| m.location)
            .try_collect()
            .await?;
        for k in keys.into_iter().filter(|k| !k.prefix_matches(&keep)) {
            r.store.delete(&k).await?;
        }
        Ok(())
    }

    /// The local path of `rel`, fetched from the store into the data directory first when it
    /// is not there yet. Without a store, the data directory's path.
    pub async fn local(
        &self,
        layout: &Layout,
        rel: &str,
        how: Fetch,
    ) -> Result<PathBuf, BlobError> {
        Ok(self.local_as(layout, rel, rel, how).await?.0)
    }

    /// As [`Blobs::local`], into `dest_rel` instead of `rel` (a part of a bag is not the bag),
    /// with the bytes read from the store.
    pub async fn local_as(
        &self,
        layout: &Layout,
        rel: &str,
        dest_rel: &str,
        how: Fetch,
    ) -> Result<(PathBuf, u64), BlobError> {
        let dest = layout.abs(dest_rel);
        let Some(r) = &self.remote else {
            return Ok((layout.abs(rel), 0));
        };
        if dest.exists() {
            return Ok((dest, 0));
        }
        let mut bytes = 0;
        let prefix = r.key(rel);
        let objects: Vec<_> = r.store.list(Some(&prefix)).try_collect().await?;
        if objects.is_empty() {
            return Err(BlobError::Object {
                key: prefix.to_string(),
                message: "not in the store".into(),
            });
        }
        let staging = tempfile::Builder::new()
            .prefix("fetch-")
            .tempdir_in(layout.tmp())?;
        for o in &objects {
            let sub = o
                .location
                .prefix_match(&prefix)
                .map(|parts| parts.map(|p| p.as_ref().to_string()).collect::<Vec<_>>())
                .unwrap_or_default();
            if sub.is_empty() || sub.iter().any(|p| p == ".." || p == ".") {
                continue;
            }
            let path = sub
                .iter()
                .fold(staging.path().to_path_buf(), |p, s| p.join(s));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent)?;
            }
            let size = o.size;
            bytes += match how {
                Fetch::Whole => {
                    r.fetch_ranges(&o.location, &path, size, whole_object(size))
                        .await?
                }
                indexed => r.fetch_indexed(&o.location, size, &path, indexed).await?,
            };
        }
        std::fs::create_dir_all(dest.parent().unwrap_or(&layout.root))?;
        let staged = staging.keep();
        crate::data_dir::sync_tree(&staged)?;
        if let Err(e) = std::fs::rename(&staged, &dest) {
            let _ = std::fs::remove_dir_all(&staged);
            // Another thread or process of this node fetched it meanwhile.
            if !dest.exists() {
                return Err(e.into());
            }
        }
        Ok((dest, bytes))
    }
}

impl Remote {
    fn key(&self, rel: &str) -> Key {
        let rel = rel.trim_matches('/');
        if self.prefix.is_empty() {
            Key::from(rel)
        } else {
            Key::from(format!("{}/{rel}", self.prefix))
        }
    }

    /// Writes the given ranges of `key` into `path` (created with the object's size, so what
    /// is not fetched is a hole), `CONCURRENT_RANGES` at a time.
    async fn fetch_ranges(
        &self,
        key: &Key,
        path: &Path,
        size: u64,
        ranges: Vec<Range<u64>>,
    ) -> Result<u64, BlobError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)?;
        file.set_len(size)?;
        // Whole-object ranges of a big file are split, so that one read is at most a part.
        let ranges: Vec<Range<u64>> = ranges
            .into_iter()
            .flat_map(|r| {
                let step = PART as u64;
                (r.start..r.end)
                    .step_by(PART)
                    .map(move |s| s..(s + step).min(r.end))
                    .collect::<Vec<_>>()
            })
            .collect();
        let file = &file;
        futures_util::stream::iter(ranges)
            .map(|r| async move {
                let bytes = self.store.get_range(key, r.clone()).await?;
                if bytes.len() as u64 != r.end - r.start {
                    return Err(BlobError::Object {
                        key: key.to_string(),
                        message: format!("range {r:?} returned {} bytes", bytes.len()),
                    });
                }
                self.fetched
                    .fetch_add(bytes.len() as u64, Ordering::Relaxed);
                file.write_all_at(&bytes, r.start)?;
                Ok(bytes.len() as u64)
            })
            .buffer_unordered(CONCURRENT_RANGES)
            .try_collect::<Vec<u64>>()
            .await
            .map(|v| v.into_iter().sum())
    }

    /// An MCAP file with a chunk index: its head, summary and footer, then the chunk records
    /// the index lists (what `Bag::read` touches); anything else whole.
    async fn fetch_indexed(
        &self,
        key: &Key,
        size: u64,
        path: &Path,
        how: Fetch,
    ) -> Result<u64, BlobError> {
        let whole = || self.fetch_ranges(key, path, size, whole_object(size));
        if size < MCAP_FOOTER + MCAP_MAGIC.len() as u64 + 64 {
            return whole().await;
        }
        let head = self.store.get_range(key, 0..8).await?;
        self.fetched.fetch_add(head.len() as u64, Ordering::Relaxed);
        let mut bytes = head.len() as u64;
        // A cut reads indexes only: a file without them (not an MCAP, or one without a
        // summary) is not fetched for it, and the bag is then labelled whole. Small files
        // (rosbag2's metadata.yaml) come whole.
        let skip = how == Fetch::Split && size > SMALL;
        if head.as_ref() != MCAP_MAGIC {
            if skip {
                return Ok(bytes);
            }
            return Ok(bytes + whole().await?);
        }
        let tail = self.store.get_range(key, size - MCAP_FOOTER..size).await?;
        self.fetched.fetch_add(tail.len() as u64, Ordering::Relaxed);
        bytes += tail.len() as u64;
        let summary_start = tail
            .get(9..17)
            .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
            .unwrap_or(0);
        if tail.first() != Some(&0x02) || summary_start == 0 || summary_start >= size {
            if skip {
                return Ok(bytes);
            }
            return Ok(bytes + whole().await?);
        }
        bytes += self
            .fetch_ranges(key, path, size, vec![0..8, summary_start..size])
            .await?;
        let file = path.to_path_buf();
        let chunks = tokio::task::spawn_blocking(move || {
            use lidarlabel_worker::{mcap_chunk_records, mcap_split_records, mcap_window_records};
            match how {
                Fetch::Split => mcap_split_records(&file),
                Fetch::Window(first, last) => mcap_window_records(&file, first, last),
                _ => mcap_chunk_records(&file),
            }
        })
        .await
        .map_err(|e| BlobError::Object {
            key: key.to_string(),
            message: e.to_string(),
        })?
        .map_err(|e| BlobError::Object {
            key: key.to_string(),
            message: e.to_string(),
        })?;
        let Some(chunks) = chunks else {
            if skip {
                return Ok(bytes);
            }
            return Ok(bytes + whole().await?);
        };
        let mut ranges = Vec::with_capacity(chunks.len());
        for (off, len) in chunks {
            let end = off.checked_add(len).filter(|&e| e <= size);
            let Some(end) = end else {
                return Err(BlobError::Object {
                    key: key.to_string(),
                    message: format!("chunk at {off} (+{len}) past the end of {size} bytes"),
                });
            };
            ranges.push(off..end);
        }
        // An index may list a chunk many times or overlap them: each byte is fetched once, so
        // no index makes a fetch larger than the object.
        ranges.sort_by_key(|r| r.start);
        let mut merged: Vec<Range<u64>> = Vec::with_capacity(ranges.len());
        for r in ranges {
            match merged.last_mut() {
                Some(last) if r.start <= last.end => last.end = last.end.max(r.end),
                _ => merged.push(r),
            }
        }
        Ok(bytes + self.fetch_ranges(key, path, size, merged).await?)
    }
}

/// The one range of a whole object.
fn whole_object(size: u64) -> Vec<Range<u64>> {
    std::iter::once(0..size).collect()
}

/// Every regular file under `dir` with its path relative to `dir` ('/'-separated).
fn files_under(dir: &Path) -> std::io::Result<Vec<(PathBuf, String)>> {
    let mut out = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), String::new())];
    while let Some((d, rel)) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            let sub = if rel.is_empty() {
                name
            } else {
                format!("{rel}/{name}")
            };
            let ft = e.file_type()?;
            if ft.is_dir() {
                stack.push((e.path(), sub));
            } else if ft.is_file() {
                out.push((e.path(), sub));
            }
        }
    }
    out.sort();
    Ok(out)
}
