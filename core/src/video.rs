//! MP4 video through FFmpeg: an [`Encoder`] fed raw RGB frames (rollout and denoising
//! videos, LeRobot export) and a [`Decoder`] that hands back every frame of a file in
//! presentation order with its timestamp (LeRobot import).
//!
//! FFmpeg runs as a subprocess speaking raw RGB on a pipe, as imageio and most
//! robot-learning tools drive it, rather than through the `ffmpeg-next` bindings: those
//! build against FFmpeg's development headers of one major version and add a C binding
//! build to every cold build, while the command line has been stable across versions. An
//! encoded file is written under a temporary name and renamed when FFmpeg has finished,
//! so an interrupted run never leaves a truncated `.mp4` under the final name.

use std::io::{BufReader, Read as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use crate::error::{ModarError, Result};

fn video_err(path: &Path, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Video { path: path.to_path_buf(), reason: reason.to_string() }
}

fn spawn_error(path: &Path, tool: &str, e: std::io::Error) -> ModarError {
    if e.kind() == std::io::ErrorKind::NotFound {
        video_err(
            path,
            format!(
                "{tool} is not on PATH: videos are read and written by FFmpeg (`apt-get install ffmpeg`; ./scripts/setup installs it)"
            ),
        )
    } else {
        video_err(path, format!("starting {tool}: {e}"))
    }
}

/// How an [`Encoder`] compresses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Codec {
    /// H.264 (libx264, yuv420p, CRF 20, fast start): what every player and browser plays.
    H264,
    /// What LeRobot writes by default: AV1 (libsvtav1), yuv420p, a keyframe every 2
    /// frames, CRF 30, so a frame anywhere in the file decodes quickly. Frames under 64
    /// pixels on a side go to libaom-av1 instead (SVT-AV1 before 2.0, Debian 12's, refuses
    /// them).
    LeRobotAv1,
    /// LeRobot's settings with H.264 (libx264) instead of AV1.
    LeRobotH264,
}

impl Codec {
    fn args(&self, width: usize, height: usize) -> &'static [&'static str] {
        match self {
            Codec::H264 => &["-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p"],
            Codec::LeRobotAv1 if width < 64 || height < 64 => &[
                "-c:v",
                "libaom-av1",
                "-cpu-used",
                "8",
                "-row-mt",
                "1",
                "-g",
                "2",
                "-crf",
                "30",
                "-pix_fmt",
                "yuv420p",
            ],
            Codec::LeRobotAv1 => &["-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-pix_fmt", "yuv420p"],
            Codec::LeRobotH264 => &["-c:v", "libx264", "-g", "2", "-crf", "30", "-pix_fmt", "yuv420p"],
        }
    }

    /// The codec's name as FFmpeg and LeRobot's `info.json` spell it.
    pub fn name(&self) -> &'static str {
        match self {
            Codec::H264 | Codec::LeRobotH264 => "h264",
            Codec::LeRobotAv1 => "av1",
        }
    }
}

/// An MP4 being encoded: frames of one size in, `finish` to complete the file.
#[derive(Debug)]
pub struct Encoder {
    path: PathBuf,
    partial: PathBuf,
    child: Option<Child>,
    stdin: Option<ChildStdin>,
    width: usize,
    height: usize,
    frames: usize,
}

impl Encoder {
    /// Starts FFmpeg writing `path` at `fps` frames per second; `width` and `height` must
    /// be even (yuv420p halves the chroma planes).
    pub fn create(path: &Path, width: usize, height: usize, fps: f64, codec: &Codec) -> Result<Self> {
        if width == 0 || height == 0 || width % 2 == 1 || height % 2 == 1 {
            return Err(video_err(path, format!("frames of {width}x{height}: yuv420p needs an even, nonzero size")));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(video_err(path, format!("{fps} frames per second")));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| video_err(path, format!("creating its folder: {e}")))?;
        }
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(".partial");
        let partial = path.with_file_name(name);
        let mut child = Command::new("ffmpeg")
            .args(["-hide_banner", "-loglevel", "error", "-nostdin", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-video_size", &format!("{width}x{height}"), "-framerate", &format!("{fps}"), "-i", "pipe:0"])
            .args(codec.args(width, height))
            .args(["-movflags", "+faststart", "-f", "mp4"])
            .arg(&partial)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| spawn_error(path, "ffmpeg", e))?;
        let stdin = child.stdin.take();
        Ok(Self { path: path.to_path_buf(), partial, child: Some(child), stdin, width, height, frames: 0 })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The frame size, (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Appends one frame: `[height, width, 3]` sRGB bytes.
    pub fn write(&mut self, rgb: &[u8]) -> Result<()> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(video_err(
                &self.path,
                format!("a frame of {} bytes in a {}x{} RGB video", rgb.len(), self.width, self.height),
            ));
        }
        let stdin = self.stdin.as_mut().ok_or_else(|| video_err(&self.path, "already finished"))?;
        if let Err(e) = stdin.write_all(rgb) {
            // ffmpeg went away: its own message says why
            self.stdin = None;
            let why = self.wait().err().map_or_else(|| e.to_string(), |w| w.to_string());
            return Err(video_err(&self.path, format!("ffmpeg stopped taking frames: {why}")));
        }
        self.frames += 1;
        Ok(())
    }

    /// Waits for FFmpeg; an error carries what it printed.
    fn wait(&mut self) -> Result<()> {
        let Some(child) = self.child.take() else { return Ok(()) };
        let out = child.wait_with_output().map_err(|e| video_err(&self.path, format!("waiting for ffmpeg: {e}")))?;
        if out.status.success() {
            return Ok(());
        }
        let stderr = String::from_utf8_lossy(&out.stderr);
        Err(video_err(&self.path, format!("ffmpeg failed ({}): {}", out.status, stderr.trim())))
    }

    /// Completes the file (renamed into place); returns the number of frames.
    pub fn finish(mut self) -> Result<usize> {
        if self.frames == 0 {
            return Err(video_err(&self.path, "no frames to encode"));
        }
        drop(self.stdin.take());
        self.wait()?;
        std::fs::rename(&self.partial, &self.path)
            .map_err(|e| video_err(&self.path, format!("renaming into place: {e}")))?;
        Ok(self.frames)
    }
}

impl Drop for Encoder {
    /// An unfinished video (an error on the way) leaves no file behind.
    fn drop(&mut self) {
        drop(self.stdin.take());
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

/// What `ffprobe` says about a file's first video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamInfo {
    pub width: usize,
    pub height: usize,
    /// e.g. `av1`, `h264`
    pub codec: String,
    /// Presentation time of every frame, seconds, in presentation order.
    pub timestamps: Vec<f64>,
}

/// Runs ffprobe on `path` with `args`; its stdout.
fn ffprobe(path: &Path, args: &[&str]) -> Result<String> {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0"])
        .args(args)
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_error(path, "ffprobe", e))?;
    if !out.status.success() {
        let why = String::from_utf8_lossy(&out.stderr);
        return Err(video_err(path, format!("not a readable video: {}", why.trim())));
    }
    String::from_utf8(out.stdout).map_err(|_| video_err(path, "ffprobe printed non-UTF-8 text"))
}

/// Size, codec and frame timestamps of the first video stream of `path`, without
/// decoding (the timestamps are the packets', sorted into presentation order).
pub fn stream_info(path: &Path) -> Result<StreamInfo> {
    let text = ffprobe(path, &["-show_entries", "stream=codec_name,width,height", "-of", "csv=p=0:nk=1"])?;
    let fields: Vec<&str> = text.trim().split(',').map(str::trim).collect();
    let (codec, width, height) = match fields[..] {
        [codec, w, h] => match (w.parse::<usize>(), h.parse::<usize>()) {
            (Ok(w), Ok(h)) if w > 0 && h > 0 => (codec.to_string(), w, h),
            _ => return Err(video_err(path, format!("ffprobe printed a frame size of `{w}x{h}`"))),
        },
        _ if text.trim().is_empty() => return Err(video_err(path, "no video stream")),
        _ => return Err(video_err(path, format!("ffprobe printed `{}`", text.trim()))),
    };
    let text = ffprobe(path, &["-show_entries", "packet=pts_time", "-of", "csv=p=0"])?;
    let mut timestamps = Vec::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let t: f64 = line
            .trim_end_matches(',')
            .parse()
            .map_err(|_| video_err(path, format!("a packet without a presentation time (`{line}`)")))?;
        timestamps.push(t);
    }
    timestamps.sort_by(f64::total_cmp);
    Ok(StreamInfo { width, height, codec, timestamps })
}

/// Frame count and size of a video, counted by decoding: (frames, width, height).
pub fn probe(path: &Path) -> Result<(usize, usize, usize)> {
    let text = ffprobe(
        path,
        &["-count_frames", "-show_entries", "stream=nb_read_frames,width,height", "-of", "csv=p=0:nk=1"],
    )?;
    let v: Vec<usize> = text.trim().split(',').filter_map(|s| s.trim().parse().ok()).collect();
    match v[..] {
        [w, h, n] => Ok((n, w, h)),
        _ => Err(video_err(path, format!("ffprobe printed `{}`", text.trim()))),
    }
}

/// Every frame of a video's first stream, decoded to RGB by FFmpeg, in presentation order.
#[derive(Debug)]
pub struct Decoder {
    path: PathBuf,
    info: StreamInfo,
    child: Option<Child>,
    stdout: Option<BufReader<ChildStdout>>,
    next: usize,
}

impl Decoder {
    /// Starts decoding `path` from its first frame.
    pub fn open(path: &Path) -> Result<Self> {
        let info = stream_info(path)?;
        let mut child = Command::new("ffmpeg")
            .args(["-hide_banner", "-loglevel", "error", "-nostdin", "-i"])
            .arg(path)
            // one output frame per decoded frame: no frame dropped or repeated to a rate
            .args(["-map", "0:v:0", "-vsync", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| spawn_error(path, "ffmpeg", e))?;
        let stdout = child.stdout.take().map(|s| BufReader::with_capacity(1 << 20, s));
        Ok(Self { path: path.to_path_buf(), info, child: Some(child), stdout, next: 0 })
    }

    pub fn info(&self) -> &StreamInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Index of the frame the next [`Decoder::next_frame`] returns.
    pub fn position(&self) -> usize {
        self.next
    }

    /// Presentation time of the frame the next [`Decoder::next_frame`] returns, or None at
    /// the end.
    pub fn peek_time(&self) -> Option<f64> {
        self.info.timestamps.get(self.next).copied()
    }

    /// Reads the next frame into `rgb` (`[height, width, 3]`); its presentation time, or
    /// None after the last frame.
    pub fn next_frame(&mut self, rgb: &mut Vec<u8>) -> Result<Option<f64>> {
        let Some(&t) = self.info.timestamps.get(self.next) else { return Ok(None) };
        let bytes = self.info.width * self.info.height * 3;
        rgb.resize(bytes, 0);
        let stdout = self.stdout.as_mut().ok_or_else(|| video_err(&self.path, "decoder already failed"))?;
        if let Err(e) = stdout.read_exact(rgb) {
            self.stdout = None;
            let why = self.wait().err().map_or_else(|| e.to_string(), |w| w.to_string());
            return Err(video_err(
                &self.path,
                format!("FFmpeg stopped after {} of {} frames: {why}", self.next, self.info.timestamps.len()),
            ));
        }
        self.next += 1;
        Ok(Some(t))
    }

    fn wait(&mut self) -> Result<()> {
        let Some(child) = self.child.take() else { return Ok(()) };
        let out = child.wait_with_output().map_err(|e| video_err(&self.path, format!("waiting for ffmpeg: {e}")))?;
        if out.status.success() {
            return Ok(());
        }
        Err(video_err(
            &self.path,
            format!("ffmpeg failed ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).trim()),
        ))
    }
}

impl Drop for Decoder {
    fn drop(&mut self) {
        drop(self.stdout.take());
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_in_order_with_their_times() {
        let dir = std::env::temp_dir().join(format!("modar-video-{}", std::process::id()));
        let path = dir.join("ramp.mp4");
        for (codec, w, h) in [(Codec::H264, 32, 16), (Codec::LeRobotAv1, 32, 16), (Codec::LeRobotAv1, 64, 64)] {
            let frame = |k: usize| -> Vec<u8> {
                (0..w * h).flat_map(|_| [(k * 20) as u8, 128, 255 - (k * 20) as u8]).collect()
            };
            let mut enc = Encoder::create(&path, w, h, 10.0, &codec).unwrap();
            for k in 0..6 {
                enc.write(&frame(k)).unwrap();
            }
            assert!(enc.write(&[0; 5]).is_err());
            assert_eq!(enc.finish().unwrap(), 6);
            let mut dec = Decoder::open(&path).unwrap();
            assert_eq!((dec.info().width, dec.info().height), (w, h));
            assert_eq!(dec.info().codec, codec.name());
            let mut rgb = Vec::new();
            for k in 0..6 {
                let t = dec.next_frame(&mut rgb).unwrap().unwrap();
                assert!((t - k as f64 / 10.0).abs() < 1e-3, "frame {k} at {t} s");
                let mean_r = rgb.iter().step_by(3).map(|&v| v as f64).sum::<f64>() / (w * h) as f64;
                assert!((mean_r - (k * 20) as f64).abs() < 6.0, "{codec:?} frame {k}: red {mean_r}");
            }
            assert_eq!(dec.next_frame(&mut rgb).unwrap(), None);
        }
        let bad = dir.join("not-a-video.mp4");
        std::fs::write(&bad, b"hello").unwrap();
        let e = Decoder::open(&bad).unwrap_err().to_string();
        assert!(e.contains("not-a-video.mp4") && e.contains("not a readable video"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
