//! The VLN-GPT policy: shapes and masking of the full forward, HF GPT-2 tensor names, and
//! batched incremental decoding with a key/value cache equal to the full-sequence forward
//! (to 1e-5), including episode resets and a sliding context window; the observation
//! embedding's defaults, and policies saved before it.

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_common::sim::SimConfig;
use vlngpt_learner::checkpoint::PretrainState;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::{ObservationEmbedding, PolicyConfig, Preset};
use vlngpt_policy::inference::{ActionDistribution, IncrementalPolicy};
use vlngpt_policy::model::{SequenceBatch, VlnGpt};
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;

const C: i64 = 3;

fn config(context_steps: i64) -> PolicyConfig {
    let mut c = PolicyConfig::preset(Preset::Tiny, 8, 6);
    c.angle_repeat = 1;
    c.context_steps = context_steps;
    c.dropout = 0.0;
    c
}

/// One random step of one episode.
struct Step {
    views: Tensor,
    view_angles: Tensor,
    cand_feats: Tensor,
    cand_angles: Tensor,
    cand_mask: Tensor,
    action: i64,
    ret: f32,
    t: i64,
}

fn random_episode(len: usize, seed: i64, c: &PolicyConfig) -> (Tensor, Vec<Step>) {
    tch::manual_seed(seed);
    let text = Tensor::randn([c.text_dim], (Kind::Float, Device::Cpu));
    let steps = (0..len)
        .map(|t| {
            let n = 1 + (seed + t as i64) % C; // 1..=C real candidates
            let mask: Vec<bool> = (0..=C).map(|i| i <= n).collect();
            Step {
                views: Tensor::randn([36, c.view_dim], (Kind::Float, Device::Cpu)),
                view_angles: Tensor::randn([36, c.angle_dim()], (Kind::Float, Device::Cpu)),
                cand_feats: Tensor::randn([C, c.view_dim], (Kind::Float, Device::Cpu)),
                cand_angles: Tensor::randn([C, c.angle_dim()], (Kind::Float, Device::Cpu)),
                cand_mask: Tensor::from_slice(&mask),
                action: (seed + 2 * t as i64) % (n + 1),
                ret: (t as f32) * 0.5 - 1.0,
                t: t as i64,
            }
        })
        .collect();
    (text, steps)
}

/// Stacks rows of steps (all rows the same length) into a batch.
fn batch(rows: &[(&Tensor, &[Step])]) -> SequenceBatch {
    let stack_rows = |f: &dyn Fn(&Step) -> Tensor| {
        Tensor::stack(
            &rows.iter().map(|(_, s)| Tensor::stack(&s.iter().map(f).collect::<Vec<_>>(), 0)).collect::<Vec<_>>(),
            0,
        )
    };
    let t = rows[0].1.len() as i64;
    SequenceBatch {
        text: Tensor::stack(&rows.iter().map(|(x, _)| x.shallow_clone()).collect::<Vec<_>>(), 0),
        views: stack_rows(&|s| s.views.shallow_clone()),
        view_angles: stack_rows(&|s| s.view_angles.shallow_clone()),
        cand_feats: stack_rows(&|s| s.cand_feats.shallow_clone()),
        cand_angles: stack_rows(&|s| s.cand_angles.shallow_clone()),
        cand_mask: stack_rows(&|s| s.cand_mask.shallow_clone()),
        actions: stack_rows(&|s| Tensor::from(s.action)),
        returns: stack_rows(&|s| Tensor::from(s.ret)),
        timesteps: stack_rows(&|s| Tensor::from(s.t)),
        step_mask: Tensor::ones([rows.len() as i64, t], (Kind::Bool, Device::Cpu)),
    }
}

/// Logits of the last step of `steps` by the full forward over its K-step window.
fn full_last(model: &VlnGpt, text: &Tensor, steps: &[Step]) -> Tensor {
    let k = model.config().context_steps as usize;
    let window = &steps[steps.len().saturating_sub(k)..];
    let out = tch::no_grad(|| model.forward(&batch(&[(text, window)]), false));
    out.select(0, 0).select(0, window.len() as i64 - 1)
}

#[test]
fn full_forward_shapes_and_candidate_mask() {
    let c = config(8);
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &c);
    let (text, steps) = random_episode(5, 1, &c);
    let logits = tch::no_grad(|| model.forward(&batch(&[(&text, &steps)]), false));
    assert_eq!(logits.size(), vec![1, 5, C + 1]);
    let dist = ActionDistribution::from_logits(&logits.select(0, 0));
    let probs = dist.probs();
    for (t, s) in steps.iter().enumerate() {
        let p = probs.select(0, t as i64);
        let total = p.sum(Kind::Float).double_value(&[]);
        assert!((total - 1.0).abs() < 1e-5);
        let masked = p.masked_select(&s.cand_mask.logical_not()).sum(Kind::Float).double_value(&[]);
        assert!(masked < 1e-12, "masked candidates get no probability");
    }
    let entropy = dist.entropy();
    assert!(entropy.min().double_value(&[]) >= 0.0);
}

#[test]
fn tensor_names_follow_hf_gpt2() {
    let c = config(8);
    let vs = VarStore::new(Device::Cpu);
    let _model = VlnGpt::new(&vs.root(), &c);
    let vars = vs.variables();
    for name in [
        "transformer.h.0.attn.c_attn.weight",
        "transformer.h.1.mlp.c_proj.bias",
        "transformer.ln_f.weight",
        "transformer.h.0.ln_1.bias",
    ] {
        assert!(vars.contains_key(name), "missing {name}");
    }
    // HF Conv1D layout: [in, out]
    assert_eq!(vars["transformer.h.0.attn.c_attn.weight"].size(), vec![c.n_embd, 3 * c.n_embd]);
    assert_eq!(vars["transformer.h.0.mlp.c_fc.weight"].size(), vec![c.n_embd, 4 * c.n_embd]);
    assert!(!vars.keys().any(|k| k.contains("wpe")), "no position embedding");
}

#[test]
fn incremental_decoding_equals_full_forward_with_resets_and_sliding_window() {
    incremental_equals_full(config(4));
}

/// The same with the opt-in clause attention (the instruction as 2 clause vectors of 4).
#[test]
fn incremental_decoding_equals_full_forward_with_clause_attention() {
    let mut c = config(4);
    c.clause_attention = 2;
    c.validate().expect("2 clauses divide text_dim 8");
    incremental_equals_full(c);
}

/// A policy of configuration `c` and one of `plain_config` that shares every variable they
/// have in common with it (its store returned to change its own).
fn paired_models(c: &PolicyConfig, plain_config: &PolicyConfig) -> (VarStore, VlnGpt, VlnGpt) {
    let (vs, plain_vs) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
    let (model, plain) = (VlnGpt::new(&vs.root(), c), VlnGpt::new(&plain_vs.root(), plain_config));
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, v) in plain_vs.variables() {
            v.shallow_clone().copy_(&vars[&name]);
        }
    });
    (vs, model, plain)
}

/// Sets every variable of `vs` whose name starts with `prefix` to `value`.
fn fill(vs: &VarStore, prefix: &str, value: f64) {
    tch::no_grad(|| {
        for (_, v) in vs.variables().iter().filter(|(n, _)| n.starts_with(prefix)) {
            let _ = v.shallow_clone().fill_(value);
        }
    })
}

/// What clause attention adds to the paper's scoring: with its candidate and STOP
/// projections at zero the logits are those of the policy without it (the same other
/// weights); otherwise they differ. A missing clause (zeros) gets no attention: with one
/// clause present, the query and key weights change nothing. With no clause at all (the
/// language-blind control) the logits stay finite.
#[test]
fn clause_attention_adds_to_the_papers_scoring_and_skips_missing_clauses() {
    let plain_config = config(8);
    let mut c = plain_config.clone();
    c.clause_attention = 2;
    let (vs, model, plain) = paired_models(&c, &plain_config);
    let (text, steps) = random_episode(5, 4, &c);
    let logits = |m: &VlnGpt, text: &Tensor| tch::no_grad(|| m.forward(&batch(&[(text, &steps)]), false));
    let gap = |x: &Tensor, y: &Tensor| (x - y).abs().max().double_value(&[]);
    let with = logits(&model, &text);
    assert!(gap(&with, &logits(&plain, &text)) > 1e-3, "clause attention changes the scores");
    let set = |prefix: &str, value: f64| fill(&vs, prefix, value);
    // one clause present (the second slot zeros): its weight is 1 whatever query and key say
    let one = text.copy();
    let _ = one.narrow(0, 4, 4).fill_(0.0);
    let before = logits(&model, &one);
    set("clause_attention.query", 0.3);
    set("clause_attention.key", -0.2);
    assert!(gap(&before, &logits(&model, &one)) < 1e-5, "a missing clause took part in the attention");
    // no clause at all: finite
    let none = Tensor::zeros([c.text_dim], (Kind::Float, Device::Cpu));
    assert!(logits(&model, &none).isfinite().all().int64_value(&[]) == 1, "all-zero instructions give finite logits");
    // the projections at zero: the paper's scoring
    set("clause_attention.cand_proj", 0.0);
    set("clause_attention.stop_proj", 0.0);
    assert!(
        gap(&logits(&model, &text), &logits(&plain, &text)) < 1e-6,
        "with nothing added the scores are the paper's"
    );
}

/// A configuration with the opt-in clause match: 2 clause vectors of the view width.
fn clause_match_config(context_steps: i64) -> PolicyConfig {
    let mut c = PolicyConfig::preset(Preset::Tiny, 12, 6);
    c.angle_repeat = 1;
    c.context_steps = context_steps;
    c.dropout = 0.0;
    c.clause_match = 2;
    c.validate().expect("2 clauses of the view width 6");
    c
}

/// The same with the opt-in clause match.
#[test]
fn incremental_decoding_equals_full_forward_with_clause_match() {
    incremental_equals_full(clause_match_config(4));
}

/// The clause match needs clauses of the view feature's width.
#[test]
fn clause_match_needs_clauses_of_the_view_width() {
    let mut c = config(4);
    c.clause_match = 2; // text_dim 8 = 2 × 4, views 6 wide
    let err = c.validate().expect_err("clauses narrower than a view");
    assert!(err.to_string().contains("clause_match"), "{err}");
}

/// The cosines against a computation by hand: each clause against each feature, 0 for a
/// missing clause (zeros) and a view without a feature, and unchanged by a feature's scale.
#[test]
fn clause_cosines_match_a_computation_by_hand() {
    use vlngpt_policy::model::clause_cosines;
    let clauses: [[f64; 3]; 2] = [[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]];
    let feats: [[f64; 3]; 3] = [[2.0, 0.0, 0.0], [0.0, -3.0, 4.0], [0.0, 0.0, 0.0]];
    let text: Vec<f32> = clauses.iter().flatten().map(|&x| x as f32).collect();
    let f: Vec<f32> = feats.iter().flatten().map(|&x| x as f32).collect();
    let got = clause_cosines(&Tensor::from_slice(&f).view([1, 1, 3, 3]), &Tensor::from_slice(&text).view([1, 6]), 2);
    assert_eq!(got.size(), vec![1, 1, 3, 2]);
    let norm = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    for (n, feat) in feats.iter().enumerate() {
        for (k, clause) in clauses.iter().enumerate() {
            let dot: f64 = feat.iter().zip(clause).map(|(a, b)| a * b).sum();
            let (nf, nc) = (norm(feat), norm(clause));
            let want = if nf == 0.0 || nc == 0.0 { 0.0 } else { dot / (nf * nc) };
            let have = got.double_value(&[0, 0, n as i64, k as i64]);
            assert!((have - want).abs() < 1e-6, "feature {n}, clause {k}: {have} against {want}");
        }
    }
    assert!((got.double_value(&[0, 0, 1, 0]) - 2.0 / 15.0).abs() < 1e-6, "(0·1 − 3·2 + 4·2) / (5 · 3)");
    let scaled =
        clause_cosines(&(Tensor::from_slice(&f).view([1, 1, 3, 3]) * 7.5), &Tensor::from_slice(&text).view([1, 6]), 2);
    assert!((scaled - got).abs().max().double_value(&[]) < 1e-6, "a feature's scale does not change its cosines");
}

/// What the clause match adds: with its projections at zero the logits are those of the
/// policy without it (the same other weights); with only the candidates' projection, the
/// state token is untouched, so STOP's score stays as it was while the candidates' change.
#[test]
fn clause_match_adds_to_candidates_and_state_and_not_to_stop() {
    let c = clause_match_config(8);
    let mut plain_config = c.clone();
    plain_config.clause_match = 0;
    let (vs, model, plain) = paired_models(&c, &plain_config);
    let (text, steps) = random_episode(5, 4, &c);
    let logits = |m: &VlnGpt| tch::no_grad(|| m.forward(&batch(&[(&text, &steps)]), false));
    let gap = |x: &Tensor, y: &Tensor| (x - y).abs().max().double_value(&[]);
    let reference = logits(&plain);
    assert!(gap(&logits(&model), &reference) > 1e-3, "the clause match changes the scores");
    let set = |prefix: &str, value: f64| fill(&vs, prefix, value);
    set("clause_match.state", 0.0);
    let cands_only = logits(&model);
    let stop = |x: &Tensor| x.select(2, 0);
    assert!(gap(&stop(&cands_only), &stop(&reference)) < 1e-6, "STOP gets nothing from the candidates' match");
    let valid = batch(&[(&text, &steps)]).cand_mask;
    let moved =
        (&cands_only - &reference).abs().narrow(2, 1, C).masked_select(&valid.narrow(2, 1, C)).max().double_value(&[]);
    assert!(moved > 1e-4, "the candidates' match moves their scores");
    set("clause_match.cand", 0.0);
    assert!(gap(&logits(&model), &reference) < 1e-6, "with nothing added the scores are the paper's");
}

/// The clause match compares a candidate only with the step's valid candidates: what the
/// padded candidate slots hold does not move any valid candidate's score (nor STOP's).
#[test]
fn clause_match_ignores_padded_candidates() {
    let c = clause_match_config(8);
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &c);
    let (text, steps) = random_episode(5, 4, &c);
    let assert_padded = steps.iter().any(|s| s.cand_mask.logical_not().any().int64_value(&[]) == 1);
    assert!(assert_padded, "the episode has padded candidate slots");
    let noisy: Vec<Step> = steps
        .iter()
        .map(|s| {
            let padded = s.cand_mask.narrow(0, 1, C).logical_not().unsqueeze(-1);
            let noise = Tensor::randn([C, c.view_dim], (Kind::Float, Device::Cpu)) * 5.0;
            Step {
                views: s.views.shallow_clone(),
                view_angles: s.view_angles.shallow_clone(),
                cand_feats: s.cand_feats.where_self(&padded.logical_not(), &noise),
                cand_angles: s.cand_angles.shallow_clone(),
                cand_mask: s.cand_mask.shallow_clone(),
                action: s.action,
                ret: s.ret,
                t: s.t,
            }
        })
        .collect();
    let logits = |steps: &[Step]| tch::no_grad(|| model.forward(&batch(&[(&text, steps)]), false));
    let (before, after) = (logits(&steps), logits(&noisy));
    let valid = batch(&[(&text, &steps)]).cand_mask;
    let moved = (&after - &before).abs().masked_select(&valid).max().double_value(&[]);
    assert!(moved < 1e-5, "padded candidates moved a valid score by {moved}");
    assert!((&after - &before).abs().max().double_value(&[]) < 1e-5, "masked scores stay masked");
}

fn incremental_equals_full(c: PolicyConfig) {
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &c);
    // Row 0: one 7-step episode (slides past K = 4). Row 1: 2 steps, then a 5-step episode.
    // Row 2: 3 steps, then a 4-step episode.
    let plans: Vec<Vec<usize>> = vec![vec![7], vec![2, 5], vec![3, 4]];
    let episodes: Vec<Vec<(Tensor, Vec<Step>)>> = plans
        .iter()
        .enumerate()
        .map(|(r, lens)| {
            lens.iter().enumerate().map(|(e, &len)| random_episode(len, (10 * r + e) as i64 + 3, &c)).collect()
        })
        .collect();
    let mut inc = IncrementalPolicy::new(&model, 3, Device::Cpu);
    let mut cursor = [(0usize, 0usize); 3]; // (episode, step)
    let mut prev = vec![0i64; 3];
    let mut worst = 0f64;
    for _ in 0..7 {
        let mut resets = Vec::new();
        for (r, (e, s)) in cursor.iter_mut().enumerate() {
            if *s == episodes[r][*e].1.len() {
                *e += 1;
                *s = 0;
                resets.push(r);
            }
        }
        inc.reset_rows(&resets);
        let rows: Vec<(&Tensor, &[Step])> =
            cursor.iter().enumerate().map(|(r, &(e, s))| (&episodes[r][e].0, &episodes[r][e].1[s..=s])).collect();
        let logits = inc.step(&batch(&rows), &Tensor::from_slice(&prev));
        for (r, &(e, s)) in cursor.iter().enumerate() {
            let (text, steps) = &episodes[r][e];
            let reference = full_last(&model, text, &steps[..=s]);
            let diff = (logits.select(0, r as i64) - reference).abs().max().double_value(&[]);
            worst = worst.max(diff);
            prev[r] = steps[s].action;
        }
        for (_, s) in cursor.iter_mut() {
            *s += 1;
        }
    }
    eprintln!("max abs diff {worst}");
    assert!(worst < 1e-5, "max |incremental - full| = {worst}");
}

#[test]
fn transformer_blocks_initialise_from_an_hf_gpt2_file() {
    let c = config(8);
    // An HF-style file: GPT2Model names without prefix, plus wte/wpe and mask buffers.
    let src = VarStore::new(Device::Cpu);
    let _donor = VlnGpt::new(&src.root(), &c);
    let mut named: Vec<(String, Tensor)> = src
        .variables()
        .into_iter()
        .filter(|(n, _)| n.starts_with("transformer."))
        .map(|(n, t)| (n.trim_start_matches("transformer.").to_string(), t.detach() + 0.5))
        .collect();
    named.push(("wte.weight".into(), Tensor::zeros([10, c.n_embd], (Kind::Float, Device::Cpu))));
    named.push(("wpe.weight".into(), Tensor::zeros([16, c.n_embd], (Kind::Float, Device::Cpu))));
    named.push(("h.0.attn.bias".into(), Tensor::ones([1, 1, 16, 16], (Kind::Float, Device::Cpu))));
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("gpt2.safetensors");
    let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::write_safetensors(&refs, &path).expect("write");

    let vs = VarStore::new(Device::Cpu);
    let _model = VlnGpt::new(&vs.root(), &c);
    let copied = vlngpt_policy::hf_init::load_gpt2_blocks(&vs, &path).expect("loads");
    let vars = vs.variables();
    assert_eq!(copied, vars.keys().filter(|k| k.starts_with("transformer.")).count());
    let expected = named.iter().find(|(n, _)| n == "h.1.attn.c_attn.weight").expect("present");
    assert!(vars["transformer.h.1.attn.c_attn.weight"].equal(&expected.1));

    // a wider model cannot take these weights; the error names the tensor
    let mut wide = c.clone();
    wide.n_embd = 128;
    let vs = VarStore::new(Device::Cpu);
    let _model = VlnGpt::new(&vs.root(), &wide);
    let e = vlngpt_policy::hf_init::load_gpt2_blocks(&vs, &path).expect_err("shape mismatch").to_string();
    assert!(e.contains("gpt2.safetensors") && e.contains("shape"), "{e}");
}

#[test]
fn feature_dropout_acts_in_training_only_on_every_step_of_a_window() {
    let plain = config(8);
    let dropped = PolicyConfig { feature_dropout: 0.5, ..plain.clone() };
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &dropped);
    // the same weights (copied: the global generator is shared with tests running beside)
    let mut vs_plain = VarStore::new(Device::Cpu);
    let reference = VlnGpt::new(&vs_plain.root(), &plain);
    vs_plain.copy(&vs).expect("same variables");
    let (text, steps) = random_episode(5, 2, &plain);
    let b = batch(&[(&text, &steps)]);
    let eval = tch::no_grad(|| model.forward(&b, false));
    let eval_plain = tch::no_grad(|| reference.forward(&b, false));
    assert!(eval.allclose(&eval_plain, 1e-6, 1e-6, false), "evaluation is untouched by feature dropout");
    let train = tch::no_grad(|| model.forward(&b, true));
    let train_plain = tch::no_grad(|| reference.forward(&b, true));
    assert!(train_plain.allclose(&eval_plain, 1e-6, 1e-6, false), "no dropout at all without it (dropout 0)");
    assert!(!train.allclose(&eval, 1e-3, 1e-3, false), "training sees dropped channels");
    // the mask is drawn per window, so it reaches every step of it
    let changed = (&train - &eval).abs().amax([-1].as_slice(), false);
    let all: Vec<f64> = Vec::<f64>::try_from(changed.flatten(0, -1)).expect("values");
    assert!(all.iter().all(|&d| d > 0.0), "every step of the window is affected: {all:?}");
    assert!(PolicyConfig { feature_dropout: 1.0, ..plain }.validate().is_err());
}

#[test]
fn observation_embedding_is_angle_aware_by_default_and_older_policies_keep_theirs() {
    let current = config(4);
    assert_eq!(current.observation_embedding, ObservationEmbedding::FeatureAngle);
    // a policy saved before the field existed was trained without the embedding
    let mut json = serde_json::to_value(&current).expect("serialises");
    json.as_object_mut().expect("an object").remove("observation_embedding").expect("the field is written");
    let legacy: PolicyConfig = serde_json::from_value(json).expect("deserialises");
    assert_eq!(legacy.observation_embedding, ObservationEmbedding::Feature);
    for (c, embedded) in [(current, true), (legacy, false)] {
        let vs = VarStore::new(Device::Cpu);
        let model = VlnGpt::new(&vs.root(), &c);
        let vars = vs.variables();
        assert_eq!(vars.contains_key("obs_embed.weight"), embedded, "{:?}", c.observation_embedding);
        if embedded {
            assert_eq!(vars["obs_embed.weight"].size(), [c.view_dim, c.view_in()]);
        }
        let (text, steps) = random_episode(3, 4, &c);
        let logits = tch::no_grad(|| model.forward(&batch(&[(&text, &steps)]), false));
        assert_eq!(logits.size(), [1, 3, C + 1]);
        assert!(bool::try_from(logits.isfinite().all()).expect("bool"));
    }
    assert_eq!("feature".parse::<ObservationEmbedding>(), Ok(ObservationEmbedding::Feature));
    assert_eq!("feature-angle".parse::<ObservationEmbedding>(), Ok(ObservationEmbedding::FeatureAngle));
    let e = "angles".parse::<ObservationEmbedding>().expect_err("unknown");
    assert!(e.contains("'angles'") && e.contains("feature-angle"), "{e}");
}

#[test]
fn a_checkpoint_from_before_the_observation_embedding_resumes_as_it_was_trained() {
    let data = vlngpt_tests::small_embedded(3, 1, 16);
    let encoder = HashEncoder::new(16);
    let texts = vlngpt_tests::embed_all(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.batch_size = 8;
    config.observation_embedding = Some(ObservationEmbedding::Feature);
    let mut first =
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, SimConfig::default(), Device::Cpu)
            .expect("run");
    first.train_step().expect("step");
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = dir.path().join("ckpt");
    first.save(&ckpt).expect("saves");
    // as written before the field existed: the policy without it, the settings with none
    let state = ckpt.join("state.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&state).expect("read")).expect("json");
    v["policy"].as_object_mut().expect("an object").remove("observation_embedding").expect("written");
    std::fs::write(&state, v.to_string()).expect("write");
    let pretrain = ckpt.join("pretrain.json");
    let mut p: PretrainState = serde_json::from_slice(&std::fs::read(&pretrain).expect("read")).expect("json");
    p.config.observation_embedding = None;
    std::fs::write(&pretrain, serde_json::to_vec(&p).expect("json")).expect("write");
    let resumed = Pretrainer::resume(&ckpt, &data, texts, &encoder.identity(), Device::Cpu).expect("resumes");
    assert_eq!(resumed.policy.observation_embedding, ObservationEmbedding::Feature);
    assert!(!resumed.var_store().variables().contains_key("obs_embed.weight"));
    assert_eq!(resumed.step(), 1);
}

/// The progress head is a training signal only: a policy with it scores every candidate
/// exactly as the same weights without it (the head's own weights, set to anything, change
/// no score), and it predicts one value in (0, 1) per step; a policy without it has none.
#[test]
fn the_progress_head_changes_no_score() {
    let plain_config = config(8);
    let mut c = plain_config.clone();
    c.progress_head = true;
    let (vs, model, plain) = paired_models(&c, &plain_config);
    let (text, steps) = random_episode(5, 7, &c);
    let b = batch(&[(&text, &steps)]);
    let (with, states) = tch::no_grad(|| model.forward_with_states(&b, false));
    let without = tch::no_grad(|| plain.forward(&b, false));
    assert_eq!((&with - &without).abs().max().double_value(&[]), 0.0, "the head moves no score");
    let progress = model.progress(&states).expect("a progress head");
    assert_eq!(progress.size(), vec![1, 5]);
    let values = Vec::<f32>::try_from(progress.flatten(0, -1)).expect("values");
    assert!(values.iter().all(|p| *p > 0.0 && *p < 1.0), "{values:?}");
    fill(&vs, "progress_head", 0.7);
    let after = tch::no_grad(|| model.forward(&b, false));
    assert_eq!((&after - &without).abs().max().double_value(&[]), 0.0, "its weights move no score");
    assert!(plain.progress(&states).is_none(), "no head unless asked for");
    assert!(vs.variables().keys().any(|n| n.starts_with("progress_head")));
}
