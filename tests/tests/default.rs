//! The embedded default (assets/default/): the README's main job works on it, and the
//! shipped checkpoint predicts the held-out episodes better than the same network at
//! random initialisation.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use modar_tests::run_modar;

fn asset(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/default").join(name).display().to_string()
}

fn config() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-sim.toml").display().to_string()
}

/// Per-stream errors printed by `modar sample --episode`.
fn errors(out: &str) -> BTreeMap<String, f64> {
    out.lines()
        .skip_while(|l| !l.starts_with("error against"))
        .skip(1)
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.to_string(), it.next()?.parse().ok()?))
        })
        .collect()
}

#[test]
fn the_default_checkpoint_beats_random_init_on_held_out_episodes() {
    let ckpt = asset("tiny-sim.safetensors");
    for task in ["lift", "place_in_bin", "press_buttons"] {
        let ep = asset(&format!("{task}_00019.mcap"));
        let (ok, out, err) = run_modar(&["sample", "--checkpoint", &ckpt, "--episode", &ep, "--frame", "10"]);
        assert!(ok, "{err}");
        let trained = errors(&out);
        let (ok, out, err) = run_modar(&["sample", "--config", &config(), "--episode", &ep, "--frame", "10"]);
        assert!(ok, "{err}");
        let random = errors(&out);
        for stream in ["actions", "depth"] {
            assert!(
                trained[stream] < 0.5 * random[stream],
                "{task} {stream}: trained {} vs random {}",
                trained[stream],
                random[stream]
            );
        }
    }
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
        &asset("lift_00019.mcap"),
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
