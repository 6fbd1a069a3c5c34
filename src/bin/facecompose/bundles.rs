//! `inspect` and `render`: what a bundle holds.

use std::path::Path;

use anyhow::Result;
use serde_json::json;

use facecompose::engine::model::{Bundle, Identity};
use facecompose::engine::scheme::Component;

fn identity_json(bundle: &Bundle, id: &Identity) -> serde_json::Value {
    let components: serde_json::Map<String, serde_json::Value> = Component::ALL
        .iter()
        .map(|&c| {
            let own = id.component(c).basis.is_some();
            let (b, _) = bundle.component_basis(id, c);
            (
                c.name().to_string(),
                json!({"eigen_shapes": b.ncols(), "own_basis": own, "points": bundle.scheme.component_len(c)}),
            )
        })
        .collect();
    let aam = id.aam.as_ref().map(|a| {
        json!({
            "shape_eigen_shapes": a.shape.pdm.n_components(),
            "appearance": a.levels.iter().map(|l| json!({
                "pixels": l.frame.len(), "width": l.frame.width, "height": l.frame.height,
                "eigen_textures": l.model.n_components()})).collect::<Vec<_>>(),
        })
    });
    json!({
        "name": id.name,
        "images": id.images,
        "has_aam": id.aam.is_some(),
        "aam": aam,
        "components": components,
    })
}

pub(crate) fn inspect(path: &Path, as_json: bool) -> Result<()> {
    let bundle = Bundle::load(path)?;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let doc = json!({
        "file": path,
        "file_bytes": size,
        "format": facecompose::engine::bundle::FORMAT,
        "format_version": facecompose::engine::bundle::VERSION,
        "scheme": bundle.scheme.name,
        "points": bundle.scheme.n_points,
        "triangles": bundle.mesh.triangles.len(),
        "frame_scale": bundle.frame_scale,
        "levels": bundle.levels,
        "generic": identity_json(&bundle, &bundle.generic),
        "identities": bundle.identities.iter().map(|i| identity_json(&bundle, i)).collect::<Vec<_>>(),
        "box_to_pose": bundle.box_to_pose,
        "regressor": bundle.regressor.as_deref().map(|r| json!({
            "stages": r.stages.len(),
            "trees": r.n_trees(),
            "depth": r.depth,
            "coefficients": r.n_coeffs(),
            "images": r.images,
        })),
        "training": bundle.training,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "{}: {} v{}, scheme {} ({} points, {} triangles), {} levels, {:.1} MiB",
        path.display(),
        facecompose::engine::bundle::FORMAT,
        facecompose::engine::bundle::VERSION,
        bundle.scheme.name,
        bundle.scheme.n_points,
        bundle.mesh.triangles.len(),
        bundle.levels,
        size as f64 / 1048576.0
    );
    for id in std::iter::once(&bundle.generic).chain(&bundle.identities) {
        let comps: Vec<String> = Component::ALL
            .iter()
            .map(|&c| {
                let (b, _) = bundle.component_basis(id, c);
                let own = if id.component(c).basis.is_some() {
                    ""
                } else {
                    "*"
                };
                format!("{} {}{own}", c.name(), b.ncols())
            })
            .collect();
        let aam = match &id.aam {
            Some(a) => format!(
                "AAM: {} eigen-shapes, eigen-textures {:?}",
                a.shape.pdm.n_components(),
                a.levels
                    .iter()
                    .map(|l| l.model.n_components())
                    .collect::<Vec<_>>()
            ),
            None => "no AAM".into(),
        };
        println!(
            "  {:<16} {:>5} images  {aam}; {}",
            id.name,
            id.images,
            comps.join(", ")
        );
    }
    println!("  (* = uses the generic basis)");
    match bundle.regressor.as_deref() {
        Some(r) => println!(
            "  box → shape regressor: {} stages × {} trees of depth {}, {} coefficients, from {} images",
            r.stages.len(),
            r.n_trees(),
            r.depth,
            r.n_coeffs(),
            r.images
        ),
        None => println!("  no box → shape regressor: fits start from the box's pose"),
    }
    Ok(())
}

/// `render`: each identity's mean shape and texture, and the generic shape modes.
pub(crate) fn render(bundle: &Path, output: &Path) -> Result<()> {
    let b = Bundle::load(bundle)?;
    for p in facecompose::trainer::render::render_all(&b, output).map_err(anyhow::Error::msg)? {
        println!("{}", p.display());
    }
    Ok(())
}
