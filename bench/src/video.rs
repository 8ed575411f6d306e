//! Episodes as animated GIFs: a frame of [`render_rgb`] every few steps, with the plan of the
//! step just taken, encoded as the episode runs (a frame is never held longer than its encoding).
//!
//! Colours: the renderer's own colours map exactly onto the palette; blends (text edges, the
//! shaded bounds) go to the nearest colour of a 6x6x6 cube, so every frame shares one palette
//! and nothing flickers. `.mp4` is not offered: no well-kept pure-Rust H.264 encoder exists, and
//! a GIF converts with `ffmpeg -i episode.gif episode.mp4`.

use std::path::Path;

use confmerge_baselines::Diagnostics;
use confmerge_env::render::PALETTE;
use confmerge_env::{render_rgb, RenderOptions, World};

use crate::episode::{run_episode, EpisodeObserver, EpisodeRow};
use crate::error::HarnessError;
use crate::output::write_file;
use crate::toolbox::Toolbox;

/// Frame rates a video may have, frames per second of simulated time (the video plays in real time).
pub const FPS_RANGE: (f64, f64) = (0.5, 50.0);
/// How long the last frame stays, centiseconds.
const HOLD_LAST: u16 = 150;

/// Size, frame rate and content of a video.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VideoOptions {
    /// Each frame's size and content.
    pub render: RenderOptions,
    /// Frames per second; a frame every `round(1 / (fps dt))` steps (at least one), so the
    /// frame rate is the nearest one a whole number of steps gives, never above `1 / dt`.
    pub fps: f64,
}

impl Default for VideoOptions {
    fn default() -> Self {
        Self {
            render: RenderOptions::default(),
            fps: 10.0,
        }
    }
}

/// Renders every `stride`-th state of an episode into a GIF in memory.
pub struct GifRecorder {
    options: RenderOptions,
    stride: usize,
    /// Frame delay, centiseconds.
    delay: u16,
    encoder: gif::Encoder<Vec<u8>>,
    /// The last state rendered, and whether it was written yet (the last frame waits, to be held).
    pending: Option<Vec<u8>>,
    frames: usize,
}

impl std::fmt::Debug for GifRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GifRecorder")
            .field("options", &self.options)
            .field("stride", &self.stride)
            .field("frames", &self.frames)
            .finish()
    }
}

impl GifRecorder {
    /// A recorder for episodes with time step `dt`; rejects a bad size, span or frame rate.
    pub fn new(options: &VideoOptions, dt: f64) -> Result<Self, HarnessError> {
        options.render.validate()?;
        let (lo, hi) = FPS_RANGE;
        if !(lo..=hi).contains(&options.fps) {
            return Err(HarnessError::Video(format!(
                "fps {} is outside {lo}..={hi}",
                options.fps
            )));
        }
        let stride = ((1.0 / (options.fps * dt)).round() as usize).max(1);
        let delay = (100.0 * stride as f64 * dt).round().clamp(1.0, u16::MAX as f64) as u16;
        let (w, h) = (options.render.width as u16, options.render.height as u16);
        let mut encoder =
            gif::Encoder::new(Vec::new(), w, h, &palette_bytes()).map_err(|e| HarnessError::Video(e.to_string()))?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .map_err(|e| HarnessError::Video(e.to_string()))?;
        Ok(Self {
            options: options.render,
            stride,
            delay,
            encoder,
            pending: None,
            frames: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Steps between frames.
    pub fn stride(&self) -> usize {
        self.stride
    }

    fn write(&mut self, rgb: &[u8], delay: u16) -> Result<(), HarnessError> {
        let frame = gif::Frame {
            width: self.options.width as u16,
            height: self.options.height as u16,
            delay,
            buffer: std::borrow::Cow::Owned(indices(rgb)),
            ..gif::Frame::default()
        };
        self.encoder
            .write_frame(&frame)
            .map_err(|e| HarnessError::Video(e.to_string()))?;
        self.frames += 1;
        Ok(())
    }

    /// The finished GIF.
    pub fn into_bytes(self) -> Result<Vec<u8>, HarnessError> {
        self.encoder
            .into_inner()
            .map_err(|e| HarnessError::Video(e.to_string()))
    }
}

impl EpisodeObserver for GifRecorder {
    fn observe(&mut self, world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        if world.step_index() % self.stride != 0 {
            return Ok(());
        }
        if let Some(previous) = self.pending.take() {
            self.write(&previous, self.delay)?;
        }
        self.pending = Some(render_rgb(world, &self.options, diagnostics.overlay().as_ref())?);
        Ok(())
    }

    fn finish(&mut self, world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        let last = match self.pending.take() {
            // The episode's last state, unless it was the last one sampled.
            Some(p) if world.step_index() % self.stride == 0 => p,
            Some(p) => {
                self.write(&p, self.delay)?;
                render_rgb(world, &self.options, diagnostics.overlay().as_ref())?
            }
            None => render_rgb(world, &self.options, diagnostics.overlay().as_ref())?,
        };
        self.write(&last, HOLD_LAST)
    }
}

/// Keeps the frame of one state of an episode: the first at or after `time`, or the last one.
#[derive(Debug)]
pub struct FrameGrabber {
    options: RenderOptions,
    time: f64,
    frame: Option<Vec<u8>>,
}

impl FrameGrabber {
    /// Grabs the state at `time`, s (rejects a bad size or span, or a time that is not finite).
    pub fn new(options: &RenderOptions, time: f64) -> Result<Self, HarnessError> {
        options.validate()?;
        if !time.is_finite() {
            return Err(HarnessError::Video(format!("frame time {time} is not finite")));
        }
        Ok(Self {
            options: *options,
            time,
            frame: None,
        })
    }

    /// The frame grabbed (`width x height x 3` RGB bytes), once the episode has run.
    pub fn frame(&self) -> Option<&[u8]> {
        self.frame.as_deref()
    }
}

impl EpisodeObserver for FrameGrabber {
    fn observe(&mut self, world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        if self.frame.is_none() && world.time() >= self.time - 1e-9 {
            self.frame = Some(render_rgb(world, &self.options, diagnostics.overlay().as_ref())?);
        }
        Ok(())
    }

    fn finish(&mut self, world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        if self.frame.is_none() {
            self.frame = Some(render_rgb(world, &self.options, diagnostics.overlay().as_ref())?);
        }
        Ok(())
    }
}

// Every index fits a byte: the renderer's colours and the cube.
const _: () = assert!(PALETTE.len() + 216 <= 256);

/// The palette: the renderer's colours, then a 6x6x6 cube.
fn palette() -> Vec<[u8; 3]> {
    let mut p: Vec<[u8; 3]> = PALETTE.to_vec();
    for r in 0..6u8 {
        for g in 0..6u8 {
            for b in 0..6u8 {
                p.push([r * 51, g * 51, b * 51]);
            }
        }
    }
    p
}

fn palette_bytes() -> Vec<u8> {
    palette().concat()
}

/// Palette indices of an RGB frame: exact for the renderer's colours, else the nearest cube colour.
fn indices(rgb: &[u8]) -> Vec<u8> {
    let named = PALETTE.len();
    rgb.chunks_exact(3)
        .map(|px| {
            if let Some(i) = PALETTE.iter().position(|c| c == px) {
                return i as u8;
            }
            let level = |v: u8| ((v as u16 + 25) / 51) as usize;
            (named + 36 * level(px[0]) + 6 * level(px[1]) + level(px[2])) as u8
        })
        .collect()
}

/// Runs one episode of policy `name` on `seed` and writes it as a GIF to `path` (a temporary
/// file, then a rename). Returns the episode's row and the number of frames.
pub fn write_episode_video(
    tools: &Toolbox,
    name: &str,
    eps: Option<f64>,
    params: &[(String, f64)],
    seed: u64,
    options: &VideoOptions,
    path: &Path,
) -> Result<(EpisodeRow, usize), HarnessError> {
    let mut policy = tools.policy_with(name, eps, params)?;
    let (row, frames) = run_recorded(
        &tools.config,
        policy.as_mut(),
        eps.unwrap_or(f64::NAN),
        seed,
        None,
        Some((options, path)),
        None,
    )?;
    Ok((row, frames.unwrap_or(0)))
}

/// Runs one episode of `policy` on `seed`, recording it into `recording` if given and writing
/// it as a GIF if `video` names the options and the file. Returns the row and the frame count.
pub fn run_recorded(
    cfg: &confmerge_env::ScenarioConfig,
    policy: &mut dyn confmerge_baselines::MergePolicy,
    eps: f64,
    seed: u64,
    recording: Option<&mut confmerge_env::Recording>,
    video: Option<(&VideoOptions, &Path)>,
    still: Option<&mut FrameGrabber>,
) -> Result<(EpisodeRow, Option<usize>), HarnessError> {
    let mut gif = match video {
        Some((options, path)) => {
            check_gif_path(path)?;
            Some(GifRecorder::new(options, cfg.dt)?)
        }
        None => None,
    };
    let mut observers: Vec<&mut dyn EpisodeObserver> = Vec::new();
    if let Some(r) = recording {
        observers.push(r);
    }
    if let Some(g) = gif.as_mut() {
        observers.push(g);
    }
    if let Some(f) = still {
        observers.push(f);
    }
    let (row, _) = run_episode(cfg, policy, eps, seed, &mut observers)?;
    let frames = match (gif, video) {
        (Some(g), Some((_, path))) => {
            let frames = g.frames();
            write_file(path, &g.into_bytes()?)?;
            Some(frames)
        }
        _ => None,
    };
    Ok((row, frames))
}

/// Only `.gif` is written (see the module doc for `.mp4`).
pub fn check_gif_path(path: &Path) -> Result<(), HarnessError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("gif") => Ok(()),
        _ => Err(HarnessError::Video(format!(
            "{} is not a .gif: videos are GIFs (convert one with `ffmpeg -i episode.gif episode.mp4`)",
            path.display()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_renderers_colours_are_exact_and_others_go_to_the_nearest_cube_colour() {
        let p = palette();
        assert!(p.len() <= 256);
        for (i, c) in PALETTE.iter().enumerate() {
            assert_eq!(indices(c)[0] as usize, i);
        }
        let i = indices(&[200, 10, 130])[0] as usize;
        assert_eq!(p[i], [204, 0, 153]);
    }

    #[test]
    fn bad_options_are_typed_errors() {
        let bad_fps = VideoOptions {
            fps: 0.0,
            ..VideoOptions::default()
        };
        assert!(matches!(GifRecorder::new(&bad_fps, 0.1), Err(HarnessError::Video(_))));
        let bad_size = VideoOptions {
            render: RenderOptions::sized(5, 5),
            ..VideoOptions::default()
        };
        assert!(matches!(GifRecorder::new(&bad_size, 0.1), Err(HarnessError::Env(_))));
        assert!(check_gif_path(Path::new("a.mp4")).is_err());
        assert!(check_gif_path(Path::new("a.GIF")).is_ok());
    }

    #[test]
    fn the_stride_keeps_the_video_in_real_time() {
        for (fps, dt, stride, delay) in [
            (10.0, 0.1, 1, 10),
            (5.0, 0.1, 2, 20),
            (50.0, 0.1, 1, 10),
            (4.0, 0.1, 3, 30),
        ] {
            let r = GifRecorder::new(
                &VideoOptions {
                    fps,
                    ..VideoOptions::default()
                },
                dt,
            )
            .unwrap();
            assert_eq!((r.stride, r.delay), (stride, delay), "fps {fps}");
        }
    }
}
