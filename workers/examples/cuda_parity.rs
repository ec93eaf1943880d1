//! The GPU check of the diffusion core (`ops/gpu-check.sh` runs it on a machine with a GPU): the DiT
//! and the U-Net give the same outputs on CUDA as on CPU (to 1e-4), a short training run on CUDA
//! lowers the loss, and DDPM and DDIM sampling run on CUDA with inpainting held. Exits non-zero,
//! saying why, when any check fails or no CUDA device is usable.

use hdmi_workers::diffusion::{
    Inpaint, Method, NoiseModel, SamplerConfig, Schedule, sample, training_loss,
};
use hdmi_workers::models::{Dit, DitConfig, TemporalUnet, UnetConfig};
use hdmi_workers::optim::{Adam, AdamConfig};
use tch::{Device, Kind, Tensor, nn};

fn max_abs(t: &Tensor) -> f64 {
    t.abs().max().to_device(Device::Cpu).double_value(&[])
}

fn check(ok: bool, what: &str) -> Result<(), String> {
    if ok { Ok(()) } else { Err(what.to_owned()) }
}

fn parity(
    name: &str,
    cpu: &dyn NoiseModel,
    gpu: &dyn NoiseModel,
    gpu_device: Device,
) -> Result<(), String> {
    let x = Tensor::randn([4, 16, 4], (Kind::Float, Device::Cpu));
    let k = Tensor::from_slice(&[0i64, 10, 50, 99]);
    let y = Tensor::rand([4, 1], (Kind::Float, Device::Cpu));
    let keep = Tensor::from_slice(&[true, false, true, false]);
    let a = cpu.forward(&x, &k, Some(&y), Some(&keep), false);
    let b = gpu.forward(
        &x.to_device(gpu_device),
        &k.to_device(gpu_device),
        Some(&y.to_device(gpu_device)),
        Some(&keep.to_device(gpu_device)),
        false,
    );
    let err = max_abs(&(a - b.to_device(Device::Cpu)));
    println!("{name}: max |cpu - cuda| = {err:.3e}");
    check(err < 1e-4, &format!("{name} differs between CPU and CUDA by {err}"))
}

fn main() -> Result<(), String> {
    let device = hdmi_workers::open_device("cuda").map_err(|e| e.to_string())?;
    tch::manual_seed(0);
    let randomize = |vs: &nn::VarStore| {
        tch::no_grad(|| {
            for (_, mut t) in vs.variables() {
                t.copy_(&(t.randn_like() * 0.1));
            }
        })
    };
    let dit_cfg = DitConfig { learn_sigma: true, ..DitConfig::paper(4, 1, 16) };
    let (mut cpu_vs, mut gpu_vs) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(device));
    let (dit_cpu, dit_gpu) = (
        Dit::new(&cpu_vs.root(), &dit_cfg).map_err(|e| e.to_string())?,
        Dit::new(&gpu_vs.root(), &dit_cfg).map_err(|e| e.to_string())?,
    );
    randomize(&cpu_vs);
    gpu_vs.copy(&cpu_vs).map_err(|e| e.to_string())?;
    parity("DiT", &dit_cpu, &dit_gpu, device)?;
    let unet_cfg = UnetConfig { cond_dim: 1, ..UnetConfig::diffuser(4, 1) };
    cpu_vs = nn::VarStore::new(Device::Cpu);
    gpu_vs = nn::VarStore::new(device);
    let (u_cpu, u_gpu) = (
        TemporalUnet::new(&cpu_vs.root(), &unet_cfg).map_err(|e| e.to_string())?,
        TemporalUnet::new(&gpu_vs.root(), &unet_cfg).map_err(|e| e.to_string())?,
    );
    randomize(&cpu_vs);
    gpu_vs.copy(&cpu_vs).map_err(|e| e.to_string())?;
    parity("U-Net", &u_cpu, &u_gpu, device)?;

    let vs = nn::VarStore::new(device);
    let dit = Dit::new(&vs.root(), &DitConfig::paper(4, 1, 20)).map_err(|e| e.to_string())?;
    let schedule = Schedule::cosine(100);
    let mut opt = Adam::new(&vs, AdamConfig { lr: 1e-3, ..Default::default() }, |_| 1e-3);
    let x0 = (Tensor::rand([64, 20, 4], (Kind::Float, device)) * 2.0 - 1.0)
        .cumsum(1, Kind::Float)
        .tanh();
    let y = Tensor::rand([64, 1], (Kind::Float, device));
    let mut losses = Vec::new();
    for _ in 0..200 {
        opt.zero_grad();
        let l = training_loss(&dit, &schedule, &x0, Some(&y), 0.25, None, None).total;
        l.backward();
        opt.step();
        losses.push(l.to_device(Device::Cpu).double_value(&[]));
    }
    let (head, tail) =
        (losses[..20].iter().sum::<f64>() / 20.0, losses[180..].iter().sum::<f64>() / 20.0);
    println!("CUDA training: loss {head:.4} -> {tail:.4}");
    check(tail < head && tail.is_finite(), "training on CUDA did not lower the loss")?;

    let start = Tensor::zeros([8, 4], (Kind::Float, device));
    let inpaint = Inpaint::none([8, 20, 4]).to_device(device).fix_position(0, &start);
    for method in [Method::Ddpm, Method::Ddim { steps: 10, eta: 0.0 }] {
        let cfg = SamplerConfig { method, guidance: 1.4, temperature: 0.5, clip_denoised: true };
        let out = sample(
            &dit,
            &schedule,
            [8, 20, 4],
            Some(&y.narrow(0, 0, 8)),
            Some(&inpaint),
            &cfg,
            device,
        );
        check(out.device() == device, "samples left the GPU")?;
        let held = max_abs(&out.select(1, 0));
        println!("CUDA {method:?}: sampled {:?}, inpainted start off by {held}", out.size());
        check(held == 0.0, "inpainting did not hold on CUDA")?;
    }
    println!("all CUDA checks passed");
    Ok(())
}
