//! The 1-D DiT noise model of HDMI (paper §3.2, Fig. 4; DiT's `models.py`, reference §5).
//!
//! Each element of the noised sequence (a subgoal or a state, S values) is linearly embedded to
//! width D and gets a fixed 1-D sine-cosine positional embedding. The diffusion step k (DiT's
//! sinusoidal embedder: 256 frequencies → Linear → SiLU → Linear) and the condition y (a Linear of
//! the return or goal vector; a learned null vector when y is dropped, DiT's null label) are embedded
//! to D and appended as two extra tokens; their sum c drives adaLN-Zero (shift, scale, gate for
//! attention and MLP) in every block and the final layer's shift and scale. The output is read from
//! the sequence tokens only.
//!
//! Choice: the positional embedding is **added** to the element embedding (DiT) rather than
//! concatenated (the paper's wording): concatenation would halve the width that carries content or
//! change D between layers, and DiT, which the paper builds on, adds. The two extra tokens carry no
//! positional embedding; their content tells them apart.
//!
//! Initialization as DiT: Xavier-uniform Linear weights with zero biases, N(0, 0.02²) for the step
//! MLP, the condition Linear and the null vector, and **zero** for every adaLN Linear and the output
//! Linear, so a fresh model outputs exactly zero. Dropout (DT settings: 0.1) acts on the attention and
//! MLP branches while training.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::diffusion::NoiseModel;
use crate::error::{Result, invalid};

/// Sizes of a [`Dit`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DitConfig {
    /// Values per sequence element S (the state or subgoal dimension).
    pub x_dim: i64,
    /// Size of the condition vector y; 0 for an unconditional model.
    #[serde(default)]
    pub cond_dim: i64,
    /// Longest sequence the positional table covers (the diffuser's horizon).
    pub horizon: i64,
    /// Token width D (DT: 128).
    #[serde(default = "defaults::width")]
    pub width: i64,
    /// Number of DiT blocks (DT: 3).
    #[serde(default = "defaults::depth")]
    pub depth: i64,
    /// Attention heads (DT: 1).
    #[serde(default = "defaults::heads")]
    pub heads: i64,
    /// Hidden size of each block's MLP (DT: 512).
    #[serde(default = "defaults::mlp_dim")]
    pub mlp_dim: i64,
    /// Dropout on the attention and MLP branches while training (DT: 0.1).
    #[serde(default = "defaults::dropout")]
    pub dropout: f64,
    /// Also output a per-element variance interpolation (Improved DDPM); trained by the hybrid loss.
    #[serde(default)]
    pub learn_sigma: bool,
    /// Frequencies of the step embedding (DiT: 256).
    #[serde(default = "defaults::freq_dim")]
    pub freq_dim: i64,
}

mod defaults {
    pub fn width() -> i64 {
        128
    }
    pub fn depth() -> i64 {
        3
    }
    pub fn heads() -> i64 {
        1
    }
    pub fn mlp_dim() -> i64 {
        512
    }
    pub fn dropout() -> f64 {
        0.1
    }
    pub fn freq_dim() -> i64 {
        256
    }
}

impl DitConfig {
    /// The paper's sizes (Decision Transformer settings, appendix H.2.2).
    pub fn paper(x_dim: i64, cond_dim: i64, horizon: i64) -> Self {
        Self {
            x_dim,
            cond_dim,
            horizon,
            width: defaults::width(),
            depth: defaults::depth(),
            heads: defaults::heads(),
            mlp_dim: defaults::mlp_dim(),
            dropout: defaults::dropout(),
            learn_sigma: false,
            freq_dim: defaults::freq_dim(),
        }
    }

    /// A model small enough to train usefully on 2 CPU cores: width 64, 2 blocks, MLP 256.
    pub fn laptop(x_dim: i64, cond_dim: i64, horizon: i64) -> Self {
        Self { width: 64, depth: 2, mlp_dim: 256, ..Self::paper(x_dim, cond_dim, horizon) }
    }

    /// Checks every size; errors name the field.
    pub fn validate(&self) -> Result<()> {
        for (field, v) in [
            ("x_dim", self.x_dim),
            ("horizon", self.horizon),
            ("width", self.width),
            ("depth", self.depth),
            ("heads", self.heads),
            ("mlp_dim", self.mlp_dim),
            ("freq_dim", self.freq_dim),
        ] {
            if v < 1 {
                return Err(invalid(field, format!("{v} must be at least 1")));
            }
        }
        if self.cond_dim < 0 {
            return Err(invalid("cond_dim", "must be ≥ 0"));
        }
        if self.width % 2 != 0 || self.width % self.heads != 0 {
            return Err(invalid(
                "width",
                format!("{} must be even and divisible by heads = {}", self.width, self.heads),
            ));
        }
        if self.freq_dim % 2 != 0 {
            return Err(invalid("freq_dim", "must be even"));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(invalid("dropout", format!("{} is not in [0, 1)", self.dropout)));
        }
        Ok(())
    }
}

/// A Linear with DiT's default init: Xavier-uniform weight, zero bias.
fn xavier_linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    let bound = (6.0 / (i + o) as f64).sqrt();
    nn::linear(
        p,
        i,
        o,
        nn::LinearConfig {
            ws_init: nn::Init::Uniform { lo: -bound, up: bound },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
    )
}

/// A Linear with the given weight init and zero bias.
fn linear_init(p: nn::Path, i: i64, o: i64, ws_init: nn::Init) -> nn::Linear {
    nn::linear(
        p,
        i,
        o,
        nn::LinearConfig { ws_init, bs_init: Some(nn::Init::Const(0.0)), bias: true },
    )
}

/// LayerNorm without affine parameters, eps 1e-6 (DiT).
fn norm(x: &Tensor, width: i64) -> Tensor {
    x.layer_norm([width], None::<Tensor>, None::<Tensor>, 1e-6, false)
}

/// `x · (1 + scale) + shift`, with (B, D) modulation broadcast over tokens.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
    x * (scale.unsqueeze(1) + 1.0) + shift.unsqueeze(1)
}

/// DiT's timestep frequencies: [cos(k f), sin(k f)], f_i = exp(−ln(10⁴) i / half).
pub fn timestep_frequencies(k: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let freqs =
        (Tensor::arange(half, (Kind::Float, k.device())) * (-(10000f64.ln()) / half as f64)).exp();
    let args = k.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0); // (B, half)
    Tensor::cat(&[args.cos(), args.sin()], 1) // (B, dim)
}

/// The fixed 1-D sine-cosine table (MAE): row m = [sin(m ω), cos(m ω)], ω_i = 10⁻⁴ʷ, w = i / (D/2).
pub fn positional_table(len: i64, dim: i64) -> Tensor {
    let half = dim / 2;
    let omega = (Tensor::arange(half, (Kind::Double, tch::Device::Cpu)) / half as f64
        * -(10000f64.ln()))
    .exp();
    let pos = Tensor::arange(len, (Kind::Double, tch::Device::Cpu));
    let out = pos.unsqueeze(1) * omega.unsqueeze(0); // (L, half)
    Tensor::cat(&[out.sin(), out.cos()], 1).to_kind(Kind::Float) // (L, D)
}

/// One adaLN-Zero transformer block.
#[derive(Debug)]
struct Block {
    adaln: nn::Linear,
    qkv: nn::Linear,
    proj: nn::Linear,
    fc1: nn::Linear,
    fc2: nn::Linear,
    width: i64,
    heads: i64,
    dropout: f64,
}

impl Block {
    fn new(p: nn::Path, cfg: &DitConfig) -> Self {
        let d = cfg.width;
        Self {
            adaln: linear_init(&p / "adaln", d, 6 * d, nn::Init::Const(0.0)),
            qkv: xavier_linear(&p / "qkv", d, 3 * d),
            proj: xavier_linear(&p / "proj", d, d),
            fc1: xavier_linear(&p / "fc1", d, cfg.mlp_dim),
            fc2: xavier_linear(&p / "fc2", cfg.mlp_dim, d),
            width: d,
            heads: cfg.heads,
            dropout: cfg.dropout,
        }
    }

    fn attention(&self, x: &Tensor) -> Tensor {
        let (b, t) = (x.size()[0], x.size()[1]);
        let dh = self.width / self.heads;
        // (B, T, 3D) -> (3, B, heads, T, dh)
        let qkv = self.qkv.forward(x).view([b, t, 3, self.heads, dh]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        // softmax(q kᵀ / √dh) v, fused (DiT's timm attention uses the same kernel).
        let att = Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            None::<Tensor>,
            0.0,
            false,
            None,
            false,
        );
        // (B, heads, T, dh) -> (B, T, D)
        let out = att.transpose(1, 2).reshape([b, t, self.width]);
        self.proj.forward(&out)
    }

    fn forward(&self, x: &Tensor, c: &Tensor, train: bool) -> Tensor {
        let m = self.adaln.forward(&c.silu()).chunk(6, -1);
        let (shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp) =
            (&m[0], &m[1], &m[2], &m[3], &m[4], &m[5]);
        let h = modulate(&norm(x, self.width), shift_msa, scale_msa);
        let x = x + gate_msa.unsqueeze(1) * self.attention(&h).dropout(self.dropout, train);
        let h = modulate(&norm(&x, self.width), shift_mlp, scale_mlp);
        let mlp = self.fc2.forward(&self.fc1.forward(&h).gelu("tanh"));
        &x + gate_mlp.unsqueeze(1) * mlp.dropout(self.dropout, train)
    }
}

/// The DiT noise model.
#[derive(Debug)]
pub struct Dit {
    cfg: DitConfig,
    x_embed: nn::Linear,
    t_fc1: nn::Linear,
    t_fc2: nn::Linear,
    y_embed: Option<nn::Linear>,
    y_null: Tensor,
    blocks: Vec<Block>,
    final_adaln: nn::Linear,
    final_linear: nn::Linear,
    pos: Tensor,
}

impl Dit {
    /// A fresh model under `p` (its variables are named after these fields).
    pub fn new(p: &nn::Path, cfg: &DitConfig) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.width;
        let small = nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        let out_dim = if cfg.learn_sigma { 2 * cfg.x_dim } else { cfg.x_dim };
        Ok(Self {
            x_embed: xavier_linear(p / "x_embed", cfg.x_dim, d),
            t_fc1: linear_init(p / "t_embed" / "fc1", cfg.freq_dim, d, small),
            t_fc2: linear_init(p / "t_embed" / "fc2", d, d, small),
            y_embed: (cfg.cond_dim > 0).then(|| linear_init(p / "y_embed", cfg.cond_dim, d, small)),
            y_null: p.var("y_null", &[d], small),
            blocks: (0..cfg.depth).map(|i| Block::new(p / "blocks" / i, cfg)).collect(),
            final_adaln: linear_init(p / "final_layer" / "adaln", d, 2 * d, nn::Init::Const(0.0)),
            final_linear: linear_init(
                p / "final_layer" / "linear",
                d,
                out_dim,
                nn::Init::Const(0.0),
            ),
            pos: positional_table(cfg.horizon, d).to_device(p.device()),
            cfg: cfg.clone(),
        })
    }

    /// The sizes.
    pub fn config(&self) -> &DitConfig {
        &self.cfg
    }

    /// The condition token: y's embedding where `keep` is true, the null vector elsewhere.
    fn cond_token(&self, b: i64, cond: Option<&Tensor>, keep: Option<&Tensor>) -> Tensor {
        let null = self.y_null.unsqueeze(0).expand([b, self.cfg.width], false);
        match (cond, &self.y_embed) {
            (Some(y), Some(embed)) => {
                let y = embed.forward(y); // (B, D)
                match keep {
                    Some(keep) => y.where_self(&keep.unsqueeze(1), &null),
                    None => null.shallow_clone(),
                }
            }
            _ => null.shallow_clone(),
        }
    }
}

impl NoiseModel for Dit {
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
        train: bool,
    ) -> Tensor {
        let (b, l) = (x.size()[0], x.size()[1]);
        // (B, L, S) -> (B, L, D), plus the positional table.
        let h = self.x_embed.forward(x) + self.pos.narrow(0, 0, l).unsqueeze(0);
        let t = self
            .t_fc2
            .forward(&self.t_fc1.forward(&timestep_frequencies(k, self.cfg.freq_dim)).silu()); // (B, D)
        let y = self.cond_token(b, cond, keep_cond); // (B, D)
        let c = &t + &y;
        // (B, L + 2, D): the sequence, then the step and condition tokens.
        let mut tokens = Tensor::cat(&[h, t.unsqueeze(1), y.unsqueeze(1)], 1);
        for block in &self.blocks {
            tokens = block.forward(&tokens, &c, train);
        }
        let seq = tokens.narrow(1, 0, l);
        let m = self.final_adaln.forward(&c.silu()).chunk(2, -1);
        self.final_linear.forward(&modulate(&norm(&seq, self.cfg.width), &m[0], &m[1]))
    }
}
