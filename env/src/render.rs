//! A headless top-down picture of the world (no display, no fonts): RGB bytes, row-major.

use crate::error::EnvError;
use crate::world::{CavLane, World};

const ROAD: [u8; 3] = [60, 60, 60];
const RAMP: [u8; 3] = [90, 90, 90];
const GRASS: [u8; 3] = [40, 110, 50];
const HDV: [u8; 3] = [40, 120, 230];
const CAV: [u8; 3] = [240, 200, 30];
const CANDIDATE: [u8; 3] = [250, 140, 40];

/// Draws the highway lane (top), the ramp (bottom), the merge candidates and every vehicle,
/// over a window of the road that follows the CAV, into `width x height x 3` bytes.
///
/// Each side must lie in `1..=MAX_RENDER_SIDE` (a size from an input never allocates
/// gigabytes).
pub fn render_rgb(world: &World, width: usize, height: usize) -> Result<Vec<u8>, EnvError> {
    if !(1..=MAX_RENDER_SIDE).contains(&width) || !(1..=MAX_RENDER_SIDE).contains(&height) {
        return Err(EnvError::RenderSize { width, height });
    }
    Ok(render_checked(world, width, height))
}

/// Largest width or height of a rendered frame, pixels.
pub const MAX_RENDER_SIDE: usize = 4096;

fn render_checked(world: &World, width: usize, height: usize) -> Vec<u8> {
    let mut img = vec![0u8; width * height * 3];
    let cfg = world.config();
    let cav = world.cav();
    let span = 200.0; // metres shown
    let x0 = cav.p - 0.4 * span;
    let px = |x: f64| ((x - x0) / span * width as f64).round() as i64;
    let lane_h = (height / 4).max(2);
    let highway = (height / 4, height / 4 + lane_h);
    let ramp = (highway.1 + 2, highway.1 + 2 + lane_h);
    let mut fill = |x_lo: i64, x_hi: i64, y_lo: usize, y_hi: usize, c: [u8; 3]| {
        let (a, b) = (x_lo.max(0) as usize, (x_hi.min(width as i64)).max(0) as usize);
        for y in y_lo.min(height)..y_hi.min(height) {
            for x in a..b {
                img[(y * width + x) * 3..(y * width + x) * 3 + 3].copy_from_slice(&c);
            }
        }
    };
    fill(0, width as i64, 0, height, GRASS);
    fill(0, width as i64, highway.0, highway.1, ROAD);
    fill(px(-1e6), px(cfg.merge_section_end()), ramp.0, ramp.1, RAMP);
    for &c in world.candidates() {
        fill(px(c) - 1, px(c) + 2, ramp.0, ramp.0 + 3, CANDIDATE);
    }
    let len = cfg.vehicle_length;
    let t = world.traffic();
    for &p in t.hdv_p {
        fill(px(p - len), px(p), highway.0 + 2, highway.1 - 2, HDV);
    }
    let lane = if cav.lane == CavLane::Highway { highway } else { ramp };
    if cav.lane != CavLane::Exited {
        fill(px(cav.p - len), px(cav.p), lane.0 + 2, lane.1 - 2, CAV);
    }
    img
}
