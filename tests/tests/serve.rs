//! `modar serve` end to end: the binary serving the embedded default over openpi's
//! websocket protocol to a websocket client written here (MessagePack with numpy arrays as
//! openpi-client's msgpack_numpy packs them), error replies, concurrent and vanishing
//! clients, the health check, the `.rrd` of the served inferences, and Ctrl-C.

mod rrd;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use modar_core::data::episode::read_episode;
use modar_tests::modar_bin;
use rmpv::Value;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

struct Server {
    child: Child,
    addr: String,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Server {
    fn start(extra: &[&str]) -> Self {
        Self::start_checkpoint(&repo().join("assets/default/tiny-sim.safetensors"), extra)
    }

    fn start_checkpoint(ckpt: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(modar_bin())
            .args(["serve", "--checkpoint", ckpt.to_str().unwrap(), "--port", "0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting modar serve");
        let (tx, lines) = mpsc::channel();
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        for pipe in [Box::new(out) as Box<dyn Read + Send>, Box::new(err)] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    let _ = tx.send(line);
                }
            });
        }
        let mut s = Self { child, addr: String::new(), lines, seen: Vec::new() };
        let line = s.wait_for("listening on ws://", Duration::from_secs(120));
        s.addr = line.split("ws://").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
        s
    }

    /// The first output line containing `needle` (stdout and stderr), failing after `limit`.
    fn wait_for(&mut self, needle: &str, limit: Duration) -> String {
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        let start = Instant::now();
        while let Some(left) = limit.checked_sub(start.elapsed()) {
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => break,
            }
        }
        panic!("no line with `{needle}` from modar serve; it said:\n{}", self.seen.join("\n"));
    }

    fn connect(&self) -> (WebSocket<MaybeTlsStream<TcpStream>>, Value) {
        let (mut ws, _) = tungstenite::connect(format!("ws://{}", self.addr)).expect("connecting");
        let meta = match ws.read().expect("metadata") {
            Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            other => panic!("the first message is the metadata, not {other:?}"),
        };
        (ws, meta)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn get<'a>(v: &'a Value, key: &str) -> &'a Value {
    let Value::Map(pairs) = v else { panic!("{v} is not a map") };
    let found = pairs.iter().find(|(k, _)| match k {
        Value::String(s) => s.as_str() == Some(key),
        Value::Binary(b) => b == key.as_bytes(),
        _ => false,
    });
    &found.unwrap_or_else(|| panic!("no `{key}` in {v}")).1
}

/// An array as msgpack_numpy packs it (bin keys).
fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("__ndarray__"), Value::Boolean(true)),
        (key("data"), Value::Binary(data)),
        (key("dtype"), Value::from(dtype)),
        (key("shape"), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Frame 10 of the bundled lift episode as an openpi-style observation.
fn observation(seed: Option<u64>) -> Vec<(Value, Value)> {
    let ep = read_episode(&repo().join("assets/default/lift_00099.mcap")).unwrap();
    let cam = ep.meta.camera.clone().unwrap();
    let f = &ep.frames[10];
    let (h, w) = (cam.height, cam.width);
    let mut obs = vec![
        (
            Value::from("images"),
            Value::Map(vec![(Value::from("cam_high"), ndarray("|u1", &[h, w, 3], f.rgb.clone().unwrap()))]),
        ),
        (Value::from("depth"), ndarray("<f4", &[h, w], f32s(f.depth.as_ref().unwrap()))),
        (Value::from("state"), ndarray("<f4", &[14], f32s(f.proprio.as_ref().unwrap()))),
        (Value::from("prompt"), Value::from("lift")),
    ];
    if let Some(s) = seed {
        obs.push((Value::from("seed"), Value::from(s)));
    }
    obs
}

fn pack(obs: Vec<(Value, Value)>) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &Value::Map(obs)).unwrap();
    out
}

fn with(mut obs: Vec<(Value, Value)>, key: &str, v: Option<Value>) -> Vec<u8> {
    obs.retain(|(k, _)| k.as_str() != Some(key));
    if let Some(v) = v {
        obs.push((Value::from(key), v));
    }
    pack(obs)
}

enum Reply {
    Actions(Vec<f32>, Vec<u64>, Value),
    Error(String),
}

fn infer(ws: &mut WebSocket<MaybeTlsStream<TcpStream>>, bytes: Vec<u8>) -> Reply {
    ws.send(Message::binary(bytes)).unwrap();
    match ws.read().unwrap() {
        Message::Text(t) => Reply::Error(t.to_string()),
        Message::Binary(b) => {
            let v = rmpv::decode::read_value(&mut &b[..]).unwrap();
            let a = get(&v, "actions");
            assert_eq!(get(a, "dtype").as_str(), Some("<f4"));
            let shape: Vec<u64> = get(a, "shape").as_array().unwrap().iter().map(|d| d.as_u64().unwrap()).collect();
            let data = get(a, "data").as_slice().unwrap();
            let values = data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            Reply::Actions(values, shape, get(&v, "server_timing").clone())
        }
        other => panic!("unexpected reply {other:?}"),
    }
}

fn actions(r: Reply) -> Vec<f32> {
    match r {
        Reply::Actions(v, shape, timing) => {
            assert_eq!(shape, [16, 14]);
            assert!(v.iter().all(|x| x.is_finite()));
            assert!(get(&timing, "infer_ms").as_f64().unwrap() > 0.0);
            v
        }
        Reply::Error(e) => panic!("expected actions, got the error {e}"),
    }
}

fn error(r: Reply) -> String {
    match r {
        Reply::Error(e) => e,
        Reply::Actions(..) => panic!("expected an error reply, got actions"),
    }
}

#[test]
fn serves_the_default_over_openpis_protocol_and_keeps_serving_through_bad_input() {
    let dir = std::env::temp_dir().join(format!("modar-serve-{}", std::process::id()));
    let rrd = dir.join("served.rrd");
    let mut server = Server::start(&["--action-samples", "2", "--save", rrd.to_str().unwrap()]);
    let (mut ws, meta) = server.connect();
    assert_eq!(get(&meta, "action_horizon").as_u64(), Some(16));
    assert_eq!(get(&meta, "action_dim").as_u64(), Some(14));
    let joints = get(&meta, "joint_names").as_array().unwrap();
    assert_eq!(joints.len(), 14);
    assert!(joints.iter().all(|j| j.as_str().is_some_and(|s| !s.starts_with("joint_"))), "{joints:?}");
    let tasks: Vec<&str> = get(&meta, "tasks").as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    assert_eq!(tasks, ["lift", "place_in_bin", "press_buttons"]);
    assert_eq!(get(get(&meta, "sampling"), "action_samples").as_u64(), Some(2));
    assert_eq!(get(get(&meta, "sampling"), "replan_every").as_u64(), Some(8));

    // the same seed gives the same chunk; another seed another one
    let a = actions(infer(&mut ws, pack(observation(Some(5)))));
    let b = actions(infer(&mut ws, pack(observation(Some(5)))));
    let c = actions(infer(&mut ws, pack(observation(Some(6)))));
    assert_eq!(a, b);
    assert_ne!(a, c);
    // the chunk is in joint units: its first step lies near the current joint positions
    let ep = read_episode(&repo().join("assets/default/lift_00099.mcap")).unwrap();
    let q = ep.frames[10].proprio.clone().unwrap();
    let far = a[..14].iter().zip(&q).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(far < 0.5, "first action {:?} is {far} rad from the state {q:?}", &a[..14]);

    // bad requests: a clear error naming the key, and the connection goes on
    assert!(error(infer(&mut ws, with(observation(None), "state", None))).contains("missing key `state`"));
    let short = ndarray("<f4", &[7], f32s(&[0.0; 7]));
    assert!(
        error(infer(&mut ws, with(observation(None), "state", Some(short)))).contains("expects 14 joint positions")
    );
    let nan = ndarray("<f4", &[14], f32s(&[f32::NAN; 14]));
    assert!(error(infer(&mut ws, with(observation(None), "state", Some(nan)))).contains("`state`: value 0 is NaN"));
    let wrong = ndarray("<i8", &[14], vec![0; 14 * 8]);
    assert!(error(infer(&mut ws, with(observation(None), "depth", Some(wrong)))).contains("`depth`"));
    let task = error(infer(&mut ws, with(observation(None), "prompt", Some(Value::from("stack")))));
    assert!(task.contains("`stack` is not one of the model's tasks"), "{task}");
    assert!(error(infer(&mut ws, b"\x85\xa3abc".to_vec())).contains("not a MessagePack message"));
    assert!(error(infer(&mut ws, b"\x93\x01\x02\x03".to_vec())).contains("a map of observation keys"));
    ws.send(Message::text("hello")).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Text(t) if t.contains("binary message")));
    // a CHW float image at twice the size is resized server-side
    let ep_cam = ep.meta.camera.clone().unwrap();
    let (h, w) = (ep_cam.height * 2, ep_cam.width * 2);
    let rgb = ep.frames[10].rgb.clone().unwrap();
    let mut chw = vec![0f32; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..3 {
                chw[ch * h * w + y * w + x] = rgb[((y / 2) * ep_cam.width + x / 2) * 3 + ch] as f32 / 255.0;
            }
        }
    }
    let big = Value::Map(vec![(Value::from("cam_high"), ndarray("<f4", &[3, h, w], f32s(&chw)))]);
    let d = actions(infer(&mut ws, with(observation(Some(5)), "images", Some(big))));
    let gap = d.iter().zip(&a).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(gap < 0.05, "a 2x upscaled frame should act almost as the original (max gap {gap})");

    // a client that vanishes mid-request does not stop the server; two clients at once are
    // both answered, one after the other
    {
        let (mut gone, _) = server.connect();
        gone.send(Message::binary(pack(observation(Some(1))))).unwrap();
    }
    let (mut other, _) = server.connect();
    other.send(Message::binary(pack(observation(Some(7))))).unwrap();
    ws.send(Message::binary(pack(observation(Some(5))))).unwrap();
    let from_other = match other.read().unwrap() {
        Message::Binary(_) => true,
        m => panic!("{m:?}"),
    };
    assert!(from_other);
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));

    // openpi's health check
    let mut http = TcpStream::connect(&server.addr).unwrap();
    http.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut answer = String::new();
    let _ = http.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");

    // every request's latency is printed; Ctrl-C shuts it down cleanly and the log is whole
    server.wait_for("request 6 from", Duration::from_secs(60));
    drop(ws);
    drop(other);
    // SAFETY: sending SIGINT to the child this test started.
    #[allow(unsafe_code)]
    unsafe {
        libc::kill(server.child.id() as i32, libc::SIGINT);
    }
    let start = Instant::now();
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "modar serve did not stop on SIGINT");
        std::thread::sleep(Duration::from_millis(50));
    };
    let done = server.wait_for("shut down:", Duration::from_secs(5));
    assert!(status.success(), "exit {status:?}; said {}", server.seen.join("\n"));
    assert!(done.contains("refused"), "{done}");
    let answered: u64 = done.split("shut down: ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(answered >= 7, "{done}");
    check_log(&rrd, answered);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The log holds every answered request on the `request` timeline: the observation, each
/// stream's denoising steps and the served chunk.
fn check_log(rrd: &Path, answered: u64) {
    let times = rrd::times(rrd, "request");
    let at = |e: &str| times.get(e).unwrap_or_else(|| panic!("no {e} in {}: {:?}", rrd.display(), times.keys()));
    let obs = at("/obs/rgb");
    assert!(obs.len() as u64 >= answered - 1, "{obs:?}");
    // ... and where each request's actions looked, over its own camera frame
    for e in [
        "/pred/depth/t+8/x_hat",
        "/pred/rgb/t+16/x_hat",
        "/chunk/pred",
        "/request/summary",
        "/attention/on_rgb/actions/mean",
        "/attention/keys/actions",
    ] {
        assert_eq!(at(e), obs, "{e} on the same requests as the observation");
    }
    let steps = rrd::times(rrd, "denoise_step");
    assert!(steps.get("/pred/actions/tau").is_some_and(|s| s.len() >= 8), "{:?}", steps.get("/pred/actions/tau"));
}

/// The real client robot code uses (openpi-client 0.1.2 from PyPI, in .openpi-venv made by
/// scripts/setup-openpi-client) against the binary: scripts/openpi-client-check.py.
#[test]
fn the_real_openpi_client_round_trips_with_modar_serve() {
    if Command::new("python3").arg("--version").output().is_err() {
        eprintln!("skipped: no python3 on this machine");
        return;
    }
    let setup = Command::new(repo().join("scripts/setup-openpi-client")).output().expect("running the setup script");
    assert!(setup.status.success(), "scripts/setup-openpi-client failed: {}", String::from_utf8_lossy(&setup.stderr));
    let server = Server::start(&[]);
    let out = Command::new(repo().join(".openpi-venv/bin/python"))
        .arg(repo().join("scripts/openpi-client-check.py"))
        .args(["--url", &format!("ws://{}", server.addr)])
        .output()
        .expect("running the client check");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the openpi client check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(v["actions_shape"], serde_json::json!([16, 14]));
    assert_eq!(v["server"], "modar serve");
    let errors = v["errors"].as_array().unwrap();
    assert_eq!(errors.len(), 5);
    assert!(errors.iter().all(|e| e.as_str().unwrap().contains("Error in inference server")), "{errors:?}");
}

/// gym-aloha's own environment (the PyPI package with the MuJoCo and dm_control it
/// installs, in .gym-aloha-venv made by scripts/setup-gym-aloha) driving a served ALOHA
/// checkpoint through the real openpi-client: scripts/gym-aloha-eval.py. Its episodes start
/// where modar-sim's port starts them for the same seeds (numpy's generator, the same
/// draws), and its camera shows what the port's renders for that seed.
#[test]
fn gym_alohas_own_environment_runs_a_served_aloha_checkpoint() {
    use modar_tests::run_modar;
    if Command::new("python3").arg("--version").output().is_err() {
        eprintln!("skipped: no python3 on this machine");
        return;
    }
    let setup = Command::new(repo().join("scripts/setup-gym-aloha")).output().expect("running the setup script");
    assert!(setup.status.success(), "scripts/setup-gym-aloha failed: {}", String::from_utf8_lossy(&setup.stderr));
    let dir = std::env::temp_dir().join(format!("modar-gym-aloha-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let (data, _, ckpt) = modar_tests::tiny_aloha_model(&dir);
    let server = Server::start_checkpoint(&ckpt, &[]);
    let (json, first) = (dir.join("gym.jsonl"), dir.join("first.rgb"));
    let out = Command::new(repo().join(".gym-aloha-venv/bin/python"))
        .arg(repo().join("scripts/gym-aloha-eval.py"))
        .args(["--url", &format!("ws://{}", server.addr), "--task", "transfer_cube", "--episodes", "2"])
        .args(["--seed", "5", "--steps", "24", "--json", json.to_str().unwrap()])
        .args(["--first-frame", first.to_str().unwrap()])
        .output()
        .expect("running gym-aloha-eval.py");
    assert!(
        out.status.success(),
        "gym-aloha-eval.py failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let row: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&json).unwrap().trim()).unwrap();
    assert_eq!(row["simulator"], "gym-aloha");
    // gym-aloha's own renders at every step (which the script skips by default) change no
    // episode: rendering reads the state
    let every = dir.join("every.jsonl");
    let out = Command::new(repo().join(".gym-aloha-venv/bin/python"))
        .arg(repo().join("scripts/gym-aloha-eval.py"))
        .args(["--url", &format!("ws://{}", server.addr), "--task", "transfer_cube", "--episodes", "2"])
        .args(["--seed", "5", "--steps", "24", "--render-every-step", "--json", every.to_str().unwrap()])
        .output()
        .expect("running gym-aloha-eval.py");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let every: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&every).unwrap().trim()).unwrap();
    assert_eq!(
        (&row["renders"], &every["renders"]),
        (&serde_json::json!("at requests"), &serde_json::json!("every step"))
    );
    assert_eq!(row["per_episode"], every["per_episode"], "the same episodes with gym-aloha's renders");
    assert_eq!(row["image_size"], serde_json::json!([48, 64]), "rendered at the training camera's size");
    // the port's initial conditions for the same seeds (the expert's evaluation lists them)
    let ours_json = dir.join("ours.jsonl");
    let (ok, _, err) = run_modar(&[
        "sim",
        "eval",
        "--task",
        "aloha_transfer_cube",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--json",
        ours_json.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let ours: serde_json::Value = serde_json::from_str(std::fs::read_to_string(&ours_json).unwrap().trim()).unwrap();
    for k in 0..2 {
        let (e, o) = (&row["per_episode"][k], &ours["per_episode"][k]);
        assert_eq!((&e["seed"], &o["seed"]), (&serde_json::json!(5 + k), &serde_json::json!(5 + k)));
        // 24 steps replanned every 16 (the 2-step model's whole chunk): two requests
        assert_eq!(e["requests"], 2, "{e}");
        let theirs: Vec<f64> = serde_json::from_value(e["objects"][0].clone()).unwrap();
        let port: Vec<f64> = serde_json::from_value(o["objects"][0].clone()).unwrap();
        assert!(
            theirs.len() == 7 && theirs.iter().zip(&port).all(|(a, b)| (a - b).abs() < 1e-12),
            "seed {}: gym-aloha put the cube at {theirs:?}, the port at {port:?}",
            5 + k
        );
    }
    // seed 5's first picture from both simulators (the port's is the recorded episode's
    // frame 0): the same scene
    let theirs = std::fs::read(&first).unwrap();
    let ep = read_episode(&data.join("aloha_transfer_cube_00005.mcap")).unwrap();
    let (start, end) = (ep.frames[0].rgb.clone().unwrap(), ep.frames[399].rgb.clone().unwrap());
    assert_eq!(theirs.len(), start.len());
    let mean_diff =
        |a: &[u8], b: &[u8]| a.iter().zip(b).map(|(x, y)| f64::from(x.abs_diff(*y))).sum::<f64>() / a.len() as f64;
    let (same, later) = (mean_diff(&theirs, &start), mean_diff(&theirs, &end));
    eprintln!("gym-aloha's first frame against the port's: mean |diff| {same:.2} (against its last frame: {later:.2})");
    assert!(same < 2.0 && same < 0.5 * later, "mean |diff| {same:.2}, against the episode's end {later:.2}");
    drop(server);
    std::fs::remove_dir_all(&dir).ok();
}
