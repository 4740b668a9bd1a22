//! One writer per folder: `modar train --out RUN` and `modar sim record --out DIR` hold a
//! lock file in the folder for as long as they write it. The file names its holder (pid,
//! command, start time) and is locked with the OS's advisory file lock, which the kernel
//! drops when the process ends however it ends, so:
//!
//! - a second writer finds the lock held and is refused with a message naming the holder;
//! - a lock file left by a killed process (the file still there, its OS lock gone) is
//!   recognised as stale, reported, and taken over.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::error::{ModarError, Result};

/// The lock file's name inside a locked folder.
pub const LOCK_FILE: &str = ".modar.lock";

/// A held lock on a folder; released (and its file removed) when dropped.
#[derive(Debug)]
pub struct DirLock {
    path: PathBuf,
    file: Option<File>,
    /// The holder a stale lock file named, when this lock took one over.
    pub took_over: Option<String>,
}

fn io(path: &Path, e: std::io::Error) -> ModarError {
    ModarError::Lock { path: path.to_path_buf(), reason: e.to_string() }
}

fn now_secs() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// The holder text of a lock file, one line: `pid N: WHAT (started at unix time T)`.
fn holder(what: &str) -> String {
    format!("pid {}: {what} (started at unix time {})", std::process::id(), now_secs())
}

/// "started N s ago" from a holder line, for messages.
fn describe(held: &str) -> String {
    let since = held
        .rsplit_once("unix time ")
        .and_then(|(_, t)| t.trim().trim_end_matches(')').parse::<u64>().ok())
        .map(|t| format!(", {} s ago", now_secs().saturating_sub(t)))
        .unwrap_or_default();
    format!("{}{since}", held.trim())
}

impl DirLock {
    /// Locks `dir` (created if missing) for `what` (e.g. `modar train --out run`), or
    /// fails naming the process that holds it.
    pub fn acquire(dir: &Path, what: &str) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut held = String::new();
                let _ = file.read_to_string(&mut held);
                let who = if held.trim().is_empty() { "another process".to_string() } else { describe(&held) };
                return Err(ModarError::Lock {
                    path: dir.to_path_buf(),
                    reason: format!(
                        "the folder is being written by {who}; wait for it to finish or stop it \
                         (two writers would interleave its files)"
                    ),
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(&path, e)),
        }
        let mut stale = String::new();
        let _ = file.read_to_string(&mut stale);
        let took_over = (!stale.trim().is_empty()).then(|| describe(&stale));
        file.set_len(0).map_err(|e| io(&path, e))?;
        file.seek(SeekFrom::Start(0)).map_err(|e| io(&path, e))?;
        writeln!(file, "{}", holder(what)).map_err(|e| io(&path, e))?;
        file.sync_data().map_err(|e| io(&path, e))?;
        Ok(Self { path, file: Some(file), took_over })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Removes the `*.partial` files in the locked folder (not below it): every writer of
    /// the folder holds this lock, so any there now were left by a writer that was killed
    /// mid-file. Returns how many.
    pub fn remove_partials(&self) -> Result<usize> {
        let dir = self.path.parent().unwrap_or(Path::new("."));
        let entries = std::fs::read_dir(dir).map_err(|e| io(dir, e))?;
        let mut n = 0;
        for entry in entries.flatten() {
            let p = entry.path();
            if p.is_file() && p.file_name().is_some_and(|f| f.to_string_lossy().ends_with(".partial")) {
                std::fs::remove_file(&p).map_err(|e| io(&p, e))?;
                n += 1;
            }
        }
        Ok(n)
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        // Removed while still locked, so no other process can take the old file for a
        // stale one; the OS lock goes with the handle.
        let _ = std::fs::remove_file(&self.path);
        self.file.take();
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("modar-lock-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_second_writer_is_refused_naming_the_first() {
        let d = dir("second");
        let first = DirLock::acquire(&d, "modar train --out run").unwrap();
        assert!(first.took_over.is_none());
        let e = DirLock::acquire(&d, "modar sim record --out run").unwrap_err().to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        assert!(e.contains("modar train --out run") && e.contains("s ago"), "{e}");
        drop(first);
        assert!(!d.join(LOCK_FILE).exists(), "released locks leave no file");
        let again = DirLock::acquire(&d, "modar sim record --out run").unwrap();
        assert!(again.took_over.is_none());
        drop(again);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn partial_files_in_the_locked_folder_are_removed_and_others_kept() {
        let d = dir("partials");
        std::fs::create_dir_all(d.join("sub")).unwrap();
        for f in ["a.mcap.partial", "b.json.partial", "a.mcap", "sub/c.mcap.partial"] {
            std::fs::write(d.join(f), b"x").unwrap();
        }
        let lock = DirLock::acquire(&d, "modar sim record --out run").unwrap();
        assert_eq!(lock.remove_partials().unwrap(), 2);
        assert!(!d.join("a.mcap.partial").exists() && !d.join("b.json.partial").exists());
        assert!(d.join("a.mcap").exists() && d.join("sub/c.mcap.partial").exists() && lock.path().exists());
        drop(lock);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_lock_file_left_by_a_dead_process_is_taken_over() {
        let d = dir("stale");
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(LOCK_FILE), "pid 999999: modar train --out run (started at unix time 1)\n").unwrap();
        let lock = DirLock::acquire(&d, "modar train --out run --resume").unwrap();
        let stale = lock.took_over.clone().unwrap();
        assert!(stale.starts_with("pid 999999: modar train --out run"), "{stale}");
        let held = std::fs::read_to_string(lock.path()).unwrap();
        assert!(held.starts_with(&format!("pid {}: modar train --out run --resume", std::process::id())), "{held}");
        drop(lock);
        let _ = std::fs::remove_dir_all(&d);
    }
}
