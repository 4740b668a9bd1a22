//! Round trips and bad input for the episode format.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::{TensorMsg, f32_bytes};
use super::*;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("modar-episode-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!("{name}.mcap"))
}

fn meta(labeled: bool) -> EpisodeMeta {
    EpisodeMeta {
        format_version: FORMAT_VERSION,
        task: "lift_block".into(),
        labeled,
        joint_names: (0..14).map(|i| format!("j{i}")).collect(),
        control_rate_hz: 20.0,
        camera: Some(CameraInfo {
            width: 8,
            height: 6,
            fx: 10.0,
            fy: 10.0,
            cx: 4.0,
            cy: 3.0,
            world_from_camera: [1.0, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0],
        }),
        has_rgb: true,
        has_depth: labeled,
        has_proprio: labeled,
        dino_shape: Some([4, 2, 3]),
        track_grids: vec![[2, 3], [1, 1]],
        track_offsets: vec![8, 16],
        units: BTreeMap::from([(TOPIC_DEPTH.to_string(), "m".to_string())]),
        rollout: None,
        takeover: None,
        source: None,
    }
}

fn frame(m: &EpisodeMeta, i: usize) -> Frame {
    let f = |n: usize, k: f32| -> Vec<f32> { (0..n).map(|j| (j as f32 * 0.37 + i as f32 * k).sin() * 1e3).collect() };
    Frame {
        rgb: m.has_rgb.then(|| (0..6 * 8 * 3).map(|j| ((j * 7 + i * 13) % 256) as u8).collect()),
        depth: m.has_depth.then(|| f(48, 0.1)),
        proprio: m.has_proprio.then(|| f(14, 0.2)),
        action: m.labeled.then(|| f(14, 0.3)),
        dino: m.dino_shape.map(|s| f(s.iter().product(), 0.4)),
        tracks: m.track_grids.iter().map(|g| f(2 * g[0] * g[1] * 3, 0.5)).collect(),
        plan: None,
    }
}

fn write(path: &Path, m: &EpisodeMeta, n: usize) -> Episode {
    let mut w = EpisodeWriter::create(path, m).unwrap();
    let frames: Vec<Frame> = (0..n).map(|i| frame(m, i)).collect();
    for f in &frames {
        w.write_frame(f).unwrap();
    }
    assert_eq!(w.finish().unwrap(), path);
    Episode { meta: m.clone(), frames }
}

fn bits(v: &Option<Vec<f32>>) -> Option<Vec<u32>> {
    v.as_ref().map(|v| v.iter().map(|x| x.to_bits()).collect())
}

#[test]
fn every_modality_round_trips_bit_exact() {
    for labeled in [true, false] {
        let path = tmp(&format!("roundtrip-{labeled}"));
        let written = write(&path, &meta(labeled), 5);
        assert!(!path.with_extension("mcap.partial").exists());
        let read = read_episode(&path).unwrap();
        assert_eq!(read.meta, written.meta);
        assert_eq!(read.frames.len(), 5);
        for (a, b) in read.frames.iter().zip(&written.frames) {
            assert_eq!(a.rgb, b.rgb);
            for (x, y) in [(&a.depth, &b.depth), (&a.proprio, &b.proprio), (&a.action, &b.action), (&a.dino, &b.dino)] {
                assert_eq!(bits(x), bits(y));
            }
            assert_eq!(a.tracks.len(), b.tracks.len());
            for (x, y) in a.tracks.iter().zip(&b.tracks) {
                assert_eq!(bits(&Some(x.clone())), bits(&Some(y.clone())));
            }
        }
    }
}

#[test]
fn a_rollout_keeps_its_policy_chunks_on_the_frames_that_replanned() {
    let mut m = meta(true);
    m.rollout = Some(RolloutMeta {
        policy: "ckpt.safetensors (modar)".into(),
        seed: 1_000_003,
        success: false,
        closest_m: 0.042,
        replan_every: 3,
    });
    let path = tmp("rollout");
    let mut w = EpisodeWriter::create(&path, &m).unwrap();
    let plan = |i: usize| (0..16 * 14).map(|k| (k + 1000 * i) as f32 * 0.5).collect::<Vec<f32>>();
    for i in 0..7 {
        let mut f = frame(&m, i);
        f.plan = (i % 3 == 0).then(|| plan(i));
        w.write_frame(&f).unwrap();
    }
    w.finish().unwrap();
    let read = read_episode(&path).unwrap();
    assert_eq!(read.meta.rollout, m.rollout);
    let with_plan: Vec<usize> = (0..7).filter(|&i| read.frames[i].plan.is_some()).collect();
    assert_eq!(with_plan, vec![0, 3, 6]);
    assert_eq!(bits(&read.frames[3].plan), bits(&Some(plan(3))));

    // A demonstration's metadata has no rollout field at all (files stay as before)...
    let json = serde_json::to_string(&meta(true)).unwrap();
    assert!(!json.contains("rollout") && !json.contains("takeover"), "{json}");
    // ...and may not carry chunks.
    let mut w = EpisodeWriter::create(&tmp("demo-with-plan"), &meta(true)).unwrap();
    let mut f = frame(&meta(true), 0);
    f.plan = Some(plan(0));
    let e = w.write_frame(&f).unwrap_err().to_string();
    assert!(e.contains(TOPIC_PLAN) && e.contains("not declared"), "{e}");
    // A chunk whose length is not whole rows of joints is refused.
    let mut w = EpisodeWriter::create(&tmp("bad-plan"), &m).unwrap();
    let mut f = frame(&m, 0);
    f.plan = Some(vec![0.0; 20]);
    let e = w.write_frame(&f).unwrap_err().to_string();
    assert!(e.contains(TOPIC_PLAN) && e.contains("20 values"), "{e}");
    // A chunk message out of order on read names the channel and frame.
    let dst = tmp("rollout-edited");
    rewrite(&path, &dst, |topic, seq, d| (!(topic == TOPIC_PLAN && seq == 3)).then(|| d.to_vec()));
    assert_eq!(read_episode(&dst).unwrap().frames[3].plan, None, "a frame without a chunk is fine");
    rewrite(&path, &dst, |topic, _, d| {
        if topic == TOPIC_PLAN {
            let t = TensorMsg { dtype: "f32".into(), shape: vec![16, 13], data: f32_bytes(&[0.0; 16 * 13]) };
            Some(t.encode_to_vec())
        } else {
            Some(d.to_vec())
        }
    });
    let e = read_episode(&dst).unwrap_err().to_string();
    assert!(e.contains("channel /policy/chunk, frame 0") && e.contains("[16, 13]"), "{e}");
}

fn error_of(path: &Path, bytes: &[u8]) -> String {
    match parse_episode_bytes(path, bytes) {
        Ok(_) => panic!("{} was accepted ({} bytes)", path.display(), bytes.len()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn truncated_and_corrupted_files_are_errors_naming_the_file() {
    let path = tmp("truncated");
    write(&path, &meta(true), 4);
    let bytes = std::fs::read(&path).unwrap();
    for cut in [0, 3, 8, bytes.len() / 3, bytes.len() / 2, bytes.len() - 9, bytes.len() - 1] {
        let e = error_of(&path, &bytes[..cut]);
        assert!(e.contains("truncated.mcap"), "{e}");
    }
    // Flip bytes inside the compressed chunk data (chunk CRCs or decoding catch it).
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    for b in &mut bad[mid..mid + 16] {
        *b ^= 0x5a;
    }
    let e = error_of(&path, &bad);
    assert!(e.contains("truncated.mcap"), "{e} (of {})", bytes.len());
}

/// Rewrites an episode file record by record, letting `edit` drop or replace messages.
fn rewrite(src: &Path, dst: &Path, edit: impl Fn(&str, u32, &[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(src).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    for rec in mcap::read::ChunkFlattener::new(&bytes).unwrap() {
        if let mcap::records::Record::Metadata(m) = rec.unwrap() {
            w.write_metadata(&m).unwrap();
        }
    }
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let mut msg = msg.unwrap();
        if let Some(data) = edit(&msg.channel.topic, msg.sequence, &msg.data) {
            msg.data = std::borrow::Cow::Owned(data);
            w.write(&msg).unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn inconsistent_files_name_the_channel_and_frame() {
    let src = tmp("source");
    write(&src, &meta(true), 4);
    let dst = tmp("edited");

    rewrite(&src, &dst, |topic, seq, d| (!(topic == TOPIC_ACTION && seq == 3)).then(|| d.to_vec()));
    let e = read_episode(&dst).unwrap_err().to_string();
    assert!(e.contains("edited.mcap") && e.contains(TOPIC_ACTION) && e.contains("3 frames"), "{e}");

    rewrite(&src, &dst, |topic, _, d| (topic != TOPIC_DINO).then(|| d.to_vec()));
    let e = read_episode(&dst).unwrap_err().to_string();
    assert!(e.contains(TOPIC_DINO) && e.contains("missing"), "{e}");

    rewrite(&src, &dst, |topic, seq, d| {
        if topic == TOPIC_DINO && seq == 2 {
            let t = TensorMsg { dtype: "f32".into(), shape: vec![4, 3, 2], data: f32_bytes(&[0.0; 24]) };
            Some(t.encode_to_vec())
        } else {
            Some(d.to_vec())
        }
    });
    let e = read_episode(&dst).unwrap_err().to_string();
    assert!(e.contains("channel /features/dino, frame 2") && e.contains("[4, 3, 2]"), "{e}");

    let e = read_episode(&tmp("does-not-exist").with_extension("nope")).unwrap_err().to_string();
    assert!(e.contains("does-not-exist"), "{e}");
}

#[test]
fn the_writer_refuses_frames_that_disagree_with_the_metadata() {
    let m = meta(true);
    let path = tmp("refuse");
    let mut w = EpisodeWriter::create(&path, &m).unwrap();
    let mut f = frame(&m, 0);
    f.action = None;
    let e = w.write_frame(&f).unwrap_err().to_string();
    assert!(e.contains(TOPIC_ACTION) && e.contains("frame 0") && e.contains("missing"), "{e}");
    let mut f = frame(&m, 0);
    f.dino = Some(vec![0.0; 3]);
    let e = w.write_frame(&f).unwrap_err().to_string();
    assert!(e.contains(TOPIC_DINO) && e.contains("3 values, expected 24"), "{e}");
    drop(w);
    let mut empty = m.clone();
    (empty.has_rgb, empty.has_depth, empty.has_proprio, empty.labeled) = (false, false, false, false);
    (empty.dino_shape, empty.track_grids) = (None, vec![]);
    let e = EpisodeWriter::create(&tmp("empty"), &empty).unwrap_err().to_string();
    assert!(e.contains("at least one per-frame channel"), "{e}");
    assert!(!path.exists(), "an unfinished episode never appears under its final name");
    assert!(!path.with_extension("mcap.partial").exists(), "and leaves no partial file");
}

proptest::proptest! {
    // MODAR_FUZZ_CASES=100000 for a longer run.
    #![proptest_config(proptest::test_runner::Config {
        cases: std::env::var("MODAR_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000),
        ..Default::default()
    })]
    #[test]
    fn the_reader_never_panics_on_mutated_files(cut in 0usize..100_000, flips in proptest::collection::vec((0usize..100_000, 1u8..255), 0..8)) {
        let path = tmp("fuzz-source");
        if !path.exists() {
            write(&path, &meta(true), 3);
        }
        let mut bytes = std::fs::read(&path).unwrap();
        for (at, x) in flips {
            let n = bytes.len();
            bytes[at % n] ^= x;
        }
        let n = bytes.len();
        bytes.truncate(cut % (n + 1));
        let _ = parse_episode_bytes(&path, &bytes);
    }
}

#[test]
fn a_takeover_demonstration_keeps_who_drove_before_the_expert() {
    let mut m = meta(true);
    m.takeover = Some(TakeoverMeta {
        policy: "ckpt.safetensors (modar)".into(),
        seed: 200_017,
        handover_step: 48,
        policy_solved: false,
    });
    let path = tmp("takeover");
    let mut w = EpisodeWriter::create(&path, &m).unwrap();
    for i in 0..3 {
        w.write_frame(&frame(&m, i)).unwrap();
    }
    w.finish().unwrap();
    let read = read_episode(&path).unwrap();
    assert_eq!(read.meta.takeover, m.takeover);
    assert_eq!(read.meta.rollout, None);
    // A demonstration, not a rollout: it may not carry policy chunks.
    let mut w = EpisodeWriter::create(&tmp("takeover-with-plan"), &m).unwrap();
    let mut f = frame(&m, 0);
    f.plan = Some(vec![0.0; 16 * 14]);
    assert!(w.write_frame(&f).is_err());
}
