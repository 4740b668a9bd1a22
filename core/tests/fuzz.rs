//! Fuzzing the core's readers of outside bytes (see `modar_tests::fuzz`): episode files
//! (raw bytes, and records re-encoded into valid MCAP around mutated payloads and
//! metadata), checkpoints (raw bytes, and a mutated safetensors header with its length
//! kept consistent; loaded into a model), TOML configs and DINOv2 weights. Each target
//! runs `MODAR_FUZZ_SECONDS` (default 1 s: a smoke run in the test suite); `scripts/fuzz`
//! runs them for minutes.
#![allow(clippy::unwrap_used)]

#[path = "support/data.rs"]
mod common;

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use candle_core::Device;
use modar_core::Config;
use modar_core::checkpoint::{Checkpoint, WeightSet};
use modar_core::data::episode::{EpisodeWriter, parse_episode_bytes};
use modar_core::dino::Dinov2;
use modar_core::train::Trainer;
use modar_tests::fuzz::{BoundedAlloc, Rng, budget, mutate, replay, run};

#[global_allocator]
static ALLOC: BoundedAlloc = BoundedAlloc(std::alloc::System);

const JSON_TOKENS: [&[u8]; 14] = [
    b"null",
    b"-1",
    b"1e308",
    b"18446744073709551616",
    b"[]",
    b"{}",
    b"\"\"",
    b"true",
    b"0",
    b"[1,2,3]",
    b"\"F16\"",
    b"\"BF16\"",
    b"\"I64\"",
    b"4294967295",
];

/// A small episode file as the writer makes it (`frames` frames, labeled or not).
fn episode_bytes(frames: usize, labeled: bool) -> Vec<u8> {
    let cfg = common::micro();
    let dir = std::env::temp_dir().join(format!("modar-fuzz-core-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ep = common::episode(frames, labeled, &cfg.model);
    let path = dir.join(format!("seed-{frames}-{labeled}.mcap"));
    let mut w = EpisodeWriter::create(&path, &ep.meta).unwrap();
    for f in &ep.frames {
        w.write_frame(f).unwrap();
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    bytes
}

#[test]
fn fuzz_episode_bytes() {
    let seeds = [episode_bytes(3, true), episode_bytes(2, false)];
    let path = Path::new("fuzzed.mcap");
    run(
        "episode-bytes",
        budget(1.0),
        1,
        |r| {
            let s = &seeds[r.below(seeds.len())];
            mutate(r, s, &JSON_TOKENS, &seeds[0])
        },
        |b| {
            let _ = parse_episode_bytes(path, b);
        },
    );
}

/// What the fuzzer found, kept: each input read again under the allocation bound.
#[test]
fn found_inputs_stay_fixed() {
    let fixtures = Path::new(env!("MODAR_ROOT")).join("tests/fixtures/fuzz");
    // a chunk whose CRC was zeroed holding a schema record whose name claims 1.9 GB
    let file = fixtures.join("episode-chunk-schema-name-claims-1.9GB.mcap");
    let bytes = std::fs::read(&file).unwrap();
    let e = replay(&bytes, |b| parse_episode_bytes(&file, b)).unwrap_err().to_string();
    assert!(e.contains("claims") && e.contains(&file.display().to_string()), "{e}");
    // a chunk index whose map of 10-byte entries is 47 bytes long: the library read five
    // entries, and the next field's length from the wrong bytes (24 MB)
    let file = fixtures.join("episode-chunk-index-map-of-47-bytes.mcap");
    let bytes = std::fs::read(&file).unwrap();
    let e = replay(&bytes, |b| parse_episode_bytes(&file, b)).unwrap_err().to_string();
    assert!(e.contains("47 bytes of 10-byte entries") && e.contains("record 0x08"), "{e}");
    // the episode metadata's name claiming 1.8 GB (the first finding, remade from a seed)
    let mut bytes = episode_bytes(2, true);
    let mut at = 8; // past the magic: opcode, u64 length, body
    while bytes[at] != 0x0C {
        at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
    }
    bytes[at + 9..at + 13].copy_from_slice(&0x6F6A_0000u32.to_le_bytes());
    let e = replay(&bytes, |b| parse_episode_bytes(Path::new("meta.mcap"), b)).unwrap_err().to_string();
    assert!(e.contains("claims") && e.contains("meta.mcap"), "{e}");
    // DINOv2 weights with a tensor renamed into layer 10^11 (the check once listed that
    // many expected layers' tensors): refused, naming the gap, under the bound
    let dir = Path::new(env!("MODAR_ROOT")).join("tests/fixtures/dino/small");
    let st = std::fs::read(dir.join("model.safetensors")).unwrap();
    let n = u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&st[8..8 + n]).unwrap();
    let renamed = header.replacen("encoder.layer.0.norm1.weight", "encoder.layer.99999999999.norm1.weight", 1);
    assert_ne!(renamed, header, "the fixture names its first layer's norm");
    let mut bytes = (renamed.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(renamed.as_bytes());
    bytes.extend_from_slice(&st[8 + n..]);
    let path = Path::new("renamed/model.safetensors");
    let e = replay(&bytes, |b| Dinov2::from_bytes(b, None, path, &Device::Cpu)).unwrap_err().to_string();
    assert!(e.contains("`encoder.layer.2`") && e.contains("renamed/model.safetensors"), "{e}");
}

/// An episode's records, decoded: the metadata records and the messages (topic, schema
/// name and data, sequence, log time, payload).
struct Records {
    metadata: Vec<(String, BTreeMap<String, String>)>,
    messages: Vec<mcap::Message<'static>>,
}

fn records(bytes: Vec<u8>) -> Records {
    // the seeds live as long as the test (messages borrow their bytes)
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    let mut metadata = Vec::new();
    for r in mcap::read::LinearReader::new(bytes).unwrap() {
        if let mcap::records::Record::Metadata(m) = r.unwrap() {
            metadata.push((m.name, m.metadata));
        }
    }
    let messages = mcap::MessageStream::new(bytes).unwrap().map(|m| m.unwrap()).collect();
    Records { metadata, messages }
}

/// The records written again as a valid MCAP file (chunk CRCs right), uncompressed or
/// zstd, so a mutation inside a payload or the metadata reaches the episode parser.
fn encode(rec: &Records, zstd: bool) -> Vec<u8> {
    let opts = mcap::WriteOptions::new().compression(zstd.then_some(mcap::Compression::Zstd)).profile("modar");
    let mut w = opts.create(Cursor::new(Vec::new())).unwrap();
    for (name, md) in &rec.metadata {
        w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: md.clone() }).unwrap();
    }
    for m in &rec.messages {
        w.write(m).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

#[test]
fn fuzz_episode_records() {
    let seeds = [records(episode_bytes(3, true)), records(episode_bytes(2, false))];
    let path = Path::new("fuzzed.mcap");
    run(
        "episode-records",
        budget(1.0),
        2,
        |r| {
            let s = &seeds[r.below(seeds.len())];
            let mut rec = Records { metadata: s.metadata.clone(), messages: s.messages.clone() };
            for _ in 0..1 + r.below(2) {
                match r.below(6) {
                    // the episode metadata's JSON
                    0 | 1 if !rec.metadata.is_empty() => {
                        let i = r.below(rec.metadata.len());
                        for v in rec.metadata[i].1.values_mut() {
                            let m = mutate(r, v.as_bytes(), &JSON_TOKENS, b"");
                            *v = String::from_utf8_lossy(&m).into_owned();
                        }
                    }
                    // one message's protobuf payload
                    2 | 3 if !rec.messages.is_empty() => {
                        let i = r.below(rec.messages.len());
                        let m = mutate(r, &rec.messages[i].data, &[], b"");
                        rec.messages[i].data = Cow::Owned(m);
                    }
                    // a message dropped, duplicated, or renumbered
                    4 if !rec.messages.is_empty() => {
                        let i = r.below(rec.messages.len());
                        if r.chance(2) {
                            rec.messages.remove(i);
                        } else {
                            let m = rec.messages[i].clone();
                            rec.messages.insert(r.below(rec.messages.len()), m);
                        }
                    }
                    _ if !rec.messages.is_empty() => {
                        let i = r.below(rec.messages.len());
                        rec.messages[i].sequence = r.next_u64() as u32 % 8;
                    }
                    _ => {}
                }
            }
            encode(&rec, r.chance(4))
        },
        |b| {
            let _ = parse_episode_bytes(path, b);
        },
    );
}

/// A micro model's training checkpoint (weights, EMA, AdamW moments), as bytes.
fn checkpoint_bytes() -> Vec<u8> {
    let cfg = common::micro();
    let trainer = Trainer::new(&cfg, None, vec!["lift".into(), "place_in_bin".into()], &Device::Cpu).unwrap();
    trainer.checkpoint().unwrap().to_bytes().unwrap()
}

/// The safetensors header (8-byte length, JSON) mutated as text, the length prefix then
/// fixed to match half the time (so the JSON parser and the checks after it are reached).
fn mutate_header(r: &mut Rng, bytes: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = &bytes[8..8 + n];
    let new = mutate(r, header, &JSON_TOKENS, b"");
    let len = if r.chance(2) { new.len() as u64 } else { n as u64 };
    let mut out = len.to_le_bytes().to_vec();
    out.extend_from_slice(&new);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

#[test]
fn fuzz_checkpoints() {
    let seed = checkpoint_bytes();
    let path = Path::new("fuzzed.safetensors");
    run(
        "checkpoint",
        budget(1.0),
        3,
        |r| if r.chance(2) { mutate_header(r, &seed) } else { mutate(r, &seed, &JSON_TOKENS, b"") },
        |b| {
            if let Ok(c) = Checkpoint::from_bytes(b, path) {
                let _ = c.model(WeightSet::Ema, path, &Device::Cpu);
            }
        },
    );
}

#[test]
fn fuzz_configs() {
    let root = Path::new(env!("MODAR_ROOT"));
    let mut seeds: Vec<Vec<u8>> = std::fs::read_dir(root.join("configs"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "toml"))
        .map(|e| std::fs::read(e.path()).unwrap())
        .collect();
    seeds.push(b"preset = \"paper\"\n".to_vec());
    seeds.push(toml::to_string(&common::micro()).unwrap().into_bytes());
    let dict: [&[u8]; 16] = [
        b"preset = \"tiny\"\n",
        b"[model]\n",
        b"[train]\n",
        b"[objective]\n",
        b"[sampling]\n",
        b"= 0\n",
        b"= -1\n",
        b"= 1e308\n",
        b"= nan\n",
        b"= inf\n",
        b"= 18446744073709551615\n",
        b"= []\n",
        b"= \"\"\n",
        b"width = 0\n",
        b"future_times = [0, 0]\n",
        b"observation = [\"tracks\"]\n",
    ];
    run(
        "config",
        budget(1.0),
        4,
        |r| {
            let s = &seeds[r.below(seeds.len())];
            let o = &seeds[r.below(seeds.len())];
            mutate(r, s, &dict, o)
        },
        |b| {
            if let Ok(text) = std::str::from_utf8(b) {
                let _ = Config::from_toml_str(text);
            }
        },
    );
}

#[test]
fn fuzz_dino_weights() {
    let dir = Path::new(env!("MODAR_ROOT")).join("tests/fixtures/dino");
    let seeds: Vec<Vec<u8>> =
        ["small", "small-reg4"].iter().map(|v| std::fs::read(dir.join(v).join("model.safetensors")).unwrap()).collect();
    let configs: Vec<serde_json::Value> = ["small", "small-reg4"]
        .iter()
        .map(|v| serde_json::from_str(&std::fs::read_to_string(dir.join(v).join("config.json")).unwrap()).unwrap())
        .collect();
    let path = Path::new("fuzzed/model.safetensors");
    run(
        "dino-weights",
        budget(1.0),
        5,
        |r| {
            let i = r.below(seeds.len());
            // the first byte picks the config.json beside it (none, or either fixture's)
            let mut out = vec![r.below(3) as u8];
            out.extend(if r.chance(2) { mutate_header(r, &seeds[i]) } else { mutate(r, &seeds[i], &JSON_TOKENS, b"") });
            out
        },
        |b| {
            let config = b.first().and_then(|c| configs.get(*c as usize));
            let _ = Dinov2::from_bytes(&b[1..], config, path, &Device::Cpu);
        },
    );
}
