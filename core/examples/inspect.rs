//! Prints the geometry of NIfTI files as e3pose sees them (LPS world, mm).
//!
//! cargo run --release -p e3pose-core --example inspect -- FILE.nii[.gz]…
#![allow(clippy::print_stdout)]

use e3pose_core::nifti;

fn main() -> std::process::ExitCode {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    if paths.is_empty() {
        eprintln!("usage: inspect FILE.nii[.gz]…");
        return std::process::ExitCode::from(2);
    }
    let mut failed = false;
    for path in &paths {
        match nifti::read_volume_with_info(path) {
            Ok((vol, info)) => {
                let (lo, hi) = vol.min_max();
                let s = vol.spacing();
                let c = vol.grid().centre();
                println!("{path}");
                println!(
                    "  dims       {:?}   datatype {:?}   placed by {}",
                    vol.dims(),
                    info.datatype,
                    info.transform
                );
                println!("  spacing    {:.3} × {:.3} × {:.3} mm", s[0], s[1], s[2]);
                println!("  centre     ({:.2}, {:.2}, {:.2}) mm LPS", c.x, c.y, c.z);
                println!("  intensity  {lo} .. {hi}");
                println!("  voxel→LPS  {:.4}", vol.affine());
            }
            Err(e) => {
                eprintln!("{path}: {e}");
                failed = true;
            }
        }
    }
    if failed {
        std::process::ExitCode::FAILURE
    } else {
        std::process::ExitCode::SUCCESS
    }
}
