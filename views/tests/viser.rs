//! The viser subprocess and its protocol: a scene sent and acknowledged, a bad request
//! answered with its reason, a killed subprocess reported (exit status and its last
//! output), a missing interpreter named. Installs viser into the project's .viser-venv
//! first (scripts/setup-viser, idempotent).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use modar_views::viser::{Viser, flat_xyz, server_script};
use serde_json::json;

fn python() -> PathBuf {
    let root = Path::new(env!("MODAR_ROOT"));
    let status = std::process::Command::new("bash").arg(root.join("scripts/setup-viser")).status().unwrap();
    assert!(status.success(), "scripts/setup-viser failed");
    root.join(".viser-venv/bin/python")
}

fn urdf() -> String {
    std::path::Path::new(env!("MODAR_ROOT")).join("assets/urdf/bimanual.urdf").display().to_string()
}

#[test]
fn a_scene_is_acknowledged_request_by_request() {
    let mut v = Viser::spawn(&python(), &server_script(), 0).unwrap();
    assert!(v.url().starts_with("http://127.0.0.1:"), "{}", v.url());
    // The page is served.
    let port: u16 = v.url().rsplit(':').next().unwrap().parse().unwrap();
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    use std::io::{Read, Write};
    s.write_all(b"GET / HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
    let mut page = Vec::new();
    s.read_to_end(&mut page).unwrap();
    let page = String::from_utf8_lossy(&page);
    assert!(page.starts_with("HTTP/1.1 200") && page.contains("<html"), "{}", &page[..page.len().min(200)]);

    v.send("title", json!({"text": "test scene"})).unwrap();
    v.send("robot", json!({"urdf": urdf()})).unwrap();
    v.send("joints", json!({"names": ["left_elbow", "right_elbow"], "values": [0.4, -0.4]})).unwrap();
    let cloud: Vec<[f64; 3]> = (0..100).map(|i| [i as f64 * 0.01, 0.0, 0.5]).collect();
    v.send("points", json!({"name": "/obs", "xyz": flat_xyz(&cloud), "rgb": [200, 200, 200], "size": 0.01})).unwrap();
    for step in 0..4 {
        v.send("path", json!({"name": "/pred/left", "step": step, "xyz": flat_xyz(&cloud[..10]), "rgb": [255, 0, 0]}))
            .unwrap();
    }
    v.send("lines", json!({"name": "/tracks", "step": 2, "xyz": flat_xyz(&cloud[..4]), "rgb": [0, 255, 0]})).unwrap();
    v.send("camera", json!({"position": [1.0, 0.0, 1.0], "look_at": [0.0, 0.0, 0.5]})).unwrap();
    // Bad requests come back with their reason, and the server goes on.
    let e = v.send("points", json!({"name": "/bad", "xyz": [0.0, 1.0], "rgb": [1, 2, 3]})).unwrap_err().to_string();
    assert!(e.contains("`points` failed") && e.contains("xyz triples"), "{e}");
    let e = v.send("joints", json!({"names": ["no_such_joint"], "values": [1.0]})).unwrap_err().to_string();
    assert!(e.contains("none of the joints"), "{e}");
    let e = v.send("teleport", json!({})).unwrap_err().to_string();
    assert!(e.contains("unknown command `teleport`"), "{e}");
    v.send("title", json!({"text": "still here"})).unwrap();
    assert!(v.alive());
    v.shutdown().unwrap();
}

#[test]
fn a_killed_subprocess_is_reported_and_a_missing_python_named() {
    let mut v = Viser::spawn(&python(), &server_script(), 0).unwrap();
    v.send("robot", json!({"urdf": urdf()})).unwrap();
    let pid = v.pid();
    let status = std::process::Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
    assert!(status.success());
    let cloud: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 0.0, 1.0]).collect();
    // Mid-stream: the next requests fail, saying the subprocess is gone.
    let mut errors = Vec::new();
    for step in 0..3 {
        if let Err(e) = v.send("points", json!({"name": "/p", "step": step, "xyz": flat_xyz(&cloud), "rgb": [1, 2, 3]}))
        {
            errors.push(e.to_string());
        }
    }
    assert_eq!(errors.len(), 3, "{errors:?}");
    assert!(errors[0].contains(&format!("pid {pid}")) && errors[0].contains("exited"), "{}", errors[0]);
    assert!(!v.alive());
    drop(v);

    let e = Viser::spawn(Path::new("/nonexistent/python3"), &server_script(), 0).unwrap_err().to_string();
    assert!(e.contains("cannot start /nonexistent/python3"), "{e}");
}
