//! The page cache as gse found it (`gse::io::pages`): a pass evicts the pages of its
//! inputs that it brought in and keeps those that were cached. Residency is read with
//! `mincore` on a map of the test's own; files live under the target directory, on
//! the disk the build uses, where `posix_fadvise(DONTNEED)` can evict clean pages.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use gse::io::checkpoint::Checkpoint;

use crate::common::{gse, s, synth};

/// A directory of its own under the target directory.
fn dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn page() -> usize {
    // SAFETY: sysconf has no preconditions.
    unsafe { libc::sysconf(libc::_SC_PAGESIZE) as usize }
}

/// Which pages of `path` are in the page cache now, one bool a page.
fn cached_pages(path: &Path) -> Vec<bool> {
    let f = File::open(path).unwrap();
    // SAFETY: a read-only map of a file nobody writes during the test.
    let map = unsafe { memmap2::Mmap::map(&f) }.unwrap();
    let mut v = vec![0u8; map.len().div_ceil(page())];
    // SAFETY: `v` holds one byte per page of the mapping.
    let rc = unsafe { libc::mincore(map.as_ptr() as *mut libc::c_void, map.len(), v.as_mut_ptr()) };
    assert_eq!(rc, 0, "mincore of {}", path.display());
    v.iter().map(|b| b & 1 == 1).collect()
}

/// Drops `path` from the page cache (it is clean: written and synced before), and
/// checks that it is gone, so a test below cannot pass on a file system that keeps
/// everything cached (tmpfs).
fn evict(path: &Path) {
    let f = File::open(path).unwrap();
    f.sync_all().unwrap();
    // SAFETY: plain advice on an open descriptor.
    unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
    let left = cached_pages(path).iter().filter(|&&c| c).count();
    assert_eq!(
        left,
        0,
        "{} stays cached after DONTNEED: this test needs a disk-backed target directory",
        path.display()
    );
}

/// Brings all of `path` into the page cache.
fn warm(path: &Path) {
    std::fs::read(path).unwrap();
    assert!(
        cached_pages(path).iter().all(|&c| c),
        "{} is not cached after a read",
        path.display()
    );
}

/// The pages wholly inside some tensor's bytes: those `release` may evict.
fn inner_pages(ck: &Checkpoint, shard: usize) -> Vec<usize> {
    let p = page();
    ck.tensors
        .iter()
        .filter(|t| t.shard == shard)
        .flat_map(|t| t.range.start.div_ceil(p)..t.range.end / p)
        .collect()
}

/// A file of one `U8` tensor `w` of `len` bytes in directory `name`, and its path.
fn one_tensor(name: &str, len: usize) -> PathBuf {
    let path = dir(name).join("one.safetensors");
    let data: Vec<u8> = (0..len).map(|i| (i % 251) as u8).collect();
    crate::common::write(
        &path,
        crate::common::st_file(&[crate::common::raw("w", "U8", &[len], data)], None),
    );
    path
}

fn touch(bytes: &[u8]) -> u64 {
    bytes.iter().step_by(page()).map(|&b| b as u64).sum()
}

#[test]
fn release_evicts_what_it_read_in_and_keeps_what_was_cached() {
    // One tensor of 1 MiB and a bit, not page-aligned (the header is short).
    let path = one_tensor("page-cache-release", (1 << 20) + 300);

    evict(&path);
    let ck = Checkpoint::open(s(&path), None).unwrap();
    let t = ck.require("w").unwrap();
    assert_eq!(
        touch(ck.bytes(t)),
        touch(&std::fs::read(&path).unwrap()[t.range.clone()])
    );
    let inner = inner_pages(&ck, 0);
    assert!(
        inner.len() >= 250,
        "the tensor spans {} whole pages",
        inner.len()
    );
    let before = cached_pages(&path);
    assert!(
        inner.iter().all(|&p| before[p]),
        "the read brought every page in"
    );
    ck.release(t);
    let after = cached_pages(&path);
    let kept: Vec<usize> = inner.iter().copied().filter(|&p| after[p]).collect();
    assert!(
        kept.is_empty(),
        "pages {kept:?} of an uncached input stay cached after release"
    );
    drop(ck);

    // Cached before gse mapped it: cached after.
    warm(&path);
    let ck = Checkpoint::open(s(&path), None).unwrap();
    let t = ck.require("w").unwrap();
    touch(ck.bytes(t));
    ck.release(t);
    let after = cached_pages(&path);
    assert!(
        after.iter().all(|&c| c),
        "release evicted pages that were cached before"
    );
}

#[test]
fn unmap_range_keeps_an_uncached_input_cached_for_its_next_read() {
    let path = one_tensor("page-cache-unmap", 1 << 20);
    evict(&path);
    let ck = Checkpoint::open(s(&path), None).unwrap();
    let t = ck.require("w").unwrap();
    touch(ck.bytes(t));
    ck.unmap_range(t, 0..t.range.len());
    let after = cached_pages(&path);
    assert!(
        inner_pages(&ck, 0).iter().all(|&p| after[p]),
        "unmap_range evicted"
    );
}

#[test]
fn init_leaves_the_page_cache_of_its_input_as_it_found_it() {
    let d = dir("page-cache-init");
    let model = d.join("model");
    synth(&model, "bf16", 2, 7, 2);
    let shards: Vec<PathBuf> = (1..=2)
        .map(|i| model.join(format!("model-0000{i}-of-00002.safetensors")))
        .collect();
    let ck = Checkpoint::open(s(&model), None).unwrap();
    let inner: Vec<Vec<usize>> = (0..2).map(|k| inner_pages(&ck, k)).collect();
    drop(ck);
    assert!(
        inner.iter().all(|v| v.len() > 100),
        "the model has whole pages inside tensors"
    );

    let init = |out: &Path| {
        gse(
            &d,
            &["-q", "init", s(&model), "--out", s(out), "--threads", "2"],
        )
        .ok();
    };

    // Not cached: every page inside a tensor leaves the cache again.
    shards.iter().for_each(|p| evict(p));
    init(&d.join("cold"));
    for (p, inner) in shards.iter().zip(&inner) {
        let c = cached_pages(p);
        let kept = inner.iter().filter(|&&k| c[k]).count();
        assert_eq!(
            kept,
            0,
            "{kept} of {} inner pages of {} stay cached",
            inner.len(),
            p.display()
        );
    }

    // Cached: every page stays.
    shards.iter().for_each(|p| warm(p));
    init(&d.join("warm"));
    for p in &shards {
        let c = cached_pages(p);
        let gone = c.iter().filter(|&&x| !x).count();
        assert_eq!(
            gone,
            0,
            "{gone} of {} pages of the cached {} were evicted",
            c.len(),
            p.display()
        );
    }
}
