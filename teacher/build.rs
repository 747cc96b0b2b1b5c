//! Embeds the libtorch rpath that descrl-model found (see model/build.rs).
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_DESCRL_MODEL_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_DESCRL_MODEL_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
