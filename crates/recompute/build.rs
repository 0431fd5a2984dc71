//! Compiles `csrc/checkpoint.cpp` against the libtorch tch builds with (its headers ship in the
//! same torch distribution, next to the libraries).

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=csrc/checkpoint.cpp");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let lib = PathBuf::from(
        std::env::var("DEP_TCH_LIBTORCH_LIB")
            .expect("torch-sys reports its libtorch directory (DEP_TCH_LIBTORCH_LIB)"),
    );
    let include = lib.join("..").join("include");
    cc::Build::new()
        .cpp(true)
        .file("csrc/checkpoint.cpp")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .define("GLOG_USE_GLOG_EXPORT", None)
        .flag("-fPIC")
        .flag("-w")
        .compile("dualcot_recompute");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}
