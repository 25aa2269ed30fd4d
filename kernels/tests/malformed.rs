//! Bad bundles are refused whole, with a typed error naming the problem.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use e3pose_kernels::irreps::Irreps;
use e3pose_kernels::{Bundle, BundleError};
use serde_json::Value;

fn fixture() -> PathBuf {
    std::env::var_os("E3POSE_GOLDEN_DIR")
        .map_or_else(
            || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden"),
            PathBuf::from,
        )
        .join("tiny")
}

/// A private copy of the fixture bundle (manifest + weights only).
fn copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    for f in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(fixture().join(f), dir.path().join(f)).expect("copy");
    }
    dir
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut Value)) {
    let p = dir.join("manifest.json");
    let mut v: Value = serde_json::from_slice(&std::fs::read(&p).expect("read")).expect("json");
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).expect("ser")).expect("write");
}

type Weights = BTreeMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>;

fn edit_weights(dir: &Path, f: impl FnOnce(&mut Weights)) {
    let p = dir.join("weights.safetensors");
    let bytes = std::fs::read(&p).expect("read");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse");
    let mut w: Weights = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    f(&mut w);
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = w
        .iter()
        .map(|(n, (d, s, b))| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).expect("view"),
            )
        })
        .collect();
    std::fs::write(&p, safetensors::serialize(views, None).expect("serialize")).expect("write");
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn load_err(dir: &Path) -> BundleError {
    match Bundle::load(dir) {
        Ok(_) => panic!("a bad bundle loaded"),
        Err(e) => {
            eprintln!("refused: {e}");
            e
        }
    }
}

#[test]
fn the_fixture_loads() {
    let d = copy();
    let b = Bundle::load(d.path()).expect("good bundle loads");
    assert_eq!(b.manifest().version, 1);
}

#[test]
fn wrong_version_and_format() {
    let d = copy();
    edit_manifest(d.path(), |v| v["version"] = 2.into());
    assert!(matches!(
        load_err(d.path()),
        BundleError::Version { found: 2 }
    ));
    let d = copy();
    edit_manifest(d.path(), |v| v["format"] = "something-else".into());
    assert!(matches!(load_err(d.path()), BundleError::Format { .. }));
}

#[test]
fn missing_manifest_or_weights_file() {
    let d = copy();
    std::fs::remove_file(d.path().join("manifest.json")).expect("rm");
    assert!(matches!(load_err(d.path()), BundleError::Io { .. }));
    let d = copy();
    std::fs::remove_file(d.path().join("weights.safetensors")).expect("rm");
    assert!(matches!(load_err(d.path()), BundleError::Io { .. }));
    let d = copy();
    edit_manifest(d.path(), |v| v["weights"] = "../weights.safetensors".into());
    assert!(matches!(
        load_err(d.path()),
        BundleError::WeightsPath { .. }
    ));
}

#[test]
fn missing_tensor() {
    let d = copy();
    edit_weights(d.path(), |w| {
        w.remove("e3cnn.l0.norm1.weight");
    });
    assert!(
        matches!(load_err(d.path()), BundleError::MissingTensor { name } if name == "e3cnn.l0.norm1.weight")
    );
    let d = copy();
    edit_weights(d.path(), |w| {
        w.remove("unet.enc0.conv1.weight");
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::MissingTensor { .. }
    ));
}

#[test]
fn wrong_shape() {
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("unet.enc0.bn.scale").expect("tensor");
        t.1 = vec![t.1[0] + 1];
        t.2.extend_from_slice(&1.0f32.to_le_bytes());
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::TensorShape { .. }
    ));
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("e3cnn.l0.conv1.self_connection").expect("tensor");
        t.1 = vec![t.1.iter().product()];
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::TensorShape { .. }
    ));
}

#[test]
fn wrong_dtype() {
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("unet.head.bias").expect("tensor");
        t.0 = safetensors::Dtype::I32;
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::TensorDtype { .. }
    ));
}

#[test]
fn non_finite_weight() {
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("e3cnn.l1.conv2.kernel").expect("tensor");
        let mut v = f32s(&t.2);
        let k = v.iter().position(|x| *x != 0.0).expect("nonzero");
        v[k] = f32::NAN;
        t.2 = bytes(&v);
    });
    assert!(matches!(load_err(d.path()), BundleError::NonFinite { .. }));
}

#[test]
fn truncated_safetensors() {
    let d = copy();
    let p = d.path().join("weights.safetensors");
    let b = std::fs::read(&p).expect("read");
    std::fs::write(&p, &b[..b.len() / 2]).expect("write");
    assert!(matches!(
        load_err(d.path()),
        BundleError::Safetensors { .. }
    ));
    std::fs::write(&p, &b[..5]).expect("write");
    assert!(matches!(
        load_err(d.path()),
        BundleError::Safetensors { .. }
    ));
}

#[test]
fn unknown_op_and_bad_irreps_and_broken_chain() {
    let d = copy();
    edit_manifest(d.path(), |v| {
        v["e3cnn"]["ops"][1]["type"] = "batchnorm_v2".into()
    });
    assert!(matches!(load_err(d.path()), BundleError::Json { .. }));
    let d = copy();
    edit_manifest(d.path(), |v| v["e3cnn"]["ops"][1]["irreps"] = "4x0q".into());
    assert!(matches!(load_err(d.path()), BundleError::Irreps(_)));
    let d = copy();
    edit_manifest(d.path(), |v| {
        let ops = v["unet"]["ops"].as_array_mut().expect("ops");
        let i = ops
            .iter()
            .position(|o| o["type"] == "concat")
            .expect("concat");
        ops[i]["inputs"] = serde_json::json!(["enc0"]);
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::Graph { net: "unet", .. }
            | BundleError::MissingTensor { .. }
            | BundleError::TensorShape { .. }
    ));
    let d = copy();
    edit_manifest(d.path(), |v| {
        v["e3cnn"]["ops"][3]["inputs"] = serde_json::json!(["nowhere"])
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::Graph { net: "e3cnn", .. }
    ));
    let d = copy();
    edit_manifest(d.path(), |v| v["e3cnn"]["ops"][0]["padding"] = 1.into());
    assert!(matches!(load_err(d.path()), BundleError::Graph { .. }));
}

#[test]
fn absurd_grid_is_refused_not_allocated() {
    let d = copy();
    edit_manifest(d.path(), |v| {
        v["unet"]["input_grid"] = serde_json::json!([4096, 4096, 4096]);
        v["preprocessing"]["unet_grid"] = serde_json::json!([4096, 4096, 4096]);
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::Graph { net: "unet", .. }
    ));
}

#[test]
fn irreps_layout_must_chain() {
    // Same channel count, different order: the norm would scale the wrong copies.
    let d = copy();
    edit_manifest(d.path(), |v| {
        let ops = v["e3cnn"]["ops"].as_array_mut().expect("ops");
        let norm = ops
            .iter_mut()
            .find(|o| o["type"] == "e3norm")
            .expect("norm");
        let ir = Irreps::parse(norm["irreps"].as_str().expect("str")).expect("irreps");
        let mut blocks: Vec<String> = ir
            .blocks()
            .iter()
            .map(|b| format!("{}x{}", b.mul, b.ir))
            .collect();
        blocks.reverse();
        norm["irreps"] = blocks.join("+").into();
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::Graph { net: "e3cnn", .. }
    ));
}

#[test]
fn preprocessing_grid_must_match_the_network() {
    let d = copy();
    edit_manifest(d.path(), |v| {
        v["preprocessing"]["e3cnn_input"] = serde_json::json!([10, 10, 10])
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::Graph {
            net: "preprocessing",
            ..
        }
    ));
}

#[test]
fn kernel_breaking_the_selection_rules() {
    // Put a non-zero weight in a 0e -> 0o block of l0.conv2: no spherical
    // harmonic of parity (-1)^l joins them.
    let d = copy();
    let m: Value =
        serde_json::from_slice(&std::fs::read(d.path().join("manifest.json")).expect("read"))
            .expect("json");
    let op = m["e3cnn"]["ops"]
        .as_array()
        .expect("ops")
        .iter()
        .find(|o| o["output"] == "l0.conv2")
        .expect("l0.conv2")
        .clone();
    let ir_in = Irreps::parse(op["irreps_in"].as_str().expect("str")).expect("irreps");
    let ir_out = Irreps::parse(op["irreps_out"].as_str().expect("str")).expect("irreps");
    let k = op["kernel_size"].as_u64().expect("k") as usize;
    let find = |ir: &Irreps, l: u32, p: i8| {
        ir.blocks()
            .iter()
            .find(|b| b.ir.l == l && b.ir.p == p)
            .expect("block")
            .offset
    };
    let (i, o) = (find(&ir_in, 0, 1), find(&ir_out, 0, -1));
    edit_weights(d.path(), |w| {
        let t = w.get_mut("e3cnn.l0.conv2.kernel").expect("tensor");
        let mut v = f32s(&t.2);
        v[(o * ir_in.dim() + i) * k * k * k] = 0.5;
        t.2 = bytes(&v);
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::SelectionRule { .. }
    ));
}
