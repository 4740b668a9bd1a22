//! `modar gui`: the egui workbench. Pick checkpoints and an episode, run one inference
//! off the UI thread, and step through every stream's denoising with ground truth,
//! tracks, attention and the action chunk; compare two runs; hand a run to Rerun.
//!
//! The UI lives in [`workbench::Workbench`], driven by `egui::Ui` alone, so the same code
//! runs in the window and under egui_kittest in the tests; work that takes longer than
//! a frame (reading checkpoints and episodes, sampling, Rerun logging) runs on
//! [`task::Task`] threads.

pub mod recent;
mod task;
mod workbench;

#[cfg(test)]
mod tests;

use std::path::PathBuf;

use std::sync::{Arc, Mutex};

use anyhow::{Context as _, Result};
use eframe::egui;

pub use workbench::{Startup, Tab, Workbench};

/// The window: the workbench plus the optional screenshot-and-quit.
struct GuiApp {
    workbench: Workbench,
    screenshot_to: Option<PathBuf>,
    /// Frames drawn since the first run was shown (the screenshot waits a few).
    shown_frames: usize,
    requested: bool,
    shot: Arc<Mutex<Option<Arc<egui::ColorImage>>>>,
}

impl eframe::App for GuiApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.workbench.ui(ui);
        let Some(path) = self.screenshot_to.clone() else { return };
        let ctx = ui.ctx().clone();
        let image = self.shot.lock().ok().and_then(|mut s| s.take());
        if let Some(image) = image {
            match save_png(&path, &image) {
                Ok(()) => eprintln!("wrote {}", path.display()),
                Err(e) => eprintln!("error: {e:#}"),
            }
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            return;
        }
        // Shoot once nothing loads or runs any more (a run, or the error that stopped it).
        if !self.workbench.busy() {
            self.shown_frames += 1;
        }
        if self.shown_frames >= 4 && !self.requested {
            self.requested = true;
            let slot = self.shot.clone();
            ctx.request_screenshot(move |image| {
                if let Ok(mut s) = slot.lock() {
                    *s = Some(image);
                }
            });
        }
        ctx.request_repaint();
    }
}

fn save_png(path: &std::path::Path, image: &egui::ColorImage) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let [w, h] = image.size;
    let rgba: Vec<u8> = image.pixels.iter().flat_map(|c| c.to_array()).collect();
    let img = image::RgbaImage::from_raw(w as u32, h as u32, rgba).context("screenshot has the wrong size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// Opens the workbench window with `startup`, `size` points large; with `screenshot_to`,
/// saves a PNG once the first run is shown, then quits.
pub fn run_window(startup: Startup, size: [f32; 2], screenshot_to: Option<PathBuf>) -> Result<()> {
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default().with_title("ModAR Workbench").with_inner_size(size),
        ..Default::default()
    };
    eframe::run_native(
        "ModAR Workbench",
        options,
        Box::new(move |_cc| {
            let workbench = Workbench::new(startup);
            Ok(Box::new(GuiApp { workbench, screenshot_to, shown_frames: 0, requested: false, shot: Arc::default() }))
        }),
    )
    .map_err(|e| {
        anyhow::anyhow!(
            "could not open the workbench window: {e} (it needs an X11 display with OpenGL; \
             headless, use `modar inspect --save` or run under `xvfb-run`)"
        )
    })
}
