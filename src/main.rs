//! The `gse` binary: parse arguments, call the library, map the outcome to an exit
//! code (0 ok, 1 a check failed, 2 usage, I/O or internal error).
//!
//! Before anything else it installs the signal handlers of `gse::io::guard`: SIGINT,
//! SIGTERM and SIGHUP remove this run's staging and lock and then end the process
//! with the conventional status; a SIGBUS in a memory-mapped input names the file,
//! removes staging and exits 2.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

/// Restores the default SIGPIPE action so `gse inspect … | head` ends quietly like
/// other Unix tools instead of panicking in `println!` (Rust ignores SIGPIPE).
#[cfg(unix)]
fn reset_sigpipe() {
    // SAFETY: installing the default disposition for one signal, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn reset_sigpipe() {}

/// The allocator: jemalloc on Linux. Every tensor-sized buffer (a target decoded to
/// f32, its W̃0 encoded, the SVD's Krylov bases) is larger than glibc's mmap threshold,
/// so glibc maps each one anew and the kernel faults in and clears every page of it
/// again: 12.6 % of all CPU samples of a 4B init went to `clear_page_erms` alone.
/// jemalloc reuses freed extents instead (system time of that init 21.0 -> 6.7 s,
/// with decode and encode writing into uninitialized capacity, `io::dtype`).
/// Raising glibc's threshold cannot help: it is capped at 32 MiB, and blocks of
/// per-thread heaps fragment (a 4B init once peaked at 2.8 GiB of anonymous memory).
#[cfg(target_os = "linux")]
#[global_allocator]
static ALLOC: Zeroing = Zeroing(tikv_jemallocator::Jemalloc);

/// jemalloc, with zeroed blocks (`vec![0.0; n]`, `Mat::zeros`) cleared by `memset`.
/// jemalloc's own `calloc` zeroes a reused extent by handing its pages back to the
/// kernel (`MADV_DONTNEED`), so the next write faults each 4 KiB page in again and the
/// kernel clears it: an adapter-only init of the full 4B took 560,000 page faults for
/// a peak of 0.4 GB, and 3.1–3.8 s of system time. Cleared here, the reused pages stay
/// mapped: 151,000–196,000 faults, 2.0–2.7 s (docs/PERFORMANCE.md). jemalloc's
/// `thp:always` also clears by `memset`, but its huge pages took 2.5–2.9 s of system
/// time (the kernel clears 2 MiB at a fault) and 0.1 GB more memory.
#[cfg(target_os = "linux")]
struct Zeroing(tikv_jemallocator::Jemalloc);

// SAFETY: every method forwards to jemalloc's, which upholds `GlobalAlloc`'s contract;
// `alloc_zeroed` returns jemalloc's block of `layout.size()` bytes with every byte
// written 0, which is what the contract asks of it.
#[cfg(target_os = "linux")]
unsafe impl std::alloc::GlobalAlloc for Zeroing {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: the caller's guarantees for `layout` are jemalloc's.
        unsafe { self.0.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: as `alloc`; a non-null block holds `layout.size()` writable bytes.
        unsafe {
            let p = self.0.alloc(layout);
            if !p.is_null() {
                p.write_bytes(0, layout.size());
            }
            p
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: `ptr` came from this allocator, that is from jemalloc, with `layout`.
        unsafe { self.0.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        // SAFETY: as `dealloc`, with the caller's guarantees for `new_size`.
        unsafe { self.0.realloc(ptr, layout, new_size) }
    }
}

/// jemalloc's options, read when it starts. `oversize_threshold:0`: blocks of 8 MiB
/// and more stay in the ordinary arenas, which keep freed pages for reuse (by default
/// they go to an arena of their own that returns them to the kernel at once, which is
/// glibc's behaviour again). `dirty_decay_ms:-1`: freed pages are never handed back
/// to the kernel while gse runs. With the default 10 s, jemalloc purged about 1 GB of
/// them during an adapter-only init of the 4B (bases and blocks of the SVD freed and
/// allocated again target after target), and each page faulted in again: 180,000
/// faults against 90,000, for a lower peak (305–320 MiB against 341–433 MiB, with
/// the decode buffers sized once; docs/PERFORMANCE.md). What gse frees it allocates
/// again soon, so the peak bounds what is kept. `_RJEM_MALLOC_CONF` in the
/// environment overrides these.
#[cfg(target_os = "linux")]
#[export_name = "_rjem_malloc_conf"]
static MALLOC_CONF: ConfString = ConfString(c"oversize_threshold:0,dirty_decay_ms:-1".as_ptr());

/// A `const char *` that C reads at start-up.
#[cfg(target_os = "linux")]
#[repr(transparent)]
struct ConfString(*const std::ffi::c_char);

// SAFETY: it points to a string literal, immutable and 'static.
#[cfg(target_os = "linux")]
unsafe impl Sync for ConfString {}

fn main() -> ExitCode {
    reset_sigpipe();
    gse::io::guard::install();
    let matches = gse::cli::Cli::command().get_matches();
    let cli = gse::cli::Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    if let Some(verb) = matches.subcommand_name() {
        gse::io::staging::set_verb(verb);
    }
    match gse::commands::run(cli) {
        Ok(gse::commands::Outcome::Ok) => ExitCode::SUCCESS,
        Ok(gse::commands::Outcome::CheckFailed) => ExitCode::from(1),
        Err(err) => {
            eprintln!("error: {err}");
            let mut source = std::error::Error::source(&err);
            while let Some(s) = source {
                eprintln!("  Caused by: {s}");
                source = s.source();
            }
            if let Some(hint) = err.hint() {
                eprintln!("hint: {hint}");
            }
            ExitCode::from(2)
        }
    }
}
