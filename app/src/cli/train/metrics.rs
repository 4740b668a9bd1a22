//! `run/metrics.jsonl`: one JSON object per line, appended and flushed at once, so a
//! killed run keeps every line and a resumed one drops the steps it repeats.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use modar_core::Stream;
use modar_core::checkpoint::write_atomic;
use modar_core::train::StepReport;
use serde_json::json;

/// Appends one JSON object per line, flushed at once (a killed run keeps every line).
pub(super) struct Metrics {
    file: std::fs::File,
    path: PathBuf,
}

impl Metrics {
    /// Opens `path` for appending, first dropping lines of steps after `keep_until` (the
    /// steps a resumed run repeats).
    pub(super) fn open(path: &Path, keep_until: u64) -> Result<Self> {
        if let Ok(text) = std::fs::read_to_string(path) {
            let kept: Vec<&str> = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                        .is_some_and(|s| s <= keep_until)
                })
                .collect();
            let mut body = kept.join("\n");
            if !body.is_empty() {
                body.push('\n');
            }
            write_atomic(path, body.as_bytes())?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(Self { file, path: path.to_path_buf() })
    }

    pub(super) fn write(&mut self, value: serde_json::Value) -> Result<()> {
        writeln!(self.file, "{value}").with_context(|| format!("writing {}", self.path.display()))
    }
}

pub(super) fn streams_json(per_stream: &std::collections::BTreeMap<Stream, f32>) -> serde_json::Value {
    per_stream.iter().map(|(s, v)| (s.name().to_string(), json!(v))).collect::<serde_json::Map<_, _>>().into()
}

pub(super) fn streams_text(per_stream: &std::collections::BTreeMap<Stream, f32>) -> String {
    per_stream.iter().map(|(s, v)| format!("{s} {v:.3}")).collect::<Vec<_>>().join(" ")
}

/// One training step's line; `data_wait_secs` is the part of the step spent waiting for
/// its batch (the data pipeline falling behind shows there).
pub(super) fn log_step(
    metrics: &mut Metrics,
    r: &StepReport,
    samples_per_sec: f64,
    train_secs: f64,
    data_wait_secs: f64,
) -> Result<()> {
    metrics.write(json!({
        "kind": "train",
        "step": r.step,
        "loss": r.loss,
        "streams": streams_json(&r.per_stream),
        "grad_norm": r.grad_norm,
        "lr": r.lr,
        "samples_per_sec": samples_per_sec,
        "train_secs": train_secs,
        "data_wait_secs": data_wait_secs,
    }))
}
