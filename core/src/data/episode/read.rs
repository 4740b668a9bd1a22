//! Episode reader: every record is checked against the metadata.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use prost::Message;

use super::proto::{RawImage, TensorMsg, bytes_f32};
use super::{
    Episode, EpisodeMeta, FORMAT_VERSION, Frame, Location, MAX_PLAN_LEN, METADATA_NAME, TOPIC_ACTION, TOPIC_DEPTH,
    TOPIC_DINO, TOPIC_PLAN, TOPIC_PROPRIO, TOPIC_RGB, tracks_topic,
};
use crate::error::{ModarError, Result};

fn err(path: &Path, channel: Option<&str>, frame: Option<usize>, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Episode {
        path: path.to_path_buf(),
        location: Location { channel: channel.map(Into::into), frame },
        reason: reason.to_string(),
    }
}

/// Reads and validates one episode file.
pub fn read_episode(path: &Path) -> Result<Episode> {
    let bytes = std::fs::read(path).map_err(|e| err(path, None, None, e))?;
    parse_episode(path, &bytes)
}

/// The raw records of one file, grouped by topic.
struct Records {
    meta: EpisodeMeta,
    /// topic -> messages (sequence, payload), in file order
    messages: BTreeMap<String, Vec<(u32, Vec<u8>)>>,
}

/// A chunk may claim at most this many uncompressed bytes...
const MAX_CHUNK_BYTES: u64 = 1 << 30;
/// ... and at most this ratio over its compressed size.
const MAX_CHUNK_RATIO: u64 = 2000;

/// First pass over the top-level records, without decompressing: the file must be whole
/// (magic at both ends) and no chunk may claim an absurd uncompressed size — a corrupted
/// size field would otherwise make the decompressor allocate it (found by the fuzz test).
fn check_structure(path: &Path, bytes: &[u8]) -> Result<()> {
    let records =
        mcap::read::LinearReader::new(bytes).map_err(|e| err(path, None, None, format!("not an MCAP file: {e}")))?;
    for record in records {
        let record = record.map_err(|e| err(path, None, None, format!("corrupt or truncated MCAP: {e}")))?;
        if let mcap::records::Record::Chunk { header, data } = record {
            let limit = MAX_CHUNK_BYTES.min(MAX_CHUNK_RATIO * data.len() as u64 + 4096);
            if header.uncompressed_size > limit {
                return Err(err(
                    path,
                    None,
                    None,
                    format!("corrupt chunk: claims {} bytes from {} compressed", header.uncompressed_size, data.len()),
                ));
            }
        }
    }
    Ok(())
}

fn collect(path: &Path, bytes: &[u8]) -> Result<Records> {
    check_structure(path, bytes)?;
    let mut meta = None;
    let mut topics: HashMap<u16, String> = HashMap::new();
    let mut messages: BTreeMap<String, Vec<(u32, Vec<u8>)>> = BTreeMap::new();
    let crcs = mcap::read::Options::ValidateChunkCrcs.into();
    let records = mcap::read::ChunkFlattener::new_with_options(bytes, crcs)
        .map_err(|e| err(path, None, None, format!("not an MCAP file: {e}")))?;
    for record in records {
        let record = record.map_err(|e| err(path, None, None, format!("corrupt or truncated MCAP: {e}")))?;
        match record {
            mcap::records::Record::Metadata(m) if m.name == METADATA_NAME => {
                let json =
                    m.metadata.get("episode").ok_or_else(|| err(path, None, None, "metadata has no `episode` key"))?;
                let parsed: EpisodeMeta =
                    serde_json::from_str(json).map_err(|e| err(path, None, None, format!("episode metadata: {e}")))?;
                meta = Some(parsed);
            }
            mcap::records::Record::Channel(c) => {
                messages.entry(c.topic.clone()).or_default();
                topics.insert(c.id, c.topic);
            }
            mcap::records::Record::Message { header, data } => {
                let topic = topics
                    .get(&header.channel_id)
                    .ok_or_else(|| err(path, None, Some(header.sequence as usize), "message on an unknown channel"))?;
                messages.entry(topic.clone()).or_default().push((header.sequence, data.into_owned()));
            }
            _ => {}
        }
    }
    let meta = meta.ok_or_else(|| err(path, None, None, format!("no `{METADATA_NAME}` metadata record")))?;
    if meta.format_version != FORMAT_VERSION {
        return Err(err(
            path,
            None,
            None,
            format!("format version {} (this build reads {FORMAT_VERSION})", meta.format_version),
        ));
    }
    Ok(Records { meta, messages })
}

fn tensor(path: &Path, topic: &str, frame: usize, data: &[u8], shape: &[usize]) -> Result<Vec<f32>> {
    let msg = TensorMsg::decode(data).map_err(|e| err(path, Some(topic), Some(frame), format!("bad tensor: {e}")))?;
    let got: Vec<usize> = msg.shape.iter().map(|&d| d as usize).collect();
    if msg.dtype != "f32" || got != shape {
        return Err(err(
            path,
            Some(topic),
            Some(frame),
            format!("tensor {} {:?}, expected f32 {:?}", msg.dtype, got, shape),
        ));
    }
    let values = bytes_f32(&msg.data).filter(|v| v.len() == shape.iter().product::<usize>());
    values.ok_or_else(|| {
        err(path, Some(topic), Some(frame), format!("{} data bytes for shape {shape:?}", msg.data.len()))
    })
}

fn image(path: &Path, topic: &str, frame: usize, data: &[u8], hw: (usize, usize), encoding: &str) -> Result<Vec<u8>> {
    let msg = RawImage::decode(data).map_err(|e| err(path, Some(topic), Some(frame), format!("bad image: {e}")))?;
    let bpp = if encoding == "rgb8" { 3 } else { 4 };
    if msg.encoding != encoding
        || (msg.height as usize, msg.width as usize) != hw
        || msg.step as usize != hw.1 * bpp
        || msg.data.len() != hw.0 * hw.1 * bpp
    {
        return Err(err(
            path,
            Some(topic),
            Some(frame),
            format!(
                "image {}x{} {} ({} bytes), expected {}x{} {encoding}",
                msg.height,
                msg.width,
                msg.encoding,
                msg.data.len(),
                hw.0,
                hw.1
            ),
        ));
    }
    Ok(msg.data)
}

fn parse_episode(path: &Path, bytes: &[u8]) -> Result<Episode> {
    let Records { meta, messages } = collect(path, bytes)?;
    let declared = meta.topics();
    for topic in messages.keys() {
        let plan_ok = topic == TOPIC_PLAN && meta.rollout.is_some();
        if !declared.contains(topic) && !plan_ok {
            return Err(err(path, Some(topic), None, "channel not declared in the episode metadata"));
        }
    }
    let mut frames_count = None;
    for topic in &declared {
        let msgs = messages.get(topic).ok_or_else(|| err(path, Some(topic), None, "declared channel is missing"))?;
        for (i, (seq, _)) in msgs.iter().enumerate() {
            if *seq as usize != i {
                return Err(err(path, Some(topic), Some(i), format!("message has sequence {seq}")));
            }
        }
        match frames_count {
            None => frames_count = Some((topic.clone(), msgs.len())),
            Some((ref first, n)) if n != msgs.len() => {
                return Err(err(
                    path,
                    Some(topic),
                    Some(n.min(msgs.len())),
                    format!("{} frames, but {first} has {n}", msgs.len()),
                ));
            }
            _ => {}
        }
    }
    let n = frames_count.map(|f| f.1).unwrap_or(0);
    let hw = meta.image_size().unwrap_or((0, 0));
    let joints = meta.joint_names.len();
    let mut frames = vec![Frame::default(); n];
    for topic in &declared {
        for (i, (_, data)) in messages[topic].iter().enumerate() {
            let f = &mut frames[i];
            match topic.as_str() {
                TOPIC_RGB => f.rgb = Some(image(path, topic, i, data, hw, "rgb8")?),
                TOPIC_DEPTH => {
                    let raw = image(path, topic, i, data, hw, "32FC1")?;
                    f.depth = bytes_f32(&raw);
                }
                TOPIC_PROPRIO => f.proprio = Some(tensor(path, topic, i, data, &[joints])?),
                TOPIC_ACTION => f.action = Some(tensor(path, topic, i, data, &[joints])?),
                TOPIC_DINO => {
                    let shape = meta.dino_shape.unwrap_or_default();
                    f.dino = Some(tensor(path, topic, i, data, &shape)?);
                }
                _ => {}
            }
        }
    }
    for grid in &meta.track_grids {
        let topic = tracks_topic(*grid);
        let shape = [meta.track_offsets.len(), grid[0] * grid[1], 3];
        for (i, (_, data)) in messages[&topic].iter().enumerate() {
            frames[i].tracks.push(tensor(path, &topic, i, data, &shape)?);
        }
    }
    if let Some(plans) = messages.get(TOPIC_PLAN) {
        read_plans(path, plans, &mut frames, joints)?;
    }
    Ok(Episode { meta, frames })
}

/// The sparse `/policy/chunk` channel: one message on each frame where the policy
/// replanned (`sequence` = that frame, increasing), each `[rows, joints]`.
fn read_plans(path: &Path, plans: &[(u32, Vec<u8>)], frames: &mut [Frame], joints: usize) -> Result<()> {
    let mut last = None;
    for (seq, data) in plans {
        let i = *seq as usize;
        if i >= frames.len() || last.is_some_and(|l| i <= l) {
            return Err(err(
                path,
                Some(TOPIC_PLAN),
                Some(i),
                format!("chunk on frame {i}: frames must increase and lie below {}", frames.len()),
            ));
        }
        last = Some(i);
        let msg = TensorMsg::decode(data.as_slice())
            .map_err(|e| err(path, Some(TOPIC_PLAN), Some(i), format!("bad tensor: {e}")))?;
        let rows = msg.shape.first().copied().unwrap_or(0) as usize;
        if msg.shape.len() != 2 || msg.shape[1] as usize != joints || !(1..=MAX_PLAN_LEN).contains(&rows) {
            return Err(err(
                path,
                Some(TOPIC_PLAN),
                Some(i),
                format!("chunk of shape {:?}, expected [1 to {MAX_PLAN_LEN}, {joints}]", msg.shape),
            ));
        }
        frames[i].plan = Some(tensor(path, TOPIC_PLAN, i, data, &[rows, joints])?);
    }
    Ok(())
}

/// Parses an episode from bytes (`path` only names it in errors); for fuzzing and tests.
pub fn parse_episode_bytes(path: &Path, bytes: &[u8]) -> Result<Episode> {
    parse_episode(path, bytes)
}
