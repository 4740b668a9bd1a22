//! Computing [`NormStats`] from a folder of episodes: every episode read once (in parallel),
//! its moments taken per dimension in f64 and merged across episodes with Chan et al.'s
//! pairwise update (`modar data stats`). The statistics' types and file format live with
//! the model (`model/stats.rs`).
//!
//! Each episode's block is reduced in two passes over contiguous values (mean, then squared
//! deviations), where a Welford update per depth pixel cost a division per value: over the
//! 3,750 episodes of a large folder that was 20 minutes before a run's first step.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::data::episode::read_episode;
use crate::error::{ModarError, Result};
use crate::model::{Moments, NormStats, STATS_VERSION};

/// Count, mean and sum of squared deviations per dimension (f64, so millions of samples stay
/// exact enough).
#[derive(Debug, Default)]
struct Accum {
    n: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Accum {
    /// The moments of `columns`, each dimension's samples (all of one length).
    fn of_columns<'a>(columns: impl ExactSizeIterator<Item = &'a [f32]>) -> Self {
        let mut acc = Accum::default();
        for col in columns {
            acc.n = col.len() as u64;
            let mean = col.iter().map(|&v| v as f64).sum::<f64>() / col.len().max(1) as f64;
            acc.m2.push(col.iter().map(|&v| (v as f64 - mean).powi(2)).sum());
            acc.mean.push(mean);
        }
        acc
    }

    /// Adds `other`'s samples (Chan, Golub and LeVeque's pairwise update); `what` and `path`
    /// name a dimension mismatch.
    fn merge(&mut self, other: Accum, what: &str, path: &Path) -> Result<()> {
        if other.n == 0 {
            return Ok(());
        }
        if self.n == 0 {
            *self = other;
            return Ok(());
        }
        if other.mean.len() != self.mean.len() {
            return Err(ModarError::Batch(format!(
                "{}: {what} has {} dimensions, earlier episodes {}",
                path.display(),
                other.mean.len(),
                self.mean.len()
            )));
        }
        let (na, nb) = (self.n as f64, other.n as f64);
        let total = na + nb;
        for d in 0..self.mean.len() {
            let delta = other.mean[d] - self.mean[d];
            self.mean[d] += delta * nb / total;
            self.m2[d] += other.m2[d] + delta * delta * na * nb / total;
        }
        self.n += other.n;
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

/// One episode's moments.
#[derive(Default)]
struct Partial {
    frames: usize,
    actions: Accum,
    proprio: Accum,
    depth: Accum,
    dino: Accum,
}

/// Per-frame vectors as columns, one per dimension (every frame of one width, else an
/// error naming `path`).
fn columns<'a>(rows: impl Iterator<Item = &'a Vec<f32>>, what: &str, path: &Path) -> Result<Vec<Vec<f32>>> {
    let mut cols: Vec<Vec<f32>> = Vec::new();
    for (i, row) in rows.enumerate() {
        if i == 0 {
            cols = vec![Vec::new(); row.len()];
        } else if row.len() != cols.len() {
            return Err(ModarError::Batch(format!(
                "{}: {what} has {} dimensions in frame {i}, {} in its first",
                path.display(),
                row.len(),
                cols.len()
            )));
        }
        for (c, &v) in cols.iter_mut().zip(row) {
            c.push(v);
        }
    }
    Ok(cols)
}

fn partial(path: &Path) -> Result<Partial> {
    let ep = read_episode(path)?;
    let actions = columns(ep.frames.iter().filter_map(|f| f.action.as_ref()), "actions", path)?;
    let proprio = columns(ep.frames.iter().filter_map(|f| f.proprio.as_ref()), "proprio", path)?;
    let mut p = Partial {
        frames: ep.frames.len(),
        actions: Accum::of_columns(actions.iter().map(Vec::as_slice)),
        proprio: Accum::of_columns(proprio.iter().map(Vec::as_slice)),
        ..Default::default()
    };
    for f in &ep.frames {
        if let Some(d) = &f.depth {
            p.depth.merge(Accum::of_columns(std::iter::once(d.as_slice())), "depth", path)?;
        }
        if let (Some(x), Some([c, r, cc])) = (&f.dino, ep.meta.dino_shape) {
            // Channel-major [c, r * cc]: each channel's values are contiguous.
            let chunk = (r * cc).max(1);
            p.dino.merge(Accum::of_columns(x.chunks_exact(chunk).take(c)), "dino", path)?;
        }
    }
    Ok(p)
}

impl NormStats {
    /// Reads every episode once, several at a time.
    pub fn compute(files: &[PathBuf]) -> Result<Self> {
        let partials: Vec<Result<Partial>> = files.par_iter().map(|p| partial(p)).collect();
        let mut all = Partial::default();
        // In file order, so a mismatch names the first episode that disagrees.
        for (path, p) in files.iter().zip(partials) {
            let p = p?;
            all.frames += p.frames;
            all.actions.merge(p.actions, "actions", path)?;
            all.proprio.merge(p.proprio, "proprio", path)?;
            all.depth.merge(p.depth, "depth", path)?;
            all.dino.merge(p.dino, "dino", path)?;
        }
        Ok(Self {
            version: STATS_VERSION,
            episodes: files.len(),
            frames: all.frames,
            actions: all.actions.finish(),
            proprio: all.proprio.finish(),
            depth: all.depth.finish(),
            dino: all.dino.finish(),
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::data::episode::{EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame};

    /// A labeled episode of two action dimensions and nothing else.
    fn actions_only() -> EpisodeMeta {
        EpisodeMeta {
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
        }
    }

    #[test]
    fn moments_match_the_closed_form_and_the_file_round_trips() {
        let dir = std::env::temp_dir().join(format!("modar-stats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let meta = actions_only();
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

    /// Episodes of different lengths with depth and DINO features, values far from zero:
    /// the merged moments equal a two-pass reduction over every value at once, and an
    /// episode whose actions have another width is named.
    #[test]
    fn merged_episodes_match_one_pass_over_all_values() {
        let dir = std::env::temp_dir().join(format!("modar-stats-merge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let meta = EpisodeMeta {
            camera: Some(crate::data::episode::CameraInfo {
                width: 3,
                height: 2,
                fx: 1.0,
                fy: 1.0,
                cx: 1.0,
                cy: 1.0,
                world_from_camera: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            }),
            has_depth: true,
            dino_shape: Some([2, 1, 3]),
            ..actions_only()
        };
        let v = |e: usize, i: usize, j: usize| 1e3 + ((e * 31 + i * 7 + j * 3) % 17) as f32 * 0.25;
        let (mut acts, mut depth, mut dino) = (vec![Vec::new(); 2], Vec::new(), vec![Vec::new(); 2]);
        let mut files = Vec::new();
        for (e, frames) in [1usize, 4, 7].into_iter().enumerate() {
            let path = dir.join(format!("e{e}.mcap"));
            let mut w = EpisodeWriter::create(&path, &meta).unwrap();
            for i in 0..frames {
                let f = Frame {
                    action: Some(vec![v(e, i, 0), -v(e, i, 1)]),
                    depth: Some((0..6).map(|j| v(e, i, j + 2) / 1e3).collect()),
                    dino: Some((0..6).map(|j| v(e, i, j + 9) * if j < 3 { 1.0 } else { -2.0 }).collect()),
                    ..Default::default()
                };
                for (d, x) in f.action.as_ref().unwrap().iter().enumerate() {
                    acts[d].push(*x as f64);
                }
                depth.extend(f.depth.as_ref().unwrap().iter().map(|&x| x as f64));
                for (j, x) in f.dino.as_ref().unwrap().iter().enumerate() {
                    dino[j / 3].push(*x as f64);
                }
                w.write_frame(&f).unwrap();
            }
            files.push(w.finish().unwrap());
        }
        let two_pass = |xs: &[f64]| {
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            (mean, (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt())
        };
        let stats = NormStats::compute(&files).unwrap();
        assert_eq!((stats.episodes, stats.frames), (3, 12));
        let check = |m: &Moments, cols: &[Vec<f64>]| {
            assert_eq!(m.count as usize, cols[0].len());
            for (d, col) in cols.iter().enumerate() {
                let (mean, std) = two_pass(col);
                assert!((m.mean[d] - mean).abs() < 1e-9 * mean.abs().max(1.0), "mean {d}: {} vs {mean}", m.mean[d]);
                assert!((m.std[d] - std).abs() < 1e-9, "std {d}: {} vs {std}", m.std[d]);
                assert!(std > 0.1 * mean.abs().max(1.0) / 1e3, "the data varies");
            }
        };
        check(stats.actions.as_ref().unwrap(), &acts);
        check(stats.depth.as_ref().unwrap(), std::slice::from_ref(&depth));
        check(stats.dino.as_ref().unwrap(), &dino);
        // A third action dimension in the second episode: refused, naming that episode.
        let wide = dir.join("wide.mcap");
        let mut w =
            EpisodeWriter::create(&wide, &EpisodeMeta { joint_names: vec!["a".into(); 3], ..actions_only() }).unwrap();
        w.write_frame(&Frame { action: Some(vec![1.0, 2.0, 3.0]), ..Default::default() }).unwrap();
        w.finish().unwrap();
        let e = NormStats::compute(&[files[0].clone(), wide.clone(), files[1].clone()]).unwrap_err().to_string();
        assert!(e.contains("wide.mcap") && e.contains("actions has 3 dimensions"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
