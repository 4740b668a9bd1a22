//! The Attention tab: the training mask with its segments, and the recorded attention
//! weights of one trunk layer while one stream's phase was denoised.

use eframe::egui::{self, RichText, Vec2};
use modar_core::Stream;

use super::runs::FinishedRun;
use super::widgets::{Textures, View, fit};

pub(super) fn show(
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
