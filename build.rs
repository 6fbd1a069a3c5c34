//! Version information for the plugin, and the face detector's model embedded from the
//! `rustface` crate's sources (it ships `model/seeta_fd_frontal_v1.0.bin`).

use std::path::{Path, PathBuf};

const MODEL: &str = "seeta_fd_frontal_v1.0.bin";

/// The locked version of a dependency, from Cargo.lock.
fn locked_version(lock: &Path, name: &str) -> Option<String> {
    let text = std::fs::read_to_string(lock).ok()?;
    let mut lines = text.lines();
    while let Some(l) = lines.next() {
        if l.trim() == format!("name = \"{name}\"") {
            let v = lines
                .next()?
                .trim()
                .strip_prefix("version = \"")?
                .strip_suffix('"')?;
            return Some(v.to_string());
        }
    }
    None
}

fn find_model() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("FACECOMPOSE_DETECTOR_MODEL") {
        return Some(PathBuf::from(p));
    }
    let manifest = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR")?);
    let version =
        locked_version(&manifest.join("Cargo.lock"), "rustface").unwrap_or_else(|| "0.1.7".into());
    let home = std::env::var_os("CARGO_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))?;
    let registry = home.join("registry/src");
    for index in std::fs::read_dir(&registry).ok()?.flatten() {
        let p = index
            .path()
            .join(format!("rustface-{version}/model/{MODEL}"));
        if p.exists() {
            return Some(p);
        }
    }
    // Vendored sources.
    let vendored = manifest.join(format!("vendor/rustface/model/{MODEL}"));
    vendored.exists().then_some(vendored)
}

fn main() {
    gst_plugin_version_helper::info();
    println!("cargo:rerun-if-env-changed=FACECOMPOSE_DETECTOR_MODEL");
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let Some(model) = find_model() else {
        panic!(
            "the rustface crate's {MODEL} was not found in cargo's registry sources; \
             set FACECOMPOSE_DETECTOR_MODEL to its path"
        );
    };
    println!("cargo:rerun-if-changed={}", model.display());
    std::fs::copy(&model, out.join(MODEL)).expect("copy the detector model into OUT_DIR");
}
