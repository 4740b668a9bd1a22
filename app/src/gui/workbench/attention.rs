//! The Attention tab: the training mask with its segments, the recorded attention
//! weights of one trunk layer while one stream's phase was denoised, and where that
//! stream's tokens looked: their mass on the observed camera and depth patches drawn over
//! the frames, and on each key group (the observation, each earlier stream's context).

use eframe::egui::{self, RichText, Vec2};
use modar_core::Stream;
use modar_core::sampling::{KeyGroup, StreamAttention};
use modar_core::stream::Modality;
use modar_views::pictures::attention_overlay;
use modar_views::record::RunRecord;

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
            // `layers` itself stands for the mean over the layers
            *layer = (*layer).min(layers);
            ui.add(
                egui::Slider::new(layer, 0..=layers)
                    .text("Layer")
                    .custom_formatter(move |v, _| if v as usize == layers { "mean".into() } else { format!("{v}") }),
            );
            let Some(st) = record.streams.get(&stream).and_then(|r| r.steps.get(view.step)) else { return };
            let chosen_layer = (*layer < layers).then_some(*layer);
            if let Some(summary) = record.stream_attention(st.phase, st.global_step, chosen_layer, stream) {
                on_observation(ui, tex, &ctx, id, record, &summary, chosen_layer, st.global_step);
                ui.separator();
            }
            match record.attention_at(st.phase, st.global_step, (*layer).min(layers - 1)) {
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

/// `summary`'s mass drawn over the observed rgb and depth frames, and a bar per key group.
#[allow(clippy::too_many_arguments)]
fn on_observation(
    ui: &mut egui::Ui,
    tex: &mut Textures,
    ctx: &egui::Context,
    id: usize,
    record: &RunRecord,
    summary: &StreamAttention,
    layer: Option<usize>,
    global_step: usize,
) {
    let which = layer.map_or("mean over layers".to_string(), |l| format!("layer {l}"));
    ui.label(RichText::new(format!("Where the {} tokens look ({which})", summary.stream.name())).strong());
    let top = summary.top_patch();
    ui.horizontal_top(|ui| {
        for (modality, mass) in &summary.patches {
            let base = match modality {
                Modality::Rgb => record.observation.as_ref(),
                Modality::Depth => record.observation_depth.as_ref(),
                _ => None,
            };
            let Some(base) = base else { continue };
            let Ok(overlay) = attention_overlay(base, mass, record.grid, top, 224) else { continue };
            let key = format!("{id}/onobs/{}/{global_step}/{layer:?}/{modality}", summary.stream.name());
            let t = tex.get(ctx, key, &overlay);
            ui.vertical(|ui| {
                ui.add(
                    egui::Image::new(&t)
                        .fit_to_exact_size(fit(overlay.width, overlay.height, 180.0))
                        .alt_text(format!("attention on the observed {modality}")),
                );
                let total: f32 = mass.iter().sum();
                ui.small(format!("on the {modality} patches: {total:.3}"));
            });
        }
    });
    ui.small("mass per key group (each token's weights sum to 1):");
    egui::Grid::new(("key groups", id)).num_columns(2).spacing([8.0, 2.0]).show(ui, |ui| {
        for (g, m) in &summary.groups {
            ui.small(g.name());
            ui.add(egui::ProgressBar::new(*m).desired_width(200.0).text(format!("{m:.3}")));
            ui.end_row();
        }
    });
    let ctx_mass: f32 = summary.groups.iter().filter(|g| matches!(g.0, KeyGroup::Context(_))).map(|g| g.1).sum();
    ui.small(format!("on earlier streams' context: {ctx_mass:.3}"));
}
