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
    let lo = rows[0]["wilson95"][0].as_f64().unwrap();
    assert!((lo - 0.4385).abs() < 1e-3, "{lo}");
    let (ok, _, err) = run_modar(&["sim", "eval", "--episodes", "1", "--replan-every", "17"]);
    assert!(!ok && err.contains("--replan-every must be 1 to 16"), "{err}");
    let (ok, _, err) = run_modar(&["sim", "record", "--task", "juggle", "--episodes", "1", "--out", d]);
    assert!(!ok && err.contains("unknown task `juggle`"), "{err}");
    let (ok, _, err) =
        run_modar(&["sim", "record", "--task", "lift", "--episodes", "1", "--out", d, "--urdf", "/nonexistent/r.urdf"]);
    assert!(!ok && err.contains("/nonexistent/r.urdf"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
