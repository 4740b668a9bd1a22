//! `modar inspect` and `modar compare` headless: the saved .rrd is read back and holds
//! every view's entities and one `denoise_step` per Euler step of every stream.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;

mod rrd;

use modar_tests::{SmallDisk, decode_video_frame, run_modar, synth_episodes};
use rrd::times;

#[test]
fn a_saved_inspection_holds_every_stream_step_by_step() {
    let dir = std::env::temp_dir().join(format!("modar-cli-inspect-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let data = dir.join("data");
    synth_episodes(&data, 1, 30, false);
    let episode = data.join("episode_0000.mcap");
    let rrd = dir.join("inspect.rrd");
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--preset",
        "tiny",
        "--episode",
        episode.to_str().unwrap(),
        "--frame",
        "4",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote") && out.contains("rerun "), "{out}");
    let t = times(&rrd, "denoise_step");
    for m in ["tracks", "dino", "depth", "rgb"] {
        for f in ["t+8", "t+16"] {
            let x_hat = format!("/pred/{m}/{f}/x_hat");
            let steps = t.get(&x_hat).unwrap_or_else(|| panic!("no {x_hat} in {:?}", t.keys().collect::<Vec<_>>()));
            assert_eq!(steps.len(), 8, "{x_hat}: {steps:?}");
            assert!(
                t.contains_key(&format!("/gt/{m}/{f}")) || t.contains_key(&format!("/gt/{m}/{f}/tracks")),
                "gt {m} {f}"
            );
        }
        assert_eq!(t[&format!("/error/{m}")].len(), 8, "error/{m}");
    }
    // ModAR runs the four modalities one after another, then actions: 40 steps in all
    let all: BTreeSet<i64> = t.values().flatten().copied().collect();
    assert_eq!(all, (0..40).collect(), "denoise_step timeline");
    assert_eq!(t["/pred/actions/tau"].len(), 8);
    // the action chunk as per-joint small multiples at each of the action stream's steps
    // (the last phase), beside the demonstration's and the cells' frames and joint names
    assert_eq!(t["/chunk/pred"].iter().copied().collect::<Vec<_>>(), (32..40).collect::<Vec<_>>(), "chunk/pred");
    for e in ["/chunk/gt", "/chunk/frames", "/chunk/labels"] {
        assert!(t.contains_key(e), "no {e}");
    }
    // the chunk through forward kinematics: each arm's tool path at every action step (the
    // path straightening as it denoises), the demonstration's from the first step
    for arm in ["left_tcp", "right_tcp"] {
        for part in ["line", "steps"] {
            let e = format!("/robot/paths/pred/{arm}/{part}");
            assert_eq!(t.get(&e).map(|s| s.iter().copied().collect::<Vec<_>>()), Some((32..40).collect()), "{e}");
            assert!(t.get(&format!("/robot/paths/gt/{arm}/{part}")).is_some_and(|s| s.contains(&0)), "gt {arm} {part}");
        }
    }
    assert_eq!(
        t["/pred/rgb/tau"].iter().copied().collect::<Vec<_>>(),
        (24..32).collect::<Vec<_>>(),
        "rgb is the fourth phase"
    );
    for e in ["/obs/rgb", "/obs/depth", "/obs/dino", "/attention/mask", "/attention/layer_0", "/attention/layer_2"] {
        assert!(t.contains_key(e), "no {e}");
    }
    // where each stream looked, at its phase's last step (the default): over the camera and
    // depth frames per layer and averaged, the masses beside the mean, a bar per key group
    for (stream, last) in [("tracks", 7), ("dino", 15), ("depth", 23), ("rgb", 31), ("actions", 39)] {
        for e in [
            format!("/attention/on_rgb/{stream}/mean"),
            format!("/attention/on_rgb/{stream}/layer_0"),
            format!("/attention/on_depth/{stream}/layer_2"),
            format!("/attention/on_rgb/{stream}/mean/mass"),
            format!("/attention/keys/{stream}"),
        ] {
            assert_eq!(t.get(&e).map(|s| s.iter().copied().collect::<Vec<_>>()), Some(vec![last]), "{e}");
        }
    }
    // the overlay's masses sum to what the bars claim: the observation's rgb patches are the
    // first key group (the preset observes rgb, depth, dino), and the groups sum to 1
    let tensor_data = rerun::Tensor::descriptor_data().component;
    let bar_values = rerun::BarChart::descriptor_values().component;
    for stream in ["tracks", "actions"] {
        let mass = rrd::tensors(&rrd, &format!("/attention/on_rgb/{stream}/mean/mass"), tensor_data, "denoise_step");
        let bars = rrd::tensors(&rrd, &format!("/attention/keys/{stream}"), bar_values, "denoise_step");
        assert_eq!(mass.len(), 1, "{stream}: one mean at the phase's last step");
        let (_, shape, patches) = &mass[0];
        assert_eq!(shape, &vec![4, 4], "the tiny preset's patch grid");
        let (_, _, groups) = &bars[0];
        let sum: f64 = patches.iter().sum();
        assert!((sum - groups[0]).abs() < 1e-4, "{stream}: patches sum to {sum}, the bar says {}", groups[0]);
        let total: f64 = groups.iter().sum();
        assert!((total - 1.0).abs() < 1e-3, "{stream}: key groups sum to {total}");
        assert!(patches.iter().all(|v| *v >= 0.0) && sum > 0.0, "{stream}: {patches:?}");
    }
    // ModAR's tracks come first: their keys hold no context, the actions' every earlier stream
    let groups_of =
        |s: &str| rrd::tensors(&rrd, &format!("/attention/keys/{s}"), bar_values, "denoise_step")[0].2.len();
    assert!(groups_of("actions") > groups_of("tracks") + 3, "the actions also see 4 contexts");
    let frames = times(&rrd, "frame");
    assert_eq!(frames["/actions/pred/left_shoulder_pan"].len(), 16);
    assert_eq!(frames["/actions/gt/right_gripper"].len(), 16);
    assert_eq!(frames["/robot/pred/left_hand"].len(), 16);
    assert!(frames.contains_key("/robot/actual/right_hand"));

    // compare: two seeds side by side under run_0/ and run_1/
    let cmp = dir.join("compare.rrd");
    let (ok, out, err) = run_modar(&[
        "compare",
        "--preset",
        "tiny",
        "--seeds",
        "0,1",
        "--episode",
        episode.to_str().unwrap(),
        "--no-x-tau",
        "--save",
        cmp.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let rows: Vec<&str> = out.lines().filter(|l| l.starts_with("run_")).collect();
    assert_eq!(rows.len(), 2, "{out}");
    let t = times(&cmp, "denoise_step");
    assert_eq!(t["/run_0/pred/depth/t+8/x_hat"].len(), 8);
    assert_eq!(t["/run_1/pred/depth/t+8/x_hat"].len(), 8);
    assert!(!t.contains_key("/run_0/pred/depth/t+8/x_tau"), "--no-x-tau");
    assert_eq!(t["/run_1/chunk/pred"].len(), 8);
    // each run's summary text leads its row of the side-by-side tab
    assert!(t.contains_key("/run_0/summary") && t.contains_key("/run_1/summary"), "no run summaries");
    assert!(rows[0].contains("seed=0") && rows[1].contains("seed=1") && rows[0].contains("beta="), "{out}");

    let (ok, _, err) = run_modar(&["inspect", "--preset", "tiny", "--episode", episode.to_str().unwrap()]);
    assert!(!ok && err.contains("--save"), "{err}");
    let (ok, _, err) = run_modar(&[
        "inspect",
        "--preset",
        "tiny",
        "--episode",
        "/nonexistent/e.mcap",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("/nonexistent/e.mcap"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A `.rrd` onto a disk that fills: an error naming the file and what is in it, not
/// Rerun's bare "file-writer thread shut down".
#[test]
fn a_recording_onto_a_full_disk_names_the_file() {
    let Some(disk) = SmallDisk::mount("rrd", "64K") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let rrd = disk.0.join("inspect.rrd");
    let (ok, _, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        root.join("assets/default/tiny-sim.safetensors").to_str().unwrap(),
        "--episode",
        root.join("assets/default/lift_00099.mcap").to_str().unwrap(),
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert!(!ok, "writing a .rrd onto a full disk reported success");
    assert!(
        err.contains(&format!("{}: writing the recording failed", rrd.display())) && err.contains("disk full"),
        "{err}"
    );
}

#[test]
fn an_inspection_video_has_a_frame_per_denoising_step_and_fills_in_as_it_denoises() {
    let dir = std::env::temp_dir().join(format!("modar-cli-inspect-video-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let root = std::path::Path::new(env!("MODAR_ROOT"));
    let ckpt = root.join("assets/default/tiny-sim.safetensors");
    let episode = root.join("assets/default/lift_00099.mcap");
    let mp4 = dir.join("denoise.mp4");
    let (ok, out, err) = run_modar(&[
        "inspect",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episode",
        episode.to_str().unwrap(),
        "--frame",
        "10",
        "--video",
        mp4.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    // only the video: no --save, so no Rerun recording
    assert!(out.contains("40 frames") && !out.contains("rerun "), "{out}");
    // tracks, depth, rgb, actions x 8 steps, then 2 s at 4 fps on the last
    let (frames, width, height) = modar_views::video::probe(&mp4).unwrap();
    // the layout: 56 px frames drawn 3x (168 px panels), a 144 px label column, 8 px
    // gaps, a 44 px header, a row of 196 px per stream
    assert_eq!((frames, width, height), (40, 856, 836));
    let panel = |frame: &[u8], x0: usize, y0: usize| -> Vec<f64> {
        let mut v = Vec::new();
        for y in y0 + 10..y0 + 158 {
            for x in x0 + 10..x0 + 158 {
                v.extend(frame[(y * width + x) * 3..(y * width + x) * 3 + 3].iter().map(|&b| b as f64));
            }
        }
        v
    };
    let mean_diff = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len() as f64;
    let rgb_row = 44 + 2 * 196;
    let (pred_x, truth_x) = (152, 152 + 2 * 176);
    let first = decode_video_frame(&mp4, 0, width, height);
    let last = decode_video_frame(&mp4, frames - 1, width, height);
    // at step 1 the rgb stream has not begun: its prediction panel is the background
    let background = vec![26.0; 148 * 148 * 3];
    assert!(mean_diff(&panel(&first, pred_x, rgb_row), &background) < 6.0);
    // at the end it is the model's prediction, close to the ground truth beside it (the
    // default's rgb error is about 0.04 of full scale), which is the same in every frame
    let (pred, truth) = (panel(&last, pred_x, rgb_row), panel(&last, truth_x, rgb_row));
    assert!(mean_diff(&truth, &background) > 60.0, "the ground truth is a picture");
    let err = mean_diff(&pred, &truth);
    assert!(err < 25.0, "the final rgb prediction is {err:.1} levels off the ground truth on average");
    assert!(mean_diff(&panel(&first, truth_x, rgb_row), &truth) < 3.0);
    std::fs::remove_dir_all(&dir).ok();
}

/// One HTTP/1.0 GET on the loopback: (status line, headers, body).
fn http_get(port: u16, path: &str) -> Option<(String, String, Vec<u8>)> {
    use std::io::{Read as _, Write as _};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(20))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: localhost\r\n\r\n").ok()?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).ok()?;
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head.lines().next().unwrap_or("").to_string();
    Some((status, head, raw[split + 4..].to_vec()))
}

#[test]
fn serve_web_serves_the_web_viewer_and_the_log_then_stops() {
    let root = std::path::Path::new(env!("MODAR_ROOT"));
    let ckpt = root.join("assets/default/tiny-sim.safetensors");
    let episode = root.join("assets/default/lift_00099.mcap");
    // a port of this process's own (two test runs side by side do not collide)
    let port = 20_000 + (std::process::id() % 20_000) as u16 * 2;
    let started = std::time::Instant::now();
    let child = std::process::Command::new(modar_tests::modar_bin())
        .args(["inspect", "--checkpoint", ckpt.to_str().unwrap(), "--episode", episode.to_str().unwrap()])
        .args(["--frame", "10", "--serve-web", &port.to_string(), "--serve-web-hold", "12"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // the page, once the server is up
    let mut page = None;
    for _ in 0..100 {
        page = http_get(port, "/");
        if page.is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let (status, _, body) = page.expect("the web viewer answers on its port");
    assert!(status.contains("200"), "{status}");
    let html = String::from_utf8_lossy(&body);
    assert!(html.contains("re_viewer"), "the page loads the viewer: {}", &html[..html.len().min(400)]);
    // the viewer itself (Wasm), served from the binary
    let (status, head, wasm) = http_get(port, "/re_viewer_bg.wasm").unwrap();
    assert!(status.contains("200") && head.to_lowercase().contains("application/wasm"), "{head}");
    // (the Wasm magic first, or after a chunk-size line if it came chunked)
    let magic = wasm.windows(4).take(32).any(|w| w == b"\0asm");
    assert!(wasm.len() > 10 << 20 && magic, "{} bytes", wasm.len());
    // the log's gRPC server on the next port
    assert!(std::net::TcpStream::connect(("127.0.0.1", port + 1)).is_ok(), "the log is served on {}", port + 1);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let url = format!("http://localhost:{port}/?url=rerun%2Bhttp://localhost:{}/proxy", port + 1);
    assert!(stdout.contains(&url) && stdout.contains("for 12 s"), "{stdout}");
    assert!(started.elapsed().as_secs() < 60, "it stops after the hold");
    // the servers are gone with it
    assert!(http_get(port, "/").is_none());
}
