//! Embeds the libtorch rpath that descrl-model found (see model/rpath-build.rs).
include!("../model/rpath-build.rs");
