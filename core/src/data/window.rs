//! Training windows cut from an episode: the observation at t, proprio at t, targets at
//! t + each future time, and the action chunk t..t+H with end-of-episode padding.
//!
//! Images and feature maps are resized to the model's observation size and patch grid;
//! track displacements are rescaled from the episode camera's pixels to the model's.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use image::{ImageBuffer, Rgb, imageops};

use crate::config::ModelConfig;
use crate::data::episode::{Episode, Location};
use crate::error::{ModarError, Result};
use crate::model::Batch;
use crate::model::Observation;
use crate::stream::Modality;

/// One training sample in modality space (unbatched, f32).
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Frame index of the observation.
    pub t: usize,
    pub task: u32,
    pub labeled: bool,
    /// rgb `[3,H,W]` in [0, 1], depth `[1,H,W]` in metres, dino `[C,rows,cols]`.
    pub obs: BTreeMap<Modality, Vec<f32>>,
    /// `[proprio_dim]`, None for episodes without proprio.
    pub proprio: Option<Vec<f32>>,
    /// Per modality, the targets at each future time, concatenated: `[J, ..frame]`.
    pub targets: BTreeMap<Modality, Vec<f32>>,
    /// `[H, A]`; zeros for actionless episodes.
    pub actions: Vec<f32>,
    /// `[H]`: 1 for real steps, 0 for padding past the episode's end (or no labels).
    pub action_valid: Vec<f32>,
}

fn err(path: &Path, channel: &str, frame: usize, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Episode {
        path: path.to_path_buf(),
        location: Location { channel: Some(channel.into()), frame: Some(frame) },
        reason: reason.to_string(),
    }
}

/// `[H, W, 3]` sRGB bytes as planar `[3, oh, ow]` values in [0, 1] (triangle filter when
/// the size changes); `None` when the bytes are not `h x w x 3`.
pub(crate) fn resize_rgb(rgb: &[u8], hw: (usize, usize), (oh, ow): (usize, usize)) -> Option<Vec<f32>> {
    let resized = resize_rgb8(rgb, hw, (oh, ow))?;
    let mut out = vec![0f32; 3 * oh * ow];
    for (i, p) in resized.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * oh * ow + i] = p[c] as f32 / 255.0;
        }
    }
    Some(out)
}

/// `[H, W, 3]` sRGB bytes resized to `[oh, ow, 3]` with the triangle filter windows use;
/// `None` when the bytes are not `h x w x 3`.
pub fn resize_rgb8(rgb: &[u8], (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Option<Vec<u8>> {
    if (h, w) == (oh, ow) {
        return (rgb.len() == h * w * 3).then(|| rgb.to_vec());
    }
    let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(w as u32, h as u32, rgb.to_vec())?;
    Some(imageops::resize(&img, ow as u32, oh as u32, imageops::Triangle).into_raw())
}

/// A feature map `[C, rows, cols]` area-resized plane by plane to `grid`.
fn resize_features(v: &[f32], (r, cc): (usize, usize), grid: (usize, usize)) -> Option<Vec<f32>> {
    if r * cc == 0 || !v.len().is_multiple_of(r * cc) {
        return None;
    }
    let mut out = Vec::with_capacity(v.len() / (r * cc) * grid.0 * grid.1);
    for plane in v.chunks_exact(r * cc) {
        out.extend(resize_plane(plane, (r, cc), grid)?);
    }
    Some(out)
}

/// Area (box) resampling of one f32 plane, separable: each output pixel is the
/// overlap-weighted mean of the input pixels under its footprint. Exact on constants and
/// unclamped — image's own resize clamps f32 pixels to [0, 1], which would flatten depth
/// in metres (caught by the window tests).
pub fn resize_plane(v: &[f32], (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Option<Vec<f32>> {
    if v.len() != h * w || h == 0 || w == 0 {
        return None;
    }
    if (h, w) == (oh, ow) {
        return Some(v.to_vec());
    }
    let rows = area_weights(h, oh);
    let cols = area_weights(w, ow);
    let mut tmp = vec![0f32; h * ow];
    for y in 0..h {
        for (x, taps) in cols.iter().enumerate() {
            tmp[y * ow + x] = taps.iter().map(|&(i, wt)| v[y * w + i] * wt).sum();
        }
    }
    let mut out = vec![0f32; oh * ow];
    for (y, taps) in rows.iter().enumerate() {
        for x in 0..ow {
            out[y * ow + x] = taps.iter().map(|&(i, wt)| tmp[i * ow + x] * wt).sum();
        }
    }
    Some(out)
}

/// For each of `n_out` output cells over `n_in` input cells: (input index, weight), weights
/// summing to 1.
fn area_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut taps = Vec::new();
            let mut i = a.floor() as usize;
            while (i as f64) < b && i < n_in {
                let overlap = (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0);
                if overlap > 0.0 {
                    taps.push((i, (overlap / (b - a)) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

/// The shapes episode `ep` carries against the model's `cfg`, each refusal naming the
/// file, the episode's field and the model's config key with both values (rather than a
/// tensor shape error deep in the model).
pub fn check_shapes(ep: &Episode, path: &Path, cfg: &ModelConfig) -> Result<()> {
    let m = &ep.meta;
    if cfg.reads(Modality::Dino)
        && let Some([c, r, cc]) = m.dino_shape
        && c != cfg.dino_dim
    {
        return Err(err(
            path,
            "/features/dino",
            0,
            format!(
                "the episode's DINO features have {c} channels (metadata dino_shape [{c}, {r}, {cc}]) but the model \
                 expects model.dino_dim = {}: annotate the episodes with the encoder the model was configured for \
                 (modar data dino --pca {} --force), or configure the model with dino_dim = {c}",
                cfg.dino_dim, cfg.dino_dim
            ),
        ));
    }
    for (needed, has, channel) in
        [(Modality::Rgb, m.has_rgb, "/camera/rgb"), (Modality::Depth, m.has_depth, "/camera/depth")]
    {
        if cfg.reads(needed) && !has {
            return Err(err(
                path,
                channel,
                0,
                format!("the episode has no {needed} frames (metadata has_{needed} false) but the model uses {needed}"),
            ));
        }
    }
    let joints = || {
        if m.joint_names.is_empty() {
            String::new()
        } else {
            format!(" (the episode names {} joints)", m.joint_names.len())
        }
    };
    // The first frame carrying each vector: its width against the config's.
    let widths = [
        (
            "/robot/proprio",
            "joint positions",
            "model.proprio_dim",
            cfg.proprio_dim,
            first_len(ep, |f| f.proprio.as_ref()),
        ),
        (
            "/robot/action",
            "action values",
            "model.action_dim",
            cfg.action_dim,
            if m.labeled { first_len(ep, |f| f.action.as_ref()) } else { None },
        ),
    ];
    for (channel, what, key, want, found) in widths {
        if let Some((i, n)) = found
            && n != want
        {
            return Err(err(
                path,
                channel,
                i,
                format!("{n} {what} per frame{}, the model expects {key} = {want}", joints()),
            ));
        }
    }
    Ok(())
}

/// (frame, length) of the first frame where `get` finds a vector.
fn first_len(ep: &Episode, get: impl Fn(&crate::data::episode::Frame) -> Option<&Vec<f32>>) -> Option<(usize, usize)> {
    ep.frames.iter().enumerate().find_map(|(i, f)| get(f).map(|v| (i, v.len())))
}

/// `ep` brought to the model's observation once: rgb and depth at the model's image size,
/// DINO features at its patch grid, track points in the model's pixels, and the channels
/// the model reads neither as input nor as target dropped; the metadata's camera (size and
/// intrinsics) and DINO shape follow. [`window`] of the result equals [`window`] of `ep`
/// bit for bit (the same resampling, done once per frame instead of once per window that
/// reads the frame), and the result takes a fraction of the memory: it is what the
/// dataset's episode cache keeps. A frame that cannot be resized is refused as [`window`]
/// refuses it, when the episode is fitted instead of when the frame is first read.
pub fn fit_episode(mut ep: Episode, path: &Path, cfg: &ModelConfig) -> Result<Episode> {
    check_shapes(&ep, path, cfg)?;
    let cam = ep.meta.image_size().unwrap_or((0, 0));
    let (oh, ow) = (cfg.image_height, cfg.image_width);
    let grid = (cfg.grid_rows(), cfg.grid_cols());
    let (sx, sy) = (ow as f32 / cam.1.max(1) as f32, oh as f32 / cam.0.max(1) as f32);
    let dino = ep.meta.dino_shape;
    let has_camera = ep.meta.camera.is_some();
    let track_grid = if cfg.reads(Modality::Tracks) {
        ep.meta.track_grids.iter().position(|g| *g == [grid.0, grid.1])
    } else {
        None
    };
    for (i, f) in ep.frames.iter_mut().enumerate() {
        let bad = |what: &str| err(path, what, i, "cannot be resized to the model's size");
        f.rgb = match f.rgb.take() {
            Some(v) if cfg.reads(Modality::Rgb) => {
                Some(resize_rgb8(&v, cam, (oh, ow)).ok_or_else(|| bad("/camera/rgb"))?)
            }
            _ => None,
        };
        f.depth = match f.depth.take() {
            Some(v) if cfg.reads(Modality::Depth) => {
                Some(resize_plane(&v, cam, (oh, ow)).ok_or_else(|| bad("/camera/depth"))?)
            }
            _ => None,
        };
        f.dino = match (f.dino.take(), dino) {
            (Some(v), Some([_, r, cc])) if cfg.reads(Modality::Dino) => {
                Some(resize_features(&v, (r, cc), grid).ok_or_else(|| bad("/features/dino"))?)
            }
            _ => None,
        };
        // Only the model's track grid is kept (a recording may carry several).
        match track_grid {
            Some(g) if g < f.tracks.len() => {
                let mut points = f.tracks.swap_remove(g);
                // Without a camera in the metadata the window scales them (by its fallback).
                if has_camera {
                    for p in points.chunks_exact_mut(3) {
                        (p[0], p[1]) = (p[0] * sx, p[1] * sy);
                    }
                }
                f.tracks = vec![points];
            }
            _ => f.tracks.clear(),
        }
    }
    let m = &mut ep.meta;
    m.track_grids = track_grid.map(|_| vec![[grid.0, grid.1]]).unwrap_or_default();
    if let Some(c) = m.camera.as_mut()
        && (c.height, c.width) != (oh, ow)
    {
        let (kx, ky) = (ow as f64 / c.width.max(1) as f64, oh as f64 / c.height.max(1) as f64);
        (c.width, c.height) = (ow, oh);
        (c.fx, c.cx, c.fy, c.cy) = (c.fx * kx, c.cx * kx, c.fy * ky, c.cy * ky);
    }
    if let Some([c, _, _]) = m.dino_shape
        && cfg.reads(Modality::Dino)
    {
        m.dino_shape = Some([c, grid.0, grid.1]);
    }
    Ok(ep)
}

/// The window at frame `t` of `ep` for a model of shape `cfg`; `path` names the episode in errors.
pub fn window(ep: &Episode, path: &Path, t: usize, cfg: &ModelConfig, task: u32) -> Result<Window> {
    let n = ep.frames.len();
    if t >= n {
        return Err(err(path, "frames", t, format!("window start past the episode's {n} frames")));
    }
    check_shapes(ep, path, cfg)?;
    let m = &ep.meta;
    let cam = m.image_size().unwrap_or((0, 0));
    let (oh, ow) = (cfg.image_height, cfg.image_width);
    let grid = (cfg.grid_rows(), cfg.grid_cols());
    let at = |offset: usize| (t + offset).min(n - 1);
    let frame_of = |modality: Modality, i: usize| -> Result<Vec<f32>> {
        let f = &ep.frames[i];
        let bad = |what: &str| err(path, what, i, "cannot be resized to the model's size");
        match modality {
            Modality::Rgb => {
                f.rgb.as_deref().and_then(|v| resize_rgb(v, cam, (oh, ow))).ok_or_else(|| bad("/camera/rgb"))
            }
            Modality::Depth => {
                f.depth.as_deref().and_then(|v| resize_plane(v, cam, (oh, ow))).ok_or_else(|| bad("/camera/depth"))
            }
            Modality::Dino => {
                let [_, r, cc] = m.dino_shape.ok_or_else(|| {
                    err(path, "/features/dino", i, "the episode has no DINO features but the model uses them (leave dino out of model.modalities and model.observation)")
                })?;
                let v = f.dino.as_deref().ok_or_else(|| bad("/features/dino"))?;
                resize_features(v, (r, cc), grid).ok_or_else(|| bad("/features/dino"))
            }
            Modality::Tracks => Err(bad("/tracks")),
        }
    };
    let mut obs = BTreeMap::new();
    for &modality in &cfg.observation {
        obs.insert(modality, frame_of(modality, t)?);
    }
    let mut targets = BTreeMap::new();
    for &modality in &cfg.modalities {
        let mut all = Vec::new();
        if modality == Modality::Tracks {
            let g = m.track_grids.iter().position(|g| *g == [grid.0, grid.1]).ok_or_else(|| {
                err(path, "/tracks", t, format!("no tracks recorded for the model's {}x{} grid", grid.0, grid.1))
            })?;
            if m.track_offsets != cfg.future_times {
                return Err(err(
                    path,
                    "/tracks",
                    t,
                    format!(
                        "tracks recorded at offsets {:?}, the model predicts {:?}",
                        m.track_offsets, cfg.future_times
                    ),
                ));
            }
            let (sx, sy) = (ow as f32 / cam.1.max(1) as f32, oh as f32 / cam.0.max(1) as f32);
            let points =
                ep.frames[t].tracks.get(g).ok_or_else(|| err(path, "/tracks", t, "no tracks at this frame"))?;
            for p in points.chunks_exact(3) {
                all.extend([p[0] * sx, p[1] * sy, p[2]]);
            }
        } else {
            for &offset in &cfg.future_times {
                all.extend(frame_of(modality, at(offset))?);
            }
        }
        targets.insert(modality, all);
    }
    let (h, a) = (cfg.horizon, cfg.action_dim);
    let mut actions = vec![0f32; h * a];
    let mut action_valid = vec![0f32; h];
    if m.labeled {
        for step in 0..h {
            let i = (t + step).min(n - 1);
            let act = ep.frames[i].action.as_deref().ok_or_else(|| err(path, "/robot/action", i, "missing"))?;
            if act.len() != a {
                return Err(err(path, "/robot/action", i, format!("{} values, the model expects {a}", act.len())));
            }
            actions[step * a..(step + 1) * a].copy_from_slice(act);
            action_valid[step] = if t + step < n { 1.0 } else { 0.0 };
        }
    }
    let proprio = ep.frames[t].proprio.clone();
    Ok(Window { t, task, labeled: m.labeled, obs, proprio, targets, actions, action_valid })
}

/// Stacks windows into a batch for `cfg` (missing proprio uses the null embedding).
pub fn collate(windows: &[Window], cfg: &ModelConfig, device: &Device) -> Result<Batch> {
    let b = windows.len();
    if b == 0 {
        return Err(ModarError::Batch("no windows to collate".into()));
    }
    let stack = |get: &dyn Fn(&Window) -> Option<&Vec<f32>>, shape: Vec<usize>, name: &str| -> Result<Tensor> {
        let mut data = Vec::new();
        for w in windows {
            data.extend_from_slice(get(w).ok_or_else(|| ModarError::Batch(format!("window t={} has no {name}", w.t)))?);
        }
        Ok(Tensor::from_vec(data, shape, device)?)
    };
    let mut frames = BTreeMap::new();
    for &modality in &cfg.observation {
        let mut shape = vec![b];
        shape.extend(crate::model::tokens::frame_shape(cfg, modality));
        frames.insert(modality, stack(&|w| w.obs.get(&modality), shape, modality.name())?);
    }
    let mut targets = BTreeMap::new();
    for &modality in &cfg.modalities {
        let mut shape = vec![b, cfg.future_times.len()];
        shape.extend(crate::model::tokens::frame_shape(cfg, modality));
        targets.insert(modality, stack(&|w| w.targets.get(&modality), shape, modality.name())?);
    }
    let zeros = vec![0f32; cfg.proprio_dim];
    let proprio: Vec<f32> = windows.iter().flat_map(|w| w.proprio.clone().unwrap_or_else(|| zeros.clone())).collect();
    let has: Vec<f32> = windows.iter().map(|w| if w.proprio.is_some() { 1.0 } else { 0.0 }).collect();
    let obs = Observation {
        frames,
        proprio: Tensor::from_vec(proprio, (b, cfg.proprio_dim), device)?,
        has_proprio: Tensor::from_vec(has, b, device)?,
        task: Tensor::from_vec(windows.iter().map(|w| w.task).collect::<Vec<_>>(), b, device)?,
    };
    Ok(Batch {
        obs,
        targets,
        actions: stack(&|w| Some(&w.actions), vec![b, cfg.horizon, cfg.action_dim], "actions")?,
        action_valid: stack(&|w| Some(&w.action_valid), vec![b, cfg.horizon], "action_valid")?,
        labeled: Tensor::from_vec(
            windows.iter().map(|w| if w.labeled { 1f32 } else { 0.0 }).collect::<Vec<_>>(),
            b,
            device,
        )?,
    })
}

/// One live camera frame (closed-loop control): `rgb` `[H, W, 3]` bytes and planar
/// `depth` `[H, W]` in metres at `size` = (H, W); `dino`: the frame's DINO features with
/// their shape `[C, rows, cols]`, for models that observe DINO.
#[derive(Debug, Clone, Copy)]
pub struct LiveFrame<'a> {
    /// `[H, W, 3]` sRGB bytes of `size`.
    pub rgb: &'a [u8],
    /// Depth in metres, `[H, W]` of `depth_size`.
    pub depth: &'a [f32],
    pub size: (usize, usize),
    /// `(H, W)` of `depth` (a depth camera may have its own resolution).
    pub depth_size: (usize, usize),
    pub dino: Option<(&'a [f32], [usize; 3])>,
}

/// The model's observation of one live frame, resized to the model's size (DINO by area to
/// its grid, as training windows are); `proprio` in action order (None: the null embedding).
pub fn live_observation(
    cfg: &ModelConfig,
    live: &LiveFrame<'_>,
    proprio: Option<&[f32]>,
    task: u32,
    device: &Device,
) -> Result<Observation> {
    let (oh, ow) = (cfg.image_height, cfg.image_width);
    let size = live.size;
    let bad = |what: &str| ModarError::Batch(format!("live {what} of size {size:?} cannot be resized to the model's"));
    let mut frames = BTreeMap::new();
    for &m in &cfg.observation {
        let (values, c, h, w) = match m {
            Modality::Rgb => (resize_rgb(live.rgb, size, (oh, ow)).ok_or_else(|| bad("rgb"))?, 3, oh, ow),
            Modality::Depth => (
                resize_plane(live.depth, live.depth_size, (oh, ow)).ok_or_else(|| {
                    ModarError::Batch(format!(
                        "live depth of size {:?} ({} values) cannot be resized to the model's",
                        live.depth_size,
                        live.depth.len()
                    ))
                })?,
                1,
                oh,
                ow,
            ),
            Modality::Dino => {
                let (v, [c, r, cc]) = live.dino.ok_or_else(|| {
                    ModarError::Batch(
                        "the model observes `dino`: live frames need DINO features (modar sim eval --dino-weights)"
                            .into(),
                    )
                })?;
                if c != cfg.dino_dim || v.len() != c * r * cc {
                    return Err(ModarError::Batch(format!(
                        "live DINO features have {c} channels ({} values for [{c}, {r}, {cc}]), the model expects {}",
                        v.len(),
                        cfg.dino_dim
                    )));
                }
                let grid = (cfg.grid_rows(), cfg.grid_cols());
                (resize_features(v, (r, cc), grid).ok_or_else(|| bad("dino"))?, c, grid.0, grid.1)
            }
            other => {
                return Err(ModarError::Batch(format!(
                    "the model observes `{other}`, which a live camera frame does not carry"
                )));
            }
        };
        frames.insert(m, Tensor::from_vec(values, (1, c, h, w), device)?);
    }
    let (q, has) = match proprio {
        Some(q) if q.len() == cfg.proprio_dim => (q.to_vec(), 1f32),
        Some(q) => {
            return Err(ModarError::Batch(format!(
                "proprio has {} values, the model expects {}",
                q.len(),
                cfg.proprio_dim
            )));
        }
        None => (vec![0.0; cfg.proprio_dim], 0.0),
    };
    Ok(Observation {
        frames,
        proprio: Tensor::from_vec(q, (1, cfg.proprio_dim), device)?,
        has_proprio: Tensor::from_vec(vec![has], 1, device)?,
        task: Tensor::from_vec(vec![task], 1, device)?,
    })
}
