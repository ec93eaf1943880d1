//! Adds an rpath to MuJoCo's folder, so this crate's test and bench binaries find `libmujoco.so`
//! without `LD_LIBRARY_PATH`. mujoco-rs itself only adds a link search path.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
