//! Formulations are data: each decides the attention mask, how training timesteps are
//! drawn, and the sampling plan — nothing else (docs/architecture.md, "Formulations are
//! data"). The paper defines ModAR in §3.2 ("Block-causal modality generation") and the
//! comparison formulations (Unified, Disjoint, Independent-noise, Action-only) with its
//! experiments (§4.1, Fig. 1).

use serde::{Deserialize, Serialize};

use crate::error::{ModarError, Result};
use crate::stream::{Modality, Stream};

/// The paper's world-action-model formulations (section 4.1 and Fig. "baselines").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Formulation {
    /// Modality-autoregressive: block-causal over modalities, actions last.
    #[serde(rename = "modar")]
    ModAr,
    /// All targets and actions denoised jointly with one shared timestep.
    #[serde(rename = "unified")]
    Unified,
    /// Unified's mask and sampler, but an independent timestep per stream in training.
    #[serde(rename = "independent-noise")]
    IndependentNoise,
    /// Every target (and the action chunk) predicted independently from the observation.
    #[serde(rename = "disjoint")]
    Disjoint,
    /// A flow-matching policy: observation -> actions, no future prediction.
    #[serde(rename = "action-only")]
    ActionOnly,
}

/// How a formulation draws flow timesteps in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TauSharing {
    /// One tau per sample per stream, each from that stream's distribution.
    PerStream,
    /// One tau per sample shared by every stream, from the shared distribution.
    Shared,
}

/// What a segment of the token sequence holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// Current-frame observation tokens (flow time 1, never denoised).
    Observation,
    /// A copy of a finished modality: context-noised in training; at inference clean, or
    /// re-noised to `sampling.context_tau` when that is below 1.
    Context(Modality),
    /// A noisy copy being denoised: a modality's prediction copy or the action chunk.
    Prediction(Stream),
}

impl Formulation {
    pub const ALL: [Formulation; 5] = [
        Formulation::ModAr,
        Formulation::Unified,
        Formulation::IndependentNoise,
        Formulation::Disjoint,
        Formulation::ActionOnly,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Formulation::ModAr => "modar",
            Formulation::Unified => "unified",
            Formulation::IndependentNoise => "independent-noise",
            Formulation::Disjoint => "disjoint",
            Formulation::ActionOnly => "action-only",
        }
    }

    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name).ok_or_else(|| ModarError::Unknown {
            kind: "formulation",
            name: name.into(),
            expected: Self::ALL.map(|f| f.name()).join(", "),
        })
    }

    /// How training timesteps are drawn.
    pub fn tau_sharing(self) -> TauSharing {
        match self {
            Formulation::ModAr | Formulation::IndependentNoise => TauSharing::PerStream,
            Formulation::Unified | Formulation::Disjoint | Formulation::ActionOnly => TauSharing::Shared,
        }
    }

    /// The training sequence's segments for predicted `modalities` (in generation order):
    /// ModAR: observation | context copies | prediction copies | actions;
    /// the others: observation | prediction copies | actions.
    pub fn training_segments(self, modalities: &[Modality]) -> Vec<Role> {
        let mut roles = vec![Role::Observation];
        if self == Formulation::ActionOnly {
            roles.push(Role::Prediction(Stream::Actions));
            return roles;
        }
        if self == Formulation::ModAr {
            roles.extend(modalities.iter().map(|&m| Role::Context(m)));
        }
        roles.extend(modalities.iter().map(|&m| Role::Prediction(Stream::Modality(m))));
        roles.push(Role::Prediction(Stream::Actions));
        roles
    }

    /// The sampling plan: phases of streams denoised together, in order.
    pub fn sampling_phases(self, modalities: &[Modality]) -> Vec<Vec<Stream>> {
        let all: Vec<Stream> = modalities.iter().map(|&m| Stream::Modality(m)).chain([Stream::Actions]).collect();
        match self {
            Formulation::ModAr => all.into_iter().map(|s| vec![s]).collect(),
            Formulation::Unified | Formulation::IndependentNoise | Formulation::Disjoint => vec![all],
            Formulation::ActionOnly => vec![vec![Stream::Actions]],
        }
    }

    /// May a token of segment `query` attend to a token of segment `key`?
    /// `order` is the generation order, used for ModAR's block-causal rule (§3.2: the
    /// prediction copy of m_k sees the observation and the context copies of m_1..m_{k-1},
    /// the factorisation (1); actions see every context).
    ///
    /// ```
    /// use modar_core::formulation::{Formulation, Role};
    /// use modar_core::{Modality, Stream};
    ///
    /// let order = [Modality::Tracks, Modality::Dino, Modality::Depth, Modality::Rgb];
    /// let predict = |m| Role::Prediction(Stream::Modality(m));
    /// let f = Formulation::ModAr;
    /// // Depth is predicted from tracks and DINO, never from RGB (later in the order).
    /// assert!(f.visible(predict(Modality::Depth), Role::Context(Modality::Dino), &order));
    /// assert!(!f.visible(predict(Modality::Depth), Role::Context(Modality::Rgb), &order));
    /// // A prediction copy never sees its own clean context copy: no target leakage.
    /// assert!(!f.visible(predict(Modality::Depth), Role::Context(Modality::Depth), &order));
    /// // Actions, generated last, see every generated modality and the observation.
    /// let act = Role::Prediction(Stream::Actions);
    /// assert!(order.iter().all(|&m| f.visible(act, Role::Context(m), &order)));
    /// assert!(f.visible(act, Role::Observation, &order));
    /// // Unified denoises all streams together: predictions see each other.
    /// assert!(Formulation::Unified.visible(act, predict(Modality::Rgb), &order));
    /// assert!(!f.visible(act, predict(Modality::Rgb), &order));
    /// ```
    pub fn visible(self, query: Role, key: Role, order: &[Modality]) -> bool {
        let rank = |m: Modality| order.iter().position(|&o| o == m).unwrap_or(usize::MAX);
        match (query, key) {
            (_, Role::Observation) => true,
            (Role::Observation, _) => false,
            (q, k) if q == k => true,
            (Role::Context(qm), Role::Context(km)) => rank(km) < rank(qm),
            (Role::Prediction(Stream::Modality(qm)), Role::Context(km)) => rank(km) < rank(qm),
            (Role::Prediction(Stream::Actions), Role::Context(_)) => true,
            (Role::Context(_), Role::Prediction(_)) => false,
            (Role::Prediction(_), Role::Prediction(_)) => {
                matches!(self, Formulation::Unified | Formulation::IndependentNoise)
            }
        }
    }

    /// Segment-level visibility: `[query][key]`.
    pub fn segment_mask(self, roles: &[Role], order: &[Modality]) -> Vec<Vec<bool>> {
        roles.iter().map(|&q| roles.iter().map(|&k| self.visible(q, k, order)).collect()).collect()
    }
}

impl std::str::FromStr for Formulation {
    type Err = ModarError;
    fn from_str(s: &str) -> Result<Self> {
        Self::parse(s)
    }
}

/// Expands a segment mask (`[query segment][key segment]`) to tokens: `[Nq, Nk]`
/// row-major, `true` = may attend.
pub fn token_mask(segment_mask: &[Vec<bool>], query_lens: &[usize], key_lens: &[usize]) -> Vec<bool> {
    let nk: usize = key_lens.iter().sum();
    let nq: usize = query_lens.iter().sum();
    let mut out = Vec::with_capacity(nq * nk);
    for (qi, &ql) in query_lens.iter().enumerate() {
        let mut row = Vec::with_capacity(nk);
        for (ki, &kl) in key_lens.iter().enumerate() {
            row.extend(std::iter::repeat_n(segment_mask[qi][ki], kl));
        }
        for _ in 0..ql {
            out.extend_from_slice(&row);
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use Modality::{Depth, Dino, Tracks};

    const ORDER: [Modality; 3] = [Tracks, Dino, Depth];

    fn mask(f: Formulation) -> Vec<String> {
        let roles = f.training_segments(&ORDER);
        f.segment_mask(&roles, &ORDER)
            .into_iter()
            .map(|row| row.into_iter().map(|v| if v { '1' } else { '.' }).collect())
            .collect()
    }

    #[test]
    fn modar_mask_is_block_causal_with_actions_last() {
        // rows/cols: obs | ctx tracks, dino, depth | pred tracks, dino, depth | actions
        assert_eq!(
            mask(Formulation::ModAr),
            vec![
                "1.......", // obs sees only itself (cacheable)
                "11......", // ctx tracks: obs + itself
                "111.....", // ctx dino: obs + ctx tracks + itself
                "1111....", // ctx depth
                "1...1...", // pred tracks: obs + itself
                "11...1..", // pred dino: obs + ctx tracks + itself
                "111...1.", // pred depth: obs + ctx tracks, dino + itself
                "1111...1", // actions: obs + every context copy + itself
            ]
        );
    }

    #[test]
    fn unified_and_independent_noise_see_all_targets() {
        let expect = vec!["1....", "11111", "11111", "11111", "11111"];
        assert_eq!(mask(Formulation::Unified), expect);
        assert_eq!(mask(Formulation::IndependentNoise), expect);
    }

    #[test]
    fn disjoint_targets_and_actions_never_meet() {
        assert_eq!(mask(Formulation::Disjoint), vec!["1....", "11...", "1.1..", "1..1.", "1...1"]);
    }

    #[test]
    fn action_only_sees_observation_and_itself() {
        assert_eq!(mask(Formulation::ActionOnly), vec!["1.", "11"]);
    }

    #[test]
    fn reverse_order_is_config_not_code() {
        let order = [Depth, Dino, Tracks];
        let f = Formulation::ModAr;
        let roles = f.training_segments(&order);
        // pred tracks (last in this order) sees ctx depth and ctx dino.
        let pred_tracks = roles.iter().position(|&r| r == Role::Prediction(Stream::Modality(Tracks))).unwrap();
        let ctx_depth = roles.iter().position(|&r| r == Role::Context(Depth)).unwrap();
        assert!(f.segment_mask(&roles, &order)[pred_tracks][ctx_depth]);
        assert!(!f.segment_mask(&roles, &ORDER)[pred_tracks][ctx_depth]);
    }

    #[test]
    fn token_mask_expands_segments() {
        let m = token_mask(&[vec![true, false], vec![true, true]], &[1, 2], &[1, 2]);
        assert_eq!(m, vec![true, false, false, true, true, true, true, true, true]);
    }

    #[test]
    fn sampling_plans() {
        let p = Formulation::ModAr.sampling_phases(&ORDER);
        assert_eq!(p.len(), 4);
        assert_eq!(p[3], vec![Stream::Actions]);
        assert_eq!(Formulation::Unified.sampling_phases(&ORDER).len(), 1);
        assert_eq!(Formulation::ActionOnly.sampling_phases(&ORDER), vec![vec![Stream::Actions]]);
    }
}
