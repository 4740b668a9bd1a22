//! Computing [`NormStats`] from a folder of episodes: every episode read once, Welford
//! accumulators in f64 (`modar data stats`). The statistics' types and file format live
//! with the model (`model/stats.rs`).

use std::path::{Path, PathBuf};

use crate::data::episode::read_episode;
use crate::error::{ModarError, Result};
use crate::model::{Moments, NormStats, STATS_VERSION};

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
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::data::episode::{EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame};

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
            rollout: None,
            takeover: None,
            source: None,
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
