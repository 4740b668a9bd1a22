//! `modar serve`: a checkpoint as a policy server in openpi's websocket protocol.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Args;

use super::inspect::SinkArgs;
use crate::session::serve::{ServeSpec, serve};

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// A checkpoint from `modar train` or `modar export` (its EMA weights and sampling
    /// defaults).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0: any free one, printed).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Key of the camera image in a request, e.g. images/cam_high (`a/b` looks inside
    /// nested maps; default: the one image the request holds).
    #[arg(long)]
    camera: Option<String>,
    /// Key of the depth image (float32 metres or uint16 millimetres), for models that
    /// observe depth.
    #[arg(long, default_value = "depth")]
    depth_key: String,
    /// Key of the robot's joint positions (default: state, observation/state or
    /// observation.state).
    #[arg(long)]
    state_key: Option<String>,
    /// Request n without a `seed` of its own samples its noise with seed + n.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    sampling: super::SamplingArgs,
    /// The robot drawn in the log (default: assets/urdf/bimanual.urdf).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    device: modar_core::device::DeviceChoice,
    /// Log every served inference (all denoising steps) on a `request` timeline.
    #[command(flatten)]
    sink: SinkArgs,
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let device = args.device.open()?;
    let spec = ServeSpec {
        checkpoint: args.checkpoint.clone(),
        host: args.host.clone(),
        port: args.port,
        camera: args.camera.clone(),
        depth_key: args.depth_key.clone(),
        state_key: args.state_key.clone(),
        seed: args.seed,
        context_tau: args.sampling.context_tau,
        action_samples: args.sampling.action_samples.map(|k| k as usize),
        action_consensus: args.sampling.action_consensus,
        sink: args.sink.optional(),
        urdf: args.urdf.clone(),
        // before the first tensor op (`cpu_ranks::prepare_sampling`)
        ranks: super::cpu_ranks::prepare_sampling(args.sampling.cpu_ranks, &device)?,
        device,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::Relaxed) {
            // a second Ctrl-C: the user does not want to wait for the request in flight
            std::process::exit(130);
        }
        eprintln!("shutting down: finishing the request in flight (Ctrl-C again to quit at once)");
    })
    .context("installing the Ctrl-C handler")?;
    let served = serve(&spec, stop, |addr, meta| {
        use crate::session::serve::request::lookup;
        use crate::session::serve::wire::Wire;
        let text = |w: Option<&Wire>| match w {
            Some(Wire::List(items)) => items
                .iter()
                .map(|i| match i {
                    Wire::Str(s) => s.clone(),
                    other => format!("{other:?}"),
                })
                .collect::<Vec<_>>()
                .join(", "),
            Some(Wire::Int(n)) => n.to_string(),
            Some(Wire::Str(s)) => s.clone(),
            _ => "?".into(),
        };
        println!(
            "serving {} (tasks {}; the {} of {} action chunks per request; replan every {} steps client-side)",
            args.checkpoint.display(),
            text(lookup(meta, "tasks")),
            text(lookup(meta, "sampling/action_consensus")),
            text(lookup(meta, "sampling/action_samples")),
            match lookup(meta, "sampling/replan_every") {
                Some(Wire::Int(n)) => n.to_string(),
                _ => "16 (the whole chunk)".into(),
            }
        );
        if addr.ip().is_unspecified() {
            println!("listening on every interface (--host {}): reachable from other machines", args.host);
        }
        println!(
            "listening on ws://{addr} (openpi protocol: openpi_client.websocket_client_policy.WebsocketClientPolicy)"
        );
    })?;
    println!(
        "shut down: {} requests answered, {} refused, {} connections",
        served.answered, served.refused, served.clients
    );
    Ok(())
}
