//! Fuzzing the LeRobot importer (see `modar_tests::fuzz`): a dataset made by the real
//! library (tests/fixtures/lerobot, its camera removed so no FFmpeg runs per input) with one
//! of its files mutated: `meta/info.json`, the task table, the episode table or the frame
//! table (raw bytes, and for the Parquet files mutations confined to the footer, the
//! Thrift metadata that every read starts from). Each input is opened and imported in
//! full; every outcome must be an error or episodes, never a panic or an allocation over
//! the bound. `MODAR_FUZZ_SECONDS` per target (default 1 s); `scripts/fuzz` runs it longer.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use modar_lerobot::dataset::Dataset;
use modar_lerobot::import::{ImportOptions, import};
use modar_tests::fuzz::{BoundedAlloc, Rng, budget, mutate, run};

#[global_allocator]
static ALLOC: BoundedAlloc = BoundedAlloc(std::alloc::System);

const FILES: [&str; 4] = [
    "meta/info.json",
    "meta/tasks.parquet",
    "meta/episodes/chunk-000/file-000.parquet",
    "data/chunk-000/file-000.parquet",
];

const TOKENS: [&[u8]; 14] = [
    b"null",
    b"-1",
    b"1e308",
    b"18446744073709551616",
    b"[]",
    b"{}",
    b"\"\"",
    b"\"image\"",
    b"\"float64\"",
    b"\"v2.1\"",
    b"[0]",
    b"[65536, 65536, 3]",
    b"4294967295",
    b"PAR1",
];

/// The fixture without its camera: info.json lists no video feature.
fn seed_dataset(dir: &Path) {
    let src = Path::new(env!("MODAR_ROOT")).join("tests/fixtures/lerobot/v3.0-av1");
    for f in FILES {
        let to = dir.join(f);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(src.join(f), &to).unwrap();
    }
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join(FILES[0])).unwrap()).unwrap();
    let mut info = info;
    info["features"].as_object_mut().unwrap().remove("observation.images.top");
    info["video_path"] = serde_json::Value::Null;
    std::fs::write(dir.join(FILES[0]), serde_json::to_vec_pretty(&info).unwrap()).unwrap();
}

#[test]
fn fuzz_lerobot_import() {
    let root = std::env::temp_dir().join(format!("modar-fuzz-lerobot-{}", std::process::id()));
    let dataset = root.join("dataset");
    seed_dataset(&dataset);
    // the clean dataset imports: the seeds reach the whole importer
    let out = root.join("out");
    let ds = Dataset::open(&dataset).unwrap();
    let done = import(&ds, &out, &ImportOptions::default(), &mut |_, _, _| {}).unwrap();
    assert_eq!((done.files.len(), done.frames), (2, 24));
    let seeds: Vec<Vec<u8>> = FILES.iter().map(|f| std::fs::read(dataset.join(f)).unwrap()).collect();
    let which = std::cell::Cell::new(0usize);
    run(
        "lerobot-import",
        budget(1.0),
        5,
        |r: &mut Rng| {
            let k = r.below(FILES.len());
            which.set(k);
            let seed = &seeds[k];
            if k > 0 && r.chance(2) {
                // the footer: metadata length and Thrift bytes before the closing magic
                let keep = seed.len().saturating_sub(8 + r.below(400.min(seed.len())));
                let mut b = seed[..keep].to_vec();
                b.extend(mutate(r, &seed[keep..], &TOKENS, b""));
                b
            } else {
                let other = r.below(seeds.len());
                mutate(r, seed, &TOKENS, &seeds[other])
            }
        },
        |bytes| {
            let k = which.get();
            let path: PathBuf = dataset.join(FILES[k]);
            std::fs::write(&path, bytes).unwrap();
            if let Ok(ds) = Dataset::open(&dataset) {
                let _ = std::fs::remove_dir_all(&out);
                let _ = import(&ds, &out, &ImportOptions::default(), &mut |_, _, _| {});
            }
            std::fs::write(&path, &seeds[k]).unwrap();
        },
    );
    std::fs::remove_dir_all(&root).unwrap();
}

/// Inputs the fuzzer found, stored in tests/fixtures/fuzz: an info.json whose path template
/// asks for a 999999999-digit number (a panic in `format!`), and Parquet files on which the
/// parquet or arrow-ipc crate panicked (a malformed embedded Arrow schema, a negative
/// column-chunk offset, dictionary-encoded pages without their dictionary). In any of the
/// dataset's slots they now give an error naming the file, or (the task table whose only
/// damage is its embedded Arrow schema, which is no longer read) import.
#[test]
fn found_inputs_stay_fixed() {
    let root = std::env::temp_dir().join(format!("modar-fuzz-lerobot-found-{}", std::process::id()));
    let dataset = root.join("dataset");
    seed_dataset(&dataset);
    let fixtures = Path::new(env!("MODAR_ROOT")).join("tests/fixtures/fuzz");
    for name in [
        "lerobot-info-template-width.json",
        "lerobot-parquet-malformed-arrow-schema.parquet",
        "lerobot-parquet-negative-chunk-offset.parquet",
        "lerobot-parquet-dictionary-page-missing-a.parquet",
        "lerobot-parquet-dictionary-page-missing-b.parquet",
    ] {
        let bytes = std::fs::read(fixtures.join(name)).unwrap();
        let slots = if name.ends_with(".json") { &FILES[..1] } else { &FILES[1..] };
        for slot in slots {
            let path = dataset.join(slot);
            let good = std::fs::read(&path).unwrap();
            std::fs::write(&path, &bytes).unwrap();
            let outcome = modar_tests::fuzz::replay(&bytes, |_| {
                Dataset::open(&dataset)
                    .and_then(|ds| import(&ds, &root.join("out"), &ImportOptions::default(), &mut |_, _, _| {}))
            });
            if let Err(e) = outcome {
                let e = e.to_string();
                assert!(e.contains(slot.rsplit('/').next().unwrap()), "{name} as {slot}: {e}");
            } else {
                assert!(name.contains("arrow-schema") && slot.ends_with("tasks.parquet"), "{name} as {slot} imported");
            }
            std::fs::write(&path, good).unwrap();
        }
    }
    std::fs::remove_dir_all(&root).unwrap();
}
