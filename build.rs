//! Adds rpaths to MuJoCo's and libtorch's folders, so the `hdmi` binary and its tests find
//! `libmujoco.so` and `libtorch_cpu.so` without `LD_LIBRARY_PATH`. mujoco-rs and torch-sys only
//! add link search paths. Also records the code version the binary is built from (the git commit
//! and whether tracked files differ from it) for `report.json`: `HDMI_GIT_COMMIT` ("unknown"
//! outside a git checkout) and `HDMI_GIT_DIRTY` ("true" or "false").
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn code_version() {
    // Re-run when HEAD moves, the index changes, or any crate's sources are edited.
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        println!("cargo::rerun-if-changed={dir}/HEAD");
        println!("cargo::rerun-if-changed={dir}/index");
    }
    for dir in ["src", "shared", "sim-actors", "workers", "coordinator", "Cargo.lock"] {
        println!("cargo::rerun-if-changed={dir}");
    }
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    println!("cargo::rustc-env=HDMI_GIT_COMMIT={commit}");
    println!("cargo::rustc-env=HDMI_GIT_DIRTY={dirty}");
}

fn main() {
    code_version();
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
