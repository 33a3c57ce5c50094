include!("../build-support/link_libtorch.rs");

fn main() {
    link_libtorch();
    compile_aten_ext();
}

/// Compiles `csrc/aten_ext.cpp` (the ATen functions tch does not bind: fused AdamW,
/// `_foreach_*`, allocator counters) against the same libtorch headers torch-sys compiles its own C++ with.
fn compile_aten_ext() {
    println!("cargo:rerun-if-changed=csrc/aten_ext.cpp");
    let lib_dir = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .expect("torch-sys exports the libtorch lib folder as DEP_TCH_LIBTORCH_LIB");
    let root = std::path::Path::new(&lib_dir)
        .parent()
        .expect("the libtorch lib folder has a parent")
        .to_path_buf();
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag("-D_GLIBCXX_USE_CXX11_ABI=1")
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .file("csrc/aten_ext.cpp")
        .compile("sgwam_aten_ext");
}
