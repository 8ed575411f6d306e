//! PNG figures, rendered headless with plotters' bitmap backend and a bundled font
//! (DejaVu Sans, `assets/`), so they need no display and no system fonts.

use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::Path;
use std::sync::Once;

use confmerge_env::render::FONT_BYTES;
use confmerge_env::Recording;

use crate::error::HarnessError;
use crate::output::write_file;
use crate::summary::SummaryRow;
use crate::tables::{CoverageStepRow, OnlineCurveRow};

static FONT: Once = Once::new();
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Renders `draw` into a `width x height` RGB buffer and writes it as PNG (atomically).
fn save_png(
    path: &Path,
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> DrawResult,
) -> Result<(), HarnessError> {
    FONT.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_BYTES)
            .map_err(|_| ())
            .expect("bundled font is valid");
    });
    let err = |e: String| HarnessError::Render {
        path: path.display().to_string(),
        reason: e,
    };
    let mut buf = vec![0u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        draw(&root).map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    write_rgb_png(path, width, height, &buf)
}

/// Writes `rgb` (`width x height x 3` bytes, row-major) as a PNG file (temporary file, then rename).
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), HarnessError> {
    let err = |e: String| HarnessError::Render {
        path: path.display().to_string(),
        reason: e,
    };
    let mut png_bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png_bytes, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| err(e.to_string()))?;
        w.write_image_data(rgb).map_err(|e| err(e.to_string()))?;
    }
    write_file(path, &png_bytes)
}

/// The legend box every figure uses.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    Ok(())
}

/// Open-loop coverage versus time index per (predictor, bound) at one `eps`, with the nominal line.
pub fn coverage_vs_time(
    data: &str,
    rows: &[CoverageStepRow],
    eps: f64,
    dt: f64,
    path: &Path,
) -> Result<(), HarnessError> {
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for r in rows.iter().filter(|r| r.eps == eps && r.cells >= 20) {
        let key = format!("{} + {}", r.predictor, r.bound);
        let point = (r.step as f64 * dt, r.covered as f64 / r.cells as f64);
        match series.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(point),
            None => series.push((key, vec![point])),
        }
    }
    // Test cells per step (the same for every bound: one predictor's rows suffice).
    let first = rows.iter().find(|r| r.eps == eps);
    let cells: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| first.is_some_and(|f| r.eps == eps && r.predictor == f.predictor && r.bound == f.bound))
        .map(|r| (r.step as f64 * dt, r.cells as f64))
        .collect();
    let x_max = series
        .iter()
        .flat_map(|(_, v)| v.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let lowest = series
        .iter()
        .flat_map(|(_, v)| v.iter().map(|p| p.1))
        .fold(1.0 - eps, f64::min);
    let y_min = ((lowest - 0.02) * 20.0).floor() / 20.0;
    let cells_max = cells.iter().map(|c| c.1).fold(1.0, f64::max) * 1.1;
    save_png(path, 900, 680, |root| {
        let (top, bottom) = root.split_vertically(500);
        let mut chart = ChartBuilder::on(&top)
            .caption(
                format!(
                    "Open-loop coverage per time step, {data} test trajectories (nominal {:.2}; steps with >= 20 test cells)",
                    1.0 - eps
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, y_min.max(0.0)..1.0)?;
        chart
            .configure_mesh()
            .y_desc("coverage")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                vec![(0.0, 1.0 - eps), (x_max, 1.0 - eps)],
                BLACK.stroke_width(2),
            ))?
            .label("nominal 1 - eps")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        for (i, (name, pts)) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        let mut counts = ChartBuilder::on(&bottom)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, 0.0..cells_max)?;
        counts
            .configure_mesh()
            .x_desc("time since first observed (s)")
            .y_desc("test cells")
            .label_style(("sans-serif", 12))
            .draw()?;
        counts.draw_series(LineSeries::new(cells, BLACK.stroke_width(1)))?;
        Ok(())
    })
}

/// Calibration scores per cell, `K_t^l`, against the time index, one line per candidate (the
/// calibration HDVs that have not yet reached the candidate at `t`).
pub fn calibration_counts(
    counts: &[usize],
    steps: usize,
    candidates: usize,
    dt: f64,
    path: &Path,
) -> Result<(), HarnessError> {
    let k_max = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.05;
    let x_max = (steps.max(1) as f64 * dt).max(dt);
    save_png(path, 900, 540, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "Calibration scores per cell K(t, l): HDVs not yet at candidate l",
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..x_max, 0.0..k_max)?;
        chart
            .configure_mesh()
            .x_desc("time since first observed (s)")
            .y_desc("calibration scores K")
            .label_style(("sans-serif", 14))
            .draw()?;
        for l in 0..candidates {
            let c = PALETTE[l % PALETTE.len()];
            let pts = (0..steps).map(|t| (t as f64 * dt, counts[t * candidates + l] as f64));
            let series = chart.draw_series(LineSeries::new(
                pts,
                c.stroke_width(if l < PALETTE.len() { 2 } else { 1 }),
            ))?;
            if l == 0 || l + 1 == candidates {
                series
                    .label(format!("candidate {}", l + 1))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// The paper's Fig. 2 view: one HDV's predicted arrival time at two candidates over time, with
/// its conformal band and the true arrival.
#[derive(Clone, Debug)]
pub struct BandSeries {
    /// Candidate index (0-based).
    pub candidate: usize,
    /// (time, predicted arrival, margin)
    pub points: Vec<(f64, f64, f64)>,
    /// The HDV's true arrival at the candidate, s.
    pub true_arrival: f64,
}

/// Draws the band figure of `series` at miscoverage `eps` into `path`.
pub fn prediction_band(series: &[BandSeries], eps: f64, path: &Path) -> Result<(), HarnessError> {
    let x_max = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let finite = |v: f64| if v.is_finite() { v } else { f64::NAN };
    let y_max = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| finite(p.1 + p.2)))
        .fold(1.0, f64::max)
        * 1.05;
    save_png(path, 900, 540, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "One test HDV: predicted arrival with its conformal range (1 - eps = {:.2}; +inf to the axes)",
                    1.0 - eps
                ),
                ("sans-serif", 22),
            )
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, 0.0..y_max)?;
        chart
            .configure_mesh()
            .x_desc("prediction time t (s)")
            .y_desc("arrival time (s)")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (i, s) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            // An infinite margin is drawn to both axes: the steps without a finite bound must not
            // look more certain than the others.
            let band: Vec<(f64, f64)> = s
                .points
                .iter()
                .map(|p| (p.0, (p.1 + p.2).min(y_max)))
                .chain(s.points.iter().rev().map(|p| (p.0, (p.1 - p.2).max(0.0))))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.2).filled())))?;
            chart
                .draw_series(LineSeries::new(s.points.iter().map(|p| (p.0, p.1)), c.stroke_width(2)))?
                .label(format!("candidate {}: prediction", s.candidate + 1))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            let (xs, xe) = (
                s.points.first().map_or(0.0, |p| p.0),
                s.points.last().map_or(0.0, |p| p.0),
            );
            chart
                .draw_series(DashedLineSeries::new(
                    vec![(xs, s.true_arrival), (xe, s.true_arrival)],
                    6,
                    4,
                    c.stroke_width(1),
                ))?
                .label(format!("candidate {}: true arrival", s.candidate + 1))
                // Dashed in the legend as in the plot.
                .legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(0, 0), (6, 0)], c)
                        + PathElement::new(vec![(10, 0), (16, 0)], c)
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// One colour per policy in the Pareto figure (more policies than [`PALETTE`] has colours).
const POLICY_COLOURS: [RGBColor; 16] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(0, 0, 0),
    RGBColor(174, 199, 232),
    RGBColor(255, 152, 150),
    RGBColor(152, 223, 138),
    RGBColor(197, 176, 213),
    RGBColor(196, 156, 148),
];

/// The points of `points` (x, y) not dominated by another (none with both x and y smaller or
/// equal, one strictly), sorted by x: the trade-off curve of a minimisation in both.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut sorted: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let mut front: Vec<(f64, f64)> = Vec::new();
    for p in sorted {
        if front.last().is_none_or(|last| p.1 < last.1) {
            front.push(p);
        }
    }
    front
}

/// The trade-off figure: violation-or-collision rate (with its Wilson interval) against the
/// mean merge time over every episode (failed merges at the time limit), one point per policy
/// and eps (colour: the policy; marker: the eps), the Pareto front of those points (the
/// oracle's aside: it sees the future and dominates all) dashed, and
/// the risk calibration's `settings` (the margin scales Learn-then-Test tested, on its own
/// calibration seeds) as small hollow markers joined per eps. The legend sits beside the plot
/// and gives each policy's failed-merge share per eps, so no label covers a point.
pub fn violation_vs_merge_time(
    rows: &[SummaryRow],
    settings: &[crate::risk::RiskTest],
    path: &Path,
) -> Result<(), HarnessError> {
    let setting_points: Vec<(f64, f64)> = settings
        .iter()
        .map(|t| (t.mean_merge_time_all, t.losses as f64 / t.episodes.max(1) as f64))
        .collect();
    let x_max = rows
        .iter()
        .map(|r| r.mean_merge_time_all)
        .chain(setting_points.iter().map(|p| p.0))
        .fold(1.0, f64::max)
        * 1.05;
    let y_max = rows
        .iter()
        .map(|r| r.violation_hi)
        .chain(setting_points.iter().map(|p| p.1))
        .fold(0.01, f64::max)
        * 1.05;
    let mut eps_values: Vec<f64> = Vec::new();
    for e in rows.iter().filter_map(|r| r.eps).chain(settings.iter().map(|t| t.eps)) {
        if !eps_values.contains(&e) {
            eps_values.push(e);
        }
    }
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.policy.as_str()) {
            names.push(&r.policy);
        }
    }
    let colour =
        |policy: &str| POLICY_COLOURS[names.iter().position(|n| *n == policy).unwrap_or(0) % POLICY_COLOURS.len()];
    let eps_marker = |eps: Option<f64>| eps.and_then(|e| eps_values.iter().position(|&x| x == e));
    save_png(path, 1400, 700, |root| {
        let (plot, side) = root.split_horizontally(1000);
        let mut chart = ChartBuilder::on(&plot)
            .caption(
                "Violation or collision rate against mean merge time (failures at the time limit)",
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..x_max, 0.0..y_max)?;
        chart
            .configure_mesh()
            .x_desc("mean merge time over all episodes (s)")
            .y_desc("violation or collision rate")
            .label_style(("sans-serif", 14))
            .draw()?;
        // The risk calibration's settings, per eps, in the order tested.
        for &eps in &eps_values {
            let line: Vec<(f64, f64)> = settings
                .iter()
                .zip(&setting_points)
                .filter(|(t, _)| t.eps == eps)
                .map(|(_, &p)| p)
                .collect();
            if line.is_empty() {
                continue;
            }
            let c = colour(crate::risk::LTT_POLICY);
            chart.draw_series(std::iter::once(PathElement::new(line.clone(), c.mix(0.5))))?;
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.stroke_width(1))))?;
        }
        // The oracle sees the future and dominates every point: the front is of the others.
        let points: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.policy != "oracle")
            .map(|r| (r.mean_merge_time_all, r.violation_rate))
            .collect();
        let front = pareto_front(&points);
        chart.draw_series(DashedLineSeries::new(front, 6, 4, BLACK.mix(0.6).stroke_width(2)))?;
        for r in rows {
            let c = colour(&r.policy);
            let (x, y) = (r.mean_merge_time_all, r.violation_rate);
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(x, r.violation_lo), (x, r.violation_hi)],
                c,
            )))?;
            marker(&mut chart, eps_marker(r.eps), (x, y), c)?;
        }
        // The legend panel: policies by colour (failed-merge share per eps), eps by marker.
        let text = ("sans-serif", 14).into_font();
        let mut y = 30;
        side.draw(&Text::new(
            "policy: failed merges per eps",
            (10, y),
            text.clone().style(FontStyle::Bold),
        ))?;
        y += 24;
        for name in &names {
            let failed: Vec<String> = rows
                .iter()
                .filter(|r| r.policy == *name)
                .map(|r| format!("{:.1}%", 100.0 * (1.0 - r.success_rate)))
                .collect();
            side.draw(&Rectangle::new([(12, y - 5), (26, y + 5)], colour(name).filled()))?;
            side.draw(&Text::new(
                format!("{name}: {}", failed.join(" / ")),
                (34, y - 8),
                text.clone(),
            ))?;
            y += 20;
        }
        y += 14;
        side.draw(&Text::new("marker: eps", (10, y), text.clone().style(FontStyle::Bold)))?;
        y += 24;
        for (i, e) in eps_values.iter().enumerate() {
            draw_marker(&side, Some(i), (19, y), BLACK)?;
            side.draw(&Text::new(format!("eps {e}"), (34, y - 8), text.clone()))?;
            y += 20;
        }
        draw_marker(&side, None, (19, y), BLACK)?;
        side.draw(&Text::new("no eps (naive, oracle, ...)", (34, y - 8), text.clone()))?;
        y += 30;
        side.draw(&PathElement::new(
            vec![(10, y), (28, y)],
            BLACK.mix(0.6).stroke_width(2),
        ))?;
        side.draw(&Text::new("Pareto front (the oracle aside)", (34, y - 8), text.clone()))?;
        y += 20;
        let c = colour(crate::risk::LTT_POLICY);
        side.draw(&Circle::new((19, y), 3, c.stroke_width(1)))?;
        side.draw(&Text::new(
            "margin scales tested by Learn-then-Test",
            (34, y - 8),
            text.clone(),
        ))?;
        y += 18;
        side.draw(&Text::new(
            "(calibration seeds; scale 1 to 0)",
            (34, y - 8),
            text.clone(),
        ))?;
        Ok(())
    })
}

/// The marker of eps number `shape` (`None`: a policy without eps) at `at` in a chart.
fn marker<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    shape: Option<usize>,
    at: (f64, f64),
    c: RGBColor,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    match shape {
        Some(0) => chart.draw_series(std::iter::once(Circle::new(at, 6, c.filled())))?,
        Some(1) => chart.draw_series(std::iter::once(TriangleMarker::new(at, 7, c.filled())))?,
        Some(2) => chart.draw_series(std::iter::once(Cross::new(at, 6, c.stroke_width(3))))?,
        Some(_) => chart.draw_series(std::iter::once(Circle::new(at, 6, c.stroke_width(2))))?,
        None => chart.draw_series(std::iter::once(
            EmptyElement::at(at) + Rectangle::new([(-5, -5), (5, 5)], c.filled()),
        ))?,
    };
    Ok(())
}

/// The same markers on a pixel drawing area (the legend).
fn draw_marker<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    shape: Option<usize>,
    at: (i32, i32),
    c: RGBColor,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    match shape {
        Some(0) => area.draw(&Circle::new(at, 6, c.filled()))?,
        Some(1) => area.draw(&TriangleMarker::new(at, 7, c.filled()))?,
        Some(2) => area.draw(&Cross::new(at, 6, c.stroke_width(3)))?,
        Some(_) => area.draw(&Circle::new(at, 6, c.stroke_width(2)))?,
        None => area.draw(&Rectangle::new(
            [(at.0 - 5, at.1 - 5), (at.0 + 5, at.1 + 5)],
            c.filled(),
        ))?,
    }
    Ok(())
}

/// Histogram of the realised minimum merge headway per policy and eps (a collision counts as
/// 0), with the `delta` threshold of eq. (5).
pub fn headway_histograms(cells: &[(String, Vec<f64>)], delta: f64, path: &Path) -> Result<(), HarnessError> {
    const BIN: f64 = 0.25;
    const X_MAX: f64 = 8.0;
    let panels = cells.len().max(1);
    let cols = panels.min(3);
    let rows_n = panels.div_ceil(cols);
    save_png(path, 420 * cols as u32, 300 * rows_n as u32 + 40, |root| {
        let (title, body) = root.split_vertically(40);
        title.draw(&Text::new(
            format!(
                "Realised minimum merge headway per policy (s; red line: delta = {delta} s; last bin: >= {X_MAX} s)"
            ),
            (12, 10),
            ("sans-serif", 18),
        ))?;
        let areas = body.split_evenly((rows_n, cols));
        for (i, ((name, headways), area)) in cells.iter().zip(areas.iter()).enumerate() {
            let bins = (X_MAX / BIN) as usize + 1;
            let mut counts = vec![0usize; bins];
            for &h in headways {
                counts[((h.max(0.0) / BIN) as usize).min(bins - 1)] += 1;
            }
            let y_max = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{name} ({} merges)", headways.len()), ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(44)
                .build_cartesian_2d(0.0..X_MAX + BIN, 0.0..y_max)?;
            chart
                .configure_mesh()
                .x_desc("headway (s)")
                .label_style(("sans-serif", 11))
                .draw()?;
            let c = PALETTE[i % PALETTE.len()];
            chart.draw_series(counts.iter().enumerate().map(|(b, &n)| {
                let x0 = b as f64 * BIN;
                Rectangle::new([(x0, 0.0), (x0 + BIN * 0.9, n as f64)], c.filled())
            }))?;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(delta, 0.0), (delta, y_max)],
                RED.stroke_width(2),
            )))?;
        }
        Ok(())
    })
}

/// Position over time of every vehicle in one episode per policy (the same seed for all): the
/// CAV thick, the HDVs thin, the merge marked with its candidate's position and the realised
/// headway in the panel's title, so the safety margin of the merge can be read off.
pub fn trajectories(recordings: &[(String, Recording)], path: &Path) -> Result<(), HarnessError> {
    let panels = recordings.len().max(1);
    let cols = panels.min(3);
    let rows_n = panels.div_ceil(cols);
    let seed = recordings.first().map_or(0, |(_, r)| r.seed);
    // One position range for every panel, from the data (nothing cut off), with some room.
    let (lo, hi) = recordings
        .iter()
        .flat_map(|(_, r)| r.rows.iter().map(|row| row.position))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p), hi.max(p)));
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (0.0, 1.0) };
    let pad = 0.03 * (hi - lo).max(1.0);
    save_png(path, 460 * cols as u32, 360 * rows_n as u32 + 40, |root| {
        let (title, body) = root.split_vertically(40);
        title.draw(&Text::new(
            format!("Vehicle positions in episode seed {seed}, one panel per policy (CAV thick, HDVs thin; x: merge)"),
            (12, 12),
            ("sans-serif", 18).into_font(),
        ))?;
        let areas = body.split_evenly((rows_n, cols));
        for ((name, rec), area) in recordings.iter().zip(areas.iter()) {
            let t_max = rec.rows.iter().map(|r| r.time).fold(1.0, f64::max);
            let caption = match rec.merge {
                Some(m) if m.settled && m.min_headway.is_finite() => format!(
                    "{name}: merged at {:.1} s, candidate {}, headway {:.2} s",
                    m.time,
                    m.candidate + 1,
                    m.min_headway
                ),
                Some(m) => format!("{name}: merged at {:.1} s, candidate {}", m.time, m.candidate + 1),
                None => format!("{name}: no merge"),
            };
            let mut chart = ChartBuilder::on(area)
                .caption(caption, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))?;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc("position (m)")
                .label_style(("sans-serif", 12))
                .draw()?;
            let vehicles = rec.rows.iter().map(|r| r.vehicle).max().unwrap_or(0);
            let cav_style = RGBColor(230, 160, 0).stroke_width(3);
            let hdv_style = PALETTE[0].stroke_width(1);
            for v in 0..=vehicles {
                let pts: Vec<(f64, f64)> = rec
                    .rows
                    .iter()
                    .filter(|r| r.vehicle == v)
                    .map(|r| (r.time, r.position))
                    .collect();
                let drawn = chart.draw_series(LineSeries::new(pts, if v == 0 { cav_style } else { hdv_style }))?;
                match v {
                    0 => {
                        drawn
                            .label("CAV")
                            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], cav_style));
                    }
                    1 => {
                        drawn
                            .label("HDVs")
                            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], hdv_style));
                    }
                    _ => {}
                }
            }
            if let Some(m) = rec.merge {
                let p = rec
                    .rows
                    .iter()
                    .filter(|r| r.vehicle == 0)
                    .min_by(|a, b| (a.time - m.time).abs().total_cmp(&(b.time - m.time).abs()))
                    .map_or(0.0, |r| r.position);
                // The merge candidate's position: where the headways of eq. (5) are measured.
                chart.draw_series(DashedLineSeries::new(
                    vec![(0.0, p), (t_max, p)],
                    5,
                    4,
                    RED.mix(0.6).stroke_width(1),
                ))?;
                chart.draw_series(std::iter::once(Cross::new((m.time, p), 8, RED.stroke_width(3))))?;
            }
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        Ok(())
    })
}

/// The online study: per stream (one panel each), the long-run coverage of the fixed and the
/// adaptive bound at `eps` against the share of the stream seen, with the coverage of the last
/// twentieth of the stream thin beside it, and the nominal line.
pub fn online_coverage(curves: &[OnlineCurveRow], eps: f64, path: &Path) -> Result<(), HarnessError> {
    let mut studies: Vec<&str> = Vec::new();
    for c in curves.iter().filter(|c| c.eps == eps) {
        if !studies.contains(&c.study.as_str()) {
            studies.push(&c.study);
        }
    }
    let cols = 2usize;
    let rows_n = studies.len().div_ceil(cols).max(1);
    let lowest = curves
        .iter()
        .filter(|c| c.eps == eps)
        .map(|c| c.long_run.min(c.recent))
        .fold(1.0 - eps, f64::min);
    let y_min = (((lowest - 0.02) * 20.0).floor() / 20.0).max(0.0);
    save_png(path, 1100, 330 * rows_n as u32 + 50, |root| {
        let (title, body) = root.split_vertically(50);
        title.draw(&Text::new(
            format!(
                "Coverage of arrival predictions over a test stream, labels delayed to each arrival (nominal {:.2})",
                1.0 - eps
            ),
            (12, 14),
            ("sans-serif", 18).into_font(),
        ))?;
        let areas = body.split_evenly((rows_n, cols));
        for (study, area) in studies.iter().zip(areas.iter()) {
            let labels = curves
                .iter()
                .filter(|c| c.study == *study && c.eps == eps)
                .map(|c| c.labels)
                .max()
                .unwrap_or(0);
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{study} ({labels} labelled predictions)"), ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(52)
                .build_cartesian_2d(0.0..1.0, y_min..1.0)?;
            chart
                .configure_mesh()
                .x_desc("share of the stream seen")
                .y_desc("coverage")
                .label_style(("sans-serif", 12))
                .draw()?;
            chart
                .draw_series(LineSeries::new(
                    vec![(0.0, 1.0 - eps), (1.0, 1.0 - eps)],
                    BLACK.stroke_width(2),
                ))?
                .label("nominal")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
            for (i, bound) in ["conformal", "adaptive"].into_iter().enumerate() {
                let c = PALETTE[i];
                let pts: Vec<&OnlineCurveRow> = curves
                    .iter()
                    .filter(|r| r.study == *study && r.eps == eps && r.bound == bound)
                    .collect();
                let name = if bound == "conformal" {
                    "fixed (conformal)"
                } else {
                    "online (adaptive)"
                };
                chart
                    .draw_series(LineSeries::new(
                        pts.iter().map(|r| (r.fraction, r.long_run)),
                        c.stroke_width(3),
                    ))?
                    .label(format!("{name}, long run"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
                chart
                    .draw_series(LineSeries::new(
                        pts.iter().map(|r| (r.fraction, r.recent)),
                        c.mix(0.5).stroke_width(1),
                    ))?
                    .label(format!("{name}, last 5% of the stream"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.mix(0.5).stroke_width(1)));
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::pareto_front;

    /// The front holds exactly the points no other point dominates.
    #[test]
    fn the_pareto_front_is_the_undominated_points() {
        let mut rng = confmerge_env::EpisodeRng::new(3, 0);
        for _ in 0..200 {
            let points: Vec<(f64, f64)> = (0..12)
                .map(|_| ((rng.uniform() * 10.0).round(), (rng.uniform() * 10.0).round()))
                .collect();
            let front = pareto_front(&points);
            let dominated = |p: &(f64, f64)| {
                points
                    .iter()
                    .any(|q| q.0 <= p.0 && q.1 <= p.1 && (q.0 < p.0 || q.1 < p.1))
            };
            for p in &points {
                assert_eq!(front.contains(p), !dominated(p), "{p:?} in {points:?}");
            }
            assert!(front.windows(2).all(|w| w[0].0 < w[1].0 && w[0].1 > w[1].1));
        }
    }
}
