//! A headless top-down picture of the merge, to scale: RGB bytes, row-major, no display and
//! no system fonts (text uses the bundled DejaVu Sans, `assets/`).
//!
//! What a frame shows, left to right along the road (traffic drives right): the highway lane
//! with its edge lines; the on-ramp below it, which approaches over a strip of grass, runs
//! beside the highway along the merging section (dashed line: merging allowed) and closes in a
//! taper after the last candidate; the merge candidates as ticks across the ramp; every vehicle
//! as a car-shaped box of the scenario's body length and a car's width (the CAV in amber, HDVs
//! in blue, inattentive HDVs in red when the caller asks for privileged views). With a
//! [`PlanOverlay`] (a planning policy's plan at the step just taken): the planned candidate
//! highlighted, the planned slot as an outline in the highway lane, and each neighbour's bound
//! turned into space, a shaded band over the positions the neighbour would have now if it
//! reached the candidate, at its current speed, at a time inside its bound. A panel at the
//! bottom gives the time, the CAV's speed and lane, the plan in words, and a colour legend; a
//! scale bar sits in the top left corner.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};

use crate::driver::DriverMode;
use crate::error::EnvError;
use crate::world::{CavLane, World};

/// The bundled font (DejaVu Sans, Bitstream Vera licence in `assets/`), shared with the figures.
pub const FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Largest width or height of a rendered frame, pixels.
pub const MAX_RENDER_SIDE: usize = 4096;
/// Smallest width or height of a frame, pixels: below it the panel's text cannot be read.
pub const MIN_RENDER_SIDE: usize = 64;
/// Narrowest and widest stretch of road a frame can show, m.
pub const RENDER_SPAN_RANGE: (f64, f64) = (20.0, 2000.0);

/// Lane width drawn, m (12 ft, the US interstate standard; the world itself is one-dimensional).
pub const LANE_WIDTH: f64 = 3.66;
/// Body width of a drawn vehicle, m (a mid-size car).
pub const CAR_WIDTH: f64 = 1.8;
/// Width of the grass strip between the ramp and the highway before they meet, m.
const GORE_WIDTH: f64 = 4.0;
/// Length over which the ramp converges onto the highway before the first candidate, m.
const APPROACH_LENGTH: f64 = 60.0;
/// Length of the drawn taper closing the ramp lane after the last candidate, m.
const TAPER_LENGTH: f64 = 30.0;
/// Lane-line dash and gap, m (10 ft and 30 ft, the MUTCD broken line).
const DASH: (f64, f64) = (3.05, 9.15);

const GRASS: [u8; 3] = [72, 118, 62];
const ASPHALT: [u8; 3] = [64, 66, 70];
const MARKING: [u8; 3] = [235, 235, 235];
const CAV: [u8; 3] = [245, 176, 30];
const HDV: [u8; 3] = [52, 120, 220];
const HDV_INATTENTIVE: [u8; 3] = [214, 60, 60];
const CANDIDATE: [u8; 3] = [250, 140, 40];
const PLANNED: [u8; 3] = [255, 230, 90];
const BOUND: [u8; 3] = [186, 120, 255];
const PANEL: [u8; 3] = [24, 26, 30];
const TEXT: [u8; 3] = [236, 236, 236];
const DIM_TEXT: [u8; 3] = [170, 172, 178];
const OUTLINE: [u8; 3] = [20, 20, 24];
const LABEL: [u8; 3] = [255, 255, 255];

/// A car's windscreen: its body colour, darker.
const fn windscreen(c: [u8; 3]) -> [u8; 3] {
    [c[0] / 3, c[1] / 3, c[2] / 3]
}

/// Every flat colour a frame uses (a video's palette starts with them, so they stay exact).
pub const PALETTE: [[u8; 3]; 17] = [
    GRASS,
    ASPHALT,
    MARKING,
    CAV,
    HDV,
    HDV_INATTENTIVE,
    CANDIDATE,
    PLANNED,
    BOUND,
    PANEL,
    TEXT,
    DIM_TEXT,
    OUTLINE,
    LABEL,
    windscreen(CAV),
    windscreen(HDV),
    windscreen(HDV_INATTENTIVE),
];

/// Size and content of a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Frame width, pixels.
    pub width: usize,
    /// Frame height, pixels (about a quarter of it is the text panel).
    pub height: usize,
    /// Length of road shown across the frame, m; the view follows the CAV, which sits at 40%
    /// of the width. Both axes share one scale, so the road's height follows from the width.
    pub span: f64,
    /// Colour HDVs by their hidden mode (privileged: the CAV cannot see it).
    pub show_modes: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            width: 960,
            height: 320,
            span: 100.0,
            show_modes: false,
        }
    }
}

impl RenderOptions {
    /// The options at `width x height` pixels, the rest default.
    pub fn sized(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            ..Self::default()
        }
    }

    /// Rejects a size outside `MIN_RENDER_SIDE..=MAX_RENDER_SIDE` (a size from an input never
    /// allocates gigabytes) and a span outside [`RENDER_SPAN_RANGE`].
    pub fn validate(&self) -> Result<(), EnvError> {
        let side = MIN_RENDER_SIDE..=MAX_RENDER_SIDE;
        if !side.contains(&self.width) || !side.contains(&self.height) {
            return Err(EnvError::RenderSize {
                width: self.width,
                height: self.height,
                min: MIN_RENDER_SIDE,
                max: MAX_RENDER_SIDE,
            });
        }
        let (lo, hi) = RENDER_SPAN_RANGE;
        if !(lo..=hi).contains(&self.span) {
            return Err(EnvError::RenderSpan {
                span: self.span,
                lo,
                hi,
            });
        }
        Ok(())
    }
}

/// One neighbour of a planned slot as the plan saw it: its bound on the arrival time at the
/// planned candidate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NeighbourWindow {
    /// Index of the HDV in the platoon, front first.
    pub hdv: usize,
    /// Earliest arrival the bound allows, absolute time, s (may be `-inf`).
    pub earliest: f64,
    /// Latest arrival the bound allows, absolute time, s (may be `+inf`).
    pub latest: f64,
}

/// What a planning policy decided at one step, for drawing (made by the policy crate from its
/// diagnostics; the world itself knows nothing of plans).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanOverlay {
    /// Time the plan was made, s. A frame draws it only if it is the plan of the step just taken.
    pub made_at: f64,
    /// The planned candidate and absolute merge time, or `None` when no plan was feasible.
    pub plan: Option<(usize, f64)>,
    /// The HDVs just ahead of and just behind the slot, whose arrivals the planner predicted.
    pub leader: Option<NeighbourWindow>,
    /// See `leader`.
    pub follower: Option<NeighbourWindow>,
}

/// Draws `world` (and `overlay`, if it is the plan of the step just taken) into
/// `width x height x 3` bytes; see the module doc for what a frame shows.
pub fn render_rgb(world: &World, options: &RenderOptions, overlay: Option<&PlanOverlay>) -> Result<Vec<u8>, EnvError> {
    options.validate()?;
    let overlay = overlay.filter(|o| (world.time() - o.made_at - world.config().dt).abs() < 1e-6);
    let mut frame = Frame::new(world, options);
    frame.road();
    frame.candidates(overlay);
    if let Some(o) = overlay {
        frame.plan(o);
    }
    frame.vehicles();
    frame.scale_bar();
    frame.panel(overlay);
    Ok(frame.canvas.pixels)
}

/// An RGB image with the few drawing operations a frame needs, clipped to the image.
struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl Canvas {
    fn new(width: usize, height: usize, background: [u8; 3]) -> Self {
        let mut pixels = vec![0u8; width * height * 3];
        for px in pixels.chunks_exact_mut(3) {
            px.copy_from_slice(&background);
        }
        Self { width, height, pixels }
    }

    /// Mixes `colour` into pixel `(x, y)` with weight `alpha` in [0, 1].
    fn blend(&mut self, x: i64, y: i64, colour: [u8; 3], alpha: f64) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        let a = alpha.clamp(0.0, 1.0);
        for (c, &target) in self.pixels[i..i + 3].iter_mut().zip(&colour) {
            *c = (*c as f64 * (1.0 - a) + target as f64 * a).round() as u8;
        }
    }

    /// Fills the pixels whose centres lie in `[x0, x1) x [y0, y1)` (pixel units).
    fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, colour: [u8; 3], alpha: f64) {
        let clip = |v: f64, max: usize| v.round().clamp(0.0, max as f64) as i64;
        let (xa, xb) = (clip(x0, self.width), clip(x1, self.width));
        let (ya, yb) = (clip(y0, self.height), clip(y1, self.height));
        for y in ya..yb {
            for x in xa..xb {
                self.blend(x, y, colour, alpha);
            }
        }
    }

    /// A one-pixel outline of `[x0, x1) x [y0, y1)`, dashed when `dash` > 0 (pixels).
    fn outline(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, colour: [u8; 3], dash: i64) {
        let (xa, xb, ya, yb) = (
            x0.round() as i64,
            x1.round() as i64 - 1,
            y0.round() as i64,
            y1.round() as i64 - 1,
        );
        let on = |k: i64| dash <= 0 || (k / dash) % 2 == 0;
        for x in xa..=xb {
            if on(x - xa) {
                self.blend(x, ya, colour, 1.0);
                self.blend(x, yb, colour, 1.0);
            }
        }
        for y in ya..=yb {
            if on(y - ya) {
                self.blend(xa, y, colour, 1.0);
                self.blend(xb, y, colour, 1.0);
            }
        }
    }

    /// Writes `text` with its baseline at `y`, starting at `x`; returns the x after it.
    fn text(&mut self, font: &FontRef<'_>, x: f64, y: f64, size: f64, text: &str, colour: [u8; 3]) -> f64 {
        let scale = PxScale::from(size as f32);
        let scaled = font.as_scaled(scale);
        let mut caret = x as f32;
        let mut last = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(prev) = last {
                caret += scaled.kern(prev, id);
            }
            let glyph = id.with_scale_and_position(scale, ab_glyph::point(caret, y as f32));
            if let Some(outlined) = font.outline_glyph(glyph) {
                let b = outlined.px_bounds();
                outlined.draw(|gx, gy, coverage| {
                    self.blend(
                        b.min.x as i64 + gx as i64,
                        b.min.y as i64 + gy as i64,
                        colour,
                        coverage as f64,
                    );
                });
            }
            caret += scaled.h_advance(id);
            last = Some(id);
        }
        caret as f64
    }
}

fn font() -> &'static FontRef<'static> {
    static FONT: OnceLock<FontRef<'static>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).expect("the bundled font parses"))
}

/// One frame being drawn: the world, the canvas and the map from metres to pixels.
struct Frame<'a> {
    world: &'a World,
    canvas: Canvas,
    show_modes: bool,
    /// Pixels per metre, both axes.
    scale: f64,
    /// Road position at the left edge, m.
    x0: f64,
    /// Pixel row of the highway lane's upper edge.
    top: f64,
    /// Height of the road view above the panel, pixels.
    view_height: f64,
    /// Font size of the panel, pixels.
    font_size: f64,
}

impl<'a> Frame<'a> {
    fn new(world: &'a World, o: &RenderOptions) -> Self {
        let font_size = (o.height as f64 / 22.0).clamp(9.0, 26.0);
        let panel = 3.0 * 1.45 * font_size + 0.6 * font_size;
        let view_height = (o.height as f64 - panel).max(1.0);
        let scale = o.width as f64 / o.span;
        // The drawn road: highway lane, ramp lane, the gore strip between them before they meet.
        let road_height = (2.0 * LANE_WIDTH + GORE_WIDTH) * scale;
        Self {
            world,
            canvas: Canvas::new(o.width, o.height, GRASS),
            show_modes: o.show_modes,
            scale,
            x0: world.cav().p - 0.4 * o.span,
            top: ((view_height - road_height) / 2.0).max(0.0),
            view_height,
            font_size,
        }
    }

    /// Pixel column of road position `x`, m.
    fn px(&self, x: f64) -> f64 {
        (x - self.x0) * self.scale
    }

    /// Pixel row `y` metres below the highway lane's upper edge.
    fn py(&self, y: f64) -> f64 {
        self.top + y * self.scale
    }

    /// The ramp lane's upper and lower edges at road position `x`, m below the highway lane's
    /// upper edge; `None` past the taper.
    fn ramp_edges(&self, x: f64) -> Option<(f64, f64)> {
        let cfg = self.world.config();
        let (first, end) = (cfg.first_candidate, cfg.merge_section_end());
        let gore = GORE_WIDTH * ((first - x) / APPROACH_LENGTH).clamp(0.0, 1.0);
        let upper = LANE_WIDTH + gore;
        let width = LANE_WIDTH * (1.0 - (x - end) / TAPER_LENGTH).clamp(0.0, 1.0);
        (width > 0.0).then_some((upper, upper + width))
    }

    fn road(&mut self) {
        let (w, s) = (self.canvas.width as f64, self.scale);
        let line = (0.15 * s).max(1.0);
        let (hw_top, hw_bottom) = (self.py(0.0), self.py(LANE_WIDTH));
        self.canvas.rect(0.0, hw_top, w, hw_bottom, ASPHALT, 1.0);
        self.canvas.rect(0.0, hw_top, w, hw_top + line, MARKING, 1.0);
        let merging = (
            self.world.config().first_candidate,
            self.world.config().merge_section_end(),
        );
        for col in 0..self.canvas.width {
            let x = self.x0 + (col as f64 + 0.5) / s;
            let Some((upper, lower)) = self.ramp_edges(x) else {
                self.canvas
                    .rect(col as f64, hw_bottom - line, col as f64 + 1.0, hw_bottom, MARKING, 1.0);
                continue;
            };
            let (ya, yb) = (self.py(upper), self.py(lower));
            self.canvas.rect(col as f64, ya, col as f64 + 1.0, yb, ASPHALT, 1.0);
            self.canvas
                .rect(col as f64, yb - line, col as f64 + 1.0, yb, MARKING, 1.0);
            let beside = x >= merging.0 && x <= merging.1;
            let dashed_on = (x - merging.0).rem_euclid(DASH.0 + DASH.1) < DASH.0;
            if beside {
                if dashed_on {
                    self.canvas.rect(
                        col as f64,
                        hw_bottom - line / 2.0,
                        col as f64 + 1.0,
                        hw_bottom + line / 2.0,
                        MARKING,
                        1.0,
                    );
                }
            } else {
                // Apart (or tapering): both roads keep their solid edge lines.
                self.canvas
                    .rect(col as f64, hw_bottom - line, col as f64 + 1.0, hw_bottom, MARKING, 1.0);
                if upper > LANE_WIDTH + 1e-9 {
                    self.canvas
                        .rect(col as f64, ya, col as f64 + 1.0, ya + line, MARKING, 1.0);
                }
            }
        }
    }

    fn candidates(&mut self, overlay: Option<&PlanOverlay>) {
        let planned = overlay.and_then(|o| o.plan).map(|(l, _)| l);
        let s = self.scale;
        for (l, &c) in self.world.candidates().iter().enumerate() {
            let Some((upper, lower)) = self.ramp_edges(c) else {
                continue;
            };
            let x = self.px(c);
            let (colour, half) = if planned == Some(l) {
                (PLANNED, (0.35 * s).max(1.5))
            } else {
                (CANDIDATE, (0.15 * s).max(0.75))
            };
            self.canvas
                .rect(x - half, self.py(upper), x + half, self.py(lower), colour, 0.85);
        }
    }

    /// The planned slot and the neighbours' bounds turned into space.
    fn plan(&mut self, o: &PlanOverlay) {
        // An overlay from another scenario's policy may name a candidate this road lacks.
        let Some(&c) = o.plan.and_then(|(l, _)| self.world.candidates().get(l)) else {
            return;
        };
        let now = self.world.time();
        let traffic = self.world.traffic();
        let (lane_top, lane_bottom) = (self.py(0.0), self.py(LANE_WIDTH));
        for n in [o.leader, o.follower].into_iter().flatten() {
            let Some(&v) = traffic.hdv_v.get(n.hdv) else { continue };
            // Reaching `c` at time `tau` at speed `v` means being at `c - v (tau - now)` now.
            let front = |tau: f64| {
                if tau.is_finite() {
                    c - v * (tau - now)
                } else {
                    -tau.signum() * f64::INFINITY
                }
            };
            let (x_lo, x_hi) = (front(n.latest), front(n.earliest));
            let len = self.world.config().vehicle_length;
            let (a, b) = (
                self.px(x_lo - len).max(-1.0),
                self.px(x_hi).min(self.canvas.width as f64 + 1.0),
            );
            self.canvas.rect(a, lane_top, b, lane_bottom, BOUND, 0.35);
        }
        let len = self.world.config().vehicle_length;
        let inset = (LANE_WIDTH - CAR_WIDTH) / 2.0;
        self.canvas.outline(
            self.px(c - len),
            self.py(inset),
            self.px(c),
            self.py(LANE_WIDTH - inset),
            PLANNED,
            3,
        );
    }

    /// A car-shaped box: body, darker windscreen near the front, outline; `label` inside if it fits.
    fn car(&mut self, front: f64, lane_top: f64, colour: [u8; 3], label: Option<usize>) {
        let len = self.world.config().vehicle_length;
        let inset = (LANE_WIDTH - CAR_WIDTH) / 2.0;
        let (x0, x1) = (self.px(front - len), self.px(front));
        let (y0, y1) = (self.py(lane_top + inset), self.py(lane_top + LANE_WIDTH - inset));
        self.canvas.rect(x0, y0, x1, y1, colour, 1.0);
        self.canvas.rect(
            x0 + 0.62 * (x1 - x0),
            y0 + 0.15 * (y1 - y0),
            x0 + 0.78 * (x1 - x0),
            y1 - 0.15 * (y1 - y0),
            windscreen(colour),
            1.0,
        );
        self.canvas.outline(x0, y0, x1, y1, OUTLINE, 0);
        let size = 0.8 * (y1 - y0);
        if let Some(n) = label.filter(|_| size >= 8.0) {
            self.canvas.text(
                font(),
                x0 + 0.12 * (x1 - x0),
                y1 - 0.2 * (y1 - y0),
                size,
                &n.to_string(),
                LABEL,
            );
        }
    }

    fn vehicles(&mut self) {
        let traffic = self.world.traffic();
        for (n, &p) in traffic.hdv_p.iter().enumerate() {
            let colour = if self.show_modes && self.world.driver_mode(n) == DriverMode::Inattentive {
                HDV_INATTENTIVE
            } else {
                HDV
            };
            self.car(p, 0.0, colour, Some(n));
        }
        let cav = self.world.cav();
        match cav.lane {
            CavLane::Highway => self.car(cav.p, 0.0, CAV, None),
            CavLane::Ramp => {
                let upper = self.ramp_edges(cav.p).map_or(LANE_WIDTH, |(u, _)| u);
                self.car(cav.p, upper, CAV, None);
            }
            CavLane::Exited => {}
        }
    }

    /// A bar of a round length near a tenth of the width, labelled, in the top left corner.
    fn scale_bar(&mut self) {
        let target = 0.1 * self.canvas.width as f64 / self.scale;
        let metres = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0]
            .into_iter()
            .rfind(|&m| m <= target)
            .unwrap_or(1.0);
        let (x, y, size) = (0.6 * self.font_size, 0.4 * self.font_size, 0.8 * self.font_size);
        let bar = metres * self.scale;
        self.canvas.rect(x, y + size + 2.0, x + bar, y + size + 4.0, TEXT, 1.0);
        self.canvas
            .text(font(), x, y + size, size, &format!("{metres:.0} m"), TEXT);
    }

    fn panel(&mut self, overlay: Option<&PlanOverlay>) {
        let (w, h, size) = (self.canvas.width as f64, self.canvas.height as f64, self.font_size);
        self.canvas.rect(0.0, self.view_height, w, h, PANEL, 1.0);
        let (x, line) = (0.6 * size, 1.45 * size);
        let mut y = self.view_height + 0.3 * size + size;
        let font = font();
        let world = self.world;
        let cav = world.cav();
        let status = format!(
            "t = {:.1} s   seed {}   CAV {:.1} m/s, {} at x = {:.0} m",
            world.time(),
            world.seed(),
            cav.v,
            cav.lane.as_str(),
            cav.p
        );
        self.canvas.text(font, x, y, size, &status, TEXT);
        y += line;
        self.canvas.text(font, x, y, size, &plan_text(world, overlay), TEXT);
        y += line;
        let mut caret = x;
        let mut legend: Vec<([u8; 3], &str)> = vec![(CAV, "CAV"), (HDV, "HDV")];
        if self.show_modes {
            legend[1].1 = "HDV attentive";
            legend.push((HDV_INATTENTIVE, "HDV inattentive"));
        }
        legend.extend([
            (CANDIDATE, "merge candidate"),
            (PLANNED, "planned slot"),
            (BOUND, "neighbour's bound"),
        ]);
        for (colour, label) in legend {
            self.canvas
                .rect(caret, y - 0.7 * size, caret + 1.2 * size, y, colour, 1.0);
            caret = self
                .canvas
                .text(font, caret + 1.5 * size, y, 0.9 * size, label, DIM_TEXT)
                + 1.2 * size;
        }
    }
}

/// The plan (or the episode's outcome) in words, for the panel.
fn plan_text(world: &World, overlay: Option<&PlanOverlay>) -> String {
    if let Some(m) = world.merge_record() {
        return format!("merged at candidate {} at t = {:.1} s", m.candidate, m.time);
    }
    if world.cav().lane == CavLane::Exited {
        return "the CAV left the ramp without merging".to_string();
    }
    let Some(o) = overlay else {
        return "no plan shown".to_string();
    };
    let Some((l, t)) = o.plan else {
        return "no feasible plan: slowing down to let HDVs pass".to_string();
    };
    let window = |label: &str, n: Option<NeighbourWindow>| match n {
        None => format!("no {label}"),
        Some(n) => format!(
            "{label} HDV {} in [{}, {}] s",
            n.hdv,
            seconds(n.earliest),
            seconds(n.latest)
        ),
    };
    format!(
        "plan: merge at candidate {} at t = {:.1} s; {}, {}",
        l,
        t,
        window("leader", o.leader),
        window("follower", o.follower)
    )
}

/// A time for the panel: one decimal, or the infinity sign for an unbounded window.
fn seconds(t: f64) -> String {
    if t.is_finite() {
        format!("{t:.1}")
    } else if t > 0.0 {
        "\u{221e}".to_string()
    } else {
        "-\u{221e}".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ScenarioConfig;

    fn world(seed: u64) -> World {
        let mut w = World::new(ScenarioConfig::default()).expect("default config");
        w.reset(seed);
        w
    }

    fn pixel(img: &[u8], width: usize, x: usize, y: usize) -> [u8; 3] {
        let i = (y * width + x) * 3;
        [img[i], img[i + 1], img[i + 2]]
    }

    fn count(img: &[u8], colour: [u8; 3]) -> usize {
        img.chunks_exact(3).filter(|p| *p == colour).count()
    }

    #[test]
    fn sizes_and_spans_outside_their_ranges_are_typed_errors() {
        let w = world(1);
        for (width, height) in [(0, 100), (100, 0), (10, 100), (MAX_RENDER_SIDE + 1, 100)] {
            let err = render_rgb(&w, &RenderOptions::sized(width, height), None).unwrap_err();
            assert!(matches!(err, EnvError::RenderSize { .. }), "{err}");
        }
        for span in [f64::NAN, 0.0, 5.0, 1e9] {
            let o = RenderOptions {
                span,
                ..RenderOptions::default()
            };
            assert!(matches!(render_rgb(&w, &o, None), Err(EnvError::RenderSpan { .. })));
        }
    }

    #[test]
    fn vehicles_are_drawn_to_scale_where_the_world_puts_them() {
        let w = world(3);
        let o = RenderOptions::default();
        let img = render_rgb(&w, &o, None).unwrap();
        assert_eq!(img.len(), o.width * o.height * 3);
        let f = Frame::new(&w, &o);
        // The CAV's body: amber at its centre, `vehicle_length * scale` pixels long.
        let cav = w.cav();
        let len = w.config().vehicle_length;
        let (upper, _) = f.ramp_edges(cav.p).unwrap();
        let y = f.py(upper + LANE_WIDTH / 2.0) as usize;
        let x_mid = f.px(cav.p - 0.6 * len) as usize;
        assert_eq!(pixel(&img, o.width, x_mid, y), CAV);
        let amber_run = (0..o.width).filter(|&x| pixel(&img, o.width, x, y) == CAV).count() as f64;
        // The windscreen takes 16% of the length off the body colour on this row.
        let expected = (1.0 - 0.16) * len * f.scale;
        assert!(
            (amber_run - expected).abs() <= 3.0,
            "CAV body {amber_run} px, expected {expected:.1}"
        );
        // Every HDV in view is blue at its body's centre, in the highway lane.
        let yh = f.py(LANE_WIDTH / 2.0) as usize;
        let t = w.traffic();
        let mut seen = 0;
        for &p in t.hdv_p {
            let x = f.px(p - 0.6 * len);
            if x > 2.0 && x < o.width as f64 - 2.0 {
                assert_eq!(pixel(&img, o.width, x as usize, yh), HDV, "HDV at {p} m");
                seen += 1;
            }
        }
        assert!(seen > 0, "seed 3 shows at least one HDV");
    }

    #[test]
    fn a_plan_is_drawn_only_for_the_step_just_taken_and_the_panel_has_text() {
        let mut w = world(5);
        w.step(0.0, false);
        let o = RenderOptions::default();
        let c = w.candidates()[2];
        let overlay = PlanOverlay {
            made_at: w.time() - w.config().dt,
            plan: Some((2, 10.0)),
            leader: Some(NeighbourWindow {
                hdv: 0,
                earliest: w.time() + 1.0,
                latest: f64::INFINITY,
            }),
            follower: None,
        };
        let plain = render_rgb(&w, &o, None).unwrap();
        let planned = render_rgb(&w, &o, Some(&overlay)).unwrap();
        assert_ne!(plain, planned);
        let stale = PlanOverlay {
            made_at: w.time() - 5.0,
            ..overlay
        };
        assert_eq!(
            render_rgb(&w, &o, Some(&stale)).unwrap(),
            plain,
            "an old plan is not drawn"
        );
        // The planned candidate's tick is drawn in the highlight colour.
        let f = Frame::new(&w, &o);
        let (upper, lower) = f.ramp_edges(c).unwrap();
        let y = f.py((upper + lower) / 2.0) as usize;
        let x = f.px(c).round() as usize;
        if x < o.width {
            assert_ne!(pixel(&planned, o.width, x, y), pixel(&plain, o.width, x, y));
        }
        // An unbounded latest arrival shades the highway lane to the frame's left edge.
        let yh = f.py(LANE_WIDTH / 2.0) as usize;
        let x = (0..o.width)
            .find(|&x| pixel(&plain, o.width, x, yh) == ASPHALT)
            .unwrap();
        assert!(x < 60, "open road near the left edge");
        assert_ne!(pixel(&planned, o.width, x, yh), ASPHALT);
        // The panel (below the road view) holds light text on its dark ground.
        let panel: Vec<u8> = planned[f.view_height.ceil() as usize * o.width * 3..].to_vec();
        assert!(count(&panel, PANEL) > 0 && panel.chunks_exact(3).any(|p| p[0] > 150 && p[0] == p[1]));
    }

    #[test]
    fn modes_are_coloured_only_when_asked() {
        let cfg = ScenarioConfig {
            p_start_inattentive: 1.0,
            ..ScenarioConfig::default()
        };
        let mut w = World::new(cfg).unwrap();
        w.reset(2);
        let plain = render_rgb(&w, &RenderOptions::default(), None).unwrap();
        let modes = render_rgb(
            &w,
            &RenderOptions {
                show_modes: true,
                ..RenderOptions::default()
            },
            None,
        )
        .unwrap();
        assert_eq!(count(&plain, HDV_INATTENTIVE), 0);
        assert!(count(&modes, HDV_INATTENTIVE) > 100);
    }

    #[test]
    fn the_ramp_is_still_drawn_after_the_merge_and_windows_print_infinity() {
        let w = world(1);
        let f = Frame::new(&w, &RenderOptions::default());
        let cfg = w.config();
        assert!(f.ramp_edges(cfg.first_candidate - 1000.0).is_some());
        assert!(f.ramp_edges(cfg.merge_section_end() + TAPER_LENGTH + 1.0).is_none());
        let o = PlanOverlay {
            made_at: 0.0,
            plan: Some((0, 3.0)),
            leader: Some(NeighbourWindow {
                hdv: 1,
                earliest: 2.0,
                latest: f64::INFINITY,
            }),
            follower: None,
        };
        assert_eq!(
            plan_text(&w, Some(&o)),
            "plan: merge at candidate 0 at t = 3.0 s; leader HDV 1 in [2.0, \u{221e}] s, no follower"
        );
    }
}
