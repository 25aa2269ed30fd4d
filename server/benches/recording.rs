//! What recording costs per exchange, under each `[recording] fsync` policy.
//!
//! Each exchange is what the daemon records for one navigator: the navigator
//! (54 × 54 × 20 float voxels, the simulator's 6 mm navigator, noisy so zstd
//! cannot shrink it to nothing) and the prescription (with a pose) that
//! closes the chunk; the writer thread adds the Foxglove views of the
//! exchange (pose, frame, scene, centre slice, navigator VoxelGrid). Two
//! times per exchange:
//!
//! - **send**: what the reply path pays (encode and queue; the views cost
//!   it nothing);
//! - **written**: the writer thread's time, from the first send of a burst of
//!   exchanges until `close` has joined the thread, divided by the exchanges
//!   (compression, writes and, with `fsync = "exchange"`, one `fdatasync`
//!   per exchange). The daemon's writer has a navigator's interval (seconds)
//!   for each exchange; this says how much of it recording takes.
//!
//! ```sh
//! cargo bench -p e3pose-server --bench recording -- [--dir DIR] [--exchanges N] [--reps R]
//! ```
//!
//! `--dir` should sit on the disk the recordings will go to (default: the
//! system temporary directory).

// A bench reports on stdout, and stops with a message on a broken setup.
#![allow(clippy::print_stdout)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use e3pose_proto::v1;
use e3pose_server::recorder::{Fsync, Recorder, RecorderHooks};

const DIMS: [u32; 3] = [54, 54, 20];

struct Args {
    dir: PathBuf,
    exchanges: usize,
    reps: usize,
}

fn parse_args() -> Args {
    let mut args = Args {
        dir: std::env::temp_dir(),
        exchanges: 100,
        reps: 3,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = |name: &str| it.next().unwrap_or_else(|| panic!("{name} needs a value"));
        match a.as_str() {
            "--dir" => args.dir = PathBuf::from(value("--dir")),
            "--exchanges" => {
                args.exchanges = value("--exchanges").parse().expect("--exchanges: a count")
            }
            "--reps" => args.reps = value("--reps").parse().expect("--reps: a count"),
            // cargo bench passes --bench to every harness-less target.
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    args
}

/// Smooth structure plus noise, as little-endian f32 (deterministic).
fn navigator_voxels() -> Vec<u8> {
    let n = DIMS.iter().product::<u32>() as usize;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut out = Vec::with_capacity(4 * n);
    for v in 0..n {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let noise = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
        let i = (v % DIMS[0] as usize) as f32;
        let value = 300.0 + 200.0 * (i / 9.0).sin() + 40.0 * noise;
        out.extend_from_slice(&value.to_le_bytes());
    }
    out
}

fn messages() -> (v1::Navigator, v1::Prescription) {
    let navigator = v1::Navigator {
        session_id: "bench".into(),
        index: 0,
        acquisition_time_s: 0.0,
        dims: DIMS.to_vec(),
        voxel_type: v1::VoxelType::Float32 as i32,
        voxels: navigator_voxels(),
        affine: vec![
            6.0, 0.0, 0.0, -162.0, 0.0, 6.0, 0.0, -162.0, 0.0, 0.0, 6.0, -60.0, 0.0, 0.0, 0.0, 1.0,
        ],
        previous_slice: None,
    };
    let prescription = v1::Prescription {
        session_id: "bench".into(),
        status: v1::Status::Ok as i32,
        reason: "pose passed every check".into(),
        pose: Some(e3pose_proto::convert::pose_to_wire(
            &e3pose_core::Pose::identity(),
        )),
        ..Default::default()
    };
    (navigator, prescription)
}

struct Sample {
    send: Duration,
    written: Duration,
    bytes: u64,
}

fn record_once(args: &Args, fsync: Fsync, rep: usize) -> Sample {
    let (navigator, prescription) = messages();
    let dir = tempfile::tempdir_in(&args.dir).expect("a temporary directory in --dir");
    let hooks = RecorderHooks::unregistered(fsync);
    let dropped = hooks.dropped.clone();
    let recorder =
        Recorder::create(dir.path(), &format!("bench-{rep}"), hooks).expect("recording created");
    let path = recorder.path().to_path_buf();
    let start = Instant::now();
    let mut send = Duration::ZERO;
    for _ in 0..args.exchanges {
        let t = Instant::now();
        recorder.navigator(&navigator);
        recorder.prescription(&prescription);
        send += t.elapsed();
    }
    recorder.close(&v1::SessionEnded::default());
    let written = start.elapsed();
    // A burst this size fits the queue; a dropped message would make the
    // writer's time look shorter than it is.
    assert_eq!(
        dropped.get(),
        0,
        "the recorder dropped messages: use fewer --exchanges"
    );
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Sample {
        send,
        written,
        bytes,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args = parse_args();
    println!(
        "recording: {} exchanges per run, {} runs per policy, in {}",
        args.exchanges,
        args.reps,
        args.dir.display()
    );
    println!(
        "| fsync | send per exchange (µs, reply path) | written per exchange (ms, writer thread) | file MiB |"
    );
    println!("|---|---|---|---|");
    let mut written_ms = Vec::new();
    for (name, fsync) in [("never", Fsync::Never), ("exchange", Fsync::Exchange)] {
        let samples: Vec<Sample> = (0..args.reps)
            .map(|r| record_once(&args, fsync, r))
            .collect();
        let n = args.exchanges as f64;
        let send = median(
            samples
                .iter()
                .map(|s| s.send.as_secs_f64() * 1e6 / n)
                .collect(),
        );
        let written = median(
            samples
                .iter()
                .map(|s| s.written.as_secs_f64() * 1e3 / n)
                .collect(),
        );
        let mib = samples[0].bytes as f64 / (1 << 20) as f64;
        println!("| {name} | {send:.1} | {written:.3} | {mib:.1} |");
        written_ms.push(written);
    }
    println!(
        "fdatasync per exchange: {:.3} ms more than never ({:.2}× the writer's time)",
        written_ms[1] - written_ms[0],
        written_ms[1] / written_ms[0]
    );
}
