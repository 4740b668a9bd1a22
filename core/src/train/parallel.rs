//! Data-parallel training: the gradient average across ranks.
//!
//! [`crate::train::Trainer::replicate`] runs one rank per device, each on its slice of the
//! batch; after the backward pass every rank hands its gradients to a [`GradReduce`] and
//! gets back the average over all ranks, so every rank takes the same AdamW step. The
//! gradients travel as one flat buffer per rank (one collective per step, not one per
//! tensor). [`LocalReduce`] averages in memory (replicas that are threads of one process:
//! the tests; CPU ranks share their weights instead, `Trainer::replicate_on_cpu`);
//! with the `cuda` feature [`nccl::NcclReduce`] all-reduces over NCCL between GPUs.

use std::sync::{Barrier, Mutex};

use candle_core::{Device, Tensor};

use crate::error::{ModarError, Result};

/// The mean over ranks of each rank's gradients (and of a few scalars, e.g. its losses).
/// Called once per step by every rank, concurrently, from its own thread.
pub trait GradReduce: Send + Sync + std::fmt::Debug {
    /// Ranks taking part, in every process of the run.
    fn world(&self) -> usize;
    /// Ranks of this process (each calls [`GradReduce::mean`] with its index among them);
    /// `world` unless the run spans processes.
    fn local(&self) -> usize {
        self.world()
    }
    /// `grads` of this process's rank `rank` (on its device) -> the mean over all ranks,
    /// same shapes and device; `scalars` likewise.
    fn mean(&self, rank: usize, grads: Vec<Tensor>, scalars: &[f32]) -> Result<(Vec<Tensor>, Vec<f32>)>;
}

/// Every gradient flattened into one `[n]` buffer (f32), and the shapes to split it back.
pub fn flatten(grads: &[Tensor]) -> Result<(Tensor, Vec<candle_core::Shape>)> {
    let shapes = grads.iter().map(|g| g.shape().clone()).collect();
    let flat: Vec<Tensor> = grads.iter().map(|g| g.flatten_all()).collect::<candle_core::Result<_>>()?;
    Ok((Tensor::cat(&flat, 0)?, shapes))
}

/// The inverse of [`flatten`].
pub fn unflatten(flat: &Tensor, shapes: &[candle_core::Shape]) -> Result<Vec<Tensor>> {
    let mut out = Vec::with_capacity(shapes.len());
    let mut at = 0;
    for s in shapes {
        let n = s.elem_count();
        out.push(flat.narrow(0, at, n)?.reshape(s.clone())?);
        at += n;
    }
    Ok(out)
}

/// One rank's contribution: its flat gradients (on the CPU) and its scalars.
type Contribution = (Tensor, Vec<f32>);

/// In-memory averaging between ranks that are threads of one process.
#[derive(Debug)]
pub struct LocalReduce {
    world: usize,
    slots: Mutex<Vec<Option<Contribution>>>,
    barrier: Barrier,
}

impl LocalReduce {
    pub fn new(world: usize) -> Self {
        Self { world, slots: Mutex::new(vec![None; world]), barrier: Barrier::new(world) }
    }
}

impl GradReduce for LocalReduce {
    fn world(&self) -> usize {
        self.world
    }

    fn mean(&self, rank: usize, grads: Vec<Tensor>, scalars: &[f32]) -> Result<(Vec<Tensor>, Vec<f32>)> {
        let (flat, shapes) = flatten(&grads)?;
        let dev = flat.device().clone();
        let poisoned = || ModarError::Batch("a training rank failed during the gradient exchange".into());
        self.slots.lock().map_err(|_| poisoned())?[rank] = Some((flat.to_device(&Device::Cpu)?, scalars.to_vec()));
        self.barrier.wait();
        let result = (|| {
            let slots = self.slots.lock().map_err(|_| poisoned())?;
            let mut sum: Option<Tensor> = None;
            let mut s = vec![0f32; scalars.len()];
            for slot in slots.iter() {
                let (g, sc) = slot.as_ref().ok_or_else(poisoned)?;
                sum = Some(match sum {
                    None => g.clone(),
                    Some(acc) => (acc + g)?,
                });
                for (a, b) in s.iter_mut().zip(sc) {
                    *a += b;
                }
            }
            let mean = (sum.ok_or_else(poisoned)? / self.world as f64)?.to_device(&dev)?;
            Ok((unflatten(&mean, &shapes)?, s.iter().map(|v| v / self.world as f32).collect()))
        })();
        // Nobody overwrites a slot for the next step before every rank has read this one.
        self.barrier.wait();
        result
    }
}

/// NCCL all-reduce between GPUs (one communicator per GPU of this process), of one machine
/// or, with [`nccl::NcclReduce::across_nodes`], of several.
#[cfg(feature = "cuda")]
pub mod nccl {
    use candle_core::backend::BackendStorage;
    use candle_core::{CudaStorage, Device, Storage, Tensor, op::BackpropOp};
    use cudarc::nccl::{Comm, Id, ReduceOp};

    use super::{GradReduce, flatten, unflatten};
    use crate::error::{ModarError, Result};

    /// One NCCL communicator per rank's GPU; `mean` all-reduces with `ReduceOp::Avg`.
    pub struct NcclReduce {
        comms: Vec<Comm>,
        /// GPUs in the whole run (`comms.len()` on one machine).
        world: usize,
    }

    impl std::fmt::Debug for NcclReduce {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "NcclReduce({} of {} ranks)", self.comms.len(), self.world)
        }
    }

    // SAFETY: each rank's thread uses only its own communicator (`comms[rank]`), and NCCL
    // communicators may be driven from any thread, one at a time.
    #[allow(unsafe_code)]
    unsafe impl Send for NcclReduce {}
    #[allow(unsafe_code)]
    unsafe impl Sync for NcclReduce {}

    fn nccl_err(e: impl std::fmt::Debug) -> ModarError {
        ModarError::Device { device: "nccl".into(), reason: format!("{e:?}") }
    }

    impl NcclReduce {
        /// Communicators between `devices` (CUDA devices, rank = index).
        pub fn new(devices: &[Device]) -> Result<Self> {
            let mut streams = Vec::with_capacity(devices.len());
            for d in devices {
                let cuda = d.as_cuda_device()?;
                streams.push(cuda.cuda_stream());
            }
            let comms = Comm::from_devices(streams).map_err(nccl_err)?;
            let world = comms.len();
            Ok(Self { comms, world })
        }

        /// A new NCCL unique id (node 0 makes it; every node needs its bytes).
        pub fn unique_id() -> Result<Vec<u8>> {
            let id = Id::new().map_err(nccl_err)?;
            Ok(id.internal().iter().map(|&c| c as u8).collect())
        }

        /// Communicators for this machine's `devices` as ranks `first_rank..` of `world`
        /// GPUs across machines, all of which join with the same `id` (from
        /// [`NcclReduce::unique_id`] on node 0, handed round by the rendezvous,
        /// `train::cluster`). NCCL then carries the gradients between the machines itself.
        pub fn across_nodes(devices: &[Device], first_rank: usize, world: usize, id: &[u8]) -> Result<Self> {
            let internal: [std::ffi::c_char; 128] = id
                .try_into()
                .map(|a: [u8; 128]| a.map(|b| b as std::ffi::c_char))
                .map_err(|_| nccl_err(format!("an NCCL unique id is 128 bytes, got {}", id.len())))?;
            let mut streams = Vec::with_capacity(devices.len());
            for d in devices {
                streams.push(d.as_cuda_device()?.cuda_stream());
            }
            // Several communicators of one thread start inside one group (NCCL's rule).
            cudarc::nccl::result::group_start().map_err(nccl_err)?;
            let mut made = Vec::with_capacity(streams.len());
            for (i, stream) in streams.into_iter().enumerate() {
                // NCCL creates each communicator on the thread's current device.
                let bound = stream.context().bind_to_thread().map_err(nccl_err);
                made.push(bound.and_then(|()| {
                    Comm::from_rank(stream, first_rank + i, world, Id::uninit(internal)).map_err(nccl_err)
                }));
            }
            let ended = cudarc::nccl::result::group_end().map_err(nccl_err);
            let comms = made.into_iter().collect::<Result<Vec<_>>>()?;
            ended?;
            Ok(Self { comms, world })
        }
    }

    impl GradReduce for NcclReduce {
        fn world(&self) -> usize {
            self.world
        }

        fn local(&self) -> usize {
            self.comms.len()
        }

        fn mean(&self, rank: usize, grads: Vec<Tensor>, scalars: &[f32]) -> Result<(Vec<Tensor>, Vec<f32>)> {
            let (flat, shapes) = flatten(&grads)?;
            let scal = Tensor::from_slice(scalars, scalars.len(), flat.device())?;
            let both = Tensor::cat(&[&flat, &scal], 0)?.contiguous()?;
            let n = both.elem_count();
            let comm = &self.comms[rank];
            let out = {
                let (storage, layout) = both.storage_and_layout();
                let Storage::Cuda(src) = &*storage else {
                    return Err(ModarError::Device {
                        device: "nccl".into(),
                        reason: "gradients are not on a GPU".into(),
                    });
                };
                let src_slice = src.as_cuda_slice::<f32>()?.slice(layout.start_offset()..layout.start_offset() + n);
                let mut dst = comm.stream().alloc_zeros::<f32>(n).map_err(nccl_err)?;
                comm.all_reduce(&src_slice, &mut dst, &ReduceOp::Avg).map_err(nccl_err)?;
                CudaStorage::wrap_cuda_slice(dst, src.device().clone())
            };
            let mean = Tensor::from_storage(Storage::Cuda(out), n, BackpropOp::none(), false);
            let m = flat.elem_count();
            let grads = unflatten(&mean.narrow(0, 0, m)?, &shapes)?;
            let scalars = mean.narrow(0, m, scalars.len())?.to_vec1::<f32>()?;
            Ok((grads, scalars))
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn flatten_round_trips_and_local_reduce_averages_across_threads() {
        let grads = vec![
            Tensor::arange(0f32, 6.0, &Device::Cpu).unwrap().reshape((2, 3)).unwrap(),
            Tensor::new(&[7f32], &Device::Cpu).unwrap(),
        ];
        let (flat, shapes) = flatten(&grads).unwrap();
        assert_eq!(flat.dims(), [7]);
        let back = unflatten(&flat, &shapes).unwrap();
        assert_eq!(back[0].to_vec2::<f32>().unwrap(), grads[0].to_vec2::<f32>().unwrap());
        let r = LocalReduce::new(3);
        let out: Vec<(Vec<Tensor>, Vec<f32>)> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..3)
                .map(|rank| {
                    let r = &r;
                    s.spawn(move || {
                        let g = vec![Tensor::full(rank as f32, (2, 2), &Device::Cpu).unwrap()];
                        // Two rounds: the second must not read the first's slots.
                        r.mean(rank, g.clone(), &[rank as f32]).unwrap();
                        r.mean(rank, (g[0].clone() * 2.0).map(|t| vec![t]).unwrap(), &[10.0 * rank as f32]).unwrap()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (g, s) in out {
            assert_eq!(g[0].to_vec2::<f32>().unwrap(), vec![vec![2.0f32; 2]; 2]);
            assert_eq!(s, vec![10.0]);
        }
    }
}
