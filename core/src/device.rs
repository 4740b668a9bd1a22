//! Which compute device a command runs on: `--device auto|cpu|cuda[:N]`.
//!
//! The CUDA backend is a build feature (`cargo build --features cuda`, toolchain from
//! `scripts/cuda-env`); a default build runs on the CPU and says so when asked for a GPU.

use std::fmt;
use std::str::FromStr;

use candle_core::Device;

use crate::error::{ModarError, Result};

/// A device as the user names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The first CUDA GPU when this build has CUDA and one is present, else the CPU.
    #[default]
    Auto,
    Cpu,
    /// CUDA device N (`cuda` = `cuda:0`).
    Cuda(usize),
}

/// Whether this binary was built with the CUDA backend.
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

impl FromStr for DeviceChoice {
    type Err = ModarError;

    fn from_str(s: &str) -> Result<Self> {
        let bad =
            || ModarError::Unknown { kind: "device", name: s.to_string(), expected: "auto, cpu, cuda, cuda:N".into() };
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                Some(n) => n.parse().map(Self::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => write!(f, "auto"),
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// The candle device. `Auto` falls back to the CPU (never an error); an explicit
    /// `cuda:N` is an error saying why it is not available.
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Auto => Ok(if CUDA_BUILT { cuda(0).unwrap_or(Device::Cpu) } else { Device::Cpu }),
            Self::Cuda(n) if !CUDA_BUILT => Err(ModarError::Device {
                device: format!("cuda:{n}"),
                reason: "this binary was built without CUDA; build it with `eval \"$(./scripts/cuda-env)\" && \
                         cargo build --release -p modar --features cuda`"
                    .into(),
            }),
            Self::Cuda(n) => cuda(n),
        }
    }
}

fn cuda(n: usize) -> Result<Device> {
    Device::new_cuda(n).map_err(|e| ModarError::Device {
        device: format!("cuda:{n}"),
        reason: format!("cannot open it ({e}); is an NVIDIA driver loaded and the GPU visible (nvidia-smi)?"),
    })
}

/// A short name for messages: `cpu`, `cuda:0`.
pub fn describe(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

/// One `rayon` pool of `threads_per_rank` threads per CPU rank (threads named
/// `modar-{what}{r}-{i}`): a rank's parallel loops (our kernels', the GEMMs') stay on its own
/// threads, and its allocator heap lives as long as the pool. The training step's ranks
/// and a split inference's ([`crate::sampling::SampleRanks`]) run on these.
pub fn cpu_rank_pools(ranks: usize, threads_per_rank: usize, what: &'static str) -> Result<Vec<rayon::ThreadPool>> {
    (0..ranks)
        .map(|r| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads_per_rank.max(1))
                .thread_name(move |i| format!("modar-{what}{r}-{i}"))
                .build()
                .map_err(|e| ModarError::Device { device: "cpu".into(), reason: format!("rank {r}'s threads: {e}") })
        })
        .collect()
}

/// `work(rank)` for every rank at once, each on its own pool of `pools` (a thread per rank
/// hands it over and waits), the results in rank order; a rank that panics is an error
/// naming `what`.
pub fn on_rank_pools<T: Send>(
    pools: &[rayon::ThreadPool],
    what: &str,
    work: impl Fn(usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let work = &work;
    std::thread::scope(|scope| {
        let handles: Vec<_> =
            pools.iter().enumerate().map(|(rank, pool)| scope.spawn(move || pool.install(|| work(rank)))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(ModarError::Batch(format!("a {what} rank panicked")))))
            .collect()
    })
}

/// The dtype of a model's activations: `f32`, or `bf16` mixed precision (f32 weights,
/// statistics, losses and Euler state; see `Wam::with_compute_dtype`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

impl Precision {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            Self::F32 => candle_core::DType::F32,
            Self::Bf16 => candle_core::DType::BF16,
        }
    }
}

impl FromStr for Precision {
    type Err = ModarError;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            _ => Err(ModarError::Unknown { kind: "precision", name: s.to_string(), expected: "f32, bf16".into() }),
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_print_back() {
        for (s, d) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("CPU", DeviceChoice::Cpu),
            ("cuda", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(s.parse::<DeviceChoice>().unwrap(), d, "{s}");
            assert_eq!(d.to_string().parse::<DeviceChoice>().unwrap(), d);
        }
        for bad in ["cuda:", "cuda:x", "metal", "tpu:0", ""] {
            let e = bad.parse::<DeviceChoice>().unwrap_err().to_string();
            assert!(e.contains("cuda:N"), "{bad}: {e}");
        }
    }

    #[test]
    fn precisions_parse() {
        assert_eq!("bf16".parse::<Precision>().unwrap().dtype(), candle_core::DType::BF16);
        assert_eq!("F32".parse::<Precision>().unwrap(), Precision::F32);
        assert!("fp8".parse::<Precision>().unwrap_err().to_string().contains("f32, bf16"));
    }

    #[test]
    fn cpu_and_auto_always_open_and_cuda_says_why_not() {
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
        let auto = DeviceChoice::Auto.open().unwrap();
        assert_eq!(describe(&DeviceChoice::Cpu.open().unwrap()), "cpu");
        if !CUDA_BUILT {
            assert!(auto.is_cpu());
            let e = DeviceChoice::Cuda(0).open().unwrap_err().to_string();
            assert!(e.contains("built without CUDA") && e.contains("--features cuda"), "{e}");
        } else if let Err(e) = DeviceChoice::Cuda(0).open() {
            // A CUDA build on a machine without a GPU: a message, not a panic.
            assert!(auto.is_cpu());
            assert!(e.to_string().contains("cuda:0"), "{e}");
        }
    }
}
