"""Writes a copy of a rosbag2 bag with the boxes of a lidarlabel sidecar JSON added as
vision_msgs/msg/Detection2DArray topics (one per camera, `<image namespace>/detections`), each
array stamped with the header (stamp and frame_id) of the image it belongs to and logged at the
image's log time: what a ROS 2 detector node records. Serialised by `rosbags`, independently of
lidarlabel's own CDR code.

usage: detections_bag.py SRC_BAG SIDECAR.json OUT_BAG
"""
import json
import sys
from pathlib import Path

from rosbags.rosbag2 import Reader, Writer, StoragePlugin
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

VISION = {
    'vision_msgs/msg/Point2D': 'float64 x\nfloat64 y\n',
    'vision_msgs/msg/Pose2D': 'vision_msgs/Point2D position\nfloat64 theta\n',
    'vision_msgs/msg/BoundingBox2D': 'vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n',
    'vision_msgs/msg/ObjectHypothesis': 'string class_id\nfloat64 score\n',
    'vision_msgs/msg/ObjectHypothesisWithPose':
        'vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n',
    'vision_msgs/msg/Detection2D':
        'std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n'
        'vision_msgs/BoundingBox2D bbox\nstring id\n',
    'vision_msgs/msg/Detection2DArray': 'std_msgs/Header header\nvision_msgs/Detection2D[] detections\n',
}


def main(src, sidecar, out):
    import numpy as np

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in VISION.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    T = ts.types
    entries = json.loads(Path(sidecar).read_text())['detections']
    by_image = {}
    for e in entries:
        by_image.setdefault((e['camera'], e['stamp_ns']), []).append(e)

    def f32(v):
        # The sidecar holds float32 values: compute the centre and size from exactly those.
        return float(np.float32(v))

    with Reader(Path(src)) as r, Writer(Path(out), version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        det_conns = {}
        for c in r.connections:
            conns[c.id] = w.add_connection(c.topic, c.msgtype, typestore=ts,
                                           offered_qos_profiles=c.ext.offered_qos_profiles)
            if c.msgtype in ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage'):
                ns = c.topic[:-len('/compressed')] if c.topic.endswith('/compressed') else c.topic
                ns = ns.rsplit('/', 1)[0]
                det_conns[c.topic] = w.add_connection(ns + '/detections', 'vision_msgs/msg/Detection2DArray',
                                                      typestore=ts)
        arrays = 0
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)
            if c.topic not in det_conns:
                continue
            img = ts.deserialize_cdr(raw, c.msgtype)
            stamp = img.header.stamp.sec * 10**9 + img.header.stamp.nanosec
            dets = []
            for i, e in enumerate(by_image.get((c.topic, stamp), [])):
                x1, y1, x2, y2 = (f32(v) for v in e['box'])
                pose = T['geometry_msgs/msg/PoseWithCovariance'](
                    pose=T['geometry_msgs/msg/Pose'](
                        position=T['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=0.0),
                        orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)),
                    covariance=np.zeros(36, dtype=np.float64))
                hyp = T['vision_msgs/msg/ObjectHypothesisWithPose'](
                    hypothesis=T['vision_msgs/msg/ObjectHypothesis'](class_id=e['class'], score=f32(e['score'])),
                    pose=pose)
                bbox = T['vision_msgs/msg/BoundingBox2D'](
                    center=T['vision_msgs/msg/Pose2D'](
                        position=T['vision_msgs/msg/Point2D'](x=(x1 + x2) / 2, y=(y1 + y2) / 2), theta=0.0),
                    size_x=x2 - x1, size_y=y2 - y1)
                dets.append(T['vision_msgs/msg/Detection2D'](header=img.header, results=[hyp], bbox=bbox,
                                                             id=str(i)))
            msg = T['vision_msgs/msg/Detection2DArray'](header=img.header, detections=dets)
            w.write(det_conns[c.topic], t, ts.serialize_cdr(msg, 'vision_msgs/msg/Detection2DArray'))
            arrays += 1
    print(f'{arrays} Detection2DArray messages, {len(entries)} boxes')


if __name__ == '__main__':
    main(*sys.argv[1:4])
