//! A person's corrections over a job's machine labels, and what they do to its boxes and
//! points.
//!
//! The job store keeps edits in the order they were made and never changes the machine
//! output; everything that reads a dataset with corrections folds the edits ([`fold`]) and
//! applies the result here, so every export, the corrected downloads and the frame viewer see
//! the same labels. The geometry (which points a corrected box takes) is here because the
//! server knows none.

use std::collections::{BTreeMap, BTreeSet, HashSet};

use serde::{Deserialize, Serialize};

use crate::dataset::{BoxRow, Review, Source};
use crate::fusion::boxfit::Box3d;
use crate::fusion::denoise::in_box;

/// What a person did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    /// The box is right as it is.
    Accept,
    /// The box is no object: it goes, and its points become nobody's.
    Delete,
    /// The given fields (label, centre, size, yaw) are replaced.
    Change,
    /// A box the machine missed, drawn from above.
    Add,
    /// Every box of the frame was looked at.
    MarkFrameReviewed,
}

/// One edit of one box (or, for [`Action::MarkFrameReviewed`], of a frame), as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Edit {
    pub frame: u32,
    /// The box's instance in its frame; for an added box the one it was given.
    pub instance: u32,
    pub action: Action,
    pub label: Option<String>,
    /// Centre x, y, z, length, width, height, yaw (LiDAR frame, m and rad): the fields given.
    pub geometry: [Option<f32>; 7],
    /// An added box's track.
    pub track: Option<u32>,
}

/// The reviewed state of one box after every edit.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxState {
    /// `None`: deleted.
    pub review: Option<Review>,
    pub label: Option<String>,
    pub geometry: [Option<f32>; 7],
    pub track: Option<u32>,
}

/// A job's corrections, folded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Corrections {
    pub boxes: BTreeMap<(u32, u32), BoxState>,
    pub frames_reviewed: BTreeSet<u32>,
}

/// Counts of a job's review.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// The machine's boxes a person accepted, changed or deleted.
    pub reviewed: u64,
    pub accepted: u64,
    pub changed: u64,
    pub deleted: u64,
    pub added: u64,
    pub frames_reviewed: u64,
}

/// The edits in the order they were made, folded into each box's last state.
pub fn fold(edits: &[Edit]) -> Corrections {
    let mut c = Corrections::default();
    for e in edits {
        c.push(e);
    }
    c
}

impl Corrections {
    /// One more edit, made after every edit folded so far.
    pub fn push(&mut self, e: &Edit) {
        let key = (e.frame, e.instance);
        match e.action {
            Action::MarkFrameReviewed => {
                self.frames_reviewed.insert(e.frame);
            }
            Action::Add => {
                self.boxes.insert(
                    key,
                    BoxState {
                        review: Some(Review::Added),
                        label: e.label.clone(),
                        geometry: e.geometry,
                        track: e.track,
                    },
                );
            }
            Action::Accept | Action::Delete | Action::Change => {
                let s = self.boxes.entry(key).or_insert(BoxState {
                    review: Some(Review::Accepted),
                    label: None,
                    geometry: [None; 7],
                    track: None,
                });
                let added = s.review == Some(Review::Added);
                match e.action {
                    Action::Delete if added => {
                        // A person's own box deleted again was never there.
                        self.boxes.remove(&key);
                    }
                    Action::Delete => s.review = None,
                    // Restored: as it was before the delete, changed or not.
                    Action::Accept if s.review.is_none() => {
                        let changed = s.label.is_some() || s.geometry.iter().any(Option::is_some);
                        s.review = Some(if changed {
                            Review::Changed
                        } else {
                            Review::Accepted
                        });
                    }
                    Action::Accept => {}
                    _ => {
                        if e.label.is_some() {
                            s.label = e.label.clone();
                        }
                        for (k, v) in e.geometry.iter().enumerate() {
                            if v.is_some() {
                                s.geometry[k] = *v;
                            }
                        }
                        if !added {
                            s.review = Some(Review::Changed);
                        }
                    }
                }
            }
        }
    }

    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty() && self.frames_reviewed.is_empty()
    }

    pub fn counts(&self) -> Counts {
        let mut n = Counts {
            frames_reviewed: self.frames_reviewed.len() as u64,
            ..Counts::default()
        };
        for s in self.boxes.values() {
            match s.review {
                Some(Review::Added) => n.added += 1,
                Some(Review::Accepted) => n.accepted += 1,
                Some(Review::Changed) => n.changed += 1,
                None => n.deleted += 1,
            }
        }
        n.reviewed = n.accepted + n.changed + n.deleted;
        n
    }

    /// A frame's boxes with the corrections: deleted ones gone, changed ones changed, added
    /// ones appended; and how its points are to be relabelled.
    pub fn apply(&self, frame: u32, machine: Vec<BoxRow>) -> (Vec<BoxRow>, FrameFix) {
        let mut fix = FrameFix::default();
        let mut out = Vec::with_capacity(machine.len());
        let mut seen = HashSet::new();
        for mut b in machine {
            seen.insert(b.instance);
            let Some(s) = self.boxes.get(&(frame, b.instance)) else {
                out.push(b);
                continue;
            };
            let Some(review) = s.review else {
                fix.deleted.insert(b.instance);
                continue;
            };
            overlay(&mut b, s, review);
            if s.geometry.iter().any(Option::is_some) {
                fix.moved.push((b.instance, b.box3d()));
            }
            out.push(b);
        }
        for (&(_, instance), s) in self.boxes.range((frame, 0)..=(frame, u32::MAX)) {
            if seen.contains(&instance) || s.review != Some(Review::Added) {
                continue;
            }
            let Some(b) = added(frame, instance, s) else {
                continue;
            };
            fix.moved.push((instance, b.box3d()));
            out.push(b);
        }
        (out, fix)
    }
}

/// A reviewed box has a person's word: nothing is more certain, so no quality filter drops it.
fn overlay(b: &mut BoxRow, s: &BoxState, review: Review) {
    if let Some(l) = &s.label {
        b.label = l.clone();
    }
    let g = s.geometry;
    for k in 0..3 {
        if let Some(v) = g[k] {
            b.xyz[k] = v;
        }
        if let Some(v) = g[3 + k] {
            b.lwh[k] = v;
        }
    }
    if let Some(v) = g[6] {
        b.yaw = v;
    }
    b.review = Some(review);
    b.quality = 1.0;
    b.flags.clear();
}

fn added(frame: u32, instance: u32, s: &BoxState) -> Option<BoxRow> {
    let g = s.geometry;
    Some(BoxRow {
        frame,
        instance,
        label: s.label.clone()?,
        score: 1.0,
        xyz: [g[0]?, g[1]?, g[2]?],
        lwh: [g[3]?, g[4]?, g[5]?],
        yaw: g[6]?,
        num_points: 0,
        camera: String::new(),
        bbox: [f32::NAN; 4],
        track: s.track.unwrap_or(0),
        velocity: None,
        quality: 1.0,
        flags: String::new(),
        evidence: Default::default(),
        source: Source::Review,
        review: Some(Review::Added),
    })
}

/// How a frame's points follow its corrected boxes.
#[derive(Debug, Clone, Default)]
pub struct FrameFix {
    deleted: HashSet<u32>,
    /// Boxes a person placed (changed geometry or added), in instance order.
    moved: Vec<(u32, Box3d)>,
}

impl FrameFix {
    pub fn is_empty(&self) -> bool {
        self.deleted.is_empty() && self.moved.is_empty()
    }

    /// The instance of a point after the corrections: a point inside a box a person placed
    /// takes that box; a point of a deleted box, or of a moved box it is no longer inside, is
    /// nobody's; any other keeps its instance.
    pub fn owner(&self, p: [f32; 3], instance: u32) -> u32 {
        if p.iter().all(|v| v.is_finite()) {
            if let Some((i, _)) = self.moved.iter().find(|(_, b)| in_box(b, &p)) {
                return *i;
            }
        }
        if instance == 0
            || self.deleted.contains(&instance)
            || self.moved.iter().any(|(i, _)| *i == instance)
        {
            0
        } else {
            instance
        }
    }
}

/// Sets each box's `num_points` from the frame's relabelled points.
pub fn recount(boxes: &mut [BoxRow], instances: &[u32]) {
    let mut n: BTreeMap<u32, u32> = BTreeMap::new();
    for &i in instances.iter().filter(|&&i| i != 0) {
        *n.entry(i).or_default() += 1;
    }
    for b in boxes {
        b.num_points = n.get(&b.instance).copied().unwrap_or(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn machine(instance: u32, x: f32) -> BoxRow {
        BoxRow {
            frame: 3,
            instance,
            label: "car".into(),
            score: 0.8,
            xyz: [x, 0.0, 0.0],
            lwh: [4.0, 2.0, 1.5],
            yaw: 0.0,
            num_points: 2,
            camera: "cam".into(),
            bbox: [1.0, 2.0, 3.0, 4.0],
            track: instance,
            velocity: None,
            quality: 0.3,
            flags: "x".into(),
            evidence: Default::default(),
            source: Source::Detector,
            review: None,
        }
    }

    fn edit(instance: u32, action: Action) -> Edit {
        Edit {
            frame: 3,
            instance,
            action,
            label: None,
            geometry: [None; 7],
            track: None,
        }
    }

    #[test]
    fn edits_fold_into_boxes_and_points_follow_the_boxes_a_person_placed() {
        let mut moved = edit(2, Action::Change);
        moved.geometry[0] = Some(20.0);
        moved.label = Some("truck".into());
        let mut add = edit(7, Action::Add);
        add.label = Some("person".into());
        add.geometry = [-5.0, 0.0, 0.0, 1.0, 1.0, 2.0, 0.0].map(Some);
        add.track = Some(40);
        let edits = vec![
            edit(1, Action::Accept),
            moved,
            edit(3, Action::Delete),
            add.clone(),
            // Added, deleted and added again: one added box.
            edit(7, Action::Delete),
            add,
            edit(0, Action::MarkFrameReviewed),
        ];
        let c = fold(&edits);
        assert_eq!(
            c.counts(),
            Counts {
                reviewed: 3,
                accepted: 1,
                changed: 1,
                deleted: 1,
                added: 1,
                frames_reviewed: 1
            }
        );
        let (boxes, fix) = c.apply(3, vec![machine(1, 0.0), machine(2, 10.0), machine(3, 30.0)]);
        let by: BTreeMap<u32, &BoxRow> = boxes.iter().map(|b| (b.instance, b)).collect();
        assert_eq!(by.keys().copied().collect::<Vec<_>>(), vec![1, 2, 7]);
        assert_eq!(
            (by[&1].review, by[&1].quality),
            (Some(Review::Accepted), 1.0)
        );
        assert_eq!((by[&2].label.as_str(), by[&2].xyz[0]), ("truck", 20.0));
        assert_eq!((by[&7].source, by[&7].track), (Source::Review, 40));
        // A point of the moved box left behind, one where it went, one of the deleted box,
        // one inside the added box, one of the untouched box.
        assert_eq!(fix.owner([10.0, 0.0, 0.0], 2), 0);
        assert_eq!(fix.owner([21.0, 0.5, 0.2], 0), 2);
        assert_eq!(fix.owner([30.0, 0.0, 0.0], 3), 0);
        assert_eq!(fix.owner([-5.2, 0.3, 0.9], 0), 7);
        assert_eq!(fix.owner([-5.0, 0.0, 1.1], 0), 0);
        assert_eq!(fix.owner([0.5, 0.0, 0.0], 1), 1);
        // Other frames are as the machine left them.
        let (other, fix) = c.apply(4, vec![machine(3, 30.0)]);
        assert!(fix.is_empty() && other[0].review.is_none());
    }

    #[test]
    fn a_restored_box_is_as_it_was_before_the_delete() {
        let mut relabel = edit(1, Action::Change);
        relabel.label = Some("bus".into());
        let c = fold(&[relabel, edit(1, Action::Delete), edit(1, Action::Accept)]);
        assert_eq!(c.boxes[&(3, 1)].review, Some(Review::Changed));
        let (boxes, _) = c.apply(3, vec![machine(1, 0.0)]);
        assert_eq!(boxes[0].label, "bus");
        let c = fold(&[edit(2, Action::Delete), edit(2, Action::Accept)]);
        assert_eq!(c.counts().accepted, 1);
    }

    #[test]
    fn a_yawed_box_contains_what_lies_along_its_heading() {
        let b = Box3d {
            center: [0.0, 0.0, 0.0],
            length: 4.0,
            width: 1.0,
            height: 2.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        assert!(in_box(&b, &[0.0, 1.9, 0.0]));
        assert!(!in_box(&b, &[1.9, 0.0, 0.0]));
    }
}
