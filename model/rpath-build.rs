// The build script of every crate whose binaries link libtorch through descrl-model
// (each crate's build.rs includes this file): embeds the rpath that descrl-model's
// build script found (DEP_DESCRL_MODEL_LIBTORCH_LIB, see model/build.rs), so the
// binaries and test executables find libtorch without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_DESCRL_MODEL_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_DESCRL_MODEL_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
