//! The bundle file: round trips bit for bit, and every corrupt, truncated or hostile
//! file is an error, never a panic. Runs everywhere (synthetic training data).

mod common;

use std::path::PathBuf;

use facecompose::engine::model::Bundle;
use facecompose::engine::scheme::Scheme;
use facecompose::engine::train::{IdentitySamples, Quiet, TrainOptions, train};

fn small_bundle() -> Bundle {
    let options = TrainOptions {
        frame_width: 24.0,
        levels: 2,
        ..TrainOptions::default()
    };
    let generic = common::synthetic_samples(12, 7);
    let identities = vec![
        IdentitySamples {
            name: "alice".into(),
            samples: common::synthetic_samples(6, 11),
        },
        IdentitySamples {
            name: "bob".into(),
            samples: common::synthetic_samples(1, 13),
        },
    ];
    train(
        &Scheme::ibug68(),
        Some(generic),
        identities,
        &options,
        &Quiet,
    )
    .unwrap()
    .0
}

fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/corpus/bundle")
}

#[test]
fn round_trip_is_bit_for_bit() {
    let b = small_bundle();
    let bytes = b.to_bytes();
    let back = Bundle::from_bytes(&bytes).unwrap();
    assert_eq!(back, b);
    assert_eq!(back.to_bytes(), bytes);
    assert!(back.identity("bob").unwrap().aam.is_none());
    assert!(
        back.identity("bob")
            .unwrap()
            .components
            .iter()
            .all(|c| c.basis.is_none())
    );
    assert!(back.identity("alice").unwrap().aam.is_some());
}

#[test]
fn save_and_load_through_a_file() {
    let b = small_bundle();
    let dir = std::env::temp_dir().join(format!("facecompose-bundle-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("b.fcb");
    b.save(&path).unwrap();
    assert_eq!(Bundle::load(&path).unwrap(), b);
    let e = Bundle::load(&dir.join("missing.fcb")).unwrap_err();
    assert!(e.to_string().contains("missing.fcb"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `model=` names any path a user types: a device, a FIFO, a directory, a huge or padded
/// file are refused at once, without reading them whole (a character device reads
/// forever, opening a FIFO blocks).
#[test]
fn only_a_bundle_file_is_read() {
    let dir = std::env::temp_dir().join(format!("facecompose-nonfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let refused = |path: &std::path::Path, what: &str| {
        let start = std::time::Instant::now();
        let e = Bundle::load(path).unwrap_err().to_string();
        assert!(e.contains(what), "{}: {e}", path.display());
        // Refused without reading: far below the seconds /dev/zero takes to fill memory.
        assert!(start.elapsed().as_secs() < 5, "{}", path.display());
    };
    refused(std::path::Path::new("/dev/zero"), "not a regular file");
    refused(&dir, "not a regular file");
    let fifo = dir.join("fifo");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    if made.is_ok_and(|s| s.success()) {
        refused(&fifo, "not a regular file");
    } else {
        eprintln!("no mkfifo here: the FIFO case is not run");
    }
    // A sparse file past the size limit: refused by its size, nothing read.
    let huge = dir.join("huge.fcb");
    let f = std::fs::File::create(&huge).unwrap();
    f.set_len(facecompose::engine::bundle::MAX_FILE_BYTES + 1)
        .unwrap();
    refused(&huge, "larger than any bundle");
    // Under the limit but no bundle: refused by its first 8 bytes.
    let big = dir.join("big.fcb");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(facecompose::engine::bundle::MAX_FILE_BYTES / 2)
        .unwrap();
    refused(&big, "not a facecompose bundle");
    std::fs::write(dir.join("text.fcb"), "scheme = \"ibug68\"\n").unwrap();
    refused(&dir.join("text.fcb"), "not a facecompose bundle");
    // A real bundle with bytes after it: its header does not account for them.
    let mut bytes = small_bundle().to_bytes();
    bytes.extend_from_slice(&[0; 1000]);
    std::fs::write(dir.join("padded.fcb"), &bytes).unwrap();
    refused(&dir.join("padded.fcb"), "truncated or padded");
    bytes.truncate(bytes.len() - 2000);
    std::fs::write(dir.join("cut.fcb"), &bytes).unwrap();
    refused(&dir.join("cut.fcb"), "truncated or padded");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncations_and_bit_flips_are_errors_not_panics() {
    let bytes = small_bundle().to_bytes();
    for cut in [
        0,
        1,
        7,
        8,
        9,
        100,
        bytes.len() / 3,
        bytes.len() / 2,
        bytes.len() - 1,
    ] {
        assert!(
            Bundle::from_bytes(&bytes[..cut]).is_err(),
            "truncated at {cut}"
        );
    }
    // Flip bytes all over the file: each result is an error or a bundle, never a panic.
    let mut rng = common::Rng(99);
    let mut errors = 0;
    for _ in 0..400 {
        let mut b = bytes.clone();
        let i = (rng.next() * b.len() as f32) as usize % b.len();
        b[i] ^= 1 << ((rng.next() * 8.0) as u32 % 8);
        if Bundle::from_bytes(&b).is_err() {
            errors += 1;
        }
    }
    assert!(errors > 0);
}

/// A value of a tensor set to NaN, or a basis made non-orthonormal, is named in the error.
#[test]
fn invalid_values_are_reported_with_where() {
    let mut b = small_bundle();
    b.generic.mean_shape[3].x = f32::NAN;
    let e = Bundle::from_bytes(&b.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("generic.mean_shape"), "{e}");

    let mut b = small_bundle();
    let aam = b.identities[0].aam.as_mut().unwrap();
    aam.shape.pdm.basis[(0, 0)] += 0.5;
    let e = Bundle::from_bytes(&b.to_bytes()).unwrap_err();
    assert!(
        e.to_string().contains("identity 'alice'") && e.to_string().contains("orthonormal"),
        "{e}"
    );

    let mut b = small_bundle();
    b.identities[1].name = "alice".into();
    let e = Bundle::from_bytes(&b.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("twice"), "{e}");

    let mut b = small_bundle();
    b.mesh.triangles[0][1] = 500;
    let e = Bundle::from_bytes(&b.to_bytes()).unwrap_err();
    assert!(e.to_string().starts_with("mesh"), "{e}");

    let mut b = small_bundle();
    b.frame_scale = 1e9;
    assert!(Bundle::from_bytes(&b.to_bytes()).is_err());
}

/// An identity's markup offset round trips; one of the wrong length, or larger than two
/// markups of one face differ, is refused with the tensor's name.
#[test]
fn a_markup_offset_round_trips_and_is_bounded() {
    let mut b = small_bundle();
    let n = b.scheme.n_points;
    b.identities[0].markup_offset = Some(
        (0..n)
            .map(|i| glam::Vec2::new(0.001 * i as f32, -0.002))
            .collect(),
    );
    let bytes = b.to_bytes();
    let back = Bundle::from_bytes(&bytes).unwrap();
    assert_eq!(back, b);
    assert_eq!(back.to_bytes(), bytes);
    assert_eq!(back.identity("bob").unwrap().markup_offset, None);

    let mut far = b.clone();
    far.identities[0].markup_offset.as_mut().unwrap()[5].y = 0.9;
    let e = Bundle::from_bytes(&far.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("markup_offset"), "{e}");
    assert!(e.to_string().contains("0.900"), "{e}");

    let mut short = b;
    short.identities[0].markup_offset.as_mut().unwrap().pop();
    let e = Bundle::from_bytes(&short.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("markup_offset"), "{e}");
}

/// The regression corpus: files that once broke, or that probe a limit.
#[test]
fn corrupt_corpus_gives_errors() {
    let mut n = 0;
    for entry in std::fs::read_dir(corpus_dir()).unwrap() {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        let r = Bundle::from_bytes(&bytes);
        assert!(r.is_err(), "{} loaded", path.display());
        n += 1;
    }
    assert!(n >= 8, "corpus has {n} files");
}

/// Regenerates the corpus and the fuzzer's seed:
/// `cargo test --test bundle_file write_corpus -- --ignored`.
#[test]
#[ignore]
fn write_corpus() {
    let dir = corpus_dir();
    std::fs::create_dir_all(&dir).unwrap();
    let bytes = small_bundle().to_bytes();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + header_len])
        .unwrap()
        .to_string();
    let with_header = |h: &str| {
        let mut h = h.as_bytes().to_vec();
        while h.len() % 8 != 0 {
            h.push(b' ');
        }
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend(&h);
        out.extend(&bytes[8 + header_len..]);
        out
    };
    let mut cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty.fcb", vec![]),
        ("short-length.fcb", vec![1, 2, 3]),
        ("huge-header-length.fcb", u64::MAX.to_le_bytes().to_vec()),
        ("truncated-half.fcb", bytes[..bytes.len() / 2].to_vec()),
        ("truncated-last-byte.fcb", bytes[..bytes.len() - 1].to_vec()),
        ("not-json.fcb", with_header(&"x".repeat(header.len()))),
    ];
    let swaps: [(&str, &str, &str); 6] = [
        (
            "wrong-version.fcb",
            "\\\"version\\\":1",
            "\\\"version\\\":99",
        ),
        (
            "unknown-scheme.fcb",
            "\\\"scheme\\\":\\\"ibug68\\\"",
            "\\\"scheme\\\":\\\"xx99\\\"",
        ),
        (
            "huge-frame-scale.fcb",
            "\\\"frame_scale\\\":",
            "\\\"frame_scale\\\":9e30,\\\"x\\\":",
        ),
        (
            "many-levels.fcb",
            "\\\"levels\\\":2",
            "\\\"levels\\\":4000000000",
        ),
        ("wrong-format.fcb", "facecompose-bundle", "other-bundle-x"),
        ("no-metadata.fcb", "\"facecompose\"", "\"other\""),
    ];
    for (name, from, to) in swaps {
        assert!(header.contains(from), "{name}: {from} not in header");
        cases.push((name, with_header(&header.replacen(from, to, 1))));
    }
    // A tensor claimed larger than the file.
    let grown = header.replacen("\"shape\":[68,2]", "\"shape\":[4000000000,2]", 1);
    cases.push(("huge-tensor-shape.fcb", with_header(&grown)));
    // A non-finite value in the reference shape.
    let mut nan = bytes.clone();
    let ref_at = header.find("\"reference\"").unwrap();
    let offs = &header[ref_at..];
    let o = offs.find("\"data_offsets\":[").unwrap() + "\"data_offsets\":[".len();
    let start: usize = offs[o..].split(',').next().unwrap().parse().unwrap();
    nan[8 + header_len + start..8 + header_len + start + 4]
        .copy_from_slice(&f32::NAN.to_le_bytes());
    cases.push(("nan-reference.fcb", nan));
    for (name, data) in cases {
        std::fs::write(dir.join(name), data).unwrap();
    }
    // A valid bundle seeds the fuzzer (fuzz/run.sh), so that it reaches the deep checks.
    let seeds = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds");
    std::fs::create_dir_all(&seeds).unwrap();
    std::fs::write(seeds.join("small.fcb"), &bytes).unwrap();
}

/// A small bundle with a box → shape regressor trained on its synthetic faces (the
/// detector finds no face in them, so `train` would make none).
fn bundle_with_regressor() -> Bundle {
    use facecompose::engine::detect::{FaceBox, pose_from_landmark_box};
    use facecompose::engine::image::Pyramid;
    use facecompose::engine::regress::{RegressionOptions, RegressionSample, train};
    let mut b = small_bundle();
    let samples = common::synthetic_samples(12, 7);
    let pyramids: Vec<Pyramid> = samples
        .iter()
        .map(|s| Pyramid::new(s.image.to_gray(), 3))
        .collect();
    let inputs: Vec<RegressionSample> = samples
        .iter()
        .zip(&pyramids)
        .map(|(s, p)| RegressionSample {
            pyramid: p.octaves.iter().map(|o| o.view()).collect(),
            pose: pose_from_landmark_box(&b.reference, &FaceBox::of_points(&s.shape)),
            truth: &s.shape,
        })
        .collect();
    let options = RegressionOptions {
        stages: 3,
        trees: 4,
        depth: 3,
        features: 30,
        oversampling: 3,
        ..RegressionOptions::default()
    };
    let (r, report) = train(&inputs, &options, &|| ()).unwrap();
    // Every stage explains some of what is left.
    let residuals = &report.residual_per_stage;
    assert!(
        residuals.windows(2).all(|w| w[1] < w[0]),
        "training residuals {residuals:?}"
    );
    b.regressor = Some(std::sync::Arc::new(r));
    b
}

#[test]
fn a_regressor_round_trips_and_its_indices_are_checked() {
    let b = bundle_with_regressor();
    let bytes = b.to_bytes();
    let back = Bundle::from_bytes(&bytes).unwrap();
    assert_eq!(
        back, b,
        "leaves are trained at the precision they are stored at"
    );
    assert_eq!(back.to_bytes(), bytes);

    let mut bad = b.clone();
    let r = std::sync::Arc::make_mut(bad.regressor.as_mut().unwrap());
    r.stages[1].splits[9].a = 30;
    let e = Bundle::from_bytes(&bad.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("regressor.pairs"), "{e}");

    let mut bad = b.clone();
    let r = std::sync::Arc::make_mut(bad.regressor.as_mut().unwrap());
    r.stages[0].anchors[5] = 68;
    let e = Bundle::from_bytes(&bad.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("regressor.anchors"), "{e}");

    let mut bad = b.clone();
    let r = std::sync::Arc::make_mut(bad.regressor.as_mut().unwrap());
    r.stages[2].leaves[1] = 0x7c00; // +∞ in half precision
    let e = Bundle::from_bytes(&bad.to_bytes()).unwrap_err();
    assert!(e.to_string().contains("regressor.leaves"), "{e}");
}
