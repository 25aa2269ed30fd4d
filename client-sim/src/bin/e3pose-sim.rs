//! `e3pose-sim`: the simulator's command line (preview, dataset, bench, ...).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::time::Instant;

use e3pose_client_sim::cli_security::ClientSecurityArgs;
use e3pose_client_sim::dataset::Family;
use e3pose_client_sim::harmonic::HarmonicPhantom;
use e3pose_client_sim::link::GrpcTarget;
use e3pose_client_sim::{
    ArtifactSpec, BiasField, MotionModel, NavigatorSpec, Phantom, PhantomOptions, RenderOptions,
    SpinHistory, acquire, acquire_navigator, acquire_scene,
    dataset::{DatasetSpec, write_dataset},
    phantom::{AnatomyRange, ContrastMode, LesionKind, LesionSpec},
    preview::{MontageOptions, montage},
    rng::{derive_seed, rng_from_seed},
};
use e3pose_core::{Plane, Pose};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point3;

/// How widely phantom anatomy varies in a dataset.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum AnatomyArg {
    Typical,
    Randomised,
    /// `randomised` with the typical fetus's neck: the neck ablation.
    RandomisedRigidNeck,
}

impl From<AnatomyArg> for AnatomyRange {
    fn from(a: AnatomyArg) -> Self {
        match a {
            AnatomyArg::Typical => AnatomyRange::Typical,
            AnatomyArg::Randomised => AnatomyRange::Randomised,
            AnatomyArg::RandomisedRigidNeck => AnatomyRange::RandomisedRigidNeck,
        }
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "e3pose-sim",
    version,
    about = "Simulated fetal heads, navigators, motion and datasets for e3pose"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write a PNG montage of a phantom (fine) and its navigator.
    Preview {
        #[arg(long, default_value_t = 30.0)]
        ga: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "docs/phantom-preview.png")]
        out: PathBuf,
        /// Navigator voxel size (mm).
        #[arg(long, default_value_t = 6.0)]
        voxel: f64,
        /// Navigator SNR (mean brain signal / noise σ).
        #[arg(long, default_value_t = 15.0)]
        snr: f64,
        /// Add an asymmetric lesion of this diameter (mm).
        #[arg(long)]
        lesion_mm: Option<f64>,
        /// Also write a false-colour tissue map of the head next to OUT.
        #[arg(long)]
        tissues: bool,
        /// `randomised`: a domain-randomised phantom (see `dataset --anatomy`).
        #[arg(long, value_enum, default_value_t = AnatomyArg::Typical)]
        anatomy: AnatomyArg,
        /// Draw tissue intensities at random (per label), not from the T2* table.
        #[arg(long)]
        random_contrast: bool,
    },
    /// Export a training dataset: images/, labels/ (NIfTI), poses.csv, split CSVs.
    Dataset {
        #[arg(long)]
        n: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Fraction of whole-uterus 3 mm research volumes (the rest are 4–6 mm navigators).
        #[arg(long, default_value_t = 0.3)]
        research_fraction: f64,
        #[arg(long, default_value_t = 0.1)]
        val_fraction: f64,
        #[arg(long, default_value_t = 0.1)]
        test_fraction: f64,
        #[arg(long, default_value_t = 18.0)]
        ga_min: f64,
        #[arg(long, default_value_t = 38.0)]
        ga_max: f64,
        /// Fraction of phantoms with fully random tissue intensities.
        #[arg(long, default_value_t = 0.1)]
        random_contrast_fraction: f64,
        /// Fraction of phantoms with an asymmetric lesion.
        #[arg(long, default_value_t = 0.0)]
        lesion_fraction: f64,
        /// `randomised`: domain randomisation of anatomy (shape, face, neck, limbs,
        /// cord, deformation) and of every navigator artefact's range.
        #[arg(long, value_enum, default_value_t = AnatomyArg::Typical)]
        anatomy: AnatomyArg,
        /// Smallest navigator voxel size (mm); navigators draw uniformly in [min, max].
        #[arg(long, default_value_t = 4.0)]
        navigator_voxel_min: f64,
        /// Largest navigator voxel size (mm).
        #[arg(long, default_value_t = 6.0)]
        navigator_voxel_max: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Phantom family: procedural (the training family, the default) or
        /// harmonic (built independently, never trained on: the cross-family
        /// test set). The layout is the same; dataset.json records the family.
        #[arg(long, default_value = "procedural")]
        family: Family,
    },
    /// Time phantom sampling, a 6 mm navigator and a 3 mm research volume (median of runs).
    Bench {
        #[arg(long, default_value_t = 9)]
        runs: usize,
        #[arg(long, default_value_t = 30.0)]
        ga: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Write one navigator (image, labels) and print its true pose.
    Navigator {
        #[arg(long, default_value_t = 30.0)]
        ga: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 6.0)]
        voxel: f64,
        #[arg(long, default_value_t = 15.0)]
        snr: f64,
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        labels: Option<PathBuf>,
        /// Add an asymmetric lesion of this diameter (mm).
        #[arg(long)]
        lesion_mm: Option<f64>,
    },
    /// A closed-loop interleaved acquisition against a pose server: per slice
    /// the pose error, the acquired slice's obliqueness and offset against the
    /// true target, the latency and the status, with a motion-blind baseline.
    Scan {
        /// The server's gRPC address (host:port or http://host:port): the
        /// link for grpc, the planning session for erti and for mrd with
        /// --bridge-plan session.
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        /// Wire protocol: grpc (native), erti (images + "ping"), mrd (FIRE).
        #[arg(long, default_value = "grpc")]
        protocol: e3pose_client_sim::link::Protocol,
        #[command(flatten)]
        bridge: BridgeArgs,
        #[command(flatten)]
        scan: ScanArgs,
        #[command(flatten)]
        security: ClientSecurityArgs,
    },
    /// The slice-prescription simulation study: N closed-loop stacks on test
    /// phantoms across GA, E(3)-Pose against motion-blind prescriptions
    /// (coverage gap, obliqueness, coverage irregularity, slice offset),
    /// with a paired Wilcoxon test per metric. Writes study.json, study.md
    /// and PNGs to --out.
    Study {
        /// The server's gRPC address (host:port or http://host:port).
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        study: StudyArgs,
        #[command(flatten)]
        security: ClientSecurityArgs,
    },
    /// Two study.json files of the same stacks under two conditions (e.g.
    /// without and with --inject-flips): per arm and metric, the paired
    /// Wilcoxon test of B against A, and of each tracked arm's change
    /// against raw's change. Prints a markdown table (and writes it to --out).
    StudyCompare {
        /// The reference condition's study.json.
        #[arg(long)]
        a: PathBuf,
        /// The other condition's study.json (same stacks: same seeds).
        #[arg(long)]
        b: PathBuf,
        /// Names of the two conditions in the table.
        #[arg(long, default_value = "A")]
        a_name: String,
        #[arg(long, default_value = "B")]
        b_name: String,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Many concurrent simulated scanners at TR cadence: latency percentiles,
    /// throughput, statuses, and exactly one reply per request.
    Soak {
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        /// Only grpc (scan drives the bridges).
        #[arg(long, default_value = "grpc")]
        protocol: e3pose_client_sim::link::Protocol,
        /// Simulated scanners (sessions) in all.
        #[arg(long, default_value_t = 4)]
        sessions: usize,
        /// Sessions running at once (default: all of them).
        #[arg(long)]
        concurrency: Option<usize>,
        /// How long each session scans, e.g. 30s, 10m.
        #[arg(long, default_value = "30s", value_parser = parse_seconds)]
        duration: f64,
        /// Navigator cadence, e.g. 3s.
        #[arg(long, default_value = "3s", value_parser = parse_seconds)]
        tr: f64,
        /// Distinct simulated navigators cycled through.
        #[arg(long, default_value_t = 6)]
        pool: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds to wait for one reply before counting it lost.
        #[arg(long, default_value_t = 30.0)]
        reply_timeout: f64,
        /// Ask the server not to record the soak sessions.
        #[arg(long)]
        no_record: bool,
        /// Writes soak.json and latency.png here.
        #[arg(long, default_value = "out/soak")]
        out: PathBuf,
        #[command(flatten)]
        security: ClientSecurityArgs,
    },
    /// Simulate a head motion trajectory (one pose per TR) and write it as CSV.
    Motion {
        #[arg(long, default_value_t = 100)]
        n: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// still, default or active
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long, default_value_t = 3.0)]
        tr: f64,
        /// Start pose from this phantom's rest pose (GA 30, this seed).
        #[arg(long, default_value_t = 1)]
        phantom_seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a PNG montage of a harmonic-family phantom (fine head-frame
    /// planes, with and without labels) and its navigator.
    HarmonicPreview {
        #[arg(long, default_value_t = 30.0)]
        ga: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "docs/harmonic-preview.png")]
        out: PathBuf,
        /// Navigator voxel size (mm).
        #[arg(long, default_value_t = 6.0)]
        voxel: f64,
        /// Navigator SNR (mean brain signal / noise σ).
        #[arg(long, default_value_t = 15.0)]
        snr: f64,
    },
    /// PNGs of a dataset's frames: the three voxel planes through the head
    /// origin, brain (red) and eye (green) labels, e_y (yellow) and e_z (cyan).
    Slices {
        /// A dataset directory (images/, labels/, poses.csv).
        #[arg(long)]
        data: PathBuf,
        /// Frame ids (comma separated); default: the first --count frames.
        #[arg(long, value_delimiter = ',')]
        frames: Vec<String>,
        #[arg(long, default_value_t = 4)]
        count: usize,
        /// Pixels per voxel.
        #[arg(long, default_value_t = 6)]
        zoom: usize,
        /// Output directory (one <frame_id>.png each).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Where the scanner bridges listen, and how a bridge session gets its plan.
#[derive(clap::Args, Debug)]
struct BridgeArgs {
    /// ERTI image port (the ICE "vsend" target).
    #[arg(long, default_value = "127.0.0.1:15000")]
    erti_images: String,
    /// ERTI transform port (the sequence's "ping").
    #[arg(long, default_value = "127.0.0.1:15001")]
    erti_transforms: String,
    /// Send ERTI images as mosaics (else plain).
    #[arg(long)]
    erti_mosaic: bool,
    /// Send ERTI images without the 8-byte pre-header.
    #[arg(long)]
    erti_no_pre_header: bool,
    /// MRD port (FIRE).
    #[arg(long, default_value = "127.0.0.1:9002")]
    mrd: String,
    /// Where a bridge session's stack plan comes from: "session" (a gRPC
    /// StartSession on --server that the bridge claims; the server's
    /// section needs plan = "session") or "config" (the server's
    /// [mrd.stack], which must equal this scan's plan). Default: session
    /// for erti (the only choice), config for mrd.
    #[arg(long)]
    bridge_plan: Option<String>,
}

/// The simulated stack of `scan` (shared with `e3pose demo`).
#[derive(clap::Args, Debug)]
struct ScanArgs {
    /// Slices in the stack (one navigator each).
    #[arg(long, default_value_t = 12)]
    slices: usize,
    /// Stacks to run (seeds SEED, SEED+1, ...), summarised together.
    #[arg(long, default_value_t = 1)]
    stacks: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 30.0)]
    ga: f64,
    /// sagittal, coronal or axial (head frame).
    #[arg(long, default_value = "axial")]
    orientation: e3pose_core::geometry::Orientation,
    #[arg(long, default_value_t = 3.0)]
    thickness: f64,
    #[arg(long, default_value_t = 3.5)]
    spacing: f64,
    /// Head motion: still, default or active.
    #[arg(long, default_value = "active")]
    motion: String,
    /// Navigator cadence, e.g. 3s.
    #[arg(long, default_value = "3s", value_parser = parse_seconds)]
    tr: f64,
    /// Navigator → slice acquisition delay, e.g. 1s.
    #[arg(long, default_value = "1s", value_parser = parse_seconds)]
    slice_delay: f64,
    /// Send each navigator as soon as the last reply is in, not at TR pace.
    #[arg(long)]
    fast: bool,
    /// Ask the server not to record the session.
    #[arg(long)]
    no_record: bool,
    /// Writes scan.json and trajectory.png here.
    #[arg(long, default_value = "out/scan")]
    out: PathBuf,
}

impl ScanArgs {
    fn config(&self) -> Result<e3pose_client_sim::scan::ScanConfig> {
        let mut motion = match self.motion.as_str() {
            "still" => MotionModel::still(),
            "default" => MotionModel::default(),
            "active" => MotionModel::active(),
            other => anyhow::bail!("unknown motion model {other:?} (still, default, active)"),
        };
        motion.tr_s = self.tr;
        Ok(e3pose_client_sim::scan::ScanConfig {
            ga_weeks: self.ga,
            seed: self.seed,
            slices: self.slices,
            orientation: self.orientation,
            thickness_mm: self.thickness,
            spacing_mm: self.spacing,
            motion,
            slice_delay_s: self.slice_delay,
            pace: if self.fast {
                e3pose_client_sim::scan::Pace::Fast
            } else {
                e3pose_client_sim::scan::Pace::Scanner
            },
            record: if self.no_record { Some(false) } else { None },
            ..Default::default()
        })
    }
}

/// The study's flags (see `e3pose_client_sim::study::StudyConfig`).
#[derive(clap::Args, Debug)]
struct StudyArgs {
    /// Stacks (sagittal, coronal, axial in turn).
    #[arg(long, default_value_t = 60)]
    stacks: usize,
    /// Stack n uses seed SEED + n (default: test seeds, never used for training).
    #[arg(long, default_value_t = 700_000)]
    seed: u64,
    /// Gestational ages spread evenly from --ga-min to --ga-max (weeks).
    #[arg(long, default_value_t = 20.0)]
    ga_min: f64,
    #[arg(long, default_value_t = 38.0)]
    ga_max: f64,
    /// Head motion: still, default or active.
    #[arg(long, default_value = "default")]
    motion: String,
    /// Navigator cadence, e.g. 3s.
    #[arg(long, default_value = "3s", value_parser = parse_seconds)]
    tr: f64,
    /// Navigator → slice acquisition delay, e.g. 1s.
    #[arg(long, default_value = "1s", value_parser = parse_seconds)]
    slice_delay: f64,
    /// Square in-plane FOV of each slice (mm, 1 mm pixels).
    #[arg(long, default_value_t = 256.0)]
    fov: f64,
    /// Wait one TR of wall-clock time per navigator (default: as fast as replies come).
    #[arg(long)]
    scanner_pace: bool,
    /// Ask the server not to record the sessions.
    #[arg(long)]
    no_record: bool,
    /// Fewest slices per stack (slice counts are sized to the brain, then
    /// clamped; default 23, or --max-slices when that is smaller).
    #[arg(long)]
    min_slices: Option<usize>,
    /// Most slices per stack.
    #[arg(long, default_value_t = 40)]
    max_slices: usize,
    /// Tracking arms, each run on every stack, comma-separated from
    /// default (no option sent: the server's configuration decides), raw,
    /// tracked, predicted; e.g. raw,tracked,predicted. The first arm fills
    /// the single-arm table.
    #[arg(long, default_value = "default", value_delimiter = ',')]
    arms: Vec<e3pose_client_sim::study::Arm>,
    /// Per-navigator probability of sending the navigator with its affine
    /// turned by 180° about its FOV centre (an injected outlier; seeded).
    #[arg(long, default_value_t = 0.0)]
    inject_flips: f64,
    /// After each stack, re-acquire this many slices by three rules (the
    /// server's re-acquisition list, random, worst motion) and compare the
    /// coverage gaps (0: no re-acquisition).
    #[arg(long, default_value_t = 0)]
    reacquire: usize,
    /// Run nothing: rebuild study.json, study.md and the obliqueness scatter
    /// (no coverage maps) from a study's stacks.partial.jsonl, with the
    /// other flags as that study was run.
    #[arg(long)]
    from_partial: Option<PathBuf>,
    #[arg(long, default_value = "out/study")]
    out: PathBuf,
}

fn motion_model(name: &str, tr: f64) -> Result<MotionModel> {
    let mut motion = match name {
        "still" => MotionModel::still(),
        "default" => MotionModel::default(),
        "active" => MotionModel::active(),
        other => anyhow::bail!("unknown motion model {other:?} (still, default, active)"),
    };
    motion.tr_s = tr;
    Ok(motion)
}

fn study(server: &GrpcTarget, args: &StudyArgs) -> Result<()> {
    use e3pose_client_sim::link::GrpcLink;
    use e3pose_client_sim::scan::Pace;
    use e3pose_client_sim::study::{StudyConfig, StudyProgress, run_slice_study_with};
    use e3pose_client_sim::study_chart::{
        coverage_map_png, obliqueness_scatter_png, reacquisition_png,
    };
    let config = StudyConfig {
        stacks: args.stacks,
        base_seed: args.seed,
        ga_min_weeks: args.ga_min,
        ga_max_weeks: args.ga_max,
        fov_mm: args.fov,
        motion: motion_model(&args.motion, args.tr)?,
        slice_delay_s: args.slice_delay,
        pace: if args.scanner_pace {
            Pace::Scanner
        } else {
            Pace::Fast
        },
        record: if args.no_record { Some(false) } else { None },
        min_slices: args
            .min_slices
            .unwrap_or(StudyConfig::default().min_slices.min(args.max_slices)),
        max_slices: args.max_slices,
        arms: args.arms.clone(),
        inject_flips: args.inject_flips,
        reacquire: args.reacquire,
        ..Default::default()
    };
    config.validate()?;
    anyhow::ensure!(
        args.slice_delay < args.tr,
        "--slice-delay must be shorter than --tr"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if let Some(partial) = &args.from_partial {
        let text = std::fs::read_to_string(partial)
            .with_context(|| format!("reading {}", partial.display()))?;
        let stacks = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(serde_json::from_str)
            .collect::<Result<Vec<e3pose_client_sim::study::StackResult>, _>>()
            .with_context(|| format!("parsing {}", partial.display()))?;
        let report = e3pose_client_sim::study::report_from_stacks(&config, stacks)?;
        let text = write_study_report(&args.out, &report)?;
        let scatter = args.out.join("obliqueness_vs_ga.png");
        obliqueness_scatter_png(&report.stacks)?.write_png(&scatter)?;
        if let Some(png) = reacquisition_png(&report.stacks)? {
            png.write_png(&args.out.join("reacquisition.png"))?;
        }
        use std::io::Write as _;
        write!(std::io::stdout(), "{text}")?;
        return Ok(());
    }
    let bar = ProgressBar::new(config.stacks as u64).with_style(
        ProgressStyle::with_template("{elapsed_precise} {bar:30} {pos}/{len} stacks  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let timeout = std::time::Duration::from_secs(60);
    // Each scored stack is appended here at once, so a study cut short
    // still leaves its finished stacks.
    let partial = args.out.join("stacks.partial.jsonl");
    let mut partial_file = std::fs::File::create(&partial)
        .with_context(|| format!("creating {}", partial.display()))?;
    let report = runtime()?.block_on(async {
        let mut slices_done = 0usize;
        let mut stack_slices = 0usize;
        let mut arm_name = "";
        run_slice_study_with(
            |_| GrpcLink::connect(server, timeout),
            &config,
            |p| match p {
                StudyProgress::Stack { index, slices } => {
                    if index > 0 {
                        bar.inc(1);
                    }
                    slices_done = 0;
                    stack_slices = slices;
                    bar.set_message(format!("stack {index}: brain grid, {slices} slices"));
                }
                StudyProgress::Arm { index, arm } => {
                    slices_done = 0;
                    arm_name = arm.name();
                    bar.set_message(format!("stack {index}: {arm_name}"));
                }
                StudyProgress::Slice => {
                    slices_done += 1;
                    bar.set_message(format!("{arm_name} slice {slices_done}/{stack_slices}"));
                }
            },
            |stack| {
                use std::io::Write as _;
                // Best effort: the full report is written at the end anyway.
                if let Ok(line) = serde_json::to_string(stack) {
                    let _ = writeln!(partial_file, "{line}");
                    let _ = partial_file.flush();
                }
            },
        )
        .await
    })?;
    bar.finish_and_clear();
    let extra: usize = report.stacks.iter().map(|s| s.extra_replies).sum();
    let text = write_study_report(&args.out, &report)?;
    let mut pngs = Vec::new();
    for map in &report.maps {
        let path = args.out.join(format!("coverage_stack{}.png", map.stack));
        coverage_map_png(map, &report.stacks[map.stack])?.write_png(&path)?;
        pngs.push(path);
    }
    let scatter = args.out.join("obliqueness_vs_ga.png");
    obliqueness_scatter_png(&report.stacks)?.write_png(&scatter)?;
    pngs.push(scatter);
    if let Some(png) = reacquisition_png(&report.stacks)? {
        let path = args.out.join("reacquisition.png");
        png.write_png(&path)?;
        pngs.push(path);
    }
    use std::io::Write as _;
    let mut stdout = std::io::stdout();
    write!(stdout, "{text}")?;
    writeln!(
        stdout,
        "{} stacks in {:.1} s; wrote {}, {} and {}",
        report.stacks.len(),
        started.elapsed().as_secs_f64(),
        args.out.join("study.json").display(),
        args.out.join("study.md").display(),
        pngs.iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    )?;
    anyhow::ensure!(
        extra == 0,
        "the server sent {extra} replies beyond one per navigator"
    );
    Ok(())
}

/// See `Command::StudyCompare`.
/// Writes `study.json` and `study.md` into `out`; returns the markdown.
fn write_study_report(
    out: &std::path::Path,
    report: &e3pose_client_sim::study::StudyReport,
) -> Result<String> {
    let json = out.join("study.json");
    std::fs::write(&json, serde_json::to_string_pretty(report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = out.join("study.md");
    let text = e3pose_client_sim::study::markdown(report);
    std::fs::write(&md, &text).with_context(|| format!("writing {}", md.display()))?;
    Ok(text)
}

fn study_compare(
    a: &std::path::Path,
    b: &std::path::Path,
    a_name: &str,
    b_name: &str,
    out: Option<&std::path::Path>,
) -> Result<()> {
    use e3pose_client_sim::stats::{WilcoxonMethod, mean_sd, wilcoxon_signed_rank};
    let read = |p: &std::path::Path| -> Result<serde_json::Value> {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    };
    let (ja, jb) = (read(a)?, read(b)?);
    let stacks = |j: &serde_json::Value| -> Vec<serde_json::Value> {
        j["stacks"].as_array().cloned().unwrap_or_default()
    };
    let (sa, sb) = (stacks(&ja), stacks(&jb));
    // Pair by stack index; the seeds must agree (the same phantom and trajectory).
    let mut pairs = Vec::new();
    for x in &sa {
        if let Some(y) = sb.iter().find(|y| y["index"] == x["index"]) {
            anyhow::ensure!(
                x["seed"] == y["seed"],
                "stack {} has seed {} in A and {} in B",
                x["index"],
                x["seed"],
                y["seed"]
            );
            pairs.push((x.clone(), y.clone()));
        }
    }
    let arm_names = |j: &serde_json::Value| -> Vec<String> {
        j["definitions"]["arms"]
            .as_array()
            .map(|v| {
                v.iter()
                    .filter_map(|s| s.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    };
    let arms: Vec<String> = arm_names(&ja)
        .into_iter()
        .filter(|n| arm_names(&jb).contains(n))
        .collect();
    let metrics = [
        ("coverage gap", "fraction", "coverage_gap"),
        ("obliqueness", "deg", "obliqueness_deg"),
        ("coverage irregularity KL", "nats", "irregularity_kl"),
        ("slice offset", "mm", "offset_mm"),
    ];
    let value = |stack: &serde_json::Value, arm: &str, key: &str| -> Option<f64> {
        stack["arms"].as_array()?.iter().find(|r| r["arm"] == arm)?["e3pose"][key]
            .as_f64()
            .filter(|v| v.is_finite())
    };
    let sig = |v: f64| {
        if v == 0.0 || !v.is_finite() {
            format!("{v}")
        } else {
            let mag = v.abs().log10().floor() as i32;
            if !(-4..6).contains(&mag) {
                format!("{v:.3e}")
            } else {
                format!("{v:.*}", (3 - mag).max(0) as usize)
            }
        }
    };
    let ms =
        |v: &[f64]| mean_sd(v).map_or("–".into(), |(m, s)| format!("{} ± {}", sig(m), sig(s)));
    let test = |x: &[f64], y: &[f64]| -> Result<String> {
        if x.is_empty() {
            return Ok("–".into());
        }
        let w = wilcoxon_signed_rank(x, y)?;
        Ok(format!(
            "{} ({})",
            sig(w.p_value),
            match w.method {
                WilcoxonMethod::Exact => "exact",
                WilcoxonMethod::Normal => "normal approx.",
            }
        ))
    };
    let mut text = format!(
        "# {b_name} against {a_name}, paired by stack\n\n{} stacks in both ({}: {}, {}: {}). \
         Δ = mean of ({b_name} − {a_name}) per stack.\n\n\
         | metric | arm | {a_name} mean ± sd | {b_name} mean ± sd | Δ | Wilcoxon p | n |\n\
         |---|---|---|---|---|---|---|\n",
        pairs.len(),
        a_name,
        a.display(),
        b_name,
        b.display()
    );
    let mut changes = Vec::new();
    for (metric, unit, key) in metrics {
        for arm in &arms {
            let (x, y): (Vec<f64>, Vec<f64>) = pairs
                .iter()
                .filter_map(|(p, q)| Some((value(p, arm, key)?, value(q, arm, key)?)))
                .unzip();
            let d: Vec<f64> = y.iter().zip(&x).map(|(q, p)| q - p).collect();
            text.push_str(&format!(
                "| {metric} ({unit}) | {arm} | {} | {} | {} | {} | {} |\n",
                ms(&x),
                ms(&y),
                mean_sd(&d).map_or("–".into(), |m| sig(m.0)),
                test(&y, &x)?,
                x.len()
            ));
        }
        // Each tracked arm's change against raw's change, on the same stacks.
        if arms.iter().any(|a| a == "raw") {
            for arm in arms.iter().filter(|a| *a != "raw") {
                let (dt, dr): (Vec<f64>, Vec<f64>) = pairs
                    .iter()
                    .filter_map(|(p, q)| {
                        Some((
                            value(q, arm, key)? - value(p, arm, key)?,
                            value(q, "raw", key)? - value(p, "raw", key)?,
                        ))
                    })
                    .unzip();
                changes.push(format!(
                    "| {metric} ({unit}) | {arm} | {} | {} | {} | {} |\n",
                    ms(&dt),
                    ms(&dr),
                    test(&dt, &dr)?,
                    dt.len()
                ));
            }
        }
    }
    if !changes.is_empty() {
        text.push_str(&format!(
            "\nChange from {a_name} to {b_name} ({b_name} − {a_name}) of each tracked arm \
             against raw's change, paired by stack:\n\n\
             | metric | arm | arm's change mean ± sd | raw's change mean ± sd | Wilcoxon p | n |\n\
             |---|---|---|---|---|---|\n"
        ));
        for c in changes {
            text.push_str(&c);
        }
    }
    use std::io::Write as _;
    write!(std::io::stdout(), "{text}")?;
    if let Some(path) = out {
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// "3s", "500ms", "10m", "1h" or plain seconds.
fn parse_seconds(s: &str) -> Result<f64, String> {
    let s = s.trim();
    let (num, scale) = if let Some(n) = s.strip_suffix("ms") {
        (n, 1e-3)
    } else if let Some(n) = s.strip_suffix('s') {
        (n, 1.0)
    } else if let Some(n) = s.strip_suffix('m') {
        (n, 60.0)
    } else if let Some(n) = s.strip_suffix('h') {
        (n, 3600.0)
    } else {
        (s, 1.0)
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a duration (e.g. 3s, 500ms, 10m)"))?;
    if v.is_finite() && v > 0.0 {
        Ok(v * scale)
    } else {
        Err(format!("{s:?}: a duration must be positive"))
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn scan(
    server: &GrpcTarget,
    protocol: e3pose_client_sim::link::Protocol,
    bridge: &BridgeArgs,
    args: &ScanArgs,
) -> Result<()> {
    use e3pose_client_sim::bridge_link::{BridgePlan, ErtiLink, ErtiLinkOptions, MrdLink};
    use e3pose_client_sim::link::{GrpcLink, Protocol};
    use e3pose_client_sim::scan::run_study;
    let config = args.config()?;
    let timeout = std::time::Duration::from_secs(60);
    let plan = match (protocol, bridge.bridge_plan.as_deref()) {
        (Protocol::Grpc, None) => None,
        (Protocol::Grpc, Some(_)) => anyhow::bail!("--bridge-plan is for --protocol erti or mrd"),
        (Protocol::Erti, None | Some("session")) => Some(BridgePlan::Session(server.clone())),
        (Protocol::Erti, Some("config")) => anyhow::bail!(
            "ERTI carries no stack plan and no session end, so the simulator cannot score \
             its prescriptions against a plan it did not send: run the server with \
             [erti] plan = \"session\" and let this scan start the session on --server"
        ),
        (Protocol::Mrd, None | Some("config")) => Some(BridgePlan::Config),
        (Protocol::Mrd, Some("session")) => Some(BridgePlan::Session(server.clone())),
        (_, Some(other)) => anyhow::bail!("--bridge-plan {other:?}: session or config"),
    };
    let out_dir = Some(args.out.as_path());
    let study = runtime()?.block_on(async {
        let mut stdout = std::io::stdout();
        match (protocol, plan) {
            (Protocol::Erti, _) => {
                let options = ErtiLinkOptions {
                    wire: e3pose_client_sim::bridge_client::erti::ErtiOptions {
                        pre_header: !bridge.erti_no_pre_header,
                        mosaic: bridge.erti_mosaic,
                    },
                    timeout,
                    ..Default::default()
                };
                let connect = || {
                    ErtiLink::connect(
                        &bridge.erti_images,
                        &bridge.erti_transforms,
                        server,
                        options,
                    )
                };
                run_study(connect, &config, args.stacks, &mut stdout, out_dir).await
            }
            (Protocol::Mrd, Some(plan)) => {
                let connect = || MrdLink::connect(&bridge.mrd, plan.clone(), timeout);
                run_study(connect, &config, args.stacks, &mut stdout, out_dir).await
            }
            _ => {
                let connect = || GrpcLink::connect(server, timeout);
                run_study(connect, &config, args.stacks, &mut stdout, out_dir).await
            }
        }
    })?;
    let extra: usize = study.stacks.iter().map(|s| s.extra_replies).sum();
    anyhow::ensure!(
        extra == 0,
        "the server sent {extra} replies beyond one per navigator"
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn soak(
    server: &GrpcTarget,
    sessions: usize,
    concurrency: Option<usize>,
    duration: f64,
    tr: f64,
    pool: usize,
    seed: u64,
    reply_timeout: f64,
    no_record: bool,
    out: &std::path::Path,
) -> Result<bool> {
    use e3pose_client_sim::soak::{SoakConfig, SoakError, navigator_pool, report_text, run_soak};
    use std::sync::Arc;
    let config = SoakConfig {
        sessions,
        concurrency: concurrency.unwrap_or(sessions),
        duration: std::time::Duration::from_secs_f64(duration),
        tr_s: tr,
        record: if no_record { Some(false) } else { None },
    };
    config.validate()?;
    anyhow::ensure!(pool >= 1, "--pool must be at least 1");
    let bar = ProgressBar::new(pool as u64).with_style(
        ProgressStyle::with_template("{msg} {bar:30} {pos}/{len}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("simulating navigators");
    let navigators = navigator_pool(pool, seed, 6.0, |n| bar.set_position(n as u64))?;
    bar.finish_and_clear();
    let expected = (config.sessions * config.slices_per_session()) as u64;
    let bar = ProgressBar::new(expected).with_style(
        ProgressStyle::with_template("{elapsed_precise} {bar:30} {pos}/{len} replies  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = bar.clone();
    let on_reply: e3pose_client_sim::soak::OnReply = Arc::new(move |_, ms| {
        progress.inc(1);
        progress.set_message(format!("last {ms:.0} ms"));
    });
    let timeout = std::time::Duration::from_secs_f64(reply_timeout);
    let server = server.clone();
    let outcome = runtime()?.block_on(run_soak(
        move || {
            let server = server.clone();
            async move { e3pose_client_sim::link::GrpcLink::connect(server, timeout).await }
        },
        &config,
        Arc::new(navigators),
        on_reply,
    ));
    bar.finish_and_clear();
    // Sessions on different models: keep the report (it names each
    // session's model), then fail.
    let (report, mixed) = match outcome {
        Ok(report) => (report, None),
        Err(e) => {
            let message = e.to_string();
            match e {
                SoakError::MixedModels { report, .. } => (*report, Some(message)),
                other => return Err(other.into()),
            }
        }
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let json = out.join("soak.json");
    std::fs::write(&json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let png = out.join("latency.png");
    e3pose_client_sim::chart::histogram(
        &report.latencies_ms,
        "replies",
        60,
        Some((e3pose_client_sim::soak::BUDGET_MS, "1 s budget")),
        &format!(
            "Round-trip latency of every reply, {} sessions at TR {} s",
            report.sessions, report.tr_s
        ),
        "round-trip latency (ms)",
    )?
    .write_png(&png)?;
    use std::io::Write;
    let mut stdout = std::io::stdout();
    write!(stdout, "{}", report_text(&report))?;
    writeln!(stdout, "wrote {} and {}", json.display(), png.display())?;
    if let Some(message) = mixed {
        anyhow::bail!("{message}; {} names each session's model", json.display());
    }
    Ok(report.passed())
}

/// CPU time (user + system, all threads) of this process in seconds, from
/// /proc (Linux; 100 Hz ticks assumed, the kernel's USER_HZ), if readable.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // fields after the parenthesised command name; utime and stime are the 14th and 15th
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn median_ms(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    let med = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (med * 1e3, v[0] * 1e3, v[n - 1] * 1e3)
}

fn navigator_artifacts(
    grid: &e3pose_core::Grid,
    pose: &Pose,
    snr: f64,
    seed: u64,
) -> Result<ArtifactSpec> {
    let mut rng = rng_from_seed(derive_seed(seed, 1, 0));
    let prev = Plane::new(Pose::new(
        pose.rotation,
        pose.translation + pose.rotation * nalgebra::Vector3::new(0.0, 0.0, 8.0),
    ));
    Ok(ArtifactSpec {
        snr: Some(snr),
        bias: Some(BiasField::random_for_grid(&mut rng, grid, 0.3)?),
        spin_history: Some(SpinHistory::new(prev, 3.0, 1.0, 4.0)?),
        ..ArtifactSpec::none()
    })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Scan {
            server,
            protocol,
            bridge,
            scan: args,
            security,
        } => scan(&security.target(&server)?, protocol, &bridge, &args)?,
        Command::Study {
            server,
            study: args,
            security,
        } => study(&security.target(&server)?, &args)?,
        Command::StudyCompare {
            a,
            b,
            a_name,
            b_name,
            out,
        } => study_compare(&a, &b, &a_name, &b_name, out.as_deref())?,
        Command::Soak {
            server,
            protocol,
            sessions,
            concurrency,
            duration,
            tr,
            pool,
            seed,
            reply_timeout,
            no_record,
            out,
            security,
        } => {
            anyhow::ensure!(
                protocol == e3pose_client_sim::link::Protocol::Grpc,
                "soak drives gRPC only, not --protocol {} (scan drives the bridges; \
                 an ERTI server has one transform port, so one scanner at a time)",
                protocol.name()
            );
            let passed = soak(
                &security.target(&server)?,
                sessions,
                concurrency,
                duration,
                tr,
                pool,
                seed,
                reply_timeout,
                no_record,
                &out,
            )?;
            if !passed {
                std::process::exit(1);
            }
        }
        Command::Preview {
            ga,
            seed,
            out,
            voxel,
            snr,
            lesion_mm,
            tissues,
            anatomy,
            random_contrast,
        } => {
            let options = PhantomOptions {
                anatomy: anatomy.into(),
                contrast: if random_contrast {
                    ContrastMode::Randomized
                } else {
                    ContrastMode::T2Star
                },
                lesion: lesion_mm.map(|d| LesionSpec {
                    diameter_mm: d,
                    kind: LesionKind::Cyst,
                    side: None,
                    beyond_hemisphere: false,
                }),
                ..PhantomOptions::default()
            };
            let phantom = Phantom::sample_with(ga, seed, &options)?;
            let pose = phantom.rest_pose();
            let spec = NavigatorSpec::new(Point3::from(pose.translation)).with_voxel_mm(voxel);
            let grid = spec.grid()?;
            let artifacts = navigator_artifacts(&grid, &pose, snr, seed)?;
            let nav = acquire_navigator(&phantom, &pose, &spec, &artifacts, seed)?;
            let img = montage(&phantom, &nav, &MontageOptions::default())?;
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            img.write_png(&out)?;
            if tissues {
                let t = e3pose_client_sim::preview::tissue_map(&phantom, &pose, 200.0, 0.5, 4.0)?;
                let p = out.with_extension("tissues.png");
                t.write_png(&p)?;
                eprintln!("wrote {}", p.display());
            }
            eprintln!("wrote {} ({}x{})", out.display(), img.width, img.height);
        }
        Command::Dataset {
            n,
            out,
            seed,
            research_fraction,
            val_fraction,
            test_fraction,
            ga_min,
            ga_max,
            random_contrast_fraction,
            lesion_fraction,
            anatomy,
            navigator_voxel_min,
            navigator_voxel_max,
            threads,
            family,
        } => {
            if let Some(t) = threads {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build_global()
                    .context("configuring threads")?;
            }
            let spec = DatasetSpec {
                n,
                seed,
                research_fraction,
                val_fraction,
                test_fraction,
                ga_range: (ga_min, ga_max),
                random_contrast_fraction,
                lesion_fraction,
                anatomy: anatomy.into(),
                navigator_voxel_mm: (navigator_voxel_min, navigator_voxel_max),
                family,
                ..DatasetSpec::default()
            };
            spec.validate()?;
            let bar = ProgressBar::new(n as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:40}] {pos}/{len} volumes ({per_sec}, eta {eta})",
                )
                .context("progress template")?
                .progress_chars("=> "),
            );
            let start = Instant::now();
            let records = write_dataset(&spec, &out, &|| bar.inc(1))?;
            bar.finish();
            let research = records
                .iter()
                .filter(|r| r.kind == e3pose_client_sim::dataset::VolumeKind::Research)
                .count();
            eprintln!(
                "wrote {} volumes ({} research, {} navigators) to {} in {:.1} s",
                records.len(),
                research,
                records.len() - research,
                out.display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Bench { runs, ga, threads } => {
            if let Some(t) = threads {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build_global()
                    .context("configuring threads")?;
            }
            let runs = runs.max(1);
            let mut t_phantom = Vec::new();
            let mut t_nav = Vec::new();
            let mut t_research = Vec::new();
            let mut cpu = [0.0f64; 3];
            let mut dims = ([0; 3], [0; 3]);
            let cpu_now = || cpu_seconds().unwrap_or(f64::NAN);
            for r in 0..runs {
                let seed = 1000 + r as u64;
                let (t0, c0) = (Instant::now(), cpu_now());
                let phantom = Phantom::sample(ga, seed)?;
                t_phantom.push(t0.elapsed().as_secs_f64());
                cpu[0] += cpu_now() - c0;
                let pose = phantom.rest_pose();
                let spec = NavigatorSpec::new(Point3::from(pose.translation));
                let grid = spec.grid()?;
                let artifacts = navigator_artifacts(&grid, &pose, 15.0, seed)?;
                let (t0, c0) = (Instant::now(), cpu_now());
                let nav = acquire_navigator(&phantom, &pose, &spec, &artifacts, seed)?;
                t_nav.push(t0.elapsed().as_secs_f64());
                cpu[1] += cpu_now() - c0;
                dims.0 = nav.volume.dims();
                let research = NavigatorSpec::new(phantom.uterus_centre())
                    .with_size_mm([324.0, 324.0, 240.0])
                    .with_voxel_mm(3.0);
                let (t0, c0) = (Instant::now(), cpu_now());
                let vol = acquire(
                    &phantom,
                    &pose,
                    &research.grid()?,
                    &ArtifactSpec {
                        snr: Some(40.0),
                        ..ArtifactSpec::none()
                    },
                    &RenderOptions::default(),
                    seed,
                )?;
                t_research.push(t0.elapsed().as_secs_f64());
                cpu[2] += cpu_now() - c0;
                dims.1 = vol.volume.dims();
            }
            let threads = rayon::current_num_threads();
            let report = |name: &str, v: Vec<f64>, cpu_s: f64| {
                let (med, lo, hi) = median_ms(v);
                eprintln!(
                    "{name:<48} median {med:8.1} ms   (min {lo:.1}, max {hi:.1}, {runs} runs; CPU {:.1} ms each)",
                    cpu_s * 1e3 / runs as f64
                );
            };
            let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
            let load = load.split_whitespace().next().unwrap_or("?");
            eprintln!(
                "e3pose-sim bench: GA {ga} weeks, {threads} threads, default PSF (box 3x3x3 near the head, 2x2x2 elsewhere, adaptive); load average {load}"
            );
            report("phantom sample (biometry, CoM, body)", t_phantom, cpu[0]);
            report(
                &format!("navigator 6 mm {:?} + noise/bias/spin-hist.", dims.0),
                t_nav,
                cpu[1],
            );
            report(
                &format!("research 3 mm {:?} + noise", dims.1),
                t_research,
                cpu[2],
            );
        }
        Command::Navigator {
            ga,
            seed,
            voxel,
            snr,
            image,
            labels,
            lesion_mm,
        } => {
            let options = PhantomOptions {
                lesion: lesion_mm.map(|d| LesionSpec {
                    diameter_mm: d,
                    kind: LesionKind::Cyst,
                    side: None,
                    beyond_hemisphere: false,
                }),
                ..PhantomOptions::default()
            };
            let phantom = Phantom::sample_with(ga, seed, &options)?;
            let pose = phantom.rest_pose();
            let spec = NavigatorSpec::new(Point3::from(pose.translation)).with_voxel_mm(voxel);
            let grid = spec.grid()?;
            let artifacts = navigator_artifacts(&grid, &pose, snr, seed)?;
            let nav = acquire_navigator(&phantom, &pose, &spec, &artifacts, seed)?;
            e3pose_core::nifti::write_volume(&image, &nav.volume)?;
            if let Some(l) = labels {
                e3pose_core::nifti::write_labels(&l, &nav.labels, nav.volume.affine())?;
            }
            let m = pose.to_matrix();
            eprintln!("true head pose (head -> world LPS, mm):");
            for r in 0..4 {
                eprintln!(
                    "  {:9.5} {:9.5} {:9.5} {:10.3}",
                    m[(r, 0)],
                    m[(r, 1)],
                    m[(r, 2)],
                    m[(r, 3)]
                );
            }
        }
        Command::Motion {
            n,
            seed,
            model,
            tr,
            phantom_seed,
            out,
        } => {
            let mut m = match model.as_str() {
                "still" => MotionModel::still(),
                "default" => MotionModel::default(),
                "active" => MotionModel::active(),
                other => anyhow::bail!("unknown motion model {other:?} (still, default, active)"),
            };
            m.tr_s = tr;
            let start = Phantom::sample(30.0, phantom_seed)?.rest_pose();
            let traj = m.simulate(&start, n, seed)?;
            traj.write_csv(&out)?;
            let steps = traj.step_angles_deg();
            let big = steps.iter().filter(|a| **a > 10.0).count();
            eprintln!(
                "wrote {} TRs to {} ({} steps > 10°)",
                traj.len(),
                out.display(),
                big
            );
        }
        Command::HarmonicPreview {
            ga,
            seed,
            out,
            voxel,
            snr,
        } => {
            let phantom = HarmonicPhantom::sample(ga, seed)?;
            let pose = phantom.rest_pose();
            let spec = NavigatorSpec::new(Point3::from(pose.translation)).with_voxel_mm(voxel);
            let grid = spec.grid()?;
            let artifacts = navigator_artifacts(&grid, &pose, snr, seed)?;
            let nav = acquire_scene(
                &phantom,
                &pose,
                &grid,
                &artifacts,
                &RenderOptions::default(),
                seed,
            )?;
            let img = e3pose_client_sim::harmonic::preview::montage(&phantom, &nav)?;
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            img.write_png(&out)?;
            eprintln!("wrote {} ({}x{})", out.display(), img.width, img.height);
        }
        Command::Slices {
            data,
            frames,
            count,
            zoom,
            out,
        } => {
            let frames = if frames.is_empty() {
                let csv = data.join("poses.csv");
                let text = std::fs::read_to_string(&csv)
                    .with_context(|| format!("reading {}", csv.display()))?;
                text.lines()
                    .skip(1)
                    .take(count)
                    .filter_map(|l| l.split(',').next().map(str::to_string))
                    .collect()
            } else {
                frames
            };
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            for f in &frames {
                let img = e3pose_client_sim::slices::dataset_frame_panels(&data, f, zoom)?;
                let p = out.join(format!("{f}.png"));
                img.write_png(&p)?;
                eprintln!("wrote {} ({}x{})", p.display(), img.width, img.height);
            }
        }
    }
    Ok(())
}
