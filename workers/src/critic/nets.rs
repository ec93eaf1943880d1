//! An ensemble of MLPs evaluated together: member e's layer is x_e W_e + b_e with the members'
//! weights stacked, so E networks cost one batched matmul per layer.

use tch::{Kind, Tensor, nn};

/// E MLPs of the same shape, ReLU between layers, none after the last.
#[derive(Debug)]
pub struct EnsembleMlp {
    /// (E, in, out) weights and (E, 1, out) biases, per layer.
    layers: Vec<(Tensor, Tensor)>,
}

impl EnsembleMlp {
    /// `members` MLPs with layer widths `sizes` (input first, output last) under `p`. Layers start
    /// as PyTorch's `nn.Linear` does (uniform ±1/√fan_in); the last layer's weights may start
    /// smaller (`last_init`, SoRB's ±0.003 for logits).
    pub fn new(p: &nn::Path, members: i64, sizes: &[i64], last_init: Option<f64>) -> Self {
        let n = sizes.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let (fan_in, fan_out) = (sizes[i], sizes[i + 1]);
                let bound = 1.0 / (fan_in as f64).sqrt();
                let w_bound = if i == n - 1 { last_init.unwrap_or(bound) } else { bound };
                let layer = p / format!("l{i}");
                let w = layer.var(
                    "weight",
                    &[members, fan_in, fan_out],
                    nn::Init::Uniform { lo: -w_bound, up: w_bound },
                );
                let b = layer.var(
                    "bias",
                    &[members, 1, fan_out],
                    nn::Init::Uniform { lo: -bound, up: bound },
                );
                (w, b)
            })
            .collect();
        Self { layers }
    }

    /// Members E.
    pub fn members(&self) -> i64 {
        self.layers[0].0.size()[0]
    }

    /// Output width.
    pub fn out_dim(&self) -> i64 {
        self.layers[self.layers.len() - 1].0.size()[2]
    }

    /// (E, B, in) or (B, in) (shared by all members) → (E, B, out).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = if x.dim() == 2 {
            x.unsqueeze(0).expand([self.members(), -1, -1], false)
        } else {
            x.shallow_clone()
        };
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = b.baddbmm(&h, w, 1.0, 1.0);
            if i < last {
                h = h.relu();
            }
        }
        h
    }
}

/// Concatenates (…, d_i) tensors on the last axis, as f32.
pub fn cat_last(parts: &[&Tensor]) -> Tensor {
    Tensor::cat(parts, -1).to_kind(Kind::Float)
}
