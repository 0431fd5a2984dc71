//! Links libtorch's CUDA backend into `dualcot` and the cli's test binaries whenever the libtorch
//! we build against ships one, and records where that libtorch lives.
//!
//! torch-sys asks for `-ltorch_cuda -ltorch`, but the linker's `--as-needed` drops both: no symbol
//! of theirs is referenced, and libtorch registers its CUDA backend from `libtorch_cuda.so`'s
//! static initialisers. Without them `tch::Cuda::is_available()` is false on every GPU machine.
//! Naming them again between `--no-as-needed` / `--as-needed` keeps them in the NEEDED entries.
//! The RUNPATH (searched after `LD_LIBRARY_PATH`, so a user's own torch 2.11 still wins) lets the
//! binary start without any environment.

use std::path::Path;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // torch-sys (links = "tch") exports its libtorch directory to direct dependents.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report its libtorch directory; the CUDA backend is not linked explicitly");
        println!("cargo:rustc-env=DUALCOT_BUILD_LIBTORCH_LIB=");
        return;
    };
    println!("cargo:rustc-env=DUALCOT_BUILD_LIBTORCH_LIB={lib}");
    println!("cargo:rustc-link-arg=-Wl,-rpath={lib}");
    if Path::new(&lib).join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-ltorch");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
