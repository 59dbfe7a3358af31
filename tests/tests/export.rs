//! `vlngpt export`: the bundle's own PyTorch forward pass (run with the venv's torch and
//! safetensors) reproduces Rust's action logits on a fixed batch, for f32 and f16 weights.

use std::path::{Path, PathBuf};
use std::process::Command;

use tch::{Device, Tensor};
use vlngpt_learner::export::{describe, export_checkpoint, ExportDtype};
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::{ObservationEmbedding, Preset};
use vlngpt_policy::model::SequenceBatch;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_tests::{embed_all, small_embedded, venv_python};

/// The model inputs of `batch` under the names `config.json["inputs"]` gives them.
fn inputs(batch: &SequenceBatch) -> Vec<(&'static str, &Tensor)> {
    vec![
        ("text", &batch.text),
        ("views", &batch.views),
        ("view_angles", &batch.view_angles),
        ("cand_feats", &batch.cand_feats),
        ("cand_angles", &batch.cand_angles),
        ("cand_mask", &batch.cand_mask),
        ("actions", &batch.actions),
        ("returns", &batch.returns),
        ("timesteps", &batch.timesteps),
        ("step_mask", &batch.step_mask),
    ]
}

fn write_io(path: &Path, batch: &SequenceBatch, logits: &Tensor) {
    let mut named = inputs(batch);
    named.push(("logits", logits));
    Tensor::write_safetensors(&named, path).expect("write io file");
}

/// Decodes random episodes step by step as an actor does, with the checkpoint's weights
/// and a context of K = 3 steps (so windows slide), rows restarting episodes at different
/// steps; writes the inputs, the per-step logits `[T, B, C + 1]`, K and the resets.
fn write_incremental_io(path: &Path, ckpt: &Path, policy: &vlngpt_policy::config::PolicyConfig) {
    use tch::Kind;
    let (b, t, c) = (4i64, 8i64, 3i64);
    let config = vlngpt_policy::config::PolicyConfig { context_steps: 3, dropout: 0.0, ..policy.clone() };
    let mut vs = tch::nn::VarStore::new(Device::Cpu);
    let model = vlngpt_policy::model::VlnGpt::new(&vs.root(), &config);
    vs.load(ckpt.join("model.safetensors")).expect("checkpoint weights");
    let f = (Kind::Float, Device::Cpu);
    // rows restart at steps 0 (all), 3 (row 1), 5 (row 2); row 0 and row 3 slide past K
    let mut reset = vec![0f32; (t * b) as usize];
    let mut timesteps = vec![0i64; (t * b) as usize];
    let mut clock = [0i64; 4];
    for s in 0..t {
        for r in 0..b {
            if s == 0 || (r == 1 && s == 3) || (r == 2 && s == 5) {
                reset[(s * b + r) as usize] = 1.0;
                clock[r as usize] = 0;
            }
            timesteps[(r * t + s) as usize] = clock[r as usize];
            clock[r as usize] += 1;
        }
    }
    let cand_mask: Vec<bool> = (0..b * t * (c + 1)).map(|i| i % (c + 1) <= 1 + (i / (c + 1)) % c).collect();
    let batch = SequenceBatch {
        text: Tensor::randn([b, config.text_dim], f),
        views: Tensor::randn([b, t, 36, config.view_dim], f),
        view_angles: Tensor::randn([b, t, 36, config.angle_dim()], f),
        cand_feats: Tensor::randn([b, t, c, config.view_dim], f),
        cand_angles: Tensor::randn([b, t, c, config.angle_dim()], f),
        cand_mask: Tensor::from_slice(&cand_mask).view([b, t, c + 1]),
        actions: Tensor::from_slice(&(0..b * t).map(|i| i % 2).collect::<Vec<i64>>()).view([b, t]),
        returns: Tensor::rand([b, t], f),
        timesteps: Tensor::from_slice(&timesteps).view([b, t]),
        step_mask: Tensor::ones([b, t], (Kind::Bool, Device::Cpu)),
    };
    let mut actor = vlngpt_policy::inference::IncrementalPolicy::new(&model, b as usize, Device::Cpu);
    let mut logits = Vec::new();
    for s in 0..t {
        let rows: Vec<usize> = (0..b as usize).filter(|&r| reset[(s * b) as usize + r] > 0.0).collect();
        actor.reset_rows(&rows);
        let one = batch.steps(s, 1);
        let prev = if s > 0 { batch.actions.select(1, s - 1) } else { Tensor::zeros([b], (Kind::Int64, Device::Cpu)) };
        logits.push(actor.step(&one, &prev));
    }
    let logits = Tensor::stack(&logits, 0);
    let k = Tensor::from_slice(&[config.context_steps]);
    let reset = Tensor::from_slice(&reset).view([t, b]);
    let mut named = inputs(&batch);
    named.extend([("logits", &logits), ("context_steps", &k), ("reset", &reset)]);
    Tensor::write_safetensors(&named, path).expect("write io file");
}

fn run_check(python: &Path, script: &str, args: &[&std::ffi::OsStr]) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python").join(script);
    let out = Command::new(python).arg(&script).args(args).output().expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    assert!(out.status.success(), "{} failed: {stdout}{}", script.display(), String::from_utf8_lossy(&out.stderr));
}

fn python_check(python: &Path, bundle: &Path, io: &Path, tolerance: f64) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/check_export.py");
    let out =
        Command::new(python).arg(&script).arg(bundle).arg(io).arg(tolerance.to_string()).output().expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    assert!(out.status.success(), "python check failed: {stdout}{}", String::from_utf8_lossy(&out.stderr));
}

/// A tiny policy trained `steps` steps on a small embedded environment (instructions
/// embedded by `encoder`), saved as a checkpoint, with one batch and its logits written
/// for the Python checks: the trainer, the temporary directory, the checkpoint and the
/// inputs/outputs file.
fn trained_checkpoint(
    encoder: &HashEncoder,
    steps: usize,
    edit: impl FnOnce(&mut PretrainConfig),
) -> (Pretrainer, tempfile::TempDir, PathBuf, PathBuf) {
    let data = small_embedded(3, 1, 16);
    let texts = embed_all(&data, encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.batch_size = 6;
    edit(&mut config);
    let mut trainer = Pretrainer::new(
        &data,
        texts,
        &encoder.identity(),
        config,
        vlngpt_common::sim::SimConfig::default(),
        Device::Cpu,
    )
    .expect("trainer");
    for _ in 0..steps {
        trainer.train_step().expect("step");
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = dir.path().join("ckpt");
    trainer.save(&ckpt).expect("save");
    let batch = trainer.sample_batch().expect("batch");
    let logits = tch::no_grad(|| trainer.model().forward(&batch, false));
    let io = dir.path().join("io.safetensors");
    write_io(&io, &batch, &logits);
    (trainer, dir, ckpt, io)
}

#[test]
fn python_reproduces_rust_logits_from_the_bundle() {
    // a text width (24) different from the view width (16), so `text_proj` is exported too
    let encoder = HashEncoder::new(24);
    let (trainer, dir, ckpt, io) = trained_checkpoint(&encoder, 5, |c| c.dropout = Some(0.1));

    let bundle = dir.path().join("bundle");
    let summary = export_checkpoint(&ckpt, &bundle, ExportDtype::F32).expect("export");
    assert_eq!(summary.tensors, trainer.var_store().variables().len());
    let names = trainer.var_store().variables();
    assert!(names.contains_key("obs_embed.weight") && names.contains_key("text_proj.weight"));
    for file in ["model.safetensors", "config.json", "tensors.json", "vlngpt_policy.py"] {
        assert!(bundle.join(file).exists(), "{file} missing");
    }
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bundle.join("config.json")).expect("config")).expect("json");
    assert_eq!(config["format"], "vlngpt-policy");
    assert_eq!(config["step"], 5);
    assert_eq!(config["policy"]["text_dim"], 24);
    assert_eq!(config["identity"]["encoder"], encoder.identity());

    let half = dir.path().join("bundle-f16");
    let small = export_checkpoint(&ckpt, &half, ExportDtype::F16).expect("export f16");
    assert!(small.weight_bytes * 10 < summary.weight_bytes * 6, "f16 weights are about half the size");

    assert!(bundle.join("hf-gpt2/config.json").exists() && bundle.join("hf-gpt2/model.safetensors").exists());
    // --init-gpt2 takes the exported HF file back: every block tensor is copied unchanged
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let _model = vlngpt_policy::model::VlnGpt::new(&vs.root(), &trainer.policy);
    let copied =
        vlngpt_policy::hf_init::load_gpt2_blocks(&vs, &bundle.join("hf-gpt2/model.safetensors")).expect("init");
    let trained = trainer.var_store().variables();
    let blocks = trained.keys().filter(|k| k.starts_with("transformer.")).count();
    assert_eq!(copied, blocks, "every transformer tensor copied");
    for (name, t) in vs.variables() {
        if name.starts_with("transformer.") {
            assert!(t.equal(&trained[&name]), "{name} differs after the round trip");
        }
    }

    let steps_io = dir.path().join("incremental.safetensors");
    write_incremental_io(&steps_io, &ckpt, &trainer.policy);

    let Some(python) = venv_python() else { return };
    python_check(&python, &bundle, &io, 1e-4);
    // the bundle's step-by-step decoder reproduces the actors' (resets, a sliding window)
    run_check(&python, "check_incremental.py", &[bundle.as_os_str(), steps_io.as_os_str(), "1e-4".as_ref()]);
    // f16 weights (computed in f32 by the script) stay close
    python_check(&python, &half, &io, 5e-2);
    // the hf-gpt2 folder loads into transformers.GPT2Model and computes the same states
    hf_check(&python, &bundle, 1e-4);
    hf_check(&python, &half, 1e-4);
}

#[test]
fn python_reproduces_a_policy_that_gates_the_view_feature_itself() {
    // as policies saved before the observation embedding
    let encoder = HashEncoder::new(24);
    let (trainer, dir, ckpt, io) =
        trained_checkpoint(&encoder, 2, |c| c.observation_embedding = Some(ObservationEmbedding::Feature));
    assert!(!trainer.var_store().variables().contains_key("obs_embed.weight"));
    let bundle = dir.path().join("bundle");
    export_checkpoint(&ckpt, &bundle, ExportDtype::F32).expect("export");
    let Some(python) = venv_python() else { return };
    python_check(&python, &bundle, &io, 1e-4);
}

/// The clause match and clause attention export, each on its own (the bundle's forward pass
/// and its step-by-step decoder reproduce Rust's logits; each setting moves the scores, and
/// one row's second clause is missing, all zeros), and so does a policy with a progress
/// head, whose tensors travel in the bundle unused. The policy is the trained one with the
/// setting's weights added: the embedded environment's features are not text vectors
/// (pre-training refuses the clause match on them), but the computation is the same.
#[test]
fn python_reproduces_the_clause_settings_and_carries_the_progress_head() {
    // 32 = 2 clauses of the view width, 16
    let encoder = HashEncoder::new(32);
    let (mut trainer, dir, ckpt, _) = trained_checkpoint(&encoder, 2, |c| c.progress_weight = 1.0);
    assert!(trainer.var_store().variables().contains_key("progress_head.weight"));
    let batch = trainer.sample_batch().expect("batch");
    let _ = batch.text.get(0).narrow(0, 16, 16).fill_(0.0);
    let plain = tch::no_grad(|| trainer.model().forward(&batch, false));
    let trained = trainer.var_store().variables();
    for setting in ["clause_match", "clause_attention"] {
        let mut state = vlngpt_learner::checkpoint::read_state(&ckpt).expect("state");
        match setting {
            "clause_match" => state.policy.clause_match = 2,
            _ => state.policy.clause_attention = 2,
        }
        state.policy.validate().expect("two clauses of the view width");
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let model = vlngpt_policy::model::VlnGpt::new(&vs.root(), &state.policy);
        tch::no_grad(|| {
            for (name, v) in vs.variables() {
                match trained.get(&name) {
                    Some(t) => v.shallow_clone().copy_(t),
                    None => assert!(name.starts_with(&format!("{setting}.")), "{name}"),
                }
            }
        });
        let saved = dir.path().join(setting);
        let optimizer = vlngpt_learner::optim::AdamW::new(&vs, 0.0);
        vlngpt_learner::checkpoint::save(&saved, &vs, &optimizer, &state, &[]).expect("saved");
        let logits = tch::no_grad(|| model.forward(&batch, false));
        assert!((&logits - &plain).abs().max().double_value(&[]) > 1e-2, "{setting} moves the scores");
        let io = dir.path().join(format!("{setting}-io.safetensors"));
        write_io(&io, &batch, &logits);
        let bundle = dir.path().join(format!("{setting}-bundle"));
        let summary = export_checkpoint(&saved, &bundle, ExportDtype::F32).expect("export");
        assert_eq!(summary.tensors, vs.variables().len());
        let steps_io = dir.path().join(format!("{setting}-incremental.safetensors"));
        write_incremental_io(&steps_io, &saved, &state.policy);
        let Some(python) = venv_python() else { return };
        python_check(&python, &bundle, &io, 1e-4);
        run_check(&python, "check_incremental.py", &[bundle.as_os_str(), steps_io.as_os_str(), "1e-4".as_ref()]);
    }
}

fn hf_check(python: &Path, bundle: &Path, tolerance: f64) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/check_hf.py");
    let out = Command::new(python).arg(&script).arg(bundle).arg(tolerance.to_string()).output().expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    assert!(out.status.success(), "transformers check failed: {stdout}{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn every_tensor_name_has_a_specific_description() {
    for name in [
        "transformer.h.3.attn.c_attn.weight",
        "transformer.h.0.mlp.c_proj.bias",
        "transformer.ln_f.weight",
        "text_proj.weight",
        "obs_embed.weight",
        "view_pool.bias",
        "embed_timestep.weight",
        "stop_feature",
        "sap_head.fc2.weight",
        "clause_match.state.weight",
        "clause_match.cand.bias",
        "clause_attention.query.weight",
        "clause_attention.stop_proj.bias",
        "progress_head.weight",
    ] {
        let text = describe(name);
        assert!(!text.contains("model tensor") && !text.contains("GPT-2 block tensor"), "{name}: {text}");
    }
    assert!(describe("transformer.h.3.attn.c_attn.weight").contains("block 3"));
}
