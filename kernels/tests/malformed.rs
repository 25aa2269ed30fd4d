//! Bad bundles are refused whole, with a typed error naming the problem.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use e3pose_kernels::irreps::Irreps;
use e3pose_kernels::{Bundle, BundleError, InstructionFault};
use serde_json::Value;

fn golden_dir() -> PathBuf {
    std::env::var_os("E3POSE_GOLDEN_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden"),
        PathBuf::from,
    )
}

/// A private copy of a fixture bundle (manifest + weights only).
fn copy_of(name: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    for f in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(golden_dir().join(name).join(f), dir.path().join(f)).expect("copy");
    }
    dir
}

/// The format-version-2 fixture (compact E3CNN kernels).
fn copy() -> tempfile::TempDir {
    copy_of("tiny")
}

/// The same weights as a format-version-1 bundle (dense E3CNN kernels).
fn copy_v1() -> tempfile::TempDir {
    copy_of("tiny-v1")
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
    assert_eq!(b.version(), 2);
    let d = copy_v1();
    let b = Bundle::load(d.path()).expect("good version-1 bundle loads");
    assert_eq!(b.version(), 1);
}

#[test]
fn wrong_version_and_format() {
    let d = copy();
    edit_manifest(d.path(), |v| v["version"] = 3.into());
    assert!(matches!(
        load_err(d.path()),
        BundleError::Version { found: 3 }
    ));
    let d = copy();
    edit_manifest(d.path(), |v| v["version"] = 0.into());
    assert!(matches!(
        load_err(d.path()),
        BundleError::Version { found: 0 }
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
    let d = copy_v1();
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

/// `e3cnn.output_convention` is read typed: the rotation rule by name
/// (absent, or no convention at all: the default). A convention that is not
/// an object, names an unknown rule, or lists the heads in another order is
/// refused at load, with a message naming it.
#[test]
fn output_convention_is_typed_and_checked() {
    use e3pose_kernels::manifest::RotationRuleName;
    type Edit<'a> = &'a dyn Fn(&mut Value);
    let loaded = |edit: &dyn Fn(&mut Value)| {
        let d = copy();
        edit_manifest(d.path(), edit);
        let b = Bundle::load(d.path()).expect("bundle loads");
        b.manifest().e3cnn.output_convention.clone()
    };
    let default = RotationRuleName::SvdPseudovectorSign;
    let shipped = loaded(&|_| {});
    assert_eq!(shipped.rotation, default);
    assert_eq!(
        shipped.rows.as_deref(),
        Some(&["e_x", "e_y", "e_z"].map(String::from)[..])
    );
    // The untyped view reads as the field did.
    assert_eq!(shipped.as_json()["rotation"], "svd_pseudovector_sign");
    let cross =
        loaded(&|v| v["e3cnn"]["output_convention"]["rotation"] = "svd_cross_vectors".into());
    assert_eq!(cross.rotation, RotationRuleName::SvdCrossVectors);
    let unnamed = loaded(&|v| {
        v["e3cnn"]["output_convention"]
            .as_object_mut()
            .expect("object")
            .remove("rotation");
    });
    assert_eq!(unnamed.rotation, default);
    for none in [
        &(|v: &mut Value| v["e3cnn"]["output_convention"] = Value::Null) as &dyn Fn(&mut Value),
        &|v: &mut Value| {
            v["e3cnn"]
                .as_object_mut()
                .expect("object")
                .remove("output_convention");
        },
    ] {
        let c = loaded(none);
        assert_eq!(c.rotation, default);
        assert!(c.as_json().is_null());
    }
    let refusals: [(Edit<'_>, &str); 4] = [
        (
            &|v| v["e3cnn"]["output_convention"] = "svd_cross_vectors".into(),
            "not an object",
        ),
        (
            &|v| v["e3cnn"]["output_convention"]["rotation"] = "svd".into(),
            "rotation rule \"svd\" is not known",
        ),
        (
            &|v| {
                v["e3cnn"]["output_convention"]["rotation"] =
                    serde_json::json!(["svd_cross_vectors"])
            },
            "is not a name",
        ),
        (
            &|v| v["e3cnn"]["output_convention"]["rows"] = serde_json::json!(["e_z", "e_y", "e_x"]),
            "rows",
        ),
    ];
    for (edit, want) in refusals {
        let d = copy();
        edit_manifest(d.path(), edit);
        match load_err(d.path()) {
            BundleError::Json { source, .. } => {
                let why = source.to_string();
                assert!(why.contains("e3cnn.output_convention"), "{why}");
                assert!(why.contains(want), "{why}");
            }
            other => panic!("expected a manifest error, got {other:?}"),
        }
    }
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
    // Put a non-zero weight in a 0e -> 0o block of l0.conv2 (a dense,
    // version-1 kernel): no spherical harmonic of parity (-1)^l joins them.
    let d = copy_v1();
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

// ---------------------------------------------------------------- version 2

/// Applies `f` to the compact e3conv op that writes `output`.
fn edit_conv(dir: &Path, output: &str, f: impl FnOnce(&mut Value)) {
    edit_manifest(dir, |v| {
        let op = v["e3cnn"]["ops"]
            .as_array_mut()
            .expect("ops")
            .iter_mut()
            .find(|o| o["output"] == output)
            .expect("op");
        f(op);
    });
}

fn instruction_fault(dir: &Path) -> InstructionFault {
    match load_err(dir) {
        BundleError::Instruction { fault, .. } => fault,
        other => panic!("expected an instruction error, got {other:?}"),
    }
}

#[test]
fn compact_bad_instruction_index() {
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        op["instructions"][0]["i_in"] = 99.into()
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::BlockOutOfRange { i_in: 99, .. }
    ));
    let d = copy();
    edit_conv(d.path(), "l1.conv1", |op| {
        op["instructions"][2]["i_out"] = 40.into()
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::BlockOutOfRange { i_out: 40, .. }
    ));
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        op["instructions"][0]["i_in"] = (-1).into()
    });
    assert!(matches!(load_err(d.path()), BundleError::Json { .. }));
}

#[test]
fn compact_wrong_parity() {
    // l0.conv2: 0e (input block 0) x Y0 -> 0e is allowed; aim it at the 0o
    // block instead (and list that pair, so only the parity rule can object).
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        let out = Irreps::parse(op["irreps_out"].as_str().expect("str")).expect("irreps");
        let j0o = out
            .blocks()
            .iter()
            .position(|b| b.ir.l == 0 && b.ir.p == -1)
            .expect("0o block");
        let ins = op["instructions"]
            .as_array_mut()
            .expect("list")
            .iter_mut()
            .find(|i| i["i_in"] == 0 && i["l_sh"] == 0)
            .expect("0e x Y0");
        ins["i_out"] = j0o.into();
        op["nonzero_blocks"]
            .as_array_mut()
            .expect("nz")
            .push(serde_json::json!([0, j0o]));
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::Parity { l_sh: 0, .. }
    ));
}

#[test]
fn compact_triangle_degree_duplicate_and_nonzero_blocks() {
    let d = copy();
    edit_conv(d.path(), "l0.conv1", |op| {
        // 0e x Y2 -> 0e: parity fine, triangle not
        op["instructions"][0]["l_sh"] = 2.into();
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::Triangle { l_sh: 2, .. }
    ));
    let d = copy();
    edit_conv(d.path(), "l0.conv1", |op| {
        op["instructions"][0]["l_sh"] = 6.into()
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::ShDegree {
            l_sh: 6,
            sh_lmax: 4
        }
    ));
    let d = copy();
    edit_conv(d.path(), "l1.conv2", |op| {
        let first = op["instructions"][0].clone();
        op["instructions"].as_array_mut().expect("list").push(first);
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::Duplicate
    ));
    let d = copy();
    edit_conv(d.path(), "l1.conv2", |op| {
        let pair = [
            op["instructions"][0]["i_in"].clone(),
            op["instructions"][0]["i_out"].clone(),
        ];
        op["nonzero_blocks"]
            .as_array_mut()
            .expect("nz")
            .retain(|p| p[0] != pair[0] || p[1] != pair[1]);
    });
    assert!(matches!(
        instruction_fault(d.path()),
        InstructionFault::NotInNonzeroBlocks
    ));
    // JSON has no infinities: an overflowing path weight is refused as JSON
    let d = copy();
    let p = d.path().join("manifest.json");
    let text = std::fs::read_to_string(&p).expect("read");
    let m: Value = serde_json::from_str(&text).expect("json");
    let pw = m["e3cnn"]["ops"][0]["instructions"][0]["path_weight"].to_string();
    let needle = format!("\"path_weight\": {pw}");
    assert!(text.contains(&needle), "{needle}");
    std::fs::write(&p, text.replacen(&needle, "\"path_weight\": 1e999", 1)).expect("write");
    assert!(matches!(load_err(d.path()), BundleError::Json { .. }));
}

#[test]
fn compact_encoding_must_be_unambiguous() {
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        op["kernel"] = "e3cnn.l0.conv2.kernel".into()
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::KernelEncoding { .. }
    ));
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        op.as_object_mut().expect("obj").remove("instructions");
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::KernelEncoding { .. }
    ));
    let d = copy();
    edit_conv(d.path(), "l0.conv2", |op| {
        op["kernel_encoding"] = "dense_fp16".into()
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::KernelEncoding { .. }
    ));
    // version 1 has no compact encoding
    let d = copy();
    edit_manifest(d.path(), |v| v["version"] = 1.into());
    assert!(matches!(
        load_err(d.path()),
        BundleError::KernelEncoding { .. }
    ));
    let d = copy();
    edit_manifest(d.path(), |v| {
        v["e3cnn"]
            .as_object_mut()
            .expect("obj")
            .remove("num_radial_basis");
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::KernelEncoding { .. }
    ));
}

#[test]
fn compact_missing_or_misshapen_basis() {
    let name = "e3cnn.basis.angular.1.1.1";
    let d = copy();
    edit_weights(d.path(), |w| {
        w.remove(name);
    });
    assert!(matches!(load_err(d.path()), BundleError::MissingTensor { name: n } if n == name));
    let d = copy();
    edit_weights(d.path(), |w| {
        w.remove("e3cnn.basis.radial");
    });
    assert!(
        matches!(load_err(d.path()), BundleError::MissingTensor { name: n } if n == "e3cnn.basis.radial")
    );
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut(name).expect("tensor");
        t.1.swap(0, 2); // [3, 3, 5, 5, 5] -> [5, 3, 3, 5, 5]
    });
    assert!(matches!(load_err(d.path()), BundleError::TensorShape { name: n, .. } if n == name));
    // the basis is F64; an F32 copy is refused, not reinterpreted
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("e3cnn.basis.radial").expect("tensor");
        let v: Vec<f32> =
            t.2.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                .collect();
        t.0 = safetensors::Dtype::F32;
        t.2 = bytes(&v);
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::TensorDtype {
            expected: "F64",
            ..
        }
    ));
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut(name).expect("tensor");
        t.2[8..16].copy_from_slice(&f64::NAN.to_le_bytes());
    });
    assert!(
        matches!(load_err(d.path()), BundleError::NonFinite { name: n, index: 1 } if n == name)
    );
}

#[test]
fn compact_radial_weights_shape_and_values() {
    let d = copy();
    edit_conv(d.path(), "l1.conv1", |op| {
        op["instructions"].as_array_mut().expect("list").pop();
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::TensorShape { name, .. } if name == "e3cnn.l1.conv1.radial_weights"
    ));
    let d = copy();
    edit_weights(d.path(), |w| {
        let t = w.get_mut("e3cnn.l1.conv2.radial_weights").expect("tensor");
        let mut v = f32s(&t.2);
        v[3] = f32::INFINITY;
        t.2 = bytes(&v);
    });
    assert!(matches!(
        load_err(d.path()),
        BundleError::NonFinite { index: 3, .. }
    ));
}
