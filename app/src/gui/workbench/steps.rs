//! The Steps tab: every stream at the chosen denoising step, x_hat (and x_tau) beside the
//! ground truth for each future time, then the action chunk.

use eframe::egui;
use modar_core::Stream;

use super::plots::{PRED, action_plots, chunk};
use super::runs::FinishedRun;
use super::widgets::{Textures, View, future_label, stream_header, visual};

pub(super) fn show(ui: &mut egui::Ui, tex: &mut Textures, run: &FinishedRun, view: View) {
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
        action_plots(ui, "steps", &record.action_names, &record.action_spans, &series, chunk(&actions.ground_truth));
    }
}
