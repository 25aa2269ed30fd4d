//! Export of the harmonic (second, test-only) phantom family: the same
//! layout, columns and conventions as the first family's datasets.

use e3pose_client_sim::annotation::annotate_labels;
use e3pose_client_sim::dataset::{
    CSV_HEADER, DatasetSpec, Family, generate_sample, rotation_from_euler_xyz_deg, write_dataset,
};
use e3pose_core::metrics::rotation_error;
use e3pose_core::{Mask, nifti};
use nalgebra::{Matrix3, Point3};

#[test]
fn harmonic_dataset_has_the_usual_layout() {
    let spec = DatasetSpec {
        n: 3,
        seed: 909,
        research_fraction: 0.0,
        val_fraction: 0.0,
        test_fraction: 1.0,
        ga_range: (24.0, 36.0),
        navigator_voxel_mm: (4.0, 4.0),
        family: Family::Harmonic,
        ..DatasetSpec::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let records = write_dataset(&spec, dir.path(), &|| {}).expect("dataset");
    assert_eq!(records.len(), 3);
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("dataset.json")).expect("dataset.json"),
    )
    .expect("json");
    assert_eq!(manifest["family"], "harmonic");
    assert!(manifest["lesion_fraction"].is_null());
    assert!(manifest["anatomy"].is_null());
    let csv = std::fs::read_to_string(dir.path().join("poses.csv")).expect("poses.csv");
    let test = std::fs::read_to_string(dir.path().join("test.csv")).expect("test.csv");
    assert_eq!(csv, test, "every sample in the test split");
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some(CSV_HEADER));
    let col = |name: &str| {
        CSV_HEADER
            .split(',')
            .position(|c| c == name)
            .expect("column")
    };
    for (line, rec) in lines.zip(&records) {
        let row: Vec<&str> = line.split(',').collect();
        assert_eq!(row[0], rec.frame_id);
        assert_eq!(row[col("contrast")], "harmonic");
        assert_eq!(row[col("kind")], "navigator");
        let img = nifti::read_volume(
            dir.path()
                .join("images")
                .join(format!("{}.nii.gz", rec.frame_id)),
        )
        .expect("image");
        let lab = nifti::read_volume(
            dir.path()
                .join("labels")
                .join(format!("{}.nii.gz", rec.frame_id)),
        )
        .expect("labels");
        let labels = lab.data().mapv(|v| v.round() as u8);
        assert!(labels.iter().any(|&l| l == 1) && labels.iter().any(|&l| l == 2));
        // M = Dᵀ R, and the labels' annotation gives back the pose
        let m = rotation_from_euler_xyz_deg([
            row[col("rot_x")].parse().expect("f64"),
            row[col("rot_y")].parse().expect("f64"),
            row[col("rot_z")].parse().expect("f64"),
        ]);
        let d: Matrix3<f64> = img.direction();
        assert!((d * m.matrix() - rec.pose.rotation.matrix()).norm() < 1e-4);
        let a = annotate_labels(&labels, img.grid()).expect("annotates");
        let err = rotation_error(&a.pose.rotation, &rec.pose.rotation).to_degrees();
        assert!(err < 10.0, "{}: labels say {err:.2}° off", rec.frame_id);
        // t_vox is the brain centre of mass
        let tv = Point3::new(
            row[col("t_vox_i")].parse().expect("f64"),
            row[col("t_vox_j")].parse().expect("f64"),
            row[col("t_vox_k")].parse().expect("f64"),
        );
        let com = Mask::from_labels(&labels, 1)
            .centre_of_mass()
            .expect("brain");
        assert!(
            (com - tv).norm() < 0.5,
            "{}: CoM {com} vs {tv}",
            rec.frame_id
        );
    }
    // any sample regenerates identically on its own
    let (again, rec) = generate_sample(&spec, 1, records[1].split).expect("sample");
    assert_eq!(rec, records[1]);
    let written = nifti::read_volume(
        dir.path()
            .join("images")
            .join(format!("{}.nii.gz", rec.frame_id)),
    )
    .expect("image");
    assert_eq!(written.data(), again.volume.data());
    // the two families never share a sample
    let procedural = DatasetSpec {
        family: Family::Procedural,
        ..spec
    };
    let (_, other) = generate_sample(&procedural, 1, records[1].split).expect("sample");
    assert_ne!(other.pose, rec.pose);
    assert!("harmonic".parse::<Family>().is_ok() && "nope".parse::<Family>().is_err());
    assert!(
        DatasetSpec {
            lesion_fraction: 0.1,
            ..spec
        }
        .validate()
        .is_err()
    );
}
