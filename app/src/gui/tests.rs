//! The workbench driven headless through its accessibility tree (egui_kittest), on the
//! embedded default checkpoint and episodes: what a user clicks, what they then see.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use eframe::egui;
use egui::accesskit::Role;
use egui_kittest::Harness;
use egui_kittest::kittest::{NodeT, Queryable};

use super::{Startup, Workbench};

fn repo() -> PathBuf {
    PathBuf::from(env!("MODAR_ROOT"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("modar-gui-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn default_startup(name: &str) -> Startup {
    Startup {
        checkpoints: vec![repo().join("assets/default/tiny-sim.safetensors")],
        episodes: Some(repo().join("assets/default")),
        recent_file: Some(scratch(name).join("recent.json")),
        ..Startup::default()
    }
}

fn harness(startup: Startup) -> Harness<'static, Workbench> {
    Harness::builder()
        .with_size(egui::vec2(1600.0, 1100.0))
        .build_ui_state(|ui, wb: &mut Workbench| wb.ui(ui), Workbench::new(startup))
}

/// Frames until nothing loads or runs; returns how many frames that took.
fn settle(h: &mut Harness<'static, Workbench>, what: &str) -> usize {
    let t = Instant::now();
    let mut frames = 0;
    loop {
        h.step();
        frames += 1;
        if !h.state().busy() {
            // Until nothing changes; also checks every widget shown has an accessible name.
            h.run();
            return frames;
        }
        assert!(t.elapsed() < Duration::from_secs(300), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn click(h: &mut Harness<'static, Workbench>, label: &str) {
    h.get_by_label(label).click();
    h.run_steps(2);
}

/// The `error X · final Y` numbers of the first stream header showing `tau`.
fn header_errors(h: &Harness<'static, Workbench>, tau: &str) -> (f64, f64) {
    let node = h.get_all_by_label_contains(tau).next().unwrap();
    // A label's text is its accesskit value.
    let text = node.value().or_else(|| node.accesskit_node().label()).unwrap_or_default();
    let after = |key: &str| text.split(key).nth(1).unwrap().split_whitespace().next().unwrap().parse::<f64>().unwrap();
    (after("· error "), after("· final "))
}

#[test]
fn choose_an_episode_and_frame_run_and_step_through_the_denoising() {
    let startup = default_startup("main");
    let recent = startup.recent_file.clone().unwrap();
    let mut h = harness(startup);
    settle(&mut h, "checkpoint and episode list");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    // The checkpoint's sampling default fills the "Context tau" field: the default was
    // trained with context noise and ships sampling with finished streams at tau 0.5.
    assert_eq!(h.state().context_tau(), 0.5);
    // The list shows task, length and labeled/actionless; pick the lift episode.
    h.get_by_label_contains("lift_00099 · lift ·").click();
    settle(&mut h, "the lift episode");
    h.get_by_role_and_label(Role::Slider, "Frame").set_value_accesskit(10.0);
    h.run_steps(2);
    assert_eq!(h.state().frame(), 10);
    h.get_by_label("observation frame 10");

    click(&mut h, "Run");
    let frames = settle(&mut h, "the run");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    assert_eq!(h.state().runs(), 1);
    assert!(frames >= 2, "the UI drew {frames} frames during the run");
    // Every stream of the checkpoint, in order, with a finite error against the truth.
    let errors = h.state().shown_errors();
    let names: Vec<&str> = errors.iter().map(|e| e.0.as_str()).collect();
    assert_eq!(names, ["tracks", "depth", "rgb", "actions"]);
    assert!(errors.iter().all(|e| e.1.is_some_and(f64::is_finite)), "{errors:?}");
    // It opens on the last step: x_hat of every modality at both future times, beside
    // ground truth.
    h.get_by_label("step 8 of 8 (x_hat = the final sample)");
    for m in ["tracks", "depth", "rgb"] {
        for t in ["t+8", "t+16"] {
            h.get_by_label(&format!("{m} {t} x_hat step 8/8"));
            h.get_by_label(&format!("{m} {t} ground truth"));
        }
    }
    // The step slider moves every stream to that step.
    h.get_by_role_and_label(Role::Slider, "Denoising step").set_value_accesskit(3.0);
    h.run_steps(2);
    assert_eq!(h.state().step(), 3);
    h.get_by_label("rgb t+8 x_hat step 4/8");
    h.get_by_label("depth t+16 x_hat step 4/8");
    assert!(h.query_by_label("rgb t+8 x_hat step 8/8").is_none());
    assert_eq!(h.get_all_by_label_contains("tau 0.375").count(), 4, "every stream's header at step 4");
    // Arrow keys: right is the next denoising step, down the next frame.
    h.key_press(egui::Key::ArrowRight);
    h.run_steps(2);
    assert_eq!(h.state().step(), 4);
    h.get_by_label("step 5 of 8");
    h.key_press(egui::Key::ArrowDown);
    h.run_steps(2);
    assert_eq!(h.state().frame(), 11);
    h.get_by_label("observation frame 11");
    // At the last step x_hat is the final sample: the header's two errors agree, and
    // they differ at the first step (the picture is not stuck on one state).
    h.get_by_role_and_label(Role::Slider, "Denoising step").set_value_accesskit(7.0);
    h.run_steps(2);
    let (at, fin) = header_errors(&h, "tau 0.875");
    assert!((at - fin).abs() <= 1.5e-4, "last step {at} vs final {fin}");
    h.get_by_role_and_label(Role::Slider, "Denoising step").set_value_accesskit(0.0);
    h.run_steps(2);
    let (first, fin0) = header_errors(&h, "tau 0.000");
    assert_eq!(fin, fin0);
    assert!((first - fin).abs() > 1e-3, "the first step's x_hat {first} is the final sample {fin}");
    // The attention tab shows the formulation's mask and the recorded weights.
    click(&mut h, "Attention");
    h.get_by_label("attention mask");
    h.get_by_label_contains("attention weights layer");
    // The recent-files list remembers the checkpoint and the folder.
    // (absolute, so they work from another directory next time).
    let recent = super::recent::Recent::load(Some(&recent));
    let ckpt = std::fs::canonicalize(repo().join("assets/default/tiny-sim.safetensors")).unwrap();
    let dir = std::fs::canonicalize(repo().join("assets/default")).unwrap();
    assert_eq!(recent.checkpoints.first(), Some(&ckpt.display().to_string()), "{recent:?}");
    assert_eq!(recent.folders.first(), Some(&dir.display().to_string()), "{recent:?}");
}

#[test]
fn a_bad_checkpoint_path_shows_a_message_and_nothing_runs() {
    let mut startup = default_startup("bad");
    startup.checkpoints.clear();
    let mut h = harness(startup);
    settle(&mut h, "the episode list");
    let field = h.get_by_label("Checkpoint");
    field.focus();
    field.type_text("/nonexistent/no-such.safetensors");
    h.run_steps(2);
    click(&mut h, "Load");
    settle(&mut h, "the checkpoint");
    let e = h.state().error().unwrap_or_default().to_string();
    assert!(e.contains("no-such.safetensors"), "{e}");
    h.get_by_label_contains("Error: checkpoint /nonexistent/no-such.safetensors");
    // Run anyway: the run fails with the same file named, no run is added, no panic.
    click(&mut h, "Run");
    settle(&mut h, "the failed run");
    assert_eq!(h.state().runs(), 0);
    assert!(h.state().error().unwrap_or_default().contains("no-such.safetensors"));
    h.get_by_label_contains("No run yet");
}

#[test]
fn a_long_run_keeps_the_ui_drawing_and_can_be_cancelled() {
    let mut h = harness(default_startup("cancel"));
    settle(&mut h, "checkpoint and episode list");
    h.get_by_role_and_label(Role::SpinButton, "Euler steps").set_value_accesskit(256.0);
    h.run_steps(2);
    click(&mut h, "Run");
    // Frames keep coming while the sampler works on its thread.
    let t = Instant::now();
    let mut frames = 0;
    while h.state().running() && frames < 5 {
        h.step();
        frames += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(h.state().running(), "a 1024-step run finished within {frames} frames");
    assert!(frames >= 5);
    click(&mut h, "Cancel");
    settle(&mut h, "the cancelled run");
    assert_eq!(h.state().runs(), 0);
    h.get_by_label_contains("run cancelled before denoising step");
    eprintln!(
        "longest UI pass during the run: {:.1} ms ({frames} frames in {:.2} s)",
        h.state().longest_pass_during_run * 1e3,
        t.elapsed().as_secs_f64()
    );
}

#[test]
fn two_runs_compare_side_by_side_with_per_stream_errors() {
    let mut h = harness(default_startup("compare"));
    settle(&mut h, "checkpoint and episode list");
    click(&mut h, "Run");
    settle(&mut h, "run A");
    let a = h.state().shown_errors();
    // B: the same seed without depth: tracks (first) cannot change, depth is gone, and
    // the actions lose depth's context.
    h.get_by_role_and_label(Role::CheckBox, "depth").click();
    h.run_steps(2);
    click(&mut h, "Run");
    settle(&mut h, "run B");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    let b = h.state().shown_errors();
    assert_eq!(b.iter().map(|e| e.0.as_str()).collect::<Vec<_>>(), ["tracks", "rgb", "actions"]);
    assert_eq!(a[0], b[0], "tracks see only the observation");
    assert_ne!(a[3], b[2], "actions without depth context");
    // The newest run is A, the one before it B.
    click(&mut h, "Compare");
    h.get_by_label("A final");
    h.get_by_label("B - A");
    h.get_by_label("A rgb t+8 x_hat step 8");
    h.get_by_label("B rgb t+8 x_hat step 8");
    h.get_by_label("B depth t+8 x_hat step 8");
    assert!(h.query_by_label("A depth t+8 x_hat step 8").is_none());
    h.get_by_label("A: (no depth)");
    h.get_by_label("depth t+16 ground truth");
}

#[test]
fn open_in_viser_serves_the_shown_run_in_the_browser_view() {
    let mut h = harness(default_startup("viser"));
    settle(&mut h, "checkpoint and episode list");
    click(&mut h, "Run");
    settle(&mut h, "the run");
    // Starts the subprocess (installing viser into .viser-venv on first use) and streams.
    click(&mut h, "Open in viser");
    settle(&mut h, "the viser view");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    let url = h.state().viser_url().expect("a viser view").to_string();
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");
    h.get_by_label_contains(&format!("viser: open {url}"));
}

#[test]
fn save_rrd_hands_the_shown_run_to_a_rerun_file() {
    let mut h = harness(default_startup("rrd"));
    settle(&mut h, "checkpoint and episode list");
    let path = scratch("rrd-out").join("run.rrd");
    click(&mut h, "Run");
    settle(&mut h, "the run");
    let field = h.get_by_label(".rrd path");
    field.focus();
    h.key_press_modifiers(egui::Modifiers::COMMAND, egui::Key::A);
    h.run_steps(1);
    h.get_by_label(".rrd path").type_text(&path.display().to_string());
    h.run_steps(2);
    click(&mut h, "Save .rrd");
    settle(&mut h, "the .rrd file");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    h.get_by_label_contains(&format!("saved {}", path.display()));
    let bytes = std::fs::read(&path).unwrap();
    // A Rerun file (its stream header) with the run's images in it.
    assert_eq!(&bytes[..3], b"RRF", "{:?}", &bytes[..8.min(bytes.len())]);
    assert!(bytes.len() > 200_000, "{} bytes", bytes.len());
}

#[test]
fn without_a_checkpoint_a_random_tiny_model_shows_dino_and_actionless_episodes() {
    let dir = scratch("dino").join("episodes");
    crate::session::synthetic::write_episodes(&dir, 2, 20, "tiny", true).unwrap();
    let startup = Startup {
        episodes: Some(dir),
        recent_file: Some(scratch("dino-recent").join("recent.json")),
        ..Startup::default()
    };
    let mut h = harness(startup);
    settle(&mut h, "the episode list");
    h.get_by_label_contains("episode_0000 · synthetic_0 · 20 frames · labeled");
    h.get_by_label_contains("episode_0001 · synthetic_1 · 20 frames · actionless").click();
    settle(&mut h, "the actionless episode");
    click(&mut h, "Run");
    settle(&mut h, "the run");
    assert!(h.state().error().is_none(), "{:?}", h.state().error());
    // The tiny preset predicts DINO too, drawn through the run's PCA basis.
    for t in ["t+8", "t+16"] {
        h.get_by_label(&format!("dino {t} x_hat step 8/8"));
        h.get_by_label(&format!("dino {t} ground truth"));
    }
    // An actionless episode has no demonstrated chunk: the actions have no error.
    let errors = h.state().shown_errors();
    assert_eq!(errors.last().map(|e| (e.0.as_str(), e.1)), Some(("actions", None)), "{errors:?}");
    assert!(errors[..errors.len() - 1].iter().all(|e| e.1.is_some()), "{errors:?}");
}
