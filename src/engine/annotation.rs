//! Landmark file readers: iBUG `.pts`, IMM `.asf`, menpo `.ljson`, and the FGNet
//! talking-face `.pts` converted to iBUG 68.
//!
//! Every reader returns 0-based pixel coordinates, or an [`AnnotationError`] naming the
//! file and line.

use std::fmt;
use std::path::{Path, PathBuf};

use glam::Vec2;
use serde::{Deserialize, Serialize};

/// How a landmark file is read (and converted) into the bundle's scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AnnotationFormat {
    /// iBUG `.pts`, 1-based as 300-W writes them.
    Pts,
    /// IMM `.asf`, coordinates relative to the image size.
    Asf,
    /// menpo `.ljson` (points stored as `[y, x]`).
    Ljson,
    /// FGNet talking-face `.pts` (68 points, 0-based frame pixels), converted to iBUG 68.
    Fgnet68,
}

impl AnnotationFormat {
    pub fn extension(self) -> &'static str {
        match self {
            AnnotationFormat::Pts | AnnotationFormat::Fgnet68 => "pts",
            AnnotationFormat::Asf => "asf",
            AnnotationFormat::Ljson => "ljson",
        }
    }

    /// Whether the points are converted from another markup (whose definitions of some
    /// points differ from the scheme's: an identity annotated so is given a markup
    /// offset when a bundle is built).
    pub fn is_converted(self) -> bool {
        self == AnnotationFormat::Fgnet68
    }

    pub const ALL: [AnnotationFormat; 4] = [
        AnnotationFormat::Pts,
        AnnotationFormat::Asf,
        AnnotationFormat::Ljson,
        AnnotationFormat::Fgnet68,
    ];
}

/// A landmark file that could not be used, with where and why.
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotationError {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub reason: String,
}

impl fmt::Display for AnnotationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{}: {}", self.path.display(), l, self.reason),
            None => write!(f, "{}: {}", self.path.display(), self.reason),
        }
    }
}

impl std::error::Error for AnnotationError {}

fn err(path: &Path, line: Option<usize>, reason: impl Into<String>) -> AnnotationError {
    AnnotationError {
        path: path.to_path_buf(),
        line,
        reason: reason.into(),
    }
}

/// Landmark files are small; anything past this is not one.
const MAX_FILE_BYTES: u64 = 4 << 20;

fn read_text(path: &Path) -> Result<String, AnnotationError> {
    let meta = std::fs::metadata(path).map_err(|e| err(path, None, e.to_string()))?;
    if meta.len() > MAX_FILE_BYTES {
        return Err(err(
            path,
            None,
            format!("{} bytes is too large for a landmark file", meta.len()),
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| err(path, None, e.to_string()))?;
    String::from_utf8(bytes).map_err(|_| err(path, None, "not UTF-8 text"))
}

fn parse_f32(s: &str, path: &Path, line: usize) -> Result<f32, AnnotationError> {
    let v: f32 = s
        .parse()
        .map_err(|_| err(path, Some(line), format!("'{s}' is not a number")))?;
    if !v.is_finite() {
        return Err(err(
            path,
            Some(line),
            format!("'{s}' is not a finite number"),
        ));
    }
    Ok(v)
}

/// `.pts` text: an optional `version:` / `n_points:` / `{` … `}` header, then one `x y`
/// per line. `one_based` subtracts 1 from both coordinates.
pub fn parse_pts(text: &str, path: &Path, one_based: bool) -> Result<Vec<Vec2>, AnnotationError> {
    let mut declared = None;
    let mut points = Vec::new();
    let mut closed = false;
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.trim();
        if l.is_empty() || l == "{" {
            continue;
        }
        if l == "}" {
            closed = true;
            continue;
        }
        if closed {
            return Err(err(path, Some(line), "text after the closing '}'"));
        }
        if let Some(v) = l.strip_prefix("n_points:") {
            let n: usize = v
                .trim()
                .parse()
                .map_err(|_| err(path, Some(line), format!("bad point count '{}'", v.trim())))?;
            declared = Some((n, line));
            continue;
        }
        if l.starts_with("version:") {
            continue;
        }
        let mut it = l.split_whitespace();
        let (Some(x), Some(y), None) = (it.next(), it.next(), it.next()) else {
            return Err(err(path, Some(line), format!("expected 'x y', got '{l}'")));
        };
        let (x, y) = (parse_f32(x, path, line)?, parse_f32(y, path, line)?);
        let off = if one_based { 1.0 } else { 0.0 };
        points.push(Vec2::new(x - off, y - off));
    }
    if let Some((n, line)) = declared
        && n != points.len()
    {
        return Err(err(
            path,
            Some(line),
            format!("header says {n} points, the file has {}", points.len()),
        ));
    }
    if points.is_empty() {
        return Err(err(path, None, "no points"));
    }
    Ok(points)
}

pub fn read_pts(path: &Path, one_based: bool) -> Result<Vec<Vec2>, AnnotationError> {
    parse_pts(&read_text(path)?, path, one_based)
}

/// IMM `.asf` text: the point count, then `path type x y index from to` per point (some
/// files add columns after these) with x, y relative to the image size, which `size`
/// gives.
pub fn parse_asf(text: &str, path: &Path, size: (u32, u32)) -> Result<Vec<Vec2>, AnnotationError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (line, count) = lines
        .next()
        .ok_or_else(|| err(path, None, "empty file: no point count"))?;
    let n: usize = count
        .parse()
        .map_err(|_| err(path, Some(line), format!("bad point count '{count}'")))?;
    if n > 10_000 {
        return Err(err(
            path,
            Some(line),
            format!("{n} points is not a face annotation"),
        ));
    }
    let mut points = Vec::with_capacity(n);
    for k in 0..n {
        let (line, l) = lines
            .next()
            .ok_or_else(|| err(path, None, format!("file ends after {k} of {n} points")))?;
        let fields: Vec<&str> = l.split_whitespace().collect();
        // Some files carry extra trailing columns; the first seven are the point.
        if fields.len() < 7 {
            return Err(err(
                path,
                Some(line),
                format!("expected 'path type x y index from to', got '{l}'"),
            ));
        }
        let index: usize = fields[4]
            .parse()
            .map_err(|_| err(path, Some(line), format!("bad point index '{}'", fields[4])))?;
        if index != k {
            return Err(err(
                path,
                Some(line),
                format!("point {index} where {k} was expected"),
            ));
        }
        let x = parse_f32(fields[2], path, line)?;
        let y = parse_f32(fields[3], path, line)?;
        // Relative coordinates span the image; pixel centers are 0-based.
        points.push(Vec2::new(x * size.0 as f32, y * size.1 as f32));
    }
    Ok(points)
}

pub fn read_asf(path: &Path, size: (u32, u32)) -> Result<Vec<Vec2>, AnnotationError> {
    parse_asf(&read_text(path)?, path, size)
}

/// menpo `.ljson` (version 1–3): the first group (or the top-level `landmarks`) with
/// `n_points` points; points are `[y, x]`.
pub fn parse_ljson(text: &str, path: &Path, n_points: usize) -> Result<Vec<Vec2>, AnnotationError> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| err(path, Some(e.line()), format!("invalid JSON: {e}")))?;
    let mut candidates = Vec::new();
    if let Some(groups) = v.get("groups").and_then(|g| g.as_object()) {
        candidates.extend(
            groups
                .values()
                .filter_map(|g| g.pointer("/landmarks/points")),
        );
    }
    candidates.extend(v.pointer("/landmarks/points"));
    let mut counts = Vec::new();
    for pts in candidates {
        let Some(arr) = pts.as_array() else { continue };
        counts.push(arr.len());
        if arr.len() != n_points {
            continue;
        }
        let mut out = Vec::with_capacity(n_points);
        for (i, p) in arr.iter().enumerate() {
            let yx = p.as_array().filter(|a| a.len() == 2);
            let (Some(y), Some(x)) = (
                yx.and_then(|a| a[0].as_f64()),
                yx.and_then(|a| a[1].as_f64()),
            ) else {
                return Err(err(
                    path,
                    None,
                    format!("point {i} is not a pair of numbers"),
                ));
            };
            let p = Vec2::new(x as f32, y as f32);
            if !p.is_finite() {
                return Err(err(path, None, format!("point {i} is not finite")));
            }
            out.push(p);
        }
        return Ok(out);
    }
    Err(err(
        path,
        None,
        format!("no landmark group of {n_points} points (groups have {counts:?})"),
    ))
}

pub fn read_ljson(path: &Path, n_points: usize) -> Result<Vec<Vec2>, AnnotationError> {
    parse_ljson(&read_text(path)?, path, n_points)
}

// ---------------------------------------------------------------------------------
// FGNet talking face → iBUG 68.
//
// FGNet numbering (`markup-fgnet68.png`): 0–14 jaw (7 = chin), 15–20 the subject's left
// brow as a loop (15 outer end, 16–17 upper edge, 18 inner end, 19–20 lower edge),
// 21–26 the right brow (22–23 upper edge from the outer end, 24 inner end, 25–26 lower
// edge; 21 sits far below the brow and is not used), 27–30 the right eye (27 outer
// corner, 28 top, 29 inner corner, 30 bottom) and 31 its pupil, 32–35 the left eye
// (32 outer, 33 top, 34 inner, 35 bottom) and 36 its pupil, 37–47 the nose with 67 its
// tip (37 and 45 the bridge beside the inner eye corners, 39/43 the alae, 40/42 the alar
// bases, 46/47 the nostrils, 41 the subnasale), 48–59 the outer lips in iBUG order,
// 60–66 the inner lips (60/65 left inner corner, 62/63 right inner corner, 64 upper
// center, 61 lower center, 66 between them).
//
// The conversion:
// - jaw 0–16: FGNet 0–7 and 7–14 each resampled by arc length to 9 points, so the chin
//   (FGNet 7) is exactly iBUG 8;
// - brows 17–21 and 22–26: the midline of the upper and lower edges, each resampled by
//   arc length at 0, ¼, ½, ¾, 1 from the outer to the inner end;
// - eyes: the corners are exact (27→36, 29→39, 34→42, 32→45); each lid is the
//   parabola through the two corners and the lid's top (or bottom) point, sampled at ⅓
//   and ⅔ of the corner-to-corner axis (37, 38, 40, 41 and 43, 44, 46, 47);
// - nose: 30 = tip (67), 33 = subnasale (41), 31/35 = alar bases (40/42), 32/34 =
//   nostrils (46/47); the bridge 27 is the midpoint of 37 and 45 and 28, 29 are
//   interpolated at ⅓ and ⅔ from 27 to the tip;
// - mouth: 48–59 exact; inner corners 60 = mean of 60 and 65, 64 = mean of 62 and 63;
//   62 = 64 (upper center), 66 = 61 (lower center); 61, 63, 65, 67 are the midpoints
//   between their neighbours.

/// FGNet point count.
pub const FGNET_POINTS: usize = 68;

/// Points where the two schemes agree exactly (FGNet → iBUG 68, 0-based): eye corners,
/// mouth corners, lip centers, nose tip, subnasale, chin.
pub const FGNET_TO_IBUG_EXACT: [(usize, usize); 11] = [
    (27, 36),
    (29, 39),
    (34, 42),
    (32, 45),
    (67, 30),
    (41, 33),
    (48, 48),
    (54, 54),
    (51, 51),
    (57, 57),
    (7, 8),
];

/// `count` points spread evenly by arc length along the polyline `points`.
pub fn resample_by_arc_length(points: &[Vec2], count: usize) -> Vec<Vec2> {
    let mut cum = vec![0.0f32];
    for w in points.windows(2) {
        let last = *cum.last().unwrap_or(&0.0);
        cum.push(last + w[0].distance(w[1]));
    }
    let total = *cum.last().unwrap_or(&0.0);
    (0..count)
        .map(|k| {
            let s = if count > 1 {
                total * k as f32 / (count - 1) as f32
            } else {
                0.0
            };
            let seg = cum
                .windows(2)
                .position(|w| s <= w[1])
                .unwrap_or(points.len().saturating_sub(2));
            let len = cum[seg + 1] - cum[seg];
            let t = if len > 0.0 { (s - cum[seg]) / len } else { 0.0 };
            points[seg].lerp(points[seg + 1], t)
        })
        .collect()
}

/// The lid between `outer` and `inner` through `apex`: a parabola over the corner axis,
/// sampled at fractions `ts` from the outer corner.
fn lid(outer: Vec2, inner: Vec2, apex: Vec2, ts: [f32; 2]) -> [Vec2; 2] {
    let axis = inner - outer;
    let len2 = axis.length_squared().max(1e-12);
    let normal = axis.perp() / len2.sqrt();
    let ta = ((apex - outer).dot(axis) / len2).clamp(0.05, 0.95);
    let ha = (apex - outer).dot(normal);
    let a = ha / (ta * (1.0 - ta));
    ts.map(|t| outer + axis * t + normal * (a * t * (1.0 - t)))
}

/// FGNet talking-face 68 points → iBUG 68 (see the module notes).
pub fn fgnet_to_ibug68(f: &[Vec2]) -> Option<Vec<Vec2>> {
    if f.len() != FGNET_POINTS {
        return None;
    }
    let mut out = vec![Vec2::ZERO; 68];
    let jaw_a = resample_by_arc_length(&f[0..=7], 9);
    let jaw_b = resample_by_arc_length(&f[7..=14], 9);
    out[..9].copy_from_slice(&jaw_a);
    out[8..17].copy_from_slice(&jaw_b);

    let brow = |upper: &[Vec2], lower: &[Vec2]| -> Vec<Vec2> {
        let u = resample_by_arc_length(upper, 5);
        let l = resample_by_arc_length(lower, 5);
        u.iter().zip(&l).map(|(a, b)| a.lerp(*b, 0.5)).collect()
    };
    // Subject's right brow (iBUG 17 outer → 21 inner).
    let right = brow(&[f[22], f[23], f[24]], &[f[26], f[25], f[24]]);
    out[17..22].copy_from_slice(&right);
    // Subject's left brow (iBUG 22 inner → 26 outer).
    let mut left = brow(&[f[15], f[16], f[17], f[18]], &[f[15], f[20], f[19], f[18]]);
    left.reverse();
    out[22..27].copy_from_slice(&left);

    // Nose.
    out[27] = f[37].lerp(f[45], 0.5);
    out[30] = f[67];
    out[28] = out[27].lerp(out[30], 1.0 / 3.0);
    out[29] = out[27].lerp(out[30], 2.0 / 3.0);
    out[31] = f[40];
    out[32] = f[46];
    out[33] = f[41];
    out[34] = f[47];
    out[35] = f[42];

    // Right eye: 36 outer, 37–38 upper, 39 inner, 40–41 lower (inner to outer).
    let (o, i) = (f[27], f[29]);
    out[36] = o;
    out[39] = i;
    [out[37], out[38]] = lid(o, i, f[28], [1.0 / 3.0, 2.0 / 3.0]);
    [out[41], out[40]] = lid(o, i, f[30], [1.0 / 3.0, 2.0 / 3.0]);
    // Left eye: 42 inner, 43–44 upper, 45 outer, 46–47 lower (outer to inner).
    let (o, i) = (f[32], f[34]);
    out[45] = o;
    out[42] = i;
    [out[44], out[43]] = lid(o, i, f[33], [1.0 / 3.0, 2.0 / 3.0]);
    [out[46], out[47]] = lid(o, i, f[35], [1.0 / 3.0, 2.0 / 3.0]);

    // Mouth.
    out[48..60].copy_from_slice(&f[48..60]);
    out[60] = f[60].lerp(f[65], 0.5);
    out[64] = f[62].lerp(f[63], 0.5);
    out[62] = f[64];
    out[66] = f[61];
    out[61] = out[60].lerp(out[62], 0.5);
    out[63] = out[62].lerp(out[64], 0.5);
    out[65] = out[64].lerp(out[66], 0.5);
    out[67] = out[66].lerp(out[60], 0.5);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("x.pts")
    }

    #[test]
    fn pts_with_and_without_header() {
        let with = "version: 1\nn_points: 2\n{\n1 2\n3.5 4\n}\n";
        assert_eq!(
            parse_pts(with, p(), true).unwrap(),
            vec![Vec2::new(0.0, 1.0), Vec2::new(2.5, 3.0)]
        );
        assert_eq!(parse_pts("1 2\n3.5 4\n", p(), false).unwrap().len(), 2);
    }

    #[test]
    fn pts_errors_name_the_line() {
        let e = parse_pts("version: 1\nn_points: 2\n{\n1 2\nfoo 4\n}\n", p(), true).unwrap_err();
        assert_eq!(e.line, Some(5));
        assert!(e.to_string().contains("x.pts:5"), "{e}");
        let e = parse_pts("n_points: 3\n{\n1 2\n}\n", p(), true).unwrap_err();
        assert!(e.reason.contains("header says 3"), "{e}");
        assert!(parse_pts("1 2 3\n", p(), true).is_err());
        assert!(parse_pts("1 inf\n", p(), true).is_err());
        assert!(parse_pts("", p(), true).is_err());
    }

    #[test]
    fn asf_errors() {
        let ok = "2\n0 0 0.5 0.5 0 0 1\n0 0 0.25 1.0 1 0 1\n";
        let pts = parse_asf(ok, p(), (100, 200)).unwrap();
        assert_eq!(pts, vec![Vec2::new(50.0, 100.0), Vec2::new(25.0, 200.0)]);
        assert!(parse_asf("3\n0 0 0.5 0.5 0 0 1\n", p(), (1, 1)).is_err());
        assert!(parse_asf("x\n", p(), (1, 1)).is_err());
        let e = parse_asf("1\n0 0 0.5 nope 0 0 1\n", p(), (1, 1)).unwrap_err();
        assert_eq!(e.line, Some(2));
    }

    #[test]
    fn ljson_reads_y_x_pairs() {
        let j = r#"{"version": 3, "groups": {"a": {"landmarks": {"points": [[1, 2], [3, 4]]}}}}"#;
        assert_eq!(
            parse_ljson(j, p(), 2).unwrap(),
            vec![Vec2::new(2.0, 1.0), Vec2::new(4.0, 3.0)]
        );
        assert!(parse_ljson(j, p(), 3).is_err());
        assert!(parse_ljson("{", p(), 2).is_err());
    }

    #[test]
    fn arc_length_resampling_keeps_ends_and_spacing() {
        let line = [
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(4.0, 0.0),
        ];
        let r = resample_by_arc_length(&line, 5);
        for (k, q) in r.iter().enumerate() {
            assert!((q.x - k as f32).abs() < 1e-5);
        }
    }
}
