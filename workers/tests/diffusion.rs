//! The diffusion core on CPU: model shapes and init, sampler exactness with an oracle, guidance,
//! inpainting, and learning on small known problems.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::cell::RefCell;

use hdmi_workers::diffusion::sampler::{self, Prediction};
use hdmi_workers::diffusion::{
    Inpaint, Method, NoiseModel, SamplerConfig, Schedule, sample, training_loss,
};
use hdmi_workers::models::{Dit, DitConfig, InverseDynamics, InverseDynamicsConfig};
use hdmi_workers::optim::{Adam, AdamConfig};
use tch::{Device, Kind, Tensor, nn};

const CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

/// libtorch's generator is global and tests run on parallel threads: each seeded test holds this
/// lock, so its draws (and so its result) are the same on every run.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn tiny(x_dim: i64, cond_dim: i64, horizon: i64) -> DitConfig {
    DitConfig {
        width: 32,
        depth: 2,
        heads: 2,
        mlp_dim: 64,
        dropout: 0.0,
        ..DitConfig::paper(x_dim, cond_dim, horizon)
    }
}

fn max_abs(t: &Tensor) -> f64 {
    t.abs().max().double_value(&[])
}

#[test]
fn dit_shapes_and_zero_init() {
    let _rng = exclusive();
    tch::manual_seed(0);
    for learn_sigma in [false, true] {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = DitConfig { learn_sigma, ..tiny(4, 1, 20) };
        let dit = Dit::new(&vs.root(), &cfg).unwrap();
        let x = Tensor::randn([3, 20, 4], CPU);
        let k = Tensor::from_slice(&[0i64, 50, 99]);
        let y = Tensor::rand([3, 1], CPU);
        let keep = Tensor::from_slice(&[true, false, true]);
        let out = dit.forward(&x, &k, Some(&y), Some(&keep), false);
        assert_eq!(out.size(), [3, 20, if learn_sigma { 8 } else { 4 }]);
        // adaLN-Zero: a fresh model outputs exactly zero.
        assert_eq!(max_abs(&out), 0.0);
        // Shorter sequences than the horizon work too.
        assert_eq!(dit.forward(&x.narrow(1, 0, 7), &k, None, None, false).size()[1], 7);
    }
    // Variable names follow the struct tree.
    let vs = nn::VarStore::new(Device::Cpu);
    let _dit = Dit::new(&vs.root(), &tiny(4, 1, 20)).unwrap();
    let names: Vec<String> = vs.variables().into_keys().collect();
    for expected in [
        "x_embed.weight",
        "t_embed.fc1.weight",
        "y_embed.weight",
        "y_null",
        "blocks.1.adaln.weight",
        "final_layer.linear.bias",
    ] {
        assert!(names.iter().any(|n| n == expected), "{expected} not in {names:?}");
    }
}

#[test]
fn bad_configs_name_the_field() {
    let vs = nn::VarStore::new(Device::Cpu);
    let err =
        Dit::new(&vs.root(), &DitConfig { heads: 3, ..tiny(4, 0, 8) }).unwrap_err().to_string();
    assert!(err.contains("width") && err.contains("heads = 3"), "{err}");
    let err =
        Dit::new(&vs.root(), &DitConfig { dropout: 1.5, ..tiny(4, 0, 8) }).unwrap_err().to_string();
    assert!(err.contains("dropout"), "{err}");
}

/// Trains `model` on `batch()` for `steps` Adam steps and returns the last loss.
fn train(vs: &nn::VarStore, steps: usize, lr: f64, mut loss: impl FnMut() -> Tensor) -> f64 {
    let mut opt = Adam::new(vs, AdamConfig { lr, ..Default::default() }, |_| lr);
    let mut last = f64::NAN;
    for _ in 0..steps {
        opt.zero_grad();
        let l = loss();
        l.backward();
        opt.step();
        last = l.double_value(&[]);
    }
    last
}

#[test]
fn adaln_gates_open_when_trained() {
    let _rng = exclusive();
    tch::manual_seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let dit = Dit::new(&vs.root(), &tiny(2, 0, 4)).unwrap();
    let schedule = Schedule::cosine(100);
    let x0 = Tensor::randn([64, 4, 2], CPU).tanh();
    train(&vs, 20, 1e-3, || training_loss(&dit, &schedule, &x0, None, 1.0, None, None).total);
    let gates = vs.variables()["blocks.0.adaln.weight"].shallow_clone();
    assert!(max_abs(&gates) > 0.0, "the adaLN weights moved");
    let out =
        dit.forward(&x0, &Tensor::full([64], 10, (Kind::Int64, Device::Cpu)), None, None, false);
    assert!(max_abs(&out) > 1e-4, "the trained model's output is no longer zero");
}

/// An ε-oracle for a known x₀: ε = (x_k − √ᾱ_k x₀) / √(1 − ᾱ_k).
struct Oracle {
    x0: Tensor,
    schedule: Schedule,
}

impl NoiseModel for Oracle {
    fn x_dim(&self) -> i64 {
        self.x0.size()[2]
    }
    fn cond_dim(&self) -> i64 {
        0
    }
    fn learns_sigma(&self) -> bool {
        false
    }
    fn forward(
        &self,
        x: &Tensor,
        k: &Tensor,
        _: Option<&Tensor>,
        _: Option<&Tensor>,
        _: bool,
    ) -> Tensor {
        let k = k.int64_value(&[0]) as usize;
        let abar = self.schedule.alphas_cumprod[k];
        (x - &self.x0 * abar.sqrt()) / (1.0 - abar).sqrt()
    }
}

#[test]
fn a_perfect_oracle_chain_returns_x0() {
    let _rng = exclusive();
    tch::manual_seed(2);
    let schedule = Schedule::cosine(100);
    let x0 = Tensor::rand([5, 6, 3], CPU) * 1.8 - 0.9;
    let oracle = Oracle { x0: x0.shallow_clone(), schedule: schedule.clone() };
    for method in
        [Method::Ddpm, Method::Ddim { steps: 10, eta: 0.0 }, Method::Ddim { steps: 25, eta: 1.0 }]
    {
        let cfg = SamplerConfig { method, ..Default::default() };
        let out = sample(&oracle, &schedule, [5, 6, 3], None, None, &cfg, Device::Cpu);
        assert!(max_abs(&(out - &x0)) < 1e-5, "{method:?}");
    }
}

/// A model of fixed outputs, to check what the sampler does with them.
struct Fixed {
    cond_out: Tensor,
    null_out: Tensor,
}

impl NoiseModel for Fixed {
    fn x_dim(&self) -> i64 {
        self.cond_out.size()[2]
    }
    fn cond_dim(&self) -> i64 {
        1
    }
    fn learns_sigma(&self) -> bool {
        false
    }
    fn forward(
        &self,
        x: &Tensor,
        _: &Tensor,
        _: Option<&Tensor>,
        keep: Option<&Tensor>,
        _: bool,
    ) -> Tensor {
        let b = self.cond_out.size()[0];
        let keep = keep.unwrap().view([-1, 1, 1]).expand_as(x);
        let cond = self.cond_out.repeat([x.size()[0] / b, 1, 1]);
        let null = self.null_out.repeat([x.size()[0] / b, 1, 1]);
        cond.where_self(&keep, &null)
    }
}

#[test]
fn guidance_combines_the_two_predictions_exactly() {
    let _rng = exclusive(); // unseeded, but its draws would shift a seeded test's
    let fixed =
        Fixed { cond_out: Tensor::randn([3, 5, 2], CPU), null_out: Tensor::randn([3, 5, 2], CPU) };
    let x = Tensor::randn([3, 5, 2], CPU);
    let y = Tensor::ones([3, 1], CPU);
    for w in [1.2, 1.8, 0.0] {
        let Prediction { eps, .. } = sampler::predict(&fixed, &x, 10, Some(&y), w);
        let expected = &fixed.null_out + (&fixed.cond_out - &fixed.null_out) * w;
        assert!(max_abs(&(eps - expected)) < 1e-6, "w = {w}");
    }
    // w = 1 uses the conditional prediction alone.
    let Prediction { eps, .. } = sampler::predict(&fixed, &x, 10, Some(&y), 1.0);
    assert_eq!(max_abs(&(eps - &fixed.cond_out)), 0.0);
}

#[test]
fn guided_dit_prediction_matches_separate_passes() {
    let _rng = exclusive();
    tch::manual_seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let dit = Dit::new(&vs.root(), &tiny(3, 1, 8)).unwrap();
    randomize(&vs);
    let (x, y) = (Tensor::randn([4, 8, 3], CPU), Tensor::rand([4, 1], CPU));
    let k = Tensor::full([4], 40, (Kind::Int64, Device::Cpu));
    let cond =
        dit.forward(&x, &k, Some(&y), Some(&Tensor::ones([4], (Kind::Bool, Device::Cpu))), false);
    let null =
        dit.forward(&x, &k, Some(&y), Some(&Tensor::zeros([4], (Kind::Bool, Device::Cpu))), false);
    assert!(max_abs(&(&cond - &null)) > 1e-3, "the condition matters");
    let Prediction { eps, .. } = sampler::predict(&dit, &x, 40, Some(&y), 1.6);
    assert!(max_abs(&(eps - (&null + (&cond - &null) * 1.6))) < 1e-5);
}

/// Overwrites every variable with N(0, 0.3²), so that zero-initialized layers do something.
fn randomize(vs: &nn::VarStore) {
    tch::no_grad(|| {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (_, mut t) in vars {
            t.copy_(&(t.randn_like() * 0.3));
        }
    });
}

/// Records, at every model call, how far the constrained entries of its input are from the
/// constraint.
struct Watch<'a> {
    inner: &'a Dit,
    inpaint: &'a Inpaint,
    worst: RefCell<f64>,
    calls: RefCell<usize>,
}

impl NoiseModel for Watch<'_> {
    fn x_dim(&self) -> i64 {
        self.inner.x_dim()
    }
    fn cond_dim(&self) -> i64 {
        self.inner.cond_dim()
    }
    fn learns_sigma(&self) -> bool {
        self.inner.learns_sigma()
    }
    fn forward(
        &self,
        x: &Tensor,
        k: &Tensor,
        c: Option<&Tensor>,
        keep: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let b = self.inpaint.mask.size()[0];
        let xs = x.narrow(0, 0, b);
        let gap = max_abs(&((&xs - &self.inpaint.values) * &self.inpaint.mask));
        let mut worst = self.worst.borrow_mut();
        *worst = worst.max(gap);
        *self.calls.borrow_mut() += 1;
        self.inner.forward(x, k, c, keep, train)
    }
}

#[test]
fn inpainted_entries_hold_after_every_step() {
    let _rng = exclusive();
    tch::manual_seed(4);
    let vs = nn::VarStore::new(Device::Cpu);
    let dit = Dit::new(&vs.root(), &DitConfig { learn_sigma: true, ..tiny(4, 1, 10) }).unwrap();
    randomize(&vs);
    let schedule = Schedule::cosine(100);
    let history = Tensor::rand([2, 3, 4], CPU) - 0.5;
    let goal = Tensor::rand([2, 4], CPU) - 0.5;
    let inpaint = Inpaint::none([2, 10, 4]).fix_prefix(&history).fix_position(9, &goal);
    let y = Tensor::ones([2, 1], CPU);
    for (method, w, calls) in
        [(Method::Ddpm, 1.5, 100), (Method::Ddim { steps: 10, eta: 0.5 }, 1.0, 10)]
    {
        let watch = Watch {
            inner: &dit,
            inpaint: &inpaint,
            worst: RefCell::new(0.0),
            calls: RefCell::new(0),
        };
        let cfg = SamplerConfig { method, guidance: w, temperature: 0.5, clip_denoised: true };
        let out =
            sample(&watch, &schedule, [2, 10, 4], Some(&y), Some(&inpaint), &cfg, Device::Cpu);
        assert_eq!(*watch.worst.borrow(), 0.0, "{method:?}: a model input broke the constraint");
        assert_eq!(*watch.calls.borrow(), calls);
        assert_eq!(max_abs(&(out.narrow(1, 0, 3) - &history)), 0.0);
        assert_eq!(max_abs(&(out.select(1, 9) - &goal)), 0.0);
    }
}

/// Two tight blobs: N((−0.5, −0.5), 0.05²) and N((0.5, 0.5), 0.05²), equally likely.
fn two_blobs(n: i64) -> Tensor {
    let side = Tensor::randint(2, [n, 1], (Kind::Int64, Device::Cpu)).to_kind(Kind::Float) - 0.5;
    (side.expand([n, 2], false) + Tensor::randn([n, 2], CPU) * 0.05).view([n, 1, 2])
}

/// Shares of `samples` (N, 2) within 0.15 of each blob centre.
fn blob_shares(samples: &Tensor) -> (f64, f64) {
    let share = |c: f64| {
        let d = (samples - c).square().sum_dim_intlist(1, false, Kind::Float).sqrt();
        d.lt(0.15).to_kind(Kind::Float).mean(Kind::Float).double_value(&[])
    };
    (share(-0.5), share(0.5))
}

/// The learning check of the issue, on a 2-D two-blob distribution: ≥ 90 % (DDPM-100) and ≥ 85 %
/// (DDIM-20) of the trained sampler's samples lie within 0.15 of a blob centre (the data: 99 %; a
/// Gaussian fitted to the data: ≈ 4 %, checked below), and each blob gets 35–65 % of them (data: 50 %).
#[test]
fn learns_a_two_mode_distribution() {
    let _rng = exclusive();
    tch::manual_seed(5);
    let vs = nn::VarStore::new(Device::Cpu);
    let dit = Dit::new(
        &vs.root(),
        &DitConfig {
            width: 64,
            depth: 2,
            heads: 1,
            mlp_dim: 128,
            dropout: 0.0,
            ..DitConfig::paper(2, 0, 1)
        },
    )
    .unwrap();
    let schedule = Schedule::cosine(100);
    train(&vs, 1500, 2e-3, || {
        training_loss(&dit, &schedule, &two_blobs(256), None, 1.0, None, None).total
    });

    let data = two_blobs(100_000).view([100_000, 2]);
    let gaussian = Tensor::randn([1000, 2], CPU) * data.std_dim(0, true, true)
        + data.mean_dim(0, true, Kind::Float);
    let (g_lo, g_hi) = blob_shares(&gaussian);
    assert!(g_lo + g_hi < 0.2, "the statistic separates: a Gaussian fit scores {g_lo} + {g_hi}");
    for (method, near) in [(Method::Ddpm, 0.9), (Method::Ddim { steps: 20, eta: 0.0 }, 0.85)] {
        let cfg = SamplerConfig { method, ..Default::default() };
        let samples =
            sample(&dit, &schedule, [1000, 1, 2], None, None, &cfg, Device::Cpu).view([1000, 2]);
        let (lo, hi) = blob_shares(&samples);
        eprintln!("{method:?}: blob shares {lo:.3} / {hi:.3} (Gaussian fit {g_lo:.3} / {g_hi:.3})");
        assert!(
            lo + hi >= near,
            "{method:?}: only {:.1} % of samples near a blob",
            100.0 * (lo + hi)
        );
        assert!((0.35..0.65).contains(&(lo / (lo + hi))), "{method:?}: blob shares {lo} / {hi}");
    }
}

#[test]
fn inverse_dynamics_recovers_a_linear_map() {
    let _rng = exclusive();
    tch::manual_seed(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = InverseDynamicsConfig { state_dim: 4, action_dim: 2, hidden: 128, discrete: false };
    let inv = InverseDynamics::new(&vs.root(), &cfg).unwrap();
    let map = Tensor::randn([8, 2], CPU) * 0.5;
    let data = |n| {
        let (s, s2) = (Tensor::randn([n, 4], CPU), Tensor::randn([n, 4], CPU));
        let a = Tensor::cat(&[&s, &s2], 1).matmul(&map);
        (s, s2, a)
    };
    train(&vs, 1500, 1e-3, || {
        let (s, s2, a) = data(256);
        inv.loss(&s, &s2, &a)
    });
    let (s, s2, a) = data(2000);
    let err = (inv.act(&s, &s2) - &a).square().mean(Kind::Float).double_value(&[]);
    let var = a.var(true).double_value(&[]);
    assert!(err < 0.01 * var, "held-out MSE {err} vs action variance {var}");
}

#[test]
fn temporal_unet_shapes_conditioning_and_learning() {
    use hdmi_workers::models::{TemporalUnet, UnetConfig};
    let _rng = exclusive();
    tch::manual_seed(8);
    for (cond_dim, learn_sigma) in [(0, false), (1, true)] {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = UnetConfig { x_dim: 4, cond_dim, dim: 16, dim_mults: vec![1, 2, 4], learn_sigma };
        let unet = TemporalUnet::new(&vs.root(), &cfg).unwrap();
        assert!(unet.check_horizon(20).is_ok() && unet.check_horizon(18).is_err());
        let x = Tensor::randn([3, 20, 4], CPU);
        let k = Tensor::from_slice(&[0i64, 50, 99]);
        let y = Tensor::rand([3, 1], CPU);
        let keep = Tensor::from_slice(&[true, false, true]);
        let out = unet.forward(
            &x,
            &k,
            (cond_dim > 0).then_some(&y),
            (cond_dim > 0).then_some(&keep),
            false,
        );
        assert_eq!(out.size(), [3, 20, if learn_sigma { 8 } else { 4 }]);
        if cond_dim > 0 {
            // The null condition is the zero embedding: dropping y equals passing no y at all.
            let none = unet.forward(&x, &k, None, None, false);
            let dropped = unet.forward(
                &x,
                &k,
                Some(&y),
                Some(&Tensor::zeros([3], (Kind::Bool, Device::Cpu))),
                false,
            );
            assert_eq!(max_abs(&(none - dropped)), 0.0);
        }
    }
    // It learns: the loss on a fixed batch falls by half in 60 steps.
    let vs = nn::VarStore::new(Device::Cpu);
    let unet = TemporalUnet::new(
        &vs.root(),
        &UnetConfig { x_dim: 2, cond_dim: 0, dim: 16, dim_mults: vec![1, 2], learn_sigma: false },
    )
    .unwrap();
    let schedule = Schedule::cosine(100);
    let x0 = (Tensor::arange(16, CPU) / 8.0 - 1.0).view([1, 16, 1]).repeat([32, 1, 2]);
    let eval = |m: &TemporalUnet| {
        tch::manual_seed(99);
        tch::no_grad(|| {
            training_loss(m, &schedule, &x0, None, 1.0, None, None).total.double_value(&[])
        })
    };
    let before = eval(&unet);
    train(&vs, 60, 3e-3, || training_loss(&unet, &schedule, &x0, None, 1.0, None, None).total);
    let after = eval(&unet);
    assert!(after < 0.5 * before, "loss {before} -> {after}");
}

#[test]
fn discrete_inverse_dynamics_learns_the_move_between_states() {
    let _rng = exclusive();
    tch::manual_seed(9);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = InverseDynamicsConfig { state_dim: 2, action_dim: 4, hidden: 64, discrete: true };
    let inv = InverseDynamics::new(&vs.root(), &cfg).unwrap();
    // Action a moves the state one unit along ±x or ±y.
    let moves = Tensor::from_slice(&[1.0f32, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, -1.0]).view([4, 2]);
    let data = |n| {
        let s = Tensor::randn([n, 2], CPU);
        let a = Tensor::randint(4, [n], (Kind::Int64, Device::Cpu));
        let s2 = &s + moves.index_select(0, &a);
        (s, s2, a)
    };
    train(&vs, 300, 3e-3, || {
        let (s, s2, a) = data(128);
        inv.loss(&s, &s2, &a)
    });
    let (s, s2, a) = data(1000);
    let acc =
        inv.act(&s, &s2).eq_tensor(&a).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    assert!(acc > 0.98, "accuracy {acc}");
}
