//! The fate of every 2D box of a run (`candidates.parquet`): it made an object, it was a
//! second detection of an object another box leads, or it was rejected, and why. A user who
//! sees a box with no object can read here what happened to it.

use crate::detect::Detection;

/// Why a 2D box gave no object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    /// No LiDAR point projects into the box.
    NoPoints,
    /// Every point in the box was taken by an object in front of it (`geometric`), or went to
    /// a nearer box's object (the overlap rule of the other methods).
    Occluded,
    /// The points in the box not yet taken are all ground.
    OnlyGround,
    /// No cluster of non-ground points has `denoise.min_points` points inside the box.
    TooFewPoints,
    /// Every cluster with enough points is more than twice as far as the depth at which
    /// the class's typical height fills the box: background seen through it.
    TooFar,
    /// Every cluster with enough points is over twice the class's size
    /// ([`crate::fusion::denoise::OVERSIZE`]): background, or the object joined to it.
    TooLarge,
    /// A bicycle or motorcycle nobody rides (`geometric`, unless `denoise.riderless_cycles`):
    /// its points stay below a rider's height and no person box sits on it. A cyclist is a
    /// rider on a cycle (KITTI's `Cyclist`); a parked bicycle is none.
    NoRider,
    /// Clusters are there, but none explains the box (none covers it while staying inside it).
    NoCluster,
    /// Removed before fusion by `detector.max_box_area_fraction` (the paper's large-box
    /// filter).
    LargeBox,
    /// Removed before fusion by `detector.max_border_fraction`: mostly in the black border a
    /// rectification leaves.
    RectificationBorder,
}

impl Reject {
    pub fn as_str(self) -> &'static str {
        match self {
            Reject::NoPoints => "no_points",
            Reject::Occluded => "occluded",
            Reject::OnlyGround => "only_ground",
            Reject::TooFewPoints => "too_few_points",
            Reject::TooFar => "too_far",
            Reject::TooLarge => "too_large",
            Reject::NoRider => "no_rider",
            Reject::NoCluster => "no_cluster",
            Reject::LargeBox => "large_box",
            Reject::RectificationBorder => "rectification_border",
        }
    }
}

/// What became of a 2D box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// It leads its instance: the instance's class, score, camera and 2D box are this box's.
    Object,
    /// Its points went to an instance another box leads (YOLOX calling one vehicle car and
    /// truck, or one object seen by two cameras).
    SecondDetection,
    Rejected(Reject),
}

impl Fate {
    pub fn as_str(self) -> &'static str {
        match self {
            Fate::Object => "object",
            Fate::SecondDetection => "second_detection",
            Fate::Rejected(_) => "rejected",
        }
    }

    pub fn reason(self) -> Option<Reject> {
        match self {
            Fate::Rejected(r) => Some(r),
            _ => None,
        }
    }
}

/// One 2D box of a sweep and its fate.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// The camera's index in the run.
    pub camera: usize,
    pub detection: Detection,
    pub fate: Fate,
    /// The instance it went to (`id` of [`crate::fusion::Instance`]), 0 when rejected.
    pub instance: u32,
    /// LiDAR points whose pixel lies in the box.
    pub num_in_box: u32,
    /// Points this box labelled: for a second detection, what it added to the instance.
    pub num_points: u32,
}

impl Candidate {
    /// A box removed before fusion.
    pub fn filtered(camera: usize, detection: Detection, reason: Reject) -> Self {
        Candidate {
            camera,
            detection,
            fate: Fate::Rejected(reason),
            instance: 0,
            num_in_box: 0,
            num_points: 0,
        }
    }
}

/// Per 2D box, while a sweep is labelled: the reason it was rejected, or the object
/// (index before the cross-camera merge) it went into.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tally {
    pub reason: Option<Reject>,
    pub member: Option<usize>,
    pub in_box: u32,
    pub labelled: u32,
}

impl Default for Tally {
    fn default() -> Self {
        Tally {
            reason: Some(Reject::NoPoints),
            member: None,
            in_box: 0,
            labelled: 0,
        }
    }
}

/// Per view, per detection.
pub(crate) type Tallies = Vec<Vec<Tally>>;

/// The boxes' fates once the objects are final: `groups[k]` lists the objects (before the
/// merge) that instance `k + 1` was made of and `owners[k]` the (view, detection) leading it.
/// A box with no reason and no object lost all its points to the overlap rule.
pub(crate) fn resolve(
    views: &[(usize, &[Detection])],
    tallies: &Tallies,
    groups: &[Vec<usize>],
    owners: &[(usize, usize)],
) -> Vec<Candidate> {
    let members = groups.iter().flatten().copied().max().map_or(0, |m| m + 1);
    let mut instance_of = vec![usize::MAX; members];
    for (k, g) in groups.iter().enumerate() {
        for &m in g {
            instance_of[m] = k;
        }
    }
    let mut out = Vec::new();
    for (vi, (camera, dets)) in views.iter().enumerate() {
        for (di, det) in dets.iter().enumerate() {
            let t = tallies[vi][di];
            let k = t
                .member
                .and_then(|m| instance_of.get(m).copied())
                .filter(|&k| k != usize::MAX);
            let (fate, instance) = match (t.reason, k) {
                (Some(r), _) => (Fate::Rejected(r), 0),
                (None, None) => (Fate::Rejected(Reject::Occluded), 0),
                (None, Some(k)) if owners[k] == (vi, di) => (Fate::Object, k as u32 + 1),
                (None, Some(k)) => (Fate::SecondDetection, k as u32 + 1),
            };
            out.push(Candidate {
                camera: *camera,
                detection: det.clone(),
                fate,
                instance,
                num_in_box: t.in_box,
                num_points: if instance == 0 { 0 } else { t.labelled },
            });
        }
    }
    out
}
