//! Where rendered frames go, by the output path: `.gif` (always), `.mp4` (through `ffmpeg` on
//! the PATH), or a folder of `frame-000000.png` files.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};

pub trait FrameSink {
    /// One width × height RGB frame, row-major, top row first.
    fn frame(&mut self, rgb: &[u8]) -> Result<()>;
    /// Completes the file(s).
    fn finish(self: Box<Self>) -> Result<()>;
}

/// The sink for `path`, for frames `seconds` apart. A file is written beside `path` and
/// takes its name only once complete, so a render that fails leaves an earlier file there as
/// it was.
pub fn open_sink(path: &Path, width: u32, height: u32, seconds: f64) -> Result<Box<dyn FrameSink>> {
    match extension(path).as_deref() {
        Some(ext @ ("gif" | "mp4")) => {
            // Found now, not by the rename after the last episode.
            if path.is_dir() {
                bail!(
                    "--out {} is a folder; give a new file name for the .{ext}",
                    path.display()
                );
            }
            let partial = Partial::beside(path, ext);
            let inner: Box<dyn FrameSink> = if ext == "gif" {
                Box::new(Gif::create(&partial.path, width, height, seconds)?)
            } else {
                Box::new(Mp4::spawn(&partial.path, width, height, seconds)?)
            };
            Ok(Box::new(Renamed {
                inner,
                partial,
                target: path.to_owned(),
            }))
        }
        Some(other) => bail!(
            "--out {}: .{other} is not an output this writes; give a .gif, a .mp4 or a folder",
            path.display()
        ),
        None => Ok(Box::new(Frames::create(path, width, height)?)),
    }
}

/// `path`'s extension in lower case (`X.GIF` is a GIF).
fn extension(path: &Path) -> Option<String> {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
}

/// A file being written under a temporary name, removed unless it was completed.
struct Partial {
    path: PathBuf,
    done: bool,
}

impl Partial {
    fn beside(target: &Path, ext: &str) -> Partial {
        let stem = target
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("render");
        let name = format!(".{stem}.partial-{}.{ext}", std::process::id());
        Partial {
            path: target.with_file_name(name),
            done: false,
        }
    }
}

impl Drop for Partial {
    fn drop(&mut self) {
        if !self.done {
            let _ = fs::remove_file(&self.path);
        }
    }
}

/// A file sink that renames its finished file to the target.
struct Renamed {
    inner: Box<dyn FrameSink>,
    partial: Partial,
    target: PathBuf,
}

impl FrameSink for Renamed {
    fn frame(&mut self, rgb: &[u8]) -> Result<()> {
        self.inner.frame(rgb)
    }

    fn finish(mut self: Box<Self>) -> Result<()> {
        self.inner.finish()?;
        fs::rename(&self.partial.path, &self.target).with_context(|| {
            format!(
                "renaming {} to {}",
                self.partial.path.display(),
                self.target.display()
            )
        })?;
        self.partial.done = true;
        Ok(())
    }
}

/// GIF's delay for frames `seconds` apart: whole centiseconds, and at least 2, as players
/// slow shorter frames down to 10 cs.
fn gif_delay(seconds: f64) -> u16 {
    (seconds * 100.0).round().clamp(2.0, f64::from(u16::MAX)) as u16
}

/// The seconds each frame of `path`'s video lasts when frames are `seconds` apart: a GIF
/// rounds to its delays, the other outputs keep the spacing (so frames 0 s apart last the
/// format's shortest frame).
pub fn shown_seconds(path: &Path, seconds: f64) -> f64 {
    match extension(path).as_deref() {
        Some("gif") => f64::from(gif_delay(seconds)) / 100.0,
        _ => seconds,
    }
}

struct Gif {
    encoder: gif::Encoder<BufWriter<File>>,
    width: u16,
    height: u16,
    /// Centiseconds per frame (GIF's unit).
    delay: u16,
}

impl Gif {
    fn create(path: &Path, width: u32, height: u32, seconds: f64) -> Result<Gif> {
        let (w, h) = (u16::try_from(width)?, u16::try_from(height)?);
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = gif::Encoder::new(BufWriter::new(file), w, h, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        Ok(Gif {
            encoder,
            width: w,
            height: h,
            delay: gif_delay(seconds),
        })
    }
}

impl FrameSink for Gif {
    fn frame(&mut self, rgb: &[u8]) -> Result<()> {
        // A palette of its own per frame (NeuQuant at speed 10: good colours, quick).
        let mut frame = gif::Frame::from_rgb_speed(self.width, self.height, rgb, 10);
        frame.delay = self.delay;
        self.encoder.write_frame(&frame)?;
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<()> {
        self.encoder.into_inner()?.flush()?;
        Ok(())
    }
}

/// Raw RGB frames piped into `ffmpeg`, encoded as H.264 in yuv420p (what players take).
struct Mp4 {
    /// `None` once finished; an unfinished encoder is killed on drop, so that it writes no
    /// file after the render gave up on it.
    child: Option<Child>,
    path: PathBuf,
}

impl Drop for Mp4 {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Mp4 {
    fn spawn(path: &Path, width: u32, height: u32, seconds: f64) -> Result<Mp4> {
        if width % 2 == 1 || height % 2 == 1 {
            bail!("an MP4 (yuv420p) needs an even width and height, got {width}×{height}");
        }
        let child = Command::new("ffmpeg")
            .args([
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
            ])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-r", &format!("{:.4}", 1.0 / seconds), "-i", "-"])
            .args(["-pix_fmt", "yuv420p", "-c:v", "libx264"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                anyhow::anyhow!(
                    "an MP4 needs ffmpeg on the PATH ({e}; Debian: apt-get install ffmpeg); \
                     a .gif or a folder of PNG frames needs nothing"
                )
            })?;
        Ok(Mp4 {
            child: Some(child),
            path: path.to_owned(),
        })
    }
}

impl FrameSink for Mp4 {
    fn frame(&mut self, rgb: &[u8]) -> Result<()> {
        let stdin = self
            .child
            .as_mut()
            .and_then(|c| c.stdin.as_mut())
            .context("ffmpeg's input is closed")?;
        stdin.write_all(rgb).context("ffmpeg stopped taking frames")
    }

    fn finish(mut self: Box<Self>) -> Result<()> {
        let mut child = self.child.take().context("ffmpeg was finished already")?;
        drop(child.stdin.take());
        let output = child.wait_with_output()?;
        if !output.status.success() {
            bail!(
                "ffmpeg could not write {} ({}): {}",
                self.path.display(),
                output.status,
                String::from_utf8_lossy(&output.stderr).trim()
            );
        }
        Ok(())
    }
}

struct Frames {
    dir: PathBuf,
    width: u32,
    height: u32,
    next: usize,
}

impl Frames {
    fn create(dir: &Path, width: u32, height: u32) -> Result<Frames> {
        if dir.exists() && !dir.is_dir() {
            bail!(
                "--out {} is a file; give a folder for PNG frames, or a name ending .gif or .mp4",
                dir.display()
            );
        }
        // Frames written over an earlier render's would leave its later ones behind, mixed in.
        let held = fs::read_dir(dir).into_iter().flatten().flatten().any(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with("frame-") && n.ends_with(".png"))
        });
        if held {
            bail!(
                "--out {} already holds frames of an earlier render; give a new or empty folder",
                dir.display()
            );
        }
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Frames {
            dir: dir.to_owned(),
            width,
            height,
            next: 0,
        })
    }
}

impl FrameSink for Frames {
    fn frame(&mut self, rgb: &[u8]) -> Result<()> {
        let path = self.dir.join(format!("frame-{:06}.png", self.next));
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = png::Encoder::new(BufWriter::new(file), self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.write_header()?.write_image_data(rgb)?;
        self.next += 1;
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<()> {
        Ok(())
    }
}
