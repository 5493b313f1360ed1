//! PNG figures of experiment results (plotters). Text needs a TrueType font:
//! DejaVu Sans from the system (Debian's fonts-dejavu-core) or the file named
//! by PWFC_FONT. Without one, plots are skipped with a warning; the CSV and
//! tables are always written.

use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

static FONT: OnceLock<bool> = OnceLock::new();

pub(crate) fn font_ready() -> bool {
    *FONT.get_or_init(|| {
        let candidates = [
            std::env::var("PWFC_FONT").unwrap_or_default(),
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf".into(),
            "/usr/share/fonts/TTF/DejaVuSans.ttf".into(),
        ];
        for path in candidates.iter().filter(|p| !p.is_empty()) {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!("no TrueType font found (install fonts-dejavu-core or set PWFC_FONT): PNG plots skipped");
        false
    })
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

/// Draw a `size` figure in memory and write it to `path` as PNG by
/// [`plumbing::outputs::replace`] (never through a link, whole or not at all).
fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> PlotResult,
) -> PlotResult {
    use image::ImageEncoder;
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        draw(root.clone())?;
        root.present()?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png).write_image(
        &rgb,
        size.0,
        size.1,
        image::ColorType::Rgb8,
    )?;
    plumbing::outputs::replace(path, &png)?;
    Ok(())
}

/// One histogram per population of per-frame residual RMS.
pub fn histograms(path: &Path, title: &str, populations: &[(&str, &[f64])]) -> PlotResult {
    if !font_ready() {
        return Ok(());
    }
    let all: Vec<f64> = populations
        .iter()
        .flat_map(|p| p.1.iter().copied())
        .filter(|v| v.is_finite())
        .collect();
    if all.is_empty() {
        return Ok(());
    }
    let mut sorted = all.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let lo = sorted[0];
    let hi = sorted[(sorted.len() as f64 * 0.995) as usize].max(lo + 1.0);
    let bins = 80;
    let width = (hi - lo) / bins as f64;
    let counts: Vec<Vec<f64>> = populations
        .iter()
        .map(|(_, v)| {
            let mut c = vec![0.0; bins];
            // Frames beyond the 99.5th percentile of all populations fall off the right edge.
            for x in v.iter().filter(|x| x.is_finite() && **x <= hi) {
                let b = (((x - lo) / width) as usize).min(bins - 1);
                c[b] += 1.0 / v.len() as f64;
            }
            c
        })
        .collect();
    let ymax = counts.iter().flatten().copied().fold(0.0, f64::max) * 1.1;
    render(path, (900, 560), |root| {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(lo..hi, 0.0..ymax)?;
        chart
        .configure_mesh()
        .x_desc(
            "per-frame SHWFS residual RMS (nm); the top 0.5% of frames lie beyond the right edge",
        )
        .y_desc("fraction of frames")
        .draw()?;
        let colours = [
            RGBColor(0, 160, 190),
            RGBColor(110, 110, 110),
            RGBColor(200, 80, 30),
            RGBColor(60, 140, 60),
        ];
        for (i, ((name, _), c)) in populations.iter().zip(&counts).enumerate() {
            let colour = colours[i % colours.len()];
            chart
                .draw_series(LineSeries::new(
                    c.iter().enumerate().flat_map(|(b, &y)| {
                        [(lo + b as f64 * width, y), (lo + (b + 1) as f64 * width, y)]
                    }),
                    colour.stroke_width(2),
                ))?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()?;
        root.present()?;
        Ok(())
    })
}

/// Per-frame residual against frame number, predictor periods shaded.
pub fn time_series(
    path: &Path,
    title: &str,
    frames: &[u64],
    residual: &[f64],
    predictor: &[bool],
) -> PlotResult {
    if !font_ready() || frames.is_empty() {
        return Ok(());
    }
    let (x0, x1) = (frames[0] as f64, *frames.last().unwrap() as f64 + 1.0);
    let mut sorted: Vec<f64> = residual.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let ymax = sorted
        .get((sorted.len() as f64 * 0.999) as usize)
        .copied()
        .unwrap_or(1.0)
        * 1.1;
    render(path, (1200, 500), |root| {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, 0.0..ymax)?;
        chart
            .configure_mesh()
            .x_desc("frame")
            .y_desc("SHWFS residual RMS (nm)")
            .draw()?;
        // Shade the predictor periods (cyan), as in the paper's Figure 5.
        let mut start: Option<f64> = None;
        for (i, &p) in predictor.iter().enumerate() {
            let f = frames[i] as f64;
            match (p, start) {
                (true, None) => start = Some(f),
                (false, Some(s)) => {
                    chart.draw_series(std::iter::once(Rectangle::new(
                        [(s, 0.0), (f, ymax)],
                        RGBColor(0, 200, 220).mix(0.18).filled(),
                    )))?;
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(s) = start {
            chart.draw_series(std::iter::once(Rectangle::new(
                [(s, 0.0), (x1, ymax)],
                RGBColor(0, 200, 220).mix(0.18).filled(),
            )))?;
        }
        // Thin the series to about 4000 points for a readable figure.
        let step = (frames.len() / 4000).max(1);
        chart.draw_series(LineSeries::new(
            frames
                .iter()
                .zip(residual)
                .step_by(step)
                .map(|(&f, &r)| (f as f64, r)),
            RGBColor(40, 40, 40).stroke_width(1),
        ))?;
        root.present()?;
        Ok(())
    })
}

/// Median residual against a scanned parameter, predictor and integrator.
pub fn scan(
    path: &Path,
    title: &str,
    x_label: &str,
    log_x: bool,
    series: &[(&str, Vec<(f64, f64)>)],
) -> PlotResult {
    lines(
        path,
        title,
        (x_label, "median SHWFS residual RMS (nm)"),
        log_x,
        series,
    )
}

/// Lines through points, y from 0, with the axes' labels `(x, y)`.
pub fn lines(
    path: &Path,
    title: &str,
    (x_label, y_label): (&str, &str),
    log_x: bool,
    series: &[(&str, Vec<(f64, f64)>)],
) -> PlotResult {
    if !font_ready() {
        return Ok(());
    }
    let xs: Vec<f64> = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| if log_x { p.0.log10() } else { p.0 }))
        .collect();
    let ys: Vec<f64> = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.1))
        .filter(|y| y.is_finite())
        .collect();
    if xs.is_empty() || ys.is_empty() {
        return Ok(());
    }
    let (x0, x1) = (
        xs.iter().copied().fold(f64::INFINITY, f64::min),
        xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let pad = ((x1 - x0) * 0.05).max(0.05);
    let ymax = ys.iter().copied().fold(0.0, f64::max) * 1.15;
    render(path, (900, 560), |root| {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), 0.0..ymax)?;
        let xdesc = if log_x {
            format!("log10 {x_label}")
        } else {
            x_label.to_string()
        };
        chart
            .configure_mesh()
            .x_desc(xdesc)
            .y_desc(y_label)
            .draw()?;
        let colours = [
            RGBColor(0, 160, 190),
            RGBColor(200, 80, 30),
            RGBColor(110, 110, 110),
            RGBColor(60, 140, 60),
        ];
        for (i, (name, pts)) in series.iter().enumerate() {
            let colour = colours[i % colours.len()];
            let pts: Vec<(f64, f64)> = pts
                .iter()
                .map(|p| (if log_x { p.0.log10() } else { p.0 }, p.1.min(ymax)))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled())))?;
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()?;
        root.present()?;
        Ok(())
    })
}
