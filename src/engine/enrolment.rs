//! Self-enrolment: while the generic model tracks a person the bundle does not know, and
//! tracks them confidently, a varied set of their frames (crops around the face, with the
//! tracked landmarks) is collected; once there are enough, their own AAM and component
//! models are trained off the streaming thread, with the trainer's code
//! ([`train_added_identity`]) on one low-priority thread, and handed back: the tracker
//! adopts the new identity ([`Tracker::adopt`], the paper's person-specific tracking,
//! without a hand-placed point) and its component means are the `S^tr_φ,0` of eq. 7.
//!
//! The frames kept are apart in time ([`EnrolmentOptions::min_interval`]) and in shape
//! ([`EnrolmentOptions::min_variety`], in the bundle's normalized frame), so that a person
//! sitting still gives one frame, not fifty copies of it.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use glam::Vec2;

use super::fit::Fitter;
use super::image::{ImageView, OwnedImage};
use super::model::{Bundle, GENERIC};
use super::scheme::Scheme;
use super::shape::{Similarity, normalized_distance};
use super::track::{TrackState, Tracker, face_region};
use super::train::{Quiet, Sample, train_added_identity};

/// A frame whose generic fit leaves a larger normalized residual is not used: on the
/// webcam clip and the talking face, tracked frames measured at most 0.33.
pub const MAX_RESIDUAL: f32 = 0.4;

/// A face whose nose tip is farther than this many inter-ocular distances from the
/// perpendicular bisector of the outer eye corners is turned too far for its geometry to
/// serve as a donor's (about 25° of yaw).
pub const MAX_TURN: f32 = 0.2;

/// Whether the element enrols by default (`enrol`; with `identity=auto`).
pub const ENROL_BY_DEFAULT: bool = false;

/// Side of the square crops kept (pixels): a face region up to this size is kept at the
/// frame's resolution, a larger one reduced to it.
pub const CROP_SIDE: usize = 320;

/// How far the face is turned: the nose tip's distance from the perpendicular bisector
/// of the outer eye corners, in inter-ocular distances (signed; 0 for a scheme without a
/// nose tip known here).
pub fn turn(scheme: &Scheme, shape: &[Vec2]) -> f32 {
    // iBUG 68's nose tip is point 30.
    if scheme.name != "ibug68" || shape.len() <= 30 {
        return 0.0;
    }
    let (r, l) = scheme.outer_eye_corners;
    let (a, b) = (shape[r], shape[l]);
    let axis = b - a;
    let iod = axis.length().max(1e-6);
    (shape[30] - 0.5 * (a + b)).dot(axis / iod) / iod
}

/// When and what self-enrolment collects.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnrolmentOptions {
    /// Frames collected before training.
    pub frames: usize,
    /// Training starts with fewer frames, at least this many, once the person has been
    /// tracked [`EnrolmentOptions::max_collection`] seconds.
    pub min_frames: usize,
    pub max_collection: f64,
    /// Seconds between two frames kept.
    pub min_interval: f64,
    /// A frame is kept only if its shape (normalized) is at least this far, in
    /// inter-ocular distances, from every frame kept before.
    pub min_variety: f32,
    /// A frame is kept only if the tracker's confidence is at least this.
    pub min_confidence: f32,
    /// A track lost for this many seconds, or tracked this long by another model than
    /// the enrolled person's, is taken to be a new person: what was collected or
    /// enrolled is forgotten.
    pub new_person_after: f64,
}

impl Default for EnrolmentOptions {
    fn default() -> Self {
        EnrolmentOptions {
            frames: 60,
            min_frames: 25,
            max_collection: 30.0,
            min_interval: 0.2,
            // On the webcam clip a tracked frame's nearest among those kept is 0.008
            // (10th percentile), 0.012 (median), 0.016 (90th) away.
            min_variety: 0.01,
            min_confidence: 0.5,
            new_person_after: 2.0,
        }
    }
}

/// A person enrolled: the bundle with their identity added, its fitter, and what it cost.
#[derive(Clone)]
pub struct Enrolled {
    pub name: String,
    pub bundle: Arc<Bundle>,
    pub fitter: Arc<Fitter>,
    pub frames: usize,
    /// Wall-clock seconds the training took on its thread.
    pub seconds: f64,
}

impl std::fmt::Debug for Enrolled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Enrolled")
            .field("name", &self.name)
            .field("frames", &self.frames)
            .field("seconds", &self.seconds)
            .finish()
    }
}

/// What an [`Enrolment::observe`] call changed.
#[derive(Debug)]
pub enum EnrolmentEvent {
    /// Enough frames were collected; training started.
    Training { frames: usize },
    /// Training finished: the caller hands `fitter` to the tracker
    /// ([`Tracker::adopt`]) and retargets with `bundle`.
    Enrolled(Enrolled),
    /// Training failed (the collection starts again).
    Failed(String),
    /// The track was lost for [`EnrolmentOptions::new_person_after`], or another model
    /// than the enrolled person's tracked the face that long (a different face, which
    /// the person's own AAM fitted worse than the generic model or a bundle identity
    /// when it was found): the caller drops the enrolled identity
    /// ([`Tracker::forget`]); collection starts again.
    NewPerson,
}

/// Where self-enrolment is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Collecting,
    Training,
    Enrolled,
}

/// The frames collected: crops (grey) and the tracked shapes in crop pixels.
#[derive(Default)]
struct Collection {
    crops: Vec<OwnedImage>,
    shapes: Vec<Vec<Vec2>>,
}

/// A training for the thread: the crops, how many of them are kept, and the name.
struct Job {
    collection: Collection,
    frames: usize,
    name: String,
}

#[derive(Default)]
struct Slot {
    job: Option<Job>,
    /// A job is being trained.
    busy: bool,
    result: Option<(Result<Enrolled, String>, Collection)>,
    /// Bumped by a restart: a training started before it is dropped.
    generation: u64,
    quit: bool,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
}

/// Self-enrolment over one stream: collection on the caller's thread (allocation-free
/// once its buffers exist), training on its own thread.
pub struct Enrolment {
    bundle: Arc<Bundle>,
    options: EnrolmentOptions,
    phase: Phase,
    collection: Collection,
    /// Frames kept so far (the first `count` of `collection`).
    count: usize,
    /// Normalized shapes of the frames kept.
    normalized: Vec<Vec<Vec2>>,
    candidate: Vec<Vec2>,
    last_kept: Option<f64>,
    lost_since: Option<f64>,
    /// Since when another model than the adopted enrolled person's tracks the face.
    other_since: Option<f64>,
    /// Seconds tracked since the collection started, and the last tracked frame's time.
    collecting_for: f64,
    last_tracked: Option<f64>,
    /// Persons enrolled so far on this stream (names the next one).
    enrolled: u32,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

fn lock(m: &Mutex<Slot>) -> std::sync::MutexGuard<'_, Slot> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Enrolment {
    /// Self-enrolment of new persons into `bundle`; their identities are named
    /// `enrolled`, then `enrolled-2`, … (names the bundle does not have). Starts the
    /// training thread and sizes every buffer collection needs.
    pub fn new(bundle: Arc<Bundle>, options: EnrolmentOptions) -> std::io::Result<Enrolment> {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            wake: Condvar::new(),
        });
        let s = shared.clone();
        let b = bundle.clone();
        let thread = std::thread::Builder::new()
            .name("facecompose-enrol".into())
            .spawn(move || run(&b, &s))?;
        let n = bundle.scheme.n_points;
        let frames = options.frames.max(1);
        Ok(Enrolment {
            collection: Collection {
                crops: (0..frames)
                    .map(|_| OwnedImage::new(CROP_SIDE, CROP_SIDE, 1))
                    .collect(),
                shapes: vec![vec![Vec2::ZERO; n]; frames],
            },
            normalized: vec![vec![Vec2::ZERO; n]; frames],
            candidate: vec![Vec2::ZERO; n],
            bundle,
            options: EnrolmentOptions { frames, ..options },
            phase: Phase::Collecting,
            count: 0,
            last_kept: None,
            lost_since: None,
            other_since: None,
            collecting_for: 0.0,
            last_tracked: None,
            enrolled: 0,
            shared,
            thread: Some(thread),
        })
    }

    /// The bundle new persons are enrolled into.
    pub fn bundle(&self) -> &Arc<Bundle> {
        &self.bundle
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Frames collected for the person being enrolled.
    pub fn frames(&self) -> usize {
        self.count
    }

    pub fn options(&self) -> &EnrolmentOptions {
        &self.options
    }

    /// Forgets the person (a new stream, a seek): collection starts again, a training
    /// under way is dropped. The caller drops the enrolled identity from its tracker.
    pub fn restart(&mut self) {
        let mut slot = lock(&self.shared.slot);
        slot.generation += 1;
        if let Some(job) = slot.job.take() {
            self.collection = job.collection;
        }
        drop(slot);
        // Crops with the training thread come back with its (dropped) result; until
        // then nothing is kept.
        self.phase = Phase::Collecting;
        self.count = 0;
        self.last_kept = None;
        self.lost_since = None;
        self.other_since = None;
        self.collecting_for = 0.0;
        self.last_tracked = None;
    }

    /// Looks at the frame the tracker has just stepped on (`frame`, at `time` seconds):
    /// keeps it if it adds variety to a confident track of the generic model, starts
    /// training when enough are kept, and reports a finished training or a new person.
    pub fn observe(
        &mut self,
        tracker: &Tracker,
        frame: &ImageView,
        time: f64,
    ) -> Option<EnrolmentEvent> {
        if let Some(event) = self.poll() {
            return Some(event);
        }
        if tracker.state() != TrackState::Tracking {
            self.last_tracked = None;
            let since = *self.lost_since.get_or_insert(time);
            if time - since >= self.options.new_person_after
                && (self.count > 0 || self.phase != Phase::Collecting)
            {
                let was = self.phase;
                self.restart();
                if was == Phase::Enrolled || was == Phase::Training {
                    return Some(EnrolmentEvent::NewPerson);
                }
            }
            return None;
        }
        self.lost_since = None;
        if self.phase == Phase::Enrolled {
            // The track was lost and found again with another model: the tracker's
            // models compete on a found face, and the enrolled person's own wins on
            // them (on the webcam clip its residual is half the generic model's).
            let (adopted, tracks) = tracker.enrolled();
            if adopted && !tracks {
                let since = *self.other_since.get_or_insert(time);
                if time - since >= self.options.new_person_after {
                    self.restart();
                    return Some(EnrolmentEvent::NewPerson);
                }
            } else {
                self.other_since = None;
            }
        }
        if self.phase != Phase::Collecting || tracker.identity() != GENERIC {
            return None;
        }
        if let Some(t) = self.last_tracked.filter(|&t| time > t) {
            self.collecting_for += time - t;
        }
        self.last_tracked = Some(time);
        let kept = self.keep(tracker, frame, time);
        let enough = self.count >= self.options.frames
            || (self.count >= self.options.min_frames
                && self.collecting_for >= self.options.max_collection);
        if !kept || !enough {
            return None;
        }
        // Enough: hand the crops to the training thread.
        self.enrolled += 1;
        let job = Job {
            collection: std::mem::take(&mut self.collection),
            frames: self.count,
            name: self.next_name(),
        };
        let mut slot = lock(&self.shared.slot);
        slot.job = Some(job);
        drop(slot);
        self.shared.wake.notify_all();
        self.phase = Phase::Training;
        Some(EnrolmentEvent::Training { frames: self.count })
    }

    /// The name of the next person enrolled: `enrolled`, `enrolled-2`, … skipping the
    /// bundle's own names.
    fn next_name(&self) -> String {
        let mut k = self.enrolled;
        loop {
            let name = if k <= 1 {
                "enrolled".to_string()
            } else {
                format!("enrolled-{k}")
            };
            if self.bundle.identity(&name).is_none() {
                return name;
            }
            k += 1;
        }
    }

    /// Waits for a training under way to finish and reports it (at once when none is
    /// under way). For evaluations, which run faster than the frames' clock; the element
    /// never waits.
    pub fn wait(&mut self) -> Option<EnrolmentEvent> {
        if self.phase != Phase::Training {
            return None;
        }
        {
            let mut slot = lock(&self.shared.slot);
            while slot.result.is_none() && (slot.busy || slot.job.is_some()) {
                slot = self
                    .shared
                    .wake
                    .wait(slot)
                    .unwrap_or_else(|e| e.into_inner());
            }
        }
        self.poll()
    }

    /// A finished training, once.
    fn poll(&mut self) -> Option<EnrolmentEvent> {
        let mut slot = lock(&self.shared.slot);
        let (result, collection) = slot.result.take()?;
        drop(slot);
        self.collection = collection;
        if self.phase != Phase::Training {
            // Restarted while training: the crops are back, the result is dropped.
            return None;
        }
        self.count = 0;
        self.last_kept = None;
        Some(match result {
            Ok(enrolled) => {
                self.phase = Phase::Enrolled;
                EnrolmentEvent::Enrolled(enrolled)
            }
            Err(e) => {
                self.phase = Phase::Collecting;
                EnrolmentEvent::Failed(e)
            }
        })
    }

    /// Keeps the tracked frame if it is usable and adds variety; returns whether it did.
    fn keep(&mut self, tracker: &Tracker, frame: &ImageView, time: f64) -> bool {
        if self
            .last_kept
            .is_some_and(|t| time >= t && time - t < self.options.min_interval)
            || self.count >= self.collection.crops.len()
        {
            return false;
        }
        let fit = tracker.fit();
        let scheme = &self.bundle.scheme;
        if tracker.confidence() < self.options.min_confidence
            || fit.residual > MAX_RESIDUAL
            || fit.shape.len() != scheme.n_points
            || turn(scheme, &fit.shape).abs() > MAX_TURN
        {
            return false;
        }
        // Its shape in the normalized frame, against those kept.
        let to_reference = Similarity::align(&fit.shape, &self.bundle.reference);
        for (c, p) in self.candidate.iter_mut().zip(&fit.shape) {
            *c = to_reference.apply(*p);
        }
        let eyes = scheme.outer_eye_corners;
        let distinct = self.normalized[..self.count].iter().all(|k| {
            normalized_distance(&self.candidate, k, eyes) as f32 >= self.options.min_variety
        });
        if !distinct {
            return false;
        }
        let k = self.count;
        self.normalized[k].copy_from_slice(&self.candidate);
        crop(
            frame,
            &fit.shape,
            &mut self.collection.crops[k],
            &mut self.collection.shapes[k],
        );
        self.count += 1;
        self.last_kept = Some(time);
        true
    }
}

/// Copies the face region of `shape` in `frame` (channel 0) into the square `out`
/// ([`CROP_SIDE`]), reduced if larger (averaging the pixels each output pixel covers),
/// and `shape` into the crop's pixels as `points`.
fn crop(frame: &ImageView, shape: &[Vec2], out: &mut OwnedImage, points: &mut [Vec2]) {
    let (x0, y0, x1, y1) = face_region(shape, frame.width(), frame.height());
    let side = (x1 - x0).max(y1 - y0).max(1);
    let scale = (CROP_SIDE as f32 / side as f32).min(1.0);
    // Each output pixel averages a `taps × taps` grid of bilinear samples.
    let step = 1.0 / scale;
    let taps = step.ceil().clamp(1.0, 4.0) as usize;
    let origin = Vec2::new(x0 as f32, y0 as f32);
    let out_width = out.width();
    for y in 0..out.height() {
        for x in 0..out_width {
            let mut sum = 0.0;
            for j in 0..taps {
                for i in 0..taps {
                    // Output pixel (x, y) covers source pixels [x, x + 1) / scale.
                    let sx = x0 as f32 + (x as f32 + (i as f32 + 0.5) / taps as f32) * step - 0.5;
                    let sy = y0 as f32 + (y as f32 + (j as f32 + 0.5) / taps as f32) * step - 0.5;
                    sum += frame.sample1(sx, sy);
                }
            }
            out.data_mut()[y * out_width + x] =
                (sum / (taps * taps) as f32).round().clamp(0.0, 255.0) as u8;
        }
    }
    for (q, p) in points.iter_mut().zip(shape) {
        *q = (*p - origin + Vec2::splat(0.5)) * scale - Vec2::splat(0.5);
    }
}

/// The training thread: trains each job at low priority on one core and hands the
/// result back with the crops.
fn run(bundle: &Bundle, shared: &Shared) {
    // Below the streaming threads: on Linux `nice` applies to the calling thread (and
    // the pool's thread, started from it, inherits it).
    #[cfg(target_os = "linux")]
    // SAFETY: `nice` has no memory effects; its result (the new niceness) is not needed.
    unsafe {
        libc::nice(10);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "facecompose-enrol-pool".into())
        .build()
        .ok();
    loop {
        let (job, generation) = {
            let mut slot = lock(&shared.slot);
            loop {
                if slot.quit {
                    return;
                }
                if let Some(job) = slot.job.take() {
                    slot.busy = true;
                    break (job, slot.generation);
                }
                slot = shared.wake.wait(slot).unwrap_or_else(|e| e.into_inner());
            }
        };
        let start = Instant::now();
        let train = || train_collected(bundle, &job);
        let result = match &pool {
            Some(p) => p.install(train),
            None => train(),
        }
        .map(|(bundle, fitter)| Enrolled {
            name: job.name.clone(),
            bundle,
            fitter,
            frames: job.frames,
            seconds: start.elapsed().as_secs_f64(),
        });
        let mut slot = lock(&shared.slot);
        slot.busy = false;
        if slot.quit {
            return;
        }
        let result = if slot.generation == generation {
            result
        } else {
            Err("restarted".into())
        };
        slot.result = Some((result, job.collection));
        drop(slot);
        shared.wake.notify_all();
    }
}

/// Trains the identity of a job's crops: the bundle with it added and its fitter.
fn train_collected(bundle: &Bundle, job: &Job) -> Result<(Arc<Bundle>, Arc<Fitter>), String> {
    let (collection, frames) = (&job.collection, job.frames);
    let samples: Vec<Sample> = collection
        .crops
        .iter()
        .zip(&collection.shapes)
        .take(frames)
        .map(|(c, s)| Sample {
            shape: s.clone(),
            image: c.grey_to_rgb(),
        })
        .collect();
    let (identity, _) = train_added_identity(bundle, &job.name, &samples, &Quiet)
        .map_err(|e| format!("training '{}': {e}", job.name))?;
    let Some(aam) = identity.aam.as_ref() else {
        return Err(format!("{frames} frames are too few for an AAM"));
    };
    let fitter = Arc::new(Fitter::new(aam, &bundle.mesh, bundle.frame_scale));
    let mut out = bundle.clone();
    out.identities.push(identity);
    Ok((Arc::new(out), fitter))
}

impl Drop for Enrolment {
    fn drop(&mut self) {
        let busy = {
            let mut slot = lock(&self.shared.slot);
            slot.quit = true;
            slot.busy
        };
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take()
            && !busy
        {
            let _ = t.join();
        }
        // A training under way cannot be cancelled mid-way: its thread is left to finish
        // (seconds) and end on its own, so that stopping never waits for it.
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth test image: value = f(x, y).
    fn gradient(width: usize, height: usize) -> OwnedImage {
        let mut img = OwnedImage::new(width, height, 1);
        for y in 0..height {
            for x in 0..width {
                let v = 40.0 + 0.15 * x as f32 + 0.1 * y as f32;
                img.data_mut()[y * width + x] = v.round() as u8;
            }
        }
        img
    }

    fn face(cx: f32, cy: f32, size: f32) -> Vec<Vec2> {
        (0..68)
            .map(|i| {
                let a = i as f32 / 68.0 * std::f32::consts::TAU;
                Vec2::new(cx + 0.5 * size * a.cos(), cy + 0.6 * size * a.sin())
            })
            .collect()
    }

    /// The crop's pixel under each mapped landmark is the frame's pixel under the
    /// landmark: kept at the frame's resolution for a small face, reduced for a large one.
    #[test]
    fn crops_map_landmarks_onto_their_pixels() {
        for (w, h, size) in [(640, 480, 100.0), (1920, 1080, 400.0)] {
            let frame = gradient(w, h);
            let shape = face(w as f32 * 0.5, h as f32 * 0.45, size);
            let mut out = OwnedImage::new(CROP_SIDE, CROP_SIDE, 1);
            let mut points = vec![Vec2::ZERO; shape.len()];
            crop(&frame.view(), &shape, &mut out, &mut points);
            let (x0, _, x1, _) = face_region(&shape, w, h);
            let scale = (CROP_SIDE as f32 / (x1 - x0) as f32).min(1.0);
            for (p, q) in shape.iter().zip(&points) {
                let want = frame.view().sample1(p.x, p.y);
                let got = out.view().sample1(q.x, q.y);
                assert!(
                    (want - got).abs() <= 1.5,
                    "{w}×{h}: frame {want} at {p}, crop {got} at {q}"
                );
            }
            // The face's width in the crop is its width in the frame times the scale.
            let width = |s: &[Vec2]| {
                let xs = s.iter().map(|p| p.x);
                xs.clone().fold(f32::MIN, f32::max) - xs.fold(f32::MAX, f32::min)
            };
            assert!((width(&points) - width(&shape) * scale).abs() < 0.5);
        }
    }

    /// The nose tip off the eyes' bisector measures the head's turn, signed.
    #[test]
    fn turn_is_the_nose_tips_offset_in_eye_distances() {
        let scheme = Scheme::ibug68();
        let mut shape = vec![Vec2::ZERO; 68];
        let (r, l) = scheme.outer_eye_corners;
        shape[r] = Vec2::new(100.0, 100.0);
        shape[l] = Vec2::new(200.0, 100.0);
        shape[30] = Vec2::new(150.0, 150.0);
        assert!(turn(&scheme, &shape).abs() < 1e-6);
        shape[30].x = 170.0;
        assert!((turn(&scheme, &shape) - 0.2).abs() < 1e-5);
        shape[30].x = 130.0;
        assert!((turn(&scheme, &shape) + 0.2).abs() < 1e-5);
    }
}
