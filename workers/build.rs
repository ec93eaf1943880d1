//! Adds an rpath to libtorch's `lib/` folder (from `LIBTORCH`, which `ops/setup.sh` provides), so
//! this crate's test and bench binaries find `libtorch_cpu.so` without `LD_LIBRARY_PATH`.
//! With `HDMI_CUDA=1` (a CUDA libtorch), it also links `libtorch_cuda.so` explicitly: the linker's
//! `--as-needed` would drop it and `tch::Cuda::is_available()` would be false (tch-rs issue #980).
//! The integration tests also get an rpath to MuJoCo's folder: SAC's learning test steps the
//! locomotion envs in process (the library itself never links MuJoCo).
fn main() {
    println!("cargo::rerun-if-env-changed=LIBTORCH");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg-tests=-Wl,-rpath,{dir}");
    }
    println!("cargo::rerun-if-env-changed=HDMI_CUDA");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
    if std::env::var("HDMI_CUDA").is_ok_and(|v| v == "1") {
        println!("cargo::rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
