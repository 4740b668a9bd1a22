//! Small pieces the panels share: uploaded textures, one visual's thumbnail (tracks drawn
//! over the observation), a stream's header line, a path field with a recent-files menu.

use std::collections::HashMap;
use std::path::Path;

use eframe::egui::{self, Color32, RichText, TextureHandle, TextureOptions, Vec2};
use modar_core::eval::metric;
use modar_core::{Modality, Stream};
use modar_views::pictures::Picture;
use modar_views::record::{StepRecord, Visual};

/// Thumbnail width in points.
pub(super) const THUMB: f32 = 168.0;
const VISIBLE: Color32 = Color32::from_rgb(40, 230, 90);
const OCCLUDED: Color32 = Color32::from_rgb(230, 60, 60);

/// Uploaded pictures by key (`{run id}/...` for a run's, so they go with the run).
#[derive(Default)]
pub(super) struct Textures(HashMap<String, TextureHandle>);

impl Textures {
    pub fn get(&mut self, ctx: &egui::Context, key: String, picture: &Picture) -> TextureHandle {
        self.get_with(ctx, key, || egui::ColorImage::from_rgb([picture.width, picture.height], &picture.rgb))
    }

    /// The texture under `key`, made by `image` only the first time.
    pub fn get_with(
        &mut self,
        ctx: &egui::Context,
        key: String,
        image: impl FnOnce() -> egui::ColorImage,
    ) -> TextureHandle {
        self.0.entry(key.clone()).or_insert_with(|| ctx.load_texture(key, image(), TextureOptions::NEAREST)).clone()
    }

    pub fn forget_run(&mut self, id: usize) {
        let prefix = format!("{id}/");
        self.0.retain(|k, _| !k.starts_with(&prefix));
    }
}

/// How the runs are shown this frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    pub step: usize,
    pub show_x_tau: bool,
    pub show_occluded: bool,
}

/// The thumbnail of one visual; tracks are drawn over the observation.
pub(super) fn visual(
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

pub(super) fn future_label(times: &[usize], j: usize) -> String {
    times.get(j).map_or(format!("{j}"), |t| format!("t+{t}"))
}

pub(super) fn stream_header(ui: &mut egui::Ui, s: Stream, st: &StepRecord, final_error: Option<f64>) {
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

/// A labelled path field with its button and a recent-files menu; true when the user
/// asks to open the path (button, Enter, or a recent entry, which replaces the text).
pub(super) fn path_field(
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
pub(super) fn absolute(path: &Path) -> String {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()).display().to_string()
}

/// Modality names joined by `sep`.
pub(super) fn names(modalities: &[Modality], sep: &str) -> String {
    modalities.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(sep)
}

pub(super) fn fmt_err(e: Option<f64>) -> String {
    e.map_or("-".into(), |e| format!("{e:.4}"))
}

/// Size of a `w` x `h` picture scaled to `width` points wide.
pub(super) fn fit(w: usize, h: usize, width: f32) -> Vec2 {
    let s = width / w.max(1) as f32;
    Vec2::new(width, h as f32 * s)
}
