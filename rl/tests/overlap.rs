//! Overlapped collection (`actor.overlap_steps`): with an env of two step groups, the
//! collector chooses one group's actions while the other's step is in flight, and
//! the segment is the one stepping every env at once gives: the same observations,
//! actions, rewards, episodes and carried GRU state.

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use descrl_proto::tensor::{to_f32, to_i64};
use descrl_proto::v1::Segment;
use descrl_rl::rollout::Collector;
use descrl_rl::{Agent, RunConfig};
use descrl_sim::obs::{Buffer, ObsBatch, ObsSpec};
use descrl_sim::vec_env::{BatchEnv, StepBatch, VecEnv};
use descrl_sim::Result;
use tch::Device;

/// Two vector envs as one batch of two step groups. A group's step runs only when it
/// is finished, as a server's answer comes when it comes; until then its rows keep
/// their observations. `overlapped` counts steps started while another was in flight.
struct Grouped {
    parts: Vec<VecEnv>,
    obs: ObsBatch,
    batch: StepBatch,
    pending: Vec<Option<Vec<i64>>>,
    overlapped: Arc<AtomicUsize>,
}

impl Grouped {
    fn new(config: &RunConfig, overlapped: Arc<AtomicUsize>) -> Grouped {
        let parts: Vec<VecEnv> = (0..2).map(|i| config.vec_env(i).unwrap()).collect();
        let n = parts.iter().map(|p| p.num_envs()).sum();
        let mut g = Grouped {
            obs: ObsBatch::new(parts[0].spec().clone(), n),
            batch: StepBatch::new(n),
            pending: vec![None, None],
            parts,
            overlapped,
        };
        for k in 0..2 {
            g.copy_rows(k);
        }
        g
    }

    fn range(&self, k: usize) -> Range<usize> {
        let from: usize = self.parts[..k].iter().map(|p| p.num_envs()).sum();
        from..from + self.parts[k].num_envs()
    }

    /// Part k's observations into its rows.
    fn copy_rows(&mut self, k: usize) {
        let rows = self.range(k);
        for (f, (dst, src)) in self.obs.spec.fields.iter().zip(
            self.obs
                .buffers
                .iter_mut()
                .zip(&self.parts[k].obs().buffers),
        ) {
            let at = rows.start * f.numel()..rows.end * f.numel();
            match (dst, src) {
                (Buffer::U8(d), Buffer::U8(s)) => d[at].copy_from_slice(s),
                (Buffer::F32(d), Buffer::F32(s)) => d[at].copy_from_slice(s),
                (Buffer::I64(d), Buffer::I64(s)) => d[at].copy_from_slice(s),
                _ => unreachable!(),
            }
        }
    }

    fn run_step(&mut self, k: usize, actions: &[i64]) -> Result<()> {
        let rows = self.range(k);
        let out = self.parts[k].step(actions)?.clone();
        for (i, r) in rows.clone().enumerate() {
            self.batch.rewards[r] = out.rewards[i];
            self.batch.terminated[r] = out.terminated[i];
            self.batch.truncated[r] = out.truncated[i];
            self.batch.reports[r] = out.reports[i].clone();
        }
        self.copy_rows(k);
        Ok(())
    }
}

impl BatchEnv for Grouped {
    fn num_envs(&self) -> usize {
        self.obs.num_envs
    }
    fn num_actions(&self) -> usize {
        self.parts[0].num_actions()
    }
    fn spec(&self) -> &ObsSpec {
        &self.obs.spec
    }
    fn obs(&self) -> &ObsBatch {
        &self.obs
    }
    fn step(&mut self, actions: &[i64]) -> Result<&StepBatch> {
        for k in 0..2 {
            let rows = self.range(k);
            self.run_step(k, &actions[rows])?;
        }
        Ok(&self.batch)
    }
    fn step_groups(&self) -> Vec<Range<usize>> {
        (0..2).map(|k| self.range(k)).collect()
    }
    fn start_group_step(&mut self, g: usize, actions: &[i64]) -> Result<()> {
        assert!(self.pending[g].is_none(), "group {g} started twice");
        if self.pending.iter().any(Option::is_some) {
            self.overlapped.fetch_add(1, Ordering::Relaxed);
        }
        self.pending[g] = Some(actions.to_vec());
        Ok(())
    }
    fn finish_group_step(&mut self, g: usize) -> Result<&StepBatch> {
        let actions = self.pending[g].take().expect("finished before it started");
        self.run_step(g, &actions)?;
        Ok(&self.batch)
    }
}

fn f32s(t: &Option<descrl_proto::v1::Tensor>) -> Vec<f32> {
    to_f32(t.as_ref().unwrap(), "f").unwrap()
}

#[test]
fn overlapped_segments_are_the_segments_of_stepping_every_env_at_once() {
    let _torch = descrl_model::fixtures::torch_lock();
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/savnav-tiny.toml");
    let sets: Vec<String> = [
        "env.num_scenes=2",
        "actor.num_envs=2",
        "actor.segment_steps=24",
        "eval.every=0",
        "env.task_config.max_steps=10",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let config = RunConfig::load(&file, &sets).unwrap();
    tch::manual_seed(11);
    let agent = Agent::for_run(&config, Device::Cpu).unwrap();
    assert!(
        !agent.state_spec().is_empty(),
        "a GRU: the state is split and joined"
    );
    let segments = |overlap: bool| {
        let count = Arc::new(AtomicUsize::new(0));
        let mut c = Collector::new(Grouped::new(&config, count.clone()), 24, 7, &agent);
        c.set_overlap(overlap);
        assert_eq!(c.overlaps(), overlap);
        // Two segments: the second starts from the state the first left.
        let a = c.collect(&agent, 1, 0).unwrap();
        let b = c.collect(&agent, 1, 0).unwrap();
        (a, b, count.load(Ordering::Relaxed))
    };
    let plain = segments(false);
    let overlapped = segments(true);
    assert_eq!(plain.2, 0);
    // Every step but each group's first of a segment started while the other's ran.
    assert!(overlapped.2 >= 2 * 23, "{} steps overlapped", overlapped.2);
    for (p, o) in [(&plain.0, &overlapped.0), (&plain.1, &overlapped.1)] {
        assert_eq!(p.observations, o.observations);
        assert_eq!(
            to_i64(p.actions.as_ref().unwrap(), "actions").unwrap(),
            to_i64(o.actions.as_ref().unwrap(), "actions").unwrap()
        );
        assert_eq!(p.rewards, o.rewards);
        assert_eq!(p.terminated, o.terminated);
        assert_eq!(p.truncated, o.truncated);
        assert_eq!(p.episodes, o.episodes);
        assert!(
            !p.episodes.is_empty(),
            "episodes of 10 steps end in a segment of 24"
        );
        for (x, y) in [
            (&p.log_probs, &o.log_probs),
            (&p.values, &o.values),
            (&p.bootstrap_value, &o.bootstrap_value),
        ] {
            let (x, y) = (f32s(x), f32s(y));
            let d = x
                .iter()
                .zip(&y)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(d < 1e-5, "differ by {d}");
        }
        let state =
            |s: &Segment| to_f32(s.initial_state[0].tensor.as_ref().unwrap(), "state").unwrap();
        let d = state(p)
            .iter()
            .zip(state(o))
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d < 1e-5, "the carried state differs by {d}");
    }
}

#[test]
fn a_collector_overlaps_only_where_the_env_has_groups() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = RunConfig::default();
    let agent = Agent::for_run(&config, Device::Cpu).unwrap();
    let mut c = Collector::new(config.vec_env(0).unwrap(), 8, 1, &agent);
    c.set_overlap(true);
    assert!(!c.overlaps(), "one VecEnv is one step group");
    // It still collects, stepping as a whole.
    let seg = c.collect(&agent, 1, 0).unwrap();
    assert_eq!(seg.steps, 8);
    // And an env of one group refuses the group calls by name.
    let mut env = config.vec_env(0).unwrap();
    let e = env.start_group_step(0, &[0, 0]).unwrap_err().to_string();
    assert!(e.contains("one group"), "{e}");
}
