//! A batch in modality space: the observation, the future targets and the action chunk
//! with its masks. Data loading (`crate::data`) produces it; the objective and the
//! evaluation consume it.

use std::collections::BTreeMap;

use candle_core::Tensor;

use crate::config::Config;
use crate::error::{ModarError, Result};
use crate::model::{Observation, tokens};
use crate::stream::{Modality, Stream};

/// One batch in modality space (training, validation or an evaluation frame).
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Observation,
    /// Future targets per modality: rgb `[B,J,3,H,W]`, depth `[B,J,1,H,W]`,
    /// dino `[B,J,C,rows,cols]`, tracks `[B,J,Q,3]` (dx, dy, visibility).
    pub targets: BTreeMap<Modality, Tensor>,
    /// Action chunk `[B, H, A]`.
    pub actions: Tensor,
    /// 1.0 for real action steps, 0.0 for end-of-episode padding. `[B, H]`
    pub action_valid: Tensor,
    /// 1.0 for action-labeled samples. `[B]`
    pub labeled: Tensor,
}

impl Batch {
    pub fn batch_size(&self) -> Result<usize> {
        self.obs.batch_size()
    }

    /// An observation alone as a batch: no targets, no action labels (zero chunks of
    /// `horizon x action_dim`, marked unlabeled), for views that take a batch where no
    /// ground truth exists (a served request).
    pub fn unlabeled(obs: Observation, horizon: usize, action_dim: usize) -> Result<Self> {
        let b = obs.batch_size()?;
        let dev = obs.proprio.device().clone();
        Ok(Self {
            actions: Tensor::zeros((b, horizon, action_dim), candle_core::DType::F32, &dev)?,
            action_valid: Tensor::zeros((b, horizon), candle_core::DType::F32, &dev)?,
            labeled: Tensor::zeros(b, candle_core::DType::F32, &dev)?,
            targets: BTreeMap::new(),
            obs,
        })
    }

    /// True where sample `i` carries an action chunk (its `labeled` entry is 1).
    pub fn is_labeled(&self, i: usize) -> Result<bool> {
        Ok(self.labeled.get(i)?.to_scalar::<f32>()? == 1.0)
    }

    /// Samples `start..start + len` (a data-parallel rank's slice).
    pub fn shard(&self, start: usize, len: usize) -> Result<Self> {
        self.map(|t| t.narrow(0, start, len))
    }

    /// The same batch on `device` (a no-op where it already is): the data pipeline builds
    /// batches on the CPU, the trainer moves them to the model's device.
    pub fn to_device(&self, device: &candle_core::Device) -> Result<Self> {
        self.map(|t| t.to_device(device))
    }

    /// `f` applied to every tensor of the batch.
    fn map(&self, f: impl Fn(&Tensor) -> candle_core::Result<Tensor>) -> Result<Self> {
        let mut targets = BTreeMap::new();
        for (m, t) in &self.targets {
            targets.insert(*m, f(t)?);
        }
        Ok(Self {
            obs: self.obs.map(&f)?,
            targets,
            actions: f(&self.actions)?,
            action_valid: f(&self.action_valid)?,
            labeled: f(&self.labeled)?,
        })
    }

    /// Target tokens of every stream of `cfg`, checking shapes. `[B, L, token_dim]`
    pub fn target_tokens(&self, cfg: &Config) -> Result<BTreeMap<Stream, Tensor>> {
        let b = self.batch_size()?;
        let m = &cfg.model;
        let j = m.future_times.len();
        let mut out = BTreeMap::new();
        for modality in cfg.modalities() {
            let x = self
                .targets
                .get(&modality)
                .ok_or_else(|| ModarError::Batch(format!("targets.{modality} is missing (the model predicts it)")))?;
            let name = format!("targets.{modality}");
            if tokens::check_frames(m, modality, &name, x, j)? != b {
                return Err(ModarError::Batch(format!("{name} has batch {} but proprio has {b}", x.dim(0)?)));
            }
            out.insert(Stream::Modality(modality), tokens::to_tokens(m, modality, x)?);
        }
        if tokens::check_actions(m, "actions", &self.actions)? != b {
            return Err(ModarError::Batch(format!("actions has batch {} but proprio has {b}", self.actions.dim(0)?)));
        }
        if self.action_valid.dims() != [b, m.horizon] || self.labeled.dims() != [b] {
            return Err(ModarError::Batch(format!(
                "action_valid must be [{b}, {}] and labeled [{b}], got {:?} and {:?}",
                m.horizon,
                self.action_valid.dims(),
                self.labeled.dims()
            )));
        }
        out.insert(Stream::Actions, self.actions.clone());
        Ok(out)
    }
}
