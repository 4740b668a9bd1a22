//! A LeRobot dataset's metadata: `meta/info.json`, the task strings and the per-episode
//! table, for the layouts v2.0, v2.1 (one data file and one video per episode) and v3.0
//! (many episodes per file, each at a row range and a video time offset).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::table::{self, Table};
use crate::{Result, bad};

/// The layouts this crate reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// v2.0 and v2.1: `episode_{index}.parquet` / `.mp4` per episode, `meta/*.jsonl`.
    V2,
    /// v3.0: `file-{index}.parquet` / `.mp4` holding many episodes, `meta/episodes/*.parquet`.
    V3,
}

/// `meta/info.json` (the fields the importer uses; others are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub fps: f64,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: u64,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

fn default_chunks_size() -> u64 {
    1000
}

/// One entry of `features`.
#[derive(Debug, Clone, Deserialize)]
pub struct Feature {
    /// `float32`, `int64`, `video`, `image`, `string`, ...
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Option<serde_json::Value>,
    #[serde(default)]
    pub info: Option<serde_json::Value>,
}

impl Feature {
    /// Values per row (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A camera: frames in MP4 files (`video`) or PNGs in the table (`image`).
    pub fn is_camera(&self) -> bool {
        matches!(self.dtype.as_str(), "video" | "image")
    }

    /// Per-value names: a list, or v2's `{"motors": [...]}`; None when absent or when
    /// their count is not the feature's length.
    pub fn value_names(&self) -> Option<Vec<String>> {
        let list = match self.names.as_ref()? {
            serde_json::Value::Array(a) => a.clone(),
            serde_json::Value::Object(o) if o.len() == 1 => o.values().next()?.as_array()?.clone(),
            _ => return None,
        };
        let names: Vec<String> = list.iter().map(|v| v.as_str().map(str::to_string)).collect::<Option<_>>()?;
        (names.len() == self.len()).then_some(names)
    }

    /// Image `(height, width, channels)` from the shape, read in the order `names` gives
    /// (LeRobot writes `[height, width, channels]`; some v2 datasets `[channels, height,
    /// width]`).
    pub fn image_shape(&self) -> Option<(usize, usize, usize)> {
        let names: Option<Vec<String>> = self
            .names
            .as_ref()
            .and_then(|n| n.as_array())
            .map(|a| a.iter().filter_map(|v| v.as_str().map(str::to_string)).collect());
        match (&self.shape[..], names.as_deref()) {
            ([c, h, w], Some([a, _, _])) if a == "channels" || a == "channel" => Some((*h, *w, *c)),
            ([h, w, c], _) => Some((*h, *w, *c)),
            ([h, w], _) => Some((*h, *w, 1)),
            _ => None,
        }
    }

    /// LeRobot's flag for a depth camera (`info["video.is_depth_map"]`).
    pub fn is_depth_map(&self) -> bool {
        self.info.as_ref().and_then(|i| i.get("video.is_depth_map")).and_then(|v| v.as_bool()).unwrap_or(false)
    }
}

/// Where an episode's frames are.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInfo {
    pub index: u64,
    pub length: usize,
    pub tasks: Vec<String>,
    /// The Parquet file holding its rows.
    pub data_file: PathBuf,
    /// Per video key: the MP4 and the time of the episode's first frame in it.
    pub videos: BTreeMap<String, (PathBuf, f64)>,
}

/// An opened dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: Info,
    pub layout: Layout,
    /// `task_index` -> task string.
    pub tasks: BTreeMap<i64, String>,
    /// In the order of their files and rows.
    pub episodes: Vec<EpisodeInfo>,
}

/// Formats a LeRobot path template (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`)
/// with integer and string values; an unknown placeholder is an error.
pub(crate) fn format_template(template: &str, ints: &[(&str, u64)], strs: &[(&str, &str)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').ok_or_else(|| format!("`{template}`: an unclosed `{{`"))? + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some(&(_, v)) = ints.iter().find(|(n, _)| *n == name) {
            let width: usize = spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
            if !spec.is_empty() && !spec.ends_with('d') || width > 32 {
                return Err(format!(
                    "`{template}`: format `{spec}` of `{name}` is not an integer format of up to 32 digits"
                ));
            }
            out.push_str(&format!("{v:0width$}"));
        } else if let Some(&(_, v)) = strs.iter().find(|(n, _)| *n == name) {
            out.push_str(v);
        } else {
            return Err(format!("`{template}`: unknown placeholder `{name}`"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// A relative path from the dataset's templates, refused when it leaves the folder.
fn inside(root: &Path, rel: &str, what: &Path) -> Result<PathBuf> {
    let p = Path::new(rel);
    if p.is_absolute() || p.components().any(|c| matches!(c, std::path::Component::ParentDir)) {
        return Err(bad(what, format!("path `{rel}` points outside the dataset")));
    }
    Ok(root.join(p))
}

impl Dataset {
    /// Reads `root/meta`: info.json, the tasks and the episodes.
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(bad(root, "not a folder (a LeRobot dataset is a folder with meta/info.json)"));
        }
        let info_path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&info_path)
            .map_err(|e| bad(&info_path, format!("{e} (a LeRobot dataset has meta/info.json)")))?;
        let info: Info = serde_json::from_str(&text).map_err(|e| bad(&info_path, e))?;
        let layout = match info.codebase_version.as_str() {
            "v2.0" | "v2.1" => Layout::V2,
            "v3.0" => Layout::V3,
            v => {
                return Err(bad(
                    &info_path,
                    format!(
                        "codebase_version `{v}`: this importer reads v2.0, v2.1 and v3.0 (LeRobot's converters upgrade older datasets)"
                    ),
                ));
            }
        };
        if !(info.fps.is_finite() && info.fps > 0.0) {
            return Err(bad(&info_path, format!("fps {} is not a positive rate", info.fps)));
        }
        if info.chunks_size == 0 {
            return Err(bad(&info_path, "chunks_size is 0"));
        }
        for (key, f) in &info.features {
            if f.shape.is_empty() || f.shape.iter().any(|&d| d == 0 || d > 1 << 16) || f.len() > 1 << 26 {
                return Err(bad(&info_path, format!("feature `{key}` has shape {:?}", f.shape)));
            }
            if f.is_camera() && f.image_shape().is_none() {
                return Err(bad(
                    &info_path,
                    format!("camera `{key}` has shape {:?}, not [height, width, channels]", f.shape),
                ));
            }
        }
        let (tasks, episodes) = match layout {
            Layout::V2 => (read_tasks_jsonl(root)?, read_episodes_jsonl(root, &info)?),
            Layout::V3 => (read_tasks_parquet(root)?, read_episodes_parquet(root, &info)?),
        };
        Ok(Self { root: root.to_path_buf(), info, layout, tasks, episodes })
    }

    /// The dataset's cameras (video and image features), sorted by key.
    pub fn cameras(&self) -> Vec<&str> {
        self.info.features.iter().filter(|(_, f)| f.is_camera()).map(|(k, _)| k.as_str()).collect()
    }

    pub fn feature(&self, key: &str) -> Option<&Feature> {
        self.info.features.get(key)
    }

    /// `lerobot v3.0` etc.
    pub fn format_name(&self) -> String {
        format!("lerobot {}", self.info.codebase_version)
    }

    pub fn info_path(&self) -> PathBuf {
        self.root.join("meta/info.json")
    }
}

fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| bad(path, format!("line {}: {e}", i + 1))))
        .collect()
}

fn json_u64(v: &serde_json::Value, key: &str, path: &Path, line: usize) -> Result<u64> {
    v.get(key)
        .and_then(|x| x.as_u64())
        .ok_or_else(|| bad(path, format!("line {line}: no non-negative integer `{key}`")))
}

fn read_tasks_jsonl(root: &Path) -> Result<BTreeMap<i64, String>> {
    let path = root.join("meta/tasks.jsonl");
    let mut tasks = BTreeMap::new();
    for (i, v) in read_jsonl(&path)?.iter().enumerate() {
        let index = json_u64(v, "task_index", &path, i + 1)?;
        let task = v
            .get("task")
            .and_then(|t| t.as_str())
            .ok_or_else(|| bad(&path, format!("line {}: no string `task`", i + 1)))?;
        tasks.insert(index as i64, task.to_string());
    }
    Ok(tasks)
}

fn read_episodes_jsonl(root: &Path, info: &Info) -> Result<Vec<EpisodeInfo>> {
    let path = root.join("meta/episodes.jsonl");
    let videos: Vec<&str> = info.features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.as_str()).collect();
    let mut out = Vec::new();
    for (i, v) in read_jsonl(&path)?.iter().enumerate() {
        let index = json_u64(v, "episode_index", &path, i + 1)?;
        let length = json_u64(v, "length", &path, i + 1)? as usize;
        let tasks = v
            .get("tasks")
            .and_then(|t| t.as_array())
            .map(|a| a.iter().filter_map(|s| s.as_str().map(str::to_string)).collect())
            .unwrap_or_default();
        let chunk = index / info.chunks_size;
        let ints = [("episode_chunk", chunk), ("chunk_index", chunk), ("episode_index", index)];
        let rel = format_template(&info.data_path, &ints, &[]).map_err(|e| bad(&root.join("meta/info.json"), e))?;
        let data_file = inside(root, &rel, &root.join("meta/info.json"))?;
        let mut video_files = BTreeMap::new();
        for key in &videos {
            let template = info
                .video_path
                .as_deref()
                .ok_or_else(|| bad(&root.join("meta/info.json"), format!("video feature `{key}` but no video_path")))?;
            let rel = format_template(template, &ints, &[("video_key", key)])
                .map_err(|e| bad(&root.join("meta/info.json"), e))?;
            video_files.insert(key.to_string(), (inside(root, &rel, &root.join("meta/info.json"))?, 0.0));
        }
        out.push(EpisodeInfo { index, length, tasks, data_file, videos: video_files });
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

fn read_tasks_parquet(root: &Path) -> Result<BTreeMap<i64, String>> {
    let path = root.join("meta/tasks.parquet");
    let mut tasks = BTreeMap::new();
    for batch in Table::read_all(&path, None)? {
        let index = table::i64s(table::column(&batch, "task_index", &path)?, "task_index", &path)?;
        // pandas keeps the task string as the frame's index
        let name = ["task", "__index_level_0__"]
            .into_iter()
            .find(|n| batch.column_by_name(n).is_some())
            .ok_or_else(|| bad(&path, "no task column (`task` or pandas' `__index_level_0__`)"))?;
        let names = table::strings(table::column(&batch, name, &path)?, name, &path)?;
        tasks.extend(index.into_iter().zip(names));
    }
    Ok(tasks)
}

/// Files with extension `ext` under `dir`, recursively, sorted.
pub(crate) fn files_under(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(|e| bad(&d, e))? {
            let p = entry.map_err(|e| bad(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == ext) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn read_episodes_parquet(root: &Path, info: &Info) -> Result<Vec<EpisodeInfo>> {
    let dir = root.join("meta/episodes");
    let files = files_under(&dir, "parquet")?;
    if files.is_empty() {
        return Err(bad(&dir, "no episode tables (meta/episodes/chunk-*/file-*.parquet)"));
    }
    let info_path = root.join("meta/info.json");
    let videos: Vec<&str> = info.features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.as_str()).collect();
    let mut columns: Vec<String> =
        ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"].map(String::from).to_vec();
    for key in &videos {
        for c in ["chunk_index", "file_index", "from_timestamp"] {
            columns.push(format!("videos/{key}/{c}"));
        }
    }
    let names: Vec<&str> = columns.iter().map(String::as_str).collect();
    let mut out = Vec::new();
    for path in &files {
        for batch in Table::read_all(path, Some(&names))? {
            let int = |name: &str| -> Result<Vec<i64>> { table::i64s(table::column(&batch, name, path)?, name, path) };
            let index = int("episode_index")?;
            let length = int("length")?;
            let (chunk, file) = (int("data/chunk_index")?, int("data/file_index")?);
            let tasks = table::string_lists(table::column(&batch, "tasks", path)?, "tasks", path)?;
            let mut per_video = Vec::new();
            for key in &videos {
                let c = int(&format!("videos/{key}/chunk_index"))?;
                let f = int(&format!("videos/{key}/file_index"))?;
                let name = format!("videos/{key}/from_timestamp");
                let t = table::f64s(table::column(&batch, &name, path)?, &name, path)?;
                per_video.push((key, c, f, t));
            }
            for row in 0..batch.num_rows() {
                let nonneg = |v: i64, what: &str| -> Result<u64> {
                    u64::try_from(v).map_err(|_| bad(path, format!("episode row {row}: {what} is {v}")))
                };
                let ints = [
                    ("chunk_index", nonneg(chunk[row], "data/chunk_index")?),
                    ("file_index", nonneg(file[row], "data/file_index")?),
                ];
                let rel = format_template(&info.data_path, &ints, &[]).map_err(|e| bad(&info_path, e))?;
                let mut video_files = BTreeMap::new();
                for (key, c, f, t) in &per_video {
                    let template = info
                        .video_path
                        .as_deref()
                        .ok_or_else(|| bad(&info_path, format!("video feature `{key}` but no video_path")))?;
                    let ints = [
                        ("chunk_index", nonneg(c[row], "video chunk_index")?),
                        ("file_index", nonneg(f[row], "video file_index")?),
                    ];
                    let rel =
                        format_template(template, &ints, &[("video_key", key)]).map_err(|e| bad(&info_path, e))?;
                    if !(t[row].is_finite() && t[row] >= 0.0) {
                        return Err(bad(path, format!("episode row {row}: videos/{key}/from_timestamp is {}", t[row])));
                    }
                    video_files.insert(key.to_string(), (inside(root, &rel, &info_path)?, t[row]));
                }
                out.push(EpisodeInfo {
                    index: nonneg(index[row], "episode_index")?,
                    length: nonneg(length[row], "length")? as usize,
                    tasks: tasks[row].clone(),
                    data_file: inside(root, &rel, &info_path)?,
                    videos: video_files,
                });
            }
        }
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_format_like_python() {
        let t = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
        assert_eq!(
            format_template(t, &[("chunk_index", 2), ("file_index", 17)], &[]).unwrap(),
            "data/chunk-002/file-017.parquet"
        );
        let v = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";
        assert_eq!(
            format_template(
                v,
                &[("episode_chunk", 0), ("episode_index", 42)],
                &[("video_key", "observation.images.top")]
            )
            .unwrap(),
            "videos/chunk-000/observation.images.top/episode_000042.mp4"
        );
        assert!(format_template("{nope}", &[], &[]).unwrap_err().contains("nope"));
        // found by fuzzing: a width past what `format!` takes
        assert!(format_template("{file_index:0999999999d}", &[("file_index", 1)], &[]).is_err());
        assert!(format_template("a{b", &[], &[]).unwrap_err().contains("unclosed"));
        assert!(inside(Path::new("/d"), "../etc/passwd", Path::new("info.json")).is_err());
    }
}
