//! Parity of dfinfer's lean runtime (no Burn; batch norm folded, im2col + GEMM) with Burn's
//! forward pass on the same weights, within 1e-4: the shipped model (trained, so its batch
//! norm statistics are not the identity) on maps of datasets/sample, and the paper's
//! full-size network (§4.1, freshly initialised and exported here) at 640x368.

use burn::prelude::*;
use deepfly_core::dataset::Dataset;
use deepfly_core::model::{ModelSpec, network_input};
use deepfly_infer::net::Network;
use deepfly_train::export::{export_net, import};
use deepfly_train::train::BuildNet;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn burn_forward(net: &deepfly_train::model::Net, input: &[f32], spec: &ModelSpec) -> Vec<f32> {
    let x = Tensor::<4>::from_data(
        TensorData::new(input.to_vec(), [1, 1, spec.height, spec.width]),
        &Device::flex(),
    );
    net.forward(x).into_data().try_to_vec::<f32>().unwrap()
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + x.abs()),
            "{what}: output {i}: Burn {x} vs lean {y}"
        );
    }
}

#[test]
fn lean_runtime_matches_burn_on_the_shipped_model() {
    let weights = repo().join("models/demo.safetensors");
    let (side, burn_net) = import(&weights, &Device::flex()).unwrap();
    let mut lean = Network::load(&weights).unwrap();
    let ds = Dataset::open(repo().join("datasets/sample")).unwrap();
    for s in ds.answered(None).iter().take(6) {
        let input = network_input(&ds.load_map(&s.id).unwrap(), &side.model);
        let a = burn_forward(&burn_net, &input, &side.model);
        let b = lean.forward(&input).unwrap();
        assert_close(&a, &b, &s.id);
    }
}

#[test]
fn lean_runtime_matches_burn_on_the_paper_network() {
    let dir = tempfile::tempdir().unwrap();
    let spec = ModelSpec::default();
    let dev = Device::flex();
    dev.seed(5);
    let net = spec.init(&dev).unwrap();
    let out = dir.path().join("paper.safetensors");
    export_net(
        &net,
        &spec,
        Default::default(),
        Default::default(),
        &out,
        "test",
    )
    .unwrap();
    let mut lean = Network::load(&out).unwrap();
    let ds = Dataset::open(repo().join("datasets/sample")).unwrap();
    let id = &ds.answered(None)[0].id;
    let input = network_input(&ds.load_map(id).unwrap(), &spec);
    let a = burn_forward(&net, &input, &spec);
    let b = lean.forward(&input).unwrap();
    assert_close(&a, &b, "paper network");
    // Reused buffers: a second call gives the same numbers.
    assert_eq!(lean.forward(&input).unwrap(), b);
}
