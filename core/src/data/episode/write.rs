//! Streaming episode writer.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::{RawImage, TensorMsg, Timestamp, f32_bytes, raw_image_schema, tensor_schema};
use super::{
    EpisodeMeta, FORMAT_VERSION, Frame, Location, MAX_PLAN_LEN, METADATA_NAME, TOPIC_ACTION, TOPIC_DEPTH, TOPIC_DINO,
    TOPIC_PLAN, TOPIC_PROPRIO, TOPIC_RGB, tracks_topic,
};
use crate::error::{ModarError, Result};

/// Writes one episode frame by frame; call [`EpisodeWriter::finish`] to publish the file.
pub struct EpisodeWriter {
    /// Some until `finish` takes it.
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    tmp: PathBuf,
    path: PathBuf,
    meta: EpisodeMeta,
    channels: BTreeMap<String, u16>,
    frames: u32,
    finished: bool,
}

impl Drop for EpisodeWriter {
    /// An episode dropped before `finish` (an error while recording) leaves no file behind.
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl std::fmt::Debug for EpisodeWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeWriter").field("path", &self.path).field("frames", &self.frames).finish()
    }
}

fn err(path: &Path, channel: Option<&str>, frame: Option<usize>, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Episode {
        path: path.to_path_buf(),
        location: Location { channel: channel.map(Into::into), frame },
        reason: reason.to_string(),
    }
}

impl EpisodeWriter {
    /// Starts `path` (written as `path.partial` until `finish`).
    pub fn create(path: &Path, meta: &EpisodeMeta) -> Result<Self> {
        if meta.format_version != FORMAT_VERSION {
            return Err(err(path, None, None, format!("format_version must be {FORMAT_VERSION}")));
        }
        if (meta.has_rgb || meta.has_depth) && meta.camera.is_none() {
            return Err(err(path, None, None, "rgb/depth need camera info (image size and intrinsics)"));
        }
        if meta.topics().is_empty() {
            return Err(err(path, None, None, "an episode needs at least one per-frame channel"));
        }
        if meta.control_rate_hz.is_nan() || meta.control_rate_hz <= 0.0 {
            return Err(err(path, None, None, "control_rate_hz must be positive"));
        }
        let tmp = path.with_extension("mcap.partial");
        let file = File::create(&tmp).map_err(|e| err(&tmp, None, None, e))?;
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("modar")
            .library(concat!("modar-core ", env!("CARGO_PKG_VERSION")));
        let mut mcap = opts.create(BufWriter::new(file)).map_err(|e| err(&tmp, None, None, e))?;
        let json = serde_json::to_string_pretty(meta).map_err(|e| err(path, None, None, e))?;
        let record = mcap::records::Metadata {
            name: METADATA_NAME.into(),
            metadata: BTreeMap::from([("episode".to_string(), json)]),
        };
        mcap.write_metadata(&record).map_err(|e| err(&tmp, None, None, e))?;
        let image = mcap.add_schema("foxglove.RawImage", "protobuf", &raw_image_schema());
        let tensor = mcap.add_schema("modar.Tensor", "protobuf", &tensor_schema());
        let (image, tensor) = match (image, tensor) {
            (Ok(i), Ok(t)) => (i, t),
            (Err(e), _) | (_, Err(e)) => return Err(err(&tmp, None, None, e)),
        };
        let mut channels = BTreeMap::new();
        let mut topics = meta.topics();
        if meta.rollout.is_some() {
            topics.push(TOPIC_PLAN.to_string());
        }
        for topic in topics {
            let schema = if topic == TOPIC_RGB || topic == TOPIC_DEPTH { image } else { tensor };
            let unit = meta.units.get(&topic).cloned().unwrap_or_default();
            let md = BTreeMap::from([("unit".to_string(), unit)]);
            let id = mcap.add_channel(schema, &topic, "protobuf", &md).map_err(|e| err(&tmp, Some(&topic), None, e))?;
            channels.insert(topic, id);
        }
        Ok(Self {
            mcap: Some(mcap),
            tmp,
            path: path.to_path_buf(),
            meta: meta.clone(),
            channels,
            frames: 0,
            finished: false,
        })
    }

    fn check_len(&self, topic: &str, got: usize, want: usize) -> Result<()> {
        if got != want {
            return Err(err(
                &self.path,
                Some(topic),
                Some(self.frames as usize),
                format!("{got} values, expected {want}"),
            ));
        }
        Ok(())
    }

    fn put(&mut self, topic: &str, data: &[u8]) -> Result<()> {
        let frame = self.frames as usize;
        let Some(&channel_id) = self.channels.get(topic) else {
            return Err(err(&self.path, Some(topic), Some(frame), "frame has data the metadata does not declare"));
        };
        let log_time = (frame as f64 * 1e9 / self.meta.control_rate_hz).round() as u64;
        let header =
            mcap::records::MessageHeader { channel_id, sequence: self.frames, log_time, publish_time: log_time };
        let Some(mcap) = self.mcap.as_mut() else {
            return Err(err(&self.path, Some(topic), Some(frame), "episode already finished"));
        };
        mcap.write_to_known_channel(&header, data).map_err(|e| err(&self.tmp, Some(topic), Some(frame), e))
    }

    fn timestamp(&self) -> Timestamp {
        let ns = (self.frames as f64 * 1e9 / self.meta.control_rate_hz).round() as i64;
        Timestamp { seconds: ns / 1_000_000_000, nanos: (ns % 1_000_000_000) as i32 }
    }

    /// An encoded `foxglove.RawImage` of the camera's size for the current frame.
    fn image(&self, encoding: &str, bytes_per_pixel: usize, data: Vec<u8>) -> Vec<u8> {
        let (h, w) = self.meta.image_size().unwrap_or((0, 0));
        RawImage {
            timestamp: Some(self.timestamp()),
            frame_id: "camera".into(),
            width: w as u32,
            height: h as u32,
            encoding: encoding.into(),
            step: (w * bytes_per_pixel) as u32,
            data,
        }
        .encode_to_vec()
    }

    fn tensor(shape: &[usize], values: &[f32]) -> Vec<u8> {
        TensorMsg { dtype: "f32".into(), shape: shape.iter().map(|&d| d as u32).collect(), data: f32_bytes(values) }
            .encode_to_vec()
    }

    /// Appends one frame; it must carry exactly the modalities the metadata declares.
    pub fn write_frame(&mut self, frame: &Frame) -> Result<()> {
        let (h, w) = self.meta.image_size().unwrap_or((0, 0));
        let n_joints = self.meta.joint_names.len();
        let idx = Some(self.frames as usize);
        let path = self.path.clone();
        let missing = |topic: &str| err(&path, Some(topic), idx, "missing from this frame");
        let extra = |topic: &str| err(&path, Some(topic), idx, "present but not declared in the metadata");
        match (&frame.rgb, self.meta.has_rgb) {
            (Some(rgb), true) => {
                self.check_len(TOPIC_RGB, rgb.len(), h * w * 3)?;
                let msg = self.image("rgb8", 3, rgb.clone());
                self.put(TOPIC_RGB, &msg)?;
            }
            (None, true) => return Err(missing(TOPIC_RGB)),
            (Some(_), false) => return Err(extra(TOPIC_RGB)),
            (None, false) => {}
        }
        match (&frame.depth, self.meta.has_depth) {
            (Some(depth), true) => {
                self.check_len(TOPIC_DEPTH, depth.len(), h * w)?;
                let msg = self.image("32FC1", 4, f32_bytes(depth));
                self.put(TOPIC_DEPTH, &msg)?;
            }
            (None, true) => return Err(missing(TOPIC_DEPTH)),
            (Some(_), false) => return Err(extra(TOPIC_DEPTH)),
            (None, false) => {}
        }
        for (topic, values, declared) in
            [(TOPIC_PROPRIO, &frame.proprio, self.meta.has_proprio), (TOPIC_ACTION, &frame.action, self.meta.labeled)]
        {
            match (values, declared) {
                (Some(v), true) => {
                    self.check_len(topic, v.len(), n_joints)?;
                    self.put(topic, &Self::tensor(&[n_joints], v))?;
                }
                (None, true) => return Err(missing(topic)),
                (Some(_), false) => return Err(extra(topic)),
                (None, false) => {}
            }
        }
        match (&frame.dino, self.meta.dino_shape) {
            (Some(v), Some(shape)) => {
                self.check_len(TOPIC_DINO, v.len(), shape.iter().product())?;
                self.put(TOPIC_DINO, &Self::tensor(&shape, v))?;
            }
            (None, Some(_)) => return Err(missing(TOPIC_DINO)),
            (Some(_), None) => return Err(extra(TOPIC_DINO)),
            (None, None) => {}
        }
        if frame.tracks.len() != self.meta.track_grids.len() {
            return Err(err(
                &self.path,
                Some("/tracks"),
                idx,
                format!("{} track grids in the frame, {} declared", frame.tracks.len(), self.meta.track_grids.len()),
            ));
        }
        for (i, grid) in self.meta.track_grids.clone().into_iter().enumerate() {
            let topic = tracks_topic(grid);
            let shape = [self.meta.track_offsets.len(), grid[0] * grid[1], 3];
            self.check_len(&topic, frame.tracks[i].len(), shape.iter().product())?;
            self.put(&topic, &Self::tensor(&shape, &frame.tracks[i]))?;
        }
        match (&frame.plan, self.meta.rollout.is_some()) {
            (Some(plan), true) => {
                let rows = plan.len() / n_joints.max(1);
                if n_joints == 0 || plan.len() % n_joints != 0 || !(1..=MAX_PLAN_LEN).contains(&rows) {
                    return Err(err(
                        &self.path,
                        Some(TOPIC_PLAN),
                        idx,
                        format!("{} values: not 1 to {MAX_PLAN_LEN} rows of {n_joints} joints", plan.len()),
                    ));
                }
                self.put(TOPIC_PLAN, &Self::tensor(&[rows, n_joints], plan))?;
            }
            (Some(_), false) => return Err(extra(TOPIC_PLAN)),
            (None, _) => {}
        }
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames as usize
    }

    /// Writes the summary and moves the file to its final name.
    pub fn finish(mut self) -> Result<PathBuf> {
        let Some(mut mcap) = self.mcap.take() else {
            return Err(err(&self.path, None, None, "episode already finished"));
        };
        mcap.finish().map_err(|e| err(&self.tmp, None, None, e))?;
        let file = mcap.into_inner().into_inner().map_err(|e| err(&self.tmp, None, None, e.error().to_string()))?;
        file.sync_all().map_err(|e| err(&self.tmp, None, None, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| err(&self.path, None, None, e))?;
        self.finished = true;
        Ok(self.path.clone())
    }
}
