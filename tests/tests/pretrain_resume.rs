//! Checkpoint resume: a resumed CPU run with a fixed seed continues bit-identically, and
//! a resume with a different encoder is refused by name. (Its own test binary: libtorch's
//! random generator, used by dropout, is process-global.)

use std::collections::HashMap;

use tch::Device;
use vlngpt_common::dataset::NavData;
use vlngpt_common::sim::SimConfig;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::Preset;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_tests::{embed_all, small_embedded};

fn data() -> NavData {
    small_embedded(3, 1, 16)
}

fn texts(data: &NavData, encoder: &dyn TextEncoder) -> HashMap<String, Vec<f32>> {
    embed_all(data, encoder)
}

#[test]
fn resumed_run_continues_bit_identically_and_refuses_another_encoder() {
    let data = data();
    let encoder = HashEncoder::new(16);
    let texts = texts(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.iterations = 40;
    config.batch_size = 8;
    config.dropout = Some(0.1);
    let mut straight =
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config.clone(), SimConfig::default(), Device::Cpu)
            .expect("run");
    for _ in 0..40 {
        straight.train_step().expect("step");
    }
    let mut first =
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, SimConfig::default(), Device::Cpu)
            .expect("run");
    for _ in 0..20 {
        first.train_step().expect("step");
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = dir.path().join("ckpt");
    first.save(&ckpt).expect("saves");
    drop(first);
    let mut resumed =
        Pretrainer::resume(&ckpt, &data, texts.clone(), &encoder.identity(), Device::Cpu).expect("resumes");
    assert_eq!(resumed.step(), 20);
    for _ in 0..20 {
        resumed.train_step().expect("step");
    }
    let a = straight.var_store().variables();
    let b = resumed.var_store().variables();
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        assert!(t.equal(&b[name]), "{name} differs after resume");
    }
    let e = Pretrainer::resume(&ckpt, &data, texts, "hash-99", Device::Cpu).expect_err("different encoder");
    let text = e.to_string();
    assert!(text.contains("encoder") && text.contains("hash-99") && text.contains("ckpt"), "{text}");
}
