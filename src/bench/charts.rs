//! Charts of the benchmark results, as SVG and PNG (plotters, with an
//! embedded font so that nothing depends on the machine's fonts).
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{AccuracyRow, BenchError, Class, OrderFit, StabilityRow};

const SIZE: (u32, u32) = (720, 480);
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is static data shipped with the binary: registration cannot fail.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

fn err(path: &Path, e: impl std::fmt::Display) -> BenchError {
    BenchError::Chart {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// A chart drawable on any backend.
trait Chart {
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Draws `chart` into `<stem>.svg` and `<stem>.png` under `dir`.
fn both(dir: &Path, stem: &str, chart: &impl Chart) -> Result<(), BenchError> {
    register_font();
    let svg = dir.join(format!("{stem}.svg"));
    {
        let area = SVGBackend::new(&svg, SIZE).into_drawing_area();
        chart.draw(&area).map_err(|e| err(&svg, e))?;
        area.present().map_err(|e| err(&svg, e))?;
    }
    let png = dir.join(format!("{stem}.png"));
    let area = BitMapBackend::new(&png, SIZE).into_drawing_area();
    chart.draw(&area).map_err(|e| err(&png, e))?;
    area.present().map_err(|e| err(&png, e))?;
    Ok(())
}

fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (1e-3, 1.0);
    }
    if hi <= lo {
        hi = lo * 10.0;
    }
    (lo / 1.5, hi * 1.5)
}

/// Points that no other point beats in both wall time and error.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    (0..points.len())
        .filter(|&i| {
            let (wi, ei) = points[i];
            ei.is_finite()
                && !points
                    .iter()
                    .any(|&(w, e)| e.is_finite() && w <= wi && e <= ei && (w < wi || e < ei))
        })
        .collect()
}

/// The line of one method: where several runs share a swept value (e.g.
/// random placements at one h), the mean of their errors and of `x`, one
/// point per value in sweep order; the runs themselves are drawn as dots.
fn means_per_value(
    rows: &[&AccuracyRow],
    method: &str,
    x: impl Fn(&AccuracyRow) -> f64,
) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64, f64, usize)> = Vec::new();
    for r in rows
        .iter()
        .filter(|r| r.method == method && r.error.is_finite() && r.error > 0.0)
    {
        match out.last_mut() {
            Some(last) if last.0 == r.h => {
                last.1 += x(r);
                last.2 += r.error;
                last.3 += 1;
            }
            _ => out.push((r.h, x(r), r.error, 1)),
        }
    }
    out.into_iter()
        .map(|(_, x, e, n)| (x / n as f64, e / n as f64))
        .collect()
}

/// Per case: error against wall time (Pareto front marked) and error
/// against the swept variable with the fitted order in the legend.
pub fn accuracy_charts(
    dir: &Path,
    rows: &[AccuracyRow],
    fits: &[OrderFit],
) -> Result<(), BenchError> {
    let mut cases: BTreeMap<&str, Vec<&AccuracyRow>> = BTreeMap::new();
    for r in rows {
        cases.entry(r.case.as_str()).or_default().push(r);
    }
    for (case, rows) in cases {
        let mut methods: Vec<&str> = Vec::new();
        for r in &rows {
            if !methods.contains(&r.method.as_str()) {
                methods.push(&r.method);
            }
        }
        let variable = rows[0].variable.clone();
        let error_kind = rows[0].error_kind.clone();
        let points: Vec<(f64, f64)> = rows.iter().map(|r| (r.wall_s, r.error)).collect();
        let front = pareto_front(&points);
        struct Speed<'a> {
            case: &'a str,
            rows: &'a [&'a AccuracyRow],
            methods: &'a [&'a str],
            front: &'a [usize],
            error_kind: &'a str,
        }
        impl Chart for Speed<'_> {
            fn draw<DB: DrawingBackend>(
                &self,
                area: &DrawingArea<DB, Shift>,
            ) -> Result<(), String> {
                let Speed {
                    case,
                    rows,
                    methods,
                    front,
                    error_kind,
                } = *self;
                area.fill(&WHITE).map_err(|e| e.to_string())?;
                let (x0, x1) = log_range(rows.iter().map(|r| r.wall_s));
                let (y0, y1) = log_range(rows.iter().map(|r| r.error));
                let mut chart = ChartBuilder::on(area)
                    .caption(
                        format!("{case}: error against wall time"),
                        ("sans-serif", 20),
                    )
                    .margin(12)
                    .x_label_area_size(40)
                    .y_label_area_size(70)
                    .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
                    .map_err(|e| e.to_string())?;
                chart
                    .configure_mesh()
                    .x_desc("wall time (s)")
                    .y_desc(error_kind)
                    .x_labels(6)
                    .y_labels(8)
                    .x_label_formatter(&|v| format!("{v:.0e}"))
                    .y_label_formatter(&|v| format!("{v:.0e}"))
                    .draw()
                    .map_err(|e| e.to_string())?;
                for (k, m) in methods.iter().enumerate() {
                    let color = PALETTE[k % PALETTE.len()];
                    // In sweep order (coarse to fine), so the line follows the refinement.
                    let pts: Vec<(f64, f64)> = rows
                        .iter()
                        .filter(|r| r.method == *m && r.error.is_finite() && r.error > 0.0)
                        .map(|r| (r.wall_s, r.error))
                        .collect();
                    let line = means_per_value(rows, m, |r| r.wall_s);
                    chart
                        .draw_series(LineSeries::new(line, color.stroke_width(2)))
                        .map_err(|e| e.to_string())?
                        .label(m.to_string())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                        });
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                        .map_err(|e| e.to_string())?;
                }
                chart
                    .draw_series(front.iter().filter(|&&i| rows[i].error > 0.0).map(|&i| {
                        Circle::new((rows[i].wall_s, rows[i].error), 8, BLACK.stroke_width(2))
                    }))
                    .map_err(|e| e.to_string())?
                    .label("Pareto front")
                    .legend(|(x, y)| Circle::new((x + 10, y), 6, BLACK.stroke_width(2)));
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()
                    .map_err(|e| e.to_string())?;
                Ok(())
            }
        }
        let speed = Speed {
            case,
            rows: &rows,
            methods: &methods,
            front: &front,
            error_kind: &error_kind,
        };
        both(dir, &format!("{case}_error_vs_wall"), &speed)?;

        struct Order<'a> {
            case: &'a str,
            rows: &'a [&'a AccuracyRow],
            methods: &'a [&'a str],
            fits: &'a [OrderFit],
            variable: &'a str,
            error_kind: &'a str,
        }
        impl Chart for Order<'_> {
            fn draw<DB: DrawingBackend>(
                &self,
                area: &DrawingArea<DB, Shift>,
            ) -> Result<(), String> {
                let Order {
                    case,
                    rows,
                    methods,
                    fits,
                    variable,
                    error_kind,
                } = *self;
                area.fill(&WHITE).map_err(|e| e.to_string())?;
                let (x0, x1) = log_range(rows.iter().map(|r| r.h));
                let (y0, y1) = log_range(rows.iter().map(|r| r.error));
                let mut chart = ChartBuilder::on(area)
                    .caption(format!("{case}: convergence"), ("sans-serif", 20))
                    .margin(12)
                    .x_label_area_size(40)
                    .y_label_area_size(70)
                    .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
                    .map_err(|e| e.to_string())?;
                chart
                    .configure_mesh()
                    .x_desc(variable)
                    .y_desc(error_kind)
                    .x_labels(6)
                    .y_labels(8)
                    .x_label_formatter(&|v| format!("{v:.0e}"))
                    .y_label_formatter(&|v| format!("{v:.0e}"))
                    .draw()
                    .map_err(|e| e.to_string())?;
                for (k, m) in methods.iter().enumerate() {
                    let color = PALETTE[k % PALETTE.len()];
                    let order = fits
                        .iter()
                        .find(|f| f.case == case && f.method == *m)
                        .map_or(f64::NAN, |f| f.order);
                    let mut pts: Vec<(f64, f64)> = rows
                        .iter()
                        .filter(|r| r.method == *m && r.error.is_finite() && r.error > 0.0)
                        .map(|r| (r.h, r.error))
                        .collect();
                    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                    let line = means_per_value(rows, m, |r| r.h);
                    chart
                        .draw_series(LineSeries::new(line, color.stroke_width(2)))
                        .map_err(|e| e.to_string())?
                        .label(format!("{m} (order {order:.2})"))
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                        });
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                        .map_err(|e| e.to_string())?;
                }
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::LowerRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()
                    .map_err(|e| e.to_string())?;
                Ok(())
            }
        }
        let order = Order {
            case,
            rows: &rows,
            methods: &methods,
            fits,
            variable: &variable,
            error_kind: &error_kind,
        };
        both(dir, &format!("{case}_convergence"), &order)?;
    }
    Ok(())
}

fn class_color(c: Class) -> RGBColor {
    match c {
        Class::Stable => RGBColor(44, 160, 44),
        Class::Inaccurate => RGBColor(255, 165, 0),
        Class::Failed => RGBColor(214, 39, 40),
    }
}

/// One map per solver and method: knob against resolution, coloured by class.
pub fn stability_charts(dir: &Path, rows: &[StabilityRow]) -> Result<(), BenchError> {
    let mut groups: BTreeMap<(String, String), Vec<&StabilityRow>> = BTreeMap::new();
    for r in rows {
        groups
            .entry((r.solver.clone(), r.method.clone()))
            .or_default()
            .push(r);
    }
    for ((solver, method), rows) in groups {
        let knob = rows[0].knob.clone();
        struct Map<'a> {
            solver: &'a str,
            method: &'a str,
            knob: &'a str,
            rows: &'a [&'a StabilityRow],
        }
        impl Chart for Map<'_> {
            fn draw<DB: DrawingBackend>(
                &self,
                area: &DrawingArea<DB, Shift>,
            ) -> Result<(), String> {
                let Map {
                    solver,
                    method,
                    knob,
                    rows,
                } = *self;
                area.fill(&WHITE).map_err(|e| e.to_string())?;
                let (x0, x1) = log_range(rows.iter().map(|r| r.value));
                let (y0, y1) = log_range(rows.iter().map(|r| r.h));
                let mut chart = ChartBuilder::on(area)
                    .caption(format!("{solver} {method}: stability"), ("sans-serif", 20))
                    .margin(12)
                    .x_label_area_size(40)
                    .y_label_area_size(70)
                    .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
                    .map_err(|e| e.to_string())?;
                chart
                    .configure_mesh()
                    .x_desc(knob)
                    .y_desc("h")
                    .x_labels(6)
                    .y_labels(6)
                    .x_label_formatter(&|v| format!("{v:.1e}"))
                    .y_label_formatter(&|v| format!("{v:.1e}"))
                    .draw()
                    .map_err(|e| e.to_string())?;
                for class in [Class::Stable, Class::Inaccurate, Class::Failed] {
                    let color = class_color(class);
                    chart
                        .draw_series(rows.iter().filter(|r| r.class == class).map(|r| {
                            Rectangle::new(
                                [(r.value / 1.08, r.h / 1.08), (r.value * 1.08, r.h * 1.08)],
                                color.filled(),
                            )
                        }))
                        .map_err(|e| e.to_string())?
                        .label(class.as_str())
                        .legend(move |(x, y)| {
                            Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled())
                        });
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()
                    .map_err(|e| e.to_string())?;
                Ok(())
            }
        }
        let map = Map {
            solver: &solver,
            method: &method,
            knob: &knob,
            rows: &rows,
        };
        both(dir, &format!("stability_{solver}_{method}"), &map)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pareto_front_keeps_only_unbeaten_points() {
        let pts = [
            (1.0, 1e-3),
            (2.0, 1e-4),
            (3.0, 1e-3),
            (0.5, f64::NAN),
            (4.0, 1e-5),
        ];
        assert_eq!(pareto_front(&pts), vec![0, 1, 4]);
    }
}
