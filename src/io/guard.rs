//! What must happen even when the process is killed by a signal: removing the
//! staging trees and lock files of this run, and turning a fault in a memory-mapped
//! input (SIGBUS: the file shrank or its storage failed under the map) into a
//! message that names the file and exit status 2.
//!
//! Registries: paths to remove ([`register_tree`], [`register_file`]) and mapped
//! input ranges ([`register_map`]) live in fixed-size static tables of atomics, filled
//! outside the handlers with NUL-terminated strings prepared up front (and never
//! freed, so a handler running on another thread never reads freed memory; a run
//! registers a handful). A full table only loses the signal-time cleanup of the
//! extra entry, never correctness of the normal path.
//!
//! Handlers use only async-signal-safe calls: `write`, `open`/`openat`,
//! `getdents64`, `unlinkat`, `rmdir`, `lseek`, `close`, `sigaction`, `raise`,
//! `_exit`. Staging trees are at most a few levels deep; removal recurses to
//! [`MAX_DEPTH`] with a 2 KiB buffer per level on the interrupted thread's stack.
//! SIGINT, SIGTERM and SIGHUP clean up and then re-raise with the default action, so
//! the exit status is the conventional one (130, 143, 129 in a shell). A SIGBUS
//! whose address is not in a registered map is handed to the previous handler.

use std::ffi::CString;
use std::os::unix::ffi::OsStrExt;
use std::path::Path;
use std::ptr::null_mut;
use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};
use std::sync::OnceLock;

use libc::c_char;

const CLEANUP_SLOTS: usize = 64;
const MAP_SLOTS: usize = 1024;
/// Directory levels a staging tree may have for signal-time removal.
pub const MAX_DEPTH: usize = 12;

static TREES: [AtomicPtr<c_char>; CLEANUP_SLOTS] =
    [const { AtomicPtr::new(null_mut()) }; CLEANUP_SLOTS];
static FILES: [AtomicPtr<c_char>; CLEANUP_SLOTS] =
    [const { AtomicPtr::new(null_mut()) }; CLEANUP_SLOTS];

struct MapSlot {
    /// 0 free, 1 being filled, 2 live.
    state: AtomicUsize,
    start: AtomicUsize,
    len: AtomicUsize,
    path: AtomicPtr<c_char>,
}

static MAPS: [MapSlot; MAP_SLOTS] = [const {
    MapSlot {
        state: AtomicUsize::new(0),
        start: AtomicUsize::new(0),
        len: AtomicUsize::new(0),
        path: AtomicPtr::new(null_mut()),
    }
}; MAP_SLOTS];

static OLD_BUS: OnceLock<libc::sigaction> = OnceLock::new();

fn c_path(p: &Path) -> *mut c_char {
    let bytes = p.as_os_str().as_bytes().to_vec();
    match CString::new(bytes) {
        // Leaked on purpose: see the module header.
        Ok(c) => c.into_raw(),
        Err(_) => null_mut(),
    }
}

/// Unregisters a path when dropped (the normal path removed or kept it itself).
#[derive(Debug)]
pub struct CleanupToken {
    table: &'static [AtomicPtr<c_char>; CLEANUP_SLOTS],
    slot: Option<usize>,
}

impl Drop for CleanupToken {
    fn drop(&mut self) {
        if let Some(i) = self.slot {
            self.table[i].store(null_mut(), Ordering::SeqCst);
        }
    }
}

fn register(table: &'static [AtomicPtr<c_char>; CLEANUP_SLOTS], p: &Path) -> CleanupToken {
    let c = c_path(p);
    let slot = (!c.is_null())
        .then(|| {
            table.iter().position(|s| {
                s.compare_exchange(null_mut(), c, Ordering::SeqCst, Ordering::SeqCst)
                    .is_ok()
            })
        })
        .flatten();
    CleanupToken { table, slot }
}

/// A directory tree this run created, removed if a signal ends the run.
pub fn register_tree(p: &Path) -> CleanupToken {
    register(&TREES, p)
}

/// A file this run created (a lock, a partial file), removed if a signal ends the
/// run, after every registered tree.
pub fn register_file(p: &Path) -> CleanupToken {
    register(&FILES, p)
}

/// Unregisters a mapped range when dropped.
#[derive(Debug)]
pub struct MapToken(Option<usize>);

impl Drop for MapToken {
    fn drop(&mut self) {
        if let Some(i) = self.0 {
            MAPS[i].state.store(0, Ordering::SeqCst);
        }
    }
}

/// A read-only map of `path` at `start..start + len`, so that a SIGBUS inside it is
/// reported as a fault of that file.
pub fn register_map(start: *const u8, len: usize, path: &Path) -> MapToken {
    let c = c_path(path);
    for (i, s) in MAPS.iter().enumerate() {
        if s.state
            .compare_exchange(0, 1, Ordering::SeqCst, Ordering::SeqCst)
            .is_ok()
        {
            s.start.store(start as usize, Ordering::SeqCst);
            s.len.store(len, Ordering::SeqCst);
            s.path.store(c, Ordering::SeqCst);
            s.state.store(2, Ordering::SeqCst);
            return MapToken(Some(i));
        }
    }
    MapToken(None)
}

// ---------------------------------------------------------------------------------
// Async-signal-safe helpers.

fn write_err(bytes: &[u8]) {
    let mut rest = bytes;
    while !rest.is_empty() {
        // SAFETY: writing a valid buffer to fd 2.
        let n = unsafe { libc::write(2, rest.as_ptr().cast(), rest.len()) };
        if n <= 0 {
            return;
        }
        rest = &rest[n as usize..];
    }
}

fn write_cstr(p: *const c_char) {
    // SAFETY: every registered pointer is a live, leaked, NUL-terminated CString.
    let len = unsafe { libc::strlen(p) };
    write_err(unsafe { std::slice::from_raw_parts(p.cast::<u8>(), len) });
}

fn write_usize(mut n: usize) {
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            break;
        }
    }
    write_err(&buf[i..]);
}

/// Removes everything inside the open directory `dirfd` (not following symlinks).
///
/// # Safety
/// `dirfd` must be an open directory descriptor. Async-signal-safe.
unsafe fn remove_children(dirfd: libc::c_int, depth: usize) {
    if depth > MAX_DEPTH {
        return;
    }
    let mut buf = [0u64; 256]; // 2 KiB, 8-byte aligned for linux_dirent64
                               // Unlinking while reading may skip entries: read again from the start until a
                               // pass finds nothing, or removes nothing (bounded, in case of a racing writer).
    for _pass in 0..64 {
        libc::lseek(dirfd, 0, libc::SEEK_SET);
        let (mut seen, mut removed) = (false, false);
        loop {
            let n = libc::syscall(
                libc::SYS_getdents64,
                dirfd,
                buf.as_mut_ptr(),
                std::mem::size_of_val(&buf),
            );
            if n <= 0 {
                break;
            }
            let base = buf.as_ptr().cast::<u8>();
            let mut off = 0usize;
            while off < n as usize {
                // struct linux_dirent64 { u64 d_ino; i64 d_off; u16 d_reclen; u8 d_type; char d_name[]; }
                let rec = base.add(off);
                let reclen = std::ptr::read_unaligned(rec.add(16).cast::<u16>()) as usize;
                let name = rec.add(19).cast::<c_char>();
                off += reclen.max(1);
                let n0 = *name.cast::<u8>();
                let n1 = *name.add(1).cast::<u8>();
                let n2 = if n1 == 0 {
                    0
                } else {
                    *name.add(2).cast::<u8>()
                };
                if n0 == b'.' && (n1 == 0 || (n1 == b'.' && n2 == 0)) {
                    continue;
                }
                seen = true;
                if libc::unlinkat(dirfd, name, 0) == 0 {
                    removed = true;
                    continue;
                }
                let sub = libc::openat(
                    dirfd,
                    name,
                    libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW | libc::O_CLOEXEC,
                );
                if sub >= 0 {
                    remove_children(sub, depth + 1);
                    libc::close(sub);
                }
                if libc::unlinkat(dirfd, name, libc::AT_REMOVEDIR) == 0 {
                    removed = true;
                }
            }
        }
        if !seen || !removed {
            return;
        }
    }
}

/// Removes a file, or a directory tree, at `path` (a symlink itself, never its target).
///
/// # Safety
/// `path` is NUL-terminated. Async-signal-safe.
unsafe fn remove_path(path: *const c_char) {
    if libc::unlink(path) == 0 {
        return;
    }
    let fd = libc::open(
        path,
        libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW | libc::O_CLOEXEC,
    );
    if fd >= 0 {
        remove_children(fd, 0);
        libc::close(fd);
    }
    libc::rmdir(path);
}

/// Removes every registered tree, then every registered file. Async-signal-safe.
fn cleanup_all() {
    for table in [&TREES, &FILES] {
        for s in table.iter() {
            let p = s.swap(null_mut(), Ordering::SeqCst);
            if !p.is_null() {
                // SAFETY: registered pointers are leaked NUL-terminated strings.
                unsafe { remove_path(p) };
            }
        }
    }
}

extern "C" fn on_terminate(sig: libc::c_int) {
    cleanup_all();
    // SAFETY: restoring the default action and re-raising; the signal is blocked
    // while this handler runs and is delivered, fatally, when it returns.
    unsafe {
        libc::signal(sig, libc::SIG_DFL);
        libc::raise(sig);
    }
}

extern "C" fn on_bus(sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    for s in MAPS.iter() {
        if s.state.load(Ordering::SeqCst) != 2 {
            continue;
        }
        let (start, len) = (s.start.load(Ordering::SeqCst), s.len.load(Ordering::SeqCst));
        let path = s.path.load(Ordering::SeqCst);
        if path.is_null() || addr < start || addr >= start.saturating_add(len) {
            continue;
        }
        write_err(b"error: cannot read `");
        write_cstr(path);
        write_err(b"`: the memory map faulted at byte ");
        write_usize(addr - start);
        write_err(b" (the file was truncated or its storage failed while gse was reading it)\n");
        write_err(
            b"hint: do not modify a checkpoint while gse reads it; nothing was written, rerun once it is complete\n",
        );
        cleanup_all();
        // SAFETY: ending the process without running destructors.
        unsafe { libc::_exit(2) };
    }
    // Not an input map: let the previous handler (or the default action) have it; the
    // faulting access runs again on return and faults into it.
    // SAFETY: reinstalling a sigaction read from the kernel at install time.
    unsafe {
        match OLD_BUS.get() {
            Some(old) => libc::sigaction(sig, old, null_mut()),
            None => libc::signal(sig, libc::SIG_DFL) as libc::c_int,
        };
    }
}

/// Installs the handlers (once, from the binary, before any thread starts).
pub fn install() {
    // SAFETY: plain sigaction calls with handlers that only use async-signal-safe calls.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        libc::sigemptyset(&mut sa.sa_mask);
        sa.sa_sigaction = on_terminate as extern "C" fn(libc::c_int) as usize;
        sa.sa_flags = libc::SA_RESTART;
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            // A signal ignored by whoever started gse (nohup, `&` in a script) stays ignored.
            let mut old: libc::sigaction = std::mem::zeroed();
            if libc::sigaction(sig, std::ptr::null(), &mut old) == 0
                && old.sa_sigaction == libc::SIG_IGN
            {
                continue;
            }
            libc::sigaction(sig, &sa, null_mut());
        }
        let mut bus: libc::sigaction = std::mem::zeroed();
        libc::sigemptyset(&mut bus.sa_mask);
        bus.sa_sigaction =
            on_bus as extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) as usize;
        bus.sa_flags = libc::SA_SIGINFO;
        let mut old: libc::sigaction = std::mem::zeroed();
        if libc::sigaction(libc::SIGBUS, &bus, &mut old) == 0 {
            let _ = OLD_BUS.set(old);
        }
    }
}
