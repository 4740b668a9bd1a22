//! A mutational fuzzer on stable Rust for the readers of outside bytes, run in-process
//! as ordinary tests (`scripts/fuzz --minutes N` runs them longer).
//!
//! Why not cargo-fuzz/libFuzzer (nightly only), cargo-afl (builds AFL++ with an LLVM
//! toolchain this project does not otherwise need) or honggfuzz (its own build and
//! system libraries): the readers here are structured (MCAP chunks under CRCs, safetensors
//! headers, msgpack maps, TOML), so random bytes mostly die at the first check. Each
//! target instead mutates *inside* the structure (a message payload of a re-encoded MCAP,
//! the JSON header of a safetensors file, a field of a msgpack map) as well as the raw
//! bytes, from seeds made by the project's own writers, and calls the real reader. No
//! coverage feedback: the structure-aware mutations are what reach deep.
//!
//! A run fails on a panic (its input is saved under `$MODAR_FUZZ_CRASHES`, default
//! `target/fuzz-crashes`) or on one allocation over [`ALLOC_BOUND`] while an input is
//! being read: [`BoundedAlloc`] (the test binary's global allocator) writes the input
//! out and aborts instead of letting a corrupted size field allocate it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The largest single allocation a reader may make for one fuzzed input (each is at most
/// a few MB): 256 MiB (`MODAR_FUZZ_ALLOC_BOUND` bytes when set, to hunt smaller ones).
pub const ALLOC_BOUND: usize = 256 << 20;
static BOUND: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(ALLOC_BOUND);

fn set_bound_from_env() {
    if let Some(b) = std::env::var("MODAR_FUZZ_ALLOC_BOUND").ok().and_then(|v| v.parse().ok()) {
        BOUND.store(b, std::sync::atomic::Ordering::Relaxed);
    }
}

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    /// The input this thread is reading (targets run side by side on several threads).
    static CURRENT: Cell<(*const u8, usize)> = const { Cell::new((std::ptr::null(), 0)) };
    /// The largest allocation made while this thread's inputs were read.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

/// An allocator (the system's by default), bounded while a fuzzed input is read on this
/// thread: declare it as `#[global_allocator] static A: BoundedAlloc = BoundedAlloc(System);`
/// in a fuzzing test binary (or around the binary's own allocator).
#[derive(Debug)]
pub struct BoundedAlloc<A = System>(pub A);

// SAFETY: forwards to the inner allocator; the check itself allocates nothing while armed
// (raw `write(2)`), and disarms before it reports.
#[allow(unsafe_code)]
unsafe impl<A: GlobalAlloc> GlobalAlloc for BoundedAlloc<A> {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        unsafe { self.0.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        unsafe { self.0.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check(new_size);
        unsafe { self.0.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { self.0.dealloc(ptr, layout) }
    }
}

fn check(size: usize) {
    if !ARMED.try_with(Cell::get).unwrap_or(false) {
        return;
    }
    let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    if size > BOUND.load(std::sync::atomic::Ordering::Relaxed) {
        // Save the input without allocating, then abort (returning null would abort too,
        // without the input).
        let msg = b"fuzz: an allocation over the bound; input written to fuzz-oversized.bin\n";
        // SAFETY: plain syscalls on a valid buffer and a NUL-terminated path.
        #[allow(unsafe_code)]
        unsafe {
            libc::write(2, msg.as_ptr().cast(), msg.len());
            let fd = libc::open(c"fuzz-oversized.bin".as_ptr(), libc::O_WRONLY | libc::O_CREAT | libc::O_TRUNC, 0o644);
            let (ptr, len) = CURRENT.with(Cell::get);
            if fd >= 0 {
                libc::write(fd, ptr.cast(), len);
                libc::close(fd);
            }
        }
        // where it came from (allocating is safe once disarmed), then stop
        ARMED.with(|a| a.set(false));
        eprintln!("fuzz: {size} bytes asked for at\n{}", std::backtrace::Backtrace::force_capture());
        std::process::abort();
    }
}

/// The first panic messages of fuzzed inputs (any target), for the failure report.
static PANICS: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

/// splitmix64: small, fast, reproducible from its seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

/// Values that break size fields and parsers more often than random ones.
const INTERESTING: [u64; 12] =
    [0, 1, 0x7f, 0x80, 0xff, 0x7fff, 0xffff, 0x7fff_ffff, 0xffff_ffff, 1 << 32, i64::MAX as u64, u64::MAX];

/// 1 to 4 byte-level mutations of `input`: bit flips, interesting values at random
/// places (1, 2, 4 or 8 bytes, either endianness), inserted, deleted or duplicated runs,
/// truncation, a token of `dict` written over or inserted, a splice from `other`.
pub fn mutate(rng: &mut Rng, input: &[u8], dict: &[&[u8]], other: &[u8]) -> Vec<u8> {
    let mut b = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let n = b.len();
        match rng.below(9) {
            0 if n > 0 => {
                let i = rng.below(n);
                b[i] ^= 1 << rng.below(8);
            }
            1 if n > 0 => {
                let v = INTERESTING[rng.below(INTERESTING.len())];
                let width = [1, 2, 4, 8][rng.below(4)];
                let bytes = if rng.chance(2) { v.to_le_bytes() } else { v.to_be_bytes() };
                let at = rng.below(n);
                for (k, byte) in bytes.iter().take(width).enumerate() {
                    if let Some(slot) = b.get_mut(at + k) {
                        *slot = *byte;
                    }
                }
            }
            2 => {
                let at = rng.below(n + 1);
                let len = 1 + rng.below(16);
                let fill: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
                b.splice(at..at, fill);
            }
            3 if n > 0 => {
                let at = rng.below(n);
                let len = 1 + rng.below((n - at).min(64));
                b.drain(at..at + len);
            }
            4 if n > 0 => {
                let at = rng.below(n);
                let len = 1 + rng.below((n - at).min(64));
                let run = b[at..at + len].to_vec();
                let to = rng.below(b.len() + 1);
                b.splice(to..to, run);
            }
            5 => b.truncate(rng.below(n + 1)),
            6 if !dict.is_empty() => {
                let token = dict[rng.below(dict.len())];
                let at = rng.below(n + 1);
                if rng.chance(2) {
                    b.splice(at..at, token.iter().copied());
                } else {
                    let end = (at + token.len()).min(n);
                    b.splice(at..end, token.iter().copied());
                }
            }
            7 if !other.is_empty() && n > 0 => {
                let at = rng.below(n);
                let from = rng.below(other.len());
                let len = 1 + rng.below((other.len() - from).min(256));
                let end = (at + len).min(n);
                b.splice(at..end, other[from..from + len].iter().copied());
            }
            _ if n > 0 => {
                let i = rng.below(n);
                b[i] = rng.next_u64() as u8;
            }
            _ => b.push(rng.next_u64() as u8),
        }
    }
    b
}

/// How long each target runs: `MODAR_FUZZ_SECONDS` (default `default_secs`, a smoke run
/// in the ordinary test suite).
pub fn budget(default_secs: f64) -> Duration {
    let secs = std::env::var("MODAR_FUZZ_SECONDS").ok().and_then(|v| v.parse::<f64>().ok()).unwrap_or(default_secs);
    Duration::from_secs_f64(secs.max(0.0))
}

/// What one target's run did.
#[derive(Debug, Clone)]
pub struct Report {
    pub target: String,
    pub executions: u64,
    pub seconds: f64,
    pub largest_allocation: usize,
    pub crashes: Vec<PathBuf>,
}

/// Runs `target` for `budget`: each execution makes an input with `make` (from the rng)
/// and hands it to `read`, which must return (errors are fine) and never panic. Inputs
/// that panic are saved; the report goes to stderr and, as a JSON line, to
/// `$MODAR_FUZZ_REPORT` when set. Panics at the end if any input crashed.
pub fn run(
    target: &str,
    budget: Duration,
    seed: u64,
    mut make: impl FnMut(&mut Rng) -> Vec<u8>,
    read: impl Fn(&[u8]),
) -> Report {
    set_bound_from_env();
    let start = Instant::now();
    let mut rng = Rng::new(seed);
    let mut executions = 0u64;
    let mut crashes = Vec::new();
    LARGEST.with(|l| l.set(0));
    // a panicking input is reported once below (with the first panics' messages), not
    // with a backtrace per case
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        if let Ok(mut m) = PANICS.lock()
            && m.len() < 3
        {
            m.push(info.to_string());
        }
    }));
    while executions == 0 || start.elapsed() < budget {
        let input = make(&mut rng);
        CURRENT.with(|c| c.set((input.as_ptr(), input.len())));
        ARMED.with(|a| a.set(true));
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&input)));
        ARMED.with(|a| a.set(false));
        executions += 1;
        if outcome.is_err() {
            crashes.push(save_crash(target, &input));
            if crashes.len() >= 10 {
                break;
            }
        }
    }
    std::panic::set_hook(hook);
    let report = Report {
        target: target.to_string(),
        executions,
        seconds: start.elapsed().as_secs_f64(),
        largest_allocation: LARGEST.with(Cell::get),
        crashes,
    };
    eprintln!(
        "fuzz {}: {} executions in {:.1} s ({:.0}/s), largest allocation {} KiB, {} crashes",
        report.target,
        report.executions,
        report.seconds,
        report.executions as f64 / report.seconds.max(1e-9),
        report.largest_allocation / 1024,
        report.crashes.len()
    );
    if let Ok(path) = std::env::var("MODAR_FUZZ_REPORT") {
        let line = format!(
            "{{\"target\":\"{}\",\"executions\":{},\"seconds\":{:.1},\"largest_allocation\":{},\"crashes\":{}}}\n",
            report.target,
            report.executions,
            report.seconds,
            report.largest_allocation,
            report.crashes.len()
        );
        if let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(path) {
            let _ = f.write_all(line.as_bytes());
        }
    }
    let messages = PANICS.lock().map(|m| m.join("\n")).unwrap_or_default();
    assert!(report.crashes.is_empty(), "fuzz {target}: inputs that panicked: {:?}\n{messages}", report.crashes);
    report
}

/// Reads one saved input under the allocation bound (a regression test of a finding).
pub fn replay<T>(input: &[u8], read: impl FnOnce(&[u8]) -> T) -> T {
    CURRENT.with(|c| c.set((input.as_ptr(), input.len())));
    ARMED.with(|a| a.set(true));
    let out = read(input);
    ARMED.with(|a| a.set(false));
    out
}

fn save_crash(target: &str, input: &[u8]) -> PathBuf {
    let dir = std::env::var("MODAR_FUZZ_CRASHES").map(PathBuf::from).unwrap_or_else(|_| {
        let mut d = std::env::current_exe().unwrap_or_default();
        d.pop();
        d.join("fuzz-crashes")
    });
    let _ = std::fs::create_dir_all(&dir);
    let hash = input.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x100_0000_01b3));
    let path = dir.join(format!("{target}-{hash:016x}.bin"));
    let _ = std::fs::write(&path, input);
    path
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_change_the_input_and_are_reproducible() {
        let seed = b"the quick brown fox".to_vec();
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        let xs: Vec<Vec<u8>> = (0..50).map(|_| mutate(&mut a, &seed, &[b"{}"], b"other")).collect();
        let ys: Vec<Vec<u8>> = (0..50).map(|_| mutate(&mut b, &seed, &[b"{}"], b"other")).collect();
        assert_eq!(xs, ys, "same rng seed, same mutations");
        assert!(xs.iter().filter(|x| **x != seed).count() > 40, "most mutations change something");
        assert!(xs.iter().any(|x| x.len() != seed.len()), "some change the length");
    }

    #[test]
    fn a_panicking_reader_is_reported_with_its_input() {
        let dir = std::env::temp_dir().join(format!("modar-fuzz-self-{}", std::process::id()));
        // SAFETY: this test binary reads the variable only in `save_crash`, in this test.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("MODAR_FUZZ_CRASHES", &dir)
        };
        let caught = std::panic::catch_unwind(|| {
            run("self", Duration::from_millis(20), 1, |r| vec![r.next_u64() as u8], |b| assert!(b[0] != 3))
        });
        assert!(caught.is_err(), "an input with byte 3 panics within 20 ms of 1-byte inputs");
        let saved: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert!(!saved.is_empty());
        assert_eq!(std::fs::read(saved[0].path()).unwrap(), vec![3]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
