//! Gradients reach every parameter that should learn, and none that is frozen (SAVi
//! stage 2 freezes the encoders; the goal category head is frozen by default).

mod common;

use std::collections::BTreeMap;

use common::{batch, build, run, words};
use descrl_model::aux_heads::AuxTask;
use descrl_model::goal_descriptor::goal_losses;
use descrl_model::loss::ce_hard;
use descrl_model::memory::MemoryKind;
use descrl_model::PolicyConfig;
use tch::{Device, Kind, Tensor};

/// Parameters that get an exactly-zero gradient by construction: the self-attention
/// queries/keys of the policy's own decoder layers, which attend over a single token
/// (softmax over one key is 1 whatever q·k is).
fn structurally_zero(name: &str) -> bool {
    name.starts_with("decoder.policy")
        && (name.contains("self_attn.q.") || name.contains("self_attn.k."))
}

/// Backpropagates every loss of the network; returns variable name → |grad| sum, or
/// None where the gradient is undefined.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn grads(config: &PolicyConfig) -> BTreeMap<String, (bool, Option<f64>)> {
    // One backward at a time: run side by side in the test harness's threads, the
    // two tests saw an exactly-zero gradient on a head now and then (about 1 run in
    // 15; never in 30 runs one at a time).
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let b = batch(3, 4, 32);
    let (vs, policy) = build(config, &b.spec);
    let out = run(&policy, &b, true);
    let n = out.features.size()[0];
    let actions = Tensor::from_slice(&[1i64, 2, 3]).repeat([n / 3]);
    let mut loss = out
        .logits
        .log_softmax(-1, Kind::Float)
        .gather(1, &actions.unsqueeze(1), false)
        .mean(Kind::Float)
        .neg()
        + out.value.square().mean(Kind::Float);
    let vocab = config.ad_predictor.vocab_size;
    let logits = policy
        .describe_logits(&out, &words(n, 6, vocab), true)
        .expect("describe");
    loss += ce_hard(
        &logits,
        &words(n, 6, vocab),
        &Tensor::ones([n], (Kind::Bool, Device::Cpu)),
    ) * 0.1;
    if let Some(pred) = &out.goal {
        let m = pred.location.size()[0];
        let goal = Tensor::ones([m, 2], (Kind::Float, Device::Cpu));
        let cat = Tensor::full([m], 3, (Kind::Int64, Device::Cpu));
        let (l, c) = goal_losses(
            pred,
            &goal,
            &cat,
            &Tensor::ones([m], (Kind::Bool, Device::Cpu)),
        );
        loss = loss + l + c;
    }
    let mut targets = BTreeMap::new();
    targets.insert(AuxTask::NextAction, actions.shallow_clone());
    targets.insert(
        AuxTask::Progress,
        Tensor::full([n], 0.3, (Kind::Float, Device::Cpu)),
    );
    targets.insert(
        AuxTask::NextFrame,
        Tensor::ones([n, config.visual.out_dim], (Kind::Float, Device::Cpu)),
    );
    targets.insert(
        AuxTask::NextSpectrogram,
        Tensor::ones([n, 2 * 65 * 26], (Kind::Float, Device::Cpu)),
    );
    targets.insert(
        AuxTask::GoalLocation,
        Tensor::ones([n, 2], (Kind::Float, Device::Cpu)),
    );
    targets.insert(
        AuxTask::GoalCategory,
        Tensor::full([n], 5, (Kind::Int64, Device::Cpu)),
    );
    let aux = policy
        .aux
        .losses(
            &out.features,
            &targets,
            &Tensor::ones([n], (Kind::Bool, Device::Cpu)),
        )
        .expect("aux");
    assert_eq!(aux.len(), config.aux.tasks.len());
    for l in aux.values() {
        loss += l;
    }
    loss.backward();
    vs.variables()
        .into_iter()
        .map(|(name, t)| {
            let g = t.grad();
            let g = g
                .defined()
                .then(|| g.abs().sum(Kind::Double).double_value(&[]));
            (name, (t.requires_grad(), g))
        })
        .collect()
}

fn assert_learns(config: &PolicyConfig, frozen_prefixes: &[&str]) {
    let g = grads(config);
    assert!(g.len() > 20, "{} variables", g.len());
    for (name, (trainable, grad)) in &g {
        let frozen = frozen_prefixes.iter().any(|p| name.starts_with(p));
        if frozen {
            assert!(
                !trainable && grad.is_none(),
                "{name} is frozen but has a gradient {grad:?}"
            );
            continue;
        }
        assert!(trainable, "{name} should learn");
        let grad = grad.unwrap_or_else(|| panic!("{name}: no gradient reached it"));
        if !structurally_zero(name) {
            assert!(grad > 0.0, "{name}: zero gradient");
        }
    }
}

fn with_all_aux(mut c: PolicyConfig) -> PolicyConfig {
    c.aux.tasks = AuxTask::ALL.to_vec();
    c
}

#[test]
fn gradients_reach_every_trainable_parameter() {
    // Stage 1: everything learns except the pre-trained goal category head.
    assert_learns(
        &with_all_aux(PolicyConfig::tiny()),
        &["goal_descriptor.category."],
    );
    let mut gru = with_all_aux(PolicyConfig::av_nav());
    gru.attention.d_model = 32;
    gru.attention.heads = 4;
    gru.visual.out_dim = 32;
    assert_eq!(gru.memory.kind, MemoryKind::Gru);
    assert_learns(&gru, &[]);
}

#[test]
fn savi_stage_2_freezes_the_encoders() {
    let mut c = with_all_aux(PolicyConfig::tiny());
    c.freeze_encoders = true;
    assert_learns(&c, &["encoder.", "goal_descriptor.category."]);
}

/// `goal_descriptor.share_audio`: the goal losses alone train the policy's own audio
/// encoder (there is no second audio CNN), every parameter still learns, and without
/// the policy's audio encoder the option is refused by name.
#[test]
fn a_goal_descriptor_on_the_policys_audio_features_trains_that_encoder() {
    let mut c = with_all_aux(PolicyConfig::tiny());
    c.goal_descriptor.share_audio = true;
    assert_learns(&c, &["goal_descriptor.category."]);

    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let b = batch(3, 2, 32);
    let (vs, policy) = build(&c, &b.spec);
    let names: Vec<String> = vs.variables().into_keys().collect();
    assert!(
        !names.iter().any(|n| n.starts_with("goal_descriptor.audio")),
        "one audio CNN: {names:?}"
    );
    let out = run(&policy, &b, true);
    let pred = out.goal.as_ref().expect("goal predictions");
    let m = pred.location.size()[0];
    let (l, _) = goal_losses(
        pred,
        &Tensor::ones([m, 2], (Kind::Float, Device::Cpu)),
        &Tensor::full([m], 3, (Kind::Int64, Device::Cpu)),
        &Tensor::ones([m], (Kind::Bool, Device::Cpu)),
    );
    l.backward();
    let audio: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(n, _)| n.starts_with("encoder.audio."))
        .collect();
    assert!(!audio.is_empty(), "{names:?}");
    for (n, t) in &audio {
        let g = t.grad();
        assert!(
            g.defined() && g.abs().sum(Kind::Double).double_value(&[]) > 0.0,
            "{n}: the location loss does not reach the policy's audio encoder"
        );
    }

    let mut no_audio = PolicyConfig::tiny();
    no_audio.goal_descriptor.share_audio = true;
    no_audio.audio.enabled = false;
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let e = match descrl_model::Policy::new(&vs.root(), &no_audio, &b.spec) {
        Ok(_) => panic!("share_audio without the policy's audio encoder was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("goal_descriptor.share_audio"), "{e}");
}
