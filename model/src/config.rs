//! The policy network's config: one serde struct, paper defaults, and presets.
//!
//! `PolicyConfig::default()` is DescRL on SAVi as in the paper (SMT memory of 150
//! steps, 2 encoder layers, N_SD = 2 shared decoder layers, 1 unshared layer each for
//! the policy and the ADPredictor, task embeddings on). `av_nav()` is the GRU baseline
//! with an ADPredictor on its state; `tiny()` is the SAVi structure small enough for
//! CPU tests. The ADGenerator has its own config (`crate::ad_generator`).

use serde::{Deserialize, Serialize};

use crate::ad_predictor::AdPredictorConfig;
use crate::aux_heads::AuxConfig;
use crate::decoder_stack::DecoderStackConfig;
use crate::encoder::{
    soundspaces_channels, ActionEmbeddingConfig, AudioEncoderConfig, InstructionConfig,
    InstructionEncoderKind, InstructionFusion, PoseEncoderConfig, VisualEncoderConfig,
    VisualEncoderKind,
};
use crate::goal_descriptor::{BeliefSpan, GoalDescriptorConfig};
use crate::memory::{MemoryConfig, MemoryKind};
use crate::nn::AttentionConfig;
use crate::{ModelError, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT.
    pub num_actions: i64,
    /// Goal categories (21 in SAVi).
    pub num_categories: i64,
    /// Width of the memory, the decoders and the GRU (as its hidden size).
    pub attention: AttentionConfig,
    pub visual: VisualEncoderConfig,
    pub audio: AudioEncoderConfig,
    pub action: ActionEmbeddingConfig,
    /// SMT relative pose (ignored by the GRU).
    pub pose: PoseEncoderConfig,
    /// Feed the `category` one-hot (ObjNav) to the step features.
    pub use_category: bool,
    pub memory: MemoryConfig,
    pub decoder: DecoderStackConfig,
    pub goal_descriptor: GoalDescriptorConfig,
    pub ad_predictor: AdPredictorConfig,
    pub aux: AuxConfig,
    /// The VLN instruction encoder (off for the other tasks).
    #[serde(default)]
    pub instruction: InstructionConfig,
    /// Freeze the observation encoders (SAVi stage 2).
    pub freeze_encoders: bool,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig::savi()
    }
}

impl PolicyConfig {
    /// DescRL on SAVi, the paper's SAVNav setting.
    pub fn savi() -> Self {
        PolicyConfig {
            num_actions: 4,
            num_categories: 21,
            attention: AttentionConfig {
                d_model: 128,
                heads: 8,
                ff_dim: 256,
                dropout: 0.0,
            },
            visual: VisualEncoderConfig {
                kind: VisualEncoderKind::SaviResnet,
                input_size: 64,
                use_rgb: true,
                use_depth: true,
                out_dim: 512,
                base_channels: 32,
                groups: 8,
            },
            audio: AudioEncoderConfig {
                enabled: true,
                out_dim: 128,
                channels: soundspaces_channels(),
            },
            action: ActionEmbeddingConfig {
                enabled: true,
                dim: 32,
            },
            pose: PoseEncoderConfig {
                enabled: true,
                dim: 16,
            },
            use_category: false,
            memory: MemoryConfig {
                kind: MemoryKind::Smt,
                memory_size: 150,
                encoder_layers: 2,
                gru_layers: 1,
            },
            decoder: DecoderStackConfig {
                shared_layers: 2,
                policy_layers: 1,
                ad_layers: 1,
                task_embedding: true,
            },
            goal_descriptor: GoalDescriptorConfig {
                enabled: true,
                audio: AudioEncoderConfig {
                    enabled: true,
                    out_dim: 128,
                    channels: soundspaces_channels(),
                },
                freeze_category: true,
                share_audio: false,
                belief: BeliefSpan::Window,
                belief_weight: 0.5,
            },
            ad_predictor: AdPredictorConfig {
                enabled: true,
                vocab_size: 1000,
                word_dim: 300,
                max_len: 40,
            },
            aux: AuxConfig::default(),
            instruction: InstructionConfig::default(),
            freeze_encoders: false,
        }
    }

    /// AV-Nav: 3-conv encoder, GRU (512), no goal descriptor; the ADPredictor attends to
    /// the GRU state (N_SD = 0, so TE has nothing to act on).
    pub fn av_nav() -> Self {
        let mut c = PolicyConfig::savi();
        c.attention = AttentionConfig {
            d_model: 512,
            heads: 8,
            ff_dim: 1024,
            dropout: 0.0,
        };
        c.visual.kind = VisualEncoderKind::AvNav;
        c.pose.enabled = false;
        c.memory = MemoryConfig {
            kind: MemoryKind::Gru,
            memory_size: 1,
            encoder_layers: 0,
            gru_layers: 1,
        };
        c.decoder = DecoderStackConfig {
            shared_layers: 0,
            policy_layers: 0,
            ad_layers: 2,
            task_embedding: false,
        };
        c.goal_descriptor.enabled = false;
        c
    }

    /// The SAVi structure at CPU-test size.
    pub fn tiny() -> Self {
        let mut c = PolicyConfig::savi();
        c.attention = AttentionConfig {
            d_model: 32,
            heads: 4,
            ff_dim: 64,
            dropout: 0.0,
        };
        c.visual.input_size = 32;
        c.visual.out_dim = 32;
        c.visual.base_channels = 8;
        c.visual.groups = 4;
        c.audio.out_dim = 16;
        c.action.dim = 8;
        c.pose.dim = 8;
        c.memory.memory_size = 8;
        c.memory.encoder_layers = 1;
        c.decoder = DecoderStackConfig {
            shared_layers: 1,
            policy_layers: 1,
            ad_layers: 1,
            task_embedding: true,
        };
        c.goal_descriptor.audio.out_dim = 16;
        c.ad_predictor = AdPredictorConfig {
            enabled: true,
            vocab_size: 64,
            word_dim: 16,
            max_len: 16,
        };
        c
    }

    /// R2R's Seq2Seq agent (Anderson et al. 2018) at CPU size: the instruction through an
    /// LSTM encoder; at each step the visual features (RGB-D through a small ResNet, as
    /// R2R's ResNet image features) and the
    /// previous action into an LSTM decoder whose state attends to the words (soft-dot
    /// attention); the ADPredictor on that state. No audio, no pose.
    pub fn seq2seq() -> Self {
        let mut c = PolicyConfig::tiny();
        c.attention = AttentionConfig {
            d_model: 64,
            heads: 4,
            ff_dim: 128,
            dropout: 0.0,
        };
        c.visual.out_dim = 64;
        c.audio.enabled = false;
        c.pose.enabled = false;
        c.action.dim = 16;
        c.memory = MemoryConfig {
            kind: MemoryKind::Lstm,
            memory_size: 1,
            encoder_layers: 0,
            gru_layers: 1,
        };
        c.decoder = DecoderStackConfig {
            shared_layers: 0,
            policy_layers: 0,
            ad_layers: 1,
            task_embedding: false,
        };
        c.goal_descriptor.enabled = false;
        c.ad_predictor.enabled = false;
        c.instruction = InstructionConfig {
            enabled: true,
            encoder: InstructionEncoderKind::Lstm,
            fusion: InstructionFusion::SoftDot,
            ..InstructionConfig::default()
        };
        c
    }

    /// A cross-modal transformer agent for VLN at CPU size (in the spirit of HAMT:
    /// history and instruction attended to together): the instruction through a
    /// transformer encoder; the SMT over the last `memory_size` steps (RGB-D features,
    /// previous action, pose); the decoder stack's query (the current step) cross-
    /// attends to the history and the words together.
    pub fn cross_modal() -> Self {
        let mut c = PolicyConfig::seq2seq();
        c.pose.enabled = true;
        c.memory = MemoryConfig {
            kind: MemoryKind::Smt,
            memory_size: 8,
            encoder_layers: 1,
            gru_layers: 1,
        };
        c.decoder = DecoderStackConfig {
            shared_layers: 1,
            policy_layers: 1,
            ad_layers: 1,
            task_embedding: true,
        };
        c.instruction = InstructionConfig {
            enabled: true,
            encoder: InstructionEncoderKind::Transformer,
            fusion: InstructionFusion::CrossAttention,
            layers: 2,
            ..InstructionConfig::default()
        };
        c
    }

    /// A preset by name: `savi` (= `paper`), `av_nav`, `tiny`, and for VLN `seq2seq`,
    /// `cross_modal`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "savi" | "paper" => Ok(PolicyConfig::savi()),
            "av_nav" => Ok(PolicyConfig::av_nav()),
            "tiny" => Ok(PolicyConfig::tiny()),
            "seq2seq" => Ok(PolicyConfig::seq2seq()),
            "cross_modal" => Ok(PolicyConfig::cross_modal()),
            _ => Err(ModelError::config(
                "preset",
                name,
                "allowed are savi (= paper), av_nav, tiny, seq2seq, cross_modal",
            )),
        }
    }

    /// Checks the values on their own (the fit to an observation spec is checked when
    /// the network is built).
    pub fn validate(&self) -> Result<()> {
        if self.num_actions < 1 {
            return Err(ModelError::config(
                "num_actions",
                self.num_actions,
                "must be >= 1",
            ));
        }
        self.attention.validate("attention")?;
        if self.visual.in_channels() > 0 {
            self.visual.validate("visual", self.visual.in_channels())?;
        }
        self.decoder.validate()?;
        if self.memory.kind == MemoryKind::Smt && !(1..=4096).contains(&self.memory.memory_size) {
            return Err(ModelError::config(
                "memory.memory_size",
                self.memory.memory_size,
                "must be in 1..=4096",
            ));
        }
        if self.memory.kind.is_recurrent() && !(1..=8).contains(&self.memory.gru_layers) {
            return Err(ModelError::config(
                "memory.gru_layers",
                self.memory.gru_layers,
                "must be in 1..=8",
            ));
        }
        if self.goal_descriptor.enabled && self.memory.kind != MemoryKind::Smt {
            return Err(ModelError::config(
                "goal_descriptor.enabled",
                true,
                "needs memory.kind = smt (the belief is averaged over the memory window)",
            ));
        }
        let gd = &self.goal_descriptor;
        if gd.enabled && gd.belief == BeliefSpan::Episode && !(0.0..1.0).contains(&gd.belief_weight)
        {
            return Err(ModelError::config(
                "goal_descriptor.belief_weight",
                gd.belief_weight,
                "must be in [0, 1): the belief so far's weight against a heard step's \
                 prediction (SAVi: 0.5)",
            ));
        }
        if self.ad_predictor.enabled {
            self.ad_predictor.validate()?;
        }
        if self.instruction.enabled {
            self.instruction.validate()?;
            if self.instruction.fusion == InstructionFusion::CrossAttention
                && self.decoder.shared_layers + self.decoder.policy_layers == 0
            {
                return Err(ModelError::config(
                    "instruction.fusion",
                    "cross_attention",
                    "needs decoder layers to cross-attend (decoder.shared_layers + \
                     decoder.policy_layers >= 1); soft_dot works without",
                ));
            }
        }
        Ok(())
    }
}
