"""Independent readers of lidarlabel exports (numpy, pyarrow, rosbags): prints one JSON line.

usage: check_export.py kitti|openpcdet|parquet|mcap DIR
"""
import glob
import json
import os
import sys

import numpy as np


def kitti(d):
    bins = sorted(glob.glob(os.path.join(d, "training/velodyne/*.bin")))
    shapes = []
    for b in bins:
        a = np.fromfile(b, dtype=np.float32)
        assert a.size % 4 == 0, b
        a = a.reshape(-1, 4)
        assert np.isfinite(a).all(), b
        shapes.append(a.shape[0])
    return {"frames": len(bins), "points": shapes}


def openpcdet(d):
    shapes = []
    for f in sorted(glob.glob(os.path.join(d, "points/*.npy"))):
        a = np.load(f)
        assert a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == 4, (f, a.dtype, a.shape)
        shapes.append(a.shape[0])
    return {"frames": len(shapes), "points": shapes}


def parquet(d):
    import pyarrow.dataset as ds
    out = {}
    for t in ["points", "boxes", "frames"]:
        table = ds.dataset(os.path.join(d, t), format="parquet", partitioning="hive").to_table()
        out[t] = {"rows": table.num_rows, "schema": [[f.name, str(f.type), f.nullable] for f in table.schema]}
    out["manifest"] = json.load(open(os.path.join(d, "dataset.json")))
    return out


def mcap(d):
    from rosbags.highlevel import AnyReader
    from pathlib import Path
    out = {}
    for f in sorted(glob.glob(os.path.join(d, "mcap/*.mcap"))):
        frames = []
        markers = []
        dets = []
        infos = {}
        with AnyReader([Path(f)]) as r:
            for conn, ts, raw in r.messages():
                msg = r.deserialize(raw, conn.msgtype)
                if conn.msgtype == "sensor_msgs/msg/PointCloud2":
                    names = [fl.name for fl in msg.fields]
                    off = {fl.name: fl.offset for fl in msg.fields}
                    n = msg.width * msg.height
                    data = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(n, msg.point_step)
                    label = data[:, off["label"]:off["label"] + 2].copy().view("<u2").ravel()
                    inst = data[:, off["instance"]:off["instance"] + 4].copy().view("<u4").ravel()
                    frames.append({"fields": names, "points": int(n), "label": label.tolist(), "instance": inst.tolist()})
                elif conn.msgtype == "vision_msgs/msg/Detection2DArray":
                    dets.append([[d.results[0].hypothesis.class_id, d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y] for d in msg.detections])
                elif conn.msgtype == "sensor_msgs/msg/CameraInfo":
                    infos.setdefault(conn.topic, []).append({"frame_id": msg.header.frame_id, "width": int(msg.width), "height": int(msg.height), "k": [float(v) for v in msg.k], "distortion_model": msg.distortion_model})
                elif conn.msgtype == "visualization_msgs/msg/MarkerArray":
                    markers.append(sum(1 for m in msg.markers if m.type == 1 and m.action == 0))
            topics = sorted(c.topic for c in r.connections)
        out[os.path.basename(f)] = {"frames": frames, "cubes": markers, "topics": topics, "detections": dets, "camera_info": infos}
    return out


if __name__ == "__main__":
    kind, d = sys.argv[1], sys.argv[2]
    print(json.dumps({"kitti": kitti, "openpcdet": openpcdet, "parquet": parquet, "mcap": mcap}[kind](d)))
