//! The viser subprocess (`views/viser/modar_viser.py`): started with a Python that has
//! viser, driven over its JSON-lines protocol on stdin/stdout, every request acknowledged.
//! If the subprocess dies, the next request fails with its exit status and the last lines
//! it wrote to stderr; dropping the handle stops it.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{Value, json};

use crate::error::{Result, ViewError};

/// How long the server may take to come up (first start imports numpy, trimesh, ...).
const START_TIMEOUT: Duration = Duration::from_secs(90);
/// How long one request may take to be acknowledged.
const REPLY_TIMEOUT: Duration = Duration::from_secs(60);
const STDERR_LINES: usize = 20;

/// The server script inside the project.
pub fn server_script() -> PathBuf {
    Path::new(env!("MODAR_ROOT")).join("views/viser/modar_viser.py")
}

/// A running viser server.
pub struct Viser {
    child: Child,
    stdin: Option<ChildStdin>,
    replies: Receiver<Value>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    next_id: u64,
    url: String,
}

impl std::fmt::Debug for Viser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Viser").field("pid", &self.child.id()).field("url", &self.url).finish()
    }
}

fn err(reason: impl Into<String>) -> ViewError {
    ViewError::Viser(reason.into())
}

impl Viser {
    /// Starts `script` with `python` on `port` (0: any free port) and waits until it serves.
    pub fn spawn(python: &Path, script: &Path, port: u16) -> Result<Self> {
        let mut child = Command::new(python)
            .arg("-u")
            .arg(script)
            .args(["--port", &port.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| err(format!("cannot start {} {}: {e}", python.display(), script.display())))?;
        let stdout = child.stdout.take().ok_or_else(|| err("no stdout pipe"))?;
        let stderr = child.stderr.take().ok_or_else(|| err("no stderr pipe"))?;
        let (tx, replies) = channel();
        std::thread::Builder::new()
            .name("viser-stdout".into())
            .spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(std::io::Result::ok) {
                    // Lines that are not JSON are not protocol (a stray print); skip them.
                    if let Ok(v) = serde_json::from_str::<Value>(&line)
                        && tx.send(v).is_err()
                    {
                        break;
                    }
                }
            })
            .map_err(|e| err(format!("reader thread: {e}")))?;
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let t = tail.clone();
        std::thread::Builder::new()
            .name("viser-stderr".into())
            .spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(std::io::Result::ok) {
                    if let Ok(mut q) = t.lock() {
                        if q.len() == STDERR_LINES {
                            q.pop_front();
                        }
                        q.push_back(line);
                    }
                }
            })
            .map_err(|e| err(format!("reader thread: {e}")))?;
        let stdin = child.stdin.take();
        let mut v = Self { child, stdin, replies, stderr: tail, next_id: 1, url: String::new() };
        let ready = v.wait(START_TIMEOUT, "starting")?;
        match (ready.get("event").and_then(Value::as_str), ready.get("url").and_then(Value::as_str)) {
            (Some("ready"), Some(url)) => v.url = url.to_string(),
            _ => return Err(err(format!("unexpected first line from the server: {ready}"))),
        }
        Ok(v)
    }

    /// Where the browser view is.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The subprocess' id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    fn died(&mut self, doing: &str) -> ViewError {
        // Give the stderr reader a moment to drain the last lines.
        std::thread::sleep(Duration::from_millis(200));
        let status = match self.child.try_wait() {
            Ok(Some(s)) => format!("exited ({s})"),
            Ok(None) => "stopped answering".to_string(),
            Err(e) => format!("cannot be waited for ({e})"),
        };
        let tail = self.stderr.lock().map(|q| q.iter().cloned().collect::<Vec<_>>().join("\n")).unwrap_or_default();
        err(format!(
            "the viser subprocess (pid {}) {status} while {doing}{}",
            self.child.id(),
            if tail.is_empty() { String::new() } else { format!("; its last output:\n{tail}") }
        ))
    }

    fn wait(&mut self, timeout: Duration, doing: &str) -> Result<Value> {
        match self.replies.recv_timeout(timeout) {
            Ok(v) => Ok(v),
            Err(RecvTimeoutError::Disconnected) => Err(self.died(doing)),
            Err(RecvTimeoutError::Timeout) => {
                Err(err(format!("no answer from the viser subprocess within {} s while {doing}", timeout.as_secs())))
            }
        }
    }

    /// Sends `{"cmd": cmd, ...fields}` and waits for its acknowledgement.
    pub fn send(&mut self, cmd: &str, mut fields: Value) -> Result<()> {
        let id = self.next_id;
        self.next_id += 1;
        let obj = fields.as_object_mut().ok_or_else(|| err("a request's fields must be a JSON object"))?;
        obj.insert("id".into(), json!(id));
        obj.insert("cmd".into(), json!(cmd));
        let line = format!("{fields}\n");
        let doing = format!("sending `{cmd}`");
        let written = match self.stdin.as_mut() {
            Some(stdin) => stdin.write_all(line.as_bytes()).and_then(|_| stdin.flush()).is_ok(),
            None => false,
        };
        if !written {
            return Err(self.died(&doing));
        }
        let reply = self.wait(REPLY_TIMEOUT, &doing)?;
        if reply.get("id").and_then(Value::as_u64) != Some(id) {
            return Err(err(format!("answer out of order for `{cmd}` (request {id}): {reply}")));
        }
        match reply.get("ok").and_then(Value::as_bool) {
            Some(true) => Ok(()),
            _ => Err(err(format!(
                "`{cmd}` failed: {}",
                reply.get("error").and_then(Value::as_str).unwrap_or("no reason given")
            ))),
        }
    }

    /// Whether the subprocess is still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Asks the server to stop and waits for it (killing it after 5 s).
    pub fn shutdown(mut self) -> Result<()> {
        let r = self.send("shutdown", json!({}));
        self.stdin = None;
        for _ in 0..50 {
            if !self.alive() {
                return r;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        r
    }
}

impl Drop for Viser {
    fn drop(&mut self) {
        // Closing stdin stops the server; kill it in case it is stuck.
        self.stdin = None;
        if matches!(self.child.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(300));
            if matches!(self.child.try_wait(), Ok(None)) {
                let _ = self.child.kill();
            }
        }
        let _ = self.child.wait();
    }
}

/// Flat `[x, y, z, ...]` of `points` (JSON numbers rounded to 0.1 mm to keep lines short).
pub fn flat_xyz(points: &[[f64; 3]]) -> Value {
    Value::Array(points.iter().flat_map(|p| p.iter().map(|&v| json!((v * 1e4).round() / 1e4))).collect())
}
