//! Reliability: what gse does with hostile or broken inputs and with runs that are
//! interrupted, killed, run twice at once or starved of disk (docs/RELIABILITY.md).
//!
//! Every run of the binary here goes through [`guarded`]: a 30 s hang guard (the run
//! is killed and the test fails naming it) and a 2 GiB address-space cap
//! (`RLIMIT_AS`), and a failing run must exit 2, name the culprit file (and tensor)
//! and never panic. No speed is asserted. The tests run as root (mknod, mount).

use std::os::unix::fs::FileTypeExt;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use proptest::prelude::*;

use crate::common::{
    capped, f32_bytes, fails_naming, finish, gse_cmd, guarded, leftovers, mkfifo, mknod_null, raw,
    raw_file, s, spawn, st_file, tmp, write, Run, HANG,
};

/// One small target, so that a full `init` stays quick.
const ONE_TARGET: &str = r"layers\.0\.self_attn\.q_proj$";

fn file_type(p: &Path) -> std::fs::FileType {
    std::fs::symlink_metadata(p).unwrap().file_type()
}

/// The tiny Qwen3-VL-4B (3 MB) of `gse synth`, in `dir/name`.
fn tiny_model(dir: &Path, name: &str, shards: usize) -> PathBuf {
    let n = shards.to_string();
    guarded(
        dir,
        &[
            "-q",
            "synth",
            "--model",
            "qwen3-vl-4b",
            "--shards",
            &n,
            "--out",
            name,
        ],
    )
    .ok();
    dir.join(name)
}

fn init_args<'a>(model: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec!["-q", "--no-progress", "init", s(model), "--out", s(out)];
    a.extend_from_slice(extra);
    a
}

/// A complete adapter: its marker, config and tensors are there and read back.
fn assert_complete_adapter(cwd: &Path, out: &Path) {
    assert!(
        out.join(".gse-output").is_file(),
        "no marker in {}",
        out.display()
    );
    assert!(out.join("adapter_config.json").is_file());
    let st = out.join("adapter_model.safetensors");
    guarded(cwd, &["inspect", s(&st)]).ok();
    guarded(cwd, &["inspect", s(&out.join("base"))]).ok();
}

// ---------------------------------------------------------------------------------
// 1. `--force` replaces only what gse wrote.

#[test]
fn force_refuses_anything_gse_did_not_write() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let fifo = t.join("fifo");
    mkfifo(&fifo);
    let dev = t.join("null-device");
    mknod_null(&dev);
    let sock = t.join("sock");
    let _listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
    let target_dir = t.join("precious");
    write(&target_dir.join("keep.txt"), "precious");
    let link = t.join("link");
    std::os::unix::fs::symlink(&target_dir, &link).unwrap();
    let file = t.join("file");
    write(&file, "a file");
    let foreign = t.join("foreign");
    write(&foreign.join("notes.txt"), "not a gse output");

    for (p, what) in [
        (&fifo, "FIFO"),
        (&dev, "character device"),
        (&sock, "socket"),
        (&link, "symbolic link"),
        (&file, "a file"),
        (&foreign, "marker"),
    ] {
        let before = file_type(p);
        for force in [true, false] {
            let mut args = init_args(&model, p, &["--target", ONE_TARGET]);
            if force {
                args.push("--force");
            }
            let e = fails_naming(guarded(t, &args), &[s(p)]);
            if force || !p.is_dir() {
                assert!(e.contains(what), "{what}: {e}");
            }
            assert_eq!(file_type(p), before, "{} was changed", p.display());
        }
        assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
    }
    assert_eq!(
        std::fs::read_to_string(target_dir.join("keep.txt")).unwrap(),
        "precious"
    );
    assert_eq!(
        std::fs::read_to_string(foreign.join("notes.txt")).unwrap(),
        "not a gse output"
    );
    assert_eq!(std::fs::read_dir(&target_dir).unwrap().count(), 1);

    // What gse wrote, it may replace.
    let out = t.join("out");
    guarded(t, &init_args(&model, &out, &["--target", ONE_TARGET])).ok();
    guarded(
        t,
        &init_args(&model, &out, &["--target", ONE_TARGET, "--force"]),
    )
    .ok();
    assert_complete_adapter(t, &out);
    assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
}

#[test]
fn output_markers_are_written_and_never_mirrored() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 2);
    let marker = |verb: &str| {
        format!("{{\n  \"format\": \"gse-output\",\n  \"format_version\": 1,\n  \"verb\": \"{verb}\"\n}}\n")
    };
    assert_eq!(
        std::fs::read_to_string(model.join(".gse-output")).unwrap(),
        marker("synth")
    );
    let a = t.join("a");
    guarded(t, &init_args(&model, &a, &["--target", ONE_TARGET])).ok();
    assert_eq!(
        std::fs::read_to_string(a.join(".gse-output")).unwrap(),
        marker("init")
    );
    assert!(
        !a.join("base/.gse-output").exists(),
        "the input's marker was copied into base/"
    );
    let merged = t.join("merged");
    guarded(t, &["-q", "merge", s(&a), "--out", s(&merged)]).ok();
    assert_eq!(
        std::fs::read_to_string(merged.join(".gse-output")).unwrap(),
        marker("merge")
    );
    // A merged model used as an input: its marker is not a non-weight file either.
    let b = t.join("b");
    guarded(t, &init_args(&merged, &b, &["--target", ONE_TARGET])).ok();
    assert!(!b.join("base/.gse-output").exists());
    let names: Vec<String> = std::fs::read_dir(b.join("base"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
}

// ---------------------------------------------------------------------------------
// 2. One run at a time per output.

#[test]
fn a_held_lock_fails_the_second_run_at_once_naming_the_holder() {
    use std::os::unix::io::AsRawFd;
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let out = t.join("out");
    let lock = t.join(".out.gse-lock");
    write(&lock, "pid 4242 on host elsewhere\n");
    let held = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(&lock)
        .unwrap();
    // SAFETY: flock on an open descriptor.
    assert_eq!(
        unsafe { libc::flock(held.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) },
        0
    );
    // A stale staging directory: only the lock holder may reclaim it.
    write(&t.join(".out.gse-partial.1").join("junk"), "x");
    let e = fails_naming(
        guarded(t, &init_args(&model, &out, &["--target", ONE_TARGET])),
        &["pid 4242 on host elsewhere", s(&out), ".out.gse-lock"],
    );
    assert!(!e.contains(s(&model)), "the input is blamed:\n{e}");
    assert!(
        t.join(".out.gse-partial.1/junk").exists(),
        "staging reclaimed without the lock"
    );
    assert!(!out.exists());
    drop(held);
    // Released: the next run takes it, reclaims the stale staging, and cleans up.
    guarded(t, &init_args(&model, &out, &["--target", ONE_TARGET])).ok();
    assert_complete_adapter(t, &out);
    assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
}

#[test]
fn concurrent_runs_on_one_output_never_truncate_it() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let out = t.join("out");
    let first = spawn(t, &init_args(&model, &out, &["--threads", "1"]));
    let pid = first.id();
    let lock = t.join(".out.gse-lock");
    let start = Instant::now();
    while !std::fs::read_to_string(&lock).is_ok_and(|s| s.contains("pid")) {
        assert!(start.elapsed() < HANG, "the first run never took its lock");
        std::thread::sleep(Duration::from_millis(2));
    }
    let second = guarded(t, &init_args(&model, &out, &["--threads", "1"]));
    let (st, _, err1) = finish(first, "init (first)");
    assert_eq!(st.code(), Some(0), "the first run failed:\n{err1}");
    let e = fails_naming(second, &[s(&out)]);
    assert!(
        e.contains(&format!("pid {pid} on host")) || e.contains("exists and is not empty"),
        "{e}"
    );
    assert!(!e.contains(s(&model)), "the input is blamed:\n{e}");
    assert_complete_adapter(t, &out);
    assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
}

// ---------------------------------------------------------------------------------
// 3. Hub refs stay inside the cache.

fn one_tensor_model() -> Vec<u8> {
    let v: Vec<f32> = (0..64).map(|i| i as f32).collect();
    st_file(&[raw("w.weight", "F32", &[2, 32], f32_bytes(&v))], None)
}

#[test]
fn hub_refs_cannot_escape_the_cache() {
    let d = tmp();
    let t = d.path();
    let outside = t.join("outside");
    write(&outside.join("model.safetensors"), one_tensor_model());
    let cache = t.join("cache");
    let repo = cache.join("models--Org--M");
    let sha = "3".repeat(40);
    write(
        &repo.join("snapshots").join(&sha).join("model.safetensors"),
        one_tensor_model(),
    );
    let inspect = |rev: Option<&str>| {
        let mut c = gse_cmd(t);
        c.env("HF_HUB_CACHE", &cache).args(["inspect", "Org/M"]);
        if let Some(r) = rev {
            c.args(["--revision", r]);
        }
        let (st, stdout, stderr) = finish(capped(c).spawn().unwrap(), "inspect Org/M");
        Run {
            code: st.code().unwrap_or(-1),
            stdout,
            stderr,
        }
    };
    // A ref that climbs out of the cache: snapshots/../../../outside is `outside`.
    write(&repo.join("refs/main"), "../../../outside");
    let e = fails_naming(inspect(None), &[s(&repo.join("refs/main")), "40-hex"]);
    assert!(!e.contains("w.weight"));
    // A ref with a sha is fine…
    write(&repo.join("refs/main"), format!("{sha}\n"));
    inspect(None).ok();
    // …unless its snapshot is a link out of the cache.
    let sha2 = "4".repeat(40);
    write(&repo.join("refs/v2"), &sha2);
    std::os::unix::fs::symlink(&outside, repo.join("snapshots").join(&sha2)).unwrap();
    fails_naming(inspect(Some("v2")), &[&sha2, "outside the cache"]);
    // A revision that is a path.
    fails_naming(inspect(Some("../../../outside")), &["../../../outside"]);
    // A ref that is a FIFO does not hang.
    mkfifo(&repo.join("refs/fifo"));
    fails_naming(inspect(Some("fifo")), &[s(&repo.join("refs/fifo")), "FIFO"]);
}

// ---------------------------------------------------------------------------------
// 4. Special files are named, never opened for a blocking read.

#[test]
fn special_files_are_refused_without_hanging() {
    let d = tmp();
    let t = d.path();
    // As a model directory's weights.
    let m = t.join("fifo-model");
    std::fs::create_dir(&m).unwrap();
    mkfifo(&m.join("model.safetensors"));
    fails_naming(
        guarded(t, &["inspect", s(&m)]),
        &["model.safetensors", "FIFO"],
    );
    // As the model itself.
    let f = t.join("bare.safetensors");
    mkfifo(&f);
    fails_naming(guarded(t, &["inspect", s(&f)]), &[s(&f), "FIFO"]);
    fails_naming(
        guarded(t, &["inspect", "/dev/zero"]),
        &["/dev/zero", "character device"],
    );
    let dev = t.join("dev.safetensors");
    mknod_null(&dev);
    fails_naming(
        guarded(t, &["inspect", s(&dev)]),
        &[s(&dev), "character device"],
    );
    // As an adapter's config, and as `--stats FILE`.
    let model = tiny_model(t, "m", 1);
    let a = t.join("a");
    guarded(t, &init_args(&model, &a, &["--target", ONE_TARGET])).ok();
    // As `forward --out FILE`: a FIFO or a symlink there is never replaced.
    let q = "model.language_model.layers.0.self_attn.q_proj";
    let x: Vec<f32> = (0..2 * 64).map(|i| i as f32 / 64.0).collect();
    write(
        &t.join("x.safetensors"),
        st_file(&[raw("x", "F32", &[2, 64], f32_bytes(&x))], None),
    );
    let fifo_out = t.join("y-fifo.safetensors");
    mkfifo(&fifo_out);
    let link_out = t.join("y-link.safetensors");
    write(&t.join("elsewhere"), "not gse's");
    std::os::unix::fs::symlink(t.join("elsewhere"), &link_out).unwrap();
    for (p, what) in [(&fifo_out, "FIFO"), (&link_out, "symbolic link")] {
        let before = file_type(p);
        let args = [
            "forward",
            s(&a),
            "--module",
            q,
            "--input",
            "x.safetensors",
            "--out",
            s(p),
        ];
        fails_naming(guarded(t, &args), &[s(p), what]);
        assert_eq!(file_type(p), before);
    }
    assert_eq!(
        std::fs::read_to_string(t.join("elsewhere")).unwrap(),
        "not gse's"
    );
    guarded(
        t,
        &[
            "forward",
            s(&a),
            "--module",
            q,
            "--input",
            "x.safetensors",
            "--out",
            "y.safetensors",
        ],
    )
    .ok();
    let stats = t.join("stats.json");
    mkfifo(&stats);
    fails_naming(
        guarded(
            t,
            &[
                "merge",
                s(&a),
                "--out",
                s(&t.join("o1")),
                "--routing",
                "stats",
                "--stats",
                s(&stats),
            ],
        ),
        &[s(&stats), "FIFO"],
    );
    let cfg = a.join("adapter_config.json");
    std::fs::remove_file(&cfg).unwrap();
    mkfifo(&cfg);
    fails_naming(
        guarded(t, &["merge", s(&a), "--out", s(&t.join("o2"))]),
        &[s(&cfg), "FIFO"],
    );
    assert!(!t.join("o1").exists() && !t.join("o2").exists());
    assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
}

// ---------------------------------------------------------------------------------
// 8. A shard truncated under the map or the reads: SIGBUS or the short read becomes
// a message and exit 2.

/// Waits until `pid` has `path` mapped (so the run is past opening it).
fn wait_mapped(pid: u32, path: &Path) -> bool {
    let maps = format!("/proc/{pid}/maps");
    let start = Instant::now();
    while start.elapsed() < HANG {
        match std::fs::read_to_string(&maps) {
            Ok(m) if m.contains(s(path)) => return true,
            Ok(_) => {}
            Err(_) => return false,
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    false
}

#[test]
fn a_shard_truncated_during_a_run_is_reported_not_a_crash() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 2);
    let shard = model.join("model-00002-of-00002.safetensors");
    let good = std::fs::read(&shard).unwrap();
    let out = t.join("out");
    let mut faulted = false;
    for _attempt in 0..5 {
        std::fs::write(&shard, &good).unwrap();
        let child = spawn(t, &init_args(&model, &out, &["--threads", "1"]));
        let pid = child.id();
        if wait_mapped(pid, &shard) {
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&shard)
                .unwrap();
            f.set_len(4096).unwrap();
        }
        let (st, _, e) = finish(child, "init (truncated shard)");
        assert_ne!(st.signal(), Some(libc::SIGBUS), "killed by SIGBUS:\n{e}");
        assert!(!e.contains("panicked"), "{e}");
        assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
        if st.code() == Some(0) {
            // The run read everything before the cut: try again.
            std::fs::remove_dir_all(&out).unwrap();
            continue;
        }
        assert_eq!(st.code(), Some(2), "{e}");
        // A target's bytes are read (`pread`: the file ends early), the others mapped
        // (SIGBUS, caught).
        assert!(
            e.contains(s(&shard))
                && (e.contains("memory map faulted") || e.contains("truncated while gse read it")),
            "{e}"
        );
        assert!(!out.exists());
        faulted = true;
        break;
    }
    assert!(faulted, "no run was caught reading the truncated shard");
}

// ---------------------------------------------------------------------------------
// 9. SIGINT, SIGTERM and kill -9.

/// Starts a full `init` and waits until its staging directory exists.
fn start_init_and_wait_for_staging(t: &Path, model: &Path, out: &Path) -> Child {
    let child = spawn(t, &init_args(model, out, &["--threads", "1"]));
    let start = Instant::now();
    while !std::fs::read_dir(t).unwrap().any(|e| {
        e.unwrap()
            .file_name()
            .to_string_lossy()
            .contains(".out.gse-partial")
    }) {
        assert!(start.elapsed() < HANG, "no staging directory appeared");
        std::thread::sleep(Duration::from_millis(1));
    }
    child
}

#[test]
fn sigint_and_sigterm_leave_nothing_behind() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let out = t.join("out");
    for sig in [libc::SIGINT, libc::SIGTERM] {
        let mut signalled = false;
        // A whole `init` of the tiny model takes well under a second: a run that
        // finished before the signal arrived is retried with an earlier signal.
        for delay_ms in [50u64, 10, 2, 0, 0] {
            let child = start_init_and_wait_for_staging(t, &model, &out);
            std::thread::sleep(Duration::from_millis(delay_ms));
            // SAFETY: signalling our own child.
            unsafe { libc::kill(child.id() as i32, sig) };
            let (st, _, e) = finish(child, "init (signalled)");
            assert!(leftovers(t).is_empty(), "signal {sig}: {:?}", leftovers(t));
            assert!(
                st.code() == Some(0) || st.signal() == Some(sig),
                "status {st:?}:\n{e}"
            );
            if out.exists() {
                // The run finished, or the signal came after the rename into place
                // (the output is then whole): retry with an earlier signal.
                assert_complete_adapter(t, &out);
                std::fs::remove_dir_all(&out).unwrap();
                continue;
            }
            assert_eq!(st.signal(), Some(sig), "status {st:?}:\n{e}");
            signalled = true;
            break;
        }
        assert!(
            signalled,
            "no run was still going when signal {sig} arrived"
        );
    }
}

#[test]
fn kill_9_leaves_the_output_absent_or_complete_and_the_next_run_reclaims() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let out = t.join("out");
    for delay_ms in [0u64, 20, 300, 2000] {
        let mut child = start_init_and_wait_for_staging(t, &model, &out);
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill(); // SIGKILL
        let st = child.wait().unwrap();
        assert!(
            st.code() == Some(0) || st.signal() == Some(libc::SIGKILL),
            "status {st:?}"
        );
        if out.exists() {
            // Finished, or killed after the rename into place: either way whole.
            assert_complete_adapter(t, &out);
            std::fs::remove_dir_all(&out).unwrap();
        }
        // The next run takes the (unheld) lock, clears the dead run's staging, succeeds.
        guarded(t, &init_args(&model, &out, &["--target", ONE_TARGET])).ok();
        assert_complete_adapter(t, &out);
        assert!(
            leftovers(t).is_empty(),
            "after {delay_ms} ms: {:?}",
            leftovers(t)
        );
        std::fs::remove_dir_all(&out).unwrap();
    }
}

// ---------------------------------------------------------------------------------
// A full disk.

struct Mount(PathBuf);
impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_leaves_no_partial_output() {
    let d = tmp();
    let t = d.path();
    let model = tiny_model(t, "m", 1);
    let small = t.join("small");
    std::fs::create_dir(&small).unwrap();
    let o = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=1m", "tmpfs", s(&small)])
        .output()
        .expect("cannot run mount");
    assert!(
        o.status.success(),
        "this test needs to mount a 1 MiB tmpfs (it runs as root): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let _mount = Mount(small.clone());
    let out = small.join("out");
    let e = fails_naming(
        guarded(t, &init_args(&model, &out, &["--target", ONE_TARGET])),
        &["small/.out.gse-partial"],
    );
    assert!(e.contains("No space left on device"), "{e}");
    let left: Vec<_> = std::fs::read_dir(&small)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

// ---------------------------------------------------------------------------------
// 13 and the malformed-checkpoint generator.

/// One malformed input: what to write, and what the error must name.
struct Case {
    what: String,
    files: Vec<(String, Vec<u8>)>,
    /// The file the error must name (relative to the case directory).
    culprit: String,
    tensor: Option<String>,
}

fn case(what: &str, files: Vec<(&str, Vec<u8>)>, culprit: &str, tensor: Option<&str>) -> Case {
    Case {
        what: what.into(),
        files: files.into_iter().map(|(n, b)| (n.to_string(), b)).collect(),
        culprit: culprit.into(),
        tensor: tensor.map(Into::into),
    }
}

/// Two small tensors, written from the format's definition.
fn tiny_file() -> Vec<u8> {
    st_file(
        &[
            raw("a", "F32", &[2, 2], f32_bytes(&[1.0, 2.0, 3.0, 4.0])),
            raw(
                "b",
                "BF16",
                &[4],
                vec![0x80, 0x3f, 0, 0x40, 0x40, 0x40, 0x80, 0x40],
            ),
        ],
        Some(&[("format", "pt")]),
    )
}

fn header_lie(header: &str, data: usize) -> Vec<u8> {
    raw_file(header, &vec![0u8; data])
}

fn index(weight_map: &str) -> Vec<u8> {
    format!("{{\"metadata\":{{\"total_size\":24}},\"weight_map\":{weight_map}}}").into_bytes()
}

const M: &str = "model.safetensors";
const I: &str = "model.safetensors.index.json";
const S1: &str = "model-00001-of-00001.safetensors";

fn malformed_cases() -> Vec<Case> {
    let mut cases = Vec::new();
    let good = tiny_file();
    for cut in (0..good.len()).step_by(8) {
        cases.push(case(
            &format!("truncated at byte {cut}"),
            vec![(M, good[..cut].to_vec())],
            M,
            None,
        ));
    }
    let mut trailing = good.clone();
    trailing.extend_from_slice(b"junk");
    // The message names the last tensor, `b`, and the byte counts.
    cases.push(case("trailing bytes", vec![(M, trailing)], M, Some("b")));
    let f32x = |name: &str, offsets: &str| {
        format!("\"{name}\":{{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":{offsets}}}")
    };
    let lies: Vec<(&str, String, usize, Option<&str>)> = vec![
        ("overlapping offsets", format!("{{{},{}}}", f32x("a", "[0,8]"), f32x("b", "[4,12]")), 12, Some("b")),
        ("offsets out of range", format!("{{{}}}", f32x("a", "[0,8]")), 4, Some("a")),
        ("offsets not covering the data", format!("{{{}}}", f32x("a", "[0,8]")), 16, None),
        ("gap between tensors", format!("{{{},{}}}", f32x("a", "[0,8]"), f32x("b", "[12,20]")), 20, Some("b")),
        ("end before begin", format!("{{{}}}", f32x("a", "[8,0]")), 8, Some("a")),
        ("size disagrees with shape", "{\"a\":{\"dtype\":\"F32\",\"shape\":[3],\"data_offsets\":[0,8]}}".into(), 8, Some("a")),
        ("bad dtype", "{\"a\":{\"dtype\":\"F33\",\"shape\":[2],\"data_offsets\":[0,8]}}".into(), 8, Some("a")),
        ("shape overflow", "{\"a\":{\"dtype\":\"F32\",\"shape\":[4611686018427387904,4611686018427387904],\"data_offsets\":[0,8]}}".into(), 8, Some("a")),
        ("negative offset", "{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[-8,0]}}".into(), 8, Some("a")),
        ("duplicate name, other dtype", format!("{{{},\"a\":{{\"dtype\":\"F16\",\"shape\":[4],\"data_offsets\":[0,8]}}}}", f32x("a", "[0,8]")), 8, Some("a")),
        ("not JSON", "{\"a\":".into(), 0, None),
        ("JSON array", "[1,2,3]".into(), 0, None),
        ("metadata not strings", "{\"__metadata__\":{\"k\":1}}".into(), 0, None),
    ];
    for (what, header, data, tensor) in lies {
        cases.push(case(what, vec![(M, header_lie(&header, data))], M, tensor));
    }
    // Non-UTF-8 name.
    let mut h = b"{\"\xff\xfe\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}".to_vec();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&h);
    bytes.extend_from_slice(&[0; 8]);
    cases.push(case("non-UTF-8 name", vec![(M, bytes)], M, None));
    // A header length far past the end.
    let mut huge = u64::MAX.to_le_bytes().to_vec();
    huge.extend_from_slice(b"{}");
    cases.push(case("header length u64::MAX", vec![(M, huge)], M, None));
    let mut big = 90_000_000u64.to_le_bytes().to_vec();
    big.extend_from_slice(b"{}      ");
    cases.push(case("header length past the end", vec![(M, big)], M, None));
    // Index files.
    let shard = st_file(&[raw("a", "F32", &[2], f32_bytes(&[1.0, 2.0]))], None);
    let with_index = |idx: Vec<u8>| vec![(I, idx), (S1, shard.clone())];
    cases.push(case("index not JSON", with_index(b"{".to_vec()), I, None));
    cases.push(case(
        "index without weight_map",
        with_index(b"{}".to_vec()),
        I,
        None,
    ));
    cases.push(case(
        "index names a path",
        with_index(index(&format!("{{\"a\":\"../{S1}\"}}"))),
        I,
        Some("a"),
    ));
    cases.push(case(
        "index duplicate key",
        with_index(index(&format!("{{\"a\":\"{S1}\",\"a\":\"{S1}\"}}"))),
        I,
        Some("a"),
    ));
    cases.push(case(
        "index entry not a string",
        with_index(index("{\"a\":1}")),
        I,
        Some("a"),
    ));
    cases.push(case(
        "index names a missing shard",
        vec![(I, index("{\"a\":\"gone.safetensors\"}"))],
        "gone.safetensors",
        None,
    ));
    cases.push(case(
        "index names a tensor the shard lacks",
        with_index(index(&format!("{{\"a\":\"{S1}\",\"z\":\"{S1}\"}}"))),
        I,
        Some("z"),
    ));
    cases.push(case(
        "index misses a tensor",
        with_index(index("{}")),
        I,
        Some("a"),
    ));
    cases
}

#[test]
fn malformed_checkpoints_fail_cleanly_naming_the_culprit() {
    let d = tmp();
    let t = d.path();
    let cases = malformed_cases();
    for (i, c) in cases.iter().enumerate() {
        let dir = t.join(format!("case{i}"));
        std::fs::create_dir(&dir).unwrap();
        for (name, bytes) in &c.files {
            write(&dir.join(name), bytes);
        }
        let mut names = vec![c.culprit.as_str()];
        if let Some(tensor) = &c.tensor {
            names.push(tensor);
        }
        let run = guarded(t, &["inspect", s(&dir)]);
        if run.code != 2 {
            panic!(
                "case `{}`: exit {}\n{}{}",
                c.what, run.code, run.stdout, run.stderr
            );
        }
        let e = run.stderr.clone();
        for n in &names {
            assert!(
                e.contains(n),
                "case `{}`: stderr does not name `{n}`:\n{e}",
                c.what
            );
        }
        assert!(!e.contains("panicked"), "case `{}`:\n{e}", c.what);
    }
    // The writing verbs refuse them too, before writing anything (a sample).
    for i in [0, cases.len() / 2, cases.len() - 1] {
        let dir = t.join(format!("case{i}"));
        let out = t.join(format!("out{i}"));
        fails_naming(
            guarded(t, &init_args(&dir, &out, &[])),
            &[&cases[i].culprit],
        );
        assert!(!out.exists());
    }
    // Special files where weights are expected.
    let sp = t.join("special");
    std::fs::create_dir(&sp).unwrap();
    let sock = sp.join(M);
    let _l = std::os::unix::net::UnixListener::bind(&sock).unwrap();
    assert!(file_type(&sock).is_socket());
    fails_naming(guarded(t, &["inspect", s(&sp)]), &[M, "socket"]);
    let dirm = t.join("dir-as-weights");
    std::fs::create_dir_all(dirm.join(M)).unwrap();
    fails_naming(guarded(t, &["inspect", s(&dirm)]), &[M, "directory"]);
    let shard_fifo = t.join("shard-fifo");
    write(&shard_fifo.join(I), index(&format!("{{\"a\":\"{S1}\"}}")));
    mkfifo(&shard_fifo.join(S1));
    fails_naming(guarded(t, &["inspect", s(&shard_fifo)]), &[S1, "FIFO"]);
    let index_fifo = t.join("index-fifo");
    std::fs::create_dir(&index_fifo).unwrap();
    mkfifo(&index_fifo.join(I));
    fails_naming(guarded(t, &["inspect", s(&index_fifo)]), &[I, "FIFO"]);
}

#[test]
fn duplicate_tensor_names_in_one_header_are_refused() {
    let d = tmp();
    let t = d.path();
    let f = t.join("dup.safetensors");
    write(
        &f,
        header_lie(
            "{\"w\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]},\"w\":{\"dtype\":\"F16\",\"shape\":[2,2],\"data_offsets\":[0,8]}}",
            8,
        ),
    );
    let e = fails_naming(
        guarded(t, &["inspect", s(&f)]),
        &[s(&f), "`w`", "appears twice"],
    );
    // The repeat is the reason, not a complaint about whichever entry serde kept (the
    // second one's F16 [2, 2]).
    assert!(
        !e.to_lowercase().contains("f16") && !e.contains("[2, 2]"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------
// Header parsing never panics.

fn open_bytes(dir: &Path, bytes: &[u8]) -> Result<(), String> {
    let p = dir.join("p.safetensors");
    std::fs::write(&p, bytes).unwrap();
    gse::io::checkpoint::Checkpoint::open(s(&p), None)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)], cut: Option<usize>) -> Vec<u8> {
    for &(at, b) in edits {
        let n = bytes.len();
        bytes[at % n] = b;
    }
    if let Some(c) = cut {
        bytes.truncate(c % (bytes.len() + 1));
    }
    bytes
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_the_reader(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let d = tmp();
        if let Err(e) = open_bytes(d.path(), &bytes) {
            prop_assert!(e.contains("p.safetensors"), "{}", e);
        }
    }

    #[test]
    fn mutated_headers_never_panic_the_reader(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let d = tmp();
        let bytes = mutate(tiny_file(), &edits, cut);
        if let Err(e) = open_bytes(d.path(), &bytes) {
            prop_assert!(e.contains("p.safetensors"), "{}", e);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// The same through the binary: exit 0 or 2, never a panic or a signal.
    #[test]
    fn mutated_headers_exit_0_or_2(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let d = tmp();
        let p = d.path().join("p.safetensors");
        std::fs::write(&p, mutate(tiny_file(), &edits, cut)).unwrap();
        let run = guarded(d.path(), &["inspect", s(&p)]);
        prop_assert!(run.code == 0 || run.code == 2, "exit {}: {}", run.code, run.stderr);
        prop_assert!(!run.stderr.contains("panicked"), "{}", run.stderr);
        if run.code == 2 {
            prop_assert!(run.stderr.contains("p.safetensors"), "{}", run.stderr);
        }
    }
}
