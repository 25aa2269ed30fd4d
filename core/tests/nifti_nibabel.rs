//! Reads NIfTI files written by nibabel (an independent implementation) and
//! checks the LPS affine and every voxel against what nibabel itself reads.

use std::path::PathBuf;

use e3pose_core::nalgebra::{Matrix4, Point3};
use e3pose_core::nifti::{self, Datatype};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

struct Expected {
    dims: [usize; 3],
    affine_lps: Matrix4<f64>,
    values: Vec<f64>,
}

fn expected(name: &str) -> Expected {
    let text = std::fs::read_to_string(fixture(&format!("{name}.json"))).expect("sidecar");
    let json: serde_json::Value = serde_json::from_str(&text).expect("sidecar json");
    let dims: Vec<usize> = serde_json::from_value(json["dims"].clone()).expect("dims");
    let ras: Vec<Vec<f64>> = serde_json::from_value(json["affine_ras"].clone()).expect("affine");
    let mut affine_lps = Matrix4::from_fn(|r, c| ras[r][c]);
    // RAS → LPS: negate the first two world rows.
    for c in 0..4 {
        affine_lps[(0, c)] = -affine_lps[(0, c)];
        affine_lps[(1, c)] = -affine_lps[(1, c)];
    }
    Expected {
        dims: [dims[0], dims[1], dims[2]],
        affine_lps,
        values: serde_json::from_value(json["values_fortran"].clone()).expect("values"),
    }
}

fn check(name: &str, datatype: Datatype, transform: &str) {
    let (vol, info) = nifti::read_volume_with_info(fixture(name)).expect("readable fixture");
    let want = expected(name);
    assert_eq!(info.datatype, datatype, "{name}");
    assert_eq!(info.transform, transform, "{name}");
    assert_eq!(vol.dims(), want.dims, "{name}");
    let err = (vol.affine() - want.affine_lps).norm();
    assert!(
        err < 1e-4,
        "{name}: affine differs by {err}\n{}\nvs\n{}",
        vol.affine(),
        want.affine_lps
    );
    let [nx, ny, _] = want.dims;
    for ((i, j, k), &v) in vol.data().indexed_iter() {
        let w = want.values[i + nx * (j + ny * k)];
        assert!(
            (v as f64 - w).abs() <= 1e-5 * w.abs().max(1.0),
            "{name} voxel {i},{j},{k}: {v} vs {w}"
        );
    }
}

#[test]
fn int16_scaled_gzip_sform() {
    check("int16_scaled_sform.nii.gz", Datatype::I16, "sform");
}

#[test]
fn float32_qform_only_with_negative_qfac() {
    check("float32_qform_only.nii", Datatype::F32, "qform");
}

#[test]
fn uint8_big_endian() {
    check("uint8_bigendian.nii", Datatype::U8, "sform");
}

#[test]
fn world_position_of_a_voxel_is_lps() {
    // nibabel: RAS = A · ijk. Our LPS must be (−x, −y, z) of that.
    let vol = nifti::read_volume(fixture("int16_scaled_sform.nii.gz")).expect("fixture");
    let want = expected("int16_scaled_sform.nii.gz");
    let p = Point3::new(1.0, 2.0, 1.0);
    assert!((vol.voxel_to_world(p) - want.affine_lps.transform_point(&p)).norm() < 1e-4);
}

#[test]
fn round_trip_through_our_writer() {
    let vol = nifti::read_volume(fixture("float32_qform_only.nii")).expect("fixture");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("copy.nii.gz");
    nifti::write_volume(&out, &vol).expect("write");
    let back = nifti::read_volume(&out).expect("read back");
    assert_eq!(back.data(), vol.data());
    assert!((back.affine() - vol.affine()).norm() < 1e-4);
}
