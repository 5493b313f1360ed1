//! pwfcctl: the operator's command line for a running pwfcd, over its
//! control socket (newline-delimited JSON, protocol::control).
//!
//! Exit status: 0 done; 1 the daemon refused or failed (the reason is
//! printed); 2 a usage error; 3 no daemon answers on the socket; 4 this
//! user may read but not change the loop.
//!
//! What it must never do: link the service, the simulator or faer (it runs
//! on operators' machines: `cargo tree -p pwfcctl -e normal` shows none).

use clap::{Parser, Subcommand};
use plumbing::client::{Client, Failure};
use protocol::control::{self, Command, ErrorCode, Status};
use protocol::services::ControllerMode;

mod onoff;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "pwfcctl",
    version,
    about = "Control a running pwfcd: status, mode, settings, filters"
)]
struct Cli {
    /// The daemon's control socket (default: found from --prefix, or $PWFC_SOCKET).
    #[arg(long, global = true)]
    socket: Option<PathBuf>,
    /// The daemon's service.prefix.
    #[arg(long, global = true, default_value = protocol::services::DEFAULT_PREFIX)]
    prefix: String,
    /// Print the daemon's reply as JSON instead of text.
    #[arg(long, global = true)]
    json: bool,
    /// Seconds to wait for a reply.
    #[arg(long, global = true, default_value_t = 10.0)]
    timeout: f64,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Mode, loop, rate, residual, latency, filter, worker and settings.
    Status,
    /// Switch the controller: integrator or predictor (bumpless, at a frame boundary).
    Mode {
        #[arg(value_parser = ["integrator", "predictor"])]
        mode: String,
    },
    /// A run-time setting, or all of them.
    Get { key: Option<String> },
    /// Change a run-time setting, e.g. `set predictor.mix 0.4`.
    Set { key: String, value: String },
    /// Build a new filter now.
    Rebuild,
    /// Stop the automatic rebuilds.
    Freeze,
    /// Resume the automatic rebuilds.
    Thaw,
    /// Save the filter in service as PATH.npy, PATH.bias.npy, PATH.json.
    SaveFilter { path: PathBuf },
    /// Validate a filter file on live POL and put it in service if it passes.
    LoadFilter { path: PathBuf },
    /// Hold the mirrors flat and stop integrating.
    OpenLoop,
    /// Integrate again from the flat mirror.
    CloseLoop,
    /// Zero the integrators once.
    Flatten,
    /// A live view refreshed in place (Ctrl-C ends it).
    Watch {
        /// Refreshes per second.
        #[arg(long, default_value_t = 2.0)]
        rate: f64,
    },
    /// Stop the daemon.
    Shutdown,
    /// The paper's experiments against the running daemon.
    Experiment {
        #[command(subcommand)]
        kind: ExperimentCmd,
    },
}

#[derive(Subcommand)]
enum ExperimentCmd {
    /// Alternate predictor and integrator blocks through the socket, reading
    /// PREFIX/trs/metrics; writes frames.csv, summary.md, summary.json,
    /// histogram.png, timeseries.png as `pwfcd experiment onoff` does.
    Onoff {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Blocks, starting with the predictor.
        #[arg(long, default_value_t = 4)]
        blocks: u32,
        /// Seconds per block.
        #[arg(long, default_value_t = 60.0)]
        block_seconds: f64,
        /// Frames left out of the statistics after each switch.
        #[arg(long, default_value_t = 500)]
        discard: u64,
        /// Seconds to wait for the first validated filter.
        #[arg(long, default_value_t = 600.0)]
        wait_filter: f64,
        /// Metrics frames this client may fall behind (≤ the daemon's service.subscriber_buffer_frames).
        #[arg(long, default_value_t = 2000)]
        buffer_frames: usize,
        /// Let the worker rebuild filters during the run (default: frozen, thawed after).
        #[arg(long)]
        keep_rebuilding: bool,
    },
}

/// A value as typed: JSON if it parses (0.4, true, "text"), a string otherwise (persistence).
fn parse_value(v: &str) -> serde_json::Value {
    serde_json::from_str(v).unwrap_or_else(|_| serde_json::Value::String(v.to_string()))
}

fn absolute(p: &std::path::Path) -> String {
    std::path::absolute(p)
        .unwrap_or_else(|_| p.to_path_buf())
        .display()
        .to_string()
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let command = match &cli.command {
        Cmd::Status => Command::Status,
        Cmd::Mode { mode } => Command::Mode {
            mode: if mode == "predictor" {
                ControllerMode::Predictor
            } else {
                ControllerMode::Integrator
            },
        },
        Cmd::Get { key } => Command::Get { key: key.clone() },
        Cmd::Set { key, value } => Command::Set {
            key: key.clone(),
            value: parse_value(value),
        },
        Cmd::Rebuild => Command::Rebuild,
        Cmd::Freeze => Command::Freeze,
        Cmd::Thaw => Command::Thaw,
        Cmd::SaveFilter { path } => Command::SaveFilter {
            path: absolute(path),
        },
        Cmd::LoadFilter { path } => Command::LoadFilter {
            path: absolute(path),
        },
        Cmd::OpenLoop => Command::OpenLoop,
        Cmd::CloseLoop => Command::CloseLoop,
        Cmd::Flatten => Command::Flatten,
        Cmd::Shutdown => Command::Shutdown,
        Cmd::Experiment {
            kind:
                ExperimentCmd::Onoff {
                    out,
                    blocks,
                    block_seconds,
                    discard,
                    wait_filter,
                    buffer_frames,
                    keep_rebuilding,
                },
        } => {
            let args = onoff::LiveOnOffArgs {
                out: out.clone(),
                blocks: *blocks,
                block_seconds: *block_seconds,
                discard: *discard,
                wait_filter_s: *wait_filter,
                buffer_frames: *buffer_frames,
                keep_rebuilding: *keep_rebuilding,
            };
            return match Client::connect(cli.socket.as_deref(), &cli.prefix, cli.timeout) {
                Err(e) => {
                    eprintln!("pwfcctl: {e}");
                    ExitCode::from(3)
                }
                Ok(mut client) => match onoff::onoff_live(&mut client, &cli.prefix, &args) {
                    Ok(_) => ExitCode::SUCCESS,
                    Err(e) => {
                        eprintln!("pwfcctl: experiment onoff: {e:#}");
                        ExitCode::from(1)
                    }
                },
            };
        }
        Cmd::Watch { rate } => {
            if !(rate.is_finite()
                && (control::MIN_SUBSCRIBE_HZ..=control::MAX_SUBSCRIBE_HZ).contains(rate))
            {
                eprintln!(
                    "pwfcctl: --rate {rate}: allowed {} to {} refreshes a second",
                    control::MIN_SUBSCRIBE_HZ,
                    control::MAX_SUBSCRIBE_HZ
                );
                return ExitCode::from(2);
            }
            Command::Subscribe { rate_hz: *rate }
        }
    };
    let outcome =
        Client::connect(cli.socket.as_deref(), &cli.prefix, cli.timeout).and_then(|mut client| {
            if let Command::Subscribe { .. } = command {
                watch(&mut client, &command, cli.json)
            } else {
                let result = client.call(&command)?;
                print_result(&cli, &command, &result);
                Ok(())
            }
        });
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Connect(m)) => {
            eprintln!("pwfcctl: {m}");
            ExitCode::from(3)
        }
        Err(Failure::Io(m)) => {
            eprintln!("pwfcctl: {m}");
            ExitCode::from(1)
        }
        Err(Failure::Reply(r)) => {
            let e = r.error.unwrap_or(control::ErrorReply {
                code: ErrorCode::Failed,
                message: "error without a reason".into(),
            });
            if cli.json {
                println!("{}", serde_json::to_string(&e).unwrap_or_default());
            }
            eprintln!("pwfcctl: {}: {}", command.name(), e.message);
            ExitCode::from(if e.code == ErrorCode::PermissionDenied {
                4
            } else {
                1
            })
        }
    }
}

fn print_result(cli: &Cli, command: &Command, result: &serde_json::Value) {
    if cli.json {
        println!(
            "{}",
            serde_json::to_string_pretty(result).unwrap_or_default()
        );
        return;
    }
    match command {
        Command::Status => match serde_json::from_value::<Status>(result.clone()) {
            Ok(s) => print!("{}", protocol::render::table(&s)),
            Err(e) => {
                eprintln!("pwfcctl: this status cannot be shown as a table ({e}): a pwfcd of another version? Its reply as it came:");
                println!("{result}");
            }
        },
        Command::Get { key: None } => {
            if let Some(map) = result.as_object() {
                for (k, v) in map {
                    println!("{k} = {v}");
                }
            }
        }
        Command::Get { key: Some(_) } => println!("{}", result["value"]),
        Command::Set { key, .. } => println!(
            "{key}: {} → {}\n{}",
            result["old"],
            result["new"],
            result["effect"].as_str().unwrap_or("")
        ),
        _ => {
            let text = ["message", "done", "rebuild"]
                .iter()
                .find_map(|k| result[k].as_str())
                .map(str::to_string)
                .unwrap_or_else(|| result.to_string());
            println!("{}: {text}", command.name());
        }
    }
}

fn watch(client: &mut Client, command: &Command, json: bool) -> Result<(), Failure> {
    let id = client.send(command)?;
    // The stream has no end of its own: no read timeout.
    client.wait_forever();
    loop {
        let r = client.receive()?;
        if r.id != id {
            continue;
        }
        if !r.ok {
            return Err(Failure::Reply(r));
        }
        let Some(result) = r.result else { continue };
        if json {
            println!("{result}");
            continue;
        }
        let Ok(s) = serde_json::from_value::<Status>(result) else {
            continue;
        };
        // Refresh in place, like top.
        print!("\x1b[H\x1b[2J");
        print!("{}", protocol::render::watch_screen(&s, &control_time()));
        std::io::stdout().flush().ok();
    }
}

fn control_time() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format!(
        "{:02}:{:02}:{:02} UTC",
        (t / 3600) % 24,
        (t / 60) % 60,
        t % 60
    )
}
