//! Normalisation statistics of a folder of episodes: per-dimension mean and standard
//! deviation of actions and proprio, per-channel of DINO features, and of depth. Computed
//! once (`modar data stats`), stored as JSON, later saved inside checkpoints.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::read_episode;
use crate::error::{ModarError, Result};

/// Version of the statistics file.
pub const STATS_VERSION: u32 = 1;

/// Mean and standard deviation per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Moments {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Samples per dimension.
    pub count: u64,
}

/// The statistics file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    pub version: u32,
    pub episodes: usize,
    pub frames: usize,
    pub actions: Option<Moments>,
    pub proprio: Option<Moments>,
    /// One dimension: depth in metres over all pixels.
    pub depth: Option<Moments>,
    /// Per feature channel.
    pub dino: Option<Moments>,
}

/// Welford accumulators, one per dimension (f64, so millions of samples stay exact enough).
#[derive(Debug, Default)]
struct Accum {
    n: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Accum {
    /// Adds one sample of `values.len()` dimensions.
    fn push(&mut self, values: impl ExactSizeIterator<Item = f64>, what: &str, path: &Path) -> Result<()> {
        if self.mean.is_empty() {
            self.mean = vec![0.0; values.len()];
            self.m2 = vec![0.0; values.len()];
        } else if values.len() != self.mean.len() {
            return Err(ModarError::Batch(format!(
                "{}: {what} has {} dimensions, earlier episodes {}",
                path.display(),
                values.len(),
                self.mean.len()
            )));
        }
        self.n += 1;
        let n = self.n as f64;
        for ((x, mean), m2) in values.zip(&mut self.mean).zip(&mut self.m2) {
            let d = x - *mean;
            *mean += d / n;
            *m2 += d * (x - *mean);
        }
        Ok(())
    }

    fn finish(self) -> Option<Moments> {
        (self.n > 0).then(|| Moments {
            std: self.m2.iter().map(|m2| (m2 / self.n as f64).sqrt()).collect(),
            mean: self.mean,
            count: self.n,
        })
    }
}

impl NormStats {
    /// Reads every episode once.
    pub fn compute(files: &[PathBuf]) -> Result<Self> {
        let (mut actions, mut proprio, mut depth, mut dino) =
            (Accum::default(), Accum::default(), Accum::default(), Accum::default());
        let mut frames = 0;
        for path in files {
            let ep = read_episode(path)?;
            frames += ep.frames.len();
            for f in &ep.frames {
                if let Some(a) = &f.action {
                    actions.push(a.iter().map(|&v| v as f64), "actions", path)?;
                }
                if let Some(q) = &f.proprio {
                    proprio.push(q.iter().map(|&v| v as f64), "proprio", path)?;
                }
                if let Some(d) = &f.depth {
                    for &v in d {
                        depth.push(std::iter::once(v as f64), "depth", path)?;
                    }
                }
                if let (Some(x), Some([c, r, cc])) = (&f.dino, ep.meta.dino_shape) {
                    let hw = r * cc;
                    for p in 0..hw {
                        dino.push((0..c).map(|ch| x[ch * hw + p] as f64), "dino", path)?;
                    }
                }
            }
        }
        Ok(Self {
            version: STATS_VERSION,
            episodes: files.len(),
            frames,
            actions: actions.finish(),
            proprio: proprio.finish(),
            depth: depth.finish(),
            dino: dino.finish(),
        })
    }

    /// Writes the file atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let io = |e: std::io::Error| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() };
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() })?;
        let tmp = path.with_extension("json.partial");
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bad = |reason: String| ModarError::ConfigFile { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let stats: Self = serde_json::from_str(&text).map_err(|e| bad(format!("not a statistics file: {e}")))?;
        if stats.version != STATS_VERSION {
            return Err(bad(format!("statistics version {} (this build reads {STATS_VERSION})", stats.version)));
        }
        Ok(stats)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::episode::{EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame};

    #[test]
    fn moments_match_the_closed_form_and_the_file_round_trips() {
        let dir = std::env::temp_dir().join(format!("modar-stats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let meta = EpisodeMeta {
            format_version: FORMAT_VERSION,
            task: "t".into(),
            labeled: true,
            joint_names: vec!["a".into(), "b".into()],
            control_rate_hz: 10.0,
            camera: None,
            has_rgb: false,
            has_depth: false,
            has_proprio: false,
            dino_shape: None,
            track_grids: vec![],
            track_offsets: vec![],
            units: Default::default(),
        };
        let path = dir.join("e.mcap");
        let mut w = EpisodeWriter::create(&path, &meta).unwrap();
        for i in 0..5 {
            // dimension a: 0..4 (mean 2, population std sqrt(2)); b: constant 7
            w.write_frame(&Frame { action: Some(vec![i as f32, 7.0]), ..Default::default() }).unwrap();
        }
        w.finish().unwrap();
        let stats = NormStats::compute(std::slice::from_ref(&path)).unwrap();
        let a = stats.actions.as_ref().unwrap();
        assert_eq!(a.count, 5);
        assert!((a.mean[0] - 2.0).abs() < 1e-12 && (a.std[0] - 2f64.sqrt()).abs() < 1e-12);
        assert!((a.mean[1] - 7.0).abs() < 1e-12 && a.std[1].abs() < 1e-12);
        assert!(stats.proprio.is_none() && stats.depth.is_none());
        let file = dir.join("stats.json");
        stats.save(&file).unwrap();
        assert_eq!(NormStats::load(&file).unwrap(), stats);
        std::fs::write(&file, "{\"version\": 9}").unwrap();
        let e = NormStats::load(&file).unwrap_err().to_string();
        assert!(e.contains("stats.json"), "{e}");
    }
}
