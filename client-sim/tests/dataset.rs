//! Dataset export: files, CSV columns, conventions and reproducibility.

use e3pose_client_sim::annotation::annotate_labels;
use e3pose_client_sim::dataset::{
    CSV_HEADER, DatasetSpec, Split, generate_sample, rotation_from_euler_xyz_deg, write_dataset,
};
use e3pose_core::metrics::rotation_error;
use e3pose_core::{Mask, nifti};
use nalgebra::{Matrix3, Point3};
use std::sync::atomic::{AtomicUsize, Ordering};

#[test]
fn exported_dataset_is_complete_consistent_and_reproducible() {
    let spec = DatasetSpec {
        n: 4,
        seed: 11,
        research_fraction: 0.5,
        val_fraction: 0.25,
        test_fraction: 0.25,
        navigator_voxel_mm: (4.0, 4.0),
        research_voxel_mm: 4.0,
        ..DatasetSpec::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let done = AtomicUsize::new(0);
    let records = write_dataset(&spec, dir.path(), &|| {
        done.fetch_add(1, Ordering::Relaxed);
    })
    .expect("dataset");
    assert_eq!(done.load(Ordering::Relaxed), 4);
    let csv = std::fs::read_to_string(dir.path().join("poses.csv")).expect("poses.csv");
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some(CSV_HEADER));
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    assert_eq!(rows.len(), 4);
    let per_split: usize = ["train", "val", "test"]
        .iter()
        .map(|s| {
            std::fs::read_to_string(dir.path().join(format!("{s}.csv")))
                .expect("split csv")
                .lines()
                .count()
                - 1
        })
        .sum();
    assert_eq!(per_split, 4);
    assert!(dir.path().join("dataset.json").exists());
    let col = |name: &str| {
        CSV_HEADER
            .split(',')
            .position(|c| c == name)
            .expect("column")
    };
    for (row, rec) in rows.iter().zip(&records) {
        assert_eq!(row[0], rec.frame_id);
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
        assert_eq!(img.dims(), lab.dims());
        assert!((img.affine() - lab.affine()).norm() < 1e-4);
        let labels = lab.data().mapv(|v| v.round() as u8);
        // rot_*: M = Rz Ry Rx, whose columns are the head axes along the voxel axes.
        let euler = [
            row[col("rot_x")].parse::<f64>().expect("f64"),
            row[col("rot_y")].parse().expect("f64"),
            row[col("rot_z")].parse().expect("f64"),
        ];
        let m = rotation_from_euler_xyz_deg(euler);
        let d: Matrix3<f64> = img.direction();
        let r_world = d * m.matrix();
        assert!(
            (r_world - rec.pose.rotation.matrix()).norm() < 1e-4,
            "M = Dᵀ R"
        );
        // ... and agrees with the annotation rule applied to the exported labels.
        let a = annotate_labels(&labels, img.grid()).expect("annotates");
        let err = rotation_error(&a.pose.rotation, &rec.pose.rotation).to_degrees();
        assert!(err < 8.0, "{}: labels say {err:.2}° off", rec.frame_id);
        // t_vox is the brain centre of mass in voxel indices; t_lps the same in world.
        let tv = Point3::new(
            row[col("t_vox_i")].parse().expect("f64"),
            row[col("t_vox_j")].parse().expect("f64"),
            row[col("t_vox_k")].parse().expect("f64"),
        );
        let tl = Point3::new(
            row[col("t_lps_x")].parse().expect("f64"),
            row[col("t_lps_y")].parse().expect("f64"),
            row[col("t_lps_z")].parse().expect("f64"),
        );
        assert!((img.voxel_to_world(tv) - tl).norm() < 1e-2);
        let com = Mask::from_labels(&labels, 1)
            .centre_of_mass()
            .expect("brain");
        assert!(
            (com - tv).norm() < 0.5,
            "{}: brain CoM {com} vs t_vox {tv}",
            rec.frame_id
        );
        let voxel: f64 = row[col("voxel_mm")].parse().expect("f64");
        assert!((img.spacing()[0] - voxel).abs() < 1e-3);
        assert!(["research", "navigator"].contains(&row[col("kind")].as_str()));
    }
    assert!(records.iter().any(|r| r.split == Split::Test));
    // Any sample regenerates identically on its own.
    let (again, rec) = generate_sample(&spec, 2, records[2].split).expect("sample");
    assert_eq!(rec, records[2]);
    let written = nifti::read_volume(
        dir.path()
            .join("images")
            .join(format!("{}.nii.gz", rec.frame_id)),
    )
    .expect("image");
    assert_eq!(written.data(), again.volume.data());
}
