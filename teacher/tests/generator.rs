//! Phase 1 end to end on a small speaker set: CE falls, the held-out report is
//! consistent, and the checkpoint reads back into a model that scores the same.

use descrl_model::fixtures::torch_lock;
use descrl_sim::split::Split;
use descrl_teacher::generator::data::Dataset;
use descrl_teacher::generator::train::{self, GeneratorSpec};
use tch::Device;

fn small_spec() -> GeneratorSpec {
    let mut spec = GeneratorSpec::tiny();
    spec.train.samples = 64;
    spec.train.scenes = 4;
    spec.val.samples = 16;
    spec.val.scenes = 2;
    spec.steps = 60;
    spec.batch_size = 16;
    spec.eval_every = 30;
    spec.lr = 3e-3;
    spec.keep = train::Keep::Last;
    spec
}

/// A loaded checkpoint scored again on the spec's held-out set.
fn reevaluate(loaded: &train::LoadedGenerator, spec: &GeneratorSpec) -> train::EvalReport {
    let val = Dataset::build(
        &spec.val,
        Split::Val,
        spec.model.max_frames as usize,
        spec.model.max_len as usize,
    )
    .expect("val data");
    train::evaluate(&loaded.model, &val, Device::Cpu).expect("evaluates")
}

#[test]
fn training_lowers_ce_and_the_checkpoint_reads_back() {
    let _torch = torch_lock();
    tch::set_num_threads(1);
    let spec = small_spec();
    let dir = tempfile::tempdir().expect("tempdir");
    let mut reports = Vec::new();
    let last =
        train::train(&spec, Device::Cpu, dir.path(), |r| reports.push(r.clone())).expect("trains");
    assert_eq!(reports.len(), 2, "evaluations at steps 30 and 60");
    assert_eq!(last.step, 60);
    assert_eq!(last.val_examples, 16);
    // An untrained decoder over ~300 words starts near ln(300) ≈ 5.7 nats.
    assert!(
        last.train_ce < 4.0,
        "train CE after 60 steps: {}",
        last.train_ce
    );
    assert!(last.val_token_accuracy > 0.1 && last.val_token_accuracy <= 1.0);
    assert!((0.0..=1.0).contains(&last.val_bleu4));
    assert!(!last.captions.is_empty());

    let loaded = train::load(dir.path(), Device::Cpu).expect("loads");
    assert_eq!(loaded.checkpoint.spec, spec);
    let again = reevaluate(&loaded, &spec);
    assert!(
        (again.val_ce - last.val_ce).abs() < 1e-4,
        "reloaded val CE {} vs {}",
        again.val_ce,
        last.val_ce
    );
    assert_eq!(again.val_bleu4, last.val_bleu4);

    // A vocabulary that is not this build's is refused, naming both sizes.
    let path = dir.path().join("vocab.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("vocab")).expect("json");
    v["words"].as_array_mut().expect("words").pop();
    std::fs::write(&path, v.to_string()).expect("write");
    let err = match train::load(dir.path(), Device::Cpu) {
        Ok(_) => panic!("a checkpoint with another vocabulary loaded"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        err.contains("is not this build's speaker vocabulary"),
        "{err}"
    );
}

/// `keep = best_ce`: the checkpoint holds the weights of the evaluation with the
/// lowest held-out CE, not the last step's (the set-up over-fits 16 paths so that the
/// best is an early one), and says so.
#[test]
fn the_checkpoint_keeps_the_best_evaluation() {
    let _torch = torch_lock();
    tch::set_num_threads(1);
    let mut spec = small_spec();
    spec.train.samples = 16;
    spec.steps = 120;
    spec.eval_every = 20;
    spec.lr = 1e-2;
    spec.keep = train::Keep::BestCe;
    let dir = tempfile::tempdir().expect("tempdir");
    let mut reports = Vec::new();
    let kept =
        train::train(&spec, Device::Cpu, dir.path(), |r| reports.push(r.clone())).expect("trains");
    let ces: Vec<f64> = reports.iter().map(|r| r.val_ce).collect();
    let min = ces.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(kept.val_ce, min, "kept {} of {ces:?}", kept.step);
    assert!(
        kept.step < spec.steps,
        "the set-up must over-fit for this test to mean something: {ces:?}"
    );
    let loaded = train::load(dir.path(), Device::Cpu).expect("loads");
    assert_eq!(loaded.checkpoint.report.step, kept.step);
    assert_eq!(
        loaded.checkpoint.last.as_ref().map(|r| r.step),
        Some(spec.steps)
    );
    let again = reevaluate(&loaded, &spec);
    assert!(
        (again.val_ce - kept.val_ce).abs() < 1e-4,
        "reloaded val CE {} vs the kept {}",
        again.val_ce,
        kept.val_ce
    );
}

#[test]
fn a_spec_that_does_not_fit_the_model_is_refused_with_the_field_named() {
    let mut spec = small_spec();
    spec.train.resolution = 64;
    let err = spec.validate().expect_err("refused").to_string();
    assert!(err.contains("train.resolution 64"), "{err}");
    let mut spec = small_spec();
    spec.model.vocab_size = 10;
    let err = spec.validate().expect_err("refused").to_string();
    assert!(err.contains("model.vocab_size 10"), "{err}");
}

#[test]
fn a_directory_without_a_checkpoint_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let err = match train::load(dir.path(), Device::Cpu) {
        Ok(_) => panic!("an empty directory loaded"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("is not an ADGenerator checkpoint"), "{err}");
}

/// The cached decoding (one position per word, each window leaving the batch at its
/// EOS) says exactly what re-running the decoder over the whole prefix says, on the
/// shipped generator and rendered windows of different lengths (the frame mask is
/// exercised), and its word probabilities match the teacher-forced pass to 1e-5.
#[test]
fn cached_decoding_matches_the_full_prefix_decoding() {
    use descrl_model::decoding::DecodeStrategy;
    let _torch = torch_lock();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/adgen-tiny");
    let loaded = train::load(&dir, Device::Cpu).expect("the shipped generator loads");
    let spec = &loaded.checkpoint.spec;
    let mut data_spec = spec.val.clone();
    data_spec.samples = 48;
    data_spec.scenes = 3;
    let val = Dataset::build(
        &data_spec,
        Split::Val,
        spec.model.max_frames as usize,
        spec.model.max_len as usize,
    )
    .expect("val data");
    let idx: Vec<usize> = (0..val.len()).collect();
    let batch = val.batch(&idx, Device::Cpu).expect("batch");
    let mask = batch.frames.window().mask.shallow_clone();
    let lens = mask.sum_dim_intlist(1, false, tch::Kind::Int64);
    assert!(
        lens.min().int64_value(&[]) < lens.max().int64_value(&[]),
        "the windows should differ in length"
    );
    let _guard = tch::no_grad_guard();
    let model = &loaded.model;
    let ctx = model.encode(&batch.frames.window(), false).expect("encode");
    let cached = model
        .generate(&ctx, &DecodeStrategy::Greedy)
        .expect("cached");
    let full = model
        .generate_uncached(&ctx, &DecodeStrategy::Greedy)
        .expect("uncached");
    assert_eq!(cached, full);
    let lengths: std::collections::BTreeSet<usize> = cached.iter().map(Vec::len).collect();
    assert!(lengths.len() > 1, "sentences should end at different words");
    // Logits: the cached steps over a fixed sentence against the teacher-forced pass.
    let words = batch.tokens.narrow(1, 0, 12);
    let forced = model.forward(&ctx, &words, false).expect("forced");
    let stepped = model.forced_logits_cached(&ctx, &words).expect("stepped");
    // Soft targets are these logits' softmax: equal to 1e-5 as probabilities.
    let p = |l: &tch::Tensor| l.softmax(-1, tch::Kind::Float);
    let diff = (p(&forced) - p(&stepped)).abs().max().double_value(&[]);
    assert!(diff < 1e-5, "cached word probabilities differ by {diff}");
}
