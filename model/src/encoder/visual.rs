//! Visual encoders on RGB-D (and, for the ADGenerator, RGB-D + semantic) frames.
//!
//! - `av_nav`: AV-Nav's SimpleCNN — conv 8×8/4 (32), conv 4×4/2 (64), conv 3×3/1 (64),
//!   flatten, linear, ReLU.
//! - `savi_resnet`: a small ResNet with GroupNorm (SAVi's encoder family) — a 3×3/2
//!   stem, three basic blocks (w, 2w, 4w channels, the last two with stride 2), global
//!   average pooling, linear, ReLU.
//!
//! Frames arrive at the sensor's resolution (`[N, H, W, C]`, channels last, as the
//! simulator writes them) and are centre-cropped and resized to `input_size`.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use super::{conv_out, square_resize};
use crate::{ModelError, Result};

/// Which CNN.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VisualEncoderKind {
    AvNav,
    SaviResnet,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisualEncoderConfig {
    pub kind: VisualEncoderKind,
    /// Side of the square the frames are resized to (paper: 64).
    pub input_size: i64,
    pub use_rgb: bool,
    pub use_depth: bool,
    /// Feature width (AV-Nav/SAVi: 512).
    pub out_dim: i64,
    /// `savi_resnet` base width `w`.
    pub base_channels: i64,
    /// `savi_resnet` GroupNorm groups; must divide `base_channels`.
    pub groups: i64,
}

impl VisualEncoderConfig {
    pub fn validate(&self, prefix: &str, in_channels: i64) -> Result<()> {
        if in_channels == 0 {
            return Err(ModelError::config(
                &format!("{prefix}.use_rgb"),
                false,
                "use_rgb or use_depth must be true",
            ));
        }
        if self.out_dim < 1 {
            return Err(ModelError::config(
                &format!("{prefix}.out_dim"),
                self.out_dim,
                "must be >= 1",
            ));
        }
        match self.kind {
            VisualEncoderKind::AvNav => {
                if av_nav_out(self.input_size).is_none() {
                    return Err(ModelError::config(
                        &format!("{prefix}.input_size"),
                        self.input_size,
                        "av_nav needs >= 36 (8/4, 4/2, 3/1 convolutions)",
                    ));
                }
            }
            VisualEncoderKind::SaviResnet => {
                if self.input_size < 8 {
                    return Err(ModelError::config(
                        &format!("{prefix}.input_size"),
                        self.input_size,
                        "savi_resnet needs >= 8",
                    ));
                }
                if self.base_channels < 1
                    || self.groups < 1
                    || self.base_channels % self.groups != 0
                {
                    return Err(ModelError::config(
                        &format!("{prefix}.groups"),
                        self.groups,
                        &format!(
                            "must be >= 1 and divide base_channels = {}",
                            self.base_channels
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Channels of the RGB-D input the config asks for.
    pub fn in_channels(&self) -> i64 {
        3 * self.use_rgb as i64 + self.use_depth as i64
    }
}

/// AV-Nav's SimpleCNN: (output channels, kernel, stride) of its unpadded convolutions.
const AV_NAV_CONVS: [(i64, i64, i64); 3] = [(32, 8, 4), (64, 4, 2), (64, 3, 1)];

/// Side of AV-Nav's last feature map for frames of side `n`; None if too small.
fn av_nav_out(n: i64) -> Option<i64> {
    AV_NAV_CONVS
        .iter()
        .try_fold(n, |n, &(_, k, s)| conv_out(n, k, s))
}

#[derive(Debug)]
struct BasicBlock {
    c1: nn::Conv2D,
    g1: nn::GroupNorm,
    c2: nn::Conv2D,
    g2: nn::GroupNorm,
    down: Option<(nn::Conv2D, nn::GroupNorm)>,
    stride: i64,
}

impl BasicBlock {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64, groups: i64) -> Self {
        let conv = |name: &str, i, s| {
            nn::conv2d(
                &p / name,
                i,
                cout,
                3,
                nn::ConvConfig {
                    stride: s,
                    padding: 1,
                    bias: false,
                    ..Default::default()
                },
            )
        };
        let gn = |name: &str| nn::group_norm(&p / name, groups, cout, Default::default());
        let down = (stride != 1 || cin != cout).then(|| {
            let cfg = nn::ConvConfig {
                stride,
                bias: false,
                ..Default::default()
            };
            (nn::conv2d(&p / "down", cin, cout, 1, cfg), gn("down_gn"))
        });
        BasicBlock {
            c1: conv("c1", cin, stride),
            g1: gn("g1"),
            c2: conv("c2", cout, 1),
            g2: gn("g2"),
            down,
            stride,
        }
    }

    /// FLOPs on an input of side `n`, and the output's side.
    fn flops(&self, n: i64) -> (f64, i64) {
        use crate::flops::{conv, conv_side};
        let out = conv_side(n, 3, self.stride, 1);
        let down = self.down.as_ref().map_or(0.0, |(c, _)| conv(c, out, out));
        (
            conv(&self.c1, out, out) + conv(&self.c2, out, out) + down,
            out,
        )
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.g1.forward(&self.c1.forward(x)).relu();
        let h = self.g2.forward(&self.c2.forward(&h));
        let skip = match &self.down {
            Some((c, g)) => g.forward(&c.forward(x)),
            None => x.shallow_clone(),
        };
        (h + skip).relu()
    }
}

#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // built once per network
enum Cnn {
    AvNav {
        convs: Vec<nn::Conv2D>,
    },
    Resnet {
        stem: nn::Conv2D,
        stem_gn: nn::GroupNorm,
        blocks: Vec<BasicBlock>,
    },
}

/// `[N, H, W, C]` frames → `[N, out_dim]` features.
#[derive(Debug)]
pub struct VisualEncoder {
    cnn: Cnn,
    fc: nn::Linear,
    input_size: i64,
}

impl VisualEncoder {
    /// A CNN over `in_channels` channels (validated with [`VisualEncoderConfig::validate`]).
    pub fn new(p: nn::Path, c: &VisualEncoderConfig, in_channels: i64) -> Self {
        let (cnn, flat) = match c.kind {
            VisualEncoderKind::AvNav => {
                let mut cin = in_channels;
                let convs = AV_NAV_CONVS
                    .iter()
                    .enumerate()
                    .map(|(i, &(co, k, s))| {
                        let conv = nn::conv2d(
                            &p / format!("conv{i}"),
                            cin,
                            co,
                            k,
                            nn::ConvConfig {
                                stride: s,
                                ..Default::default()
                            },
                        );
                        cin = co;
                        conv
                    })
                    .collect();
                let n = av_nav_out(c.input_size).unwrap_or(1);
                (Cnn::AvNav { convs }, cin * n * n)
            }
            VisualEncoderKind::SaviResnet => {
                let w = c.base_channels;
                let stem = nn::conv2d(
                    &p / "stem",
                    in_channels,
                    w,
                    3,
                    nn::ConvConfig {
                        stride: 2,
                        padding: 1,
                        bias: false,
                        ..Default::default()
                    },
                );
                let stem_gn = nn::group_norm(&p / "stem_gn", c.groups, w, Default::default());
                let blocks = vec![
                    BasicBlock::new(&p / "block0", w, w, 1, c.groups),
                    BasicBlock::new(&p / "block1", w, 2 * w, 2, c.groups),
                    BasicBlock::new(&p / "block2", 2 * w, 4 * w, 2, c.groups),
                ];
                (
                    Cnn::Resnet {
                        stem,
                        stem_gn,
                        blocks,
                    },
                    4 * w,
                )
            }
        };
        VisualEncoder {
            cnn,
            fc: nn::linear(&p / "fc", flat, c.out_dim, Default::default()),
            input_size: c.input_size,
        }
    }

    /// FLOPs of one frame's forward pass after the resize (see `crate::flops`).
    pub fn flops(&self) -> f64 {
        use crate::flops::{conv, conv_side};
        let n = self.input_size;
        let cnn = match &self.cnn {
            Cnn::AvNav { convs } => {
                let mut side = n;
                let mut total = 0.0;
                for (c, &(_, k, s)) in convs.iter().zip(AV_NAV_CONVS.iter()) {
                    side = conv_side(side, k, s, 0);
                    total += conv(c, side, side);
                }
                total
            }
            Cnn::Resnet { stem, blocks, .. } => {
                let mut side = conv_side(n, 3, 2, 1);
                let mut total = conv(stem, side, side);
                for b in blocks {
                    let (f, out) = b.flops(side);
                    total += f;
                    side = out;
                }
                total
            }
        };
        cnn + crate::flops::linear(&self.fc)
    }

    /// `frames [N, H, W, C]` float (RGB already in [0, 1]) → `[N, out_dim]`.
    pub fn forward(&self, frames: &Tensor) -> Tensor {
        let x = square_resize(&frames.permute([0, 3, 1, 2]), self.input_size);
        let h = match &self.cnn {
            Cnn::AvNav { convs } => convs
                .iter()
                .fold(x, |h, c| c.forward(&h).relu())
                .flatten(1, -1),
            Cnn::Resnet {
                stem,
                stem_gn,
                blocks,
            } => {
                let h = stem_gn.forward(&stem.forward(&x)).relu();
                blocks.iter().fold(h, |h, b| b.forward(&h)).mean_dim(
                    &[2i64, 3][..],
                    false,
                    Kind::Float,
                )
            }
        };
        self.fc.forward(&h).relu()
    }
}

/// RGB `u8 [N, H, W, 3]` and depth `f32 [N, H, W, 1]` → float `[N, H, W, C]` with
/// the channels the config uses (RGB scaled to [0, 1]).
pub fn rgbd_frames(rgb: Option<&Tensor>, depth: Option<&Tensor>) -> Option<Tensor> {
    let mut parts = Vec::new();
    if let Some(rgb) = rgb {
        parts.push(rgb.to_kind(Kind::Float) / 255.0);
    }
    if let Some(d) = depth {
        parts.push(d.to_kind(Kind::Float));
    }
    (!parts.is_empty()).then(|| Tensor::cat(&parts, -1))
}
