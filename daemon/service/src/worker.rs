//! The soft-real-time filter worker. It subscribes to `PREFIX/trs/pol` like
//! any other subscriber, keeps the last l + validation POL frames, and every
//! `predictor.rebuild_interval_s` (or when asked) trains a new filter on a
//! thread of its own, validates it on the held-out frames and hands it to the
//! hard-real-time thread through a lock-free ring. Filters the pipeline takes
//! out of service come back through another ring and are freed here.
//!
//! Training on frames recorded while the predictor runs is correct: the POL
//! is built from the command that was actually applied.

use anyhow::anyhow;
use config::Config;
use plumbing::iox::{self, Qos};
use protocol::control::WorkerStatus;
use protocol::services::{ServiceNames, TelemetryHeader, Trs};
use rtc::filter::{self, Filter, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::ControlLaw;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// What the worker trains and how often: rereads at every build, so a
/// `set` from the control socket takes effect at the next one.
#[derive(Clone, Debug)]
pub struct WorkerSettings {
    pub training: TrainingParams,
    /// The law the loop runs (a closed-loop filter must fit it).
    pub law: ControlLaw,
    /// l, and the held-out frames after it.
    pub training_frames: usize,
    pub validation_frames: usize,
    /// None: rebuild only when asked.
    pub interval: Option<Duration>,
    /// Increases with every change that needs a new filter; a build for an
    /// older generation is discarded (the change queued its own build).
    pub generation: u64,
    /// Who trains (predictor.trainer) and, with "remote-or-local", how long
    /// the remote trainer may be silent before the worker builds.
    pub trainer: config::Trainer,
    pub remote_silence: Duration,
}

impl WorkerSettings {
    pub fn from_config(cfg: &Config, generation: u64) -> WorkerSettings {
        let p = &cfg.predictor;
        WorkerSettings {
            training: TrainingParams::from_config(cfg),
            law: ControlLaw::from_config(cfg),
            training_frames: p.training_frames as usize,
            validation_frames: p.validation_frames as usize,
            interval: (p.rebuild_interval_s > 0.0)
                .then(|| Duration::from_secs_f64(p.rebuild_interval_s)),
            generation,
            trainer: p.trainer,
            remote_silence: Duration::from_secs_f64(p.remote_silence_s),
        }
    }

    fn capacity(&self) -> usize {
        self.training_frames + self.validation_frames
    }
}

/// A filter file to validate on live POL; the answer comes back on `reply`.
pub struct LoadJob {
    pub filter: Box<Filter>,
    pub reply: mpsc::SyncSender<Result<String, String>>,
    /// Where it came from, for the log: "loaded filter", "filter from the
    /// remote trainer …".
    pub origin: String,
}

/// What the worker knows of remote trainers' filters.
#[derive(Debug, Default)]
pub struct RemoteFilters {
    pub last_accepted: Option<Instant>,
    pub accepted: u64,
    pub refused: u64,
}

/// The worker as the rest of the daemon steers it.
pub struct WorkerControl {
    pub settings: Mutex<WorkerSettings>,
    /// What status shows of the worker (`frozen` is the flag below).
    pub status: Mutex<WorkerStatus>,
    /// Build now (SIGUSR1, `pwfcctl rebuild`, a setting that needs a new filter).
    pub rebuild: AtomicBool,
    /// No automatic rebuilds (a requested one still builds).
    pub frozen: AtomicBool,
    /// A filter file waiting for validation.
    pub load: Mutex<Option<LoadJob>>,
    /// A copy of the last filter handed to the pipeline (for save-filter,
    /// and its metadata for status).
    pub in_service: Mutex<Option<Filter>>,
    pub remote: Mutex<RemoteFilters>,
    pub started: Instant,
}

impl WorkerControl {
    pub fn new(cfg: &Config) -> WorkerControl {
        let settings = WorkerSettings::from_config(cfg, 0);
        WorkerControl {
            status: Mutex::new(WorkerStatus {
                frames_needed: settings.capacity(),
                ..WorkerStatus::default()
            }),
            settings: Mutex::new(settings),
            rebuild: AtomicBool::new(false),
            frozen: AtomicBool::new(false),
            load: Mutex::new(None),
            in_service: Mutex::new(None),
            remote: Mutex::new(RemoteFilters::default()),
            started: Instant::now(),
        }
    }

    /// Whether the worker builds on its own schedule now: always with
    /// predictor.trainer = "local", never with "remote", and with
    /// "remote-or-local" while no remote filter was accepted for
    /// remote_silence_s (counted from the start until the first).
    pub fn builds_locally(&self, s: &WorkerSettings) -> bool {
        match s.trainer {
            config::Trainer::Local => true,
            config::Trainer::Remote => false,
            config::Trainer::RemoteOrLocal => {
                let since = self
                    .remote
                    .lock()
                    .unwrap()
                    .last_accepted
                    .unwrap_or(self.started);
                since.elapsed() >= s.remote_silence
            }
        }
    }

    /// New settings from a changed configuration. `rebuild`: the change
    /// needs a new filter, so a build starts now and any build for the old
    /// settings still running is discarded when it ends.
    pub fn update(&self, cfg: &Config, rebuild: bool) {
        let mut s = self.settings.lock().unwrap();
        *s = WorkerSettings::from_config(cfg, s.generation + u64::from(rebuild));
        self.status.lock().unwrap().frames_needed = s.capacity();
        if rebuild {
            self.rebuild.store(true, Ordering::Relaxed);
        }
    }
}

/// The last `capacity` frames of POL, in arrival order, without
/// reallocating, with their frame counters: a gap (lost frames) splits it
/// into contiguous segments, and training adds over them.
pub struct PolWindow {
    /// Values a frame (the actuators).
    m: usize,
    data: Vec<f32>,
    counters: Vec<u64>,
    capacity: usize,
    /// Index of the next frame to write.
    next: usize,
    len: usize,
    /// Frame counter of the newest frame.
    newest: Option<u64>,
    /// Frames since the last gap (the newest contiguous stretch), ≤ len.
    contiguous: usize,
}

impl PolWindow {
    pub fn new(capacity: usize, m: usize) -> PolWindow {
        PolWindow {
            m,
            data: vec![0.0; capacity * m],
            counters: vec![0; capacity],
            capacity,
            next: 0,
            len: 0,
            newest: None,
            contiguous: 0,
        }
    }

    /// Append a frame; returns whether frames were lost before it (a new
    /// segment starts). A counter that goes backwards (a restarted camera)
    /// starts the window again: the older frames cannot be ordered with it.
    /// `values` has the window's width (the collector checks it).
    pub fn push(&mut self, counter: u64, values: &[f32]) -> bool {
        let gap = self.newest.is_some_and(|n| counter != n + 1);
        if self.newest.is_some_and(|n| counter <= n) {
            self.len = 0;
        }
        self.contiguous = if gap {
            1
        } else {
            (self.contiguous + 1).min(self.capacity)
        };
        self.newest = Some(counter);
        let m = self.m;
        self.data[self.next * m..(self.next + 1) * m].copy_from_slice(values);
        self.counters[self.next] = counter;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.contiguous = self.contiguous.min(self.len);
        gap
    }

    pub fn full(&self) -> bool {
        self.len == self.capacity
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// A new capacity, keeping the newest frames that fit.
    pub fn resize(&mut self, capacity: usize) {
        if capacity == self.capacity {
            return;
        }
        let keep = self.len.min(capacity);
        let order: Vec<usize> = self.order(keep).collect();
        let mut new = PolWindow::new(capacity, self.m);
        for (i, j) in order.into_iter().enumerate() {
            let m = self.m;
            new.data[i * m..(i + 1) * m].copy_from_slice(&self.data[j * m..(j + 1) * m]);
            new.counters[i] = self.counters[j];
        }
        new.len = keep;
        new.next = keep % capacity;
        new.newest = self.newest;
        new.contiguous = self.contiguous.min(keep);
        *self = new;
    }

    /// Ring indices of the newest `frames` frames, oldest first.
    fn order(&self, frames: usize) -> impl Iterator<Item = usize> + '_ {
        let n = frames.min(self.len);
        let start = (self.next + self.capacity - n) % self.capacity;
        (0..n).map(move |i| (start + i) % self.capacity)
    }

    /// The newest `frames` frames (or all there are), in time order, as
    /// contiguous segments (oldest first).
    pub fn segments(&self, frames: usize) -> Vec<PolRecord> {
        let m = self.m;
        let mut out: Vec<PolRecord> = Vec::new();
        let mut previous: Option<u64> = None;
        for j in self.order(frames) {
            let k = self.counters[j];
            if previous.is_none_or(|p| k != p + 1) {
                out.push(PolRecord::new(m, k, 0));
            }
            out.last_mut()
                .expect("a segment was started")
                .push(&self.data[j * m..(j + 1) * m]);
            previous = Some(k);
        }
        out
    }

    /// The whole window, as contiguous segments.
    pub fn snapshot(&self) -> Vec<PolRecord> {
        self.segments(self.len)
    }
}

/// What connects the worker to the rest of the daemon.
pub struct Links {
    /// New filters, to the hard-real-time thread.
    pub filters_to_rt: rtrb::Producer<Box<Filter>>,
    /// Each new filter's F₀R (by id), to the thread that prepares K
    /// (service::gains), sent before the filter goes to the RT thread.
    pub heads_to_gains: crate::gains::HeadsTx,
    /// Filters out of service, back from it, to be freed here.
    pub retired: rtrb::Consumer<Box<Filter>>,
    /// Id of the first filter this worker builds.
    pub first_id: u64,
    pub control: Arc<WorkerControl>,
    pub stop: Arc<AtomicBool>,
    pub model: LoopModel,
}

/// What the worker needs of the calibration.
pub struct LoopModel {
    /// The controlled modes: new filters predict only in their span.
    pub seen_modes: faer::Mat<f64>,
    /// The reconstructor R: each filter goes to the pipeline with F₀R
    /// attached (the one matrix of the critical path is built from it).
    pub reconstructor: Vec<f32>,
}

/// Work for the trainer thread.
enum Job {
    Train {
        /// The window as contiguous segments, oldest first.
        segments: Vec<PolRecord>,
        settings: WorkerSettings,
    },
    Validate {
        job: LoadJob,
        /// The newest frames, as contiguous segments.
        segments: Vec<PolRecord>,
        settings: WorkerSettings,
    },
}

/// Start the worker's two threads: the POL collector and the trainer.
pub fn spawn(
    cfg: &Config,
    names: &ServiceNames,
    links: Links,
) -> anyhow::Result<Vec<std::thread::JoinHandle<()>>> {
    let Links {
        filters_to_rt,
        heads_to_gains,
        retired,
        first_id,
        control,
        stop,
        model,
    } = links;
    let (to_trainer, from_collector) = mpsc::sync_channel::<Job>(1);
    let actuators = model.seen_modes.nrows();
    let collector = {
        let (cfg, names, control, stop) =
            (cfg.clone(), names.clone(), control.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-pol-in".into())
            .spawn(move || {
                if let Err(e) = collect(&cfg, &names, actuators, to_trainer, &control, &stop) {
                    tracing::error!(error = %e, "the filter worker's POL subscriber stopped; no new filters will be built");
                }
            })?
    };
    let trainer = {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("pwfc-train".into())
            .spawn(move || {
                train_loop(
                    from_collector,
                    (filters_to_rt, heads_to_gains),
                    retired,
                    first_id,
                    &control,
                    &stop,
                    &model,
                )
            })?
    };
    Ok(vec![collector, trainer])
}

fn collect(
    cfg: &Config,
    names: &ServiceNames,
    actuators: usize,
    to_trainer: mpsc::SyncSender<Job>,
    control: &WorkerControl,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let node = iox::node(&format!("pwfc-filter-worker:{}", names.prefix))?;
    let f = iox::pubsub_slice::<f32, TelemetryHeader>(
        &node,
        &names.trs(Trs::Pol),
        Qos::telemetry(&cfg.service),
        actuators,
    )?;
    let sub = iox::subscriber(&f, cfg.service.subscriber_buffer_frames as usize, 0)?;
    let mut window = PolWindow::new(control.settings.lock().unwrap().capacity(), actuators);
    let mut last_build: Option<Instant> = None;
    let mut unreported_gaps = 0u64;
    let pol_gap = crate::rt::Faults::from_env().pol_gap;
    let mut last_gap_warning: Option<Instant> = None;
    let mut local_fallback = false;
    while !stop.load(Ordering::Relaxed) {
        let settings = control.settings.lock().unwrap().clone();
        window.resize(settings.capacity());
        let mut gaps = 0;
        while let Some(s) = sub.receive().map_err(|e| anyhow!("POL: {e:?}"))? {
            let (header, pol) = (s.user_header(), s.payload());
            if pol.len() != actuators {
                anyhow::bail!(
                    "{} carries {} values a frame: the loop has {actuators} actuators (another daemon's service?)",
                    names.trs(Trs::Pol),
                    pol.len()
                );
            }
            if let Some(every) = pol_gap {
                if header.frame_counter % every == 0 {
                    continue;
                }
            }
            if window.push(header.frame_counter, pol) {
                gaps += 1;
            }
        }
        let frozen = control.frozen.load(Ordering::Relaxed);
        let asked = control.rebuild.load(Ordering::Relaxed);
        let fallback_was = local_fallback;
        local_fallback =
            settings.trainer == config::Trainer::RemoteOrLocal && control.builds_locally(&settings);
        if local_fallback != fallback_was {
            if local_fallback {
                tracing::warn!(
                    silence_s = settings.remote_silence.as_secs_f64(),
                    "no filter from a remote trainer accepted for predictor.remote_silence_s: the local worker builds until one is"
                );
                last_build = None;
            } else {
                tracing::info!("a remote trainer's filter was accepted: the local worker stops building on its own");
            }
        }
        let due = asked
            || !frozen
                && control.builds_locally(&settings)
                && match (last_build, settings.interval) {
                    (None, _) => true,
                    (Some(t), Some(i)) => t.elapsed() >= i,
                    (Some(_), None) => false,
                };
        {
            let mut st = control.status.lock().unwrap();
            st.frames_held = window.len;
            st.frames_contiguous = window.contiguous;
            st.pol_gaps += gaps;
            st.local_fallback = local_fallback;
        }
        // One warning per 10 s at most, with the count since the last.
        unreported_gaps += gaps;
        if unreported_gaps > 0
            && last_gap_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(10))
        {
            tracing::warn!(
                gaps = unreported_gaps,
                "gaps in the POL stream (frames lost: is the machine overloaded?): training leaves out the samples that cross them"
            );
            unreported_gaps = 0;
            last_gap_warning = Some(Instant::now());
        }
        // A filter file to validate: on the newest held-out-sized stretch of POL.
        let needed = settings.validation_frames
            + settings.training.lead_in().unwrap_or(0)
            + settings.training.lookahead()
            + 1;
        let mut load = control.load.lock().unwrap();
        if load.is_some() && window.len >= needed {
            let job = load.take().expect("checked");
            let segments = window.segments(needed);
            if let Err(mpsc::TrySendError::Full(Job::Validate { job, .. })) =
                to_trainer.try_send(Job::Validate {
                    job,
                    segments,
                    settings: settings.clone(),
                })
            {
                *load = Some(job); // the trainer is busy: next turn
            }
        }
        drop(load);
        // The newest frames hold the validation frames, across gaps if
        // need be (each segment judged on its own).
        if due && window.full() {
            // The trainer takes one job at a time; if it is busy the build waits.
            // A request stays pending until a build starts.
            if to_trainer
                .try_send(Job::Train {
                    segments: window.snapshot(),
                    settings,
                })
                .is_ok()
            {
                last_build = Some(Instant::now());
                control.rebuild.store(false, Ordering::Relaxed);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

fn train_loop(
    jobs: mpsc::Receiver<Job>,
    // New filters to the RT thread, and their F₀R to the gain thread.
    (mut to_rt, heads): (rtrb::Producer<Box<Filter>>, crate::gains::HeadsTx),
    mut retired: rtrb::Consumer<Box<Filter>>,
    first_id: u64,
    control: &WorkerControl,
    stop: &AtomicBool,
    model: &LoopModel,
) {
    let seen_modes = &model.seen_modes;
    // Training must not take CPU from the camera and hard-real-time threads:
    // one thread, SCHED_IDLE (it runs only on a CPU nothing else wants, and
    // gives way at once; at nice 19 alone it took 31% of a CPU from them on
    // this 2-core VM, 2026-12-16), nice 19 where SCHED_IDLE is refused.
    // SAFETY: sched_setscheduler and setpriority on this thread (pid/who = 0)
    // take a valid sched_param and have no memory effects.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        if libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) != 0 {
            tracing::warn!(
                error = %std::io::Error::last_os_error(),
                "the filter trainer could not take SCHED_IDLE; it runs at nice 19"
            );
        }
        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
    let mut next_id = first_id;
    let current = |g: u64| control.settings.lock().unwrap().generation == g;
    while !stop.load(Ordering::Relaxed) {
        while let Ok(old) = retired.pop() {
            drop(old);
        }
        let job = match jobs.recv_timeout(Duration::from_millis(100)) {
            Ok(j) => j,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let id = next_id;
        next_id += 1;
        control.status.lock().unwrap().building = true;
        let t0 = Instant::now();
        let outcome = match job {
            Job::Train { segments, settings } => filter::train_segments(
                &segments,
                &settings.training,
                settings.validation_frames,
                id,
                faer::Par::Seq,
                Some(seen_modes.as_ref()),
            )
            .map(|f| (Box::new(f), settings.generation, None))
            .map_err(|e| (e, None)),
            Job::Validate {
                job,
                segments,
                settings,
            } => match validate_loaded(job.filter, id, &segments, &settings, seen_modes) {
                Ok(f) => Ok((f, settings.generation, Some((job.reply, job.origin)))),
                Err(e) => Err((e, Some((job.reply, job.origin)))),
            },
        };
        control.status.lock().unwrap().building = false;
        match outcome {
            Ok((f, generation, reply)) if !current(generation) => {
                let why = "the settings changed during the build; a build for the new ones follows";
                tracing::info!(id, "filter discarded: {why}");
                if let Some((r, _)) = reply {
                    let _ = r.try_send(Err(format!("filter discarded: {why}")));
                }
                drop(f);
            }
            Ok((mut f, _, reply)) => {
                let what = match &reply {
                    Some((_, origin)) => origin.clone(),
                    None => "new filter".to_string(),
                };
                let reply = reply.map(|r| r.0);
                let trained = if reply.is_some() {
                    String::new()
                } else {
                    format!(
                        ", trained on {} samples from {} gap-free segment{}, {}, {}",
                        f.meta.training_frames,
                        f.meta.training_segments,
                        if f.meta.training_segments == 1 {
                            ""
                        } else {
                            "s"
                        },
                        f.meta.alpha_choice(),
                        f.meta.history_choice()
                    ) + &f
                        .meta
                        .law_choice
                        .as_ref()
                        .map_or(String::new(), |c| format!(", the predictor's law {c}"))
                };
                let message = format!(
                    "{what} validated: id {id}, on live POL ({}){trained}, in {:.2} s; the pipeline adopts it at the next frame",
                    f.meta.validation.describe(),
                    t0.elapsed().as_secs_f64()
                );
                tracing::info!(id, "{message}");
                // The copy kept for save-filter and status does not need F₀R.
                let copy = (*f).clone();
                f.attach_reconstructor(&model.reconstructor);
                let _ = heads.send((id, f.head_reconstructor.clone()));
                if to_rt.push(f).is_err() {
                    let why =
                        "the pipeline has not taken the previous filter yet; this one is dropped";
                    tracing::warn!(id, "{why}");
                    if let Some(r) = reply {
                        let _ = r.try_send(Err(why.into()));
                    }
                } else {
                    let mut st = control.status.lock().unwrap();
                    st.builds += 1;
                    *control.in_service.lock().unwrap() = Some(copy);
                    if let Some(r) = reply {
                        let _ = r.try_send(Ok(message));
                    }
                }
            }
            Err((e, reply)) => {
                let what = reply.as_ref().map_or("new filter", |r| r.1.as_str());
                tracing::warn!(id, reason = %e, "{what} rejected; the filter in service stays");
                let reply = reply.map(|r| r.0);
                let mut st = control.status.lock().unwrap();
                st.rejected += 1;
                st.last_rejection = Some(e.clone());
                if let Some(r) = reply {
                    let _ = r.try_send(Err(e));
                }
            }
        }
    }
}

/// A filter from a file, judged on live POL by the rule a new build meets
/// (its file's own score is not trusted), under a new id.
fn validate_loaded(
    mut f: Box<Filter>,
    id: u64,
    segments: &[PolRecord],
    settings: &WorkerSettings,
    seen_modes: &faer::Mat<f64>,
) -> Result<Box<Filter>, String> {
    if let (false, Some(trained)) = (f.fits(&settings.law), f.meta.law) {
        return Err(format!(
            "the filter was trained in closed loop for {trained}; the loop runs {}: retrain it for this law, or set the law first",
            settings.law
        ));
    }
    if !f.meta.outputs_restricted {
        f.restrict_outputs(seen_modes.as_ref());
    }
    let v = f.validate_segments(
        segments,
        settings.validation_frames,
        settings.training.horizon,
    );
    if v.frames * 2 < settings.validation_frames {
        return Err(format!(
            "too many gaps in the newest {} POL frames: only {} could be judged; load it again when the loop runs steadily",
            settings.validation_frames, v.frames
        ));
    }
    filter::accept(&v, &settings.training, f.meta.law.is_some())?;
    tracing::info!(
        file_id = f.meta.id,
        id,
        "loaded filter renumbered for this daemon"
    );
    f.meta.id = id;
    f.meta.validation = v;
    // Its law is chosen on live POL too (the file's choice is not trusted).
    f.meta.law_choice = settings
        .training
        .choose_law
        .and_then(|search| f.choose_law(segments, settings.validation_frames, &search));
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::N_ACTUATORS;

    fn frame(v: f32) -> [f32; N_ACTUATORS] {
        [v; N_ACTUATORS]
    }

    fn firsts(r: &PolRecord) -> Vec<f32> {
        (0..r.frames()).map(|i| r.data[i * N_ACTUATORS]).collect()
    }

    #[test]
    fn window_keeps_the_newest_frames_in_order() {
        let mut w = PolWindow::new(3, N_ACTUATORS);
        for k in 0..5u64 {
            assert!(!w.push(10 + k, &frame(k as f32)));
        }
        let r = w.snapshot();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].first_frame, 12);
        assert_eq!(firsts(&r[0]), vec![2.0, 3.0, 4.0]);
    }

    /// A new l keeps the newest frames that fit, in order, and the window
    /// goes on filling from there; segments(f) takes the tail.
    #[test]
    fn resizing_keeps_the_newest_frames_in_order() {
        let mut w = PolWindow::new(4, N_ACTUATORS);
        for k in 0..6u64 {
            w.push(k, &frame(k as f32));
        }
        assert_eq!(firsts(&w.segments(2)[0]), vec![4.0, 5.0]);
        assert_eq!(w.segments(2)[0].first_frame, 4);
        w.resize(3);
        let s = w.snapshot();
        assert_eq!((s[0].first_frame, firsts(&s[0])), (3, vec![3.0, 4.0, 5.0]));
        w.push(6, &frame(6.0));
        assert_eq!(firsts(&w.snapshot()[0]), vec![4.0, 5.0, 6.0]);
        w.resize(5);
        assert!(!w.full());
        w.push(7, &frame(7.0));
        w.push(8, &frame(8.0));
        assert!(w.full());
        assert_eq!(firsts(&w.snapshot()[0]), vec![4.0, 5.0, 6.0, 7.0, 8.0]);
    }

    /// A gap splits the window into segments instead of emptying it; the
    /// frames since the last gap are counted, and the newest frames come as
    /// segments that never reach across the gap.
    #[test]
    fn a_gap_splits_the_window_into_segments() {
        let mut w = PolWindow::new(6, N_ACTUATORS);
        w.push(1, &frame(1.0));
        w.push(2, &frame(2.0));
        assert!(w.push(4, &frame(4.0)), "frame 3 lost");
        w.push(5, &frame(5.0));
        assert_eq!((w.len, w.contiguous), (4, 2));
        let s = w.snapshot();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].first_frame, firsts(&s[0])), (1, vec![1.0, 2.0]));
        assert_eq!((s[1].first_frame, firsts(&s[1])), (4, vec![4.0, 5.0]));
        let newest = w.segments(3);
        assert_eq!((newest.len(), firsts(&newest[0])), (2, vec![2.0]));
        assert_eq!(firsts(&newest[1]), vec![4.0, 5.0]);
        // Resizing keeps the segments.
        w.resize(3);
        let s = w.snapshot();
        assert_eq!(
            s.iter()
                .map(|r| (r.first_frame, r.frames()))
                .collect::<Vec<_>>(),
            vec![(2, 1), (4, 2)]
        );
        // The gap leaves the window once its older frames are overwritten.
        w.push(6, &frame(6.0));
        w.push(7, &frame(7.0));
        assert_eq!(w.snapshot().len(), 1);
        assert_eq!(w.contiguous, 3);
        // A camera that restarts its counter starts the window again.
        assert!(w.push(1, &frame(9.0)));
        assert_eq!((w.len, w.contiguous, w.snapshot().len()), (1, 1, 1));
    }
}
