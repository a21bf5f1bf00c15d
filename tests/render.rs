//! `ptn render` for real: MuJoCo's renderer through EGL (Mesa's software rasteriser here),
//! trained policies from the model zoo, every output form decoded back, and every refusal.

mod common;

use std::fs::File;
use std::path::Path;
use std::process::{Command, Output};

fn ptn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ptn"))
}

fn zoo(entry: &str) -> String {
    common::repo_root()
        .join("results/reproduce/zoo")
        .join(format!("{entry}.safetensors"))
        .to_string_lossy()
        .into_owned()
}

fn render(weights: &str, out: &Path, extra: &[&str]) -> Output {
    ptn()
        .args(["render", "--weights", weights, "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// (return, steps, frames) of each "episode i: return R in L steps, F frames" line.
fn frames_reported(output: &Output) -> Vec<(f64, usize, usize)> {
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .filter_map(|l| {
            let rest = l.strip_prefix("episode ")?.split_once(": return ")?.1;
            let (ret, rest) = rest.split_once(" in ")?;
            let (steps, rest) = rest.split_once(" steps, ")?;
            let frames = rest.strip_suffix(" frames")?;
            Some((ret.parse().ok()?, steps.parse().ok()?, frames.parse().ok()?))
        })
        .collect()
}

fn succeeded(output: &Output) {
    assert!(
        output.status.success(),
        "ptn render failed ({}):\n{}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

/// A trained Walker2d planned with the tree policy, as a GIF: it decodes to 320×240 frames, as
/// many as the command says, that change as the walker moves (not one blank picture).
#[test]
fn a_trained_walker_renders_as_a_gif_of_moving_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("walker.gif");
    let output = render(
        &zoo("Walker2d-v4-ptn-s0"),
        &out,
        &["--policy", "tree", "--max-steps", "60"],
    );
    succeeded(&output);
    let reported = frames_reported(&output);
    assert_eq!(reported.len(), 1, "{output:?}");
    let (_, steps, frames) = reported[0];
    assert_eq!(steps, 60);
    // Walker2d steps 0.008 s: 30 fps draws every 4th step, 0, 4, …, 60.
    assert_eq!(frames, 16);

    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options.read_info(File::open(&out).unwrap()).unwrap();
    assert_eq!((decoder.width(), decoder.height()), (320, 240));
    let mut decoded = Vec::new();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!(
            frame.delay, 3,
            "centiseconds per frame (4 steps of 0.008 s)"
        );
        decoded.push(frame.buffer.to_vec());
    }
    assert_eq!(decoded.len(), frames);
    let distinct_colours = |f: &[u8]| {
        let mut c: Vec<&[u8]> = f.chunks(4).collect();
        c.sort();
        c.dedup();
        c.len()
    };
    assert!(
        distinct_colours(&decoded[0]) > 16,
        "a scene, not a blank frame"
    );
    let changed = decoded[0]
        .iter()
        .zip(decoded.last().unwrap())
        .filter(|(a, b)| a != b)
        .count();
    assert!(changed > 1000, "the walker moved: {changed} bytes changed");
}

/// A frame rate a GIF cannot play (its frames last at least 2 cs) draws fewer frames, each
/// shown as long as it stands for, and says the rate the video plays at.
#[test]
fn a_gif_faster_than_gif_allows_says_what_it_plays_at() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fast.gif");
    let output = render(
        &zoo("Hopper-v4-ppo-s0"),
        &out,
        &["--policy", "mean", "--fps", "125", "--max-steps", "12"],
    );
    succeeded(&output);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--fps 125: the video plays at 50.0 fps, as a GIF frame lasts at least"),
        "{stderr}"
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("at 50.0 fps"), "{stdout}");
    // Every 3rd of Hopper's 0.008 s steps (0.024 s apart), not every step at 2.5× slowed.
    assert_eq!(frames_reported(&output)[0].2, 5, "steps 0, 3, 6, 9, 12");
    let mut decoder = gif::DecodeOptions::new()
        .read_info(File::open(&out).unwrap())
        .unwrap();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!(frame.delay, 2);
    }
}

/// PNG frames into a folder and an MP4 through ffmpeg, from PPO's and PPN's zoo policies with
/// the mean and sample policies; two episodes give two sets of frames.
#[test]
fn frames_and_mp4_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let frames_dir = dir.path().join("frames");
    let output = render(
        &zoo("InvertedPendulum-v4-ppo-s0"),
        &frames_dir,
        &["--policy", "mean", "--episodes", "2", "--max-steps", "30"],
    );
    succeeded(&output);
    let reported = frames_reported(&output);
    assert_eq!(reported.len(), 2);
    let total: usize = reported.iter().map(|r| r.2).sum();
    let mut pngs: Vec<_> = std::fs::read_dir(&frames_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    pngs.sort();
    assert_eq!(pngs.len(), total);
    let decoder = png::Decoder::new(std::io::BufReader::new(File::open(&pngs[0]).unwrap()));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (320, 240));

    // An extension's case does not matter.
    let upper = dir.path().join("PENDULUM.GIF");
    let output = render(
        &zoo("InvertedPendulum-v4-ppo-s0"),
        &upper,
        &["--policy", "mean", "--max-steps", "5"],
    );
    succeeded(&output);
    let gif = gif::DecodeOptions::new()
        .read_info(File::open(&upper).unwrap())
        .unwrap();
    assert_eq!((gif.width(), gif.height()), (320, 240));

    let mp4 = dir.path().join("swimmer.mp4");
    let output = render(
        &zoo("Swimmer-v4-ppn-s0"),
        &mp4,
        &[
            "--policy",
            "sample",
            "--max-steps",
            "40",
            "--width",
            "160",
            "--height",
            "120",
        ],
    );
    succeeded(&output);
    let probe = common::succeed(
        Command::new("ffprobe")
            .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
            .args([
                "-show_entries",
                "stream=width,height,nb_read_frames",
                "-of",
                "csv=p=0",
            ])
            .arg(&mp4),
    );
    let frames = frames_reported(&output)[0].2;
    assert_eq!(
        String::from_utf8_lossy(&probe.stdout).trim(),
        format!("160,120,{frames}")
    );
}

/// Each bad request ends with an error naming what is wrong and leaves no output behind.
#[test]
fn bad_requests_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &str, Vec<&str>, &str); 8] = [
        (
            "InvertedPendulum-v4-ppo-s0",
            "a.avi",
            vec!["--policy", "mean"],
            ".avi is not an output",
        ),
        (
            "InvertedPendulum-v4-ppo-s0",
            "b.gif",
            vec!["--policy", "tree"],
            "no transition model",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "c.gif",
            vec!["--width", "5000"],
            "offscreen buffer",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "d.mp4",
            vec!["--width", "161", "--height", "120"],
            "even width",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "e.gif",
            vec!["--policy", "greedy"],
            "unknown policy 'greedy'",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "g.gif",
            vec!["--depth", "0"],
            "at least 1",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "h.gif",
            vec!["--lambda", "2"],
            "--lambda must lie in [0, 1], got 2",
        ),
        (
            "Walker2d-v4-ppn-s0",
            "i.gif",
            vec!["--fps", "0"],
            "--fps must be positive",
        ),
    ];
    for (entry, name, extra, needle) in cases {
        let out = dir.path().join(name);
        let output = render(&zoo(entry), &out, &extra);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{name}: accepted");
        assert!(stderr.contains(needle), "{name}: {stderr}");
        assert!(!out.exists(), "{name}: left {}", out.display());
        // Nor does it announce a render it then refuses.
        assert!(
            output.stdout.is_empty(),
            "{name}: {}",
            String::from_utf8_lossy(&output.stdout)
        );
    }
    let output = render("/nonexistent/run", &dir.path().join("f.gif"), &[]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("/nonexistent/run"));
}

/// An output path that another kind of thing holds (a folder named like a video, a file where
/// frames would go) is refused before any episode, and left as it was.
#[test]
fn an_output_path_taken_by_the_other_kind_is_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("taken.gif");
    std::fs::create_dir(&folder).unwrap();
    let file = dir.path().join("frames");
    std::fs::write(&file, "kept").unwrap();
    for (out, needle) in [(&folder, "is a folder"), (&file, "is a file")] {
        let output = render(
            &zoo("InvertedPendulum-v4-ppo-s0"),
            out,
            &["--policy", "mean"],
        );
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{}: accepted", out.display());
        assert!(stderr.contains(needle), "{}: {stderr}", out.display());
        assert!(
            output.stdout.is_empty(),
            "{}: rendered first: {}",
            out.display(),
            String::from_utf8_lossy(&output.stdout)
        );
    }
    assert_eq!(std::fs::read_dir(&folder).unwrap().count(), 0);
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "kept");
}

/// Without a usable EGL (here: glvnd given no vendor library), the command says what rendering
/// needs instead of crashing.
#[test]
fn without_egl_the_command_says_what_it_needs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.gif");
    let output = ptn()
        .args(["render", "--weights", &zoo("Walker2d-v4-ppn-s0"), "--out"])
        .arg(&out)
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent.json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(
        stderr.contains("no OpenGL context") && stderr.contains("libegl"),
        "{stderr}"
    );
    assert!(!out.exists());
}

/// A render that fails after its output is opened (here: at the first caption, for want of a
/// font) leaves an earlier file of that name as it was and no partial file beside it; a
/// folder that holds an earlier render's frames is refused, as new frames would mix with them.
#[test]
fn a_failed_render_leaves_an_earlier_output_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("old.gif");
    std::fs::write(&out, b"an earlier render").unwrap();
    let output = ptn()
        .args(["render", "--weights", &zoo("Walker2d-v4-ppn-s0"), "--out"])
        .arg(&out)
        .env("PTN_FONT", "/nonexistent.ttf")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(stderr.contains("font /nonexistent.ttf"), "{stderr}");
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier render");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["old.gif"], "a partial file was left");

    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    std::fs::write(frames.join("frame-000000.png"), b"earlier").unwrap();
    let output = render(&zoo("Walker2d-v4-ppn-s0"), &frames, &[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(
        stderr.contains("already holds frames of an earlier render"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(frames.join("frame-000000.png")).unwrap(),
        b"earlier"
    );
}

/// SIGTERM mid-render (a GIF, and an MP4 with its ffmpeg) stops at the next step and removes
/// the unfinished file: nothing is left in the folder, and the command says it was stopped.
#[test]
fn a_render_stopped_by_sigterm_leaves_no_partial_file() {
    for name in ["stopped.gif", "stopped.mp4"] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = ptn()
            .args([
                "render",
                "--weights",
                &zoo("Hopper-v4-ppo-s0"),
                "--policy",
                "mean",
            ])
            .args(["--episodes", "20", "--out"])
            .arg(dir.path().join(name))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        while std::fs::read_dir(dir.path()).unwrap().next().is_none() {
            assert!(
                std::time::Instant::now() < deadline,
                "{name}: no partial file"
            );
            if let Some(status) = child.try_wait().unwrap() {
                let mut stderr = String::new();
                std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr)
                    .unwrap();
                panic!("{name}: ended before its first frame ({status}): {stderr}");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        common::send_signal(child.id(), "TERM");
        let status = common::exit_within(&mut child, 60, || format!("render {name}"));
        let mut stderr = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
        assert!(!status.success(), "{name}: {stderr}");
        assert!(stderr.contains("stopped on request"), "{name}: {stderr}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert!(left.is_empty(), "{name}: left {left:?}");
    }
}
