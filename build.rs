//! Adds rpaths to MuJoCo's and libtorch's folders, so the `hdmi` binary and its tests find
//! `libmujoco.so` and `libtorch_cpu.so` without `LD_LIBRARY_PATH`. mujoco-rs and torch-sys only
//! add link search paths.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
    // A CUDA libtorch: keep libtorch_cuda.so linked (see workers/build.rs).
    println!("cargo::rerun-if-env-changed=HDMI_CUDA");
    if std::env::var("HDMI_CUDA").is_ok_and(|v| v == "1") {
        println!("cargo::rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
