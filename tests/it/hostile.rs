//! Hostile input, one crafted file per class: a typed refusal that names the problem (CLI exit
//! 1 with one line, or an HTTP 4xx JSON error from the real server on loopback), no panic,
//! and no allocation or disk use beyond the configured limits. Inputs the fuzzers found are
//! replayed from tests/regressions/.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::service::{serve, Reply, Server};
use common::{bag, lidarlabel, scratch};
use lidarlabel_worker::{
    msgs,
    msgs::{types, CompressedImage, PointCloud2},
};
use serde_json::json;

// ---- crafted files ----------------------------------------------------------------------

/// A PNG of only its signature and IHDR: it declares `w`×`h` pixels and holds none.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend_from_slice(&13u32.to_be_bytes());
    png.extend_from_slice(&ihdr);
    png.extend_from_slice(&crc32(&ihdr).to_be_bytes());
    png
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// One ustar entry, written by hand so that entries a well-behaved writer refuses to make
/// (`..`, absolute paths, links, lying sizes) can be made. `declared` overrides the size.
fn tar_entry(out: &mut Vec<u8>, name: &str, kind: u8, data: &[u8], link: &str, declared: u64) {
    let mut h = [0u8; 512];
    h[..name.len()].copy_from_slice(name.as_bytes());
    h[100..107].copy_from_slice(b"0000644");
    h[108..115].copy_from_slice(b"0000000");
    h[116..123].copy_from_slice(b"0000000");
    h[124..135].copy_from_slice(format!("{declared:011o}").as_bytes());
    h[136..147].copy_from_slice(b"00000000000");
    h[148..156].copy_from_slice(b"        ");
    h[156] = kind;
    h[157..157 + link.len()].copy_from_slice(link.as_bytes());
    h[257..263].copy_from_slice(b"ustar\0");
    h[263..265].copy_from_slice(b"00");
    let sum: u32 = h.iter().map(|&b| b as u32).sum();
    h[148..156].copy_from_slice(format!("{sum:06o}\0 ").as_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out.resize(out.len().div_ceil(512) * 512, 0);
}

fn tar_file(out: &mut Vec<u8>, name: &str, data: &[u8]) {
    tar_entry(out, name, b'0', data, "", data.len() as u64);
}

fn tar_end(mut out: Vec<u8>) -> Vec<u8> {
    out.extend_from_slice(&[0u8; 1024]);
    out
}

/// A zip of stored entries: (name, data, declared uncompressed size, unix mode).
fn zip_of(entries: &[(&str, &[u8], u32, u32)]) -> Vec<u8> {
    let (mut out, mut central) = (Vec::new(), Vec::new());
    for &(name, data, declared, mode) in entries {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let common = |v: &mut Vec<u8>| {
            v.extend_from_slice(&20u16.to_le_bytes()); // version needed
            v.extend_from_slice(&0u16.to_le_bytes()); // flags
            v.extend_from_slice(&0u16.to_le_bytes()); // stored
            v.extend_from_slice(&0u32.to_le_bytes()); // time, date
            v.extend_from_slice(&crc.to_le_bytes());
            v.extend_from_slice(&(data.len() as u32).to_le_bytes());
            v.extend_from_slice(&declared.to_le_bytes());
            v.extend_from_slice(&(name.len() as u16).to_le_bytes());
            v.extend_from_slice(&0u16.to_le_bytes()); // extra
        };
        out.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        common(&mut out);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&(0x0300u16 | 20).to_le_bytes()); // made by unix
        common(&mut central);
        central.extend_from_slice(&[0; 6]); // comment len, disk, internal attributes
        central.extend_from_slice(&(mode << 16).to_le_bytes());
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    let n = entries.len() as u16;
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}

const FILE: u32 = 0o100644;

/// Runs a short Python program (the standard library's zipfile/gzip make real bombs) that
/// writes its file to argv[1].
fn python(script: &str, out: &Path) {
    let st = Command::new(common::python())
        .args(["-c", script, out.to_str().unwrap()])
        .status()
        .expect("python3");
    assert!(st.success(), "python3 failed making {}", out.display());
}

/// Copies an MCAP, passing each message's payload through `f` (by schema name).
fn rewrite_mcap(src: &Path, dst: &Path, f: impl Fn(&str, &[u8]) -> Vec<u8>) {
    let data = std::fs::read(src).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    for m in mcap::MessageStream::new(&data).unwrap() {
        let mut m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap().name.clone();
        m.data = f(&schema, &m.data).into();
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
}

/// The CLI's failure contract: exit 1, one line, nothing at --out; returns the line.
fn cli_fails(bag: &Path, dir: &Path, extra: &[&str]) -> String {
    let out = dir.join("out");
    let model = common::shared().join("models/yolox_nano.onnx");
    let mut args = vec![
        "run",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = lidarlabel(&args);
    let stderr = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(
        o.status.code(),
        Some(1),
        "an error exit, not a crash: {stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "one line, got: {stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(!out.exists(), "nothing at --out");
    stderr
}

fn error_of(r: &Reply, status: u16, code: &str) -> String {
    assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
    let e = r.json();
    assert_eq!(e["error"]["code"], code, "{e}");
    e["error"]["message"].as_str().unwrap().to_string()
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Nothing was stored and nothing is left over.
fn nothing_stored(s: &Server) {
    assert_eq!(s.get("/api/v1/bags").json()["bags"], json!([]));
    let left = files_under(&s.data.join("tmp"));
    assert!(left.is_empty(), "left in tmp: {left:?}");
    let bags = files_under(&s.data.join("bags"));
    assert!(bags.is_empty(), "left in bags: {bags:?}");
}

/// Peak resident memory of a process (VmHWM), bytes.
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace()
        .nth(1)
        .unwrap()
        .parse::<u64>()
        .unwrap()
        * 1024
}

// ---- images ---------------------------------------------------------------------------

#[test]
fn image_headers_declaring_huge_sizes_are_refused_before_decoding() {
    use lidarlabel_worker::{decode_compressed, decode_raw, MAX_IMAGE_PIXELS};
    let compressed = |data: Vec<u8>| CompressedImage {
        header: Default::default(),
        format: "png".into(),
        data,
    };
    // The PNG holds no pixel data at all: refused on its header's numbers, not by a decoder
    // running out of input (or of memory).
    let e = decode_compressed(&compressed(png_header(100_000, 100_000)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("100000x100000") && e.contains("exceeds the limit"),
        "{e}"
    );
    // A thin strip within the pixel budget but past the side limit.
    let e = decode_compressed(&compressed(png_header(1_000_000, 1)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("1000000x1") && e.contains("16384 a side"), "{e}");
    // A real nuScenes JPEG with its frame header patched to 60000 × 60000.
    let dir = common::shared().join("data/nuscenes");
    let jpg = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "jpg"))
        .unwrap();
    let mut j = std::fs::read(&jpg).unwrap();
    let ok = decode_compressed(&compressed(j.clone())).unwrap();
    assert_eq!((ok.width, ok.height), (1600, 900));
    let sof = j
        .windows(2)
        .position(|w| w[0] == 0xff && (w[1] == 0xc0 || w[1] == 0xc2))
        .unwrap();
    j[sof + 5..sof + 7].copy_from_slice(&60000u16.to_be_bytes());
    j[sof + 7..sof + 9].copy_from_slice(&60000u16.to_be_bytes());
    let e = decode_compressed(&compressed(j)).unwrap_err().to_string();
    assert!(
        e.contains("60000x60000") && e.contains("exceeds the limit"),
        "{e}"
    );
    // Raw images: the limit, and data shorter than step × height.
    let raw = |w: u32, h: u32, step: u32, n: usize| msgs::Image {
        header: Default::default(),
        height: h,
        width: w,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step,
        data: vec![0; n],
    };
    let side = (MAX_IMAGE_PIXELS as f64).sqrt() as u32;
    let e = decode_raw(&raw(side + 1, side, (side + 1) * 3, 0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("exceeds the limit"), "{e}");
    let e = decode_raw(&raw(1242, 375, 1242 * 3, 1242 * 3 * 374))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("needs 1397250 bytes, message has 1393524"),
        "{e}"
    );
    let e = decode_raw(&raw(0, 375, 0, 0)).unwrap_err().to_string();
    assert!(e.contains("0x375") && e.contains("empty"), "{e}");
}

#[test]
fn a_bag_with_a_png_bomb_fails_the_run_with_the_reason() {
    let dir = scratch("hostile-png");
    let src = bag("kitti_dev_jpeg_zstd").join("kitti_dev_jpeg_zstd.mcap");
    let p = dir.path().join("bomb.mcap");
    rewrite_mcap(&src, &p, |schema, data| {
        if schema != types::COMPRESSED_IMAGE {
            return data.to_vec();
        }
        let mut m: CompressedImage = msgs::decode(types::COMPRESSED_IMAGE, data).unwrap();
        m.format = "png".into();
        m.data = png_header(100_000, 100_000);
        msgs::encode(&m)
    });
    let e = cli_fails(&p, dir.path(), &[]);
    assert!(
        e.contains("100000x100000") && e.contains("exceeds the limit"),
        "{e}"
    );
}

// ---- point clouds ---------------------------------------------------------------------

#[test]
fn a_cloud_whose_point_step_times_width_wraps_32_bits_is_refused() {
    let dir = scratch("hostile-cloud");
    let src = bag("kitti_dev").join("kitti_dev.mcap");
    let p = dir.path().join("wrap.mcap");
    rewrite_mcap(&src, &p, |schema, data| {
        if schema != types::POINT_CLOUD2 {
            return data.to_vec();
        }
        let mut m: PointCloud2 = msgs::decode(types::POINT_CLOUD2, data).unwrap();
        // 65537 × 65536 = 2^32 + 65536: a decoder multiplying in 32 bits gets 65536 and
        // would read 65537 points out of 64 KiB.
        m.height = 1;
        m.width = 65537;
        m.point_step = 65536;
        m.row_step = 65536;
        m.data.truncate(65536);
        msgs::encode(&m)
    });
    let e = cli_fails(&p, dir.path(), &[]);
    assert!(
        e.contains("row_step 65536 is less than width 65537 × point_step 65536"),
        "{e}"
    );
}

// ---- configs --------------------------------------------------------------------------

#[test]
fn configs_bounding_loops_and_threads_name_the_field() {
    use lidarlabel_worker::Config;
    for (text, field) in [
        (
            r#"{"denoise": {"max_iterations": 100000000}}"#,
            "denoise.max_iterations",
        ),
        (
            r#"{"detector": {"intra_threads": 100000}}"#,
            "detector.intra_threads",
        ),
        (r#"{"threads": 100000}"#, "threads"),
        (r#"{"denoise": {"k": 1000000}}"#, "denoise.k"),
        (
            r#"{"detector": {"input_size": 1048576}}"#,
            "detector.input_size",
        ),
    ] {
        let e = Config::from_json(text).unwrap_err().to_string();
        assert!(e.contains(field), "{text}: {e}");
    }
    // The CLI says the same in one line.
    let dir = scratch("hostile-cfg");
    let cfg = dir.path().join("c.json");
    std::fs::write(&cfg, r#"{"denoise": {"max_iterations": 100000000}}"#).unwrap();
    let e = cli_fails(
        &bag("kitti_dev"),
        dir.path(),
        &["--config", cfg.to_str().unwrap()],
    );
    assert!(
        e.contains("denoise.max_iterations") && e.contains("1..=10000"),
        "{e}"
    );
}

#[test]
fn job_configs_refused_by_the_schema_or_by_serde_name_the_field() {
    let dir = scratch("hostile-job");
    let s = serve(&dir.path().join("data"), &["--workers", "0"]);
    for (config, field, words) in [
        (
            json!({"denoise": {"k": 2.0}}),
            "/denoise/k",
            "non-negative integer",
        ),
        (json!({"threads": 4.0}), "/threads", "non-negative integer"),
        // These two the schema now bounds as validate() does; its message names the maximum.
        (
            json!({"denoise": {"max_iterations": 1_000_000}}),
            "/denoise/max_iterations",
            "maximum of 10000",
        ),
        (
            json!({"detector": {"intra_threads": 5000}}),
            "/detector/intra_threads",
            "maximum of 256",
        ),
    ] {
        let r = s.post_json(
            "/api/v1/jobs",
            &json!({"bag": "bag-none", "config": config}),
        );
        let message = error_of(&r, 422, "invalid_config");
        assert_eq!(r.json()["error"]["field"], field, "{config}");
        assert!(
            message.contains(field) && message.contains(words),
            "{message}"
        );
    }
}

// ---- archives through the server --------------------------------------------------------

fn limited_server(dir: &Path) -> Server {
    serve(
        &dir.join("data"),
        &[
            "--workers",
            "0",
            "--max-unpacked-bytes",
            "16000000",
            "--max-archive-entries",
            "50",
        ],
    )
}

#[test]
fn archive_entries_escaping_the_bag_are_refused() {
    let dir = scratch("hostile-escape");
    let s = limited_server(dir.path());
    let mcap = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    let mut cases: Vec<(&str, Vec<u8>, &str)> = Vec::new();
    for (what, name, kind, link) in [
        ("dotdot", "bag/../../escaped.txt", b'0', ""),
        ("absolute", "/tmp/lidarlabel-escaped.txt", b'0', ""),
        ("symlink", "bag/passwd", b'2', "/etc/passwd"),
        ("hardlink", "bag/hard", b'1', "bag/kitti_dev.mcap"),
        ("device", "bag/null", b'3', ""),
    ] {
        let mut t = Vec::new();
        tar_file(&mut t, "bag/kitti_dev.mcap", &mcap[..4096]);
        tar_entry(
            &mut t,
            name,
            kind,
            if kind == b'0' { b"x" } else { b"" },
            link,
            u64::from(kind == b'0'),
        );
        cases.push((what, tar_end(t), name));
    }
    for (what, name, mode) in [
        ("zip dotdot", "../../escaped.txt", FILE),
        ("zip absolute", "/tmp/lidarlabel-escaped.txt", FILE),
        ("zip symlink", "bag/passwd", 0o120777),
    ] {
        let z = zip_of(&[
            ("bag/kitti_dev.mcap", &mcap[..4096], 4096, FILE),
            (name, b"/etc/passwd", 11, mode),
        ]);
        cases.push((what, z, name));
    }
    for (what, body, name) in &cases {
        let m = error_of(&s.put_bytes("/api/v1/bags", body), 422, "invalid_archive");
        assert!(
            m.contains(name) && m.contains("unsafe archive entry"),
            "{what}: {m}"
        );
    }
    assert!(!dir.path().join("escaped.txt").exists());
    assert!(!Path::new("/tmp/lidarlabel-escaped.txt").exists());
    nothing_stored(&s);
}

#[test]
fn archive_bombs_are_refused_by_their_declared_and_expanded_sizes() {
    let dir = scratch("hostile-bombs");
    let s = limited_server(dir.path());
    // A zip whose central directory declares 4 GB: refused before anything is inflated.
    let z = zip_of(&[("bag/big.mcap", b"\x89MCAP0\r\n", u32::MAX, FILE)]);
    let m = error_of(&s.put_bytes("/api/v1/bags", &z), 413, "too_large");
    assert!(m.contains("unpacks to more than 16000000 bytes"), "{m}");
    // A real deflate bomb: 200 MB of zeros in 200 KB, declared honestly...
    let bomb = dir.path().join("bomb.zip");
    python(
        "import sys, zipfile\n\
         with zipfile.ZipFile(sys.argv[1], 'w', zipfile.ZIP_DEFLATED) as z:\n\
         \x20   z.writestr('bag/zeros.mcap', bytes(200_000_000))",
        &bomb,
    );
    let body = std::fs::read(&bomb).unwrap();
    assert!(body.len() < 1_000_000, "{}", body.len());
    let m = error_of(&s.put_bytes("/api/v1/bags", &body), 413, "too_large");
    assert!(m.contains("unpacks to more than"), "{m}");
    // ...and with its sizes patched to claim 1000 bytes: stopped by what is inflated.
    let mut lying = body.clone();
    for sig in [[0x50u8, 0x4b, 3, 4], [0x50, 0x4b, 1, 2]] {
        let at = lying.windows(4).position(|w| w == sig).unwrap();
        let size_at = if sig[2] == 3 { at + 22 } else { at + 24 };
        lying[size_at..size_at + 4].copy_from_slice(&1000u32.to_le_bytes());
    }
    let r = s.put_bytes("/api/v1/bags", &lying);
    assert!(
        matches!(r.status, 413 | 422),
        "{}",
        String::from_utf8_lossy(&r.body)
    );
    // A tar.gz of 200 MB of zeros in one file.
    let tgz = dir.path().join("bomb.tar.gz");
    python(
        "import sys, tarfile, io\n\
         with tarfile.open(sys.argv[1], 'w:gz') as t:\n\
         \x20   i = tarfile.TarInfo('bag/zeros.mcap'); i.size = 200_000_000\n\
         \x20   t.addfile(i, io.BytesIO(bytes(i.size)))",
        &tgz,
    );
    let m = error_of(
        &s.put_bytes("/api/v1/bags", &std::fs::read(&tgz).unwrap()),
        413,
        "too_large",
    );
    assert!(m.contains("unpacks to more than 16000000 bytes"), "{m}");
    // A pax header of 256 MB (in 250 KB of gzip): the tar crate alone would read it all into
    // memory; it is refused on its declared size, and the server's peak memory barely moves.
    let pax = dir.path().join("pax.tar.gz");
    python(
        "import sys, gzip\n\
         def hdr(name, kind, size):\n\
         \x20   h = bytearray(512); h[:len(name)] = name; h[100:107] = b'0000644'\n\
         \x20   h[108:115] = h[116:123] = b'0000000'; h[124:135] = b'%011o' % size\n\
         \x20   h[136:147] = b'0' * 11; h[148:156] = b' ' * 8; h[156] = kind\n\
         \x20   h[257:263] = b'ustar\\0'; h[263:265] = b'00'\n\
         \x20   h[148:156] = b'%06o\\0 ' % sum(h); return bytes(h)\n\
         with gzip.open(sys.argv[1], 'wb') as f:\n\
         \x20   f.write(hdr(b'PaxHeaders/x', ord('x'), 256 << 20))\n\
         \x20   z = bytes(1 << 20)\n\
         \x20   for _ in range(256): f.write(z)\n\
         \x20   f.write(hdr(b'bag/x.mcap', ord('0'), 0) + bytes(1024))",
        &pax,
    );
    let body = std::fs::read(&pax).unwrap();
    let before = peak_rss(s.proc.child.id());
    let m = error_of(&s.put_bytes("/api/v1/bags", &body), 422, "invalid_archive");
    assert!(m.contains("pax header record of 268435456 bytes"), "{m}");
    let grown = peak_rss(s.proc.child.id()).saturating_sub(before);
    assert!(grown < 64 << 20, "peak memory grew by {grown} bytes");
    // More entries than allowed.
    let mut t = Vec::new();
    for i in 0..51 {
        tar_file(&mut t, &format!("bag/f{i}.txt"), b"x");
    }
    let m = error_of(&s.put_bytes("/api/v1/bags", &tar_end(t)), 413, "too_large");
    assert!(m.contains("more than 50 entries"), "{m}");
    nothing_stored(&s);
}

#[test]
fn broken_archives_are_the_uploaders_fault_not_the_servers() {
    let dir = scratch("hostile-broken");
    let s = limited_server(dir.path());
    let mcap = std::fs::read(bag("kitti_dev").join("kitti_dev.mcap")).unwrap();
    // A tar cut off in the middle of its bag.
    let mut t = Vec::new();
    tar_file(&mut t, "bag/kitti_dev.mcap", &mcap[..100_000]);
    let cut = &tar_end(t)[..60_000];
    let m = error_of(&s.put_bytes("/api/v1/bags", cut), 422, "invalid_archive");
    assert!(
        m.contains("bag/kitti_dev.mcap") && m.contains("truncated"),
        "{m}"
    );
    // A file where a directory has to go, and a file entry naming the archive root.
    let mut t = Vec::new();
    tar_file(&mut t, "bag", b"not a directory");
    tar_file(&mut t, "bag/kitti_dev.mcap", &mcap[..4096]);
    let m = error_of(
        &s.put_bytes("/api/v1/bags", &tar_end(t)),
        422,
        "invalid_archive",
    );
    assert!(m.contains("clashes with another entry"), "{m}");
    let mut t = Vec::new();
    tar_file(&mut t, "./", b"root");
    let m = error_of(
        &s.put_bytes("/api/v1/bags", &tar_end(t)),
        422,
        "invalid_archive",
    );
    assert!(m.contains("has no name"), "{m}");
    // A zip entry whose stored bytes do not match its CRC.
    let mut z = zip_of(&[("bag/x.mcap", b"\x89MCAP0\r\nabcdef", 14, FILE)]);
    let at = z.windows(6).position(|w| w == b"abcdef").unwrap();
    z[at] = b'X';
    let m = error_of(&s.put_bytes("/api/v1/bags", &z), 422, "invalid_archive");
    assert!(m.contains("bag/x.mcap"), "{m}");
    nothing_stored(&s);
}

// ---- inputs that crashed or misbehaved before their fix ---------------------------------

fn regression_inputs(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = common::root().join("tests/regressions").join(target);
    let mut v: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read(&p).unwrap())
        })
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no inputs in {}", dir.display());
    v
}

/// tests/regressions/cloud/: CDR PointCloud2 messages, run as the `cloud` fuzz target does.
#[test]
fn cloud_regressions_decode_without_panicking() {
    for (name, data) in regression_inputs("cloud") {
        let m: PointCloud2 = msgs::decode(types::POINT_CLOUD2, &data).unwrap();
        let r = lidarlabel_worker::decode_cloud(&m);
        match name.as_str() {
            // Width 0, two rows of 1 MiB row_step, no data: indexed row 1 of an empty buffer.
            "zero-width-two-rows-huge-row-step.cdr" => assert!(r.unwrap().is_empty()),
            other => {
                println!("{other}: {:?}", r.map(|c| c.len()));
            }
        }
    }
}

/// tests/regressions/archive/: first byte 0 tar, 1 tar.gz, 2 zip, as the `archive` target.
#[test]
fn archive_regressions_are_typed_errors() {
    use lidarlabel_server::data_dir::{unpack_archive, ArchiveLimits, Format, UploadError};
    for (name, data) in regression_inputs("archive") {
        let (&sel, rest) = data.split_first().unwrap();
        let format = [Format::Tar, Format::TarGz, Format::Zip][sel as usize % 3];
        let dir = scratch("regression-archive");
        let src = dir.path().join("upload");
        std::fs::write(&src, rest).unwrap();
        let dest = dir.path().join("out");
        std::fs::create_dir(&dest).unwrap();
        let lim = ArchiveLimits {
            max_entries: 64,
            max_bytes: 1 << 20,
        };
        let r = unpack_archive(format, &src, &dest, lim);
        match name.as_str() {
            // A regular file named "./": File::create on the destination, an I/O error (500).
            "file-entry-naming-the-root.tar" => {
                assert!(
                    matches!(&r, Err(e @ UploadError::Archive(_)) if e.to_string().contains("has no name")),
                    "{r:?}"
                )
            }
            other => assert!(
                !matches!(r, Err(UploadError::Io(_))),
                "{other}: the archive's fault reported as the server's: {r:?}"
            ),
        }
    }
}

/// tests/regressions/bag/: bare MCAP files, opened, listed and read as the `bag` fuzz target
/// does; each is a typed error naming the file, or reads.
#[test]
fn bag_regressions_are_typed_errors() {
    use lidarlabel_worker::{Bag, BagError};
    for (name, data) in regression_inputs("bag") {
        let dir = scratch("regression-bag");
        let path = dir.path().join("fuzz.mcap");
        std::fs::write(&path, &data).unwrap();
        let listed = Bag::open(&path).and_then(|b| {
            let topics = b.topics()?;
            let names = topics.into_iter().map(|t| t.name).collect();
            let mut n = 0usize;
            b.read::<BagError>(&names, |_| {
                n += 1;
                Ok(())
            })?;
            Ok(n)
        });
        match name.as_str() {
            // No summary, so the topics are counted by reading every record; a message record
            // inside the one uncompressed chunk declares a length near 2^64, which panicked in
            // mcap's chunk reader (integer overflow) before bag::linear_messages.
            "chunk-record-length-near-2-64.mcap" => {
                let e = listed.expect_err("a record longer than its chunk");
                let msg = e.to_string();
                assert!(msg.contains("fuzz.mcap"), "{msg}");
                assert!(
                    matches!(e, BagError::Mcap { .. }),
                    "an MCAP error, not {e:?}"
                );
            }
            // No summary; an attachment record of 33 bytes, shorter than its own header and
            // CRC: mcap's record parser sliced out of bounds. Attachments are not parsed now;
            // what follows it is no record (a length past the end), a typed error.
            "attachment-shorter-than-its-header.mcap" => {
                let e = listed.expect_err("a record past the end of the file");
                assert!(e.to_string().contains("fuzz.mcap"), "{e}");
                assert!(matches!(e, BagError::Mcap { .. }), "{e:?}");
            }
            // Its footer says the summary starts at byte 8, so the "summary" holds the header
            // and a chunk; mcap's summary reader read that chunk and underflowed on a record
            // running past it. The summary section is checked first now.
            "chunk-record-in-the-summary.mcap" => {
                let e = listed.expect_err("a chunk in the summary section");
                assert!(e.to_string().contains("in the summary section"), "{e}");
            }
            other => println!("{other}: {listed:?}"),
        }
    }
}
