//! Reliability: what gse does with hostile or broken inputs and with runs that are
//! interrupted, killed, run twice at once or starved of disk (docs/RELIABILITY.md).
//!
//! Every run of the binary here goes through [`guarded`]: a 30 s hang guard (the run
//! is killed and the test fails naming it) and a 2 GiB address-space cap
//! (`RLIMIT_AS`), and a failing run must exit 2, name the culprit file (and tensor)
//! and never panic. No speed is asserted. The tests run as root (mknod, mount).

use std::ffi::CString;
use std::io::Read;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::FileTypeExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use proptest::prelude::*;

use crate::common::{f32_bytes, gse_cmd, raw, raw_file, s, st_file, tmp, write, Run};

const HANG: Duration = Duration::from_secs(30);
const MEMORY_CAP: u64 = 2 << 30;
/// One small target, so that a full `init` stays quick.
const ONE_TARGET: &str = r"layers\.0\.self_attn\.q_proj$";

// ---------------------------------------------------------------------------------
// Running the binary under guard.

fn capped(mut c: Command) -> Command {
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        c.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: MEMORY_CAP,
                rlim_max: MEMORY_CAP,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn spawn(cwd: &Path, args: &[&str]) -> Child {
    let mut c = gse_cmd(cwd);
    c.args(args);
    capped(c).spawn().expect("cannot run the gse binary")
}

/// What a finished child produced, killing it (and failing) after [`HANG`].
fn finish(mut child: Child, what: &str) -> (std::process::ExitStatus, String, String) {
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut v = String::new();
        let _ = out.read_to_string(&mut v);
        v
    });
    let t_err = std::thread::spawn(move || {
        let mut v = String::new();
        let _ = err.read_to_string(&mut v);
        v
    });
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if start.elapsed() > HANG {
            let _ = child.kill();
            let _ = child.wait();
            panic!("`gse {what}` hung for more than {HANG:?} and was killed");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    (status, t_out.join().unwrap(), t_err.join().unwrap())
}

/// Runs `gse ARGS` in `cwd` under the hang guard and the memory cap.
fn guarded(cwd: &Path, args: &[&str]) -> Run {
    let (st, stdout, stderr) = finish(spawn(cwd, args), &args.join(" "));
    Run {
        code: st.code().unwrap_or(-1),
        stdout,
        stderr,
    }
}

/// Exit 2, no panic, and stderr names every one of `culprits`.
fn fails_naming(run: Run, culprits: &[&str]) -> String {
    let e = run.fails();
    assert!(!e.contains("panicked"), "gse panicked:\n{e}");
    for c in culprits {
        assert!(e.contains(c), "stderr does not name `{c}`:\n{e}");
    }
    e
}

/// Names in `dir` that a run may leave only while it runs.
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".gse-partial") || n.contains(".gse-old") || n.contains(".gse-lock"))
        .collect()
}

fn mkfifo(p: &Path) {
    let c = CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: valid path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo {}", p.display());
}

/// A character device with the numbers of /dev/null (1, 3), made in a test directory.
fn mknod_null(p: &Path) {
    let c = CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: valid path; the tests run as root.
    let rc = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o666, libc::makedev(1, 3)) };
    assert_eq!(rc, 0, "mknod {}: {}", p.display(), std::io::Error::last_os_error());
}

fn file_type(p: &Path) -> std::fs::FileType {
    std::fs::symlink_metadata(p).unwrap().file_type()
}

/// The tiny Qwen3-VL-4B (3 MB) of `gse synth`, in `dir/name`.
fn tiny_model(dir: &Path, name: &str, shards: usize) -> PathBuf {
    let n = shards.to_string();
    guarded(
        dir,
        &["-q", "synth", "--model", "qwen3-vl-4b", "--shards", &n, "--out", name],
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
    assert!(out.join(".gse-output").is_file(), "no marker in {}", out.display());
    assert!(out.join("adapter_config.json").is_file());
    let st = out.join("adapter_model.safetensors");
    guarded(cwd, &["inspect", s(&st)]).ok();
    guarded(cwd, &["inspect", s(&out.join("base"))]).ok();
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
    fails_naming(guarded(t, &["inspect", s(&m)]), &["model.safetensors", "FIFO"]);
    // As the model itself.
    let f = t.join("bare.safetensors");
    mkfifo(&f);
    fails_naming(guarded(t, &["inspect", s(&f)]), &[s(&f), "FIFO"]);
    fails_naming(guarded(t, &["inspect", "/dev/zero"]), &["/dev/zero", "character device"]);
    let dev = t.join("dev.safetensors");
    mknod_null(&dev);
    fails_naming(guarded(t, &["inspect", s(&dev)]), &[s(&dev), "character device"]);
    // As an adapter's config, and as `--stats FILE`.
    let model = tiny_model(t, "m", 1);
    let a = t.join("a");
    guarded(t, &init_args(&model, &a, &["--target", ONE_TARGET])).ok();
    let stats = t.join("stats.json");
    mkfifo(&stats);
    fails_naming(
        guarded(t, &["merge", s(&a), "--out", s(&t.join("o1")), "--routing", "stats", "--stats", s(&stats)]),
        &[s(&stats), "FIFO"],
    );
    let cfg = a.join("adapter_config.json");
    std::fs::remove_file(&cfg).unwrap();
    mkfifo(&cfg);
    fails_naming(guarded(t, &["merge", s(&a), "--out", s(&t.join("o2"))]), &[s(&cfg), "FIFO"]);
    assert!(!t.join("o1").exists() && !t.join("o2").exists());
    assert!(leftovers(t).is_empty(), "{:?}", leftovers(t));
}

