//! One face's track: what is done to a face on every frame, on a grey view of the frame.
//! The tracker finds the face from a detector's box and follows it (checking itself
//! against later detections), self-enrolment learns the person while they are tracked,
//! the retargeters give each component its donor's geometry (eqs. 7–8), and the
//! compositor readies the warp of the tracked shape onto the synthesized one. The element
//! runs one per face and keeps only what is GStreamer's: buffers, planes, metas,
//! messages, and the detection schedule.

use std::sync::Arc;

use glam::Vec2;

use super::compose::Compositor;
use super::detect::FaceBox;
use super::enrolment::{Enrolment, EnrolmentEvent, EnrolmentOptions, Phase};
use super::fit::{Fit, Fitter};
use super::image::ImageView;
use super::model::{Bundle, TrackedIdentity, quoted};
use super::retarget::{Donors, Retargeter, Strength};
use super::scheme::Component;
use super::texture::{ColourMap, DonorTexture, TextureScratch};
use super::track::{Smoothing, TrackState, Tracker, TrackerOptions};
use super::warp::{Plane, Resampling};

/// What a face track is made for: the tracked identity and the donors.
#[derive(Clone, Debug, PartialEq)]
pub struct FaceNames {
    /// `auto` (the bundle's people, else the generic model) or an identity with an AAM.
    pub identity: String,
    /// Per component, in [`Component::ALL`] order: a donor identity, or empty for the
    /// tracked person's own.
    pub donors: [String; 5],
    /// Per component: whether it is drawn with its donor's texture (the donor's mean
    /// texture, `super::texture`) as well as their geometry; a component of the tracked
    /// person's own keeps its own.
    pub texture: [bool; 5],
}

/// The numbers a face track runs with; they may change on any frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaceTuning {
    /// How far toward the donors (eq. 8's blend), overall and per component.
    pub strength: f64,
    pub component_strength: [f64; 5],
    /// The tracker's residual beyond which the face is lost.
    pub loss_threshold: f64,
    /// The landmark filter's minimum cutoff (Hz).
    pub smoothing: f64,
    /// Self-enrolment of an unknown person (with identity `auto` only).
    pub enrol: bool,
    /// Whether the helper thread takes half of the warp and of the pyramid's reductions
    /// (`super::parallel`).
    pub parallel: bool,
    /// How the composition's warp samples between pixels.
    pub resampling: Resampling,
}

impl FaceTuning {
    fn tracker_options(&self) -> TrackerOptions {
        TrackerOptions {
            loss_threshold: self.loss_threshold as f32,
            smoothing: Smoothing {
                min_cutoff: self.smoothing as f32,
                ..Smoothing::default()
            },
            parallel: self.parallel,
            ..TrackerOptions::default()
        }
    }

    fn strength(&self) -> Strength {
        Strength {
            overall: self.strength as f32,
            component: self.component_strength.map(|s| s as f32),
        }
    }
}

/// What is wrong with `names` for `bundle`, with the valid choices.
pub fn check_names(bundle: &Bundle, names: &FaceNames) -> Result<(), String> {
    let with_aam: Vec<&str> = std::iter::once(&bundle.generic)
        .chain(&bundle.identities)
        .filter(|i| i.aam.is_some())
        .map(|i| i.name.as_str())
        .collect();
    let id = names.identity.as_str();
    let known = match TrackedIdentity::parse(id) {
        TrackedIdentity::Auto => true,
        TrackedIdentity::Named(name) => with_aam.contains(&name.as_str()),
    };
    if !known {
        return Err(format!(
            "identity {} has no AAM in the bundle; valid: auto, {}",
            quoted(id),
            with_aam.join(", ")
        ));
    }
    for c in Component::ALL {
        let d = names.donors[c.index()].as_str();
        if d.is_empty() {
            continue;
        }
        let Some(donor) = bundle.identity(d) else {
            return Err(format!(
                "unknown donor {} for {}; valid: {} (or empty for the tracked person's own)",
                quoted(d),
                c.name(),
                bundle.donors().join(", ")
            ));
        };
        if let Some(why) = bundle.donor_refusal(donor, c) {
            return Err(why);
        }
    }
    Ok(())
}

/// One face: tracked, enrolled, retargeted and ready to be composed.
pub struct FaceTrack {
    bundle: Arc<Bundle>,
    names: FaceNames,
    tuning: FaceTuning,
    fitters: Vec<(String, Arc<Fitter>)>,
    tracker: Tracker,
    /// One per identity the tracker may use.
    retargeters: Vec<(String, Retargeter)>,
    compositor: Compositor,
    /// The bundle with the person enrolled on this track added, while there is one.
    enrolled: Option<(String, Arc<Bundle>)>,
    /// Self-enrolment, while `enrol` is on with identity `auto`.
    enrolment: Option<Enrolment>,
    /// Whether the last step tracked the face: the next step that tracks it after one that
    /// did not starts a new track (and a new neutral estimate).
    tracked_last_step: bool,
    synthesized: Vec<Vec2>,
    /// Synthesized points that fold prevention pulled back on the last step.
    pulled: u32,
    /// The share of the composition the plausibility bound kept on the last step.
    kept: f32,
    /// The donors' textures drawn after the warp, and their buffers.
    textures: Vec<DonorTexture>,
    texture_scratch: TextureScratch,
}

/// What one step did.
#[derive(Debug)]
pub struct FaceStep {
    pub state: TrackState,
    /// What self-enrolment did on this step, already acted on (an enrolled person is
    /// tracked and retargeted from now on).
    pub enrolment: Option<EnrolmentEvent>,
}

impl FaceTrack {
    /// A face track of `bundle`; `fitters` made before for the same bundle are reused
    /// (making them costs tens of milliseconds per identity).
    pub fn new(
        bundle: Arc<Bundle>,
        fitters: Option<Vec<(String, Arc<Fitter>)>>,
        names: &FaceNames,
        tuning: &FaceTuning,
    ) -> Result<FaceTrack, String> {
        check_names(&bundle, names)?;
        let fitters = fitters.unwrap_or_else(|| Tracker::fitters(&bundle));
        let tracker =
            Tracker::with_fitters(&bundle, &fitters, &names.identity, tuning.tracker_options())?;
        let retargeters = retargeters(&bundle, names, tuning)?;
        let mut compositor = Compositor::new(&bundle.reference)
            .map_err(|e| format!("the bundle's reference shape cannot be meshed: {e}"))?;
        compositor.set_parallel(tuning.parallel);
        compositor.set_resampling(tuning.resampling);
        let n = bundle.scheme.n_points;
        Ok(FaceTrack {
            names: names.clone(),
            tuning: *tuning,
            fitters,
            tracker,
            retargeters,
            compositor,
            enrolled: None,
            enrolment: None,
            tracked_last_step: false,
            synthesized: Vec::with_capacity(n),
            pulled: 0,
            kept: 1.0,
            textures: textures(&bundle, names),
            texture_scratch: TextureScratch::default(),
            bundle,
        })
    }

    pub fn bundle(&self) -> &Arc<Bundle> {
        &self.bundle
    }

    pub fn names(&self) -> &FaceNames {
        &self.names
    }

    pub fn tuning(&self) -> &FaceTuning {
        &self.tuning
    }

    pub fn fitters(&self) -> &[(String, Arc<Fitter>)] {
        &self.fitters
    }

    /// Takes on new names (what it makes anew runs with `tuning`; [`FaceTrack::set_tuning`]
    /// applies the numbers to the rest): new donors keep the track; a new identity starts
    /// a new track with the same fitters; a new bundle starts anew. Returns whether the
    /// track was reset.
    pub fn rename(
        &mut self,
        bundle: Arc<Bundle>,
        names: &FaceNames,
        tuning: &FaceTuning,
    ) -> Result<bool, String> {
        if !Arc::ptr_eq(&bundle, &self.bundle) {
            // Enrolment is made for its bundle: the next `set_tuning` starts it anew.
            *self = FaceTrack::new(bundle, None, names, tuning)?;
            return Ok(true);
        }
        check_names(&bundle, names)?;
        let mut retargeters = retargeters(&bundle, names, tuning)?;
        // New donors, same person: the neutral estimated so far still holds.
        for ((_, new), (_, old)) in retargeters.iter_mut().zip(&self.retargeters) {
            new.adopt_neutral(old);
        }
        let reset = names.identity != self.names.identity;
        if reset {
            self.tracker = Tracker::with_fitters(
                &bundle,
                &self.fitters,
                &names.identity,
                tuning.tracker_options(),
            )?;
            self.enrolled = None;
            self.tracked_last_step = false;
            if let Some(e) = self.enrolment.as_mut() {
                e.restart();
            }
        }
        self.retargeters = retargeters;
        if names.donors != self.names.donors || names.texture != self.names.texture {
            self.textures = textures(&bundle, names);
        }
        self.names = names.clone();
        if let Some((name, enrolled)) = self.enrolled.clone() {
            self.retarget_enrolled(&name, &enrolled, tuning)?;
        }
        Ok(reset)
    }

    /// Takes on new numbers, and starts or stops self-enrolment as they and the
    /// identity say. Fails when the enrolment thread cannot be started (and is tried
    /// again on the next call).
    pub fn set_tuning(&mut self, tuning: &FaceTuning) -> std::io::Result<()> {
        if *tuning != self.tuning {
            self.tracker.set_options(tuning.tracker_options());
            for (_, r) in &mut self.retargeters {
                r.set_strength(tuning.strength());
            }
            self.compositor.set_parallel(tuning.parallel);
            self.compositor.set_resampling(tuning.resampling);
            self.tuning = *tuning;
        }
        let wants = self.tuning.enrol && TrackedIdentity::parse(&self.names.identity).is_auto();
        let current = self
            .enrolment
            .as_ref()
            .is_some_and(|e| Arc::ptr_eq(e.bundle(), &self.bundle));
        if wants == current {
            return Ok(());
        }
        self.enrolment = None;
        self.forget_enrolled();
        if wants {
            self.enrolment = Some(Enrolment::new(
                self.bundle.clone(),
                EnrolmentOptions::default(),
            )?);
        }
        Ok(())
    }

    /// A discontinuity: the face is searched for again.
    pub fn reset(&mut self) {
        self.tracker.reset();
    }

    /// A new stream or a seek: maybe someone else, so self-enrolment starts over.
    pub fn new_stream(&mut self) {
        if let Some(e) = self.enrolment.as_mut() {
            e.restart();
            self.forget_enrolled();
        }
    }

    /// Takes the next tracked shapes as the person's neutral (eq. 7's `S^tr_0`).
    pub fn calibrate(&mut self) {
        for (_, r) in &mut self.retargeters {
            r.calibrate();
        }
    }

    /// Tracks the face on `view` at `time` (seconds), given the detector's boxes when a
    /// detection finished for this frame; while tracked, learns the person (self-
    /// enrolment) and synthesizes the shape the compositor then warps to.
    pub fn step(&mut self, view: &ImageView, time: f64, boxes: Option<&[FaceBox]>) -> FaceStep {
        let state = self.tracker.step(view, time, boxes);
        let mut news = None;
        if let Some(e) = self.enrolment.as_mut()
            && let Some(event) = e.observe(&self.tracker, view, time)
        {
            news = Some(match event {
                EnrolmentEvent::Enrolled(done) => {
                    let (bundle, fitter) = (done.bundle.clone(), done.fitter.clone());
                    match self.adopt(&done.name, bundle, fitter) {
                        Ok(()) => EnrolmentEvent::Enrolled(done),
                        Err(e) => EnrolmentEvent::Failed(e),
                    }
                }
                EnrolmentEvent::NewPerson => {
                    self.forget_enrolled();
                    EnrolmentEvent::NewPerson
                }
                other => other,
            });
        }
        if state == TrackState::Tracking {
            self.synthesize(!self.tracked_last_step);
        }
        self.tracked_last_step = state == TrackState::Tracking;
        FaceStep {
            state,
            enrolment: news,
        }
    }

    /// The synthesized shape of the tracked one, and the warp between them readied.
    fn synthesize(&mut self, new_track: bool) {
        let tracked = self.tracker.shape();
        let name = self.tracker.identity();
        if let Some((_, r)) = self.retargeters.iter_mut().find(|(n, _)| n == name) {
            if new_track {
                r.calibrate();
            }
            r.retarget(tracked, true, &mut self.synthesized);
            self.kept = r.kept();
        } else {
            self.kept = 1.0;
            self.synthesized.clear();
            self.synthesized.extend_from_slice(tracked);
        }
        self.pulled = if self.synthesized.len() == tracked.len() {
            self.compositor.prepare(tracked, &mut self.synthesized) as u32
        } else {
            0
        };
    }

    /// Warps one plane of the frame the last step tracked (see [`Compositor::warp`]),
    /// then draws the donors' textures where `names.texture` asks (`colour`: what the
    /// plane's channels hold).
    pub fn warp(&mut self, plane: &mut Plane, colour: &ColourMap) {
        self.compositor.warp(plane);
        self.draw_textures(&mut [(plane, colour)]);
    }

    /// Warps two planes of one geometry together (see [`Compositor::warp_pair`]), then
    /// draws the textures on both together.
    pub fn warp_pair<'a>(
        &mut self,
        (a, ca): (&mut Plane<'a>, &ColourMap),
        (b, cb): (&mut Plane<'a>, &ColourMap),
    ) {
        self.compositor.warp_pair(a, b);
        self.draw_textures(&mut [(a, ca), (b, cb)]);
    }

    fn draw_textures(&mut self, planes: &mut [(&mut Plane, &ColourMap)]) {
        for t in &self.textures {
            t.draw(planes, &self.synthesized, &mut self.texture_scratch);
        }
    }

    /// The tracker's state: as the last step left it, `Searching` after a reset.
    pub fn state(&self) -> TrackState {
        self.tracker.state()
    }

    pub fn needs_detection(&self) -> bool {
        self.tracker.needs_detection()
    }

    /// The tracked shape, in frame pixels.
    pub fn shape(&self) -> &[Vec2] {
        self.tracker.shape()
    }

    /// The synthesized shape of the last tracked step.
    pub fn synthesized(&self) -> &[Vec2] {
        &self.synthesized
    }

    pub fn pulled(&self) -> u32 {
        self.pulled
    }

    pub fn kept(&self) -> f32 {
        self.kept
    }

    pub fn fit(&self) -> &Fit {
        self.tracker.fit()
    }

    pub fn confidence(&self) -> f32 {
        self.tracker.confidence()
    }

    /// The identity tracked now.
    pub fn identity(&self) -> &str {
        self.tracker.identity()
    }

    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    pub fn compositor(&self) -> &Compositor {
        &self.compositor
    }

    /// Self-enrolment's phase, `None` while it is off.
    pub fn enrolment(&self) -> Option<Phase> {
        self.enrolment.as_ref().map(Enrolment::phase)
    }

    /// Tracks and retargets the person just enrolled, from the current shape.
    fn adopt(
        &mut self,
        name: &str,
        bundle: Arc<Bundle>,
        fitter: Arc<Fitter>,
    ) -> Result<(), String> {
        let tuning = self.tuning;
        self.retarget_enrolled(name, &bundle, &tuning)?;
        self.tracker.adopt(name, fitter);
        self.enrolled = Some((name.to_string(), bundle));
        Ok(())
    }

    /// A retargeter for the enrolled person `name` of `bundle` (their component means
    /// are `S^tr_0` of eq. 7), replacing the last enrolled person's.
    fn retarget_enrolled(
        &mut self,
        name: &str,
        bundle: &Bundle,
        tuning: &FaceTuning,
    ) -> Result<(), String> {
        let r = retargeter(bundle, name, &self.names, tuning)?;
        let old = self.enrolled.as_ref().map(|(n, _)| n.clone());
        self.retargeters
            .retain(|(n, _)| n != name && Some(n) != old.as_ref());
        self.retargeters.push((name.to_string(), r));
        Ok(())
    }

    /// Drops the enrolled person (a new person, or enrolment turned off).
    fn forget_enrolled(&mut self) {
        if let Some((name, _)) = self.enrolled.take() {
            self.retargeters.retain(|(n, _)| *n != name);
        }
        self.tracker.forget();
    }
}

/// The textures `names` asks for: one per donor, over the components it gives its
/// texture to; a donor without a texture gives none.
fn textures(bundle: &Bundle, names: &FaceNames) -> Vec<DonorTexture> {
    let mut by_donor: Vec<(&str, Vec<Component>)> = Vec::new();
    for c in Component::ALL {
        let donor = names.donors[c.index()].as_str();
        if !names.texture[c.index()] || donor.is_empty() {
            continue;
        }
        match by_donor.iter_mut().find(|(d, _)| *d == donor) {
            Some((_, cs)) => cs.push(c),
            None => by_donor.push((donor, vec![c])),
        }
    }
    by_donor
        .into_iter()
        .filter_map(|(d, cs)| DonorTexture::new(bundle, bundle.identity(d)?, &cs))
        .collect()
}

/// A retargeter to `names.donors` for every identity of `bundle` that can track.
fn retargeters(
    bundle: &Bundle,
    names: &FaceNames,
    tuning: &FaceTuning,
) -> Result<Vec<(String, Retargeter)>, String> {
    let mut out = Vec::new();
    for id in std::iter::once(&bundle.generic).chain(&bundle.identities) {
        if id.aam.is_some() {
            out.push((
                id.name.clone(),
                retargeter(bundle, &id.name, names, tuning)?,
            ));
        }
    }
    Ok(out)
}

/// The retargeter of `tracked` (an identity of `bundle`) to the donors of `names`.
fn retargeter(
    bundle: &Bundle,
    tracked: &str,
    names: &FaceNames,
    tuning: &FaceTuning,
) -> Result<Retargeter, String> {
    let donors: Donors = names.donors.clone().map(|d| (!d.is_empty()).then_some(d));
    let mut r = Retargeter::new(bundle, tracked, &donors)?;
    r.set_strength(tuning.strength());
    Ok(r)
}
