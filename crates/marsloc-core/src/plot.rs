//! Charts as PNG: scatter plots (predicted against true distance), line
//! charts (loss curves), box plots (validation loss per hyperparameter
//! value), empirical CDFs (localization error per method) and score-map
//! heatmaps (thesis figures 4.8 and 4.9).
//!
//! They share one look (white background, the embedded font, a legend where
//! there is more than one series) and are drawn with `plotters` into a
//! buffer that is written atomically, so a chart is never half a file.

use crate::canvas::Canvas;
use crate::error::{Error, Result};
use crate::localize::Fix;
use crate::matching::ScoreMap;
use crate::render::{FONT_FAMILY, RgbImage, ensure_font};
use plotters::prelude::*;
use std::path::Path;

/// Colours of successive series (Tableau 10).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Titles and size shared by every chart.
#[derive(Debug, Clone)]
pub struct ChartStyle {
    /// Title above the plot.
    pub title: String,
    /// Label of the horizontal axis.
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Picture size in pixels.
    pub size_px: (u32, u32),
}

impl ChartStyle {
    /// A 900 x 650 chart with these titles.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            size_px: (900, 650),
        }
    }
}

/// One named series of points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// The points.
    pub points: Vec<(f64, f64)>,
}

fn err(e: impl std::fmt::Display) -> Error {
    Error::invalid(format!("drawing a chart failed: {e}"))
}

fn range_of(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.04 * (hi - lo);
    (lo - pad, hi + pad)
}

fn draw(
    style: &ChartStyle,
    f: impl FnOnce(DrawingArea<Canvas, plotters::coord::Shift>) -> Result<()>,
) -> Result<RgbImage> {
    ensure_font();
    let (w, h) = style.size_px;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = Canvas::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        f(root.clone())?;
        root.present().map_err(err)?;
    }
    Ok(RgbImage {
        width: w as usize,
        height: h as usize,
        pixels: buf,
    })
}

type Chart<'a, 'b> = ChartContext<
    'a,
    Canvas<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// Length of the tick marks, pixels: long enough to read as a mark, where
/// plotters' default reads as a dot after the label ("1.0.").
const TICK_PX: u32 = 6;

/// A tick label: at most four decimals, without trailing zeros or a
/// trailing point ("2", "0.35", "-12.5"), as a reader writes the number;
/// values too small for four decimals in scientific form ("2e-5").
fn tick(v: &f64) -> String {
    if *v != 0.0 && v.abs() < 5e-5 {
        return format!("{v:e}");
    }
    let text = format!("{v:.4}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    match text {
        "-0" | "" => "0".to_string(),
        t => t.to_string(),
    }
}

/// The titled, labelled axes every x-y chart shares.
fn frame<'a, 'b>(
    root: &'a DrawingArea<Canvas<'b>, plotters::coord::Shift>,
    style: &ChartStyle,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, 'b>> {
    let mut chart = ChartBuilder::on(root)
        .caption(&style.title, (FONT_FAMILY, 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(x, y)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(&style.x_label)
        .y_desc(&style.y_label)
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .label_style((FONT_FAMILY, 14))
        .set_all_tick_mark_size(TICK_PX)
        .draw()
        .map_err(err)?;
    Ok(chart)
}

/// The legend box of a chart's labelled series.
fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> Result<()> {
    chart
        .configure_series_labels()
        .label_font((FONT_FAMILY, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// Points as dots, with the line y = x when `diagonal` (thesis figure 4.2a).
pub fn scatter(style: &ChartStyle, series: &[Series], diagonal: bool) -> Result<RgbImage> {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1) = range_of(all().map(|p| p.0));
    let (mut y0, mut y1) = range_of(all().map(|p| p.1));
    if diagonal {
        let (lo, hi) = (x0.min(y0), x1.max(y1));
        (x0, x1, y0, y1) = (lo, hi, lo, hi);
    }
    draw(style, |root| {
        let mut chart = frame(&root, style, x0..x1, y0..y1)?;
        if diagonal {
            chart
                .draw_series(LineSeries::new(
                    [(x0, x0), (x1, x1)],
                    BLACK.mix(0.6).stroke_width(1),
                ))
                .map_err(err)?;
        }
        for (i, s) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(
                    s.points
                        .iter()
                        .map(|&p| Circle::new(p, 2, c.mix(0.5).filled())),
                )
                .map_err(err)?
                .label(&s.name)
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
        if series.len() > 1 {
            legend(&mut chart)?;
        }
        Ok(())
    })
}

/// Series as lines (loss curves, thesis figure 4.2b; CDFs).
pub fn lines(style: &ChartStyle, series: &[Series]) -> Result<RgbImage> {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = range_of(all().map(|p| p.0));
    let (y0, y1) = range_of(all().map(|p| p.1));
    draw(style, |root| {
        let mut chart = frame(&root, style, x0..x1, y0..y1)?;
        for (i, s) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                .map_err(err)?
                .label(&s.name)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2)));
            if s.points.len() < 60 {
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, 3, c.filled())))
                    .map_err(err)?;
            }
        }
        legend(&mut chart)?;
        Ok(())
    })
}

/// Quartiles and whiskers of one group: (min, q1, median, q3, max).
pub fn five_numbers(values: &[f64]) -> Option<(f64, f64, f64, f64, f64)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| {
        let t = p * (v.len() - 1) as f64;
        let (i, f) = (t.floor() as usize, t.fract());
        v[i] + f * (v[(i + 1).min(v.len() - 1)] - v[i])
    };
    Some((v[0], q(0.25), q(0.5), q(0.75), v[v.len() - 1]))
}

/// One box per group (thesis figure 4.5): box from the first to the third
/// quartile, a line at the median, whiskers to the extremes, every value as
/// a dot.
pub fn boxplot(style: &ChartStyle, groups: &[(String, Vec<f64>)]) -> Result<RgbImage> {
    let (y0, y1) = range_of(groups.iter().flat_map(|g| g.1.iter().copied()));
    let n = groups.len().max(1);
    draw(style, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(&style.title, (FONT_FAMILY, 22))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(72)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), y0..y1)
            .map_err(err)?;
        let names: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
        chart
            .configure_mesh()
            .x_desc(&style.x_label)
            .y_desc(&style.y_label)
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&tick)
            .disable_x_mesh()
            .label_style((FONT_FAMILY, 14))
            .set_all_tick_mark_size(TICK_PX)
            .draw()
            .map_err(err)?;
        for (i, (_, values)) in groups.iter().enumerate() {
            let Some((lo, q1, med, q3, hi)) = five_numbers(values) else {
                continue;
            };
            let c = PALETTE[i % PALETTE.len()];
            let x = i as f64;
            let hw = 0.25;
            chart
                .draw_series([Rectangle::new(
                    [(x - hw, q1), (x + hw, q3)],
                    c.mix(0.35).filled(),
                )])
                .map_err(err)?;
            chart
                .draw_series([Rectangle::new(
                    [(x - hw, q1), (x + hw, q3)],
                    c.stroke_width(2),
                )])
                .map_err(err)?;
            for seg in [
                vec![(x - hw, med), (x + hw, med)],
                vec![(x, q3), (x, hi)],
                vec![(x, q1), (x, lo)],
                vec![(x - hw / 2.0, hi), (x + hw / 2.0, hi)],
                vec![(x - hw / 2.0, lo), (x + hw / 2.0, lo)],
            ] {
                chart
                    .draw_series(LineSeries::new(seg, BLACK.stroke_width(2)))
                    .map_err(err)?;
            }
            chart
                .draw_series(
                    values
                        .iter()
                        .map(|&v| Circle::new((x, v), 3, BLACK.mix(0.6).filled())),
                )
                .map_err(err)?;
        }
        Ok(())
    })
}

/// The empirical CDF of each series' values as (value, fraction) steps.
pub fn cdf_points(values: &[f64]) -> Vec<(f64, f64)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    let mut out = Vec::with_capacity(2 * v.len() + 1);
    let mut prev = 0.0;
    for (i, &x) in v.iter().enumerate() {
        out.push((x, prev));
        prev = (i + 1) as f64 / n;
        out.push((x, prev));
    }
    out
}

/// Writes a chart as PNG (atomically).
pub fn save(image: &RgbImage, path: impl AsRef<Path>) -> Result<()> {
    image.save_png(path)
}

/// A mark on a heatmap: a label and a world position.
#[derive(Debug, Clone)]
pub struct Mark {
    /// Legend text.
    pub label: String,
    /// World position.
    pub at: (f64, f64),
    /// RGB colour.
    pub color: [u8; 3],
}

/// The score map as a heatmap (thesis figures 4.8 and 4.9): axes in metres
/// east and north of the prior, marks drawn as circles with a legend.
pub fn render_heatmap(map: &ScoreMap, marks: &[Mark], title: &str) -> Result<RgbImage> {
    ensure_font();
    let (w, h) = (820u32, 760u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let finite: Vec<f32> = map
        .scores
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let lo = finite.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let half = map.size as f64 * map.step_m / 2.0;
    {
        let root = Canvas::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, bar) = root.split_horizontally(w - 110);
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, (FONT_FAMILY, 20))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(-half..half, -half..half)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("east of prior (m)")
            .y_desc("north of prior (m)")
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style((FONT_FAMILY, 13))
            .set_all_tick_mark_size(TICK_PX)
            .draw()
            .map_err(err)?;
        let step = map.step_m;
        chart
            .draw_series(map.scores.iter().enumerate().map(|(k, &s)| {
                let (i, j) = (k % map.size, k / map.size);
                let (x, y) = map.position(i, j);
                let (x, y) = (x - map.prior.0, y - map.prior.1);
                let t = if s.is_finite() {
                    f64::from((s - lo) / span)
                } else {
                    0.0
                };
                let c = colorous::VIRIDIS.eval_continuous(t.clamp(0.0, 1.0));
                Rectangle::new(
                    [
                        (x - step / 2.0, y - step / 2.0),
                        (x + step / 2.0, y + step / 2.0),
                    ],
                    RGBColor(c.r, c.g, c.b).filled(),
                )
            }))
            .map_err(err)?;
        for m in marks {
            let c = RGBColor(m.color[0], m.color[1], m.color[2]);
            let p = (m.at.0 - map.prior.0, m.at.1 - map.prior.1);
            chart
                .draw_series([Circle::new(p, 9, c.stroke_width(3))])
                .map_err(err)?
                .label(&m.label)
                .legend(move |(x, y)| Circle::new((x + 6, y), 6, c.stroke_width(3)));
        }
        if !marks.is_empty() {
            chart
                .configure_series_labels()
                .label_font((FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(err)?;
        }
        // Colour bar.
        let bar = bar.margin(60, 60, 10, 40);
        let (bw, bh) = bar.dim_in_pixel();
        for y in 0..bh {
            let t = 1.0 - y as f64 / bh.max(1) as f64;
            let c = colorous::VIRIDIS.eval_continuous(t);
            bar.draw(&Rectangle::new(
                [(0, y as i32), (24, y as i32 + 1)],
                RGBColor(c.r, c.g, c.b).filled(),
            ))
            .map_err(err)?;
        }
        let style = (FONT_FAMILY, 13).into_font().color(&BLACK);
        for (t, v) in [(0.0, hi), (1.0, lo)] {
            bar.draw(&Text::new(
                format!("{v:.3}"),
                (28, (t * (bh as f64 - 12.0)) as i32),
                style.clone(),
            ))
            .map_err(err)?;
        }
        bar.draw(&Text::new("score", (0, bh as i32 + 6), style))
            .map_err(err)?;
        let _ = bw;
        root.present().map_err(err)?;
    }
    Ok(RgbImage {
        width: w as usize,
        height: h as usize,
        pixels: buf,
    })
}

/// The heatmap of a fix: the found position (red), the true one when known
/// (white) and the prior (orange) marked on the score map.
pub fn fix_heatmap(
    map: &ScoreMap,
    fix: &Fix,
    truth: Option<(f64, f64)>,
    title: &str,
) -> Result<RgbImage> {
    let mut marks = vec![Mark {
        label: format!("found ({})", fix.method),
        at: (fix.x, fix.y),
        color: [230, 30, 30],
    }];
    if let Some(t) = truth {
        marks.push(Mark {
            label: "true".into(),
            at: t,
            color: [255, 255, 255],
        });
    }
    marks.push(Mark {
        label: "prior".into(),
        at: map.prior,
        color: [255, 160, 0],
    });
    render_heatmap(map, &marks, title)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_read_as_numbers() {
        let cases = [
            (2.0, "2"),
            (60.0, "60"),
            (0.35, "0.35"),
            (0.1 + 0.2, "0.3"),
            (-12.5, "-12.5"),
            (-0.00001, "-1e-5"),
            (2e-5, "2e-5"),
            (-0.0, "0"),
            (0.0, "0"),
            (1e-4, "0.0001"),
        ];
        for (v, want) in cases {
            assert_eq!(tick(&v), want, "{v}");
        }
    }

    #[test]
    fn quartiles_and_cdf() {
        let (lo, q1, med, q3, hi) = five_numbers(&[4.0, 1.0, 3.0, 2.0, 5.0, f64::NAN]).unwrap();
        assert_eq!((lo, q1, med, q3, hi), (1.0, 2.0, 3.0, 4.0, 5.0));
        assert!(five_numbers(&[]).is_none());
        let c = cdf_points(&[2.0, 1.0]);
        assert_eq!(c, vec![(1.0, 0.0), (1.0, 0.5), (2.0, 0.5), (2.0, 1.0)]);
    }

    #[test]
    fn charts_draw_into_pictures() {
        let s = Series {
            name: "a".into(),
            points: (0..50).map(|i| (i as f64, (i as f64).sqrt())).collect(),
        };
        let style = ChartStyle::new("t", "x", "y");
        for img in [
            scatter(&style, std::slice::from_ref(&s), true).unwrap(),
            lines(&style, &[s.clone(), s.clone()]).unwrap(),
            boxplot(
                &style,
                &[("p".into(), vec![1.0, 2.0, 3.0]), ("q".into(), vec![2.0])],
            )
            .unwrap(),
        ] {
            assert_eq!((img.width, img.height), (900, 650));
            // Something other than background was drawn.
            assert!(img.pixels.iter().any(|&p| p < 128));
        }
    }
}
