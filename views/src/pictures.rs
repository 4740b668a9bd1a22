//! Modality tensors as pictures, shared by the Rerun views and the workbench: RGB frames,
//! depth (metres and a turbo colormap), DINO feature maps through one PCA basis per run,
//! track displacements, attention matrices with segment boundaries.

use std::collections::BTreeMap;

use candle_core::Tensor;
use modar_core::Batch;
use modar_core::Wam;
use modar_core::eval::stream_errors;
use modar_core::formulation::Role;
use modar_core::stream::{Modality, Stream};

use crate::error::{Result, ViewError};

/// An 8-bit RGB picture, row-major `[height, width, 3]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

fn dims<const N: usize>(t: &Tensor, what: &str) -> Result<[usize; N]> {
    let d = t.dims();
    d.try_into().map_err(|_| ViewError::Shape(format!("{what}: expected {N} dimensions, got {d:?}")))
}

/// `[3, H, W]` in [0, 1] -> picture.
pub fn rgb_picture(frame: &Tensor) -> Result<Picture> {
    let [c, h, w] = dims::<3>(frame, "rgb frame")?;
    if c != 3 {
        return Err(ViewError::Shape(format!("rgb frame has {c} channels")));
    }
    let v = values(frame)?;
    let mut rgb = vec![0u8; h * w * 3];
    for i in 0..h * w {
        for ch in 0..3 {
            rgb[i * 3 + ch] = (v[ch * h * w + i].clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    Ok(Picture { width: w, height: h, rgb })
}

/// `[1, H, W]` depth in metres -> (width, height, values).
pub fn depth_values(frame: &Tensor) -> Result<(usize, usize, Vec<f32>)> {
    let [_, h, w] = dims::<3>(frame, "depth frame")?;
    Ok((w, h, values(frame)?))
}

/// Turbo colormap (Google's polynomial approximation), `x` in [0, 1].
pub fn turbo(x: f32) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0) as f64;
    let r =
        0.13572138 + x * (4.6153926 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
    let g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
    let b =
        0.1066733 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(r), c(g), c(b)]
}

/// Depth `[1, H, W]` (metres) colormapped over `[near, far]`, near = red... far = blue.
pub fn depth_picture(frame: &Tensor, near: f32, far: f32) -> Result<Picture> {
    let (w, h, v) = depth_values(frame)?;
    let span = (far - near).max(1e-6);
    let rgb = v.iter().flat_map(|&d| turbo(1.0 - (d - near) / span)).collect();
    Ok(Picture { width: w, height: h, rgb })
}

/// Attention mass per patch (`rows x cols`, row-major) over `base`, the frame it was paid
/// to: the frame greyed, and the mass relative to `top` (the largest patch's over every
/// frame the stream observes, so a frame it barely reads stays faint; 0 = this frame's
/// largest) in turbo colours whose opacity grows with it, interpolated bilinearly between
/// patch centres. The picture
/// is `base` upscaled by the smallest integer factor that makes its shorter side at least
/// `min_side` pixels (the tiny preset's frames are 56 px).
pub fn attention_overlay(
    base: &Picture,
    mass: &[f32],
    (rows, cols): (usize, usize),
    top: f32,
    min_side: usize,
) -> Result<Picture> {
    if rows == 0 || cols == 0 || mass.len() != rows * cols {
        return Err(ViewError::Shape(format!("attention on patches: {} values for a {rows}x{cols} grid", mass.len())));
    }
    if base.rgb.len() != base.width * base.height * 3 || base.width == 0 || base.height == 0 {
        return Err(ViewError::Shape(format!(
            "overlay base: {} bytes for {}x{} px",
            base.rgb.len(),
            base.width,
            base.height
        )));
    }
    let scale = min_side.div_ceil(base.width.min(base.height)).max(1);
    let (w, h) = (base.width * scale, base.height * scale);
    let top = if top > 0.0 { top } else { mass.iter().copied().fold(0.0f32, f32::max) };
    let rel = |r: usize, c: usize| if top > 0.0 { (mass[r * cols + c] / top).min(1.0) } else { 0.0 };
    let mut rgb = vec![0u8; w * h * 3];
    for y in 0..h {
        // patch coordinates of this pixel's centre, clamped to the outer patch centres
        let gy = ((y as f32 + 0.5) / h as f32 * rows as f32 - 0.5).clamp(0.0, (rows - 1) as f32);
        let (r0, fy) = (gy.floor() as usize, gy.fract());
        let r1 = (r0 + 1).min(rows - 1);
        for x in 0..w {
            let gx = ((x as f32 + 0.5) / w as f32 * cols as f32 - 0.5).clamp(0.0, (cols - 1) as f32);
            let (c0, fx) = (gx.floor() as usize, gx.fract());
            let c1 = (c0 + 1).min(cols - 1);
            let v = (rel(r0, c0) * (1.0 - fx) + rel(r0, c1) * fx) * (1.0 - fy)
                + (rel(r1, c0) * (1.0 - fx) + rel(r1, c1) * fx) * fy;
            let src = ((y / scale) * base.width + x / scale) * 3;
            let px = &base.rgb[src..src + 3];
            let grey = 0.3 * px[0] as f32 + 0.59 * px[1] as f32 + 0.11 * px[2] as f32;
            let heat = turbo(v);
            let alpha = 0.15 + 0.7 * v;
            for ch in 0..3 {
                let under = 0.5 * grey + 0.5 * px[ch] as f32;
                rgb[(y * w + x) * 3 + ch] = (under * (1.0 - alpha) + heat[ch] as f32 * alpha).round() as u8;
            }
        }
    }
    Ok(Picture { width: w, height: h, rgb })
}

/// A 3-component PCA basis of DINO features, fit once per run (on the observation's
/// features) so every step's and every stream's picture uses the same colours.
#[derive(Debug, Clone)]
pub struct PcaBasis {
    mean: Vec<f32>,
    /// 3 unit vectors of length `channels`.
    axes: [Vec<f32>; 3],
    /// Per component (low, high) of the fitted projections, for scaling to [0, 1].
    range: [(f32, f32); 3],
}

impl PcaBasis {
    /// Fits on a feature map `[C, rows, cols]` (power iteration with deflation).
    pub fn fit(features: &Tensor) -> Result<Self> {
        let [c, r, cc] = dims::<3>(features, "dino features")?;
        let n = r * cc;
        let v = values(features)?;
        let mean: Vec<f32> = (0..c).map(|ch| v[ch * n..(ch + 1) * n].iter().sum::<f32>() / n.max(1) as f32).collect();
        let centred: Vec<Vec<f32>> = (0..n).map(|p| (0..c).map(|ch| v[ch * n + p] - mean[ch]).collect()).collect();
        let mut axes: [Vec<f32>; 3] = Default::default();
        for k in 0..3 {
            let mut a: Vec<f32> = (0..c).map(|i| ((i * 7 + k * 13) % 11) as f32 - 5.0 + 0.5).collect();
            for _ in 0..50 {
                // a <- C a, with C the covariance, minus the earlier components.
                let mut next = vec![0f32; c];
                for x in &centred {
                    let d: f32 = x.iter().zip(&a).map(|(p, q)| p * q).sum();
                    for (o, xi) in next.iter_mut().zip(x) {
                        *o += d * xi;
                    }
                }
                for prev in axes.iter().take(k) {
                    let d: f32 = next.iter().zip(prev).map(|(p, q)| p * q).sum();
                    for (o, pi) in next.iter_mut().zip(prev) {
                        *o -= d * pi;
                    }
                }
                let norm = next.iter().map(|x| x * x).sum::<f32>().sqrt();
                if norm < 1e-12 {
                    break;
                }
                a = next.into_iter().map(|x| x / norm).collect();
            }
            axes[k] = a;
        }
        let mut basis = Self { mean, axes, range: [(0.0, 1.0); 3] };
        let proj = basis.project(features)?;
        for k in 0..3 {
            let (lo, hi) = proj.iter().map(|p| p[k]).fold((f32::MAX, f32::MIN), |(a, b), x| (a.min(x), b.max(x)));
            basis.range[k] = (lo, hi.max(lo + 1e-6));
        }
        Ok(basis)
    }

    fn project(&self, features: &Tensor) -> Result<Vec<[f32; 3]>> {
        let [c, r, cc] = dims::<3>(features, "dino features")?;
        if c != self.mean.len() {
            return Err(ViewError::Shape(format!(
                "dino features have {c} channels, the PCA basis {}",
                self.mean.len()
            )));
        }
        let n = r * cc;
        let v = values(features)?;
        Ok((0..n)
            .map(|p| {
                let mut out = [0f32; 3];
                for (k, axis) in self.axes.iter().enumerate() {
                    out[k] = (0..c).map(|ch| (v[ch * n + p] - self.mean[ch]) * axis[ch]).sum();
                }
                out
            })
            .collect())
    }

    /// A feature map `[C, rows, cols]` as colours, each patch `scale` pixels wide.
    pub fn picture(&self, features: &Tensor, scale: usize) -> Result<Picture> {
        let [_, r, cc] = dims::<3>(features, "dino features")?;
        let proj = self.project(features)?;
        let s = scale.max(1);
        let (w, h) = (cc * s, r * s);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let p = proj[(y / s) * cc + x / s];
                for k in 0..3 {
                    let (lo, hi) = self.range[k];
                    rgb[(y * w + x) * 3 + k] = (((p[k] - lo) / (hi - lo)).clamp(0.0, 1.0) * 255.0) as u8;
                }
            }
        }
        Ok(Picture { width: w, height: h, rgb })
    }
}

/// Query points (patch centres) of a rows x cols grid over a width x height image.
pub fn track_queries(rows: usize, cols: usize, width: usize, height: usize) -> Vec<[f32; 2]> {
    let mut out = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            out.push([(c as f32 + 0.5) * width as f32 / cols as f32, (r as f32 + 0.5) * height as f32 / rows as f32]);
        }
    }
    out
}

/// One track drawn from its query: (start, end, visible), pixels.
pub type TrackSegment = ([f32; 2], [f32; 2], bool);

/// Tracks `[Q, 3]` (dx, dy, visibility) from `queries` as line segments.
pub fn track_segments(tracks: &Tensor, queries: &[[f32; 2]]) -> Result<Vec<TrackSegment>> {
    let [q, three] = dims::<2>(tracks, "tracks")?;
    if three != 3 || q != queries.len() {
        return Err(ViewError::Shape(format!("tracks are [{q}, {three}], expected [{}, 3]", queries.len())));
    }
    let v = values(tracks)?;
    Ok(queries
        .iter()
        .enumerate()
        .map(|(i, s)| (*s, [s[0] + v[i * 3], s[1] + v[i * 3 + 1]], v[i * 3 + 2] >= 0.5))
        .collect())
}

/// A matrix `[rows, cols]` of values in [0, 1] as a heatmap at most `max_side` pixels on
/// a side, with white lines at the column (and row) `boundaries` (token indices).
pub fn heatmap(
    values: &[f32],
    rows: usize,
    cols: usize,
    max_side: usize,
    col_bounds: &[usize],
    row_bounds: &[usize],
) -> Picture {
    let scale = |n: usize| if n > max_side { max_side } else { n };
    let (h, w) = (scale(rows), scale(cols));
    let hi = values.iter().cloned().fold(1e-12f32, f32::max);
    let mut rgb = vec![0u8; w * h * 3];
    for y in 0..h {
        let r0 = y * rows / h;
        let r1 = ((y + 1) * rows / h).max(r0 + 1);
        for x in 0..w {
            let c0 = x * cols / w;
            let c1 = ((x + 1) * cols / w).max(c0 + 1);
            let mut m = 0f32;
            for r in r0..r1 {
                for c in c0..c1 {
                    m = m.max(values[r * cols + c]);
                }
            }
            // sqrt stretches the small weights most of attention mass sits in
            let px = turbo((m / hi).sqrt());
            rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&px);
        }
    }
    for &b in col_bounds {
        let x = b * w / cols.max(1);
        if b > 0 && x < w {
            for y in 0..h {
                rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
    }
    for &b in row_bounds {
        let y = b * h / rows.max(1);
        if b > 0 && y < h {
            for x in 0..w {
                rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
    }
    Picture { width: w, height: h, rgb }
}

/// Depth colour range (metres) of one inspection: the observation's depth, else the
/// ground truth's, so every step and every view share one scale.
pub fn depth_range(batch: &Batch) -> Result<(f32, f32)> {
    let Some(d) = batch.obs.frames.get(&Modality::Depth).or_else(|| batch.targets.get(&Modality::Depth)) else {
        return Ok((0.0, 2.0));
    };
    let v = d.flatten_all()?.to_vec1::<f32>()?;
    let lo = v.iter().cloned().fold(f32::MAX, f32::min);
    let hi = v.iter().cloned().fold(f32::MIN, f32::max);
    Ok((lo.max(0.0), hi.max(lo + 0.01)))
}

/// How one inspection turns modality frames into pictures: image and grid size, the
/// depth range and the DINO PCA basis fit on the observation (the Rerun views and the
/// workbench both draw through it, so their colours agree).
#[derive(Debug, Clone)]
pub struct Painter {
    /// (height, width) of the images.
    pub image_size: (usize, usize),
    /// (rows, cols) of the patch grid (DINO and track queries).
    pub grid: (usize, usize),
    pub depth_range: (f32, f32),
    pub pca: Option<PcaBasis>,
    queries: Vec<[f32; 2]>,
}

impl Painter {
    /// For `model` on the one-observation `batch` (its observation, else ground truth,
    /// sets the depth range and the PCA basis).
    pub fn new(model: &Wam, batch: &Batch) -> Result<Self> {
        let m = &model.config().model;
        let dino = batch
            .obs
            .frames
            .get(&Modality::Dino)
            .map(|d| d.get(0))
            .transpose()?
            .or_else(|| batch.targets.get(&Modality::Dino).and_then(|t| t.get(0).and_then(|t| t.get(0)).ok()));
        let (image_size, grid) = ((m.image_height, m.image_width), (m.grid_rows(), m.grid_cols()));
        Ok(Self {
            image_size,
            grid,
            depth_range: depth_range(batch)?,
            pca: dino.as_ref().map(PcaBasis::fit).transpose()?,
            queries: track_queries(grid.0, grid.1, image_size.1, image_size.0),
        })
    }

    /// Pixels per DINO patch in pictures (DINO maps are drawn at image size).
    pub fn dino_scale(&self) -> usize {
        (self.image_size.1 / self.grid.1.max(1)).max(1)
    }

    /// One frame of an image-like modality (`[C, H, W]` / `[C, rows, cols]`) as a picture;
    /// `None` for tracks (drawn as segments) and for DINO without a basis.
    pub fn picture(&self, modality: Modality, x: &Tensor) -> Result<Option<Picture>> {
        Ok(match modality {
            Modality::Rgb => Some(rgb_picture(x)?),
            Modality::Depth => Some(depth_picture(x, self.depth_range.0, self.depth_range.1)?),
            Modality::Dino => self.pca.as_ref().map(|p| p.picture(x, self.dino_scale())).transpose()?,
            Modality::Tracks => None,
        })
    }

    /// Tracks `[Q, 3]` of the patch-centre queries as segments.
    pub fn tracks(&self, x: &Tensor) -> Result<Vec<TrackSegment>> {
        track_segments(x, &self.queries)
    }
}

/// Error of one stream's sample `x` (modality space, batch of one) against `batch`'s
/// ground truth, `None` where there is none (e.g. actions of an actionless episode).
pub fn stream_error(stream: Stream, x: &Tensor, batch: &Batch) -> Result<Option<f64>> {
    let one: BTreeMap<Stream, Tensor> = [(stream, x.clone())].into();
    Ok(stream_errors(&one, batch)?.get(&stream).map(|e| e.value))
}

/// A sequence segment's name: `observation`, `context depth`, `predict actions`.
pub fn role_name(role: &Role) -> String {
    match role {
        Role::Observation => "observation".to_string(),
        Role::Context(m) => format!("context {m}"),
        Role::Prediction(s) => format!("predict {s}"),
    }
}

/// The training attention mask of `model`'s formulation (rows attend to columns) at
/// most 512 pixels on a side with segment boundaries, and the segments' names in order.
pub fn mask_picture(model: &Wam) -> (Picture, Vec<String>) {
    let cfg = model.config();
    let f = cfg.objective.formulation;
    let order = cfg.modalities();
    let roles = f.training_segments(&order);
    let len = |r: &Role| match r {
        Role::Observation => model.observation_tokens(),
        Role::Context(m) => cfg.model.stream_tokens(Stream::Modality(*m)),
        Role::Prediction(s) => cfg.model.stream_tokens(*s),
    };
    let n: usize = roles.iter().map(len).sum::<usize>().max(1);
    let side = n.min(512);
    let mut bounds = Vec::new();
    let mut start = 0;
    let mut owner = Vec::with_capacity(n);
    for (i, r) in roles.iter().enumerate() {
        bounds.push(start);
        start += len(r);
        owner.extend(std::iter::repeat_n(i, len(r)));
    }
    let mut v = vec![0f32; side * side];
    for y in 0..side {
        for x in 0..side {
            let (q, k) = (owner[y * n / side], owner[x * n / side]);
            v[y * side + x] = if f.visible(roles[q], roles[k], &order) { 1.0 } else { 0.0 };
        }
    }
    let b: Vec<usize> = bounds.iter().map(|b| b * side / n).collect();
    let labels = roles.iter().map(role_name).collect();
    (heatmap(&v, side, side, side, &b, &b), labels)
}

/// Attention weights `[queries, keys]` of one layer as a heatmap (at most 256 pixels on
/// a side) with lines at the key segments' boundaries; `keys` are (name, tokens).
pub fn attention_picture(weights: &Tensor, keys: &[(Role, usize)]) -> Result<Picture> {
    let [rows, cols] = dims::<2>(weights, "attention weights")?;
    let v = values(weights)?;
    let mut bounds = Vec::new();
    let mut start = 0;
    for (_, n) in keys {
        bounds.push(start);
        start += n;
    }
    Ok(heatmap(&v, rows, cols, 256, &bounds, &[]))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn pca_separates_two_feature_clusters_with_the_same_colours_each_time() {
        // 2 channels of signal + noise; left half and right half differ along one axis.
        let (c, r, cc) = (8, 2, 4);
        let mut v = vec![0f32; c * r * cc];
        for p in 0..r * cc {
            let side = if p % cc < 2 { 1.0 } else { -1.0 };
            for ch in 0..c {
                v[ch * r * cc + p] = side * (ch as f32 + 1.0) + 0.01 * ((p * 31 + ch * 7) % 5) as f32;
            }
        }
        let f = Tensor::from_vec(v, (c, r, cc), &Device::Cpu).unwrap();
        let basis = PcaBasis::fit(&f).unwrap();
        let a = basis.picture(&f, 1).unwrap();
        assert_eq!(a, basis.picture(&f, 1).unwrap());
        let first = |x: usize| a.rgb[x * 3] as i32;
        assert!((first(0) - first(3)).abs() > 200, "{} vs {}", first(0), first(3));
        assert!((first(0) - first(1)).abs() < 20);
    }

    #[test]
    fn an_attention_overlay_is_hottest_over_the_patch_with_the_most_mass() {
        let base = Picture { width: 4, height: 4, rgb: vec![128; 4 * 4 * 3] };
        // 2x2 grid: all mass on the bottom-right patch
        let p = attention_overlay(&base, &[0.0, 0.0, 0.0, 0.8], (2, 2), 0.0, 16).unwrap();
        assert_eq!((p.width, p.height), (16, 16), "upscaled by 4 to reach 16 px");
        let px =
            |x: usize, y: usize| [p.rgb[(y * 16 + x) * 3], p.rgb[(y * 16 + x) * 3 + 1], p.rgb[(y * 16 + x) * 3 + 2]];
        let hot = turbo(1.0);
        let corner = px(15, 15);
        assert!(corner.iter().zip(hot).all(|(a, b)| (*a as i32 - b as i32).abs() < 40), "{corner:?} vs {hot:?}");
        // the opposite corner keeps the (grey) frame under a faint cold tint
        let cold = px(0, 0);
        assert!(cold.iter().all(|v| (*v as i32 - 128).abs() < 60), "{cold:?}");
        // against a larger top (another frame's patch) the same mass is drawn fainter
        let faint = attention_overlay(&base, &[0.0, 0.0, 0.0, 0.8], (2, 2), 8.0, 16).unwrap();
        let d = |q: &Picture| (0..3).map(|c| (q.rgb[(15 * 16 + 15) * 3 + c] as i32 - 128).abs()).sum::<i32>();
        assert!(d(&faint) < d(&p) / 2, "{} vs {}", d(&faint), d(&p));
        assert!(attention_overlay(&base, &[1.0; 3], (2, 2), 0.0, 16).is_err(), "3 values for 4 patches");
    }

    #[test]
    fn depth_colours_run_from_near_to_far_and_tracks_end_where_they_moved() {
        let d = Tensor::from_vec(vec![0.5f32, 1.0, 2.0], (1, 1, 3), &Device::Cpu).unwrap();
        let p = depth_picture(&d, 0.5, 2.0).unwrap();
        let sum = |i: usize| p.rgb[i * 3..i * 3 + 3].iter().map(|&v| v as u32).sum::<u32>();
        assert!(p.rgb[0] > 100 && p.rgb[2] < 20, "near is red: {:?}", p.rgb);
        assert!(sum(2) < sum(1) / 3, "far is dark: {:?}", p.rgb);
        let t = Tensor::from_vec(vec![2f32, -1.0, 1.0, 0.0, 0.0, 0.0], (2, 3), &Device::Cpu).unwrap();
        let s = track_segments(&t, &[[1.0, 1.0], [5.0, 5.0]]).unwrap();
        assert_eq!(s[0], ([1.0, 1.0], [3.0, 0.0], true));
        assert!(!s[1].2);
    }
}
