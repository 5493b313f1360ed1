//! `pwfcd experiment`: the paper's on-sky experiments, unpaced on the
//! simulator. `onoff` alternates predictor and integrator blocks on one
//! continuous atmosphere; `scan` sweeps m, α, n or l, each point against the
//! integrator on the same atmosphere. Both write a directory a person can
//! read: per-frame CSV, a summary in the layout of the paper's Table 1
//! (Markdown and JSON) and PNG figures.

use anyhow::{bail, Context};
use config::{Config, Regularisation};
use indicatif::{ProgressBar, ProgressStyle};
use protocol::services::ControllerMode as Controller;
use protocol::stat::Stat;
use report::{plots, write_csv, write_onoff, OnOff, Row};
use rtc::filter::{train_with, Filter, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::runner::LoopStep;
use rtc::{ControlLaw, Pipeline};
use serde::Serialize;
use service::startup::build;
use sim::SimulatedAo;
use std::path::PathBuf;

/// Best stable parameters at g = 0.5 found by the scans of this simulation
/// (docs/science.md, "Predictor scans"): what `experiment onoff` runs by default —
/// m = 1, α = 1e-4, with closed-loop training for the control law
/// (predictor.compensate_control_law).
pub const BEST_MIX: f64 = 1.0;
pub const BEST_ALPHA_RELATIVE: f64 = 1e-4;
/// The paper's on-sky m, with the α our scan found best for it.
pub const PAPER_MIX: f64 = 0.4;
pub const PAPER_ALPHA_RELATIVE: f64 = 1e-3;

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
    /// SIGINT and SIGTERM end the experiment at the next frame.
    signals: plumbing::signals::Watch,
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
            signals: plumbing::signals::Watch::start()?,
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
            if self.signals.stopping() {
                self.progress.abandon_with_message("stopped by a signal");
                bail!(
                    "stopped by SIGINT or SIGTERM at frame {} of the {phase} phase: no report written",
                    self.rows.len()
                );
            }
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
        c.r#loop.gain = self.gain.unwrap_or(cfg.r#loop.gain);
        c.r#loop.leak = self.leak.unwrap_or(cfg.r#loop.leak);
        c.r#loop.allow_unstable = false;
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
                c.r#loop.gain,
                c.r#loop.leak,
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
        cfg.r#loop.gain,
        cfg.r#loop.leak,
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
        cfg.r#loop.gain,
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
