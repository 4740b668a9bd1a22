//! Helpers for the end-to-end tests: locate and run the `modar` binary.

pub mod fuzz;

use std::path::PathBuf;
use std::process::{Command, Output};

/// Path of the `modar` binary built in the same profile as the tests.
pub fn modar_bin() -> PathBuf {
    // tests run from target/<profile>/deps/; the binary sits in target/<profile>/.
    let mut dir = std::env::current_exe().unwrap_or_default();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(format!("modar{}", std::env::consts::EXE_SUFFIX))
}

/// Runs `modar` with `args`; returns (success, stdout, stderr).
pub fn run_modar(args: &[&str]) -> (bool, String, String) {
    let out: Output = match Command::new(modar_bin()).args(args).output() {
        Ok(o) => o,
        Err(e) => return (false, String::new(), format!("could not start {}: {e}", modar_bin().display())),
    };
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Writes `episodes` generated tiny-size episodes of `frames` frames into `dir` with
/// `modar data synth` (every other one actionless when `mixed`).
pub fn synth_episodes(dir: &std::path::Path, episodes: usize, frames: usize, mixed: bool) {
    let (e, f) = (episodes.to_string(), frames.to_string());
    let out = dir.to_string_lossy().into_owned();
    let mut args = vec!["data", "synth", "--out", &out, "--episodes", &e, "--frames", &f, "--preset", "tiny"];
    if mixed {
        args.push("--mixed");
    }
    let (ok, _, err) = run_modar(&args);
    assert!(ok, "modar data synth failed: {err}");
}

/// `modar train --preset tiny --fit-to-data` on `data` for `steps` steps at `batch` into
/// `run`; the trainer's stderr (its --fit-to-data line) and the last checkpoint.
pub fn fit_tiny_model(data: &std::path::Path, run: &std::path::Path, steps: u64, batch: usize) -> (String, PathBuf) {
    let (s, b) = (steps.to_string(), batch.to_string());
    let (ok, out, err) = run_modar(&[
        "train",
        "--data",
        &data.to_string_lossy(),
        "--preset",
        "tiny",
        "--fit-to-data",
        "--out",
        &run.to_string_lossy(),
        "--steps",
        &s,
        "--batch",
        &b,
    ]);
    assert!(ok, "modar train failed:\n{out}\n{err}");
    (err, run.join(format!("checkpoints/step-{steps:08}.safetensors")))
}

/// One ALOHA transfer-cube expert episode (seed 5, 48x64) recorded into `dir/data` and a
/// 2-step model fitted to it in `dir/run`: the episode folder, the trainer's stderr and
/// the checkpoint.
pub fn tiny_aloha_model(dir: &std::path::Path) -> (PathBuf, String, PathBuf) {
    let data = dir.join("data");
    let (ok, out, err) = run_modar(&[
        "sim",
        "record",
        "--task",
        "aloha_transfer_cube",
        "--episodes",
        "1",
        "--seed",
        "5",
        "--aloha-size",
        "48x64",
        "--out",
        &data.to_string_lossy(),
    ]);
    assert!(ok, "{out}\n{err}");
    let (log, ckpt) = fit_tiny_model(&data, &dir.join("run"), 2, 2);
    (data, log, ckpt)
}

/// A tmpfs of `size` mounted for one test, unmounted when dropped (even on a panic).
#[derive(Debug)]
pub struct SmallDisk(pub PathBuf);

impl SmallDisk {
    /// `None` where this process may not mount (not root, or no tmpfs).
    pub fn mount(name: &str, size: &str) -> Option<Self> {
        let dir = std::env::temp_dir().join(format!("modar-small-disk-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).ok()?;
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs", dir.to_str()?])
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(Self(dir))
    }

    pub fn resize(&self, size: &str) {
        let s = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={size}"), &self.0.to_string_lossy()])
            .status();
        assert!(s.is_ok_and(|s| s.success()), "remounting {}", self.0.display());
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// Frame `index` of an MP4 decoded by FFmpeg to RGB.
pub fn decode_video_frame(path: &std::path::Path, index: usize, width: usize, height: usize) -> Vec<u8> {
    let out = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(path)
        .args(["-vf", &format!("select=eq(n\\,{index})"), "-frames:v", "1", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .unwrap_or_else(|e| panic!("running ffmpeg on {}: {e}", path.display()));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.stdout.len(), width * height * 3, "frame {index} of {}", path.display());
    out.stdout
}
