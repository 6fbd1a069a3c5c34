//! Component retargeting (paper Sec. III-B, eqs. 7 and 8): each facial component of the
//! tracked shape takes the geometry of a donor identity while keeping the tracked
//! expression.
//!
//! Per component φ, in the bundle's normalized frame:
//!
//! - `ΔF = F^tr_φ − S^tr_φ,0`: the tracked component (centered on its center) less the
//!   tracked identity's component mean (eq. 7, left);
//! - `ΔP = Φ^newᵀ · ΔF`: the expression in the donor's eigen-shapes (eq. 7, right);
//! - `F^new_φ = S^new_φ,0 + Φ^new · ΔP` (eq. 8).
//!
//! The bare face (jaw plus the four feature centers) is retargeted like the others; its
//! result gives the jaw and the centers at which the four features are placed. The tracked
//! global similarity `N(·; q)` (the least-squares similarity of the bundle's reference
//! onto the tracked shape) takes the result back to the image. When the generic model
//! tracks, `S^tr_φ,0` is the tracked person's own neutral, estimated online
//! ([`NeutralEstimate`]), so that the person's identity does not leak into what the
//! donor receives.
//!
//! One departure from eq. 8: the upper nose bridge (the scheme's [`Bridge`]: iBUG 68's
//! 27–29, on smooth skin between the eyes) is not taken from the nose donor but placed
//! as the tracked face places it against the synthesized eyes and nose tip. A landmark
//! there is where its face's eyes put it; moved with another person's nose it only
//! stretches the skin between the brows.
//!
//! Donors and the tracked identity may be annotated in different markups (the default
//! bundle's `franck` in FGNet's points converted, whose brows lie on the brow's midline
//! where iBUG 68 puts them on its upper edge): each identity's markup offset from the
//! generic model ([`Identity::markup_offset`]) takes `S^new_φ,0` into the tracked
//! identity's markup, and the plausibility bound measures in the generic model's.
//!
//! [`Identity::markup_offset`]: super::model::Identity::markup_offset
//!
//! A component whose donor is the tracked identity itself keeps its tracked geometry:
//! eq. 8 with `new = tr` would only project the tracked component onto the tracked
//! model's own eigen-shapes, moving it by that model's residual (sub-pixel noise, not
//! identity).

use glam::Vec2;
use nalgebra::DMatrix;

use super::component::centered_component_into;
use super::model::{Bundle, GENERIC, add_markup_offset};
use super::plausibility::Plausibility;
use super::scheme::{Bridge, Component, Scheme};
use super::shape::{Similarity, pose_free};

/// A donor's model of one component: its mean (centered) and eigen-shapes.
#[derive(Clone, Debug)]
struct DonorComponent {
    mean: Vec<f32>,
    /// 2n × k, orthonormal columns.
    basis: DMatrix<f32>,
}

/// Who gives each component its geometry: a donor identity's name, or `None` for the
/// tracked person's own.
pub type Donors = [Option<String>; 5];

/// The range of a component's weight (overall times its own): 0 keeps the tracked
/// geometry, 1 gives the donor's, beyond 1 exaggerates the difference and below 0 moves
/// away from the donor; the plausibility bound keeps either a face.
pub const STRENGTH_RANGE: (f32, f32) = (-1.0, 2.0);

/// Blend weights: overall, and per component in [`Component::ALL`] order, their product
/// clamped to [`STRENGTH_RANGE`]. The bare face's weight moves the jaw and where the
/// features sit; a feature's weight changes its own shape.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Strength {
    pub overall: f32,
    pub component: [f32; 5],
}

impl Default for Strength {
    fn default() -> Self {
        Strength {
            overall: 1.0,
            component: [1.0; 5],
        }
    }
}

/// The person's neutral component shapes, estimated robustly (per-coordinate median)
/// over the first frames of a track.
#[derive(Clone, Debug)]
pub struct NeutralEstimate {
    /// Frames to collect.
    capacity: usize,
    /// Row-major: one row of all centered components per frame.
    samples: Vec<f32>,
    frames: usize,
    /// The current estimate, in the same layout as a row.
    estimate: Vec<f32>,
    scratch: Vec<f32>,
}

impl NeutralEstimate {
    fn new(row: usize, capacity: usize) -> NeutralEstimate {
        NeutralEstimate {
            capacity: capacity.max(1),
            samples: vec![0.0; row * capacity.max(1)],
            frames: 0,
            estimate: vec![0.0; row],
            scratch: Vec::with_capacity(capacity.max(1)),
        }
    }

    /// Frames seen so far (at most the capacity).
    pub fn frames(&self) -> usize {
        self.frames
    }

    pub fn is_complete(&self) -> bool {
        self.frames >= self.capacity
    }

    fn restart(&mut self) {
        self.frames = 0;
    }

    /// Adds one frame's centered components and updates the median.
    fn observe(&mut self, row: &[f32]) {
        if self.is_complete() {
            return;
        }
        let n = self.estimate.len();
        self.samples[self.frames * n..(self.frames + 1) * n].copy_from_slice(row);
        self.frames += 1;
        for j in 0..n {
            self.scratch.clear();
            self.scratch
                .extend((0..self.frames).map(|f| self.samples[f * n + j]));
            let mid = self.scratch.len() / 2;
            let (_, m, _) = self.scratch.select_nth_unstable_by(mid, f32::total_cmp);
            self.estimate[j] = *m;
        }
    }
}

/// Frames over which the neutral of a generic-tracked person is estimated (2 s at 25 fps).
pub const NEUTRAL_FRAMES: usize = 50;

/// Retargets tracked shapes to the chosen donors. Built once per (bundle, tracked
/// identity, donors); [`Retargeter::retarget`] allocates nothing.
#[derive(Clone, Debug)]
pub struct Retargeter {
    scheme: Scheme,
    reference: Vec<Vec2>,
    /// Offset of each component in a row of centered components.
    offsets: [usize; 6],
    /// `S^tr_φ,0` of the tracked identity, one row; `None` when it is estimated online.
    tracked_mean: Option<Vec<f32>>,
    neutral: NeutralEstimate,
    donors: [Option<DonorComponent>; 5],
    /// The tracked identity's markup offset ([`Identity::markup_offset`]), which the
    /// plausibility bound takes out: it measures in the generic model's markup.
    ///
    /// [`Identity::markup_offset`]: super::model::Identity::markup_offset
    markup: Option<Vec<Vec2>>,
    strength: Strength,
    /// The bound that keeps the synthesized shape a face (`None`: the bundle's generic
    /// identity has no shape model), and the share of the move it kept last frame.
    plausibility: Option<Plausibility>,
    kept: f32,
    // Buffers.
    normalized: Vec<Vec2>,
    row: Vec<f32>,
    centers: [Vec2; 5],
    synthesized: Vec<Vec2>,
    coefficients: Vec<f32>,
}

/// The upper nose bridge of `synthesized` placed as the tracked face places it: the top
/// where the tracked top is relative to the eyes' inner corners (taken by the similarity
/// of the tracked corners onto the synthesized ones), and each ridge point at its tracked
/// fraction of the way from the top to the tip, and its tracked distance across that
/// line, in proportion to the synthesized line. These points lie on smooth skin and the
/// nose donor's are where its face's eyes put them; taken with the nose onto another
/// person's eyes, a higher top stretches the skin between the brows into a light band
/// that the donor's face does not have.
fn place_bridge(bridge: &Bridge, tracked: &[Vec2], synthesized: &mut [Vec2]) {
    let (r, l) = bridge.inner_eye_corners;
    let corners = Similarity::align(&[tracked[r], tracked[l]], &[synthesized[r], synthesized[l]]);
    let top = corners.apply(tracked[bridge.top]);
    let line = tracked[bridge.tip] - tracked[bridge.top];
    let length2 = line.length_squared();
    let new_line = synthesized[bridge.tip] - top;
    synthesized[bridge.top] = top;
    if length2 <= f32::MIN_POSITIVE {
        return;
    }
    for &i in &bridge.ridge {
        let v = tracked[i] - tracked[bridge.top];
        // v = along · line + across · line⊥
        let (along, across) = (v.dot(line) / length2, line.perp_dot(v) / length2);
        synthesized[i] = top + along * new_line + across * new_line.perp();
    }
}

/// Number of values of component `c` in a row (bare face: jaw plus four centers).
fn component_values(scheme: &Scheme, c: Component) -> usize {
    2 * scheme.component_len(c)
}

impl Retargeter {
    /// A retargeter for shapes tracked with identity `tracked` (a name of `bundle`, or
    /// `generic`), giving component φ the geometry of `donors[φ]`.
    pub fn new(bundle: &Bundle, tracked: &str, donors: &Donors) -> Result<Retargeter, String> {
        let scheme = bundle.scheme.clone();
        let valid = || bundle.names().join(", ");
        let tracked_id = bundle.identity(tracked).ok_or_else(|| {
            format!(
                "unknown tracked identity {} (known: {})",
                super::model::quoted(tracked),
                valid()
            )
        })?;
        let mut offsets = [0usize; 6];
        for c in Component::ALL {
            offsets[c.index() + 1] = offsets[c.index()] + component_values(&scheme, c);
        }
        let row = offsets[5];
        let tracked_mean = (tracked != GENERIC).then(|| {
            Component::ALL
                .iter()
                .flat_map(|&c| tracked_id.component(c).mean.iter().copied())
                .collect::<Vec<f32>>()
        });
        // The tracked identity's markup offset (`None`: the generic model's markup).
        let markup = tracked_id.markup_offset.clone();
        let mut built: [Option<DonorComponent>; 5] = Default::default();
        for c in Component::ALL {
            let Some(name) = donors[c.index()]
                .as_deref()
                .filter(|n| !n.is_empty() && *n != tracked)
            else {
                continue;
            };
            let donor = bundle.identity(name).ok_or_else(|| {
                format!(
                    "unknown donor {} for the {} (known: {})",
                    super::model::quoted(name),
                    c.name(),
                    bundle.donors().join(", ")
                )
            })?;
            if let Some(why) = bundle.donor_refusal(donor, c) {
                return Err(why);
            }
            let (basis, _) = bundle.component_basis(donor, c);
            // `S^new_φ,0` from the donor's mean shape in the generic model's markup (its
            // markup offset out), free of head pose where the scheme says how points
            // mirror (a photo's turned head does not come with it), then in the tracked
            // identity's markup: a brow or lip point that two markups define at different
            // places is no change of geometry.
            let (tracked_offset, donor_offset) =
                (markup.as_deref(), donor.markup_offset.as_deref());
            let mut mean = vec![0.0; component_values(&scheme, c)];
            match scheme.mirror.as_deref() {
                Some(mirror) if donor.mean_shape.len() == scheme.n_points => {
                    let shape = donor.generic_markup_mean();
                    let mut free = pose_free(&shape, mirror, &bundle.reference);
                    add_markup_offset(&mut free, tracked_offset, 1.0);
                    centered_component_into(&scheme, &free, c, &mut mean);
                }
                _ => {
                    // The donor's own component mean, moved by the offsets' component
                    // (a component is linear in its points).
                    let mut offset = vec![Vec2::ZERO; scheme.n_points];
                    add_markup_offset(&mut offset, tracked_offset, 1.0);
                    add_markup_offset(&mut offset, donor_offset, -1.0);
                    centered_component_into(&scheme, &offset, c, &mut mean);
                    let own = &donor.component(c).mean;
                    if own.len() == mean.len() {
                        mean.iter_mut().zip(own.iter()).for_each(|(m, o)| *m += o);
                    } else {
                        // (Refused below, with its length.)
                        mean = own.iter().copied().collect();
                    }
                }
            }
            if mean.len() != component_values(&scheme, c) || basis.nrows() != mean.len() {
                return Err(format!(
                    "donor '{name}' has a {} model of {} values, the scheme needs {}",
                    c.name(),
                    mean.len(),
                    component_values(&scheme, c)
                ));
            }
            built[c.index()] = Some(DonorComponent {
                mean,
                basis: basis.clone(),
            });
        }
        let max_k = built
            .iter()
            .flatten()
            .map(|d| d.basis.ncols())
            .max()
            .unwrap_or(0);
        Ok(Retargeter {
            reference: bundle.reference.clone(),
            offsets,
            tracked_mean,
            neutral: NeutralEstimate::new(row, NEUTRAL_FRAMES),
            donors: built,
            markup,
            strength: Strength::default(),
            plausibility: Plausibility::new(bundle),
            kept: 1.0,
            normalized: vec![Vec2::ZERO; scheme.n_points],
            row: vec![0.0; row],
            centers: [Vec2::ZERO; 5],
            synthesized: vec![Vec2::ZERO; scheme.n_points],
            coefficients: vec![0.0; max_k],
            scheme,
        })
    }

    pub fn set_strength(&mut self, strength: Strength) {
        self.strength = strength;
    }

    /// Whether `S^tr_φ,0` is estimated online (the generic model tracks).
    pub fn estimates_neutral(&self) -> bool {
        self.tracked_mean.is_none()
    }

    pub fn neutral(&self) -> &NeutralEstimate {
        &self.neutral
    }

    /// Takes over `other`'s neutral estimate (the same person, new donors).
    pub fn adopt_neutral(&mut self, other: &Retargeter) {
        if other.neutral.estimate.len() == self.neutral.estimate.len() {
            self.neutral = other.neutral.clone();
        }
    }

    /// Starts the neutral estimate again (a new track, or the `calibrate` request).
    pub fn calibrate(&mut self) {
        self.neutral.restart();
    }

    /// Cuts the tracked shape (normalized frame) into centered components, as training
    /// cut them: fills `self.row` and `self.centers`.
    fn cut(&mut self) {
        for c in Component::ALL {
            let (a, b) = (self.offsets[c.index()], self.offsets[c.index() + 1]);
            self.centers[c.index()] =
                centered_component_into(&self.scheme, &self.normalized, c, &mut self.row[a..b]);
        }
    }

    /// Eqs. 7 and 8 for component `c`, in place on its slice of `self.row` (centered).
    fn retarget_component(&mut self, c: Component) {
        let Some(donor) = &self.donors[c.index()] else {
            return;
        };
        let (a, b) = (self.offsets[c.index()], self.offsets[c.index() + 1]);
        let mean_tr = match &self.tracked_mean {
            Some(m) => &m[a..b],
            None => &self.neutral.estimate[a..b],
        };
        let f = &mut self.row[a..b];
        // ΔP = Φᵀ (F − S^tr_0)
        let k = donor.basis.ncols();
        for (j, coef) in self.coefficients[..k].iter_mut().enumerate() {
            let col = donor.basis.column(j);
            *coef = f
                .iter()
                .zip(mean_tr)
                .zip(col.iter())
                .map(|((&v, &m), &e)| (v - m) * e)
                .sum();
        }
        // F^new = S^new_0 + Φ ΔP
        for (i, v) in f.iter_mut().enumerate() {
            let mut x = donor.mean[i];
            for (j, &coef) in self.coefficients[..k].iter().enumerate() {
                x += donor.basis[(i, j)] * coef;
            }
            *v = x;
        }
    }

    /// The synthesized shape for `tracked` (image pixels), written to `out` (image
    /// pixels). `observe_neutral`: this frame is a tracked frame that may feed the
    /// neutral estimate.
    pub fn retarget(&mut self, tracked: &[Vec2], observe_neutral: bool, out: &mut Vec<Vec2>) {
        out.clear();
        if tracked.len() != self.scheme.n_points {
            out.extend_from_slice(tracked);
            return;
        }
        let q = Similarity::align(&self.reference, tracked);
        let qi = q.inverse();
        for (n, &p) in self.normalized.iter_mut().zip(tracked) {
            *n = qi.apply(p);
        }
        self.cut();
        if self.tracked_mean.is_none() && observe_neutral {
            let row = std::mem::take(&mut self.row);
            self.neutral.observe(&row);
            self.row = row;
        }
        let tracked_centers = self.centers;
        for c in Component::ALL {
            self.retarget_component(c);
        }
        let s = self.strength;
        let (lo, hi) = STRENGTH_RANGE;
        let w = |c: Component| (s.overall * s.component[c.index()]).clamp(lo, hi);
        // The bare face: jaw points, and the new feature centers.
        let bare = Component::BareFace;
        let bare_center = tracked_centers[bare.index()];
        let off = self.offsets[bare.index()];
        let jaw = self.scheme.points(bare);
        let wb = w(bare);
        for (k, &i) in jaw.iter().enumerate() {
            let p = bare_center + Vec2::new(self.row[off + 2 * k], self.row[off + 2 * k + 1]);
            self.synthesized[i] = self.normalized[i].lerp(p, wb);
        }
        for (m, f) in Component::FEATURES.iter().enumerate() {
            let j = off + 2 * (jaw.len() + m);
            let new_center = bare_center + Vec2::new(self.row[j], self.row[j + 1]);
            let center = tracked_centers[f.index()].lerp(new_center, wb);
            let wf = w(*f);
            let fo = self.offsets[f.index()];
            for (k, &i) in self.scheme.points(*f).iter().enumerate() {
                let own = self.normalized[i] - tracked_centers[f.index()];
                let new = Vec2::new(self.row[fo + 2 * k], self.row[fo + 2 * k + 1]);
                self.synthesized[i] = center + own.lerp(new, wf);
            }
        }
        if let Some(bridge) = &self.scheme.bridge {
            place_bridge(bridge, &self.normalized, &mut self.synthesized);
        }
        // A mix of far-apart donors may leave the space of faces: back toward the
        // tracked shape until it is within the bound.
        // (The generic model's markup, where the bound was measured: the tracked
        // identity's markup offset out, then back in.)
        let markup = self.markup.as_deref();
        add_markup_offset(&mut self.normalized, markup, -1.0);
        add_markup_offset(&mut self.synthesized, markup, -1.0);
        self.kept = match &mut self.plausibility {
            Some(p) => p.bound(&self.normalized, &mut self.synthesized),
            None => 1.0,
        };
        add_markup_offset(&mut self.normalized, markup, 1.0);
        add_markup_offset(&mut self.synthesized, markup, 1.0);
        out.extend(self.synthesized.iter().map(|&p| q.apply(p)));
    }

    /// The share of the move from the tracked to the synthesized shape that the
    /// plausibility bound kept on the last frame (1: the composition was inside it).
    pub fn kept(&self) -> f32 {
        self.kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neutral_is_the_median() {
        let mut n = NeutralEstimate::new(2, 5);
        for v in [1.0, 100.0, 2.0, 3.0, -50.0] {
            n.observe(&[v, 2.0 * v]);
        }
        assert!(n.is_complete());
        assert_eq!(n.estimate, vec![2.0, 4.0]);
        n.observe(&[1000.0, 1000.0]);
        assert_eq!(n.estimate, vec![2.0, 4.0]);
        n.restart();
        n.observe(&[7.0, 8.0]);
        assert_eq!(n.estimate, vec![7.0, 8.0]);
    }
}
