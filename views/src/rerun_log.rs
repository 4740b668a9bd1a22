//! Rerun logging of one inspection: the observation, ground truth, every denoising step
//! of every stream (x_hat and x_tau) on the `denoise_step` timeline, per-step error
//! against ground truth, attention masks and weights, the action chunk as per-joint small
//! multiples at every denoising step of the action stream beside the demonstration's
//! ([`crate::chunk_plot`]), and as joint curves and on the URDF robot on the `frame` timeline.
//!
//! Entity paths (under an optional root, e.g. `run_0/` in `modar compare`):
//! `obs/rgb`, `obs/depth`, `obs/dino`, `gt/{stream}/t+{k}`, `pred/{stream}/t+{k}/x_hat`,
//! `pred/{stream}/t+{k}/x_tau`, `pred/{stream}/tau`, `error/{stream}`,
//! `attention/mask`, `attention/layer_{l}`, `chunk/{frames|labels|gt|pred}`,
//! `actions/{pred|gt}/{joint}`, `robot/{pred|actual}/{link}`.

use std::collections::BTreeMap;

use candle_core::Tensor;
use modar_core::Batch;
use modar_core::Wam;
use modar_core::config::ModelConfig;
use modar_core::sampling::{AttentionEvent, DenoiseObserver, DenoiseStep, KeyGroup, StreamAttention};
use modar_core::stream::{Modality, Stream};
use rerun::RecordingStream;

use crate::chunk_plot::ChunkPlot;
use crate::error::{Result, ViewError};
use crate::pictures::{
    Painter, Picture, attention_overlay, attention_picture, depth_picture, mask_picture, rgb_picture, stream_error,
};
use crate::robot::{Pose, RobotModel, Shape};
pub use modar_core::data::episode::joint_name;

/// Timeline of the Euler steps of one inference.
pub const DENOISE_STEP: &str = "denoise_step";
/// Timeline of episode control steps.
pub const FRAME: &str = "frame";
/// Timeline of `modar serve`'s log: the served request's number (from 0).
pub const REQUEST: &str = "request";

fn rr_err(e: impl std::fmt::Display) -> ViewError {
    ViewError::Rerun(e.to_string())
}

fn image(p: &Picture) -> rerun::Image {
    rerun::Image::from_rgb24(p.rgb.clone(), [p.width as u32, p.height as u32])
}

fn depth_image(frame: &Tensor, range: (f32, f32)) -> Result<rerun::DepthImage> {
    let (w, h, v) = crate::pictures::depth_values(frame)?;
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    Ok(rerun::DepthImage::from_data_type_and_bytes(bytes, [w as u32, h as u32], rerun::ChannelDatatype::F32)
        .with_meter(1.0)
        .with_colormap(rerun::components::Colormap::Turbo)
        .with_depth_range([range.0 as f64, range.1 as f64]))
}

/// Name of future copy `j` of a modality.
pub fn future_name(future_times: &[usize], j: usize) -> String {
    format!("t+{}", future_times.get(j).copied().unwrap_or(j))
}

/// Logs one inspection into `rec` under `root` ("" for none).
#[derive(Debug)]
pub struct RerunObserver<'a> {
    rec: &'a RecordingStream,
    root: String,
    future_times: Vec<usize>,
    painter: Painter,
    ground_truth: Option<Batch>,
    /// Log x_tau too (twice the images).
    pub log_x_tau: bool,
    /// Steps whose attention weights are logged.
    pub attention: AttentionSteps,
    /// Errors of the final sample per stream (filled by `on_stream_done`).
    pub final_errors: BTreeMap<Stream, f64>,
    obs_rgb: Option<Picture>,
    /// The observed depth frame as drawn, under the depth attention overlays.
    obs_depth: Option<Picture>,
    model: ModelConfig,
    /// The per-stream attention summaries of the layers seen so far at the current step
    /// (their mean is logged with the last layer's).
    layer_summaries: Vec<StreamAttention>,
    plot: ChunkPlot,
    failures: usize,
    /// The observation (and the tracks' backdrop) logged static, as one inspection does;
    /// false puts them on the timelines set (one per served request).
    static_context: bool,
    /// The robot whose tool paths each denoising step of the actions is drawn as.
    robot: Option<&'a RobotModel>,
}

/// Shorter side of the attention overlays in pixels at least (the tiny preset's 56 px
/// frames twice over; the paper's 168 px ones as they are): the viewer scales them, and
/// each inference logs one per stream, layer and observed frame.
const OVERLAY_MIN_SIDE: usize = 112;

/// Colour of the predicted action chunk (the robot's predicted pose is untinted).
const PRED_RGB: [u8; 3] = [255, 150, 40];
/// Colour of the demonstration's chunk, the tint of the demonstrated robot.
const DEMO_RGB: [u8; 3] = [120, 200, 255];

fn rgb(c: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(c[0], c[1], c[2])
}

impl<'a> RerunObserver<'a> {
    /// Prepares logging for `model` on one observation whose ground truth is `batch`
    /// (batch size 1), and logs the observation, ground truth and attention mask;
    /// `joints` names the action dimensions (the robot's actuated joints; missing names
    /// read `joint_N`, as in [`joint_name`]).
    pub fn new(rec: &'a RecordingStream, root: &str, model: &Wam, batch: &Batch, joints: &[String]) -> Result<Self> {
        let mut obs = Self::prepared(rec, root, model, batch, joints, true)?;
        obs.log_ground_truth(batch)?;
        Ok(obs)
    }

    /// Prepares logging one inference on a live observation `batch` without ground truth
    /// (a served request): the observation goes on the timelines the caller set (e.g.
    /// `request`), so each request keeps its own; the model's mask and the chunk plot's
    /// axes are static.
    pub fn live(rec: &'a RecordingStream, root: &str, model: &Wam, batch: &Batch, joints: &[String]) -> Result<Self> {
        Self::prepared(rec, root, model, batch, joints, false)
    }

    /// The observer with the observation, the chunk plot's axes and the mask logged;
    /// `batch` is kept as ground truth where `static_context` (one inspection).
    fn prepared(
        rec: &'a RecordingStream,
        root: &str,
        model: &Wam,
        batch: &Batch,
        joints: &[String],
        static_context: bool,
    ) -> Result<Self> {
        let m = &model.config().model;
        let root = if root.is_empty() { String::new() } else { format!("{}/", root.trim_end_matches('/')) };
        let mut obs = Self {
            rec,
            root,
            future_times: m.future_times.clone(),
            painter: Painter::new(model, batch)?,
            ground_truth: static_context.then(|| batch.clone()),
            log_x_tau: true,
            attention: AttentionSteps::Last,
            final_errors: BTreeMap::new(),
            obs_rgb: None,
            obs_depth: None,
            model: m.clone(),
            layer_summaries: Vec::new(),
            plot: ChunkPlot::of_model(model),
            failures: 0,
            static_context,
            robot: None,
        };
        obs.log_observation(batch)?;
        obs.log_chunk_axes(batch, joints)?;
        obs.log_mask(model)?;
        Ok(obs)
    }

    /// Also draws each denoising step's action chunk as `robot`'s tool paths
    /// (`robot/paths/pred/{tool}`, on the denoising timeline): the path straightening as it
    /// denoises.
    pub fn with_robot(mut self, robot: &'a RobotModel) -> Self {
        self.robot = Some(robot);
        self
    }

    /// Logs `a` at `path`: static, or on the current timelines (see `static_context`).
    fn log_context(&self, path: impl Into<String>, a: &dyn rerun::AsComponents) -> Result<()> {
        if self.static_context { self.rec.log_static(path.into(), a) } else { self.rec.log(path.into(), a) }
            .map_err(rr_err)
    }

    /// The chunk plot's cells and joint names, and the demonstration's chunk over its
    /// valid steps where the frame is labeled.
    fn log_chunk_axes(&self, batch: &Batch, joints: &[String]) -> Result<()> {
        let plot = &self.plot;
        let frames = rerun::LineStrips2D::new(plot.frames()).with_colors([rerun::Color::from_rgb(90, 90, 90)]);
        self.rec.log_static(self.path("chunk/frames"), &frames.with_radii([0.04f32])).map_err(rr_err)?;
        let (at, text): (Vec<[f32; 2]>, Vec<String>) = plot.labels(joints).into_iter().unzip();
        let labels = rerun::Points2D::new(at)
            .with_labels(text)
            .with_radii([0.01f32])
            .with_colors([rerun::Color::from_rgb(200, 200, 200)])
            .with_show_labels(true);
        self.rec.log_static(self.path("chunk/labels"), &labels).map_err(rr_err)?;
        if batch.is_labeled(0)? {
            let valid = batch.action_valid.get(0)?.to_vec1::<f32>()?.iter().filter(|v| **v > 0.5).count();
            let strips = plot.strips(&batch.actions.get(0)?.to_vec2::<f32>()?, valid);
            let gt = rerun::LineStrips2D::new(strips).with_colors([rgb(DEMO_RGB)]).with_radii([0.12f32]);
            self.rec.log_static(self.path("chunk/gt"), &gt).map_err(rr_err)?;
        }
        Ok(())
    }

    fn path(&self, p: &str) -> String {
        format!("{}{p}", self.root)
    }

    fn log_observation(&mut self, batch: &Batch) -> Result<()> {
        let f = &batch.obs.frames;
        if let Some(rgb) = f.get(&Modality::Rgb) {
            let p = rgb_picture(&rgb.get(0)?)?;
            self.log_context(self.path("obs/rgb"), &image(&p))?;
            self.obs_rgb = Some(p);
        }
        if let Some(d) = f.get(&Modality::Depth) {
            let depth = depth_image(&d.get(0)?, self.painter.depth_range)?;
            self.log_context(self.path("obs/depth"), &depth)?;
            let (near, far) = self.painter.depth_range;
            self.obs_depth = Some(depth_picture(&d.get(0)?, near, far)?);
        }
        if let Some(d) = f.get(&Modality::Dino)
            && let Some(p) = self.painter.picture(Modality::Dino, &d.get(0)?)?
        {
            self.log_context(self.path("obs/dino"), &image(&p))?;
        }
        Ok(())
    }

    /// One future copy `x` (`[..frame]`) of `modality` logged at `path`.
    fn log_frame(&self, path: &str, modality: Modality, x: &Tensor, static_: bool) -> Result<()> {
        let log = |a: &dyn rerun::AsComponents| {
            if static_ { self.rec.log_static(path, a) } else { self.rec.log(path, a) }.map_err(rr_err)
        };
        match modality {
            Modality::Depth => log(&depth_image(x, self.painter.depth_range)?),
            Modality::Rgb | Modality::Dino => match self.painter.picture(modality, x)? {
                Some(p) => log(&image(&p)),
                None => Ok(()),
            },
            Modality::Tracks => {
                let segs = self.painter.tracks(x)?;
                let strips: Vec<Vec<[f32; 2]>> = segs.iter().map(|(a, b, _)| vec![*a, *b]).collect();
                let colors: Vec<rerun::Color> = segs
                    .iter()
                    .map(
                        |s| if s.2 { rerun::Color::from_rgb(40, 230, 90) } else { rerun::Color::from_rgb(230, 60, 60) },
                    )
                    .collect();
                log(&rerun::LineStrips2D::new(strips).with_colors(colors).with_radii([0.6f32]))
            }
        }
    }

    fn log_ground_truth(&mut self, batch: &Batch) -> Result<()> {
        for (&m, t) in &batch.targets {
            let x = t.get(0)?;
            for j in 0..x.dim(0)? {
                let base = self.path(&format!("gt/{m}/{}", future_name(&self.future_times, j)));
                if m == Modality::Tracks {
                    if let Some(p) = &self.obs_rgb {
                        self.rec.log_static(format!("{base}/image"), &image(p)).map_err(rr_err)?;
                    }
                    self.log_frame(&format!("{base}/tracks"), m, &x.get(j)?, true)?;
                } else {
                    self.log_frame(&base, m, &x.get(j)?, true)?;
                }
            }
        }
        Ok(())
    }

    fn log_mask(&self, model: &Wam) -> Result<()> {
        let (p, labels) = mask_picture(model);
        self.rec.log_static(self.path("attention/mask"), &image(&p)).map_err(rr_err)?;
        let text = format!(
            "Training attention mask of `{}` (rows attend to columns; white lines are segment boundaries):\n\n{}",
            model.config().objective.formulation.name(),
            labels.iter().enumerate().map(|(i, l)| format!("{}. {l}", i + 1)).collect::<Vec<_>>().join("\n")
        );
        self.rec.log_static(self.path("attention/segments"), &rerun::TextDocument::new(text)).map_err(rr_err)?;
        Ok(())
    }

    fn step(&mut self, s: &DenoiseStep) -> Result<()> {
        self.rec.set_time_sequence(DENOISE_STEP, s.global_step as i64);
        let name = s.stream.name();
        self.rec.log(self.path(&format!("pred/{name}/tau")), &rerun::Scalars::single(s.tau)).map_err(rr_err)?;
        match s.stream {
            Stream::Modality(m) => {
                let (xh, xt) = (s.x_hat.get(0)?, s.x_tau.get(0)?);
                for j in 0..xh.dim(0)? {
                    let base = self.path(&format!("pred/{name}/{}", future_name(&self.future_times, j)));
                    if let (Modality::Tracks, Some(p)) = (m, &self.obs_rgb) {
                        self.log_context(format!("{base}/image"), &image(p))?;
                    }
                    self.log_frame(&format!("{base}/x_hat"), m, &xh.get(j)?, false)?;
                    if self.log_x_tau {
                        self.log_frame(&format!("{base}/x_tau"), m, &xt.get(j)?, false)?;
                    }
                }
            }
            Stream::Actions => {
                let strips = self.plot.strips(&s.x_hat.get(0)?.to_vec2::<f32>()?, usize::MAX);
                let pred = rerun::LineStrips2D::new(strips).with_colors([rgb(PRED_RGB)]).with_radii([0.15f32]);
                self.rec.log(self.path("chunk/pred"), &pred.with_draw_order(1.0)).map_err(rr_err)?;
                if let Some(robot) = self.robot {
                    log_tool_paths(self.rec, &self.root, "pred", robot, &s.x_hat.get(0)?, PRED_RGB)?;
                }
            }
        }
        if let Some(gt) = &self.ground_truth
            && let Some(e) = stream_error(s.stream, s.x_hat, gt)?
        {
            self.rec.log(self.path(&format!("error/{name}")), &rerun::Scalars::single(e)).map_err(rr_err)?;
        }
        Ok(())
    }

    fn attention(&mut self, a: &AttentionEvent) -> Result<()> {
        self.rec.set_time_sequence(DENOISE_STEP, a.global_step as i64);
        let p = attention_picture(&a.weights.get(0)?, a.keys)?;
        self.rec.log(self.path(&format!("attention/layer_{}", a.layer)), &image(&p)).map_err(rr_err)?;
        let per = a.per_stream(&self.model, 0)?;
        for s in &per {
            self.log_stream_attention(s, &format!("layer_{}", a.layer))?;
        }
        if a.layer == 0 {
            self.layer_summaries.clear();
        }
        self.layer_summaries.extend(per);
        if a.layer + 1 == self.model.depth {
            let layers = std::mem::take(&mut self.layer_summaries);
            let mut streams: Vec<Stream> = layers.iter().map(|s| s.stream).collect();
            streams.dedup();
            for stream in streams {
                let of: Vec<StreamAttention> = layers.iter().filter(|s| s.stream == stream).cloned().collect();
                if let Some(mean) = StreamAttention::mean(&of) {
                    self.log_stream_attention(&mean, "mean")?;
                    self.log_key_masses(&mean)?;
                }
            }
        }
        Ok(())
    }

    /// One stream's attention on the observed frames at one layer (or the layers' mean):
    /// `attention/on_{rgb|depth|dino}/{stream}/{label}` over the frame, and beside the
    /// mean the masses themselves, `.../mean/mass` `[rows, cols]`.
    fn log_stream_attention(&self, s: &StreamAttention, label: &str) -> Result<()> {
        let grid = (self.model.grid_rows(), self.model.grid_cols());
        let top = s.top_patch();
        for (modality, mass) in &s.patches {
            let base = match modality {
                Modality::Rgb => self.obs_rgb.as_ref(),
                Modality::Depth => self.obs_depth.as_ref(),
                _ => None,
            };
            let path = self.path(&format!("attention/on_{modality}/{}/{label}", s.stream.name()));
            if let Some(base) = base {
                let overlay = attention_overlay(base, mass, grid, top, OVERLAY_MIN_SIDE)?;
                self.rec.log(path.clone(), &image(&overlay)).map_err(rr_err)?;
            }
            if label == "mean" {
                let data = rerun::TensorData::new(
                    vec![grid.0 as u64, grid.1 as u64],
                    rerun::datatypes::TensorBuffer::F32(mass.clone().into()),
                );
                let t = rerun::Tensor::new(data).with_dim_names(["row", "col"]);
                self.rec.log(format!("{path}/mass"), &t).map_err(rr_err)?;
            }
        }
        Ok(())
    }

    /// The layers' mean mass on each key group (the observation's patches per modality,
    /// the track queries, each earlier stream's context, the phase's own predictions) as a
    /// bar chart, `attention/keys/{stream}`, and as a table beside it.
    fn log_key_masses(&self, s: &StreamAttention) -> Result<()> {
        let path = self.path(&format!("attention/keys/{}", s.stream.name()));
        let values: Vec<f64> = s.groups.iter().map(|g| g.1 as f64).collect();
        let bars = rerun::BarChart::new(values.as_slice()).with_color(rgb(PRED_RGB));
        self.rec.log(path.clone(), &bars).map_err(rr_err)?;
        let mut text = format!(
            "Where the `{}` tokens attend (mean over the {} layers, bars left to right):\n\n| keys | mass |\n|---|---|\n",
            s.stream.name(),
            self.model.depth
        );
        for (g, m) in &s.groups {
            text.push_str(&format!("| {} | {m:.3} |\n", g.name()));
        }
        let ctx: f32 = s.groups.iter().filter(|g| matches!(g.0, KeyGroup::Context(_))).map(|g| g.1).sum();
        text.push_str(&format!("\nOn earlier streams' context: **{ctx:.3}**\n"));
        self.rec.log(format!("{path}/table"), &rerun::TextDocument::from_markdown(text)).map_err(rr_err)
    }

    fn done(&mut self, stream: Stream, clean: &Tensor) -> Result<()> {
        if let Some(gt) = &self.ground_truth
            && let Some(e) = stream_error(stream, clean, gt)?
        {
            self.final_errors.insert(stream, e);
        }
        Ok(())
    }

    /// Events that could not be logged (a logging failure never stops sampling).
    pub fn failures(&self) -> usize {
        self.failures
    }
}

/// Which denoising steps log attention weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AttentionSteps {
    /// None (the mask is still logged).
    Off,
    /// The last Euler step of every phase (the default: the nearly clean prediction's
    /// attention, at a fifth of the cost of all steps).
    Last,
    /// The first and last Euler step of every phase.
    Ends,
    /// Every step.
    All,
}

impl AttentionSteps {
    /// True at the steps whose attention weights are kept.
    pub fn wants(self, _phase: usize, step: usize, steps: usize) -> bool {
        match self {
            AttentionSteps::Off => false,
            AttentionSteps::Last => step + 1 == steps,
            AttentionSteps::Ends => step == 0 || step + 1 == steps,
            AttentionSteps::All => true,
        }
    }
}

impl DenoiseObserver for RerunObserver<'_> {
    fn wants_attention(&self, phase: usize, step: usize, steps: usize) -> bool {
        self.attention.wants(phase, step, steps)
    }
    fn on_step(&mut self, step: &DenoiseStep) {
        if self.step(step).is_err() {
            self.failures += 1;
        }
    }
    fn on_stream_done(&mut self, stream: Stream, clean: &Tensor) {
        if self.done(stream, clean).is_err() {
            self.failures += 1;
        }
    }
    fn on_attention(&mut self, attention: &AttentionEvent) {
        if self.attention(attention).is_err() {
            self.failures += 1;
        }
    }
}

/// Logs an action chunk `[H, A]` as one scalar series per joint under
/// `{root}actions/{kind}/{joint}` on the `frame` timeline starting at `frame0`.
pub fn log_action_chunk(
    rec: &RecordingStream,
    root: &str,
    kind: &str,
    chunk: &Tensor,
    joints: &[String],
    frame0: usize,
) -> Result<()> {
    let rows = chunk.to_vec2::<f32>()?;
    let root = if root.is_empty() { String::new() } else { format!("{}/", root.trim_end_matches('/')) };
    for (h, row) in rows.iter().enumerate() {
        rec.set_time_sequence(FRAME, (frame0 + h) as i64);
        for (j, v) in row.iter().enumerate() {
            let name = joint_name(joints, j);
            rec.log(format!("{root}actions/{kind}/{name}"), &rerun::Scalars::single(*v as f64)).map_err(rr_err)?;
        }
    }
    Ok(())
}

/// Logs a primitive `shape` (static) at `path`, coloured `rgba`; `solid` fills boxes and
/// cylinders (otherwise drawn as wireframes, so what is inside stays visible).
pub fn log_shape(rec: &RecordingStream, path: &str, shape: &Shape, rgba: [u8; 4], solid: bool) -> Result<()> {
    let color = rerun::Color::from_unmultiplied_rgba(rgba[0], rgba[1], rgba[2], rgba[3]);
    let fill = if solid { rerun::components::FillMode::Solid } else { rerun::components::FillMode::MajorWireframe };
    match *shape {
        Shape::Box(h) => {
            rec.log_static(path, &rerun::Boxes3D::from_half_sizes([h]).with_colors([color]).with_fill_mode(fill))
        }
        Shape::Cylinder { radius, length } => rec.log_static(
            path,
            &rerun::Cylinders3D::from_lengths_and_radii([length], [radius]).with_colors([color]).with_fill_mode(fill),
        ),
        Shape::Sphere(r) => rec.log_static(path, &rerun::Ellipsoids3D::from_radii([r]).with_colors([color])),
    }
    .map_err(rr_err)
}

fn transform(pose: &Pose) -> rerun::Transform3D {
    rerun::Transform3D::from_translation_rotation(
        [pose.pos[0] as f32, pose.pos[1] as f32, pose.pos[2] as f32],
        rerun::Quaternion::from_xyzw(pose.quat_xyzw()),
    )
}

/// Logs `robot`'s geometry once (static) under `{base}/{link}/geom_{i}`, every part in its
/// URDF colour or `tint`.
pub fn log_robot_geometry(rec: &RecordingStream, base: &str, robot: &RobotModel, tint: Option<[u8; 4]>) -> Result<()> {
    for (i, part) in robot.parts.iter().enumerate() {
        let path = format!("{base}/{}/geom_{i}", part.link);
        rec.log_static(path.as_str(), &transform(&part.origin)).map_err(rr_err)?;
        log_shape(rec, &path, &part.shape, tint.unwrap_or(part.rgba), false)?;
    }
    Ok(())
}

/// Logs the pose of every link of `robot` at joint positions `q` under `{base}/{link}`
/// (at the recording's current time).
/// Returns the poses, for callers that need more of them (tool-centre trails).
pub fn log_robot_pose(rec: &RecordingStream, base: &str, robot: &RobotModel, q: &[f32]) -> Result<Vec<(String, Pose)>> {
    let poses = robot.link_poses(q);
    for (link, pose) in &poses {
        rec.log(format!("{base}/{link}"), &transform(pose)).map_err(rr_err)?;
    }
    Ok(poses)
}

/// Logs where `robot`'s tool links go over the chunk `[H, A]` at `{root}robot/paths/{kind}/{tool}`
/// (on the timelines set): one line strip per tool in `rgb` and its steps as points
/// shading from white (step 0, the current pose) to `rgb` (the last step).
pub fn log_tool_paths(
    rec: &RecordingStream,
    root: &str,
    kind: &str,
    robot: &RobotModel,
    chunk: &Tensor,
    rgb: [u8; 3],
) -> Result<()> {
    let rows = chunk.to_vec2::<f32>()?;
    let root = if root.is_empty() { String::new() } else { format!("{}/", root.trim_end_matches('/')) };
    for (tool, path) in robot.tool_paths(&rows) {
        let n = path.len().max(2) - 1;
        let shade = |i: usize| {
            let t = i as f32 / n as f32;
            let mix = |c: u8| (255.0 * (1.0 - t) + c as f32 * t) as u8;
            rerun::Color::from_rgb(mix(rgb[0]), mix(rgb[1]), mix(rgb[2]))
        };
        let base = format!("{root}robot/paths/{kind}/{tool}");
        let strip =
            rerun::LineStrips3D::new([path.clone()]).with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]);
        rec.log(format!("{base}/line"), &strip.with_radii([0.002f32])).map_err(rr_err)?;
        let steps = rerun::Points3D::new(path.clone()).with_colors((0..path.len()).map(shade)).with_radii([0.004f32]);
        rec.log(format!("{base}/steps"), &steps).map_err(rr_err)?;
    }
    Ok(())
}

/// Logs `robot`'s geometry once under `{root}robot/{kind}/{link}` and its link poses for
/// every step of `chunk` `[H, A]` on the `frame` timeline.
pub fn log_robot_chunk(
    rec: &RecordingStream,
    root: &str,
    kind: &str,
    robot: &RobotModel,
    chunk: &Tensor,
    frame0: usize,
    tint: Option<[u8; 4]>,
) -> Result<()> {
    let root = if root.is_empty() { String::new() } else { format!("{}/", root.trim_end_matches('/')) };
    let base = format!("{root}robot/{kind}");
    log_robot_geometry(rec, &base, robot, tint)?;
    let rows = chunk.to_vec2::<f32>()?;
    for (h, q) in rows.iter().enumerate() {
        rec.set_time_sequence(FRAME, (frame0 + h) as i64);
        // The chunk's first pose also goes on the denoise_step timeline (at step 0), so the
        // robot stands in place while one browses the denoising steps; the chunk itself
        // plays on the frame timeline.
        if h == 0 {
            rec.set_time_sequence(DENOISE_STEP, 0);
        } else {
            rec.disable_timeline(DENOISE_STEP);
        }
        log_robot_pose(rec, &base, robot, q)?;
    }
    Ok(())
}

/// The default layout: observation and ground truth, per-modality predictions, robot and
/// action curves, attention — one tab per run root.
/// Which optional views an inspection layout holds: the depth observation (when the model
/// observes depth) and the 3D robot (when the robot's joints are the model's actions).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shown {
    pub depth: bool,
    pub robot: bool,
}

impl Shown {
    /// For `cfg`, drawn on a robot with `robot_joints` actuated joints.
    pub fn for_model(cfg: &modar_core::config::ModelConfig, robot_joints: usize) -> Self {
        Self { depth: cfg.observation.contains(&Modality::Depth), robot: cfg.action_dim == robot_joints }
    }
}

impl Default for Shown {
    fn default() -> Self {
        Self { depth: true, robot: true }
    }
}

pub fn blueprint(
    roots: &[String],
    modalities: &[Modality],
    future_times: &[usize],
    shown: Shown,
) -> rerun::blueprint::Blueprint {
    inspection_layout(roots, modalities, future_times, DENOISE_STEP, shown)
}

/// The layout of `modar serve`'s log: one inspection's views, opened on the `request`
/// timeline (each served inference's final predictions, following the requests as they
/// come; the `denoise_step` timeline shows the latest request's steps).
pub fn serve_blueprint(modalities: &[Modality], future_times: &[usize], shown: Shown) -> rerun::blueprint::Blueprint {
    inspection_layout(&[String::new()], modalities, future_times, REQUEST, shown)
}

fn inspection_layout(
    roots: &[String],
    modalities: &[Modality],
    future_times: &[usize],
    timeline: &str,
    shown: Shown,
) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{ContainerLike, Tabs};
    let runs: Vec<(String, String)> =
        roots.iter().map(|r| (r.clone(), if r.is_empty() { "run".to_string() } else { r.clone() })).collect();
    let mut tabs = inspection_tabs(&runs, modalities, future_times, shown);
    let root: ContainerLike = if tabs.len() == 1 { tabs.remove(0) } else { Tabs::new(tabs).into() };
    // Open on the timeline at its last step (the final prediction of every stream,
    // following the data as it streams in); the user scrubs back through the steps.
    let time = rerun::blueprint::TimePanel::new()
        .with_timeline(timeline)
        .with_fps(8.0)
        .with_play_state(rerun::blueprint::components::PlayState::Following);
    rerun::blueprint::Blueprint::new(root).with_time_panel(time)
}

/// The layout of a comparison: a first tab with every run's final predictions side by
/// side (one row per run, led by its summary text at `{root}/summary`; the ground truth in
/// the last row; every view follows the denoising timeline, so scrubbing it steps all runs
/// at once), then one inspection tab per run named by its label. `runs` are (root, label)
/// pairs. The side and time panels start collapsed to give the grid the room.
pub fn compare_blueprint(
    runs: &[(String, String)],
    modalities: &[Modality],
    future_times: &[usize],
    shown: Shown,
) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::components::PanelState;
    use rerun::blueprint::{
        BlueprintPanel, ContainerLike, Grid, SelectionPanel, Spatial2DView, Tabs, TextDocumentView,
    };
    let mut tabs = inspection_tabs(runs, modalities, future_times, shown);
    let prefix = |root: &str| if root.is_empty() { String::new() } else { format!("{root}/") };
    let mut cells: Vec<ContainerLike> = Vec::new();
    for (root, label) in runs {
        let r = prefix(root);
        cells.push(TextDocumentView::new(label.as_str()).with_origin(format!("{r}summary")).into());
        for m in modalities {
            for (j, _) in future_times.iter().enumerate() {
                let t = future_name(future_times, j);
                let pred = format!("{r}pred/{m}/{t}");
                let view = Spatial2DView::new(format!("{m} {t}: {label}"));
                cells.push(if *m == Modality::Tracks {
                    // tracks over the observation image logged beside them
                    let contents = [format!("{pred}/image"), format!("{pred}/x_hat")];
                    view.with_origin(pred).with_contents(contents).into()
                } else {
                    view.with_origin(format!("{pred}/x_hat")).into()
                });
            }
        }
        // the joints' names are left to the run's own tab: at this size they would cover the curves
        let chunk = Spatial2DView::new(format!("actions: {label}")).with_origin(format!("{r}chunk"));
        cells.push(chunk.with_contents([format!("+ {r}chunk/**"), format!("- {r}chunk/labels")]).into());
    }
    if let Some((root, _)) = runs.first() {
        let r = prefix(root);
        cells.push(Spatial2DView::new("observation (the input)").with_origin(format!("{r}obs/rgb")).into());
        for m in modalities {
            for (j, _) in future_times.iter().enumerate() {
                let t = future_name(future_times, j);
                cells.push(
                    Spatial2DView::new(format!("{m} {t}: ground truth")).with_origin(format!("{r}gt/{m}/{t}")).into(),
                );
            }
        }
        cells.push(Spatial2DView::new("observation depth").with_origin(format!("{r}obs/depth")).into());
    }
    let columns = modalities.len() * future_times.len() + 2;
    let side = Grid::new(cells).with_grid_columns(columns as u32).with_name("side by side");
    tabs.insert(0, side.into());
    let time = rerun::blueprint::TimePanel::new()
        .with_state(PanelState::Collapsed)
        .with_timeline(DENOISE_STEP)
        .with_fps(8.0)
        .with_play_state(rerun::blueprint::components::PlayState::Following);
    rerun::blueprint::Blueprint::new(Tabs::new(tabs))
        .with_time_panel(time)
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
}

/// The predicted streams' names in sampling order (the modalities, then the actions).
fn streams_of(modalities: &[Modality]) -> impl Iterator<Item = &'static str> + '_ {
    modalities.iter().map(|m| Stream::Modality(*m)).chain([Stream::Actions]).map(Stream::name)
}

/// The inspection layout of [`blueprint`] as one container per run; `runs` are (root,
/// the container's name) pairs.
pub fn inspection_tabs(
    runs: &[(String, String)],
    modalities: &[Modality],
    future_times: &[usize],
    shown: Shown,
) -> Vec<rerun::blueprint::ContainerLike> {
    use rerun::blueprint::{
        BarChartView, ContainerLike, Grid, Horizontal, Spatial2DView, Spatial3DView, Tabs, TextDocumentView,
        TimeSeriesView, Vertical,
    };
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for (root, name) in runs {
        let r = if root.is_empty() { String::new() } else { format!("{root}/") };
        let mut obs: Vec<ContainerLike> =
            vec![Spatial2DView::new("observation rgb").with_origin(format!("{r}obs/rgb")).into()];
        if shown.depth {
            obs.push(Spatial2DView::new("observation depth").with_origin(format!("{r}obs/depth")).into());
        }
        if modalities.contains(&Modality::Dino) {
            obs.push(Spatial2DView::new("observation dino (PCA)").with_origin(format!("{r}obs/dino")).into());
        }
        let mut preds: Vec<ContainerLike> = Vec::new();
        for m in modalities {
            for (j, _) in future_times.iter().enumerate() {
                let t = future_name(future_times, j);
                let pred = format!("{r}pred/{m}/{t}");
                if *m == Modality::Tracks {
                    // tracks are drawn over the observation image logged beside them
                    let v = Spatial2DView::new(format!("{m} {t} x_hat")).with_origin(pred.clone());
                    preds.push(v.with_contents([format!("{pred}/image"), format!("{pred}/x_hat")]).into());
                    let v = Spatial2DView::new(format!("{m} {t} x_tau")).with_origin(pred.clone());
                    preds.push(v.with_contents([format!("{pred}/image"), format!("{pred}/x_tau")]).into());
                } else {
                    preds
                        .push(Spatial2DView::new(format!("{m} {t} x_hat")).with_origin(format!("{pred}/x_hat")).into());
                    preds
                        .push(Spatial2DView::new(format!("{m} {t} x_tau")).with_origin(format!("{pred}/x_tau")).into());
                }
                let gt = format!("{r}gt/{m}/{t}");
                preds.push(Spatial2DView::new(format!("{m} {t} ground truth")).with_origin(gt).into());
            }
        }
        let robot = Spatial3DView::new("robot: predicted vs demonstrated").with_origin(format!("{r}robot"));
        let actions = Spatial2DView::new("action chunk per joint: predicted (orange), demonstrated (blue)")
            .with_origin(format!("{r}chunk"));
        let errors = TimeSeriesView::new("error vs ground truth per step").with_origin(format!("{r}error"));
        // every stream's flow time (entity filters match whole subtrees, not one level)
        let streams = streams_of(modalities);
        let taus = TimeSeriesView::new("tau")
            .with_origin(format!("{r}pred"))
            .with_contents(streams.map(|n| format!("{r}pred/{n}/tau")).collect::<Vec<_>>());
        // where the actions look, first: over the camera and depth frames (the mean over
        // layers; each layer under `layer_{l}`), and their mass on each key group
        let a = format!("{r}attention");
        let over = |modality: &str, stream: &str| {
            let o = format!("{a}/on_{modality}/{stream}/mean");
            Spatial2DView::new(format!("{stream} attention on the {modality}"))
                .with_origin(o.clone())
                .with_contents([format!("+ {o}"), format!("- {o}/mass")])
        };
        let mut looks: Vec<ContainerLike> = vec![over("rgb", "actions").into()];
        if shown.depth {
            looks.push(over("depth", "actions").into());
        }
        looks.push(
            Vertical::new([
                ContainerLike::from(
                    BarChartView::new("actions: mass per key group").with_origin(format!("{a}/keys/actions")),
                ),
                TextDocumentView::new("key groups").with_origin(format!("{a}/keys/actions/table")).into(),
            ])
            .into(),
        );
        let actions_look = Horizontal::new(looks);
        let every_stream: Vec<ContainerLike> = streams_of(modalities).map(|n| over("rgb", n).into()).collect();
        let attention = Tabs::new([
            ContainerLike::from(actions_look.with_name("actions look at")),
            Grid::new(every_stream).with_name("every stream on the camera").into(),
            Spatial2DView::new("attention mask").with_origin(format!("{a}/mask")).into(),
            Spatial2DView::new("attention weights")
                .with_origin(a.clone())
                .with_contents([
                    format!("+ {a}/**"),
                    format!("- {a}/mask"),
                    format!("- {a}/segments"),
                    format!("- {a}/on_rgb/**"),
                    format!("- {a}/on_depth/**"),
                    format!("- {a}/on_dino/**"),
                    format!("- {a}/keys/**"),
                ])
                .into(),
            TextDocumentView::new("segments").with_origin(format!("{a}/segments")).into(),
        ]);
        let left = Vertical::new([ContainerLike::from(Vertical::new(obs)), errors.into(), taus.into()]);
        let right = if shown.robot {
            Vertical::new([ContainerLike::from(robot), actions.into(), attention.into()])
                .with_row_shares([0.8, 1.5, 1.3])
        } else {
            Vertical::new([ContainerLike::from(actions), attention.into()]).with_row_shares([1.5, 1.3])
        };
        let body =
            Horizontal::new([ContainerLike::from(left), Grid::new(preds).with_grid_columns(6).into(), right.into()])
                .with_column_shares([1.0, 2.5, 1.5]);
        tabs.push(Vertical::new([ContainerLike::from(body)]).with_name(name.as_str()).into());
    }
    tabs
}
