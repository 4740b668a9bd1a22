//! `modar data import --from lerobot` on datasets written by the real `lerobot` library
//! (tests/fixtures/lerobot, made by scripts/lerobot-fixture.py): every frame, state and
//! action against what the library was given, then training and inspecting a 6-joint
//! model on the import, and bad datasets refused with the file named.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

mod rrd;

use modar_core::data::episode::read_episode;
use modar_tests::run_modar;
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("modar-lerobot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn import(dataset: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args =
        vec!["data", "import", "--from", "lerobot", dataset.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (ok, stdout, stderr) = run_modar(&args);
    assert!(ok, "import of {} failed:\n{stdout}\n{stderr}", dataset.display());
    stdout
}

fn mean_rgb(rgb: &[u8]) -> [f64; 3] {
    let mut m = [0f64; 3];
    for p in rgb.chunks_exact(3) {
        for c in 0..3 {
            m[c] += p[c] as f64;
        }
    }
    m.map(|v| v / (rgb.len() / 3) as f64)
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

/// Every imported episode against expected.json: task, joint names, rate, frame count,
/// state and action values exactly, and each frame's colour within codec tolerance (so
/// frames are in order and matched to the right rows).
fn check_against_expected(dataset: &Path, out: &Path, size: Option<(usize, usize)>, format: &str) {
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("expected.json")).unwrap()).unwrap();
    let joints: Vec<String> =
        expected["joints"].as_array().unwrap().iter().map(|j| j.as_str().unwrap().into()).collect();
    let episodes = expected["episodes"].as_array().unwrap();
    for (i, want) in episodes.iter().enumerate() {
        let path = out.join(format!("episode_{i:06}.mcap"));
        let ep = read_episode(&path).unwrap_or_else(|e| panic!("{e}"));
        let m = &ep.meta;
        assert_eq!(m.task, want["task"].as_str().unwrap());
        assert_eq!(m.joint_names, joints);
        assert_eq!(m.control_rate_hz, expected["fps"].as_f64().unwrap());
        let labeled = !want["action"].is_null();
        assert_eq!(m.labeled, labeled);
        assert!(m.has_rgb && m.has_proprio && m.track_grids.is_empty());
        assert_eq!(m.has_depth, !want["mean_depth_m"].is_null());
        let src = m.source.as_ref().unwrap();
        assert_eq!((src.format.as_str(), src.episode_index), (format, i as u64));
        let (h, w) = size
            .unwrap_or((expected["height"].as_u64().unwrap() as usize, expected["width"].as_u64().unwrap() as usize));
        assert_eq!(m.image_size(), Some((h, w)));
        assert_eq!(ep.frames.len() as u64, want["frames"].as_u64().unwrap());
        for (t, f) in ep.frames.iter().enumerate() {
            assert_eq!(f.proprio.as_deref().unwrap(), floats(&want["state"][t]), "episode {i} frame {t} state");
            if labeled {
                assert_eq!(f.action.as_deref().unwrap(), floats(&want["action"][t]), "episode {i} frame {t} action");
            } else {
                assert!(f.action.is_none());
            }
            let rgb = f.rgb.as_deref().unwrap();
            assert_eq!(rgb.len(), h * w * 3);
            let got = mean_rgb(rgb);
            let want_mean = floats(&want["mean_rgb"][t]);
            for c in 0..3 {
                // yuv420p at CRF 30 on a smooth gradient: a few levels
                assert!(
                    (got[c] - want_mean[c] as f64).abs() < 4.0,
                    "episode {i} frame {t} channel {c}: mean {} where the library was given {}",
                    got[c],
                    want_mean[c]
                );
            }
            if let Some(depth) = want["mean_depth_m"].as_array() {
                let d = f.depth.as_deref().unwrap();
                let mean = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
                let want_m = depth[t].as_f64().unwrap();
                // a grey video at 1 cm per level: a level or two of codec error
                assert!((mean - want_m).abs() < 0.02, "episode {i} frame {t}: mean depth {mean} m, written {want_m} m");
            }
            if t == 0 && size.is_none() {
                let first = floats(&want["first_pixel"]);
                for c in 0..3 {
                    assert!(
                        (rgb[c] as f32 - first[c]).abs() < 16.0,
                        "episode {i} first pixel {:?} vs {first:?}",
                        &rgb[..3]
                    );
                }
            }
        }
    }
}

#[test]
fn imports_v3_datasets_the_library_wrote() {
    for (name, labeled) in [("v3.0-av1", true), ("v3.0-h264-actionless", false)] {
        let dataset = fixture(name);
        let out = tmp(name);
        let stdout = import(&dataset, &out, &[]);
        assert!(stdout.contains("lerobot v3.0, 2 episodes, 24 frames at 10 fps"), "{stdout}");
        assert!(stdout.contains("no point tracks"), "the user is told tracks are absent:\n{stdout}");
        if !labeled {
            assert!(stdout.contains("actionless episodes"), "{stdout}");
            assert!(stdout.contains("0 labeled, 2 actionless"), "{stdout}");
        }
        check_against_expected(&dataset, &out, None, "lerobot v3.0");
        std::fs::remove_dir_all(&out).unwrap();
    }
}

#[test]
fn imports_v2_1_datasets_the_library_wrote() {
    // lerobot 0.3.3's layout: one Parquet file and one MP4 per episode, jsonl metadata
    let dataset = fixture("v2.1-av1");
    let out = tmp("v2.1");
    let stdout = import(&dataset, &out, &[]);
    assert!(stdout.contains("lerobot v2.1, 2 episodes, 24 frames at 10 fps"), "{stdout}");
    check_against_expected(&dataset, &out, None, "lerobot v2.1");
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn imports_a_depth_camera_in_metres() {
    let dataset = fixture("v3.0-av1-depth");
    let out = tmp("depth");
    let stdout = import(
        &dataset,
        &out,
        &["--camera", "observation.images.top", "--depth-camera", "observation.images.depth", "--depth-scale", "0.01"],
    );
    assert!(stdout.contains("depth from observation.images.depth"), "{stdout}");
    check_against_expected(&dataset, &out, None, "lerobot v3.0");
    let m = read_episode(&out.join("episode_000000.mcap")).unwrap().meta;
    assert_eq!(m.units.get("/camera/depth").map(String::as_str), Some("m"));
    assert_eq!(m.source.unwrap().depth_camera.as_deref(), Some("observation.images.depth"));
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn imports_chosen_episodes_at_a_chosen_size() {
    let dataset = fixture("v3.0-av1");
    let out = tmp("subset");
    import(&dataset, &out, &["--episodes", "1", "--size", "24x32"]);
    let files: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(
        files,
        vec![std::ffi::OsString::from("episode_000001.mcap")],
        "only episode 1 (and no lock or partial left)"
    );
    // the second episode alone, resized: check it against its own expectations
    let ep = read_episode(&out.join("episode_000001.mcap")).unwrap();
    assert_eq!(ep.meta.image_size(), Some((24, 32)));
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("expected.json")).unwrap()).unwrap();
    let want = &expected["episodes"][1];
    assert_eq!(ep.meta.task, want["task"].as_str().unwrap());
    for (t, f) in ep.frames.iter().enumerate() {
        let got = mean_rgb(f.rgb.as_deref().unwrap());
        let want_mean = floats(&want["mean_rgb"][t]);
        assert!((0..3).all(|c| (got[c] - want_mean[c] as f64).abs() < 4.0), "frame {t}: {got:?} vs {want_mean:?}");
    }
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn a_six_joint_model_trains_and_inspects_on_an_import() {
    let out = tmp("train");
    let episodes = out.join("episodes");
    import(&fixture("v3.0-av1"), &episodes, &[]);
    let (stderr, ckpt) = modar_tests::fit_tiny_model(&episodes, &out.join("run"), 6, 4);
    assert!(
        stderr.contains("action_dim 14 -> 6, proprio_dim 14 -> 6")
            && stderr.contains("modalities [tracks,dino,depth,rgb] -> [rgb]"),
        "{stderr}"
    );
    let c = modar_core::Checkpoint::load(&ckpt).unwrap();
    assert_eq!(c.config.model.action_dim, 6);
    assert_eq!(c.joint_names.as_deref().unwrap()[0], "waist", "the episodes' joint names travel with the checkpoint");
    let rrd = out.join("inspect.rrd");
    let (ok, stdout, stderr) = run_modar(&[
        "inspect",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episode",
        episodes.join("episode_000000.mcap").to_str().unwrap(),
        "--frame",
        "2",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(stdout.contains("actions") && stdout.contains("rgb"), "{stdout}");
    // the action curves are named by the dataset's joints; no bimanual robot is drawn
    let entities: Vec<String> = rrd::times(&rrd, "frame").into_keys().collect();
    assert!(entities.iter().any(|e| e.contains("actions/pred/waist")), "{entities:?}");
    assert!(!entities.iter().any(|e| e.starts_with("/robot/pred/")), "a 14-joint robot drawn for a 6-joint model");
    std::fs::remove_dir_all(&out).unwrap();
}

/// A copy of a fixture to break.
fn copy_fixture(name: &str, to: &Path) {
    let status = std::process::Command::new("cp").arg("-r").arg(fixture(name)).arg(to).status().unwrap();
    assert!(status.success());
}

#[test]
fn broken_datasets_are_refused_naming_the_file() {
    let root = tmp("broken");
    std::fs::create_dir_all(&root).unwrap();
    let refused = |dataset: &Path, what: &str, names: &str| {
        let out = root.join("out");
        let (ok, stdout, stderr) = run_modar(&[
            "data",
            "import",
            "--from",
            "lerobot",
            dataset.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!ok, "{what}: imported\n{stdout}");
        assert!(stderr.contains(names), "{what}: the error does not name {names}:\n{stderr}");
        assert!(!stderr.contains("panicked"), "{what}: {stderr}");
        // nothing under the final name of a complete episode
        if let Ok(dir) = std::fs::read_dir(&out) {
            for e in dir {
                let name = e.unwrap().file_name().to_string_lossy().into_owned();
                assert!(!name.ends_with(".partial"), "{what}: left {name}");
            }
        }
        let _ = std::fs::remove_dir_all(&out);
        stderr
    };
    refused(&root.join("nothing-here"), "a missing folder", "nothing-here");

    let d = root.join("version");
    copy_fixture("v3.0-av1", &d);
    let info = d.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, text.replace("\"v3.0\"", "\"v1.6\"")).unwrap();
    let e = refused(&d, "an old layout", "meta/info.json");
    assert!(e.contains("v1.6") && e.contains("v2.0, v2.1 and v3.0"), "{e}");
    std::fs::write(&info, "{ \"codebase_version\": ").unwrap();
    refused(&d, "truncated info.json", "meta/info.json");

    let d = root.join("parquet");
    copy_fixture("v3.0-av1", &d);
    let data = d.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    refused(&d, "a truncated data table", "file-000.parquet");

    let d = root.join("video");
    copy_fixture("v3.0-av1", &d);
    let video = d.join("videos/observation.images.top/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&video).unwrap();
    std::fs::write(&video, &bytes[..bytes.len() / 3]).unwrap();
    refused(&d, "a truncated video", "file-000.mp4");

    let d = root.join("camera");
    copy_fixture("v3.0-av1", &d);
    let out = root.join("out");
    let (ok, _, stderr) = run_modar(&[
        "data",
        "import",
        "--from",
        "lerobot",
        d.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--camera",
        "wrist",
    ]);
    assert!(!ok && stderr.contains("no feature `wrist`") && stderr.contains("observation.images.top"), "{stderr}");
    std::fs::remove_dir_all(&root).unwrap();
}

/// Reads every episode of a folder, sorted by file name.
fn episodes_in(dir: &Path) -> Vec<modar_core::data::episode::Episode> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    files.sort();
    files.iter().map(|f| read_episode(f).unwrap()).collect()
}

#[test]
fn exported_datasets_import_back_to_the_same_episodes() {
    let root = tmp("export");
    // 14-joint episodes with rgb, depth, tracks and DINO (the project's own), two tasks' worth
    let own = root.join("own");
    modar_tests::synth_episodes(&own, 3, 20, false);
    let originals = episodes_in(&own);
    for vcodec in ["av1", "h264"] {
        let ds = root.join(format!("lerobot-{vcodec}"));
        let (ok, stdout, stderr) = run_modar(&[
            "data",
            "export",
            "--to",
            "lerobot",
            own.to_str().unwrap(),
            "--out",
            ds.to_str().unwrap(),
            "--vcodec",
            vcodec,
            "--robot-type",
            "bimanual_synthetic",
        ]);
        assert!(ok, "{stdout}\n{stderr}");
        assert!(stdout.contains("3 episodes, 60 frames") && stdout.contains("not exported"), "{stdout}");
        assert!(!root.join(format!("lerobot-{vcodec}.partial")).exists());
        let info: Value = serde_json::from_str(&std::fs::read_to_string(ds.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["features"]["observation.images.rgb"]["info"]["video.codec"], vcodec);
        assert_eq!(info["features"]["action"]["shape"], serde_json::json!([14]));
        // the layout the library itself writes: the same files as the fixture's
        for f in [
            "meta/info.json",
            "meta/stats.json",
            "meta/tasks.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "data/chunk-000/file-000.parquet",
        ] {
            assert!(ds.join(f).is_file() && fixture("v3.0-av1").join(f).is_file(), "{f}");
        }
        assert!(ds.join("videos/observation.images.rgb/chunk-000/file-000.mp4").is_file());
        let back = root.join(format!("back-{vcodec}"));
        import(&ds, &back, &[]);
        let imported = episodes_in(&back);
        assert_eq!(imported.len(), originals.len());
        for (a, b) in originals.iter().zip(&imported) {
            assert_eq!(a.meta.task, b.meta.task);
            assert_eq!(a.meta.joint_names, b.meta.joint_names);
            assert_eq!(a.meta.control_rate_hz, b.meta.control_rate_hz);
            assert_eq!(a.meta.image_size(), b.meta.image_size());
            assert_eq!(b.meta.source.as_ref().unwrap().robot_type.as_deref(), Some("bimanual_synthetic"));
            assert_eq!(a.frames.len(), b.frames.len());
            for (t, (fa, fb)) in a.frames.iter().zip(&b.frames).enumerate() {
                assert_eq!(fa.proprio, fb.proprio, "frame {t}: proprio bit-exact");
                assert_eq!(fa.action, fb.action, "frame {t}: actions bit-exact");
                let (ma, mb) = (mean_rgb(fa.rgb.as_deref().unwrap()), mean_rgb(fb.rgb.as_deref().unwrap()));
                // noise images at CRF 30: the mean survives, the noise does not
                assert!((0..3).all(|c| (ma[c] - mb[c]).abs() < 6.0), "frame {t}: mean colour {ma:?} -> {mb:?}");
            }
        }
    }
    // a second export onto the same folder is refused; mixed shapes are refused
    let ds = root.join("lerobot-av1");
    let (ok, _, stderr) =
        run_modar(&["data", "export", "--to", "lerobot", own.to_str().unwrap(), "--out", ds.to_str().unwrap()]);
    assert!(!ok && stderr.contains("already exists"), "{stderr}");
    let mixed = root.join("mixed");
    modar_tests::synth_episodes(&mixed, 2, 10, true);
    let (ok, _, stderr) = run_modar(&[
        "data",
        "export",
        "--to",
        "lerobot",
        mixed.to_str().unwrap(),
        "--out",
        root.join("m").to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("export them separately") && !root.join("m").exists(), "{stderr}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn an_import_killed_midway_leaves_only_complete_episodes() {
    let root = tmp("kill");
    let own = root.join("own");
    modar_tests::synth_episodes(&own, 10, 120, false);
    let ds = root.join("ds");
    let (ok, _, stderr) = run_modar(&[
        "data",
        "export",
        "--to",
        "lerobot",
        own.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
        "--vcodec",
        "h264",
    ]);
    assert!(ok, "{stderr}");
    let out = root.join("episodes");
    let complete = |dir: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|d| d.map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "mcap")).collect())
            .unwrap_or_default();
        v.sort();
        v
    };
    let mut child = std::process::Command::new(modar_tests::modar_bin())
        .args(["data", "import", "--from", "lerobot", ds.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while complete(&out).len() < 2 && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let kept = complete(&out);
    assert!(kept.len() >= 2 && kept.len() < 10, "killed after {} of 10 episodes: not midway", kept.len());
    for f in &kept {
        let ep = read_episode(f).unwrap_or_else(|e| panic!("a killed import left {}: {e}", f.display()));
        assert_eq!(ep.frames.len(), 120, "{}", f.display());
    }
    // what a training run or `data inspect` reads is only the complete ones
    let (ok, stdout, stderr) = run_modar(&["data", "inspect", out.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains(&format!("episodes: {} (", kept.len())), "{stdout}");
    // the same import again takes over the dead process's lock and completes the folder
    let (ok, stdout, stderr) =
        run_modar(&["data", "import", "--from", "lerobot", ds.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(stderr.contains("took over a lock"), "{stderr}");
    assert_eq!(complete(&out).len(), 10);
    assert!(std::fs::read_dir(&out).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().ends_with(".partial")));
    std::fs::remove_dir_all(&root).unwrap();
}
