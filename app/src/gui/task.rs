//! Work that takes longer than a frame, on its own thread: the UI polls for the result
//! each frame and never waits on it.

use std::sync::mpsc::{Receiver, channel};
use std::time::Instant;

use eframe::egui;

/// A running piece of work producing a `T`.
#[derive(Debug)]
pub struct Task<T> {
    rx: Receiver<T>,
    pub started: Instant,
}

impl<T: Send + 'static> Task<T> {
    /// Runs `work` on a new thread; the UI is woken when it finishes. A panic in `work`
    /// becomes `on_panic`'s value instead of taking the window down.
    pub fn spawn(ctx: &egui::Context, work: impl FnOnce() -> T + Send + 'static, on_panic: fn(String) -> T) -> Self {
        let (tx, rx) = channel();
        let ctx = ctx.clone();
        std::thread::spawn(move || {
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).unwrap_or_else(|p| {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                on_panic(msg)
            });
            // The receiver is gone only when the window closed: nothing to tell.
            let _ = tx.send(out);
            ctx.request_repaint();
        });
        Self { rx, started: Instant::now() }
    }

    /// The result, once; `None` while the work runs.
    pub fn poll(&mut self) -> Option<T> {
        // Disconnected cannot happen before the value is sent: the thread sends last.
        self.rx.try_recv().ok()
    }
}
