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

/// A field of an MCAP record, for [`check_record_lengths`].
#[derive(Clone, Copy)]
enum Field {
    Fixed(usize),
    /// u32 length, then that many bytes (strings, byte arrays)
    Len32,
    /// u32 byte length of fixed-size entries (arrays and maps of numbers): a multiple of
    /// the entry size, else the library reads past the field and every later field shifts
    /// (found by the fuzzer: a chunk index whose 47-byte map of 10-byte entries made the
    /// next string's length read as 24 MB)
    Entries(usize),
    /// u64 length, then that many bytes
    Len64,
    /// u32 byte length, then (string, string) pairs
    StrMap,
}

/// Every length a top-level record declares (strings, maps, byte arrays) must fit in the
/// bytes left of its record: the MCAP library reserves what a length field claims before
/// reading it, so one corrupted field would allocate gigabytes for a 4 KB file (found by
/// the fuzzer: a metadata string claiming 1.8 GB; inside a chunk whose CRC was zeroed, a
/// schema name claiming 1.9 GB). Chunks are checked once decompressed, in
/// [`chunk_records`]. A file too short or without the magic is left to the library's own
/// error.
fn check_record_lengths(bytes: &[u8]) -> std::result::Result<(), String> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Ok(());
    }
    check_records(bytes, 8)
}

/// The records of `bytes` from `at` on (see [`check_record_lengths`]).
fn check_records(bytes: &[u8], mut at: usize) -> std::result::Result<(), String> {
    use Field::{Entries, Fixed, Len32, Len64, StrMap};
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().map_err(|_| "truncated record")?);
        let start = at + 9;
        if len > (bytes.len() - start) as u64 {
            return Err(format!("record 0x{op:02x} at byte {at} claims {len} bytes, {} left", bytes.len() - start));
        }
        let body = &bytes[start..start + len as usize];
        let fields: &[Field] = match op {
            0x01 => &[Len32, Len32],                            // header
            0x03 => &[Fixed(2), Len32, Len32, Len32],           // schema
            0x04 => &[Fixed(4), Len32, Len32, StrMap],          // channel
            0x06 => &[Fixed(28), Len32, Len64],                 // chunk
            0x07 => &[Fixed(2), Entries(16)],                   // message index
            0x08 => &[Fixed(32), Entries(10), Fixed(8), Len32], // chunk index
            0x09 => &[Fixed(16), Len32, Len32, Len64],          // attachment
            0x0A => &[Fixed(40), Len32, Len32],                 // attachment index
            0x0B => &[Fixed(42), Entries(10)],                  // statistics
            0x0C => &[Len32, StrMap],                           // metadata
            0x0D => &[Fixed(16), Len32],                        // metadata index
            _ => &[],
        };
        check_fields(body, fields).map_err(|e| format!("record 0x{op:02x} at byte {at}: {e}"))?;
        at = start + len as usize;
        if op == 0x02 {
            break; // the footer; the closing magic follows
        }
    }
    Ok(())
}

fn check_fields(body: &[u8], fields: &[Field]) -> std::result::Result<(), String> {
    let mut p = 0usize;
    let take = |p: &mut usize, width: usize| -> std::result::Result<u64, String> {
        let end = p.checked_add(width).filter(|e| *e <= body.len()).ok_or("truncated")?;
        let mut v = [0u8; 8];
        v[..width].copy_from_slice(&body[*p..end]);
        *p = end;
        Ok(u64::from_le_bytes(v))
    };
    let skip = |p: &mut usize, n: u64| -> std::result::Result<(), String> {
        if n > (body.len() - *p) as u64 {
            return Err(format!("a length field claims {n} bytes, {} left", body.len() - *p));
        }
        *p += n as usize;
        Ok(())
    };
    for f in fields {
        match *f {
            Field::Fixed(n) => skip(&mut p, n as u64)?,
            Field::Len32 => {
                let n = take(&mut p, 4)?;
                skip(&mut p, n)?;
            }
            Field::Len64 => {
                let n = take(&mut p, 8)?;
                skip(&mut p, n)?;
            }
            Field::Entries(size) => {
                let n = take(&mut p, 4)?;
                if n % size as u64 != 0 {
                    return Err(format!("{n} bytes of {size}-byte entries"));
                }
                skip(&mut p, n)?;
            }
            Field::StrMap => {
                let n = take(&mut p, 4)?;
                let from = p;
                skip(&mut p, n)?;
                check_string_pairs(&body[from..p])?;
            }
        }
    }
    Ok(())
}

/// (string, string) pairs filling `map` exactly.
fn check_string_pairs(map: &[u8]) -> std::result::Result<(), String> {
    let mut p = 0usize;
    while p < map.len() {
        for _ in 0..2 {
            let n = map.get(p..p + 4).ok_or("truncated map")?;
            let n = u32::from_le_bytes(n.try_into().map_err(|_| "truncated map")?) as usize;
            p += 4;
            if n > map.len() - p {
                return Err(format!("a map string claims {n} bytes, {} left", map.len() - p));
            }
            p += n;
        }
    }
    Ok(())
}

/// First pass over the top-level records, without decompressing: the file must be whole
/// (magic at both ends) and no chunk may claim an absurd uncompressed size — a corrupted
/// size field would otherwise make the decompressor allocate it (found by the fuzz test).
fn check_structure(path: &Path, bytes: &[u8]) -> Result<()> {
    check_record_lengths(bytes).map_err(|e| err(path, None, None, format!("corrupt MCAP: {e}")))?;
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
    let top =
        mcap::read::LinearReader::new(bytes).map_err(|e| err(path, None, None, format!("not an MCAP file: {e}")))?;
    for record in top {
        let record = record.map_err(|e| err(path, None, None, format!("corrupt or truncated MCAP: {e}")))?;
        if let mcap::records::Record::Chunk { header, data } = record {
            let inner =
                chunk_records(&header, &data).map_err(|e| err(path, None, None, format!("corrupt chunk: {e}")))?;
            for record in mcap::read::LinearReader::sans_magic(&inner) {
                let record = record.map_err(|e| err(path, None, None, format!("corrupt or truncated MCAP: {e}")))?;
                take_record(path, record, &mut meta, &mut topics, &mut messages)?;
            }
        } else {
            take_record(path, record, &mut meta, &mut topics, &mut messages)?;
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

/// One record of the file (top-level or from a chunk) into the episode's pieces.
fn take_record(
    path: &Path,
    record: mcap::records::Record<'_>,
    meta: &mut Option<EpisodeMeta>,
    topics: &mut HashMap<u16, String>,
    messages: &mut BTreeMap<String, Vec<(u32, Vec<u8>)>>,
) -> Result<()> {
    match record {
        mcap::records::Record::Metadata(m) if m.name == METADATA_NAME => {
            let json =
                m.metadata.get("episode").ok_or_else(|| err(path, None, None, "metadata has no `episode` key"))?;
            let parsed: EpisodeMeta =
                serde_json::from_str(json).map_err(|e| err(path, None, None, format!("episode metadata: {e}")))?;
            *meta = Some(parsed);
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
    Ok(())
}

/// A chunk's records, decompressed (at most the size its header declares, which
/// [`check_structure`] bounded), checked against the chunk's CRC where it has one, and
/// every length field in them bounded by what is left (as [`check_record_lengths`]).
fn chunk_records(header: &mcap::records::ChunkHeader, data: &[u8]) -> std::result::Result<Vec<u8>, String> {
    let records = match header.compression.as_str() {
        "" => data.to_vec(),
        // streamed, not into a buffer of the declared size: memory follows what the data
        // really decompresses to (at most one byte past the declared size, to tell)
        "zstd" => {
            use std::io::Read as _;
            let decoder = zstd::stream::read::Decoder::new(data).map_err(|e| format!("zstd: {e}"))?;
            let mut out = Vec::new();
            decoder.take(header.uncompressed_size + 1).read_to_end(&mut out).map_err(|e| format!("zstd: {e}"))?;
            out
        }
        other => return Err(format!("compression `{other}` (this build reads zstd or none)")),
    };
    if records.len() as u64 != header.uncompressed_size {
        return Err(format!("{} bytes decompressed, the header says {}", records.len(), header.uncompressed_size));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&records) != header.uncompressed_crc {
        return Err("CRC mismatch".into());
    }
    check_records(&records, 0)?;
    Ok(records)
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
