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
use protocol::stat::{Stat, WhiteNoise};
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
    /// The measurement noise in the on/off blocks' POL.
    noise: WhiteNoise,
    /// The DM's fitting error, sampled every FITTING_EVERY frames of the
    /// on/off blocks (nm, tip/tilt removed: `SimulatedAo::fitting_error_nm`).
    fitting: Vec<f64>,
    /// The loop-health supervisor as the daemon runs it (supervisor.*;
    /// None when disabled): it watches every frame, and a revert vetoes the
    /// filter for the rest of the experiment, as in service.
    supervisor: Option<rtc::supervisor::Supervisor>,
    /// Its reverts, in order.
    reverts: Vec<rtc::supervisor::Revert>,
    /// The filter was refused: the predictor's blocks run the comparison
    /// integrator's law (with no filter the pipeline runs its law at m = 0).
    no_filter: bool,
}

/// Frames between two samples of the fitting error (each about 8 M
/// multiply-adds at Keck size, the fit built at the first).
const FITTING_EVERY: u64 = 100;

impl Lab {
    fn new(cfg: &Config, total_frames: u64) -> anyhow::Result<Lab> {
        let mut cfg = cfg.clone();
        cfg.predictor.history = config::MAX_HISTORY; // room for any n a scan asks for
        let integrator = ControlLaw::from_config(&cfg).with_mix(0.0);
        let (hw, pipeline) = build(&cfg)?;
        let pipeline_actuators = pipeline.actuators();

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
            noise: WhiteNoise::new(pipeline_actuators),
            fitting: Vec::new(),
            supervisor: None,
            reverts: Vec::new(),
            no_filter: false,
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
            Controller::Predictor if !self.no_filter => setting.law,
            _ => self.integrator,
        };
        self.pipeline
            .set_law(law)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        self.pipeline.set_mode(controller);
        // The predictor's rows carry the n and α of the filter in the
        // pipeline (chosen by validation unless given), the others the setting's.
        let (history, alpha_relative) = match (controller, self.pipeline.filter()) {
            (Controller::Predictor, Some(f)) => (f.meta.history as u32, f.meta.alpha_relative),
            _ => (
                setting.training.history as u32,
                setting.training.alpha_relative,
            ),
        };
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
            if let Some(sup) = &mut self.supervisor {
                // The shadow is the comparison integrator's law.
                let verdict = sup.observe(&rtc::supervisor::Observation {
                    frame_counter: step.frame_counter,
                    predicting: self.pipeline.running() == Controller::Predictor,
                    filter_id: self.pipeline.filter().map_or(0, |f| f.meta.id),
                    gain: self.integrator.gain as f32,
                    leak: self.integrator.leak as f32,
                    pol_nm: self.pipeline.pol_nm(),
                    residual_nm: self.pipeline.residual_nm(),
                    command_nm: self.pipeline.command_nm(),
                    clipped: step.clipped_actuators,
                    disturbed: false,
                });
                if let Some(v) = verdict {
                    tracing::warn!(
                        "supervisor: {v}; the integrator runs in the predictor's blocks from here"
                    );
                    self.pipeline.veto_filter(v.filter_id);
                    self.reverts.push(v);
                }
            }
            if let Some(r) = record.as_deref_mut() {
                r.push(self.pipeline.pol_nm());
            }
            if phase == "onoff" {
                self.noise.push(self.pipeline.pol_nm());
                if i % FITTING_EVERY == 0 {
                    self.fitting.push(self.hw.fitting_error_nm());
                }
            }
            let truth = frame_record.truth.unwrap_or_default();
            let discarded = i < discard;
            let row = Row {
                frame: step.frame_counter,
                phase,
                controller,
                mix: if controller == Controller::Predictor {
                    self.pipeline.predictor_law().mix
                } else {
                    0.0
                },
                history,
                training_frames: setting.training_frames,
                alpha_relative,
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
            "filter {id}: {}, l = {}, {} ({:.3e} nm²), built in {:.1} s, validation {}",
            filter.meta.history_choice(),
            filter.meta.training_frames,
            filter.meta.alpha_choice(),
            filter.meta.alpha,
            filter.meta.build_seconds,
            filter.meta.validation.describe()
        );
        Ok(filter)
    }

    /// Run the loop-health supervisor from here on, as the daemon does
    /// (supervisor.*; nothing when supervisor.enabled is false).
    fn supervise(&mut self) {
        let cfg = &self.cfg;
        self.supervisor = cfg.supervisor.enabled.then(|| {
            rtc::supervisor::Supervisor::new(
                &cfg.supervisor,
                self.pipeline.actuators(),
                self.pipeline.calibration().stroke_nm,
                cfg.r#loop.latency_frames,
            )
        });
    }

    /// The RMS of the fitting error's samples (None: none taken).
    fn fitting_rms(&self) -> Option<f64> {
        (!self.fitting.is_empty()).then(|| {
            (self.fitting.iter().map(|f| f * f).sum::<f64>() / self.fitting.len() as f64).sqrt()
        })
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
    /// Tip/tilt gain of the comparison integrator (default loop.tt_gain).
    #[arg(long = "integrator-tt-gain")]
    pub tt_gain: Option<f64>,
}

impl IntegratorArgs {
    /// The comparison integrator's law, checked by the configuration's own
    /// rules (the loop's stability limit at m = 0).
    fn resolve(&self, cfg: &Config) -> anyhow::Result<ControlLaw> {
        let mut c = cfg.clone();
        c.r#loop.gain = self.gain.unwrap_or(cfg.r#loop.gain);
        c.r#loop.leak = self.leak.unwrap_or(cfg.r#loop.leak);
        c.r#loop.tt_gain = self.tt_gain.unwrap_or(cfg.r#loop.tt_gain);
        c.r#loop.allow_unstable = false;
        c.predictor.mix = 0.0;
        let problems: Vec<String> = c
            .validate()
            .into_iter()
            .filter(|p| ["loop.gain", "loop.leak", "loop.tt_gain"].contains(&p.key.as_str()))
            .map(|p| p.to_string())
            .collect();
        if !problems.is_empty() {
            bail!(
                "--integrator-gain {} with --integrator-leak {} and --integrator-tt-gain {} is not a stable integrator: {}",
                c.r#loop.gain,
                c.r#loop.leak,
                c.r#loop.tt_gain,
                problems.join("; ")
            );
        }
        Ok(ControlLaw::from_config(&c))
    }
}

/// The integrator the predictor is compared with.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default, clap::ValueEnum)]
pub enum Baseline {
    /// loop.gain, loop.tt_gain and loop.leak, or the --integrator-* values.
    #[default]
    Given,
    /// The best integrator of a gain scan, then a tip/tilt-gain scan, run
    /// on the same atmosphere just before the on/off blocks.
    Best,
}

/// The integrator gains the best-baseline search tries (those beyond the
/// configuration's stability limit are skipped), then the tip/tilt gains.
pub const BASELINE_GAINS: [f64; 7] = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];
pub const BASELINE_TT_GAINS: [f64; 5] = [0.2, 0.3, 0.4, 0.5, 0.6];

/// One integrator of a gain scan, on its stretch of the atmosphere.
#[derive(Clone, Debug, Serialize)]
pub struct IntegratorPoint {
    pub gain: f64,
    pub tt_gain: f64,
    pub leak: f64,
    pub median_nm: f64,
    pub std_nm: f64,
    /// Median true residual over the pupil, tip/tilt removed.
    pub true_no_tt_nm: f64,
    pub stable: bool,
    pub note: String,
}

impl Lab {
    /// Run the integrator with `law` for `frames` (the first `discard`
    /// left out) and measure it. A point that diverged (a median over twice
    /// `reference_nm`, the best so far) is marked unstable and the
    /// integrators are zeroed after it; actuators at their stroke in a loop
    /// that holds (a faint star's noise) are noted, as `scan` notes them.
    fn integrator_point(
        &mut self,
        law: ControlLaw,
        base: Setting,
        frames: u64,
        discard: u64,
        reference_nm: f64,
    ) -> anyhow::Result<IntegratorPoint> {
        self.integrator = law;
        let start = self.rows.len();
        let (mut kept, clipped) = self.block(
            frames,
            "baseline",
            Controller::Integrator,
            base,
            discard,
            None,
        )?;
        let s = Stat::of(&mut kept);
        let true_no_tt = Stat::of(
            &mut self.rows[start..]
                .iter()
                .filter(|r| !r.discarded)
                .map(|r| r.true_no_tt_nm)
                .collect::<Vec<_>>(),
        )
        .median;
        let stable = s.median.is_finite() && s.median < 2.0 * reference_nm;
        if !stable || clipped > 0 {
            self.pipeline.reset();
        }
        Ok(IntegratorPoint {
            gain: law.gain,
            tt_gain: law.tip_tilt.gain,
            leak: law.leak,
            median_nm: s.median,
            std_nm: s.std,
            true_no_tt_nm: true_no_tt,
            stable,
            note: if !stable {
                format!(
                    "diverged: median {:.0} nm, {clipped} actuators clipped",
                    s.median
                )
            } else if clipped > 0 {
                format!("yes ({clipped} actuators touched the stroke limit)")
            } else {
                String::new()
            },
        })
    }

    /// Scan the integrator's `values` of gain (`tt` false) or tip/tilt gain,
    /// the other settings as `around`; values beyond the stability limit
    /// the configuration states are skipped with a note.
    fn integrator_scan(
        &mut self,
        cfg: &Config,
        around: IntegratorArgs,
        (tt, values): (bool, &[f64]),
        base: Setting,
        frames: u64,
        discard: u64,
    ) -> anyhow::Result<Vec<IntegratorPoint>> {
        let mut points: Vec<IntegratorPoint> = Vec::new();
        for &v in values {
            let args = if tt {
                IntegratorArgs {
                    tt_gain: Some(v),
                    ..around
                }
            } else {
                IntegratorArgs {
                    gain: Some(v),
                    ..around
                }
            };
            let law = match args.resolve(cfg) {
                Ok(l) => l,
                Err(e) => {
                    tracing::info!("integrator scan: {v} skipped: {e:#}");
                    continue;
                }
            };
            let reference = points
                .iter()
                .filter(|p| p.stable)
                .map(|p| p.median_nm)
                .fold(f64::INFINITY, f64::min);
            let p = self.integrator_point(law, base, frames, discard, reference)?;
            tracing::info!(
                "integrator g = {}, tip/tilt g = {}: median {:.1} nm{}",
                p.gain,
                p.tt_gain,
                p.median_nm,
                if p.stable { "" } else { " (diverged)" }
            );
            points.push(p);
        }
        Ok(points)
    }

    /// The best integrator on this atmosphere: the gain of lowest median
    /// residual, then at that gain the tip/tilt gain of lowest median.
    fn best_integrator(
        &mut self,
        cfg: &Config,
        given: IntegratorArgs,
        base: Setting,
        frames: u64,
        discard: u64,
    ) -> anyhow::Result<(ControlLaw, Vec<IntegratorPoint>)> {
        let mut points =
            self.integrator_scan(cfg, given, (false, &BASELINE_GAINS), base, frames, discard)?;
        let gain = best_point(&points)?.gain;
        let at_gain = IntegratorArgs {
            gain: Some(gain),
            ..given
        };
        let tt = self.integrator_scan(
            cfg,
            at_gain,
            (true, &BASELINE_TT_GAINS),
            base,
            frames,
            discard,
        )?;
        points.extend(tt.iter().cloned());
        let best = best_point(&tt)?;
        let law = IntegratorArgs {
            tt_gain: Some(best.tt_gain),
            ..at_gain
        }
        .resolve(cfg)?;
        Ok((law, points))
    }
}

/// The modal-gain integrator an on/off's best baseline tried.
#[derive(Clone, Debug, Serialize)]
pub struct ModalBaseline {
    /// One gain per controlled mode, by decreasing singular value.
    pub gains: Vec<f64>,
    pub description: String,
    /// The replay on held-out POL (nm): modal gains against the scalar gain.
    pub validation_modal_nm: f64,
    pub validation_scalar_nm: f64,
    /// Measured in the loop (None: refused at validation, not run).
    pub point: Option<IntegratorPoint>,
    /// Whether it beat the best scalar integrator in the loop and is the baseline.
    pub chosen: bool,
}

impl Lab {
    /// The optimised modal-gain integrator (rtc::modal_gain) at the law
    /// `scalar` (its leak, latency and tip/tilt), chosen on `record`'s POL
    /// for the calibration's controlled modes, validated on its last
    /// frames, then measured in the loop like a scan's point. Kept in the
    /// pipeline when it beats `scalar_nm`, the best scalar integrator's
    /// median; taken out otherwise.
    fn modal_baseline(
        &mut self,
        record: &PolRecord,
        scalar: ControlLaw,
        scalar_nm: f64,
        (base, frames, discard): (Setting, u64, u64),
    ) -> anyhow::Result<ModalBaseline> {
        // The largest gain a mode may have: inside the integrator's
        // stability limit at this latency and leak, with a margin.
        let max_gain = 0.95 * config::integrator_gain_limit(scalar.latency_frames, scalar.leak);
        let validation = self.cfg.predictor.validation_frames as usize;
        self.progress
            .set_message("choosing the modal gains (Gendron & Léna)");
        let modes = self.pipeline.calibration().controlled_modes.clone();
        let mg = rtc::modal_gain::ModalGains::optimise(
            record,
            &scalar,
            max_gain,
            validation,
            Some(modes.as_ref()),
            faer::Par::rayon(0),
        )
        .map_err(|e| anyhow::anyhow!("modal gains: {e}"))?;
        let description = mg.describe();
        tracing::info!("{description}");
        let mut out = ModalBaseline {
            gains: mg.gains.clone(),
            description,
            validation_modal_nm: mg.validation.modal_rms_nm,
            validation_scalar_nm: mg.validation.integrator_rms_nm,
            point: None,
            chosen: false,
        };
        if !mg.validated() {
            tracing::info!(
                "the modal gains do no better than g = {} on held-out POL: not run",
                scalar.gain
            );
            return Ok(out);
        }
        let k = mg.integrator_reconstructor(&self.pipeline.calibration().reconstructor);
        self.pipeline
            .set_modal_gains(Some((1, k)))
            .map_err(|e| anyhow::anyhow!(e))?;
        let mut point = self.integrator_point(scalar, base, frames, discard, scalar_nm)?;
        point.note = if point.note.is_empty() {
            "modal gains".into()
        } else {
            format!("modal gains; {}", point.note)
        };
        tracing::info!(
            "modal-gain integrator: median {:.1} nm against the best scalar integrator's {scalar_nm:.1} nm",
            point.median_nm
        );
        out.chosen = point.stable && point.median_nm < scalar_nm;
        if !out.chosen {
            self.pipeline
                .set_modal_gains(None)
                .map_err(|e| anyhow::anyhow!(e))?;
        }
        out.point = Some(point);
        Ok(out)
    }
}

/// The stable point of lowest median residual.
fn best_point(points: &[IntegratorPoint]) -> anyhow::Result<&IntegratorPoint> {
    points
        .iter()
        .filter(|p| p.stable)
        .min_by(|a, b| a.median_nm.total_cmp(&b.median_nm))
        .ok_or_else(|| {
            anyhow::anyhow!("no integrator of the scan held the loop: check the configuration")
        })
}

/// The baseline scan as a Markdown table.
fn integrator_table(points: &[IntegratorPoint], best: Option<&ControlLaw>) -> String {
    let mut md = String::from(
        "| gain | tip/tilt gain | leak | median (nm) | STD | true, tip/tilt removed (nm) | stable |\n|---|---|---|---|---|---|---|\n",
    );
    for p in points {
        let chosen = best.is_some_and(|b| b.gain == p.gain && b.tip_tilt.gain == p.tt_gain);
        md += &format!(
            "| {}{} | {} | {} | {:.1} | {:.1} | {:.1} | {} |\n",
            p.gain,
            if chosen { " (chosen)" } else { "" },
            p.tt_gain,
            p.leak,
            p.median_nm,
            p.std_nm,
            p.true_no_tt_nm,
            if p.note.is_empty() {
                "yes"
            } else {
                p.note.as_str()
            }
        );
    }
    md
}

pub struct OnOffArgs {
    pub integrator: IntegratorArgs,
    pub baseline: Baseline,
    /// Frames per point of the best-baseline search.
    pub baseline_frames: u64,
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
    if user_set_alpha {
        // An α given is a fixed α (as pwfcctl set predictor.alpha_relative).
        if cfg.predictor.choose_alpha {
            tracing::info!(
                alpha_relative = cfg.predictor.alpha_relative,
                "α given: the build uses it instead of choosing (predictor.choose_alpha off)"
            );
        }
        cfg.predictor.choose_alpha = false;
    } else {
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
    let search = match a.baseline {
        Baseline::Given => 0,
        Baseline::Best => {
            (BASELINE_GAINS.len() + BASELINE_TT_GAINS.len() + 1) as u64 * a.baseline_frames
        }
    };
    let total = settle + gather + search + a.blocks as u64 * a.block_frames;
    let mut lab = Lab::new(&cfg, total)?;
    let given = a.integrator.resolve(&cfg)?;
    lab.integrator = given;
    let record = lab.close_and_gather(settle, gather, p)?;
    // A filter refused at validation never runs in service: the daemon's
    // predictor mode then runs the integrator, and so do these blocks.
    let (meta, refused) = match lab.train(&record, p) {
        Ok(filter) => {
            let meta = filter.meta.clone();
            lab.install(filter)?;
            (Some(meta), None)
        }
        Err(e) => {
            tracing::warn!("no filter: {e:#}; the predictor's blocks run the integrator, as the daemon does without a filter");
            (None, Some(format!("{e:#}")))
        }
    };
    lab.no_filter = refused.is_some();
    let (baseline_name, baseline_json) = match a.baseline {
        Baseline::Given => {
            lab.integrator = given;
            (
                "the integrator given (loop.gain, loop.tt_gain, loop.leak or --integrator-*)"
                    .to_string(),
                serde_json::json!({ "kind": "given", "gain": given.gain, "tt_gain": given.tip_tilt.gain, "leak": given.leak }),
            )
        }
        Baseline::Best => {
            let (best, points) =
                lab.best_integrator(&cfg, a.integrator, p, a.baseline_frames, a.discard)?;
            lab.integrator = best;
            let best_nm = points
                .iter()
                .filter(|q| q.stable && q.gain == best.gain && q.tt_gain == best.tip_tilt.gain)
                .map(|q| q.median_nm)
                .fold(f64::INFINITY, f64::min);
            let modal =
                lab.modal_baseline(&record, best, best_nm, (p, a.baseline_frames, a.discard))?;
            let table = integrator_table(&points, (!modal.chosen).then_some(&best));
            let modal_md = match &modal.point {
                Some(q) => format!(
                    "\n## The modal-gain integrator\n\nOne gain per controlled mode, each the gain of least residual in a replay of that mode's POL through the law (Gendron & Léna 1994, in the time domain: rtc::modal_gain), at the best scalar integrator's leak, latency and tip/tilt gain: {}.\n\nIn the loop, {} frames ({} left out): median {:.1} nm (STD {:.1}), true {:.1} nm with tip/tilt removed, against the best scalar integrator's {best_nm:.1} nm: {}.\n",
                    modal.description,
                    a.baseline_frames,
                    a.discard,
                    q.median_nm,
                    q.std_nm,
                    q.true_no_tt_nm,
                    if modal.chosen { "**chosen as the baseline**" } else { "not better, so the scalar integrator is the baseline" }
                ),
                None => format!(
                    "\n## The modal-gain integrator\n\n{}: no better than the scalar gain on held-out POL, so not run.\n",
                    modal.description
                ),
            };
            plumbing::outputs::replace(
                &a.out.join("baseline.md"),
                format!(
                    "# The best classical controller before the on/off blocks\n\nA gain scan, then a tip/tilt-gain scan at the best gain, {} frames a point ({} left out after each change), on the atmosphere just before the blocks; then the modal-gain integrator at the best scalar integrator's settings.\n\n{table}{modal_md}",
                    a.baseline_frames, a.discard
                )
                .as_bytes(),
            )?;
            (
                if modal.chosen {
                    format!(
                        "the modal-gain integrator, optimised on the same atmosphere before the blocks (baseline.md): {}; tip/tilt g = {}, leak {}; it beat the best scalar integrator (g = {}: {best_nm:.1} nm)",
                        modal.description, best.tip_tilt.gain, best.leak, best.gain
                    )
                } else {
                    format!(
                        "the best integrator of a gain scan on the same atmosphere before the blocks (baseline.md): g = {}, tip/tilt g = {}, leak {}; the modal-gain integrator did not beat it",
                        best.gain, best.tip_tilt.gain, best.leak
                    )
                },
                serde_json::json!({ "kind": if modal.chosen { "modal" } else { "best" }, "gain": best.gain, "tt_gain": best.tip_tilt.gain, "leak": best.leak, "scan": points, "modal": modal }),
            )
        }
    };
    lab.supervise();
    for b in 0..a.blocks {
        let c = if b % 2 == 0 {
            Controller::Predictor
        } else {
            Controller::Integrator
        };
        lab.block(a.block_frames, "onoff", c, p, a.discard, None)?;
    }
    lab.progress.finish_with_message("done");
    // The predictor's law: its filter's choice (predictor.choose_law) or as set.
    lab.pipeline
        .set_law(p.law)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let predictor_law = lab.pipeline.predictor_law();
    let title = format!(
        "Predictor on/off: {} mode, {} blocks of {} frames; predictor gain {}, m = {}, leak {}; integrator gain {}, tip/tilt gain {}, leak {} ({})",
        format!("{:?}", cfg.sim.mode).to_lowercase(),
        a.blocks,
        a.block_frames,
        predictor_law.gain,
        predictor_law.mix,
        predictor_law.leak,
        lab.integrator.gain,
        lab.integrator.tip_tilt.gain,
        lab.integrator.leak,
        match (a.baseline, lab.pipeline.modal_gains().is_some()) {
            (Baseline::Given, _) => "as given",
            (Baseline::Best, false) => "the best of a scan",
            (Baseline::Best, true) => "with optimised modal gains, which beat the best scalar gain",
        }
    );
    let filter = match &meta {
        Some(meta) => describe_filter(meta),
        None => format!(
            "No filter: {}. The predictor's blocks ran the integrator, as the daemon does without a filter, so the loop is never worse for it.",
            refused.as_deref().unwrap_or("refused")
        ),
    };
    let supervised = if lab.reverts.is_empty() {
        String::new()
    } else {
        format!(
            " The loop-health supervisor (supervisor.*) reverted: {}; from then on the predictor's blocks ran the integrator.",
            lab.reverts.iter().map(|r| r.to_string()).collect::<Vec<_>>().join("; ")
        )
    };
    write_onoff(
        &OnOff {
            out: &a.out,
            title,
            m: predictor_law.mix,
            n: meta.as_ref().map_or(p.training.history, |m| m.history) as u32,
            l: p.training_frames,
            alpha_relative: meta
                .as_ref()
                .map_or(p.training.alpha_relative, |m| m.alpha_relative),
            discard_per_switch: a.discard,
            notes: format!("{filter}{supervised} The integrator is {baseline_name}."),
            json: serde_json::json!({ "filter": meta, "refused": refused, "reverts": lab.reverts, "baseline": baseline_json }),
            noise_nm: lab.noise.rms(),
            fitting_nm: lab.fitting_rms(),
            fitting_every: FITTING_EVERY,
        },
        &lab.rows,
    )?;
    Ok(())
}

/// A filter's one-paragraph description for the reports.
fn describe_filter(meta: &rtc::filter::FilterMeta) -> String {
    format!(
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
    ) + &format!(
        " {}; {}{}.",
        meta.alpha_choice(),
        meta.history_choice(),
        meta.law_choice
            .as_ref()
            .map_or(String::new(), |c| format!("; the predictor's law {c}"))
    )
}

pub struct GridArgs {
    pub out: PathBuf,
    pub magnitudes: Vec<f64>,
    pub wind_scales: Vec<f64>,
    /// Each cell's on/off: blocks, frames a block, frames left out after a
    /// switch, frames a point of the best-baseline search.
    pub blocks: u32,
    pub block_frames: u64,
    pub discard: u64,
    pub baseline_frames: u64,
    /// Read the cells whose summary.json is already in `out`.
    pub resume: bool,
}

/// One cell of the grid, read back from its on/off report.
#[derive(Serialize)]
struct GridCell {
    magnitude_v: f64,
    wind_scale: f64,
    predictor_nm: f64,
    integrator_nm: f64,
    /// The best integrator of the cell's own scan.
    integrator_gain: f64,
    integrator_tt_gain: f64,
    gain_percent: f64,
    noise_nm: Option<f64>,
    predictor_true_nm: f64,
    integrator_true_nm: f64,
    alpha_relative: f64,
    validation_score: f64,
    /// The filter's history n (chosen by validation unless given).
    history: f64,
    /// The DM's fitting error and, without it, the true residual's
    /// controllable part: predictor, integrator (nm).
    fitting_nm: Option<f64>,
    controllable_nm: Option<[f64; 2]>,
    /// "modal" when the modal-gain integrator was the baseline, else "best".
    baseline_kind: String,
    note: String,
}

impl GridCell {
    /// A cell whose on/off did not run to its report: only why.
    fn failed(magnitude_v: f64, wind_scale: f64, note: String) -> GridCell {
        GridCell {
            magnitude_v,
            wind_scale,
            predictor_nm: f64::NAN,
            integrator_nm: f64::NAN,
            integrator_gain: f64::NAN,
            integrator_tt_gain: f64::NAN,
            gain_percent: f64::NAN,
            noise_nm: None,
            predictor_true_nm: f64::NAN,
            integrator_true_nm: f64::NAN,
            alpha_relative: f64::NAN,
            validation_score: f64::NAN,
            history: f64::NAN,
            fitting_nm: None,
            controllable_nm: None,
            baseline_kind: String::new(),
            note,
        }
    }
}

/// `pwfcd experiment grid`: `onoff --baseline best` at every guide-star
/// magnitude × wind scale, each in its own directory, then one table
/// (grid.md, grid.json) and one figure (grid.png).
pub fn grid(
    cfg: &Config,
    a: &GridArgs,
    user_set_mix: bool,
    user_set_alpha: bool,
) -> anyhow::Result<()> {
    if a.magnitudes.is_empty() || a.wind_scales.is_empty() {
        bail!("--magnitudes and --wind-scales need at least one value each");
    }
    plumbing::outputs::directory(&a.out, "--out")?;
    // SIGINT or SIGTERM stop the cell that runs (its Lab sees them too) and the grid.
    let watch = plumbing::signals::Watch::start()?;
    let t0 = std::time::Instant::now();
    let mut cells = Vec::new();
    let mut resumed = 0usize;
    for &v in &a.magnitudes {
        for &w in &a.wind_scales {
            let mut c = cfg.clone();
            c.sim.star.magnitude_v = v;
            c.sim.turbulence.wind_scale = w;
            let problems = c.validate();
            if !problems.is_empty() {
                let why: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
                bail!("V = {v}, wind ×{w}: {}", why.join("; "));
            }
            let dir = a.out.join(format!("V{v}-wind{w}"));
            plumbing::outputs::directory(&dir, "--out")?;
            if a.resume && dir.join("summary.json").is_file() {
                tracing::info!(
                    magnitude_v = v,
                    wind_scale = w,
                    "grid cell read from the earlier run"
                );
                cells.push(read_cell(&dir, v, w)?);
                resumed += 1;
                continue;
            }
            tracing::info!(magnitude_v = v, wind_scale = w, dir = %dir.display(), "grid cell");
            let args = OnOffArgs {
                integrator: IntegratorArgs::default(),
                baseline: Baseline::Best,
                baseline_frames: a.baseline_frames,
                out: dir.clone(),
                paper: false,
                blocks: a.blocks,
                block_frames: a.block_frames,
                discard: a.discard,
            };
            let cell = match onoff(&c, &args, user_set_mix, user_set_alpha) {
                Ok(()) => read_cell(&dir, v, w)?,
                Err(e) => {
                    // A signal ends the grid; anything else is the cell's result.
                    if watch.stopping() {
                        return Err(e);
                    }
                    GridCell::failed(v, w, format!("no on/off here: {e:#}"))
                }
            };
            cells.push(cell);
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let mut md = format!(
        "# The grid: the predictor against the best classical controller\n\n{}: each cell is `experiment onoff --baseline best` ({} blocks of {} frames, {} left out after each switch, {} frames a point of the integrator's scan) in its own directory. Residuals are medians of the per-frame SHWFS residual RMS; *true* is the simulator's, tip/tilt removed; *noise* the WFS measurement noise in the residual (the POL's white part); *fitting* the DM's fitting error (the least-squares fit of the turbulence by the valid actuators' influence functions); *controllable* the true residual less the DM's fitting error in quadrature. The predictor runs under the loop-health supervisor, as in service.\n\n| V | wind | best classical (g, tt g) | integrator (nm) | predictor (nm) | gain | noise (nm) | true pred. / integ. (nm) | fitting (nm) | controllable pred. / integ. (nm) | n, α chosen (score) | note |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        match resumed {
            0 => format!("`pwfcd experiment grid` in {seconds:.0} s ({:.1} min)", seconds / 60.0),
            r if r == cells.len() => format!(
                "`pwfcd experiment grid --resume`: the {r} cells of an earlier run, tabled again (its time is in its log)"
            ),
            r => format!(
                "`pwfcd experiment grid --resume` in {seconds:.0} s ({:.1} min) for {} cells, {r} more read from an earlier run",
                seconds / 60.0,
                cells.len() - r
            ),
        },
        a.blocks,
        a.block_frames,
        a.discard,
        a.baseline_frames
    );
    for c in &cells {
        md += &format!(
            "| {} | ×{} | {}{}, {} | {:.1} | {:.1} | {:+.1}% | {} | {:.1} / {:.1} | {} | {} | {} | {} |\n",
            c.magnitude_v,
            c.wind_scale,
            if c.baseline_kind == "modal" { "modal gains at " } else { "" },
            c.integrator_gain,
            c.integrator_tt_gain,
            c.integrator_nm,
            c.predictor_nm,
            -c.gain_percent,
            c.noise_nm.map_or("n/a".into(), |n| format!("{n:.1}")),
            c.predictor_true_nm,
            c.integrator_true_nm,
            c.fitting_nm.map_or("n/a".into(), |n| format!("{n:.1}")),
            c.controllable_nm.map_or("n/a".into(), |[p, i]| format!("{p:.1} / {i:.1} ({:+.1}%)", 100.0 * (p / i - 1.0))),
            if c.alpha_relative.is_finite() {
                format!("{}, {:e} ({:.3})", c.history, c.alpha_relative, c.validation_score)
            } else {
                "—".into()
            },
            c.note
        );
    }
    md += "\n*gain*: the predictor's median against the best classical controller's (negative: lower). *best classical*: the best scalar integrator of the cell's gain scan, or the modal-gain integrator at its settings where that did better in the loop. A cell with no filter, or one where the supervisor put the integrator back, says so: there the loop ran the integrator in the predictor's blocks.\n";
    plumbing::outputs::replace(&a.out.join("grid.md"), md.as_bytes())?;
    plumbing::outputs::replace(
        &a.out.join("grid.json"),
        serde_json::to_string_pretty(&serde_json::json!({ "seconds": seconds, "cells": cells }))?
            .as_bytes(),
    )?;
    // One line a wind: the predictor's median as a percentage of the best
    // classical controller's, and 100% (no gain) for reference.
    let mut series: Vec<(String, Vec<(f64, f64)>)> = a
        .wind_scales
        .iter()
        .map(|&w| {
            let pts = cells
                .iter()
                .filter(|c| c.wind_scale == w && (c.predictor_nm / c.integrator_nm).is_finite())
                .map(|c| (c.magnitude_v, 100.0 * c.predictor_nm / c.integrator_nm))
                .collect();
            (format!("wind ×{w}"), pts)
        })
        .collect();
    let (v0, v1) = a
        .magnitudes
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    series.push(("100%: no gain".into(), vec![(v0, 100.0), (v1, 100.0)]));
    let borrowed: Vec<(&str, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(n, s)| (n.as_str(), s.clone()))
        .collect();
    plots::lines(
        &a.out.join("grid.png"),
        "The predictor against the best classical controller",
        (
            "guide star V magnitude",
            "predictor's median residual, % of the best classical's",
        ),
        false,
        &borrowed,
    )
    .map_err(|e| anyhow::anyhow!("grid plot: {e}"))?;
    print!("{md}");
    println!("wrote {}", a.out.display());
    Ok(())
}

/// A grid cell from its on/off directory's summary.json.
fn read_cell(dir: &std::path::Path, v: f64, w: f64) -> anyhow::Result<GridCell> {
    let path = dir.join("summary.json");
    let j: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?,
    )
    .with_context(|| format!("{} is not JSON", path.display()))?;
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let table = &j["table"];
    Ok(GridCell {
        magnitude_v: v,
        wind_scale: w,
        predictor_nm: f(&table[0]["median_nm"]),
        integrator_nm: f(&table[1]["median_nm"]),
        integrator_gain: f(&j["baseline"]["gain"]),
        integrator_tt_gain: f(&j["baseline"]["tt_gain"]),
        gain_percent: 100.0 * f(&j["improvement"]),
        noise_nm: j["noise_nm"].as_f64(),
        predictor_true_nm: f(&table[0]["true_median_no_tt_nm"]),
        integrator_true_nm: f(&table[1]["true_median_no_tt_nm"]),
        alpha_relative: f(&j["filter"]["alpha_relative"]),
        validation_score: f(&j["filter"]["validation"]["score"]),
        history: f(&j["filter"]["history"]),
        fitting_nm: j["fitting_error_nm"].as_f64(),
        controllable_nm: match (
            j["controllable_nm"][0].as_f64(),
            j["controllable_nm"][1].as_f64(),
        ) {
            (Some(p), Some(i)) => Some([p, i]),
            _ => None,
        },
        baseline_kind: j["baseline"]["kind"].as_str().unwrap_or("").to_string(),
        note: {
            let mut notes = Vec::new();
            if let Some(why) = j["refused"].as_str() {
                notes.push(format!(
                    "no filter ({why}): the integrator ran in the predictor's blocks"
                ));
            }
            if let Some(r) = j["reverts"].as_array().and_then(|r| r.first()) {
                notes.push(format!(
                    "the supervisor put the integrator back after {} frames of the predictor",
                    r["frames_predicting"]
                ));
            }
            notes.join("; ")
        },
    })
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
    /// The integrator's gain g (integrator only: no predictor is trained).
    Gain,
    /// The integrator's tip/tilt gain (integrator only).
    TtGain,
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

/// `scan --param gain | tt-gain`: the integrator alone at each value (the
/// other settings as configured or given), on one continuous atmosphere.
fn scan_integrator(cfg: &Config, a: &ScanArgs) -> anyhow::Result<()> {
    let tt = a.param == ScanParam::TtGain;
    let base = Setting::from_config(cfg);
    let total = 1000 + a.values.len() as u64 * a.point_frames;
    let mut lab = Lab::new(cfg, total)?;
    lab.integrator = a.integrator.resolve(cfg)?;
    lab.block(1000, "settle", Controller::Integrator, base, 1000, None)?;
    let points = lab.integrator_scan(
        cfg,
        a.integrator,
        (tt, &a.values),
        base,
        a.point_frames,
        a.discard,
    )?;
    lab.progress.finish_with_message("done");
    let best = best_point(&points).ok();
    let label = if tt { "tip/tilt gain" } else { "gain" };
    let md = format!(
        "# Scan of the integrator's {label} ({} mode, {} frames a point, {} left out after each change)\n\n{}\n{}\n",
        format!("{:?}", cfg.sim.mode).to_lowercase(),
        a.point_frames,
        a.discard,
        integrator_table(&points, None),
        match best {
            Some(b) => format!("Best: g = {}, tip/tilt g = {}: {:.1} nm median.", b.gain, b.tt_gain, b.median_nm),
            None => "No value held the loop.".into(),
        }
    );
    plumbing::outputs::replace(&a.out.join("scan.md"), md.as_bytes())?;
    plumbing::outputs::replace(
        &a.out.join("scan.json"),
        serde_json::to_string_pretty(&points)?.as_bytes(),
    )?;
    write_csv(&a.out.join("frames.csv"), &lab.rows)?;
    let series = vec![(
        "integrator",
        points
            .iter()
            .filter(|p| p.stable)
            .map(|p| (if tt { p.tt_gain } else { p.gain }, p.median_nm))
            .collect::<Vec<_>>(),
    )];
    plots::scan(
        &a.out.join("scan.png"),
        &format!("Scan of the integrator's {label}"),
        label,
        false,
        &series,
    )
    .map_err(|e| anyhow::anyhow!("scan plot: {e}"))?;
    print!("{md}");
    println!("wrote {}", a.out.display());
    Ok(())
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
    plumbing::outputs::directory(&a.out, "--out")?;
    if matches!(a.param, ScanParam::Gain | ScanParam::TtGain) {
        return scan_integrator(cfg, a);
    }
    // A scan studies the settings it is given: α and n stay as configured.
    let mut cfg = cfg.clone();
    cfg.predictor.choose_alpha = false;
    cfg.predictor.choose_history = false;
    let cfg = &cfg;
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
                ScanParam::Gain | ScanParam::TtGain => unreachable!("scanned by scan_integrator"),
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
    plumbing::outputs::replace(&a.out.join("scan.md"), md.as_bytes())?;
    plumbing::outputs::replace(
        &a.out.join("scan.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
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
