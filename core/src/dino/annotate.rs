//! Adding DINO features to episode files: every rgb frame through the encoder (optionally
//! reduced by a [`DinoPca`]), written back as the episode's `/features/dino` channel with
//! `dino_shape` set. The rewrite is atomic (the episode writer's temp file and rename), and
//! everything else in the file is kept as it was.

use std::path::Path;
use std::time::Instant;

use crate::data::episode::{EpisodeWriter, read_episode};
use crate::dino::Dinov2;
use crate::dino::pca::{CovarianceSums, DinoPca};
use crate::error::{ModarError, Result};

/// Frames per encoder call.
pub const BATCH: usize = 8;

/// What happened to one episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Annotated {
    /// Features written for this many frames, in this many seconds of encoding.
    Written { frames: usize, encode_secs: f64 },
    /// It already had DINO features (and `force` was not set).
    Kept,
}

fn episode_err(path: &Path, reason: impl Into<String>) -> ModarError {
    ModarError::Episode { path: path.to_path_buf(), location: Default::default(), reason: reason.into() }
}

/// Encodes frames `which` of the episode at `path` in batches; `each(frame, features)`.
fn encode_frames(
    path: &Path,
    ep: &crate::data::episode::Episode,
    encoder: &Dinov2,
    grid: [usize; 2],
    which: &[usize],
    mut each: impl FnMut(usize, Vec<f32>) -> Result<()>,
) -> Result<()> {
    let (h, w) = ep
        .meta
        .image_size()
        .filter(|_| ep.meta.has_rgb)
        .ok_or_else(|| episode_err(path, "has no rgb frames to compute DINO features from"))?;
    for chunk in which.chunks(BATCH) {
        let frames: Vec<&[u8]> = chunk
            .iter()
            .map(|&t| {
                ep.frames[t].rgb.as_deref().ok_or_else(|| episode_err(path, format!("frame {t} has no rgb image")))
            })
            .collect::<Result<_>>()?;
        for (&t, f) in chunk.iter().zip(encoder.encode_rgb(&frames, h, w, grid)?) {
            each(t, f)?;
        }
    }
    Ok(())
}

/// Writes DINO features of every frame of the episode at `path` (`grid` patches; projected
/// with `pca` when given). An episode with features is kept unless `force`.
pub fn annotate_episode(
    path: &Path,
    encoder: &Dinov2,
    grid: [usize; 2],
    pca: Option<&DinoPca>,
    force: bool,
) -> Result<Annotated> {
    let mut ep = read_episode(path)?;
    if ep.meta.dino_shape.is_some() && !force {
        return Ok(Annotated::Kept);
    }
    if let Some(p) = pca
        && p.channels() != encoder.channels()
    {
        return Err(ModarError::Batch(format!(
            "the PCA basis is for {} channels, the encoder {} has {}",
            p.channels(),
            encoder.path().display(),
            encoder.channels()
        )));
    }
    let t0 = Instant::now();
    let all: Vec<usize> = (0..ep.frames.len()).collect();
    let mut feats: Vec<Option<Vec<f32>>> = vec![None; ep.frames.len()];
    encode_frames(path, &ep, encoder, grid, &all, |t, f| {
        feats[t] = Some(match pca {
            Some(p) => p.project(&f)?,
            None => f,
        });
        Ok(())
    })?;
    let encode_secs = t0.elapsed().as_secs_f64();
    let channels = pca.map_or(encoder.channels(), DinoPca::dims);
    ep.meta.dino_shape = Some([channels, grid[0], grid[1]]);
    let mut writer = EpisodeWriter::create(path, &ep.meta)?;
    for (frame, f) in ep.frames.iter_mut().zip(feats) {
        frame.dino = f;
        writer.write_frame(frame)?;
    }
    writer.finish()?;
    Ok(Annotated::Written { frames: ep.frames.len(), encode_secs })
}

/// Fits a `k`-component PCA basis on about `max_frames` frames spread over the episodes
/// in `files` (the same number from each, evenly spaced; each file read once).
pub fn fit_pca(
    files: &[std::path::PathBuf],
    encoder: &Dinov2,
    grid: [usize; 2],
    k: usize,
    max_frames: usize,
) -> Result<DinoPca> {
    let per_episode = max_frames.div_ceil(files.len().max(1)).max(1);
    let mut sums = CovarianceSums::new(encoder.channels());
    for f in files {
        let ep = read_episode(f)?;
        let stride = ep.frames.len().div_ceil(per_episode).max(1);
        let which: Vec<usize> = (0..ep.frames.len()).step_by(stride).collect();
        encode_frames(f, &ep, encoder, grid, &which, |_, feats| sums.push(&feats))?;
    }
    DinoPca::fit(&sums, k)
}
