//! Embeds the MuJoCo library folder as the binary's rpath, so `modar` (and the tests)
//! find `libmujoco.so` without LD_LIBRARY_PATH. The folder comes from
//! MUJOCO_DYNAMIC_LINK_DIR (set in .cargo/config.toml; filled by scripts/setup-mujoco).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
