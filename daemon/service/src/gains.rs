//! The thread that prepares the critical path's one matrix K
//! ([`rtc::gain`]) whenever the control law or the filter in service
//! changes, so that the real-time thread only installs it between frames.
//!
//! The RT thread asks ([`rtc::Pipeline::take_gain_request`]) through a ring
//! and wakes this thread; this thread makes K from its copy of R and the F₀R
//! the filter worker sent with each filter (before the filter itself, so it
//! is here when the RT thread asks), and hands it back in one of a few boxes
//! made at start, which circulate: nothing is allocated or freed on the RT
//! thread. Until K arrives (a frame or two) the RT thread's frames take the
//! two products r = R·s and F₀·x, the same law.

use rtc::pipeline::{GainRequest, Gains};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// F₀R of the filters sent most recently (the RT thread may keep an older
/// one in service when it refuses a new one).
const HEADS_KEPT: usize = 3;

/// How long a request naming a filter waits for that filter's F₀R before
/// it is given up (it comes before the filter, so only a fault delays it).
const HEAD_WAIT: Duration = Duration::from_secs(2);

/// Each new filter's F₀R by filter id, from the filter worker.
pub type HeadsTx = mpsc::Sender<(u64, Vec<f32>)>;

/// The RT thread's end of the links.
pub struct RtEnd {
    /// Requests to this thread.
    pub requests: rtrb::Producer<GainRequest>,
    /// K made for them.
    pub gains_in: rtrb::Consumer<Box<Gains>>,
    /// K taken out of service (or refused), back to this thread.
    pub gains_out: rtrb::Producer<Box<Gains>>,
    /// To wake this thread after a request.
    pub preparer: std::thread::Thread,
}

impl RtEnd {
    /// Between frames: install any K that came back, then ask for the one
    /// the law and filter in force need, if it changed. Allocation-free (an
    /// unpark is a futex wake).
    pub fn serve(&mut self, pipeline: &mut rtc::Pipeline) {
        while let Ok(new) = self.gains_in.pop() {
            let back = pipeline.install_gains(new);
            // The ring holds every box there is, so this never fails; a
            // box that could not go back would be freed here.
            let _ = self.gains_out.push(back);
        }
        if let Some(request) = pipeline.take_gain_request() {
            if self.requests.push(request).is_ok() {
                self.preparer.unpark();
            } else {
                pipeline.gain_request_lost();
            }
        }
    }
}

/// Start the thread. `spares`: the boxes it fills (the pipeline's own is
/// the one more in circulation; boxes, so that each goes to the RT thread
/// and back as a pointer); `heads`: (filter id, F₀R) from the worker.
#[allow(clippy::vec_box)]
pub fn spawn(
    reconstructor: Vec<f32>,
    spares: Vec<Box<Gains>>,
    heads: mpsc::Receiver<(u64, Vec<f32>)>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<(RtEnd, std::thread::JoinHandle<()>)> {
    // Every box fits in either ring, so no push to them can fail.
    let boxes = spares.len() + 1;
    let (requests_tx, requests_rx) = rtrb::RingBuffer::new(8);
    let (to_rt, gains_in) = rtrb::RingBuffer::new(boxes);
    let (gains_out, retired) = rtrb::RingBuffer::new(boxes);
    let handle = std::thread::Builder::new()
        .name("pwfc-gains".into())
        .spawn(move || {
            run(Preparer {
                reconstructor,
                spares,
                heads,
                kept: VecDeque::with_capacity(HEADS_KEPT + 1),
                requests: requests_rx,
                to_rt,
                retired,
                stop,
            })
        })?;
    Ok((
        RtEnd {
            requests: requests_tx,
            gains_in,
            gains_out,
            preparer: handle.thread().clone(),
        },
        handle,
    ))
}

struct Preparer {
    reconstructor: Vec<f32>,
    #[allow(clippy::vec_box)]
    spares: Vec<Box<Gains>>,
    heads: mpsc::Receiver<(u64, Vec<f32>)>,
    kept: VecDeque<(u64, Vec<f32>)>,
    requests: rtrb::Consumer<GainRequest>,
    to_rt: rtrb::Producer<Box<Gains>>,
    retired: rtrb::Consumer<Box<Gains>>,
    stop: Arc<AtomicBool>,
}

fn run(mut p: Preparer) {
    let mut pending: Option<(GainRequest, Instant)> = None;
    // Until the service stops, or the RT thread's end is gone (it ended, or
    // the service failed to start after this thread did).
    while !p.stop.load(Ordering::Relaxed) && !p.requests.is_abandoned() {
        while let Ok(head) = p.heads.try_recv() {
            p.kept.push_back(head);
            if p.kept.len() > HEADS_KEPT {
                p.kept.pop_front();
            }
        }
        while let Ok(g) = p.retired.pop() {
            p.spares.push(g);
        }
        // Only the newest request matters: the older ones were for a law
        // or filter already replaced.
        while let Ok(r) = p.requests.pop() {
            pending = Some((r, Instant::now()));
        }
        if let Some((request, since)) = pending {
            let head = request
                .filter
                .and_then(|id| p.kept.iter().find(|(h, _)| *h == id))
                .map(|(_, h)| &h[..]);
            if request.filter.is_some() && head.is_none() {
                if since.elapsed() > HEAD_WAIT {
                    tracing::warn!(
                        filter = request.filter,
                        "no F₀R came with this filter: its frames take the two products r = R·s and F₀·x"
                    );
                    pending = None;
                }
                std::thread::park_timeout(Duration::from_millis(1));
                continue;
            }
            if let Some(mut g) = p.spares.pop() {
                let t0 = Instant::now();
                g.prepare(request, &p.reconstructor, head, None);
                match p.to_rt.push(g) {
                    Ok(()) => {
                        tracing::debug!(
                            gain = request.gain,
                            mix = request.mix,
                            filter = request.filter,
                            us = t0.elapsed().as_micros() as u64,
                            "K prepared for the real-time thread"
                        );
                        pending = None;
                    }
                    Err(rtrb::PushError::Full(g)) => p.spares.push(g),
                }
            }
        }
        // A request unparks this thread; a box coming back or F₀R does not
        // need to.
        std::thread::park_timeout(if pending.is_some() {
            Duration::from_millis(1)
        } else {
            Duration::from_millis(100)
        });
    }
}
