//! Wall time of `Bundle::load` (read, validate, assemble compact kernels):
//!
//! ```text
//! cargo run --release -p e3pose-kernels --example load_time -- DIR [DIR ...] [--reps N]
//! ```
//!
//! Prints one line per bundle: format version, dense E3CNN kernel MiB held
//! after load, and the min / median load time over the repetitions.

use std::io::Write;
use std::time::Instant;

use e3pose_kernels::Bundle;
use e3pose_kernels::manifest::E3OpKind;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut reps = 3usize;
    if let Some(i) = args.iter().position(|a| a == "--reps") {
        reps = args.get(i + 1).ok_or("--reps needs a number")?.parse()?;
        args.drain(i..i + 2);
    }
    if args.is_empty() {
        return Err("usage: load_time DIR [DIR ...] [--reps N]".into());
    }
    for dir in &args {
        let mut times = Vec::with_capacity(reps);
        let mut last = None;
        for r in 0..reps {
            let t = Instant::now();
            let b = Bundle::load(dir)?;
            times.push(t.elapsed().as_secs_f64());
            eprintln!("{dir}: load {}/{reps} {:.3} s", r + 1, times[r]);
            last = Some(b);
        }
        let b = last.ok_or("no repetition")?;
        let kernel_bytes: usize = b
            .manifest()
            .e3cnn
            .ops
            .iter()
            .filter_map(|op| match &op.kind {
                E3OpKind::E3conv { kernel, .. } => {
                    let name = kernel
                        .clone()
                        .unwrap_or_else(|| format!("e3cnn.{}.kernel", op.output));
                    b.tensor(&name).map(|t| t.data.len() * 4)
                }
                _ => None,
            })
            .sum();
        times.sort_by(f64::total_cmp);
        writeln!(
            std::io::stdout().lock(),
            "{dir}: version {}, dense E3CNN kernels {:.1} MiB, load min {:.3} s, median {:.3} s ({reps} reps)",
            b.version(),
            kernel_bytes as f64 / (1024.0 * 1024.0),
            times[0],
            times[reps / 2],
        )?;
    }
    Ok(())
}
