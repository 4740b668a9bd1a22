//! The action chunk as one small plot per joint, each series against the demonstration.

use eframe::egui::{self, Color32};
use egui_plot::{Line, Plot, PlotPoints};
use modar_views::record::Visual;

/// The shown run's prediction.
pub(super) const PRED: Color32 = Color32::from_rgb(255, 150, 40);
/// The demonstration.
const TRUTH: Color32 = Color32::from_rgb(110, 190, 255);
/// The compared run's prediction.
pub(super) const OTHER: Color32 = Color32::from_rgb(220, 90, 220);

/// The chunk `[horizon][joints]` of an action stream's visuals (empty if none).
pub(super) fn chunk(v: &[Visual]) -> Vec<Vec<f32>> {
    match v.first() {
        Some(Visual::Chunk(c)) => c.clone(),
        _ => Vec::new(),
    }
}

/// One small plot per joint: each series against the demonstration. Each plot's y range
/// takes in the joint's `spans` entry (the training data's typical range) besides the
/// lines, so a joint that barely moves draws flat, as in the Rerun chunk plot, rather than
/// its wiggles scaled to full height.
pub(super) fn action_plots(
    ui: &mut egui::Ui,
    id: &str,
    names: &[String],
    spans: &[(f32, f32)],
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
                let mut plot = Plot::new(format!("{id}_joint_{j}"));
                if let Some(&(lo, hi)) = spans.get(j) {
                    plot = plot.include_y(lo as f64).include_y(hi as f64);
                }
                plot.width(150.0)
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
