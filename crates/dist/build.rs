//! Compiles the c10d shim against the libtorch tch builds with. `csrc/c10d.cpp` (TCPStore,
//! Gloo, the collectives) always; `csrc/nccl.cpp` when the libtorch has CUDA and the CUDA and
//! NCCL headers are installed beside it (the torch wheel's `nvidia/` packages, plus the header
//! wheels `nvidia-cuda-crt` and `nvidia-cuda-cccl`, which `./x` installs). Without them the
//! crate is built without NCCL, says so here, and `Backend::Nccl` is an error at run time.

use std::path::{Path, PathBuf};

fn main() {
    for f in [
        "csrc/c10d.cpp",
        "csrc/nccl.cpp",
        "csrc/group.h",
        "csrc/gloo_decl",
    ] {
        println!("cargo:rerun-if-changed={f}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo::rustc-check-cfg=cfg(dualcot_nccl)");
    let lib = PathBuf::from(
        std::env::var("DEP_TCH_LIBTORCH_LIB")
            .expect("torch-sys reports its libtorch directory (DEP_TCH_LIBTORCH_LIB)"),
    );
    // the tests check that NCCL was built wherever this libtorch has CUDA
    println!("cargo:rustc-env=DUALCOT_LIBTORCH_LIB={}", lib.display());
    let include = lib.join("..").join("include");
    let nvidia = lib.join("..").join("..").join("nvidia");
    let base = || {
        let mut b = cc::Build::new();
        b.cpp(true)
            .include("csrc/gloo_decl")
            .include(&include)
            .include(include.join("torch/csrc/api/include"))
            .flag("-std=c++17")
            .define("_GLIBCXX_USE_CXX11_ABI", "1")
            .define("GLOG_USE_GLOG_EXPORT", None)
            // without these the c10d headers declare no backend
            .define("USE_C10D_GLOO", None)
            .flag("-fPIC")
            .flag("-w");
        b
    };
    base().file("csrc/c10d.cpp").compile("dualcot_c10d");

    match nccl_headers(&lib, &nvidia) {
        Ok(dirs) => {
            let mut b = base();
            b.define("USE_C10D_NCCL", None).file("csrc/nccl.cpp");
            for d in dirs {
                b.include(d);
            }
            b.compile("dualcot_c10d_nccl");
            println!("cargo:rustc-cfg=dualcot_nccl");
            println!("cargo:rustc-link-lib=dylib=torch_cuda");
            println!("cargo:rustc-link-lib=dylib=c10_cuda");
        }
        Err(missing) => println!(
            "cargo:warning=dist: building without NCCL ({missing}); CUDA process groups will be \
             unavailable"
        ),
    }
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}

/// The include directories NCCL's headers need, or what is missing.
fn nccl_headers(lib: &Path, nvidia: &Path) -> Result<Vec<PathBuf>, String> {
    let cuda = nvidia.join("cu13").join("include");
    let needed = [
        (lib.join("libtorch_cuda.so"), "libtorch_cuda.so"),
        (nvidia.join("nccl/include/nccl.h"), "nccl.h"),
        (cuda.join("cuda_runtime_api.h"), "cuda_runtime_api.h"),
        (
            cuda.join("crt/host_config.h"),
            "crt/host_config.h (pip nvidia-cuda-crt)",
        ),
        (
            cuda.join("cccl/nv/target"),
            "nv/target (pip nvidia-cuda-cccl)",
        ),
    ];
    for (path, name) in &needed {
        if !path.exists() {
            return Err(format!("no {name} at {}", path.display()));
        }
    }
    Ok(vec![
        cuda.clone(),
        cuda.join("cccl"),
        nvidia.join("nccl/include"),
    ])
}
