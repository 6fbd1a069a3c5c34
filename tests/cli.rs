//! The `facecompose` command line: build, inspect, render and eval, and its errors.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facecompose"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// Runs a command that must succeed and print JSON; its output parsed.
fn run_json(args: &[&str]) -> serde_json::Value {
    let o = run(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).expect("the output is JSON")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facecompose-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A fails cleanly: non-zero exit, a message, no panic.
fn assert_clean_failure(o: &Output, needle: &str) {
    let e = stderr(o);
    assert!(!o.status.success(), "succeeded: {e}");
    assert!(e.starts_with("error: "), "{e}");
    assert!(e.contains(needle), "'{needle}' not in: {e}");
    assert!(!e.contains("panicked"), "{e}");
}

/// Writes `n` synthetic annotated images as PNG + `.pts` into `dir`.
fn write_set(dir: &Path, prefix: &str, n: usize, seed: u64) {
    for (k, s) in common::synthetic_samples(n, seed).into_iter().enumerate() {
        let stem = dir.join(format!("{prefix}{k:02}"));
        s.image
            .to_rgb()
            .unwrap()
            .save(stem.with_extension("png"))
            .unwrap();
        let mut pts = String::from("version: 1\nn_points: 68\n{\n");
        for p in &s.shape {
            pts += &format!("{} {}\n", p.x + 1.0, p.y + 1.0);
        }
        pts += "}\n";
        std::fs::write(stem.with_extension("pts"), pts).unwrap();
    }
}

#[test]
fn build_inspect_render_on_a_synthetic_set() {
    let dir = temp("synthetic");
    write_set(&dir, "g", 10, 3);
    write_set(&dir, "alice", 6, 5);
    write_set(&dir, "solo", 1, 9);
    std::fs::write(dir.join("bad.pts"), "version: 1\nn_points: 68\n{\n1 2\n}\n").unwrap();
    image::RgbImage::new(8, 8)
        .save(dir.join("bad.png"))
        .unwrap();
    let manifest = dir.join("m.toml");
    std::fs::write(
        &manifest,
        r#"scheme = "ibug68"
[options]
frame_width = 32
[generic]
images = ["g*.png", "bad.png"]
[[identity]]
name = "alice"
images = ["alice*.png"]
[[identity]]
name = "solo"
images = ["solo*.png"]
"#,
    )
    .unwrap();
    let bundle = dir.join("b.fcb");
    let b = bundle.to_str().unwrap();
    let o = run(&["build", manifest.to_str().unwrap(), "-o", b, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["images_used"], 17);
    assert_eq!(summary["images_skipped"], 1);
    assert!(
        summary["skipped"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("header says 68")
    );

    // --strict makes the bad file fatal, naming it.
    let o = run(&["build", manifest.to_str().unwrap(), "-o", b, "--strict"]);
    assert_clean_failure(&o, "bad.png");

    let o = run(&["inspect", b, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["scheme"], "ibug68");
    assert_eq!(j["points"], 68);
    assert_eq!(j["format_version"], 1);
    assert_eq!(j["generic"]["images"], 10);
    let ids = j["identities"].as_array().unwrap();
    assert_eq!(ids.len(), 2);
    assert_eq!(ids[0]["name"], "alice");
    assert_eq!(ids[0]["has_aam"], true);
    assert_eq!(ids[1]["has_aam"], false);
    assert_eq!(ids[1]["components"]["nose"]["own_basis"], false);
    assert!(
        ids[0]["components"]["mouth"]["eigen_shapes"]
            .as_u64()
            .unwrap()
            > 0
    );

    let out = dir.join("render");
    let o = run(&["render", b, "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "identity-generic.png",
        "identity-alice.png",
        "identity-solo.png",
        "generic-shape-modes.png",
    ] {
        let img = image::open(out.join(f)).unwrap();
        assert!(img.width() > 50 && img.height() > 50, "{f}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn errors_say_what_to_fix() {
    let dir = temp("errors");
    let m = dir.join("m.toml");
    std::fs::write(&m, "scheme = \"ibug99\"\n[generic]\nimages = [\"*.png\"]\n").unwrap();
    assert_clean_failure(
        &run(&["build", m.to_str().unwrap(), "-o", "/dev/null"]),
        "unknown scheme 'ibug99'",
    );
    std::fs::write(
        &m,
        "scheme = \"ibug68\"\n[generic]\nimages = [\"nothing*.png\"]\n",
    )
    .unwrap();
    assert_clean_failure(
        &run(&["build", m.to_str().unwrap(), "-o", "/dev/null"]),
        "matches no image",
    );
    std::fs::write(
        &m,
        "scheme = \"ibug68\"\n[[identity]]\nname = \"generic\"\nimages = [\"x\"]\n",
    )
    .unwrap();
    assert_clean_failure(
        &run(&["build", m.to_str().unwrap(), "-o", "/dev/null"]),
        "reserved",
    );
    std::fs::write(
        &m,
        "scheme = \"ibug68\"\n[options]\nlevels = 9\n[generic]\nimages = [\"x\"]\n",
    )
    .unwrap();
    // Options are checked when training starts; the glob fails first here.
    assert!(
        !run(&["build", m.to_str().unwrap(), "-o", "/dev/null"])
            .status
            .success()
    );
    assert_clean_failure(
        &run(&["build", "/nonexistent/m.toml", "-o", "/dev/null"]),
        "/nonexistent/m.toml",
    );
    let corpus =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus/bundle/truncated-half.fcb");
    assert_clean_failure(
        &run(&["inspect", corpus.to_str().unwrap()]),
        "truncated-half.fcb",
    );
    assert_clean_failure(
        &run(&["render", "/nonexistent.fcb", "-o", dir.to_str().unwrap()]),
        "nonexistent.fcb",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Runs a command that must end within `seconds` (killed and failed otherwise).
fn run_within(args: &[&str], seconds: u64) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_facecompose"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary runs");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(seconds);
    while child.try_wait().expect("wait").is_none() {
        if std::time::Instant::now() > deadline {
            child.kill().ok();
            panic!("{args:?} still running after {seconds} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.wait_with_output().expect("output")
}

/// Every command that reads a video ends with an error on input that does not decode (a
/// text file, random bytes, an empty file) instead of waiting forever, and `compose`
/// never writes over its input.
#[test]
fn video_commands_refuse_input_that_does_not_decode() {
    let dir = temp("undecodable");
    let text = dir.join("notes.webm");
    std::fs::write(&text, "not a video\n").unwrap();
    let random = dir.join("noise.mkv");
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let noise: Vec<u8> = (0..200_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    std::fs::write(&random, noise).unwrap();
    let empty = dir.join("empty.mp4");
    std::fs::write(&empty, "").unwrap();
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let (bundle, out) = (bundle.to_str().unwrap(), dir.join("out.mp4"));
    let points = dir.join("points");
    std::fs::create_dir_all(&points).unwrap();
    let mut pts = String::from("version: 1\nn_points: 68\n{\n");
    for k in 0..68 {
        pts += &format!("{} {}\n", 100 + k, 100 + k % 7);
    }
    std::fs::write(points.join("frame_00000.pts"), pts + "}\n").unwrap();
    let points = points.to_str().unwrap();
    for input in [&text, &random, &empty] {
        let i = input.to_str().unwrap();
        let figures = dir.join("figures");
        for args in [
            vec!["compose", i, "-o", out.to_str().unwrap()],
            vec![
                "figures",
                i,
                "-o",
                figures.to_str().unwrap(),
                "--frames",
                "1",
            ],
            vec!["eval", "video", bundle, i, "--points", points],
            vec!["eval", "composition", bundle, i],
        ] {
            let o = run_within(&args, 60);
            assert_clean_failure(&o, "cannot decode it as a video");
        }
    }
    // The output named as the input: refused before anything is written.
    let before = std::fs::read(&random).unwrap();
    let r = random.to_str().unwrap();
    assert_clean_failure(
        &run_within(&["compose", r, "-o", r], 60),
        "the output is the input",
    );
    assert_clean_failure(
        &run_within(
            &[
                "compose",
                r,
                "-o",
                out.to_str().unwrap(),
                "--side-by-side",
                r,
            ],
            60,
        ),
        "the output is the input",
    );
    assert_eq!(
        std::fs::read(&random).unwrap(),
        before,
        "the input is intact"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `build` checks its options up front with the accepted range in the message, and never
/// exits 0 without the bundle asked for: a regressor it cannot train is an error, and a
/// bundle its loader would refuse is not written.
#[test]
fn build_refuses_what_it_cannot_train() {
    let dir = temp("build-options");
    write_set(&dir, "g", 6, 21);
    let m = dir.join("m.toml");
    let out = dir.join("out.fcb");
    let build = |regression: &str, images: &str| {
        std::fs::write(
            &m,
            format!(
                "scheme = \"ibug68\"\n[options]\nframe_width = 32\n{regression}\n[generic]\nimages = [\"{images}\"]\n"
            ),
        )
        .unwrap();
        run_within(
            &["build", m.to_str().unwrap(), "-o", out.to_str().unwrap()],
            120,
        )
    };
    for (options, says) in [
        (
            "stages = 0",
            "regression.stages = 0 is out of range: must be 1 to 50",
        ),
        (
            "trees = 0",
            "regression.trees = 0 is out of range: must be 1 to 2000",
        ),
        (
            "depth = 9",
            "regression.depth = 9 is out of range: must be 1 to 8",
        ),
        ("depth = 40", "must be 1 to 8"),
        (
            "features = 1",
            "regression.features = 1 is out of range: must be 2 to 4096",
        ),
        ("stages = 1000000\ntrees = 1000000", "must be 1 to 50"),
        ("stages = 50\ntrees = 1000", "must be at most 20000 trees"),
        ("shrinkage = 0", "regression.shrinkage = 0 is out of range"),
        (
            "subsample = 1.5",
            "regression.subsample = 1.5 is out of range: must be in (0, 1]",
        ),
        (
            "[options.regression.morph]\ncopies = 9",
            "regression.morph.copies = 9 is out of range: must be 0 to 8",
        ),
        (
            "[options.regression.morph]\ntoward = 1.5",
            "regression.morph.toward = 1.5 is out of range: must be 0 to 1",
        ),
        (
            "depth = 8\ncandidates = 40",
            "regression.candidates × 2^(depth − 1) = 5120 is out of range: must be at most 2560",
        ),
        ("thresholds = \"median\"", "unknown variant `median`"),
        (
            "[options.regression.jitter]\nrotation = 90",
            "regression.jitter.rotation = 90 is out of range: must be 0 to 45 degrees",
        ),
        (
            "[options.regression.jitter]\nscale = -0.1",
            "regression.jitter.scale = -0.1 is out of range",
        ),
        (
            "[options.regression.jitter]\nturn = 5",
            "unknown field `turn`",
        ),
    ] {
        let o = build(&format!("[options.regression]\n{options}"), "g*.png");
        assert_clean_failure(&o, says);
        assert!(!out.exists(), "{options}: nothing written");
    }
    // Synthetic faces the detector does not find: no regressor can be trained.
    assert_clean_failure(
        &build("[options.regression]\nstages = 2\ntrees = 2", "g*.png"),
        "a box → shape regressor was asked for",
    );
    // A single image gives no generic model that loads.
    let o = build("", "g00.png");
    assert!(!o.status.success(), "a one-image bundle was written");
    assert!(!out.exists());
    // Without a regressor, the set trains and the bundle loads.
    let o = build("", "g*.png");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(run(&["inspect", out.to_str().unwrap()]).status.success());
    std::fs::remove_dir_all(&dir).ok();
}

/// Evaluations with nothing to evaluate are errors, not `NaN` and exit 0.
#[test]
fn evaluations_without_input_are_errors() {
    let dir = temp("nothing");
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let (b, d) = (bundle.to_str().unwrap(), dir.to_str().unwrap());
    assert_clean_failure(&run(&["eval", "images", b, d]), "no annotated image");
    assert_clean_failure(&run(&["eval", "shape", b, d]), "matches no image");
    std::fs::write(dir.join("a.pts"), "version: 1\nn_points: 3\n{\n1 2\n}\n").unwrap();
    let o = run(&["eval", "shape", b, d]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("skipped") && stderr(&o).contains("error: "));
    assert!(
        stderr(&o).contains("no readable pts landmark file"),
        "{}",
        stderr(&o)
    );
    // A photo without a face the detector finds (noise).
    image::RgbImage::from_fn(200, 200, |x, y| image::Rgb([(x * 7 + y * 13) as u8; 3]))
        .save(dir.join("a.png"))
        .unwrap();
    let mut pts = String::from("version: 1\nn_points: 68\n{\n");
    for k in 0..68 {
        pts += &format!("{} {}\n", 50 + k, 60 + k % 9);
    }
    std::fs::write(dir.join("a.pts"), pts + "}\n").unwrap();
    assert_clean_failure(
        &run(&["eval", "images", b, d]),
        "found no face in any of its 1 images",
    );
    // Long names are not echoed whole.
    let long = "x".repeat(100_000);
    let o = run(&["eval", "images", b, d, "--identity", &long]);
    assert_clean_failure(&o, "(100000 bytes)");
    assert!(
        stderr(&o).len() < 1000,
        "{} bytes of message",
        stderr(&o).len()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `figures` for a frame past the clip's end is an error naming it.
#[test]
fn figures_past_the_end_is_an_error() {
    let data = require_data!();
    let clip = data.join("clips/webcam-talking-head.webm");
    let dir = temp("figures-end");
    let o = run_within(
        &[
            "figures",
            clip.to_str().unwrap(),
            "-o",
            dir.to_str().unwrap(),
            "--frames",
            "2,100000",
        ],
        300,
    );
    assert_clean_failure(&o, "no frame 100000 (it has 1316 frames");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn imm_bundle_of_forty_identities() {
    let data = require_data!();
    let dir = temp("imm");
    // The shipped manifest points at ../../shared/data from models/; follow $FACECOMPOSE_DATA.
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/imm.toml"))
            .unwrap()
            .replace("../../shared/data", data.to_str().unwrap());
    let m = dir.join("imm.toml");
    std::fs::write(&m, text).unwrap();
    let b = dir.join("imm.fcb");
    let s = run_json(&[
        "build",
        m.to_str().unwrap(),
        "-o",
        b.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(s["images_used"], 240);
    let o = run(&["inspect", b.to_str().unwrap(), "--json"]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["scheme"], "imm58");
    let ids = j["identities"].as_array().unwrap();
    assert_eq!(ids.len(), 40);
    assert!(ids.iter().all(|i| i["images"] == 6 && i["has_aam"] == true));
    let o = run(&[
        "eval",
        "shape",
        b.to_str().unwrap(),
        data.join("imm").to_str().unwrap(),
        "--annotation",
        "asf",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).ok();
}

/// `[[enrol]]` in a manifest: after training, each listed person is landmarked by the
/// generic model just trained and added as `enrol` adds them (what was used and why not
/// in the report); one whose photos show no face fails the build, saying whose.
#[test]
fn build_enrols_people_from_plain_photos() {
    let data = require_data!();
    let dir = temp("build-enrol");
    let m = dir.join("m.toml");
    let out = dir.join("out.fcb");
    let grey = dir.join("grey.png");
    image::GrayImage::from_pixel(320, 240, image::Luma([128]))
        .save(&grey)
        .unwrap();
    let faces = data.join("faces68/train");
    let imm = data.join("imm");
    // A small generic model, from 271 faces: from 91, its AAM fitted imm-01's photos at
    // the edge of the loss threshold (one of six used, residual 0.39 against 0.4), where
    // this test is about what enrolment reports, not how little a model may hold.
    let manifest = |enrol: &str| {
        format!(
            "scheme = \"ibug68\"\n[options]\nframe_width = 48\n[options.regression]\nstages = 4\ntrees = 40\noversampling = 4\n[generic]\nimages = [\"{}/lfpw_image_0[0-2]*.jpg\"]\n{enrol}",
            faces.display()
        )
    };
    std::fs::write(
        &m,
        manifest(&format!(
            "[[enrol]]\nname = \"imm-01\"\nimages = [\"{}/01-*.jpg\"]\n",
            imm.display()
        )),
    )
    .unwrap();
    let s = run_json(&[
        "build",
        m.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--json",
    ]);
    let e = &s["enrolled"][0];
    assert_eq!(e["name"], "imm-01");
    assert_eq!(e["looked_at"], 6);
    let used = e["used"].as_u64().unwrap();
    assert!((1..=6).contains(&used), "{e}");
    let turned = e["verdicts"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v["used"] == false);
    assert!(
        turned.clone().all(|v| v["reason"].as_str().is_some()),
        "{e}"
    );
    let b = facecompose::engine::model::Bundle::load(&out).unwrap();
    assert_eq!(b.identity("imm-01").map(|i| i.images as u64), Some(used));
    // A person whose photos show no face: the build fails and says whose.
    std::fs::remove_file(&out).unwrap();
    std::fs::write(
        &m,
        manifest(&format!(
            "[[enrol]]\nname = \"nobody\"\nimages = [\"{}\"]\n",
            grey.display()
        )),
    )
    .unwrap();
    let o = run(&["build", m.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert_clean_failure(&o, "enrol 'nobody': no usable face");
    assert!(!out.exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// `eval video --json` of `bundle` on the talking-face video, its frames `frames`
/// scored against their FGNet points.
fn eval_talking_face(
    data: &Path,
    bundle: &Path,
    identity: &str,
    frames: &str,
) -> serde_json::Value {
    run_json(&[
        "eval",
        "video",
        bundle.to_str().unwrap(),
        common::talking_face(data).to_str().unwrap(),
        "--points",
        data.join("talking-face/points").to_str().unwrap(),
        "--annotation",
        "fgnet68",
        "--scale",
        "0.5",
        "--offset",
        "4,0",
        "--identity",
        identity,
        "--frames",
        frames,
        "--json",
    ])
}

#[test]
fn eval_video_and_images_on_real_data() {
    let data = require_data!();
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let r = eval_talking_face(&data, &bundle, "franck", "1000-1199");
    for key in [
        "frames",
        "scored",
        "lost",
        "nme_mean",
        "nme_median",
        "frames_per_second",
    ] {
        assert!(r.get(key).is_some(), "no {key} in {r}");
    }
    assert_eq!(r["frames"], 3000);
    assert_eq!(r["scored"], 200);
    assert_eq!(r["lost"], 0);
    assert!(r["nme_mean"].as_f64().unwrap() < 0.02, "{r}");

    let o = run(&[
        "eval",
        "images",
        bundle.to_str().unwrap(),
        data.join("faces68/test").to_str().unwrap(),
        "--pattern",
        "lfpw_image_000*.jpg",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in [
        "images",
        "detected",
        "nme_mean",
        "nme_median",
        "failure_rate",
        "auc_08",
        "fits_per_second",
    ] {
        assert!(r.get(key).is_some(), "no {key} in {r}");
    }
    assert_eq!(r["images"], 9);
    assert_clean_failure(
        &run(&[
            "eval",
            "video",
            bundle.to_str().unwrap(),
            "/nonexistent.webm",
            "--points",
            data.join("talking-face/points").to_str().unwrap(),
            "--annotation",
            "fgnet68",
        ]),
        "nonexistent.webm",
    );
}

/// `enrol` refuses input it cannot use with a message that says why, and writes nothing:
/// an image with no face, a file that is not an image, an empty video, a name taken.
#[test]
fn enrol_refuses_unusable_input() {
    let dir = temp("enrol-bad");
    let bundle = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let out = dir.join("out.fcb");
    let grey = dir.join("grey.png");
    image::GrayImage::from_pixel(320, 240, image::Luma([128]))
        .save(&grey)
        .unwrap();
    let text = dir.join("notes.png");
    std::fs::write(&text, "not an image").unwrap();
    let empty = dir.join("empty.webm");
    std::fs::write(&empty, "").unwrap();
    let b = bundle.to_str().unwrap();
    let o = out.to_str().unwrap();
    let missing = dir.join("missing-*.png");
    let cases: [(&[&str], &str); 5] = [
        (&[grey.to_str().unwrap()], "no face found"),
        (&[text.to_str().unwrap()], "cannot read the image"),
        (&[empty.to_str().unwrap()], "cannot decode it as a video"),
        (&[missing.to_str().unwrap()], "no such file"),
        (
            &["--name", "franck", grey.to_str().unwrap()],
            "already has an identity 'franck'",
        ),
    ];
    for (inputs, needle) in cases {
        let mut args = vec!["enrol", b, "-o", o];
        if inputs[0] != "--name" {
            args.extend(["--name", "newcomer"]);
        }
        args.extend(inputs);
        let r = run(&args);
        assert_clean_failure(&r, needle);
        assert!(!out.exists(), "{args:?} wrote a bundle");
    }
}

/// `enrol` on a real clip: an identity trained from frames the engine landmarked itself
/// that loads, tracks the same person on later frames of the clip (without a loss, close
/// to the generic model's accuracy there).
#[test]
fn enrol_from_a_clip_tracks_the_person() {
    let data = require_data!();
    let dir = temp("enrol");
    let out = dir.join("me.fcb");
    let video = common::talking_face(&data);
    let bundle = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let report = run_json(&[
        "enrol",
        bundle.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--name",
        "newcomer",
        "--frames",
        "0-299",
        video.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(report["looked_at"], 300);
    assert!(report["used"].as_u64().unwrap() >= 60, "{}", report["used"]);
    assert_eq!(report["identity"]["has_aam"], true);
    let b = facecompose::engine::model::Bundle::load(&out).unwrap();
    assert!(b.identity("newcomer").is_some_and(|i| i.aam.is_some()));
    let own = eval_talking_face(&data, &out, "newcomer", "300-999");
    let generic = eval_talking_face(&data, &out, "generic", "300-999");
    eprintln!(
        "frames 300-999: newcomer NME {:.4}, generic {:.4}",
        own["nme_mean"], generic["nme_mean"]
    );
    assert_eq!(own["lost"], 0);
    assert!(
        own["nme_mean"].as_f64().unwrap() <= generic["nme_mean"].as_f64().unwrap() + 0.005,
        "newcomer {} against generic {}",
        own["nme_mean"],
        generic["nme_mean"]
    );
}

/// `eval composition` measures what the element drew: with every component the person's
/// own nothing moves and the output re-tracks as the input does; with the default donors
/// the features move (the bare face does not), the synthesized shapes are as plausible as
/// the tracked ones, the warp leaves no seam at its border and no added flicker.
#[test]
fn eval_composition_measures_the_drawing() {
    let data = require_data!();
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb");
    let clip = common::talking_face(&data);
    let faces = data.join("faces68/test");
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "composition",
            bundle.to_str().unwrap(),
            clip.to_str().unwrap(),
            "--faces",
            faces.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        run_json(&args)
    };
    let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    let own = eval(&["--set", "donor="]);
    let moves = |r: &serde_json::Value| -> Vec<f64> {
        r["component_move"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c[1].as_f64().unwrap())
            .collect()
    };
    eprintln!("own: {own}");
    // A file transcode leaves the first seconds untracked while detection starts.
    assert!(own["tracked"].as_u64().unwrap() > 2500);
    assert_eq!(f(&own, "bounded_frames"), 0.0);
    assert!(moves(&own).iter().all(|&m| m < 1e-3), "{:?}", moves(&own));
    // The share of each component's move that re-tracking found: none moved.
    let follow = |r: &serde_json::Value| -> Vec<Option<f64>> {
        r["retrack_follow"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c[1].as_f64())
            .collect()
    };
    assert!(
        follow(&own).iter().all(Option::is_none),
        "{:?}",
        follow(&own)
    );
    assert!(f(&own, "retrack_excess").abs() < 0.005);
    assert!((f(&own, "flicker_output") - f(&own, "flicker_input")).abs() < 0.05);
    // Nothing moved, nothing resampled: the input's detail, exactly.
    assert_eq!(f(&own, "sharpness"), 1.0);
    let default = eval(&[]);
    eprintln!("default: {default}");
    let m = moves(&default);
    assert!(m[..4].iter().all(|&v| v > 0.01), "features move: {m:?}");
    assert!(m[4] < 1e-3, "the bare face is the person's own: {m:?}");
    // The features' moves are in the pixels: re-tracking finds a good part of each (0.38
    // to 0.81 on this clip; the landmarker's shape prior holds back the rest), the bare
    // face's none.
    let found = follow(&default);
    assert!(
        found[..4]
            .iter()
            .all(|f| f.is_some_and(|f| f > 0.25 && f < 1.2))
            && found[4].is_none(),
        "{found:?}"
    );
    assert!(f(&default, "synthesized_beyond") <= f(&default, "tracked_beyond") + 0.01);
    assert!(f(&default, "seam_ring").abs() <= 0.5);
    assert!(f(&default, "flicker_output") <= f(&default, "flicker_input") * 1.1);
    // The bilinear resampling smooths the moved face's finest detail (0.54 of the
    // input's Laplacian energy on this clip), not more.
    let sharpness = f(&default, "sharpness");
    assert!(sharpness > 0.5 && sharpness < 1.0, "sharpness {sharpness}");
    // `--set` goes through the property API: a bad one is an error naming the choices.
    assert_clean_failure(
        &run(&[
            "eval",
            "composition",
            bundle.to_str().unwrap(),
            clip.to_str().unwrap(),
            "--set",
            "strength=5",
        ]),
        "out of range",
    );
    assert_clean_failure(
        &run(&[
            "figures",
            clip.to_str().unwrap(),
            "-o",
            temp("figures").to_str().unwrap(),
            "--frames",
            "1",
            "--set",
            "mouth=imm-20 ! fakesink",
        ]),
        "unknown donor 'imm-20 ! fakesink'",
    );
}
