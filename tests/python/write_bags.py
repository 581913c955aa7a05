"""Writes the recordings tests/recordings.rs reads, from the shared kitti_dev bags, with the
independent `rosbags` library (0.11.9, as ../shared/tools/rosutil.py uses it):

  ros1-bz2 SRC.bag OUT.bag [CHUNK]     ROS 1 bag 2.0 with bz2 chunks, messages copied byte for byte
  ros1-lz4 SRC.bag OUT.bag [CHUNK]     the same with lz4 (LZ4 frame) chunks
  split mcap|sqlite3 SRC_DIR OUT_DIR N a rosbag2 directory of N files of the given storage, the
                                       messages of SRC_DIR split into N contiguous time slices,
                                       one metadata.yaml listing them (relative_file_paths)

CHUNK is the chunk threshold in bytes (rosbag's default is 768 KiB; small values give many
chunks, so reads must merge them in time order).
"""
import shutil
import sys
import tempfile
from pathlib import Path

from rosbags.rosbag1 import Reader as Reader1, Writer as Writer1
from rosbags.rosbag2 import Reader as Reader2, StoragePlugin, Writer as Writer2
from ruamel.yaml import YAML


def ros1(fmt, src, out, chunk=None):
    out = Path(out)
    out.unlink(missing_ok=True)
    with Reader1(Path(src)) as r:
        w = Writer1(out)
        w.set_compression({'bz2': Writer1.CompressionFormat.BZ2, 'lz4': Writer1.CompressionFormat.LZ4}[fmt])
        if chunk:
            w.chunk_threshold = int(chunk)
        w.open()
        conns = {}
        for c in r.connections:
            conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                           callerid=c.ext.callerid, latching=c.ext.latching)
        n = 0
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)
            n += 1
        w.close()
    print(f'{out}: {n} messages, {fmt} chunks')


def split(storage, src, out, parts):
    src, out, parts = Path(src), Path(out), int(parts)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    yaml = YAML()
    meta = yaml.load((src / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    ext = {'mcap': '.mcap', 'sqlite3': '.db3'}[storage]
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    with Reader2(src) as r:
        msgs = sorted(r.messages(), key=lambda m: m[1])
        bounds = [len(msgs) * i // parts for i in range(parts + 1)]
        files = []
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            for i in range(parts):
                part = Path(tmp) / f'part{i}'
                w = Writer2(part, version=9, storage_plugin=plugin)
                w.open()
                conns = {}
                chunk = msgs[bounds[i]:bounds[i + 1]]
                for c, t, raw in chunk:
                    if c.id not in conns:
                        conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                                       serialization_format=c.ext.serialization_format,
                                                       offered_qos_profiles=c.ext.offered_qos_profiles)
                    w.write(conns[c.id], t, raw)
                w.close()
                name = f'{out.name}_{i}{ext}'
                shutil.move(part / f'part{i}{ext}', out / name)
                t0, t1 = chunk[0][1], chunk[-1][1]
                files.append({'path': name, 'starting_time': {'nanoseconds_since_epoch': t0},
                              'duration': {'nanoseconds': t1 - t0}, 'message_count': len(chunk)})
    info['storage_identifier'] = storage
    info['relative_file_paths'] = [f['path'] for f in files]
    info['files'] = files
    with open(out / 'metadata.yaml', 'w') as f:
        yaml.dump(meta, f)
    print(f'{out}: {len(msgs)} messages in {parts} {storage} files')


if __name__ == '__main__':
    cmd, *args = sys.argv[1:]
    if cmd in ('ros1-bz2', 'ros1-lz4'):
        ros1(cmd[5:], *args)
    elif cmd == 'split':
        split(*args)
    else:
        sys.exit(__doc__)
