//! `pwfcd experiment`: the paper's on-sky experiments, unpaced on the
//! simulator. `onoff` alternates predictor and integrator blocks on one
//! continuous atmosphere; `scan` sweeps m, α, n or l, each point against the
//! integrator on the same atmosphere. Both write a directory a person can
//! read: per-frame CSV, a summary in the layout of the paper's Table 1
//! (Markdown and JSON) and PNG figures.

use crate::plots;
use crate::summary::{build, Stat};
use anyhow::{bail, Context};
use config::{Config, Regularisation};
use indicatif::{ProgressBar, ProgressStyle};
use protocol::services::ControllerMode as Controller;
use rtc::filter::{train_with, Filter, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::runner::LoopStep;
use rtc::{ControlLaw, Pipeline};
use serde::Serialize;
use sim::SimulatedAo;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Best stable parameters at g = 0.5 found by the scans of this simulation
/// (README, "Predictor scans"): what `experiment onoff` runs by default —
/// m = 1, α = 1e-4, with closed-loop training for the control law
/// (predictor.compensate_control_law).
pub const BEST_MIX: f64 = 1.0;
pub const BEST_ALPHA_RELATIVE: f64 = 1e-4;
/// The paper's on-sky m, with the α our scan found best for it.
pub const PAPER_MIX: f64 = 0.4;
pub const PAPER_ALPHA_RELATIVE: f64 = 1e-3;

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

/// What one point of an experiment runs: the law of its predictor blocks,
/// and the filter to train for it from the last l POL frames.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Setting {
    law: ControlLaw,
    training: TrainingParams,
    /// l: the POL frames the filter is trained on.
    training_frames: u32,
}

impl Setting {
    /// The configuration's law and `[predictor]` section.
    fn from_config(cfg: &Config) -> Setting {
        Setting {
            law: ControlLaw::from_config(cfg),
            training: TrainingParams::from_config(cfg),
            training_frames: cfg.predictor.training_frames,
        }
    }

    /// The same at another m: the closed-loop filter is trained for the new law.
    fn with_mix(self, mix: f64, compensate: bool) -> Setting {
        let law = self.law.with_mix(mix);
        Setting {
            law,
            training: TrainingParams {
                law: law.training_target(compensate),
                ..self.training
            },
            ..self
        }
    }
}

struct Lab {
    cfg: Config,
    hw: SimulatedAo,
    pipeline: Pipeline,
    rows: Vec<Row>,
    loop_step: LoopStep,
    progress: ProgressBar,
    next_filter_id: u64,
    /// The law of the integrator blocks (the comparison controller, m = 0).
    integrator: ControlLaw,
}

impl Lab {
    fn new(cfg: &Config, total_frames: u64) -> anyhow::Result<Lab> {
        let mut cfg = cfg.clone();
        cfg.predictor.history = config::MAX_HISTORY; // room for any n a scan asks for
        let integrator = ControlLaw::from_config(&cfg).with_mix(0.0);
        let (hw, pipeline) = build(&cfg)?;
        let loop_step = LoopStep::new(pipeline.actuators());
        let progress = ProgressBar::new(total_frames);
        progress.set_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames ({per_sec}, ETA {eta}) {msg}")
                .expect("progress template"),
        );
        Ok(Lab {
            cfg,
            hw,
            pipeline,
            rows: Vec::with_capacity(total_frames as usize),
            loop_step,
            progress,
            next_filter_id: 1,
            integrator,
        })
    }

    /// Run a block of frames; the first `discard` are flagged. Returns the kept
    /// residuals and the largest clipping count.
    #[allow(clippy::too_many_arguments)]
    fn block(
        &mut self,
        frames: u64,
        phase: &'static str,
        controller: Controller,
        setting: Setting,
        discard: u64,
        mut record: Option<&mut PolRecord>,
    ) -> anyhow::Result<(Vec<f64>, u32)> {
        let law = match controller {
            Controller::Predictor => setting.law,
            _ => self.integrator,
        };
        self.pipeline
            .set_law(law)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        self.pipeline.set_mode(controller);
        let mut kept = Vec::with_capacity(frames as usize);
        let mut clipped_max = 0;
        self.progress
            .set_message(format!("{phase}: {}", controller.name()));
        for i in 0..frames {
            let frame_record = self.loop_step.run(&mut self.hw, &mut self.pipeline)?;
            let step = frame_record.step;
            if let Some(r) = record.as_deref_mut() {
                r.push(self.pipeline.pol_nm());
            }
            let truth = frame_record.truth.unwrap_or_default();
            let discarded = i < discard;
            let row = Row {
                frame: step.frame_counter,
                phase,
                controller,
                mix: if controller == Controller::Predictor {
                    setting.law.mix
                } else {
                    0.0
                },
                history: setting.training.history as u32,
                training_frames: setting.training_frames,
                alpha_relative: setting.training.alpha_relative,
                filter_id: step.filter_id,
                residual_nm: step.residual_rms_nm as f64,
                true_nm: truth.residual_rms_nm as f64,
                true_no_tt_nm: truth.residual_rms_no_tt_nm as f64,
                strehl: truth.strehl_k as f64,
                clipped: step.clipped_actuators,
                discarded,
            };
            if !discarded {
                kept.push(row.residual_nm);
                clipped_max = clipped_max.max(row.clipped);
            }
            self.rows.push(row);
            if i % 256 == 0 {
                self.progress.inc(256.min(frames - i));
            }
        }
        Ok((kept, clipped_max))
    }

    /// Close the loop with the integrator (`settle` frames), then record
    /// `gather` frames of POL while it runs: the training data.
    fn close_and_gather(
        &mut self,
        settle: u64,
        gather: u64,
        p: Setting,
    ) -> anyhow::Result<PolRecord> {
        self.block(settle, "settle", Controller::Integrator, p, settle, None)?;
        let mut record = PolRecord::new(
            self.pipeline.actuators(),
            self.rows.len() as u64,
            gather as usize,
        );
        self.block(
            gather,
            "training",
            Controller::Integrator,
            p,
            gather,
            Some(&mut record),
        )?;
        Ok(record)
    }

    fn train(&mut self, record: &PolRecord, setting: Setting) -> anyhow::Result<Filter> {
        let p = &setting.training;
        let validation = self.cfg.predictor.validation_frames as usize;
        let needed = setting.training_frames as usize + validation;
        let skip = record.frames().saturating_sub(needed);
        let window = PolRecord {
            actuators: record.actuators,
            first_frame: record.first_frame + skip as u64,
            data: record.data[skip * record.actuators..].to_vec(),
        };
        self.progress.set_message(format!(
            "training n = {}, l = {}, α = {:e}",
            p.history, setting.training_frames, p.alpha_relative
        ));
        let id = self.next_filter_id;
        self.next_filter_id += 1;
        let seen = self.pipeline.calibration().controlled_modes.as_ref();
        let filter = train_with(&window, p, validation, id, faer::Par::rayon(0), Some(seen))
            .map_err(|e| anyhow::anyhow!(e))?;
        tracing::info!(
            "filter {id}: n = {}, l = {}, α = {:e} ({:.3e} nm²), built in {:.1} s, validation {}",
            p.history,
            filter.meta.training_frames,
            p.alpha_relative,
            filter.meta.alpha,
            filter.meta.build_seconds,
            filter.meta.validation.describe()
        );
        Ok(filter)
    }

    fn install(&mut self, filter: Filter) -> anyhow::Result<()> {
        self.pipeline
            .adopt_filter(filter)
            .map_err(|_| anyhow::anyhow!("the filter does not fit the pipeline"))
    }
}

/// Every frame as CSV (frames.csv).
pub fn write_csv(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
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
    w.flush()?;
    Ok(())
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

/// The comparison integrator of an experiment: gain and leak (default: loop.gain, loop.leak).
#[derive(Clone, Copy, Default, Debug, clap::Args)]
pub struct IntegratorArgs {
    /// Gain of the comparison integrator (default loop.gain).
    #[arg(long = "integrator-gain")]
    pub gain: Option<f64>,
    /// Leak of the comparison integrator (default loop.leak).
    #[arg(long = "integrator-leak")]
    pub leak: Option<f64>,
}

impl IntegratorArgs {
    /// The comparison integrator's law, checked by the configuration's own
    /// rules (the loop's stability limit at m = 0).
    fn resolve(&self, cfg: &Config) -> anyhow::Result<ControlLaw> {
        let mut c = cfg.clone();
        c.control.gain = self.gain.unwrap_or(cfg.control.gain);
        c.control.leak = self.leak.unwrap_or(cfg.control.leak);
        c.control.allow_unstable = false;
        c.predictor.mix = 0.0;
        let problems: Vec<String> = c
            .validate()
            .into_iter()
            .filter(|p| p.key == "loop.gain" || p.key == "loop.leak")
            .map(|p| p.to_string())
            .collect();
        if !problems.is_empty() {
            bail!(
                "--integrator-gain {} with --integrator-leak {} is not a stable integrator: {}",
                c.control.gain,
                c.control.leak,
                problems.join("; ")
            );
        }
        Ok(ControlLaw::from_config(&c))
    }
}

pub struct OnOffArgs {
    pub integrator: IntegratorArgs,
    pub out: PathBuf,
    pub paper: bool,
    pub blocks: u32,
    pub block_frames: u64,
    pub discard: u64,
}

pub fn onoff(
    cfg: &Config,
    a: &OnOffArgs,
    user_set_mix: bool,
    user_set_alpha: bool,
) -> anyhow::Result<()> {
    let mut cfg = cfg.clone();
    // Training in modes is open-loop only: the paper's m and α go with it.
    let paper = a.paper || cfg.predictor.modes > 0;
    if paper && !a.paper {
        tracing::info!(
            modes = cfg.predictor.modes,
            "training in modes is open-loop (the filter predicts x_{{k+τ}}): the paper's m and α unless set"
        );
    }
    if !user_set_mix {
        cfg.predictor.mix = if paper { PAPER_MIX } else { BEST_MIX };
    }
    if !user_set_alpha {
        cfg.predictor.alpha_relative = if paper {
            PAPER_ALPHA_RELATIVE
        } else {
            BEST_ALPHA_RELATIVE
        };
    }
    if !paper {
        // Closed-loop training is right for every m (the paper's run keeps the
        // paper's training for x_{k+τ} unless the configuration asks otherwise).
        cfg.predictor.compensate_control_law = true;
    }
    if cfg.predictor.mix <= 0.0 {
        bail!("predictor.mix is 0: the predictor blocks would run the integrator; set --set predictor.mix=0.4");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let p = Setting::from_config(&cfg);
    let settle = 1000;
    let gather = p.training_frames as u64 + cfg.predictor.validation_frames as u64;
    let total = settle + gather + a.blocks as u64 * a.block_frames;
    let mut lab = Lab::new(&cfg, total)?;
    lab.integrator = a.integrator.resolve(&cfg)?;
    let record = lab.close_and_gather(settle, gather, p)?;
    let filter = lab.train(&record, p)?;
    let meta = filter.meta.clone();
    lab.install(filter)?;
    for b in 0..a.blocks {
        let c = if b % 2 == 0 {
            Controller::Predictor
        } else {
            Controller::Integrator
        };
        lab.block(a.block_frames, "onoff", c, p, a.discard, None)?;
    }
    lab.progress.finish_with_message("done");
    let title = format!(
        "Predictor on/off: {} mode, {} blocks of {} frames; predictor gain {}, leak {}; integrator gain {}, leak {}",
        format!("{:?}", cfg.sim.mode).to_lowercase(),
        a.blocks,
        a.block_frames,
        cfg.control.gain,
        cfg.control.leak,
        lab.integrator.gain,
        lab.integrator.leak
    );
    let filter = format!(
        "Filter {}: horizon τ = {} frames, {}, validation {}, α = {:.3e} nm² ({:e} of the mean diagonal of D Dᵀ), built in {:.1} s.",
        meta.id,
        meta.horizon_frames,
        if meta.law.is_some() {
            "trained for the control law".to_string()
        } else if meta.modes > 0 {
            format!(
                "trained for x_{{k+τ}} in the POL's {} leading modes ({})",
                meta.modes,
                match meta.block_modes {
                    0 => "all together".to_string(),
                    1 => "each mode from its own history".to_string(),
                    b => format!("blocks of {b} modes"),
                }
            )
        } else {
            "trained for x_{k+τ}".to_string()
        },
        meta.validation.describe(),
        meta.alpha,
        meta.alpha_relative,
        meta.build_seconds
    );
    write_onoff(
        &OnOff {
            out: &a.out,
            title,
            m: cfg.predictor.mix,
            n: p.training.history as u32,
            l: p.training_frames,
            alpha_relative: p.training.alpha_relative,
            discard_per_switch: a.discard,
            notes: filter,
            json: serde_json::json!({ "filter": meta }),
        },
        &lab.rows,
    )?;
    Ok(())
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
    std::fs::write(r.out.join("summary.md"), &md)?;
    let mut json = serde_json::json!({
        "title": r.title, "table": table, "discarded_frames": discarded,
        "improvement": improvement,
    });
    if let (Some(j), serde_json::Value::Object(extra)) = (json.as_object_mut(), &r.json) {
        j.extend(extra.clone());
    }
    std::fs::write(
        r.out.join("summary.json"),
        serde_json::to_string_pretty(&json)?,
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

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum ScanParam {
    /// The mixing factor m.
    M,
    /// α relative to the mean diagonal of D Dᵀ.
    Alpha,
    /// The history n.
    N,
    /// The training length l.
    L,
    /// The prediction horizon τ in frames.
    Tau,
}

pub struct ScanArgs {
    pub integrator: IntegratorArgs,
    pub out: PathBuf,
    pub param: ScanParam,
    pub values: Vec<f64>,
    pub both_regularisations: bool,
    pub point_frames: u64,
    pub discard: u64,
}

#[derive(Serialize)]
struct ScanPoint {
    param: String,
    value: f64,
    regularisation: String,
    m: f64,
    n: u32,
    l: u32,
    alpha_relative: f64,
    validation_score: f64,
    predictor_median_nm: f64,
    predictor_std_nm: f64,
    integrator_median_nm: f64,
    integrator_std_nm: f64,
    /// Median true residual over the pupil, tip/tilt removed.
    predictor_true_nm: f64,
    integrator_true_nm: f64,
    /// predictor median / integrator median.
    ratio: f64,
    stable: bool,
    note: String,
}

pub fn scan(cfg: &Config, a: &ScanArgs) -> anyhow::Result<()> {
    if a.values.is_empty() {
        bail!("--values needs at least one value");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let regs: Vec<Regularisation> = if a.both_regularisations {
        vec![Regularisation::Persistence, Regularisation::Zero]
    } else {
        vec![cfg.predictor.regularisation]
    };
    let base = Setting::from_config(cfg);
    let max_l = if a.param == ScanParam::L {
        a.values.iter().copied().fold(0.0, f64::max) as u32
    } else {
        base.training_frames
    };
    let gather = max_l as u64 + cfg.predictor.validation_frames as u64;
    let points = (regs.len() * a.values.len()) as u64;
    let total = 1000 + gather + points * 2 * a.point_frames;
    let mut lab = Lab::new(cfg, total)?;
    lab.integrator = a.integrator.resolve(cfg)?;
    if base.law.mix <= 0.0 && a.param != ScanParam::M {
        bail!("predictor.mix is 0: set --set predictor.mix=0.4 (or scan m)");
    }
    let record = lab.close_and_gather(1000, gather, base)?;
    let mut results: Vec<ScanPoint> = Vec::new();
    let mut trained: Option<(Setting, f64)> = None;
    for &reg in &regs {
        for &value in &a.values {
            let mut p = base;
            p.training.regularisation = reg;
            match a.param {
                ScanParam::M => p = p.with_mix(value, cfg.predictor.compensate_control_law),
                ScanParam::Alpha => p.training.alpha_relative = value,
                ScanParam::N => p.training.history = value as usize,
                ScanParam::L => p.training_frames = value as u32,
                ScanParam::Tau => p.training.horizon = value,
            }
            let mut note = String::new();
            let score = match trained {
                Some((tp, s)) if tp == p => s,
                _ => match lab.train(&record, p) {
                    Ok(f) => {
                        let s = f.meta.validation.score;
                        lab.install(f)?;
                        trained = Some((p, s));
                        s
                    }
                    Err(e) => {
                        tracing::warn!("{:?} = {value}: {e}", a.param);
                        note = "filter rejected by validation: the loop ran the integrator".into();
                        trained = None;
                        lab.pipeline.swap_filter(None).ok();
                        f64::NAN
                    }
                },
            };
            let pred_start = lab.rows.len();
            let (pred, clipped) = lab.block(
                a.point_frames,
                "scan",
                Controller::Predictor,
                p,
                a.discard,
                None,
            )?;
            if clipped > 0 {
                // A diverged loop: open it and start the integrator afresh.
                lab.pipeline.reset();
            }
            let integ_start = lab.rows.len();
            let (integ, _) = lab.block(
                a.point_frames,
                "scan",
                Controller::Integrator,
                p,
                a.discard,
                None,
            )?;
            let (sp, si) = (Stat::of(&mut pred.clone()), Stat::of(&mut integ.clone()));
            let true_median = |rows: &[Row]| {
                Stat::of(
                    &mut rows
                        .iter()
                        .filter(|r| !r.discarded)
                        .map(|r| r.true_no_tt_nm)
                        .collect::<Vec<_>>(),
                )
                .median
            };
            let (pt, it) = (
                true_median(&lab.rows[pred_start..integ_start]),
                true_median(&lab.rows[integ_start..]),
            );
            // Diverged: the residual far above the integrator's. An actuator
            // touching its stroke in a loop that holds is noted, not called unstable.
            let stable = sp.median.is_finite() && sp.median < 2.0 * si.median;
            if !stable && note.is_empty() {
                note = format!(
                    "unstable: median {:.0} nm, {clipped} actuators clipped",
                    sp.median
                );
            } else if clipped > 0 && note.is_empty() {
                note = format!("yes ({clipped} actuators touched the stroke limit)");
            }
            results.push(ScanPoint {
                param: format!("{:?}", a.param).to_lowercase(),
                value,
                regularisation: format!("{reg:?}").to_lowercase(),
                m: p.law.mix,
                n: p.training.history as u32,
                l: p.training_frames,
                alpha_relative: p.training.alpha_relative,
                validation_score: score,
                predictor_median_nm: sp.median,
                predictor_std_nm: sp.std,
                integrator_median_nm: si.median,
                integrator_std_nm: si.std,
                predictor_true_nm: pt,
                integrator_true_nm: it,
                ratio: sp.median / si.median,
                stable,
                note,
            });
        }
    }
    lab.progress.finish_with_message("done");
    write_csv(&a.out.join("frames.csv"), &lab.rows)?;
    let mut md = format!(
        "# Scan of {:?} ({} mode, gain {}, {} frames per point and controller, {} discarded after each switch)\n\n| {:?} | regularisation | m | n | l | α (rel.) | validation | predictor median (nm) | STD | integrator median (nm) | STD | ratio | true pred./integ. (nm) | stable |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        a.param,
        format!("{:?}", cfg.sim.mode).to_lowercase(),
        cfg.control.gain,
        a.point_frames,
        a.discard,
        a.param
    );
    for r in &results {
        md += &format!(
            "| {} | {} | {} | {} | {} | {:e} | {:.3} | {:.1} | {:.1} | {:.1} | {:.1} | {:.3} | {:.1} / {:.1} | {} |\n",
            r.value,
            r.regularisation,
            r.m,
            r.n,
            r.l,
            r.alpha_relative,
            r.validation_score,
            r.predictor_median_nm,
            r.predictor_std_nm,
            r.integrator_median_nm,
            r.integrator_std_nm,
            r.ratio,
            r.predictor_true_nm,
            r.integrator_true_nm,
            if r.note.is_empty() { "yes" } else { r.note.as_str() }
        );
    }
    std::fs::write(a.out.join("scan.md"), &md)?;
    std::fs::write(
        a.out.join("scan.json"),
        serde_json::to_string_pretty(&results)?,
    )?;
    let mut series: Vec<(&str, Vec<(f64, f64)>)> = Vec::new();
    for reg in &regs {
        let name = match reg {
            Regularisation::Persistence => "predictor (toward persistence)",
            Regularisation::Zero => "predictor (toward zero)",
        };
        let key = format!("{reg:?}").to_lowercase();
        series.push((
            name,
            results
                .iter()
                .filter(|r| r.regularisation == key)
                .map(|r| (r.value, r.predictor_median_nm))
                .collect(),
        ));
    }
    series.push((
        "integrator",
        results
            .iter()
            .map(|r| (r.value, r.integrator_median_nm))
            .collect(),
    ));
    let label = format!("{:?}", a.param).to_lowercase();
    plots::scan(
        &a.out.join("scan.png"),
        &format!("Scan of {label}"),
        &label,
        a.param == ScanParam::Alpha,
        &series,
    )
    .map_err(|e| anyhow::anyhow!("scan plot: {e}"))?;
    print!("{md}");
    println!("wrote {}", a.out.display());
    Ok(())
}

/// `pwfcctl experiment onoff`: the paper's on-sky experiment against the
/// running daemon, through its control socket.
pub struct LiveOnOffArgs {
    pub out: PathBuf,
    /// Blocks, starting with the predictor.
    pub blocks: u32,
    pub block_seconds: f64,
    /// Frames left out of the statistics after each switch.
    pub discard: u64,
    /// Seconds to wait for a validated filter before the first block.
    pub wait_filter_s: f64,
    /// Metrics frames the subscriber may fall behind (≤ the daemon's
    /// service.subscriber_buffer_frames).
    pub buffer_frames: usize,
    /// Let the worker rebuild during the experiment (default: frozen, so
    /// every predictor block runs one filter).
    pub keep_rebuilding: bool,
}

/// Alternate predictor and integrator blocks on the running daemon
/// (`pwfcctl mode`), read every frame's metrics from PREFIX/trs/metrics, and
/// write the same report as `pwfcd experiment onoff` ([`write_onoff`]), with
/// the achieved frame rate, deadline misses and lost frames beside it. The
/// mode and the rebuild setting the daemon had are restored at the end.
pub fn onoff_live(
    client: &mut crate::client::Client,
    prefix: &str,
    a: &LiveOnOffArgs,
) -> anyhow::Result<f64> {
    use crate::client::Failure;
    use protocol::control::{Command, ErrorCode};
    use protocol::services::{FrameMetrics, ServiceNames};
    use std::time::{Duration, Instant};
    if a.blocks < 2 {
        bail!(
            "--blocks {}: at least 2 (one predictor, one integrator block)",
            a.blocks
        );
    }
    if !(a.block_seconds.is_finite() && (1.0..=3600.0).contains(&a.block_seconds)) {
        bail!("--block-seconds {}: allowed 1 to 3600", a.block_seconds);
    }
    if !(a.wait_filter_s.is_finite() && a.wait_filter_s >= 0.0) {
        bail!("--wait-filter {}: a number of seconds ≥ 0", a.wait_filter_s);
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let before = client.status()?;
    // The daemon's iceoryx2 root, as its status gives it.
    let service = config::ServiceConfig {
        iceoryx2_root: if before.iceoryx2_root.is_empty() {
            config::ServiceConfig::default().iceoryx2_root
        } else {
            before.iceoryx2_root.clone()
        },
        ..Default::default()
    };
    crate::service::iox::init(&service, crate::service::iox::Role::Reader)?;
    let names = ServiceNames::new(prefix);
    let node = crate::service::iox::node(&format!("pwfcctl-onoff-{}", std::process::id()))?;
    // The telemetry publishers appear just after the socket: wait for them too.
    let t_open = Instant::now();
    let metrics = loop {
        if let Some(f) =
            crate::service::iox::open_existing::<FrameMetrics, ()>(&node, &names.metrics())?
        {
            break f;
        }
        if t_open.elapsed().as_secs_f64() > a.wait_filter_s.max(10.0) {
            bail!(
                "no {} service: is pwfcd running with service.prefix = {prefix:?}?",
                names.metrics()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let sub = crate::service::iox::subscriber(&metrics, a.buffer_frames, 0)?;
    let drain = |into: &mut Vec<FrameMetrics>| -> anyhow::Result<()> {
        while let Some(s) = sub
            .receive()
            .map_err(|e| anyhow::anyhow!("metrics: {e:?}"))?
        {
            into.push(*s.payload());
        }
        Ok(())
    };
    let mode = |c: &mut crate::client::Client, m: Controller| {
        c.call(&Command::Mode { mode: m })
            .map(|r| r["from_frame"].as_u64().unwrap_or(0))
    };
    // The first block needs a validated filter that fits the law.
    let t0 = Instant::now();
    let mut said = None::<Instant>;
    let mut frames: Vec<FrameMetrics> = Vec::new();
    let first_switch = loop {
        match mode(client, Controller::Predictor) {
            Ok(f) => break f,
            Err(Failure::Reply(r))
                if r.error
                    .as_ref()
                    .is_some_and(|e| e.code == ErrorCode::Refused)
                    && t0.elapsed().as_secs_f64() < a.wait_filter_s =>
            {
                if said.is_none_or(|t| t.elapsed() > Duration::from_secs(15)) {
                    eprintln!(
                        "waiting for a filter ({:.0} s of {:.0}): {}",
                        t0.elapsed().as_secs_f64(),
                        a.wait_filter_s,
                        Failure::Reply(r)
                    );
                    said = Some(Instant::now());
                }
                std::thread::sleep(Duration::from_secs(2));
                frames.clear();
                drain(&mut frames)?;
                frames.clear();
            }
            Err(e) => return Err(anyhow::anyhow!("the first predictor block: {e}")),
        }
    };
    let froze = !a.keep_rebuilding && !before.worker.frozen;
    if froze {
        client.call(&Command::Freeze)?;
    }
    let status = client.status()?;
    let mut switches = vec![(first_switch, Controller::Predictor)];
    let run = |client: &mut crate::client::Client,
               frames: &mut Vec<FrameMetrics>,
               switches: &mut Vec<(u64, Controller)>|
     -> anyhow::Result<()> {
        for b in 0..a.blocks {
            if b > 0 {
                let c = if b % 2 == 0 {
                    Controller::Predictor
                } else {
                    Controller::Integrator
                };
                switches.push((mode(client, c)?, c));
            }
            eprintln!(
                "block {} of {}: {} for {} s",
                b + 1,
                a.blocks,
                switches.last().unwrap().1.name(),
                a.block_seconds
            );
            let t = Instant::now();
            while t.elapsed().as_secs_f64() < a.block_seconds {
                drain(frames)?;
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(())
    };
    let outcome = run(client, &mut frames, &mut switches);
    // The frame the last block ended at; then give the daemon its settings back.
    let end = client.status().map(|s| s.window.frame).unwrap_or(u64::MAX);
    if froze {
        let _ = client.call(&Command::Thaw);
    }
    if let Some(m) = before.mode_requested {
        let _ = mode(client, m);
    }
    outcome?;
    std::thread::sleep(Duration::from_millis(300));
    drain(&mut frames)?;
    frames.retain(|m| m.header.frame_counter > first_switch && m.header.frame_counter <= end);
    frames.sort_by_key(|m| m.header.frame_counter);
    if frames.is_empty() {
        bail!("no metrics frames arrived from {}", names.metrics());
    }
    // Each frame as a row; the first `discard` frames after a switch are flagged.
    let filter = status.filter.clone().unwrap_or_default();
    let rows: Vec<Row> = frames
        .iter()
        .map(|m| {
            let k = m.header.frame_counter;
            let since = switches
                .iter()
                .rev()
                .find(|s| s.0 < k)
                .map_or(u64::MAX, |s| k - s.0);
            let mode = Controller::from_u32(m.header.mode).unwrap_or(Controller::Integrator);
            Row {
                frame: k,
                phase: "onoff",
                controller: mode,
                mix: m.header.mix as f64,
                history: filter.history as u32,
                training_frames: filter.training_frames as u32,
                alpha_relative: filter.alpha_relative,
                filter_id: m.header.filter_id,
                residual_nm: m.step.residual_rms_nm as f64,
                true_nm: m.truth.residual_rms_nm as f64,
                true_no_tt_nm: m.truth.residual_rms_no_tt_nm as f64,
                strehl: m.truth.strehl_k as f64,
                clipped: m.step.clipped_actuators,
                discarded: since <= a.discard || mode == Controller::Open,
            }
        })
        .collect();
    let (first, last) = (frames[0], frames[frames.len() - 1]);
    let seconds = (last.header.timestamp_ns - first.header.timestamp_ns) as f64 * 1e-9;
    let span = last.header.frame_counter - first.header.frame_counter + 1;
    let lost_in_daemon: u64 = frames.iter().skip(1).map(|m| m.frames_lost_before).sum();
    let missed = frames.iter().filter(|m| m.deadline_missed != 0).count();
    let not_received = span - frames.len() as u64;
    let rate = (frames.len() as f64 - 1.0) / seconds.max(1e-9);
    let filters: std::collections::BTreeSet<u64> = frames
        .iter()
        .map(|m| m.header.filter_id)
        .filter(|&id| id != 0)
        .collect();
    let notes = format!(
        "Live on the running daemon (prefix {prefix}): {} frames over {seconds:.1} s, {rate:.1} Hz of the nominal {} Hz; {missed} deadline misses ({:.2}%), {lost_in_daemon} camera frames lost by the pipeline, {not_received} metrics frames this client missed. Filter{} {} ({}; n = {}, l = {}, α = {:e} of the mean diagonal){}.",
        frames.len(),
        status.nominal_rate_hz,
        100.0 * missed as f64 / frames.len() as f64,
        if filters.len() == 1 { "" } else { "s" },
        filters.iter().map(|id| id.to_string()).collect::<Vec<_>>().join(", "),
        filter.validation,
        filter.history,
        filter.training_frames,
        filter.alpha_relative,
        if froze { "; automatic rebuilds frozen during the run" } else { "" }
    );
    let m = status
        .settings
        .get("predictor.mix")
        .and_then(|v| v.as_f64())
        .unwrap_or(f64::NAN);
    let g = status
        .settings
        .get("loop.gain")
        .and_then(|v| v.as_f64())
        .unwrap_or(f64::NAN);
    write_onoff(
        &OnOff {
            out: &a.out,
            title: format!(
                "Predictor on/off, live on pwfcd (prefix {prefix}): {} blocks of {} s; gain {g}, the integrator blocks at m = 0",
                a.blocks, a.block_seconds
            ),
            m,
            n: filter.history as u32,
            l: filter.training_frames as u32,
            alpha_relative: filter.alpha_relative,
            discard_per_switch: a.discard,
            notes,
            json: serde_json::json!({
                "live": {
                    "prefix": prefix,
                    "frames": frames.len(),
                    "seconds": seconds,
                    "frame_rate_hz": rate,
                    "nominal_rate_hz": status.nominal_rate_hz,
                    "deadline_misses": missed,
                    "frames_lost": lost_in_daemon,
                    "metrics_frames_missed": not_received,
                    "filters": filters,
                    "switch_frames": switches.iter().map(|s| s.0).collect::<Vec<_>>(),
                },
                "filter": filter,
                "settings": status.settings,
            }),
        },
        &rows,
    )
}
