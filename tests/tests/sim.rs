//! `modar sim` end to end: tasks listed, demonstrations recorded and readable, the
//! expert evaluated in closed loop, a checkpoint's rollouts logged to Rerun and recorded
//! as episodes that `modar inspect` opens, bad inputs named.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;

use modar_tests::{decode_video_frame, run_modar};

mod rrd;

#[test]
fn record_then_inspect_then_evaluate() {
    let (ok, out, err) = run_modar(&["sim", "tasks"]);
    assert!(ok, "{err}");
    for t in ["lift", "place_in_bin", "press_buttons"] {
        assert!(out.lines().any(|l| l.starts_with(t)), "{out}");
    }
    let dir = std::env::temp_dir().join(format!("modar-cli-sim-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let d = dir.to_str().unwrap();
    let (ok, out, err) = run_modar(&["sim", "record", "--task", "lift", "--episodes", "2", "--out", d, "--seed", "40"]);
    assert!(ok, "{err}");
    assert!(out.contains("lift: wrote 2 episodes"), "{out}");
    let (ok, _, err) = run_modar(&[
        "sim",
        "record",
        "--task",
        "press_buttons",
        "--episodes",
        "1",
        "--out",
        d,
        "--actionless",
        "--grids",
        "4x4",
    ]);
    assert!(ok, "{err}");
    let (ok, out, err) = run_modar(&["data", "inspect", d]);
    assert!(ok, "{err}");
    assert!(out.contains("episodes: 3 (2 labeled, 1 actionless)"), "{out}");
    assert!(out.contains("/tracks/12x16 /tracks/4x4"), "{out}");

    let json = dir.join("eval.jsonl");
    let (ok, out, err) =
        run_modar(&["sim", "eval", "--task", "all", "--episodes", "3", "--json", json.to_str().unwrap()]);
    assert!(ok, "{err}");
    for t in ["lift", "place_in_bin", "press_buttons"] {
        let line = out.lines().find(|l| l.starts_with(t)).unwrap_or_else(|| panic!("{out}"));
        // 3/3 successes: the 95 % Wilson interval is 44-100 %.
        assert!(line.contains("3/3") && line.contains("44-100%"), "{line}");
    }
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(&json).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0]["successes"], 3);
    assert_eq!(rows[0]["failed_seeds"], serde_json::json!([]), "{}", rows[0]);
    assert!(rows[0]["context_tau"].is_null(), "the expert samples nothing: {}", rows[0]);
    assert!(rows[0]["action_samples"].is_null() && rows[0]["replan_every"] == 16, "{}", rows[0]);
    let lo = rows[0]["wilson95"][0].as_f64().unwrap();
    assert!((lo - 0.4385).abs() < 1e-3, "{lo}");
    // Each episode's layout and grasp: the expert's grasps land on the cube; the buttons
    // task has buttons and no grasp.
    for row in &rows[..2] {
        let eps = row["per_episode"].as_array().unwrap();
        assert_eq!(eps.len(), 3, "{row}");
        for (k, e) in eps.iter().enumerate() {
            assert_eq!(e["seed"], 1_000_000 + k, "{e}");
            assert_eq!(e["success"], true, "{e}");
            assert_eq!(e["cube"].as_array().map(Vec::len), Some(3), "{e}");
            let off: Vec<f64> = e["grasp_offset_cm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!(off[0].hypot(off[1]) < 1.0, "{e}");
        }
        assert!(row["grasp_xy_cm_median"].as_f64().is_some_and(|c| c < 1.0), "{row}");
    }
    assert!(rows[1]["per_episode"][0]["bin"].is_array(), "{}", rows[1]);
    let press = &rows[2]["per_episode"][0];
    assert!(press["buttons"].is_array() && press["grasp_offset_cm"].is_null() && press["cube"].is_null(), "{press}");
    assert!(rows[2]["grasp_xy_cm_median"].is_null(), "{}", rows[2]);
    let lift = out.lines().find(|l| l.starts_with("lift")).unwrap();
    let press = out.lines().find(|l| l.starts_with("press_buttons")).unwrap();
    assert!(out.contains("grasp cm") && press.split_whitespace().nth(5) == Some("-"), "{out}");
    assert!(lift.split_whitespace().nth(5).and_then(|c| c.parse::<f64>().ok()).is_some_and(|c| c < 1.0), "{lift}");
    let (ok, _, err) = run_modar(&["sim", "eval", "--episodes", "1", "--replan-every", "17"]);
    assert!(!ok && err.contains("--replan-every must be 1 to 16"), "{err}");
    let (ok, _, err) = run_modar(&["sim", "record", "--task", "juggle", "--episodes", "1", "--out", d]);
    assert!(!ok && err.contains("unknown task `juggle`"), "{err}");
    let (ok, _, err) =
        run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--out", d, "--urdf", "/nonexistent/r.urdf"]);
    assert!(!ok && err.contains("/nonexistent/r.urdf"), "{err}");

    // The expert taking over from the embedded default part-way; bad handovers are named.
    let ckpt = std::path::Path::new(env!("MODAR_ROOT")).join("assets/default/tiny-sim.safetensors");
    let ckpt = ckpt.to_str().unwrap();
    let tk = dir.join("takeover");
    let tk = tk.to_str().unwrap();
    let record_lift = |extra: &[&str]| {
        let mut args = vec!["sim", "record", "--task", "lift", "--episodes", "1", "--out", tk];
        args.extend(extra);
        run_modar(&args)
    };
    let (ok, out, err) = record_lift(&["--seed", "40", "--grids", "4x4", "--takeover", ckpt, "--handover", "16"]);
    assert!(ok, "{err}");
    assert!(out.contains("lift: wrote 1 episodes"), "{out}");
    let (ok, out, err) = run_modar(&["data", "inspect", tk]);
    assert!(ok, "{err}");
    assert!(out.contains("the scripted expert taking over from") && out.contains("at step 16 of seed 40"), "{out}");
    for (bad, why) in [("0", "at least 1"), ("16,x", "`x` is not a number")] {
        let (ok, _, err) = record_lift(&["--takeover", ckpt, "--handover", bad]);
        assert!(!ok && err.contains("--handover") && err.contains(why), "{bad}: {err}");
    }
    let (ok, _, err) = record_lift(&["--takeover", "/nonexistent/c.safetensors"]);
    assert!(!ok && err.contains("/nonexistent/c.safetensors"), "{err}");
    let (ok, _, err) = record_lift(&["--handover", "8"]);
    assert!(!ok && err.contains("--takeover"), "--handover without a policy to hand over from: {err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_checkpoints_rollout_is_logged_and_recorded_and_opens_in_inspect() {
    let dir = std::env::temp_dir().join(format!("modar-cli-rollout-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let ckpt = std::path::Path::new(env!("MODAR_ROOT")).join("assets/default/tiny-sim.safetensors");
    let (rrd_path, rec_dir, json) = (dir.join("eval.rrd"), dir.join("rollouts"), dir.join("eval.jsonl"));
    let video_dir = dir.join("videos");
    let args = [
        "sim",
        "eval",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--replan-every",
        "8",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--save",
        rrd_path.to_str().unwrap(),
        "--record",
        rec_dir.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--video",
        video_dir.to_str().unwrap(),
    ];
    let (ok, out, err) = run_modar(&args);
    assert!(ok, "{err}");
    assert!(out.contains("recorded 1 rollouts") && out.contains("eval.rrd"), "{out}");
    assert!(out.contains("wrote 1 rollout videos"), "{out}");
    // The JSON line names the context noise the policy sampled with (the default ships
    // 0.5) and the seeds it failed, which agree with its count.
    let row: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&json).unwrap().trim()).unwrap();
    assert_eq!(row["context_tau"], 0.5, "{row}");
    let failed = if row["successes"] == 1 { serde_json::json!([]) } else { serde_json::json!([1_000_000]) };
    assert_eq!(row["failed_seeds"], failed, "{row}");
    let (ok, tasks, _) = run_modar(&["sim", "tasks"]);
    assert!(ok);
    let max_steps: i64 = tasks
        .lines()
        .find(|l| l.starts_with("lift"))
        .and_then(|l| l.split_whitespace().nth(3))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{tasks}"));

    // the shipped default executes the medoid of 8 sampled chunks (and replans every 8
    // steps, which this run asked for explicitly)
    assert_eq!(
        (&row["action_samples"], &row["action_consensus"]),
        (&serde_json::json!(8), &serde_json::json!("medoid"))
    );
    // The mean of several action samples per chunk, shipped as a checkpoint's sampling
    // default (export --action-samples) and overridden per run; named in the table, the
    // JSON line and info; out of range refused.
    let avg = dir.join("avg.safetensors");
    let (ck, av) = (ckpt.to_str().unwrap(), avg.to_str().unwrap());
    let export_avg = |k: &str| run_modar(&["export", "--checkpoint", ck, "--out", av, "--action-samples", k]);
    let (ok, out, err) = export_avg("3");
    assert!(ok && out.contains("3 action sample(s) per chunk (medoid)"), "{out}{err}");
    let (ok, out, _) = run_modar(&["info", "--checkpoint", avg.to_str().unwrap()]);
    assert!(ok && out.contains("samples 3 action chunks per inference and executes their medoid"), "{out}");
    let json2 = dir.join("eval2.jsonl");
    let eval_avg = |extra: &[&str]| {
        let mut args =
            vec!["sim", "eval", "--task", "lift", "--episodes", "1", "--checkpoint", avg.to_str().unwrap(), "--json"];
        args.push(json2.to_str().unwrap());
        args.extend(extra);
        let (ok, out, err) = run_modar(&args);
        assert!(ok, "{err}");
        let row: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&json2).unwrap().trim()).unwrap();
        (out, row)
    };
    let (out, row2) = eval_avg(&[]);
    assert!(out.contains("medoid of 3 samples") && row2["action_samples"] == 3, "{out}{row2}");
    assert_eq!(row2["action_consensus"], "medoid", "{row2}");
    let (out, row2) = eval_avg(&["--action-consensus", "mean"]);
    assert!(out.contains("mean of 3 samples") && row2["action_consensus"] == "mean", "{out}{row2}");
    let (out, row2) = eval_avg(&["--action-samples", "1"]);
    assert!(!out.contains("mean of") && row2["action_samples"] == 1, "{out}{row2}");
    assert_eq!(row2["replan_every"], 8, "kept from the default it was exported from");
    // a replanning period shipped with the checkpoint (export --replan-every), overridden per run
    let (ok, out, err) = run_modar(&["export", "--checkpoint", ck, "--out", av, "--replan-every", "4"]);
    assert!(ok && out.contains("replan every 4 steps"), "{out}{err}");
    let (ok, out, _) = run_modar(&["info", "--checkpoint", av]);
    assert!(ok && out.contains("replans every 4 control steps"), "{out}");
    let (out, row2) = eval_avg(&[]);
    assert!(out.contains("replan every 4") && row2["replan_every"] == 4, "{out}{row2}");
    let (_, row2) = eval_avg(&["--replan-every", "16"]);
    assert_eq!(row2["replan_every"], 16, "{row2}");
    let (ok, _, err) = run_modar(&["export", "--checkpoint", ck, "--out", av, "--replan-every", "17"]);
    assert!(!ok && err.contains("sampling.replan_every"), "{err}");
    for bad in ["0", "65"] {
        let (ok, _, err) = run_modar(&["sim", "eval", "--episodes", "1", "--action-samples", bad]);
        assert!(!ok && err.contains("--action-samples"), "{bad}: {err}");
    }
    let (ok, _, err) = run_modar(&["sim", "eval", "--episodes", "1", "--action-consensus", "median"]);
    assert!(!ok && err.contains("`median` is not medoid or mean"), "{err}");
    let (ok, _, err) = export_avg("0");
    assert!(!ok && err.contains("sampling.action_samples"), "{err}");

    // The Rerun log: every step of the camera, robot and objects; a plan every 8 steps.
    let t = rrd::times(&rrd_path, "sim_step");
    let root = "/rollouts/lift_1000000";
    let every: BTreeSet<i64> = (0..max_steps).collect();
    for e in
        ["camera/rgb", "camera/depth", "scene/robot/right_hand", "scene/trail", "joints/measured/right_elbow", "gap_cm"]
    {
        assert_eq!(t.get(&format!("{root}/{e}")), Some(&every), "{e}: {:?}", t.keys().take(40).collect::<Vec<_>>());
    }
    assert!(t.keys().any(|k| k.starts_with(&format!("{root}/scene/objects/cube/"))), "the cube is drawn");
    let replans: BTreeSet<i64> = (0..max_steps).step_by(8).collect();
    assert_eq!(t.get(&format!("{root}/scene/plan/right")), Some(&replans));
    // The joint curves of each 16-step plan run 16 steps past the step it was made at.
    let planned = &t[&format!("{root}/joints/plan/right_elbow")];
    assert_eq!(planned.iter().max(), Some(&(max_steps - 8 + 15)));
    assert_eq!(t.get(&format!("{root}/outcome")), Some(&BTreeSet::from([max_steps])));

    // The video: one frame per control step plus 1.5 s of outcome at 10 Hz, the camera
    // (2x) beside the predicted rgb at t+8 and t+16; its first frame's camera panel is the
    // recorded rollout's first frame, the banner at the end says the outcome in its colour.
    let mp4 = video_dir.join("lift_1000000.mp4");
    let (frames, width, height) = modar_views::video::probe(&mp4).unwrap();
    assert_eq!((frames, width, height), (max_steps as usize + 15, 3 * 448 + 4 * 8, 32 + 336 + 24 + 8));
    assert!(!video_dir.join("lift_1000000.mp4.partial").exists());
    let first = decode_video_frame(&mp4, 0, width, height);
    let last = decode_video_frame(&mp4, frames - 1, width, height);
    let recorded = modar_core::data::episode::read_episode(&rec_dir.join("lift_1000000.mcap")).unwrap();
    let cam = recorded.frames[0].rgb.as_ref().unwrap();
    let (cw, ch) = (224, 168);
    let mut diff = 0.0;
    for y in 0..ch {
        for x in 0..cw {
            for k in 0..3 {
                let v = first[((32 + 2 * y) * width + 8 + 2 * x) * 3 + k] as f64;
                diff += (v - cam[(y * cw + x) * 3 + k] as f64).abs();
            }
        }
    }
    let mean = diff / (cw * ch * 3) as f64;
    assert!(mean < 6.0, "the camera panel differs from the recorded frame by {mean:.1} levels on average");
    let banner = &last[(4 * width + 2) * 3..(4 * width + 2) * 3 + 3];
    let want: [u8; 3] = if row["successes"] == 1 { [30, 140, 60] } else { [170, 40, 40] };
    assert!(banner.iter().zip(want).all(|(a, b)| (*a as i32 - b as i32).abs() < 24), "{banner:?} vs {want:?}");

    // The recorded episode: a rollout with a chunk on every 8th frame, and inspect opens it.
    let (ok, out, err) = run_modar(&["data", "inspect", rec_dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    let chunks = replans.len();
    assert!(out.contains("rollout of") && out.contains(&format!("{chunks} predicted chunks")), "{out}");
    assert!(out.contains(&format!("{max_steps} frames")), "{out}");
    let episode = rec_dir.join("lift_1000000.mcap");
    let insp = dir.join("insp.rrd");
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episode",
        episode.to_str().unwrap(),
        "--frame",
        "16",
        "--save",
        insp.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("lift_1000000.mcap frame 16") && out.contains("actions"), "{out}");
    let t = rrd::times(&insp, "denoise_step");
    assert!(t.keys().any(|k| k.starts_with("/pred/rgb/")), "{:?}", t.keys().collect::<Vec<_>>());
    std::fs::remove_dir_all(&dir).ok();
}

/// The fixture-size DINOv2 (`tests/fixtures/dino/small`, 32 channels).
fn dino_fixture() -> String {
    std::path::Path::new(env!("MODAR_ROOT")).join("tests/fixtures/dino/small/model.safetensors").display().to_string()
}

#[test]
fn the_paper_streams_run_on_simulated_episodes_with_dino_features() {
    let dir = std::env::temp_dir().join(format!("modar-sim-dino-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let data = dir.join("episodes");
    let d = data.to_str().unwrap();
    let weights = dino_fixture();
    // Record with features computed on the way.
    let (ok, out, err) = run_modar(&[
        "sim",
        "record",
        "--task",
        "lift",
        "--episodes",
        "2",
        "--out",
        d,
        "--seed",
        "3",
        "--dino-weights",
        &weights,
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("32 channels") && out.contains("frames/s"), "{out}");
    let (ok, out, err) = run_modar(&["data", "inspect", d]);
    assert!(ok, "{err}");
    assert_eq!(out.lines().filter(|l| l.contains("/features/dino")).count(), 2, "{out}");
    let (ok, out, _) = run_modar(&["data", "dino", d, "--weights", &weights]);
    assert!(ok && out.contains("0 episodes") && out.contains("2 already had them"), "{out}");

    // Train the paper's order (tracks -> DINO -> depth) a few steps, then inspect.
    let config = &std::path::Path::new(env!("MODAR_ROOT")).join("configs/tiny-sim-dino.toml").display().to_string();
    let run = dir.join("run");
    let (ok, out, err) =
        run_modar(&["train", "--data", d, "--config", config, "--out", run.to_str().unwrap(), "--steps", "2"]);
    assert!(ok, "{err}");
    assert!(out.contains("dino"), "{out}");
    let rrd = dir.join("dino.rrd");
    let ckpt = run.join("checkpoints/best.safetensors");
    let episode = data.join("lift_00003.mcap");
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episode",
        episode.to_str().unwrap(),
        "--frame",
        "5",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.lines().any(|l| l.trim_start().starts_with("dino")), "{out}");
    let t = rrd::times(&rrd, "denoise_step");
    for e in ["/obs/dino", "/pred/dino/t+8/x_hat", "/pred/dino/t+16/x_hat", "/gt/dino/t+8", "/gt/dino/t+16"] {
        assert!(t.contains_key(e), "no {e} in {:?}", t.keys().collect::<Vec<_>>());
    }
    assert_eq!(t["/pred/dino/t+8/x_hat"].len(), 8);
    // Closed loop: the live frames get features from the same encoder.
    let c = ckpt.to_str().unwrap();
    let (ok, out, err) =
        run_modar(&["sim", "eval", "--checkpoint", c, "--task", "lift", "--episodes", "1", "--dino-weights", &weights]);
    assert!(ok, "{err}");
    assert!(out.contains("DINO features of live frames") && out.lines().any(|l| l.starts_with("lift")), "{out}");
    let (ok, _, err) = run_modar(&["sim", "eval", "--checkpoint", c, "--task", "lift", "--episodes", "1"]);
    assert!(!ok && err.contains("observes DINO features") && err.contains("--dino-weights"), "{err}");

    // Reduce to 8 channels with a PCA basis fit on the folder; later recordings reuse it.
    let (ok, out, err) = run_modar(&["data", "dino", d, "--weights", &weights, "--pca", "8", "--force"]);
    assert!(ok, "{err}");
    assert!(out.contains("fit the PCA basis") && out.contains("2 episodes") && out.contains("[8, 12, 16]"), "{out}");
    let basis = data.join("dino_pca.safetensors");
    assert!(basis.is_file());
    let (ok, out, _) = run_modar(&["data", "dino", d, "--weights", &weights, "--pca", "8"]);
    assert!(ok && !out.contains("fit the PCA basis") && out.contains("2 already had them"), "{out}");
    let (ok, _, err) = run_modar(&["data", "dino", d, "--weights", &weights, "--pca", "4"]);
    assert!(!ok && err.contains("dino_pca.safetensors") && err.contains("not 4"), "{err}");
    let (ok, out, err) = run_modar(&[
        "sim",
        "record",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--out",
        d,
        "--seed",
        "9",
        "--dino-weights",
        &weights,
        "--dino-pca",
        basis.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("PCA to 8 channels"), "{out}");
    let (ok, out, err) = run_modar(&["data", "stats", d]);
    assert!(ok, "{err}");
    assert!(out.contains("3 episodes") && out.contains("dino 8 dims"), "{out}");

    // Without weights, or with a file that is not DINOv2: one clear error each.
    let (ok, _, err) = run_modar(&["data", "dino", d]);
    assert!(!ok && err.contains("--weights") && err.contains("facebook/dinov2-small"), "{err}");
    let (ok, _, err) = run_modar(&["data", "dino", d, "--weights", ckpt.to_str().unwrap()]);
    assert!(!ok && err.contains("not a DINOv2 checkpoint") && err.contains("best.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Two recorders into one folder: the second is refused, naming the first; once the first
/// is gone (killed), the folder's stale lock is taken over.
#[test]
fn a_second_recorder_into_a_folder_in_use_is_refused() {
    use std::time::{Duration, Instant};
    let dir = std::env::temp_dir().join(format!("modar-record-lock-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let d = dir.to_str().unwrap();
    let mut first = std::process::Command::new(modar_tests::modar_bin())
        .args(["sim", "record", "--task", "lift", "--episodes", "50", "--out", d])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !dir.join(".modar.lock").exists() {
        assert!(t.elapsed() < Duration::from_secs(60), "the recorder never locked its folder");
        std::thread::sleep(Duration::from_millis(10));
    }
    let (ok, _, err) = run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--out", d, "--seed", "7"]);
    assert!(!ok, "a second recorder started on a folder in use");
    assert!(err.contains(&format!("pid {}: modar sim record --out", first.id())), "{err}");
    // killed (SIGKILL) while writing its second episode: every file that reads as an
    // episode is a whole one
    let mcaps = || {
        std::fs::read_dir(&dir)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "mcap"))
            .count()
    };
    while mcaps() == 0 {
        assert!(t.elapsed() < Duration::from_secs(120), "the recorder wrote no episode");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    first.kill().unwrap();
    first.wait().unwrap();
    let (ok, _, err) = run_modar(&["data", "inspect", d]);
    assert!(ok, "a killed recorder left a file that does not read as an episode: {err}");
    let (ok, out, err) = run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--out", d, "--seed", "7"]);
    assert!(ok, "{err}");
    assert!(out.contains("lift: wrote 1 episodes") && err.contains("took over a lock"), "{out}\n{err}");
    assert!(!dir.join(".modar.lock").exists(), "a finished recorder leaves no lock");
    std::fs::remove_dir_all(&dir).ok();
}

/// `sim record --resume` keeps the episodes already written (byte for byte) and records
/// only the seeds missing.
#[test]
fn an_interrupted_recording_resumes_where_it_stopped() {
    let dir = std::env::temp_dir().join(format!("modar-record-resume-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let d = dir.to_str().unwrap();
    let (ok, _, err) = run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--seed", "40", "--out", d]);
    assert!(ok, "{err}");
    let first = std::fs::read(dir.join("lift_00040.mcap")).unwrap();
    let (ok, out, err) =
        run_modar(&["sim", "record", "--task", "lift", "--episodes", "2", "--seed", "40", "--out", d, "--resume"]);
    assert!(ok, "{err}");
    assert!(out.contains("kept 1 episodes") && out.contains("lift: wrote 1 episodes"), "{out}");
    assert_eq!(std::fs::read(dir.join("lift_00040.mcap")).unwrap(), first, "a kept episode is not rewritten");
    assert!(dir.join("lift_00041.mcap").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// `kill -9` during `modar data dino`: every file that reads as an episode is whole (each
/// is rewritten under a temporary name and renamed over the original), and the next run
/// takes the stale lock over and finishes the folder.
#[test]
fn a_killed_dino_annotation_leaves_only_whole_episodes() {
    use std::time::{Duration, Instant};
    let dir = std::env::temp_dir().join(format!("modar-dino-kill-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    modar_tests::synth_episodes(&dir, 40, 60, false);
    let d = dir.to_str().unwrap();
    let weights = dino_fixture();
    let mut first = std::process::Command::new(modar_tests::modar_bin())
        .args(["data", "dino", d, "--weights", &weights, "--force"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // killed while it rewrites an episode (its temporary file is there)
    let partial =
        || std::fs::read_dir(&dir).unwrap().flatten().any(|e| e.path().to_string_lossy().ends_with(".partial"));
    let t = Instant::now();
    while !partial() {
        assert!(t.elapsed() < Duration::from_secs(120), "data dino never began an episode");
        assert!(first.try_wait().unwrap().is_none(), "data dino finished before it could be killed");
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(300));
    // and killed mid-file again, a few episodes on
    while !partial() && first.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(1));
    }
    let running = first.try_wait().unwrap().is_none();
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(running, "data dino finished within 0.3 s of its first episode: the test needs more episodes");
    // (the rename can just beat the kill; then there is nothing to clear)
    let left = partial();
    let (ok, out, err) = run_modar(&["data", "inspect", d]);
    assert!(ok, "a killed annotation left a file that does not read as an episode: {err}");
    assert!(out.contains("episodes: 40"), "every original is still there: {out}");
    let (ok, out, err) = run_modar(&["data", "dino", d, "--weights", &weights]);
    assert!(ok, "{err}");
    assert!(err.contains("took over a lock"), "{err}");
    assert!(!left || err.contains("removed 1 partial file"), "the killed run's temporary file is cleared: {err}");
    // the killed run's episodes kept (already 32 channels) or rewritten now: all annotated
    let (ok, out2, _) = run_modar(&["data", "inspect", d]);
    assert!(ok && out2.contains("episodes: 40"), "{out}\n{out2}");
    assert!(!partial(), "a finished run leaves no temporary file");
    std::fs::remove_dir_all(&dir).ok();
}

/// ALOHA end to end: the expert's episode recorded, a model fitted to it (no tracks, the
/// `top` camera's rgb and depth), and that checkpoint evaluated in closed loop on the
/// same task, replanning every 8 steps for 400 steps, with its rollout video and JSON;
/// the expert scores its own seed; a task the model never saw is refused by name.
#[test]
fn an_aloha_checkpoint_is_evaluated_in_closed_loop() {
    let dir = std::env::temp_dir().join(format!("modar-aloha-eval-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let (_, log, ckpt) = modar_tests::tiny_aloha_model(&dir);
    assert!(log.contains("modalities [tracks,dino,depth,rgb] -> [depth,rgb]"), "{log}");
    let (json, video) = (dir.join("eval.jsonl"), dir.join("videos"));
    let (ok, out, err) = run_modar(&[
        "sim",
        "eval",
        "--task",
        "aloha_transfer_cube",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episodes",
        "1",
        "--seed",
        "7",
        "--replan-every",
        "8",
        "--action-samples",
        "1",
        "--json",
        json.to_str().unwrap(),
        "--video",
        video.to_str().unwrap(),
    ]);
    assert!(ok, "{out}\n{err}");
    assert!(out.lines().any(|l| l.starts_with("aloha_transfer_cube") && l.contains("/1")), "{out}");
    let row: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&json).unwrap().trim()).unwrap();
    assert_eq!(row["episodes"], 1);
    assert_eq!(row["episode_steps"], 400);
    assert_eq!(row["inferences"], 50, "400 steps replanned every 8: {row}");
    assert_eq!(row["replan_every"], 8);
    assert_eq!(row["per_episode"][0]["seed"], 7);
    // a 2-step model does not transfer the cube: the row says so and names the seed
    assert_eq!(row["successes"], 0, "{row}");
    assert_eq!(row["failed_seeds"][0], 7);
    let mp4 = video.join("aloha_transfer_cube_0000007.mp4");
    // the camera and the two predicted futures side by side, each drawn at twice its size
    let frame = decode_video_frame(&mp4, 399, 3 * 2 * 64 + 4 * 8, 32 + 2 * 48 + 24 + 8);
    assert!(frame.iter().any(|&v| v > 60), "the video's last step is drawn");
    // the expert through the same command solves the seed its episode was recorded from
    let (ok, out, err) = run_modar(&["sim", "eval", "--task", "aloha_transfer_cube", "--episodes", "1", "--seed", "5"]);
    assert!(ok, "{err}");
    assert!(out.lines().any(|l| l.starts_with("aloha_transfer_cube") && l.contains("1/1")), "{out}");
    let (ok, _, err) = run_modar(&[
        "sim",
        "eval",
        "--task",
        "aloha_insertion",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(!ok && err.contains("not `aloha_insertion`"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
