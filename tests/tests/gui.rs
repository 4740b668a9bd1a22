//! `modar gui` from the command line: without a display it says what it needs instead
//! of panicking, and its flags are checked before a window opens.
//! (The workbench itself is tested headless through egui_kittest in app/src/gui/tests.rs.)
#![allow(clippy::unwrap_used)]

use std::process::Command;

use modar_tests::modar_bin;

#[test]
fn without_a_display_the_workbench_says_what_it_needs() {
    let out = Command::new(modar_bin())
        .args(["gui", "--checkpoint", "assets/default/tiny-sim.safetensors"])
        .current_dir(env!("MODAR_ROOT"))
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("WAYLAND_SOCKET")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("could not open the workbench window"), "{err}");
    assert!(err.contains("xvfb-run") && err.contains("modar inspect --save"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_bad_window_size_is_named() {
    let out = Command::new(modar_bin()).args(["gui", "--window-size", "wide"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("--window-size `wide`: expected WIDTHxHEIGHT"), "{err}");
}
