//! The left panel: the model (checkpoint and what it says), the episodes (folder,
//! listing, frame with its observation image) and the sampling settings with Run.

use eframe::egui::{self, RichText};
use modar_core::Formulation;
use modar_views::rerun_log::AttentionSteps;

use super::super::recent::Recent;
use super::state::{Command, EpisodePick, ModelPick, Sampling};
use super::widgets::{Textures, fit, names, path_field};

/// Draws the panel; returns what the user asked for.
pub(super) fn show(
    ui: &mut egui::Ui,
    model: &mut ModelPick,
    episodes: &mut EpisodePick,
    sampling: &mut Sampling,
    recent: &Recent,
    textures: &mut Textures,
    running: bool,
) -> Vec<Command> {
    let ctx = ui.ctx().clone();
    let mut commands = Vec::new();
    ui.heading("Model");
    let hint = "path/to/checkpoint.safetensors (empty: random tiny)";
    if path_field(ui, "Checkpoint", hint, &mut model.text, "Load", "Recent checkpoints", &recent.checkpoints) {
        commands.push(Command::LoadCheckpoint);
    }
    if let Some(c) = &model.info {
        ui.small(format!(
            "{} preset · trained {} · step {} · context-noise beta {} · samples with context tau {}\nobserves {} · predicts {} · tasks {}",
            c.preset,
            c.formulation.name(),
            c.step,
            c.context_noise_beta,
            c.context_tau,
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
        &mut episodes.folder_text,
        "Open",
        "Recent folders",
        &recent.folders,
    ) {
        commands.push(Command::OpenFolder);
    }
    let mut clicked = None;
    egui::ScrollArea::vertical().id_salt("episodes").max_height(180.0).show(ui, |ui| {
        for (i, e) in episodes.entries.iter().enumerate() {
            let name = e.path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let text = format!(
                "{name} · {} · {} frames · {}",
                e.task,
                e.frames,
                if e.labeled { "labeled" } else { "actionless" }
            );
            if ui.selectable_label(episodes.selected == Some(i), text).clicked() {
                clicked = Some(i);
            }
        }
    });
    if let Some(i) = clicked {
        commands.push(Command::SelectEpisode(i));
    }
    if let Some(ep) = &episodes.episode {
        let max = ep.last_frame();
        ui.add(egui::Slider::new(&mut episodes.frame, 0..=max).text("Frame"));
        let meta = &ep.episode.meta;
        let (h, w) = meta.image_size().unwrap_or((0, 0));
        let frame = episodes.frame.min(max);
        let key = format!("episode/{}/{frame}", ep.path.display());
        let task = format!("{} · {}", meta.task, if meta.labeled { "labeled" } else { "actionless" });
        if let Some(rgb) = ep.episode.frames.get(frame).and_then(|f| f.rgb.as_deref())
            && rgb.len() == h * w * 3
        {
            let tex = textures.get_with(&ctx, key, || egui::ColorImage::from_rgb([w, h], rgb));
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
    egui::ComboBox::from_label("Formulation").selected_text(sampling.formulation.name()).show_ui(ui, |ui| {
        for f in [
            Formulation::ModAr,
            Formulation::Unified,
            Formulation::IndependentNoise,
            Formulation::Disjoint,
            Formulation::ActionOnly,
        ] {
            ui.selectable_value(&mut sampling.formulation, f, f.name());
        }
    });
    ui.label("Modalities, in generation order:");
    let mut swap = None;
    let n = sampling.modalities.len();
    for i in 0..n {
        ui.horizontal(|ui| {
            let (m, on) = &mut sampling.modalities[i];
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
        sampling.modalities.swap(i, i + 1);
    }
    if n == 0 {
        ui.small("(load a checkpoint to choose its modalities)");
    }
    ui.horizontal(|ui| {
        ui.add(egui::DragValue::new(&mut sampling.steps).range(1..=256)).labelled_by(ui.label("Euler steps").id);
        ui.add(egui::DragValue::new(&mut sampling.seed)).labelled_by(ui.label("Seed").id);
    });
    ui.horizontal(|ui| {
        let value = egui::DragValue::new(&mut sampling.context_tau).range(0.0..=1.0).speed(0.01).max_decimals(2);
        let hint = "Flow time each finished stream is re-embedded at as context: 1 = clean, below 1 mixed with \
                    fresh noise as the training's context copies are (context noise at inference)";
        ui.add(value).on_hover_text(hint).labelled_by(ui.label("Context tau").on_hover_text(hint).id);
    });
    ui.checkbox(&mut sampling.x_tau, "Keep x_tau");
    egui::ComboBox::from_label("Attention weights")
        .selected_text(format!("{:?}", sampling.attention).to_lowercase())
        .show_ui(ui, |ui| {
            for a in [AttentionSteps::Off, AttentionSteps::Last, AttentionSteps::Ends, AttentionSteps::All] {
                ui.selectable_value(&mut sampling.attention, a, format!("{a:?}").to_lowercase());
            }
        });
    ui.horizontal(|ui| {
        if ui.add_enabled(!running, egui::Button::new(RichText::new("Run").strong())).clicked() {
            commands.push(Command::Run);
        }
        if running && ui.button("Cancel run").clicked() {
            commands.push(Command::CancelRun);
        }
    });
    commands
}
