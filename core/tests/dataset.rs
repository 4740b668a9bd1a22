//! A folder of episodes as training data: pools, their shares of a batch, determinism, prefetch.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::PathBuf;
use std::sync::Arc;

use common::{fast_alloc, write_folder};
use modar_core::Config;
use modar_core::data::{Dataset, Prefetcher};

fn folder(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("modar-dataset-{}-{name}", std::process::id()));
    write_folder(&dir, &Config::tiny().model, &[(20, true, "lift"), (30, true, "stack"), (25, false, "lift")]);
    dir
}

#[test]
fn pools_come_in_equal_halves_reproducibly() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let ds = Dataset::open(&folder("pools"), &cfg).unwrap();
    assert_eq!(ds.pool_sizes(), (50, 25));
    assert_eq!(ds.tasks(), ["lift", "stack"]);
    let idx = ds.step_indices(8, 7, 3);
    assert!(idx[..4].iter().all(|&(e, _)| ds.episodes()[e].labeled));
    assert!(idx[4..].iter().all(|&(e, _)| !ds.episodes()[e].labeled));
    assert_eq!(idx, ds.step_indices(8, 7, 3), "same seed and step, same windows");
    assert_ne!(idx, ds.step_indices(8, 8, 3), "another seed shuffles differently");
    // One epoch of the labeled pool (50 windows, 5 per step of batch 10) sees each once.
    let mut seen: Vec<(usize, usize)> = (0..10).flat_map(|s| ds.step_indices(10, 1, s)[..5].to_vec()).collect();
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 50);
    // An odd batch gives the labeled pool the extra sample; a labeled fraction moves the
    // split.
    let flags: Vec<bool> = ds.episodes().iter().map(|e| e.labeled).collect();
    let labeled = |idx: &[(usize, usize)]| idx.iter().filter(|&&(e, _)| flags[e]).count();
    assert_eq!(labeled(&ds.step_indices(5, 7, 3)), 3);
    let ds = ds.with_labeled_fraction(0.75);
    let idx = ds.step_indices(8, 7, 3);
    assert_eq!(labeled(&idx), 6);
    assert!(idx[..6].iter().all(|&(e, _)| flags[e]) && !flags[idx[7].0]);
    assert_eq!(labeled(&ds.with_labeled_fraction(1.0).step_indices(8, 7, 3)), 8);
}

#[test]
fn the_prefetcher_delivers_collated_batches() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let ds = Arc::new(Dataset::open(&folder("prefetch"), &cfg).unwrap());
    let direct = ds.batch(4, 2, 0, &candle_core::Device::Cpu).unwrap();
    let pre = Prefetcher::spawn(ds, 4, 2, 0, 2);
    let b = pre.next_batch().unwrap();
    assert_eq!(b.labeled.to_vec1::<f32>().unwrap(), vec![1.0, 1.0, 0.0, 0.0]);
    assert_eq!(b.obs.has_proprio.to_vec1::<f32>().unwrap(), vec![1.0, 1.0, 0.0, 0.0]);
    let d = (b.actions - direct.actions).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(d, 0.0, "prefetched step 0 is the same batch as step 0 built directly");
    let _ = pre.next_batch().unwrap();
}

#[test]
fn a_broken_file_in_the_folder_is_named() {
    fast_alloc();
    let dir = folder("broken");
    std::fs::write(dir.join("ep9.mcap"), b"garbage").unwrap();
    let e = Dataset::open(&dir, &Config::tiny().model).unwrap_err().to_string();
    assert!(e.contains("ep9.mcap"), "{e}");
}
