//! Episode files as a LeRobot v3.0 dataset, laid out as `lerobot` 0.4 writes one: one data
//! table and one MP4 per camera holding every episode (each at its row range and time
//! offset), the episode and task tables, `info.json` and `stats.json`. Written into
//! `OUT.partial` and renamed when complete, so an interrupted export leaves no dataset that
//! looks whole.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{
    FixedSizeListBuilder, Float32Builder, Float64Builder, Int64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use modar_core::data::episode::{Episode, read_episode};
use modar_core::video::{Codec, Encoder};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use crate::{Result, bad};

/// The camera's feature key in the exported dataset.
pub const CAMERA_KEY: &str = "observation.images.rgb";

/// What an export wrote.
#[derive(Debug, Clone, Default)]
pub struct Exported {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: Vec<String>,
    pub features: Vec<String>,
    pub notes: Vec<String>,
}

/// Per-dimension statistics as LeRobot keeps them (min, max, mean, std, count, quantiles).
#[derive(Debug, Default)]
struct Column {
    values: Vec<Vec<f64>>,
}

impl Column {
    fn push(&mut self, v: impl IntoIterator<Item = f64>) {
        for (j, x) in v.into_iter().enumerate() {
            if self.values.len() <= j {
                self.values.push(Vec::new());
            }
            self.values[j].push(x);
        }
    }

    fn stats(&mut self) -> Value {
        let mut out = serde_json::Map::new();
        let per = |f: &dyn Fn(&[f64]) -> f64, values: &[Vec<f64>]| -> Value {
            json!(values.iter().map(|v| f(v)).collect::<Vec<_>>())
        };
        for v in &mut self.values {
            v.sort_by(f64::total_cmp);
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        out.insert("min".into(), per(&|v| v.first().copied().unwrap_or(0.0), &self.values));
        out.insert("max".into(), per(&|v| v.last().copied().unwrap_or(0.0), &self.values));
        out.insert("mean".into(), per(&mean, &self.values));
        out.insert(
            "std".into(),
            per(
                &|v| (v.iter().map(|x| (x - mean(v)).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt(),
                &self.values,
            ),
        );
        out.insert("count".into(), json!([self.values.first().map_or(0, Vec::len)]));
        for (name, q) in [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)] {
            out.insert(name.into(), per(&|v| quantile(v, q), &self.values));
        }
        Value::Object(out)
    }
}

/// Linear-interpolated quantile of sorted values (numpy's default).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Per-channel image statistics in [0, 1] from 256-bin histograms, shaped `[3, 1, 1]`.
#[derive(Debug)]
struct ImageStats {
    hist: [[u64; 256]; 3],
    frames: u64,
}

impl ImageStats {
    fn push(&mut self, rgb: &[u8]) {
        for p in rgb.chunks_exact(3) {
            for c in 0..3 {
                self.hist[c][p[c] as usize] += 1;
            }
        }
        self.frames += 1;
    }

    fn stats(&self) -> Value {
        let chan = |f: &dyn Fn(&[u64; 256]) -> f64| -> Value {
            json!(self.hist.iter().map(|h| vec![vec![f(h)]]).collect::<Vec<_>>())
        };
        let total = |h: &[u64; 256]| h.iter().sum::<u64>().max(1) as f64;
        let mean =
            |h: &[u64; 256]| h.iter().enumerate().map(|(v, &n)| v as f64 * n as f64).sum::<f64>() / total(h) / 255.0;
        let q = |h: &[u64; 256], q: f64| {
            let target = q * total(h);
            let mut acc = 0.0;
            for (v, &n) in h.iter().enumerate() {
                acc += n as f64;
                if acc >= target {
                    return v as f64 / 255.0;
                }
            }
            1.0
        };
        let mut out = serde_json::Map::new();
        out.insert("min".into(), chan(&|h| h.iter().position(|&n| n > 0).unwrap_or(0) as f64 / 255.0));
        out.insert("max".into(), chan(&|h| h.iter().rposition(|&n| n > 0).unwrap_or(0) as f64 / 255.0));
        out.insert("mean".into(), chan(&mean));
        out.insert(
            "std".into(),
            chan(&|h| {
                let m = mean(h);
                (h.iter().enumerate().map(|(v, &n)| (v as f64 / 255.0 - m).powi(2) * n as f64).sum::<f64>() / total(h))
                    .sqrt()
            }),
        );
        out.insert("count".into(), json!([self.frames]));
        for (name, p) in [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)] {
            out.insert(name.into(), chan(&|h| q(h, p)));
        }
        Value::Object(out)
    }
}

/// The frame table's columns for one episode.
struct FrameColumns {
    state: Option<FixedSizeListBuilder<Float32Builder>>,
    action: Option<FixedSizeListBuilder<Float32Builder>>,
    timestamp: Float32Builder,
    frame_index: Int64Builder,
    episode_index: Int64Builder,
    index: Int64Builder,
    task_index: Int64Builder,
}

fn vector_field(name: &str, dims: usize) -> Field {
    Field::new(
        name,
        DataType::FixedSizeList(Arc::new(Field::new("element", DataType::Float32, true)), dims as i32),
        true,
    )
}

fn list_builder(dims: usize) -> FixedSizeListBuilder<Float32Builder> {
    FixedSizeListBuilder::new(Float32Builder::new(), dims as i32).with_field(Arc::new(Field::new(
        "element",
        DataType::Float32,
        true,
    )))
}

fn parquet_err(path: &Path, e: impl std::fmt::Display) -> crate::Error {
    bad(path, format!("writing Parquet: {e}"))
}

fn writer(path: &Path, schema: Arc<Schema>) -> Result<ArrowWriter<File>> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| bad(dir, e))?;
    }
    let file = File::create(path).map_err(|e| bad(path, e))?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| parquet_err(path, e))
}

/// The datasets-library feature description LeRobot's data tables carry in their schema.
fn hf_features(dims: usize, state: bool, action: bool) -> String {
    let list = json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": dims, "_type": "List"});
    let mut f = serde_json::Map::new();
    if state {
        f.insert("observation.state".into(), list.clone());
    }
    if action {
        f.insert("action".into(), list);
    }
    f.insert("timestamp".into(), json!({"dtype": "float32", "_type": "Value"}));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        f.insert(k.into(), json!({"dtype": "int64", "_type": "Value"}));
    }
    json!({"info": {"features": f}}).to_string()
}

/// Exports the episodes `files` (in order) to the LeRobot v3.0 dataset folder `out`
/// (which must not exist); `codec` encodes the camera; `progress(done, total)` after each.
pub fn export(
    files: &[PathBuf],
    out: &Path,
    codec: &Codec,
    robot_type: Option<&str>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Exported> {
    if out.exists() {
        return Err(bad(out, "already exists: export writes a new dataset folder"));
    }
    let first = files.first().ok_or_else(|| bad(out, "no episodes to export"))?;
    let ep0 = read_episode(first)?;
    let m0 = ep0.meta.clone();
    drop(ep0);
    let dims = m0.joint_names.len();
    let (state, action, rgb) = (m0.has_proprio, m0.labeled, m0.has_rgb);
    if !(state || action || rgb) {
        return Err(bad(first, "has no rgb, proprio or actions: nothing LeRobot holds"));
    }
    let size = m0.image_size();
    let fps = m0.control_rate_hz;
    let mut done = Exported::default();
    if m0.has_depth || !m0.track_grids.is_empty() || m0.dino_shape.is_some() {
        done.notes.push(
            "depth, point tracks and DINO features are not exported (LeRobot has no standard features for them)".into(),
        );
    }

    let mut tmp = out.as_os_str().to_os_string();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(tmp.join("meta")).map_err(|e| bad(&tmp, e))?;

    let mut fields = Vec::new();
    if state {
        fields.push(vector_field("observation.state", dims));
    }
    if action {
        fields.push(vector_field("action", dims));
    }
    fields.push(Field::new("timestamp", DataType::Float32, true));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(k, DataType::Int64, true));
    }
    let data_schema = Arc::new(Schema::new_with_metadata(
        fields,
        [("huggingface".to_string(), hf_features(dims, state, action))].into(),
    ));
    let data_path = tmp.join("data/chunk-000/file-000.parquet");
    let mut data = writer(&data_path, data_schema.clone())?;
    let video_path = tmp.join(format!("videos/{CAMERA_KEY}/chunk-000/file-000.mp4"));
    let mut video = match (rgb, size) {
        (true, Some((h, w))) => Some(Encoder::create(&video_path, w, h, fps, codec)?),
        _ => None,
    };

    let mut tasks: Vec<String> = Vec::new();
    let (mut state_stats, mut action_stats, mut scalar_stats) =
        (Column::default(), Column::default(), BTreeMap::<&str, Column>::new());
    let mut image_stats = ImageStats { hist: [[0; 256]; 3], frames: 0 };
    // per episode: (index, task, length, from, to)
    let mut episodes: Vec<(usize, String, usize, usize)> = Vec::new();
    let mut index = 0usize;
    for (e, file) in files.iter().enumerate() {
        let ep: Episode = read_episode(file)?;
        let m = &ep.meta;
        let mismatch = |what: &str, a: String, b: String| {
            bad(
                file,
                format!(
                    "{what} {a}, where {} has {b}: a LeRobot dataset has one shape (export them separately)",
                    first.display()
                ),
            )
        };
        if m.joint_names.len() != dims {
            return Err(mismatch("joints", m.joint_names.len().to_string(), dims.to_string()));
        }
        if (m.has_proprio, m.labeled, m.has_rgb) != (state, action, rgb) {
            let kind = |s: bool, a: bool, r: bool| format!("(proprio {s}, actions {a}, rgb {r})");
            return Err(mismatch("channels", kind(m.has_proprio, m.labeled, m.has_rgb), kind(state, action, rgb)));
        }
        if rgb && m.image_size() != size {
            return Err(mismatch("images", format!("{:?}", m.image_size()), format!("{size:?}")));
        }
        if m.control_rate_hz != fps {
            return Err(mismatch("a rate of", m.control_rate_hz.to_string(), fps.to_string()));
        }
        let task_index = match tasks.iter().position(|t| *t == m.task) {
            Some(i) => i,
            None => {
                tasks.push(m.task.clone());
                tasks.len() - 1
            }
        };
        let mut cols = FrameColumns {
            state: state.then(|| list_builder(dims)),
            action: action.then(|| list_builder(dims)),
            timestamp: Float32Builder::new(),
            frame_index: Int64Builder::new(),
            episode_index: Int64Builder::new(),
            index: Int64Builder::new(),
            task_index: Int64Builder::new(),
        };
        let from = index;
        for (t, f) in ep.frames.iter().enumerate() {
            for (builder, values, stats) in
                [(&mut cols.state, &f.proprio, &mut state_stats), (&mut cols.action, &f.action, &mut action_stats)]
            {
                if let Some(b) = builder {
                    let v = values.as_ref().ok_or_else(|| bad(file, format!("frame {t} lacks a declared vector")))?;
                    b.values().append_slice(v);
                    b.append(true);
                    stats.push(v.iter().map(|&x| x as f64));
                }
            }
            let ts = (t as f64 / fps) as f32;
            cols.timestamp.append_value(ts);
            cols.frame_index.append_value(t as i64);
            cols.episode_index.append_value(e as i64);
            cols.index.append_value(index as i64);
            cols.task_index.append_value(task_index as i64);
            for (k, v) in [
                ("timestamp", ts as f64),
                ("frame_index", t as f64),
                ("episode_index", e as f64),
                ("index", index as f64),
                ("task_index", task_index as f64),
            ] {
                scalar_stats.entry(k).or_default().push([v]);
            }
            if let (Some(enc), Some(px)) = (video.as_mut(), f.rgb.as_deref()) {
                enc.write(px)?;
                image_stats.push(px);
            }
            index += 1;
        }
        let mut arrays: Vec<ArrayRef> = Vec::new();
        arrays.extend(cols.state.as_mut().map(|b| Arc::new(b.finish()) as ArrayRef));
        arrays.extend(cols.action.as_mut().map(|b| Arc::new(b.finish()) as ArrayRef));
        arrays.push(Arc::new(cols.timestamp.finish()));
        arrays.push(Arc::new(cols.frame_index.finish()));
        arrays.push(Arc::new(cols.episode_index.finish()));
        arrays.push(Arc::new(cols.index.finish()));
        arrays.push(Arc::new(cols.task_index.finish()));
        let batch = RecordBatch::try_new(data_schema.clone(), arrays).map_err(|e| parquet_err(&data_path, e))?;
        data.write(&batch).map_err(|e| parquet_err(&data_path, e))?;
        episodes.push((e, m.task.clone(), from, index));
        done.frames += ep.frames.len();
        progress(e + 1, files.len());
    }
    data.close().map_err(|e| parquet_err(&data_path, e))?;
    if let Some(enc) = video {
        enc.finish()?;
    }

    // meta/episodes: where each episode's rows and frames are
    let ep_path = tmp.join("meta/episodes/chunk-000/file-000.parquet");
    let mut ep_fields = vec![
        Field::new("episode_index", DataType::Int64, true),
        Field::new("tasks", DataType::List(Arc::new(Field::new("element", DataType::Utf8, true))), true),
        Field::new("length", DataType::Int64, true),
        Field::new("data/chunk_index", DataType::Int64, true),
        Field::new("data/file_index", DataType::Int64, true),
        Field::new("dataset_from_index", DataType::Int64, true),
        Field::new("dataset_to_index", DataType::Int64, true),
    ];
    if rgb {
        for (k, t) in [
            ("chunk_index", DataType::Int64),
            ("file_index", DataType::Int64),
            ("from_timestamp", DataType::Float64),
            ("to_timestamp", DataType::Float64),
        ] {
            ep_fields.push(Field::new(format!("videos/{CAMERA_KEY}/{k}"), t, true));
        }
    }
    ep_fields.push(Field::new("meta/episodes/chunk_index", DataType::Int64, true));
    ep_fields.push(Field::new("meta/episodes/file_index", DataType::Int64, true));
    let ep_schema = Arc::new(Schema::new(ep_fields));
    let int = |f: &dyn Fn(&(usize, String, usize, usize)) -> i64| -> ArrayRef {
        let mut b = Int64Builder::new();
        episodes.iter().for_each(|e| b.append_value(f(e)));
        Arc::new(b.finish())
    };
    let mut task_lists =
        ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new("element", DataType::Utf8, true)));
    for e in &episodes {
        task_lists.values().append_value(&e.1);
        task_lists.append(true);
    }
    let mut columns: Vec<ArrayRef> = vec![
        int(&|e| e.0 as i64),
        Arc::new(task_lists.finish()),
        int(&|e| (e.3 - e.2) as i64),
        int(&|_| 0),
        int(&|_| 0),
        int(&|e| e.2 as i64),
        int(&|e| e.3 as i64),
    ];
    if rgb {
        let time = |f: &dyn Fn(&(usize, String, usize, usize)) -> f64| -> ArrayRef {
            let mut b = Float64Builder::new();
            episodes.iter().for_each(|e| b.append_value(f(e)));
            Arc::new(b.finish())
        };
        columns.extend([int(&|_| 0), int(&|_| 0), time(&|e| e.2 as f64 / fps), time(&|e| e.3 as f64 / fps)]);
    }
    columns.extend([int(&|_| 0), int(&|_| 0)]);
    let mut w = writer(&ep_path, ep_schema.clone())?;
    w.write(&RecordBatch::try_new(ep_schema, columns).map_err(|e| parquet_err(&ep_path, e))?)
        .map_err(|e| parquet_err(&ep_path, e))?;
    w.close().map_err(|e| parquet_err(&ep_path, e))?;

    // meta/tasks.parquet: pandas' layout (the task string is the frame's index)
    let tasks_path = tmp.join("meta/tasks.parquet");
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "modar", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let tasks_schema = Arc::new(Schema::new_with_metadata(
        vec![Field::new("task_index", DataType::Int64, true), Field::new("__index_level_0__", DataType::Utf8, true)],
        [("pandas".to_string(), pandas.to_string())].into(),
    ));
    let mut ti = Int64Builder::new();
    let mut tn = StringBuilder::new();
    for (i, t) in tasks.iter().enumerate() {
        ti.append_value(i as i64);
        tn.append_value(t);
    }
    let mut w = writer(&tasks_path, tasks_schema.clone())?;
    let batch = RecordBatch::try_new(tasks_schema, vec![Arc::new(ti.finish()), Arc::new(tn.finish())])
        .map_err(|e| parquet_err(&tasks_path, e))?;
    w.write(&batch).map_err(|e| parquet_err(&tasks_path, e))?;
    w.close().map_err(|e| parquet_err(&tasks_path, e))?;

    // meta/info.json and meta/stats.json
    let names = json!(m0.joint_names);
    let mut features = serde_json::Map::new();
    if state {
        features.insert("observation.state".into(), json!({"dtype": "float32", "shape": [dims], "names": names}));
    }
    if rgb && let Some((h, w)) = size {
        features.insert(
            CAMERA_KEY.into(),
            json!({
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": codec.name(), "video.pix_fmt": "yuv420p",
                         "video.is_depth_map": false, "video.fps": fps, "video.channels": 3, "has_audio": false}
            }),
        );
    }
    if action {
        features.insert("action".into(), json!({"dtype": "float32", "shape": [dims], "names": names}));
    }
    features.insert("timestamp".into(), json!({"dtype": "float32", "shape": [1], "names": null}));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), json!({"dtype": "int64", "shape": [1], "names": null}));
    }
    done.features = features.keys().cloned().collect();
    let n = episodes.len();
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": index,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": if fps.fract() == 0.0 { json!(fps as u64) } else { json!(fps) },
        "splits": {"train": format!("0:{n}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": if rgb { json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") } else { Value::Null },
        "features": features,
    });
    let mut stats = serde_json::Map::new();
    if state {
        stats.insert("observation.state".into(), state_stats.stats());
    }
    if action {
        stats.insert("action".into(), action_stats.stats());
    }
    if rgb {
        stats.insert(CAMERA_KEY.into(), image_stats.stats());
    }
    for (k, mut c) in scalar_stats {
        stats.insert(k.into(), c.stats());
    }
    for (name, value) in [("info.json", info), ("stats.json", Value::Object(stats))] {
        let path = tmp.join("meta").join(name);
        let text = serde_json::to_string_pretty(&value).map_err(|e| bad(&path, e))?;
        std::fs::write(&path, text).map_err(|e| bad(&path, e))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| bad(out, format!("renaming {} into place: {e}", tmp.display())))?;
    done.episodes = n;
    done.tasks = tasks;
    Ok(done)
}
