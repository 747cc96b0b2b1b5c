//! The ADPredictor and the ADGenerator each overfit a tiny batch (CE < 0.05), and
//! greedy decoding then reproduces the targets.

mod common;

use common::{batch, build, run};
use descrl_model::ad_generator::{AdGenerator, AdGeneratorConfig, FrameWindow};
use descrl_model::decoding::DecodeStrategy;
use descrl_model::fixtures::{speaker_vocab, torch_lock};
use descrl_model::loss::ce_hard;
use descrl_model::PolicyConfig;
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

const TARGET_CE: f64 = 0.05;

#[test]
fn ad_predictor_overfits_a_tiny_batch() {
    let _torch = torch_lock();
    tch::manual_seed(0);
    let (vocab, texts) = speaker_vocab(4, 11).expect("speaker texts");
    let mut c = PolicyConfig::tiny();
    c.ad_predictor.vocab_size = vocab.len() as i64;
    c.ad_predictor.max_len = 48;
    let b = batch(4, 2, 32);
    let (vs, policy) = build(&c, &b.spec);
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let targets = vocab.encode_batch(&refs, 48);
    let all = Tensor::ones([4], (Kind::Bool, Device::Cpu));
    let mut opt = nn::Adam::default().build(&vs, 3e-3).expect("adam");
    let mut ce = f64::INFINITY;
    for _ in 0..400 {
        let out = run(&policy, &b, true);
        let loss = ce_hard(
            &policy
                .describe_logits(&out, &targets, true)
                .expect("logits"),
            &targets,
            &all,
        );
        opt.backward_step(&loss);
        ce = loss.double_value(&[]);
        if ce < TARGET_CE {
            break;
        }
    }
    assert!(ce < TARGET_CE, "ADPredictor CE stayed at {ce}");
    let out = run(&policy, &b, false);
    let said = policy
        .describe(&out, &DecodeStrategy::Greedy)
        .expect("decode");
    assert_eq!(
        vocab.decode(&said[0]),
        vocab.decode(&vocab.encode(&texts[0], 48))
    );
    // `describe` decodes with a key/value cache; the full-prefix decoding is the
    // reference, on the trained weights (sentences of different lengths).
    let full = policy
        .describe_uncached(&out, &DecodeStrategy::Greedy)
        .expect("decode");
    assert_eq!(said, full);
    let lengths: std::collections::BTreeSet<usize> = said.iter().map(Vec::len).collect();
    assert!(lengths.len() > 1, "sentences of one length: {lengths:?}");
}

/// The cached decoding with the goal descriptor's belief as the first token ŵ_0 (and
/// an untrained network, whose sentences run to `max_len`) equals the full-prefix one.
#[test]
fn cached_descriptions_match_with_the_goal_belief_as_first_token() {
    let _torch = torch_lock();
    tch::manual_seed(3);
    let mut c = PolicyConfig::tiny();
    c.goal_descriptor.enabled = true;
    c.ad_predictor.max_len = 12;
    let b = batch(6, 3, 32);
    let (_vs, policy) = build(&c, &b.spec);
    let out = run(&policy, &b, false);
    assert!(out.v_lc.is_some(), "the goal belief feeds the first token");
    let cached = policy
        .describe(&out, &DecodeStrategy::Greedy)
        .expect("cached");
    let full = policy
        .describe_uncached(&out, &DecodeStrategy::Greedy)
        .expect("uncached");
    assert_eq!(cached, full);
    assert_eq!(cached.len(), 6);
}

#[test]
fn ad_generator_overfits_a_tiny_batch() {
    let _torch = torch_lock();
    tch::manual_seed(0);
    let (vocab, texts) = speaker_vocab(4, 5).expect("speaker texts");
    let mut c = AdGeneratorConfig::tiny();
    c.vocab_size = vocab.len() as i64;
    c.max_len = 48;
    let vs = nn::VarStore::new(Device::Cpu);
    let gen = AdGenerator::new(&vs.root(), &c).expect("builds");
    let (b, t, r) = (4, 5, 32);
    let rgb = Tensor::randint(256, [b, t, r, r, 3], (Kind::Uint8, Device::Cpu));
    let depth = Tensor::rand([b, t, r, r, 1], (Kind::Float, Device::Cpu));
    let semantic = Tensor::randint(22, [b, t, r, r], (Kind::Uint8, Device::Cpu));
    let actions = Tensor::randint(4, [b, t], (Kind::Int64, Device::Cpu));
    let mask = Tensor::ones([b, t], (Kind::Bool, Device::Cpu));
    let w = FrameWindow {
        rgb: &rgb,
        depth: &depth,
        semantic: &semantic,
        actions: &actions,
        mask: &mask,
    };
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let targets = vocab.encode_batch(&refs, 48);
    let all = Tensor::ones([b], (Kind::Bool, Device::Cpu));
    let mut opt = nn::Adam::default().build(&vs, 3e-3).expect("adam");
    let mut ce = f64::INFINITY;
    for _ in 0..400 {
        let ctx = gen.encode(&w, true).expect("encode");
        let loss = ce_hard(
            &gen.forward(&ctx, &targets, true).expect("logits"),
            &targets,
            &all,
        );
        opt.backward_step(&loss);
        ce = loss.double_value(&[]);
        if ce < TARGET_CE {
            break;
        }
    }
    assert!(ce < TARGET_CE, "ADGenerator CE stayed at {ce}");
    let ctx = gen.encode(&w, false).expect("encode");
    let said = gen
        .generate(&ctx, &DecodeStrategy::Greedy)
        .expect("generate");
    assert_eq!(
        vocab.decode(&said[1]),
        vocab.decode(&vocab.encode(&texts[1], 48))
    );
}
