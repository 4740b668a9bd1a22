//! Reading a saved `.rrd` back: which entities it holds and at which times.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use re_entity_db::StoreBundle;

/// Per entity path: the distinct times on `timeline` (recordings only, not blueprints).
pub fn times(rrd: &Path, timeline: &'static str) -> BTreeMap<String, BTreeSet<i64>> {
    let file = std::fs::File::open(rrd).unwrap();
    let source = re_log_channel::LogSource::File { path: rrd.to_path_buf() };
    let bundle = StoreBundle::from_rrd(std::io::BufReader::new(file), &source).unwrap();
    let mut out: BTreeMap<String, BTreeSet<i64>> = BTreeMap::new();
    let mut recordings = 0;
    for db in bundle.entity_dbs() {
        if format!("{:?}", db.store_kind()) != "Recording" {
            continue;
        }
        recordings += 1;
        let engine = db.storage_engine();
        for chunk in engine.store().iter_physical_chunks() {
            // Rerun escapes `+` when it prints paths (t\+8); compare unescaped.
            let entry = out.entry(chunk.entity_path().to_string().replace('\\', "")).or_default();
            if let Some(col) = chunk.timelines().get(&timeline.into()) {
                entry.extend(col.times_raw().iter().copied());
            }
        }
    }
    assert_eq!(recordings, 1, "one recording in {}", rrd.display());
    out
}
