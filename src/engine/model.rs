//! The models of a bundle, in the paper's terms: point distribution models, AAMs,
//! component ASMs, identities.

use glam::Vec2;
use nalgebra::{DMatrix, DVector};

use super::detect::BoxToPose;
use super::mesh::Mesh;
use super::pca::LinearModel;
use super::scheme::{Component, Scheme};
use super::shape::Similarity;
use super::warp::frame::ReferenceFrame;

/// The shape model of an AAM: the PDM `S0, S1..Sm` (eq. 3) in the normalized frame and
/// Matthews & Baker's four similarity eigen-shapes, orthonormal together with it.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeModel {
    pub pdm: LinearModel,
    /// 2L × 4: `S0*`, its 90° rotation, x- and y-translation, orthonormalized.
    pub similarity: DMatrix<f32>,
}

/// Appearance `A0, A1..AM'` (eq. 2) of one pyramid level, grey levels in [0, 1] over the
/// pixels of `frame`.
#[derive(Clone, Debug, PartialEq)]
pub struct AppearanceLevel {
    pub frame: ReferenceFrame,
    pub model: LinearModel,
}

/// An Active Appearance Model of one identity (or the generic one).
#[derive(Clone, Debug, PartialEq)]
pub struct Aam {
    pub shape: ShapeModel,
    /// Level 0 is the finest.
    pub levels: Vec<AppearanceLevel>,
}

/// A component ASM `S^i_φ,0, Φ^i_φ`: the mean of a component's points centered on its
/// center, and its eigen-shapes. `basis` is `None` when the identity had too few images
/// for a basis of its own and uses the generic identity's.
#[derive(Clone, Debug, PartialEq)]
pub struct ComponentAsm {
    pub mean: DVector<f32>,
    pub basis: Option<(DMatrix<f32>, Vec<f32>)>,
}

/// Pixels per normalized unit of pyramid level `level` (each level halves the one
/// before) for level-0 pixels per unit `frame_scale`: the reference frames' and the
/// fitter's, one definition.
pub fn level_scale(frame_scale: f32, level: usize) -> f32 {
    frame_scale / (1u32 << level) as f32
}

/// One person of a bundle.
#[derive(Clone, Debug, PartialEq)]
pub struct Identity {
    pub name: String,
    /// Training images used.
    pub images: u32,
    /// Mean shape in the normalized frame.
    pub mean_shape: Vec<Vec2>,
    /// Level-0 reference frame of `mean_shape`, where `mean_texture` lives.
    pub texture_frame: ReferenceFrame,
    /// Mean colour texture, RGB interleaved, 0..=255, over `texture_frame`.
    pub mean_texture: Vec<f32>,
    pub aam: Option<Aam>,
    /// In [`Component::ALL`] order.
    pub components: Vec<ComponentAsm>,
    /// Where this identity's landmarks are defined apart from the generic model's, for
    /// an identity annotated in another markup (points converted from FGNet's): the
    /// mean of its annotated shapes less the generic model's landmarks of the same
    /// images, per point, in the normalized frame. `None`: the generic model's markup
    /// (annotated in the scheme's own, or landmarked by the generic model).
    pub markup_offset: Option<Vec<Vec2>>,
}

impl Identity {
    pub fn component(&self, c: Component) -> &ComponentAsm {
        &self.components[c.index()]
    }

    /// The mean shape in the generic model's markup: less the markup offset, where the
    /// identity has one ([`Identity::markup_offset`]).
    pub fn generic_markup_mean(&self) -> Vec<Vec2> {
        let mut shape = self.mean_shape.clone();
        add_markup_offset(&mut shape, self.markup_offset.as_deref(), -1.0);
        shape
    }
}

/// Adds `sign` times a markup offset (normalized frame; `None`: the generic model's
/// markup, nothing to add) to `shape`, point by point.
pub(crate) fn add_markup_offset(shape: &mut [Vec2], offset: Option<&[Vec2]>, sign: f32) {
    for (p, d) in shape.iter_mut().zip(offset.unwrap_or(&[])) {
        *p += sign * *d;
    }
}

/// `shape` (image pixels, in the markup of an identity whose markup offset is `offset`,
/// [`Identity::markup_offset`]) in the generic model's markup: less the offset, laid on
/// the image by the similarity that lays `reference` on `tracked` (the tracked shape,
/// whose frame the retargeter's normalized frame is; `shape` itself, or a shape
/// synthesized from it).
pub fn in_generic_markup(
    shape: &[Vec2],
    tracked: &[Vec2],
    offset: Option<&[Vec2]>,
    reference: &[Vec2],
) -> Vec<Vec2> {
    let Some(offset) = offset.filter(|o| o.len() == shape.len()) else {
        return shape.to_vec();
    };
    let q = Similarity::align(reference, tracked);
    let origin = q.apply(Vec2::ZERO);
    shape
        .iter()
        .zip(offset)
        .map(|(&p, &d)| p - (q.apply(d) - origin))
        .collect()
}

/// The name under which the generic, person-independent identity is stored.
pub const GENERIC: &str = "generic";

/// The name that asks for the best-fitting identity at each acquisition: not an identity.
pub const AUTO: &str = "auto";

/// The longest identity name, in bytes.
pub const MAX_NAME_LEN: usize = 128;

/// Why a name cannot name an identity of a bundle.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("an identity name must be 1 to {MAX_NAME_LEN} bytes, {0} has {1}")]
    Length(String, usize),
    #[error(
        "the identity name {0} has a control character or a comma (names are listed separated by commas)"
    )]
    Character(String),
    #[error(
        "the identity name '{0}' is reserved (generic: the person-independent model; auto: the choice of one)"
    )]
    Reserved(String),
}

/// Checks that `name` may name a new identity: 1 to [`MAX_NAME_LEN`] bytes, no control
/// character or comma, not [`GENERIC`] or [`AUTO`]. The one rule of the bundle file, the
/// manifests and enrolment.
pub fn check_identity_name(name: &str) -> Result<(), NameError> {
    if name.is_empty() || name.len() > MAX_NAME_LEN {
        return Err(NameError::Length(quoted(name), name.len()));
    }
    if name.chars().any(|c| c.is_control() || c == ',') {
        return Err(NameError::Character(quoted(name)));
    }
    if name == GENERIC || name == AUTO {
        return Err(NameError::Reserved(name.to_string()));
    }
    Ok(())
}

/// Whose model tracks: the best fit at each acquisition, or one identity of the bundle
/// (the generic model by its name, or by an empty name).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TrackedIdentity {
    Auto,
    Named(String),
}

impl TrackedIdentity {
    /// The choice a setting names: [`AUTO`], or an identity (empty: the generic model).
    pub fn parse(setting: &str) -> TrackedIdentity {
        match setting {
            AUTO => TrackedIdentity::Auto,
            "" => TrackedIdentity::Named(GENERIC.to_string()),
            name => TrackedIdentity::Named(name.to_string()),
        }
    }

    pub fn is_auto(&self) -> bool {
        *self == TrackedIdentity::Auto
    }
}

/// `name` quoted for a message: whole when short, else its first 48 characters and its
/// length (a name typed or pasted by mistake may be any size).
pub fn quoted(name: &str) -> String {
    const SHOWN: usize = 48;
    match name.char_indices().nth(SHOWN) {
        None => format!("'{name}'"),
        Some((end, _)) => format!("'{}…' ({} bytes)", &name[..end], name.len()),
    }
}

/// A model bundle: everything the element and the tools load.
#[derive(Clone, Debug, PartialEq)]
pub struct Bundle {
    pub scheme: Scheme,
    /// The common reference (GPA mean of all training shapes) in the normalized frame.
    pub reference: Vec<Vec2>,
    pub mesh: Mesh,
    /// Level-0 pixels per normalized unit; level l uses `frame_scale / 2^l`.
    pub frame_scale: f32,
    pub levels: usize,
    pub generic: Identity,
    pub identities: Vec<Identity>,
    /// Detector box → initial pose.
    pub box_to_pose: BoxToPose,
    /// Detector box → starting shape, when the trainer built one.
    pub regressor: Option<std::sync::Arc<super::regress::ShapeRegressor>>,
    /// Free-form facts about training (options, variance retained), for `inspect`.
    pub training: serde_json::Value,
}

impl Bundle {
    pub fn identity(&self, name: &str) -> Option<&Identity> {
        if name == GENERIC {
            return Some(&self.generic);
        }
        self.identities.iter().find(|i| i.name == name)
    }

    /// The eigen-shapes and eigenvalues of component `c` of `identity`: its own, or the
    /// generic identity's.
    pub fn component_basis<'a>(
        &'a self,
        identity: &'a Identity,
        c: Component,
    ) -> (&'a DMatrix<f32>, &'a [f32]) {
        let own = identity.component(c).basis.as_ref();
        let (b, e) = own
            .or(self.generic.component(c).basis.as_ref())
            .expect("the generic identity has every basis (checked at load)");
        (b, e)
    }

    pub fn level_scale(&self, level: usize) -> f32 {
        level_scale(self.frame_scale, level)
    }

    /// Names of the identities, generic first.
    pub fn names(&self) -> Vec<&str> {
        std::iter::once(GENERIC)
            .chain(self.identities.iter().map(|i| i.name.as_str()))
            .collect()
    }

    /// Why `donor` cannot give its geometry to component `c`, if it cannot: its photos show the head
    /// turned too far for the retargeter to take it free of pose (the asymmetry of its
    /// mean shape, in the generic model's markup, beyond
    /// [`super::shape::TURNED_ASYMMETRY`]).
    /// Such a donor's mirror average keeps the turn's foreshortening and its far side's
    /// guessed outline: a face composed from it widens past the head and tears at the
    /// temple.
    pub fn donor_refusal(&self, donor: &Identity, c: Component) -> Option<String> {
        let a = self.turn(donor)?;
        Some(format!(
            "donor {} for {}: its photos show the head turned too far (asymmetry {a:.2} \
             inter-ocular distances, beyond {}) for its geometry to be taken free of pose; \
             valid donors: {} (or empty for the tracked person's own)",
            quoted(&donor.name),
            c.name(),
            super::shape::TURNED_ASYMMETRY,
            self.donors().join(", ")
        ))
    }

    /// Names of the identities that can be donors, generic first: all but those too
    /// turned ([`Bundle::donor_refusal`]).
    pub fn donors(&self) -> Vec<&str> {
        std::iter::once(&self.generic)
            .chain(&self.identities)
            .filter(|i| self.turn(i).is_none())
            .map(|i| i.name.as_str())
            .collect()
    }

    /// The [`super::shape::asymmetry`] of `identity`'s mean shape (in the generic
    /// model's markup) where it is beyond [`super::shape::TURNED_ASYMMETRY`].
    fn turn(&self, identity: &Identity) -> Option<f64> {
        let shape = identity.generic_markup_mean();
        let (mirror, eyes) = (self.scheme.mirror.as_deref(), self.scheme.outer_eye_corners);
        super::shape::asymmetry(&shape, mirror, eyes)
            .filter(|&a| a > super::shape::TURNED_ASYMMETRY)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One rule for every name: the bundle file, manifests and enrolment agree.
    #[test]
    fn identity_names_follow_one_rule() {
        assert_eq!(check_identity_name("imm-01"), Ok(()));
        assert_eq!(check_identity_name(&"é".repeat(64)), Ok(()));
        for bad in ["", "a,b", "tab\there", GENERIC, AUTO] {
            assert!(check_identity_name(bad).is_err(), "{bad:?}");
        }
        let long = "x".repeat(MAX_NAME_LEN + 1);
        let e = check_identity_name(&long).unwrap_err().to_string();
        assert!(e.contains("1 to 128 bytes") && e.len() < 200, "{e}");
        assert_eq!(TrackedIdentity::parse(AUTO), TrackedIdentity::Auto);
        assert_eq!(
            TrackedIdentity::parse(""),
            TrackedIdentity::Named(GENERIC.into())
        );
        assert!(!TrackedIdentity::parse("franck").is_auto());
    }
}
