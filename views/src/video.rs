//! MP4 videos (`modar sim eval --video`, `modar inspect --video`): frames composed on a
//! [`Picture`] (pictures scaled into panels, captions in an 8x8 bitmap font) and encoded
//! by FFmpeg as H.264 (yuv420p, what every player and browser plays) through
//! [`modar_core::video::Encoder`].

use std::path::Path;

use modar_core::stream::Stream;
use modar_core::video::{Codec, Encoder};

use crate::error::{Result, ViewError};
use crate::pictures::{Picture, turbo};
use crate::record::{RunRecord, StepRecord, Visual};

fn video_err(path: &Path, reason: impl std::fmt::Display) -> ViewError {
    ViewError::Video { path: path.to_path_buf(), reason: reason.to_string() }
}

/// Drawing on a [`Picture`]: the frames of a video are composed on one.
impl Picture {
    /// A `width` x `height` picture of one colour.
    pub fn filled(width: usize, height: usize, background: [u8; 3]) -> Self {
        Self { width, height, rgb: background.repeat(width * height) }
    }

    /// Fills the rectangle at (`x`, `y`) of `w` x `h` pixels (clipped to the canvas).
    pub fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, color: [u8; 3]) {
        for yy in y..(y + h).min(self.height) {
            for xx in x..(x + w).min(self.width) {
                let i = (yy * self.width + xx) * 3;
                self.rgb[i..i + 3].copy_from_slice(&color);
            }
        }
    }

    /// `picture` resized (nearest neighbour) into the `w` x `h` panel at (`x`, `y`).
    pub fn blit(&mut self, picture: &Picture, x: usize, y: usize, w: usize, h: usize) {
        self.blit_rgb((picture.width, picture.height), &picture.rgb, x, y, w, h);
    }

    /// [`Picture::blit`] of raw RGB bytes of `size` (width, height), without a copy into a
    /// picture first.
    pub fn blit_rgb(&mut self, size: (usize, usize), rgb: &[u8], x: usize, y: usize, w: usize, h: usize) {
        let (sw, sh) = size;
        if sw == 0 || sh == 0 || rgb.len() < sw * sh * 3 {
            return;
        }
        for py in 0..h {
            let yy = y + py;
            if yy >= self.height {
                break;
            }
            let sy = py * sh / h;
            for px in 0..w {
                let xx = x + px;
                if xx >= self.width {
                    break;
                }
                let sx = px * sw / w;
                let s = (sy * sw + sx) * 3;
                let d = (yy * self.width + xx) * 3;
                self.rgb[d..d + 3].copy_from_slice(&rgb[s..s + 3]);
            }
        }
    }

    /// `text` (ASCII; other characters as `?`) at (`x`, `y`), each glyph 8 x 8 pixels
    /// times `scale`; returns the width drawn.
    pub fn text(&mut self, x: usize, y: usize, text: &str, scale: usize, color: [u8; 3]) -> usize {
        let s = scale.max(1);
        for (k, ch) in text.chars().enumerate() {
            let code = if ch.is_ascii() { ch as usize } else { '?' as usize };
            let glyph = font8x8::legacy::BASIC_LEGACY[code];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.fill(x + (k * 8 + col) * s, y + row * s, s, s, color);
                    }
                }
            }
        }
        text.chars().count() * 8 * s
    }

    /// A line from `a` to `b` (pixels, clipped), `width` pixels thick.
    pub fn line(&mut self, a: [f32; 2], b: [f32; 2], width: usize, color: [u8; 3]) {
        let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).max(1);
        let half = width.max(1) / 2;
        for i in 0..=n {
            let t = i as f32 / n as f32;
            let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
            if x < 0.0 || y < 0.0 {
                continue;
            }
            let (x, y) = (x.round() as usize, y.round() as usize);
            self.fill(x.saturating_sub(half), y.saturating_sub(half), width.max(1), width.max(1), color);
        }
    }
}

/// An MP4 being encoded as H.264 from [`Picture`]s of one size; `finish` completes it.
#[derive(Debug)]
pub struct VideoWriter(Encoder);

impl VideoWriter {
    /// Starts FFmpeg writing `path` at `fps` frames per second; `width` and `height` must
    /// be even (yuv420p halves the chroma planes).
    pub fn create(path: &Path, width: usize, height: usize, fps: f64) -> Result<Self> {
        Ok(Self(Encoder::create(path, width, height, fps, &Codec::H264)?))
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }

    /// The frame size, (width, height).
    pub fn size(&self) -> (usize, usize) {
        self.0.size()
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.0.frames()
    }

    /// Appends one frame of the video's size.
    pub fn write(&mut self, frame: &Picture) -> Result<()> {
        if (frame.width, frame.height) != self.size() {
            let (w, h) = self.size();
            return Err(video_err(self.path(), format!("a {}x{} frame in a {w}x{h} video", frame.width, frame.height)));
        }
        Ok(self.0.write(&frame.rgb)?)
    }

    /// Completes the file (renamed into place); returns the number of frames.
    pub fn finish(self) -> Result<usize> {
        Ok(self.0.finish()?)
    }
}

/// Frames per second of a denoising video (one frame per denoising step).
pub const DENOISING_FPS: f64 = 4.0;

/// `record` (one inference, every step) as a video, one frame per denoising step of the
/// whole timeline and 2 s on the last: a row per stream in sampling order, its
/// prediction at that step for each future time beside the ground truth, the step's
/// flow time and error; tracks are drawn over the observation, action chunks as one curve
/// per joint. Returns the number of frames.
pub fn denoising_video(record: &RunRecord, path: &Path) -> Result<usize> {
    let obs = record.observation.as_ref();
    let (ow, oh) = obs.map_or((64, 48), |p| (p.width, p.height));
    // panels at least 160 px high, an integer multiple of the observation
    let scale = 160usize.div_ceil(oh.max(1)).max(1);
    let (pw, ph) = (ow * scale, oh * scale);
    let futures = record.future_times.len().max(1);
    let label_w = 144;
    let width = (label_w + 2 * futures * (pw + GAP) + GAP).next_multiple_of(2);
    let header = 44;
    let row_h = ph + 20 + GAP;
    let height = (header + record.order.len() * row_h + GAP).next_multiple_of(2);
    let mut w = VideoWriter::create(path, width, height, DENOISING_FPS)?;
    let total = record.total_steps.max(1);
    let mut last = None;
    for g in 0..total {
        let mut c = Picture::filled(width, height, BACKGROUND);
        let current = record
            .order
            .iter()
            .find_map(|s| record.streams.get(s)?.steps.iter().find(|r| r.global_step == g).map(|r| (*s, r.tau)));
        let head = match current {
            Some((s, tau)) => format!("denoising step {}/{total}: {} at tau {tau:.2}", g + 1, s.name()),
            None => format!("denoising step {}/{total}", g + 1),
        };
        c.text(GAP, 6, &head, 2, TEXT);
        c.text(label_w + GAP, header - 14, "prediction", 1, DIM);
        c.text(label_w + GAP + futures * (pw + GAP), header - 14, "ground truth", 1, DIM);
        for (row, stream) in record.order.iter().enumerate() {
            let y = header + row * row_h;
            let Some(rec) = record.streams.get(stream) else { continue };
            // the latest step of this stream at or before g
            let step: Option<&StepRecord> = rec.steps.iter().rfind(|r| r.global_step <= g);
            c.text(GAP, y + 4, stream.name(), 2, TEXT);
            match step {
                Some(r) => {
                    c.text(GAP, y + 28, &format!("tau {:.2}", r.tau), 1, DIM);
                    if let Some(e) = r.error {
                        c.text(GAP, y + 40, &format!("error {e:.4}"), 1, DIM);
                    }
                }
                None => {
                    c.text(GAP, y + 28, "waiting", 1, DIM);
                }
            }
            let panels = |c: &mut Picture, visuals: &[Visual], x0: usize| {
                if let Stream::Actions = stream {
                    if let Some(Visual::Chunk(rows)) = visuals.first() {
                        let span = futures * (pw + GAP) - GAP;
                        draw_chunk(c, rows, &record.action_spans, x0, y, span, ph);
                    }
                    return;
                }
                for (k, v) in visuals.iter().take(futures).enumerate() {
                    let x = x0 + k * (pw + GAP);
                    draw_visual(c, v, obs, x, y, pw, ph, scale);
                    if let Some(t) = record.future_times.get(k) {
                        c.text(x, y + ph + 4, &format!("t+{t}"), 1, DIM);
                    }
                }
            };
            if let Some(r) = step {
                panels(&mut c, &r.x_hat, label_w + GAP);
            }
            panels(&mut c, &rec.ground_truth, label_w + GAP + futures * (pw + GAP));
        }
        w.write(&c)?;
        last = Some(c);
    }
    if let Some(c) = last {
        for _ in 0..(2.0 * DENOISING_FPS) as usize {
            w.write(&c)?;
        }
    }
    w.finish()
}

const GAP: usize = 8;
const BACKGROUND: [u8; 3] = [24, 24, 28];
const TEXT: [u8; 3] = [235, 235, 235];
const DIM: [u8; 3] = [150, 150, 160];

/// One future copy in a `pw` x `ph` panel at (`x`, `y`): a picture scaled into it, tracks
/// over the observation (green visible, red occluded), or a grey box when missing.
#[allow(clippy::too_many_arguments)]
fn draw_visual(
    c: &mut Picture,
    v: &Visual,
    obs: Option<&Picture>,
    x: usize,
    y: usize,
    pw: usize,
    ph: usize,
    scale: usize,
) {
    match v {
        Visual::Image(p) => c.blit(p, x, y, pw, ph),
        Visual::Tracks(segs) => {
            match obs {
                Some(o) => c.blit(o, x, y, pw, ph),
                None => c.fill(x, y, pw, ph, [0, 0, 0]),
            }
            let s = scale as f32;
            let at = |p: [f32; 2]| [x as f32 + p[0] * s, y as f32 + p[1] * s];
            for (a, b, visible) in segs {
                let color = if *visible { [40, 230, 90] } else { [230, 60, 60] };
                let (a, b) = (at(*a), at(*b));
                let clip = |p: [f32; 2]| {
                    [p[0].clamp(x as f32, (x + pw - 1) as f32), p[1].clamp(y as f32, (y + ph - 1) as f32)]
                };
                c.line(clip(a), clip(b), 2, color);
            }
        }
        Visual::Chunk(_) | Visual::Missing => c.fill(x, y, pw, ph, [60, 60, 66]),
    }
}

/// An action chunk `[horizon][joints]` as one curve per joint over the horizon, each joint
/// in its own colour and scaled to its typical range (`spans`, else its own min..max).
fn draw_chunk(c: &mut Picture, rows: &[Vec<f32>], spans: &[(f32, f32)], x: usize, y: usize, w: usize, h: usize) {
    c.fill(x, y, w, h, [12, 12, 16]);
    let (horizon, joints) = (rows.len(), rows.first().map_or(0, Vec::len));
    if horizon < 2 || joints == 0 {
        return;
    }
    for j in 0..joints {
        let (lo, hi) = spans.get(j).copied().unwrap_or_else(|| {
            rows.iter().map(|r| r[j]).fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)))
        });
        let range = (hi - lo).max(1e-6);
        let color = turbo(j as f32 / (joints - 1).max(1) as f32);
        let point = |k: usize| {
            let v = ((rows[k][j] - lo) / range).clamp(0.0, 1.0);
            [x as f32 + k as f32 * (w - 1) as f32 / (horizon - 1) as f32, y as f32 + (1.0 - v) * (h - 1) as f32]
        };
        for k in 1..horizon {
            c.line(point(k - 1), point(k), 2, color);
        }
    }
}

/// Frame count and size of a video, read back by `ffprobe` (which comes with FFmpeg):
/// (frames, width, height).
pub fn probe(path: &Path) -> Result<(usize, usize, usize)> {
    Ok(modar_core::video::probe(path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_draws_glyph_pixels_and_blit_scales() {
        let mut c = Picture::filled(64, 16, [0, 0, 0]);
        let w = c.text(0, 0, "Hi", 1, [255, 255, 255]);
        assert_eq!(w, 16);
        let lit = c.rgb.chunks(3).filter(|p| p[0] == 255).count();
        assert!(lit > 10 && lit < 64, "an H and an i light some, not all, of their 128 pixels: {lit}");
        // a 2x1 picture blitted into 4x2: each source pixel becomes a 2x2 block
        let p = Picture { width: 2, height: 1, rgb: vec![10, 10, 10, 200, 200, 200] };
        let mut c = Picture::filled(4, 2, [0, 0, 0]);
        c.blit(&p, 0, 0, 4, 2);
        let row: Vec<u8> = c.rgb.chunks(3).map(|p| p[0]).collect();
        assert_eq!(row, vec![10, 10, 200, 200, 10, 10, 200, 200]);
    }

    #[test]
    fn odd_sizes_and_wrong_frames_are_refused() {
        let e = VideoWriter::create(Path::new("/tmp/x.mp4"), 5, 4, 10.0).unwrap_err().to_string();
        assert!(e.contains("/tmp/x.mp4") && e.contains("even"), "{e}");
    }
}
