//! End-to-end tests of the `modar` binary: what a user types, what they read back.
#![allow(clippy::unwrap_used)]

use modar_tests::run_modar;

fn parameters(stdout: &str) -> usize {
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("parameters: "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no `parameters: N` line in:\n{stdout}"))
}

#[test]
fn info_reports_the_paper_parameter_count() {
    let (ok, out, err) = run_modar(&["info", "--preset", "paper", "--modalities", "tracks,dino,depth"]);
    assert!(ok, "{err}");
    let n = parameters(&out) as f64;
    assert!((n - 30.1e6).abs() / 30.1e6 < 0.05, "{n}");
    for stream in ["tracks", "dino", "depth", "actions"] {
        assert!(out.lines().any(|l| l.trim_start().starts_with(stream)), "no {stream} line:\n{out}");
    }
    assert!(!out.contains("  rgb "), "rgb is not predicted:\n{out}");
    // tracks: 192 queries x 2 future times; actions: 16 steps x 14 dims.
    assert!(out.contains("tracks   tokens  384 x    3"), "{out}");
    assert!(out.contains("actions  tokens   16 x   14"), "{out}");
}

#[test]
fn modality_subset_and_formulation_change_the_model() {
    let (_, full, _) = run_modar(&["info", "--preset", "tiny"]);
    let (ok, only, err) = run_modar(&["info", "--preset", "tiny", "--formulation", "action-only"]);
    assert!(ok, "{err}");
    assert!(parameters(&only) < parameters(&full));
    assert!(only.contains("training sequence: 2 segments"), "{only}");
    assert!(full.contains("training sequence: 10 segments"), "{full}");
    // The objective tells two checkpoints apart: context noise and per-stream timesteps
    // for ModAR, one shared timestep and no context for Action-only.
    assert!(full.contains("context noise beta 0.5 (tau_ctx ~ U(0.5, 1))"), "{full}");
    assert!(full.contains("tracks (0, 1), dino (-2, 1), depth (-1, 1.6), rgb (-1, 1), actions (-1, 1)"), "{full}");
    assert!(only.contains("no context copies") && only.contains("one shared by every stream (-1, 1)"), "{only}");
}

#[test]
fn a_config_file_overrides_its_preset() {
    let dir = std::env::temp_dir().join(format!("modar-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("good.toml");
    std::fs::write(&good, "preset = \"tiny\"\n[model]\ndepth = 1\n").unwrap();
    let (ok, out, err) = run_modar(&["info", "--config", good.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("trunk: 1 blocks x width 128"), "{out}");

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "preset = \"tiny\"\n[model]\nheads = 3\n").unwrap();
    let (ok, _, err) = run_modar(&["info", "--config", bad.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("bad.toml") && err.contains("not divisible by heads 3"), "{err}");
    assert!(!err.contains("panicked"), "{err}");

    let (ok, _, err) = run_modar(&["info", "--config", dir.join("missing.toml").to_str().unwrap()]);
    assert!(!ok && err.contains("missing.toml"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unknown_modality_is_a_clear_error() {
    let (ok, _, err) = run_modar(&["info", "--preset", "tiny", "--modalities", "tracks,lidar"]);
    assert!(!ok);
    assert!(err.contains("unknown modality `lidar`") && err.contains("tracks, dino, depth, rgb"), "{err}");
}

#[test]
fn loss_pass_reports_every_stream_and_trains_down() {
    let (ok, out, err) =
        run_modar(&["loss", "--preset", "tiny", "--batch", "2", "--train-steps", "30", "--lr", "2e-3"]);
    assert!(ok, "{err}");
    let total = |line: &str| -> f32 {
        line.split("loss ").nth(1).and_then(|s| s.split_whitespace().next()).and_then(|v| v.parse().ok()).unwrap()
    };
    let first = out.lines().find(|l| l.starts_with("initial:")).map(total).unwrap();
    let last = out.lines().rfind(|l| l.starts_with("step ")).map(total).unwrap();
    for s in ["tracks", "dino", "depth", "rgb", "actions"] {
        assert!(out.contains(&format!("{s} ")), "{s} missing:\n{out}");
    }
    assert!(last < first / 2.0, "{first} -> {last}\n{out}");
}

/// `--cpu-ranks 2` through the binary: the generated batch of 2 is one labeled and one
/// actionless sample, so each rank holds one kind, and the steps must still be one rank's
/// (the action term normalised over the whole batch). A count that does not split the
/// batch is refused, naming the flag.
#[test]
fn cpu_ranks_train_like_one_rank_and_a_bad_count_is_refused() {
    let losses = |ranks: &str| -> Vec<f32> {
        let (ok, out, err) =
            run_modar(&["loss", "--preset", "tiny", "--batch", "2", "--train-steps", "3", "--cpu-ranks", ranks]);
        assert!(ok, "{err}");
        let line = out.lines().find(|l| l.starts_with("step 3:")).unwrap_or_else(|| panic!("{out}"));
        line.split(|c: char| c == '(' || c == ',' || c == ')')
            .filter_map(|part| part.split_whitespace().last()?.parse().ok())
            .collect()
    };
    let (one, two) = (losses("1"), losses("2"));
    assert_eq!(one.len(), 6, "{one:?}");
    for (a, b) in one.iter().zip(&two) {
        assert!((a - b).abs() <= 1e-3 * a.abs().max(1.0), "one rank {one:?} against two {two:?}");
    }
    let (ok, _, err) =
        run_modar(&["loss", "--preset", "tiny", "--batch", "2", "--train-steps", "1", "--cpu-ranks", "3"]);
    assert!(!ok && err.contains("--cpu-ranks 3") && err.contains("batch size 2"), "{err}");
}

#[test]
fn sample_runs_every_phase_of_the_plan() {
    let (ok, out, err) = run_modar(&["sample", "--preset", "tiny", "--steps", "2"]);
    assert!(ok, "{err}");
    assert!(out.contains("network evaluations: 10"), "{out}");
    for s in ["tracks", "dino", "depth", "rgb", "actions"] {
        assert!(out.lines().any(|l| l.trim_start().starts_with(s) && l.contains("2 steps")), "{s}:\n{out}");
    }
    let (ok, out, err) = run_modar(&["sample", "--preset", "tiny", "--steps", "2", "--formulation", "unified"]);
    assert!(ok, "{err}");
    assert!(out.contains("network evaluations: 2"), "{out}");
}

#[test]
fn data_inspect_summarises_episodes_and_names_bad_files() {
    use modar_core::data::episode::{EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame};
    let dir = std::env::temp_dir().join(format!("modar-data-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (i, labeled) in [true, false, true].into_iter().enumerate() {
        let meta = EpisodeMeta {
            format_version: FORMAT_VERSION,
            task: if i == 1 { "stack".into() } else { "lift".into() },
            labeled,
            joint_names: (0..14).map(|j| format!("j{j}")).collect(),
            control_rate_hz: 10.0,
            camera: None,
            has_rgb: false,
            has_depth: false,
            has_proprio: labeled,
            dino_shape: Some([2, 1, 1]),
            track_grids: vec![],
            track_offsets: vec![8, 16],
            units: Default::default(),
            rollout: None,
            takeover: None,
            source: None,
        };
        let mut w = EpisodeWriter::create(&dir.join(format!("ep{i}.mcap")), &meta).unwrap();
        for _ in 0..(5 + i) {
            let v = labeled.then(|| vec![0.5f32; 14]);
            let dino = Some(vec![0.25f32, -1.0]);
            w.write_frame(&Frame { proprio: v.clone(), action: v, dino, ..Default::default() }).unwrap();
        }
        w.finish().unwrap();
    }
    let (ok, out, err) = run_modar(&["data", "inspect", dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("episodes: 3 (2 labeled, 1 actionless), frames: 18"), "{out}");
    assert!(out.lines().any(|l| l.contains("lift") && l.contains("2 episodes")), "{out}");
    let (ok, out, err) = run_modar(&["data", "stats", dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("3 episodes, 18 frames: actions 14 dims, proprio 14 dims, depth absent, dino 2 dims"),
        "{out}"
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["dino"]["mean"][0].as_f64(), Some(0.25));
    assert_eq!(stats["dino"]["std"][1].as_f64(), Some(0.0));
    assert_eq!(stats["actions"]["count"].as_u64(), Some(12), "only labeled frames have actions");
    std::fs::write(dir.join("zz-broken.mcap"), b"not an mcap").unwrap();
    let (ok, _, err) = run_modar(&["data", "inspect", dir.to_str().unwrap()]);
    assert!(!ok && err.contains("zz-broken.mcap") && !err.contains("panicked"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn synthetic_episodes_feed_the_dataset_benchmark() {
    let dir = std::env::temp_dir().join(format!("modar-synth-{}", std::process::id()));
    let d = dir.to_str().unwrap();
    let (ok, out, err) =
        run_modar(&["data", "synth", "--out", d, "--episodes", "2", "--frames", "20", "--preset", "tiny", "--mixed"]);
    assert!(ok && out.contains("wrote 2 episodes of 20 frames (56x56)"), "{out}{err}");
    let (ok, out, err) = run_modar(&["data", "bench", d, "--preset", "tiny", "--batch", "4", "--steps", "3"]);
    assert!(ok, "{err}");
    assert!(out.contains("(20 labeled + 20 actionless windows)") && out.contains("windows/s"), "{out}");
    // A config instead of a preset (the simulator's config leaves DINO out).
    let sim_config = &std::path::Path::new(env!("MODAR_ROOT")).join("configs/tiny-sim.toml").display().to_string();
    let (ok, out, err) = run_modar(&["data", "bench", d, "--config", sim_config, "--batch", "4", "--steps", "2"]);
    assert!(ok && out.contains("windows/s"), "{out}{err}");
    // Paper-grid tracks cannot feed a tiny model: the error names the file and the grid.
    let (ok, out, _) =
        run_modar(&["data", "synth", "--out", d, "--episodes", "1", "--frames", "20", "--preset", "paper"]);
    assert!(ok, "{out}");
    let (ok, _, err) = run_modar(&["data", "bench", d, "--preset", "tiny", "--batch", "2", "--steps", "2"]);
    assert!(!ok && err.contains("episode_0000.mcap") && err.contains("4x4 grid"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
