#!/usr/bin/env python3
"""Seed corpora for the fuzz targets, made at run time from the shared bags (never committed).

Usage: fuzz/seeds.py SHARED_DIR OUT_DIR  -> OUT_DIR/<target>/<seed files>

Only the standard library: the MCAP files read here have uncompressed chunks, so messages are
taken straight out of them; real messages are shrunk (a few points, a few pixels) so that
every execution is fast, and small bags, archives and configs are built around them.
"""
import gzip, io, json, os, struct, sys, tarfile, zipfile, zlib

shared, out = sys.argv[1], sys.argv[2]


def put(target, name, data):
    d = os.path.join(out, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


# --- MCAP reading (uncompressed chunks only) -------------------------------------------
def read_mcap(path):
    d = open(path, "rb").read()
    schemas, channels, msgs = {}, {}, []

    def s(b, p):
        n = struct.unpack_from("<I", b, p)[0]
        return b[p + 4:p + 4 + n], p + 4 + n

    def records(b, pos, end):
        while pos + 9 <= end:
            op = b[pos]
            ln = struct.unpack_from("<Q", b, pos + 1)[0]
            yield op, b[pos + 9:pos + 9 + ln]
            pos += 9 + ln

    def handle(op, r):
        if op == 3:
            sid = struct.unpack_from("<H", r, 0)[0]
            name, p = s(r, 2)
            enc, p = s(r, p)
            data, p = s(r, p)
            schemas[sid] = (name.decode(), enc, data)
        elif op == 4:
            cid, sid = struct.unpack_from("<HH", r, 0)
            topic, p = s(r, 4)
            menc, p = s(r, p)
            channels[cid] = (topic.decode(), sid, menc)
        elif op == 5:
            cid, seq, lt, pt = struct.unpack_from("<HIQQ", r, 0)
            msgs.append((cid, lt, r[22:]))
        elif op == 6:
            p = 8 + 8 + 8 + 4
            comp, p = s(r, p)
            if comp:
                return
            ln = struct.unpack_from("<Q", r, p)[0]
            for op2, r2 in records(r, p + 8, p + 8 + ln):
                handle(op2, r2)

    for op, r in records(d, 8, len(d)):
        if op == 0x0F:
            break
        handle(op, r)
    by_type = {}
    for cid, lt, data in msgs:
        topic, sid, _ = channels[cid]
        by_type.setdefault(schemas[sid][0], []).append((topic, lt, data))
    return schemas, channels, by_type


# --- CDR (little endian) ----------------------------------------------------------------
class R:
    def __init__(self, b):
        self.b, self.p = b, 4

    def al(self, n):
        self.p += (-(self.p - 4)) % n

    def u(self, fmt, n):
        self.al(n)
        v = struct.unpack_from("<" + fmt, self.b, self.p)[0]
        self.p += n
        return v

    def u8(self):
        v = self.b[self.p]
        self.p += 1
        return v

    def string(self):
        n = self.u("I", 4)
        v = self.b[self.p:self.p + n - 1]
        self.p += n
        return v.decode()

    def blob(self):
        n = self.u("I", 4)
        v = self.b[self.p:self.p + n]
        self.p += n
        return v


class W:
    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def al(self, n):
        self.b += b"\x00" * ((-(len(self.b) - 4)) % n)

    def u(self, fmt, n, v):
        self.al(n)
        self.b += struct.pack("<" + fmt, v)

    def u8(self, v):
        self.b.append(v)

    def string(self, v):
        e = v.encode() + b"\x00"
        self.u("I", 4, len(e))
        self.b += e

    def blob(self, v):
        self.u("I", 4, len(v))
        self.b += v


def header(r):
    return r.u("i", 4), r.u("I", 4), r.string()


def put_header(w, h):
    w.u("i", 4, h[0])
    w.u("I", 4, h[1])
    w.string(h[2])


def shrink_cloud(data, n=24):
    r = R(data)
    h = header(r)
    height, width = r.u("I", 4), r.u("I", 4)
    fields = []
    for _ in range(r.u("I", 4)):
        fields.append((r.string(), r.u("I", 4), r.u8(), r.u("I", 4)))
    big = r.u8()
    ps, rs = r.u("I", 4), r.u("I", 4)
    pts = r.blob()
    dense = r.u8()
    n = min(n, width)
    w = W()
    put_header(w, h)
    w.u("I", 4, 1)
    w.u("I", 4, n)
    w.u("I", 4, len(fields))
    for name, off, dt, cnt in fields:
        w.string(name)
        w.u("I", 4, off)
        w.u8(dt)
        w.u("I", 4, cnt)
    w.u8(big)
    w.u("I", 4, ps)
    w.u("I", 4, ps * n)
    w.blob(pts[:ps * n])
    w.u8(dense)
    return bytes(w.b)


def crop_image(data, cw=8, ch=4):
    r = R(data)
    header(r)
    height, width = r.u("I", 4), r.u("I", 4)
    enc = r.string()
    r.u8()
    step = r.u("I", 4)
    px = r.blob()
    c = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}.get(enc, 3)
    rows = b"".join(px[y * step:y * step + cw * c] for y in range(ch))
    return enc, cw, ch, cw * c, rows


def compressed(data):
    r = R(data)
    header(r)
    fmt = r.string()
    return fmt, r.blob()


# --- small MCAP writing -----------------------------------------------------------------
def rec(op, body):
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def st(v):
    v = v if isinstance(v, bytes) else v.encode()
    return struct.pack("<I", len(v)) + v


def mcap(schemas, channels, messages, chunked):
    """schemas: {id: (name, enc, data)}, channels: {id: (topic, sid)}, messages: [(cid, t, data)]."""
    head = b"\x89MCAP0\r\n" + rec(0x01, st("ros2") + st("lidarlabel-fuzz-seeds"))
    defs = b"".join(
        rec(0x03, struct.pack("<H", i) + st(n) + st(e) + st(d)) for i, (n, e, d) in schemas.items()
    ) + b"".join(
        rec(0x04, struct.pack("<HH", i, s) + st(t) + st("cdr") + struct.pack("<I", 0))
        for i, (t, s) in channels.items()
    )
    msgs = b"".join(
        rec(0x05, struct.pack("<HIQQ", c, k, t, t) + d) for k, (c, t, d) in enumerate(messages)
    )
    if not chunked:
        body = head + defs + msgs + rec(0x0F, struct.pack("<I", 0))
        return body + rec(0x02, struct.pack("<QQI", 0, 0, 0)) + b"\x89MCAP0\r\n"
    inner = defs + msgs
    t0, t1 = min(m[1] for m in messages), max(m[1] for m in messages)
    chunk_start = len(head)
    chunk = rec(0x06, struct.pack("<QQQI", t0, t1, len(inner), zlib.crc32(inner)) + st("")
                + struct.pack("<Q", len(inner)) + inner)
    # Message indexes: offsets of each channel's messages inside the chunk's records.
    offsets, p = {}, len(defs)
    for k, (c, t, d) in enumerate(messages):
        offsets.setdefault(c, []).append((t, p))
        p += 9 + 22 + len(d)
    idx_start = chunk_start + len(chunk)
    idx, idx_offsets = b"", {}
    for c, entries in offsets.items():
        idx_offsets[c] = idx_start + len(idx)
        e = b"".join(struct.pack("<QQ", t, o) for t, o in entries)
        idx += rec(0x07, struct.pack("<H", c) + struct.pack("<I", len(e)) + e)
    data_end = rec(0x0F, struct.pack("<I", 0))
    summary_start = idx_start + len(idx) + len(data_end)
    off_map = b"".join(struct.pack("<HQ", c, o) for c, o in idx_offsets.items())
    summary = defs + rec(
        0x08,
        struct.pack("<QQQQ", t0, t1, chunk_start, len(chunk)) + struct.pack("<I", len(off_map))
        + off_map + struct.pack("<Q", len(idx)) + st("") + struct.pack("<QQ", len(inner), len(inner)),
    )
    counts = {}
    for c, _, _ in messages:
        counts[c] = counts.get(c, 0) + 1
    cc = b"".join(struct.pack("<HQ", c, n) for c, n in counts.items())
    summary += rec(0x0B, struct.pack("<QHIIIIQQ", len(messages), len(schemas), len(channels), 0, 0, 1, t0, t1)
                   + struct.pack("<I", len(cc)) + cc)
    footer = rec(0x02, struct.pack("<QQI", summary_start, 0, 0))
    return head + chunk + idx + data_end + summary + footer + b"\x89MCAP0\r\n"


# --- seeds ------------------------------------------------------------------------------
bags = {
    "kitti": "bags/kitti_dev/kitti_dev.mcap",
    "nuscenes": "bags/nuscenes_6cam/nuscenes_6cam.mcap",
    "pjlab": "bags/pjlab_distorted/pjlab_distorted.mcap",
}
mini_bags = {}
for tag, rel in bags.items():
    schemas, channels, by_type = read_mcap(os.path.join(shared, rel))
    cloud = by_type["sensor_msgs/msg/PointCloud2"][0]
    small_cloud = shrink_cloud(cloud[2])
    put("cloud", f"{tag}_cloud", small_cloud)
    picked = [(cloud[0], "sensor_msgs/msg/PointCloud2", cloud[1], small_cloud)]
    for i, m in enumerate(by_type.get("sensor_msgs/msg/CameraInfo", [])[:2]):
        put("camera_info", f"{tag}_info{i}", m[2])
        picked.append((m[0], "sensor_msgs/msg/CameraInfo", m[1], m[2]))
    for ty in ("tf2_msgs/msg/TFMessage",):
        for m in by_type.get(ty, [])[:2]:
            picked.append((m[0], ty, m[1], m[2]))
    for m in by_type.get("sensor_msgs/msg/Image", [])[:1]:
        enc, w, h, step, px = crop_image(m[2])
        encs = ["rgb8", "bgr8", "mono8", "rgba8", "bgra8"]
        sel = encs.index(enc) if enc in encs else 0
        put("image", f"{tag}_raw", b"\x01" + struct.pack("<III", w, h, step) + bytes([sel]) + px)
    for m in by_type.get("sensor_msgs/msg/CompressedImage", [])[:1]:
        fmt, blob = compressed(m[2])
        if len(blob) < 300_000:
            put("image", f"{tag}_compressed", (b"\x00" if "png" in fmt else b"\x02") + blob)
    name_to_id = {v[0]: k for k, v in schemas.items()}
    used = {}
    for topic, ty, t, d in picked:
        sid = name_to_id[ty]
        used.setdefault(topic, (len(used) + 1, sid))
    sch = {sid: schemas[sid] for _, sid in used.values()}
    ch = {cid: (topic, sid) for topic, (cid, sid) in used.items()}
    msgs = sorted(((used[topic][0], t, d) for topic, ty, t, d in picked), key=lambda m: m[1])
    for chunked in (False, True):
        b = mcap(sch, ch, msgs, chunked)
        put("bag", f"{tag}_{'chunked' if chunked else 'linear'}.mcap", b)
        mini_bags[(tag, chunked)] = b

# Tiny PNGs of several colour types (8- and 16-bit), written by hand.
def png(w, h, color, depth, raw):
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))

for color, ch in ((2, 3), (6, 4), (0, 1), (4, 2)):
    for depth in (8, 16):
        row = b"\x00" + bytes((x * 37 + c) % 256 for x in range(4) for c in range(ch * depth // 8))
        put("image", f"png_c{color}_d{depth}", b"\x00" + png(4, 3, color, depth, row * 3))
jpegs = sorted(f for f in os.listdir(os.path.join(shared, "data/nuscenes")) if f.endswith(".jpg"))
if jpegs:
    j = open(os.path.join(shared, "data/nuscenes", jpegs[0]), "rb").read()
    if len(j) < 400_000:
        put("image", "nuscenes_jpeg", b"\x02" + j)

# Archives of a small rosbag2 directory, one per format (first byte: 0 tar, 1 tar.gz, 2 zip).
meta = open(os.path.join(shared, "bags/kitti_dev/metadata.yaml"), "rb").read()
bag_files = {"bag/metadata.yaml": meta, "bag/kitti_dev.mcap": mini_bags[("kitti", True)]}
buf = io.BytesIO()
with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as t:
    d = tarfile.TarInfo("bag")
    d.type = tarfile.DIRTYPE
    t.addfile(d)
    for n, b in bag_files.items():
        i = tarfile.TarInfo(n)
        i.size = len(b)
        t.addfile(i, io.BytesIO(b))
    long = tarfile.TarInfo("bag/" + "long_" * 30 + ".txt")
    long.size = 3
    t.addfile(long, io.BytesIO(b"abc"))
tar = buf.getvalue()
put("archive", "bag.tar", b"\x00" + tar)
put("archive", "bag.tar.gz", b"\x01" + gzip.compress(tar))
buf = io.BytesIO()
with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as t:
    for n, b in bag_files.items():
        i = tarfile.TarInfo(n + "\u00e9")
        i.size = len(b)
        t.addfile(i, io.BytesIO(b))
put("archive", "pax.tar", b"\x00" + buf.getvalue())
buf = io.BytesIO()
with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
    z.writestr("bag/", b"")
    for n, b in bag_files.items():
        z.writestr(n, b)
    z.writestr(zipfile.ZipInfo("bag/stored.txt"), b"stored")
put("archive", "bag.zip", b"\x02" + buf.getvalue())

# Configs: {}, every default from the schema, and a few hand-written ones.
schema = json.load(open(os.path.join(os.path.dirname(__file__), "..", "schemas", "config.schema.json")))


def defaults(s):
    if s.get("type") == "object" and "properties" in s:
        return {k: defaults(v) for k, v in s["properties"].items()}
    return s.get("default")


full = defaults(schema)
full.pop("detections", None)
put("config", "empty.json", b"{}")
put("config", "defaults.json", json.dumps(full, indent=1).encode())
put("config", "kmeans.json", b'{"denoise":{"method":"kmeans","k":3,"max_iterations":50},"threads":2}')
put("config", "tiling.json", b'{"detector":{"tiling":"on","tile_overlap":0.5,"input_size":640},"cameras":["/a","/b"],"camera_info":{"/a":"/a/info"}}')
put("config", "float_k.json", b'{"denoise":{"k":2.0}}')
# Calibration files: the shared KITTI calib.txt, and the project's document (YAML and JSON,
# matrix and quaternion extrinsics) and a camera_info YAML built around its numbers.
kitti_txt = open(os.path.join(shared, "bags", "kitti_dev_nocalib", "calib_kitti.txt"), "rb").read()
put("calibration", "kitti_calib.txt", kitti_txt)
K = [721.5377, 0, 609.5593, 0, 721.5377, 172.854, 0, 0, 1]
doc = {"cameras": [{"topic": "/fuzz/camera", "width": 1242, "height": 375, "K": K,
                    "distortion_model": "plumb_bob", "D": [-0.1, 0.01, 0, 0, 0],
                    "lidar_to_camera": {"matrix": [0, -1, 0, 0, 0, 0, -1, -0.08, 1, 0, 0, -0.27, 0, 0, 0, 1]}}]}
put("calibration", "doc.json", json.dumps(doc).encode())
doc_q = {"cameras": [dict(doc["cameras"][0], distortion_model="equidistant", D=[0.1, 0, 0, 0],
                          lidar_to_camera={"translation": [0, -0.08, -0.27], "quaternion": [0.5, -0.5, 0.5, -0.5]})]}
put("calibration", "doc_quat.yaml", "\n".join(
    ["cameras:", "  - " + json.dumps(doc_q["cameras"][0])]).encode())
put("calibration", "camera_info.yaml", (
    "image_width: 1242\nimage_height: 375\ncamera_name: cam\n"
    "camera_matrix: {rows: 3, cols: 3, data: [721.5, 0, 609.5, 0, 721.5, 172.8, 0, 0, 1]}\n"
    "distortion_model: rational_polynomial\n"
    "distortion_coefficients: {rows: 1, cols: 8, data: [0.1, -0.2, 0, 0, 0.01, 0, 0, 0]}\n"
    "rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
    "projection_matrix: {rows: 3, cols: 4, data: [721.5, 0, 609.5, 0, 0, 721.5, 172.8, 0, 0, 0, 1, 0]}\n").encode())
print("seeds:", {t: len(os.listdir(os.path.join(out, t))) for t in sorted(os.listdir(out))})
