//! An uploaded archive: first byte picks .tar, .tar.gz or .zip, the rest is the file,
//! unpacked by the service's own code (the pipeline crate's `archive`) into a temporary
//! directory within small limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{unpack_archive, ArchiveKind, ArchiveLimits};

const LIMITS: ArchiveLimits = ArchiveLimits {
    max_entries: 64,
    max_bytes: 1 << 20,
};

/// Total bytes of the regular files under `dir`; panics on a link (none may be created).
fn written(dir: &std::path::Path) -> u64 {
    let mut total = 0;
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let ft = e.file_type().unwrap();
        assert!(!ft.is_symlink(), "unpacking created a link: {:?}", e.path());
        if ft.is_dir() {
            total += written(&e.path());
        } else {
            total += e.metadata().unwrap().len();
        }
    }
    total
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let kind = [ArchiveKind::Tar, ArchiveKind::TarGz, ArchiveKind::Zip][sel as usize % 3];
    let dir = tempfile::tempdir().expect("temp dir");
    let src = dir.path().join("upload");
    std::fs::write(&src, rest).expect("write input");
    let dest = dir.path().join("out");
    std::fs::create_dir(&dest).unwrap();
    let _ = unpack_archive(kind, &src, &dest, LIMITS);
    // Whatever the outcome, nothing beyond the limit was written, and only inside dest.
    assert!(written(&dest) <= LIMITS.max_bytes);
    let siblings: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(
        siblings.len(),
        2,
        "something was written beside the destination"
    );
});
