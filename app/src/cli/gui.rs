//! `modar gui`: the workbench window, its startup state from the flags.

use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Args;

use crate::gui::{Startup, Tab, recent, run_window};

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
    /// Where the workbench's runs compute: auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    device: modar_core::device::DeviceChoice,
    /// Window size in points, WIDTHxHEIGHT.
    #[arg(long, default_value = "1600x1000")]
    window_size: String,
}

fn parse_size(text: &str) -> Result<[f32; 2]> {
    let (w, h) = text.split_once('x').with_context(|| format!("--window-size `{text}`: expected WIDTHxHEIGHT"))?;
    let p = |v: &str| v.trim().parse::<f32>().with_context(|| format!("--window-size `{text}`: `{v}` is not a number"));
    Ok([p(w)?, p(h)?])
}

pub fn run(args: &GuiArgs) -> Result<()> {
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
        device: args.device,
    };
    run_window(startup, size, args.screenshot_to.clone())
}
