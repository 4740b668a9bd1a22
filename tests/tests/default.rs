//! The embedded default (assets/default/): the README's main job works on it, and the
//! shipped checkpoint predicts the held-out episodes better than the data-mean predictor
//! (every stream predicted as its training statistics' mean), the baseline any trained
//! model must beat.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use modar_tests::run_modar;

/// The shipped checkpoints' step count (both were fine-tuned alike), as `modar info` and
/// `modar heldout --json` report it.
const DEFAULT_STEP: u64 = 4000;

fn asset(name: &str) -> String {
    PathBuf::from(env!("MODAR_ROOT")).join("assets/default").join(name).display().to_string()
}

/// (model error, data-mean predictor's error, no-change predictor's where the stream has
/// one) per stream, as `modar sample --episode` prints them for a checkpoint with statistics.
fn errors(out: &str) -> BTreeMap<String, (f64, f64, Option<f64>)> {
    let mut lines = out.lines().skip_while(|l| !l.starts_with("error against"));
    let header = lines.next().unwrap_or_else(|| panic!("no error table in: {out}"));
    assert!(header.contains("data-mean predictor") && header.contains("no-change predictor"), "{header}");
    lines
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let name = it.next()?.to_string();
            Some((name, (it.next()?.parse().ok()?, it.next()?.parse().ok()?, it.next()?.parse().ok())))
        })
        .collect()
}

/// Every stream below `mean_ratio` of the data mean and every future stream below 0.5x
/// the no-change predictor (actions have none); `who` names the checkpoint in failures.
fn assert_beats_baselines(who: &str, task: &str, out: &str, mean_ratio: f64) {
    let e = errors(out);
    assert_eq!(e.keys().map(String::as_str).collect::<Vec<_>>(), ["actions", "depth", "rgb", "tracks"], "{out}");
    for (stream, (model, mean, still)) in &e {
        assert!(model.is_finite() && *mean > 0.0, "{who}, {task} {stream}: {model} vs {mean}");
        assert!(*model < mean_ratio * mean, "{who}, {task} {stream}: model {model} vs data mean {mean}");
        match still {
            Some(still) => assert!(*model < 0.5 * still, "{who}, {task} {stream}: model {model} vs no change {still}"),
            None => assert_eq!(stream, "actions", "{who}, {task}: {stream} has no no-change error: {out}"),
        }
    }
}

#[test]
fn the_default_checkpoint_beats_the_data_mean_and_no_change_on_held_out_episodes() {
    let ckpt = asset("tiny-sim.safetensors");
    for task in ["lift", "place_in_bin", "press_buttons"] {
        let ep = asset(&format!("{task}_00099.mcap"));
        let (ok, out, err) = run_modar(&["sample", "--checkpoint", &ckpt, "--episode", &ep, "--frame", "10"]);
        assert!(ok, "{err}");
        // Every stream it predicts, tracks included, by a margin: the default measured
        // 0.13-0.20x the data mean on tracks, 0.06-0.11x on depth, 0.15-0.18x on rgb and
        // 0.04-0.08x on actions on these episodes (the 6,311-step checkpoint of 2026-12-17:
        // 0.26-0.43, 0.09-0.25, 0.25-0.34, 0.07-0.19), and 0.13-0.20x, 0.16-0.22x,
        // 0.20-0.30x the no-change predictor on tracks, depth and rgb. A model that predicts
        // no motion, the layout without the scene, or the mean itself fails this.
        assert_beats_baselines("default", task, &out, 0.4);
    }
}

/// `modar heldout` over every default episode: the per-stream means beat the data mean and
/// the future streams the no-change predictor,
/// each task has its rows, and the actions sampled with ground-truth futures are a second,
/// different measurement (sampling that ignored the given futures would repeat the
/// generated-futures error exactly, same seeds); the JSON file holds the same numbers.
#[test]
fn heldout_averages_every_stream_over_frames_and_splits_the_action_error() {
    let dir = std::env::temp_dir().join(format!("modar-heldout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("heldout.jsonl");
    let (ckpt, data, json_path) = (asset("tiny-sim.safetensors"), asset(""), json.to_str().unwrap().to_string());
    // Every default episode, 3 frames each, the JSON line written; `given` picks the futures.
    let heldout = |given: &[&str]| {
        let mut args = vec!["heldout", "--checkpoint", &ckpt, "--data", &data, "--all-episodes", "--frames", "3"];
        args.extend(given);
        args.extend(["--json", &json_path]);
        run_modar(&args)
    };
    let (ok, out, err) = heldout(&["--given-futures"]);
    assert!(ok, "{err}");
    assert!(out.contains("3 episodes x 3 frames") && out.contains("with the ground-truth futures"), "{out}");
    let line = std::fs::read_to_string(&json).unwrap();
    let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(v["step"], DEFAULT_STEP, "{v}");
    let overall = &v["overall"];
    for stream in ["tracks", "depth", "rgb", "actions"] {
        let s = &overall["streams"][stream];
        assert_eq!(s["frames"], 9, "{stream}: {s}");
        let (model, mean) = (s["model"].as_f64().unwrap(), s["data_mean"].as_f64().unwrap());
        assert!(model.is_finite() && model < 0.7 * mean, "{stream}: model {model} vs data mean {mean}");
    }
    // The no-change predictor (futures copied from the observation, tracks still): the
    // default measured 0.28x it on tracks, 0.29x on depth and 0.35x on rgb here, so its futures
    // predict what moves; a model that copied its input would score 1. Actions have none.
    for stream in ["tracks", "depth", "rgb"] {
        let s = &overall["streams"][stream];
        let (model, still) = (s["model"].as_f64().unwrap(), s["no_change"].as_f64().unwrap());
        assert!(still > 0.0 && model < 0.6 * still, "{stream}: model {model} vs no change {still}");
    }
    assert!(overall["streams"]["actions"]["no_change"].is_null(), "{overall}");
    let generated = overall["streams"]["actions"]["model"].as_f64().unwrap();
    let given = overall["actions_given_futures"].as_f64().unwrap();
    let mean = overall["streams"]["actions"]["data_mean"].as_f64().unwrap();
    assert!(given.is_finite() && given < 0.7 * mean, "with ground-truth futures {given} vs data mean {mean}");
    assert!((given - generated).abs() > 1e-6, "the given futures changed nothing ({given} vs {generated})");
    let tasks: Vec<&str> = v["by_task"].as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(tasks, ["lift", "place_in_bin", "press_buttons"]);

    // --given rgb: only the rgb futures given, the tracks and depth generated before them;
    // another measurement again, labelled as such, and recorded in the JSON line.
    let (ok, out, err) = heldout(&["--given", "rgb"]);
    assert!(ok, "{err}");
    assert!(out.contains("with the ground-truth rgb as context"), "{out}");
    let v: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&json).unwrap().trim()).unwrap();
    assert_eq!(v["given"], serde_json::json!(["rgb"]), "{v}");
    let rgb_only = v["overall"]["actions_given_futures"].as_f64().unwrap();
    assert!(rgb_only.is_finite() && (rgb_only - given).abs() > 1e-6 && (rgb_only - generated).abs() > 1e-6);

    // Bad input names the problem.
    let (ok, _, err) = run_modar(&["heldout", "--checkpoint", &ckpt, "--data", &data]);
    assert!(!ok && err.contains("holds out no episode") && err.contains("--all-episodes"), "{err}");
    let (ok, _, err) = heldout(&["--given", "dino"]);
    assert!(!ok && err.contains("--given dino") && err.contains("tracks, depth, rgb"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `modar compare --futures generated,ground-truth`: the same checkpoint, frame and seed
/// twice, the second with the episode's futures as context, so only the actions are
/// sampled there (and they differ); a formulation that generates the futures jointly
/// cannot be given them, and says so.
#[test]
fn compare_puts_generated_and_ground_truth_futures_side_by_side() {
    let dir = std::env::temp_dir().join(format!("modar-futures-{}", std::process::id()));
    let rrd = dir.join("futures.rrd");
    let ckpt = asset("tiny-sim.safetensors");
    let ep = asset("lift_00099.mcap");
    let (ok, out, err) = run_modar(&[
        "compare",
        "--checkpoint",
        &ckpt,
        "--futures",
        "generated,ground-truth",
        "--episode",
        &ep,
        "--frame",
        "0",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let row = |root: &str| -> Vec<String> {
        let line = out.lines().find(|l| l.starts_with(root)).unwrap_or_else(|| panic!("no {root} row:\n{out}"));
        line.split_whitespace().map(str::to_string).collect()
    };
    let (generated, given) = (row("run_0"), row("run_1"));
    assert!(given.contains(&"futures=ground-truth".to_string()), "{out}");
    // columns: ... tracks depth rgb actions secs
    let n = given.len();
    assert_eq!(&given[n - 5..n - 2], ["-", "-", "-"], "the given run generated futures:\n{out}");
    let (a0, a1): (f64, f64) = (generated[generated.len() - 2].parse().unwrap(), given[n - 2].parse().unwrap());
    assert!(a0.is_finite() && a1.is_finite() && (a0 - a1).abs() > 1e-6, "{out}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 100_000);

    let (ok, _, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        &ckpt,
        "--formulation",
        "unified",
        "--episode",
        &ep,
        "--given-futures",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("apply to ModAR checkpoints") && err.contains("unified"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The default's context-noise twin (`tiny-sim-beta0.safetensors`): the same model, data,
/// seed and budget trained without context noise, which `modar info` tells apart by its
/// objective and by the sampling default each ships with (the default re-noises finished
/// streams to tau 0.5 as context, as it was trained to read them; the twin, never trained
/// on noisy context, reads them clean); `modar compare` of the two (the demo's
/// `out/compare.rrd`) labels each run with both, and the twin too beats the data-mean
/// predictor on every stream.
#[test]
fn the_context_noise_twin_differs_from_the_default_only_in_context_noise() {
    let info = |name: &str| -> String {
        let (ok, out, err) = run_modar(&["info", "--checkpoint", &asset(name)]);
        assert!(ok, "{err}");
        out
    };
    let (default, twin) = (info("tiny-sim.safetensors"), info("tiny-sim-beta0.safetensors"));
    assert!(default.contains("context noise beta 1 (tau_ctx ~ U(0, 1))"), "{default}");
    assert!(default.contains("sampling defaults: 8 steps per stream, context tau 0.5 "), "{default}");
    assert!(twin.contains("context noise beta 0 "), "{twin}");
    assert!(twin.contains("sampling defaults: 8 steps per stream, context tau 1 "), "{twin}");
    // in closed loop the default executes the medoid of 8 sampled action chunks and
    // replans every 8 steps, the twin one draw of a whole chunk (the medoid measured no
    // better for it; docs/results.md)
    assert!(default.contains("samples 8 action chunks per inference and executes their medoid"), "{default}");
    assert!(default.contains("replans every 8 control steps"), "{default}");
    assert!(!twin.contains("action chunks per inference") && !twin.contains("replans every"), "{twin}");
    for out in [&default, &twin] {
        // Both fine-tuned alike from the earlier shipped pair (20,000 steps + 3,000
        // annealed), 4,000 more annealed steps on more demonstrations, same proprio noise.
        assert!(out.contains(&format!("step {DEFAULT_STEP},")) && out.contains("formulation: modar"), "{out}");
        assert!(out.contains("at step 3000 (48000 samples"), "{out}");
        assert!(out.contains("which started from") && out.contains("at step 20000 (320000 samples"), "{out}");
        assert!(out.contains("training augmentation: proprio input + N(0, 0.2^2)"), "{out}");
    }
    // Everything but the objective line and the checkpoint's own header agrees.
    let body = |out: &str| -> Vec<String> {
        out.lines()
            .filter(|l| l.starts_with("preset") || l.starts_with("parameters") || l.starts_with("trunk"))
            .map(str::to_string)
            .collect()
    };
    assert_eq!(body(&default), body(&twin));

    // The twin measured 0.10-0.22x the data mean on tracks, 0.07-0.10x on depth, 0.17-0.19x
    // on rgb and 0.08-0.13x on actions on these episodes, 0.10-0.22x, 0.14-0.23x and
    // 0.19-0.33x the no-change predictor on tracks, depth and rgb.
    for task in ["lift", "place_in_bin", "press_buttons"] {
        let ep = asset(&format!("{task}_00099.mcap"));
        let twin = asset("tiny-sim-beta0.safetensors");
        let (ok, out, err) = run_modar(&["sample", "--checkpoint", &twin, "--episode", &ep, "--frame", "10"]);
        assert!(ok, "{err}");
        assert_beats_baselines("twin", task, &out, 0.4);
    }
    let ep = asset("lift_00099.mcap");

    let dir = std::env::temp_dir().join(format!("modar-twin-{}", std::process::id()));
    let rrd = dir.join("compare.rrd");
    let (ok, out, err) = run_modar(&[
        "compare",
        "--checkpoint",
        &asset("tiny-sim.safetensors"),
        "--checkpoint",
        &asset("tiny-sim-beta0.safetensors"),
        "--episode",
        &ep,
        "--frame",
        "10",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let rows: Vec<&str> = out.lines().filter(|l| l.starts_with("run_")).collect();
    assert!(rows.len() == 2, "{out}");
    assert!(rows[0].contains("beta=1 ") && rows[0].contains("ctx=0.5"), "{out}");
    assert!(rows[1].contains("beta=0 ") && rows[1].contains("ctx=1"), "{out}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 100_000);
    std::fs::remove_dir_all(&dir).ok();
}

/// `modar compare --context-taus 1,0.5`: the default checkpoint twice on the same frame
/// and seed, the second with context noise at inference. Tracks come first and see no
/// context, so their sample (and error) is the same; depth, rgb and the actions condition
/// on re-noised context and change. A level outside [0, 1] is refused.
#[test]
fn compare_puts_context_noise_levels_at_inference_side_by_side() {
    let dir = std::env::temp_dir().join(format!("modar-ctx-{}", std::process::id()));
    let rrd = dir.join("ctx.rrd");
    let (ckpt, ep) = (asset("tiny-sim.safetensors"), asset("lift_00099.mcap"));
    let args = |taus: &'static str| {
        let mut a = vec!["compare", "--checkpoint", &ckpt, "--context-taus", taus, "--episode", &ep];
        a.extend(["--frame", "10", "--no-x-tau", "--save", rrd.to_str().unwrap()]);
        a.into_iter().map(str::to_string).collect::<Vec<_>>()
    };
    let a: Vec<String> = args("1,0.5");
    let (ok, out, err) = run_modar(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let row = |root: &str| -> Vec<String> {
        let line = out.lines().find(|l| l.starts_with(root)).unwrap_or_else(|| panic!("no {root} row:\n{out}"));
        line.split_whitespace().map(str::to_string).collect()
    };
    let (clean, noisy) = (row("run_0"), row("run_1"));
    assert!(clean.contains(&"ctx=1".to_string()) && noisy.contains(&"ctx=0.5".to_string()), "{out}");
    // columns: ... tracks depth rgb actions secs
    let num = |r: &[String], k: usize| -> f64 { r[r.len() - k].parse().unwrap() };
    assert_eq!(num(&clean, 5), num(&noisy, 5), "tracks have no context and must not change:\n{out}");
    for (k, stream) in [(4, "depth"), (3, "rgb"), (2, "actions")] {
        let (c, z) = (num(&clean, k), num(&noisy, k));
        assert!(c.is_finite() && z.is_finite() && c != z, "{stream} ignored the context noise:\n{out}");
    }
    let a: Vec<String> = args("1,1.5");
    let (ok, _, err) = run_modar(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!ok && err.contains("--context-taus") && err.contains("1.5"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `modar export --context-tau T --steps-per-stream N` ships sampling defaults with the
/// copy: `modar info` prints them, and sampling the copy with no flags is sampling the
/// original with those flags (same errors, same seed). Bad values are refused and leave
/// no file behind.
#[test]
fn an_exported_copy_samples_with_the_defaults_it_was_given() {
    let dir = std::env::temp_dir().join(format!("modar-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (ckpt, ep) = (asset("tiny-sim.safetensors"), asset("lift_00099.mcap"));
    let copy = dir.join("copy.safetensors");
    let copy = copy.to_str().unwrap();
    let export = |extra: &[&str]| {
        let mut a = vec!["export", "--checkpoint", &ckpt, "--out", copy];
        a.extend(extra);
        run_modar(&a)
    };
    let (ok, out, err) = export(&["--context-tau", "0.3", "--steps-per-stream", "4"]);
    assert!(ok, "{err}");
    assert!(out.contains("sampling: 4 steps per stream, context tau 0.3"), "{out}");
    let (ok, info, err) = run_modar(&["info", "--checkpoint", copy]);
    assert!(ok, "{err}");
    assert!(info.contains("sampling defaults: 4 steps per stream, context tau 0.3 "), "{info}");
    assert!(info.contains(&format!("step {DEFAULT_STEP},")), "{info}");

    // compare's rows: root, label words..., tracks depth rgb actions secs.
    let rrd = dir.join("c.rrd");
    let rrd = rrd.to_str().unwrap();
    let rows = |args: &[&str]| -> Vec<Vec<String>> {
        let mut a = vec!["compare", "--episode", &ep, "--frame", "10", "--no-x-tau", "--save", rrd];
        a.extend(args);
        let (ok, out, err) = run_modar(&a);
        assert!(ok, "{err}");
        out.lines()
            .filter(|l| l.starts_with("run_"))
            .map(|l| l.split_whitespace().map(str::to_string).collect())
            .collect()
    };
    let errors = |r: &[String]| -> Vec<String> { r[r.len() - 5..r.len() - 1].to_vec() };
    let shipped = rows(&["--checkpoint", copy, "--seeds", "0,1"]);
    let flagged = rows(&["--checkpoint", &ckpt, "--steps", "4", "--context-taus", "0.3,1"]);
    assert!(shipped[0].contains(&"ctx=0.3".to_string()) && shipped[0].contains(&"steps=4".to_string()), "{shipped:?}");
    assert_eq!(errors(&shipped[0]), errors(&flagged[0]), "the copy's defaults are the flags' values");
    assert_ne!(errors(&flagged[0]), errors(&flagged[1]), "context tau 0.3 and 1 must sample differently");

    std::fs::remove_file(copy).ok();
    let (ok, _, err) = export(&["--context-tau", "2"]);
    assert!(!ok && err.contains("--context-tau") && err.contains("2 is not in [0, 1]"), "{err}");
    let (ok, _, err) = export(&["--steps-per-stream", "0"]);
    assert!(!ok && err.contains("sampling.steps_per_stream"), "{err}");
    assert!(!std::path::Path::new(copy).exists(), "a refused export wrote {copy}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_main_job_writes_a_recording_of_the_default_episode() {
    let dir = std::env::temp_dir().join(format!("modar-default-{}", std::process::id()));
    let rrd = dir.join("demo.rrd");
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        &asset("tiny-sim.safetensors"),
        "--episode",
        &asset("lift_00099.mcap"),
        "--frame",
        "10",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote") && out.contains("demo.rrd"), "{out}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 100_000);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_default_run_streams_to_the_viser_view_and_stops_with_its_input() {
    // Installs viser into .viser-venv on first use (scripts/setup-viser), streams the run,
    // serves until end of input (here at once), stops the subprocess.
    let rrd = std::env::temp_dir().join(format!("modar-viser-{}.rrd", std::process::id()));
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        &asset("tiny-sim.safetensors"),
        "--episode",
        &asset("lift_00099.mcap"),
        "--frame",
        "10",
        "--viser",
        "--viser-port",
        "0",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("viser: http://127.0.0.1:"), "{out}");
    let n: usize = out
        .lines()
        .find_map(|l| l.strip_prefix("viser: ")?.split(" scene updates acknowledged").next()?.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    // title, camera, robot, joints, observation cloud, then 8 steps x 2 futures of depth and
    // of tracks and 8 steps x 2 gripper paths.
    assert!(n >= 5 + 3 * 16, "{n} updates: {out}");
    // The Rerun log is written as well.
    assert!(rrd.is_file() && out.contains("wrote"), "{out}");
    std::fs::remove_file(&rrd).ok();
    let (ok, _, err) =
        run_modar(&["inspect", "--preset", "tiny", "--episode", &asset("lift_00099.mcap"), "--viser-port", "9"]);
    assert!(!ok && err.contains("--viser"), "{err}");
}
