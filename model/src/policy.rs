//! The DescRL policy network: encoders → memory → shared decoder stack → actor and
//! critic, with the goal descriptor, the ADPredictor and the auxiliary heads on the
//! same trunk (paper Fig. 2).
//!
//! Input comes in one of two forms, by memory kind:
//! - SMT: a window of the last M steps per sample, every field `[B, M, ...]`, with a
//!   validity mask `[B, M]` whose last entry (the current step) is true.
//! - GRU or LSTM: sequences `[T, B, ...]` with the state `h0` and `not_done [T, B]`.
//!
//! VLN adds the instruction (`crate::encoder::instruction`): encoded per sample, read
//! by the memory's state (soft-dot) or joined to the context the decoder stack
//! attends to (cross-attention).
//!
//! The policy never reads privileged fields: silence is seen in the spectrogram (all
//! zeros), as the agent would.

use descrl_sim::obs::{DType, ObsSpec};
use tch::{nn, nn::Module, Kind, Tensor};

use crate::ad_predictor::AdPredictor;
use crate::aux_heads::{AuxDims, AuxHeads};
use crate::config::PolicyConfig;
use crate::decoder_stack::{DecoderStack, Task};
use crate::encoder::visual::rgbd_frames;
use crate::encoder::{
    ActionEmbedding, AudioEncoder, InstructionEncoder, InstructionFusion, SoftDotAttention,
    VisualEncoder, Words,
};
use crate::goal_descriptor::{
    belief_state_dim, episode_belief, window_belief, BeliefSpan, GoalDescriptor, GoalPrediction,
};
use crate::memory::{Context, MemoryKind, RecurrentMemory, SmtMemory};
use crate::nn::attention::check_shape;
use crate::obs::{names, require_field, ObsTensors};
use crate::{ModelError, Result};

/// Variable-name prefix of the observation encoders (frozen in SAVi stage 2).
pub const ENCODER_PREFIX: &str = "encoder";

/// What the policy is run on.
pub enum PolicyInput<'a> {
    Window {
        obs: &'a ObsTensors,
        mask: &'a Tensor,
    },
    Sequence {
        obs: &'a ObsTensors,
        h0: &'a Tensor,
        not_done: &'a Tensor,
    },
}

/// Everything one forward pass yields; N = B (window) or T·B (sequence).
#[derive(Debug)]
pub struct PolicyOutput {
    /// `[N, num_actions]` actor logits.
    pub logits: Tensor,
    /// `[N]` critic values.
    pub value: Tensor,
    /// `[N, D]` the policy's last hidden features (for auxiliary heads).
    pub features: Tensor,
    /// The memory's context, for the ADPredictor.
    pub context: Context,
    /// Per-step goal predictions (`[B·M, ..]`), for the goal descriptor's losses.
    pub goal: Option<GoalPrediction>,
    /// v_LC = (L̂, Ĉ) `[N, 2 + C]`, the belief at the current step.
    pub v_lc: Option<Tensor>,
    /// The GRU's (or LSTM's) last state.
    pub hidden: Option<Tensor>,
}

enum Memory {
    Recurrent(RecurrentMemory),
    Smt(SmtMemory),
}

/// The instruction encoder and how its words reach the heads.
struct Instruction {
    encoder: InstructionEncoder,
    soft_dot: Option<SoftDotAttention>,
}

pub struct Policy {
    pub config: PolicyConfig,
    visual: Option<VisualEncoder>,
    audio: Option<AudioEncoder>,
    action: Option<ActionEmbedding>,
    memory: Memory,
    instruction: Option<Instruction>,
    goal: Option<GoalDescriptor>,
    goal_proj: Option<nn::Linear>,
    stack: DecoderStack,
    actor: nn::Linear,
    critic: nn::Linear,
    pub ad_predictor: Option<AdPredictor>,
    pub aux: AuxHeads,
    /// Feature width of one step before the memory.
    pub step_dim: i64,
}

impl Policy {
    /// Builds the network under `p`, after checking the config against the policy view
    /// of `spec` (privileged fields are not inputs).
    pub fn new(p: &nn::Path, config: &PolicyConfig, spec: &ObsSpec) -> Result<Policy> {
        config.validate()?;
        let c = config;
        let enc = p / ENCODER_PREFIX;
        let mut step_dim = 0;
        let visual = if c.visual.in_channels() > 0 {
            let mut hw = None;
            if c.visual.use_rgb {
                let f = require_field(spec, names::RGB, DType::U8, 3, "visual.use_rgb", false)?;
                if f.shape[2] != 3 {
                    return Err(ModelError::obs(
                        names::RGB,
                        format!("shape {:?}: needs [H, W, 3]", f.shape),
                        "visual.use_rgb",
                    ));
                }
                hw = Some((f.shape[0], f.shape[1]));
            }
            if c.visual.use_depth {
                let f =
                    require_field(spec, names::DEPTH, DType::F32, 3, "visual.use_depth", false)?;
                if f.shape[2] != 1 || hw.is_some_and(|hw| hw != (f.shape[0], f.shape[1])) {
                    return Err(ModelError::obs(
                        names::DEPTH,
                        format!("shape {:?}: needs [H, W, 1] with the rgb's H, W", f.shape),
                        "visual.use_depth",
                    ));
                }
            }
            step_dim += c.visual.out_dim;
            Some(VisualEncoder::new(
                &enc / "visual",
                &c.visual,
                c.visual.in_channels(),
            ))
        } else {
            None
        };
        let spectrogram_shape = if c.audio.enabled || c.goal_descriptor.enabled {
            let field = if c.audio.enabled {
                "audio.enabled"
            } else {
                "goal_descriptor.enabled"
            };
            Some(
                require_field(spec, names::SPECTROGRAM, DType::F32, 3, field, false)?
                    .shape
                    .clone(),
            )
        } else {
            None
        };
        let audio = match (&spectrogram_shape, c.audio.enabled) {
            (Some(shape), true) => {
                step_dim += c.audio.out_dim;
                Some(AudioEncoder::new(&enc / "audio", &c.audio, shape, "audio")?)
            }
            _ => None,
        };
        let action = if c.action.enabled {
            let f = require_field(
                spec,
                names::PREV_ACTION,
                DType::I64,
                1,
                "action.enabled",
                false,
            )?;
            if f.shape != [1] {
                return Err(ModelError::obs(
                    names::PREV_ACTION,
                    format!("shape {:?}: needs [1]", f.shape),
                    "action.enabled",
                ));
            }
            step_dim += c.action.dim;
            Some(ActionEmbedding::new(
                &enc / "action",
                &c.action,
                c.num_actions,
            ))
        } else {
            None
        };
        if c.use_category {
            let f = require_field(spec, names::CATEGORY, DType::F32, 1, "use_category", false)?;
            if f.shape[0] as i64 != c.num_categories {
                return Err(ModelError::obs(
                    names::CATEGORY,
                    format!(
                        "shape {:?}: config num_categories is {}",
                        f.shape, c.num_categories
                    ),
                    "use_category",
                ));
            }
            step_dim += c.num_categories;
        }
        if step_dim == 0 {
            return Err(ModelError::config(
                "visual.use_rgb",
                false,
                "the policy needs at least one input (visual, audio, action or category)",
            ));
        }
        let d = c.attention.d_model;
        let instruction = if c.instruction.enabled {
            require_field(
                spec,
                names::INSTRUCTION,
                DType::I64,
                1,
                "instruction.enabled",
                false,
            )?;
            Some(Instruction {
                encoder: InstructionEncoder::new(p / "instruction", &c.instruction, &c.attention),
                soft_dot: (c.instruction.fusion == InstructionFusion::SoftDot)
                    .then(|| SoftDotAttention::new(p / "instruction_attention", d)),
            })
        } else {
            None
        };
        let memory =
            match c.memory.kind {
                kind @ (MemoryKind::Gru | MemoryKind::Lstm) => Memory::Recurrent(
                    RecurrentMemory::new(p / "memory", kind, step_dim, d, c.memory.gru_layers),
                ),
                MemoryKind::Smt => {
                    if c.pose.enabled {
                        let f =
                            require_field(spec, names::POSE, DType::F32, 1, "pose.enabled", false)?;
                        if f.shape != [4] {
                            return Err(ModelError::obs(
                                names::POSE,
                                format!("shape {:?}: needs [4] (x, y, heading, t)", f.shape),
                                "pose.enabled",
                            ));
                        }
                    }
                    Memory::Smt(SmtMemory::new(
                        p / "memory",
                        step_dim,
                        &c.pose,
                        &c.attention,
                        c.memory.encoder_layers,
                    ))
                }
            };
        let goal = match (&spectrogram_shape, c.goal_descriptor.enabled) {
            (Some(shape), true) => Some(GoalDescriptor::new(
                p / "goal_descriptor",
                &c.goal_descriptor,
                shape,
                c.num_categories,
                c.audio.enabled.then_some(c.audio.out_dim),
            )?),
            _ => None,
        };
        let goal_dim = if goal.is_some() {
            2 + c.num_categories
        } else {
            0
        };
        let goal_proj = goal
            .as_ref()
            .map(|_| nn::linear(p / "goal_proj", goal_dim, d, Default::default()));
        let ad_predictor = c
            .ad_predictor
            .enabled
            .then(|| AdPredictor::new(p / "ad_predictor", &c.ad_predictor, d, goal_dim));
        let spec_numel = spectrogram_shape
            .as_ref()
            .map_or(0, |s| s.iter().product::<usize>() as i64);
        let aux_dims = AuxDims {
            features: d,
            num_actions: c.num_actions,
            num_categories: c.num_categories,
            visual: if visual.is_some() {
                c.visual.out_dim
            } else {
                0
            },
            spectrogram: spec_numel,
        };
        let policy = Policy {
            config: c.clone(),
            visual,
            audio,
            action,
            memory,
            instruction,
            goal,
            goal_proj,
            stack: DecoderStack::new(p / "decoder", &c.decoder, &c.attention),
            // A near-uniform policy and V ≈ 0 at the start: orthogonal weights of gain
            // 0.01 on both heads. The heads read the pre-norm transformer's raw
            // residual stream (large, and mostly one direction shared by every
            // state), not tanh-bounded features as in CleanRL, where gain 1 gives
            // |V| ~ 1: with gain 1 here the first values were one seed-dependent
            // constant of -12 to +8 over every state, against returns of about ±2.
            // STOP is terminal, so its advantage is r - V(s): a negative constant paid
            // STOP a fake bonus of up to +12 and a positive one taught the agent never
            // to stop, until the critic (its loss clipped to ε per update) caught up —
            // README, "What the collapse into STOP was".
            actor: nn::linear(p / "actor", d, c.num_actions, head_init(0.01)),
            critic: nn::linear(p / "critic", d, 1, head_init(CRITIC_INIT_GAIN)),
            ad_predictor,
            aux: AuxHeads::new(p / "aux", &c.aux, aux_dims)?,
            step_dim,
        };
        Ok(policy)
    }

    /// Sets `requires_grad = false` on what the config freezes: the encoders
    /// (`freeze_encoders`, SAVi stage 2) and the goal category classifier's head
    /// (`goal_descriptor.freeze_category`; the audio CNN keeps learning from the location loss). Call once after building (and loading).
    pub fn apply_freezing(&self, vs: &nn::VarStore) {
        for (name, t) in vs.variables() {
            let frozen = (self.config.freeze_encoders
                && name.starts_with(&format!("{ENCODER_PREFIX}.")))
                || (self.config.goal_descriptor.freeze_category
                    && name.starts_with("goal_descriptor.category."));
            if frozen {
                let _ = t.set_requires_grad(false);
            }
        }
    }

    /// The visual encoder's embedding `[N, visual.out_dim]` of observations `[N, ...]`
    /// (the next-frame auxiliary task's target); None without a visual encoder.
    pub fn visual_embedding(&self, obs: &ObsTensors) -> Result<Option<Tensor>> {
        let Some(v) = &self.visual else {
            return Ok(None);
        };
        let rgb = if self.config.visual.use_rgb {
            Some(obs.get(names::RGB)?)
        } else {
            None
        };
        let depth = if self.config.visual.use_depth {
            Some(obs.get(names::DEPTH)?)
        } else {
            None
        };
        let frames = rgbd_frames(rgb, depth)
            .ok_or_else(|| ModelError::input("rgb/depth", "frames", "none"))?;
        check_shape(
            "rgb/depth",
            &frames,
            &[None, None, None, Some(self.config.visual.in_channels())],
        )?;
        Ok(Some(v.forward(&frames)))
    }

    /// Per-step features `[N, step_dim]` of observations `[N, ...]`.
    pub fn step_features(&self, obs: &ObsTensors) -> Result<Tensor> {
        Ok(self.step_parts(obs)?.0)
    }

    /// [`Policy::step_features`] and, apart, the audio encoder's part of them.
    fn step_parts(&self, obs: &ObsTensors) -> Result<(Tensor, Option<Tensor>)> {
        let mut parts = Vec::new();
        if let Some(v) = self.visual_embedding(obs)? {
            parts.push(v);
        }
        let audio = match &self.audio {
            Some(a) => Some(a.forward(&obs.get(names::SPECTROGRAM)?.to_kind(Kind::Float))),
            None => None,
        };
        if let Some(a) = &audio {
            parts.push(a.shallow_clone());
        }
        if let Some(a) = &self.action {
            parts.push(a.forward(obs.get(names::PREV_ACTION)?));
        }
        if self.config.use_category {
            parts.push(obs.get(names::CATEGORY)?.to_kind(Kind::Float));
        }
        Ok((Tensor::cat(&parts, 1), audio))
    }

    /// The goal descriptor's per-step predictions on observations `[N, ...]` alone:
    /// its own audio CNN on the spectrograms (with `share_audio`, the policy's audio
    /// encoder first), no memory, no decoder; None without a goal descriptor.
    pub fn goal_prediction(&self, obs: &ObsTensors) -> Result<Option<GoalPrediction>> {
        let Some(gd) = &self.goal else {
            return Ok(None);
        };
        let spec = obs.get(names::SPECTROGRAM)?.to_kind(Kind::Float);
        let audio = if self.config.goal_descriptor.share_audio {
            self.step_parts(obs)?.1
        } else {
            None
        };
        Ok(Some(gd.forward(&spec, audio.as_ref())?))
    }

    /// Width of one memory entry (see [`Policy::memory_entries`]).
    pub fn entry_dim(&self) -> i64 {
        let goal = if self.goal.is_some() {
            2 + self.config.num_categories + 1
        } else {
            0
        };
        self.step_dim + 4 + 1 + goal
    }

    /// Memory entries `[N, E]` of observations `[N, ...]`, and the goal descriptor's
    /// predictions on them (for its losses).
    ///
    /// An entry is what the SMT keeps of a step: `[step features | pose (4) | valid
    /// (1) | goal location (2), category probabilities (C), silent (1)]`, the goal part
    /// only with the goal descriptor. The goal part is an input of the belief and is
    /// detached; the features keep their gradient (stage 1 trains the encoders
    /// through them). Nothing in an entry depends on later steps, so with frozen
    /// encoders (SAVi stage 2) the entries of earlier steps can be cached: the actor
    /// keeps the last M - 1 and ships them as the segment's start state.
    pub fn memory_entries(&self, obs: &ObsTensors) -> Result<(Tensor, Option<GoalPrediction>)> {
        let (feats, audio) = self.step_parts(obs)?;
        let n = feats.size()[0];
        let device = feats.device();
        let pose = match obs.fields.get(names::POSE) {
            Some(p) => p.to_kind(Kind::Float).view([n, 4]),
            None => Tensor::zeros([n, 4], (Kind::Float, device)),
        };
        let mut parts = vec![feats, pose, Tensor::ones([n, 1], (Kind::Float, device))];
        let goal = match &self.goal {
            Some(gd) => {
                let spec = obs.get(names::SPECTROGRAM)?.to_kind(Kind::Float);
                let pred = gd.forward(&spec, audio.as_ref())?;
                let silent = crate::encoder::audio::heard(&spec)
                    .logical_not()
                    .to_kind(Kind::Float)
                    .view([n, 1]);
                parts.push(pred.location.detach());
                parts.push(pred.category_logits.softmax(-1, Kind::Float).detach());
                parts.push(silent);
                Some(pred)
            }
            None => None,
        };
        Ok((Tensor::cat(&parts, 1), goal))
    }

    /// Width of the per-env state of an episode-long belief
    /// (`goal_descriptor.belief = "episode"`); None when the policy has none.
    pub fn belief_state_dim(&self) -> Option<i64> {
        (self.goal.is_some() && self.config.goal_descriptor.belief == BeliefSpan::Episode)
            .then(|| belief_state_dim(self.config.num_categories))
    }

    /// The episode's belief at every step of entries `[T, B, E]` (their goal part,
    /// [`Policy::memory_entries`]) from `state [B, S]` ([`Policy::belief_state_dim`]),
    /// clearing it where `not_done [T, B]` is 0 (None: one episode throughout): v_LC
    /// `[T, B, 2 + C]` and the state after the last step ([`episode_belief`]).
    pub fn carried_belief(
        &self,
        entries: &Tensor,
        not_done: Option<&Tensor>,
        state: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let Some(dim) = self.belief_state_dim() else {
            return Err(ModelError::config(
                "goal_descriptor.belief",
                "window",
                "an episode belief needs the goal descriptor with belief = \"episode\"",
            ));
        };
        check_shape("belief state", state, &[None, Some(dim)])?;
        let (f, c) = (self.step_dim, self.config.num_categories);
        let continuing = match not_done {
            Some(nd) => nd.shallow_clone(),
            None => Tensor::ones(&entries.size()[..2], (Kind::Float, entries.device())),
        };
        Ok(episode_belief(
            &entries.narrow(2, f + 5, 2),
            &entries.narrow(2, f + 7, c),
            &entries.narrow(2, f, 4),
            &entries.select(2, f + 7 + c).gt(0.5),
            &continuing,
            state,
            self.config.goal_descriptor.belief_weight,
        ))
    }

    /// The validity flags `[..]` of entries `[.., E]` as bool.
    pub fn entry_valid(&self, entries: &Tensor) -> Tensor {
        entries.select(-1, self.step_dim + 4).gt(0.5)
    }

    /// Runs the SMT, the decoder stack and the heads over windows of entries `[B, M,
    /// E]` whose last entry is the current step; `mask [B, M]` (bool) says which
    /// entries count. `goal`: the goal descriptor's predictions to hand on for its
    /// losses; `words`: the current steps' encoded instructions (VLN).
    pub fn forward_entries(
        &self,
        window: &Tensor,
        mask: &Tensor,
        goal: Option<GoalPrediction>,
        words: Option<Words>,
        train: bool,
    ) -> Result<PolicyOutput> {
        self.forward_entries_with(window, mask, goal, words, None, train)
    }

    /// [`Policy::forward_entries`] with the belief v_LC `[B, 2 + C]` given (the
    /// episode's, [`Policy::carried_belief`]) instead of the window's.
    pub fn forward_entries_with(
        &self,
        window: &Tensor,
        mask: &Tensor,
        goal: Option<GoalPrediction>,
        words: Option<Words>,
        belief: Option<Tensor>,
        train: bool,
    ) -> Result<PolicyOutput> {
        let Memory::Smt(smt) = &self.memory else {
            return Err(ModelError::input(
                "policy input",
                "Sequence (memory.kind = gru)",
                "memory entries",
            ));
        };
        check_shape(
            "memory entries",
            window,
            &[None, None, Some(self.entry_dim())],
        )?;
        let f = self.step_dim;
        let feats = window.narrow(2, 0, f);
        let poses = window.narrow(2, f, 4);
        let mut ctx = smt.forward(&feats, &poses, mask, train);
        let v_lc = if let (Some(b), Some(_)) = (belief, &self.goal) {
            Some(b)
        } else if self.goal.is_some() {
            let c = self.config.num_categories;
            let (l, cat) = window_belief(
                &window.narrow(2, f + 5, 2),
                &window.narrow(2, f + 7, c),
                &poses,
                &window.select(2, f + 7 + c).gt(0.5),
                mask,
            );
            Some(Tensor::cat(&[l, cat], 1))
        } else {
            None
        };
        if let (Some(v), Some(gp)) = (&v_lc, &self.goal_proj) {
            ctx.query = &ctx.query + gp.forward(v);
        }
        self.heads(ctx, goal, v_lc, None, words, train)
    }

    /// The encoded instructions of observations `[N, ...]` (None without the encoder).
    pub fn encode_instruction(&self, obs: &ObsTensors, train: bool) -> Result<Option<Words>> {
        match &self.instruction {
            Some(i) => Ok(Some(
                i.encoder.forward(obs.get(names::INSTRUCTION)?, train)?,
            )),
            None => Ok(None),
        }
    }

    pub fn forward(&self, input: &PolicyInput, train: bool) -> Result<PolicyOutput> {
        match (input, &self.memory) {
            (PolicyInput::Window { obs, mask }, Memory::Smt(_)) => {
                let (b, m) = mask.size2()?;
                let (entries, goal) = self.memory_entries(&obs.flatten_leading(2))?;
                let window = entries.view([b, m, -1]);
                // The instruction is read at the current (last) step of each window.
                let words = match &self.instruction {
                    Some(i) => Some(
                        i.encoder
                            .forward(&obs.get(names::INSTRUCTION)?.select(1, m - 1), train)?,
                    ),
                    None => None,
                };
                self.forward_entries(&window, mask, goal, words, train)
            }
            (PolicyInput::Sequence { obs, h0, not_done }, Memory::Recurrent(rnn)) => {
                let (t, b) = not_done.size2()?;
                let flat = obs.flatten_leading(2);
                let feats = self.step_features(&flat)?.view([t, b, -1]);
                let words = self.encode_instruction(&flat, train)?;
                let (out, h) = rnn.forward(&feats, h0, not_done);
                self.heads(
                    RecurrentMemory::context(&out),
                    None,
                    None,
                    Some(h),
                    words,
                    train,
                )
            }
            (PolicyInput::Window { .. }, Memory::Recurrent(_)) => Err(ModelError::input(
                "policy input",
                "Sequence (memory.kind = gru or lstm)",
                "Window",
            )),
            (PolicyInput::Sequence { .. }, Memory::Smt(_)) => Err(ModelError::input(
                "policy input",
                "Window (memory.kind = smt)",
                "Sequence",
            )),
        }
    }

    /// The decoder stack and the heads over the memory's context (and the words of
    /// the instruction, as its fusion says).
    fn heads(
        &self,
        mut context: Context,
        goal: Option<GoalPrediction>,
        v_lc: Option<Tensor>,
        hidden: Option<Tensor>,
        words: Option<Words>,
        train: bool,
    ) -> Result<PolicyOutput> {
        if let (Some(ins), Some(words)) = (&self.instruction, &words) {
            if let Some(att) = &ins.soft_dot {
                context.query = att.forward(&context.query, words);
            }
            context.context = Tensor::cat(&[&context.context, &words.states], 1);
            context.mask = Tensor::cat(&[&context.mask, &words.mask], 1);
        }
        let h = self.stack.forward(
            Task::Rl,
            &context.query.unsqueeze(1),
            &context.context,
            &context.mask,
            train,
        );
        let features = h.squeeze_dim(1);
        Ok(PolicyOutput {
            logits: self.actor.forward(&features),
            value: self.critic.forward(&features).squeeze_dim(1),
            features,
            context,
            goal,
            v_lc,
            hidden,
        })
    }

    /// What one step's forward pass costs, in FLOPs (counted as `crate::flops` says),
    /// with the memory window of the config: the encoders once per step, the memory
    /// and heads per step, and the ADPredictor at its `max_len` per labelled step.
    pub fn forward_flops(&self) -> crate::flops::PolicyFlops {
        use crate::flops::linear;
        let visual = self.visual.as_ref().map_or(0.0, |v| v.flops());
        let audio = self.audio.as_ref().map_or(0.0, |a| a.flops());
        let goal = self.goal.as_ref().map_or(0.0, |g| g.flops());
        let (memory, entries) = match &self.memory {
            Memory::Smt(smt) => {
                let m = self.config.memory.memory_size.max(1);
                (smt.flops(m), m)
            }
            Memory::Recurrent(rnn) => (rnn.flops(), 1),
        };
        // The instruction at a typical R2R length (~30 words).
        let words = 32;
        let instruction = self.instruction.as_ref().map_or(0.0, |i| {
            i.encoder.flops(words) + i.soft_dot.as_ref().map_or(0.0, |a| a.flops(words))
        });
        let entries = entries + if self.instruction.is_some() { words } else { 0 };
        let goal_proj = self.goal_proj.as_ref().map_or(0.0, linear);
        let heads = linear(&self.actor) + linear(&self.critic);
        crate::flops::PolicyFlops {
            encoders: visual + audio + goal + instruction,
            memory_and_heads: memory + goal_proj + self.stack.flops(Task::Rl, 1, entries) + heads,
            ad_predictor: self
                .ad_predictor
                .as_ref()
                .map_or(0.0, |a| a.flops(&self.stack, a.max_len, entries)),
        }
    }

    /// The ADPredictor, or an error that names the switch when the network has none.
    fn ad_predictor(&self) -> Result<&AdPredictor> {
        self.ad_predictor.as_ref().ok_or_else(|| {
            ModelError::config(
                "ad_predictor.enabled",
                false,
                "must be true to predict descriptions",
            )
        })
    }

    /// The ADPredictor's teacher-forced logits `[N, L, V]` for target words `[N, L]`.
    pub fn describe_logits(
        &self,
        out: &PolicyOutput,
        words: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        self.describe_logits_rows(out, None, words, train)
    }

    /// [`Policy::describe_logits`] for the samples `rows [n]` of `out` only (`words
    /// [n, L]`; None: every sample): the ADPredictor's decoder runs on those alone,
    /// so a batch where few steps carry a label pays for those few.
    pub fn describe_logits_rows(
        &self,
        out: &PolicyOutput,
        rows: Option<&Tensor>,
        words: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let adp = self.ad_predictor()?;
        let pick = |t: &Tensor| match rows {
            Some(r) => t.index_select(0, r),
            None => t.shallow_clone(),
        };
        let v_lc = out.v_lc.as_ref().map(pick);
        let first = adp.first_token(v_lc.as_ref(), words.size()[0])?;
        let context = Context {
            context: pick(&out.context.context),
            mask: pick(&out.context.mask),
            query: pick(&out.context.query),
        };
        adp.forward(&self.stack, &first, words, &context, train)
    }

    /// Generates descriptions (token ids, EOS excluded) for the samples of `out`, one
    /// cached decoder position per word; a sentence leaves the batch at its EOS.
    pub fn describe(
        &self,
        out: &PolicyOutput,
        strategy: &crate::decoding::DecodeStrategy,
    ) -> Result<Vec<Vec<i64>>> {
        let adp = self.ad_predictor()?;
        let n = out.features.size()[0];
        let first = adp.first_token(out.v_lc.as_ref(), n)?;
        let mut dec = adp.start_decoding(&self.stack, &first, &out.context);
        // The start "token" is ŵ_0's vector, which the decoder feeds itself.
        crate::decoding::decode_incremental(
            &mut dec,
            n,
            out.features.device(),
            crate::vocab::PAD,
            adp.max_len,
            strategy,
        )
    }

    /// [`Policy::describe`] by re-running the decoder over the whole prefix at every
    /// word: the reference the cached decoding is tested against.
    pub fn describe_uncached(
        &self,
        out: &PolicyOutput,
        strategy: &crate::decoding::DecodeStrategy,
    ) -> Result<Vec<Vec<i64>>> {
        let adp = self.ad_predictor()?;
        let n = out.features.size()[0];
        let first = adp.first_token(out.v_lc.as_ref(), n)?;
        crate::decoding::decode(n, out.features.device(), adp.max_len, strategy, |prefix| {
            adp.next_logits(&self.stack, &first, prefix, &out.context)
        })
    }

    /// A zero GRU state `[layers, B, D]` or LSTM state `[2·layers, B, D]` (None for the
    /// SMT).
    pub fn initial_state(&self, batch: i64, device: tch::Device) -> Option<Tensor> {
        match &self.memory {
            Memory::Recurrent(r) => Some(r.zero_state(batch, device)),
            Memory::Smt(_) => None,
        }
    }
}

/// Gain of the critic's orthogonal init (see [`Policy::new`]).
pub const CRITIC_INIT_GAIN: f64 = 0.01;

/// A linear head's init: orthogonal weights of `gain`, zero bias.
fn head_init(gain: f64) -> nn::LinearConfig {
    nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    }
}
