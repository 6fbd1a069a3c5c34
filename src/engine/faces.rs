//! Every face in the frame: a [`FaceTrack`] per face, up to a maximum. The first track
//! (the primary) is always there and searches while it has no face; the others start on
//! faces that a detection finds beside those tracked, and end when their face is lost.
//! Each tracked face has an id that stays the same over its track.

use super::detect::FaceBox;
use super::enrolment::EnrolmentEvent;
use super::face::{FaceNames, FaceTrack, FaceTuning};
use super::image::ImageView;
use super::track::TrackState;

/// At most this many faces are tracked at once.
pub const MAX_FACES: usize = 16;

/// A detection is a tracked face's when it overlaps the face's landmark box at least this
/// much (intersection over union).
const SAME_FACE_IOU: f32 = 0.3;

/// Two tracks whose landmark boxes overlap more than this follow one face: the younger
/// ends.
const DUPLICATE_IOU: f32 = 0.5;

/// The next id from `next`: ids count from 1 (0 is a track that has no face yet).
fn fresh_id(next: &mut u32) -> u32 {
    let id = *next;
    *next = next.wrapping_add(1).max(1);
    id
}

/// One face of the frame.
pub struct Face {
    /// Stable over the track; a face found anew gets a new id.
    pub id: u32,
    pub track: FaceTrack,
}

/// The faces tracked in a stream.
pub struct Faces {
    /// `faces[0]` is the primary track.
    faces: Vec<Face>,
    max: usize,
    next_id: u32,
    /// Detections not taken by a tracked face, reused between frames.
    free: Vec<FaceBox>,
}

impl Faces {
    /// `primary` the first track; at most `max` faces (1 to [`MAX_FACES`]).
    pub fn new(primary: FaceTrack, max: usize) -> Faces {
        Faces {
            faces: vec![Face {
                id: 0,
                track: primary,
            }],
            max: max.clamp(1, MAX_FACES),
            next_id: 1,
            free: Vec::new(),
        }
    }

    pub fn set_max(&mut self, max: usize) {
        self.max = max.clamp(1, MAX_FACES);
        self.faces.truncate(self.max);
    }

    pub fn primary(&self) -> &FaceTrack {
        &self.faces[0].track
    }

    /// Every track, the primary first (tracked or not).
    pub fn all(&self) -> &[Face] {
        &self.faces
    }

    pub fn all_mut(&mut self) -> &mut [Face] {
        &mut self.faces
    }

    /// The tracked faces.
    pub fn tracked(&self) -> impl Iterator<Item = &Face> {
        self.faces
            .iter()
            .filter(|f| f.track.state() == TrackState::Tracking)
    }

    pub fn tracked_mut(&mut self) -> impl Iterator<Item = &mut Face> {
        self.faces
            .iter_mut()
            .filter(|f| f.track.state() == TrackState::Tracking)
    }

    /// Ends every track but the primary (a new stream, a seek, new names).
    pub fn keep_primary(&mut self) {
        self.faces.truncate(1);
    }

    /// Whether no face is tracked by the primary (a detection then looks for one at the
    /// searching rate).
    pub fn needs_detection(&self) -> bool {
        self.faces[0].track.needs_detection()
    }

    /// Whether another face could be tracked.
    pub fn has_room(&self) -> bool {
        self.faces.len() < self.max
    }

    /// Tracks every face on `view` at `time`. `boxes`, when a detection finished for
    /// this frame: each tracked face checks itself against them; the primary, while it
    /// searches, starts on the best one no tracked face has; the rest start new tracks
    /// (made like the primary) while there is room. What self-enrolment did goes into
    /// `events` with the face's id.
    pub fn step(
        &mut self,
        view: &ImageView,
        time: f64,
        boxes: Option<&[FaceBox]>,
        events: &mut Vec<(u32, EnrolmentEvent)>,
    ) {
        self.free.clear();
        if let Some(b) = boxes {
            self.free.extend(b.iter().copied().filter(|d| {
                !self.faces.iter().any(|f| {
                    f.track.state() == TrackState::Tracking
                        && FaceBox::of_points(f.track.shape())
                            .best_overlap(std::slice::from_ref(d), SAME_FACE_IOU)
                            .is_some()
                })
            }));
            self.free.sort_by(|a, b| b.score.total_cmp(&a.score));
        }
        for i in 0..self.faces.len() {
            let face = &mut self.faces[i];
            let was = face.track.state();
            let given = match (boxes, was) {
                (Some(b), TrackState::Tracking) => Some(b),
                (Some(_), _) => Some(&self.free[..]),
                (None, _) => None,
            };
            let step = face.track.step(view, time, given);
            if was != TrackState::Tracking && step.state == TrackState::Tracking {
                face.id = fresh_id(&mut self.next_id);
                // It started on the best free box.
                if !self.free.is_empty() {
                    self.free.remove(0);
                }
            }
            if let Some(e) = step.enrolment {
                events.push((face.id, e));
            }
        }
        // A face found beside those tracked gets a track of its own.
        while self.has_room() && !self.free.is_empty() {
            let b = self.free.remove(0);
            let primary = &self.faces[0].track;
            let made = FaceTrack::new(
                primary.bundle().clone(),
                Some(primary.fitters().to_vec()),
                primary.names(),
                primary.tuning(),
            );
            let Ok(mut track) = made else {
                break;
            };
            if track.step(view, time, Some(&[b])).state == TrackState::Tracking {
                let id = fresh_id(&mut self.next_id);
                self.faces.push(Face { id, track });
            }
        }
        self.end_duplicates();
        // Lost faces end, but the primary, which searches on.
        let mut k = 1;
        while k < self.faces.len() {
            if self.faces[k].track.state() == TrackState::Tracking {
                k += 1;
            } else {
                self.faces.remove(k);
            }
        }
    }

    /// Two tracks on one face (they met, or one drifted onto the other): the younger ends
    /// (the primary's partner, when the primary is one of them).
    fn end_duplicates(&mut self) {
        let mut i = 0;
        while i < self.faces.len() {
            let mut j = i + 1;
            while j < self.faces.len() {
                let (a, b) = (&self.faces[i].track, &self.faces[j].track);
                let both = a.state() == TrackState::Tracking && b.state() == TrackState::Tracking;
                if both
                    && FaceBox::of_points(a.shape()).iou(&FaceBox::of_points(b.shape()))
                        > DUPLICATE_IOU
                {
                    self.faces.remove(j);
                } else {
                    j += 1;
                }
            }
            i += 1;
        }
    }

    /// Takes on new names for every track ([`FaceTrack::rename`]). The tracks share
    /// their names and bundle, so a change that starts the primary's track again (a new
    /// identity or bundle) would start every track again: the others end instead (they
    /// are found again), and new donors reach them all. Returns whether the primary's
    /// track was reset.
    pub fn rename(
        &mut self,
        bundle: &std::sync::Arc<super::model::Bundle>,
        names: &FaceNames,
        tuning: &FaceTuning,
    ) -> Result<bool, String> {
        let reset = self.faces[0].track.rename(bundle.clone(), names, tuning)?;
        if reset {
            self.keep_primary();
            return Ok(true);
        }
        let mut k = 1;
        while k < self.faces.len() {
            match self.faces[k].track.rename(bundle.clone(), names, tuning) {
                Ok(false) => k += 1,
                _ => {
                    self.faces.remove(k);
                }
            }
        }
        Ok(false)
    }
}
