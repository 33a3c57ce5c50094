include!("../build-support/link_libtorch.rs");

fn main() {
    link_libtorch();
    compile_aten_ext();
    compile_cuda_parts();
}

/// Compiles `csrc/aten_ext.cpp` (the ATen functions tch does not bind: fused AdamW,
/// `_foreach_*`, allocator counters) and `csrc/profiler.cpp` (operator and kernel counts)
/// against the same libtorch headers torch-sys compiles its own C++ with.
fn compile_aten_ext() {
    println!("cargo:rerun-if-changed=csrc/aten_ext.cpp");
    let lib_dir = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .expect("torch-sys exports the libtorch lib folder as DEP_TCH_LIBTORCH_LIB");
    let root = std::path::Path::new(&lib_dir)
        .parent()
        .expect("the libtorch lib folder has a parent")
        .to_path_buf();
    against_libtorch(&root)
        .file("csrc/aten_ext.cpp")
        .compile("sgwam_aten_ext");
    // Its own unit: the profiler's headers are heavy, and it changes on its own.
    println!("cargo:rerun-if-changed=csrc/profiler.cpp");
    against_libtorch(&root)
        .file("csrc/profiler.cpp")
        .compile("sgwam_profiler");
}

/// A C++ build against the libtorch under `root` with the flags torch-sys compiles its own
/// C++ with.
fn against_libtorch(root: &std::path::Path) -> cc::Build {
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag("-D_GLIBCXX_USE_CXX11_ABI=1")
        .flag("-DGLOG_USE_GLOG_EXPORT");
    build
}

/// The CUDA runtime's headers, where libtorch (its lib folder `lib`) has CUDA and they are
/// found whole: the torch wheel's `nvidia` packages with `nvidia-cuda-crt`, which
/// scripts/requirements.txt pins, or `CUDA_HOME`.
fn cuda_include(lib: &std::path::Path) -> Option<std::path::PathBuf> {
    if !lib.join("libtorch_cuda.so").exists() {
        return None;
    }
    let root = lib.parent()?;
    // `.venv/torch` links to the torch package; the CUDA headers sit beside it.
    let package = std::fs::canonicalize(root).unwrap_or_else(|_| root.to_path_buf());
    let site_packages = package.parent().map(std::path::Path::to_path_buf);
    let candidates = site_packages
        .iter()
        .flat_map(|dir| {
            ["nvidia/cu13/include", "nvidia/cuda_runtime/include"].map(|sub| dir.join(sub))
        })
        .chain(
            std::env::var("CUDA_HOME")
                .ok()
                .map(|home| std::path::Path::new(&home).join("include")),
        );
    let found = candidates.into_iter().find(|dir| {
        dir.join("cuda_runtime_api.h").exists() && dir.join("crt/host_config.h").exists()
    });
    if found.is_none() {
        println!(
            "cargo:warning=libtorch has CUDA but no CUDA headers were found: no CUDA graphs or delta-rule kernels"
        );
    }
    found
}

/// Compiles `csrc/cuda_graph.cpp` (CUDA graphs) where [`cuda_include`] finds the headers,
/// and sets `cfg(sgwam_cuda)`; elsewhere the Rust side reports that the build has no CUDA.
/// `csrc/delta_rule.cpp` is compiled either way: its CUDA kernels only with the headers.
fn compile_cuda_parts() {
    println!("cargo:rerun-if-changed=csrc/cuda_graph.cpp");
    println!("cargo:rerun-if-changed=csrc/delta_rule.cpp");
    println!("cargo:rerun-if-env-changed=CUDA_HOME");
    println!("cargo::rustc-check-cfg=cfg(sgwam_cuda)");
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    let lib = std::path::Path::new(&lib_dir);
    let root = lib.parent().expect("the libtorch lib folder has a parent");
    let cuda = cuda_include(lib);
    let mut delta_rule = against_libtorch(root);
    if let Some(include) = &cuda {
        delta_rule.include(include).define("SGWAM_CUDA", None);
    }
    delta_rule
        .file("csrc/delta_rule.cpp")
        .compile("sgwam_delta_rule");
    let Some(include) = cuda else {
        return;
    };
    against_libtorch(root)
        .include(include)
        .file("csrc/cuda_graph.cpp")
        .compile("sgwam_cuda_graph");
    println!("cargo:rustc-link-lib=dylib=torch_cuda");
    println!("cargo:rustc-link-lib=dylib=c10_cuda");
    println!("cargo:rustc-cfg=sgwam_cuda");
}
