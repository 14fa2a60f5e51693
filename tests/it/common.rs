//! Shared helpers of the integration tests: running the real `gse` binary, building
//! safetensors files byte by byte (independently of the safetensors crate), calling
//! numpy as an independent reference, and comparing snapshot files.
#![allow(dead_code)]

use std::ffi::CString;
use std::io::Read;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How long a guarded run may take before it counts as a hang.
pub const HANG: Duration = Duration::from_secs(30);
/// The address-space cap of a guarded run.
pub const MEMORY_CAP: u64 = 2 << 30;

/// What a run of the binary produced.
#[derive(Debug)]
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    /// Asserts exit code 0 and returns stdout.
    pub fn ok(self) -> String {
        assert_eq!(self.code, 0, "gse failed:\n{}", self.stderr);
        self.stdout
    }

    /// Asserts exit code 2 and returns stderr.
    pub fn fails(self) -> String {
        assert_eq!(
            self.code, 2,
            "expected exit 2, got {}\nstdout:\n{}\nstderr:\n{}",
            self.code, self.stdout, self.stderr
        );
        self.stderr
    }
}

/// A `gse` command with a clean environment: no Hugging Face variables from the
/// machine running the tests, offline (`HF_HUB_OFFLINE=1`: no test reaches the
/// network; `tests/it/hub.rs` lifts it for its local server), a fixed help width, no
/// colours.
///
/// `GSE_TEST_BIN=PATH` runs the suite against another build of gse (to show that a
/// test fails on an older binary); by default it is this build's.
pub fn gse_cmd(cwd: &Path) -> Command {
    let bin = std::env::var_os("GSE_TEST_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_gse").into());
    let mut c = Command::new(bin);
    c.current_dir(cwd)
        .env_remove("HF_HUB_CACHE")
        .env_remove("HF_HOME")
        .env_remove("HUGGINGFACE_HUB_CACHE")
        .env_remove("HF_ENDPOINT")
        .env_remove("HF_TOKEN")
        .env_remove("HF_TOKEN_PATH")
        .env("HF_HUB_OFFLINE", "1")
        .env("HOME", cwd)
        .env("COLUMNS", "100")
        .env("NO_COLOR", "1");
    c
}

pub fn run_cmd(mut c: Command) -> Run {
    let out = c.output().expect("cannot run the gse binary");
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Runs `gse ARGS` in `cwd`.
pub fn gse(cwd: &Path, args: &[&str]) -> Run {
    let mut c = gse_cmd(cwd);
    c.args(args);
    run_cmd(c)
}

/// `gse synth` of the tiny Qwen3-VL-4B into `out` (quiet).
pub fn synth(out: &Path, dtype: &str, shards: usize, seed: u64, threads: usize) {
    let (s, t, n) = (seed.to_string(), threads.to_string(), shards.to_string());
    let cwd = out.parent().unwrap();
    gse(
        cwd,
        &[
            "-q",
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--dtype",
            dtype,
            "--shards",
            &n,
            "--seed",
            &s,
            "--threads",
            &t,
        ],
    )
    .ok();
}

/// A fresh temporary directory.
pub fn tmp() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("gse-test-")
        .tempdir()
        .expect("cannot create a temporary directory")
}

/// One tensor of a hand-built file: name, safetensors dtype string, shape, raw bytes.
pub struct Raw<'a> {
    pub name: &'a str,
    pub dtype: &'a str,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

pub fn raw<'a>(name: &'a str, dtype: &'a str, shape: &[usize], data: Vec<u8>) -> Raw<'a> {
    Raw {
        name,
        dtype,
        shape: shape.to_vec(),
        data,
    }
}

/// f32 values as little-endian bytes.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A safetensors file written by hand from the format's definition: 8-byte little-endian
/// header length N, N bytes of JSON (`{name: {dtype, shape, data_offsets: [begin, end]}}`
/// with offsets relative to the data section, optional `__metadata__` string map),
/// padded with spaces to a multiple of 8, then the tensors back to back in the order given.
pub fn st_file(tensors: &[Raw], metadata: Option<&[(&str, &str)]>) -> Vec<u8> {
    let mut header = String::from("{");
    let mut first = true;
    if let Some(m) = metadata {
        let obj: serde_json::Map<String, serde_json::Value> = m
            .iter()
            .map(|(k, v)| (k.to_string(), serde_json::Value::from(*v)))
            .collect();
        header += &format!("\"__metadata__\":{}", serde_json::Value::Object(obj));
        first = false;
    }
    let mut offset = 0;
    let mut data = Vec::new();
    for t in tensors {
        if !first {
            header.push(',');
        }
        first = false;
        let shape: Vec<String> = t.shape.iter().map(|d| d.to_string()).collect();
        header += &format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
            serde_json::Value::from(t.name),
            t.dtype,
            shape.join(","),
            offset,
            offset + t.data.len()
        );
        offset += t.data.len();
        data.extend_from_slice(&t.data);
    }
    header.push('}');
    raw_file(&header, &data)
}

/// A file from a literal header text (padded to 8 bytes) and a data section.
pub fn raw_file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.as_bytes().to_vec();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out
}

pub fn write(path: &Path, bytes: impl AsRef<[u8]>) {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).unwrap();
    }
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("cannot write {}: {e}", path.display()));
}

/// Decodes bf16 bits by hand: a bf16 is the upper 16 bits of an IEEE binary32.
pub fn bf16_bits_to_f32(lo: u8, hi: u8) -> f32 {
    f32::from_bits(((hi as u32) << 24) | ((lo as u32) << 16))
}

/// The interpreter of the pinned venv (`scripts/python-env.sh`: numpy, torch,
/// transformers and PEFT at exact versions), built once for the whole test run and
/// shared with `torch.rs`; never the system's `python3`, which need not have numpy.
pub fn venv_python() -> &'static Path {
    static PY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    PY.get_or_init(|| built_python("scripts/python-env.sh"))
}

/// The interpreter of the pinned vLLM venv (`scripts/vllm-env.sh`: vLLM's CPU build,
/// torch, transformers and PEFT), built once (`vllm.rs`).
pub fn vllm_python() -> &'static Path {
    static PY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    PY.get_or_init(|| built_python("scripts/vllm-env.sh"))
}

/// Runs a venv script of `scripts/`, which builds its venv once and prints the
/// interpreter's path as its last line; a failure fails the test, never skips it.
fn built_python(script: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let env = Command::new("bash")
        .arg(root.join(script))
        .current_dir(root)
        .output()
        .unwrap_or_else(|e| panic!("bash cannot run {script}: {e}"));
    let stderr = String::from_utf8_lossy(&env.stderr);
    assert!(
        env.status.success(),
        "{script} could not build its venv (exit {:?}):\n{stderr}",
        env.status.code()
    );
    let stdout = String::from_utf8_lossy(&env.stdout);
    let py = PathBuf::from(
        stdout
            .lines()
            .last()
            .unwrap_or_else(|| panic!("{script} printed no interpreter:\n{stderr}"))
            .trim(),
    );
    assert!(
        py.is_file(),
        "`{}` (from {script}) is not a file",
        py.display()
    );
    py
}

/// Runs pytest on `tests` (a folder of `python/`) with `py` against this build's `gse`
/// binary, offline; fails on a failing, skipped, expected-failing or deselected test.
pub fn pytest_passes(py: &Path, tests: &str) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(py)
        .args(["-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", tests])
        .current_dir(root.join("python"))
        .env("GSE_BIN", env!("CARGO_BIN_EXE_gse"))
        .env("HF_HUB_OFFLINE", "1")
        .env("TRANSFORMERS_OFFLINE", "1")
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output()
        .expect("the venv's python runs");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "pytest {tests} failed (exit {:?}):\n{text}",
        out.status.code()
    );
    let summary = text
        .lines()
        .rev()
        .find(|l| l.contains(" passed"))
        .unwrap_or_else(|| panic!("no pytest summary line:\n{text}"));
    assert!(
        !summary.contains("skipped")
            && !summary.contains("xfail")
            && !summary.contains("deselected"),
        "python tests must not be skipped: {summary}\n{text}"
    );
    eprintln!("python/{tests}: {summary}");
}

/// A command running the pinned venv's interpreter ([`venv_python`]).
pub fn python_command() -> Command {
    Command::new(venv_python())
}

/// Runs a Python script (numpy is the independent reference) and returns its stdout.
pub fn python(script: &str, args: &[&str]) -> String {
    let out = python_command()
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("the pinned venv's python runs");
    assert!(
        out.status.success(),
        "the reference script failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs `tests/reference/SCRIPT` in the pinned venv with `args` and parses the JSON it
/// prints (the numpy references of merge, verify and extract).
pub fn reference_json(script: &str, args: &[&str]) -> serde_json::Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/reference")
        .join(script);
    let out = python_command()
        .arg(path)
        .args(args)
        .output()
        .expect("the pinned venv's python runs");
    assert!(
        out.status.success(),
        "{script} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reference prints JSON")
}

/// Compares `actual` with `tests/snapshots/inspect/NAME` ([`snapshot_in`]).
pub fn snapshot(name: &str, actual: &str) {
    snapshot_in("inspect", name, actual)
}

/// Compares `actual` with `tests/snapshots/DIR/NAME`.
/// `GSE_UPDATE_SNAPSHOTS=1 cargo test --locked` rewrites the stored files from the
/// current output instead (review the diff before committing it).
pub fn snapshot_in(dir: &str, name: &str, actual: &str) {
    let path: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/snapshots")
        .join(dir)
        .join(name);
    if std::env::var("GSE_UPDATE_SNAPSHOTS").as_deref() == Ok("1") {
        write(&path, actual);
        return;
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|_| {
        panic!(
            "snapshot {} is missing; run with GSE_UPDATE_SNAPSHOTS=1 to create it",
            path.display()
        )
    });
    if expected != actual {
        let line = expected
            .lines()
            .zip(actual.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(expected.lines().count().min(actual.lines().count()));
        panic!(
            "output differs from snapshot {} at line {}:\n--- expected\n{}\n--- actual\n{}\n(GSE_UPDATE_SNAPSHOTS=1 rewrites it)",
            path.display(),
            line + 1,
            expected.lines().nth(line).unwrap_or("<end>"),
            actual.lines().nth(line).unwrap_or("<end>")
        );
    }
}

/// Every file of a directory (recursively), relative path → bytes, sorted.
pub fn dir_contents(dir: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Every file of an output directory by relative path ([`dir_contents`]) but the
/// `.gse-output` marker (it names the verb that wrote the directory: a run's or
/// `join`); `init_report.json` and `extract_report.json` without their timing fields
/// (every key ending in `seconds`: `seconds`, `wall_seconds`, `stage_seconds`).
pub fn output_tree(root: &Path) -> Vec<(String, Vec<u8>)> {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| !k.ends_with("seconds"));
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    dir_contents(root)
        .into_iter()
        .filter(|(rel, _)| rel != ".gse-output")
        .map(|(rel, bytes)| {
            if rel.ends_with("init_report.json") || rel.ends_with("extract_report.json") {
                let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                strip(&mut v);
                (rel, v.to_string().into_bytes())
            } else {
                (rel, bytes)
            }
        })
        .collect()
}

/// Asserts that two output directories are equal ([`output_tree`]), naming the first
/// file that differs.
pub fn same_output(a: &Path, b: &Path) {
    let (ta, tb) = (output_tree(a), output_tree(b));
    let names = |t: &[(String, Vec<u8>)]| t.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&ta), names(&tb), "{} vs {}", a.display(), b.display());
    for ((p, x), (_, y)) in ta.iter().zip(&tb) {
        assert!(
            x == y,
            "`{p}` differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Asserts that each of `files` (paths relative to both) has the same bytes in `a`
/// and in `b`.
pub fn assert_same_files(a: &Path, b: &Path, files: &[&str]) {
    for f in files {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Names in `dir` that are staging leftovers.
pub fn partial_leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".gse-partial") || n.contains(".gse-old"))
        .collect()
}

/// A few targets of every shape class of the tiny Qwen3-VL-4B: square (q_proj 64×64),
/// wide with min = rank (k_proj 16×64), wide (down_proj 64×128), tall (qkv 96×32),
/// and a 128×128 one that the truncated (Lanczos) SVD engine handles.
pub const FIXTURE_TARGETS: &[&str] = &[
    r"layers\.0\.self_attn\.(q|k)_proj$",
    r"layers\.0\.mlp\.down_proj$",
    r"blocks\.0\.attn\.qkv$",
    r"visual\.merger\.linear_fc1$",
];

/// A temporary path as `&str` (test paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

/// `--target RE` for each of [`FIXTURE_TARGETS`].
pub fn target_args() -> Vec<String> {
    FIXTURE_TARGETS
        .iter()
        .flat_map(|t| ["--target".to_string(), t.to_string()])
        .collect()
}

/// `gse init MODEL --out OUT` on the fixture targets, with extra flags; must succeed.
pub fn init_fixture_targets(model: &Path, out: &Path, extra: &[&str]) {
    let mut args: Vec<String> = vec![
        "-q".into(),
        "init".into(),
        s(model).into(),
        "--out".into(),
        s(out).into(),
    ];
    args.extend(target_args());
    args.extend(extra.iter().map(|a| a.to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    gse(out.parent().expect("output has a parent"), &refs).ok();
}

/// A synthesized bf16 tiny model (2 shards, `seed`) and its paper-convention init on
/// the fixture targets, built under the target directory in `name/`.
pub fn model_and_init(name: &str, seed: u64) -> (PathBuf, PathBuf) {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).expect("create fixture directory");
    let model = root.join("model");
    synth(&model, "bf16", 2, seed, 2);
    let adapter = root.join("adapter");
    init_fixture_targets(&model, &adapter, &[]);
    (model, adapter)
}

/// Rows of `fixtures/configs/Qwen3-VL-4B-Instruct/tensors.tsv` (name, shape, kind): the
/// tensor list of the real Qwen3-VL-4B-Instruct checkpoint, the independent reference
/// of every layout test.
pub fn tsv_rows() -> Vec<(String, Vec<usize>, String)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/configs/Qwen3-VL-4B-Instruct/tensors.tsv");
    let text = std::fs::read_to_string(&path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            let shape = f[1].split('x').map(|d| d.parse().unwrap()).collect();
            (f[0].to_string(), shape, f[3].to_string())
        })
        .collect()
}

/// One tensor of a parsed safetensors file: name, dtype string, shape, bytes.
pub type StTensor = (String, String, Vec<usize>, Vec<u8>);

/// Rewrites a safetensors file through `edit`, which gets its tensors (in offset
/// order) and its `__metadata__` (`None` when absent); the file is rebuilt by
/// [`st_file`], offsets recomputed.
pub fn rewrite_safetensors(
    file: &Path,
    edit: impl FnOnce(&mut Vec<StTensor>, &mut Option<Vec<(String, String)>>),
) {
    let bytes = std::fs::read(file).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let mut meta: Option<Vec<(String, String)>> = header
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .map(|(a, b)| (a.clone(), b.as_str().unwrap().to_string()))
                .collect()
        });
    let uz = |v: &serde_json::Value| v.as_u64().unwrap() as usize;
    let mut tensors: Vec<(usize, StTensor)> = header
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, v)| {
            let (b, e) = (
                uz(&v["data_offsets"][0]) + 8 + n,
                uz(&v["data_offsets"][1]) + 8 + n,
            );
            let shape: Vec<usize> = v["shape"].as_array().unwrap().iter().map(uz).collect();
            let t = (
                k.clone(),
                v["dtype"].as_str().unwrap().to_string(),
                shape,
                bytes[b..e].to_vec(),
            );
            (b, t)
        })
        .collect();
    tensors.sort_by_key(|(b, _)| *b);
    let mut tensors: Vec<StTensor> = tensors.into_iter().map(|(_, t)| t).collect();
    edit(&mut tensors, &mut meta);
    let raws: Vec<Raw> = tensors
        .iter()
        .map(|(k, d, shape, data)| raw(k, d, shape, data.clone()))
        .collect();
    let meta_ref: Option<Vec<(&str, &str)>> = meta
        .as_ref()
        .map(|m| m.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect());
    std::fs::write(file, st_file(&raws, meta_ref.as_deref())).unwrap();
}

// ---------------------------------------------------------------------------------
// Running the binary under guard: a hang guard and an address-space cap (the
// reliability and staging tests).

pub fn capped(mut c: Command) -> Command {
    // SAFETY: setrlimit and signal are async-signal-safe; nothing else runs between
    // fork and exec.
    unsafe {
        c.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: MEMORY_CAP,
                rlim_max: MEMORY_CAP,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // A test run started in the background (`cargo test &` in a script) has
            // SIGINT ignored, and gse keeps an inherited ignore (as for nohup): the
            // signal tests mean the default disposition a terminal gives.
            for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
                libc::signal(sig, libc::SIG_DFL);
            }
            Ok(())
        });
    }
    c.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

pub fn spawn(cwd: &Path, args: &[&str]) -> Child {
    let mut c = gse_cmd(cwd);
    c.args(args);
    capped(c).spawn().expect("cannot run the gse binary")
}

/// What a finished child produced, killing it (and failing) after [`HANG`].
pub fn finish(mut child: Child, what: &str) -> (std::process::ExitStatus, String, String) {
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
pub fn guarded(cwd: &Path, args: &[&str]) -> Run {
    let (st, stdout, stderr) = finish(spawn(cwd, args), &args.join(" "));
    Run {
        code: st.code().unwrap_or(-1),
        stdout,
        stderr,
    }
}

/// Exit 2, no panic, and stderr names every one of `culprits`.
pub fn fails_naming(run: Run, culprits: &[&str]) -> String {
    let e = run.fails();
    assert!(!e.contains("panicked"), "gse panicked:\n{e}");
    for c in culprits {
        assert!(e.contains(c), "stderr does not name `{c}`:\n{e}");
    }
    e
}

/// Names in `dir` that a run may leave only while it runs.
pub fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".gse-partial") || n.contains(".gse-old") || n.contains(".gse-lock"))
        .collect()
}

pub fn mkfifo(p: &Path) {
    let c = CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: valid path.
    assert_eq!(
        unsafe { libc::mkfifo(c.as_ptr(), 0o644) },
        0,
        "mkfifo {}",
        p.display()
    );
}

/// A character device with the numbers of /dev/null (1, 3), made in a test directory.
pub fn mknod_null(p: &Path) {
    let c = CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: valid path; the tests run as root.
    let rc = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o666, libc::makedev(1, 3)) };
    assert_eq!(
        rc,
        0,
        "mknod {}: {}",
        p.display(),
        std::io::Error::last_os_error()
    );
}

/// The tensor layout a config describes, at its own size, through its family file
/// (`gse::model::layout`).
pub fn config_layout(
    cfg: &serde_json::Value,
    dtype: safetensors::Dtype,
) -> Vec<gse::io::TensorMeta> {
    let family = gse::model::family::of_config(cfg).unwrap();
    gse::model::layout::Layout::new(family, cfg, gse::model::layout::Scale::Full)
        .unwrap()
        .tensors(dtype)
        .unwrap()
}

/// The embedded config of a published size (`qwen3-vl-4b`).
pub fn builtin_config(name: &str) -> serde_json::Value {
    serde_json::from_str(gse::model::family::size(name).unwrap().2).unwrap()
}

/// A path inside the repository.
pub fn manifest(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// A name in backticks, as messages quote it.
pub fn bt(name: &str) -> String {
    format!("`{name}`")
}

/// Four f32 values (1, −2, 3.5, 0.25) as bytes.
pub fn four_floats() -> Vec<u8> {
    f32_bytes(&[1.0, -2.0, 3.5, 0.25])
}

/// The file holding `tensor` in the model directory `dir`, and its data's byte range in
/// that file (parsed from the headers by hand).
pub fn tensor_range(dir: &Path, tensor: &str) -> (PathBuf, std::ops::Range<usize>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if !p.to_string_lossy().ends_with(".safetensors") {
            continue;
        }
        let b = std::fs::read(&p).unwrap();
        let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        let h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
        if let Some(info) = h.get(tensor) {
            let o = &info["data_offsets"];
            let (s, e) = (
                o[0].as_u64().unwrap() as usize,
                o[1].as_u64().unwrap() as usize,
            );
            return (p, 8 + n + s..8 + n + e);
        }
    }
    panic!("no tensor `{tensor}` in {}", dir.display())
}
