//! The reports of an on/off experiment, whoever ran it: every frame as a
//! [`Row`], `frames.csv`, the paper's Table 1 as Markdown and JSON, and
//! the figures ([`plots`]). `pwfcd experiment` (unpaced, on the simulator)
//! and `pwfcctl experiment onoff` (live, on the running daemon) write the
//! same directory through [`write_onoff`].
//!
//! This crate links neither the simulator nor the pipeline: pwfcctl uses
//! it. It never touches the loop; it only writes what it is given.

pub mod plots;

use protocol::services::ControllerMode as Controller;
use protocol::stat::Stat;
use serde::Serialize;
use std::path::Path;

/// One frame as the CSV records it (unpaced here, or from the live TRS
/// metrics in `pwfcctl experiment onoff`).
#[derive(Clone, Copy)]
pub struct Row {
    pub frame: u64,
    pub phase: &'static str,
    pub controller: Controller,
    pub mix: f64,
    pub history: u32,
    pub training_frames: u32,
    pub alpha_relative: f64,
    pub filter_id: u64,
    pub residual_nm: f64,
    pub true_nm: f64,
    pub true_no_tt_nm: f64,
    pub strehl: f64,
    pub clipped: u32,
    pub discarded: bool,
}

/// Every frame as CSV (frames.csv).
pub fn write_csv(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    plumbing::outputs::write_with(path, |w| {
        writeln!(w, "frame,phase,controller,m,n,l,alpha_relative,filter_id,residual_rms_nm,true_residual_rms_nm,true_residual_rms_no_tt_nm,strehl_k,clipped_actuators,discarded")?;
        for r in rows {
            writeln!(
                w,
                "{},{},{},{},{},{},{:e},{},{:.4},{:.4},{:.4},{:.5},{},{}",
                r.frame,
                r.phase,
                r.controller.name(),
                r.mix,
                r.history,
                r.training_frames,
                r.alpha_relative,
                r.filter_id,
                r.residual_nm,
                r.true_nm,
                r.true_no_tt_nm,
                r.strehl,
                r.clipped,
                u8::from(r.discarded)
            )?;
        }
        Ok(())
    })
}

/// One line of the paper's Table 1.
#[derive(Serialize)]
pub struct TableRow {
    pub controller: String,
    pub frames: usize,
    pub m: Option<f64>,
    pub n: Option<u32>,
    pub l: Option<u32>,
    pub alpha_relative: Option<f64>,
    pub median_nm: f64,
    pub std_nm: f64,
    pub true_median_no_tt_nm: f64,
    pub strehl_median: f64,
}

fn table_markdown(
    rows: &[TableRow],
    discard_per_switch: u64,
    discarded: usize,
    title: &str,
) -> String {
    let opt = |v: Option<String>| v.unwrap_or_else(|| "N/A".into());
    let mut s = format!("# {title}\n\n| Controller | Frames | m | n | l | α (rel.) | Median (nm) | STD (nm) | true, TT removed (nm) | Strehl(K) |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.3} |\n",
            r.controller,
            r.frames,
            opt(r.m.map(|v| format!("{v}"))),
            opt(r.n.map(|v| v.to_string())),
            opt(r.l.map(|v| v.to_string())),
            opt(r.alpha_relative.map(|v| format!("{v:e}"))),
            r.median_nm,
            r.std_nm,
            r.true_median_no_tt_nm,
            r.strehl_median
        );
    }
    s += &format!("\nMedian and STD are of the per-frame RMS of the SHWFS (reconstructed) residual over the DM's actuators (349 on Keck-II, 2 724 at HAKA's order). The first {discard_per_switch} frames after each switch ({discarded} in all) were discarded.\n");
    s
}

/// What an on/off report says besides its frames.
pub struct OnOff<'a> {
    pub out: &'a Path,
    pub title: String,
    /// m, n, l and α of the predictor blocks.
    pub m: f64,
    pub n: u32,
    pub l: u32,
    pub alpha_relative: f64,
    pub discard_per_switch: u64,
    /// Sentences after the table (the filter, the frame rate).
    pub notes: String,
    /// Fields merged into summary.json.
    pub json: serde_json::Value,
    /// The WFS measurement noise in the residual (nm RMS over the
    /// actuators, `protocol::stat::WhiteNoise`), where it was measured.
    pub noise_nm: Option<f64>,
    /// The DM's fitting error in the true residual (nm RMS over the pupil,
    /// tip/tilt removed), where the simulator measured it.
    pub fitting_nm: Option<f64>,
    /// Frames between its samples.
    pub fitting_every: u64,
}

/// What is left of a true residual `true_nm` when the fitting error
/// `fitting_nm` is taken out in quadrature: the part a controller can act
/// on (0 where the fitting error is the larger).
pub fn controllable(true_nm: f64, fitting_nm: f64) -> f64 {
    (true_nm * true_nm - fitting_nm * fitting_nm)
        .max(0.0)
        .sqrt()
}

/// The on/off experiment's outputs from its frames (phase "onoff"): frames.csv,
/// Table 1 as summary.md and summary.json, histogram.png and timeseries.png;
/// prints the Markdown. Returns the predictor's improvement (1 − median ratio).
pub fn write_onoff(r: &OnOff, rows: &[Row]) -> anyhow::Result<f64> {
    write_csv(&r.out.join("frames.csv"), rows)?;
    let onoff_rows: Vec<&Row> = rows.iter().filter(|r| r.phase == "onoff").collect();
    let kept = |c: Controller| -> Vec<&Row> {
        onoff_rows
            .iter()
            .copied()
            .filter(|r| r.controller == c && !r.discarded)
            .collect()
    };
    let table: Vec<TableRow> = [Controller::Predictor, Controller::Integrator]
        .iter()
        .map(|&c| {
            let sel = kept(c);
            let stat =
                |f: fn(&Row) -> f64| Stat::of(&mut sel.iter().map(|r| f(r)).collect::<Vec<_>>());
            let pred = c == Controller::Predictor;
            TableRow {
                controller: c.name().into(),
                frames: sel.len(),
                m: pred.then_some(r.m),
                n: pred.then_some(r.n),
                l: pred.then_some(r.l),
                alpha_relative: pred.then_some(r.alpha_relative),
                median_nm: stat(|r| r.residual_nm).median,
                std_nm: stat(|r| r.residual_nm).std,
                true_median_no_tt_nm: stat(|r| r.true_no_tt_nm).median,
                strehl_median: stat(|r| r.strehl).median,
            }
        })
        .collect();
    let discarded = onoff_rows.iter().filter(|r| r.discarded).count();
    let improvement = 1.0 - table[0].median_nm / table[1].median_nm;
    let mut md = table_markdown(&table, r.discard_per_switch, discarded, &r.title);
    md += &format!(
        "\nThe predictor's median is {:.1}% {} than the integrator's. {}\n",
        improvement.abs() * 100.0,
        if improvement >= 0.0 {
            "lower"
        } else {
            "higher"
        },
        r.notes
    );
    if let Some(n) = r.noise_nm {
        let left = |m: f64| protocol::stat::above_noise(m, n);
        md += &format!(
            "\nThe WFS measurement noise in the residual is ≈ {n:.1} nm (the white part of the POL). Above it, the predictor leaves {:.1} nm and the integrator {:.1} nm: {:.1}% less.\n",
            left(table[0].median_nm),
            left(table[1].median_nm),
            100.0 * (1.0 - left(table[0].median_nm) / left(table[1].median_nm))
        );
    }
    let controllable_nm = r.fitting_nm.map(|f| {
        let (p, i) = (
            controllable(table[0].true_median_no_tt_nm, f),
            controllable(table[1].true_median_no_tt_nm, f),
        );
        md += &format!(
            "\nThe DM's fitting error is ≈ {f:.1} nm (the least-squares fit of the turbulence by the valid actuators' influence functions over the pupil, tip/tilt removed, sampled every {} frames). Without it, in quadrature, the true residual's controllable part is {p:.1} nm with the predictor and {i:.1} nm with the integrator: {:.1}% less.\n",
            r.fitting_every,
            100.0 * (1.0 - p / i)
        );
        [p, i]
    });
    plumbing::outputs::replace(&r.out.join("summary.md"), md.as_bytes())?;
    let mut json = serde_json::json!({
        "title": r.title, "table": table, "discarded_frames": discarded,
        "improvement": improvement, "noise_nm": r.noise_nm,
        "fitting_error_nm": r.fitting_nm, "controllable_nm": controllable_nm,
    });
    if let (Some(j), serde_json::Value::Object(extra)) = (json.as_object_mut(), &r.json) {
        j.extend(extra.clone());
    }
    plumbing::outputs::replace(
        &r.out.join("summary.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let residuals = |c: Controller| -> Vec<f64> { kept(c).iter().map(|r| r.residual_nm).collect() };
    plots::histograms(
        &r.out.join("histogram.png"),
        "Per-frame SHWFS residual RMS",
        &[
            ("predictor", &residuals(Controller::Predictor)),
            ("integrator", &residuals(Controller::Integrator)),
        ],
    )
    .map_err(|e| anyhow::anyhow!("histogram plot: {e}"))?;
    plots::time_series(
        &r.out.join("timeseries.png"),
        "SHWFS residual: predictor (shaded) and integrator",
        &onoff_rows.iter().map(|r| r.frame).collect::<Vec<_>>(),
        &onoff_rows.iter().map(|r| r.residual_nm).collect::<Vec<_>>(),
        &onoff_rows
            .iter()
            .map(|r| r.controller == Controller::Predictor)
            .collect::<Vec<_>>(),
    )
    .map_err(|e| anyhow::anyhow!("time-series plot: {e}"))?;
    print!("{md}");
    println!("wrote {}", r.out.display());
    Ok(improvement)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report_font_found() -> bool {
        plots::font_ready()
    }

    /// Every file of a report is written new and renamed into place: a link
    /// another user planted at any of the names is replaced, its target
    /// untouched; the figures are PNG files of the size drawn.
    #[test]
    fn a_report_never_writes_through_a_planted_link() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let names = [
            "frames.csv",
            "summary.md",
            "summary.json",
            "histogram.png",
            "timeseries.png",
        ];
        for n in names {
            std::os::unix::fs::symlink(&victim, dir.path().join(n)).unwrap();
        }
        let rows: Vec<Row> = (0..400)
            .map(|i| Row {
                frame: i,
                phase: "onoff",
                controller: if (i / 100) % 2 == 0 {
                    Controller::Predictor
                } else {
                    Controller::Integrator
                },
                mix: 0.4,
                history: 10,
                training_frames: 1000,
                alpha_relative: 1e-3,
                filter_id: 1,
                residual_nm: 30.0 + (i % 7) as f64,
                true_nm: 120.0,
                true_no_tt_nm: 110.0,
                strehl: 0.8,
                clipped: 0,
                discarded: i % 100 < 10,
            })
            .collect();
        let report = OnOff {
            out: dir.path(),
            title: "test".into(),
            m: 0.4,
            n: 10,
            l: 1000,
            alpha_relative: 1e-3,
            discard_per_switch: 10,
            notes: String::new(),
            json: serde_json::json!({}),
            noise_nm: Some(10.0),
            fitting_nm: Some(80.0),
            fitting_every: 100,
        };
        write_onoff(&report, &rows).unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        // Plots are skipped without a font (their links then stay, not
        // followed); the CSV and the tables are always written.
        let drawn = report_font_found();
        for n in names {
            let meta = std::fs::symlink_metadata(dir.path().join(n)).unwrap();
            if n.ends_with(".png") && !drawn {
                continue;
            }
            assert!(meta.is_file(), "{n} is still a link");
        }
        if drawn {
            // The PNG carries the size drawn (IHDR: width, height big-endian).
            let png = std::fs::read(dir.path().join("histogram.png")).unwrap();
            assert!(png.starts_with(b"\x89PNG"));
            assert_eq!(&png[16..24], &[0, 0, 3, 132, 0, 0, 2, 48]);
        } else {
            println!("no TrueType font here: the figures were skipped, not checked");
        }
    }
}
