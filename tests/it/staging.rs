//! Single-file outputs (`gse export --format vla-gse`, `gse forward`) go through the
//! same staging as directories (`io::staging`, docs/RELIABILITY.md): a pid-named
//! temporary created `O_EXCL | O_NOFOLLOW`, the destination's lock, signal cleanup,
//! special files and foreign files refused, and no output inside an input, the
//! original an adapter-only directory records included. Each test here failed on the
//! vla-gse export's own writer, which wrote a fixed `.NAME.gse-partial` with
//! `File::create` and renamed it over whatever was at `--out`.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::common::{
    f32_bytes, finish, guarded, leftovers, mkfifo, mknod_null, raw, s, spawn, st_file, synth, tmp,
    write, HANG,
};

/// A tiny Qwen3-VL-4B and its init in `d` (`model`, `adapter`), `--no-base` too
/// (`nb`).
fn fixture(d: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    let (adapter, nb) = (d.join("adapter"), d.join("nb"));
    guarded(d, &["-q", "init", s(&model), "--out", s(&adapter)]).ok();
    guarded(d, &["-q", "init", s(&model), "--out", s(&nb), "--no-base"]).ok();
    (model, adapter, nb)
}

fn vla_export<'a>(adapter: &'a Path, out: &'a Path) -> Vec<&'a str> {
    vec![
        "-q",
        "export",
        s(adapter),
        "--format",
        "vla-gse",
        "--out",
        s(out),
    ]
}

/// The export is a complete, valid file: its header and data are those of one run.
fn assert_valid_export(d: &Path, out: &Path) {
    let j = guarded(d, &["--output-format", "json", "inspect", s(out)]).ok();
    let v: serde_json::Value = serde_json::from_str(&j).unwrap();
    assert!(v["num_tensors"].as_u64().unwrap() > 0, "{j}");
}

#[test]
fn a_planted_symlink_at_the_temporary_is_never_followed() {
    let t = tmp();
    let d = t.path();
    let (_, adapter, _) = fixture(d);
    let victim = d.join("victim");
    write(&victim, b"root's file");
    let out = d.join("vla.safetensors");
    // The fixed name the old writer used, and this naming scheme's names for pids.
    std::os::unix::fs::symlink(&victim, d.join(".vla.safetensors.gse-partial")).unwrap();
    for pid in 1..64 {
        let p = d.join(format!(".vla.safetensors.gse-partial.{pid}"));
        std::os::unix::fs::symlink(&victim, p).unwrap();
    }
    guarded(d, &vla_export(&adapter, &out)).ok();
    assert_eq!(std::fs::read(&victim).unwrap(), b"root's file");
    assert_valid_export(d, &out);
}

#[test]
fn force_never_replaces_a_special_file_a_symlink_or_a_foreign_file() {
    let t = tmp();
    let d = t.path();
    let (_, adapter, _) = fixture(d);
    let target = d.join("target");
    write(&target, b"kept");
    type Make<'a> = (&'a str, &'a dyn Fn(&Path));
    let make: [Make; 5] = [
        ("fifo", &|p| mkfifo(p)),
        ("device", &|p| mknod_null(p)),
        ("socket", &|p| {
            std::mem::forget(std::os::unix::net::UnixListener::bind(p).unwrap());
        }),
        ("symlink", &|p| {
            std::os::unix::fs::symlink(&target, p).unwrap()
        }),
        ("foreign", &|p| {
            write(
                p,
                st_file(&[raw("x", "F32", &[1], f32_bytes(&[1.0]))], None),
            )
        }),
    ];
    for (what, mk) in make {
        let out = d.join(format!("{what}.safetensors"));
        mk(&out);
        let before = std::fs::symlink_metadata(&out).unwrap();
        let mut args = vla_export(&adapter, &out);
        args.push("--force");
        let e = guarded(d, &args).fails();
        assert!(e.contains("refusing to replace"), "{what}: {e}");
        let after = std::fs::symlink_metadata(&out).unwrap();
        assert_eq!(
            (
                before.file_type(),
                std::os::unix::fs::MetadataExt::ino(&before)
            ),
            (
                after.file_type(),
                std::os::unix::fs::MetadataExt::ino(&after)
            ),
            "{what} was replaced"
        );
        assert!(leftovers(d).is_empty(), "{what}: {:?}", leftovers(d));
    }
    assert_eq!(std::fs::read(&target).unwrap(), b"kept");
    // A file the export wrote is replaced with `--force`, and only with it.
    let out = d.join("mine.safetensors");
    guarded(d, &vla_export(&adapter, &out)).ok();
    assert!(guarded(d, &vla_export(&adapter, &out))
        .fails()
        .contains("--force"));
    let mut args = vla_export(&adapter, &out);
    args.push("--force");
    guarded(d, &args).ok();
    assert_valid_export(d, &out);
}

#[test]
fn concurrent_exports_to_one_file_leave_one_complete_file() {
    let t = tmp();
    let d = t.path();
    let (_, adapter, _) = fixture(d);
    let out = d.join("vla.safetensors");
    let with_prefix = |p: &'static str| {
        let mut a = vla_export(&adapter, &out);
        a.extend(["--prefix", p]);
        a
    };
    // The first run is stopped (SIGSTOP) while it writes, so the second surely runs
    // in the middle of it; the two exports differ (another key prefix).
    let a = spawn(d, &with_prefix("model."));
    let start = Instant::now();
    while !leftovers(d).iter().any(|n| n.contains(".gse-partial")) {
        assert!(start.elapsed() < HANG, "no staging appeared");
        std::thread::sleep(Duration::from_micros(50));
    }
    // SAFETY: signalling our own child.
    unsafe { libc::kill(a.id() as i32, libc::SIGSTOP) };
    let b = guarded(d, &with_prefix("a.much.longer.key.prefix."));
    // SAFETY: as above.
    unsafe { libc::kill(a.id() as i32, libc::SIGCONT) };
    let (sa, _, ea) = finish(a, "export a");
    assert!(
        b.code == 2 && b.stderr.contains("is being written by another gse run"),
        "the second run did not wait its turn: exit {}\n{}",
        b.code,
        b.stderr
    );
    assert_eq!(sa.code(), Some(0), "{ea}");
    // One complete file, the first run's.
    assert_valid_export(d, &out);
    let j = guarded(
        d,
        &[
            "--output-format",
            "json",
            "inspect",
            s(&out),
            "--all-tensors",
        ],
    )
    .ok();
    assert!(
        j.contains("\"model.model.") && !j.contains("a.much.longer"),
        "not the first run's file"
    );
    assert!(leftovers(d).is_empty(), "{:?}", leftovers(d));
}

#[test]
fn sigint_sigterm_and_sighup_leave_no_temporary_behind() {
    let t = tmp();
    let d = t.path();
    let (_, adapter, _) = fixture(d);
    let out = d.join("vla.safetensors");
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        let mut signalled = false;
        for _ in 0..20 {
            let child = spawn(d, &vla_export(&adapter, &out));
            let start = Instant::now();
            while !leftovers(d).iter().any(|n| n.contains(".gse-partial")) {
                if start.elapsed() > HANG {
                    panic!("no staged file appeared");
                }
                std::thread::sleep(Duration::from_micros(200));
                if leftovers(d).is_empty() && out.exists() {
                    break;
                }
            }
            // SAFETY: signalling our own child.
            unsafe { libc::kill(child.id() as i32, sig) };
            let (st, _, e) = finish(child, "export (signalled)");
            assert!(leftovers(d).is_empty(), "signal {sig}: {:?}", leftovers(d));
            if st.code() == Some(0) {
                std::fs::remove_file(&out).unwrap();
                continue;
            }
            assert_eq!(st.signal(), Some(sig), "status {st:?}:\n{e}");
            assert!(!out.exists());
            signalled = true;
            break;
        }
        assert!(
            signalled,
            "no export was still going when signal {sig} arrived"
        );
    }
}

#[test]
fn no_single_file_output_lands_in_the_original_of_an_adapter_only_directory() {
    let t = tmp();
    let d = t.path();
    let (model, _, nb) = fixture(d);
    let before: Vec<(String, Vec<u8>)> = std::fs::read_dir(&model)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (p.display().to_string(), std::fs::read(&p).unwrap())
        })
        .collect();
    write(
        &d.join("x.safetensors"),
        st_file(&[raw("x", "F32", &[1, 64], f32_bytes(&[0.25; 64]))], None),
    );
    let module = "model.language_model.layers.0.mlp.up_proj";
    for name in ["model.safetensors", "new.safetensors"] {
        let out = model.join(name);
        let e = guarded(
            d,
            &[
                "forward",
                s(&nb),
                "--module",
                module,
                "--input",
                "x.safetensors",
                "--out",
                s(&out),
                "--force",
            ],
        )
        .fails();
        assert!(
            e.contains("inside") || e.contains("the same path"),
            "{name}: {e}"
        );
        let e = guarded(
            d,
            &[
                "export",
                s(&nb),
                "--format",
                "vla-gse",
                "--out",
                s(&out),
                "--force",
            ],
        )
        .fails();
        assert!(
            e.contains("inside") || e.contains("the same path"),
            "{name}: {e}"
        );
    }
    let after: Vec<(String, Vec<u8>)> = std::fs::read_dir(&model)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (p.display().to_string(), std::fs::read(&p).unwrap())
        })
        .collect();
    assert_eq!(before, after, "the original changed");
}
