//! The pictures a researcher puts in a paper, and the self-contained HTML page that
//! holds them: figures drawn with `plotters` (0.3, its SVG backend only, so no font
//! library or C code; text is SVG text the browser sets), inlined in one HTML file that
//! needs no network to open.
//!
//! - [`tip_paths_svg`]: tool-tip paths projected on the sagittal and coronal planes over
//!   the scan's slices (air dark, tissue grey), with scale and legend: the source
//!   method's Fig. 6.
//! - [`time_series_svg`]: any quantity over time (or over `d_safe`) with reference lines,
//!   such as clearance with `d_safe` and `d_safe - epsilon`.
//! - [`HtmlReport`]: the page; each figure with its caption, and a table of numbers.
//!
//! The page carries a small script that counts its rendered figures (each with a
//! non-empty box) into its title, so a headless browser can say that all of them drew.

use std::fmt::Write as _;

use neural_field::SdfVolume;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// A figure's colour.
pub use plotters::style::RGBColor as RgbColor;

/// One line of a figure: its legend, colour and points (x, y).
pub struct Series {
    pub label: String,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
    /// Points drawn as dots as well (for few points, such as one per `d_safe`).
    pub markers: bool,
}

/// A horizontal reference line: its legend, value and colour (drawn dashed).
pub struct Reference {
    pub label: String,
    pub y: f64,
    pub color: RGBColor,
}

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("drawing the figure {figure}: {detail}")]
pub struct FigureError {
    pub figure: String,
    pub detail: String,
}

fn failed<E: std::fmt::Debug>(figure: &str) -> impl Fn(E) -> FigureError + '_ {
    move |e| FigureError { figure: figure.to_owned(), detail: format!("{e:?}") }
}

/// The colours the figures use for commanded, corrected and actual, and for the study's
/// guidances: none red, primitive orange, INF green, INF one-row blue.
pub mod colors {
    use plotters::style::RGBColor;
    pub const COMMANDED: RGBColor = RGBColor(60, 120, 255);
    pub const CORRECTED: RGBColor = RGBColor(255, 160, 0);
    pub const ACTUAL: RGBColor = RGBColor(40, 170, 70);
    pub const NONE: RGBColor = RGBColor(230, 40, 40);
    pub const PRIMITIVE: RGBColor = RGBColor(255, 160, 0);
    pub const INF: RGBColor = RGBColor(40, 170, 70);
    pub const INF_ONE_ROW: RGBColor = RGBColor(60, 120, 255);
    pub const D_SAFE: RGBColor = RGBColor(90, 90, 90);
    pub const EPSILON: RGBColor = RGBColor(200, 60, 160);
}

fn range_of(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let span = (hi - lo).max(1e-9);
    (lo - pad * span, hi + pad * span)
}

/// `series` against x, with `references` as dashed horizontal lines, titled and with
/// both axes named (units in the names).
pub fn time_series_svg(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
    references: &[Reference],
) -> Result<String, FigureError> {
    let (x0, x1) = range_of(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)), 0.0);
    let (y0, y1) =
        range_of(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).chain(references.iter().map(|r| r.y)), 0.08);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (820, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(failed(title))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1.max(x0 + 1e-9), y0..y1)
            .map_err(failed(title))?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(failed(title))?;
        for r in references {
            let color = r.color;
            let style = ShapeStyle::from(&color).stroke_width(1);
            chart
                .draw_series(DashedLineSeries::new([(x0, r.y), (x1, r.y)], 6, 4, style))
                .map_err(failed(title))?
                .label(r.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        for s in series {
            let color = s.color;
            // At most about 3000 vertices a line: the figure stays light to open.
            let every = (s.points.len() / 3000).max(1);
            let points: Vec<(f64, f64)> = s.points.iter().step_by(every).copied().collect();
            chart
                .draw_series(LineSeries::new(points.iter().copied(), ShapeStyle::from(&color).stroke_width(2)))
                .map_err(failed(title))?
                .label(s.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            if s.markers {
                chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled()))).map_err(failed(title))?;
            }
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight, title)?;
        root.present().map_err(failed(title))?;
    }
    Ok(svg)
}

/// The legend box every figure uses, at `position`.
fn draw_legend<'a, 'b: 'a>(
    chart: &mut ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    position: SeriesLabelPosition,
    title: &str,
) -> Result<(), FigureError> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()
        .map_err(failed(title))
}

/// A path in the patient frame (metres) with its legend and colour.
pub struct TipPath<'a> {
    pub label: &'a str,
    pub color: RGBColor,
    pub points: &'a [[f64; 3]],
}

/// The tip paths projected on two planes through `at` (patient frame, metres), each over
/// the distance volume's slice there (air dark, tissue grey), millimetres on the axes:
/// sagittal (anterior y to the right, superior z up) and coronal (x to the right, z up),
/// side by side with a shared legend.
pub fn tip_paths_svg(
    title: &str,
    volume: &SdfVolume,
    at: [f64; 3],
    paths: &[TipPath<'_>],
) -> Result<String, FigureError> {
    let bounds = volume.bounds();
    let mm = |v: f64| v * 1e3;
    // The planes' extents: the paths' box with 15 mm around it, within the scan.
    let around = |axis: usize| {
        let (lo, hi) = range_of(paths.iter().flat_map(|p| p.points.iter().map(|q| q[axis])).chain([at[axis]]), 0.0);
        ((lo - 0.015).max(bounds.min[axis]), (hi + 0.015).min(bounds.max[axis]))
    };
    let (x_range, y_range, z_range) = (around(0), around(1), around(2));
    let panel_px = |h: (f64, f64)| ((h.1 - h.0) / (z_range.1 - z_range.0) * 380.0).clamp(160.0, 560.0) as u32;
    let (sagittal_w, coronal_w) = (panel_px(y_range) + 80, panel_px(x_range) + 80);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (sagittal_w + coronal_w, 470)).into_drawing_area();
        root.fill(&WHITE).map_err(failed(title))?;
        let root = root.titled(title, ("sans-serif", 18)).map_err(failed(title))?;
        let (left, right) = root.split_horizontally(sagittal_w);
        // (horizontal axis, its range, the fixed axis and where) per panel.
        for (area, horizontal, h_range, name, h_desc) in [
            (&left, 1usize, y_range, format!("sagittal, x = {:.0} mm", mm(at[0])), "y: anterior (mm)"),
            (&right, 0usize, x_range, format!("coronal, y = {:.0} mm", mm(at[1])), "x: left (mm)"),
        ] {
            let mut chart = ChartBuilder::on(area)
                .caption(name, ("sans-serif", 14))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(50)
                .build_cartesian_2d(mm(h_range.0)..mm(h_range.1), mm(z_range.0)..mm(z_range.1))
                .map_err(failed(title))?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc(h_desc)
                .y_desc("z: superior (mm)")
                .draw()
                .map_err(failed(title))?;
            // The slice: air dark, tissue as grey runs of voxels along each row.
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(mm(h_range.0), mm(z_range.0)), (mm(h_range.1), mm(z_range.1))],
                    RGBColor(25, 25, 30).filled(),
                )))
                .map_err(failed(title))?;
            let runs = tissue_runs(volume, at, horizontal, h_range, z_range);
            chart
                .draw_series(runs.into_iter().map(|[a, b, z0, z1]| {
                    Rectangle::new([(mm(a), mm(z0)), (mm(b), mm(z1))], RGBColor(150, 150, 150).filled())
                }))
                .map_err(failed(title))?;
            for p in paths {
                let color = p.color;
                let every = (p.points.len() / 3000).max(1);
                let line = p.points.iter().step_by(every).map(|q| (mm(q[horizontal]), mm(q[2])));
                let series = chart
                    .draw_series(LineSeries::new(line, ShapeStyle::from(&color).stroke_width(2)))
                    .map_err(failed(title))?;
                if horizontal == 1 {
                    series
                        .label(p.label)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                }
            }
            if horizontal == 1 {
                draw_legend(&mut chart, SeriesLabelPosition::LowerLeft, title)?;
            }
        }
        root.present().map_err(failed(title))?;
    }
    Ok(svg)
}

/// The tissue voxels of the slice through `at` across `horizontal` (0: x, 1: y) and z,
/// merged into runs along each row: `[from, to, z low, z high]` in metres.
fn tissue_runs(volume: &SdfVolume, at: [f64; 3], horizontal: usize, h: (f64, f64), z: (f64, f64)) -> Vec<[f64; 4]> {
    let fixed = 1 - horizontal;
    let centre = volume.voxel_index(at);
    let index = |axis: usize, m: f64| {
        volume.voxel_index(if axis == 2 {
            [0.0, 0.0, m]
        } else if axis == 1 {
            [0.0, m, 0.0]
        } else {
            [m, 0.0, 0.0]
        })[axis]
    };
    let clamp = |axis: usize, v: f64| (v.round().max(0.0) as usize).min(volume.dims[axis] - 1);
    let f = clamp(fixed, centre[fixed]);
    let (h0, h1) = (clamp(horizontal, index(horizontal, h.0)), clamp(horizontal, index(horizontal, h.1)));
    let (k0, k1) = (clamp(2, index(2, z.0)), clamp(2, index(2, z.1)));
    let (sh, sz) = (volume.spacing[horizontal], volume.spacing[2]);
    let position = |axis: usize, i: usize| volume.origin[axis] + i as f64 * volume.spacing[axis];
    let mut runs = Vec::new();
    for k in k0..=k1 {
        let mut start = None;
        for i in h0..=h1 + 1 {
            let tissue = i <= h1 && {
                let (x, y) = if horizontal == 1 { (f, i) } else { (i, f) };
                volume.get(x, y, k) <= 0.0
            };
            match (tissue, start) {
                (true, None) => start = Some(i),
                (false, Some(s)) => {
                    let (zc, a, b) = (position(2, k), position(horizontal, s), position(horizontal, i - 1));
                    runs.push([a - sh / 2.0, b + sh / 2.0, zc - sz / 2.0, zc + sz / 2.0]);
                    start = None;
                }
                _ => {}
            }
        }
    }
    runs
}

/// One self-contained HTML page of figures and numbers.
pub struct HtmlReport {
    pub title: String,
    /// What the report is of (one paragraph, plain text).
    pub summary: String,
    /// Label and value rows of the numbers table.
    pub numbers: Vec<(String, String)>,
    /// Each figure's SVG and its caption.
    pub figures: Vec<(String, String)>,
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

impl HtmlReport {
    /// The page: nothing it shows is fetched from anywhere.
    pub fn html(&self) -> String {
        let mut page = String::new();
        let _ = write!(
            page,
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n\
             <style>body{{font-family:sans-serif;margin:24px auto;max-width:1500px;color:#222}}\
             figure{{margin:24px 0}}figcaption{{color:#555;max-width:900px}}\
             table{{border-collapse:collapse}}td{{padding:3px 12px;border-bottom:1px solid #ddd}}\
             td:first-child{{color:#555}}</style></head><body>\n<h1>{}</h1>\n<p>{}</p>\n<table>\n",
            escape(&self.title),
            escape(&self.title),
            escape(&self.summary)
        );
        for (label, value) in &self.numbers {
            let _ = writeln!(page, "<tr><td>{}</td><td>{}</td></tr>", escape(label), escape(value));
        }
        page.push_str("</table>\n");
        for (n, (svg, caption)) in self.figures.iter().enumerate() {
            let _ = writeln!(
                page,
                "<figure class=\"figure\">{}<figcaption>Figure {}. {}</figcaption></figure>",
                svg.trim_start_matches(|c| c != '<'),
                n + 1,
                escape(caption)
            );
        }
        // Counts the figures that rendered with a box, for a headless browser's check.
        let _ = write!(
            page,
            "<script>window.addEventListener('load',()=>{{const f=[...document.querySelectorAll('figure.figure svg')];\
             const drawn=f.filter(s=>{{const b=s.getBoundingClientRect();return b.width>0&&b.height>0&&s.querySelector('path,polyline,rect,line');}}).length;\
             document.title='rendered '+drawn+' of '+f.length+' figures';}});</script>\n</body></html>\n"
        );
        page
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(label: &str) -> Series {
        Series {
            label: label.into(),
            color: colors::INF,
            points: (0..50).map(|i| (i as f64 * 0.1, (i as f64).sin())).collect(),
            markers: false,
        }
    }

    #[test]
    fn a_time_series_names_its_axes_lines_and_references() {
        let reference = Reference { label: "d_safe".into(), y: 0.5, color: colors::D_SAFE };
        let svg = time_series_svg("clearance", "time (s)", "clearance (mm)", &[line("INF")], &[reference]).unwrap();
        for text in ["clearance", "time (s)", "clearance (mm)", "INF", "d_safe", "<svg"] {
            assert!(svg.contains(text), "the figure has no {text}");
        }
    }

    #[test]
    fn the_page_holds_every_figure_and_escapes_its_text() {
        let report = HtmlReport {
            title: "a <b> & c".into(),
            summary: "s".into(),
            numbers: vec![("least clearance".into(), "4.8 mm".into())],
            figures: vec![("<svg></svg>".into(), "one".into()), ("<svg></svg>".into(), "two".into())],
        };
        let page = report.html();
        assert!(page.contains("a &lt;b&gt; &amp; c"));
        assert_eq!(page.matches("<figure class=\"figure\">").count(), 2);
        // Nothing is fetched: no source or link leaves the page.
        assert!(!page.contains("src=\"http") && !page.contains("href=\"http"));
        assert!(page.contains("Figure 2. two"));
    }
}
