//! The compute device as a config value: `cpu`, `cuda` (= `cuda:0`) or `cuda:N`.
//!
//! With the `cuda` feature this module also names a symbol of libtorch_cuda, which
//! keeps the library in every binary that links descrl-model, so CUDA is visible in
//! the actor, learner and teacher too (a link argument would reach only this crate's
//! own binaries).

use serde::{Deserialize, Serialize};
use tch::Device;

use crate::{ModelError, Result};

/// Where the networks run, as written in configs.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    #[default]
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<DeviceSpec> {
        let bad = |problem: &str| ModelError::Device {
            device: s.to_string(),
            problem: problem.to_string(),
        };
        match s.trim() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                Some(n) => n
                    .parse()
                    .map(DeviceSpec::Cuda)
                    .map_err(|_| bad("allowed are cpu, cuda, cuda:N with N a GPU index")),
                None => Err(bad("allowed are cpu, cuda, cuda:N with N a GPU index")),
            },
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = ModelError;
    fn try_from(s: String) -> Result<DeviceSpec> {
        s.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// The tch device, after checking that it exists on this machine.
    pub fn resolve(&self) -> Result<Device> {
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => {
                let count = cuda_device_count();
                if *n >= count {
                    return Err(ModelError::Device {
                        device: self.to_string(),
                        problem: format!(
                            "{count} CUDA device(s) visible{}",
                            if cfg!(feature = "cuda") {
                                ""
                            } else {
                                "; descrl-model was built without the `cuda` feature"
                            }
                        ),
                    });
                }
                Ok(Device::Cuda(*n))
            }
        }
    }
}

/// CUDA devices libtorch sees (0 without the `cuda` feature or without a GPU).
pub fn cuda_device_count() -> usize {
    #[cfg(feature = "cuda")]
    cuda_link::keep();
    usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
}

/// Makes freed tensor memory stay in the process. libtorch's CPU tensors come from
/// glibc's `malloc`, which serves a block above its mmap threshold (128 KiB at first)
/// with a fresh `mmap` and unmaps it again on free; a training step allocates and frees
/// tens of MB of activations, so every step page-faulted and zeroed them anew (22 % of
/// the tiny network's update, `descrl-learner bench`). This raises the threshold to
/// glibc's largest (32 MiB) and turns off trimming the heap's top, so the next step
/// reuses the memory the last one freed, and keeps the threads to two malloc arenas
/// (each arena keeps what it freed: with one per thread a main-job learner peaked at
/// 1.7–2.1 GB, with two at 1.4 GB, at the same speed). Process-wide; call once at start,
/// before other threads allocate. Returns whether glibc took the settings (false
/// elsewhere: other allocators are left alone).
pub fn keep_freed_tensor_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MAX_MMAP_THRESHOLD: libc::c_int = 32 << 20;
        // SAFETY: mallopt only sets allocator parameters; it is safe to call at any
        // time, also with other threads allocating.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MAX_MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
                && libc::mallopt(libc::M_ARENA_MAX, 2) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// The environment variable that caps the instruction set of oneDNN, libtorch's
/// kernel library for CPU convolutions.
pub const ONEDNN_ISA_VAR: &str = "ONEDNN_MAX_CPU_ISA";

/// Caps oneDNN at AVX2 unless the user chose a cap (`ONEDNN_MAX_CPU_ISA` or the older
/// `DNNL_MAX_CPU_ISA`). On an AVX-512 machine the learner's updates crashed in
/// libtorch 2.15's oneDNN: the heap corrupted inside its AVX-512 kernel for the
/// weight gradient of 1×1 convolutions (`jit_avx512_common_1x1_convolution_bwd_weights_t`:
/// glibc aborting with "double free or corruption" or "corrupted size vs. prev_size",
/// or a segfault in that function), every time in the end-to-end test of late labels,
/// and never with the cap (the same binaries). oneDNN reads the cap once, at its first
/// kernel, so this runs at the start of `main`, before any tensor work and before
/// other threads start. Returns the cap in force.
pub fn cap_onednn_isa() -> String {
    for var in [ONEDNN_ISA_VAR, "DNNL_MAX_CPU_ISA"] {
        if let Ok(v) = std::env::var(var) {
            return v;
        }
    }
    std::env::set_var(ONEDNN_ISA_VAR, "AVX2");
    "AVX2".to_string()
}

/// Hands the free memory of every malloc arena back to the system (`malloc_trim`).
/// With [`keep_freed_tensor_memory`] nothing is given back by itself, so the memory a
/// process's threads once needed at the same time stays resident; the learner calls
/// this after its checkpoints and evaluations (every 50 updates by default), so what
/// stays is what the updates in between reuse. Does nothing outside glibc.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages; it is safe at any time.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(feature = "cuda")]
mod cuda_link {
    #[link(name = "torch_cuda")]
    extern "C" {
        // `int at::cuda::warp_size()`, defined in libtorch_cuda.so. Naming it makes the
        // final link keep libtorch_cuda despite --as-needed; its static initialisers
        // register the CUDA backend that tch::Cuda queries.
        #[link_name = "_ZN2at4cuda9warp_sizeEv"]
        fn at_cuda_warp_size() -> std::os::raw::c_int;
    }

    /// Takes the symbol's address (never calls it: that would need a GPU).
    pub(super) fn keep() {
        let f: unsafe extern "C" fn() -> std::os::raw::c_int = at_cuda_warp_size;
        std::hint::black_box(f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_devices() {
        assert_eq!("cpu".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cpu);
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
        assert_eq!(
            "cuda:3".parse::<DeviceSpec>().unwrap().to_string(),
            "cuda:3"
        );
        let err = "gpu0".parse::<DeviceSpec>().unwrap_err().to_string();
        assert!(err.contains("allowed are cpu, cuda, cuda:N"), "{err}");
        assert_eq!(DeviceSpec::Cpu.resolve().unwrap(), Device::Cpu);
    }

    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_takes_the_allocator_settings() {
        assert!(keep_freed_tensor_memory());
        // Still an allocator that works: a 24 MB tensor (above the old threshold) made
        // and freed twice.
        for _ in 0..2 {
            let t = tch::Tensor::ones([6 << 20], (tch::Kind::Float, Device::Cpu));
            assert_eq!(
                t.sum(tch::Kind::Float).double_value(&[]),
                f64::from(6u32 << 20)
            );
            drop(t);
            release_freed_memory();
        }
    }
}
