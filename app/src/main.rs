//! `modar`: the ModAR Workbench command-line tool.

mod cli;
mod gui;
mod session;

// Links Intel MKL's static libraries when built with `--features mkl`.
#[cfg(feature = "mkl")]
extern crate intel_mkl_src;

// candle allocates a fresh buffer per op; glibc hands large ones back to the kernel and
// every reuse page-faults (measured: a third of a tiny-preset training step in
// clear_page). mimalloc keeps them.
#[cfg(not(test))]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
/// The unit tests' allocator: the same, bounded while a fuzzed input is read (the serve
/// request fuzz target, `session::serve::tests`).
#[cfg(test)]
#[global_allocator]
static GLOBAL: modar_tests::fuzz::BoundedAlloc<mimalloc::MiMalloc> =
    modar_tests::fuzz::BoundedAlloc(mimalloc::MiMalloc);

/// `mi_option_purge_delay`: its index in the mimalloc header of the pinned libmimalloc-sys.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never return freed pages to the OS: a tiny-preset training step went from ~8 s to
/// ~4 s (forward 4.0 s -> 0.9 s) once page faults stopped. Peak RSS is unchanged.
#[allow(unsafe_code)]
fn keep_freed_pages() {
    // SAFETY: mi_option_set only stores an integer option; any value is valid for it.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

/// Thread-pool settings for a 2-core machine, unless the user set them: candle's barrier
/// pool and Intel OpenMP otherwise spin-wait for work and steal the core the other pool
/// needs (paper-preset inference with MKL: 10.2 s -> 8.9 s).
///
/// And the thread count itself, fixed once in `RAYON_NUM_THREADS`: without it candle asks
/// for its default (the physical cores, from /proc/cpuinfo, read and parsed anew) on every
/// matrix product, which was 11 % of a tiny-preset inference's samples on a 2-core VM.
#[allow(unsafe_code)]
fn tune_thread_pools() {
    let threads = candle_core::utils::get_num_threads().to_string();
    for (key, value) in
        [("CANDLE_BARRIER_POOL_SPIN_LIMIT", "0"), ("KMP_BLOCKTIME", "0"), ("RAYON_NUM_THREADS", threads.as_str())]
    {
        if std::env::var_os(key).is_none() {
            // SAFETY: called first thing in main, before any thread exists, so nothing
            // reads the environment concurrently.
            unsafe { std::env::set_var(key, value) }
        }
    }
}

/// candle's elementwise ops on the thread that calls them (`CANDLE_NUM_THREADS=1`, unless
/// the user set it): for data-parallel CPU ranks, each of which runs its ops on its own
/// thread pool (`cli::cpu_ranks`). candle reads it once, when its pool first starts.
#[allow(unsafe_code)]
pub(crate) fn elementwise_on_calling_thread() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: the training commands call this before their first tensor op and before
        // they start any thread, so nothing reads the environment concurrently.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") }
    }
}

/// Dies quietly on a closed pipe (`modar info | head`) as command-line tools do, instead
/// of Rust's default of ignoring SIGPIPE and panicking in `println!`.
#[allow(unsafe_code)]
fn default_sigpipe() {
    // SAFETY: restoring the default disposition of one signal, before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    default_sigpipe();
    tune_thread_pools();
    keep_freed_pages();
    match cli::run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
