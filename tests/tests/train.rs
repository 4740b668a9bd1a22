//! `modar train` end to end: resume gives the uninterrupted run's numbers, and `kill -9`
//! never leaves a partial checkpoint, and `--save` streams the losses to a Rerun file.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod rrd;

use modar_core::checkpoint::Checkpoint;
use modar_tests::{SmallDisk, modar_bin, run_modar, synth_episodes};

/// A scratch folder with synthetic tiny-size episodes and a one-block config.
fn setup(name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("modar-cli-train-{}-{name}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data");
    synth_episodes(&data, 4, 30, true);
    let config = dir.join("micro.toml");
    std::fs::write(
        &config,
        "preset = \"tiny\"\n[model]\nwidth = 64\nheads = 1\ndepth = 1\n[model.experts]\n\
         tracks = { blocks = 1, width = 64 }\ndino = { blocks = 1, width = 64 }\n\
         depth = { blocks = 1, width = 64 }\nrgb = { blocks = 1, width = 64 }\n\
         actions = { blocks = 1, width = 64 }\n[train]\nbatch_size = 4\nwarmup_samples = 8\nlr = 1e-3\n\
         val_batches = 1\n",
    )
    .unwrap();
    (dir, data, config)
}

fn train(config: &Path, data: &Path, out: &Path, steps: u64, extra: &[&str]) -> (bool, String, String) {
    let steps = steps.to_string();
    let mut args = vec!["train", "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", &steps];
    if !extra.contains(&"--resume") {
        args.extend(["--config", config.to_str().unwrap()]);
    }
    args.extend(extra);
    run_modar(&args)
}

/// `train.keep_every_steps`: the learning curve's checkpoints are written at their steps
/// even when the cadence is by wall time, and survive `keep_last`'s pruning; the last
/// step is written too.
#[test]
fn learning_curve_checkpoints_are_written_and_kept() {
    let (dir, data, config) = setup("curve");
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str("keep_every_steps = 2\nkeep_last = 1\ncheckpoint_every_secs = 3600.0\n");
    let curve = dir.join("curve.toml");
    std::fs::write(&curve, text).unwrap();
    let out = dir.join("run");
    let (ok, _, err) = train(&curve, &data, &out, 5, &[]);
    assert!(ok, "{err}");
    let mut names: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["step-00000002.safetensors", "step-00000004.safetensors", "step-00000005.safetensors"],
        "milestones 2 and 4 and the last step"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Every training line of a run's metrics, in order.
fn train_lines(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect()
}

/// (step, learning rate) of every training line of a run's metrics.
fn rates(out: &Path) -> Vec<(u64, f64)> {
    train_lines(out).iter().map(|v| (v["step"].as_u64().unwrap(), v["lr"].as_f64().unwrap())).collect()
}

/// `--lr-decay-steps N`: a constant-rate run resumed to end annealed; the first steps keep
/// their rate, the last N fall linearly towards zero, the checkpoint's config records the
/// decay so a later resume keeps it, and a decay longer than the run is refused.
#[test]
fn a_resumed_run_can_end_with_its_learning_rate_annealed_to_zero() {
    let (dir, data, config) = setup("decay");
    let out = dir.join("run");
    let (ok, _, err) = train(&config, &data, &out, 4, &[]);
    assert!(ok, "{err}");
    let (ok, _, err) = train(&config, &data, &out, 8, &["--resume", "--lr-decay-steps", "9"]);
    assert!(!ok && err.contains("--lr-decay-steps 9") && err.contains("--steps (8)"), "{err}");
    let (ok, _, err) = train(&config, &data, &out, 8, &["--resume", "--lr-decay-steps", "4"]);
    assert!(ok, "{err}");
    let r = rates(&out);
    assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), (1..=8).collect::<Vec<_>>());
    // batch 4, warmup 8 samples: the peak 1e-3 from step 2 until the decay starts
    assert!(r[2..4].iter().all(|x| (x.1 - 1e-3).abs() < 1e-12), "{r:?}");
    let decay: Vec<f64> = r[4..].iter().map(|x| x.1).collect();
    assert!(decay.windows(2).all(|w| w[1] < w[0]) && decay[0] <= 1e-3 && decay[3] <= 2.5e-4 + 1e-12, "{decay:?}");
    let steps = decay.windows(2).map(|w| w[0] - w[1]).collect::<Vec<_>>();
    assert!(steps.iter().all(|d| (d - 2.5e-4).abs() < 1e-9), "linear, 1/4 of the peak per step: {decay:?}");
    let ckpt = Checkpoint::load(&out.join("checkpoints/step-00000008.safetensors")).unwrap();
    assert_eq!((ckpt.config.train.decay_start_samples, ckpt.config.train.decay_samples), (16, 16));
    // Resumed past the decay's end, the run says its rate is zero there.
    let (ok, _, err) = train(&config, &data, &out, 9, &["--resume"]);
    assert!(ok && err.contains("anneals to zero at step 8"), "{err}");
    assert_eq!(rates(&out).last().unwrap().1, 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

/// `--proprio-noise S`: the run's config records it, the loss of a later step (same
/// seed and data; the first steps are the same, as the zero-initialised adaLN modulations
/// pass no gradient to the proprio embedding at first) changes with it, `modar info` names it, and a negative value is
/// refused naming the field.
#[test]
fn proprio_noise_is_recorded_changes_the_training_loss_and_is_shown_by_info() {
    let (dir, data, config) = setup("proprio");
    let last_loss = |out: &Path| -> f64 {
        let v = train_lines(out).pop().unwrap();
        assert_eq!(v["step"], 4, "{v}");
        v["loss"].as_f64().unwrap()
    };
    let (plain, noisy) = (dir.join("plain"), dir.join("noisy"));
    let (ok, _, err) = train(&config, &data, &plain, 4, &[]);
    assert!(ok, "{err}");
    let (ok, _, err) = train(&config, &data, &noisy, 4, &["--proprio-noise", "0.5"]);
    assert!(ok, "{err}");
    let (a, b) = (last_loss(&plain), last_loss(&noisy));
    assert!((a - b).abs() > 1e-6, "the same loss at step 4 ({a}) with and without proprio noise");
    let ckpt = |out: &Path| out.join("checkpoints/step-00000004.safetensors");
    assert_eq!(Checkpoint::load(&ckpt(&noisy)).unwrap().config.train.proprio_noise, 0.5);
    let info = |out: &Path| {
        let (ok, info, err) = run_modar(&["info", "--checkpoint", ckpt(out).to_str().unwrap()]);
        assert!(ok, "{err}");
        info
    };
    assert!(info(&noisy).contains("training augmentation: proprio input + N(0, 0.5^2)"), "{}", info(&noisy));
    assert!(!info(&plain).contains("augmentation"), "{}", info(&plain));
    let (ok, _, err) = train(&config, &data, &dir.join("bad"), 2, &["--proprio-noise=-0.1"]);
    assert!(!ok && err.contains("train.proprio_noise") && err.contains("-0.1"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Largest absolute difference between two weight sets' common tensors.
fn max_diff(a: &modar_core::checkpoint::TensorSet, b: &modar_core::checkpoint::TensorSet) -> f32 {
    a.iter()
        .map(|(name, w)| (w - &b[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap())
        .fold(0.0, f32::max)
}

/// `--init EXPORT`: a new run (step 0, new optimizer) that starts at an export's weights
/// and normalization statistics, not at the seed's random weights; a config of other
/// shapes is refused naming the file, and --init cannot be combined with --resume.
#[test]
fn fine_tuning_starts_from_the_exported_weights() {
    let (dir, data, config) = setup("init");
    let base = dir.join("base");
    let (ok, _, err) = train(&config, &data, &base, 6, &[]);
    assert!(ok, "{err}");
    let export = dir.join("base.safetensors");
    let ckpt = base.join("checkpoints/step-00000006.safetensors");
    let (ok, _, err) =
        run_modar(&["export", "--checkpoint", ckpt.to_str().unwrap(), "--out", export.to_str().unwrap()]);
    assert!(ok, "{err}");
    let exported = Checkpoint::load(&export).unwrap();
    // One step at a negligible rate: the fine-tuned weights are the export's, the fresh
    // run's (same seed) are not.
    let (tuned, fresh) = (dir.join("tuned"), dir.join("fresh"));
    let init = ["--init", export.to_str().unwrap()];
    let (ok, _, err) = run_modar(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        tuned.to_str().unwrap(),
        "--steps",
        "1",
        "--lr",
        "1e-9",
        init[0],
        init[1],
    ]);
    assert!(ok && err.contains("fine-tuning from"), "{err}");
    let (ok, _, err) = train(&config, &data, &fresh, 1, &["--lr", "1e-9"]);
    assert!(ok, "{err}");
    let load = |p: &Path| Checkpoint::load(&p.join("checkpoints/step-00000001.safetensors")).unwrap();
    let (t, f) = (load(&tuned), load(&fresh));
    assert_eq!(t.state.step, 1);
    assert!(max_diff(&t.weights, &exported.weights) < 1e-6, "{}", max_diff(&t.weights, &exported.weights));
    assert!(max_diff(t.ema.as_ref().unwrap(), &exported.weights) < 1e-6);
    assert!(max_diff(&f.weights, &exported.weights) > 1e-4, "the check could not tell the two apart");
    assert_eq!(t.stats, exported.stats);
    // The run folder's statistics are the export's, not recomputed from the episodes.
    let saved = modar_core::model::NormStats::load(&tuned.join("stats.json")).unwrap();
    assert_eq!(Some(saved), exported.stats);
    // Another architecture (a second tracks block): refused, naming the file.
    let wide = dir.join("wide.toml");
    std::fs::write(
        &wide,
        std::fs::read_to_string(&config).unwrap().replace("tracks = { blocks = 1", "tracks = { blocks = 2"),
    )
    .unwrap();
    let (ok, _, err) = train(&wide, &data, &dir.join("wide"), 1, &init);
    assert!(!ok && err.contains("base.safetensors") && err.contains("that the model needs"), "{err}");
    let (ok, _, err) = train(&config, &data, &tuned, 2, &["--resume", init[0], init[1]]);
    assert!(!ok && err.contains("--init"), "{err}");
    // The run records where it started, and `modar info` says so.
    assert_eq!(t.state.init_from.len(), 1);
    assert_eq!((t.state.init_from[0].step, t.state.init_from[0].observation), (6, None));
    assert!(f.state.init_from.is_empty());
    let tuned_ckpt = tuned.join("checkpoints/step-00000001.safetensors");
    let (ok, out, err) = run_modar(&["info", "--checkpoint", tuned_ckpt.to_str().unwrap()]);
    assert!(ok && out.contains("fine-tuned from") && out.contains("base.safetensors at step 6"), "{out}{err}");

    // Into a 112x112 config on the same 4x4 grid (28 px patches): the patch weights are
    // resampled, everything else is the export's; another grid and another patch side at
    // once are refused.
    let text = std::fs::read_to_string(&config).unwrap();
    let big = dir.join("big.toml");
    std::fs::write(&big, text.replace("[model]\n", "[model]\nimage_height = 112\nimage_width = 112\npatch = 28\n"))
        .unwrap();
    let grown = dir.join("grown");
    let (ok, _, err) = train(&big, &data, &grown, 1, &["--lr", "1e-9", init[0], init[1]]);
    assert!(ok && err.contains("resampled its patch weights from 56x56 px in 14 px patches"), "{err}");
    let g = load(&grown);
    assert_eq!(g.weights["embed.input.rgb.weight"].dims()[1], 3 * 28 * 28);
    assert_eq!(g.weights["heads.depth.out.bias"].dims(), [28 * 28]);
    let resampled = |n: &str| {
        ["rgb", "depth"]
            .iter()
            .any(|m| n == format!("embed.input.{m}.weight") || n.starts_with(&format!("heads.{m}.out.")))
    };
    let kept = |set: &modar_core::checkpoint::TensorSet| -> modar_core::checkpoint::TensorSet {
        set.iter().filter(|(n, _)| !resampled(n)).map(|(n, t)| (n.clone(), t.clone())).collect()
    };
    assert_eq!(kept(&g.weights).len() + 6, g.weights.len());
    assert!(max_diff(&kept(&g.weights), &kept(&exported.weights)) < 1e-6);
    assert_eq!(g.state.init_from[0].observation, Some([56, 56, 14]));
    let fine = dir.join("fine.toml");
    std::fs::write(&fine, text.replace("[model]\n", "[model]\nimage_height = 224\nimage_width = 224\npatch = 28\n"))
        .unwrap();
    let (ok, _, err) = train(&fine, &data, &dir.join("fine"), 1, &init);
    assert!(!ok && err.contains("base.safetensors") && err.contains("not both"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// (step, loss) of every training line of a run's metrics.
fn losses(out: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

#[test]
fn resumed_training_repeats_the_uninterrupted_run() {
    let (dir, data, config) = setup("resume");
    let (straight, split) = (dir.join("straight"), dir.join("split"));
    let (ok, _, err) = train(&config, &data, &straight, 6, &["--checkpoint-every-steps", "3"]);
    assert!(ok, "{err}");
    let (ok, _, err) = train(&config, &data, &split, 4, &["--checkpoint-every-steps", "3"]);
    assert!(ok, "{err}");
    // without --resume an existing run is never overwritten
    let (ok, _, err) = train(&config, &data, &split, 6, &[]);
    assert!(!ok && err.contains("--resume"), "{err}");
    let (ok, _, err) = train(&config, &data, &split, 6, &["--resume", "--checkpoint-every-steps", "3"]);
    assert!(ok, "{err}");
    assert!(err.contains("resuming") && err.contains("step 4"), "{err}");
    let (a, b) = (losses(&straight), losses(&split));
    assert_eq!(a.len(), 6);
    assert_eq!(a, b, "losses per step differ after resume (metrics of repeated steps must be replaced)");
    let load = |p: PathBuf| Checkpoint::load(&p).unwrap();
    let (x, y) = (
        load(straight.join("checkpoints/step-00000006.safetensors")),
        load(split.join("checkpoints/step-00000006.safetensors")),
    );
    for (name, w) in &x.weights {
        let d = (w - &y.weights[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0, "{name}");
    }
    assert!(split.join("checkpoints/best.safetensors").exists());

    // the checkpoint drives `modar info` and `modar sample` on a real episode frame
    let ckpt = split.join("checkpoints/step-00000006.safetensors");
    let (ok, out, err) = run_modar(&["info", "--checkpoint", ckpt.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("step 6, 24 samples seen") && out.contains("weights + EMA + AdamW moments"), "{out}");
    let episode = data.join("episode_0000.mcap");
    let (ok, out, err) = run_modar(&[
        "sample",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episode",
        episode.to_str().unwrap(),
        "--frame",
        "5",
    ]);
    assert!(ok, "{err}");
    for stream in ["tracks", "dino", "depth", "rgb", "actions"] {
        let line =
            out.lines().skip_while(|l| !l.starts_with("error against")).find(|l| l.trim_start().starts_with(stream));
        let value: f64 =
            line.and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
        assert!(value.is_finite() && value >= 0.0, "{stream}: {out}");
    }
    let (ok, _, err) = run_modar(&["sample", "--checkpoint", episode.to_str().unwrap()]);
    assert!(!ok && err.contains("episode_0000.mcap") && err.contains("not a safetensors file"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Newest (step, path) among the periodic checkpoints.
fn periodic(out: &Path) -> Vec<(u64, PathBuf)> {
    let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(out.join("checkpoints"))
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let step = name.strip_prefix("step-")?.strip_suffix(".safetensors")?.parse().ok()?;
                    Some((step, e.path()))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn kill_9_loses_at_most_one_interval_and_never_leaves_a_partial_checkpoint() {
    let (dir, data, config) = setup("kill");
    let out = dir.join("run");
    let mut resumed = false;
    for (cycle, delay_ms) in [0u64, 5, 11].into_iter().enumerate() {
        let mut cmd = Command::new(modar_bin());
        cmd.args(["train", "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", "1000"]);
        cmd.args(["--checkpoint-every-steps", "1", "--val-every-steps", "0"]);
        if resumed {
            cmd.arg("--resume");
        } else {
            cmd.args(["--config", config.to_str().unwrap()]);
        }
        let mut child = cmd.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
        let before = periodic(&out).last().map_or(0, |c| c.0);
        let t = Instant::now();
        while periodic(&out).last().map_or(0, |c| c.0) < before + 2 {
            assert!(t.elapsed() < Duration::from_secs(120), "cycle {cycle}: no checkpoints appeared");
            std::thread::sleep(Duration::from_millis(5));
        }
        if cycle == 0 {
            // a second writer on the same run folder is refused, naming the first
            let (ok, _, err) = run_modar(&[
                "train",
                "--data",
                data.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--steps",
                "1000",
                "--resume",
            ]);
            assert!(!ok, "a second `modar train` on a folder in use started");
            assert!(
                err.contains(&format!("pid {}: modar train --out", child.id())) && err.contains("being written by"),
                "{err}"
            );
        }
        std::thread::sleep(Duration::from_millis(delay_ms));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        resumed = true;
        // every checkpoint file on disk is complete
        let ckpts = periodic(&out);
        for (step, path) in &ckpts {
            let c = Checkpoint::load(path).unwrap_or_else(|e| panic!("cycle {cycle}: {e}"));
            assert_eq!(c.state.step, *step);
        }
        // and at most one step (the interval) of logged training is lost
        let last_logged = losses(&out).last().unwrap().0;
        let newest = ckpts.last().unwrap().0;
        assert!(last_logged <= newest + 1, "cycle {cycle}: logged {last_logged}, newest checkpoint {newest}");
    }
    let newest = periodic(&out).last().unwrap().0;
    let target = (newest + 2).to_string();
    let (ok, _, err) = run_modar(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        &target,
        "--resume",
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("took over a lock left by a process that is gone"), "the killed run's lock is stale: {err}");
    let steps: Vec<u64> = losses(&out).iter().map(|l| l.0).collect();
    assert_eq!(steps, (1..=newest + 2).collect::<Vec<_>>(), "one metrics line per step, none repeated");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_saved_training_log_holds_every_step_and_every_validation() {
    let (dir, data, config) = setup("rerun");
    let out = dir.join("run");
    let rrd = dir.join("train.rrd");
    let (ok, stdout, err) =
        train(&config, &data, &out, 6, &["--val-every-steps", "3", "--save", rrd.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(stdout.contains("wrote") && stdout.contains("train.rrd"), "{stdout}");
    let t = rrd::times(&rrd, "train_step");
    let every: std::collections::BTreeSet<i64> = (1..=6).collect();
    for e in ["train/loss/total", "train/loss/actions", "train/loss/rgb", "train/lr", "train/grad_norm"] {
        assert_eq!(t.get(&format!("/{e}")), Some(&every), "{e}: {:?}", t.keys().collect::<Vec<_>>());
    }
    assert!(t.contains_key("/train/samples_per_sec") && t.contains_key("/train/data_wait_secs"));
    // Validation at 3 and at the final checkpoint (6), as in metrics.jsonl.
    let val: std::collections::BTreeSet<i64> = [3, 6].into();
    assert_eq!(t.get("/val/loss/total"), Some(&val));
    assert_eq!(t.get("/val/loss/depth"), Some(&val));
    // The Rerun log and metrics.jsonl agree on the losses' steps.
    assert_eq!(losses(&out).iter().map(|l| l.0 as i64).collect::<std::collections::BTreeSet<_>>(), every);
}

#[test]
fn periodic_inspections_log_the_held_out_frames_at_their_steps() {
    let (dir, data, config) = setup("inspect");
    let out = dir.join("run");
    let rrd = dir.join("train.rrd");
    let (ok, _, err) = train(&config, &data, &out, 2, &["--inspect-every", "2"]);
    assert!(!ok && err.contains("--inspect-every") && err.contains("--save"), "{err}");
    let (ok, stdout, err) = train(&config, &data, &out, 4, &["--inspect-every", "2", "--save", rrd.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(stdout.contains("inspection at step 2") && stdout.contains("inspection at step 4"), "{stdout}");
    let t = rrd::times(&rrd, "train_step");
    let inspected: std::collections::BTreeSet<i64> = [0, 2, 4].into();
    let roots: Vec<&String> =
        t.keys().filter(|k| k.starts_with("/inspect/") && k.ends_with("/pred/rgb/t+8/x_hat")).collect();
    assert!(!roots.is_empty(), "{:?}", t.keys().collect::<Vec<_>>());
    for r in &roots {
        assert_eq!(t.get(*r), Some(&inspected), "{r}");
    }
    let errors: Vec<&String> = t.keys().filter(|k| k.starts_with("/inspect_error/") && k.ends_with("/rgb")).collect();
    assert_eq!(errors.len(), roots.len(), "{errors:?}");
    assert_eq!(t.get("/train/inspect_secs"), Some(&inspected));
    // The inspections keep `modar inspect`'s layout: every denoising step of every stream.
    let d = rrd::times(&rrd, "denoise_step");
    let steps = &d[roots[0].as_str()];
    assert!(steps.len() > 2, "{steps:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_viewer_that_is_not_there_does_not_stall_training() {
    let (dir, data, config) = setup("noviewer");
    let out = dir.join("run");
    // A port nobody listens on (bound, then released).
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    // An inspection every step queues far more messages than Rerun's own gRPC sink holds
    // before it blocks (about 100): without the non-blocking viewer sink this hangs, so
    // the run is killed (and the test fails) after a generous deadline.
    let mut child = Command::new(modar_bin())
        .args(["train", "--config", config.to_str().unwrap(), "--data", data.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap(), "--steps", "100", "--val-every-steps", "0"])
        .args(["--inspect-every", "1", "--connect", &url])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(240) {
            child.kill().ok();
            panic!("training with an absent viewer did not finish in 240 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let output = child.wait_with_output().unwrap();
    let (stdout, err) = (String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "{err}");
    assert!(stdout.contains("done: step 100"), "{stdout}");
    assert!(err.contains("warning") && err.contains("viewer"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `--val-data`: every --data episode trains, the other folder validates, and a folder
/// that shares an episode with the training data is refused.
#[test]
fn a_validation_folder_apart_from_the_training_data() {
    let (dir, data, config) = setup("valdata");
    let val = dir.join("val");
    synth_episodes(&val, 2, 30, false);
    let out = dir.join("run");
    let (ok, stdout, err) =
        train(&config, &data, &out, 2, &["--val-data", val.to_str().unwrap(), "--val-every-steps", "2"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("4 training episodes") && stdout.contains("2 validation episodes"), "{stdout}");
    let vals: Vec<serde_json::Value> = std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "val")
        .collect();
    assert!(!vals.is_empty() && vals.iter().all(|v| v["loss"].as_f64().is_some_and(f64::is_finite)), "{vals:?}");
    // the validation folder may not hold a training episode (a link to one counts)
    let first = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .unwrap();
    std::os::unix::fs::symlink(&first, val.join("linked.mcap")).unwrap();
    let (ok, _, err) = train(&config, &data, &dir.join("run2"), 2, &["--val-data", val.to_str().unwrap()]);
    assert!(!ok && err.contains("is also a training episode"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Training onto a disk that fills: a clear error naming the checkpoint, no partial file
/// left taking the space, the last good checkpoint loadable, and `--resume` (once there is
/// room) continuing with one metrics line per step.
#[test]
fn a_full_disk_stops_training_with_the_path_and_resume_continues() {
    let (dir, data, config) = setup("fulldisk");
    // a micro checkpoint (weights, EMA, AdamW moments) is about 10.7 MB: two fit in 25 MB
    let Some(disk) = SmallDisk::mount("train", "25M") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    let out = disk.0.join("run");
    let (ok, _, err) = train(&config, &data, &out, 40, &["--checkpoint-every-steps", "1", "--val-every-steps", "0"]);
    assert!(!ok, "training onto a full disk reported success");
    assert!(err.contains("No space left on device") && err.contains("/checkpoints/step-"), "{err}");
    let files: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(files.iter().all(|f| !f.ends_with(".tmp")), "a partial checkpoint was left taking the space: {files:?}");
    let good = periodic(&out);
    let (last, path) = good.last().cloned().expect("one checkpoint was written before the disk filled");
    assert_eq!(Checkpoint::load(&path).unwrap().state.step, last);
    disk.resize("200M");
    let target = last + 3;
    let (ok, _, err) = train(&config, &data, &out, target, &["--resume", "--checkpoint-every-steps", "1"]);
    assert!(ok, "{err}");
    let steps: Vec<u64> = losses(&out).iter().map(|l| l.0).collect();
    assert_eq!(steps, (1..=target).collect::<Vec<_>>(), "one metrics line per step after the resume");
    drop(disk);
    std::fs::remove_dir_all(&dir).ok();
}

/// `--nodes 2`: two processes meet through a rendezvous file and train one run. Node 0
/// writes the run (its samples count both nodes' batches), node 1 writes nothing; a
/// resumed node 0 hands its checkpoint to a node 1 started without any config.
#[test]
fn two_processes_train_one_run_through_a_rendezvous_file() {
    let (dir, data, config) = setup("nodes");
    let (out, elsewhere) = (dir.join("run"), dir.join("node-1-out"));
    let rendezvous = format!("file:{}", dir.join("rendezvous").display());
    let node = |rank: &str, steps: &str, out: &Path, first: bool| {
        let mut cmd = Command::new(modar_bin());
        cmd.args(["train", "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", steps]);
        cmd.args(["--nodes", "2", "--node-rank", rank, "--rendezvous", &rendezvous, "--cpu-ranks", "1"]);
        cmd.args(["--join-timeout", "120"]);
        if rank == "0" {
            cmd.args(if first { vec!["--config", config.to_str().unwrap()] } else { vec!["--resume"] });
        }
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
    };
    for (steps, first) in [("6", true), ("8", false)] {
        // Node 1 first: it waits for node 0's address to appear.
        let one = node("1", steps, &elsewhere, first);
        let zero = node("0", steps, &out, first);
        let (zero, one) = (zero.wait_with_output().unwrap(), one.wait_with_output().unwrap());
        let text = |o: &std::process::Output| {
            format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
        };
        assert!(zero.status.success(), "node 0: {}", text(&zero));
        assert!(one.status.success(), "node 1: {}", text(&one));
        assert!(text(&one).contains(&format!("node 1: done at step {steps}")), "{}", text(&one));
        assert!(text(&zero).contains("all 2 nodes joined"), "{}", text(&zero));
        let ckpt = Checkpoint::load(&periodic(&out).last().unwrap().1).unwrap();
        let steps: u64 = steps.parse().unwrap();
        assert_eq!(ckpt.state.step, steps);
        // Each node steps on 2 of batch_size 4: the schedule counts both.
        assert_eq!(ckpt.state.samples_seen, 4 * steps);
    }
    assert!(!elsewhere.exists(), "node 1 wrote its --out");
    assert!(!dir.join("rendezvous").exists(), "the rendezvous file outlived the rendezvous");
    // The two-node run is not node 0's run alone: node 1's gradients moved the weights.
    let alone = dir.join("alone");
    let (ok, _, err) = train(&config, &data, &alone, 6, &["--cpu-ranks", "1"]);
    assert!(ok, "{err}");
    let two = Checkpoint::load(&out.join("checkpoints").join("step-00000006.safetensors")).unwrap();
    let one = Checkpoint::load(&periodic(&alone).last().unwrap().1).unwrap();
    assert!(max_diff(&two.weights, &one.weights) > 1e-6);
    // A launch missing its rendezvous, or a rank without nodes, says what to give.
    let (ok, _, err) = train(&config, &data, &dir.join("x"), 2, &["--nodes", "2"]);
    assert!(!ok && err.contains("--rendezvous tcp://HOST:PORT"), "{err}");
    let (ok, _, err) = train(&config, &data, &dir.join("y"), 2, &["--node-rank", "1"]);
    assert!(!ok && err.contains("--node-rank 1 needs --nodes 2"), "{err}");
    let (ok, _, err) = train(&config, &data, &dir.join("z"), 2, &["--nodes", "2", "--rendezvous", "host:1"]);
    assert!(!ok && err.contains("expected tcp://HOST:PORT"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
