//! Diffuser's temporal U-Net (reference/diffusion-models.md §3.3), behind the same
//! [`NoiseModel`] trait as the DiT: the backbone of the paper's HDMI-UG / HDMI-UT ablations and of
//! the flat Diffuser-style baseline.
//!
//! 1-D convolutions over the horizon: the sequence (B, L, S) becomes (B, S, L) with S channels.
//! The step embedding is Diffuser's (sinusoid with sin first and divisor half − 1, then Linear →
//! Mish → Linear); a condition y, when the model has one, is embedded by Decision Diffuser's
//! `returns_mlp` and **concatenated** to it, with the zero embedding as the null condition (DD's
//! classifier-free guidance). Residual blocks are two [Conv1d k5 → GroupNorm(8) → Mish] with the
//! embedding added after the first; the down path halves the horizon after every level but the last,
//! the up path concatenates skips and doubles it back. L must be divisible by 2^(levels − 1).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::diffusion::NoiseModel;
use crate::error::{Error, Result, invalid};

/// Sizes of a [`TemporalUnet`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Values per sequence element S (the channels).
    pub x_dim: i64,
    /// Size of the condition vector y; 0 for an unconditional model.
    #[serde(default)]
    pub cond_dim: i64,
    /// Base channel width (Diffuser: 32).
    #[serde(default = "default_dim")]
    pub dim: i64,
    /// Channel multipliers per level (Diffuser's Maze2D: 1, 4, 8).
    #[serde(default = "default_mults")]
    pub dim_mults: Vec<i64>,
    /// Also output a per-element variance interpolation (Improved DDPM).
    #[serde(default)]
    pub learn_sigma: bool,
}

fn default_dim() -> i64 {
    32
}

fn default_mults() -> Vec<i64> {
    vec![1, 4, 8]
}

impl UnetConfig {
    /// Diffuser's Maze2D sizes.
    pub fn diffuser(x_dim: i64, cond_dim: i64) -> Self {
        Self { x_dim, cond_dim, dim: default_dim(), dim_mults: default_mults(), learn_sigma: false }
    }

    /// Checks every size; errors name the field.
    pub fn validate(&self) -> Result<()> {
        if self.x_dim < 1 {
            return Err(invalid("x_dim", "must be at least 1"));
        }
        if self.cond_dim < 0 {
            return Err(invalid("cond_dim", "must be ≥ 0"));
        }
        if self.dim < 2 || self.dim % 2 != 0 {
            return Err(invalid("dim", format!("{} must be even and at least 2", self.dim)));
        }
        if self.dim_mults.is_empty()
            || self.dim_mults.iter().any(|&m| m < 1 || (self.dim * m) % 8 != 0)
        {
            return Err(invalid(
                "dim_mults",
                format!(
                    "{:?}: each dim × mult must be a positive multiple of 8 (GroupNorm(8))",
                    self.dim_mults
                ),
            ));
        }
        Ok(())
    }

    /// The horizon must be a multiple of this.
    pub fn horizon_multiple(&self) -> i64 {
        1 << (self.dim_mults.len() - 1)
    }
}

/// Conv1d (kernel k, same padding) → GroupNorm(8) → Mish.
#[derive(Debug)]
struct ConvBlock {
    conv: nn::Conv1D,
    norm: nn::GroupNorm,
}

impl ConvBlock {
    fn new(p: nn::Path, i: i64, o: i64, k: i64) -> Self {
        let cfg = nn::ConvConfig { padding: k / 2, ..Default::default() };
        Self {
            conv: nn::conv1d(&p / "conv", i, o, k, cfg),
            norm: nn::group_norm(&p / "norm", 8, o, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.conv.forward(x)).mish()
    }
}

/// Diffuser's ResidualTemporalBlock.
#[derive(Debug)]
struct ResBlock {
    block1: ConvBlock,
    block2: ConvBlock,
    embed: nn::Linear,
    residual: Option<nn::Conv1D>,
}

impl ResBlock {
    fn new(p: nn::Path, i: i64, o: i64, embed_dim: i64) -> Self {
        Self {
            block1: ConvBlock::new(&p / "block1", i, o, 5),
            block2: ConvBlock::new(&p / "block2", o, o, 5),
            embed: nn::linear(&p / "embed", embed_dim, o, Default::default()),
            residual: (i != o).then(|| nn::conv1d(&p / "residual", i, o, 1, Default::default())),
        }
    }

    /// `x` (B, C, L), `t` (B, E).
    fn forward(&self, x: &Tensor, t: &Tensor) -> Tensor {
        let h = self.block1.forward(x) + self.embed.forward(&t.mish()).unsqueeze(-1);
        let h = self.block2.forward(&h);
        match &self.residual {
            Some(r) => h + r.forward(x),
            None => h + x,
        }
    }
}

/// One down level: two residual blocks, then (but on the last level) a stride-2 convolution.
#[derive(Debug)]
struct Down {
    res1: ResBlock,
    res2: ResBlock,
    downsample: Option<nn::Conv1D>,
}

/// One up level: two residual blocks on [x ‖ skip], then a stride-2 transposed convolution.
#[derive(Debug)]
struct Up {
    res1: ResBlock,
    res2: ResBlock,
    upsample: nn::ConvTranspose1D,
}

/// The temporal U-Net noise model.
#[derive(Debug)]
pub struct TemporalUnet {
    cfg: UnetConfig,
    time1: nn::Linear,
    time2: nn::Linear,
    cond: Option<[nn::Linear; 3]>,
    downs: Vec<Down>,
    mid1: ResBlock,
    mid2: ResBlock,
    ups: Vec<Up>,
    final_block: ConvBlock,
    final_conv: nn::Conv1D,
}

/// Diffuser's SinusoidalPosEmb: [sin(k f), cos(k f)], f_i = exp(−ln(10⁴) i / (half − 1)).
fn sinusoid(k: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let scale = -(10000f64.ln()) / ((half - 1).max(1)) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, k.device())) * scale).exp();
    let args = k.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], 1)
}

impl TemporalUnet {
    /// A fresh model under `p`.
    pub fn new(p: &nn::Path, cfg: &UnetConfig) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.dim;
        let lin = |q: nn::Path, i, o| nn::linear(q, i, o, Default::default());
        let embed_dim = if cfg.cond_dim > 0 { 2 * d } else { d };
        let dims: Vec<i64> =
            std::iter::once(cfg.x_dim).chain(cfg.dim_mults.iter().map(|m| d * m)).collect();
        let pairs: Vec<(i64, i64)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let downs = pairs
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| {
                let q = p / "downs" / i;
                Down {
                    res1: ResBlock::new(&q / "res1", a, b, embed_dim),
                    res2: ResBlock::new(&q / "res2", b, b, embed_dim),
                    downsample: (i + 1 < n).then(|| {
                        nn::conv1d(
                            &q / "downsample",
                            b,
                            b,
                            3,
                            nn::ConvConfig { stride: 2, padding: 1, ..Default::default() },
                        )
                    }),
                }
            })
            .collect();
        let mid = *dims.last().expect("at least one level");
        let ups = pairs[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &(a, b))| {
                let q = p / "ups" / i;
                Up {
                    res1: ResBlock::new(&q / "res1", 2 * b, a, embed_dim),
                    res2: ResBlock::new(&q / "res2", a, a, embed_dim),
                    upsample: nn::conv_transpose1d(
                        &q / "upsample",
                        a,
                        a,
                        4,
                        nn::ConvTransposeConfig { stride: 2, padding: 1, ..Default::default() },
                    ),
                }
            })
            .collect();
        let out_dim = if cfg.learn_sigma { 2 * cfg.x_dim } else { cfg.x_dim };
        Ok(Self {
            time1: lin(p / "time_mlp" / "fc1", d, 4 * d),
            time2: lin(p / "time_mlp" / "fc2", 4 * d, d),
            cond: (cfg.cond_dim > 0).then(|| {
                [
                    lin(p / "cond_mlp" / "fc1", cfg.cond_dim, d),
                    lin(p / "cond_mlp" / "fc2", d, 4 * d),
                    lin(p / "cond_mlp" / "fc3", 4 * d, d),
                ]
            }),
            downs,
            mid1: ResBlock::new(p / "mid1", mid, mid, embed_dim),
            mid2: ResBlock::new(p / "mid2", mid, mid, embed_dim),
            ups,
            final_block: ConvBlock::new(p / "final_block", d, d, 5),
            final_conv: nn::conv1d(p / "final_conv", d, out_dim, 1, Default::default()),
            cfg: cfg.clone(),
        })
    }

    /// The sizes.
    pub fn config(&self) -> &UnetConfig {
        &self.cfg
    }

    /// Checks that a horizon fits the down/up path.
    pub fn check_horizon(&self, l: i64) -> Result<()> {
        let m = self.cfg.horizon_multiple();
        if l % m != 0 {
            return Err(Error::Shape(format!(
                "the U-Net needs a horizon divisible by {m}, got {l}"
            )));
        }
        Ok(())
    }
}

impl NoiseModel for TemporalUnet {
    fn x_dim(&self) -> i64 {
        self.cfg.x_dim
    }

    fn cond_dim(&self) -> i64 {
        self.cfg.cond_dim
    }

    fn learns_sigma(&self) -> bool {
        self.cfg.learn_sigma
    }

    fn forward(
        &self,
        x: &Tensor,
        k: &Tensor,
        cond: Option<&Tensor>,
        keep_cond: Option<&Tensor>,
        _train: bool,
    ) -> Tensor {
        // (B, L, S) -> (B, S, L)
        let mut h = x.transpose(1, 2);
        let mut t = self.time2.forward(&self.time1.forward(&sinusoid(k, self.cfg.dim)).mish());
        if let Some([fc1, fc2, fc3]) = &self.cond {
            let b = x.size()[0];
            let y = match (cond, keep_cond) {
                (Some(y), Some(keep)) => {
                    let e = fc3.forward(&fc2.forward(&fc1.forward(y).mish()).mish());
                    e * keep.to_kind(Kind::Float).unsqueeze(1)
                }
                _ => Tensor::zeros([b, self.cfg.dim], (Kind::Float, x.device())),
            };
            t = Tensor::cat(&[t, y], 1);
        }
        let mut skips = Vec::with_capacity(self.downs.len());
        for down in &self.downs {
            h = down.res2.forward(&down.res1.forward(&h, &t), &t);
            skips.push(h.shallow_clone());
            if let Some(ds) = &down.downsample {
                h = ds.forward(&h);
            }
        }
        h = self.mid2.forward(&self.mid1.forward(&h, &t), &t);
        for up in &self.ups {
            let skip = skips.pop().expect("one skip per level");
            h = Tensor::cat(&[h, skip], 1);
            h = up.upsample.forward(&up.res2.forward(&up.res1.forward(&h, &t), &t));
        }
        // (B, S, L) -> (B, L, S)
        self.final_conv.forward(&self.final_block.forward(&h)).transpose(1, 2)
    }
}
