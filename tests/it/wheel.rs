//! The pip route (`scripts/build-wheel.py`, formats/wheel.md): the wheel of this
//! build's binary installs into a fresh venv with pip, puts a `gse` that runs a tiny
//! init on that venv's PATH, and `import gse_torch` there imports the wheel's copy
//! (with its family files), not the checkout. Two builds are byte-identical.
//!
//! The fresh venv is made by the pinned venv's interpreter and reaches torch through a
//! `.pth` line naming the pinned venv's site-packages (pip installs the wheel with
//! `--no-deps --no-index`: no test downloads torch twice). A path line in a `.pth`
//! file does not run the `.pth` files of that directory, so the pinned venv's editable
//! install of `python/` is not on the fresh venv's path.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::*;

fn build_wheel(out_dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = python_command()
        .arg(root.join("scripts/build-wheel.py"))
        .args(["--binary", env!("CARGO_BIN_EXE_gse"), "--out-dir"])
        .arg(out_dir)
        .env("SOURCE_DATE_EPOCH", "1767225600")
        .output()
        .expect("the pinned venv's python runs build-wheel.py");
    assert!(
        out.status.success(),
        "build-wheel.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let path = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim().to_string());
    assert!(
        path.is_file(),
        "build-wheel.py printed `{}`",
        path.display()
    );
    path
}

fn ok(mut c: Command, what: &str) -> String {
    let out = c.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({:?}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn purelib(python: &Path) -> PathBuf {
    let mut c = Command::new(python);
    c.args([
        "-c",
        "import sysconfig; print(sysconfig.get_paths()['purelib'])",
    ]);
    PathBuf::from(ok(c, "sysconfig").trim())
}

#[test]
fn the_wheel_installs_gse_and_gse_torch_into_a_fresh_venv() {
    let tmp = tmp();
    let d = tmp.path();
    let wheel = build_wheel(&d.join("dist"));
    let name = wheel.file_name().unwrap().to_string_lossy().into_owned();
    assert_eq!(
        name,
        format!(
            "gse-{}-py3-none-linux_{}.whl",
            env!("CARGO_PKG_VERSION"),
            std::env::consts::ARCH
        )
    );
    // Same inputs, same bytes.
    let again = build_wheel(&d.join("dist2"));
    assert!(
        std::fs::read(&wheel).unwrap() == std::fs::read(&again).unwrap(),
        "two builds of the wheel differ"
    );

    let venv = d.join("fresh");
    let mut c = python_command();
    c.args(["-m", "venv"]).arg(&venv);
    ok(c, "python -m venv");
    let py = venv.join("bin/python");
    std::fs::write(
        purelib(&py).join("gse-test-pinned.pth"),
        format!("{}\n", purelib(venv_python()).display()),
    )
    .unwrap();
    let mut c = Command::new(&py);
    c.args([
        "-m",
        "pip",
        "install",
        "--quiet",
        "--no-deps",
        "--no-index",
        "--disable-pip-version-check",
    ])
    .arg(&wheel);
    ok(c, "pip install of the wheel");

    // `gse` on the venv's PATH, as `bin/activate` sets it.
    let path = format!(
        "{}:{}",
        venv.join("bin").display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let sh = |script: &str| {
        let mut c = Command::new("bash");
        c.args(["-c", script])
            .current_dir(d)
            .env("PATH", &path)
            .env("HOME", d)
            .env("HF_HUB_OFFLINE", "1");
        c
    };
    let which = ok(sh("command -v gse"), "command -v gse");
    assert_eq!(Path::new(which.trim()), venv.join("bin/gse"));
    let version = ok(sh("gse --version"), "gse --version");
    assert_eq!(version.trim(), format!("gse {}", env!("CARGO_PKG_VERSION")));
    ok(
        sh("gse -q synth --model qwen3-vl-4b --out model && gse -q init model --out adapter && gse -q verify adapter --original model"),
        "gse synth, init and verify from the wheel",
    );

    // The wheel's gse_torch, with the family files the binary embeds, reads the init.
    let families =
        std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/gse_torch/families"))
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .map(|e| e.path().extension().is_some_and(|x| x == "json"))
                    .unwrap_or(false)
            })
            .count();
    let mut c = Command::new(&py);
    c.current_dir(d).args([
        "-c",
        "import sys, gse_torch\n\
         from gse_torch import family\n\
         cfg, _, layout = gse_torch.read_config(sys.argv[1])\n\
         print(gse_torch.__file__)\n\
         print(len(family.families()))\n\
         print(len(cfg['target_modules']))",
    ]);
    c.arg(d.join("adapter"));
    let out = ok(c, "import gse_torch from the wheel");
    let lines: Vec<&str> = out.lines().collect();
    assert!(
        Path::new(lines[0]).starts_with(&venv),
        "gse_torch came from `{}`, not the wheel installed in `{}`",
        lines[0],
        venv.display()
    );
    assert_eq!(lines[1], families.to_string(), "family files in the wheel");
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("adapter/adapter_config.json")).unwrap())
            .unwrap();
    assert_eq!(
        lines[2],
        config["target_modules"]
            .as_array()
            .unwrap()
            .len()
            .to_string()
    );
}
