//! Adds an rpath to libtorch's `lib/` folder (from `LIBTORCH`, which `ops/setup.sh` provides), so
//! this crate's test and bench binaries find `libtorch_cpu.so` without `LD_LIBRARY_PATH`.
fn main() {
    println!("cargo::rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
}
