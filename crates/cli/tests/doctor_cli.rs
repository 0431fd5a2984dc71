//! The `dualcot` binary links libtorch's CUDA backend whenever the libtorch it was built against
//! ships one (the PyPI torch 2.11 wheel does): `libtorch_cuda.so` is among its NEEDED entries,
//! the RUNPATH names the build's libtorch so it starts without `LD_LIBRARY_PATH`, and
//! `dualcot doctor` — which reads the running process, not the build — sees it loaded.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

const BUILD_LIB: &str = env!("DUALCOT_BUILD_LIBTORCH_LIB");

/// `readelf -d` of the binary: (NEEDED libraries, RUNPATH entries).
fn dynamic_section(binary: &Path) -> (Vec<String>, Vec<String>) {
    let out = Command::new("readelf")
        .arg("-d")
        .arg(binary)
        .output()
        .expect("readelf (binutils, installed with the C++ toolchain that builds torch-sys)");
    assert!(out.status.success(), "readelf -d failed");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let bracketed = |tag: &str| -> Vec<String> {
        text.lines()
            .filter(|l| l.contains(tag))
            .filter_map(|l| Some(l.split_once('[')?.1.split_once(']')?.0.to_owned()))
            .collect()
    };
    let runpath = bracketed("(RUNPATH)")
        .iter()
        .flat_map(|r| r.split(':').map(str::to_owned).collect::<Vec<_>>())
        .collect();
    (bracketed("(NEEDED)"), runpath)
}

fn canonical(p: &Path) -> PathBuf {
    p.canonicalize()
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn the_binary_links_the_cuda_backend_its_libtorch_ships() {
    assert!(
        !BUILD_LIB.is_empty(),
        "the build script did not learn torch-sys's libtorch directory"
    );
    let lib = Path::new(BUILD_LIB);
    let binary = Path::new(env!("CARGO_BIN_EXE_dualcot"));
    let (needed, runpath) = dynamic_section(binary);
    let ships_cuda = lib.join("libtorch_cuda.so").exists();
    println!(
        "libtorch {} (CUDA backend shipped: {ships_cuda}); NEEDED {needed:?}; RUNPATH {runpath:?}",
        lib.display()
    );
    assert!(
        runpath.iter().any(|r| Path::new(r) == lib),
        "RUNPATH {runpath:?} lacks {}",
        lib.display()
    );
    for want in ["libtorch_cpu.so", "libc10.so"] {
        assert!(needed.iter().any(|n| n == want), "NEEDED lacks {want}");
    }
    if ships_cuda {
        for want in ["libtorch_cuda.so", "libtorch.so"] {
            assert!(
                needed.iter().any(|n| n == want),
                "{} ships {want} but the binary's NEEDED entries lack it: {needed:?}",
                lib.display()
            );
        }
    }

    // no LD_LIBRARY_PATH: the RUNPATH finds the build's libtorch
    let out = common::dualcot()
        .args(["doctor", "--json"])
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "dualcot doctor without LD_LIBRARY_PATH failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{report:#}");
    let loaded = report["libtorch_dir"].as_str().expect("libtorch_dir");
    assert_eq!(canonical(Path::new(loaded)), canonical(lib));
    assert_eq!(report["cuda_backend_linked"], ships_cuda);
    assert_eq!(
        report["libtorch_version"]
            .as_str()
            .map(|v| v.starts_with("2.11.0")),
        Some(true)
    );
    if ships_cuda {
        assert!(report["cuda_runtime"].is_string(), "{report}");
    }
    let devices = report["cuda_devices"].as_array().unwrap().len();
    assert_eq!(report["cuda_available"], devices > 0);
}
