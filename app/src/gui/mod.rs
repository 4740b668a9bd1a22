//! `modar gui`: the egui workbench. Pick checkpoints and an episode, run one inference
//! off the UI thread, and step through every stream's denoising with ground truth,
//! tracks, attention and the action chunk; compare two runs; hand a run to Rerun.
//!
//! The UI lives in [`workbench::Workbench`], driven by `egui::Ui` alone, so the same code
//! runs in the window and under egui_kittest in the tests; work that takes longer than
//! a frame (reading checkpoints and episodes, sampling, Rerun logging) runs on
//! [`task::Task`] threads.

mod recent;
mod task;
mod workbench;

#[cfg(test)]
mod tests;

use std::path::PathBuf;

use std::sync::{Arc, Mutex};

use anyhow::{Context as _, Result};
use clap::Args;
use eframe::egui;

pub use workbench::{Startup, Tab, Workbench};

#[derive(Debug, Args)]
pub struct GuiArgs {
    /// Checkpoint(s) to open; the first is selected, the others are in the recent list.
    #[arg(long = "checkpoint")]
    checkpoints: Vec<PathBuf>,
    /// Folder of episode files (`.mcap`) to list.
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// Episode to select (a file name in --episodes, or a path).
    #[arg(long)]
    episode: Option<String>,
    /// Frame to select.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Run once the checkpoint and episode are loaded.
    #[arg(long)]
    run: bool,
    /// Save a PNG of the window once the first run is shown, then quit (for docs and CI
    /// artefacts; needs a display, e.g. `xvfb-run`).
    #[arg(long)]
    screenshot_to: Option<PathBuf>,
    /// After the first run, run again with this seed and open the Compare tab.
    #[arg(long)]
    compare_seed: Option<u64>,
    /// Tab to open.
    #[arg(long, value_enum)]
    tab: Option<Tab>,
    /// Window size in points, WIDTHxHEIGHT.
    #[arg(long, default_value = "1600x1000")]
    window_size: String,
}

fn parse_size(text: &str) -> Result<[f32; 2]> {
    let (w, h) = text.split_once('x').with_context(|| format!("--window-size `{text}`: expected WIDTHxHEIGHT"))?;
    let p = |v: &str| v.trim().parse::<f32>().with_context(|| format!("--window-size `{text}`: `{v}` is not a number"));
    Ok([p(w)?, p(h)?])
}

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

pub fn gui(args: &GuiArgs) -> Result<()> {
    let size = parse_size(&args.window_size)?;
    let startup = Startup {
        checkpoints: args.checkpoints.clone(),
        episodes: args.episodes.clone(),
        episode: args.episode.clone(),
        frame: args.frame,
        run: args.run || args.screenshot_to.is_some(),
        recent_file: recent::default_path(),
        compare_seed: args.compare_seed,
        tab: args.tab,
    };
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default().with_title("ModAR Workbench").with_inner_size(size),
        ..Default::default()
    };
    let screenshot_to = args.screenshot_to.clone();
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
