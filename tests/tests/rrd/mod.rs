//! Reading a saved `.rrd` back: which entities it holds and at which times.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use re_entity_db::StoreBundle;

/// Calls `f` with every physical chunk of the file's one recording (not its blueprint)
/// and the chunk's entity path, unescaped (Rerun prints `t+8` as `t\+8`).
fn each_chunk(rrd: &Path, mut f: impl FnMut(&str, &rerun::log::Chunk)) {
    let file = std::fs::File::open(rrd).unwrap();
    let source = re_log_channel::LogSource::File { path: rrd.to_path_buf() };
    let bundle = StoreBundle::from_rrd(std::io::BufReader::new(file), &source).unwrap();
    let mut recordings = 0;
    for db in bundle.entity_dbs() {
        if format!("{:?}", db.store_kind()) != "Recording" {
            continue;
        }
        recordings += 1;
        let engine = db.storage_engine();
        for chunk in engine.store().iter_physical_chunks() {
            f(&chunk.entity_path().to_string().replace('\\', ""), chunk);
        }
    }
    assert_eq!(recordings, 1, "one recording in {}", rrd.display());
}

/// Per entity path: the distinct times on `timeline` (recordings only, not blueprints).
pub fn times(rrd: &Path, timeline: &'static str) -> BTreeMap<String, BTreeSet<i64>> {
    let mut out: BTreeMap<String, BTreeSet<i64>> = BTreeMap::new();
    each_chunk(rrd, |path, chunk| {
        let entry = out.entry(path.to_string()).or_default();
        if let Some(col) = chunk.timelines().get(&timeline.into()) {
            entry.extend(col.times_raw().iter().copied());
        }
    });
    out
}

/// Every value `entity` logged of a tensor-data `component` (a Tensor's data, a bar
/// chart's values), in time order on `timeline`: (time, shape, values as f64).
#[allow(dead_code)] // not every test crate that includes this module reads values
pub fn tensors(
    rrd: &Path,
    entity: &str,
    component: rerun::ComponentIdentifier,
    timeline: &'static str,
) -> Vec<(i64, Vec<u64>, Vec<f64>)> {
    use rerun::datatypes::TensorBuffer;
    let mut out = Vec::new();
    each_chunk(rrd, |path, chunk| {
        if path != entity {
            return;
        }
        let rows = chunk.iter_component::<rerun::components::TensorData>(component);
        for ((time, _), row) in chunk.iter_component_indices(timeline.into(), component).zip(rows) {
            for t in row.iter() {
                let values: Vec<f64> = match &t.0.buffer {
                    TensorBuffer::F32(b) => b.iter().map(|v| *v as f64).collect(),
                    TensorBuffer::F64(b) => b.iter().copied().collect(),
                    other => panic!("{entity}: unexpected tensor buffer {:?}", other.dtype()),
                };
                out.push((time.as_i64(), t.0.shape.to_vec(), values));
            }
        }
    });
    out.sort_by_key(|t| t.0);
    out
}
