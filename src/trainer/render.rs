//! The pictures of `facecompose render`: each identity's mean shape with its mesh beside
//! its mean texture (the paper's Fig. 3), with its points as a donor gives them (free of
//! head pose) over it, and the generic shape model's first modes.

use std::path::{Path, PathBuf};

use glam::Vec2;
use image::{Rgb, RgbImage, imageops};
use imageproc::drawing::{draw_filled_circle_mut, draw_line_segment_mut};

use crate::engine::mesh::Mesh;
use crate::engine::model::{Bundle, Identity};
use crate::engine::shape::{Similarity, pose_free};

const ZOOM: u32 = 3;
const MESH: Rgb<u8> = Rgb([150, 150, 150]);
const POINT: Rgb<u8> = Rgb([210, 30, 30]);
const POSE_FREE: Rgb<u8> = Rgb([30, 90, 220]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

/// Draws `shape` (already in canvas pixels) with its mesh.
pub fn draw_shape(canvas: &mut RgbImage, shape: &[Vec2], mesh: &Mesh, point: Rgb<u8>) {
    for t in &mesh.triangles {
        for k in 0..3 {
            let a = shape[t[k] as usize];
            let b = shape[t[(k + 1) % 3] as usize];
            draw_line_segment_mut(canvas, (a.x, a.y), (b.x, b.y), MESH);
        }
    }
    for p in shape {
        draw_filled_circle_mut(canvas, (p.x.round() as i32, p.y.round() as i32), 2, point);
    }
}

/// The mean shape with its mesh (red; in blue, the points it gives as a donor: free of
/// head pose, in the generic model's markup) on the left, and the mean texture on the
/// right, of `identity`.
pub fn identity_panel(bundle: &Bundle, identity: &Identity) -> RgbImage {
    let frame = &identity.texture_frame;
    let (w, h) = (frame.width as u32 * ZOOM, frame.height as u32 * ZOOM);
    let mut out = RgbImage::from_pixel(2 * w, h, WHITE);
    let shape: Vec<Vec2> = frame.shape.iter().map(|p| *p * ZOOM as f32).collect();
    let mut left = RgbImage::from_pixel(w, h, WHITE);
    draw_shape(&mut left, &shape, &bundle.mesh, POINT);
    if let Some(mirror) = bundle.scheme.mirror.as_deref()
        && identity.mean_shape.len() == shape.len()
    {
        let free = pose_free(&identity.generic_markup_mean(), mirror, &bundle.reference);
        let onto = Similarity::align(&identity.mean_shape, &shape);
        for p in onto.apply_all(&free) {
            draw_filled_circle_mut(
                &mut left,
                (p.x.round() as i32, p.y.round() as i32),
                2,
                POSE_FREE,
            );
        }
    }
    imageops::replace(&mut out, &left, 0, 0);
    let texture = frame.texture_image(&identity.mean_texture, 3);
    let mut masked = RgbImage::from_pixel(frame.width as u32, frame.height as u32, WHITE);
    let tex = texture.view();
    for px in &frame.pixels {
        let (x, y) = (px.x as usize, px.y as usize);
        masked.put_pixel(
            x as u32,
            y as u32,
            Rgb([tex.get(x, y, 0), tex.get(x, y, 1), tex.get(x, y, 2)]),
        );
    }
    let big = imageops::resize(&masked, w, h, imageops::FilterType::Triangle);
    imageops::replace(&mut out, &big, w as i64, 0);
    out
}

/// The generic shape model's first `modes` eigen-shapes at −3σ, the mean, and +3σ, one
/// row per mode.
pub fn shape_modes(bundle: &Bundle, modes: usize) -> Option<RgbImage> {
    let aam = bundle.generic.aam.as_ref()?;
    let pdm = &aam.shape.pdm;
    let modes = modes.min(pdm.n_components());
    if modes == 0 {
        return None;
    }
    let scale = bundle.frame_scale * ZOOM as f32;
    let sds = [-3.0f32, 0.0, 3.0];
    let shapes: Vec<Vec<Vec<Vec2>>> = (0..modes)
        .map(|m| {
            let sd = pdm.eigenvalues[m].max(0.0).sqrt();
            sds.iter()
                .map(|k| {
                    let v = &pdm.mean + pdm.basis.column(m) * (k * sd);
                    v.as_slice()
                        .chunks_exact(2)
                        .map(|c| Vec2::new(c[0], c[1]) * scale)
                        .collect()
                })
                .collect()
        })
        .collect();
    // One cell size that holds every drawn shape.
    let extent = shapes
        .iter()
        .flatten()
        .flatten()
        .fold(Vec2::ZERO, |m, p| m.max(p.abs()));
    let cell = extent * 2.0 + Vec2::splat(12.0);
    let (cw, ch) = (cell.x.ceil() as u32, cell.y.ceil() as u32);
    let mut out = RgbImage::from_pixel(3 * cw, modes as u32 * ch, WHITE);
    for (m, row) in shapes.iter().enumerate() {
        for (col, shape) in row.iter().enumerate() {
            let origin = Vec2::new((col as u32 * cw) as f32, (m as u32 * ch) as f32) + cell * 0.5;
            let placed: Vec<Vec2> = shape.iter().map(|p| *p + origin).collect();
            let colour = if sds[col] == 0.0 {
                POINT
            } else {
                Rgb([30, 80, 200])
            };
            draw_shape(&mut out, &placed, &bundle.mesh, colour);
        }
    }
    Some(out)
}

fn file_name(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Writes every picture into `dir`; returns the files written.
pub fn render_all(bundle: &Bundle, dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut written = Vec::new();
    let mut save = |img: &RgbImage, name: String| -> Result<(), String> {
        let path = dir.join(name);
        img.save(&path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        written.push(path);
        Ok(())
    };
    save(
        &identity_panel(bundle, &bundle.generic),
        "identity-generic.png".into(),
    )?;
    for id in &bundle.identities {
        save(
            &identity_panel(bundle, id),
            format!("identity-{}.png", file_name(&id.name)),
        )?;
    }
    if let Some(modes) = shape_modes(bundle, 4) {
        save(&modes, "generic-shape-modes.png".into())?;
    }
    Ok(written)
}
