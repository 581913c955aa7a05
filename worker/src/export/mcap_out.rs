//! An MCAP per job for Foxglove Studio and RViz 2: the original clouds with `label` (UINT16:
//! 0 = unlabelled, else 1 + the index in the dataset's class list, recorded in the file's
//! metadata) and `instance` (UINT32) fields added, the 3D boxes as
//! `visualization_msgs/msg/MarkerArray`, each camera's 2D boxes as
//! `vision_msgs/msg/Detection2DArray` stamped like its image, the camera images, their
//! `CameraInfo` and `/tf_static` as recorded; a camera calibrated from a file instead gets a
//! `CameraInfo` of that model beside its images (`NS/camera_info`), so that Foxglove and RViz
//! can draw the labels over the images either way.
//!
//! MCAP needs a seekable writer and tar needs each entry's size first, so each job's file is
//! written to a temporary file and then streamed into the sink.

use std::collections::{BTreeMap, BTreeSet, HashSet};

use serde::Serialize;

use super::{ExportError, FrameReader, JobBag, Request, Sink, Stats};
use crate::input::msgs::{self, datatype, types, Header, PointCloud2, PointField, Time};

const MARKER_ARRAY_DEF: &str = include_str!("msgdefs/MarkerArray.msg");
const CAMERA_INFO_DEF: &str = include_str!("msgdefs/CameraInfo.msg");
const DETECTION2D_ARRAY_DEF: &str = include_str!("msgdefs/Detection2DArray.msg");

#[derive(Serialize)]
struct Point {
    x: f64,
    y: f64,
    z: f64,
}
#[derive(Serialize)]
struct Quat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}
#[derive(Serialize)]
struct Pose {
    position: Point,
    orientation: Quat,
}

impl Pose {
    fn identity() -> Pose {
        Pose {
            position: Point {
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            orientation: Quat {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        }
    }
}
#[derive(Serialize)]
struct Color {
    r: f32,
    g: f32,
    b: f32,
    a: f32,
}
#[derive(Serialize)]
struct Duration {
    sec: i32,
    nanosec: u32,
}
#[derive(Serialize)]
struct Uv {
    u: f32,
    v: f32,
}
#[derive(Serialize)]
struct CompressedImage {
    header: Header,
    format: String,
    #[serde(with = "serde_bytes")]
    data: Vec<u8>,
}
#[derive(Serialize)]
struct MeshFile {
    filename: String,
    #[serde(with = "serde_bytes")]
    data: Vec<u8>,
}
/// `visualization_msgs/msg/Marker` (ROS 2 Humble), every field in definition order.
#[derive(Serialize)]
struct Marker {
    header: Header,
    ns: String,
    id: i32,
    #[serde(rename = "type")]
    kind: i32,
    action: i32,
    pose: Pose,
    scale: Point,
    color: Color,
    lifetime: Duration,
    frame_locked: bool,
    points: Vec<Point>,
    colors: Vec<Color>,
    texture_resource: String,
    texture: CompressedImage,
    uv_coordinates: Vec<Uv>,
    text: String,
    mesh_resource: String,
    mesh_file: MeshFile,
    mesh_use_embedded_materials: bool,
}
#[derive(Serialize)]
struct MarkerArray {
    markers: Vec<Marker>,
}

#[derive(Serialize)]
struct Hypothesis {
    class_id: String,
    score: f64,
}
/// A fixed `float64[36]` (serde derives arrays up to 32 only): a CDR array, no length prefix.
struct Covariance([f64; 36]);

impl Serialize for Covariance {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

#[derive(Serialize)]
struct PoseWithCovariance {
    pose: Pose,
    covariance: Covariance,
}
#[derive(Serialize)]
struct HypothesisWithPose {
    hypothesis: Hypothesis,
    pose: PoseWithCovariance,
}
#[derive(Serialize)]
struct Point2D {
    x: f64,
    y: f64,
}
#[derive(Serialize)]
struct Pose2D {
    position: Point2D,
    theta: f64,
}
#[derive(Serialize)]
struct BoundingBox2D {
    center: Pose2D,
    size_x: f64,
    size_y: f64,
}
/// `vision_msgs/msg/Detection2D` (vision_msgs 4.x), fields in definition order.
#[derive(Serialize)]
struct Detection2D {
    header: Header,
    results: Vec<HypothesisWithPose>,
    bbox: BoundingBox2D,
    id: String,
}
#[derive(Serialize)]
struct Detection2DArray {
    header: Header,
    detections: Vec<Detection2D>,
}

/// The 2D boxes of a frame that came from one camera, stamped like its image.
fn detections(header: Header, boxes: &[&crate::dataset::BoxRow]) -> Detection2DArray {
    let detections = boxes
        .iter()
        .map(|b| {
            let (cx, cy) = (
                (b.bbox[0] + b.bbox[2]) as f64 / 2.0,
                (b.bbox[1] + b.bbox[3]) as f64 / 2.0,
            );
            Detection2D {
                header: header.clone(),
                results: vec![HypothesisWithPose {
                    hypothesis: Hypothesis {
                        class_id: b.label.clone(),
                        score: b.score as f64,
                    },
                    pose: PoseWithCovariance {
                        pose: Pose::identity(),
                        covariance: Covariance([0.0; 36]),
                    },
                }],
                bbox: BoundingBox2D {
                    center: Pose2D {
                        position: Point2D { x: cx, y: cy },
                        theta: 0.0,
                    },
                    size_x: (b.bbox[2] - b.bbox[0]) as f64,
                    size_y: (b.bbox[3] - b.bbox[1]) as f64,
                },
                id: b.instance.to_string(),
            }
        })
        .collect();
    Detection2DArray { header, detections }
}

const CUBE: i32 = 1;
const TEXT_VIEW_FACING: i32 = 9;
const DELETEALL: i32 = 3;

/// The CameraInfo of a lens model (the images as recorded: K, D, R, P).
fn camera_info(header: Header, m: &crate::calib::CameraModel) -> msgs::CameraInfo {
    msgs::CameraInfo {
        header,
        height: m.height,
        width: m.width,
        // A pinhole model from a calibration file names no distortion: ROS's is plumb_bob.
        distortion_model: if m.distortion_model.is_empty() {
            "plumb_bob".into()
        } else {
            m.distortion_model.clone()
        },
        d: m.d.clone(),
        k: m.k,
        r: m.r,
        p: m.p,
        binning_x: 0,
        binning_y: 0,
        roi: msgs::RegionOfInterest {
            x_offset: 0,
            y_offset: 0,
            height: 0,
            width: 0,
            do_rectify: false,
        },
    }
}

fn marker(header: &Header, ns: &str, id: i32, kind: i32, action: i32) -> Marker {
    Marker {
        header: header.clone(),
        ns: ns.into(),
        id,
        kind,
        action,
        pose: Pose::identity(),
        scale: Point {
            x: 1.0,
            y: 1.0,
            z: 1.0,
        },
        color: Color {
            r: 1.0,
            g: 1.0,
            b: 1.0,
            a: 1.0,
        },
        lifetime: Duration { sec: 0, nanosec: 0 },
        frame_locked: false,
        points: Vec::new(),
        colors: Vec::new(),
        texture_resource: String::new(),
        texture: CompressedImage {
            header: Header::default(),
            format: String::new(),
            data: Vec::new(),
        },
        uv_coordinates: Vec::new(),
        text: String::new(),
        mesh_resource: String::new(),
        mesh_file: MeshFile {
            filename: String::new(),
            data: Vec::new(),
        },
        mesh_use_embedded_materials: false,
    }
}

fn class_color(i: usize) -> Color {
    const P: [(f32, f32, f32); 8] = [
        (0.12, 0.47, 0.71),
        (1.0, 0.5, 0.05),
        (0.17, 0.63, 0.17),
        (0.84, 0.15, 0.16),
        (0.58, 0.4, 0.74),
        (0.55, 0.34, 0.29),
        (0.89, 0.47, 0.76),
        (0.5, 0.5, 0.5),
    ];
    let (r, g, b) = P[i % P.len()];
    Color { r, g, b, a: 0.5 }
}

/// A track's colour: hues a golden angle apart, so that tracks with near ids differ.
fn track_color(track: u32) -> Color {
    let h = (track as f32 * 137.507_77).rem_euclid(360.0) / 60.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    // Saturation 0.7, value 0.95: bright on Foxglove's dark background.
    let f = |c: f32| 0.95 * (1.0 - 0.7 * (1.0 - c));
    Color {
        r: f(r),
        g: f(g),
        b: f(b),
        a: 0.5,
    }
}

/// The cloud with `label` and `instance` appended to every point (4-byte aligned).
pub fn labelled_cloud(msg: &PointCloud2, label: &[u16], instance: &[u32]) -> PointCloud2 {
    let ps = msg.point_step as usize;
    let lo = ps.div_ceil(4) * 4;
    let step = lo + 8;
    let (w, h) = (msg.width as usize, msg.height as usize);
    let mut data = Vec::with_capacity(w * h * step);
    let big = msg.is_bigendian;
    for r in 0..h {
        let row = &msg.data[r * msg.row_step as usize..];
        for c in 0..w {
            let i = r * w + c;
            data.extend_from_slice(&row[c * ps..(c + 1) * ps]);
            data.resize(data.len() + (lo - ps), 0);
            let (l, n) = (
                label.get(i).copied().unwrap_or(0),
                instance.get(i).copied().unwrap_or(0),
            );
            if big {
                data.extend_from_slice(&l.to_be_bytes());
                data.extend_from_slice(&[0, 0]);
                data.extend_from_slice(&n.to_be_bytes());
            } else {
                data.extend_from_slice(&l.to_le_bytes());
                data.extend_from_slice(&[0, 0]);
                data.extend_from_slice(&n.to_le_bytes());
            }
        }
    }
    let mut fields = msg.fields.clone();
    fields.retain(|f| f.name != "label" && f.name != "instance");
    fields.push(PointField {
        name: "label".into(),
        offset: lo as u32,
        datatype: datatype::UINT16,
        count: 1,
    });
    fields.push(PointField {
        name: "instance".into(),
        offset: lo as u32 + 4,
        datatype: datatype::UINT32,
        count: 1,
    });
    PointCloud2 {
        header: msg.header.clone(),
        height: msg.height,
        width: msg.width,
        fields,
        is_bigendian: big,
        point_step: step as u32,
        row_step: (w * step) as u32,
        data,
        is_dense: msg.is_dense,
    }
}

/// The dataset's class list: every label of every job, sorted.
pub fn class_list(req: &Request) -> Result<Vec<String>, ExportError> {
    let mut set = BTreeSet::new();
    for j in &req.jobs {
        for b in super::read_boxes(j, req.min_quality)?.0 {
            set.insert(b.label);
        }
    }
    Ok(set.into_iter().collect())
}

fn mcap_err(e: mcap::McapError) -> ExportError {
    ExportError::Io {
        path: "mcap".into(),
        message: e.to_string(),
    }
}

pub fn export(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let classes = class_list(req)?;
    let class_index: BTreeMap<&str, u16> = classes
        .iter()
        .enumerate()
        .map(|(i, c)| (c.as_str(), i as u16 + 1))
        .collect();
    let mut stats = Stats::default();
    for job in &req.jobs {
        let jb = JobBag::open(job)?;
        let tmp = tempfile::NamedTempFile::new().map_err(|e| ExportError::Io {
            path: "mcap".into(),
            message: e.to_string(),
        })?;
        {
            let out = std::io::BufWriter::new(tmp.as_file().try_clone().map_err(|e| {
                ExportError::Io {
                    path: "mcap".into(),
                    message: e.to_string(),
                }
            })?);
            let mut w = mcap::WriteOptions::new()
                .profile("ros2")
                .library("lidarlabel")
                .create(out)
                .map_err(mcap_err)?;
            let mut meta = BTreeMap::new();
            meta.insert("classes".to_string(), classes.join(","));
            meta.insert(
                "label_field".to_string(),
                "0 = unlabelled, else 1 + index in classes".to_string(),
            );
            meta.insert("job".to_string(), job.job.clone());
            w.write_metadata(&mcap::records::Metadata {
                name: "lidarlabel".into(),
                metadata: meta,
            })
            .map_err(mcap_err)?;
            let lidar = jb.plan.lidar_topic.clone();
            let mut topics: Vec<String> = vec![lidar.clone()];
            topics.extend(jb.plan.cameras.iter().map(|c| c.topic.clone()));
            // A camera's CameraInfo as recorded, where the bag has it.
            let recorded_info: Vec<bool> = jb
                .plan
                .cameras
                .iter()
                .map(|c| !c.info_topic.is_empty() && jb.bag.schema_of(&c.info_topic).is_some())
                .collect();
            for (c, rec) in jb.plan.cameras.iter().zip(&recorded_info) {
                if *rec && !topics.contains(&c.info_topic) {
                    topics.push(c.info_topic.clone());
                }
            }
            if jb.bag.schema_of("/tf_static").is_some() {
                topics.push("/tf_static".into());
            }
            let mut channels: BTreeMap<String, u16> = BTreeMap::new();
            for t in &topics {
                let Some((name, enc, data, menc)) = jb.bag.schema_of(t) else {
                    continue;
                };
                let sid = w.add_schema(&name, &enc, &data).map_err(mcap_err)?;
                let mut cm = BTreeMap::new();
                if *t == lidar {
                    cm.insert("lidarlabel_classes".to_string(), classes.join(","));
                }
                let cid = w.add_channel(sid, t, &menc, &cm).map_err(mcap_err)?;
                channels.insert(t.clone(), cid);
            }
            let msid = w
                .add_schema(
                    "visualization_msgs/msg/MarkerArray",
                    "ros2msg",
                    MARKER_ARRAY_DEF.as_bytes(),
                )
                .map_err(mcap_err)?;
            let mcid = w
                .add_channel(msid, "/lidarlabel/boxes", "cdr", &BTreeMap::new())
                .map_err(mcap_err)?;
            let dsid = w
                .add_schema(
                    "vision_msgs/msg/Detection2DArray",
                    "ros2msg",
                    DETECTION2D_ARRAY_DEF.as_bytes(),
                )
                .map_err(mcap_err)?;
            let mut det_channels = Vec::new();
            for c in &jb.plan.cameras {
                let topic = format!("/lidarlabel/{}/detections", c.name.trim_start_matches('/'));
                det_channels.push(
                    w.add_channel(dsid, &topic, "cdr", &BTreeMap::new())
                        .map_err(mcap_err)?,
                );
            }

            // The others: the calibration's model, on the topic beside the images.
            let mut info_channels: Vec<Option<u16>> = vec![None; jb.plan.cameras.len()];
            if recorded_info.iter().any(|r| !r) {
                let isid = w
                    .add_schema(types::CAMERA_INFO, "ros2msg", CAMERA_INFO_DEF.as_bytes())
                    .map_err(mcap_err)?;
                for (ci, c) in jb.plan.cameras.iter().enumerate() {
                    if recorded_info[ci] {
                        continue;
                    }
                    let topic = crate::plan::camera_info_topic_for(&c.topic);
                    if channels.contains_key(&topic) {
                        continue;
                    }
                    info_channels[ci] = Some(
                        w.add_channel(isid, &topic, "cdr", &BTreeMap::new())
                            .map_err(mcap_err)?,
                    );
                }
            }

            let mut reader = FrameReader::open(job, req.min_quality)?;
            let mut buffered: BTreeMap<u32, super::FrameData> = BTreeMap::new();
            let mut cloud_no = 0usize;
            let mut seq = 0u32;
            let wanted: HashSet<String> = channels.keys().cloned().collect();
            let mut failure: Option<ExportError> = None;
            let r = jb.bag.read(&wanted, |m| -> Result<(), crate::Error> {
                let cid = channels[m.topic];
                seq += 1;
                if m.topic != lidar {
                    let msg = mcap::records::MessageHeader {
                        channel_id: cid,
                        sequence: seq,
                        log_time: m.log_time,
                        publish_time: m.log_time,
                    };
                    if let Err(e) = w.write_to_known_channel(&msg, m.data) {
                        failure = Some(mcap_err(e));
                        return Err(crate::Error::Canceled);
                    }
                    return Ok(());
                }
                let frame = jb.plan.frame_of_cloud[cloud_no];
                cloud_no += 1;
                let fd = loop {
                    if let Some(fd) = buffered.remove(&frame) {
                        break Some(fd);
                    }
                    match reader.next_frame() {
                        Ok(Some(fd)) => {
                            buffered.insert(fd.frame, fd);
                        }
                        Ok(None) => break None,
                        Err(e) => {
                            failure = Some(e);
                            return Err(crate::Error::Canceled);
                        }
                    }
                };
                let Some(fd) = fd else {
                    failure = Some(ExportError::Dataset {
                        job: job.job.clone(),
                        message: format!("points.parquet has no frame {frame}"),
                    });
                    return Err(crate::Error::Canceled);
                };
                let cloud: PointCloud2 =
                    msgs::decode(types::POINT_CLOUD2, m.data).map_err(|source| {
                        crate::Error::Decode {
                            topic: m.topic.into(),
                            source,
                        }
                    })?;
                let labels: Vec<u16> = fd
                    .instance
                    .iter()
                    .map(|i| {
                        if *i == 0 {
                            0
                        } else {
                            fd.label_of_instance
                                .get(i)
                                .and_then(|l| class_index.get(l.as_str()).copied())
                                .unwrap_or(0)
                        }
                    })
                    .collect();
                let out = labelled_cloud(&cloud, &labels, &fd.instance);
                let bytes = msgs::encode(&out);
                let header = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: seq,
                    log_time: m.log_time,
                    publish_time: m.log_time,
                };
                let header_boxes = mcap::records::MessageHeader {
                    channel_id: mcid,
                    sequence: seq,
                    log_time: m.log_time,
                    publish_time: m.log_time,
                };
                let h = Header {
                    stamp: Time::from_ns(fd.stamp_ns.max(cloud.header.stamp.to_ns())),
                    frame_id: cloud.header.frame_id.clone(),
                };
                let mut markers = vec![marker(&h, "", 0, CUBE, DELETEALL)];
                for b in &fd.boxes {
                    let ci = class_index.get(b.label.as_str()).copied().unwrap_or(0) as usize;
                    // The track names the marker and colours it, so that Foxglove and RViz
                    // keep one object's box one colour from sweep to sweep (datasets from
                    // before tracks: the instance and the class colour).
                    let id = if b.track > 0 { b.track } else { b.instance } as i32;
                    let mut mk = marker(&h, &b.label, id, CUBE, 0);
                    let half = b.yaw as f64 / 2.0;
                    mk.pose = Pose {
                        position: Point {
                            x: b.xyz[0] as f64,
                            y: b.xyz[1] as f64,
                            z: b.xyz[2] as f64,
                        },
                        orientation: Quat {
                            x: 0.0,
                            y: 0.0,
                            z: half.sin(),
                            w: half.cos(),
                        },
                    };
                    mk.scale = Point {
                        x: b.lwh[0] as f64,
                        y: b.lwh[1] as f64,
                        z: b.lwh[2] as f64,
                    };
                    mk.color = if b.track > 0 {
                        track_color(b.track)
                    } else {
                        class_color(ci)
                    };
                    markers.push(mk);
                    let mut t = marker(&h, &format!("{}_text", b.label), id, TEXT_VIEW_FACING, 0);
                    t.pose.position = Point {
                        x: b.xyz[0] as f64,
                        y: b.xyz[1] as f64,
                        z: b.xyz[2] as f64 + b.lwh[2] as f64 / 2.0 + 0.3,
                    };
                    t.scale = Point {
                        x: 0.0,
                        y: 0.0,
                        z: 0.6,
                    };
                    t.text = format!("{} #{} {:.2}", b.label, b.track, b.score);
                    markers.push(t);
                }
                let mbytes = msgs::encode(&MarkerArray { markers });
                let mut write = w
                    .write_to_known_channel(&header, &bytes)
                    .and_then(|_| w.write_to_known_channel(&header_boxes, &mbytes));
                let fp = &jb.plan.frames[frame as usize];
                for (ci, cam) in jb.plan.cameras.iter().enumerate() {
                    let Some(img) = fp.images[ci] else { continue };
                    let stamp = cam.stamps[img];
                    let mine: Vec<&crate::dataset::BoxRow> =
                        fd.boxes.iter().filter(|b| b.camera == cam.name).collect();
                    let arr = detections(
                        Header {
                            stamp: Time::from_ns(stamp),
                            frame_id: cam.frame_id.clone(),
                        },
                        &mine,
                    );
                    let dh = mcap::records::MessageHeader {
                        channel_id: det_channels[ci],
                        sequence: seq,
                        log_time: stamp.max(0) as u64,
                        publish_time: stamp.max(0) as u64,
                    };
                    write = write.and_then(|_| w.write_to_known_channel(&dh, &msgs::encode(&arr)));
                    if let Some(ic) = info_channels[ci] {
                        let info = camera_info(
                            Header {
                                stamp: Time::from_ns(stamp),
                                frame_id: cam.frame_id.clone(),
                            },
                            &cam.raw_model,
                        );
                        let ih = mcap::records::MessageHeader {
                            channel_id: ic,
                            ..dh
                        };
                        write =
                            write.and_then(|_| w.write_to_known_channel(&ih, &msgs::encode(&info)));
                    }
                }
                if let Err(e) = write {
                    failure = Some(mcap_err(e));
                    return Err(crate::Error::Canceled);
                }
                stats.frames += 1;
                stats.objects += fd.boxes.len() as u64;
                Ok(())
            });
            if let Some(e) = failure {
                return Err(e);
            }
            r.map_err(|e| ExportError::Pipeline {
                job: job.job.clone(),
                source: Box::new(e),
            })?;
            w.finish().map_err(mcap_err)?;
        }
        sink.put_file(&format!("mcap/{}.mcap", job.job), tmp.path())?;
        stats.files += 1;
    }
    Ok(stats)
}
