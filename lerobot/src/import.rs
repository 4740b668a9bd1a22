//! A LeRobot dataset's episodes as episode files, streamed: rows are read from the Parquet
//! tables a batch at a time and camera frames from FFmpeg one at a time, each row matched
//! to the video frame at its timestamp, and every episode is written frame by frame (to a
//! temporary name, renamed when complete). Memory stays bounded whatever the dataset's size.

use std::collections::BTreeSet;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use modar_core::data::episode::{
    CameraInfo, EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame, SourceMeta, TOPIC_DEPTH,
};
use modar_core::data::{resize_plane, resize_rgb8};
use modar_core::video::Decoder;

use crate::dataset::{Dataset, EpisodeInfo, Feature};
use crate::table::{self, Table};
use crate::{Result, bad};

/// What to import and how.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The camera imported as rgb (a feature key); None: the first colour camera by key.
    pub camera: Option<String>,
    /// The camera imported as depth; None: a camera LeRobot marks `video.is_depth_map`.
    pub depth_camera: Option<String>,
    /// Metres per unit of integer depth (PNG or video pixels); float depth is in metres.
    pub depth_scale: f32,
    /// Output image size (height, width); None keeps the camera's.
    pub size: Option<(usize, usize)>,
    /// Episode indices to import (inclusive ranges); None: all.
    pub episodes: Option<Vec<RangeInclusive<u64>>>,
    /// Largest allowed gap between a row's timestamp and its video frame's, seconds
    /// (LeRobot's own loader allows 1e-4 s).
    pub tolerance_s: f64,
    pub state_key: String,
    pub action_key: String,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            camera: None,
            depth_camera: None,
            depth_scale: 0.001,
            size: None,
            episodes: None,
            tolerance_s: 1e-4,
            state_key: "observation.state".into(),
            action_key: "action".into(),
        }
    }
}

/// What an import wrote.
#[derive(Debug, Clone, Default)]
pub struct Imported {
    pub files: Vec<PathBuf>,
    pub frames: usize,
    pub labeled: usize,
    pub actionless: usize,
    pub tasks: BTreeSet<String>,
    pub camera: Option<String>,
    pub depth_camera: Option<String>,
    /// Output image size (height, width), when a camera was imported.
    pub size: Option<(usize, usize)>,
    pub joint_names: Vec<String>,
    /// Things the user should know (what was chosen, what is absent).
    pub notes: Vec<String>,
}

/// Parses `0-9,12,20-` style episode ranges.
pub fn parse_ranges(text: &str) -> Result<Vec<RangeInclusive<u64>>, String> {
    text.split(',')
        .map(|part| {
            let part = part.trim();
            let num = |s: &str| s.trim().parse::<u64>().map_err(|_| format!("`{part}` is not N, A-B or A-"));
            match part.split_once('-') {
                None => num(part).map(|n| n..=n),
                Some((a, "")) => num(a).map(|a| a..=u64::MAX),
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if a > b { Err(format!("`{part}`: the range runs backwards")) } else { Ok(a..=b) }
                }
            }
        })
        .collect()
}

/// Where a camera's frames come from.
enum Source {
    /// MP4 files decoded by FFmpeg.
    Video(VideoSource),
    /// PNG (or other encoded) images in the table.
    Image,
    /// A numeric array feature (depth only), `[H, W]` or `[H, W, 1]`.
    Array,
}

struct Camera {
    key: String,
    feature: Feature,
    source: Source,
    /// Rows of the current batch for Array sources, `[rows, H * W]`.
    batch_values: Vec<f32>,
}

impl Camera {
    fn new(key: &str, feature: &Feature) -> Self {
        let source = match feature.dtype.as_str() {
            "video" => Source::Video(VideoSource { decoder: None, rgb: Vec::new() }),
            "image" => Source::Image,
            _ => Source::Array,
        };
        Self { key: key.to_string(), feature: feature.clone(), source, batch_values: Vec::new() }
    }

    /// The frame of a video camera at `ts` seconds into episode `ep`.
    fn video_frame(&mut self, ep: &EpisodeInfo, ts: f64, tol: f64, file: &Path) -> Result<(&[u8], (usize, usize))> {
        let Source::Video(v) = &mut self.source else {
            return Err(bad(file, format!("`{}` is not a video feature", self.key)));
        };
        let (video, start) = ep
            .videos
            .get(&self.key)
            .ok_or_else(|| bad(file, format!("episode {}: no video of `{}`", ep.index, self.key)))?;
        v.frame(&self.key, video, start + ts, tol)
    }

    /// The image of an image camera in row `row` of the table.
    fn table_image(&self, batch: &RecordBatch, row: usize, file: &Path) -> Result<image::DynamicImage> {
        let bytes = table::image_bytes(table::column(batch, &self.key, file)?, row, &self.key, file)?;
        decode_image(bytes, &self.key, file, row)
    }
}

/// A camera's MP4 decoder, reopened when the next frame wanted is in another file or
/// earlier than the decoder's position.
struct VideoSource {
    decoder: Option<Decoder>,
    rgb: Vec<u8>,
}

impl VideoSource {
    /// The video frame at `t` seconds of `file`: frames before it are skipped, a frame
    /// within `tol` is taken, a gap is an error naming both times.
    fn frame(&mut self, key: &str, file: &Path, t: f64, tol: f64) -> Result<(&[u8], (usize, usize))> {
        let reopen = match &self.decoder {
            None => true,
            Some(d) => d.path() != file || d.peek_time().is_some_and(|p| p > t + tol),
        };
        if reopen {
            self.decoder = Some(Decoder::open(file)?);
        }
        let (Some(d), rgb) = (self.decoder.as_mut(), &mut self.rgb) else {
            return Err(bad(file, "the decoder did not start"));
        };
        loop {
            match d.peek_time() {
                None => {
                    let last = d.info().timestamps.last().copied().unwrap_or(0.0);
                    return Err(bad(
                        file,
                        format!("camera `{}`: the video ends at {last:.4} s, before the frame at {t:.4} s", key),
                    ));
                }
                Some(p) if p < t - tol => {
                    d.next_frame(rgb)?;
                }
                Some(p) if p <= t + tol => {
                    d.next_frame(rgb)?;
                    return Ok((rgb.as_slice(), (d.info().height, d.info().width)));
                }
                Some(p) => {
                    return Err(bad(
                        file,
                        format!(
                            "camera `{}`: no frame within {tol} s of {t:.4} s (the next is at {p:.4} s); \
                             if the timestamps are known to drift, --tolerance-s allows more",
                            key
                        ),
                    ));
                }
            }
        }
    }
}

/// Decodes an encoded image (PNG, ...) from a table cell.
fn decode_image(bytes: &[u8], key: &str, path: &Path, row: usize) -> Result<image::DynamicImage> {
    image::load_from_memory(bytes).map_err(|e| bad(path, format!("image `{key}` in row {row}: {e}")))
}

/// The episode being written.
struct Current {
    info: EpisodeInfo,
    writer: EpisodeWriter,
    frames: usize,
}

/// The camera and depth choice, with what the user is told about it.
fn choose_cameras(
    ds: &Dataset,
    opts: &ImportOptions,
    notes: &mut Vec<String>,
) -> Result<(Option<String>, Option<String>)> {
    let info = ds.info_path();
    let cameras = ds.cameras();
    let depth = match &opts.depth_camera {
        Some(k) => {
            let f = ds
                .feature(k)
                .ok_or_else(|| bad(&info, format!("no feature `{k}` (--depth-camera); cameras: {cameras:?}")))?;
            let numeric = matches!(f.dtype.as_str(), "float32" | "float64" | "uint16" | "uint8" | "int32" | "int64");
            if !(f.is_camera() || numeric && f.image_shape().is_some()) {
                return Err(bad(&info, format!("`{k}` (--depth-camera) is a {} {:?}, not an image", f.dtype, f.shape)));
            }
            Some(k.clone())
        }
        None => cameras.iter().find(|k| ds.feature(k).is_some_and(Feature::is_depth_map)).map(|k| k.to_string()),
    };
    let camera = match &opts.camera {
        Some(k) => {
            let f = ds
                .feature(k)
                .ok_or_else(|| bad(&info, format!("no feature `{k}` (--camera); cameras: {cameras:?}")))?;
            if !f.is_camera() {
                return Err(bad(&info, format!("`{k}` (--camera) is a {} feature, not a video or image", f.dtype)));
            }
            Some(k.clone())
        }
        None => {
            let colour: Vec<&str> = cameras
                .iter()
                .copied()
                .filter(|k| Some(*k) != depth.as_deref())
                .filter(|k| ds.feature(k).and_then(Feature::image_shape).is_some_and(|s| s.2 == 3))
                .collect();
            if colour.len() > 1 {
                notes.push(format!("camera {} of {colour:?} (choose with --camera)", colour[0]));
            }
            colour.first().map(|k| k.to_string())
        }
    };
    if camera.is_none() {
        notes.push("no colour camera: episodes without rgb".into());
    }
    if let Some(d) = &depth {
        notes.push(format!("depth from {d}"));
    }
    Ok((camera, depth))
}

/// Imports the episodes of `ds` into folder `out` (one `episode_NNNNNN.mcap` per episode);
/// `progress(episodes_done, episodes_total, frames_done)` is called after every episode.
pub fn import(
    ds: &Dataset,
    out: &Path,
    opts: &ImportOptions,
    progress: &mut dyn FnMut(usize, usize, usize),
) -> Result<Imported> {
    let info_path = ds.info_path();
    let mut done = Imported::default();
    let (camera_key, depth_key) = choose_cameras(ds, opts, &mut done.notes)?;
    let state = ds.feature(&opts.state_key).cloned();
    let action = ds.feature(&opts.action_key).cloned();
    if let (Some(s), Some(a)) = (&state, &action)
        && s.len() != a.len()
    {
        return Err(bad(
            &info_path,
            format!(
                "`{}` has {} values and `{}` {}: an episode holds proprio and actions over one joint list",
                opts.state_key,
                s.len(),
                opts.action_key,
                a.len()
            ),
        ));
    }
    let dims = state.as_ref().or(action.as_ref()).map_or(0, Feature::len);
    done.joint_names = state
        .as_ref()
        .and_then(Feature::value_names)
        .or_else(|| action.as_ref().and_then(Feature::value_names))
        .unwrap_or_else(|| (0..dims).map(|j| format!("joint_{j}")).collect());
    if action.is_none() {
        done.notes.push(format!("no `{}` feature: actionless episodes", opts.action_key));
    }
    if state.is_none() {
        done.notes.push(format!("no `{}` feature: episodes without proprio", opts.state_key));
    }
    done.notes.push("no point tracks (LeRobot has none): configure models without the tracks stream".into());

    let mut camera = camera_key.as_deref().map(|k| Camera::new(k, &ds.info.features[k]));
    let mut depth = depth_key.as_deref().map(|k| Camera::new(k, &ds.info.features[k]));
    let camera_size = camera.as_ref().or(depth.as_ref()).and_then(|c| c.feature.image_shape()).map(|(h, w, _)| (h, w));
    let size = opts.size.or(camera_size);
    if let Some((h, w)) = size
        && (h == 0 || w == 0 || h * w > 1 << 24)
    {
        return Err(bad(&info_path, format!("image size {h}x{w}")));
    }
    done.size = size.filter(|_| camera.is_some() || depth.is_some());
    done.camera = camera_key.clone();
    done.depth_camera = depth_key.clone();
    if camera.is_none() && depth.is_none() && state.is_none() && action.is_none() {
        return Err(bad(&info_path, "nothing to import: no camera, no state, no action"));
    }

    let selected: Vec<&EpisodeInfo> = ds
        .episodes
        .iter()
        .filter(|e| opts.episodes.as_ref().is_none_or(|r| r.iter().any(|r| r.contains(&e.index))))
        .collect();
    if selected.is_empty() {
        return Err(bad(&info_path, format!("no episodes selected (the dataset has {})", ds.episodes.len())));
    }
    std::fs::create_dir_all(out).map_err(|e| bad(out, format!("creating the folder: {e}")))?;
    let by_index: std::collections::BTreeMap<u64, &EpisodeInfo> = selected.iter().map(|e| (e.index, *e)).collect();
    let mut data_files: Vec<&Path> = selected.iter().map(|e| e.data_file.as_path()).collect();
    data_files.dedup();
    let mut columns: Vec<String> =
        ["timestamp", "frame_index", "episode_index", "task_index"].map(String::from).to_vec();
    columns.extend(state.as_ref().map(|_| opts.state_key.clone()));
    columns.extend(action.as_ref().map(|_| opts.action_key.clone()));
    for c in [&camera, &depth].into_iter().flatten() {
        if !matches!(c.source, Source::Video(_)) {
            columns.push(c.key.clone());
        }
    }
    let columns: Vec<&str> = columns.iter().map(String::as_str).collect();

    let total = selected.len();
    let mut current: Option<Current> = None;
    let mut seen = BTreeSet::new();
    for file in data_files {
        let mut t = Table::open(file, Some(&columns))?;
        while let Some(batch) = t.next_batch()? {
            let rows = Rows::read(&batch, file, &opts.state_key, &opts.action_key, state.as_ref(), action.as_ref())?;
            for c in [&mut camera, &mut depth].into_iter().flatten() {
                if matches!(c.source, Source::Array) {
                    let shape = c.feature.image_shape().map(|(h, w, ch)| vec![h, w, ch]).unwrap_or_default();
                    let shape = if shape.last() == Some(&1) && c.feature.shape.len() == 2 {
                        shape[..2].to_vec()
                    } else {
                        shape
                    };
                    c.batch_values = table::f32_nested(table::column(&batch, &c.key, file)?, &shape, &c.key, file)?;
                }
            }
            for row in 0..batch.num_rows() {
                let ep = u64::try_from(rows.episode[row])
                    .map_err(|_| bad(file, format!("row {row}: episode_index {}", rows.episode[row])))?;
                if current.as_ref().is_some_and(|c| c.info.index != ep) {
                    finish(current.take(), action.is_some(), &mut done, total, progress)?;
                }
                let Some(&info) = by_index.get(&ep) else { continue };
                if info.data_file != file {
                    return Err(bad(
                        file,
                        format!(
                            "row {row}: episode {ep}, whose rows the episode table puts in {}",
                            info.data_file.display()
                        ),
                    ));
                }
                if current.is_none() {
                    if !seen.insert(ep) {
                        return Err(bad(file, format!("episode {ep}'s rows are not contiguous")));
                    }
                    let task = ds
                        .tasks
                        .get(&rows.task[row])
                        .cloned()
                        .or_else(|| info.tasks.first().cloned())
                        .ok_or_else(|| {
                            bad(file, format!("episode {ep}: task_index {} is not in the task table", rows.task[row]))
                        })?;
                    let meta = EpisodeMeta {
                        format_version: FORMAT_VERSION,
                        task: task.clone(),
                        labeled: action.is_some(),
                        joint_names: done.joint_names.clone(),
                        control_rate_hz: ds.info.fps,
                        // LeRobot records no intrinsics: a nominal pinhole (90 degrees across)
                        camera: size
                            .filter(|_| camera.is_some() || depth.is_some())
                            .map(|(h, w)| CameraInfo::centred(w, h, w as f64 / 2.0)),
                        has_rgb: camera.is_some(),
                        has_depth: depth.is_some(),
                        has_proprio: state.is_some(),
                        dino_shape: None,
                        track_grids: Vec::new(),
                        track_offsets: Vec::new(),
                        units: if depth.is_some() {
                            [(TOPIC_DEPTH.to_string(), "m".to_string())].into()
                        } else {
                            Default::default()
                        },
                        rollout: None,
                        takeover: None,
                        source: Some(SourceMeta {
                            format: ds.format_name(),
                            dataset: ds.root.display().to_string(),
                            episode_index: ep,
                            robot_type: ds.info.robot_type.clone(),
                            camera: camera_key.clone(),
                            depth_camera: depth_key.clone(),
                        }),
                    };
                    let path = out.join(format!("episode_{ep:06}.mcap"));
                    let writer = EpisodeWriter::create(&path, &meta)?;
                    done.tasks.insert(task);
                    current = Some(Current { info: (*info).clone(), writer, frames: 0 });
                }
                let Some(cur) = current.as_mut() else { continue };
                if rows.frame[row] != cur.frames as i64 {
                    return Err(bad(
                        file,
                        format!(
                            "episode {ep}: frame_index {} after {} frames (rows missing or out of order)",
                            rows.frame[row], cur.frames
                        ),
                    ));
                }
                let ts = rows.timestamp[row];
                let mut frame = Frame::default();
                let dims = dims.max(1);
                for (key, values, slot) in [
                    (&opts.state_key, &rows.state, &mut frame.proprio),
                    (&opts.action_key, &rows.action, &mut frame.action),
                ] {
                    if values.is_empty() {
                        continue;
                    }
                    let v = &values[row * dims..(row + 1) * dims];
                    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
                        return Err(bad(file, format!("episode {ep} frame {}: `{key}`[{j}] is {}", cur.frames, v[j])));
                    }
                    *slot = Some(v.to_vec());
                }
                let size = size.unwrap_or((0, 0));
                if let Some(c) = camera.as_mut() {
                    frame.rgb = Some(rgb_frame(c, &cur.info, &batch, row, ts, size, opts.tolerance_s, file)?);
                }
                if let Some(c) = depth.as_mut() {
                    frame.depth = Some(depth_frame(c, &cur.info, &batch, row, ts, size, opts, file)?);
                }
                cur.writer.write_frame(&frame)?;
                cur.frames += 1;
                done.frames += 1;
            }
        }
        finish(current.take(), action.is_some(), &mut done, total, progress)?;
    }
    let missing: Vec<u64> = selected.iter().map(|e| e.index).filter(|i| !seen.contains(i)).collect();
    if !missing.is_empty() {
        return Err(bad(&info_path, format!("episodes {missing:?} are in the episode table but have no rows")));
    }
    Ok(done)
}

fn finish(
    cur: Option<Current>,
    labeled: bool,
    done: &mut Imported,
    total: usize,
    progress: &mut dyn FnMut(usize, usize, usize),
) -> Result<()> {
    let Some(cur) = cur else { return Ok(()) };
    if cur.frames != cur.info.length {
        return Err(bad(
            &cur.info.data_file,
            format!("episode {}: {} rows where the episode table says {}", cur.info.index, cur.frames, cur.info.length),
        ));
    }
    done.files.push(cur.writer.finish()?);
    if labeled {
        done.labeled += 1
    } else {
        done.actionless += 1
    }
    progress(done.files.len(), total, done.frames);
    Ok(())
}

/// The per-row columns of one batch.
struct Rows {
    timestamp: Vec<f64>,
    frame: Vec<i64>,
    episode: Vec<i64>,
    task: Vec<i64>,
    /// `[rows, dims]`, empty when the dataset has no such feature
    state: Vec<f32>,
    action: Vec<f32>,
}

impl Rows {
    fn read(
        batch: &RecordBatch,
        path: &Path,
        state_key: &str,
        action_key: &str,
        state: Option<&Feature>,
        action: Option<&Feature>,
    ) -> Result<Self> {
        let col = |name: &str| table::column(batch, name, path);
        let lists = |key: &str, f: Option<&Feature>| -> Result<Vec<f32>> {
            f.map_or(Ok(Vec::new()), |f| table::f32_rows(col(key)?, f.len(), key, path))
        };
        Ok(Self {
            timestamp: table::f64s(col("timestamp")?, "timestamp", path)?,
            frame: table::i64s(col("frame_index")?, "frame_index", path)?,
            episode: table::i64s(col("episode_index")?, "episode_index", path)?,
            task: table::i64s(col("task_index")?, "task_index", path)?,
            state: lists(state_key, state)?,
            action: lists(action_key, action)?,
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn rgb_frame(
    c: &mut Camera,
    ep: &EpisodeInfo,
    batch: &RecordBatch,
    row: usize,
    ts: f64,
    size: (usize, usize),
    tol: f64,
    file: &Path,
) -> Result<Vec<u8>> {
    let (rgb, hw) = match c.source {
        Source::Video(_) => {
            let (rgb, hw) = c.video_frame(ep, ts, tol, file)?;
            (rgb.to_vec(), hw)
        }
        Source::Image => {
            let img = c.table_image(batch, row, file)?;
            let (w, h) = (img.width() as usize, img.height() as usize);
            (img.into_rgb8().into_raw(), (h, w))
        }
        Source::Array => {
            return Err(bad(file, format!("`{}` is a {} feature, not a colour camera", c.key, c.feature.dtype)));
        }
    };
    resize_rgb8(&rgb, hw, size).ok_or_else(|| bad(file, format!("camera `{}`: a {}x{} frame", c.key, hw.1, hw.0)))
}

#[allow(clippy::too_many_arguments)]
fn depth_frame(
    c: &mut Camera,
    ep: &EpisodeInfo,
    batch: &RecordBatch,
    row: usize,
    ts: f64,
    size: (usize, usize),
    opts: &ImportOptions,
    file: &Path,
) -> Result<Vec<f32>> {
    let scale = opts.depth_scale;
    let (plane, hw): (Vec<f32>, (usize, usize)) = match c.source {
        Source::Video(_) => {
            let (rgb, hw) = c.video_frame(ep, ts, opts.tolerance_s, file)?;
            // a grey video: the luma of each pixel, in depth units
            (rgb.chunks_exact(3).map(|p| p[0] as f32 * scale).collect(), hw)
        }
        Source::Image => {
            let img = c.table_image(batch, row, file)?;
            let hw = (img.height() as usize, img.width() as usize);
            let plane = match img {
                image::DynamicImage::ImageLuma16(g) => g.into_raw().into_iter().map(|v| v as f32 * scale).collect(),
                image::DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(|v| v as f32 * scale).collect(),
                image::DynamicImage::ImageRgb32F(g) => g.into_raw().chunks_exact(3).map(|p| p[0]).collect(),
                other => {
                    return Err(bad(
                        file,
                        format!("depth `{}` row {row}: a {:?} image, not single-channel", c.key, other.color()),
                    ));
                }
            };
            (plane, hw)
        }
        Source::Array => {
            let (h, w, _) = c.feature.image_shape().unwrap_or((0, 0, 0));
            let n = h * w;
            let v = c
                .batch_values
                .get(row * n..(row + 1) * n)
                .ok_or_else(|| bad(file, format!("depth `{}`: row {row} is short", c.key)))?;
            let integer = !matches!(c.feature.dtype.as_str(), "float32" | "float64");
            (if integer { v.iter().map(|x| x * scale).collect() } else { v.to_vec() }, (h, w))
        }
    };
    if let Some(bad_value) = plane.iter().find(|v| !v.is_finite()) {
        return Err(bad(file, format!("depth `{}` episode {} row {row}: a value of {bad_value}", c.key, ep.index)));
    }
    resize_plane(&plane, hw, size).ok_or_else(|| bad(file, format!("depth `{}`: a {}x{} frame", c.key, hw.1, hw.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse() {
        assert_eq!(parse_ranges("0-2,5").unwrap(), vec![0..=2, 5..=5]);
        assert_eq!(parse_ranges("7-").unwrap(), vec![7..=u64::MAX]);
        assert!(parse_ranges("3-1").unwrap_err().contains("backwards"));
        assert!(parse_ranges("a").is_err());
    }
}
