//! The central panel: the shown and compared runs, the denoising-step slider and the
//! toggles, and the Steps, Attention and Compare tabs.

use eframe::egui;

use super::runs::FinishedRun;
use super::state::{Runs, ViewState};
use super::widgets::Textures;
use super::{Tab, attention, compare, steps};

/// Draws the panel: which runs are shown, the denoising step, the tab.
pub(super) fn show(ui: &mut egui::Ui, runs: &mut Runs, view: &mut ViewState, textures: &mut Textures) {
    if runs.list.is_empty() {
        ui.label("No run yet: load a checkpoint, pick an episode and a frame, and press Run.");
        return;
    }
    ui.horizontal(|ui| {
        let label = |r: &FinishedRun| format!("#{} {}", r.id, r.settings.label());
        let current = runs.shown_run().map(label).unwrap_or_default();
        let l = ui.label("Shown run");
        egui::ComboBox::from_id_salt("shown_run")
            .selected_text(current)
            .width(420.0)
            .show_ui(ui, |ui| {
                for r in &runs.list {
                    ui.selectable_value(&mut runs.shown, Some(r.id), label(r));
                }
            })
            .response
            .labelled_by(l.id);
        let other = runs.compared_run().map(label).unwrap_or_else(|| "none".into());
        let l = ui.label("Compare with");
        egui::ComboBox::from_id_salt("compare_run")
            .selected_text(other)
            .width(420.0)
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut runs.compare, None, "none");
                for r in &runs.list {
                    ui.selectable_value(&mut runs.compare, Some(r.id), label(r));
                }
            })
            .response
            .labelled_by(l.id);
    });
    let steps = runs.shown_run().map_or(0, |r| r.record.steps);
    view.step = view.step.min(steps.saturating_sub(1));
    ui.horizontal(|ui| {
        ui.add(egui::Slider::new(&mut view.step, 0..=steps.saturating_sub(1)).text("Denoising step"));
        let last = if view.step + 1 == steps { " (x_hat = the final sample)" } else { "" };
        ui.label(format!("step {} of {steps}{last}", view.step + 1));
        ui.checkbox(&mut view.show_x_tau, "Show x_tau");
        ui.checkbox(&mut view.show_occluded, "Show occluded tracks");
    });
    ui.horizontal(|ui| {
        ui.selectable_value(&mut view.tab, Tab::Steps, "Steps");
        ui.selectable_value(&mut view.tab, Tab::Attention, "Attention");
        ui.selectable_value(&mut view.tab, Tab::Compare, "Compare");
    });
    ui.separator();
    let shown_view = view.view();
    let Some(run) = runs.shown_run() else { return };
    match view.tab {
        Tab::Steps => steps::show(ui, textures, run, shown_view),
        Tab::Attention => attention::show(ui, textures, run, shown_view, &mut view.layer, &mut view.attention_stream),
        Tab::Compare => match runs.compared_run() {
            Some(other) => compare::show(ui, textures, run, other, shown_view),
            None => {
                ui.label("Choose a second run in `Compare with` (every new run keeps the previous one there).");
            }
        },
    }
}
