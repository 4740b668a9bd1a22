//! The workbench: its state in parts ([`state`]), the panels that draw it and return
//! commands, and the loop of one `egui::Ui` pass: poll finished work, handle keys, draw
//! the panels, apply their commands.

mod attention;
mod central;
mod compare;
mod pick;
mod plots;
mod runs;
mod state;
mod steps;
mod top_bar;
mod widgets;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use eframe::egui;
use modar_core::data::index_dir;
use modar_views::record::RunControl;

use self::runs::{ActiveRun, LoadedEpisode, RunOutcome, RunSettings, log_to_rerun, read_checkpoint, sample_run};
use self::state::{Command, EpisodePick, Jobs, Message, ModelPick, Runs, Sampling, ViewState};
use self::widgets::{Textures, absolute};
use super::recent::Recent;
use super::task::Task;
use crate::session::Sink;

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
    /// Where runs compute.
    pub device: modar_core::device::DeviceChoice,
}

/// The central panel's views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Tab {
    Steps,
    Attention,
    Compare,
}

/// The workbench.
pub struct Workbench {
    recent_file: Option<PathBuf>,
    recent: Recent,
    model: ModelPick,
    episodes: EpisodePick,
    sampling: Sampling,
    jobs: Jobs,
    runs: Runs,
    view: ViewState,
    textures: Textures,
    message: Option<Message>,
    rrd_path: String,
    /// Run once the checkpoint and episode are loaded (startup's `run`).
    pending_run: bool,
    /// After the next run, run again with this seed and open Compare.
    then_seed: Option<u64>,
    device: modar_core::device::DeviceChoice,
    /// Loads asked for at startup, begun in the first UI pass (which has the context).
    boot: bool,
    /// Longest UI pass while a run was going (seconds): the responsiveness measure.
    pub longest_pass_during_run: f64,
    /// The viser view of a run, serving while the window lives ("Open in viser").
    viser: Option<modar_views::viser::Viser>,
}

impl std::fmt::Debug for Workbench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workbench").field("runs", &self.runs.list.len()).field("message", &self.message).finish()
    }
}

/// Port of the workbench's viser view.
const VISER_PORT: u16 = 8080;

fn panicked<T>(p: String) -> Result<T, String> {
    Err(format!("panic: {p}"))
}

impl Workbench {
    pub fn new(startup: Startup) -> Self {
        let mut recent = Recent::load(startup.recent_file.as_deref());
        for c in startup.checkpoints.iter().rev() {
            Recent::push(&mut recent.checkpoints, &absolute(c));
        }
        let model = ModelPick {
            text: startup.checkpoints.first().map(|c| c.display().to_string()).unwrap_or_default(),
            info: None,
        };
        let folder = startup.episodes.clone().or_else(|| {
            // A path given as --episode alone: list its folder.
            startup
                .episode
                .as_ref()
                .map(PathBuf::from)
                .filter(|p| p.is_file())
                .and_then(|p| p.parent().map(Path::to_path_buf))
        });
        let episodes = EpisodePick {
            folder_text: folder.map(|d| d.display().to_string()).unwrap_or_default(),
            want: startup.episode.clone(),
            frame: startup.frame,
            ..EpisodePick::default()
        };
        Self {
            recent_file: startup.recent_file.clone(),
            recent,
            model,
            episodes,
            sampling: Sampling::default(),
            jobs: Jobs::default(),
            runs: Runs::default(),
            view: ViewState::new(startup.tab.unwrap_or(Tab::Steps)),
            textures: Textures::default(),
            message: None,
            rrd_path: "out/workbench.rrd".into(),
            pending_run: startup.run,
            then_seed: startup.compare_seed,
            device: startup.device,
            boot: true,
            longest_pass_during_run: 0.0,
            viser: None,
        }
    }

    /// Something is loading or running.
    pub fn busy(&self) -> bool {
        self.jobs.run.is_some()
            || self.jobs.loading()
            || self.jobs.handover.is_some()
            || self.jobs.viser.is_some()
            || self.pending_run
            || self.boot
            || (self.then_seed.is_some()
                && self.runs.list.is_empty()
                && !matches!(self.message, Some(Message::Error(_))))
    }

    /// One frame of the workbench.
    pub fn ui(&mut self, ui: &mut egui::Ui) {
        let started = Instant::now();
        let ctx = ui.ctx().clone();
        if self.boot {
            self.boot = false;
            if !self.model.text.trim().is_empty() {
                self.apply(&ctx, Command::LoadCheckpoint);
            }
            if !self.episodes.folder_text.trim().is_empty() {
                self.apply(&ctx, Command::OpenFolder);
            }
        }
        self.poll(&ctx);
        self.keys(&ctx);
        let mut commands = Vec::new();
        egui::Panel::top("bar").show(ui, |ui| {
            let has_run = self.runs.shown_run().is_some();
            commands.extend(top_bar::show(ui, &self.jobs, has_run, &mut self.rrd_path, self.message.as_ref()));
        });
        egui::Panel::left("pick").default_size(340.0).show(ui, |ui| {
            egui::ScrollArea::vertical().id_salt("pick_scroll").show(ui, |ui| {
                let running = self.jobs.run.is_some();
                let (m, e, s) = (&mut self.model, &mut self.episodes, &mut self.sampling);
                commands.extend(pick::show(ui, m, e, s, &self.recent, &mut self.textures, running));
            });
        });
        egui::CentralPanel::default_margins().show(ui, |ui| {
            egui::ScrollArea::both().id_salt("main_scroll").show(ui, |ui| {
                central::show(ui, &mut self.runs, &mut self.view, &mut self.textures);
            });
        });
        for c in commands {
            self.apply(&ctx, c);
        }
        if self.busy() {
            ctx.request_repaint_after(std::time::Duration::from_millis(50));
        }
        if self.jobs.run.is_some() {
            self.longest_pass_during_run = self.longest_pass_during_run.max(started.elapsed().as_secs_f64());
        }
    }

    /// Carries out one command: starts (or cancels) work off the UI thread.
    fn apply(&mut self, ctx: &egui::Context, command: Command) {
        match command {
            Command::LoadCheckpoint => {
                let text = self.model.text.trim().to_string();
                if text.is_empty() {
                    self.model.info = None;
                    return;
                }
                let path = PathBuf::from(&text);
                self.jobs.checkpoint = Some(Task::spawn(ctx, move || read_checkpoint(&path), panicked));
            }
            Command::OpenFolder => {
                let dir = PathBuf::from(self.episodes.folder_text.trim());
                self.jobs.folder = Some(Task::spawn(ctx, move || index_dir(&dir).map_err(|e| e.to_string()), panicked));
            }
            Command::SelectEpisode(i) => {
                let Some(entry) = self.episodes.entries.get(i) else { return };
                self.episodes.selected = Some(i);
                let path = entry.path.clone();
                self.jobs.episode = Some(Task::spawn(ctx, move || LoadedEpisode::read(&path), panicked));
            }
            Command::Run => self.start_run(ctx),
            Command::CancelRun => {
                if let Some(a) = &self.jobs.run {
                    a.control.cancel.store(true, Ordering::Relaxed);
                }
            }
            Command::HandOver { save } => {
                let Some(run) = self.runs.shown_run() else {
                    self.message =
                        Some(Message::Error("run an inference first: the hand-over repeats the shown run".into()));
                    return;
                };
                let settings = run.settings.clone();
                let sink = if save {
                    Sink { save: Some(PathBuf::from(self.rrd_path.trim())), ..Sink::default() }
                } else {
                    Sink { spawn: true, ..Sink::default() }
                };
                self.jobs.handover = Some(Task::spawn(ctx, move || log_to_rerun(&settings, sink), panicked));
            }
            Command::OpenViser => {
                let Some(run) = self.runs.shown_run() else {
                    self.message = Some(Message::Error("run an inference first: viser shows the shown run".into()));
                    return;
                };
                let spec = run.settings.run_spec();
                // Replace a running view (its port is then free again).
                self.viser = None;
                self.jobs.viser = Some(Task::spawn(
                    ctx,
                    move || crate::session::viser::open(&spec, VISER_PORT).map_err(|e| format!("{e:#}")),
                    panicked,
                ));
            }
        }
    }

    /// The next run's settings, or why it cannot start.
    fn settings(&self) -> Result<RunSettings, String> {
        if self.jobs.episode.is_some() {
            return Err("the episode is still loading".into());
        }
        let Some(episode) = self.episodes.episode.clone() else {
            return Err("choose an episode first (open a folder and click one)".into());
        };
        let s = &self.sampling;
        let chosen: Vec<_> = s.modalities.iter().filter(|m| m.1).map(|m| m.0).collect();
        if !s.modalities.is_empty() && chosen.is_empty() && s.formulation != modar_core::Formulation::ActionOnly {
            return Err("choose at least one modality (or the action-only formulation)".into());
        }
        // Nothing listed: no checkpoint was read; the model's own list applies.
        let modalities = (!s.modalities.is_empty()).then_some(chosen);
        let text = self.model.text.trim();
        Ok(RunSettings {
            checkpoint: (!text.is_empty()).then(|| PathBuf::from(text)),
            episode,
            frame: self.episodes.frame,
            formulation: s.formulation,
            modalities,
            steps: s.steps,
            seed: s.seed,
            context_tau: s.context_tau,
            x_tau: s.x_tau,
            attention: s.attention,
            device: self.device,
        })
    }

    fn start_run(&mut self, ctx: &egui::Context) {
        if self.jobs.run.is_some() {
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
        self.jobs.run = Some(ActiveRun { task, settings, control });
    }

    fn remember(&mut self) {
        if let Err(e) = self.recent.save(self.recent_file.as_deref()) {
            self.message = Some(Message::Error(format!(
                "could not save the recent-files list {}: {e}",
                self.recent_file.as_deref().map(|p| p.display().to_string()).unwrap_or_default()
            )));
        }
    }

    /// Takes in whatever work finished since the last frame.
    fn poll(&mut self, ctx: &egui::Context) {
        if let Some(r) = self.jobs.checkpoint.as_mut().and_then(Task::poll) {
            self.jobs.checkpoint = None;
            match r {
                Ok(info) => {
                    Recent::push(&mut self.recent.checkpoints, &absolute(&info.path));
                    self.remember();
                    self.sampling.formulation = info.formulation;
                    self.sampling.steps = info.steps_per_stream;
                    self.sampling.context_tau = info.context_tau;
                    self.sampling.modalities = info.modalities.iter().map(|&m| (m, true)).collect();
                    self.model.info = Some(info);
                }
                Err(e) => {
                    self.model.info = None;
                    self.fail(e);
                }
            }
        }
        if let Some(r) = self.jobs.folder.as_mut().and_then(Task::poll) {
            self.jobs.folder = None;
            match r {
                Ok(entries) => {
                    Recent::push(&mut self.recent.folders, &absolute(Path::new(self.episodes.folder_text.trim())));
                    self.remember();
                    let e = &mut self.episodes;
                    e.entries = entries;
                    e.selected = None;
                    let want = e.want.take();
                    let pick = want
                        .as_deref()
                        .and_then(|w| {
                            e.entries.iter().position(|e| {
                                e.path.file_name().is_some_and(|n| n.to_string_lossy() == w)
                                    || e.path.file_stem().is_some_and(|n| n.to_string_lossy() == w)
                                    || e.path == Path::new(w)
                            })
                        })
                        .or((!e.entries.is_empty()).then_some(0));
                    if let Some(i) = pick {
                        self.apply(ctx, Command::SelectEpisode(i));
                    }
                }
                Err(e) => self.fail(e),
            }
        }
        if let Some(r) = self.jobs.episode.as_mut().and_then(Task::poll) {
            self.jobs.episode = None;
            match r {
                Ok(ep) => {
                    self.episodes.frame = self.episodes.frame.min(ep.last_frame());
                    self.episodes.episode = Some(ep);
                }
                Err(e) => self.fail(e),
            }
        }
        if let Some(outcome) = self.jobs.run.as_mut().and_then(|a| a.task.poll())
            && let Some(a) = self.jobs.run.take()
        {
            match outcome {
                RunOutcome::Done(record, secs) => {
                    // Open on the result; the slider and arrow keys go back through the steps.
                    self.view.step = record.steps.saturating_sub(1);
                    let id = self.runs.add(a.settings, *record, secs, &mut self.textures);
                    self.message = Some(Message::Info(format!("run #{id} finished in {secs:.2} s")));
                    if let Some(seed) = self.then_seed.take() {
                        self.sampling.seed = seed;
                        self.view.tab = Tab::Compare;
                        self.start_run(ctx);
                    }
                }
                RunOutcome::Cancelled(at) => {
                    self.message = Some(Message::Info(format!("run cancelled before denoising step {at}")));
                }
                RunOutcome::Failed(e) => self.message = Some(Message::Error(e)),
            }
        }
        if let Some(r) = self.jobs.viser.as_mut().and_then(Task::poll) {
            self.jobs.viser = None;
            match r {
                Ok(v) => {
                    self.message = Some(Message::Info(format!("viser: open {} in a browser", v.url())));
                    self.viser = Some(v);
                }
                Err(e) => self.message = Some(Message::Error(e)),
            }
        }
        if let Some(r) = self.jobs.handover.as_mut().and_then(Task::poll) {
            self.jobs.handover = None;
            self.message = Some(match r {
                Ok(m) => Message::Info(m),
                Err(e) => Message::Error(e),
            });
        }
        if self.pending_run && !self.jobs.loading() && self.episodes.episode.is_some() {
            self.pending_run = false;
            self.start_run(ctx);
        }
    }

    /// An error that also stops a run waiting to start.
    fn fail(&mut self, e: String) {
        self.pending_run = false;
        self.message = Some(Message::Error(e));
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
        let steps = self.runs.shown_run().map_or(0, |r| r.record.steps);
        let v = &mut self.view;
        if left {
            v.step = v.step.saturating_sub(1);
        }
        if right && v.step + 1 < steps {
            v.step += 1;
        }
        let e = &mut self.episodes;
        if up {
            e.frame = e.frame.saturating_sub(1);
        }
        if down && e.frame < e.max_frame() {
            e.frame += 1;
        }
    }
}

/// What the tests read.
#[cfg(test)]
impl Workbench {
    pub fn running(&self) -> bool {
        self.jobs.run.is_some()
    }

    /// Where the viser view of "Open in viser" serves, while it does.
    pub fn viser_url(&self) -> Option<&str> {
        self.viser.as_ref().map(|v| v.url())
    }

    pub fn error(&self) -> Option<&str> {
        match &self.message {
            Some(Message::Error(e)) => Some(e),
            _ => None,
        }
    }

    pub fn step(&self) -> usize {
        self.view.step
    }

    pub fn frame(&self) -> usize {
        self.episodes.frame
    }

    /// The context noise the next run samples with (the "Context tau" field).
    pub fn context_tau(&self) -> f64 {
        self.sampling.context_tau
    }

    /// Final errors of the shown run, by stream name.
    pub fn shown_errors(&self) -> Vec<(String, Option<f64>)> {
        self.runs
            .shown_run()
            .map(|r| r.record.order.iter().map(|s| (s.name().to_string(), r.record.streams[s].final_error)).collect())
            .unwrap_or_default()
    }

    pub fn runs(&self) -> usize {
        self.runs.list.len()
    }
}
