//! `dualcot doctor`: what a user checks first on a new machine — which libtorch this process
//! loaded (and whether it is the one the binary was built against), whether libtorch's CUDA
//! backend is linked, the CUDA devices it sees, and the cuDNN / NCCL / CUDA runtime versions of
//! the libraries actually loaded. Everything is read from the running process (`/proc/self/maps`,
//! the libraries' own version functions), not from what the build assumed.

use anyhow::Result;
use serde::Serialize;
use std::ffi::{c_char, c_int, CStr, CString};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct DoctorArgs {
    /// Print the report as JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Report {
    dualcot: &'static str,
    /// Directory of the `libtorch_cpu.so` this process loaded.
    libtorch_dir: Option<PathBuf>,
    /// torch's version as its `version.py` (pip) or `build-version` (libtorch zip) says.
    libtorch_version: Option<String>,
    /// The CUDA version libtorch was built for (`version.py`'s `cuda`), when it says.
    libtorch_cuda_build: Option<String>,
    /// The libtorch directory the binary was linked against (its RUNPATH).
    built_against: String,
    /// `libtorch_cuda.so` is loaded into this process, so the CUDA backend is registered.
    cuda_backend_linked: bool,
    cuda_available: bool,
    cuda_devices: Vec<CudaDevice>,
    cuda_runtime: Option<String>,
    cuda_driver: Option<String>,
    cudnn: Option<String>,
    cudnn_available: bool,
    nccl: Option<String>,
    /// The c10d backends this build has for `torchrun` / `srun` ranks.
    process_groups: Vec<&'static str>,
    /// This process's rank from its launcher's environment, or why none could be read.
    launch: String,
    intra_op_threads: i32,
}

#[derive(Serialize)]
struct CudaDevice {
    index: i64,
    name: Option<String>,
    memory_gib: Option<f64>,
}

pub fn run(args: &DoctorArgs) -> Result<()> {
    let report = collect();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_text(&report);
    }
    Ok(())
}

fn collect() -> Report {
    // Initialises the CUDA backend (if linked) before the libraries are inspected.
    let device_count = tch::Cuda::device_count();
    let libtorch_dir =
        loaded_library("libtorch_cpu.so").and_then(|p| p.parent().map(Path::to_path_buf));
    let (libtorch_version, libtorch_cuda_build) = libtorch_dir
        .as_deref()
        .map(torch_version)
        .unwrap_or((None, None));
    let cudart = loaded_library("libcudart.so");
    Report {
        dualcot: env!("CARGO_PKG_VERSION"),
        libtorch_dir,
        libtorch_version,
        libtorch_cuda_build,
        built_against: env!("DUALCOT_BUILD_LIBTORCH_LIB").to_string(),
        cuda_backend_linked: loaded_library("libtorch_cuda.so").is_some(),
        cuda_available: tch::Cuda::is_available(),
        cuda_devices: (0..device_count.max(0)).map(cuda_device).collect(),
        cuda_runtime: cudart
            .as_deref()
            .and_then(|lib| int_out(lib, "cudaRuntimeGetVersion"))
            .map(cuda_version),
        cuda_driver: cudart
            .as_deref()
            .and_then(|lib| int_out(lib, "cudaDriverGetVersion"))
            .filter(|&v| v > 0)
            .map(cuda_version),
        cudnn: loaded_library("libcudnn.so").and_then(|lib| cudnn_version(&lib)),
        cudnn_available: tch::Cuda::cudnn_is_available(),
        nccl: loaded_library("libnccl.so")
            .and_then(|lib| int_out(&lib, "ncclGetVersion"))
            .map(nccl_version),
        process_groups: if dist::nccl_built() {
            vec!["gloo", "nccl"]
        } else {
            vec!["gloo"]
        },
        launch: match dist::Launch::from_env() {
            Ok(None) => "a single process (no torchrun / SLURM environment)".into(),
            Ok(Some(l)) => format!(
                "rank {} of {} ({:?}), local rank {} of {}, store {}:{}",
                l.rank,
                l.world,
                l.launcher,
                l.local_rank,
                l.local_world,
                l.master_addr,
                l.master_port
            ),
            Err(e) => format!("unreadable: {e}"),
        },
        intra_op_threads: tch::get_num_threads(),
    }
}

fn print_text(r: &Report) {
    let or_none = |v: &Option<String>, none: &str| v.clone().unwrap_or_else(|| none.to_string());
    println!("dualcot {}", r.dualcot);
    match &r.libtorch_dir {
        Some(dir) => println!(
            "libtorch         {} ({})",
            or_none(&r.libtorch_version, "version unknown"),
            dir.display()
        ),
        None => println!("libtorch         not found among the loaded libraries"),
    }
    let same = r
        .libtorch_dir
        .as_deref()
        .is_some_and(|d| same_dir(d, Path::new(&r.built_against)));
    println!(
        "built against    {}{}",
        r.built_against,
        if same {
            ""
        } else {
            " (another libtorch is loaded: LD_LIBRARY_PATH?)"
        }
    );
    println!(
        "CUDA backend     {}",
        if r.cuda_backend_linked {
            format!(
                "linked (libtorch_cuda.so loaded; built for CUDA {})",
                or_none(&r.libtorch_cuda_build, "?")
            )
        } else {
            "not linked (CPU-only libtorch, or libtorch_cuda.so dropped at link time)".to_string()
        }
    );
    println!(
        "CUDA devices     {}",
        if r.cuda_devices.is_empty() {
            "0".to_string()
        } else {
            r.cuda_devices.len().to_string()
        }
    );
    for d in &r.cuda_devices {
        let memory = d
            .memory_gib
            .map(|g| format!(", {g:.1} GiB"))
            .unwrap_or_default();
        println!(
            "  cuda:{}        {}{memory}",
            d.index,
            d.name.as_deref().unwrap_or("(name unknown)")
        );
    }
    println!(
        "CUDA runtime     {}",
        or_none(&r.cuda_runtime, "not loaded")
    );
    println!("CUDA driver      {}", or_none(&r.cuda_driver, "none"));
    println!(
        "cuDNN            {}{}",
        or_none(&r.cudnn, "not loaded"),
        if r.cudnn_available { " (usable)" } else { "" }
    );
    println!("NCCL             {}", or_none(&r.nccl, "not loaded"));
    println!("process groups   {}", r.process_groups.join(", "));
    println!("launched as      {}", r.launch);
    println!("intra-op threads {}", r.intra_op_threads);
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Path of the first library mapped into this process whose file name starts with `prefix`.
fn loaded_library(prefix: &str) -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .map(PathBuf::from)
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix))
        })
}

/// `(__version__, cuda)` from torch's `version.py` beside a pip install's `lib/`, or the
/// `build-version` file of a libtorch zip.
fn torch_version(lib_dir: &Path) -> (Option<String>, Option<String>) {
    let root = lib_dir.parent().unwrap_or(lib_dir);
    if let Ok(text) = std::fs::read_to_string(root.join("version.py")) {
        let field = |name: &str| {
            text.lines().find_map(|l| {
                // `__version__ = '2.11.0+cu130'`, `cuda: Optional[str] = '13.0'`
                let (key, value) = l.split_once('=')?;
                let key = key.split(':').next().unwrap_or(key).trim();
                (key == name).then(|| value.trim().trim_matches(['\'', '"']).to_string())
            })
        };
        let cuda = field("cuda").filter(|c| c != "None");
        return (field("__version__"), cuda);
    }
    let zip = std::fs::read_to_string(root.join("build-version")).ok();
    (zip.map(|v| v.trim().to_string()), None)
}

/// A function of a library already loaded into this process (never loads one).
fn symbol(lib: &Path, name: &str) -> Option<*mut libc::c_void> {
    let path = CString::new(lib.as_os_str().as_encoded_bytes()).ok()?;
    let name = CString::new(name).ok()?;
    // SAFETY: RTLD_NOLOAD only returns a handle to a library that is already loaded (its
    // initialisers have run); the handle is released again, the library stays loaded.
    unsafe {
        let handle = libc::dlopen(path.as_ptr(), libc::RTLD_NOLOAD | libc::RTLD_LAZY);
        if handle.is_null() {
            return None;
        }
        let f = libc::dlsym(handle, name.as_ptr());
        libc::dlclose(handle);
        (!f.is_null()).then_some(f)
    }
}

/// Calls `int f(int *out)` (the CUDA runtime's and NCCL's version getters; 0 = success).
fn int_out(lib: &Path, name: &str) -> Option<i32> {
    let f = symbol(lib, name)?;
    let mut out: c_int = 0;
    // SAFETY: `name` is one of the documented `int (int *)` version functions of that library.
    let status = unsafe {
        let f: extern "C" fn(*mut c_int) -> c_int = std::mem::transmute(f);
        f(&mut out)
    };
    (status == 0).then_some(out)
}

/// CUDA's `1000·major + 10·minor`.
fn cuda_version(v: i32) -> String {
    format!("{}.{}", v / 1000, (v % 1000) / 10)
}

/// NCCL ≥ 2.9's `10000·major + 100·minor + patch`.
fn nccl_version(v: i32) -> String {
    format!("{}.{}.{}", v / 10000, (v % 10000) / 100, v % 100)
}

fn cudnn_version(lib: &Path) -> Option<String> {
    let f = symbol(lib, "cudnnGetVersion")?;
    // SAFETY: `size_t cudnnGetVersion(void)`, callable without a device.
    let v = unsafe {
        let f: extern "C" fn() -> usize = std::mem::transmute(f);
        f()
    };
    // cuDNN 9 encodes 10000·major + 100·minor + patch, cuDNN 8 1000·major + 100·minor + patch.
    let major_unit = if v >= 90000 { 10000 } else { 1000 };
    Some(format!(
        "{}.{}.{}",
        v / major_unit,
        (v % major_unit) / 100,
        v % 100
    ))
}

/// Name and memory of one device from the CUDA driver (already loaded by libtorch's init).
fn cuda_device(index: i64) -> CudaDevice {
    let driver = loaded_library("libcuda.so");
    let name = driver.as_deref().and_then(|lib| {
        let f = symbol(lib, "cuDeviceGetName")?;
        let mut buf = [0 as c_char; 256];
        // SAFETY: `CUresult cuDeviceGetName(char *name, int len, CUdevice dev)`; the driver was
        // initialised by libtorch, which counted this device.
        let status = unsafe {
            let f: extern "C" fn(*mut c_char, c_int, c_int) -> c_int = std::mem::transmute(f);
            f(buf.as_mut_ptr(), buf.len() as c_int, index as c_int)
        };
        // SAFETY: the driver wrote a NUL-terminated string into `buf`.
        (status == 0).then(|| {
            unsafe { CStr::from_ptr(buf.as_ptr()) }
                .to_string_lossy()
                .into_owned()
        })
    });
    let memory_gib = driver.as_deref().and_then(|lib| {
        let f = symbol(lib, "cuDeviceTotalMem_v2")?;
        let mut bytes: usize = 0;
        // SAFETY: `CUresult cuDeviceTotalMem_v2(size_t *bytes, CUdevice dev)`.
        let status = unsafe {
            let f: extern "C" fn(*mut usize, c_int) -> c_int = std::mem::transmute(f);
            f(&mut bytes, index as c_int)
        };
        (status == 0).then(|| bytes as f64 / (1u64 << 30) as f64)
    });
    CudaDevice {
        index,
        name,
        memory_gib,
    }
}
