//! Figures as SVG and PNG (plotters): IQM learning curves with bootstrap CI bands, and aggregate interval
//! plots in the manner of the paper's Figures 3 and 4. With a reference (`--reference`), each curve figure
//! draws the published all-task score of each method it shows as a dashed line, and the aggregate figure
//! marks each (method, domain/setting) interval with the published score as a diamond; a normalised report
//! gets the reference already divided by its oracle (`Reference::normalised_by`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::reference::{OVERALL, Reference};
use super::stats::{self, Bootstrap};
use super::{GroupResult, ReportError, SummaryRow, methods};

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Registers a TrueType font as "sans-serif" once: `$FBM_FONT`, else a system DejaVu or Liberation font.
fn ensure_font() -> Result<(), ReportError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let from_env = std::env::var("FBM_FONT").ok();
        let path = from_env.iter().map(String::as_str).chain(FONT_CANDIDATES.iter().copied()).find(|p| Path::new(p).is_file()).ok_or_else(|| {
            "no TrueType font for the figures: install Debian's fonts-dejavu-core or set FBM_FONT to a .ttf file".to_string()
        })?;
        let bytes: &'static [u8] = Box::leak(std::fs::read(path).map_err(|e| format!("{path}: {e}"))?.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| format!("{path}: not a usable TrueType font"))
    })
    .clone()
    .map_err(ReportError::Plot)
}

fn palette(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    C[i % C.len()]
}

/// One method's curve: (step, IQM, CI low, CI high).
type Curve = Vec<(f64, f64, f64, f64)>;

/// IQM over runs × (domain, setting, task) columns at every step common to `groups`, with CIs.
fn iqm_curve(groups: &[&GroupResult], b: Bootstrap) -> Curve {
    let mut steps: Option<BTreeSet<u64>> = None;
    for g in groups {
        let s: BTreeSet<u64> = g.per_step.keys().copied().collect();
        steps = Some(match steps {
            None => s,
            Some(c) => c.intersection(&s).copied().collect(),
        });
    }
    steps
        .unwrap_or_default()
        .into_iter()
        .map(|step| {
            let cols: Vec<Vec<f64>> = groups
                .iter()
                .flat_map(|g| g.per_step[&step].values().cloned())
                .collect();
            let i = stats::iqm_ci(&cols, b);
            (step as f64, i.point, i.low, i.high)
        })
        .collect()
}

fn plot_err<E: std::fmt::Debug>(e: E) -> ReportError {
    ReportError::Plot(format!("drawing failed: {e:?}"))
}

/// A published score drawn across a curve figure: its label, its value and the method it belongs to (drawn in
/// that method's colour).
type Line = (String, f64, String);

fn draw_curves<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    curves: &[(String, Curve)],
    lines: &[Line],
) -> Result<(), ReportError> {
    root.fill(&WHITE).map_err(plot_err)?;
    let pts = curves.iter().flat_map(|(_, c)| c.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, _, lo, hi) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(lo);
        y1 = y1.max(hi);
    }
    if !x0.is_finite() {
        return Ok(());
    }
    for (_, y, _) in lines {
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.08).max(1e-3);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (y0 - pad).min(0.0)..y1 + pad)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("training step")
        .x_label_formatter(&|x| {
            if x.abs() >= 1000.0 {
                format!("{}k", (x / 1000.0).round())
            } else {
                format!("{x:.0}")
            }
        })
        .y_desc(y_desc)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(plot_err)?;
    for (i, (name, c)) in curves.iter().enumerate() {
        let color = palette(i);
        let mut band: Vec<(f64, f64)> = c.iter().map(|p| (p.0, p.3)).collect();
        band.extend(c.iter().rev().map(|p| (p.0, p.2)));
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                color.mix(0.25).filled(),
            )))
            .map_err(plot_err)?;
        chart
            .draw_series(LineSeries::new(
                c.iter().map(|p| (p.0, p.1)),
                color.stroke_width(3),
            ))
            .map_err(plot_err)?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
        chart
            .draw_series(c.iter().map(|p| Circle::new((p.0, p.1), 3, color.filled())))
            .map_err(plot_err)?;
    }
    for (name, y, method) in lines {
        // the colour of the method's first curve (named `method`, or `method / setting`)
        let own = curves.iter().position(|(c, _)| {
            c == method
                || c.strip_prefix(method.as_str())
                    .is_some_and(|r| r.starts_with(" / "))
        });
        let style = ShapeStyle {
            color: own.map_or(BLACK, palette).mix(1.0),
            filled: false,
            stroke_width: 2,
        };
        chart
            .draw_series(DashedLineSeries::new([(x0, *y), (x1, *y)], 10, 6, style))
            .map_err(plot_err)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(("sans-serif", 16))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)
}

/// A published score marked on the aggregate figure: its method, its group (`domain/setting`) and value.
type Mark = (String, String, f64);

fn draw_intervals<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    x_desc: &str,
    rows: &[SummaryRow],
    methods: &[String],
    marks: &[Mark],
) -> Result<(), ReportError> {
    root.fill(&WHITE).map_err(plot_err)?;
    let mut groups: Vec<String> = rows
        .iter()
        .map(|r| r.group.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .filter(|g| g != "all")
        .collect();
    groups.insert(0, "all".into());
    let lo = rows
        .iter()
        .map(|r| r.ci_low)
        .fold(f64::INFINITY, f64::min)
        .min(0.0);
    let hi = rows
        .iter()
        .map(|r| r.ci_high)
        .chain(marks.iter().map(|m| m.2))
        .fold(f64::NEG_INFINITY, f64::max);
    let span = (hi - lo).max(1e-6);
    let n = groups.len() as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption("IQM with 95% stratified bootstrap CIs", ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(170)
        .build_cartesian_2d(lo..hi + 0.4 * span, -0.5..n - 0.5)
        .map_err(plot_err)?;
    let labels = groups.clone();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(groups.len())
        .y_label_formatter(&|y| {
            let i = y.round();
            // "all" on top: row i of the plot is group n - 1 - i
            if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
                labels[labels.len() - 1 - i as usize].clone()
            } else {
                String::new()
            }
        })
        .light_line_style(WHITE)
        .x_desc(x_desc)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .draw()
        .map_err(plot_err)?;
    let k = methods.len().max(1) as f64;
    // the height of method `mi`'s row in group `gi` ("all" on top)
    let row_y = |gi: usize, mi: usize| (n - 1.0 - gi as f64) + 0.35 - 0.7 * (mi as f64 + 0.5) / k;
    for (mi, m) in methods.iter().enumerate() {
        let color = palette(mi);
        let offset = |gi: usize| row_y(gi, mi);
        let mine: Vec<(usize, &SummaryRow)> = rows
            .iter()
            .filter(|r| &r.method == m)
            .filter_map(|r| groups.iter().position(|g| *g == r.group).map(|gi| (gi, r)))
            .collect();
        chart
            .draw_series(mine.iter().map(|(gi, r)| {
                let y = offset(*gi);
                let h = 0.25 / k;
                Rectangle::new(
                    [
                        (r.ci_low, y - h),
                        (r.ci_high.max(r.ci_low + span * 0.002), y + h),
                    ],
                    color.mix(0.75).filled(),
                )
            }))
            .map_err(plot_err)?
            .label(m.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], color.filled()));
        chart
            .draw_series(mine.iter().map(|(gi, r)| {
                let y = offset(*gi);
                let h = 0.35 / k;
                PathElement::new(vec![(r.iqm, y - h), (r.iqm, y + h)], BLACK.stroke_width(2))
            }))
            .map_err(plot_err)?;
        // an interval too narrow to see (one seed gives a point) gets a dot in the method's colour
        chart
            .draw_series(
                mine.iter()
                    .filter(|(_, r)| r.ci_high - r.ci_low < 0.01 * span)
                    .map(|(gi, r)| Circle::new((r.iqm, offset(*gi)), 5, color.filled())),
            )
            .map_err(plot_err)?;
    }
    // the published scores: a hollow black diamond on each method's row of its group
    let at: Vec<(f64, f64)> = marks
        .iter()
        .filter_map(|(m, g, x)| {
            let mi = methods.iter().position(|c| c == m)?;
            let gi = groups.iter().position(|c| c == g)?;
            Some((*x, row_y(gi, mi)))
        })
        .collect();
    if !at.is_empty() {
        let diamond = |r: i32| vec![(0, -r), (r, 0), (0, r), (-r, 0), (0, -r)];
        chart
            .draw_series(
                at.into_iter().map(|p| {
                    EmptyElement::at(p) + PathElement::new(diamond(7), BLACK.stroke_width(2))
                }),
            )
            .map_err(plot_err)?
            .label("paper")
            .legend(move |(x, y)| {
                EmptyElement::at((x + 10, y)) + PathElement::new(diamond(6), BLACK.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 16))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)
}

/// The published all-task score of `method` on `domain` in `setting`: the reference's `overall` row, else the
/// mean of its task rows.
fn published(r: &Reference, method: &str, domain: &str, setting: &str) -> Option<f64> {
    if let Some(p) = r.get(method, domain, setting, OVERALL) {
        return Some(p.mean);
    }
    let tasks: Vec<f64> = r
        .cells
        .iter()
        .filter(|((m, d, s, t), _)| m == method && d == domain && s == setting && t != OVERALL)
        .map(|(_, p)| p.mean)
        .collect();
    (!tasks.is_empty()).then(|| tasks.iter().sum::<f64>() / tasks.len() as f64)
}

/// Writes `curves_all`, `curves_<domain>_<setting>`, `curves_<domain>` (a domain with two or more settings:
/// one curve per method and setting) and `aggregate` figures (SVG and PNG) into `dir`. With `reference`,
/// a curve figure of one domain draws, for each method it shows, the published all-task score in each of
/// its settings and in `none` (the paper's true-state MDP, where its oracle sits) as a dashed line, and the
/// aggregate figure a diamond at the published score of each (method, domain/setting) it shows. Returns the
/// files written.
pub fn write_figures(
    dir: &Path,
    results: &[GroupResult],
    summary: &[SummaryRow],
    normalised: bool,
    curve_boot: Bootstrap,
    reference: Option<&Reference>,
) -> Result<Vec<String>, ReportError> {
    ensure_font()?;
    let ms = methods(results);
    let y_desc = if normalised {
        "IQM normalised score"
    } else {
        "IQM return"
    };
    let mut groups: BTreeMap<String, Vec<&GroupResult>> = BTreeMap::new();
    for r in results {
        groups
            .entry(format!("{}_{}", r.domain, r.setting))
            .or_default()
            .push(r);
    }
    // the published lines of one domain's figure: each shown method in each of `settings` and in `none`
    let lines = |domain: &str, shown: &[&GroupResult]| -> Vec<Line> {
        let Some(r) = reference else {
            return Vec::new();
        };
        let mut keys: Vec<(String, String)> = shown
            .iter()
            .flat_map(|g| {
                [
                    (g.method.clone(), g.setting.clone()),
                    (g.method.clone(), "none".into()),
                ]
            })
            .collect();
        keys.sort();
        keys.dedup();
        keys.into_iter()
            .filter_map(|(m, s)| {
                published(r, &m, domain, &s).map(|y| {
                    let v = if normalised {
                        format!("{y:.2}")
                    } else {
                        format!("{y:.0}")
                    };
                    (format!("paper: {m} / {s} ({v})"), y, m)
                })
            })
            .collect()
    };
    let mut figures: Vec<(String, String, Vec<(String, Curve)>, Vec<Line>)> = Vec::new();
    let all: Vec<(String, Curve)> = ms
        .iter()
        .map(|m| {
            (
                m.clone(),
                iqm_curve(
                    &results
                        .iter()
                        .filter(|r| &r.method == m)
                        .collect::<Vec<_>>(),
                    curve_boot,
                ),
            )
        })
        .collect();
    figures.push((
        "curves_all".into(),
        "All domains and settings".into(),
        all,
        Vec::new(),
    ));
    // each (domain, setting, method) group's curve, computed once: the figure of its setting and the
    // figure of its domain both draw it
    let curve_of: BTreeMap<(&str, &str, &str), Curve> = results
        .iter()
        .map(|r| {
            let key = (r.domain.as_str(), r.setting.as_str(), r.method.as_str());
            (key, iqm_curve(&[r], curve_boot))
        })
        .collect();
    for (key, rs) in &groups {
        let (d, s) = (rs[0].domain.as_str(), rs[0].setting.as_str());
        let curves = ms
            .iter()
            .filter_map(|m| Some((m.clone(), curve_of.get(&(d, s, m.as_str()))?.clone())))
            .collect();
        figures.push((
            format!("curves_{key}"),
            format!("{d} / {s}"),
            curves,
            lines(d, rs),
        ));
    }
    let domains: BTreeSet<&str> = results.iter().map(|r| r.domain.as_str()).collect();
    for d in domains {
        let rs: Vec<&GroupResult> = results.iter().filter(|r| r.domain == d).collect();
        let settings: BTreeSet<&str> = rs.iter().map(|r| r.setting.as_str()).collect();
        if settings.len() < 2 {
            continue;
        }
        let curves = ms
            .iter()
            .flat_map(|m| settings.iter().map(move |s| (m, *s)))
            .filter_map(|(m, s)| {
                Some((
                    format!("{m} / {s}"),
                    curve_of.get(&(d, s, m.as_str()))?.clone(),
                ))
            })
            .collect();
        figures.push((
            format!("curves_{d}"),
            format!("{d}: every setting"),
            curves,
            lines(d, &rs),
        ));
    }
    let mut written = Vec::new();
    for (name, title, curves, published) in &figures {
        let svg = dir.join(format!("{name}.svg"));
        draw_curves(
            SVGBackend::new(&svg, (900, 560)).into_drawing_area(),
            title,
            y_desc,
            curves,
            published,
        )?;
        let png = dir.join(format!("{name}.png"));
        draw_curves(
            BitMapBackend::new(&png, (900, 560)).into_drawing_area(),
            title,
            y_desc,
            curves,
            published,
        )?;
        written.push(format!("{name}.svg"));
        written.push(format!("{name}.png"));
    }
    let n_groups = summary
        .iter()
        .map(|r| &r.group)
        .collect::<BTreeSet<_>>()
        .len() as u32;
    let size = (900, 140 + 70 * n_groups.max(1));
    let x_desc = if normalised {
        "normalised score"
    } else {
        "return"
    };
    // the published score beside each (method, domain/setting) interval
    let marks: Vec<Mark> = reference
        .map(|r| {
            summary
                .iter()
                .filter_map(|row| {
                    let (d, st) = row.group.split_once('/')?;
                    let x = published(r, &row.method, d, st)?;
                    Some((row.method.clone(), row.group.clone(), x))
                })
                .collect()
        })
        .unwrap_or_default();
    draw_intervals(
        SVGBackend::new(&dir.join("aggregate.svg"), size).into_drawing_area(),
        x_desc,
        summary,
        &ms,
        &marks,
    )?;
    draw_intervals(
        BitMapBackend::new(&dir.join("aggregate.png"), size).into_drawing_area(),
        x_desc,
        summary,
        &ms,
        &marks,
    )?;
    written.push("aggregate.svg".into());
    written.push("aggregate.png".into());
    Ok(written)
}
