//! O(3) equivariance of the Rust E3CNN under the 48 exact symmetries of the
//! voxel cube (axis permutations and flips): the vectors `e_y, e_z` (`1o`)
//! turn by `R`, the pseudovector `e_x` (`1e`) by `det(R)·R`. This pins the
//! l = 1 component order: component `k` lies along input axis `k`.
//! Uses the golden fixture bundle (e3nn-exported, equivariant kernels), and
//! the shipped model on a real navigator's crop.

#![allow(clippy::needless_range_loop)]

use std::path::PathBuf;

use e3pose_kernels::{Backend, Bundle, Engine};
use ndarray::{Array3, Axis};

fn bundle_dir() -> PathBuf {
    std::env::var_os("E3POSE_GOLDEN_DIR")
        .map_or_else(
            || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden"),
            PathBuf::from,
        )
        .join("tiny")
}

/// Deterministic input in [0, 1] with no symmetry of its own.
fn input(s: usize) -> Array3<f32> {
    let mut state = 0x2545_f491_u32;
    Array3::from_shape_fn((s, s, s), |_| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        (state >> 8) as f32 / (1u32 << 24) as f32
    })
}

/// The array moved by (perm, flips): new axis `k` is old axis `perm[k]`,
/// then reversed where `flips[k]`. Returns it and `R` with `p' = R p`
/// (coordinates about the cube centre).
fn transform(x: &Array3<f32>, perm: [usize; 3], flips: [bool; 3]) -> (Array3<f32>, [[f32; 3]; 3]) {
    let mut y = x.clone().permuted_axes(perm);
    let mut r = [[0.0f32; 3]; 3];
    for k in 0..3 {
        r[k][perm[k]] = if flips[k] { -1.0 } else { 1.0 };
        if flips[k] {
            y.invert_axis(Axis(k));
        }
    }
    (y.as_standard_layout().to_owned(), r)
}

fn apply(r: &[[f32; 3]; 3], v: [f32; 3], scale: f32) -> [f32; 3] {
    let mut o = [0.0; 3];
    for (k, ok) in o.iter_mut().enumerate() {
        *ok = scale * (0..3).map(|j| r[k][j] * v[j]).sum::<f32>();
    }
    o
}

fn det(r: &[[f32; 3]; 3]) -> f32 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

fn rel(a: [f32; 3], b: [f32; 3]) -> f32 {
    let num = (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0f32, f32::max);
    let den = b.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    num / den
}

/// Runs `engine` on `x` moved by each of the 48 cube symmetries and checks
/// every output against the base output turned by `R` (`det(R)·R` for the
/// pseudovector); returns the worst relative error.
fn worst_over_the_cube_group(engine: &mut Engine, x: &Array3<f32>, what: &str) -> f32 {
    let base = engine.rotation_axes(x).expect("runs");
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut worst = 0.0f32;
    let mut count = 0;
    for perm in perms {
        for f in 0..8 {
            let flips = [f & 1 != 0, f & 2 != 0, f & 4 != 0];
            let (y, r) = transform(x, perm, flips);
            let d = det(&r);
            let out = engine.rotation_axes(&y).expect("runs");
            let checks = [
                ("e_x (1e)", out.e_x, apply(&r, base.e_x, d)),
                ("e_y (1o)", out.e_y, apply(&r, base.e_y, 1.0)),
                ("e_z (1o)", out.e_z, apply(&r, base.e_z, 1.0)),
            ];
            for (name, got, want) in checks {
                let e = rel(got, want);
                worst = worst.max(e);
                assert!(
                    e < 1e-4,
                    "{what}: perm {perm:?} flips {flips:?}: {name} {got:?}, expected {want:?} (rel {e:.2e})"
                );
            }
            count += 1;
        }
    }
    assert_eq!(count, 48);
    eprintln!("{what}: worst relative error over the 48 cube symmetries: {worst:.2e}");
    worst
}

#[test]
fn e3cnn_is_equivariant_under_the_cube_group() {
    let bundle = Bundle::load(bundle_dir()).expect("fixture bundle loads");
    let mut engine = Engine::cpu(&bundle).expect("cpu engine");
    let x = input(engine.e3cnn_input_size());
    worst_over_the_cube_group(&mut engine, &x, "random-weight fixture");
}

/// The shipped, trained E3CNN (`models/default`) on a real navigator's crop:
/// the E3CNN input kept in the model's golden
/// (`models/default/golden.safetensors`, `e3cnn.input`). Trained weights
/// and a real crop, not random ones: the pseudovector must still flip with
/// every reflection and the vectors must not.
#[test]
fn the_shipped_e3cnn_is_equivariant_under_the_cube_group() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let bundle = Bundle::load(&dir).expect("the shipped model loads");
    let mut engine = Engine::cpu(&bundle).expect("cpu engine");
    let s = engine.e3cnn_input_size();
    let bytes = std::fs::read(dir.join("golden.safetensors")).expect("the shipped model's golden");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden parses");
    let t = st.tensor("e3cnn.input").expect("golden crop");
    assert_eq!(t.shape(), [s, s, s]);
    let crop: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let x = Array3::from_shape_vec((s, s, s), crop).expect("cube");
    worst_over_the_cube_group(&mut engine, &x, "models/default, golden crop");
}

#[test]
fn a_flip_negates_the_pseudovector_relative_to_the_vectors() {
    // Mirror along axis 0 only: vectors flip their x component, the
    // pseudovector flips y and z instead (det = −1).
    let bundle = Bundle::load(bundle_dir()).expect("fixture bundle loads");
    let mut engine = Engine::cpu(&bundle).expect("cpu engine");
    let x = input(engine.e3cnn_input_size());
    let a = engine.rotation_axes(&x).expect("runs");
    let (y, _) = transform(&x, [0, 1, 2], [true, false, false]);
    let b = engine.rotation_axes(&y).expect("runs");
    assert!(rel(b.e_y, [-a.e_y[0], a.e_y[1], a.e_y[2]]) < 1e-4);
    assert!(rel(b.e_x, [a.e_x[0], -a.e_x[1], -a.e_x[2]]) < 1e-4);
}

#[test]
fn winograd_2d_and_tapwise_networks_are_equivariant_too() {
    // Winograd-2D treats (x, y) and z differently, and the tap-wise path
    // plans its positions per tap: permutations that move z into the plane
    // check that each still computes the same convolution.
    use e3pose_kernels::E3Cnn;
    use e3pose_kernels::conv::Algorithm;
    let bundle = Bundle::load(bundle_dir()).expect("fixture bundle loads");
    for algo in [Algorithm::Winograd2d, Algorithm::Tapwise] {
        let mut net = E3Cnn::with_algorithm(&bundle, Some(algo));
        let x = input(net.input_size());
        let run = |net: &mut E3Cnn, a: &Array3<f32>| {
            net.forward(a.as_slice().expect("standard layout"), None)
        };
        let base = run(&mut net, &x);
        for perm in [[2, 0, 1], [1, 2, 0], [0, 2, 1]] {
            for flips in [[false, false, false], [true, false, true]] {
                let (y, r) = transform(&x, perm, flips);
                let out = run(&mut net, &y);
                let d = det(&r);
                for (row, scale) in [(0, d), (1, 1.0), (2, 1.0)] {
                    let want = apply(&r, base[row], scale);
                    let e = rel(out[row], want);
                    assert!(
                        e < 1e-4,
                        "{algo:?} perm {perm:?} flips {flips:?} row {row}: rel {e:.2e}"
                    );
                }
            }
        }
    }
}
