//! The workbench's state and its UI, one `egui::Ui` pass at a time.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use candle_core::Device;
use eframe::egui::{self, Color32, RichText, TextureHandle, TextureOptions, Vec2};
use egui_plot::{Line, Plot, PlotPoints};
use modar_core::checkpoint::Checkpoint;
use modar_core::dataset::{EpisodeEntry, frame_batch, index_dir};
use modar_core::episode::{Episode, read_episode};
use modar_core::eval::metric;
use modar_core::sample::{SampleOptions, sample};
use modar_core::{Formulation, Modality, ModarError, Stream};
use modar_views::pictures::Picture;
use modar_views::record::{RunControl, RunRecord, StepRecorder, Visual};
use modar_views::rerun_log::AttentionSteps;

use super::recent::Recent;
use super::task::Task;
use crate::cli::ModelArgs;
use crate::inspect::{ObservationArgs, SinkArgs};

/// Finished runs kept for showing and comparing (the oldest goes first).
const KEEP_RUNS: usize = 6;
/// Thumbnail width in points.
const THUMB: f32 = 168.0;
const VISIBLE: Color32 = Color32::from_rgb(40, 230, 90);
const OCCLUDED: Color32 = Color32::from_rgb(230, 60, 60);
const PRED: Color32 = Color32::from_rgb(255, 150, 40);
const TRUTH: Color32 = Color32::from_rgb(110, 190, 255);
const OTHER: Color32 = Color32::from_rgb(220, 90, 220);

/// Uploaded pictures by key (`{run id}/...` for a run's, so they go with the run).
#[derive(Default)]
struct Textures(HashMap<String, TextureHandle>);

impl Textures {
    fn get(&mut self, ctx: &egui::Context, key: String, picture: &Picture) -> TextureHandle {
        self.get_with(ctx, key, || egui::ColorImage::from_rgb([picture.width, picture.height], &picture.rgb))
    }

    /// The texture under `key`, made by `image` only the first time.
    fn get_with(
        &mut self,
        ctx: &egui::Context,
        key: String,
        image: impl FnOnce() -> egui::ColorImage,
    ) -> TextureHandle {
        self.0.entry(key.clone()).or_insert_with(|| ctx.load_texture(key, image(), TextureOptions::NEAREST)).clone()
    }

    fn forget_run(&mut self, id: usize) {
        let prefix = format!("{id}/");
        self.0.retain(|k, _| !k.starts_with(&prefix));
    }
}

/// How the runs are shown this frame.
#[derive(Debug, Clone, Copy)]
struct View {
    step: usize,
    show_x_tau: bool,
    show_occluded: bool,
}

/// What the window opens with (command-line flags; tests build it directly).
#[derive(Debug, Clone, Default)]
pub struct Startup {
    pub checkpoints: Vec<PathBuf>,
    pub episodes: Option<PathBuf>,
    /// A file name in `episodes`, or a path.
    pub episode: Option<String>,
    pub frame: usize,
    /// Run as soon as checkpoint and episode are loaded.
    pub run: bool,
    /// Where recent files are remembered (`None`: nowhere).
    pub recent_file: Option<PathBuf>,
    /// After the first run, run again with this seed and open the Compare tab.
    pub compare_seed: Option<u64>,
    /// Tab to open.
    pub tab: Option<Tab>,
}

/// What a checkpoint says about itself.
#[derive(Debug, Clone)]
struct CheckpointInfo {
    path: PathBuf,
    preset: String,
    formulation: Formulation,
    modalities: Vec<Modality>,
    observation: Vec<Modality>,
    tasks: Vec<String>,
    step: u64,
    steps_per_stream: usize,
    context_noise_beta: f64,
}

fn read_checkpoint(path: &Path) -> Result<CheckpointInfo, String> {
    let c = Checkpoint::load(path).map_err(|e| e.to_string())?;
    Ok(CheckpointInfo {
        path: path.to_path_buf(),
        preset: c.config.preset.clone(),
        formulation: c.config.objective.formulation,
        modalities: c.config.modalities(),
        observation: c.config.model.observation.clone(),
        tasks: c.tasks.clone(),
        step: c.state.step,
        steps_per_stream: c.config.sampling.steps_per_stream,
        context_noise_beta: c.config.objective.context_noise_beta,
    })
}

/// The selected episode, decoded once: the scrubber's frames and every run's batch.
#[derive(Debug, Clone)]
struct LoadedEpisode {
    path: PathBuf,
    episode: Arc<Episode>,
}

impl LoadedEpisode {
    fn read(path: &Path) -> Result<Self, String> {
        let episode = Arc::new(read_episode(path).map_err(|e| e.to_string())?);
        Ok(Self { path: path.to_path_buf(), episode })
    }

    fn last_frame(&self) -> usize {
        self.episode.frames.len().saturating_sub(1)
    }
}

/// Everything one run was asked for.
#[derive(Debug, Clone)]
struct RunSettings {
    checkpoint: Option<PathBuf>,
    episode: LoadedEpisode,
    frame: usize,
    formulation: Formulation,
    /// `None`: the checkpoint's (or preset's) own list.
    modalities: Option<Vec<Modality>>,
    steps: usize,
    seed: u64,
    x_tau: bool,
    attention: AttentionSteps,
}

impl RunSettings {
    fn model_args(&self) -> ModelArgs {
        let list = self.modalities.as_deref().map(|l| names(l, ","));
        ModelArgs::new(self.checkpoint.clone(), "tiny", Some(self.formulation.name().to_string())).with_modalities(list)
    }

    fn label(&self) -> String {
        let name = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        format!(
            "{} · {} f{} · {} · {} · {} steps · seed {}",
            self.checkpoint.as_deref().map_or("random init".to_string(), name),
            name(&self.episode.path),
            self.frame,
            self.formulation.name(),
            self.modalities.as_deref().map_or("its modalities".into(), |l| names(l, ">")),
            self.steps,
            self.seed
        )
    }
}

/// A run's pictures with what produced them.
#[derive(Debug)]
struct FinishedRun {
    id: usize,
    settings: RunSettings,
    record: RunRecord,
    secs: f64,
}

#[derive(Debug)]
enum RunOutcome {
    Done(Box<RunRecord>, f64),
    Cancelled(usize),
    Failed(String),
}

fn sample_run(s: &RunSettings, control: Arc<RunControl>) -> RunOutcome {
    let go = || -> anyhow::Result<RunOutcome> {
        let (model, tasks) = crate::cli::load_model(&s.model_args())?;
        let ep = &s.episode;
        let batch = frame_batch(&ep.episode, &ep.path, s.frame, &model.config().model, &tasks, &Device::Cpu)?;
        let mut opts = SampleOptions::from_config(&model, s.seed);
        opts.steps_per_stream = s.steps;
        let mut rec = StepRecorder::new(&model, &batch, s.steps, control)?;
        rec.keep_x_tau = s.x_tau;
        rec.attention = s.attention;
        rec.set_action_names(ep.episode.meta.joint_names.clone());
        let t = Instant::now();
        match sample(&model, &batch.obs, opts, &mut rec) {
            Ok(_) => {}
            Err(ModarError::Cancelled { global_step }) => return Ok(RunOutcome::Cancelled(global_step)),
            Err(e) => return Err(e.into()),
        }
        let secs = t.elapsed().as_secs_f64();
        anyhow::ensure!(rec.failures() == 0, "{} denoising events could not be drawn", rec.failures());
        Ok(RunOutcome::Done(Box::new(rec.finish()), secs))
    };
    go().unwrap_or_else(|e| RunOutcome::Failed(format!("{e:#}")))
}

/// Logs the same inference (same settings and seed, so the same numbers) to Rerun.
fn hand_over(s: &RunSettings, sink: SinkArgs) -> Result<String, String> {
    let obs = ObservationArgs {
        episode: s.episode.path.clone(),
        frame: s.frame,
        no_x_tau: !s.x_tau,
        attention: s.attention,
        urdf: None,
    };
    let saved = sink.save.clone();
    crate::inspect::log_to(&sink, &s.model_args(), &obs, Some(s.steps), s.seed).map_err(|e| format!("{e:#}"))?;
    Ok(match saved {
        Some(p) => format!("saved {} (open it with `rerun {}`)", p.display(), p.display()),
        None => "streamed the run to the Rerun viewer".into(),
    })
}

#[derive(Debug)]
struct ActiveRun {
    task: Task<RunOutcome>,
    settings: RunSettings,
    control: Arc<RunControl>,
}

/// The central panel's views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Tab {
    Steps,
    Attention,
    Compare,
}

#[derive(Debug, Clone, PartialEq)]
enum Message {
    Info(String),
    Error(String),
}

/// The workbench.
pub struct Workbench {
    recent_file: Option<PathBuf>,
    recent: Recent,
    checkpoint_text: String,
    checkpoint: Option<CheckpointInfo>,
    checkpoint_task: Option<Task<Result<CheckpointInfo, String>>>,
    folder_text: String,
    episodes: Vec<EpisodeEntry>,
    folder_task: Option<Task<Result<Vec<EpisodeEntry>, String>>>,
    want_episode: Option<String>,
    selected: Option<usize>,
    episode: Option<LoadedEpisode>,
    episode_task: Option<Task<Result<LoadedEpisode, String>>>,
    frame: usize,
    formulation: Formulation,
    modalities: Vec<(Modality, bool)>,
    steps: usize,
    seed: u64,
    x_tau: bool,
    attention: AttentionSteps,
    active: Option<ActiveRun>,
    runs: Vec<FinishedRun>,
    next_id: usize,
    shown: Option<usize>,
    compare: Option<usize>,
    step: usize,
    show_x_tau: bool,
    show_occluded: bool,
    tab: Tab,
    layer: usize,
    attention_stream: Option<Stream>,
    textures: Textures,
    message: Option<Message>,
    handover: Option<Task<Result<String, String>>>,
    rrd_path: String,
    pending_run: bool,
    then_seed: Option<u64>,
    /// Loads asked for at startup, begun in the first UI pass (which has the context).
    boot: bool,
    /// Longest UI pass while a run was going (seconds): the responsiveness measure.
    pub longest_pass_during_run: f64,
}

impl std::fmt::Debug for Workbench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workbench").field("runs", &self.runs.len()).field("message", &self.message).finish()
    }
}

impl Workbench {
    pub fn new(startup: Startup) -> Self {
        let recent = Recent::load(startup.recent_file.as_deref());
        let mut wb = Self {
            recent_file: startup.recent_file.clone(),
            checkpoint_text: String::new(),
            checkpoint: None,
            checkpoint_task: None,
            folder_text: String::new(),
            episodes: Vec::new(),
            folder_task: None,
            want_episode: startup.episode.clone(),
            selected: None,
            episode: None,
            episode_task: None,
            frame: startup.frame,
            formulation: Formulation::ModAr,
            modalities: Vec::new(),
            steps: 8,
            seed: 0,
            x_tau: true,
            attention: AttentionSteps::Last,
            active: None,
            runs: Vec::new(),
            next_id: 1,
            shown: None,
            compare: None,
            step: 0,
            show_x_tau: false,
            show_occluded: true,
            tab: startup.tab.unwrap_or(Tab::Steps),
            layer: 0,
            attention_stream: None,
            textures: Textures::default(),
            message: None,
            handover: None,
            rrd_path: "out/workbench.rrd".into(),
            pending_run: startup.run,
            boot: true,
            then_seed: startup.compare_seed,
            longest_pass_during_run: 0.0,
            recent,
        };
        for c in startup.checkpoints.iter().rev() {
            Recent::push(&mut wb.recent.checkpoints, &absolute(c));
        }
        if let Some(c) = startup.checkpoints.first() {
            wb.checkpoint_text = c.display().to_string();
        }
        let folder = startup.episodes.clone().or_else(|| {
            // A path given as --episode alone: list its folder.
            startup
                .episode
                .as_ref()
                .map(PathBuf::from)
                .filter(|p| p.is_file())
                .and_then(|p| p.parent().map(Path::to_path_buf))
        });
        if let Some(dir) = folder {
            wb.folder_text = dir.display().to_string();
        }
        wb
    }

    // ---- what the screenshot reads ----

    /// Something is loading or running.
    pub fn busy(&self) -> bool {
        self.active.is_some()
            || self.loading()
            || self.handover.is_some()
            || self.pending_run
            || self.boot
            || (self.then_seed.is_some() && self.runs.is_empty() && !matches!(self.message, Some(Message::Error(_))))
    }

    // ---- actions ----

    fn load_checkpoint(&mut self, ctx: &egui::Context) {
        let text = self.checkpoint_text.trim().to_string();
        if text.is_empty() {
            self.checkpoint = None;
            return;
        }
        let path = PathBuf::from(&text);
        self.checkpoint_task = Some(Task::spawn(ctx, move || read_checkpoint(&path), |p| Err(format!("panic: {p}"))));
    }

    fn open_folder(&mut self, ctx: &egui::Context) {
        let dir = PathBuf::from(self.folder_text.trim());
        self.folder_task =
            Some(Task::spawn(ctx, move || index_dir(&dir).map_err(|e| e.to_string()), |p| Err(format!("panic: {p}"))));
    }

    fn select_episode(&mut self, ctx: &egui::Context, i: usize) {
        let Some(entry) = self.episodes.get(i) else { return };
        self.selected = Some(i);
        let path = entry.path.clone();
        self.episode_task = Some(Task::spawn(ctx, move || LoadedEpisode::read(&path), |p| Err(format!("panic: {p}"))));
    }

    fn settings(&self) -> Result<RunSettings, String> {
        if self.episode_task.is_some() {
            return Err("the episode is still loading".into());
        }
        let Some(episode) = self.episode.clone() else {
            return Err("choose an episode first (open a folder and click one)".into());
        };
        let chosen: Vec<Modality> = self.modalities.iter().filter(|m| m.1).map(|m| m.0).collect();
        if !self.modalities.is_empty() && chosen.is_empty() && self.formulation != Formulation::ActionOnly {
            return Err("choose at least one modality (or the action-only formulation)".into());
        }
        // Nothing listed: no checkpoint was read; the model's own list applies.
        let modalities = (!self.modalities.is_empty()).then_some(chosen);
        let text = self.checkpoint_text.trim();
        Ok(RunSettings {
            checkpoint: (!text.is_empty()).then(|| PathBuf::from(text)),
            episode,
            frame: self.frame,
            formulation: self.formulation,
            modalities,
            steps: self.steps,
            seed: self.seed,
            x_tau: self.x_tau,
            attention: self.attention,
        })
    }

    fn start_run(&mut self, ctx: &egui::Context) {
        if self.active.is_some() {
            return;
        }
        let settings = match self.settings() {
            Ok(s) => s,
            Err(e) => {
                self.message = Some(Message::Error(e));
                return;
            }
        };
        self.message = None;
        let control = Arc::new(RunControl::default());
        let (c, s) = (control.clone(), settings.clone());
        let task = Task::spawn(ctx, move || sample_run(&s, c), |p| RunOutcome::Failed(format!("panic: {p}")));
        self.active = Some(ActiveRun { task, settings, control });
    }

    fn cancel_run(&mut self) {
        if let Some(a) = &self.active {
            a.control.cancel.store(true, Ordering::Relaxed);
        }
    }

    fn start_handover(&mut self, ctx: &egui::Context, save: bool) {
        let Some(run) = self.shown_run() else {
            self.message = Some(Message::Error("run an inference first: the hand-over repeats the shown run".into()));
            return;
        };
        let settings = run.settings.clone();
        let sink = if save {
            SinkArgs { save: Some(PathBuf::from(self.rrd_path.trim())), spawn: false, connect: None }
        } else {
            SinkArgs { save: None, spawn: true, connect: None }
        };
        self.handover = Some(Task::spawn(ctx, move || hand_over(&settings, sink), |p| Err(format!("panic: {p}"))));
    }

    fn remember(&mut self) {
        if let Err(e) = self.recent.save(self.recent_file.as_deref()) {
            self.message = Some(Message::Error(format!(
                "could not save the recent-files list {}: {e}",
                self.recent_file.as_deref().map(|p| p.display().to_string()).unwrap_or_default()
            )));
        }
    }

    fn poll(&mut self, ctx: &egui::Context) {
        if let Some(r) = self.checkpoint_task.as_mut().and_then(Task::poll) {
            self.checkpoint_task = None;
            match r {
                Ok(info) => {
                    Recent::push(&mut self.recent.checkpoints, &absolute(&info.path));
                    self.remember();
                    self.formulation = info.formulation;
                    self.steps = info.steps_per_stream;
                    self.modalities = info.modalities.iter().map(|&m| (m, true)).collect();
                    self.checkpoint = Some(info);
                }
                Err(e) => {
                    self.checkpoint = None;
                    self.fail(e);
                }
            }
        }
        if let Some(r) = self.folder_task.as_mut().and_then(Task::poll) {
            self.folder_task = None;
            match r {
                Ok(entries) => {
                    Recent::push(&mut self.recent.folders, &absolute(Path::new(self.folder_text.trim())));
                    self.remember();
                    self.episodes = entries;
                    self.selected = None;
                    let want = self.want_episode.take();
                    let pick = want
                        .as_deref()
                        .and_then(|w| {
                            self.episodes.iter().position(|e| {
                                e.path.file_name().is_some_and(|n| n.to_string_lossy() == w)
                                    || e.path.file_stem().is_some_and(|n| n.to_string_lossy() == w)
                                    || e.path == Path::new(w)
                            })
                        })
                        .or((!self.episodes.is_empty()).then_some(0));
                    if let Some(i) = pick {
                        self.select_episode(ctx, i);
                    }
                }
                Err(e) => self.fail(e),
            }
        }
        if let Some(r) = self.episode_task.as_mut().and_then(Task::poll) {
            self.episode_task = None;
            match r {
                Ok(ep) => {
                    self.frame = self.frame.min(ep.last_frame());
                    self.episode = Some(ep);
                }
                Err(e) => self.fail(e),
            }
        }
        if let Some(outcome) = self.active.as_mut().and_then(|a| a.task.poll())
            && let Some(a) = self.active.take()
        {
            match outcome {
                RunOutcome::Done(record, secs) => {
                    let id = self.next_id;
                    self.next_id += 1;
                    // Open on the result; the slider and arrow keys go back through the steps.
                    self.step = record.steps.saturating_sub(1);
                    self.runs.push(FinishedRun { id, settings: a.settings, record: *record, secs });
                    if self.runs.len() > KEEP_RUNS {
                        let gone = self.runs.remove(0).id;
                        self.textures.forget_run(gone);
                        if self.compare == Some(gone) {
                            self.compare = None;
                        }
                    }
                    // The previous run stays as the comparison.
                    if let Some(prev) = self.shown {
                        self.compare = Some(prev);
                    }
                    self.shown = Some(id);
                    self.message = Some(Message::Info(format!("run #{id} finished in {secs:.2} s")));
                    if let Some(seed) = self.then_seed.take() {
                        self.seed = seed;
                        self.tab = Tab::Compare;
                        self.start_run(ctx);
                    }
                }
                RunOutcome::Cancelled(at) => {
                    self.message = Some(Message::Info(format!("run cancelled before denoising step {at}")));
                }
                RunOutcome::Failed(e) => self.message = Some(Message::Error(e)),
            }
        }
        if let Some(r) = self.handover.as_mut().and_then(Task::poll) {
            self.handover = None;
            self.message = Some(match r {
                Ok(m) => Message::Info(m),
                Err(e) => Message::Error(e),
            });
        }
        if self.pending_run && !self.loading() && self.episode.is_some() {
            self.pending_run = false;
            self.start_run(ctx);
        }
    }

    /// A checkpoint, folder or episode is being read.
    fn loading(&self) -> bool {
        self.checkpoint_task.is_some() || self.folder_task.is_some() || self.episode_task.is_some()
    }

    /// An error that also stops a run waiting to start.
    fn fail(&mut self, e: String) {
        self.pending_run = false;
        self.message = Some(Message::Error(e));
    }

    fn shown_run(&self) -> Option<&FinishedRun> {
        find_run(&self.runs, self.shown)
    }

    fn compared_run(&self) -> Option<&FinishedRun> {
        find_run(&self.runs, self.compare.filter(|c| Some(*c) != self.shown))
    }

    fn max_steps(&self) -> usize {
        self.shown_run().map_or(0, |r| r.record.steps)
    }

    fn max_frame(&self) -> usize {
        self.episode.as_ref().map_or(0, LoadedEpisode::last_frame)
    }

    fn keys(&mut self, ctx: &egui::Context) {
        // Arrow keys belong to a focused text field or slider.
        if ctx.memory(|m| m.focused().is_some()) {
            return;
        }
        let (left, right, up, down) = ctx.input(|i| {
            (
                i.key_pressed(egui::Key::ArrowLeft),
                i.key_pressed(egui::Key::ArrowRight),
                i.key_pressed(egui::Key::ArrowUp),
                i.key_pressed(egui::Key::ArrowDown),
            )
        });
        let steps = self.max_steps();
        if left {
            self.step = self.step.saturating_sub(1);
        }
        if right && self.step + 1 < steps {
            self.step += 1;
        }
        if up {
            self.frame = self.frame.saturating_sub(1);
        }
        if down && self.frame < self.max_frame() {
            self.frame += 1;
        }
    }

    // ---- the UI ----

    /// One frame of the workbench.
    pub fn ui(&mut self, ui: &mut egui::Ui) {
        let started = Instant::now();
        let ctx = ui.ctx().clone();
        if self.boot {
            self.boot = false;
            if !self.checkpoint_text.trim().is_empty() {
                self.load_checkpoint(&ctx);
            }
            if !self.folder_text.trim().is_empty() {
                self.open_folder(&ctx);
            }
        }
        self.poll(&ctx);
        self.keys(&ctx);
        egui::Panel::top("bar").show(ui, |ui| self.top_bar(ui));
        egui::Panel::left("pick").default_size(340.0).show(ui, |ui| {
            egui::ScrollArea::vertical().id_salt("pick_scroll").show(ui, |ui| self.pick_panel(ui));
        });
        egui::CentralPanel::default_margins().show(ui, |ui| {
            egui::ScrollArea::both().id_salt("main_scroll").show(ui, |ui| self.main_panel(ui));
        });
        if self.busy() {
            ctx.request_repaint_after(std::time::Duration::from_millis(50));
        }
        if self.active.is_some() {
            self.longest_pass_during_run = self.longest_pass_during_run.max(started.elapsed().as_secs_f64());
        }
    }

    fn top_bar(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        ui.horizontal(|ui| {
            ui.heading("ModAR Workbench");
            ui.separator();
            if let Some(a) = &self.active {
                let c = &a.control;
                let (done, total) = (c.done.load(Ordering::Relaxed), c.total.load(Ordering::Relaxed).max(1));
                ui.add(egui::Spinner::new());
                ui.add(
                    egui::ProgressBar::new(done as f32 / total as f32).desired_width(220.0).text(format!(
                        "denoising step {done}/{total} · {:.1} s",
                        a.task.started.elapsed().as_secs_f64()
                    )),
                );
                if ui.button("Cancel").clicked() {
                    self.cancel_run();
                }
            } else if self.loading() {
                ui.add(egui::Spinner::new());
                ui.label("loading...");
            }
            ui.separator();
            let has_run = self.shown_run().is_some();
            let idle = self.handover.is_none();
            if ui
                .add_enabled(has_run && idle, egui::Button::new("Open in Rerun"))
                .on_hover_text(
                    "Stream the shown run (same settings and seed) to a Rerun viewer; starts one if none is listening",
                )
                .clicked()
            {
                self.start_handover(&ctx, false);
            }
            ui.add(egui::TextEdit::singleline(&mut self.rrd_path).desired_width(180.0))
                .labelled_by(ui.label(".rrd path").id);
            if ui.add_enabled(has_run && idle, egui::Button::new("Save .rrd")).clicked() {
                self.start_handover(&ctx, true);
            }
            if self.handover.is_some() {
                ui.add(egui::Spinner::new());
                ui.label("logging to Rerun...");
            }
        });
        match &self.message {
            Some(Message::Error(e)) => {
                ui.colored_label(Color32::from_rgb(255, 110, 110), format!("Error: {e}"));
            }
            Some(Message::Info(m)) => {
                ui.label(m.as_str());
            }
            None => {}
        }
        ui.small("Keys: Left/Right = denoising step, Up/Down = frame (when no field has focus)");
    }

    fn pick_panel(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        ui.heading("Model");
        let hint = "path/to/checkpoint.safetensors (empty: random tiny)";
        if path_field(
            ui,
            "Checkpoint",
            hint,
            &mut self.checkpoint_text,
            "Load",
            "Recent checkpoints",
            &self.recent.checkpoints,
        ) {
            self.load_checkpoint(&ctx);
        }
        if let Some(c) = &self.checkpoint {
            ui.small(format!(
                "{} preset · trained {} · step {} · context-noise beta {}\nobserves {} · predicts {} · tasks {}",
                c.preset,
                c.formulation.name(),
                c.step,
                c.context_noise_beta,
                names(&c.observation, ", "),
                names(&c.modalities, " > "),
                c.tasks.join(", ")
            ));
        }
        ui.separator();
        ui.heading("Episodes");
        if path_field(
            ui,
            "Episode folder",
            "a folder of .mcap episodes",
            &mut self.folder_text,
            "Open",
            "Recent folders",
            &self.recent.folders,
        ) {
            self.open_folder(&ctx);
        }
        let mut clicked = None;
        egui::ScrollArea::vertical().id_salt("episodes").max_height(180.0).show(ui, |ui| {
            for (i, e) in self.episodes.iter().enumerate() {
                let name = e.path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                let text = format!(
                    "{name} · {} · {} frames · {}",
                    e.task,
                    e.frames,
                    if e.labeled { "labeled" } else { "actionless" }
                );
                if ui.selectable_label(self.selected == Some(i), text).clicked() {
                    clicked = Some(i);
                }
            }
        });
        if let Some(i) = clicked {
            self.select_episode(&ctx, i);
        }
        if let Some(ep) = &self.episode {
            let max = ep.last_frame();
            ui.add(egui::Slider::new(&mut self.frame, 0..=max).text("Frame"));
            let meta = &ep.episode.meta;
            let (h, w) = meta.image_size().unwrap_or((0, 0));
            let frame = self.frame.min(max);
            let key = format!("episode/{}/{frame}", ep.path.display());
            let task = format!("{} · {}", meta.task, if meta.labeled { "labeled" } else { "actionless" });
            if let Some(rgb) = ep.episode.frames.get(frame).and_then(|f| f.rgb.as_deref())
                && rgb.len() == h * w * 3
            {
                let tex = self.textures.get_with(&ctx, key, || egui::ColorImage::from_rgb([w, h], rgb));
                ui.add(
                    egui::Image::new(&tex)
                        .fit_to_exact_size(fit(w, h, 300.0))
                        .alt_text(format!("observation frame {frame}")),
                );
            }
            ui.small(task);
        }
        ui.separator();
        ui.heading("Sampling");
        egui::ComboBox::from_label("Formulation").selected_text(self.formulation.name()).show_ui(ui, |ui| {
            for f in [
                Formulation::ModAr,
                Formulation::Unified,
                Formulation::IndependentNoise,
                Formulation::Disjoint,
                Formulation::ActionOnly,
            ] {
                ui.selectable_value(&mut self.formulation, f, f.name());
            }
        });
        ui.label("Modalities, in generation order:");
        let mut swap = None;
        let n = self.modalities.len();
        for i in 0..n {
            ui.horizontal(|ui| {
                let (m, on) = &mut self.modalities[i];
                ui.checkbox(on, m.to_string());
                if ui.add_enabled(i > 0, egui::Button::new("up").small()).on_hover_text("earlier").clicked() {
                    swap = Some(i - 1);
                }
                if ui.add_enabled(i + 1 < n, egui::Button::new("down").small()).on_hover_text("later").clicked() {
                    swap = Some(i);
                }
            });
        }
        if let Some(i) = swap {
            self.modalities.swap(i, i + 1);
        }
        if n == 0 {
            ui.small("(load a checkpoint to choose its modalities)");
        }
        ui.horizontal(|ui| {
            ui.add(egui::DragValue::new(&mut self.steps).range(1..=256)).labelled_by(ui.label("Euler steps").id);
            ui.add(egui::DragValue::new(&mut self.seed)).labelled_by(ui.label("Seed").id);
        });
        ui.checkbox(&mut self.x_tau, "Keep x_tau");
        egui::ComboBox::from_label("Attention weights")
            .selected_text(format!("{:?}", self.attention).to_lowercase())
            .show_ui(ui, |ui| {
                for a in [AttentionSteps::Off, AttentionSteps::Last, AttentionSteps::Ends, AttentionSteps::All] {
                    ui.selectable_value(&mut self.attention, a, format!("{a:?}").to_lowercase());
                }
            });
        ui.horizontal(|ui| {
            let running = self.active.is_some();
            if ui.add_enabled(!running, egui::Button::new(RichText::new("Run").strong())).clicked() {
                self.start_run(&ctx);
            }
            if running && ui.button("Cancel run").clicked() {
                self.cancel_run();
            }
        });
    }

    fn main_panel(&mut self, ui: &mut egui::Ui) {
        if self.runs.is_empty() {
            ui.label("No run yet: load a checkpoint, pick an episode and a frame, and press Run.");
            return;
        }
        ui.horizontal(|ui| {
            let label = |r: &FinishedRun| format!("#{} {}", r.id, r.settings.label());
            let current = self.shown_run().map(label).unwrap_or_default();
            let l = ui.label("Shown run");
            egui::ComboBox::from_id_salt("shown_run")
                .selected_text(current)
                .width(420.0)
                .show_ui(ui, |ui| {
                    for r in &self.runs {
                        ui.selectable_value(&mut self.shown, Some(r.id), label(r));
                    }
                })
                .response
                .labelled_by(l.id);
            let other = self.compared_run().map(label).unwrap_or_else(|| "none".into());
            let l = ui.label("Compare with");
            egui::ComboBox::from_id_salt("compare_run")
                .selected_text(other)
                .width(420.0)
                .show_ui(ui, |ui| {
                    ui.selectable_value(&mut self.compare, None, "none");
                    for r in &self.runs {
                        ui.selectable_value(&mut self.compare, Some(r.id), label(r));
                    }
                })
                .response
                .labelled_by(l.id);
        });
        let steps = self.max_steps();
        self.step = self.step.min(steps.saturating_sub(1));
        ui.horizontal(|ui| {
            ui.add(egui::Slider::new(&mut self.step, 0..=steps.saturating_sub(1)).text("Denoising step"));
            let last = if self.step + 1 == steps { " (x_hat = the final sample)" } else { "" };
            ui.label(format!("step {} of {steps}{last}", self.step + 1));
            ui.checkbox(&mut self.show_x_tau, "Show x_tau");
            ui.checkbox(&mut self.show_occluded, "Show occluded tracks");
        });
        ui.horizontal(|ui| {
            ui.selectable_value(&mut self.tab, Tab::Steps, "Steps");
            ui.selectable_value(&mut self.tab, Tab::Attention, "Attention");
            ui.selectable_value(&mut self.tab, Tab::Compare, "Compare");
        });
        ui.separator();
        let view = View { step: self.step, show_x_tau: self.show_x_tau, show_occluded: self.show_occluded };
        // Fields, not the methods: the views borrow the textures mutably beside the runs.
        let shown = find_run(&self.runs, self.shown);
        let compared = find_run(&self.runs, self.compare.filter(|c| Some(*c) != self.shown));
        let Some(run) = shown else { return };
        match self.tab {
            Tab::Steps => steps_view(ui, &mut self.textures, run, view),
            Tab::Attention => {
                attention_view(ui, &mut self.textures, run, view, &mut self.layer, &mut self.attention_stream)
            }
            Tab::Compare => match compared {
                Some(other) => compare_view(ui, &mut self.textures, run, other, view),
                None => {
                    ui.label("Choose a second run in `Compare with` (every new run keeps the previous one there).");
                }
            },
        }
    }
}

/// The thumbnail of one visual; tracks are drawn over the observation.
fn visual(
    ui: &mut egui::Ui,
    tex: &mut Textures,
    key: String,
    visual: &Visual,
    obs: Option<&Picture>,
    alt: String,
    view: View,
) {
    let ctx = ui.ctx().clone();
    match visual {
        Visual::Image(p) => {
            let t = tex.get(&ctx, key, p);
            ui.add(egui::Image::new(&t).fit_to_exact_size(fit(p.width, p.height, THUMB)).alt_text(alt));
        }
        Visual::Tracks(segs) => {
            let Some(obs) = obs else {
                ui.label("(no observation image)");
                return;
            };
            let run = key.split('/').next().unwrap_or_default();
            let t = tex.get(&ctx, format!("{run}/obs"), obs);
            let size = fit(obs.width, obs.height, THUMB);
            let r = ui.add(egui::Image::new(&t).fit_to_exact_size(size).alt_text(alt));
            let scale = size.x / obs.width.max(1) as f32;
            let painter = ui.painter_at(r.rect);
            for (a, b, visible) in segs {
                if !visible && !view.show_occluded {
                    continue;
                }
                let p = |q: &[f32; 2]| r.rect.min + Vec2::new(q[0], q[1]) * scale;
                let c = if *visible { VISIBLE } else { OCCLUDED };
                painter.line_segment([p(a), p(b)], egui::Stroke::new(1.5, c));
                painter.circle_filled(p(b), 1.5, c);
            }
        }
        Visual::Missing => {
            ui.label("(no picture)");
        }
        Visual::Chunk(_) => {}
    }
}

fn future_label(times: &[usize], j: usize) -> String {
    times.get(j).map_or(format!("{j}"), |t| format!("t+{t}"))
}

fn stream_header(ui: &mut egui::Ui, s: Stream, st: &modar_views::record::StepRecord, final_error: Option<f64>) {
    ui.horizontal(|ui| {
        ui.label(RichText::new(s.name()).strong().size(16.0));
        ui.label(format!(
            "phase {} · tau {:.3} · error {} · final {} {}",
            st.phase + 1,
            st.tau,
            fmt_err(st.error),
            fmt_err(final_error),
            metric(s)
        ));
    });
}

fn steps_view(ui: &mut egui::Ui, tex: &mut Textures, run: &FinishedRun, view: View) {
    let (id, record, step) = (run.id, &run.record, view.step);
    let show_x_tau = view.show_x_tau && run.settings.x_tau;
    let n = record.steps;
    let obs = record.observation.as_ref();
    for s in record.order.iter().copied() {
        let Stream::Modality(_) = s else { continue };
        let Some(rec) = record.streams.get(&s) else { continue };
        let Some(st) = rec.steps.get(step) else { continue };
        stream_header(ui, s, st, rec.final_error);
        ui.horizontal(|ui| {
            for (j, x_hat) in st.x_hat.iter().enumerate() {
                let t = future_label(&record.future_times, j);
                ui.vertical(|ui| {
                    ui.small(format!("x_hat {t}"));
                    let alt = format!("{s} {t} x_hat step {}/{n}", step + 1);
                    visual(ui, tex, format!("{id}/{s}/{step}/{j}/hat"), x_hat, obs, alt, view);
                });
                if show_x_tau && let Some(x_tau) = st.x_tau.get(j) {
                    ui.vertical(|ui| {
                        ui.small(format!("x_tau {t}"));
                        let alt = format!("{s} {t} x_tau step {}/{n}", step + 1);
                        visual(ui, tex, format!("{id}/{s}/{step}/{j}/tau"), x_tau, obs, alt, view);
                    });
                }
                if let Some(gt) = rec.ground_truth.get(j) {
                    ui.vertical(|ui| {
                        ui.small(format!("ground truth {t}"));
                        visual(ui, tex, format!("{id}/{s}/gt/{j}"), gt, obs, format!("{s} {t} ground truth"), view);
                    });
                }
                ui.add_space(8.0);
            }
        });
        ui.separator();
    }
    if let Some(actions) = record.streams.get(&Stream::Actions)
        && let Some(st) = actions.steps.get(step)
    {
        stream_header(ui, Stream::Actions, st, actions.final_error);
        let series = [("predicted", PRED, chunk(&st.x_hat))];
        action_plots(ui, "steps", &record.action_names, &series, chunk(&actions.ground_truth));
    }
}

fn attention_view(
    ui: &mut egui::Ui,
    tex: &mut Textures,
    run: &FinishedRun,
    view: View,
    layer: &mut usize,
    chosen: &mut Option<Stream>,
) {
    let ctx = ui.ctx().clone();
    let (id, record) = (run.id, &run.record);
    ui.horizontal_top(|ui| {
        ui.vertical(|ui| {
            ui.label(RichText::new("Training mask").strong());
            let t = tex.get(&ctx, format!("{id}/mask"), &record.mask);
            let size = fit(record.mask.width, record.mask.height, 360.0);
            ui.add(egui::Image::new(&t).fit_to_exact_size(size).alt_text("attention mask"));
            ui.small("rows attend to columns; white lines: segments");
            for (i, s) in record.mask_segments.iter().enumerate() {
                ui.small(format!("{}. {s}", i + 1));
            }
        });
        ui.separator();
        ui.vertical(|ui| {
            // Default: the action phase, which attends to the observation and every context.
            let Some(stream) = chosen.filter(|s| record.order.contains(s)).or(record.order.last().copied()) else {
                return;
            };
            egui::ComboBox::from_label("Phase of").selected_text(stream.name()).show_ui(ui, |ui| {
                for s in &record.order {
                    ui.selectable_value(chosen, Some(*s), s.name());
                }
            });
            let layers = record.attention_layers();
            if layers == 0 {
                ui.label("No attention weights recorded: choose `Attention weights` last, ends or all, and run again.");
                return;
            }
            *layer = (*layer).min(layers - 1);
            ui.add(egui::Slider::new(layer, 0..=layers - 1).text("Layer"));
            let Some(st) = record.streams.get(&stream).and_then(|r| r.steps.get(view.step)) else { return };
            match record.attention_at(st.phase, st.global_step, *layer) {
                Some(a) => {
                    ui.label(format!(
                        "{} phase, layer {} at denoising step {} (shown: step {}); rows: the phase's tokens",
                        stream.name(),
                        a.layer,
                        a.global_step,
                        st.global_step
                    ));
                    let t = tex.get(&ctx, format!("{id}/att/{}/{}", a.global_step, a.layer), &a.picture);
                    // Rows are few (a phase's tokens): stretch them to a readable height.
                    let size = fit(a.picture.width, a.picture.height, 520.0).max(Vec2::new(520.0, 200.0));
                    ui.add(
                        egui::Image::new(&t)
                            .maintain_aspect_ratio(false)
                            .fit_to_exact_size(size)
                            .alt_text(format!("attention weights layer {}", a.layer)),
                    );
                    ui.small(format!(
                        "keys: {}",
                        a.keys.iter().map(|(n, t)| format!("{n} ({t})")).collect::<Vec<_>>().join(" | ")
                    ));
                }
                None => {
                    ui.label("No attention weights recorded for this phase.");
                }
            }
        });
    });
}

fn compare_view(ui: &mut egui::Ui, tex: &mut Textures, a: &FinishedRun, b: &FinishedRun, view: View) {
    let step = view.step;
    let (ra, rb) = (&a.record, &b.record);
    ui.label(format!("A: #{} {}  ({:.2} s)", a.id, a.settings.label(), a.secs));
    ui.label(format!("B: #{} {}  ({:.2} s)", b.id, b.settings.label(), b.secs));
    egui::Grid::new("compare_errors").striped(true).show(ui, |ui| {
        for h in [
            "stream",
            "A final",
            "B final",
            "B - A",
            &format!("A step {}", step + 1),
            &format!("B step {}", step + 1),
            "metric",
        ] {
            ui.strong(h);
        }
        ui.end_row();
        let mut streams: Vec<Stream> = ra.order.clone();
        streams.extend(rb.order.iter().filter(|s| !ra.order.contains(s)));
        for s in streams {
            let fa = ra.streams.get(&s).and_then(|r| r.final_error);
            let fb = rb.streams.get(&s).and_then(|r| r.final_error);
            let at = |r: &RunRecord| r.streams.get(&s).and_then(|r| r.steps.get(step)).and_then(|s| s.error);
            ui.label(s.name());
            ui.label(fmt_err(fa));
            ui.label(fmt_err(fb));
            ui.label(match (fa, fb) {
                (Some(x), Some(y)) => format!("{:+.4}", y - x),
                _ => "-".into(),
            });
            ui.label(fmt_err(at(ra)));
            ui.label(fmt_err(at(rb)));
            ui.small(metric(s));
            ui.end_row();
        }
    });
    ui.separator();
    let mut order: Vec<Stream> = ra.order.clone();
    order.extend(rb.order.iter().filter(|s| !ra.order.contains(s)));
    for s in order {
        let Stream::Modality(_) = s else { continue };
        ui.label(RichText::new(s.name()).strong());
        ui.horizontal(|ui| {
            for (tag, run) in [("A", a), ("B", b)] {
                let r = &run.record;
                let Some(st) = r.streams.get(&s).and_then(|x| x.steps.get(step)) else {
                    ui.label(format!("{tag}: (no {s})"));
                    continue;
                };
                for (j, x_hat) in st.x_hat.iter().enumerate() {
                    let t = future_label(&r.future_times, j);
                    ui.vertical(|ui| {
                        ui.small(format!("{tag} x_hat {t}"));
                        let alt = format!("{tag} {s} {t} x_hat step {}", step + 1);
                        visual(
                            ui,
                            tex,
                            format!("{}/{s}/{step}/{j}/hat", run.id),
                            x_hat,
                            r.observation.as_ref(),
                            alt,
                            view,
                        );
                    });
                }
                ui.add_space(16.0);
            }
            // The truth is the same for both (one episode frame).
            if let Some(gt) = ra.streams.get(&s).or_else(|| rb.streams.get(&s)).map(|r| r.ground_truth.clone()) {
                let run = if ra.streams.contains_key(&s) { a } else { b };
                for (j, v) in gt.iter().enumerate() {
                    let t = future_label(&run.record.future_times, j);
                    ui.vertical(|ui| {
                        ui.small(format!("ground truth {t}"));
                        let key = format!("{}/{s}/gt/{j}", run.id);
                        visual(ui, tex, key, v, run.record.observation.as_ref(), format!("{s} {t} ground truth"), view);
                    });
                }
            }
        });
    }
    let pred = |r: &RunRecord| r.streams.get(&Stream::Actions).and_then(|r| r.steps.get(step)).map(|s| chunk(&s.x_hat));
    let mut series = Vec::new();
    if let Some(p) = pred(ra) {
        series.push(("A", PRED, p));
    }
    if let Some(p) = pred(rb) {
        series.push(("B", OTHER, p));
    }
    let gt = ra.streams.get(&Stream::Actions).map(|r| chunk(&r.ground_truth)).unwrap_or_default();
    ui.label(RichText::new("actions").strong());
    action_plots(ui, "compare", &ra.action_names, &series, gt);
}

/// A labelled path field with its button and a recent-files menu; true when the user
/// asks to open the path (button, Enter, or a recent entry, which replaces the text).
fn path_field(
    ui: &mut egui::Ui,
    label: &str,
    hint: &str,
    text: &mut String,
    button: &str,
    recent_title: &str,
    recent: &[String],
) -> bool {
    let l = ui.label(label);
    let r = ui.add(egui::TextEdit::singleline(text).hint_text(hint).desired_width(f32::INFINITY)).labelled_by(l.id);
    let mut open = r.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter));
    ui.horizontal(|ui| {
        open |= ui.button(button).clicked();
        let menu = egui::ComboBox::from_id_salt(recent_title).selected_text(recent_title).show_ui(ui, |ui| {
            for c in recent {
                if ui.selectable_label(false, c.as_str()).clicked() {
                    *text = c.clone();
                    open = true;
                }
            }
        });
        // Its text is not its accessible name: say it (screen readers, the tests).
        menu.response.widget_info(|| egui::WidgetInfo::labeled(egui::Role::ComboBox, true, recent_title));
    });
    open
}

/// `path` made absolute for the recent-files list (the window may start elsewhere next time).
fn absolute(path: &Path) -> String {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()).display().to_string()
}

fn find_run(runs: &[FinishedRun], id: Option<usize>) -> Option<&FinishedRun> {
    id.and_then(|id| runs.iter().find(|r| r.id == id))
}

/// Modality names joined by `sep`.
fn names(modalities: &[Modality], sep: &str) -> String {
    modalities.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(sep)
}

fn fmt_err(e: Option<f64>) -> String {
    e.map_or("-".into(), |e| format!("{e:.4}"))
}

/// Size of a `w` x `h` picture scaled to `width` points wide.
fn fit(w: usize, h: usize, width: f32) -> Vec2 {
    let s = width / w.max(1) as f32;
    Vec2::new(width, h as f32 * s)
}

fn chunk(v: &[Visual]) -> Vec<Vec<f32>> {
    match v.first() {
        Some(Visual::Chunk(c)) => c.clone(),
        _ => Vec::new(),
    }
}

/// One small plot per joint: each series against the demonstration.
fn action_plots(
    ui: &mut egui::Ui,
    id: &str,
    names: &[String],
    series: &[(&str, Color32, Vec<Vec<f32>>)],
    truth: Vec<Vec<f32>>,
) {
    ui.horizontal(|ui| {
        for (name, color, _) in series {
            ui.colored_label(*color, format!("— {name}"));
        }
        if !truth.is_empty() {
            ui.colored_label(TRUTH, "— demonstration");
        }
        ui.small("(per joint, over the 16-step chunk)");
    });
    let points = |c: &[Vec<f32>], j: usize| -> PlotPoints<'static> {
        c.iter().enumerate().filter_map(|(t, row)| row.get(j).map(|v| [t as f64, *v as f64])).collect::<Vec<_>>().into()
    };
    egui::Grid::new(format!("{id}_joints")).spacing([6.0, 6.0]).show(ui, |ui| {
        for (j, name) in names.iter().enumerate() {
            ui.vertical(|ui| {
                ui.small(name);
                Plot::new(format!("{id}_joint_{j}"))
                    .width(150.0)
                    .height(90.0)
                    .show_axes([false, true])
                    .allow_zoom(false)
                    .allow_drag(false)
                    .allow_scroll(false)
                    .show(ui, |p| {
                        for (name, color, c) in series {
                            p.line(Line::new(*name, points(c, j)).color(*color).width(1.5));
                        }
                        if !truth.is_empty() {
                            p.line(Line::new("demonstration", points(&truth, j)).color(TRUTH).width(1.5));
                        }
                    });
            });
            if j % 7 == 6 {
                ui.end_row();
            }
        }
    });
}

/// What the tests read.
#[cfg(test)]
impl Workbench {
    pub fn running(&self) -> bool {
        self.active.is_some()
    }

    pub fn error(&self) -> Option<&str> {
        match &self.message {
            Some(Message::Error(e)) => Some(e),
            _ => None,
        }
    }

    pub fn step(&self) -> usize {
        self.step
    }

    pub fn frame(&self) -> usize {
        self.frame
    }

    /// Final errors of the shown run, by stream name.
    pub fn shown_errors(&self) -> Vec<(String, Option<f64>)> {
        self.shown_run()
            .map(|r| r.record.order.iter().map(|s| (s.name().to_string(), r.record.streams[s].final_error)).collect())
            .unwrap_or_default()
    }

    pub fn runs(&self) -> usize {
        self.runs.len()
    }
}
