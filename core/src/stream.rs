//! The output streams of a world-action model: four future modalities and actions.

use serde::{Deserialize, Serialize};

use crate::error::{ModarError, Result};

/// A predicted future modality (paper section 3: M = {rgb, depth, dino, tracks}).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    /// Point tracks: one token per (future time, query point) with (dx, dy, visibility).
    Tracks,
    /// DINOv2 patch features.
    Dino,
    /// Planar depth in metres, patchified.
    Depth,
    /// RGB image, patchified.
    Rgb,
}

impl Modality {
    /// All modalities in the paper's generation order.
    pub const ALL: [Modality; 4] = [Modality::Tracks, Modality::Dino, Modality::Depth, Modality::Rgb];

    /// Lower-case name used in configs, entity paths and the CLI.
    pub fn name(self) -> &'static str {
        match self {
            Modality::Tracks => "tracks",
            Modality::Dino => "dino",
            Modality::Depth => "depth",
            Modality::Rgb => "rgb",
        }
    }

    /// Parses a modality name; the error lists the valid names.
    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name.trim()).ok_or_else(|| ModarError::Unknown {
            kind: "modality",
            name: name.to_string(),
            expected: "tracks, dino, depth, rgb".into(),
        })
    }

    /// Parses a comma-separated, ordered list such as `tracks,dino,depth`.
    pub fn parse_list(list: &str) -> Result<Vec<Self>> {
        list.split(',').filter(|s| !s.trim().is_empty()).map(Self::parse).collect()
    }
}

/// An output stream: a future modality or the action chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Stream {
    Modality(Modality),
    Actions,
}

impl Stream {
    pub fn name(self) -> &'static str {
        match self {
            Stream::Modality(m) => m.name(),
            Stream::Actions => "actions",
        }
    }

    pub fn modality(self) -> Option<Modality> {
        match self {
            Stream::Modality(m) => Some(m),
            Stream::Actions => None,
        }
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::fmt::Display for Modality {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
