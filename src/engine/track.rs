//! Following one face through a video: searching → tracking → lost → searching.
//!
//! While searching, the caller runs the face detector (on its own thread if it likes:
//! [`Tracker::needs_detection`] says when) and hands the boxes to [`Tracker::step`]; the
//! face is fitted on that frame from the box. While tracking, a person's own AAM fits
//! each frame from the last frame's pose and shape, moved by the motion since; with the
//! generic model, the bundle's box → shape regressor runs its whole cascade on each frame
//! from a box laid on the last shape, so that the last frame's error is not carried
//! over. A fit whose residual is over the loss threshold, or whose shape jumps
//! implausibly, loses the track. The output shape is smoothed by a One-Euro filter
//! (little jitter at rest, little lag in motion).

use std::sync::Arc;

use glam::Vec2;

use super::detect::{BoxToPose, FaceBox};
use super::fit::{Fit, FitOptions, FitWorkspace, Fitter};
use super::image::{ImageView, OwnedImage, half_region_into};
use super::model::{Bundle, GENERIC, TrackedIdentity};
use super::regress::{
    ACQUIRE_STARTS, CHECK_STARTS, RegressionWorkspace, ShapeRegressor, Starts, TRACK_STARTS,
};
use super::shape::{Similarity, centroid, normalized_distance};

/// Where the tracker is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackState {
    Searching,
    Tracking,
    /// The track was lost on this frame; the next frame searches.
    Lost,
}

impl TrackState {
    pub fn name(self) -> &'static str {
        match self {
            TrackState::Searching => "searching",
            TrackState::Tracking => "tracking",
            TrackState::Lost => "lost",
        }
    }
}

/// One-Euro filter parameters (Casiez et al.): the cutoff frequency rises with speed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Smoothing {
    /// Cutoff at rest, Hz (lower: less jitter, more lag). 0 turns smoothing off.
    pub min_cutoff: f32,
    /// How fast the cutoff rises with speed (per pixel per second).
    pub beta: f32,
    /// Cutoff of the speed estimate, Hz.
    pub d_cutoff: f32,
}

impl Default for Smoothing {
    fn default() -> Self {
        Smoothing {
            min_cutoff: 3.0,
            beta: 0.5,
            d_cutoff: 1.0,
        }
    }
}

/// Tracker settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerOptions {
    /// A fit with a larger normalized residual loses the track.
    pub loss_threshold: f32,
    /// Fitting on the frame where a face is found, from the detector's box.
    pub acquire: FitOptions,
    /// Fitting on the frame where a face is found, from the shape that the bundle's
    /// box → shape regressor gives (where it has one): already near the face, so the fit
    /// refines at the finest level.
    pub acquire_regressed: FitOptions,
    /// How the generic AAM refines the regressor's shape on every tracked frame; `None`:
    /// it does not, the regressor's shape is the track (on the frame where the face is
    /// found too) and the AAM only scores it (its residual at that shape). On faces in
    /// the wild the generic AAM's refinement made the regressor's shapes worse (see the
    /// closing note of the tracking work), so `None` is the default.
    pub generic_fit: Option<FitOptions>,
    /// Average the regressor's shape with its shape on the image flipped left to right
    /// (where the scheme says how points swap), at twice the regression's cost. With the
    /// default bundle: faces68/test median NME 0.0348 → 0.0339, the webcam clip 0.0162 →
    /// 0.0150, the talking face 0.0245 → 0.0250; off by default for its cost.
    pub symmetric: bool,
    /// Fitting each tracked frame from the last frame's shape: coarse to fine (the
    /// finest level alone, 1.8× faster and as accurate on the talking-face video, lost
    /// the track on 29 % of the frames of its 720p upscale, against 13 %).
    pub track: FitOptions,
    /// Largest scale change from one frame to the next that is still the same face.
    pub max_scale_change: f32,
    /// Largest in-plane rotation from one frame to the next (radians).
    pub max_roll_change: f32,
    /// Largest in-plane rotation of a face as acquired from a detection (radians).
    pub max_acquired_roll: f32,
    pub smoothing: Smoothing,
    /// Whether the pyramid's reductions of a large face share their rows with the
    /// helper thread (`super::parallel`; the same bytes).
    pub parallel: bool,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        TrackerOptions {
            loss_threshold: 0.6,
            acquire: FitOptions::default(),
            acquire_regressed: FitOptions {
                max_iterations: 10,
                pose_iterations: 0,
                first_level: Some(0),
                ..FitOptions::default()
            },
            generic_fit: None,
            symmetric: false,
            // At the finest level 2 iterations: on the talking face NME 0.0123 against
            // 0.0122 with 4, the same share of the 720p upscale tracked (86.8 %, 88.0 %).
            track: FitOptions {
                max_iterations: 4,
                finest_iterations: Some(2),
                tolerance: 0.1,
                pose_iterations: 0,
                first_level: None,
                score_iterations: false,
            },
            max_scale_change: 0.25,
            max_roll_change: 10f32.to_radians(),
            max_acquired_roll: 30f32.to_radians(),
            smoothing: Smoothing::default(),
            parallel: false,
        }
    }
}

/// Per-coordinate One-Euro filter state.
#[derive(Clone, Debug, Default)]
struct OneEuro {
    value: Vec<Vec2>,
    speed: Vec<Vec2>,
    primed: bool,
}

fn alpha(cutoff: f32, dt: f32) -> f32 {
    let tau = 1.0 / (std::f32::consts::TAU * cutoff.max(1e-6));
    1.0 / (1.0 + tau / dt.max(1e-6))
}

impl OneEuro {
    fn reset(&mut self) {
        self.primed = false;
    }

    fn filter(&mut self, input: &[Vec2], dt: f32, p: &Smoothing) {
        if !self.primed || p.min_cutoff <= 0.0 || self.value.len() != input.len() {
            self.value.clear();
            self.value.extend_from_slice(input);
            self.speed.clear();
            self.speed.resize(input.len(), Vec2::ZERO);
            self.primed = true;
            return;
        }
        let ad = alpha(p.d_cutoff, dt);
        for ((v, s), x) in self.value.iter_mut().zip(&mut self.speed).zip(input) {
            let raw = (*x - *v) / dt.max(1e-6);
            *s = s.lerp(raw, ad);
            let a = alpha(p.min_cutoff + p.beta * s.length(), dt);
            *v = v.lerp(*x, a);
        }
    }
}

/// The absolute difference of two angles (radians), in [0, π].
fn angle_between(a: f64, b: f64) -> f32 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d) as f32
}

/// A track whose scale differs from a detection's by more than this factor has drifted.
pub const DRIFT_SCALE: f32 = 1.3;
/// A track whose center is more than this many detection-box widths from the
/// detection's has drifted.
pub const DRIFT_SHIFT: f32 = 0.3;

/// A track whose shape is on average farther than this many inter-ocular distances from
/// the regressor's shape from a detection of the same face has drifted. Tracking the
/// webcam clip and the talking face with the default bundle, the checks measured a
/// median of 0.007–0.008 and at most 0.023 (0.044 with its earlier, smaller regressor); a
/// track that slid off a feature is off by more than 0.1.
pub const DRIFT_DISTANCE: f32 = 0.08;

/// Seconds between the detections that check a tracked face for drift, by default.
pub const REDETECTION_INTERVAL: f64 = 0.5;

/// A detection is of the tracked face when its IoU with the tracked shape's box is more
/// than 0.05 (the smallest f32 above it, as `best_overlap` takes an inclusive bound).
const DRIFT_MIN_IOU: f32 = f32::from_bits(0.05f32.to_bits() + 1);

/// A "fit" that only scores its start: the residual at the regressor's shape.
const SCORE_ONLY: FitOptions = FitOptions {
    max_iterations: 0,
    finest_iterations: Some(0),
    tolerance: 0.0,
    pose_iterations: 0,
    first_level: Some(0),
    score_iterations: false,
};

/// The largest number of pyramid octaves kept.
const OCTAVES: usize = 6;

/// The crop around a tracked shape that a drift check's detection searches: its
/// bounding box grown by 3/4 of its larger side on each side (the face some 2/5 of the
/// crop), clamped to the frame; `(x0, y0, x1, y1)`, the whole frame for an empty shape.
pub fn face_region(shape: &[Vec2], width: usize, height: usize) -> (usize, usize, usize, usize) {
    grown_box(shape, width, height, 0.75)
}

/// The region around a tracked shape that the next frame's fit and regressor read: its
/// bounding box grown by 1/5 of its larger side on each side (the regressor's features
/// lie in the box of the shape it starts from, the mean laid on the last shape moved by
/// the track's velocity, and a face strays less than that from its predicted place in a
/// frame), clamped to the frame; the whole frame for an empty shape. A frame's RGB
/// formats convert only this region to luma, and the pyramid reduces only it: at 1080p
/// it is most of the luma conversion's cost.
pub fn fit_region(shape: &[Vec2], width: usize, height: usize) -> (usize, usize, usize, usize) {
    grown_box(shape, width, height, 0.2)
}

/// `shape`'s bounding box grown by `margin` of its larger side on each side.
fn grown_box(
    shape: &[Vec2],
    width: usize,
    height: usize,
    margin: f32,
) -> (usize, usize, usize, usize) {
    if shape.is_empty() {
        return (0, 0, width, height);
    }
    let b = FaceBox::of_points(shape);
    let m = margin * b.width.max(b.height);
    let clamp = |v: f32, max: usize| (v.max(0.0) as usize).min(max);
    (
        clamp(b.x - m, width),
        clamp(b.y - m, height),
        clamp(b.x + b.width + m + 1.0, width),
        clamp(b.y + b.height + m + 1.0, height),
    )
}

/// Where a fit starts.
#[derive(Clone, Copy, Debug)]
enum Start {
    /// The mean shape at a pose.
    Pose(Similarity),
    /// The last frame's shape parameters at a pose.
    Last(Similarity),
    /// The regressor's shape (`Tracker::regressed`).
    Regressed,
}

/// What makes a candidate plausible, besides its residual and a center in the frame.
#[derive(Clone, Copy, Debug)]
enum Check {
    /// Found from a detection: near upright, as the detector finds faces.
    Acquired,
    /// Fitted from the last frame at this pose: no jump in scale or roll (an AAM fit
    /// that jumps has diverged).
    Fitted(Similarity),
    /// The regressor's whole cascade: a large change from the last frame is the cascade
    /// correcting the last frame's error, not a divergence.
    Regressed,
}

/// A face tracker over one stream.
pub struct Tracker {
    fitters: Vec<(String, Arc<Fitter>)>,
    /// Fixed identity (index into `fitters`), or `None` for auto.
    fixed: Option<usize>,
    current: usize,
    box_to_pose: BoxToPose,
    regressor: Option<Arc<ShapeRegressor>>,
    regression_ws: RegressionWorkspace,
    regressed: Vec<Vec2>,
    /// The last shape moved by the motion since (a buffer kept between frames).
    last_moved: Vec<Vec2>,
    /// The outer eye corners (the scheme's), for distances in inter-ocular units.
    eyes: (usize, usize),
    /// The scheme's point permutation under a left-right flip.
    mirror: Option<Vec<usize>>,
    /// The fitter of a person enrolled on this stream ([`Tracker::adopt`]), whose
    /// landmarks are the regressor's own (so that the drift check compares shapes).
    enrolled: Option<usize>,
    disagreement: Option<f32>,
    shape_checks: u64,
    drift_recoveries: u64,
    options: TrackerOptions,
    state: TrackState,
    fit: Fit,
    candidate: Fit,
    ws: FitWorkspace,
    octaves: Vec<OwnedImage>,
    velocity: Vec2,
    last_time: Option<f64>,
    smoother: OneEuro,
    start: Vec<f32>,
}

impl std::fmt::Debug for Tracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tracker")
            .field("identity", &self.identity())
            .field("state", &self.state)
            .finish()
    }
}

impl Tracker {
    /// A tracker with the AAM of `identity`: a name, `generic`, or `auto` (at each
    /// acquisition, the identity whose AAM fits best).
    pub fn new(
        bundle: &Bundle,
        identity: &str,
        options: TrackerOptions,
    ) -> Result<Tracker, String> {
        Tracker::with_fitters(bundle, &Tracker::fitters(bundle), identity, options)
    }

    /// The fitter of every identity of `bundle` that has an AAM (precomputing them costs
    /// tens of milliseconds: a caller that changes identities keeps these).
    pub fn fitters(bundle: &Bundle) -> Vec<(String, Arc<Fitter>)> {
        std::iter::once(&bundle.generic)
            .chain(&bundle.identities)
            .filter_map(|id| {
                let aam = id.aam.as_ref()?;
                Some((
                    id.name.clone(),
                    Arc::new(Fitter::new(aam, &bundle.mesh, bundle.frame_scale)),
                ))
            })
            .collect()
    }

    /// A tracker over fitters made by [`Tracker::fitters`] for `bundle`.
    pub fn with_fitters(
        bundle: &Bundle,
        bundle_fitters: &[(String, Arc<Fitter>)],
        identity: &str,
        options: TrackerOptions,
    ) -> Result<Tracker, String> {
        // Room for a person enrolled on the stream.
        let mut fitters = Vec::with_capacity(bundle_fitters.len() + 1);
        fitters.extend_from_slice(bundle_fitters);
        let fixed = match TrackedIdentity::parse(identity) {
            TrackedIdentity::Auto => None,
            TrackedIdentity::Named(name) => match fitters.iter().position(|(n, _)| *n == name) {
                Some(i) => Some(i),
                None => {
                    let names: Vec<&str> = fitters.iter().map(|(n, _)| n.as_str()).collect();
                    return Err(format!(
                        "no AAM for identity {} (identities with an AAM: {}, or auto)",
                        super::model::quoted(identity),
                        names.join(", ")
                    ));
                }
            },
        };
        Ok(Tracker {
            current: fixed.unwrap_or(0),
            fitters,
            fixed,
            box_to_pose: bundle.box_to_pose,
            regressor: bundle.regressor.clone(),
            regression_ws: RegressionWorkspace::default(),
            regressed: Vec::new(),
            last_moved: Vec::new(),
            eyes: bundle.scheme.outer_eye_corners,
            mirror: bundle.scheme.mirror.clone(),
            enrolled: None,
            disagreement: None,
            shape_checks: 0,
            drift_recoveries: 0,
            options,
            state: TrackState::Searching,
            fit: Fit::default(),
            candidate: Fit::default(),
            ws: FitWorkspace::default(),
            octaves: Vec::new(),
            velocity: Vec2::ZERO,
            last_time: None,
            smoother: OneEuro::default(),
            start: Vec::new(),
        })
    }

    pub fn state(&self) -> TrackState {
        self.state
    }

    /// Whether the next step wants the detector's boxes.
    pub fn needs_detection(&self) -> bool {
        self.state != TrackState::Tracking
    }

    /// The identity whose AAM tracks.
    pub fn identity(&self) -> &str {
        &self.fitters[self.current].0
    }

    /// Whether a person enrolled on the stream was adopted ([`Tracker::adopt`]), and
    /// whether their model is the one that tracks.
    pub fn enrolled(&self) -> (bool, bool) {
        (self.enrolled.is_some(), self.enrolled == Some(self.current))
    }

    pub fn options(&self) -> &TrackerOptions {
        &self.options
    }

    pub fn set_options(&mut self, options: TrackerOptions) {
        self.options = options;
    }

    /// The last fit (unsmoothed).
    pub fn fit(&self) -> &Fit {
        &self.fit
    }

    /// The tracked shape, smoothed, in frame pixels (meaningful while tracking).
    pub fn shape(&self) -> &[Vec2] {
        &self.smoother.value
    }

    /// Takes `fitter`, the AAM of a person just enrolled (named `name`; one enrolled at a
    /// time: it replaces the last one), as the current identity from the current shape:
    /// it scores the regressor's track (and fits it, where the bundle has no regressor).
    /// With `auto`, later acquisitions try it first.
    pub fn adopt(&mut self, name: &str, fitter: Arc<Fitter>) {
        self.forget();
        self.fitters.push((name.to_string(), fitter.clone()));
        let k = self.fitters.len() - 1;
        self.enrolled = Some(k);
        if self.fixed.is_some() {
            self.fixed = Some(k);
        }
        self.current = k;
        if self.state == TrackState::Tracking && !self.fit.shape.is_empty() {
            // The new model's parameters of the tracked shape, for the next frame's fit.
            let mut params = std::mem::take(&mut self.fit.params);
            self.fit.pose = fitter.project(&self.fit.shape, &mut params);
            self.fit.params = params;
        }
    }

    /// Drops the enrolled person's fitter (a new person): the generic model tracks
    /// again, from the next detection.
    pub fn forget(&mut self) {
        let Some(k) = self.enrolled.take() else {
            return;
        };
        self.fitters.remove(k);
        let generic = self
            .fitters
            .iter()
            .position(|(n, _)| n == GENERIC)
            .unwrap_or(0);
        if self.fixed.is_some() {
            self.fixed = Some(generic);
        }
        if self.current == k {
            self.current = generic;
            self.reset();
        } else if self.current > k {
            self.current -= 1;
        }
    }

    /// Forget the track (a discontinuity: a seek, a new stream, new caps).
    pub fn reset(&mut self) {
        self.state = TrackState::Searching;
        self.disagreement = None;
        self.velocity = Vec2::ZERO;
        self.last_time = None;
        self.smoother.reset();
    }

    /// Octave 0 is the frame itself; the others are kept between frames. While a face
    /// is tracked only its [`fit_region`] is reduced (the fit and the regressor read
    /// nowhere else), unless `whole`; otherwise the whole frame.
    fn build_pyramid(&mut self, frame: &ImageView, whole: bool) {
        let (mut x0, mut y0, mut x1, mut y1) = if self.state == TrackState::Tracking && !whole {
            fit_region(&self.fit.shape, frame.width(), frame.height())
        } else {
            (0, 0, frame.width(), frame.height())
        };
        let mut n = 0;
        let (mut w, mut h) = (frame.width(), frame.height());
        while n + 1 < OCTAVES && w >= 32 && h >= 32 {
            if self.octaves.len() <= n {
                self.octaves.push(OwnedImage::new(0, 0, 1));
            }
            let (done, rest) = self.octaves.split_at_mut(n);
            let src = if n == 0 { *frame } else { done[n - 1].view() };
            half_region_into(&src, &mut rest[0], (x0, y0, x1, y1), self.options.parallel);
            (x0, y0, x1, y1) = (x0 / 2, y0 / 2, x1.div_ceil(2), y1.div_ceil(2));
            w /= 2;
            h /= 2;
            n += 1;
        }
        self.octaves.truncate(n);
    }

    /// The pyramid views of `frame` and the kept octaves.
    fn views<'a>(&'a self, frame: &ImageView<'a>) -> ([ImageView<'a>; OCTAVES], usize) {
        let mut views = [*frame; OCTAVES];
        let n = 1 + self.octaves.len();
        for (v, o) in views[1..n].iter_mut().zip(&self.octaves) {
            *v = o.view();
        }
        (views, n)
    }

    /// The regressor's shape into `self.regressed`: the whole cascade from the mean laid
    /// on the image by `pose` (a detector box's, on acquisition, or one that lays the
    /// mean on the last frame's shape, while tracking). False when the bundle has no
    /// regressor.
    fn regress(&mut self, frame: &ImageView, pose: &Similarity) -> bool {
        self.regress_from(frame, pose, &TRACK_STARTS)
    }

    /// As [`Tracker::regress`], the cascade also run from the boxes near `pose` that
    /// `starts` gives (a detector box's: [`ACQUIRE_STARTS`] to acquire a face,
    /// [`CHECK_STARTS`] to check a track), averaged.
    fn regress_from(&mut self, frame: &ImageView, pose: &Similarity, starts: &Starts) -> bool {
        let Some(r) = self.regressor.clone() else {
            return false;
        };
        let mut regressed = std::mem::take(&mut self.regressed);
        let mut ws = std::mem::take(&mut self.regression_ws);
        let (views, n) = self.views(frame);
        let mirror = self.mirror.as_deref().filter(|_| self.options.symmetric);
        r.predict_from_box_into(&views[..n], pose, starts, mirror, &mut ws, &mut regressed);
        self.regressed = regressed;
        self.regression_ws = ws;
        true
    }

    /// The box frame for the regressor on a tracked frame: the one that lays its mean on
    /// the last frame's shape moved by the motion since. Only where the face is comes from
    /// the last frame; the cascade runs from the mean, so the last frame's error in the
    /// shape is not carried over and a track that slid comes back.
    fn tracked_box(&mut self) -> Option<Similarity> {
        let r = self.regressor.as_ref()?;
        let mut start = std::mem::take(&mut self.last_moved);
        start.clear();
        start.extend(self.fit.shape.iter().map(|&p| p + self.velocity));
        let pose = r.box_on(&start);
        self.last_moved = start;
        Some(pose)
    }

    /// Whether the regressor's cascade is the track (the generic model, or a person
    /// enrolled on the stream, whose AAM then scores it) rather than an AAM fit from the
    /// last frame (a bundle identity's own model). An enrolled person's AAM, trained on
    /// the regressor's landmarks, tracked less well than the regressor measured on the
    /// webcam clip and the talking face: from the last frame 0.0181 / 0.0248 NME, refining
    /// the regressor's shape 0.0168 / 0.0249, scoring it 0.0162 / 0.0244.
    fn regressor_tracks(&self) -> bool {
        self.fitters[self.current].0 == GENERIC || self.enrolled == Some(self.current)
    }

    /// The candidate from the regressor's shape, when it tracks: refined by
    /// [`TrackerOptions::generic_fit`], or the regressor's shape itself, scored by the
    /// current AAM.
    fn fit_generic(&mut self, frame: &ImageView) {
        match self.options.generic_fit {
            Some(options) => self.fit_with(self.current, frame, Start::Regressed, options),
            None => self.score_regressed(frame),
        }
    }

    /// `self.candidate` = the regressor's shape, with the current fitter's residual there.
    fn score_regressed(&mut self, frame: &ImageView) {
        self.fit_with(self.current, frame, Start::Regressed, SCORE_ONLY);
        self.candidate.shape.clear();
        self.candidate.shape.extend_from_slice(&self.regressed);
    }

    /// Fits fitter `k` into `self.candidate` from `start`.
    fn fit_with(&mut self, k: usize, frame: &ImageView, start: Start, options: FitOptions) {
        let fitter = self.fitters[k].1.clone();
        let mut params = std::mem::take(&mut self.start);
        params.clear();
        let pose = match start {
            Start::Pose(pose) => pose,
            Start::Last(pose) => {
                params.extend_from_slice(&self.fit.params);
                pose
            }
            Start::Regressed => fitter.project(&self.regressed, &mut params),
        };
        let mut ws = std::mem::take(&mut self.ws);
        let mut candidate = std::mem::take(&mut self.candidate);
        let (views, n) = self.views(frame);
        fitter.fit_into(
            &views[..n],
            pose,
            &params,
            &options,
            &mut ws,
            &mut candidate,
        );
        self.ws = ws;
        self.candidate = candidate;
        self.start = params;
    }

    fn plausible(&self, frame: &ImageView, check: Check) -> bool {
        let f = &self.candidate;
        if !f.residual.is_finite() || f.residual > self.options.loss_threshold {
            return false;
        }
        let c = centroid(&f.shape);
        if c.x < 0.0 || c.y < 0.0 || c.x >= frame.width() as f32 || c.y >= frame.height() as f32 {
            return false;
        }
        match check {
            Check::Fitted(p) => {
                let r = (f.pose.scale() / p.scale()) as f32;
                let turn = angle_between(f.pose.angle(), p.angle());
                (1.0 - self.options.max_scale_change..=1.0 / (1.0 - self.options.max_scale_change))
                    .contains(&r)
                    && turn <= self.options.max_roll_change
            }
            // The detector finds upright faces: an acquisition fit that rolled far off
            // upright went wrong.
            Check::Acquired => f.pose.angle().abs() as f32 <= self.options.max_acquired_roll,
            Check::Regressed => true,
        }
    }

    /// The detection of the tracked face in `detections` if it says the track has
    /// drifted, else `None`. The detection overlapping the tracked shape most is the
    /// tracked face's; it disagrees when its box gives a pose more than [`DRIFT_SCALE`]×
    /// larger or smaller or a center more than [`DRIFT_SHIFT`] face widths away, or (with
    /// a regressor, while the generic model tracks) when the regressor's shape from that
    /// box, an estimate independent of the track, is on average more than
    /// [`DRIFT_DISTANCE`] inter-ocular distances from the tracked shape. Detections
    /// elsewhere (another face) say nothing.
    fn drifted(&mut self, frame: &ImageView, detections: &[FaceBox]) -> Option<FaceBox> {
        if self.state != TrackState::Tracking || self.fit.shape.is_empty() {
            return None;
        }
        let tracked = FaceBox::of_points(&self.fit.shape);
        let d = tracked.best_overlap(detections, DRIFT_MIN_IOU)?;
        let p = self.box_to_pose.pose(&d);
        let ratio = (self.fit.pose.scale() / p.scale()) as f32;
        let shift = Vec2::new(
            (self.fit.pose.tx - p.tx) as f32,
            (self.fit.pose.ty - p.ty) as f32,
        );
        if !(1.0 / DRIFT_SCALE..=DRIFT_SCALE).contains(&ratio)
            || shift.length() > DRIFT_SHIFT * d.width
        {
            return Some(d);
        }
        // The shape check compares like with like: the regressor and the generic model
        // share the generic training set's landmark definitions, and a person enrolled on
        // the stream was landmarked by the regressor. A bundle identity's AAM may come
        // from another markup (`franck`'s from the FGNet points, converted): its track
        // and the regressor's shape differ by 0.06 inter-ocular distances on average on
        // the talking face though both are right, so it has the pose check only.
        // From the box and two shifted ones: fewer starts than an acquisition's, enough
        // to tell a slid track from a kept one (see `CHECK_STARTS`).
        if !self.regressor_tracks()
            || !self.regress_from(frame, &p, &CHECK_STARTS)
            || self.regressed.len() != self.fit.shape.len()
        {
            return None;
        }
        let distance = normalized_distance(&self.fit.shape, &self.regressed, self.eyes) as f32;
        self.shape_checks += 1;
        self.disagreement = Some(distance);
        (distance > DRIFT_DISTANCE).then_some(d)
    }

    /// The last drift check's disagreement on this track: the mean distance between the
    /// tracked shape and the regressor's shape from a detection, in inter-ocular
    /// distances (`None`: no check with a regressor since the face was found).
    pub fn disagreement(&self) -> Option<f32> {
        self.disagreement
    }

    /// Drift checks that compared the track with the regressor's shape (each sets
    /// [`Tracker::disagreement`]).
    pub fn shape_checks(&self) -> u64 {
        self.shape_checks
    }

    /// Times a drift check found the track off the face and acquired it again.
    pub fn drift_recoveries(&self) -> u64 {
        self.drift_recoveries
    }

    /// How much the track is to be trusted, in [0, 1] (0 while not tracking): the fit's
    /// residual against the loss threshold, `1 − residual / loss_threshold`, times the
    /// last drift check's agreement, `1 − disagreement / (2 · DRIFT_DISTANCE)` (1 before
    /// the first check), each clamped to [0, 1].
    pub fn confidence(&self) -> f32 {
        if self.state != TrackState::Tracking {
            return 0.0;
        }
        let fit = 1.0 - self.fit.residual / self.options.loss_threshold.max(1e-6);
        let agreement = self
            .disagreement
            .map_or(1.0, |d| 1.0 - d / (2.0 * DRIFT_DISTANCE));
        (fit.clamp(0.0, 1.0) * agreement.clamp(0.0, 1.0)).clamp(0.0, 1.0)
    }

    /// Acquires the face in box `face` (state Tracking if a plausible fit was found).
    fn acquire(&mut self, frame: &ImageView, face: &FaceBox, dt: f32) {
        self.state = TrackState::Searching;
        self.disagreement = None;
        let pose = self.box_to_pose.pose(face);
        let (start, options) = if self.regress_from(frame, &pose, &ACQUIRE_STARTS) {
            (Start::Regressed, self.options.acquire_regressed)
        } else {
            (Start::Pose(pose), self.options.acquire)
        };
        let mut candidates = match self.fixed {
            Some(k) => k..k + 1,
            None => 0..self.fitters.len(),
        };
        let mut chosen: Option<(usize, Fit)> = None;
        // The person enrolled on this stream is the one in front of the camera until a
        // new person is taken to be there ([`Tracker::forget`]): their own model is
        // taken when it fits; the others compete only when it does not.
        if let Some(k) = self.enrolled.filter(|_| self.fixed.is_none()) {
            self.fit_with(k, frame, start, options);
            if self.plausible(frame, Check::Acquired) {
                chosen = Some((k, self.candidate.clone()));
                candidates = 0..0;
            }
        }
        for k in candidates {
            self.fit_with(k, frame, start, options);
            if self.plausible(frame, Check::Acquired)
                && chosen
                    .as_ref()
                    .is_none_or(|(_, f)| self.candidate.residual < f.residual)
            {
                chosen = Some((k, self.candidate.clone()));
            }
        }
        let Some((k, fit)) = chosen else {
            return;
        };
        self.current = k;
        self.fit = fit;
        if matches!(start, Start::Regressed)
            && self.regressor_tracks()
            && self.options.generic_fit.is_none()
        {
            // The identities compete on their AAM fits; the generic model's (and an
            // enrolled person's) track is the regressor's shape.
            self.score_regressed(frame);
            std::mem::swap(&mut self.fit, &mut self.candidate);
        }
        self.state = TrackState::Tracking;
        self.velocity = Vec2::ZERO;
        self.smoother.reset();
        let smoothing = self.options.smoothing;
        self.smoother.filter(&self.fit.shape, dt, &smoothing);
    }

    /// One frame (grey, or the luma plane) at `time` seconds. `detections` are the
    /// detector's boxes for this frame (or a recent one) when [`needs_detection`] asked
    /// for them, or from a periodic check while tracking (after this frame is tracked,
    /// the track is compared with the detection of its face, and acquired again from it
    /// when they disagree: [`Tracker::disagreement`]); `None` when no detection ran.
    ///
    /// [`needs_detection`]: Tracker::needs_detection
    pub fn step(
        &mut self,
        frame: &ImageView,
        time: f64,
        detections: Option<&[FaceBox]>,
    ) -> TrackState {
        let dt = match self.last_time {
            Some(t) if time > t => (time - t) as f32,
            _ => 1.0 / 25.0,
        };
        self.last_time = Some(time);
        // A detection while tracking is a drift check, which reads around the detection:
        // the whole frame's pyramid then.
        self.build_pyramid(frame, detections.is_some());
        match self.state {
            TrackState::Tracking => {
                let previous = self.fit.pose;
                let mut pose = previous;
                pose.tx += self.velocity.x as f64;
                pose.ty += self.velocity.y as f64;
                let check = match self.tracked_box().filter(|_| self.regressor_tracks()) {
                    Some(b) if self.regress(frame, &b) => {
                        self.fit_generic(frame);
                        Check::Regressed
                    }
                    _ => {
                        self.fit_with(self.current, frame, Start::Last(pose), self.options.track);
                        Check::Fitted(previous)
                    }
                };
                if self.plausible(frame, check) {
                    self.velocity = Vec2::new(
                        (self.candidate.pose.tx - previous.tx) as f32,
                        (self.candidate.pose.ty - previous.ty) as f32,
                    );
                    std::mem::swap(&mut self.fit, &mut self.candidate);
                    let smoothing = self.options.smoothing;
                    self.smoother.filter(&self.fit.shape, dt, &smoothing);
                } else {
                    self.state = TrackState::Lost;
                    self.velocity = Vec2::ZERO;
                    self.smoother.reset();
                    return self.state;
                }
                if let Some(face) = detections.and_then(|d| self.drifted(frame, d)) {
                    // The track has drifted off the face the detector sees: acquire it
                    // again from that detection.
                    self.drift_recoveries += 1;
                    self.acquire(frame, &face, dt);
                }
            }
            TrackState::Searching | TrackState::Lost => {
                self.state = TrackState::Searching;
                let Some(best) =
                    detections.and_then(|d| d.iter().max_by(|a, b| a.score.total_cmp(&b.score)))
                else {
                    return self.state;
                };
                let best = *best;
                self.acquire(frame, &best, dt);
            }
        }
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fit's region holds the shape's box with a margin and lies inside the drift
    /// check's crop; both are clamped to the frame, and an empty shape has the frame.
    #[test]
    fn the_fit_region_holds_the_shape_inside_the_checks_crop() {
        let shape = [Vec2::new(100.0, 80.0), Vec2::new(200.0, 230.0)];
        let (w, h) = (640, 480);
        let fit = fit_region(&shape, w, h);
        let crop = face_region(&shape, w, h);
        // The box is 100 × 150: margins of 30 and 112.5 pixels.
        assert_eq!(fit, (70, 50, 231, 261));
        assert_eq!(crop, (0, 0, 313, 343));
        assert!(crop.0 <= fit.0 && crop.1 <= fit.1 && crop.2 >= fit.2 && crop.3 >= fit.3);
        let corner = [Vec2::new(600.0, 440.0), Vec2::new(639.0, 479.0)];
        assert_eq!(fit_region(&corner, w, h), (592, 432, 640, 480));
        assert_eq!(fit_region(&[], w, h), (0, 0, w, h));
    }
}
