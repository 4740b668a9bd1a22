//! The workbench's state, in parts that the panels borrow separately, and the commands
//! panels return instead of starting work from drawing code.

use modar_core::data::EpisodeEntry;
use modar_core::{Formulation, Modality, Stream};
use modar_views::rerun_log::AttentionSteps;

use super::super::task::Task;
use super::Tab;
use super::runs::{ActiveRun, CheckpointInfo, FinishedRun, LoadedEpisode, RunSettings};
use super::widgets::{Textures, View};

/// Finished runs kept for showing and comparing (the oldest goes first).
const KEEP_RUNS: usize = 6;

/// What a panel asks for; the workbench applies them once per frame, after drawing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Command {
    /// Read the checkpoint named in the checkpoint field.
    LoadCheckpoint,
    /// List the episodes of the folder named in the folder field.
    OpenFolder,
    /// Decode episode `i` of the listing.
    SelectEpisode(usize),
    /// Start a run with the current settings.
    Run,
    CancelRun,
    /// Log the shown run to Rerun again: into the .rrd file (`save`) or a viewer.
    HandOver {
        save: bool,
    },
    /// Show the shown run in the viser browser view (a subprocess kept while the window
    /// lives; a second one replaces the first).
    OpenViser,
}

#[derive(Debug, Clone, PartialEq)]
pub(super) enum Message {
    Info(String),
    Error(String),
}

/// The model to inspect: the checkpoint field and what the checkpoint says.
#[derive(Debug, Default)]
pub(super) struct ModelPick {
    pub text: String,
    pub info: Option<CheckpointInfo>,
}

/// The episodes: the folder field, its listing, the selected episode and frame.
#[derive(Debug, Default)]
pub(super) struct EpisodePick {
    pub folder_text: String,
    pub entries: Vec<EpisodeEntry>,
    /// The episode to select once the folder is listed (from the command line).
    pub want: Option<String>,
    pub selected: Option<usize>,
    pub episode: Option<LoadedEpisode>,
    pub frame: usize,
}

impl EpisodePick {
    pub fn max_frame(&self) -> usize {
        self.episode.as_ref().map_or(0, LoadedEpisode::last_frame)
    }
}

/// How the next run samples.
#[derive(Debug)]
pub(super) struct Sampling {
    pub formulation: Formulation,
    /// The model's modalities in generation order, each on or off.
    pub modalities: Vec<(Modality, bool)>,
    pub steps: usize,
    pub seed: u64,
    /// Flow time finished streams are re-embedded at as context (1 = clean; below 1
    /// mixed with fresh noise: context noise at inference).
    pub context_tau: f64,
    pub x_tau: bool,
    pub attention: AttentionSteps,
}

impl Default for Sampling {
    fn default() -> Self {
        Self {
            formulation: Formulation::ModAr,
            modalities: Vec::new(),
            steps: 8,
            seed: 0,
            context_tau: 1.0,
            x_tau: true,
            attention: AttentionSteps::Last,
        }
    }
}

/// Work in flight off the UI thread.
#[derive(Debug, Default)]
pub(super) struct Jobs {
    pub checkpoint: Option<Task<Result<CheckpointInfo, String>>>,
    pub folder: Option<Task<Result<Vec<EpisodeEntry>, String>>>,
    pub episode: Option<Task<Result<LoadedEpisode, String>>>,
    pub run: Option<ActiveRun>,
    pub handover: Option<Task<Result<String, String>>>,
    pub viser: Option<Task<Result<modar_views::viser::Viser, String>>>,
}

impl Jobs {
    /// A checkpoint, folder or episode is being read.
    pub fn loading(&self) -> bool {
        self.checkpoint.is_some() || self.folder.is_some() || self.episode.is_some()
    }
}

/// The finished runs and which two are shown.
#[derive(Debug)]
pub(super) struct Runs {
    pub list: Vec<FinishedRun>,
    pub next_id: usize,
    pub shown: Option<usize>,
    pub compare: Option<usize>,
}

impl Default for Runs {
    fn default() -> Self {
        Self { list: Vec::new(), next_id: 1, shown: None, compare: None }
    }
}

impl Runs {
    pub fn find(&self, id: Option<usize>) -> Option<&FinishedRun> {
        id.and_then(|id| self.list.iter().find(|r| r.id == id))
    }

    pub fn shown_run(&self) -> Option<&FinishedRun> {
        self.find(self.shown)
    }

    pub fn compared_run(&self) -> Option<&FinishedRun> {
        self.find(self.compare.filter(|c| Some(*c) != self.shown))
    }

    /// Keeps a finished run and shows it, the previously shown one becoming the
    /// comparison; the oldest run (and its textures) goes beyond [`KEEP_RUNS`].
    pub fn add(
        &mut self,
        settings: RunSettings,
        record: modar_views::record::RunRecord,
        secs: f64,
        tex: &mut Textures,
    ) -> usize {
        let id = self.next_id;
        self.next_id += 1;
        self.list.push(FinishedRun { id, settings, record, secs });
        if self.list.len() > KEEP_RUNS {
            let gone = self.list.remove(0).id;
            tex.forget_run(gone);
            if self.compare == Some(gone) {
                self.compare = None;
            }
        }
        if let Some(prev) = self.shown {
            self.compare = Some(prev);
        }
        self.shown = Some(id);
        id
    }
}

/// How the runs are shown: the denoising step, the toggles, the tab and its choices.
#[derive(Debug)]
pub(super) struct ViewState {
    pub step: usize,
    pub show_x_tau: bool,
    pub show_occluded: bool,
    pub tab: Tab,
    /// Trunk layer on the Attention tab.
    pub layer: usize,
    /// Phase on the Attention tab (`None`: the last stream's).
    pub attention_stream: Option<Stream>,
}

impl ViewState {
    pub fn new(tab: Tab) -> Self {
        Self { step: 0, show_x_tau: false, show_occluded: true, tab, layer: 0, attention_stream: None }
    }

    pub fn view(&self) -> View {
        View { step: self.step, show_x_tau: self.show_x_tau, show_occluded: self.show_occluded }
    }
}
