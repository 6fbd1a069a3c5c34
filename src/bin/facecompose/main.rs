//! `facecompose`: builds, inspects and renders model bundles for the facecompose element,
//! evaluates them, and runs videos through it. One module per group of subcommands; this
//! one parses the command line.

mod bundles;
mod eval;
mod progress;
mod train;
mod video;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

use facecompose::engine::annotation::AnnotationFormat;

use bundles::{inspect, render};
use eval::Eval;
use train::{build, enrol};
use video::{compose, figures};

#[derive(Parser)]
#[command(
    name = "facecompose",
    version,
    about = "Model bundles for the facecompose element"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a bundle from a TOML manifest of annotated images grouped by identity.
    Build {
        manifest: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Stop at the first bad image or annotation instead of skipping it.
        #[arg(long)]
        strict: bool,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// A new bundle with one more identity, trained from plain photos or videos
    /// landmarked by the engine (no annotation needed): a tracked identity and a donor.
    Enrol {
        bundle: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// The new identity's name.
        #[arg(long)]
        name: String,
        /// Image files, globs or video files.
        #[arg(required = true)]
        inputs: Vec<String>,
        /// Only frames A to B (inclusive) of each video.
        #[arg(long, value_parser = parse_range)]
        frames: Option<(u64, u64)>,
        /// Print the report as JSON, with a verdict for every image and frame.
        #[arg(long)]
        json: bool,
    },
    /// Show what a bundle holds.
    Inspect {
        bundle: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Draw each identity's mean shape and texture, and the generic shape modes, as PNGs.
    Render {
        bundle: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Run a video file through the facecompose element into an H.264 MP4 (and a
    /// side-by-side input | output MP4); print frames, tracked fraction and speed.
    Compose {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long)]
        side_by_side: Option<PathBuf>,
        /// An element property, `name=value` (repeatable), e.g. `--set nose=imm-11`.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        properties: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Save frames of a video run through the element as four-panel PNGs: input,
    /// tracked shape, synthesized shape, output.
    Figures {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Frame indices (0-based), comma-separated.
        #[arg(long, value_delimiter = ',', required = true)]
        frames: Vec<u64>,
        /// An element property, `name=value` (repeatable).
        #[arg(long = "set", value_name = "NAME=VALUE")]
        properties: Vec<String>,
    },
    /// Measure a bundle on annotated data.
    Eval {
        #[command(subcommand)]
        what: Eval,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum AnnotationArg {
    Pts,
    Asf,
    Ljson,
    Fgnet68,
}

impl From<AnnotationArg> for AnnotationFormat {
    fn from(a: AnnotationArg) -> Self {
        match a {
            AnnotationArg::Pts => AnnotationFormat::Pts,
            AnnotationArg::Asf => AnnotationFormat::Asf,
            AnnotationArg::Ljson => AnnotationFormat::Ljson,
            AnnotationArg::Fgnet68 => AnnotationFormat::Fgnet68,
        }
    }
}

fn parse_range(s: &str) -> Result<(u64, u64), String> {
    let (a, b) = s.split_once('-').ok_or("expected A-B")?;
    let a: u64 = a
        .trim()
        .parse()
        .map_err(|_| format!("'{a}' is not a frame number"))?;
    let b: u64 = b
        .trim()
        .parse()
        .map_err(|_| format!("'{b}' is not a frame number"))?;
    if a > b {
        return Err(format!("{a}-{b} is an empty range"));
    }
    Ok((a, b))
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Build {
            manifest,
            output,
            strict,
            json,
        } => build(&manifest, &output, strict, json),
        Command::Inspect { bundle, json } => inspect(&bundle, json),
        Command::Enrol {
            bundle,
            output,
            name,
            inputs,
            frames,
            json,
        } => enrol(&bundle, &output, &name, &inputs, frames, json),
        Command::Figures {
            input,
            output,
            frames,
            properties,
        } => figures(&input, &output, &frames, &properties),
        Command::Compose {
            input,
            output,
            side_by_side,
            properties,
            json,
        } => compose(&input, &output, side_by_side.as_deref(), &properties, json),
        Command::Render { bundle, output } => render(&bundle, &output),
        Command::Eval { what } => eval::run(what),
    }
}

fn main() -> ExitCode {
    // Exit quietly when the reader of stdout goes away (`facecompose inspect B | head`),
    // as other command-line tools do, instead of failing a write.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
