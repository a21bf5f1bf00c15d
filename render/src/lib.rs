//! Episodes of a trained policy rendered offscreen with MuJoCo's own renderer: an OpenGL
//! context from EGL (Mesa's software rasteriser, llvmpipe, where there is no GPU, as
//! dm_control's and Gymnasium's `MUJOCO_GL=egl` do), each task's default camera from
//! Gymnasium's `*-v4` files, a caption with the step and the return so far, and frames written
//! as a GIF, an MP4 (through `ffmpeg`) or PNG files.

mod output;

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use plotters::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use ptn_plan::agent::{Agent, TestPolicy};
use ptn_tasks::{Assets, Env, TaskId};

use output::open_sink;

/// What to render.
#[derive(Clone, Debug)]
pub struct Options {
    pub episodes: usize,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// Frames per second of the video: every k-th environment step is drawn, k the step
    /// count closest to 1 / (fps × the task's dt).
    pub fps: f64,
    /// Stop an episode after this many steps (the task's own limit is 1000).
    pub max_steps: usize,
}

impl Default for Options {
    fn default() -> Options {
        Options {
            episodes: 1,
            seed: 0,
            width: 320,
            height: 240,
            fps: 30.0,
            max_steps: 1000,
        }
    }
}

/// What a render wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct Rendered {
    pub episodes: Vec<Episode>,
    /// The frame rate the video plays at: near the asked one where the task's step and the
    /// format allow it, else the fastest they do.
    pub fps: f64,
    /// Why `fps` is below the asked rate, where it is for more than rounding.
    pub limit: Option<String>,
}

/// One rendered episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub total_reward: f64,
    pub length: usize,
    pub frames: usize,
}

/// Gymnasium's `DEFAULT_CAMERA_CONFIG` of each `*-v4` task (trackbodyid, distance, lookat,
/// elevation), over the free camera it starts from (looking at the geoms' median at the
/// model's extent). Gymnasium leaves the camera free, so `trackbodyid` does nothing there and
/// a runner walks out of the picture; here a body given to track is followed.
fn default_camera(task: TaskId, env: &Env) -> MjvCamera {
    let model = env.model();
    let mut camera = MjvCamera::new_free(model);
    let (track, distance, lookat, elevation): (Option<usize>, f64, Option<[f64; 3]>, Option<f64>) =
        match task {
            TaskId::Hopper => (Some(2), 3.0, Some([0.0, 0.0, 1.15]), Some(-20.0)),
            TaskId::Walker2d => (Some(2), 4.0, Some([0.0, 0.0, 1.15]), Some(-20.0)),
            TaskId::HalfCheetah | TaskId::Ant => (Some(1), 4.0, None, None),
            TaskId::Humanoid => (Some(1), 4.0, Some([0.0, 0.0, 2.0]), Some(-20.0)),
            TaskId::Swimmer => (Some(1), model.ffi().stat.extent, None, None),
            TaskId::InvertedPendulum => (None, 2.04, None, None),
            TaskId::InvertedDoublePendulum => (None, 4.1225, Some([0.0, 0.0, 0.1225]), None),
        };
    if let Some(body) = track {
        camera.type_ = MjtCamera::mjCAMERA_TRACKING as i32;
        camera.trackbodyid = body as i32;
    }
    camera.distance = distance;
    if let Some(lookat) = lookat {
        camera.lookat = lookat;
    }
    if let Some(elevation) = elevation {
        camera.elevation = elevation;
    }
    camera
}

/// An offscreen renderer for `env`'s model, or an error that says what to install.
fn open_renderer(env: &Env, camera: MjvCamera, opts: &Options) -> Result<MjRenderer> {
    let global = &env.model().ffi().vis.global;
    let (max_w, max_h) = (global.offwidth as u32, global.offheight as u32);
    if opts.width == 0 || opts.height == 0 || opts.width > max_w || opts.height > max_h {
        bail!(
            "--width/--height: {}×{} is outside the model's offscreen buffer (1×1 to {max_w}×{max_h})",
            opts.width,
            opts.height
        );
    }
    MjRenderer::builder()
        .width(opts.width)
        .height(opts.height)
        .camera(camera)
        .build(env.model())
        .map_err(|e| {
            anyhow::anyhow!(
                "no OpenGL context for offscreen rendering ({e:?}): rendering needs EGL, e.g. \
                 Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri (software rendering \
                 without a GPU)"
            )
        })
}

/// Draws `text` on a dark strip along the top of an RGB frame.
fn caption(rgb: &mut [u8], width: u32, height: u32, text: &str) -> Result<()> {
    ptn_train::plot::register_font()?;
    let root = BitMapBackend::with_buffer(rgb, (width, height)).into_drawing_area();
    let strip = (height / 14).max(10) as i32;
    root.draw(&Rectangle::new(
        [(0, 0), (width as i32, strip)],
        RGBColor(20, 20, 20).mix(0.6).filled(),
    ))
    .map_err(|e| anyhow::anyhow!("drawing the caption: {e}"))?;
    root.draw(&Text::new(
        text.to_owned(),
        (4, 1),
        ("sans-serif", (strip - 2) as f64).into_font().color(&WHITE),
    ))
    .map_err(|e| anyhow::anyhow!("drawing the caption: {e}"))?;
    root.present()
        .map_err(|e| anyhow::anyhow!("drawing the caption: {e}"))?;
    Ok(())
}

/// Environment steps between frames: the count closest to 1 / (fps × dt), but at least 1
/// and at least the spacing of `out`'s format's shortest frame (which would otherwise play
/// slowed); with what held the frame rate below `fps`, where something did.
fn steps_per_frame(dt: f64, fps: f64, out: &Path) -> (usize, Option<String>) {
    let asked = ((1.0 / (fps * dt)).round() as usize).max(1);
    let shortest_frame = output::shown_seconds(out, 0.0);
    let shortest = (shortest_frame / dt - 1e-9).ceil() as usize;
    if shortest > asked {
        let limit = format!("a GIF frame lasts at least {shortest_frame} s");
        (shortest, Some(limit))
    } else if asked == 1 && 1.0 / dt < 0.95 * fps {
        (1, Some(format!("a frame comes at most every step, {dt} s")))
    } else {
        (asked, None)
    }
}

/// Runs `opts.episodes` fresh episodes of the agent's task with `policy` (actions clipped to
/// the box, as in evaluation) and writes every k-th step's frame, and each episode's last,
/// captioned with `label` (e.g. "Walker2d-v4 ptn π-Q d2 b5"), the step and the return so far, to `out` (`.gif`, `.mp4`, or a
/// folder of PNG frames). `started` is called once every option has been checked and the
/// renderer and the output are open, before the first episode.
pub fn render(
    agent: &Agent,
    policy: &TestPolicy,
    label: &str,
    opts: &Options,
    out: &Path,
    started: impl FnOnce() -> Result<()>,
) -> Result<Rendered> {
    ensure!(
        opts.fps > 0.0 && opts.fps.is_finite(),
        "--fps must be positive, got {}",
        opts.fps
    );
    let task = agent.cfg.env;
    let assets = Assets::locate()?;
    let mut env = Env::open(task, &assets, opts.seed)?;
    let camera = default_camera(task, &env);
    let mut renderer = open_renderer(&env, camera, opts)?;
    let (every, limit) = steps_per_frame(env.dt(), opts.fps, out);
    let seconds = every as f64 * env.dt();
    let mut sink = open_sink(out, opts.width, opts.height, seconds)?;
    started()?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5e4d);
    let (low, high) = (env.action_low().to_vec(), env.action_high().to_vec());
    let mut obs = vec![0.0; env.obs_dim()];
    let mut action = vec![0.0; env.act_dim()];
    let mut rgb = Vec::with_capacity((opts.width * opts.height * 3) as usize);
    let mut episodes = Vec::with_capacity(opts.episodes);
    for e in 0..opts.episodes {
        env.reset(&mut obs);
        let mut episode = Episode {
            total_reward: 0.0,
            length: 0,
            frames: 0,
        };
        let mut done = false;
        loop {
            // SIGTERM or Ctrl-C: the error drops the sink, which removes the unfinished file.
            if ptn_model::stop::requested() {
                return Err(ptn_model::stop::Stopped.into());
            }
            let last = done || episode.length >= opts.max_steps;
            if last || episode.length.is_multiple_of(every) {
                renderer.sync_data(env.data_mut())?;
                renderer.render()?;
                // One frame buffer for the whole video: the caption is drawn on a copy of
                // the renderer's pixels.
                rgb.clear();
                rgb.extend_from_slice(
                    renderer
                        .rgb_flat()
                        .context("the renderer gave no RGB frame")?,
                );
                let episode_no = if opts.episodes > 1 {
                    format!("  ep {}", e + 1)
                } else {
                    String::new()
                };
                let text = format!(
                    "{label}{episode_no}  step {}  return {:.1}",
                    episode.length, episode.total_reward
                );
                caption(&mut rgb, opts.width, opts.height, &text)?;
                // Ctrl-C reaches ffmpeg too, which may then refuse the frame first.
                sink.frame(&rgb)
                    .map_err(|err| match ptn_model::stop::requested() {
                        true => ptn_model::stop::Stopped.into(),
                        false => err,
                    })?;
                episode.frames += 1;
            }
            if last {
                break;
            }
            let acted = agent.act(&obs, policy, &mut rng)?;
            for (j, a) in acted.actions.iter().enumerate() {
                action[j] = f64::from(*a).clamp(low[j], high[j]);
            }
            let step = env.step(&action, &mut obs)?;
            episode.total_reward += step.reward;
            episode.length += 1;
            done = step.terminated || step.truncated;
        }
        episodes.push(episode);
    }
    sink.finish()?;
    Ok(Rendered {
        episodes,
        fps: 1.0 / output::shown_seconds(out, seconds),
        limit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_spaced_to_the_frame_rate() {
        // Hopper's step is 0.008 s: 30 fps draws every 4th step; a step longer than a
        // frame draws every step.
        let (gif, mp4) = (Path::new("a.gif"), Path::new("a.mp4"));
        assert_eq!(steps_per_frame(0.008, 30.0, gif), (4, None));
        assert_eq!(steps_per_frame(0.01, 25.0, mp4), (4, None));
        let every = |dt, fps, out| steps_per_frame(dt, fps, out).0;
        assert_eq!(every(0.05, 30.0, gif), 1);
        // A GIF frame lasts at least 2 cs: 125 fps of Hopper's steps would play at 50 fps,
        // 2.5× slowed, so it draws every 3rd step (a 2.4 cs spacing shown as 2 cs).
        let (k, limit) = steps_per_frame(0.008, 125.0, gif);
        assert_eq!(k, 3);
        assert!(limit.unwrap().contains("GIF frame lasts at least 0.02 s"));
        assert_eq!(output::shown_seconds(gif, 0.024), 0.02);
        // An MP4 can: every step, and no faster.
        assert_eq!(steps_per_frame(0.008, 125.0, mp4), (1, None));
        for fps in [200.0, 500.0] {
            let (k, limit) = steps_per_frame(0.008, fps, mp4);
            assert_eq!(k, 1);
            assert!(limit.unwrap().contains("at most every step, 0.008 s"));
        }
        // Rounding to whole steps is no limit: 45 fps draws every 3rd step, 41.7 fps.
        assert_eq!(steps_per_frame(0.008, 45.0, mp4), (3, None));
    }
}
