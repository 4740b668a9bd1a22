//! A parameter store with deterministic, seeded initialisation.
//!
//! candle's CPU backend cannot be seeded (`Device::set_seed` fails on the CPU), so
//! `candle_nn::VarMap`'s random init differs between runs. This store implements candle-nn's
//! `SimpleBackend`: model code builds layers through an ordinary `VarBuilder`, and each new
//! variable is drawn from a ChaCha stream seeded by (seed, variable name), so the same seed
//! and config always give the same weights whatever the construction order.

use std::collections::BTreeMap;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, init::FanInOut, init::NormalOrUniform};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

/// Named trainable variables, sorted by name.
#[derive(Clone, Debug)]
pub struct Params {
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
    seed: u64,
    /// Hand out detached tensors (no autograd) and create no new variables.
    frozen: bool,
}

impl Params {
    pub fn new(seed: u64) -> Self {
        Self { vars: Arc::new(Mutex::new(BTreeMap::new())), seed, frozen: false }
    }

    /// A view of the same variables that hands out detached tensors: a model built from it
    /// records no autograd graph and may use fused kernels without a backward pass. The
    /// tensors share storage with the variables, so later weight updates show through.
    pub fn frozen(&self) -> Self {
        Self { vars: self.vars.clone(), seed: self.seed, frozen: true }
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, Var>> {
        // A poisoned lock only means another thread panicked mid-insert; the map is still valid.
        self.vars.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A `VarBuilder` creating (or reusing) variables in this store.
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }

    /// All variables, sorted by name.
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.lock().iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    }

    /// Total trainable scalars.
    pub fn count(&self) -> usize {
        self.lock().values().map(|v| v.elem_count()).sum()
    }

    /// Trainable scalars of variables whose name starts with `prefix`.
    pub fn count_prefix(&self, prefix: &str) -> usize {
        self.lock().iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, v)| v.elem_count()).sum()
    }

    fn rng_for(&self, name: &str) -> ChaCha8Rng {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        name.hash(&mut h);
        ChaCha8Rng::seed_from_u64(self.seed ^ h.finish().rotate_left(17))
    }

    fn init_values(&self, shape: &Shape, name: &str, init: Init) -> Vec<f32> {
        let n = shape.elem_count();
        let mut rng = self.rng_for(name);
        let fan = |f: FanInOut| {
            let dims = shape.dims();
            let receptive: usize = dims.iter().skip(2).product();
            match f {
                FanInOut::FanIn => dims.get(1).copied().unwrap_or(1) * receptive.max(1),
                FanInOut::FanOut => dims.first().copied().unwrap_or(1) * receptive.max(1),
            }
        };
        match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Randn { mean, stdev } => sample(&mut rng, n, Normal::new(mean, stdev.max(0.0)).ok()),
            Init::Uniform { lo, up } => sample(&mut rng, n, Uniform::new(lo, up.max(lo + f64::EPSILON)).ok()),
            Init::Kaiming { dist, fan: f, non_linearity } => {
                let std = non_linearity.gain() / (fan(f) as f64).sqrt();
                match dist {
                    NormalOrUniform::Normal => sample(&mut rng, n, Normal::new(0.0, std).ok()),
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        sample(&mut rng, n, Uniform::new(-bound, bound).ok())
                    }
                }
            }
        }
    }
}

fn sample<D: Distribution<f64>>(rng: &mut ChaCha8Rng, n: usize, dist: Option<D>) -> Vec<f32> {
    match dist {
        Some(d) => (0..n).map(|_| d.sample(rng) as f32).collect(),
        None => vec![0.0; n],
    }
}

impl candle_nn::var_builder::SimpleBackend for Params {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some(v) = self.lock().get(name) {
            if v.shape() != &s {
                candle_core::bail!("parameter `{name}` exists with shape {:?}, requested {:?}", v.shape(), s);
            }
            let t = if self.frozen { v.as_tensor().detach() } else { v.as_tensor().clone() };
            return t.to_dtype(dtype);
        }
        if self.frozen {
            candle_core::bail!("frozen parameters have no `{name}`");
        }
        let values = self.init_values(&s, name, h);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        self.lock().insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        match self.lock().get(name) {
            Some(v) => v.as_tensor().to_dtype(dtype),
            None => candle_core::bail!("no parameter named `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.lock().contains_key(name)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_weights_different_seed_different_weights() {
        let make = |seed| {
            let p = Params::new(seed);
            let vb = p.var_builder(&Device::Cpu);
            let w = vb.get_with_hints((4, 3), "a.weight", Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
            w.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        assert_eq!(make(1), make(1));
        assert_ne!(make(1), make(2));
    }

    #[test]
    fn reuse_with_wrong_shape_is_an_error() {
        let p = Params::new(0);
        let vb = p.var_builder(&Device::Cpu);
        vb.get_with_hints((2, 2), "x", Init::Const(0.0)).unwrap();
        let e = vb.get_with_hints((3, 2), "x", Init::Const(0.0)).unwrap_err().to_string();
        assert!(e.contains("`x`"), "{e}");
        assert_eq!(p.count(), 4);
    }
}
