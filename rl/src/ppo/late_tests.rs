//! Late labels: a step kept by the actor (its observation and the recurrent state
//! before it) and shipped as a labels-only segment gives the learner the state the
//! actor acted from, and `update_with_late` trains L_CE on it and nothing else.

use descrl_proto::tensor::{from_i64, from_u8, to_f32};
use descrl_proto::v1::{LabelSlots, Segment};
use descrl_sim::vec_env::BatchEnv;
use tch::{Device, Tensor};

use crate::agent::Agent;
use crate::ppo::Trainer;
use crate::rollout::{labels_only_segment, Collector, KeptStep, StepHook};
use crate::RunConfig;

fn config() -> RunConfig {
    crate::test_configs::savnav_tiny(
        r#"
[env.task_config]
max_steps = 9
[model.preset_overrides.memory]
kind = "smt"
memory_size = 5
[model.preset_overrides.ad_predictor]
enabled = true
[ppo]
ce_coef = 1.0
lr = 1e-3
target_kl = 0.0
[actor]
num_envs = 3
segment_steps = 12
"#,
    )
}

/// Keeps (step, env, its kept step) for every third step of every env.
#[derive(Default)]
struct Keep {
    kept: Vec<(usize, usize, KeptStep)>,
}

impl StepHook for Keep {
    fn before_step(
        &mut self,
        _segment: u64,
        step: usize,
        env: &dyn BatchEnv,
        _actions: &[i64],
        state: Option<&Tensor>,
    ) -> Result<(), String> {
        if step % 3 == 1 {
            for i in 0..env.num_envs() {
                let kept = KeptStep {
                    obs: env.obs().rows(i..i + 1),
                    state: state.map(|s| s.narrow(1, i as i64, 1).copy()),
                };
                self.kept.push((step, i, kept));
            }
        }
        Ok(())
    }

    fn after_step(&mut self, _done: &[bool]) {}
}

/// `n` labels of `len` words each (word ids 4.., EOS-free: the CE fits them).
fn labels(n: usize, max_len: usize, len: usize) -> LabelSlots {
    let mut ids = vec![0i64; n * max_len];
    let mut mask = vec![0u8; n * max_len];
    for i in 0..n {
        for j in 0..len {
            ids[i * max_len + j] = 4 + ((i + j) % 7) as i64;
            mask[i * max_len + j] = 1;
        }
    }
    let shape = [1, n, max_len];
    LabelSlots {
        token_ids: Some(from_i64(&shape, &ids).unwrap()),
        mask: Some(from_u8(&shape, &mask).unwrap()),
        soft_ids: None,
        soft_probs: None,
    }
}

#[test]
fn a_kept_step_replays_to_the_actors_values_and_late_labels_train_ce_alone() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = config();
    tch::manual_seed(0);
    let agent = Agent::new(&config, &crate::obs_spec(&config), 4, Device::Cpu).unwrap();
    let state_field = agent.state_spec().first().map(|f| f.name.clone());
    assert!(state_field.is_some(), "the SMT over 5 steps has a state");
    let env = config.vec_env(0).unwrap();
    let mut c = Collector::new(env, 12, 3, &agent);
    let _ = c.collect(&agent, 1, 0).unwrap();
    let mut keep = Keep::default();
    let seg: Segment = c.collect_with(&agent, 1, 0, Some(&mut keep)).unwrap();
    let n = keep.kept.len();
    assert_eq!(n, 4 * 3, "steps 1, 4, 7, 10 of 3 envs");
    let at: Vec<(usize, usize)> = keep.kept.iter().map(|(t, i, _)| (*t, *i)).collect();
    let kept: Vec<KeptStep> = keep.kept.into_iter().map(|(_, _, k)| k).collect();
    let mut late = labels_only_segment(
        c.spec(),
        &kept,
        state_field.as_deref(),
        1,
        crate::test_configs::LABELS_ONLY_ID,
        0,
    )
    .unwrap();
    assert!(late.labels_only);
    assert_eq!((late.steps, late.num_envs), (1, n as u32));
    assert!(late.episodes.is_empty());

    // The learner's replay of each kept step is the actor's value at that step: the
    // state before it came along (cached memory cut at episode starts).
    let batch = crate::test_configs::one_segment_batch(&late);
    let replay = tch::no_grad(|| {
        agent
            .forward(&batch.obs, batch.h0.as_ref(), Some(&batch.not_done), false)
            .unwrap()
    });
    let actor_values = to_f32(seg.values.as_ref().unwrap(), "values").unwrap();
    let replayed: Vec<f32> = Vec::try_from(replay.values.flatten(0, -1)).unwrap();
    for (k, &(t, i)) in at.iter().enumerate() {
        let want = actor_values[t * 3 + i];
        assert!(
            (replayed[k] - want).abs() < 1e-4,
            "kept step {k} (step {t}, env {i}): learner {} against the actor's {want}",
            replayed[k]
        );
    }

    // L_CE on late labels alone: the PPO batch has no labels, the late one has them.
    let (_, max_len) = agent.ad_dims().unwrap();
    late.labels = Some(labels(n, max_len as usize, 5));
    let mut trainer = Trainer::new(agent, config);
    let first = trainer
        .update_with_late(std::slice::from_ref(&seg), std::slice::from_ref(&late))
        .unwrap();
    assert_eq!(first.late_labelled_steps, n as u64);
    assert_eq!(first.labelled_steps, 0);
    assert_eq!(
        trainer.counters.env_steps,
        12 * 3,
        "late steps are not env steps"
    );
    let ce0 = first.ce_loss.expect("late labels give L_CE");
    let mut ce = ce0;
    for _ in 0..15 {
        ce = trainer
            .update_with_late(std::slice::from_ref(&seg), std::slice::from_ref(&late))
            .unwrap()
            .ce_loss
            .unwrap();
    }
    assert!(
        ce < 0.8 * ce0,
        "L_CE on the late labels fell only from {ce0} to {ce}"
    );
    // Without late labels there is no CE at all (nothing labelled on time).
    let none = trainer.update(std::slice::from_ref(&seg)).unwrap();
    assert_eq!(none.ce_loss, None);
    assert_eq!(none.late_labelled_steps, 0);
}
