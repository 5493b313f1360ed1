//! The one answer to signals for every long-running pwfc command (`run`,
//! `record`, `hardware`, the experiments): SIGTERM and SIGINT stop it
//! cleanly (the mirrors flattened, the files completed), SIGUSR1 asks for a
//! rebuild where there is something to rebuild, and another thread may stop
//! it by setting the shared flag. SIGHUP and SIGUSR2 are logged and
//! ignored: pwfc does not reload its configuration (`pwfcctl set` changes
//! the run-time settings), and a terminal that hangs up must not stop a
//! loop; their default action would kill the process without a clean stop.
//!
//! The handlers are installed by [`Signals::install`] (on the caller's tokio
//! runtime), so a command installs them before the work that a signal must
//! be able to interrupt (a calibration), and [`Signals::until_stop`] waits.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::signal::unix::{signal, Signal, SignalKind};

/// Why [`Signals::until_stop`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stopped {
    Term,
    Int,
    /// Another thread set the flag (a shutdown request, the end of a run).
    Flag,
}

/// SIGTERM, SIGINT, SIGUSR1, SIGHUP and SIGUSR2, installed.
pub struct Signals {
    term: Signal,
    int: Signal,
    usr1: Signal,
    hup: Signal,
    usr2: Signal,
}

impl Signals {
    /// Install the handlers; must run inside a tokio runtime with I/O enabled.
    pub fn install() -> std::io::Result<Signals> {
        Ok(Signals {
            term: signal(SignalKind::terminate())?,
            int: signal(SignalKind::interrupt())?,
            usr1: signal(SignalKind::user_defined1())?,
            hup: signal(SignalKind::hangup())?,
            usr2: signal(SignalKind::user_defined2())?,
        })
    }

    /// Wait for SIGTERM, SIGINT or `stop`; call `on_usr1` at every SIGUSR1.
    /// Logs the signal and sets `stop` before it returns.
    pub async fn until_stop(
        &mut self,
        stop: &Arc<AtomicBool>,
        mut on_usr1: impl FnMut(),
    ) -> Stopped {
        let watch = stop.clone();
        let flagged = async move {
            while !watch.load(Ordering::Relaxed) {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
        };
        tokio::pin!(flagged);
        let why = loop {
            tokio::select! {
                _ = self.term.recv() => { tracing::info!("SIGTERM: stopping"); break Stopped::Term }
                _ = self.int.recv() => { tracing::info!("SIGINT: stopping"); break Stopped::Int }
                _ = self.usr1.recv() => on_usr1(),
                _ = self.hup.recv() => tracing::info!("SIGHUP: ignored (pwfc does not reload its configuration: change run-time settings with pwfcctl set, or restart it)"),
                _ = self.usr2.recv() => tracing::info!("SIGUSR2: ignored (SIGUSR1 asks for a filter rebuild; SIGTERM stops)"),
                _ = &mut flagged => break Stopped::Flag,
            }
        };
        // Whoever waits on the flag (the loop's threads, the recorder's
        // loop, the hardware process) stops now.
        stop.store(true, Ordering::Relaxed);
        why
    }
}

/// Block the calling thread until SIGINT, SIGTERM or another thread sets
/// `stop` (SIGUSR1 is logged and ignored: nothing in this process rebuilds);
/// `stop` is set when this returns.
pub fn wait_for_stop(stop: &Arc<AtomicBool>) -> anyhow::Result<Stopped> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let why = runtime.block_on(async {
        let mut signals = Signals::install()?;
        Ok::<_, std::io::Error>(
            signals
                .until_stop(stop, || {
                    tracing::info!("SIGUSR1: nothing to rebuild in this process")
                })
                .await,
        )
    })?;
    Ok(why)
}

/// SIGINT and SIGTERM watched on a thread of their own, for a command whose
/// work runs on the calling thread (an experiment, the recorder's loop):
/// [`Watch::stopping`] says whether one came; dropping the watch releases
/// the thread. The handlers are in place when [`Watch::start`] returns.
pub struct Watch {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watch {
    pub fn start() -> anyhow::Result<Watch> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("pwfc-signals".into())
            .spawn(move || {
                let runtime = match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(r) => r,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                runtime.block_on(async {
                    match Signals::install() {
                        Ok(mut signals) => {
                            let _ = ready_tx.send(Ok(()));
                            signals
                                .until_stop(&flag, || {
                                    tracing::info!("SIGUSR1: nothing to rebuild in this process")
                                })
                                .await;
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                        }
                    }
                });
            })?;
        ready_rx
            .recv()
            .map_err(|_| anyhow::anyhow!("the signal thread ended before it was ready"))??;
        Ok(Watch {
            stop,
            thread: Some(thread),
        })
    }

    /// Whether SIGINT or SIGTERM came (or [`Watch::flag`] was set).
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// The flag the signals set, for a loop that waits on it.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
