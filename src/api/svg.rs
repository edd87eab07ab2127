//! Small inline SVG charts for the dashboard: one line chart per numeric
//! diagnostic against simulated time, so that a person looks rather than reads.
use std::fmt::Write as _;

use crate::jobs::FrameRow;

const W: f64 = 300.0;
const H: f64 = 150.0;
const PAD_L: f64 = 58.0;
const PAD_B: f64 = 22.0;
const PAD_T: f64 = 18.0;
const PAD_R: f64 = 8.0;

fn fmt_tick(x: f64) -> String {
    if x == 0.0 {
        "0".into()
    } else if x.abs() >= 1e4 || x.abs() < 1e-2 {
        format!("{x:.2e}")
    } else {
        format!("{x:.3}")
    }
}

/// One chart of `ys` against `xs` (finite points only), or `None` when
/// there is nothing to draw.
pub fn line_chart(title: &str, xs: &[f64], ys: &[f64]) -> Option<String> {
    let pts: Vec<(f64, f64)> = xs
        .iter()
        .zip(ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (*x, *y))
        .collect();
    if pts.is_empty() {
        return None;
    }
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        let pad = if y0 == 0.0 { 1.0 } else { 0.5 * y0.abs() };
        y0 -= pad;
        y1 += pad;
    }
    let sx = |x: f64| PAD_L + (x - x0) / (x1 - x0) * (W - PAD_L - PAD_R);
    let sy = |y: f64| H - PAD_B - (y - y0) / (y1 - y0) * (H - PAD_B - PAD_T);
    let mut path = String::new();
    for (i, &(x, y)) in pts.iter().enumerate() {
        let _ = write!(
            path,
            "{}{:.1},{:.1}",
            if i == 0 { "" } else { " " },
            sx(x),
            sy(y)
        );
    }
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" \
         font-family=\"sans-serif\" font-size=\"10\">"
    );
    let _ = write!(
        s,
        "<text x=\"{PAD_L}\" y=\"12\" font-weight=\"bold\">{}</text>\
         <rect x=\"{PAD_L}\" y=\"{PAD_T}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#bbb\"/>\
         <text x=\"{}\" y=\"{}\" text-anchor=\"end\">{}</text>\
         <text x=\"{}\" y=\"{}\" text-anchor=\"end\">{}</text>\
         <text x=\"{PAD_L}\" y=\"{}\">{}</text>\
         <text x=\"{}\" y=\"{}\" text-anchor=\"end\">t = {}</text>\
         <polyline fill=\"none\" stroke=\"#16a\" stroke-width=\"1.5\" points=\"{path}\"/>",
        super::http::esc(title),
        W - PAD_L - PAD_R,
        H - PAD_B - PAD_T,
        PAD_L - 3.0,
        PAD_T + 8.0,
        fmt_tick(y1),
        PAD_L - 3.0,
        H - PAD_B,
        fmt_tick(y0),
        H - 6.0,
        fmt_tick(x0),
        W - PAD_R,
        H - 6.0,
        fmt_tick(x1),
    );
    if pts.len() == 1 {
        let _ = write!(
            s,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"#16a\"/>",
            sx(pts[0].0),
            sy(pts[0].1)
        );
    }
    s.push_str("</svg>");
    Some(s)
}

/// Charts of every numeric diagnostic of a job's frames against `t`
/// (except the bookkeeping `t` and `step`).
pub fn diagnostics_charts(rows: &[FrameRow]) -> String {
    let parsed: Vec<serde_json::Map<String, serde_json::Value>> = rows
        .iter()
        .filter_map(|r| serde_json::from_str(&r.diagnostics).ok())
        .collect();
    let ts: Vec<f64> = rows.iter().map(|r| r.t).collect();
    let mut keys: Vec<String> = Vec::new();
    for row in &parsed {
        for (k, v) in row {
            if v.is_number() && k != "t" && k != "step" && !keys.contains(k) {
                keys.push(k.clone());
            }
        }
    }
    let mut out = String::new();
    for key in keys {
        let ys: Vec<f64> = parsed
            .iter()
            .map(|r| r.get(&key).and_then(|v| v.as_f64()).unwrap_or(f64::NAN))
            .collect();
        if let Some(svg) = line_chart(&key, &ts, &ys) {
            out.push_str(&svg);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_one_numeric_diagnostic_each_and_skip_the_rest() {
        let rows: Vec<FrameRow> = (0..3)
            .map(|i| FrameRow {
                index: i,
                t: i as f64 * 0.5,
                diagnostics: format!(
                    "{{\"t\":{},\"step\":{i},\"error_l2\":{},\"note\":\"x\",\"nan\":null}}",
                    i as f64 * 0.5,
                    1e-6 * (i + 1) as f64
                ),
            })
            .collect();
        let html = diagnostics_charts(&rows);
        assert_eq!(html.matches("<svg").count(), 1, "{html}");
        assert!(html.contains(">error_l2</text>"));
        assert_eq!(html.matches("<polyline").count(), 1);
        // Three points on the line.
        let points = html
            .split("points=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        assert_eq!(points.split(' ').count(), 3);
        assert!(line_chart("empty", &[], &[]).is_none());
        assert!(line_chart("nan", &[0.0], &[f64::NAN]).is_none());
    }
}
