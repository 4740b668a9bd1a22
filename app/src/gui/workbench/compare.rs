//! The Compare tab: two runs side by side, a table of per-stream errors (final and at
//! the chosen step), their predictions beside the shared ground truth, both action chunks.

use eframe::egui::{self, RichText};
use modar_core::Stream;
use modar_core::eval::metric;
use modar_views::record::RunRecord;

use super::plots::{OTHER, PRED, action_plots, chunk};
use super::runs::FinishedRun;
use super::widgets::{Textures, View, fmt_err, future_label, visual};

pub(super) fn show(ui: &mut egui::Ui, tex: &mut Textures, a: &FinishedRun, b: &FinishedRun, view: View) {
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
    action_plots(ui, "compare", &ra.action_names, &ra.action_spans, &series, gt);
}
