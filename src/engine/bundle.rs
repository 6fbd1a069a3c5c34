//! The bundle file: one safetensors container (little-endian f32 and u32 arrays behind a
//! JSON header) holding the scheme, the common reference, the mesh, the generic identity
//! and the named identities. Reading validates everything, so that a truncated, corrupt
//! or hostile file is an error that says what is wrong and where.
//!
//! Tensors (`P` = `generic` or `identity.K`, L points, rows are eigen-vectors):
//!
//! | name | dtype | shape |
//! |---|---|---|
//! | `reference` | F32 | L × 2 |
//! | `mesh` | U32 | T × 3 |
//! | `P.mean_shape` | F32 | L × 2 |
//! | `P.mean_texture` | F32 | pixels of the level-0 frame of `P.mean_shape` × 3 |
//! | `P.shape.basis`, `P.shape.eigenvalues` | F32 | m × 2L, m (AAM only) |
//! | `P.similarity` | F32 | 4 × 2L (AAM only) |
//! | `P.appearance.N.{mean,basis,eigenvalues}` | F32 | pixels, M × pixels, M (AAM only) |
//! | `P.COMPONENT.mean` | F32 | n × 2 |
//! | `P.COMPONENT.{basis,eigenvalues}` | F32 | k × 2n, k (where the identity has its own) |
//! | `P.markup_offset` | F32 | L × 2 (an identity annotated in another markup) |
//!
//! The header's `facecompose` metadata entry is JSON: format name and version, scheme,
//! point count, components, frame scale, pyramid levels, identity names and image
//! counts, and the training record.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::path::Path;

use glam::Vec2;
use nalgebra::{DMatrix, DVector};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::detect::BoxToPose;
use super::half;
use super::mesh::{Mesh, signed_area2};
use super::model::{
    Aam, AppearanceLevel, Bundle, ComponentAsm, GENERIC, Identity, ShapeModel, check_identity_name,
    level_scale,
};
use super::pca::{LinearModel, orthonormality_error};
use super::regress::{ShapeRegressor, Split, Stage};
use super::scheme::{Component, Scheme};
use super::warp::frame::ReferenceFrame;

/// The file format this build writes and reads.
pub const FORMAT: &str = "facecompose-bundle";
pub const VERSION: u32 = 1;
/// The largest bundle file read (the default bundle is 18 MiB; 40 identities of their
/// own add about 1 MiB each).
pub const MAX_FILE_BYTES: u64 = 256 << 20;
/// The largest tensor header read before the tensors.
const MAX_HEADER_BYTES: u64 = 4 << 20;
const MAX_IDENTITIES: usize = 4096;
/// Tolerance on `BᵀB = I` for stored bases (f32 storage).
const ORTHONORMAL_TOLERANCE: f32 = 1e-3;
/// The largest markup offset of a point read, in normalized units: about one
/// inter-ocular distance (0.197 in the default bundle's frame), where two markups of one
/// face differ by a fraction of a feature (the talking face's FGNet points at most 0.26
/// inter-ocular distances from the generic model's).
const MAX_MARKUP_OFFSET: f32 = 0.2;

/// Why a bundle could not be read: where in the file, and what.
#[derive(Clone, Debug, PartialEq)]
pub struct BundleError {
    pub at: String,
    pub what: String,
}

impl fmt::Display for BundleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.at, self.what)
    }
}

impl std::error::Error for BundleError {}

fn fail<T>(at: impl Into<String>, what: impl Into<String>) -> Result<T, BundleError> {
    Err(BundleError {
        at: at.into(),
        what: what.into(),
    })
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    version: u32,
    scheme: String,
    points: usize,
    components: Vec<String>,
    frame_scale: f32,
    levels: usize,
    generic: IdentityHeader,
    identities: Vec<IdentityHeader>,
    /// Detector box → initial pose, when the trainer could measure it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    detector: Option<BoxToPose>,
    /// The detector box → shape regressor's dimensions, when there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    regressor: Option<RegressorHeader>,
    training: serde_json::Value,
}

#[derive(Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RegressorHeader {
    stages: usize,
    trees: usize,
    depth: u32,
    features: usize,
    coefficients: usize,
    scale: f32,
    images: u32,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct IdentityHeader {
    name: String,
    images: u32,
    has_aam: bool,
}

// ------------------------------------------------------------------ writing

struct Tensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

fn f32_tensor(shape: Vec<usize>, values: impl IntoIterator<Item = f32>) -> Tensor {
    Tensor {
        dtype: Dtype::F32,
        shape,
        bytes: values.into_iter().flat_map(f32::to_le_bytes).collect(),
    }
}

fn u32_tensor(shape: Vec<usize>, values: impl IntoIterator<Item = u32>) -> Tensor {
    Tensor {
        dtype: Dtype::U32,
        shape,
        bytes: values.into_iter().flat_map(u32::to_le_bytes).collect(),
    }
}

fn points_tensor(points: &[Vec2]) -> Tensor {
    f32_tensor(
        vec![points.len(), 2],
        points.iter().flat_map(|p| [p.x, p.y]),
    )
}

/// Rows of the tensor are the matrix's columns (its eigen-vectors).
fn basis_tensor(m: &DMatrix<f32>) -> Tensor {
    f32_tensor(vec![m.ncols(), m.nrows()], m.as_slice().iter().copied())
}

fn add_linear(t: &mut BTreeMap<String, Tensor>, prefix: &str, m: &LinearModel, with_mean: bool) {
    if with_mean {
        t.insert(
            format!("{prefix}.mean"),
            f32_tensor(vec![m.dim()], m.mean.iter().copied()),
        );
    }
    t.insert(format!("{prefix}.basis"), basis_tensor(&m.basis));
    t.insert(
        format!("{prefix}.eigenvalues"),
        f32_tensor(vec![m.eigenvalues.len()], m.eigenvalues.iter().copied()),
    );
}

/// `regressor.*`: the mean and basis, and per stage (S), tree (T), split (2^d − 1) and
/// leaf (2^d) the feature anchors and offsets, split pairs and thresholds, and leaf
/// outputs.
fn add_regressor(t: &mut BTreeMap<String, Tensor>, r: &ShapeRegressor) {
    let (s, n_trees) = (r.stages.len(), r.n_trees());
    let p = r.stages[0].anchors.len();
    let splits = (1usize << r.depth) - 1;
    let k = r.n_coeffs();
    t.insert("regressor.mean".into(), points_tensor(&r.mean));
    t.insert("regressor.basis".into(), basis_tensor(&r.basis));
    t.insert(
        "regressor.anchors".into(),
        u32_tensor(
            vec![s, p],
            r.stages
                .iter()
                .flat_map(|s| s.anchors.iter().map(|&a| a as u32)),
        ),
    );
    t.insert(
        "regressor.offsets".into(),
        f32_tensor(
            vec![s, p, 2],
            r.stages
                .iter()
                .flat_map(|s| s.offsets.iter().flat_map(|o| [o.x, o.y])),
        ),
    );
    t.insert(
        "regressor.pairs".into(),
        u32_tensor(
            vec![s, n_trees, splits, 2],
            r.stages
                .iter()
                .flat_map(|s| s.splits.iter().flat_map(|x| [x.a as u32, x.b as u32])),
        ),
    );
    t.insert(
        "regressor.thresholds".into(),
        f32_tensor(
            vec![s, n_trees, splits],
            r.stages
                .iter()
                .flat_map(|s| s.splits.iter().map(|x| x.threshold)),
        ),
    );
    // Half precision: a leaf moves a shape by thousandths of its size, and its 11-bit
    // mantissa keeps that to a few parts in 10⁴ (checked by the round-trip test).
    t.insert(
        "regressor.leaves".into(),
        Tensor {
            dtype: Dtype::F16,
            shape: vec![s, n_trees, splits + 1, k],
            bytes: r
                .stages
                .iter()
                .flat_map(|s| s.leaves.iter().flat_map(|&v| v.to_le_bytes()))
                .collect(),
        },
    );
}

fn add_identity(t: &mut BTreeMap<String, Tensor>, p: &str, id: &Identity) {
    t.insert(format!("{p}.mean_shape"), points_tensor(&id.mean_shape));
    if let Some(offset) = &id.markup_offset {
        t.insert(format!("{p}.markup_offset"), points_tensor(offset));
    }
    t.insert(
        format!("{p}.mean_texture"),
        f32_tensor(
            vec![id.texture_frame.len(), 3],
            id.mean_texture.iter().copied(),
        ),
    );
    if let Some(aam) = &id.aam {
        add_linear(t, &format!("{p}.shape"), &aam.shape.pdm, false);
        t.insert(
            format!("{p}.similarity"),
            basis_tensor(&aam.shape.similarity),
        );
        for (l, level) in aam.levels.iter().enumerate() {
            add_linear(t, &format!("{p}.appearance.{l}"), &level.model, true);
        }
    }
    for (c, asm) in Component::ALL.iter().zip(&id.components) {
        let n = asm.mean.len() / 2;
        t.insert(
            format!("{p}.{}.mean", c.name()),
            f32_tensor(vec![n, 2], asm.mean.iter().copied()),
        );
        if let Some((b, e)) = &asm.basis {
            t.insert(format!("{p}.{}.basis", c.name()), basis_tensor(b));
            t.insert(
                format!("{p}.{}.eigenvalues", c.name()),
                f32_tensor(vec![e.len()], e.iter().copied()),
            );
        }
    }
}

impl Bundle {
    /// The bundle as file bytes. Deterministic: the same bundle gives the same bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let ih = |id: &Identity| IdentityHeader {
            name: id.name.clone(),
            images: id.images,
            has_aam: id.aam.is_some(),
        };
        let header = Header {
            format: FORMAT.into(),
            version: VERSION,
            scheme: self.scheme.name.into(),
            points: self.scheme.n_points,
            components: Component::ALL
                .iter()
                .map(|c| c.name().to_string())
                .collect(),
            frame_scale: self.frame_scale,
            levels: self.levels,
            generic: ih(&self.generic),
            identities: self.identities.iter().map(ih).collect(),
            detector: (self.box_to_pose.images > 0).then_some(self.box_to_pose),
            regressor: self.regressor.as_deref().map(|r| RegressorHeader {
                stages: r.stages.len(),
                trees: r.n_trees(),
                depth: r.depth,
                features: r.stages.first().map_or(0, |s| s.anchors.len()),
                coefficients: r.n_coeffs(),
                scale: r.scale,
                images: r.images,
            }),
            training: self.training.clone(),
        };
        let mut t = BTreeMap::new();
        t.insert("reference".to_string(), points_tensor(&self.reference));
        t.insert(
            "mesh".to_string(),
            Tensor {
                dtype: Dtype::U32,
                shape: vec![self.mesh.triangles.len(), 3],
                bytes: self
                    .mesh
                    .triangles
                    .iter()
                    .flatten()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            },
        );
        add_identity(&mut t, GENERIC, &self.generic);
        if let Some(r) = &self.regressor {
            add_regressor(&mut t, r);
        }
        for (k, id) in self.identities.iter().enumerate() {
            add_identity(&mut t, &format!("identity.{k}"), id);
        }
        let views: Vec<(String, TensorView)> = t
            .iter()
            .map(|(name, x)| {
                let view = TensorView::new(x.dtype, x.shape.clone(), &x.bytes)
                    .expect("tensor bytes match their shape by construction");
                (name.clone(), view)
            })
            .collect();
        let meta: HashMap<String, String> = [(
            "facecompose".to_string(),
            serde_json::to_string(&header).expect("the header serializes"),
        )]
        .into();
        safetensors::serialize(views, &Some(meta)).expect("tensors serialize")
    }

    /// Writes the bundle, after checking that it reads back: a bundle its own loader
    /// would refuse is an error here, not a file.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let bytes = self.to_bytes();
        if bytes.len() as u64 > MAX_FILE_BYTES {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "the trained bundle is {} bytes, more than a bundle may be ({MAX_FILE_BYTES}); train a smaller regressor",
                    bytes.len()
                ),
            ));
        }
        if let Err(e) = Bundle::from_bytes(&bytes) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("the trained bundle would not load ({e}); too few or too alike images?"),
            ));
        }
        let tmp = path.with_extension("partial");
        std::fs::write(&tmp, bytes)?;
        std::fs::rename(&tmp, path)
    }

    /// Reads and validates a bundle file: only a regular file, no larger than
    /// [`MAX_FILE_BYTES`], whose tensor header accounts for every byte of it (checked
    /// before the tensors are read, so that any other file is refused after a few bytes).
    pub fn load(path: &Path) -> Result<Bundle, BundleError> {
        let at = path.display().to_string();
        let cannot = |e: std::io::Error| BundleError {
            at: at.clone(),
            what: format!("cannot read: {e}"),
        };
        // Not opened before it is known to be a regular file: opening a FIFO blocks.
        let meta = std::fs::metadata(path).map_err(cannot)?;
        if !meta.is_file() {
            return fail(
                at,
                "not a regular file (a bundle is a .fcb file written by `facecompose build`)",
            );
        }
        if meta.len() > MAX_FILE_BYTES {
            return fail(
                at,
                format!(
                    "{} bytes is larger than any bundle ({MAX_FILE_BYTES})",
                    meta.len()
                ),
            );
        }
        let mut file = std::fs::File::open(path).map_err(cannot)?;
        let mut bytes = tensor_header(&mut file, meta.len()).map_err(|what| BundleError {
            at: at.clone(),
            what,
        })?;
        // The rest, and no more than the header promised even if the file grew.
        let rest = meta.len() - bytes.len() as u64;
        std::io::Read::read_to_end(&mut std::io::Read::take(&mut file, rest), &mut bytes)
            .map_err(cannot)?;
        if bytes.len() as u64 != meta.len() {
            return fail(at, "the file shrank while it was read");
        }
        Bundle::from_bytes(&bytes).map_err(|e| BundleError {
            at: format!("{at}: {}", e.at),
            what: e.what,
        })
    }

    /// Parses and validates bundle bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Bundle, BundleError> {
        Reader::new(bytes)?.bundle()
    }
}

/// Reads a safetensors header (its length, then its JSON) from `file` of `file_len`
/// bytes and checks that the tensors it declares end where the file does. Returns the
/// bytes read, in a buffer with room for the whole file.
fn tensor_header(file: &mut impl std::io::Read, file_len: u64) -> Result<Vec<u8>, String> {
    let not_a_bundle = |why: &str| format!("not a facecompose bundle ({why})");
    let mut len = [0u8; 8];
    file.read_exact(&mut len)
        .map_err(|_| not_a_bundle("shorter than a tensor header"))?;
    let header_len = u64::from_le_bytes(len);
    if header_len > MAX_HEADER_BYTES || 8 + header_len > file_len {
        return Err(not_a_bundle("no tensor header at its start"));
    }
    let mut bytes = Vec::with_capacity(file_len as usize);
    bytes.extend_from_slice(&len);
    std::io::Read::read_to_end(&mut std::io::Read::take(&mut *file, header_len), &mut bytes)
        .map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 != 8 + header_len {
        return Err(not_a_bundle("its tensor header is cut short"));
    }
    #[derive(Deserialize)]
    struct Entry {
        data_offsets: (u64, u64),
    }
    let entries: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&bytes[8..])
        .map_err(|_| not_a_bundle("its tensor header is not JSON"))?;
    let mut end = 0u64;
    for (name, v) in entries {
        if name == "__metadata__" {
            continue;
        }
        let e: Entry =
            serde_json::from_value(v).map_err(|_| not_a_bundle("a tensor without its offsets"))?;
        end = end.max(e.data_offsets.1);
    }
    if 8 + header_len + end != file_len {
        return Err(format!(
            "{file_len} bytes, where its tensor header accounts for {} (a truncated or padded file)",
            8 + header_len + end
        ));
    }
    Ok(bytes)
}

// ------------------------------------------------------------------ reading

struct Reader<'a> {
    st: SafeTensors<'a>,
    header: Header,
    scheme: Scheme,
    used: HashSet<String>,
}

fn check_finite(name: &str, v: &[f32]) -> Result<(), BundleError> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return fail(name, format!("value {i} is not finite ({})", v[i]));
    }
    Ok(())
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Result<Self, BundleError> {
        let st = SafeTensors::deserialize(bytes)
            .or_else(|e| fail("container", format!("not a valid safetensors file: {e:?}")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .or_else(|e| fail("container", format!("not a valid safetensors file: {e:?}")))?;
        let Some(text) = meta.metadata().as_ref().and_then(|m| m.get("facecompose")) else {
            return fail(
                "header",
                "no 'facecompose' metadata: not a facecompose bundle",
            );
        };
        let header: Header = serde_json::from_str(text)
            .or_else(|e| fail("header", format!("invalid bundle header: {e}")))?;
        if header.format != FORMAT {
            return fail(
                "header",
                format!("format is '{}', expected '{FORMAT}'", header.format),
            );
        }
        if header.version != VERSION {
            return fail(
                "header",
                format!(
                    "format version {} is not supported (this build reads {VERSION})",
                    header.version
                ),
            );
        }
        let Some(scheme) = Scheme::by_name(&header.scheme) else {
            return fail(
                "header",
                format!(
                    "unknown scheme '{}' (known: {})",
                    header.scheme,
                    Scheme::NAMES.join(", ")
                ),
            );
        };
        if header.points != scheme.n_points {
            return fail(
                "header",
                format!(
                    "{} points, but scheme {} has {}",
                    header.points, scheme.name, scheme.n_points
                ),
            );
        }
        let names: Vec<&str> = Component::ALL.iter().map(|c| c.name()).collect();
        if header.components != names {
            return fail(
                "header",
                format!("components {:?}, expected {names:?}", header.components),
            );
        }
        if !(1..=5).contains(&header.levels) {
            return fail(
                "header",
                format!("{} pyramid levels (1 to 5 are valid)", header.levels),
            );
        }
        if !(header.frame_scale.is_finite() && header.frame_scale > 0.0 && header.frame_scale < 1e4)
        {
            return fail(
                "header",
                format!("frame scale {} is not valid", header.frame_scale),
            );
        }
        if let Some(d) = &header.detector {
            let ok = [d.scale, d.dx, d.dy].iter().all(|v| v.is_finite())
                && d.scale > 0.0
                && d.images > 0;
            if !ok {
                return fail(
                    "header",
                    format!("detector box → pose relation {d:?} is not valid"),
                );
            }
        }
        if header.identities.len() > MAX_IDENTITIES {
            return fail(
                "header",
                format!(
                    "{} identities (at most {MAX_IDENTITIES})",
                    header.identities.len()
                ),
            );
        }
        if !header.generic.has_aam || header.generic.name != GENERIC {
            return fail(
                "header",
                "the generic identity must be named 'generic' and have an AAM",
            );
        }
        let mut seen = HashSet::new();
        for (k, id) in header.identities.iter().enumerate() {
            let at = format!("header: identity {k}");
            check_identity_name(&id.name).or_else(|e| fail(at.as_str(), e.to_string()))?;
            if !seen.insert(id.name.clone()) {
                return fail(at, format!("identity name '{}' appears twice", id.name));
            }
        }
        Ok(Reader {
            st,
            header,
            scheme,
            used: HashSet::new(),
        })
    }

    fn tensor(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, &'a [u8]), BundleError> {
        let view = self
            .st
            .tensor(name)
            .or_else(|_| fail(name, "missing from the bundle"))?;
        if view.dtype() != dtype {
            return fail(
                name,
                format!("dtype {:?}, expected {dtype:?}", view.dtype()),
            );
        }
        let got = view.shape().to_vec();
        let ok = got.len() == shape.len()
            && got
                .iter()
                .zip(shape)
                .all(|(g, s)| s.is_none_or(|s| s == *g));
        if !ok {
            let want: Vec<String> = shape
                .iter()
                .map(|s| s.map_or("*".into(), |v| v.to_string()))
                .collect();
            return fail(
                name,
                format!("shape {got:?}, expected [{}]", want.join(", ")),
            );
        }
        self.used.insert(name.to_string());
        Ok((got, view.data()))
    }

    fn f32s(
        &mut self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<f32>), BundleError> {
        let (shape, data) = self.tensor(name, Dtype::F32, shape)?;
        let v: Vec<f32> = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        check_finite(name, &v)?;
        Ok((shape, v))
    }

    fn points(&mut self, name: &str, n: usize) -> Result<Vec<Vec2>, BundleError> {
        let (_, v) = self.f32s(name, &[Some(n), Some(2)])?;
        Ok(v.chunks_exact(2).map(|c| Vec2::new(c[0], c[1])).collect())
    }

    /// An orthonormal basis: the F32 tensor `name` of `k` rows of length `dim` (rows
    /// in the file, columns in memory; any `k` up to `max` when `k` is `None`).
    fn orthonormal(
        &mut self,
        name: &str,
        k: Option<usize>,
        dim: usize,
        max: usize,
    ) -> Result<DMatrix<f32>, BundleError> {
        let (shape, v) = self.f32s(name, &[k, Some(dim)])?;
        let k = shape[0];
        if k > max {
            return fail(
                name,
                format!("{k} eigen-vectors for a dimension of {dim} (at most {max})"),
            );
        }
        let basis = DMatrix::from_column_slice(dim, k, &v);
        let err = orthonormality_error(&basis);
        if err > ORTHONORMAL_TOLERANCE {
            return fail(
                name,
                format!("basis is not orthonormal (|BᵀB − I| = {err:.2e})"),
            );
        }
        Ok(basis)
    }

    /// A basis (rows in the file, columns in memory) of vectors of length `dim`, checked
    /// orthonormal, with its eigenvalues checked non-negative.
    fn basis(
        &mut self,
        prefix: &str,
        dim: usize,
        max: usize,
    ) -> Result<(DMatrix<f32>, Vec<f32>), BundleError> {
        let basis = self.orthonormal(&format!("{prefix}.basis"), None, dim, max)?;
        let k = basis.ncols();
        let ename = format!("{prefix}.eigenvalues");
        let (_, e) = self.f32s(&ename, &[Some(k)])?;
        if let Some(i) = e.iter().position(|&x| x < 0.0) {
            return fail(&ename, format!("eigenvalue {i} is negative ({})", e[i]));
        }
        Ok((basis, e))
    }

    fn frame(
        &self,
        at: &str,
        shape: &[Vec2],
        mesh: &Mesh,
        scale: f32,
    ) -> Result<ReferenceFrame, BundleError> {
        ReferenceFrame::new(shape, mesh, scale)
            .or_else(|e| fail(at, format!("reference frame: {e}")))
    }

    fn identity(
        &mut self,
        p: &str,
        h_name: &str,
        images: u32,
        has_aam: bool,
        mesh: &Mesh,
        generic: Option<&Identity>,
    ) -> Result<Identity, BundleError> {
        let l = self.scheme.n_points;
        let mean_shape = self.points(&format!("{p}.mean_shape"), l)?;
        let texture_frame = self.frame(
            &format!("{p}.mean_shape"),
            &mean_shape,
            mesh,
            self.header.frame_scale,
        )?;
        let (_, mean_texture) = self.f32s(
            &format!("{p}.mean_texture"),
            &[Some(texture_frame.len()), Some(3)],
        )?;
        let aam = if has_aam {
            let (basis, eigenvalues) = self.basis(&format!("{p}.shape"), 2 * l, 2 * l)?;
            let sname = format!("{p}.similarity");
            let (_, s) = self.f32s(&sname, &[Some(4), Some(2 * l)])?;
            let similarity = DMatrix::from_column_slice(2 * l, 4, &s);
            let joint = DMatrix::from_fn(2 * l, 4 + basis.ncols(), |i, j| {
                if j < 4 {
                    similarity[(i, j)]
                } else {
                    basis[(i, j - 4)]
                }
            });
            let err = orthonormality_error(&joint);
            if err > ORTHONORMAL_TOLERANCE {
                return fail(
                    sname,
                    format!(
                        "similarity and shape eigen-shapes are not orthonormal together (|BᵀB − I| = {err:.2e})"
                    ),
                );
            }
            let mean = DVector::from_iterator(2 * l, mean_shape.iter().flat_map(|q| [q.x, q.y]));
            let mut levels = Vec::new();
            for level in 0..self.header.levels {
                let ap = format!("{p}.appearance.{level}");
                let scale = level_scale(self.header.frame_scale, level);
                let frame = self.frame(&ap, &mean_shape, mesh, scale)?;
                let (_, m) = self.f32s(&format!("{ap}.mean"), &[Some(frame.len())])?;
                let (b, e) = self.basis(&ap, frame.len(), frame.len())?;
                levels.push(AppearanceLevel {
                    frame,
                    model: LinearModel {
                        mean: DVector::from_vec(m),
                        basis: b,
                        eigenvalues: e,
                    },
                });
            }
            Some(Aam {
                shape: ShapeModel {
                    pdm: LinearModel {
                        mean,
                        basis,
                        eigenvalues,
                    },
                    similarity,
                },
                levels,
            })
        } else {
            None
        };
        let mut components = Vec::new();
        for c in Component::ALL {
            let n = self.scheme.component_len(c);
            let cp = format!("{p}.{}", c.name());
            let (_, mean) = self.f32s(&format!("{cp}.mean"), &[Some(n), Some(2)])?;
            let has_basis = self.st.tensor(&format!("{cp}.basis")).is_ok();
            let basis = if has_basis {
                Some(self.basis(&cp, 2 * n, 2 * n)?)
            } else if generic.is_none() {
                return fail(
                    format!("{cp}.basis"),
                    "the generic identity needs a basis for every component",
                );
            } else {
                None
            };
            components.push(ComponentAsm {
                mean: DVector::from_vec(mean),
                basis,
            });
        }
        let offset_name = format!("{p}.markup_offset");
        let markup_offset = if self.st.tensor(&offset_name).is_ok() {
            let offset = self.points(&offset_name, l)?;
            // A markup differs by a fraction of a feature's size, not by a face.
            if let Some(q) = offset.iter().find(|q| q.length() > MAX_MARKUP_OFFSET) {
                return fail(
                    offset_name,
                    format!(
                        "a point's offset of {:.3} normalized units is more than a markup's {MAX_MARKUP_OFFSET}",
                        q.length()
                    ),
                );
            }
            Some(offset)
        } else {
            None
        };
        Ok(Identity {
            name: h_name.to_string(),
            images,
            mean_shape,
            texture_frame,
            mean_texture,
            aam,
            components,
            markup_offset,
        })
    }

    fn u32s(&mut self, name: &str, shape: &[Option<usize>]) -> Result<Vec<u32>, BundleError> {
        let (_, data) = self.tensor(name, Dtype::U32, shape)?;
        Ok(data
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// The box → shape regressor of `h`'s dimensions, every index checked in range.
    fn regressor(&mut self, h: &RegressorHeader, l: usize) -> Result<ShapeRegressor, BundleError> {
        let at = "header: regressor";
        let valid = (1..=8).contains(&h.depth)
            && (1..=100).contains(&h.stages)
            && (1..=10_000).contains(&h.trees)
            && (2..=65_535).contains(&h.features)
            && (1..=2 * l).contains(&h.coefficients)
            && h.scale.is_finite()
            && h.scale > 0.0;
        if !valid {
            return fail(
                at,
                format!(
                    "dimensions out of range: {} stages, {} trees, depth {}, {} features, {} coefficients, scale {}",
                    h.stages, h.trees, h.depth, h.features, h.coefficients, h.scale
                ),
            );
        }
        let (s, t, p, k) = (h.stages, h.trees, h.features, h.coefficients);
        let splits = (1usize << h.depth) - 1;
        let mean = self.points("regressor.mean", l)?;
        let basis = self.orthonormal("regressor.basis", Some(k), 2 * l, 2 * l)?;
        let anchors = self.u32s("regressor.anchors", &[Some(s), Some(p)])?;
        if let Some(i) = anchors.iter().position(|&a| a as usize >= l) {
            return fail(
                "regressor.anchors",
                format!("entry {i} is landmark {} of {l}", anchors[i]),
            );
        }
        let (_, offsets) = self.f32s("regressor.offsets", &[Some(s), Some(p), Some(2)])?;
        let pairs = self.u32s(
            "regressor.pairs",
            &[Some(s), Some(t), Some(splits), Some(2)],
        )?;
        if let Some(i) = pairs.iter().position(|&a| a as usize >= p) {
            return fail(
                "regressor.pairs",
                format!("entry {i} is feature {} of {p}", pairs[i]),
            );
        }
        let (_, thresholds) =
            self.f32s("regressor.thresholds", &[Some(s), Some(t), Some(splits)])?;
        let name = "regressor.leaves";
        let (_, data) = self.tensor(
            name,
            Dtype::F16,
            &[Some(s), Some(t), Some(splits + 1), Some(k)],
        )?;
        let leaves: Vec<u16> = data
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        if let Some(i) = leaves.iter().position(|&h| !half::is_finite(h)) {
            return fail(
                name,
                format!("value {i} is not finite ({})", half::value(leaves[i])),
            );
        }
        let stages = (0..s)
            .map(|si| Stage {
                anchors: anchors[si * p..(si + 1) * p]
                    .iter()
                    .map(|&a| a as u16)
                    .collect(),
                offsets: offsets[si * p * 2..(si + 1) * p * 2]
                    .chunks_exact(2)
                    .map(|c| Vec2::new(c[0], c[1]))
                    .collect(),
                splits: (si * t * splits..(si + 1) * t * splits)
                    .map(|x| Split {
                        a: pairs[2 * x] as u16,
                        b: pairs[2 * x + 1] as u16,
                        threshold: thresholds[x],
                    })
                    .collect(),
                leaves: leaves[si * t * (splits + 1) * k..(si + 1) * t * (splits + 1) * k].to_vec(),
            })
            .collect();
        Ok(ShapeRegressor {
            mean,
            basis,
            depth: h.depth,
            scale: h.scale,
            images: h.images,
            stages,
        })
    }

    fn bundle(mut self) -> Result<Bundle, BundleError> {
        let l = self.scheme.n_points;
        let reference = self.points("reference", l)?;
        let (shape, data) = self.tensor("mesh", Dtype::U32, &[None, Some(3)])?;
        if shape[0] == 0 || shape[0] > 4 * l {
            return fail("mesh", format!("{} triangles for {l} points", shape[0]));
        }
        let triangles: Vec<[u32; 3]> = data
            .chunks_exact(12)
            .map(|c| {
                let u = |k: usize| u32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
                [u(0), u(4), u(8)]
            })
            .collect();
        let mesh = Mesh { triangles };
        mesh.validate(l).or_else(|e| fail("mesh", e.to_string()))?;
        for t in 0..mesh.triangles.len() {
            let [a, b, c] = mesh.corners(t, &reference);
            if signed_area2(a, b, c) <= 0.0 {
                return fail(
                    "mesh",
                    format!("triangle {t} is folded or degenerate on the reference shape"),
                );
            }
        }
        let g = &self.header.generic;
        let (gname, gimages) = (g.name.clone(), g.images);
        let generic = self.identity(GENERIC, &gname, gimages, true, &mesh, None)?;
        let heads: Vec<(String, u32, bool)> = self
            .header
            .identities
            .iter()
            .map(|h| (h.name.clone(), h.images, h.has_aam))
            .collect();
        let mut identities = Vec::new();
        for (k, (name, images, has_aam)) in heads.into_iter().enumerate() {
            let id = self
                .identity(
                    &format!("identity.{k}"),
                    &name,
                    images,
                    has_aam,
                    &mesh,
                    Some(&generic),
                )
                .map_err(|e| BundleError {
                    at: format!("identity '{name}' ({})", e.at),
                    what: e.what,
                })?;
            identities.push(id);
        }
        let regressor = match self.header.regressor {
            Some(h) => Some(std::sync::Arc::new(self.regressor(&h, l)?)),
            None => None,
        };
        let mut extra: Vec<String> = self
            .st
            .names()
            .into_iter()
            .filter(|n| !self.used.contains(*n))
            .cloned()
            .collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return fail(
                name.as_str(),
                "unexpected tensor (not part of this bundle's layout)",
            );
        }
        Ok(Bundle {
            scheme: self.scheme,
            reference,
            mesh,
            frame_scale: self.header.frame_scale,
            levels: self.header.levels,
            generic,
            identities,
            box_to_pose: self.header.detector.unwrap_or(BoxToPose::FALLBACK),
            regressor,
            training: self.header.training,
        })
    }
}
