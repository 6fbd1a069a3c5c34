//! Landmark schemes: how many points a shape has and how they split into the five
//! facial components of the paper (Sec. III-A, Fig. 1).

use serde::{Deserialize, Serialize};

/// One of the paper's five facial components. Left and right are the subject's own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Component {
    LeftEye,
    RightEye,
    Nose,
    Mouth,
    BareFace,
}

impl Component {
    /// All five, in the order the bundle stores them.
    pub const ALL: [Component; 5] = [
        Component::LeftEye,
        Component::RightEye,
        Component::Nose,
        Component::Mouth,
        Component::BareFace,
    ];
    /// The four components whose centers the bare-face model places.
    pub const FEATURES: [Component; 4] = [
        Component::LeftEye,
        Component::RightEye,
        Component::Nose,
        Component::Mouth,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Component::LeftEye => "left-eye",
            Component::RightEye => "right-eye",
            Component::Nose => "nose",
            Component::Mouth => "mouth",
            Component::BareFace => "bare-face",
        }
    }

    pub fn index(self) -> usize {
        Component::ALL.iter().position(|&c| c == self).unwrap_or(0)
    }

    pub fn from_name(name: &str) -> Option<Component> {
        Component::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// A landmark scheme: point count, the points of each component, and the outer eye
/// corners used to normalize errors by the inter-ocular distance.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Scheme {
    pub name: &'static str,
    pub n_points: usize,
    /// Point indices (0-based) of each component, in [`Component::ALL`] order. For the
    /// bare face these are the jaw points; its model adds the four feature centers.
    pub components: [Vec<usize>; 5],
    /// Outer corner of the subject's right eye, then of the left eye.
    pub outer_eye_corners: (usize, usize),
    /// The point each point becomes when the face is flipped left to right (`None`:
    /// not known for this scheme; training then does not add mirrored images).
    pub mirror: Option<Vec<usize>>,
    /// The nose bridge's points that the eyes and the nose tip place (`None`: the
    /// scheme has none; its nose is retargeted as a whole).
    pub bridge: Option<Bridge>,
    /// Contours around what a mean texture cannot stand for (the eyes' openings, the
    /// inner mouth): a donor's texture is not drawn inside them (`super::texture`).
    pub openings: Vec<Vec<usize>>,
}

/// The upper nose bridge: points on smooth skin, with no texture of their own, that a
/// face's other features place. The top lies between the eyes' inner corners, the
/// ridge points on the line from it down to the nose tip.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Bridge {
    pub top: usize,
    /// From the top down.
    pub ridge: Vec<usize>,
    pub tip: usize,
    /// The inner corner of the subject's right eye, then of the left eye.
    pub inner_eye_corners: (usize, usize),
}

fn range(a: usize, b: usize) -> Vec<usize> {
    (a..=b).collect()
}

/// iBUG 68 under a left-right flip: the jaw reversed, the brows swapped, the bridge
/// kept, the nostrils reversed, the eyes swapped corner for corner, the lips reversed
/// about their center line.
fn ibug68_mirror() -> Vec<usize> {
    let mut m: Vec<usize> = (0..68).collect();
    let mut pair = |a: usize, b: usize| {
        m[a] = b;
        m[b] = a;
    };
    for i in 0..8 {
        pair(i, 16 - i);
    }
    for i in 0..5 {
        pair(17 + i, 26 - i);
    }
    pair(31, 35);
    pair(32, 34);
    for (a, b) in [(36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)] {
        pair(a, b);
    }
    for (a, b) in [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58)] {
        pair(a, b);
    }
    for (a, b) in [(60, 64), (61, 63), (65, 67)] {
        pair(a, b);
    }
    m
}

impl Scheme {
    /// iBUG 68 (300-W), components as in DESIGN.md.
    pub fn ibug68() -> Scheme {
        Scheme {
            name: "ibug68",
            n_points: 68,
            components: [
                [range(22, 26), range(42, 47)].concat(),
                [range(17, 21), range(36, 41)].concat(),
                range(27, 35),
                range(48, 67),
                range(0, 16),
            ],
            outer_eye_corners: (36, 45),
            mirror: Some(ibug68_mirror()),
            bridge: Some(Bridge {
                top: 27,
                ridge: vec![28, 29],
                tip: 30,
                inner_eye_corners: (39, 42),
            }),
            openings: vec![range(36, 41), range(42, 47), range(60, 67)],
        }
    }

    /// IMM 58: jaw 0–12, subject's left eye 13–20, right eye 21–28, left brow 29–33,
    /// right brow 34–38, mouth 39–46, nose 47–57 (paths 0–6 of the `.asf` files).
    pub fn imm58() -> Scheme {
        Scheme {
            name: "imm58",
            n_points: 58,
            components: [
                [range(13, 20), range(29, 33)].concat(),
                [range(21, 28), range(34, 38)].concat(),
                range(47, 57),
                range(39, 46),
                range(0, 12),
            ],
            outer_eye_corners: (21, 13),
            mirror: None,
            bridge: None,
            openings: vec![range(13, 20), range(21, 28)],
        }
    }

    pub fn by_name(name: &str) -> Option<Scheme> {
        match name {
            "ibug68" => Some(Scheme::ibug68()),
            "imm58" => Some(Scheme::imm58()),
            _ => None,
        }
    }

    pub const NAMES: [&'static str; 2] = ["ibug68", "imm58"];

    pub fn points(&self, c: Component) -> &[usize] {
        &self.components[c.index()]
    }

    /// Number of 2-D points in the component model of `c` (bare face: jaw + 4 centers).
    pub fn component_len(&self, c: Component) -> usize {
        match c {
            Component::BareFace => self.points(c).len() + Component::FEATURES.len(),
            _ => self.points(c).len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_are_disjoint_and_cover_every_point() {
        for scheme in [Scheme::ibug68(), Scheme::imm58()] {
            let mut seen = vec![0; scheme.n_points];
            for c in Component::ALL {
                for &i in scheme.points(c) {
                    seen[i] += 1;
                }
            }
            assert!(seen.iter().all(|&n| n == 1), "{}: {seen:?}", scheme.name);
        }
    }

    /// The mirror permutation is an involution that swaps the two eyes' outer corners and
    /// the left and right components, and keeps the points on the center line.
    #[test]
    fn ibug68_mirror_swaps_sides() {
        let s = Scheme::ibug68();
        let m = s.mirror.as_ref().unwrap();
        assert!((0..68).all(|i| m[m[i]] == i));
        assert_eq!(m[s.outer_eye_corners.0], s.outer_eye_corners.1);
        let mut left: Vec<usize> = s.points(Component::LeftEye).iter().map(|&i| m[i]).collect();
        left.sort();
        assert_eq!(left, s.points(Component::RightEye));
        for fixed in [8, 27, 28, 29, 30, 33, 51, 57, 62, 66] {
            assert_eq!(m[fixed], fixed);
        }
        assert_eq!(m.iter().enumerate().filter(|(i, v)| i == *v).count(), 10);
    }
}
