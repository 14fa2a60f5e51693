//! A small SVG line-plot writer (no dependency): panels side by side, each with
//! axes, "nice" ticks (1, 2, 5 × 10ᵏ; powers of ten on a log axis), one polyline
//! per series, and one legend shared by all panels (a series is matched across
//! panels by its name, so it keeps its colour).
//!
//! Coordinates: a panel is `PANEL_W × PANEL_H` user units with the plot area inset
//! by fixed margins; data `(x, y)` maps linearly (or log₁₀ for `log_y`) onto it, with
//! `y` growing upwards. Points that are not finite (or not positive on a log axis)
//! are skipped, which breaks the line there. Text is XML-escaped.

use std::fmt::Write;

/// Colours of the series, in order (the Tableau 10 palette).
pub const PALETTE: [&str; 10] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf",
];

const PANEL_W: f64 = 520.0;
const PANEL_H: f64 = 360.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 50.0;
const LEGEND_ROW: f64 = 20.0;

#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_y: bool,
    pub series: Vec<Series>,
}

/// Ticks covering `[lo, hi]` at a step of 1, 2 or 5 × 10ᵏ (about `target` of them).
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|f| f * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e4).contains(&a) {
        return format!("{v:.0e}");
    }
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

/// The data range of a panel (x, then y; y in log₁₀ units for a log axis).
fn ranges(p: &Panel) -> Option<((f64, f64), (f64, f64))> {
    let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
    let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &p.series {
        for &(x, y) in &s.points {
            if let Some(y) = ty(p, y) {
                if x.is_finite() {
                    xs = (xs.0.min(x), xs.1.max(x));
                    ys = (ys.0.min(y), ys.1.max(y));
                }
            }
        }
    }
    if !xs.0.is_finite() {
        return None;
    }
    let pad = |(lo, hi): (f64, f64)| {
        if hi > lo {
            (lo, hi)
        } else {
            (lo - 0.5, hi + 0.5)
        }
    };
    let (ylo, yhi) = pad(ys);
    let margin = 0.04 * (yhi - ylo);
    Some((pad(xs), (ylo - margin, yhi + margin)))
}

fn ty(p: &Panel, y: f64) -> Option<f64> {
    if !y.is_finite() {
        None
    } else if p.log_y {
        (y > 0.0).then(|| y.log10())
    } else {
        Some(y)
    }
}

/// The SVG document of `panels` side by side under `title`.
pub fn render(title: &str, panels: &[Panel]) -> String {
    let mut names: Vec<&str> = Vec::new();
    for p in panels {
        for s in &p.series {
            if !names.contains(&s.name.as_str()) {
                names.push(&s.name);
            }
        }
    }
    let colour = |name: &str| {
        let i = names.iter().position(|n| *n == name).unwrap_or(0);
        PALETTE[i % PALETTE.len()]
    };
    let width = PANEL_W * panels.len().max(1) as f64;
    let per_row = ((width - 40.0) / 170.0).floor().max(1.0) as usize;
    let legend_rows = names.len().div_ceil(per_row);
    let height = 30.0 + PANEL_H + LEGEND_ROW * legend_rows as f64 + 10.0;
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(
        o,
        r#"<rect x="0" y="0" width="{width}" height="{height}" fill="white"/>"#
    );
    let _ = writeln!(
        o,
        r#"<text x="{}" y="20" text-anchor="middle" font-size="15">{}</text>"#,
        width / 2.0,
        escape(title)
    );
    for (pi, p) in panels.iter().enumerate() {
        let ox = PANEL_W * pi as f64;
        let oy = 30.0;
        let (x0, x1) = (ox + LEFT, ox + PANEL_W - RIGHT);
        let (y0, y1) = (oy + TOP, oy + PANEL_H - BOTTOM);
        let _ = writeln!(
            o,
            r#"<text x="{}" y="{}" text-anchor="middle" font-size="13">{}</text>"#,
            (x0 + x1) / 2.0,
            oy + 22.0,
            escape(&p.title)
        );
        let _ = writeln!(
            o,
            r##"<rect x="{x0}" y="{y0}" width="{}" height="{}" fill="none" stroke="#333"/>"##,
            x1 - x0,
            y1 - y0
        );
        let _ = writeln!(
            o,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            (x0 + x1) / 2.0,
            y1 + 38.0,
            escape(&p.x_label)
        );
        let _ = writeln!(
            o,
            r#"<text x="{}" y="{}" text-anchor="middle" transform="rotate(-90 {} {})">{}</text>"#,
            ox + 18.0,
            (y0 + y1) / 2.0,
            ox + 18.0,
            (y0 + y1) / 2.0,
            escape(&p.y_label)
        );
        let Some(((dx0, dx1), (dy0, dy1))) = ranges(p) else {
            let _ = writeln!(
                o,
                r#"<text x="{}" y="{}" text-anchor="middle">no data</text>"#,
                (x0 + x1) / 2.0,
                (y0 + y1) / 2.0
            );
            continue;
        };
        let sx = |x: f64| x0 + (x - dx0) / (dx1 - dx0) * (x1 - x0);
        let sy = |y: f64| y1 - (y - dy0) / (dy1 - dy0) * (y1 - y0);
        for t in nice_ticks(dx0, dx1, 6) {
            let x = sx(t);
            let _ = writeln!(
                o,
                r##"<line x1="{x:.2}" y1="{y1}" x2="{x:.2}" y2="{}" stroke="#333"/><text x="{x:.2}" y="{}" text-anchor="middle">{}</text>"##,
                y1 + 5.0,
                y1 + 18.0,
                fmt_tick(t)
            );
        }
        let yticks: Vec<(f64, String)> = if p.log_y && dy1 - dy0 < 1.0 {
            // Less than a decade: linear nice values, placed on the log axis.
            nice_ticks(10f64.powf(dy0), 10f64.powf(dy1), 5)
                .into_iter()
                .filter(|v| *v > 0.0)
                .map(|v| (v.log10(), fmt_tick(v)))
                .collect()
        } else if p.log_y {
            let mults: &[f64] = if dy1 - dy0 >= 3.0 {
                &[1.0]
            } else {
                &[1.0, 2.0, 5.0]
            };
            let mut v: Vec<(f64, String)> = Vec::new();
            for k in (dy0.floor() as i64)..=(dy1.ceil() as i64) {
                for &mlt in mults {
                    let val = mlt * 10f64.powi(k as i32);
                    let l = val.log10();
                    if l >= dy0 && l <= dy1 {
                        v.push((l, fmt_tick(val)));
                    }
                }
            }
            v
        } else {
            nice_ticks(dy0, dy1, 6)
                .into_iter()
                .map(|t| (t, fmt_tick(t)))
                .collect()
        };
        for (t, label) in yticks {
            let y = sy(t);
            let _ = writeln!(
                o,
                r##"<line x1="{}" y1="{y:.2}" x2="{x0}" y2="{y:.2}" stroke="#333"/><line x1="{x0}" y1="{y:.2}" x2="{x1}" y2="{y:.2}" stroke="#ddd"/><text x="{}" y="{:.2}" text-anchor="end">{}</text>"##,
                x0 - 5.0,
                x0 - 8.0,
                y + 4.0,
                label
            );
        }
        for s in &p.series {
            let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
            for &(x, y) in &s.points {
                match ty(p, y) {
                    Some(yv) if x.is_finite() => {
                        if let Some(run) = runs.last_mut() {
                            run.push((sx(x), sy(yv)));
                        }
                    }
                    _ => runs.push(Vec::new()),
                }
            }
            for run in runs.iter().filter(|r| !r.is_empty()) {
                let pts: Vec<String> = run.iter().map(|(x, y)| format!("{x:.2},{y:.2}")).collect();
                let _ = writeln!(
                    o,
                    r#"<polyline fill="none" stroke="{}" stroke-width="1.6" points="{}"><title>{}</title></polyline>"#,
                    colour(&s.name),
                    pts.join(" "),
                    escape(&s.name)
                );
            }
        }
    }
    let ly = 30.0 + PANEL_H;
    for (i, name) in names.iter().enumerate() {
        let (row, col) = (i / per_row, i % per_row);
        let x = 40.0 + 170.0 * col as f64;
        let y = ly + LEGEND_ROW * row as f64 + 5.0;
        let _ = writeln!(
            o,
            r#"<line x1="{x}" y1="{y}" x2="{}" y2="{y}" stroke="{}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            x + 24.0,
            colour(name),
            x + 30.0,
            y + 4.0,
            escape(name)
        );
    }
    o.push_str("</svg>\n");
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        // Range 0.13..0.47, raw step 0.068 → 0.1: ticks 0.2, 0.3, 0.4.
        let t = nice_ticks(0.13, 0.47, 5);
        assert_eq!(t.len(), 3);
        assert!((t[0] - 0.2).abs() < 1e-12 && (t[2] - 0.4).abs() < 1e-12);
        assert_eq!(
            nice_ticks(0.0, 300.0, 6),
            vec![0.0, 50.0, 100.0, 150.0, 200.0, 250.0, 300.0]
        );
    }

    fn panel(log_y: bool, series: Vec<Series>) -> Panel {
        Panel {
            title: "held-out <L1>".into(),
            x_label: "step".into(),
            y_label: "L1".into(),
            log_y,
            series,
        }
    }

    #[test]
    fn one_polyline_per_run_inside_the_plot_area() {
        let a = Series {
            name: "gse".into(),
            points: vec![(0.0, 1.0), (1.0, 0.5), (2.0, f64::NAN), (3.0, 0.25)],
        };
        let b = Series {
            name: "lora & co".into(),
            points: vec![(0.0, 2.0), (3.0, 0.1)],
        };
        let svg = render(
            "curves",
            &[
                panel(true, vec![a.clone(), b.clone()]),
                panel(false, vec![b, a]),
            ],
        );
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        // Panel 1: gse splits at the NaN into 2 runs, lora 1 run; panel 2 the same.
        assert_eq!(svg.matches("<polyline").count(), 6);
        assert!(svg.contains("held-out &lt;L1&gt;") && svg.contains("lora &amp; co"));
        // Every point lies in a plot area: x in [70, 500] (+520 for panel 2), y in [70, 340].
        for line in svg.lines().filter(|l| l.starts_with("<polyline")) {
            let pts = line
                .split("points=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap();
            for p in pts.split(' ') {
                let (x, y) = p.split_once(',').unwrap();
                let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                let xl = if x < 520.0 { x } else { x - 520.0 };
                assert!(
                    (70.0..=500.0).contains(&xl) && (70.0..=340.0).contains(&y),
                    "{x},{y}"
                );
            }
        }
        // Same colour for the same name in both panels: gse is first seen, so palette[0].
        let gse_lines: Vec<&str> = svg
            .lines()
            .filter(|l| l.contains("<title>gse</title>"))
            .collect();
        assert!(gse_lines.iter().all(|l| l.contains(PALETTE[0])));
    }

    #[test]
    fn narrow_log_axis_gets_linear_ticks() {
        // 0.12 … 0.34 is under a decade: ticks 0.15, 0.2, 0.25, 0.3 (step 0.05).
        let s = Series {
            name: "a".into(),
            points: vec![(0.0, 0.12), (1.0, 0.34)],
        };
        let svg = render("t", &[panel(true, vec![s])]);
        for label in [">0.15<", ">0.2<", ">0.25<", ">0.3<"] {
            assert!(svg.contains(label), "missing tick {label}");
        }
    }

    #[test]
    fn empty_panel_says_so() {
        let svg = render("t", &[panel(false, vec![])]);
        assert!(svg.contains("no data"));
    }
}
