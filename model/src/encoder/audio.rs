//! Audio CNN on the binaural spectrogram (`[2, 65, 26]`: 2 ears × 65 frequency bins ×
//! 26 time frames): conv 5×5/2 (32), conv 3×3/2 (64), conv 3×3/1 (64), flatten, linear,
//! ReLU — SoundSpaces' AudioCNN with kernels sized for the 65×26 input. The channels are
//! `channels` (SoundSpaces': 32, 64, 64).

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use super::conv_out;
use crate::{ModelError, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AudioEncoderConfig {
    pub enabled: bool,
    /// Feature width (SAVi: 128).
    pub out_dim: i64,
    /// Output channels of the three convolutions (SoundSpaces': 32, 64, 64). They
    /// carry nearly all of a tiny network's arithmetic: at 32/64/64 the audio CNN is
    /// ~80 % of the main job's FLOPs per step.
    #[serde(default = "soundspaces_channels")]
    pub channels: [i64; 3],
}

/// SoundSpaces' AudioCNN channels.
pub fn soundspaces_channels() -> [i64; 3] {
    [32, 64, 64]
}

/// Kernel and stride of each convolution.
const LAYERS: [(i64, i64); 3] = [(5, 2), (3, 2), (3, 1)];

/// Spatial size after the three convolutions, or `None` if the input is too small.
fn out_hw(h: i64, w: i64) -> Option<(i64, i64)> {
    LAYERS.iter().try_fold((h, w), |(h, w), &(k, s)| {
        Some((conv_out(h, k, s)?, conv_out(w, k, s)?))
    })
}

/// `[N]` bool: which of the spectrograms `[N, C, F, T]` hold any sound. A silent step
/// (the sound has stopped) is exact zeros in the simulator.
pub fn heard(spectrogram: &Tensor) -> Tensor {
    spectrogram.ne(0.0).flatten(1, -1).any_dim(1, false)
}

/// `[N, C, F, T]` spectrograms → `[N, out_dim]`.
#[derive(Debug)]
pub struct AudioEncoder {
    convs: Vec<nn::Conv2D>,
    fc: nn::Linear,
    /// Frequency bins and time frames of the input.
    input_hw: (i64, i64),
}

impl AudioEncoder {
    /// For spectrograms of `shape = [C, F, T]`; fails naming `config_field` if too small.
    pub fn new(
        p: nn::Path,
        c: &AudioEncoderConfig,
        shape: &[usize],
        config_field: &str,
    ) -> Result<Self> {
        let (ch, f, t) = match shape {
            [c, f, t] => (*c as i64, *f as i64, *t as i64),
            _ => {
                return Err(ModelError::obs(
                    "spectrogram",
                    format!("shape {shape:?}: needs [channels, freq, time]"),
                    config_field,
                ))
            }
        };
        let (oh, ow) = out_hw(f, t).ok_or_else(|| {
            ModelError::obs(
                "spectrogram",
                format!("shape {shape:?} too small for the audio CNN (needs freq, time >= 15)"),
                config_field,
            )
        })?;
        if let Some(bad) = c.channels.iter().find(|&&n| n < 1) {
            return Err(ModelError::config(
                &format!("{config_field}.channels"),
                bad,
                "every convolution needs >= 1 channel",
            ));
        }
        let mut cin = ch;
        let mut convs = Vec::new();
        for (i, (&co, &(k, s))) in c.channels.iter().zip(LAYERS.iter()).enumerate() {
            convs.push(nn::conv2d(
                &p / format!("conv{i}"),
                cin,
                co,
                k,
                nn::ConvConfig {
                    stride: s,
                    ..Default::default()
                },
            ));
            cin = co;
        }
        if c.out_dim < 1 {
            return Err(ModelError::config(
                &format!("{config_field}.out_dim"),
                c.out_dim,
                "must be >= 1",
            ));
        }
        let fc = nn::linear(&p / "fc", cin * oh * ow, c.out_dim, Default::default());
        Ok(AudioEncoder {
            convs,
            fc,
            input_hw: (f, t),
        })
    }

    /// FLOPs of one spectrogram's forward pass (see `crate::flops`).
    pub fn flops(&self) -> f64 {
        let (mut h, mut w) = self.input_hw;
        let mut total = crate::flops::linear(&self.fc);
        for (c, &(k, s)) in self.convs.iter().zip(LAYERS.iter()) {
            h = crate::flops::conv_side(h, k, s, 0);
            w = crate::flops::conv_side(w, k, s, 0);
            total += crate::flops::conv(c, h, w);
        }
        total
    }

    /// `spectrogram [N, C, F, T]` → `[N, out_dim]`. Silent steps (the sound has
    /// stopped: the simulator gives exact zeros) all have the same features, so one
    /// zero spectrogram is run for all of them and its features copied to their rows;
    /// the gradient of those rows sums into that one pass, as it would over the copies.
    /// After the sound stops an episode's steps are all silent, so in a SAVNav batch
    /// this is a large share of the CNN's work.
    pub fn forward(&self, spectrogram: &Tensor) -> Tensor {
        let n = spectrogram.size()[0];
        let heard = heard(spectrogram);
        let rows = heard.nonzero().squeeze_dim(1);
        let k = rows.size()[0];
        if k == n || n < 2 {
            return self.cnn(spectrogram);
        }
        let input = Tensor::cat(
            &[
                spectrogram.index_select(0, &rows),
                spectrogram.narrow(0, 0, 1).zeros_like(),
            ],
            0,
        );
        // Row i reads its own pass (its rank among the heard rows) or the zero one (k).
        let rank = heard.to_kind(Kind::Int64).cumsum(0, Kind::Int64) - 1;
        let at = rank.where_scalarother(&heard, k);
        self.cnn(&input).index_select(0, &at)
    }

    fn cnn(&self, spectrogram: &Tensor) -> Tensor {
        // Channels-last (NHWC strides, the same NCHW tensor): oneDNN's convolutions run
        // on it without reordering, and the layers after keep it (fwd + bwd of this CNN
        // ~10 % faster on a 512-sample minibatch).
        let x = spectrogram
            .permute([0, 2, 3, 1])
            .contiguous()
            .permute([0, 3, 1, 2]);
        let h = self.convs.iter().fold(x, |h, c| c.forward(&h).relu());
        self.fc.forward(&h.flatten(1, -1)).relu()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// `channels` sets the three convolutions' widths (the work falls with them), a
    /// config without the field is SoundSpaces' 32/64/64, and a zero width is refused
    /// naming the field.
    #[test]
    fn channels_set_the_convolutions_and_default_to_soundspaces() {
        let old: AudioEncoderConfig =
            serde_json::from_str(r#"{"enabled": true, "out_dim": 16}"#).expect("old config");
        assert_eq!(old.channels, [32, 64, 64]);
        let build = |channels: [i64; 3]| {
            let vs = nn::VarStore::new(Device::Cpu);
            let c = AudioEncoderConfig {
                enabled: true,
                out_dim: 16,
                channels,
            };
            AudioEncoder::new(vs.root(), &c, &[2, 65, 26], "model.audio").map(|e| {
                (
                    e.flops(),
                    e.forward(&Tensor::ones([3, 2, 65, 26], (Kind::Float, Device::Cpu)))
                        .size(),
                )
            })
        };
        let (wide, shape) = build([32, 64, 64]).expect("wide");
        let (narrow, narrow_shape) = build([16, 32, 32]).expect("narrow");
        assert_eq!(shape, vec![3, 16]);
        assert_eq!(narrow_shape, vec![3, 16]);
        // conv2 and conv3 scale with in × out channels, conv1 and the linear layer
        // with the width: between a quarter and a half of the work.
        assert!(
            narrow < 0.5 * wide && narrow > 0.25 * wide,
            "{narrow} vs {wide}"
        );
        let err = build([16, 0, 32]).expect_err("a zero width");
        assert!(err.to_string().contains("model.audio.channels"), "{err}");
    }

    /// Silent rows served by one zero pass give the features and weight gradients of
    /// running every row through the CNN.
    #[test]
    fn silent_rows_share_one_pass_exactly() {
        let vs = nn::VarStore::new(Device::Cpu);
        let c = AudioEncoderConfig {
            enabled: true,
            out_dim: 16,
            channels: soundspaces_channels(),
        };
        let enc = AudioEncoder::new(vs.root(), &c, &[2, 65, 26], "audio").expect("encoder");
        tch::manual_seed(3);
        let heard = Tensor::rand([5, 2, 65, 26], (Kind::Float, Device::Cpu));
        let silent = Tensor::zeros([1, 2, 65, 26], (Kind::Float, Device::Cpu));
        // Rows: silent, heard, heard, silent, silent, heard, heard, heard.
        let x = Tensor::cat(
            &[
                silent.shallow_clone(),
                heard.narrow(0, 0, 2),
                silent.shallow_clone(),
                silent.shallow_clone(),
                heard.narrow(0, 2, 3),
            ],
            0,
        );
        let weights = Tensor::rand([8, 16], (Kind::Float, Device::Cpu));
        let grads = |f: &dyn Fn(&Tensor) -> Tensor| {
            for v in vs.trainable_variables() {
                let mut g = v.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            let out = f(&x);
            (&out * &weights).sum(Kind::Float).backward();
            let g: Vec<Tensor> = vs
                .trainable_variables()
                .iter()
                .map(|v| v.grad().copy())
                .collect();
            (out.detach(), g)
        };
        let (shared, g_shared) = grads(&|x| enc.forward(x));
        let (each, g_each) = grads(&|x| enc.cnn(x));
        let diff = (&shared - &each).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "features differ by {diff}");
        for (a, b) in g_shared.iter().zip(&g_each) {
            let d = (a - b).abs().max().double_value(&[]);
            let scale = b.abs().max().double_value(&[]).max(1e-6);
            assert!(d / scale < 1e-4, "gradients differ by {d} (scale {scale})");
        }
        // The silent rows' features are the same vector.
        assert_eq!(
            (shared.get(0) - shared.get(3))
                .abs()
                .max()
                .double_value(&[]),
            0.0
        );
        // All silent and all heard take the other paths.
        let all_silent = silent.repeat([3, 1, 1, 1]);
        let d = (enc.forward(&all_silent) - enc.cnn(&all_silent))
            .abs()
            .max();
        assert!(d.double_value(&[]) < 1e-6);
    }
}
