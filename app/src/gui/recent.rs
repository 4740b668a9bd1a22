//! Recently opened checkpoints and episode folders, kept across sessions in
//! `$XDG_CONFIG_HOME/modar/recent.json` (default `~/.config/modar/recent.json`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Entries kept per list.
const KEEP: usize = 8;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Recent {
    #[serde(default)]
    pub checkpoints: Vec<String>,
    #[serde(default)]
    pub folders: Vec<String>,
}

/// Where the list lives; `None` when neither XDG_CONFIG_HOME nor HOME is set.
pub fn default_path() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_CONFIG_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".config")))?;
    Some(base.join("modar").join("recent.json"))
}

impl Recent {
    /// The saved list; a missing or unreadable file gives an empty one (it is only a
    /// convenience, never a reason not to start).
    pub fn load(path: Option<&Path>) -> Self {
        path.and_then(|p| std::fs::read_to_string(p).ok())
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default()
    }

    /// Moves `item` to the front of `list`.
    pub fn push(list: &mut Vec<String>, item: &str) {
        list.retain(|x| x != item);
        list.insert(0, item.to_string());
        list.truncate(KEEP);
    }

    /// Writes the list (temp file + rename, so a crash never leaves half a file).
    pub fn save(&self, path: Option<&Path>) -> std::io::Result<()> {
        let Some(path) = path else { return Ok(()) };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(self).map_err(std::io::Error::other)?)?;
        std::fs::rename(tmp, path)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_entry_comes_first_once_and_the_list_survives_a_round_trip() {
        let mut r = Recent::default();
        for i in 0..10 {
            Recent::push(&mut r.checkpoints, &format!("c{i}"));
        }
        Recent::push(&mut r.checkpoints, "c5");
        assert_eq!(r.checkpoints.len(), KEEP);
        assert_eq!(&r.checkpoints[..3], ["c5", "c9", "c8"]);
        assert_eq!(r.checkpoints.iter().filter(|c| *c == "c5").count(), 1);
        let path = std::env::temp_dir().join(format!("modar-recent-{}", std::process::id())).join("recent.json");
        r.save(Some(&path)).unwrap();
        assert_eq!(Recent::load(Some(&path)), r);
        // A damaged file is an empty list, not an error.
        std::fs::write(&path, "{ not json").unwrap();
        assert_eq!(Recent::load(Some(&path)), Recent::default());
    }
}
