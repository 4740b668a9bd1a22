//! DINO features for episode folders (`modar data dino`, `modar sim record --dino-weights`):
//! the encoder, the patch grid and the folder's PCA basis, when the features are reduced.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::Device;
use modar_core::dino::annotate::{Annotated, annotate_episode, fit_pca};
use modar_core::dino::pca::{DinoPca, PCA_FILE};
use modar_core::dino::{Dinov2, WEIGHTS_HINT};

/// Frames a PCA basis is fit on (spread over the folder's episodes).
pub const PCA_FIT_FRAMES: usize = 1024;

/// How a folder's episodes get their DINO features.
#[derive(Debug)]
pub struct DinoSetup {
    pub encoder: Dinov2,
    pub grid: [usize; 2],
    pub pca: Option<DinoPca>,
}

impl DinoSetup {
    /// The encoder from `weights` (`None`: the error says which file to download).
    pub fn load(weights: Option<&Path>, grid: [usize; 2]) -> Result<Self> {
        let weights =
            weights.with_context(|| format!("DINO features need DINOv2 weights (--weights): {WEIGHTS_HINT}"))?;
        let encoder = Dinov2::load(weights, &Device::Cpu)?;
        Ok(Self { encoder, grid, pca: None })
    }

    /// Reduces to `k` channels with `dir`'s basis (`dir/dino_pca.safetensors`), fitting and
    /// saving it first when there is none or `refit`; returns whether it was fit now.
    pub fn with_pca(&mut self, dir: &Path, k: usize, files: &[PathBuf], refit: bool) -> Result<bool> {
        let file = dir.join(PCA_FILE);
        if file.is_file() && !refit {
            let pca = DinoPca::load(&file)?;
            anyhow::ensure!(
                pca.channels() == self.encoder.channels() && pca.dims() == k,
                "{}: a basis of {} components for {} channels, not {k} for this encoder's {} (--force fits a new one and rewrites every episode)",
                file.display(),
                pca.dims(),
                pca.channels(),
                self.encoder.channels()
            );
            self.pca = Some(pca);
            return Ok(false);
        }
        let pca = fit_pca(files, &self.encoder, self.grid, k, PCA_FIT_FRAMES)?;
        pca.save(&file)?;
        self.pca = Some(pca);
        Ok(true)
    }

    /// The encoder from `weights` at the paper's grid, reduced with the basis in `pca` when
    /// given (`modar sim record` and `modar sim eval`); prints what it will compute.
    pub fn for_live(weights: &Path, pca: Option<&Path>, what: &str) -> Result<Self> {
        let mut setup = Self::load(Some(weights), modar_core::dino::PAPER_GRID)?;
        if let Some(f) = pca {
            setup.with_pca_file(f)?;
        }
        println!("{what}: {}", setup.describe());
        Ok(setup)
    }

    /// Uses the basis in `file`.
    pub fn with_pca_file(&mut self, file: &Path) -> Result<()> {
        let pca = DinoPca::load(file)?;
        anyhow::ensure!(
            pca.channels() == self.encoder.channels(),
            "{}: the basis is for {} channels, the encoder has {}",
            file.display(),
            pca.channels(),
            self.encoder.channels()
        );
        self.pca = Some(pca);
        Ok(())
    }

    /// Channels of the features written.
    pub fn channels(&self) -> usize {
        self.pca.as_ref().map_or(self.encoder.channels(), DinoPca::dims)
    }

    pub fn annotate(&self, episode: &Path, force: bool) -> Result<Annotated> {
        Ok(annotate_episode(episode, &self.encoder, self.grid, self.pca.as_ref(), force)?)
    }

    /// One line: the encoder, the grid and the reduction.
    pub fn describe(&self) -> String {
        format!(
            "{} from {}, {}x{} patches ({}x{} px){}",
            self.encoder.config().describe(),
            self.encoder.path().display(),
            self.grid[0],
            self.grid[1],
            self.grid[0] * self.encoder.config().patch,
            self.grid[1] * self.encoder.config().patch,
            match &self.pca {
                Some(p) => format!(", PCA to {} channels ({:.1} % of the variance)", p.dims(), 100.0 * p.explained()),
                None => String::new(),
            }
        )
    }
}
