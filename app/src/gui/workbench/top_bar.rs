//! The top bar: the running inference's progress and Cancel, the hand-over to Rerun,
//! the last message, the key help.

use std::sync::atomic::Ordering;

use eframe::egui::{self, Color32};

use super::state::{Command, Jobs, Message};

/// Draws the bar; returns what the user asked for.
pub(super) fn show(
    ui: &mut egui::Ui,
    jobs: &Jobs,
    has_run: bool,
    rrd_path: &mut String,
    message: Option<&Message>,
) -> Vec<Command> {
    let mut commands = Vec::new();
    ui.horizontal(|ui| {
        ui.heading("ModAR Workbench");
        ui.separator();
        if let Some(a) = &jobs.run {
            let c = &a.control;
            let (done, total) = (c.done.load(Ordering::Relaxed), c.total.load(Ordering::Relaxed).max(1));
            ui.add(egui::Spinner::new());
            ui.add(
                egui::ProgressBar::new(done as f32 / total as f32)
                    .desired_width(220.0)
                    .text(format!("denoising step {done}/{total} · {:.1} s", a.task.started.elapsed().as_secs_f64())),
            );
            if ui.button("Cancel").clicked() {
                commands.push(Command::CancelRun);
            }
        } else if jobs.loading() {
            ui.add(egui::Spinner::new());
            ui.label("loading...");
        }
        ui.separator();
        let idle = jobs.handover.is_none();
        if ui
            .add_enabled(has_run && idle, egui::Button::new("Open in Rerun"))
            .on_hover_text(
                "Stream the shown run (same settings and seed) to a Rerun viewer; starts one if none is listening",
            )
            .clicked()
        {
            commands.push(Command::HandOver { save: false });
        }
        ui.add(egui::TextEdit::singleline(rrd_path).desired_width(180.0)).labelled_by(ui.label(".rrd path").id);
        if ui.add_enabled(has_run && idle, egui::Button::new("Save .rrd")).clicked() {
            commands.push(Command::HandOver { save: true });
        }
        if jobs.handover.is_some() {
            ui.add(egui::Spinner::new());
            ui.label("logging to Rerun...");
        }
        ui.separator();
        if ui
            .add_enabled(has_run && jobs.viser.is_none(), egui::Button::new("Open in viser"))
            .on_hover_text("Show the shown run in 3D in the browser (viser; installed on first use): robot, depth clouds, tracks, gripper paths, a denoising-step slider")
            .clicked()
        {
            commands.push(Command::OpenViser);
        }
        if jobs.viser.is_some() {
            ui.add(egui::Spinner::new());
            ui.label("starting viser...");
        }
    });
    match message {
        Some(Message::Error(e)) => {
            ui.colored_label(Color32::from_rgb(255, 110, 110), format!("Error: {e}"));
        }
        Some(Message::Info(m)) => {
            ui.label(m.as_str());
        }
        None => {}
    }
    ui.small("Keys: Left/Right = denoising step, Up/Down = frame (when no field has focus)");
    commands
}
