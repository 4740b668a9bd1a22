//! `modar train --nodes N --node-rank R --rendezvous ENDPOINT`: one run across machines.
//!
//! Every machine runs the same command with its own `--node-rank` (torchrun's launch).
//! Node 0 is the run as on one machine (run folder, resume, validation, checkpoints,
//! metrics) and hosts the rendezvous; after the others have joined it sends them its
//! checkpoint, so every node starts from the same weights, optimizer state and step,
//! whatever it has on disk. Each node then steps on its own batches (its own data order
//! and noise), and the nodes average their gradients every step: NCCL between the GPUs of
//! all machines on GPU nodes, `cluster::Cluster` over TCP on CPU nodes.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use clap::Args;
use modar_core::checkpoint::Checkpoint;
use modar_core::data::{Dataset, Prefetcher};
use modar_core::train::cluster::{Cluster, Endpoint, NodeSpec};
use modar_core::train::{Trainer, node_seed};
use serde::{Deserialize, Serialize};

use super::TrainArgs;
use super::data::open_data;
use crate::cli::cpu_ranks;

#[derive(Debug, Args)]
pub struct NodeArgs {
    /// Machines (or processes) training this run together, each on its own batches of
    /// batch_size / N samples, averaging gradients every step (NCCL on GPUs, TCP on CPUs).
    #[arg(long, env = "MODAR_NODES", default_value_t = 1)]
    pub nodes: usize,
    /// This machine's place, 0..N-1. Node 0 hosts the rendezvous and is the run as on one
    /// machine (--out, --resume, validation, checkpoints); the others follow it and write
    /// nothing.
    #[arg(long, env = "MODAR_NODE_RANK", default_value_t = 0)]
    pub node_rank: usize,
    /// Where the nodes meet: tcp://HOST:PORT (node 0's address; it listens there) or
    /// file:PATH (a file on a filesystem every node mounts; node 0 writes its address
    /// into it, from MODAR_NODE_ADDRESS or its host name).
    #[arg(long, env = "MODAR_RENDEZVOUS")]
    pub rendezvous: Option<Endpoint>,
    /// Seconds node 0 waits for the others to join (and they for node 0).
    #[arg(long, default_value_t = 600)]
    pub join_timeout: u64,
}

impl NodeArgs {
    /// The node's place, or `None` on one machine.
    pub fn spec(&self) -> Result<Option<NodeSpec>> {
        if self.nodes <= 1 {
            anyhow::ensure!(self.node_rank == 0, "--node-rank {} needs --nodes 2 or more", self.node_rank);
            return Ok(None);
        }
        let endpoint = self.rendezvous.clone().with_context(|| {
            format!("--nodes {}: give --rendezvous tcp://HOST:PORT (node 0's address) or file:PATH", self.nodes)
        })?;
        let mut spec = NodeSpec::new(self.nodes, self.node_rank, endpoint)?;
        spec.join_timeout = std::time::Duration::from_secs(self.join_timeout);
        Ok(Some(spec))
    }
}

/// What node 0 tells the others before its checkpoint.
#[derive(Debug, Serialize, Deserialize)]
struct Start {
    steps: u64,
}

/// The batches of this node of the run: its share of each step's batch, in its own order
/// (`node_seed`; node 0's is a single-machine run's), from the trainer's step on.
pub fn prefetcher(train: Arc<Dataset>, trainer: &Trainer) -> Prefetcher {
    let t = &trainer.config().train;
    let seed = node_seed(t.seed, trainer.node_rank());
    Prefetcher::spawn(train, t.batch_size / trainer.nodes(), seed, trainer.state().step, 2)
}

/// Node 0: waits for the other nodes, sends them `trainer`'s state and the step count.
pub fn lead(spec: NodeSpec, trainer: &Trainer, steps: u64) -> Result<Cluster> {
    let batch = trainer.config().train.batch_size;
    anyhow::ensure!(
        batch.is_multiple_of(spec.nodes),
        "--nodes {}: batch_size {batch} does not divide by {}",
        spec.nodes,
        spec.nodes
    );
    eprintln!("node 0 of {}: waiting for the other nodes at {}", spec.nodes, spec.endpoint);
    let cluster = Cluster::join(spec)?;
    let t0 = Instant::now();
    cluster.broadcast(Some(&serde_json::to_vec(&Start { steps })?))?;
    let bytes = trainer.checkpoint()?.to_bytes()?;
    cluster.broadcast(Some(&bytes))?;
    eprintln!(
        "all {} nodes joined; sent them step {}'s state ({:.1} MB) in {:.1} s",
        cluster.spec().nodes,
        trainer.state().step,
        bytes.len() as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );
    Ok(cluster)
}

/// Links `trainer` to the other nodes: NCCL across every node's GPUs on a GPU, else the
/// cluster's own TCP reduction.
pub fn link(trainer: &mut Trainer, cluster: Cluster, gpus: usize) -> Result<()> {
    let (rank, nodes) = (cluster.spec().node_rank, cluster.spec().nodes);
    if trainer.model().device().is_cuda() {
        return nccl_across_nodes(trainer, cluster, gpus);
    }
    anyhow::ensure!(gpus == 1, "--gpus {gpus}: the run is on the CPU");
    trainer.join_nodes(rank, nodes, Some(Box::new(cluster)))?;
    Ok(())
}

#[cfg(feature = "cuda")]
fn nccl_across_nodes(trainer: &mut Trainer, cluster: Cluster, gpus: usize) -> Result<()> {
    use modar_core::device::DeviceChoice;
    use modar_core::train::parallel::nccl::NcclReduce;
    let (rank, nodes) = (cluster.spec().node_rank, cluster.spec().nodes);
    let per_node = trainer.config().train.batch_size / nodes;
    anyhow::ensure!(
        per_node.is_multiple_of(gpus),
        "--gpus {gpus}: {per_node} samples per node do not divide by {gpus}"
    );
    let id = if rank == 0 { Some(NcclReduce::unique_id()?) } else { None };
    let id = cluster.broadcast(id.as_deref())?;
    let devices = (0..gpus).map(|i| DeviceChoice::Cuda(i).open()).collect::<modar_core::Result<Vec<_>>>()?;
    let reduce = NcclReduce::across_nodes(&devices, rank * gpus, nodes * gpus, &id)?;
    if gpus > 1 {
        trainer.join_nodes(rank, nodes, None)?;
        trainer.replicate(&devices[1..], Box::new(reduce))?;
    } else {
        trainer.join_nodes(rank, nodes, Some(Box::new(reduce)))?;
    }
    eprintln!("node {rank}: NCCL across {} GPUs on {nodes} nodes, {} samples per GPU", nodes * gpus, per_node / gpus);
    Ok(())
}

#[cfg(not(feature = "cuda"))]
fn nccl_across_nodes(_: &mut Trainer, _: Cluster, _: usize) -> Result<()> {
    anyhow::bail!("a model on a GPU in a build without CUDA")
}

/// Nodes 1..: join node 0's run and take its steps on this machine's batches until node
/// 0's step count. Nothing is written here; node 0 keeps the run folder.
pub fn follow(args: &TrainArgs, spec: NodeSpec, dev: &Device) -> Result<()> {
    let (rank, nodes) = (spec.node_rank, spec.nodes);
    eprintln!("node {rank} of {nodes}: joining the run at {}", spec.endpoint);
    let cluster = Cluster::join(spec)?;
    let start: Start = serde_json::from_slice(&cluster.broadcast(None)?).context("node 0's start message")?;
    let ckpt = Checkpoint::from_bytes(&cluster.broadcast(None)?, Path::new("<node 0's checkpoint>"))?;
    let cfg = ckpt.config.clone();
    let ranks = cpu_ranks::prepare(args.cpu_ranks, dev, cfg.train.batch_size / nodes)?;
    let mut trainer = Trainer::resume(&ckpt, None, Path::new("<node 0's checkpoint>"), dev)?;
    drop(ckpt);
    trainer.set_compute_dtype(args.precision.dtype());
    link(&mut trainer, cluster, args.gpus.unwrap_or(1))?;
    cpu_ranks::replicate(&mut trainer, ranks)?;
    // The same train/validation split as node 0's, but no validation batches: node 0 validates.
    let data = open_data(&args.data, args.val_data.as_deref(), &cfg, trainer.tasks(), 0)?;
    let t = &cfg.train;
    let first = trainer.state().step;
    eprintln!(
        "node {rank}: from step {first} to {}, {} samples per step from {} training episodes",
        start.steps,
        t.batch_size / nodes,
        data.train.episodes().len()
    );
    let prefetch = prefetcher(data.train.clone(), &trainer);
    let every = (start.steps / 20).max(1);
    let t0 = Instant::now();
    while trainer.state().step < start.steps {
        let batch = prefetch.next_batch()?;
        let report = trainer.step(&batch)?;
        if report.step % every == 0 || report.step == start.steps {
            let done = report.step - first;
            println!(
                "node {rank}: step {}/{}, loss {:.4} (the run's mean), {:.2} s/step",
                report.step,
                start.steps,
                report.loss,
                t0.elapsed().as_secs_f64() / done as f64
            );
        }
    }
    println!("node {rank}: done at step {}; node 0 holds the run", trainer.state().step);
    Ok(())
}
