//! Every preset builds and runs on simulator observations; the decoder-sharing grid
//! (N_SD × TE) works; a config that does not fit the spec fails naming the field.

mod common;

use common::{batch, batch_of, build, run, words};
use descrl_model::goal_descriptor::BeliefSpan;
use descrl_model::{ModelError, Policy, PolicyConfig};
use descrl_sim::obs::DType;
use descrl_sim::task::TaskKind;
use tch::{nn, Device};

fn check_outputs(config: &PolicyConfig, b: i64, m: i64) {
    check_outputs_of(TaskKind::SavNav, config, b, m);
}

fn check_outputs_of(task: TaskKind, config: &PolicyConfig, b: i64, m: i64) {
    let batch = batch_of(task, b as usize, m, 64);
    let (_vs, policy) = build(config, &batch.spec);
    let out = run(&policy, &batch, false);
    let n = if policy.config.memory.kind.is_recurrent() {
        b * m
    } else {
        b
    };
    assert_eq!(out.logits.size(), vec![n, config.num_actions]);
    assert_eq!(out.value.size(), vec![n]);
    assert_eq!(
        out.logits.isfinite().all().int64_value(&[]),
        1,
        "finite logits"
    );
    let l = 6;
    let logits = policy
        .describe_logits(&out, &words(n, l, config.ad_predictor.vocab_size), false)
        .expect("describe");
    assert_eq!(logits.size(), vec![n, l, config.ad_predictor.vocab_size]);
    // The decoder on some samples only gives those samples' logits (what the PPO
    // update's CE runs on: the labelled steps alone).
    let w = words(n, l, config.ad_predictor.vocab_size);
    let all = policy.describe_logits(&out, &w, false).expect("describe");
    let rows = tch::Tensor::from_slice(&[n - 1, 0]);
    let some = policy
        .describe_logits_rows(&out, Some(&rows), &w.index_select(0, &rows), false)
        .expect("describe rows");
    let diff = (some - all.index_select(0, &rows))
        .abs()
        .max()
        .double_value(&[]);
    assert!(diff < 1e-5, "rows' logits differ by {diff}");
}

#[test]
fn every_preset_runs_forward() {
    check_outputs(&PolicyConfig::tiny(), 3, 4);
    check_outputs(&PolicyConfig::savi(), 2, 3);
    check_outputs(&PolicyConfig::av_nav(), 2, 3);
    assert!(PolicyConfig::preset("nope")
        .unwrap_err()
        .to_string()
        .contains("allowed are savi"));
}

/// The VLN agents (with the ADPredictor of their DescRL rows) on VLN observations;
/// without the instruction field they refuse to build, naming the switch.
#[test]
fn the_vln_presets_run_forward_on_vln_observations() {
    for mut c in [PolicyConfig::seq2seq(), PolicyConfig::cross_modal()] {
        c.visual.input_size = 64;
        c.ad_predictor.enabled = true;
        check_outputs_of(TaskKind::Vln, &c, 3, 4);
        let savnav = batch(2, 1, 64);
        let e = Policy::new(&nn::VarStore::new(Device::Cpu).root(), &c, &savnav.spec)
            .err()
            .expect("no instruction field")
            .to_string();
        assert!(e.contains("instruction"), "{e}");
    }
}

#[test]
fn shared_decoder_grid_works() {
    for n_sd in 0..=3 {
        for te in [false, true] {
            let mut c = PolicyConfig::tiny();
            c.decoder.shared_layers = n_sd;
            c.decoder.task_embedding = te;
            check_outputs(&c, 2, 3);
            let vs = nn::VarStore::new(Device::Cpu);
            let b = batch(1, 1, 32);
            Policy::new(&vs.root(), &c, &b.spec).expect("builds");
            let names: Vec<String> = vs.variables().into_keys().collect();
            let has_te = names.iter().any(|n| n.contains("task_embedding"));
            assert_eq!(has_te, te && n_sd > 0, "N_SD={n_sd} TE={te}: {names:?}");
            let shared = names
                .iter()
                .filter(|n| n.starts_with("decoder.shared") && n.ends_with("norm1.weight"))
                .count();
            assert_eq!(shared as i64, n_sd);
        }
    }
}

#[test]
fn a_config_that_does_not_fit_the_spec_names_the_field() {
    let b = batch(1, 1, 32);
    let vs = nn::VarStore::new(Device::Cpu);
    // ObjNav's category input on a SAVNav spec.
    let mut c = PolicyConfig::tiny();
    c.use_category = true;
    let err = Policy::new(&vs.root(), &c, &b.spec)
        .err()
        .expect("must fail");
    assert!(
        matches!(&err, ModelError::ObsMismatch { field, config_field, .. } if field == "category" && config_field == "use_category"),
        "{err}"
    );
    // A spectrogram of another shape.
    let mut spec = b.spec.clone();
    let i = spec.index("spectrogram").expect("spectrogram");
    spec.fields[i].shape = vec![2, 10, 10];
    let err = Policy::new(&vs.root(), &PolicyConfig::tiny(), &spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        err.contains("spectrogram") && err.contains("too small"),
        "{err}"
    );
    // Depth given as u8.
    let mut spec = b.spec.clone();
    let i = spec.index("depth").expect("depth");
    spec.fields[i].dtype = DType::U8;
    let err = Policy::new(&vs.root(), &PolicyConfig::tiny(), &spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        err.contains("`depth`") && err.contains("visual.use_depth"),
        "{err}"
    );
    // A privileged field is never a policy input.
    let mut spec = b.spec.clone();
    let i = spec.index("prev_action").expect("prev_action");
    spec.fields[i].privileged = true;
    let err = Policy::new(&vs.root(), &PolicyConfig::tiny(), &spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("privileged"), "{err}");
    // Values checked on their own.
    let mut c = PolicyConfig::tiny();
    c.attention.heads = 5;
    let err = Policy::new(&vs.root(), &c, &b.spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("attention.heads"), "{err}");
    let mut c = PolicyConfig::av_nav();
    c.goal_descriptor.enabled = true;
    let err = Policy::new(&vs.root(), &c, &b.spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("goal_descriptor.enabled"), "{err}");
    // SAVi's episode belief weighs the belief so far below 1.
    let mut c = PolicyConfig::tiny();
    c.goal_descriptor.belief = BeliefSpan::Episode;
    c.goal_descriptor.belief_weight = 1.0;
    let err = Policy::new(&vs.root(), &c, &b.spec)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("goal_descriptor.belief_weight"), "{err}");
    c.goal_descriptor.belief_weight = 0.5;
    assert!(Policy::new(&(&vs.root() / "episode"), &c, &b.spec).is_ok());
}

#[test]
fn configs_round_trip_through_json_and_reject_unknown_fields() {
    let c = PolicyConfig::savi();
    let json = serde_json::to_string(&c).unwrap();
    assert_eq!(serde_json::from_str::<PolicyConfig>(&json).unwrap(), c);
    let bad = json.replacen("\"num_actions\"", "\"num_action\"", 1);
    let err = serde_json::from_str::<PolicyConfig>(&bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("num_action"), "{err}");
}
