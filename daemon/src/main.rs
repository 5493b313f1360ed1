//! pwfcd: the pwfc daemon's command line, and nothing else: each command
//! parses its arguments and calls the crate that does the work. With no
//! command it runs the service (`service`: the loop at the frame rate on the
//! embedded simulated Keck-II, the TRS on iceoryx2, the filter worker).
//! `hardware` runs the simulated camera and DM as their own process;
//! `record` subscribes to the TRS and writes FITS tables or numpy files
//! (`telemetry`); `simulate`, `train`, `experiment` and `benchmark` are the
//! laboratory (`lab`); `config` prints or checks configurations.

use lab::{benchmark, experiment, simulate};
use telemetry::record;

use anyhow::Context;
use clap::{Parser, Subcommand};
use config::Config;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "pwfcd",
    version,
    about = "pwfc predictive wavefront control daemon"
)]
struct Cli {
    /// Configuration file (TOML). Without it the embedded default runs:
    /// simulated Keck-II at 1 kHz, KAON 303, r0 = 0.20 m, a V = 6.5 star.
    #[arg(long, short, global = true)]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set loop.gain=0.3 --set sim.mode=bench (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    overrides: Vec<String>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the service until SIGINT or SIGTERM (the default): the loop at the
    /// frame rate, telemetry on PREFIX/trs/*, the filter worker.
    Run,
    /// Run the simulated camera and DM as their own process on PREFIX/wfs/frames
    /// and PREFIX/dm/commands, for a daemon with service.hardware = "external".
    Hardware {
        /// Print the hardware interface's services and byte layouts as
        /// Markdown (docs/hardware.md holds them) and exit.
        #[arg(long)]
        describe: bool,
        /// With --describe: the same as JSON (version, layouts, limits), for
        /// a program in another language to check its structures against.
        #[arg(long, requires = "describe")]
        json: bool,
    },
    /// Check a camera and DM process of your own against the hardware
    /// interface (docs/hardware.md), rule by rule: the announcement, the
    /// frame service and its buffer, the frame event, the clock, the frame
    /// counter, the light-source handshake, the commands, the rate. Run it
    /// instead of the daemon, with the daemon's config. Exits 1 if a rule fails.
    HardwareCheck {
        /// Seconds of frames to watch.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// The findings as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Benchmark the service at Keck size (M = 349, 616 slopes, n = 10) on a
    /// replayed camera: compute latency apart from OS wake-up jitter, dropped
    /// frames, deadline misses, unpaced throughput. Prints a table and JSON.
    Benchmark {
        /// Seconds to run.
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
        /// Frame rate, Hz.
        #[arg(long, default_value_t = 2000.0)]
        rate: f64,
        /// Also write the figures to this JSON file.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Closed-loop frames rendered once and replayed.
        #[arg(long, default_value_t = 256)]
        replay_frames: usize,
    },
    /// Beyond one host, over Zenoh ([link]; docs/link.md): `serve` beside
    /// the daemon, `mirror` on another host.
    Link {
        #[command(subcommand)]
        action: LinkAction,
    },
    /// On another host: build the filter from the loop's POL (through the
    /// loop's `pwfcd link serve`, link.connect) with the loop's running
    /// settings, and offer it back; the daemon takes it with
    /// predictor.trainer = "remote" or "remote-or-local".
    Trainer {
        /// Threads a build uses (0: every core of this host).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Damage every offer on purpose (checksum or geometry), to see the
        /// loop's link refuse it.
        #[arg(long, hide = true)]
        fault: Option<link::trainer::Fault>,
    },
    /// A browser view of a running daemon (its own process): live traces,
    /// status and the mode switch, on web.bind (loopback by default).
    Web {
        /// Listen here instead of web.bind (port 0: a free port, logged).
        #[arg(long)]
        bind: Option<std::net::SocketAddr>,
        /// The daemon's control socket (default: the prefix's).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// Stop after this many seconds (default: at SIGINT or SIGTERM).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Record telemetry from a running daemon to FITS tables or numpy files (DIR/NAME.fits + recording.json).
    Record {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// A service to record (repeatable): pol, residual, slopes, commands, metrics, camera (raw frames).
        #[arg(long = "service", value_enum, required = true)]
        services: Vec<record::Source>,
        /// File format: fits (flushed every second, readable after a crash) or npy.
        #[arg(long, value_enum, default_value_t = record::Format::Fits)]
        format: record::Format,
        /// Start a new file (NAME.0001.fits, ...) after this many frames of a service.
        #[arg(long)]
        rotate_frames: Option<u64>,
        /// Start a new file after this many seconds.
        #[arg(long)]
        rotate_seconds: Option<f64>,
        /// Stop with an error when a service sends no frame for this many seconds.
        #[arg(long, default_value_t = 10.0)]
        idle_timeout: f64,
        /// Frames in DIR/aot.fits (AOT 2.0.0: the slopes and commands both hold); 0: no AOT file.
        #[arg(long, default_value_t = 60_000)]
        aot_frames: u64,
        /// Stop after this many frames of each service.
        #[arg(long)]
        frames: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Do not ask for the recent history when connecting (start from the next frame).
        #[arg(long)]
        no_history: bool,
        /// Seconds to wait for the daemon's services to appear.
        #[arg(long, default_value_t = 60.0)]
        wait: f64,
        /// Replace a recording already in --out (without it, one is refused).
        #[arg(long)]
        force: bool,
    },
    /// Write DIR/aot.fits (AOT 2.0.0) from a FITS recording in DIR, complete or cut short.
    Aot {
        /// The recording's directory (slopes and commands files in it).
        dir: PathBuf,
        /// The first frames both slopes and commands hold.
        #[arg(long, default_value_t = 60_000)]
        frames: u64,
    },
    /// Run the loop unpaced, as fast as the CPU goes, and print a summary.
    Simulate {
        /// Frames to run after calibration.
        #[arg(long)]
        frames: u64,
        /// Frames at the start left out of the statistics (the loop closing).
        #[arg(long, default_value_t = 200)]
        settle: u64,
        /// Print the summary as one JSON object on stdout.
        #[arg(long)]
        json: bool,
        /// Write every frame's metrics to this CSV file.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// The paper's experiments on the simulator, unpaced: on/off blocks or parameter scans.
    Experiment {
        #[command(subcommand)]
        kind: ExperimentKind,
    },
    /// Build a filter from a recorded POL sequence (pwfcd record's pol.fits or pol.npy, or an .npy of shape (frames, 349)) or,
    /// without --pol, from POL simulated while the integrator runs; write it for
    /// numpy/astropy and for predictor.filter_file.
    Train {
        /// Output prefix: writes PREFIX.npy, PREFIX.bias.npy and PREFIX.json.
        #[arg(long)]
        out: PathBuf,
        /// A recorded POL sequence to train on (pol.fits, pol.npy or a (frames, 349) .npy).
        #[arg(long)]
        pol: Option<PathBuf>,
        /// Also save the simulated POL sequence to this .npy file.
        #[arg(long)]
        save_pol: Option<PathBuf>,
    },
    /// Print or check configurations.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
}

#[derive(Subcommand)]
enum ExperimentKind {
    /// Alternate predictor and integrator blocks on one continuous atmosphere,
    /// after training the filter on POL gathered while the integrator runs.
    Onoff {
        /// Output directory (frames.csv, summary.md, summary.json, histogram.png, timeseries.png).
        #[arg(long)]
        out: PathBuf,
        /// The paper's on-sky m = 0.4 (with the α our scan found best for it)
        /// instead of the best stable m and α of our scans.
        #[arg(long)]
        paper: bool,
        /// Blocks, starting with the predictor.
        #[arg(long, default_value_t = 8)]
        blocks: u32,
        /// Frames per block.
        #[arg(long, default_value_t = 20000)]
        block_frames: u64,
        /// Frames left out of the statistics after each switch.
        #[arg(long, default_value_t = 500)]
        discard: u64,
        #[command(flatten)]
        integrator: experiment::IntegratorArgs,
        /// The integrator compared with: as given, or the best of a gain
        /// scan (then a tip/tilt-gain scan) run first on the same atmosphere.
        #[arg(long, value_enum, default_value_t = experiment::Baseline::Given)]
        baseline: experiment::Baseline,
        /// Frames per point of the --baseline best search.
        #[arg(long, default_value_t = 10000)]
        baseline_frames: u64,
    },
    /// `onoff --baseline best` at each guide-star magnitude × wind scale:
    /// one table (grid.md, grid.json) and one figure (grid.png). Long: about
    /// a minute a cell at the defaults here.
    Grid {
        /// Output directory (one sub-directory a cell, grid.md, grid.json, grid.png).
        #[arg(long)]
        out: PathBuf,
        /// Guide-star V magnitudes.
        #[arg(long, value_delimiter = ',', default_value = "6.5,8,10,12")]
        magnitudes: Vec<f64>,
        /// Wind speed factors (sim.turbulence.wind_scale).
        #[arg(long, value_delimiter = ',', default_value = "0.5,1,2")]
        wind_scales: Vec<f64>,
        /// Blocks of each cell's on/off, starting with the predictor.
        #[arg(long, default_value_t = 4)]
        blocks: u32,
        /// Frames per block.
        #[arg(long, default_value_t = 10000)]
        block_frames: u64,
        /// Frames left out of the statistics after each switch.
        #[arg(long, default_value_t = 500)]
        discard: u64,
        /// Frames per point of each cell's best-integrator search.
        #[arg(long, default_value_t = 5000)]
        baseline_frames: u64,
        /// Read the cells an earlier run finished (their summary.json in
        /// --out) instead of running them again: an interrupted grid goes
        /// on, a finished one is tabled and drawn again.
        #[arg(long)]
        resume: bool,
    },
    /// Sweep m, α, n, l or τ (each point runs the predictor and then the
    /// integrator), or the integrator's gain or tip/tilt gain alone.
    Scan {
        /// Output directory (frames.csv, scan.md, scan.json, scan.png).
        #[arg(long)]
        out: PathBuf,
        /// The parameter to sweep.
        #[arg(long, value_enum)]
        param: experiment::ScanParam,
        /// Comma-separated values, e.g. 0,0.2,0.4,0.6,0.8,1.
        #[arg(long, value_delimiter = ',', required = true)]
        values: Vec<f64>,
        /// Scan with both regularisations (toward persistence and toward zero).
        #[arg(long)]
        both_regularisations: bool,
        /// Frames per point for each controller.
        #[arg(long, default_value_t = 10000)]
        point_frames: u64,
        /// Frames left out of the statistics after each switch.
        #[arg(long, default_value_t = 500)]
        discard: u64,
        #[command(flatten)]
        integrator: experiment::IntegratorArgs,
    },
}

#[derive(Subcommand)]
enum LinkAction {
    /// On the loop's host, beside the daemon: the TRS services of
    /// link.services out to other hosts, filters from a remote trainer in
    /// (handed to the daemon, which validates them), on link.listen.
    Serve {
        /// The daemon's control socket (default: the prefix's).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// No daemon: send a load of this many actuators' width (slopes
        /// 616/349 as many) on every service of link.services, to measure
        /// the link alone (docs/link.md).
        #[arg(long, value_name = "ACTUATORS")]
        synthetic: Option<usize>,
        /// With --synthetic: frames a second.
        #[arg(long, default_value_t = 1000.0, requires = "synthetic")]
        rate: f64,
        /// With --synthetic: the slopes' width (default 616/349 of the
        /// actuators: Keck's ratio; HAKA's is 4 300 for 2 724).
        #[arg(long, requires = "synthetic")]
        slopes: Option<usize>,
    },
    /// On another host: the loop's TRS services (service.prefix, from
    /// link.connect) as local services under link.mirror_prefix, for
    /// `pwfcd record` and other subscribers there.
    Mirror,
}

#[derive(Subcommand)]
enum ConfigAction {
    /// Print the complete default configuration with comments.
    Default {
        /// The systemd deployment's copy instead (deploy/pwfcd.toml): the
        /// socket and the operators belong to the group pwfc-operators.
        #[arg(long)]
        deploy: bool,
    },
    /// Every key with its default and meaning, as Markdown (docs/configuration.md's tables).
    Reference,
    /// Validate a configuration file; exit status 0 when it is usable.
    Check { file: PathBuf },
}

fn load(cli: &Cli) -> Result<Config, config::ConfigError> {
    match &cli.config {
        Some(path) => Config::load(path, &cli.overrides),
        None => Config::embedded(&cli.overrides),
    }
}

fn init_logging(cfg: &Config) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(&cfg.logging.level));
    // Colours only on a terminal: not in the journal or a log file.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    match cfg.logging.format {
        config::LogFormat::Json => builder.json().init(),
        config::LogFormat::Text => builder.init(),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("pwfcd: error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match &cli.command {
        Some(Command::Config {
            action: ConfigAction::Default { deploy },
        }) => {
            if *deploy {
                print!("{}", config::deploy_toml());
            } else {
                print!("{}", config::DEFAULT_TOML);
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Config {
            action: ConfigAction::Reference,
        }) => {
            print!("{}", config::reference_markdown());
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Config {
            action: ConfigAction::Check { file },
        }) => match Config::load(file, &cli.overrides) {
            Ok(cfg) => {
                if let Err(e) = plumbing::iox::check_shared_memory(
                    &cfg.service,
                    plumbing::iox::bound_widths(&cfg),
                    std::path::Path::new("/dev/shm"),
                ) {
                    eprintln!("{}: {e:#}", file.display());
                    return Ok(ExitCode::from(2));
                }
                // The operators and groups it names, on this machine: a file
                // is often checked on another machine than the one it runs
                // on, so a name missing here is a warning; pwfcd refuses to
                // start with it (before calibration).
                if let Err(e) = service::control::Access::from_config(&cfg.control) {
                    eprintln!(
                        "{}: warning: {e:#}: pwfcd will refuse to start on this machine until it exists (deploy/pwfcd.sysusers creates pwfc-operators)",
                        file.display()
                    );
                }
                // The files the config names, as the daemon will read them.
                match service::startup::configured_filter(&cfg) {
                    Ok(Some(f)) => println!(
                        "predictor.filter_file = {}: ok (filter {}, n = {}, score {:.3})",
                        cfg.predictor.filter_file,
                        f.meta.id,
                        f.meta.history,
                        f.meta.validation.score
                    ),
                    Ok(None) => {}
                    Err(e) => {
                        eprintln!("{}: {e:#}", file.display());
                        return Ok(ExitCode::from(2));
                    }
                }
                println!(
                    "{}: ok ({} mode, {} Hz, gain {}, latency {} frames)",
                    file.display(),
                    match cfg.sim.mode {
                        config::SimMode::Sky => "sky",
                        config::SimMode::Bench => "bench",
                    },
                    cfg.r#loop.frame_rate_hz,
                    cfg.r#loop.gain,
                    cfg.r#loop.latency_frames
                );
                Ok(ExitCode::SUCCESS)
            }
            Err(e) => {
                eprintln!("{e}");
                Ok(ExitCode::from(2))
            }
        },
        Some(Command::Simulate {
            frames,
            settle,
            json,
            csv,
        }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            simulate::simulate(&cfg, *frames, *settle, *json, csv.as_deref())
                .context("simulation failed")?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Aot { dir, frames }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            if *frames == 0 {
                anyhow::bail!("--frames 0: give at least 1 frame");
            }
            let n = record::write_aot(&cfg, dir, *frames as usize)?;
            eprintln!(
                "{}: {n} frames of slopes and commands",
                dir.join("aot.fits").display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Train { out, pol, save_pol }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            plumbing::outputs::file(out, "--out")?;
            if let Some(p) = save_pol {
                plumbing::outputs::file(p, "--save-pol")?;
            }
            simulate::train_command(&cfg, out, pol.as_deref(), save_pol.as_deref())?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Experiment { kind }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            match kind {
                ExperimentKind::Onoff {
                    out,
                    paper,
                    blocks,
                    block_frames,
                    discard,
                    integrator,
                    baseline,
                    baseline_frames,
                } => {
                    plumbing::outputs::directory(out, "--out")?;
                    let defaults = config::PredictorConfig::default();
                    let user_mix = cfg.predictor.mix != defaults.mix;
                    let user_alpha = cfg.predictor.alpha_relative != defaults.alpha_relative;
                    let args = experiment::OnOffArgs {
                        integrator: *integrator,
                        baseline: *baseline,
                        baseline_frames: *baseline_frames,
                        out: out.clone(),
                        paper: *paper,
                        blocks: *blocks,
                        block_frames: *block_frames,
                        discard: *discard,
                    };
                    experiment::onoff(&cfg, &args, user_mix, user_alpha)?;
                }
                ExperimentKind::Grid {
                    out,
                    magnitudes,
                    wind_scales,
                    blocks,
                    block_frames,
                    discard,
                    baseline_frames,
                    resume,
                } => {
                    plumbing::outputs::directory(out, "--out")?;
                    let defaults = config::PredictorConfig::default();
                    let args = experiment::GridArgs {
                        out: out.clone(),
                        magnitudes: magnitudes.clone(),
                        wind_scales: wind_scales.clone(),
                        blocks: *blocks,
                        block_frames: *block_frames,
                        discard: *discard,
                        baseline_frames: *baseline_frames,
                        resume: *resume,
                    };
                    experiment::grid(
                        &cfg,
                        &args,
                        cfg.predictor.mix != defaults.mix,
                        cfg.predictor.alpha_relative != defaults.alpha_relative,
                    )?;
                }
                ExperimentKind::Scan {
                    out,
                    param,
                    values,
                    both_regularisations,
                    point_frames,
                    discard,
                    integrator,
                } => {
                    plumbing::outputs::directory(out, "--out")?;
                    let args = experiment::ScanArgs {
                        integrator: *integrator,
                        out: out.clone(),
                        param: *param,
                        values: values.clone(),
                        both_regularisations: *both_regularisations,
                        point_frames: *point_frames,
                        discard: *discard,
                    };
                    experiment::scan(&cfg, &args)?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        None | Some(Command::Run) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            service::run(&cfg, service::Options::default())?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Benchmark {
            seconds,
            rate,
            json,
            replay_frames,
        }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            if let Some(path) = json {
                plumbing::outputs::file(path, "--json")?;
            }
            let args = benchmark::BenchmarkArgs {
                seconds: *seconds,
                rate_hz: *rate,
                json: json.clone(),
                replay_frames: *replay_frames,
            };
            benchmark::run(&cfg, &args)?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Hardware {
            describe: true,
            json,
        }) => {
            if *json {
                println!("{}", protocol::spec::interface_json());
            } else {
                print!("{}", protocol::spec::hardware_markdown());
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::HardwareCheck { seconds, json }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            if !(*seconds > 0.0 && *seconds <= 3600.0) {
                anyhow::bail!("--seconds {seconds}: give 0 < seconds ≤ 3600");
            }
            let findings = service::conformance::check(&cfg, *seconds)?;
            if *json {
                println!("{}", service::conformance::render_json(&findings));
            } else {
                print!("{}", service::conformance::render(&findings));
            }
            Ok(if findings.iter().all(|f| f.pass) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Some(Command::Hardware {
            describe: false, ..
        }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            service::run_hardware(&cfg)?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Link { action }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            let watch = plumbing::signals::Watch::start()?;
            let stop = watch.flag();
            match action {
                LinkAction::Serve {
                    socket,
                    synthetic,
                    rate,
                    slopes,
                } => {
                    let synthetic = match synthetic {
                        Some(a) if !(1..=protocol::services::MAX_ACTUATORS).contains(a) => {
                            anyhow::bail!(
                                "--synthetic {a}: give 1 to {} actuators",
                                protocol::services::MAX_ACTUATORS
                            )
                        }
                        Some(_) if !(rate.is_finite() && *rate > 0.0 && *rate <= 100_000.0) => {
                            anyhow::bail!("--rate {rate}: give 0 < frames a second ≤ 100 000")
                        }
                        Some(a) => Some(link::serve::Synthetic {
                            actuators: *a,
                            slopes: slopes.unwrap_or((*a * 616).div_ceil(349)).max(1),
                            rate_hz: *rate,
                        }),
                        None => None,
                    };
                    link::serve::serve(&cfg, socket.as_deref(), synthetic, &stop)?
                }
                LinkAction::Mirror => link::mirror::mirror(&cfg, &stop)?,
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Trainer { threads, fault }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            let watch = plumbing::signals::Watch::start()?;
            link::trainer::trainer(&cfg, *threads, *fault, &watch.flag())?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Web {
            bind,
            socket,
            seconds,
        }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            if let Some(s) = seconds {
                if !(s.is_finite() && *s > 0.0 && *s < 1e9) {
                    anyhow::bail!("--seconds {s}: give a positive number of seconds");
                }
            }
            web::serve(
                &cfg,
                &web::WebArgs {
                    bind: *bind,
                    socket: socket.clone(),
                    seconds: *seconds,
                },
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Record {
            out,
            services,
            format,
            rotate_frames,
            rotate_seconds,
            idle_timeout,
            aot_frames,
            frames,
            seconds,
            no_history,
            wait,
            force,
        }) => {
            let cfg = load(&cli).map_err(|e| anyhow::anyhow!("{e}"))?;
            init_logging(&cfg);
            let args = record::RecordArgs {
                services: services.clone(),
                format: *format,
                rotate_frames: *rotate_frames,
                rotate_seconds: *rotate_seconds,
                idle_timeout_s: *idle_timeout,
                aot_frames: *aot_frames,
                frames: *frames,
                seconds: *seconds,
                out: out.clone(),
                history: !no_history,
                wait_s: *wait,
                force: *force,
            };
            record::record(&cfg, &args)?;
            Ok(ExitCode::SUCCESS)
        }
    }
}
