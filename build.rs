//! Links the binary, tests and benches against the MuJoCo library that `scripts/setup.sh` fetched, with an rpath
//! so that nothing needs LD_LIBRARY_PATH at run time.
use std::path::PathBuf;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let lib_dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root.join(".mujoco/lib"));
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!(
        "cargo::rerun-if-changed={}",
        lib_dir.join("libmujoco.so").display()
    );
    if !lib_dir.join("libmujoco.so").exists() {
        panic!(
            "MuJoCo 3.17.0 is missing from {}: run `scripts/setup.sh` (it fetches the PyPI wheel) and build again",
            lib_dir.display()
        );
    }
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    println!(
        "cargo::rustc-env=FBM_DEFAULT_MUJOCO_DIR={}",
        lib_dir.parent().unwrap().display()
    );
}
