//! The CPU decoder against the independent PyTorch fixtures, at every
//! traced stage.

mod common;

use autograsp_engine::{CpuDecoder, Policy, PolicyInput, Trace};
use autograsp_loaders::ModelWeights;
use common::{FixtureCase, Tolerance};

fn check_fixture(name: &str) {
    let case = FixtureCase::load(name);
    let weights = ModelWeights::load(&case.checkpoint).expect("fixture checkpoint loads");
    let mut decoder = CpuDecoder::new(&weights).expect("decoder");
    let input = PolicyInput {
        frame: &case.image,
        proprio: &case.proprio,
        latent: &case.latent,
    };
    let trace = decoder.infer_traced(&input).expect("forward pass");
    for stage in Trace::NAMES {
        let (shape, expected) = case.expected(stage);
        let got = trace
            .get(stage)
            .unwrap_or_else(|| panic!("stage {stage} traced"));
        assert_eq!(got.shape, shape, "{name}/{stage}: shape");
        Tolerance::FIXTURE.check(&format!("cpu {name}/{stage}"), &got.data, &expected);
    }
    let actions = decoder.infer(&input).expect("forward pass");
    assert_eq!(
        actions.values,
        trace.get("actions").unwrap().data,
        "infer = traced infer"
    );
}

#[test]
fn tiny_matches_pytorch_at_every_stage() {
    check_fixture("tiny");
}

#[test]
fn paper256_matches_pytorch_at_every_stage() {
    check_fixture("paper256");
}

#[test]
fn scan_order_matches_fixture_metadata() {
    for (name, rows, cols) in [("tiny", 2, 3), ("paper256", 8, 10)] {
        let case = FixtureCase::load(name);
        assert_eq!(
            autograsp_engine::ops::scan_order::central_aware_scan(rows, cols),
            case.scan_order(),
            "{name}"
        );
    }
}
