//! Bad model files are clear errors naming the file and the problem (never a panic): the
//! shipped model (models/demo.safetensors) truncated, with a NaN, with a sidecar for
//! another network, without a sidecar; and an input of the wrong size.

use deepfly_infer::net::Network;
use std::fs;
use std::path::{Path, PathBuf};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/demo.safetensors")
}

/// A copy of the shipped model under `dir` as NAME.safetensors/.json, weights and sidecar
/// passed through the given edits.
fn copy(
    dir: &Path,
    name: &str,
    weights: impl FnOnce(&mut Vec<u8>),
    sidecar: impl FnOnce(&mut serde_json::Value),
) -> PathBuf {
    let mut w = fs::read(shipped()).unwrap();
    weights(&mut w);
    let mut j: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(shipped().with_extension("json")).unwrap())
            .unwrap();
    sidecar(&mut j);
    let p = dir.join(format!("{name}.safetensors"));
    fs::write(&p, w).unwrap();
    fs::write(p.with_extension("json"), j.to_string()).unwrap();
    p
}

fn err(p: &Path) -> String {
    Network::load(p).unwrap_err().to_string()
}

#[test]
fn bad_model_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ok = copy(d, "ok", |_| {}, |_| {});
    let mut net = Network::load(&ok).unwrap();
    assert_eq!(net.input_len(), 160 * 92);
    assert_eq!(net.forward(&vec![0.5; 160 * 92]).unwrap().len(), 12);
    let e = net.forward(&[0.0; 10]).unwrap_err().to_string();
    assert!(e.contains("10 values") && e.contains("160x92"), "{e}");

    let cut = copy(d, "cut", |w| w.truncate(w.len() / 2), |_| {});
    let e = err(&cut);
    assert!(
        e.contains("cut.safetensors") && e.contains("not a safetensors file"),
        "{e}"
    );

    // A NaN as the first number of fc2.bias.
    let nan = copy(
        d,
        "nan",
        |w| {
            let st = safetensors::SafeTensors::deserialize(w).unwrap();
            let at = st.tensor("fc2.bias").unwrap().data().as_ptr() as usize - w.as_ptr() as usize;
            w[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        },
        |_| {},
    );
    let e = err(&nan);
    assert!(
        e.contains("fc2.bias has a non-finite value at index 0"),
        "{e}"
    );

    // A sidecar for another network: wider stem, or VGG.
    let wide = copy(d, "wide", |_| {}, |j| j["model"]["stem"] = 32.into());
    let e = err(&wide);
    assert!(
        e.contains("stem.conv.weight has shape [16, 1, 7, 7]") && e.contains("needs [32, 1, 7, 7]"),
        "{e}"
    );
    let vgg = copy(d, "vgg", |_| {}, |j| j["model"]["arch"] = "vgg16".into());
    let e = err(&vgg);
    assert!(
        e.contains("convs.0.weight is missing") && e.contains("Vgg16"),
        "{e}"
    );

    // A tensor the sidecar's network has no place for (weights of a deeper network).
    let extra = copy(
        d,
        "extra",
        |w| {
            let st = safetensors::SafeTensors::deserialize(w).unwrap();
            let mut all: Vec<(String, safetensors::tensor::TensorView)> = st
                .tensors()
                .into_iter()
                .map(|(n, v)| (n.to_string(), v))
                .collect();
            let bias = st.tensor("fc2.bias").unwrap();
            all.push(("blocks.9.reduce.conv.weight".into(), bias));
            *w = safetensors::serialize(all, None).unwrap();
        },
        |_| {},
    );
    let e = err(&extra);
    assert!(
        e.contains("no place for") && e.contains("blocks.9.reduce.conv.weight"),
        "{e}"
    );
    let zero = copy(d, "zero", |_| {}, |j| j["model"]["avg_pool"] = 0.into());
    let e = err(&zero);
    assert!(e.contains("avg_pool >= 1"), "{e}");

    let lone = d.join("lone.safetensors");
    fs::copy(shipped(), &lone).unwrap();
    let e = err(&lone);
    assert!(e.contains("lone.json"), "{e}");
}
