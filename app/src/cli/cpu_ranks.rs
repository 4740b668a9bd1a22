//! `--cpu-ranks`: data-parallel training across this machine's cores, one single-threaded
//! rank per core (`Trainer::replicate_on_cpu`), for `modar train` and `modar loss`.
//!
//! A small model's ops are too short for splitting each one across the cores to pay: on
//! the tiny-sim step (batch 16, 2 cores) one rank with both threads takes 0.39 s and two
//! ranks of one thread each on 8 samples 0.23 s (docs/benchmarks.md).

use std::sync::Arc;

use anyhow::{Result, bail};
use candle_core::Device;
use modar_core::sampling::SampleRanks;
use modar_core::train::Trainer;

/// How many CPU ranks: `auto` (the default) or a count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CpuRanks {
    /// On the CPU, as many ranks as threads (`RAYON_NUM_THREADS`, else the cores) that
    /// split the batch evenly; one rank on a GPU.
    Auto,
    Count(usize),
}

impl std::str::FromStr for CpuRanks {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        match s.parse::<usize>() {
            Ok(n) if n >= 1 => Ok(Self::Count(n)),
            _ => Err(format!("`{s}`: expected auto or a count of at least 1")),
        }
    }
}

/// Ranks and threads per rank for a run on `dev` at `batch` samples per step.
fn plan(ranks: CpuRanks, dev: &Device, batch: usize, threads: usize) -> Result<(usize, usize)> {
    let on_cpu = matches!(dev, Device::Cpu);
    let n = match ranks {
        CpuRanks::Auto if !on_cpu => 1,
        // The largest rank count up to the threads that divides the batch.
        CpuRanks::Auto => (1..=threads.max(1)).rev().find(|r| batch % r == 0).unwrap_or(1),
        CpuRanks::Count(n) => {
            if n > 1 && !on_cpu {
                bail!(
                    "--cpu-ranks {n}: the run is on {}; CPU ranks train on the CPU",
                    modar_core::device::describe(dev)
                );
            }
            if batch % n != 0 {
                bail!("--cpu-ranks {n}: batch size {batch} does not divide by {n}");
            }
            n
        }
    };
    Ok((n, (threads / n).max(1)))
}

/// Ranks and threads per rank for inference on `dev`: `auto` takes one rank per thread on
/// the CPU (a policy's action samples split across them; one sample runs unsplit).
fn plan_sampling(ranks: CpuRanks, dev: &Device, threads: usize) -> Result<(usize, usize)> {
    let on_cpu = matches!(dev, Device::Cpu);
    let n = match ranks {
        CpuRanks::Auto if !on_cpu => 1,
        CpuRanks::Auto => threads.max(1),
        CpuRanks::Count(n) if n > 1 && !on_cpu => {
            bail!("--cpu-ranks {n}: the model is on {}; CPU ranks sample on the CPU", modar_core::device::describe(dev))
        }
        CpuRanks::Count(n) => n,
    };
    Ok((n, (threads / n).max(1)))
}

/// The CPU ranks a policy's action samples split across on `dev` (`None`: one batch on
/// every thread). Like [`prepare`], call it before the process's first tensor op.
pub fn prepare_sampling(ranks: CpuRanks, dev: &Device) -> Result<Option<Arc<SampleRanks>>> {
    let (n, per_rank) = plan_sampling(ranks, dev, candle_core::utils::get_num_threads())?;
    if n < 2 {
        return Ok(None);
    }
    crate::elementwise_on_calling_thread();
    Ok(Some(Arc::new(SampleRanks::new(n, per_rank)?)))
}

/// Decides the ranks for a run and, with more than one, makes candle's elementwise ops
/// run on the calling rank's thread. Call before the first tensor op of the process:
/// candle sizes its elementwise thread pool once, at first use, and two ranks sharing one
/// pool wait on each other (measured: 0.26-0.31 s per tiny-sim step against 0.23 s).
pub fn prepare(ranks: CpuRanks, dev: &Device, batch: usize) -> Result<(usize, usize)> {
    let (n, per_rank) = plan(ranks, dev, batch, candle_core::utils::get_num_threads())?;
    if n > 1 {
        crate::elementwise_on_calling_thread();
    }
    Ok((n, per_rank))
}

/// Replicates `trainer` across the planned ranks (nothing for one).
pub fn replicate(trainer: &mut Trainer, (ranks, per_rank): (usize, usize)) -> Result<()> {
    if ranks > 1 {
        trainer.replicate_on_cpu(ranks, per_rank)?;
        // A node of a multi-node run splits its share of the batch.
        let batch = trainer.config().train.batch_size / trainer.nodes();
        eprintln!("data parallel on {ranks} CPU ranks, {} samples and {per_rank} thread(s) each", batch / ranks);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_takes_the_most_ranks_that_split_the_batch() {
        let cpu = Device::Cpu;
        assert_eq!(plan(CpuRanks::Auto, &cpu, 16, 2).unwrap(), (2, 1));
        assert_eq!(plan(CpuRanks::Auto, &cpu, 16, 4).unwrap(), (4, 1));
        assert_eq!(plan(CpuRanks::Auto, &cpu, 6, 4).unwrap(), (3, 1));
        // An odd batch, or one thread: one rank with every thread.
        assert_eq!(plan(CpuRanks::Auto, &cpu, 7, 2).unwrap(), (1, 2));
        assert_eq!(plan(CpuRanks::Auto, &cpu, 16, 1).unwrap(), (1, 1));
        assert_eq!(plan(CpuRanks::Count(1), &cpu, 16, 2).unwrap(), (1, 2));
        assert_eq!(plan(CpuRanks::Count(2), &cpu, 16, 8).unwrap(), (2, 4));
    }

    #[test]
    fn inference_takes_a_rank_per_thread_on_the_cpu_only() {
        let cpu = Device::Cpu;
        assert_eq!(plan_sampling(CpuRanks::Auto, &cpu, 2).unwrap(), (2, 1));
        assert_eq!(plan_sampling(CpuRanks::Auto, &cpu, 1).unwrap(), (1, 1));
        assert_eq!(plan_sampling(CpuRanks::Count(1), &cpu, 4).unwrap(), (1, 4));
        assert_eq!(plan_sampling(CpuRanks::Count(2), &cpu, 8).unwrap(), (2, 4));
        // More ranks than threads: one thread each (the samples still split).
        assert_eq!(plan_sampling(CpuRanks::Count(4), &cpu, 2).unwrap(), (4, 1));
    }

    #[test]
    fn a_count_that_does_not_split_the_batch_is_refused() {
        let e = plan(CpuRanks::Count(3), &Device::Cpu, 16, 2).unwrap_err().to_string();
        assert!(e.contains("--cpu-ranks 3") && e.contains("16"), "{e}");
        assert!("0".parse::<CpuRanks>().is_err() && "two".parse::<CpuRanks>().is_err());
        assert_eq!("auto".parse::<CpuRanks>().unwrap(), CpuRanks::Auto);
    }
}
