//! The served path computes what the offline path does: a request built from an episode
//! frame (its raw camera bytes, depth and joint positions) gives the observation that
//! `episode_batch` reads from the file, and the same action chunk under the same seed.

use std::path::{Path, PathBuf};

use modar_core::Stream;
use modar_core::data::episode::read_episode;
use modar_core::data::episode_batch;
use modar_core::sampling::{NoObserver, SampleOptions, sample};

use super::request::parse;
use super::wire::{NdArray, Wire, decode, encode, map};
use super::*;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn spec(samples: usize) -> ServeSpec {
    ServeSpec {
        checkpoint: root().join("assets/default/tiny-sim.safetensors"),
        host: "127.0.0.1".into(),
        port: 0,
        camera: None,
        depth_key: "depth".into(),
        state_key: None,
        seed: 0,
        context_tau: None,
        action_samples: Some(samples),
        action_consensus: None,
        sink: None,
        urdf: None,
        device: candle_core::Device::Cpu,
        ranks: None,
    }
}

fn max_gap(a: &Tensor, b: &Tensor) -> f32 {
    let (a, b) =
        (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert_eq!(a.len(), b.len());
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn a_request_of_an_episode_frame_is_the_episodes_observation_and_gets_its_chunk() {
    let spec = spec(1);
    let ckpt = Checkpoint::load(&spec.checkpoint).unwrap();
    let policy = ServedPolicy::load(&ckpt, &spec).unwrap();
    let path = root().join("assets/default/place_in_bin_00099.mcap");
    let ep = read_episode(&path).unwrap();
    let cam = ep.meta.camera.clone().unwrap();
    let f = &ep.frames[12];
    let msg = map([
        ("images", map([("top", Wire::Array(NdArray::u8(&[cam.height, cam.width, 3], f.rgb.as_ref().unwrap())))])),
        ("depth", Wire::Array(NdArray::f32(&[cam.height, cam.width], f.depth.as_ref().unwrap()))),
        ("state", Wire::Array(NdArray::f32(&[14], f.proprio.as_ref().unwrap()))),
        ("task", Wire::Str("place_in_bin".into())),
    ]);
    // through the wire format and back, as a client's bytes arrive
    let req = parse(&decode(&encode(&msg)).unwrap(), &policy.expect(&spec)).unwrap();
    let served = policy.observation(&req).unwrap();
    let batch =
        episode_batch(&path, 12, &policy.model.config().model, &policy.tasks, &candle_core::Device::Cpu).unwrap();
    for (m, t) in &batch.obs.frames {
        assert!(max_gap(t, &served.frames[m]) < 1e-6, "{m} differs from the episode's");
    }
    assert!(max_gap(&batch.obs.proprio, &served.proprio) < 1e-6);
    assert_eq!(batch.obs.task.to_vec1::<u32>().unwrap(), served.task.to_vec1::<u32>().unwrap());
    let chunk = policy.act(&served, 9, &mut NoObserver).unwrap();
    let opts = SampleOptions { context_tau: policy.context_tau, ..SampleOptions::from_config(&policy.model, 9) };
    let offline = sample(&policy.model, &batch.obs, opts, &mut NoObserver).unwrap();
    let offline = offline.streams[&Stream::Actions].get(0).unwrap();
    assert_eq!(chunk.dims(), [16, 14]);
    assert!(max_gap(&chunk, &offline) < 1e-5, "the served chunk is not the offline one");
    // in joint units: the chunk's start is near the frame's joint positions, and so is the
    // demonstration's
    let q = Tensor::new(f.proprio.clone().unwrap(), &candle_core::Device::Cpu).unwrap();
    assert!(max_gap(&chunk.get(0).unwrap(), &q) < 0.5);
}

#[test]
fn the_metadata_names_what_a_request_holds() {
    let spec = spec(8);
    let ckpt = Checkpoint::load(&spec.checkpoint).unwrap();
    let policy = ServedPolicy::load(&ckpt, &spec).unwrap();
    let joints: Vec<String> = (0..14).map(|j| format!("j{j}")).collect();
    let meta = decode(&encode(&metadata(&policy, &spec, &ckpt, &joints))).unwrap();
    let get = |k: &str| request::lookup(&meta, k).cloned().unwrap_or_else(|| panic!("no {k}"));
    assert_eq!(get("action_horizon"), Wire::Int(16));
    assert_eq!(get("sampling/action_samples"), Wire::Int(8));
    assert_eq!(get("observation/image/model_size"), Wire::List(vec![Wire::Int(56), Wire::Int(56)]));
    assert!(matches!(get("observation/depth/key"), Wire::Str(k) if k == "depth"));
    assert!(matches!(get("lineage"), Wire::List(l) if !l.is_empty()), "the default was fine-tuned: its lineage shows");
    let Wire::List(names) = get("joint_names") else { panic!() };
    assert_eq!(names[13], Wire::Str("j13".into()));
}
