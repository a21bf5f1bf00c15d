//! Learning-curve figures (PNG) drawn with plotters. Text uses the DejaVu Sans font that
//! `deploy/setup.sh` lays out (`PTN_FONT`), so no system fonts are needed.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result, bail};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// One line of a figure.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Draw thin and faint (raw data behind a smoothed line).
    pub faint: bool,
}

/// Makes the DejaVu Sans font plotters' "sans-serif" (once per process), for every text drawn.
pub fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = std::env::var("PTN_FONT")
                .ok()
                .or_else(|| option_env!("PTN_FONT").map(str::to_owned))
                .ok_or("no font configured: run deploy/setup.sh or set PTN_FONT to a .ttf file")?;
            let bytes = std::fs::read(&path)
                .map_err(|e| format!("font {path}: {e} (run deploy/setup.sh)"))?;
            plotters::style::register_font(
                "sans-serif",
                FontStyle::Normal,
                Box::leak(bytes.into_boxed_slice()),
            )
            .map_err(|_| format!("font {path} is not a usable TrueType font"))
        })
        .clone()
        .map_err(anyhow::Error::msg)
}

/// Moving average over a trailing window, for smoothing episode returns.
pub fn moving_average(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut sum = 0.0;
    points
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            sum += y;
            if i >= window {
                sum -= points[i - window].1;
            }
            (x, sum / (i + 1).min(window) as f64)
        })
        .collect()
}

type StepsChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;
type DrawResult = Result<(), Box<dyn std::error::Error>>;

type Area<'b> = DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>;

/// A chart against environment steps on `area`, its axes fitted to `extent` ((x, low, high)
/// triples; an error where there are none); `draw_series` draws into it, then the legend goes
/// at `legend`. `text` is the size of the title; labels are scaled from it.
fn steps_chart(
    area: &Area<'_>,
    title: &str,
    text: u32,
    y_label: &str,
    extent: impl Iterator<Item = (f64, f64, f64)>,
    legend: SeriesLabelPosition,
    draw_series: impl FnOnce(&mut StepsChart<'_, '_>) -> DrawResult,
) -> DrawResult {
    let (mut x_max, mut y_min, mut y_max) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for (x, low, high) in extent {
        x_max = x_max.max(x);
        y_min = y_min.min(low);
        y_max = y_max.max(high);
    }
    if y_min == f64::INFINITY {
        return Err(format!("no data to plot for {title}").into());
    }
    // An infinite axis would never finish placing its ticks.
    if ![x_max, y_min, y_max].iter().all(|v| v.is_finite()) {
        return Err(format!("{title}: a value to plot is not finite").into());
    }
    let pad = ((y_max - y_min) * 0.05).max(1e-3);
    let label = text * 16 / 26;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", text))
        .margin(16)
        .x_label_area_size(label * 3)
        .y_label_area_size(label * 9 / 2)
        .build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(y_label)
        .label_style(("sans-serif", label))
        .x_label_formatter(&|x| format!("{:.0}k", x / 1000.0))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .draw()?;
    draw_series(&mut chart)?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", label))
        .position(legend)
        .draw()?;
    Ok(())
}

/// A `width`×`height` PNG at `path` that `draw` fills.
fn figure(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> DrawResult,
) -> Result<()> {
    register_font()?;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    let result = (|| -> DrawResult {
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
        Ok(())
    })();
    result
        .map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
        .context("plotting")
}

/// Draws `series` against environment steps into a PNG at `path`.
pub fn learning_curve(path: &Path, title: &str, y_label: &str, series: &[Series]) -> Result<()> {
    let extent = series
        .iter()
        .flat_map(|s| s.points.iter().map(|&(x, y)| (x, y, y)));
    figure(path, (960, 600), |root| {
        steps_chart(
            root,
            title,
            26,
            y_label,
            extent,
            SeriesLabelPosition::LowerRight,
            |chart| {
                // Consecutive pairs (faint raw data, its smoothed line) share a colour.
                for (i, s) in series.iter().enumerate() {
                    let color = Palette99::pick(i / 2).to_rgba();
                    let style = if s.faint {
                        color.mix(0.3).stroke_width(1)
                    } else {
                        color.stroke_width(3)
                    };
                    let line =
                        chart.draw_series(LineSeries::new(s.points.iter().copied(), style))?;
                    if !s.faint {
                        line.label(&s.label).legend(move |(x, y)| {
                            PathElement::new([(x, y), (x + 24, y)], color.stroke_width(3))
                        });
                    }
                }
                Ok(())
            },
        )
    })
}

/// One line of a Figure 5-style plot: the mean over seeds with a ± std band around it.
pub struct Band {
    pub label: String,
    /// (environment step, mean, standard deviation).
    pub points: Vec<(f64, f64, f64)>,
}

/// Draws each band as a dark mean line over a shaded region one std above and below it.
fn draw_bands(
    area: &Area<'_>,
    title: &str,
    text: u32,
    y_label: &str,
    bands: &[Band],
) -> DrawResult {
    let extent = bands
        .iter()
        .flat_map(|b| b.points.iter().map(|&(x, m, s)| (x, m - s, m + s)));
    steps_chart(
        area,
        title,
        text,
        y_label,
        extent,
        SeriesLabelPosition::UpperLeft,
        |chart| {
            for (i, band) in bands.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                let upper = band.points.iter().map(|&(x, m, s)| (x, m + s));
                let lower = band.points.iter().rev().map(|&(x, m, s)| (x, m - s));
                chart.draw_series(std::iter::once(Polygon::new(
                    upper.chain(lower).collect::<Vec<_>>(),
                    color.mix(0.2).filled(),
                )))?;
                chart
                    .draw_series(LineSeries::new(
                        band.points.iter().map(|&(x, m, _)| (x, m)),
                        color.stroke_width(3),
                    ))?
                    .label(&band.label)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 24, y)], color.stroke_width(3))
                    });
            }
            Ok(())
        },
    )
}

/// One band figure (mean ± std lines against steps) as a PNG at `path`.
pub fn band_figure(path: &Path, title: &str, y_label: &str, bands: &[Band]) -> Result<()> {
    figure(path, (960, 600), |root| {
        draw_bands(root, title, 26, y_label, bands)
    })
}

/// Band figures side by side, four to a row (Figure 5's eight tasks as two rows), each
/// panel with its own axes, under one `title`.
pub fn band_panels(
    path: &Path,
    title: &str,
    y_label: &str,
    panels: &[(String, Vec<Band>)],
) -> Result<()> {
    if panels.is_empty() {
        bail!("no data to plot for {}", path.display());
    }
    let columns = panels.len().min(4);
    let rows = panels.len().div_ceil(4);
    let size = (480 * columns as u32, 360 * rows as u32 + 48);
    figure(path, size, |root| {
        let root = root.titled(title, ("sans-serif", 26))?;
        for (area, (name, bands)) in root.split_evenly((rows, columns)).iter().zip(panels) {
            draw_bands(area, name, 20, y_label, bands)?;
        }
        Ok(())
    })
}

/// One bar of a grouped bar chart: mean ± std, drawn hatched-light when it is a reference
/// (e.g. the paper's figure) rather than a measurement.
pub struct Bar {
    pub label: String,
    pub mean: f64,
    pub std: f64,
    pub reference: bool,
}

/// Grouped bars with ± std whiskers, one group per panel (tasks have incomparable scales, so
/// each group gets its own y axis), laid out side by side; each panel's legend names its bars.
pub fn bar_panels(path: &Path, title: &str, groups: &[(String, Vec<Bar>)]) -> Result<()> {
    register_font()?;
    if groups.is_empty() {
        bail!("no data to plot for {}", path.display());
    }
    // An infinite axis would never finish placing its ticks. Checked before the file is made.
    for (name, bars) in groups {
        let finite =
            |b: &&Bar| (b.mean - b.std).is_finite() && ((b.mean + b.std) * 1.45).is_finite();
        if let Some(bar) = bars.iter().find(|b| !finite(b)) {
            bail!(
                "drawing {}: {name}, {}: {:e} ± {:e} is not a finite bar",
                path.display(),
                bar.label,
                bar.mean,
                bar.std
            );
        }
    }
    let width = (440 * groups.len() as u32).max(720);
    let root = BitMapBackend::new(path, (width, 560)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 24))?;
        let panels = root.split_evenly((1, groups.len()));
        for (panel, (name, bars)) in panels.iter().zip(groups) {
            let top = bars.iter().map(|b| b.mean + b.std).fold(1.0f64, f64::max);
            let bottom = bars.iter().map(|b| b.mean - b.std).fold(0.0f64, f64::min);
            let mut chart = ChartBuilder::on(panel)
                .caption(name, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(8)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..bars.len() as f64, bottom..top * 1.45)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(0)
                .y_desc("return")
                .label_style(("sans-serif", 14))
                .y_label_formatter(&|y| format!("{y:.0}"))
                .draw()?;
            for (i, bar) in bars.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                let fill = if bar.reference {
                    color.mix(0.35)
                } else {
                    color
                };
                let x = i as f64;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x + 0.1, 0.0), (x + 0.9, bar.mean)],
                        fill.filled(),
                    )))?
                    .label(&bar.label)
                    .legend(move |(x, y)| {
                        Rectangle::new([(x, y - 6), (x + 16, y + 6)], fill.filled())
                    });
                chart.draw_series(std::iter::once(PathElement::new(
                    [(x + 0.5, bar.mean - bar.std), (x + 0.5, bar.mean + bar.std)],
                    BLACK.stroke_width(2),
                )))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .position(SeriesLabelPosition::UpperLeft)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw()
        .map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
        .context("plotting")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_uses_a_trailing_window() {
        let pts = [(0.0, 1.0), (1.0, 3.0), (2.0, 5.0), (3.0, 7.0)];
        assert_eq!(
            moving_average(&pts, 2),
            vec![(0.0, 1.0), (1.0, 2.0), (2.0, 4.0), (3.0, 6.0)]
        );
    }

    #[test]
    fn writes_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        let raw: Vec<(f64, f64)> = (0..50)
            .map(|i| (i as f64 * 100.0, (i as f64).sin() * 10.0 + i as f64))
            .collect();
        let series = [
            Series {
                label: "return".into(),
                points: raw.clone(),
                faint: true,
            },
            Series {
                label: "return (mean of 20)".into(),
                points: moving_average(&raw, 20),
                faint: false,
            },
        ];
        learning_curve(&path, "test", "episode return", &series).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(
            bytes.len() > 5_000,
            "a drawn figure, not an empty canvas: {} bytes",
            bytes.len()
        );
    }

    /// An infinite value (a spread that overflowed) is refused by name: plotted, its axis
    /// never finished placing ticks.
    #[test]
    fn a_value_that_is_not_finite_is_refused_not_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let bars = vec![Bar {
            label: "ppo".into(),
            mean: 5e199,
            std: f64::INFINITY,
            reference: false,
        }];
        let err = bar_panels(
            &dir.path().join("b.png"),
            "bars",
            &[("Hopper-v4".into(), bars)],
        )
        .unwrap_err();
        assert!(
            format!("{err:#}").contains("Hopper-v4, ppo: 5e199 ± inf is not a finite bar"),
            "{err:#}"
        );
        assert!(!dir.path().join("b.png").exists(), "no figure begun");
        let bands = [Band {
            label: "ptn".into(),
            points: vec![(0.0, 1.0, 0.5), (1e4, 2.0, f64::INFINITY)],
        }];
        let err = band_figure(&dir.path().join("c.png"), "bands", "return", &bands).unwrap_err();
        assert!(format!("{err:#}").contains("not finite"), "{err:#}");
    }

    #[test]
    fn draws_bands_and_bars() {
        let dir = tempfile::tempdir().unwrap();
        let bands = [Band {
            label: "ptn".into(),
            points: (0..20)
                .map(|i| (i as f64 * 1e4, i as f64 * 10.0, 5.0))
                .collect(),
        }];
        let band_path = dir.path().join("band.png");
        band_figure(&band_path, "bands", "return", &bands).unwrap();
        let panels: Vec<(String, Vec<Band>)> = (0..8)
            .map(|i| {
                let points = bands[0]
                    .points
                    .iter()
                    .map(|&(x, m, s)| (x, m * i as f64, s));
                (
                    format!("task {i}"),
                    vec![Band {
                        label: "ptn".into(),
                        points: points.collect(),
                    }],
                )
            })
            .collect();
        let panels_path = dir.path().join("panels.png");
        band_panels(&panels_path, "eight", "return", &panels).unwrap();
        let bars = vec![
            Bar {
                label: "ppo".into(),
                mean: 100.0,
                std: 10.0,
                reference: false,
            },
            Bar {
                label: "paper".into(),
                mean: 150.0,
                std: 20.0,
                reference: true,
            },
        ];
        let bar_path = dir.path().join("bars.png");
        bar_panels(&bar_path, "bars", &[("Hopper-v4".into(), bars)]).unwrap();
        for path in [band_path, bar_path, panels_path.clone()] {
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(&bytes[1..4], b"PNG");
            assert!(
                bytes.len() > 5_000,
                "{}: {} bytes",
                path.display(),
                bytes.len()
            );
        }
        assert!(band_figure(&dir.path().join("e.png"), "empty", "return", &[]).is_err());
        assert!(bar_panels(&dir.path().join("e.png"), "empty", &[]).is_err());
        assert!(band_panels(&dir.path().join("e.png"), "empty", "return", &[]).is_err());
        let mut header = [0u8; 24];
        std::io::Read::read_exact(&mut std::fs::File::open(&panels_path).unwrap(), &mut header)
            .unwrap();
        let (w, h) = (
            u32::from_be_bytes(header[16..20].try_into().unwrap()),
            u32::from_be_bytes(header[20..24].try_into().unwrap()),
        );
        assert_eq!((w, h), (1920, 768), "four panels to a row, two rows");
    }
}
