//! `modar data`: summarise, generate, benchmark and compute statistics of episode files.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use modar_core::Config;

use modar_core::dino::annotate::Annotated;

use crate::session::dino::DinoSetup;
use crate::session::synthetic::write_episodes;

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Summarise an episode file or a folder of them: tasks, episodes, frames, channels,
    /// labeled vs actionless. Every file is fully read and validated.
    Inspect {
        /// An `.mcap` episode or a folder holding them.
        path: PathBuf,
    },
    /// Write generated episodes (noise images, smooth joint trajectories) in the episode
    /// format: for exercising pipelines and benchmarks before real recordings exist.
    Synth {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        #[arg(long, default_value_t = 100)]
        frames: usize,
        /// Image size and grids follow this preset's model (tracks for its grid).
        #[arg(long, default_value = "paper")]
        preset: String,
        /// Every other episode actionless (no proprio, no actions).
        #[arg(long)]
        mixed: bool,
    },
    /// Data-loading throughput: windows/s through the prefetching dataset.
    Bench {
        path: PathBuf,
        #[arg(long, default_value = "tiny", conflicts_with = "config")]
        preset: String,
        /// A TOML config (e.g. configs/tiny-sim.toml for simulator episodes, which have no
        /// DINO features) instead of a preset.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 20)]
        steps: u64,
    },
    /// Add DINOv2 patch features to a folder of episodes (or one file): each rgb frame
    /// through the encoder, written back atomically as the episode's DINO channel. Episodes
    /// that already have one are left alone unless --force. With --pca K the features are
    /// reduced to K channels by a basis fit on the folder (saved as dino_pca.safetensors
    /// and reused by later runs and by `modar sim record --dino-weights`).
    Dino {
        /// A folder of `.mcap` episodes (or one file).
        path: PathBuf,
        /// DINOv2 weights in the Hugging Face layout (model.safetensors; config.json beside
        /// it is read when there), e.g. facebook/dinov2-small.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Patch grid ROWSxCOLS; frames are resized to 14 px per patch (the paper: 12x16,
        /// 168x224 px).
        #[arg(long, default_value = "12x16")]
        grid: String,
        /// Reduce to this many channels (a model's `dino_dim`) by PCA.
        #[arg(long)]
        pca: Option<usize>,
        /// Recompute episodes that have DINO features (and refit the PCA basis).
        #[arg(long)]
        force: bool,
    },
    /// Import another format's dataset as episodes: a LeRobot dataset folder (v2.0, v2.1 or
    /// v3.0, e.g. what `huggingface-cli download --repo-type dataset` leaves) becomes one
    /// `episode_NNNNNN.mcap` per episode, frames decoded from its videos and matched to
    /// its rows by timestamp, state and action in their own dimensions with the dataset's
    /// joint names; a dataset without actions imports as actionless episodes.
    Import {
        /// The source format: `lerobot`.
        #[arg(long = "from", value_name = "FORMAT")]
        from: String,
        /// The dataset folder (holding meta/info.json).
        dir: PathBuf,
        /// Output folder of episodes.
        #[arg(long)]
        out: PathBuf,
        /// The camera (feature key) imported as rgb; default: the first colour camera.
        #[arg(long)]
        camera: Option<String>,
        /// The camera imported as depth; default: one LeRobot marks as a depth map.
        #[arg(long)]
        depth_camera: Option<String>,
        /// Metres per unit of integer depth pixels (0.001: millimetres).
        #[arg(long, default_value_t = 0.001)]
        depth_scale: f32,
        /// Episode indices, e.g. `0-49` or `0-9,20-`; default: all.
        #[arg(long)]
        episodes: Option<String>,
        /// Resize frames to HEIGHTxWIDTH (e.g. 96x128); default: the camera's size.
        #[arg(long)]
        size: Option<String>,
        /// Largest gap allowed between a row's timestamp and its video frame, seconds.
        #[arg(long, default_value_t = 1e-4)]
        tolerance_s: f64,
        /// The state feature (imported as proprio).
        #[arg(long, default_value = "observation.state")]
        state_key: String,
        /// The action feature.
        #[arg(long, default_value = "action")]
        action_key: String,
    },
    /// Export episodes as a LeRobot v3.0 dataset (what `lerobot` 0.4 writes and
    /// `LeRobotDataset(repo_id, root=DIR)` loads): state, actions and the rgb camera as
    /// an MP4 (AV1 like LeRobot's default, or H.264), with the task table, episode table,
    /// info.json and stats.json. The episodes must share one shape.
    Export {
        /// The target format: `lerobot`.
        #[arg(long = "to", value_name = "FORMAT")]
        to: String,
        /// A folder of `.mcap` episodes (or one file).
        path: PathBuf,
        /// The dataset folder to create.
        #[arg(long)]
        out: PathBuf,
        /// av1 (LeRobot's default, libsvtav1) or h264.
        #[arg(long, default_value = "av1")]
        vcodec: String,
        /// info.json's robot_type.
        #[arg(long)]
        robot_type: Option<String>,
    },
    /// Compute normalisation statistics (actions, proprio, depth, DINO) over a folder of
    /// episodes and write them as JSON.
    Stats {
        /// A folder of `.mcap` episodes (or one file).
        path: PathBuf,
        /// Output file (default: PATH/stats.json).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub fn run(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Inspect { path } => data_inspect(&path),
        DataCommand::Stats { path, out } => data_stats(&path, out),
        DataCommand::Dino { path, weights, grid, pca, force } => {
            // It rewrites the folder's episodes: one writer at a time.
            let dir = if path.is_dir() {
                path.clone()
            } else {
                path.parent().filter(|p| !p.as_os_str().is_empty()).map_or_else(|| PathBuf::from("."), PathBuf::from)
            };
            let _lock = super::lock_episode_folder(&dir, &format!("modar data dino {}", path.display()))?;
            data_dino(&path, weights.as_deref(), &grid, pca, force)
        }
        DataCommand::Import {
            from,
            dir,
            out,
            camera,
            depth_camera,
            depth_scale,
            episodes,
            size,
            tolerance_s,
            state_key,
            action_key,
        } => {
            anyhow::ensure!(from == "lerobot", "--from {from}: the formats read are: lerobot");
            let opts = modar_lerobot::import::ImportOptions {
                camera,
                depth_camera,
                depth_scale,
                size: size.as_deref().map(parse_size).transpose().context("--size")?,
                episodes: episodes
                    .as_deref()
                    .map(modar_lerobot::import::parse_ranges)
                    .transpose()
                    .map_err(|e| anyhow::anyhow!("--episodes: {e}"))?,
                tolerance_s,
                state_key,
                action_key,
            };
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let _lock = super::lock_episode_folder(&out, &format!("modar data import {}", dir.display()))?;
            data_import(&dir, &out, &opts)
        }
        DataCommand::Export { to, path, out, vcodec, robot_type } => {
            anyhow::ensure!(to == "lerobot", "--to {to}: the formats written are: lerobot");
            let codec = match vcodec.as_str() {
                "av1" => modar_core::video::Codec::LeRobotAv1,
                "h264" => modar_core::video::Codec::LeRobotH264,
                other => anyhow::bail!("--vcodec {other}: av1 or h264"),
            };
            let files = episode_files(&path)?;
            let t = Instant::now();
            let pb = super::bar(files.len() as u64);
            let done = modar_lerobot::export::export(&files, &out, &codec, robot_type.as_deref(), &mut |i, _| {
                pb.set_position(i as u64)
            })?;
            pb.finish_and_clear();
            for note in &done.notes {
                println!("note: {note}");
            }
            println!(
                "wrote {} (LeRobot v3.0): {} episodes, {} frames, tasks {:?}, features {} in {:.1} s",
                out.display(),
                done.episodes,
                done.frames,
                done.tasks,
                done.features.join(" "),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        DataCommand::Synth { out, episodes, frames, preset, mixed } => {
            let (h, w) = write_episodes(&out, episodes, frames, &preset, mixed)?;
            println!("wrote {episodes} episodes of {frames} frames ({h}x{w}) to {}", out.display());
            Ok(())
        }
        DataCommand::Bench { path, preset, config, batch, steps } => {
            let cfg = match &config {
                Some(file) => Config::from_toml_file(file)?,
                None => Config::preset(&preset)?,
            };
            data_bench(&path, &cfg, batch, steps)
        }
    }
}

/// `.mcap` files under `path` (or `path` itself), sorted.
fn episode_files(path: &std::path::Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries =
        std::fs::read_dir(path).with_context(|| format!("{}: not a file or readable folder", path.display()))?;
    let mut files = Vec::new();
    for entry in entries {
        let p = entry.with_context(|| format!("reading {}", path.display()))?.path();
        if p.extension().is_some_and(|e| e == "mcap") {
            files.push(p);
        }
    }
    files.sort();
    anyhow::ensure!(!files.is_empty(), "{}: no .mcap episode files", path.display());
    Ok(files)
}

fn data_inspect(path: &std::path::Path) -> Result<()> {
    let files = episode_files(path)?;
    let mut tasks: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    let (mut labeled, mut actionless, mut frames) = (0, 0, 0);
    for file in &files {
        let ep = modar_core::data::episode::read_episode(file)?;
        let m = &ep.meta;
        let name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        println!(
            "{name}: task {}, {}, {} frames at {} Hz, channels: {}",
            m.task,
            if m.labeled { "labeled" } else { "actionless" },
            ep.frames.len(),
            m.control_rate_hz,
            m.topics().join(" ")
        );
        if let Some(r) = &m.rollout {
            let chunks = ep.frames.iter().filter(|f| f.plan.is_some()).count();
            println!(
                "  rollout of {} (seed {}, replanning every {} steps): {}, closest approach {:.1} cm; {chunks} predicted chunks on {}",
                r.policy,
                r.seed,
                r.replan_every,
                if r.success { "success" } else { "failure" },
                100.0 * r.closest_m,
                modar_core::data::episode::TOPIC_PLAN,
            );
        }
        if let Some(src) = &m.source {
            println!(
                "  imported from {} episode {} of {}{}",
                src.format,
                src.episode_index,
                src.dataset,
                src.robot_type.as_ref().map_or_else(String::new, |r| format!(" (robot {r})"))
            );
        }
        if let Some(t) = &m.takeover {
            println!(
                "  the scripted expert taking over from {} at step {} of seed {}{}",
                t.policy,
                t.handover_step,
                t.seed,
                if t.policy_solved { " (the policy had already solved it)" } else { "" }
            );
        }
        let t = tasks.entry(m.task.clone()).or_default();
        t.0 += 1;
        t.1 += ep.frames.len();
        frames += ep.frames.len();
        if m.labeled {
            labeled += 1;
        } else {
            actionless += 1;
        }
    }
    println!("tasks:");
    for (task, (episodes, n)) in &tasks {
        println!("  {task:<24} {episodes:>5} episodes {n:>8} frames");
    }
    println!("episodes: {} ({labeled} labeled, {actionless} actionless), frames: {frames}", files.len());
    Ok(())
}

/// `96x128` as (height, width).
fn parse_size(text: &str) -> Result<(usize, usize)> {
    let (h, w) = text.split_once('x').with_context(|| format!("`{text}` is not HEIGHTxWIDTH"))?;
    let (h, w): (usize, usize) = (h.trim().parse()?, w.trim().parse()?);
    anyhow::ensure!(h > 0 && w > 0 && h <= 4096 && w <= 4096, "`{text}`: sides from 1 to 4096");
    Ok((h, w))
}

fn data_import(
    dir: &std::path::Path,
    out: &std::path::Path,
    opts: &modar_lerobot::import::ImportOptions,
) -> Result<()> {
    let t = Instant::now();
    let ds = modar_lerobot::dataset::Dataset::open(dir)?;
    println!(
        "{}: {}, {} episodes, {} frames at {} fps, robot {}, cameras {:?}",
        dir.display(),
        ds.format_name(),
        ds.episodes.len(),
        ds.info.total_frames,
        ds.info.fps,
        ds.info.robot_type.as_deref().unwrap_or("unnamed"),
        ds.cameras()
    );
    let pb = super::bar(0);
    let done = modar_lerobot::import::import(&ds, out, opts, &mut |episodes, total, frames| {
        pb.set_length(total as u64);
        pb.set_position(episodes as u64);
        pb.set_message(format!("{frames} frames"));
    })?;
    pb.finish_and_clear();
    for note in &done.notes {
        println!("note: {note}");
    }
    let size = done.size.map_or_else(|| "no images".to_string(), |(h, w)| format!("{h}x{w}"));
    println!(
        "wrote {} episodes ({} labeled, {} actionless; {} frames, {size}, {} joints: {}) to {} in {:.1} s; tasks: {:?}",
        done.files.len(),
        done.labeled,
        done.actionless,
        done.frames,
        done.joint_names.len(),
        done.joint_names.join(" "),
        out.display(),
        t.elapsed().as_secs_f64(),
        done.tasks
    );
    Ok(())
}

fn data_dino(
    path: &std::path::Path,
    weights: Option<&std::path::Path>,
    grid: &str,
    pca: Option<usize>,
    force: bool,
) -> Result<()> {
    let files = episode_files(path)?;
    let grid = match super::parse_grids(grid).context("--grid")?[..] {
        [g] => g,
        _ => anyhow::bail!("--grid takes one ROWSxCOLS"),
    };
    let mut setup = DinoSetup::load(weights, grid)?;
    let dir = if path.is_dir() {
        path.to_path_buf()
    } else {
        path.parent().unwrap_or(std::path::Path::new(".")).to_path_buf()
    };
    if let Some(k) = pca {
        let t = Instant::now();
        if setup.with_pca(&dir, k, &files, force)? {
            println!(
                "fit the PCA basis in {:.1} s: {}",
                t.elapsed().as_secs_f64(),
                dir.join(modar_core::dino::pca::PCA_FILE).display()
            );
        }
    }
    println!("{}", setup.describe());
    let pb = super::bar(files.len() as u64);
    let (mut written, mut kept, mut frames, mut secs) = (0, 0, 0usize, 0.0);
    let t = Instant::now();
    for file in &files {
        match setup.annotate(file, force)? {
            Annotated::Written { frames: n, encode_secs } => {
                written += 1;
                frames += n;
                secs += encode_secs;
                pb.set_message(format!("{:.1} frames/s", frames as f64 / secs.max(1e-9)));
            }
            Annotated::Kept => kept += 1,
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    println!(
        "{written} episodes ({frames} frames) got DINO features of shape [{}, {}, {}] in {:.1} s ({:.1} frames/s encoding); {kept} already had them{}",
        setup.channels(),
        grid[0],
        grid[1],
        t.elapsed().as_secs_f64(),
        frames as f64 / secs.max(1e-9),
        if kept > 0 { " (--force recomputes)" } else { "" }
    );
    if written > 0 && dir.join("stats.json").is_file() {
        println!(
            "note: {} predates the DINO channel; `modar data stats {}` recomputes it",
            dir.join("stats.json").display(),
            dir.display()
        );
    }
    Ok(())
}

fn data_stats(path: &std::path::Path, out: Option<PathBuf>) -> Result<()> {
    let files = episode_files(path)?;
    let stats = modar_core::model::NormStats::compute(&files)?;
    let out =
        out.unwrap_or_else(|| if path.is_dir() { path.join("stats.json") } else { path.with_extension("stats.json") });
    stats.save(&out)?;
    let dims = |m: &Option<modar_core::model::Moments>| {
        m.as_ref().map_or("absent".to_string(), |m| format!("{} dims", m.mean.len()))
    };
    println!(
        "{} episodes, {} frames: actions {}, proprio {}, depth {}, dino {}",
        stats.episodes,
        stats.frames,
        dims(&stats.actions),
        dims(&stats.proprio),
        dims(&stats.depth),
        dims(&stats.dino)
    );
    println!("wrote {}", out.display());
    Ok(())
}

fn data_bench(path: &std::path::Path, cfg: &Config, batch: usize, steps: u64) -> Result<()> {
    anyhow::ensure!(batch > 0 && steps > 0, "--batch and --steps must be at least 1");
    let cfg = cfg.model.clone();
    let t0 = Instant::now();
    let ds = std::sync::Arc::new(modar_core::data::Dataset::open(path, &cfg)?);
    let open_secs = t0.elapsed().as_secs_f64();
    let (lab, act) = ds.pool_sizes();
    let pre = modar_core::data::Prefetcher::spawn(ds.clone(), batch, 0, 0, 2);
    let t = Instant::now();
    for _ in 0..steps {
        pre.next_batch()?;
    }
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{} episodes indexed in {open_secs:.3} s ({lab} labeled + {act} actionless windows); {steps} batches of {batch}: {:.1} windows/s; {}",
        ds.episodes().len(),
        (steps as f64 * batch as f64) / secs,
        if ds.caches_fitted() {
            "episodes cached at the model's size"
        } else {
            "raw episodes cached (at the model's size they would exceed the cache, MODAR_EPISODE_CACHE_MB)"
        }
    );
    Ok(())
}
