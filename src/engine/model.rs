//! The models of a bundle, in the paper's terms: point distribution models, AAMs,
//! component ASMs, identities.

use glam::Vec2;
use nalgebra::{DMatrix, DVector};

use super::detect::BoxToPose;
use super::frame::ReferenceFrame;
use super::mesh::Mesh;
use super::pca::LinearModel;
use super::scheme::{Component, Scheme};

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
}

impl Identity {
    pub fn component(&self, c: Component) -> &ComponentAsm {
        &self.components[c.index()]
    }
}

/// The name under which the generic, person-independent identity is stored.
pub const GENERIC: &str = "generic";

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
        self.frame_scale / (1u32 << level) as f32
    }

    /// Names of the identities, generic first.
    pub fn names(&self) -> Vec<&str> {
        std::iter::once(GENERIC)
            .chain(self.identities.iter().map(|i| i.name.as_str()))
            .collect()
    }
}
