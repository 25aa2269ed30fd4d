//! The Rust networks against the Python/e3nn golden fixtures
//! (`train/fixtures/golden/<name>/`: a bundle plus `golden.safetensors`;
//! a sibling `<name>-v1/`, the same weights as a format-version-1 bundle, is
//! held to the same golden values).
//!
//! Metric, per tensor: `max |a − b| / max |b|` (a = Rust, b = golden), must
//! be ≤ 1e-4 for every stored value of both networks (every U-Net value the
//! fixture keeps, every E3CNN value: each conv, norm, gate, pool, the output
//! field and the pooled vectors).

use std::collections::HashMap;
use std::path::PathBuf;

use e3pose_kernels::{Bundle, E3Cnn, UNet};

const MAX_REL: f32 = 1e-4;

fn golden_root() -> PathBuf {
    std::env::var_os("E3POSE_GOLDEN_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden"),
        PathBuf::from,
    )
}

/// (bundle directory, golden values file) pairs.
fn fixtures() -> Vec<(PathBuf, PathBuf)> {
    let root = golden_root();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("golden fixtures missing at {}: {e}", root.display()))
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.join("golden.safetensors").is_file())
        .collect();
    dirs.sort();
    assert!(
        !dirs.is_empty(),
        "no golden fixture under {}",
        root.display()
    );
    let mut out = Vec::new();
    for dir in dirs {
        let golden = dir.join("golden.safetensors");
        let mut v1 = dir.clone().into_os_string();
        v1.push("-v1");
        let v1 = PathBuf::from(v1);
        out.push((dir, golden.clone()));
        if v1.join("manifest.json").is_file() {
            out.push((v1, golden));
        }
    }
    out
}

fn load_golden(path: &std::path::Path) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).expect("golden file");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden parses");
    st.tensors()
        .into_iter()
        .map(|(name, v)| {
            assert_eq!(v.dtype(), safetensors::Dtype::F32);
            let data = v
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (name, (v.shape().to_vec(), data))
        })
        .collect()
}

#[test]
fn both_format_versions_are_covered() {
    let versions: Vec<u32> = fixtures()
        .iter()
        .map(|(d, _)| Bundle::load(d).expect("golden bundle loads").version())
        .collect();
    assert!(
        versions.contains(&1) && versions.contains(&2),
        "{versions:?}"
    );
}

/// `max |a − b| / max |b|`.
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

fn compare(
    prefix: &str,
    got: &HashMap<String, Vec<f32>>,
    golden: &HashMap<String, (Vec<usize>, Vec<f32>)>,
) -> usize {
    let mut checked = 0;
    let mut failures = Vec::new();
    for (key, (_, want)) in golden {
        let Some(name) = key.strip_prefix(prefix) else {
            continue;
        };
        if name == "input" || name == "rotation" {
            continue;
        }
        let have = got
            .get(name)
            .unwrap_or_else(|| panic!("the Rust {prefix} network never produced {name}"));
        let e = rel_err(have, want);
        eprintln!("{key:<24} rel err {e:.2e}");
        if e.is_nan() || e > MAX_REL {
            failures.push(format!("{key}: {e:.3e}"));
        }
        checked += 1;
    }
    assert!(
        failures.is_empty(),
        "values off the golden ones: {failures:?}"
    );
    checked
}

#[test]
fn unet_matches_golden() {
    for (dir, golden) in fixtures() {
        eprintln!("== {}", dir.display());
        let bundle = Bundle::load(&dir).expect("golden bundle loads");
        let golden = load_golden(&golden);
        let mut net = UNet::new(&bundle);
        let mut got = HashMap::new();
        let input = &golden["unet.input"].1;
        let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
            got.insert(v.name.clone(), d.to_vec());
        };
        net.forward(input, Some(&mut obs));
        let n = compare("unet.", &got, &golden);
        assert!(n >= 5, "only {n} U-Net values compared");
        // Without an observer conv+ELU pairs run fused: same probabilities.
        let fast = net.forward(input, None).to_vec();
        let e = rel_err(&fast, &golden["unet.probs"].1);
        assert!(e <= MAX_REL, "fused U-Net probs off by {e:.2e}");
    }
}

#[test]
fn e3cnn_matches_golden() {
    for (dir, golden) in fixtures() {
        eprintln!("== {}", dir.display());
        let bundle = Bundle::load(&dir).expect("golden bundle loads");
        let golden = load_golden(&golden);
        let mut net = E3Cnn::new(&bundle);
        let mut got = HashMap::new();
        let input = &golden["e3cnn.input"].1;
        let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
            got.insert(v.name.clone(), d.to_vec());
        };
        let out = net.forward(input, Some(&mut obs));
        let n = compare("e3cnn.", &got, &golden);
        assert!(n >= 8, "only {n} E3CNN values compared");
        let want = &golden["e3cnn.vectors"].1;
        let flat: Vec<f32> = out.iter().flatten().copied().collect();
        assert!(
            rel_err(&flat, want) <= MAX_REL,
            "vectors {flat:?} vs {want:?}"
        );
        // Without an observer each norm is folded into its gate: same vectors.
        let fused: Vec<f32> = net.forward(input, None).iter().flatten().copied().collect();
        assert!(
            rel_err(&fused, want) <= MAX_REL,
            "fused vectors {fused:?} vs {want:?}"
        );
    }
}

/// The same fixture with every 5-tap conv forced through each Winograd
/// variant (the default picks them only on planes of 16² and up) and the
/// tap-wise path (the default on grids of side 8 and less).
#[test]
fn e3cnn_matches_golden_with_winograd_and_tapwise() {
    use e3pose_kernels::conv::Algorithm;
    for (dir, golden) in fixtures() {
        eprintln!("== {}", dir.display());
        let bundle = Bundle::load(&dir).expect("golden bundle loads");
        let golden = load_golden(&golden);
        for algo in [
            Algorithm::Winograd2d,
            Algorithm::Winograd3d,
            Algorithm::Tapwise,
        ] {
            let mut net = E3Cnn::with_algorithm(&bundle, Some(algo));
            assert!(
                net.conv_algorithms()
                    .iter()
                    .any(|(_, a)| *a == algo.family()),
                "{algo:?} not used"
            );
            let mut got = HashMap::new();
            let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
                got.insert(v.name.clone(), d.to_vec());
            };
            net.forward(&golden["e3cnn.input"].1, Some(&mut obs));
            eprintln!("-- {algo:?}");
            let n = compare("e3cnn.", &got, &golden);
            assert!(n >= 8);
        }
    }
}

/// The shipped model runs its 4³ level tap by tap by default (and only
/// there: the 8³ and larger levels stay on the strip and Winograd paths).
#[test]
fn default_model_runs_its_smallest_level_tap_by_tap() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let bundle = Bundle::load(&dir).expect("default bundle loads");
    let net = E3Cnn::new(&bundle);
    let algos = net.conv_algorithms();
    let tapwise: Vec<&str> = algos
        .iter()
        .filter(|(_, a)| *a == "tapwise")
        .map(|(n, _)| n.as_str())
        .collect();
    assert_eq!(tapwise, ["l3.conv1", "l3.conv2"], "{algos:?}");
}

/// `n` values in [0, 1) from a xorshift64 stream: reproducible test input.
fn uniform_input(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

/// The shipped light model has three folded concats and conv+ELU pairs at
/// every level: its fused schedule (buffers shared by liveness across the
/// folded steps) must give what the node-by-node run gives.
#[test]
fn fused_unet_schedule_matches_node_by_node_on_the_default_model() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let bundle = Bundle::load(&dir).expect("the shipped model loads");
    let mut net = UNet::new(&bundle);
    let n: usize = net.input_dims().iter().product();
    let input = uniform_input(n, 0x2545_f491_4f6c_dd1d);
    let mut seen = 0;
    let mut obs = |_: &e3pose_kernels::graph::ValueInfo, _: &[f32]| seen += 1;
    let node_by_node = net.forward(&input, Some(&mut obs)).to_vec();
    assert!(seen > 20, "the observer saw only {seen} values");
    let fused = net.forward(&input, None).to_vec();
    let e = rel_err(&fused, &node_by_node);
    assert!(
        e <= 1e-5,
        "fused U-Net probabilities off the node-by-node ones by {e:.2e}"
    );
    // Run again: a stale buffer from the previous call must not leak in.
    let again = net.forward(&input, None).to_vec();
    assert_eq!(
        again, fused,
        "a second fused forward differs from the first"
    );
}

/// The engine leaves the weights of structurally-zero input channels out of
/// its convolutions. Every channel the analysis calls zero must be exactly
/// zero in a real forward, and the analysis must find some (the first
/// block's 0o, 1e and 2o channels), else this test proves nothing.
#[test]
fn channels_left_out_as_structurally_zero_are_exactly_zero() {
    let mut dirs: Vec<PathBuf> = fixtures().into_iter().map(|(d, _)| d).collect();
    dirs.push(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default"));
    for dir in dirs {
        let bundle = Bundle::load(&dir).expect("bundle loads");
        let zero: HashMap<String, Vec<bool>> =
            e3pose_kernels::net::structurally_zero_channels(&bundle)
                .into_iter()
                .collect();
        let flagged = zero
            .get("l0.gate1")
            .map_or(0, |z| z.iter().filter(|&&z| z).count());
        assert!(
            flagged > 0,
            "{}: no zero channel found after the first gate (l0.gate1)",
            dir.display()
        );
        let mut net = E3Cnn::new(&bundle);
        let n = net.input_size().pow(3);
        let input = uniform_input(n, 0x9e37_79b9_7f4a_7c15);
        let mut wrong = Vec::new();
        let mut obs = |v: &e3pose_kernels::graph::ValueInfo, data: &[f32]| {
            let Some(z) = zero.get(&v.name) else {
                return;
            };
            let per = data.len() / v.channels.max(1);
            for (c, _) in z.iter().enumerate().filter(|(_, z)| **z) {
                if data[c * per..(c + 1) * per].iter().any(|&x| x != 0.0) {
                    wrong.push(format!("{} channel {c}", v.name));
                }
            }
        };
        net.forward(&input, Some(&mut obs));
        assert!(
            wrong.is_empty(),
            "{}: called zero but not: {wrong:?}",
            dir.display()
        );
    }
}

/// The shipped model against its own golden (`models/default/golden.safetensors`,
/// written by `python -m e3pose_train.reference_outputs --golden`): a real
/// held-out navigator's U-Net input and the float64 PyTorch values on it (the
/// brain probability on the whole grid, the first block on the up path,
/// `dec2`, whose BatchNorm has channels of variance ~1e-10, and the
/// bottleneck `enc3`), and its E3CNN crop with the float64 e3nn values (the
/// deepest gate and the pooled vectors). Same metric and bound as the random
/// fixtures; every value the golden keeps is compared.
#[test]
fn default_model_matches_its_golden() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let bundle = Bundle::load(&dir).expect("the shipped model loads");
    let golden = load_golden(&dir.join("golden.safetensors"));
    let mut failures = Vec::new();
    let mut check = |key: &str, have: &[f32]| {
        let want = &golden
            .get(key)
            .unwrap_or_else(|| panic!("golden has no {key}"))
            .1;
        let e = rel_err(have, want);
        eprintln!("{key:<24} rel err {e:.2e}");
        if e.is_nan() || e > MAX_REL {
            failures.push(format!("{key}: {e:.3e}"));
        }
    };
    let mut keys: Vec<&String> = golden.keys().collect();
    keys.sort();

    let mut unet = UNet::new(&bundle);
    let mut got = HashMap::new();
    let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
        got.insert(v.name.clone(), d.to_vec());
    };
    let input = &golden["unet.input"].1;
    assert_eq!(input.len(), unet.input_dims().iter().product::<usize>());
    unet.forward(input, Some(&mut obs));
    let n = input.len();
    // probs is [classes, X, Y, Z]: class 1 is the brain
    let brain = |probs: &[f32]| probs[n..2 * n].to_vec();
    let mut compared = 0;
    for key in keys.iter().filter_map(|k| k.strip_prefix("unet.")) {
        match key {
            "input" => continue,
            "probs_brain" => check("unet.probs_brain", &brain(&got["probs"])),
            name => check(
                &format!("unet.{name}"),
                got.get(name)
                    .unwrap_or_else(|| panic!("the Rust U-Net never produced {name}")),
            ),
        }
        compared += 1;
    }
    assert!(compared >= 3, "only {compared} U-Net values compared");
    // Without an observer conv+ELU pairs run fused: the same probabilities.
    let fused = brain(unet.forward(input, None));
    check("unet.probs_brain", &fused);

    let mut e3 = E3Cnn::new(&bundle);
    let mut got = HashMap::new();
    let mut obs = |v: &e3pose_kernels::graph::ValueInfo, d: &[f32]| {
        got.insert(v.name.clone(), d.to_vec());
    };
    let crop = &golden["e3cnn.input"].1;
    assert_eq!(crop.len(), e3.input_size().pow(3));
    let out = e3.forward(crop, Some(&mut obs));
    let mut compared = 0;
    for key in keys.iter().filter_map(|k| k.strip_prefix("e3cnn.")) {
        if key == "input" {
            continue;
        }
        check(
            &format!("e3cnn.{key}"),
            got.get(key)
                .unwrap_or_else(|| panic!("the Rust E3CNN never produced {key}")),
        );
        compared += 1;
    }
    assert!(compared >= 2, "only {compared} E3CNN values compared");
    let flat: Vec<f32> = out.iter().flatten().copied().collect();
    check("e3cnn.vectors", &flat);
    // Without an observer each norm is folded into its gate: the same vectors.
    let fused: Vec<f32> = e3.forward(crop, None).iter().flatten().copied().collect();
    check("e3cnn.vectors", &fused);
    assert!(
        failures.is_empty(),
        "the shipped model is off its golden: {failures:?}"
    );
}
