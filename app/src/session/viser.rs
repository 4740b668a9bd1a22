//! One inference in the viser browser view (`modar inspect --viser`): the URDF robot at
//! the observation's joints, the observation's depth as a coloured point cloud, each
//! denoising step's predicted depth at every future time, the tracks lifted to 3D with
//! depth and the predicted action chunk as the grippers' future paths, on viser's
//! "denoising step" slider. The viser server runs in a project-local venv that the first
//! use installs (`scripts/setup-viser`).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result};
use candle_core::Tensor;
use modar_core::Wam;
use modar_core::data::episode::{CameraInfo, read_episode};
use modar_core::sampling::{DenoiseObserver, DenoiseStep, sample};
use modar_core::stream::{Modality, Stream};
use modar_views::robot::RobotModel;
use modar_views::viser::{Viser, flat_xyz, server_script};
use serde_json::json;

use super::rerun::{ObservationSpec, RunSpec, SamplingSpec};

/// The project-local venv viser runs in.
pub fn venv() -> PathBuf {
    Path::new(env!("MODAR_ROOT")).join(".viser-venv")
}

/// The command that installs it (run by the first `--viser`).
pub fn setup_script() -> PathBuf {
    Path::new(env!("MODAR_ROOT")).join("scripts/setup-viser")
}

/// A Python with viser 1.1.1 and yourdfpy: the project's venv, installed on first use.
pub fn python() -> Result<PathBuf> {
    let py = venv().join("bin/python");
    let ok = |py: &Path| {
        Command::new(py)
            .args(["-c", "import viser, yourdfpy; assert viser.__version__ == '1.1.1'"])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if py.is_file() && ok(&py) {
        return Ok(py);
    }
    let script = setup_script();
    eprintln!("viser is not installed yet: running {} (once)", script.display());
    let status = Command::new("bash").arg(&script).status().with_context(|| format!("running {}", script.display()))?;
    anyhow::ensure!(
        status.success() && ok(&py),
        "installing viser failed ({status}); run `{}` to see why (it needs python3 with venv, and PyPI)",
        script.display()
    );
    Ok(py)
}

/// Starts the server on `port` (0: a free one).
pub fn start(port: u16) -> Result<Viser> {
    let py = python()?;
    Ok(Viser::spawn(&py, &server_script(), port)?)
}

/// Starts a server on `port` and streams `run` to it (the workbench's "Open in viser");
/// returns the server, which serves until dropped.
pub fn open(run: &RunSpec, port: u16) -> Result<Viser> {
    let (model, tasks) = super::load_model(&run.model)?;
    let urdf = run.observation.urdf.clone().unwrap_or_else(modar_sim::robot::default_urdf);
    let mut v = start(port)?;
    stream_inspection(&mut v, &model, &tasks, &run.observation, run.sampling, &urdf)?;
    Ok(v)
}

/// Keeps the clean prediction of the streams drawn in 3D at every step.
#[derive(Default)]
struct Steps {
    /// (stream, global step, x_hat)
    steps: Vec<(Stream, usize, Tensor)>,
}

impl DenoiseObserver for Steps {
    fn on_step(&mut self, s: &DenoiseStep) {
        if matches!(s.stream, Stream::Actions | Stream::Modality(Modality::Depth | Modality::Tracks)) {
            self.steps.push((s.stream, s.global_step, s.x_hat.clone()));
        }
    }
}

/// Depth beyond this (the floor far behind the table) is left out of the clouds.
const MAX_DEPTH_M: f64 = 2.5;

const FUTURE_COLORS: [[u8; 3]; 3] = [[255, 170, 40], [230, 60, 60], [170, 80, 220]];
const ARM_COLORS: [[u8; 3]; 2] = [[255, 140, 40], [60, 200, 255]];

/// Back-projects model-resolution pixels with `camera` (intrinsics scaled to `size`).
struct Lift {
    camera: CameraInfo,
    /// (height, width) of the model's images.
    size: (usize, usize),
}

impl Lift {
    fn point(&self, x: f64, y: f64, depth: f64) -> [f64; 3] {
        let c = &self.camera;
        let (sx, sy) = (c.width as f64 / self.size.1 as f64, c.height as f64 / self.size.0 as f64);
        let (u, v) = (x * sx, y * sy);
        let p = [(u - c.cx) / c.fx * depth, (v - c.cy) / c.fy * depth, depth];
        let m = &c.world_from_camera;
        std::array::from_fn(|r| m[r * 4] * p[0] + m[r * 4 + 1] * p[1] + m[r * 4 + 2] * p[2] + m[r * 4 + 3])
    }

    /// Points (and pixel indices) of a depth map `[H * W]` with a plausible depth.
    fn cloud(&self, depth: &[f32]) -> (Vec<[f64; 3]>, Vec<usize>) {
        let (h, w) = self.size;
        let mut pts = Vec::new();
        let mut idx = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let d = depth[y * w + x] as f64;
                if d.is_finite() && d > 0.05 && d < MAX_DEPTH_M {
                    pts.push(self.point(x as f64 + 0.5, y as f64 + 0.5, d));
                    idx.push(y * w + x);
                }
            }
        }
        (pts, idx)
    }

    fn depth_at(&self, depth: &[f32], x: f64, y: f64) -> f64 {
        let (h, w) = self.size;
        let xi = (x.floor().max(0.0) as usize).min(w - 1);
        let yi = (y.floor().max(0.0) as usize).min(h - 1);
        depth[yi * w + xi] as f64
    }
}

fn plane(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// Streams one inference of `model` on the observation to `viser`, the robot from `urdf`;
/// returns the number of scene updates sent.
pub fn stream_inspection(
    viser: &mut Viser,
    model: &Wam,
    tasks: &[String],
    obs: &ObservationSpec,
    sampling: SamplingSpec,
    urdf: &Path,
) -> Result<usize> {
    let robot = RobotModel::load(urdf)?;
    let cfg = model.config();
    let m = &cfg.model;
    let episode = read_episode(&obs.episode)?;
    let camera = episode.meta.camera.clone().with_context(|| format!("{}: no camera", obs.episode.display()))?;
    let batch = modar_core::data::episode_batch(&obs.episode, obs.frame, m, tasks, model.device())?;
    let mut rec = Steps::default();
    sample(model, &batch.obs, sampling.options(model), &mut rec)?;
    let lift = Lift { camera, size: (m.image_height, m.image_width) };
    let mut sent = 0;
    let mut send = |v: &mut Viser, cmd: &str, fields: serde_json::Value| -> Result<()> {
        v.send(cmd, fields)?;
        sent += 1;
        Ok(())
    };
    send(
        viser,
        "title",
        json!({"text": format!(
            "**ModAR Workbench** — {} frame {}\n\n{} preset, {} formulation. Slider: denoising step (every stream's latest prediction).",
            obs.episode.display(), obs.frame, cfg.preset, cfg.objective.formulation.name()
        )}),
    )?;
    // Start the browser's view behind and above the head camera, looking where it looks.
    let eye = lift.point(m.image_width as f64 / 2.0, m.image_height as f64 / 2.0, -0.6);
    let target = lift.point(m.image_width as f64 / 2.0, m.image_height as f64 / 2.0, 0.9);
    send(viser, "camera", json!({"position": [eye[0], eye[1], eye[2] + 0.3], "look_at": target}))?;
    send(viser, "robot", json!({"urdf": urdf}))?;
    let q = plane(&batch.obs.proprio)?;
    if batch.obs.has_proprio.to_vec1::<f32>()?.first() == Some(&1.0) {
        send(viser, "joints", json!({"names": robot.actuated, "values": q}))?;
    }
    // The observation's depth, coloured by its rgb.
    let obs_depth = match batch.obs.frames.get(&Modality::Depth) {
        Some(d) => Some(plane(d)?),
        None => None,
    };
    if let Some(depth) = &obs_depth {
        let (pts, idx) = lift.cloud(depth);
        let n = m.image_height * m.image_width;
        let rgb: Vec<u8> = match batch.obs.frames.get(&Modality::Rgb) {
            Some(t) => {
                let v = plane(t)?;
                let v = &v;
                idx.iter().flat_map(|&i| (0..3).map(move |c| (v[c * n + i].clamp(0.0, 1.0) * 255.0) as u8)).collect()
            }
            None => idx.iter().flat_map(|_| [200u8, 200, 200]).collect(),
        };
        send(viser, "points", json!({"name": "/observation/depth", "xyz": flat_xyz(&pts), "rgb": rgb, "size": 0.012}))?;
    }
    let futures = &m.future_times;
    // Predicted depth per step, then tracks lifted with (predicted or observed) depth.
    let mut last_depth: Vec<Option<Vec<f32>>> = vec![None; futures.len()];
    let mut ordered = rec.steps;
    ordered.sort_by_key(|(s, g, _)| (*g, matches!(s, Stream::Modality(Modality::Tracks))));
    let queries = modar_views::pictures::track_queries(m.grid_rows(), m.grid_cols(), m.image_width, m.image_height);
    for (stream, g, x_hat) in &ordered {
        let x = x_hat.get(0)?;
        match stream {
            Stream::Modality(Modality::Depth) => {
                for (j, k) in futures.iter().enumerate() {
                    let d = plane(&x.get(j)?)?;
                    let (pts, _) = lift.cloud(&d);
                    send(
                        viser,
                        "points",
                        json!({
                            "name": format!("/pred/depth/t+{k}"), "step": g, "xyz": flat_xyz(&pts),
                            "rgb": FUTURE_COLORS[j % 3], "size": 0.006,
                        }),
                    )?;
                    last_depth[j] = Some(d);
                }
            }
            Stream::Modality(Modality::Tracks) => {
                let Some(depth0) = &obs_depth else { continue };
                for (j, k) in futures.iter().enumerate() {
                    let tr = plane(&x.get(j)?)?;
                    let depth_k = last_depth[j].as_ref().unwrap_or(depth0);
                    let mut segs = Vec::new();
                    for (i, s) in queries.iter().enumerate() {
                        let (dx, dy, vis) = (tr[i * 3] as f64, tr[i * 3 + 1] as f64, tr[i * 3 + 2]);
                        if vis < 0.5 {
                            continue;
                        }
                        let (x0, y0) = (s[0] as f64, s[1] as f64);
                        let (x1, y1) = (x0 + dx, y0 + dy);
                        segs.push(lift.point(x0, y0, lift.depth_at(depth0, x0, y0)));
                        segs.push(lift.point(x1, y1, lift.depth_at(depth_k, x1, y1)));
                    }
                    if !segs.is_empty() {
                        send(
                            viser,
                            "lines",
                            json!({
                                "name": format!("/pred/tracks/t+{k}"), "step": g, "xyz": flat_xyz(&segs),
                                "rgb": FUTURE_COLORS[j % 3], "thickness": 0.004,
                            }),
                        )?;
                    }
                }
            }
            Stream::Actions => {
                let rows = x.to_vec2::<f32>()?;
                let mut paths: [Vec<[f64; 3]>; 2] = [Vec::new(), Vec::new()];
                for q in &rows {
                    for (l, pose) in robot.link_poses(q) {
                        let arm = match l.as_str() {
                            "left_tcp" => 0,
                            "right_tcp" => 1,
                            _ => continue,
                        };
                        paths[arm].push(pose.pos);
                    }
                }
                for (arm, side) in ["left", "right"].iter().enumerate() {
                    if paths[arm].len() >= 2 {
                        send(
                            viser,
                            "path",
                            json!({
                                "name": format!("/pred/actions/{side}_gripper"), "step": g,
                                "xyz": flat_xyz(&paths[arm]), "rgb": ARM_COLORS[arm], "thickness": 0.01,
                            }),
                        )?;
                    }
                }
            }
            _ => {}
        }
    }
    Ok(sent)
}
