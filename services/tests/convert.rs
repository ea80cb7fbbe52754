//! `aligndrive convert` end to end: `.pth` -> safetensors -> strict validation against
//! `config/tiny.toml`.
//!
//! The complete checkpoint is built at test time from whatever `gen-weights` produces for the
//! tiny configuration (so the test follows the model's tensor names as they change), written as a
//! `.pth` by the test-only writer of `aligndrive-checkpoint` (torch is not available in CI; the
//! reader itself is tested on files written by `torch.save`, `tests/fixtures/pth`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use aligndrive_checkpoint::writer::{PthTensor, PthValues, Wrap, write_pth};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tiny_toml() -> PathBuf {
    root().join("config/tiny.toml")
}

/// A fresh scratch directory for one test, removed when it drops.
fn dir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("aligndrive-convert-")
        .tempdir()
        .unwrap()
}

fn aligndrive(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(args)
        .output()
        .expect("run aligndrive")
}

fn convert(input: &Path, output: &Path) -> Output {
    aligndrive(&[
        "convert",
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
        "--config",
        tiny_toml().to_str().unwrap(),
    ])
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// name -> (dtype, shape, raw bytes) of a safetensors file.
fn read_st(path: &Path) -> BTreeMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.iter()
        .map(|(n, v)| {
            (
                n.to_string(),
                (v.dtype(), v.shape().to_vec(), v.data().to_vec()),
            )
        })
        .collect()
}

/// The tiny graph's generated tensors, plus an int64 `num_batches_tracked` beside every
/// BatchNorm (as in the official checkpoint); `half` stores the `.weight`s as float16.
fn generated_state_dict(dir: &Path, half: bool) -> (Vec<PthTensor>, PathBuf) {
    let gen_path = dir.join(format!("gen-{half}.safetensors"));
    let o = aligndrive(&[
        "gen-weights",
        "--config",
        tiny_toml().to_str().unwrap(),
        "--out",
        gen_path.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let mut out = Vec::new();
    for (name, (dtype, shape, bytes)) in read_st(&gen_path) {
        assert_eq!(dtype, safetensors::Dtype::F32, "{name}");
        let v: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let values = if half && name.ends_with(".weight") {
            PthValues::F16(v)
        } else {
            PthValues::F32(v)
        };
        if let Some(bn) = name.strip_suffix(".running_mean") {
            out.push(PthTensor {
                name: format!("{bn}.num_batches_tracked"),
                shape: vec![],
                values: PthValues::I64(vec![12_345]),
            });
        }
        out.push(PthTensor {
            name,
            shape,
            values,
        });
    }
    (out, gen_path)
}

#[test]
fn complete_checkpoint_converts_and_validates() {
    let d = dir();
    let (tensors, gen_path) = generated_state_dict(d.path(), false);
    let n_bn = tensors
        .iter()
        .filter(|t| t.name.ends_with("num_batches_tracked"))
        .count();
    assert!(n_bn > 0, "the tiny graph has BatchNorms");
    let pth = d.path().join("complete.pth");
    write_pth(&pth, &tensors, Wrap::StateDictKey).unwrap();
    let out = d.path().join("complete.safetensors");
    let o = convert(&pth, &out);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("weights OK"), "{log}");
    assert!(log.contains("not converted: meta"), "{log}");

    // Every generated tensor comes out bit-identical; the int64 buffers are kept as int64.
    let got = read_st(&out);
    let want = read_st(&gen_path);
    assert_eq!(got.len(), want.len() + n_bn);
    for (name, w) in &want {
        assert_eq!(got.get(name), Some(w), "{name}");
    }
    let nbt = got
        .iter()
        .find(|(n, _)| n.ends_with("num_batches_tracked"))
        .unwrap();
    assert_eq!(nbt.1.0, safetensors::Dtype::I64);
    assert!(!d.path().join("complete.safetensors.partial").exists());
}

#[test]
fn half_precision_checkpoint_converts() {
    let d = dir();
    let (tensors, _) = generated_state_dict(d.path(), true);
    let pth = d.path().join("half.pth");
    write_pth(&pth, &tensors, Wrap::Bare).unwrap();
    let out = d.path().join("half.safetensors");
    let o = convert(&pth, &out);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(
        log.contains("float16") && log.contains("whole file"),
        "{log}"
    );
    let got = read_st(&out);
    assert!(
        got.values()
            .all(|(d, ..)| matches!(d, safetensors::Dtype::F32 | safetensors::Dtype::I64))
    );
}

#[test]
fn incomplete_checkpoint_names_missing_and_unexpected_tensors() {
    let d = dir();
    let (mut tensors, _) = generated_state_dict(d.path(), false);
    let dropped = tensors.remove(0).name;
    tensors.push(PthTensor {
        name: "head.not_in_the_model.weight".into(),
        shape: vec![2, 2],
        values: PthValues::F32(vec![0.0; 4]),
    });
    let pth = d.path().join("incomplete.pth");
    write_pth(&pth, &tensors, Wrap::StateDictKey).unwrap();
    let out = d.path().join("incomplete.safetensors");
    let o = convert(&pth, &out);
    let log = text(&o);
    assert!(!o.status.success(), "{log}");
    assert!(
        log.contains(&format!("missing tensor `{dropped}`")),
        "{log}"
    );
    assert!(
        log.contains("unexpected tensor `head.not_in_the_model.weight`"),
        "{log}"
    );
    assert!(log.contains("2 problem(s)"), "{log}");
    assert!(log.contains("nothing written"), "{log}");
    assert!(!out.exists());
    assert!(!d.path().join("incomplete.safetensors.partial").exists());
}

#[test]
fn damaged_and_foreign_inputs_are_refused() {
    let d = dir();
    let (tensors, _) = generated_state_dict(d.path(), false);
    let pth = d.path().join("to_cut.pth");
    write_pth(&pth, &tensors, Wrap::StateDictKey).unwrap();
    let bytes = std::fs::read(&pth).unwrap();
    let cut = d.path().join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = d.path().join("cut.safetensors");
    let o = convert(&cut, &out);
    assert!(!o.status.success());
    assert!(text(&o).contains("truncated or corrupt"), "{}", text(&o));
    assert!(!out.exists());

    let fixtures = root().join("tests/fixtures/pth");
    let o = convert(&fixtures.join("non_tensor.pth"), &out);
    assert!(!o.status.success());
    assert!(text(&o).contains("`step` (the int 5)"), "{}", text(&o));
    let o = convert(&fixtures.join("legacy.pth"), &out);
    assert!(text(&o).contains("legacy (torch < 1.6"), "{}", text(&o));
    // a torch.save checkpoint of another model: converted, then refused by name
    let o = convert(&fixtures.join("tiny_mmcv.pth"), &out);
    let log = text(&o);
    assert!(!o.status.success());
    assert!(log.contains("unexpected tensor `fc.weight`"), "{log}");
    assert!(!out.exists());
}
