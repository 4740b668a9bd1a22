//! `modar sim` end to end: tasks listed, demonstrations recorded and readable, the
//! expert evaluated in closed loop, bad inputs named.
#![allow(clippy::unwrap_used)]

use modar_tests::run_modar;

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

    let (ok, out, err) = run_modar(&["sim", "eval", "--task", "all", "--episodes", "3"]);
    assert!(ok, "{err}");
    for t in ["lift", "place_in_bin", "press_buttons"] {
        let line = out.lines().find(|l| l.starts_with(t)).unwrap_or_else(|| panic!("{out}"));
        assert!(line.contains("3/3"), "{line}");
    }
    let (ok, _, err) = run_modar(&["sim", "record", "--task", "juggle", "--episodes", "1", "--out", d]);
    assert!(!ok && err.contains("unknown task `juggle`"), "{err}");
    let (ok, _, err) =
        run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--out", d, "--urdf", "/nonexistent/r.urdf"]);
    assert!(!ok && err.contains("/nonexistent/r.urdf"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
