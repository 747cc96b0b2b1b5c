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
    let (_, loaded, val) = shipped_val(48, 3);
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

/// The shipped generator (its directory and the loaded model) and `samples` val
/// windows of its own data spec from `scenes` scenes.
fn shipped_val(
    samples: usize,
    scenes: usize,
) -> (std::path::PathBuf, train::LoadedGenerator, Dataset) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/adgen-tiny");
    let loaded = train::load(&dir, Device::Cpu).expect("the shipped generator loads");
    let spec = &loaded.checkpoint.spec;
    let mut data_spec = spec.val.clone();
    data_spec.samples = samples;
    data_spec.scenes = scenes;
    let val = Dataset::build(
        &data_spec,
        Split::Val,
        spec.model.max_frames as usize,
        spec.model.max_len as usize,
    )
    .expect("val data");
    (dir, loaded, val)
}

/// Frames `from..to` of `w` as a window of their own, keyed as a request's would be.
fn cut(
    w: &descrl_teacher::service::window::Window,
    from: usize,
    to: usize,
) -> descrl_teacher::service::window::Window {
    let px = w.resolution * w.resolution;
    descrl_teacher::service::window::Window {
        frames: to - from,
        resolution: w.resolution,
        rgb: w.rgb[from * px * 3..to * px * 3].to_vec(),
        depth: w.depth[from * px..to * px].to_vec(),
        semantic: w.semantic[from * px..to * px].to_vec(),
        actions: w.actions[from..to].to_vec(),
        mask: w.mask[from..to].to_vec(),
        mode: w.mode,
        frame_keys: Vec::new(),
        key: 0,
    }
    .keyed()
}

/// Token ids and soft targets (ids, probabilities) of one answer.
fn answer(d: &descrl_proto::v1::Description) -> (Vec<i64>, Vec<i64>, Vec<f32>) {
    use descrl_transport::tensor;
    let s = d
        .soft_targets
        .as_ref()
        .expect("soft targets were asked for");
    (
        d.token_ids.clone(),
        tensor::to_i64(s.ids.as_ref().expect("ids"), "ids").expect("ids"),
        tensor::to_f32(s.probs.as_ref().expect("probs"), "probs").expect("probs"),
    )
}

fn same_answers(a: &[(Vec<i64>, Vec<i64>, Vec<f32>)], b: &[(Vec<i64>, Vec<i64>, Vec<f32>)]) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(x.0, y.0, "window {i}: the words differ");
        assert_eq!(x.1, y.1, "window {i}: the soft-target ids differ");
        let diff =
            x.2.iter()
                .zip(&y.2)
                .map(|(p, q)| (p - q).abs())
                .fold(0f32, f32::max);
        assert!(
            diff < 1e-5,
            "window {i}: soft-target probabilities differ by {diff}"
        );
    }
}

fn label_all(
    backend: &mut descrl_teacher::service::adgen::AdgenBackend,
    windows: &[descrl_teacher::service::window::Window],
) -> Vec<(Vec<i64>, Vec<i64>, Vec<f32>)> {
    use descrl_model::decoding::DecodeStrategy;
    use descrl_teacher::service::adgen::Backend;
    let refs: Vec<_> = windows.iter().collect();
    backend
        .label(&refs, &DecodeStrategy::Greedy, 5)
        .expect("labelled")
        .iter()
        .map(|d| answer(d.as_ref().expect("a label")))
        .collect()
}

/// The shipped generator, its val windows, and overlapping windows cut from them (as
/// an actor's consecutive windows overlap), of different lengths.
fn shipped_windows() -> (
    std::path::PathBuf,
    Vec<descrl_teacher::service::window::Window>,
) {
    let (dir, _, val) = shipped_val(16, 2);
    let mut windows = Vec::new();
    for i in 0..6.min(val.len()) {
        let w = val.window(i).expect("window");
        let n = w.frames;
        windows.push(cut(&w, 0, n));
        windows.push(cut(&w, n / 2, n));
        windows.push(cut(&w, 0, (n / 2).max(1)));
    }
    (dir, windows)
}

#[test]
fn the_fast_labellers_match_the_reference_and_reuse_shared_frames() {
    use descrl_teacher::service::adgen::{AdgenBackend, Decoder};
    let _torch = torch_lock();
    let (dir, windows) = shipped_windows();
    let mut reference = AdgenBackend::load(&dir, Device::Cpu).expect("load");
    reference.decoder = Decoder::Reference;
    let want = label_all(&mut reference, &windows);
    // Both fast decoders: libtorch with its key/value cache, and the plain-Rust one
    // `serve` runs (the default).
    let mut libtorch = AdgenBackend::load(&dir, Device::Cpu).expect("load");
    libtorch.decoder = Decoder::Libtorch;
    same_answers(&label_all(&mut libtorch, &windows), &want);
    let mut fast = AdgenBackend::load(&dir, Device::Cpu).expect("load");
    assert_eq!(fast.decoder, Decoder::Native);
    let got = label_all(&mut fast, &windows);
    same_answers(&got, &want);
    // Each distinct frame went through the CNN once; the overlapping windows' shared
    // frames came from the cache.
    let positions: usize = windows.iter().map(|w| w.frames).sum();
    let distinct: std::collections::HashSet<u128> = windows
        .iter()
        .flat_map(|w| w.frame_keys.iter().copied())
        .collect();
    let s = fast.last_stages;
    assert_eq!(s.frames_computed, distinct.len());
    assert_eq!(
        s.frames_cached, 0,
        "nothing was cached before the first batch"
    );
    assert!(
        distinct.len() < positions,
        "the windows should share frames"
    );
    // Again: every frame from the cache, the same answers.
    let again = label_all(&mut fast, &windows);
    assert_eq!(fast.last_stages.frames_computed, 0);
    assert_eq!(fast.last_stages.frames_cached, positions);
    same_answers(&again, &want);
}

#[test]
fn a_changed_frame_is_never_served_from_the_frame_cache() {
    use descrl_teacher::service::adgen::AdgenBackend;
    let _torch = torch_lock();
    let (dir, windows) = shipped_windows();
    let a = windows
        .iter()
        .find(|w| w.frames >= 3)
        .expect("a window of 3+ frames")
        .clone();
    let mut fast = AdgenBackend::load(&dir, Device::Cpu).expect("load");
    label_all(&mut fast, std::slice::from_ref(&a));
    // One depth value of the last frame moved: only that frame's key changes.
    let mut b = a.clone();
    let px = b.resolution * b.resolution;
    b.depth[(b.frames - 1) * px + 7] += 0.5;
    let b = b.keyed();
    let n = a.frames;
    assert_eq!(a.frame_keys[..n - 1], b.frame_keys[..n - 1]);
    assert_ne!(a.frame_keys[n - 1], b.frame_keys[n - 1]);
    assert_ne!(a.key, b.key);
    let got = label_all(&mut fast, std::slice::from_ref(&b));
    assert_eq!(
        fast.last_stages.frames_computed, 1,
        "the changed frame went through the CNN"
    );
    assert_eq!(fast.last_stages.frames_cached, n - 1);
    let mut fresh = AdgenBackend::load(&dir, Device::Cpu).expect("load");
    same_answers(&got, &label_all(&mut fresh, std::slice::from_ref(&b)));
    // Another action on the same frames: the frame keys stay, the window's key does not.
    let mut c = a.clone();
    c.actions[0] = (c.actions[0] + 1) % 4;
    let c = c.keyed();
    assert_eq!(a.frame_keys, c.frame_keys);
    assert_ne!(a.key, c.key);
}
