//! `gse report`: the page of a tiny init and of a trained adapter opened in a real
//! browser (headless Chromium, Debian's package, installed by `scripts/chromium.sh`
//! when missing; the test fails rather than skips without one). The DOM after the
//! page's script ran (`--dump-dom`) must hold every chart drawn (`data-rendered` set
//! by the script, an `<svg>` inside), one table row per target and the page's ready
//! flag, the browser must log nothing from the page's console (no error, no warning),
//! and a screenshot is taken.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::*;

fn chromium() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new("bash")
        .arg(root.join("scripts/chromium.sh"))
        .output()
        .expect("bash runs scripts/chromium.sh");
    assert!(
        out.status.success(),
        "scripts/chromium.sh found no Chromium and could not install one:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    PathBuf::from(
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .last()
            .unwrap_or("")
            .trim(),
    )
}

/// Chromium headless on `page` with `extra` flags: (stdout, stderr).
fn browse(d: &Path, page: &Path, extra: &[&str]) -> (String, String) {
    let profile = d.join(format!("profile-{}", extra.len()));
    let mut c = Command::new(chromium());
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
        "--window-size=1400,4200",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .args(extra)
    .arg(format!("file://{}", page.display()));
    let out = c.output().expect("chromium runs");
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn check_page(d: &Path, page: &Path, targets: usize, trained: bool) {
    let (dom, log) = browse(d, page, &["--dump-dom"]);
    let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE")).collect();
    assert!(
        console.is_empty(),
        "the page logged to the console:\n{}",
        console.join("\n")
    );
    assert!(
        dom.contains(r#"data-ready="true""#),
        "the page's script did not finish:\n{log}"
    );
    let mut charts = vec!["budget", "timings", "heatmap", "certificate", "detail"];
    if trained {
        charts.extend(["routing", "drift"]);
    }
    for c in charts {
        let at = dom
            .find(&format!(r#"data-chart="{c}""#))
            .unwrap_or_else(|| panic!("no `{c}` chart"));
        let fig = &dom[at..at + dom[at..].find("</figure>").unwrap()];
        assert!(
            fig.contains(r#"data-rendered="true""#) && fig.contains("<svg"),
            "`{c}` not drawn"
        );
    }
    // One spectrum per module kind, each drawn with at least one line.
    let spectra = dom
        .matches(r#"data-chart="spectrum" data-rendered="true""#)
        .count();
    assert!(spectra >= 1, "no spectrum drawn");
    assert!(
        dom.matches("<polyline").count() >= targets,
        "fewer spectrum lines than targets"
    );
    let body = &dom[dom.find("<tbody>").unwrap()..dom.find("</tbody>").unwrap()];
    assert_eq!(body.matches("<tr").count(), targets, "table rows");
}

#[test]
fn the_report_renders_in_a_real_browser() {
    let t = tmp();
    let d = t.path();
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    let adapter = d.join("adapter");
    gse(d, &["-q", "init", s(&model), "--out", s(&adapter)]).ok();
    let page = d.join("report.html");
    let err = gse(d, &["report", s(&adapter), "--out", s(&page)]);
    assert_eq!(err.code, 0, "{}", err.stderr);
    assert!(
        err.stderr.contains(&format!("file://{}", page.display())),
        "{}",
        err.stderr
    );
    let html = std::fs::read_to_string(&page).unwrap();
    // Nothing is fetched: no external script, style, image or font (the SVG namespace
    // URI is a name, not a request).
    for fetch in [
        "src=\"http",
        "href=\"http",
        "url(http",
        "<link",
        "@import",
        "import(",
    ] {
        assert!(
            !html.contains(fetch),
            "the page must need no network: `{fetch}`"
        );
    }
    check_page(d, &page, 356, false);
    // A screenshot of it.
    let shot = d.join("report.png");
    let (_, log) = browse(d, &page, &[&format!("--screenshot={}", shot.display())]);
    let png = std::fs::read(&shot).unwrap_or_else(|_| panic!("no screenshot:\n{log}"));
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 50_000,
        "{} bytes",
        png.len()
    );
    // The report is replaced with --force, and is an output gse wrote.
    assert!(gse(d, &["report", s(&adapter), "--out", s(&page)])
        .fails()
        .contains("--force"));
    gse(
        d,
        &["-q", "report", s(&adapter), "--out", s(&page), "--force"],
    )
    .ok();
    // A trained adapter: routing statistics and drift are drawn too.
    let run = d.join("run");
    gse(
        d,
        &[
            "-q",
            "train",
            "--out",
            s(&run),
            "--variant",
            "gse",
            "--steps",
            "4",
            "--train-samples",
            "256",
            "--heldout-samples",
            "64",
            "--eval-every",
            "2",
        ],
    )
    .ok();
    let trained = run.join("adapters/gse");
    let tpage = d.join("trained.html");
    gse(d, &["-q", "report", s(&trained), "--out", s(&tpage)]).ok();
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(trained.join("adapter_config.json")).unwrap())
            .unwrap();
    check_page(
        d,
        &tpage,
        cfg["target_modules"].as_array().unwrap().len(),
        true,
    );
}

/// The data the page is drawn from (`#gse-data`), parsed back.
fn page_data(page: &Path) -> serde_json::Value {
    let html = std::fs::read_to_string(page).unwrap();
    let open = r#"<script type="application/json" id="gse-data">"#;
    let at = html.find(open).expect("the page holds its data") + open.len();
    let end = at + html[at..].find("</script>").unwrap();
    serde_json::from_str(&html[at..end]).unwrap()
}

/// The numbers on the page of a hand-made target, worked by hand:
/// `W0 = diag(6, 5, 4, 3, 2, 1)`, `‖W0‖_F² = 36+25+16+9+4+1 = 91`; rank 4 as one
/// generalized and one specialized expert of rank 2: generalized energy
/// `(36+25)/91`, specialized `(16+9)/91`, the remainder beyond rank 4 `(4+1)/91`; the
/// budget `r·(m+n) = 4·12 = 48` adapter and `E·n = 6` router parameters; the base has
/// the 36 weights.
#[test]
fn the_page_numbers_of_a_diagonal_target_are_the_hand_computed_ones() {
    let t = tmp();
    let d = t.path();
    let w: Vec<f32> = (0..36)
        .map(|i| {
            if i % 7 == 0 {
                6.0 - (i / 7) as f32
            } else {
                0.0
            }
        })
        .collect();
    let model = d.join("m");
    write(
        &model.join("model.safetensors"),
        st_file(
            &[raw(
                "model.layers.0.mlp.up_proj.weight",
                "F32",
                &[6, 6],
                f32_bytes(&w),
            )],
            Some(&[("format", "pt")]),
        ),
    );
    let adapter = d.join("g");
    gse(
        d,
        &[
            "-q",
            "init",
            s(&model),
            "--out",
            s(&adapter),
            "--rank",
            "4",
            "--experts",
            "2",
            "--top-k",
            "1",
        ],
    )
    .ok();
    let page = d.join("r.html");
    gse(d, &["-q", "report", s(&adapter), "--out", s(&page)]).ok();
    let data = page_data(&page);
    let t = &data["targets"][0];
    assert_eq!(t["module"], "model.layers.0.mlp.up_proj");
    assert_eq!(t["layer"], 0);
    let close = |got: &serde_json::Value, want: f64, what: &str| {
        let g = got.as_f64().unwrap_or_else(|| panic!("{what}: {got}"));
        assert!(
            (g - want).abs() <= 1e-12 * want.max(1.0),
            "{what}: {g} ≠ {want}"
        );
    };
    close(&t["frobenius"], 91f64.sqrt(), "‖W0‖_F");
    close(
        &t["energy"]["generalized"],
        61.0 / 91.0,
        "generalized energy",
    );
    close(
        &t["energy"]["specialized"],
        25.0 / 91.0,
        "specialized energy",
    );
    close(&t["energy"]["rest"], 5.0 / 91.0, "remainder");
    for (k, want) in [6.0, 5.0, 4.0, 3.0].iter().enumerate() {
        close(&t["sigma"][k], *want, &format!("σ_{}", k + 1));
    }
    let b = &data["budget"];
    assert_eq!(b["adapter_params"], 48);
    assert_eq!(b["router_params"], 6);
    assert_eq!(b["gse_params"], 54);
    assert_eq!(b["base_params"], 36);
    assert_eq!(data["layout"]["generalized_rank"], 2);
    assert_eq!(data["at_init"], true);
    assert!(t["drift"].is_null(), "no drift at init");
}
