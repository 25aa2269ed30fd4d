//! The GPU backend against the CPU reference, on whatever Vulkan adapter
//! exists (lavapipe in CI). Metric per tensor: `max |gpu − cpu| / max |cpu|`
//! ≤ 1e-4.
//!
//! A missing adapter fails these tests. Only a developer machine without
//! Vulkan may set `E3POSE_NO_GPU_ADAPTER=1` to skip them, and the switch is
//! ignored whenever `CI` is set, so CI can never pass by skipping.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use e3pose_kernels::conv::{ConvOp, ConvSpec};
use e3pose_kernels::gpu::conv::TileShape;
use e3pose_kernels::gpu::{self, shaders};
use e3pose_kernels::{
    AdapterPolicy, Backend, BackendKind, Bundle, CpuBackend, E3Cnn, Engine, EngineFactory,
    GpuBackend, GpuDevice, KernelError, UNet,
};
use ndarray::Array3;

const MAX_REL: f32 = 1e-4;

fn tiny() -> Bundle {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden/tiny");
    Bundle::load(&dir).expect("golden tiny bundle loads")
}

/// The adapter is required unless a developer explicitly says there is none;
/// any other error fails the test with its own message.
fn adapter_required(e: &KernelError) -> bool {
    let missing = matches!(e, KernelError::NoAdapter { seen, .. } if seen.is_empty());
    if !missing {
        panic!("GPU backend error: {e}");
    }
    let skip = std::env::var_os("E3POSE_NO_GPU_ADAPTER").is_some_and(|v| v == "1")
        && std::env::var_os("CI").is_none();
    if skip {
        eprintln!("E3POSE_NO_GPU_ADAPTER=1: skipping a GPU test ({e})");
        return false;
    }
    panic!(
        "no usable GPU adapter: {e}\n(install Debian's mesa-vulkan-drivers for lavapipe; \
         a machine without Vulkan may set E3POSE_NO_GPU_ADAPTER=1 outside CI)"
    );
}

fn gpu_all_values(b: &Bundle) -> Option<GpuBackend> {
    match GpuBackend::with_all_values(b, AdapterPolicy::Any) {
        Ok(g) => Some(g),
        Err(e) if !adapter_required(&e) => None,
        Err(e) => panic!("{e}"),
    }
}

fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let num = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    let den = b.iter().map(|y| y.abs()).fold(0.0f32, f32::max);
    if den == 0.0 { num } else { num / den }
}

/// Deterministic values in [0, 1).
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32) / (1u64 << 24) as f32
        })
        .collect()
}

fn cube(dims: [usize; 3], seed: u64) -> Array3<f32> {
    Array3::from_shape_vec(
        (dims[0], dims[1], dims[2]),
        noise(dims.iter().product(), seed),
    )
    .expect("shape")
}

fn compare_all(net: &str, cpu: &HashMap<String, Vec<f32>>, gpu: &HashMap<String, Vec<f32>>) {
    let mut failures = Vec::new();
    let mut names: Vec<&String> = cpu.keys().collect();
    names.sort();
    for name in names {
        let want = &cpu[name];
        let have = gpu
            .get(name)
            .unwrap_or_else(|| panic!("the GPU {net} has no value {name}"));
        let e = rel_err(have, want);
        eprintln!("{net}.{name:<20} rel err {e:.2e}");
        if e.is_nan() || e > MAX_REL {
            failures.push(format!("{name}: {e:.3e}"));
        }
    }
    assert!(
        failures.is_empty(),
        "{net} values off the CPU ones: {failures:?}"
    );
}

#[test]
fn every_shader_validates_with_naga() {
    let mut checked = 0;
    for (file, source, entries) in shaders::ALL {
        // The conv shader is completed by its tile constants: check every shape it can get.
        let prefixes: Vec<String> = if *file == "conv.wgsl" {
            let mut p: Vec<String> = [1, 3, 5, 7]
                .iter()
                .flat_map(|&k| {
                    [1, 4, 9, 60].iter().flat_map(move |&c| {
                        [[3, 3, 3], [64, 64, 64]].map(|d| TileShape::choose(k, c, d).wgsl_prefix())
                    })
                })
                .collect();
            p.sort();
            p.dedup();
            p
        } else {
            vec![String::new()]
        };
        for prefix in prefixes {
            let text = format!("{prefix}{source}");
            let module = naga::front::wgsl::parse_str(&text)
                .unwrap_or_else(|e| panic!("{file} does not parse:\n{}", e.emit_to_string(&text)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::empty(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{file} does not validate ({prefix}): {e:?}"));
            for entry in *entries {
                assert!(
                    module.entry_points.iter().any(|ep| ep.name == *entry),
                    "{file} has no entry point {entry}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 5);
}

#[test]
fn adapters_are_listed_best_first() {
    let list = gpu::list_adapters();
    if list.is_empty()
        && !adapter_required(&KernelError::NoAdapter {
            policy: AdapterPolicy::Any,
            seen: Vec::new(),
        })
    {
        return;
    }
    eprintln!("adapters: {list:#?}");
    let first_soft = list.iter().position(|a| a.software).unwrap_or(list.len());
    assert!(
        list[first_soft..].iter().all(|a| a.software),
        "hardware listed after software"
    );
    // `auto` never takes a software adapter.
    assert_eq!(gpu::hardware_adapter().is_some(), first_soft > 0);
}

/// Every op of both networks: each intermediate value on the GPU against the CPU's.
#[test]
fn every_value_of_both_networks_matches_cpu() {
    let bundle = tiny();
    let Some(mut g) = gpu_all_values(&bundle) else {
        return;
    };
    eprintln!("adapter: {}", g.adapter());
    let unet_in = cube(bundle.unet_input_dims(), 1);
    let mut cpu = HashMap::new();
    let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
        cpu.insert(v.name.clone(), d.to_vec());
    };
    UNet::new(&bundle).forward(unet_in.as_slice().expect("standard"), Some(&mut obs));
    assert!(cpu.len() >= 15, "only {} U-Net values", cpu.len());
    let gpu_vals = g.unet_values(&unet_in).expect("GPU U-Net runs");
    compare_all("unet", &cpu, &gpu_vals);

    let s = bundle.e3cnn_input_size();
    let e3_in = cube([s; 3], 2);
    let mut cpu = HashMap::new();
    let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
        cpu.insert(v.name.clone(), d.to_vec());
    };
    E3Cnn::new(&bundle).forward(e3_in.as_slice().expect("standard"), Some(&mut obs));
    assert!(cpu.len() >= 15, "only {} E3CNN values", cpu.len());
    let gpu_vals = g.e3cnn_values(&e3_in).expect("GPU E3CNN runs");
    compare_all("e3cnn", &cpu, &gpu_vals);
}

/// The production path (reused buffers, fused conv+ELU, one submission)
/// through the `Backend` interface, twice with different inputs.
#[test]
fn whole_networks_match_cpu_through_the_engine() {
    let bundle = tiny();
    let mut gpu = match Engine::new(BackendKind::Gpu, &bundle) {
        Ok(e) => e,
        Err(e) if !adapter_required(&e) => return,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(gpu.kind(), BackendKind::Gpu);
    assert!(gpu.adapter().is_some());
    let mut cpu = CpuBackend::new(&bundle);
    for seed in [3, 4] {
        let x = cube(bundle.unet_input_dims(), seed);
        let a = gpu.segment(&x).expect("GPU segments");
        let b = cpu.segment(&x).expect("CPU segments");
        let e = rel_err(
            a.probabilities.as_slice().expect("standard"),
            b.probabilities.as_slice().expect("standard"),
        );
        eprintln!("probabilities rel err {e:.2e}");
        assert!(e <= MAX_REL, "probabilities off by {e:.3e}");
        let s = bundle.e3cnn_input_size();
        let c = cube([s; 3], seed + 10);
        let a = gpu.rotation_axes(&c).expect("GPU E3CNN");
        let b = cpu.rotation_axes(&c).expect("CPU E3CNN");
        let fa: Vec<f32> = [a.e_x, a.e_y, a.e_z].concat();
        let fb: Vec<f32> = [b.e_x, b.e_y, b.e_z].concat();
        let e = rel_err(&fa, &fb);
        eprintln!("axes rel err {e:.2e}: {fa:?}");
        assert!(e <= MAX_REL, "axes {fa:?} vs {fb:?}");
    }
    assert!(gpu.take_fallback_notice().is_none());
    // Bad input is the caller's error, not a device failure.
    let wrong = Array3::<f32>::zeros((2, 2, 2));
    assert!(matches!(
        gpu.segment(&wrong),
        Err(KernelError::InputShape { .. })
    ));
    let mut nan = cube(bundle.unet_input_dims(), 5);
    nan[[0, 0, 0]] = f32::NAN;
    assert!(matches!(
        gpu.segment(&nan),
        Err(KernelError::NonFiniteInput)
    ));
    assert_eq!(gpu.kind(), BackendKind::Gpu);
    assert!(gpu.take_fallback_notice().is_none());
}

#[test]
fn device_loss_falls_back_to_the_cpu() {
    let bundle = tiny();
    let mut engine = match Engine::new(BackendKind::Gpu, &bundle) {
        Ok(e) => e,
        Err(e) if !adapter_required(&e) => return,
        Err(e) => panic!("{e}"),
    };
    let x = cube(bundle.unet_input_dims(), 7);
    engine.segment(&x).expect("GPU segments");
    let Engine::Gpu(inner) = &mut engine else {
        panic!("not a GPU engine");
    };
    inner
        .gpu()
        .expect("GPU still in use")
        .simulate_device_loss();
    let after = engine.segment(&x).expect("answered by the CPU");
    let want = CpuBackend::new(&bundle).segment(&x).expect("CPU segments");
    assert_eq!(
        after.probabilities, want.probabilities,
        "not the CPU's answer"
    );
    let notice = engine
        .take_fallback_notice()
        .expect("the switch is reported");
    eprintln!("{notice}");
    assert!(notice.contains("CPU"), "{notice}");
    assert_eq!(engine.kind(), BackendKind::Cpu);
    assert!(engine.adapter().is_none());
    assert!(
        engine.describe().contains("fallback"),
        "{}",
        engine.describe()
    );
    // Reported once; later calls stay on the CPU quietly.
    let s = bundle.e3cnn_input_size();
    engine.rotation_axes(&cube([s; 3], 8)).expect("CPU E3CNN");
    assert!(engine.take_fallback_notice().is_none());
}

/// Convolution shapes the fixture does not have: every kernel size the
/// bundle format allows, odd grids, channel counts off the tile sizes,
/// zero input slices, fused ELU.
#[test]
fn convolutions_match_cpu_across_shapes() {
    let cases: &[(usize, usize, usize, [usize; 3], bool)] = &[
        (1, 3, 5, [5, 6, 7], false),
        (3, 5, 17, [7, 5, 9], true),
        (5, 6, 9, [6, 6, 6], false),
        (7, 2, 3, [9, 8, 5], false),
        (3, 1, 4, [3, 3, 3], true),
    ];
    for (case, &(k, c_in, c_out, dims, elu)) in cases.iter().enumerate() {
        let k3 = k * k * k;
        let mut w: Vec<f32> = noise(c_out * c_in * k3, 100 + case as u64)
            .iter()
            .map(|v| v - 0.5)
            .collect();
        // Zero whole (co, ci) slices, as parity rules do.
        for co in 0..c_out {
            for ci in 0..c_in {
                if (co + 2 * ci) % 3 == 0 {
                    w[(co * c_in + ci) * k3..][..k3].fill(0.0);
                }
            }
        }
        let self_conn: Vec<f32> = noise(c_out * c_in, 200 + case as u64);
        let bias: Vec<f32> = noise(c_out, 300 + case as u64);
        let n: usize = dims.iter().product();
        let x: Vec<f32> = noise(c_in * n, 400 + case as u64);
        let sc = (case % 2 == 0).then_some(&self_conn[..]);
        let spec = ConvSpec {
            centre: sc,
            bias: Some(&bias),
            ..ConvSpec::new(&w, c_out, c_in, k)
        };
        let got = match gpu::conv3d_once(AdapterPolicy::Any, &spec, &x, dims, elu.then_some(1.0)) {
            Ok(v) => v,
            Err(e) if !adapter_required(&e) => return,
            Err(e) => panic!("{e}"),
        };
        let op = ConvOp::new(&spec, dims, None);
        let mut want = vec![0.0f32; c_out * n];
        let mut scratch = Default::default();
        op.forward_elu(&x, dims, &mut want, &mut scratch, elu.then_some(1.0));
        let e = rel_err(&got, &want);
        eprintln!("k={k} {c_in}->{c_out} {dims:?} elu={elu}: rel err {e:.2e}");
        assert!(e <= MAX_REL, "case {case}: conv off by {e:.3e}");
    }
}

/// The GPU answer of `engine` for the U-Net and the E3CNN against the CPU's
/// for inputs of `seed`, at the parity tolerance.
fn matches_cpu(engine: &mut Engine, bundle: &Bundle, seed: u64) {
    let x = cube(bundle.unet_input_dims(), seed);
    let a = engine.segment(&x).expect("GPU segments");
    let b = CpuBackend::new(bundle).segment(&x).expect("CPU segments");
    let e = rel_err(
        a.probabilities.as_slice().expect("standard"),
        b.probabilities.as_slice().expect("standard"),
    );
    assert!(e <= MAX_REL, "seed {seed}: probabilities off by {e:.3e}");
    let s = bundle.e3cnn_input_size();
    let c = cube([s; 3], seed + 10);
    let a = engine.rotation_axes(&c).expect("GPU E3CNN");
    let b = CpuBackend::new(bundle)
        .rotation_axes(&c)
        .expect("CPU E3CNN");
    let fa: Vec<f32> = [a.e_x, a.e_y, a.e_z].concat();
    let fb: Vec<f32> = [b.e_x, b.e_y, b.e_z].concat();
    let e = rel_err(&fa, &fb);
    assert!(e <= MAX_REL, "seed {seed}: axes {fa:?} vs {fb:?}");
}

fn shared_device_of(engine: &mut Engine) -> GpuDevice {
    let Engine::Gpu(inner) = engine else {
        panic!("not a GPU engine");
    };
    inner.gpu().expect("GPU still in use").device().clone()
}

/// The factory every worker builds its engine through (engine's `Model`):
/// `None` where a developer machine has no adapter.
fn gpu_factory(bundle: &Arc<Bundle>) -> Option<(EngineFactory, Engine)> {
    let factory = EngineFactory::new(BackendKind::Gpu, bundle.clone());
    match factory.engine() {
        Ok(e) => Some((factory, e)),
        Err(e) if !adapter_required(&e) => None,
        Err(e) => panic!("{e}"),
    }
}

/// Workers built from one factory, on their own threads at once (building
/// and running), share one device and one pipeline cache, and each still
/// answers as the CPU does.
#[test]
fn workers_share_one_device_and_run_concurrently() {
    let bundle = Arc::new(tiny());
    let Some((factory, mut first)) = gpu_factory(&bundle) else {
        return;
    };
    let slot = factory
        .device_slot()
        .expect("a GPU factory has a device slot");
    let device = slot.current().expect("opened by the first engine");
    assert!(shared_device_of(&mut first).same_device(&device));
    let compiled = device.pipelines_compiled();
    assert!(compiled > 0);
    let workers = 3;
    let engines: Vec<Engine> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let (factory, bundle) = (&factory, &bundle);
                s.spawn(move || {
                    let mut engine = factory.engine().expect("engine on the shared device");
                    for round in 0..2 {
                        matches_cpu(&mut engine, bundle, 20 + 2 * w + round);
                    }
                    engine
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("worker thread"))
            .collect()
    });
    assert_eq!(slot.opened(), 1, "one device for {} workers", workers + 1);
    assert_eq!(
        device.pipelines_compiled(),
        compiled,
        "later workers compiled pipelines again"
    );
    for mut e in engines {
        assert_eq!(e.kind(), BackendKind::Gpu);
        assert!(e.take_fallback_notice().is_none());
        assert!(shared_device_of(&mut e).same_device(&device));
    }
    // The first worker, idle meanwhile, still answers.
    matches_cpu(&mut first, &bundle, 40);
}

/// Two backends on one device, outside any factory, from two threads at once.
#[test]
fn backends_on_one_device_run_concurrently_from_two_threads() {
    let bundle = tiny();
    let device = match GpuDevice::open(AdapterPolicy::Any) {
        Ok(d) => d,
        Err(e) if !adapter_required(&e) => return,
        Err(e) => panic!("{e}"),
    };
    let mut a = Engine::gpu_on(&bundle, &device).expect("first backend");
    let compiled = device.pipelines_compiled();
    let mut b = Engine::gpu_on(&bundle, &device).expect("second backend");
    assert_eq!(device.pipelines_compiled(), compiled);
    std::thread::scope(|s| {
        let bundle = &bundle;
        let ta = s.spawn(move || {
            for seed in [50, 51, 52] {
                matches_cpu(&mut a, bundle, seed);
            }
        });
        let tb = s.spawn(move || {
            for seed in [60, 61, 62] {
                matches_cpu(&mut b, bundle, seed);
            }
        });
        ta.join().expect("thread a");
        tb.join().expect("thread b");
    });
}

/// The shared device lost: every engine on it answers on the CPU, each
/// reporting the device loss once, and none uses the GPU again; an engine
/// built afterwards gets a freshly opened device instead of the dead one.
#[test]
fn losing_the_shared_device_fails_every_worker_over_to_the_cpu() {
    let bundle = Arc::new(tiny());
    let Some((factory, first)) = gpu_factory(&bundle) else {
        return;
    };
    let mut engines = vec![first];
    for _ in 0..2 {
        engines.push(factory.engine().expect("engine on the shared device"));
    }
    let slot = factory.device_slot().expect("device slot");
    let device = slot.current().expect("opened");
    let x = cube(bundle.unet_input_dims(), 70);
    let want = CpuBackend::new(&bundle).segment(&x).expect("CPU segments");
    engines[0].segment(&x).expect("GPU segments");
    device.simulate_loss();
    assert!(device.is_lost());
    for (i, e) in engines.iter_mut().enumerate() {
        let got = e.segment(&x).expect("answered by the CPU");
        assert_eq!(
            got.probabilities, want.probabilities,
            "worker {i}: not the CPU's answer"
        );
        let notice = e.take_fallback_notice().expect("the switch is reported");
        assert!(
            notice.contains("device lost") && notice.contains("CPU"),
            "worker {i}: {notice}"
        );
        assert_eq!(e.kind(), BackendKind::Cpu);
        assert!(e.adapter().is_none());
        e.segment(&x).expect("still the CPU");
        assert!(e.take_fallback_notice().is_none());
    }
    assert_eq!(slot.opened(), 1);
    let mut later = factory.engine().expect("a worker rebuilt after the loss");
    assert_eq!(slot.opened(), 2, "the dead device was handed out again");
    assert_eq!(later.kind(), BackendKind::Gpu);
    assert!(!shared_device_of(&mut later).same_device(&device));
    matches_cpu(&mut later, &bundle, 71);
}

/// Device loss makes even a backend built on the dead device fail over at
/// once, with the device's error, rather than run on it.
#[test]
fn a_backend_on_a_lost_device_reports_the_loss() {
    let bundle = tiny();
    let device = match GpuDevice::open(AdapterPolicy::Any) {
        Ok(d) => d,
        Err(e) if !adapter_required(&e) => return,
        Err(e) => panic!("{e}"),
    };
    let mut gpu = GpuBackend::on_device(&bundle, &device).expect("backend");
    device.simulate_loss();
    let x = cube(bundle.unet_input_dims(), 80);
    assert!(matches!(
        gpu.segment(&x),
        Err(KernelError::DeviceLost { .. })
    ));
    assert!(matches!(
        GpuBackend::on_device(&bundle, &device),
        Err(KernelError::DeviceLost { .. })
    ));
}
