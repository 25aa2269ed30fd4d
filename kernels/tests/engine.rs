//! The server-facing API: Engine over the CPU backend, input checks.

use std::path::PathBuf;

use e3pose_kernels::{Backend, BackendKind, Bundle, Engine, KernelError};
use ndarray::{Array3, Array4};

fn bundle() -> Bundle {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden/tiny");
    Bundle::load(dir).expect("fixture bundle loads")
}

#[test]
fn engine_runs_both_networks_and_checks_inputs() {
    let b = bundle();
    let mut e = Engine::cpu(&b).expect("cpu engine");
    assert_eq!(e.kind(), BackendKind::Cpu);
    assert!(e.describe().starts_with("cpu"));
    let g = e.unet_input_dims();
    let x = Array3::from_shape_fn((g[0], g[1], g[2]), |(i, j, k)| {
        ((i * 7 + j * 3 + k) % 11) as f32 / 10.0
    });
    let seg = e.segment(&x).expect("segments");
    let p: &Array4<f32> = &seg.probabilities;
    assert_eq!(p.dim(), (3, g[0], g[1], g[2]));
    // Probabilities sum to one at every voxel.
    let worst = p
        .sum_axis(ndarray::Axis(0))
        .iter()
        .map(|s| (s - 1.0).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5);
    let s = e.e3cnn_input_size();
    let crop = Array3::from_shape_fn((s, s, s), |(i, j, k)| {
        ((i * 5 + j * 2 + k * 3) % 13) as f32 / 12.0
    });
    let axes = e.rotation_axes(&crop).expect("runs");
    assert!(
        axes.e_x
            .iter()
            .chain(&axes.e_y)
            .chain(&axes.e_z)
            .all(|v| v.is_finite())
    );
    // Same input, same answer (buffers are reused between calls).
    assert_eq!(e.rotation_axes(&crop).expect("runs"), axes);
    // Transposed (non-standard layout) input is handled.
    let t = crop.clone().reversed_axes();
    assert!(e.rotation_axes(&t).is_ok());

    let wrong = Array3::<f32>::zeros((s + 1, s, s));
    assert!(matches!(
        e.rotation_axes(&wrong),
        Err(KernelError::InputShape { .. })
    ));
    let mut nan = crop.clone();
    nan[[1, 2, 3]] = f32::NAN;
    assert!(matches!(
        e.rotation_axes(&nan),
        Err(KernelError::NonFiniteInput)
    ));
    assert!(matches!(
        e.segment(&Array3::zeros((2, 2, 2))),
        Err(KernelError::InputShape { .. })
    ));
}

/// A GPU engine that may only take hardware runs where there is some, and
/// is refused with a reason naming what was seen where there is none
/// (lavapipe alone, as in CI).
#[test]
fn hardware_only_gpu_engine_runs_or_is_refused_with_a_reason() {
    let b = bundle();
    let got = Engine::gpu(&b, e3pose_kernels::AdapterPolicy::HardwareOnly);
    match e3pose_kernels::gpu::hardware_adapter() {
        Some(a) => {
            let e = got.unwrap_or_else(|e| panic!("hardware adapter {a} but no engine: {e}"));
            assert_eq!(e.kind(), BackendKind::Gpu);
        }
        None => match got {
            Err(
                e @ KernelError::NoAdapter {
                    policy: e3pose_kernels::AdapterPolicy::HardwareOnly,
                    ..
                },
            ) => {
                let reason = e.to_string();
                assert!(reason.starts_with("no "), "{reason}");
            }
            other => panic!("expected a refusal, got {other:?}"),
        },
    }
}
