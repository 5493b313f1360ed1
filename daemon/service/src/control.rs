//! The control server: the daemon's Unix socket (protocol::control), off
//! the real-time thread on a tokio runtime of its own. It maps each command
//! onto the loop: settings reach the RT thread as plain values through a
//! lock-free ring ([`Request`]) and take effect at a frame boundary; filter
//! work goes to the worker. It also answers SIGINT/SIGTERM/SIGUSR1 and talks
//! to systemd (READY=1, STATUS=, WATCHDOG=1 while the RT heartbeat advances).

use crate::rt::Request;
use crate::status::Sources;
use crate::worker::{LoadJob, WorkerControl};
use config::RuntimeEffect;
use plumbing::signals::Signals;
use protocol::control::{self, Command, ErrorCode, Reply, MAX_LINE_BYTES};
use protocol::services::ControllerMode;
use rtc::ControlLaw;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::UnixStream;

/// How long a write to a client may take before the client is dropped (a
/// client that stops reading must not hold anything up).
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

/// Who may change the loop.
pub struct Access {
    uids: HashSet<u32>,
    gids: HashSet<u32>,
}

impl Access {
    /// The daemon's own user, root, and the configured users and groups.
    pub fn from_config(c: &config::ControlConfig) -> anyhow::Result<Access> {
        // SAFETY: getuid has no failure mode.
        let me = unsafe { libc::getuid() };
        let mut uids: HashSet<u32> = [me, 0].into();
        for u in &c.operators {
            uids.insert(user_id(u).ok_or_else(|| {
                anyhow::anyhow!("control.operators: no user {u:?} on this machine")
            })?);
        }
        let mut gids = HashSet::new();
        for g in &c.operator_groups {
            gids.insert(group_id(g).ok_or_else(|| {
                anyhow::anyhow!("control.operator_groups: no group {g:?} on this machine")
            })?);
        }
        Ok(Access { uids, gids })
    }

    /// Whether a peer with these credentials is an operator: its uid is
    /// listed, or its primary or a supplementary group is.
    pub fn allows(&self, uid: u32, gid: u32) -> bool {
        if self.uids.contains(&uid) || self.gids.contains(&gid) {
            return true;
        }
        !self.gids.is_empty() && groups_of(uid, gid).iter().any(|g| self.gids.contains(g))
    }
}

fn user_id(name: &str) -> Option<u32> {
    if let Ok(n) = name.parse() {
        return Some(n);
    }
    let c = std::ffi::CString::new(name).ok()?;
    // SAFETY: getpwnam returns a pointer into static storage or null; we
    // read one field at once (the control server starts on one thread).
    let pw = unsafe { libc::getpwnam(c.as_ptr()) };
    (!pw.is_null()).then(|| unsafe { (*pw).pw_uid })
}

pub fn group_id(name: &str) -> Option<u32> {
    if let Ok(n) = name.parse() {
        return Some(n);
    }
    let c = std::ffi::CString::new(name).ok()?;
    // SAFETY: as in user_id.
    let gr = unsafe { libc::getgrnam(c.as_ptr()) };
    (!gr.is_null()).then(|| unsafe { (*gr).gr_gid })
}

/// The groups of a user (getgrouplist), for operator_groups.
fn groups_of(uid: u32, gid: u32) -> Vec<u32> {
    let mut buf = vec![0u8; 16384];
    let mut pwd: libc::passwd = unsafe { std::mem::zeroed() };
    let mut result: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: getpwuid_r writes into the buffers we own and sets `result`.
    let rc = unsafe {
        libc::getpwuid_r(
            uid,
            &mut pwd,
            buf.as_mut_ptr() as *mut libc::c_char,
            buf.len(),
            &mut result,
        )
    };
    if rc != 0 || result.is_null() {
        return vec![gid];
    }
    let mut groups = vec![0 as libc::gid_t; 256];
    let mut n = groups.len() as libc::c_int;
    // SAFETY: getgrouplist writes at most `n` gids into `groups`.
    let rc = unsafe { libc::getgrouplist(pwd.pw_name, gid, groups.as_mut_ptr(), &mut n) };
    if rc < 0 {
        return vec![gid];
    }
    groups.truncate(n.max(0) as usize);
    groups
}

/// Everything the server needs, shared by its connections.
pub struct Shared {
    /// What status is made of, the running settings among them.
    pub sources: Arc<Sources>,
    /// The loop's actuators (a filter file for another count is refused).
    pub actuators: usize,
    pub requests: Mutex<rtrb::Producer<Request>>,
    pub stop: Arc<AtomicBool>,
    pub access: Access,
    pub clients: AtomicUsize,
    /// Of the clients, those that may only read (control.operator_slots
    /// are kept for the others).
    pub readers: AtomicUsize,
}

/// Where the worker is once the service runs (SIGUSR1 needs it; it does not
/// exist during calibration).
pub type WorkerSlot = Arc<OnceLock<Arc<WorkerControl>>>;

/// The control thread: signals from the first moment, then (once `serve`
/// arrives) the socket and systemd notifications. Returns when `stop` is set
/// and the socket is removed.
pub fn spawn(
    stop: Arc<AtomicBool>,
    worker: WorkerSlot,
    serve: tokio::sync::oneshot::Receiver<(Arc<Shared>, std::os::unix::net::UnixListener, PathBuf)>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // Signal handlers are installed here, before calibration starts.
    let signals = runtime.block_on(async { Signals::install() })?;
    Ok(std::thread::Builder::new()
        .name("pwfc-control".into())
        .spawn(move || {
            runtime.block_on(run(stop, worker, serve, signals));
        })?)
}

async fn run(
    stop: Arc<AtomicBool>,
    worker: WorkerSlot,
    serve: tokio::sync::oneshot::Receiver<(Arc<Shared>, std::os::unix::net::UnixListener, PathBuf)>,
    mut signals: Signals,
) {
    let socket: Mutex<Option<PathBuf>> = Mutex::new(None);
    // Serves the socket once it arrives; never ends of itself.
    let serving = async {
        if let Ok((shared, listener, path)) = serve.await {
            *socket.lock().unwrap() = Some(path);
            match tokio::net::UnixListener::from_std(listener) {
                Ok(l) => {
                    tokio::spawn(accept_loop(l, shared.clone()));
                }
                Err(e) => tracing::error!(error = %e, "the control socket cannot be served"),
            }
            tokio::spawn(notify_systemd(shared));
        }
        std::future::pending::<()>().await
    };
    let usr1 = || match worker.get() {
        Some(w) => {
            tracing::info!("SIGUSR1: the filter worker rebuilds now");
            w.rebuild.store(true, Ordering::Relaxed);
        }
        None => tracing::info!("SIGUSR1: no filter worker yet (still calibrating); ignored"),
    };
    tokio::select! {
        _ = signals.until_stop(&stop, usr1) => {}
        _ = serving => {}
    }
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let path = socket.lock().unwrap().take();
    if let Some(p) = path {
        let _ = std::fs::remove_file(p);
    }
}

/// Bind the socket at `path`: its directory made if missing (mode 0770, or
/// 0700 for a per-user /tmp directory), a stale socket from a crashed run
/// replaced, a live one refused; then the configured mode and group.
pub fn bind(
    path: &Path,
    c: &config::ControlConfig,
) -> anyhow::Result<std::os::unix::net::UnixListener> {
    use std::os::unix::fs::PermissionsExt;
    if let Some(dir) = path.parent() {
        if !dir.exists() {
            std::fs::create_dir_all(dir).map_err(|e| {
                anyhow::anyhow!(
                    "cannot create the control socket's directory {}: {e} (set control.socket to a path you may write)",
                    dir.display()
                )
            })?;
            let private = dir.starts_with("/tmp");
            let _ = std::fs::set_permissions(
                dir,
                std::fs::Permissions::from_mode(if private { 0o700 } else { 0o770 }),
            );
        }
        socket_dir_is_ours(dir)?;
    }
    if path.exists() {
        if std::os::unix::net::UnixStream::connect(path).is_ok() {
            anyhow::bail!(
                "{} is the socket of a running daemon: stop it, or give this one another control.socket",
                path.display()
            );
        }
        std::fs::remove_file(path).map_err(|e| {
            anyhow::anyhow!("cannot remove the stale socket {}: {e}", path.display())
        })?;
    }
    let std_listener = std::os::unix::net::UnixListener::bind(path)
        .map_err(|e| anyhow::anyhow!("cannot create the control socket {}: {e}", path.display()))?;
    std_listener.set_nonblocking(true)?;
    let mode = c.socket_mode_bits().expect("validated");
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))?;
    if !c.socket_group.is_empty() {
        let gid = group_id(&c.socket_group).ok_or_else(|| {
            anyhow::anyhow!("control.socket_group: no group {:?}", c.socket_group)
        })?;
        let p = std::ffi::CString::new(path.as_os_str().as_encoded_bytes())?;
        // SAFETY: chown on a path we just created; -1 keeps the owner.
        if unsafe { libc::chown(p.as_ptr(), u32::MAX, gid) } != 0 {
            tracing::warn!(
                group = %c.socket_group,
                error = %std::io::Error::last_os_error(),
                "cannot give the control socket to its group; only this user can connect"
            );
        }
    }
    Ok(std_listener)
}

/// The socket's directory must be one no other user can change: owned by
/// this user (or root, as /run is), and not writable by every user. Otherwise
/// another user could replace the socket with a server of their own, and
/// pwfcctl would obey it (a directory that user made before the daemon
/// started, such as /tmp/pwfc-UID, is refused for the same reason).
fn socket_dir_is_ours(dir: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let meta = std::fs::symlink_metadata(dir).map_err(|e| {
        anyhow::anyhow!(
            "cannot inspect the control socket's directory {}: {e}",
            dir.display()
        )
    })?;
    let mode = meta.permissions().mode() & 0o7777;
    let fix =
        "remove it (it is not pwfc's) or set control.socket to a path in a directory of your own";
    if !meta.is_dir() {
        anyhow::bail!(
            "the control socket's directory {} is not a directory (a link or a file): {fix}",
            dir.display()
        );
    }
    if meta.uid() != me && meta.uid() != 0 {
        anyhow::bail!(
            "the control socket's directory {} belongs to uid {}, not to this user (uid {me}): another user could replace the socket; {fix}",
            dir.display(),
            meta.uid()
        );
    }
    // Writable by every user: refused, but for a sticky directory of this
    // user's own (only the owner of an entry may remove it there).
    let sticky_and_ours = mode & 0o1000 != 0 && meta.uid() == me;
    if mode & 0o002 != 0 && !sticky_and_ours {
        anyhow::bail!(
            "the control socket's directory {} is writable by every user (mode {mode:o}): another user could replace the socket; {fix}",
            dir.display()
        );
    }
    Ok(())
}

async fn accept_loop(listener: tokio::net::UnixListener, shared: Arc<Shared>) {
    let (max, operator_slots) = {
        let cfg = shared.sources.cfg.lock().unwrap();
        (
            cfg.control.max_clients as usize,
            cfg.control.operator_slots as usize,
        )
    };
    loop {
        let Ok((mut stream, _)) = listener.accept().await else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let Ok(cred) = stream.peer_cred() else {
            continue;
        };
        let operator = shared.access.allows(cred.uid(), cred.gid());
        let clients = shared.clients.load(Ordering::Relaxed);
        let readers = shared.readers.load(Ordering::Relaxed);
        let refusal = if clients >= max {
            Some(format!(
                "{max} clients are connected already (control.max_clients); try again later"
            ))
        } else if !operator && readers >= max.saturating_sub(operator_slots) {
            Some(format!(
                "{readers} read-only clients are connected already: the other {operator_slots} of control.max_clients = {max} are kept for operators (control.operator_slots); try again later"
            ))
        } else {
            None
        };
        if let Some(message) = refusal {
            if !operator {
                tracing::warn!(
                    uid = cred.uid(),
                    clients,
                    readers,
                    "control socket: refused a connection (the clients' slots are full)"
                );
            }
            let line = Reply::error(0, ErrorCode::Refused, message).to_line();
            tokio::spawn(async move {
                let _ =
                    tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(line.as_bytes())).await;
            });
            continue;
        }
        shared.clients.fetch_add(1, Ordering::Relaxed);
        if !operator {
            shared.readers.fetch_add(1, Ordering::Relaxed);
        }
        let s = shared.clone();
        tokio::spawn(async move {
            connection(stream, &s).await;
            s.clients.fetch_sub(1, Ordering::Relaxed);
            if !operator {
                s.readers.fetch_sub(1, Ordering::Relaxed);
            }
        });
    }
}

/// Read a line of at most MAX_LINE_BYTES (newline not included). Ok(None) at
/// the end of the stream (a half-written last line is dropped); Err with the
/// reply when the line is too long.
async fn read_line(
    r: &mut BufReader<tokio::net::unix::OwnedReadHalf>,
    line: &mut Vec<u8>,
) -> Result<Option<()>, Reply> {
    line.clear();
    loop {
        let buf = match r.fill_buf().await {
            Ok(b) => b,
            Err(_) => return Ok(None),
        };
        if buf.is_empty() {
            return Ok(None);
        }
        let (take, done) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (i + 1, true),
            None => (buf.len(), false),
        };
        line.extend_from_slice(&buf[..take]);
        r.consume(take);
        if line.len() > MAX_LINE_BYTES + 1 {
            return Err(Reply::error(
                0,
                ErrorCode::Malformed,
                format!(
                    "a request line longer than {MAX_LINE_BYTES} bytes; closing the connection"
                ),
            ));
        }
        if done {
            line.pop();
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            return Ok(Some(()));
        }
    }
}

async fn write(w: &mut tokio::net::unix::OwnedWriteHalf, reply: &Reply) -> bool {
    matches!(
        tokio::time::timeout(WRITE_TIMEOUT, w.write_all(reply.to_line().as_bytes())).await,
        Ok(Ok(()))
    )
}

async fn connection(stream: UnixStream, shared: &Arc<Shared>) {
    let (uid, gid) = match stream.peer_cred() {
        Ok(c) => (c.uid(), c.gid()),
        Err(_) => return,
    };
    let operator = shared.access.allows(uid, gid);
    let idle = Duration::from_secs_f64(shared.sources.cfg.lock().unwrap().control.idle_timeout_s);
    let (r, mut w) = stream.into_split();
    let mut r = BufReader::new(r);
    let mut line = Vec::new();
    loop {
        let Ok(read) = tokio::time::timeout(idle, read_line(&mut r, &mut line)).await else {
            let reply = Reply::error(
                0,
                ErrorCode::Refused,
                format!(
                    "no request for {} s (control.idle_timeout_s): closing the connection",
                    idle.as_secs_f64()
                ),
            );
            let _ = write(&mut w, &reply).await;
            return;
        };
        match read {
            Ok(None) => return,
            Err(reply) => {
                let _ = write(&mut w, &reply).await;
                return;
            }
            Ok(Some(())) => {}
        }
        if line.iter().all(|b| b.is_ascii_whitespace()) {
            continue;
        }
        let request = match control::parse_request(&line) {
            Ok(r) => r,
            Err(reply) => {
                if !write(&mut w, &reply).await {
                    return;
                }
                continue;
            }
        };
        if request.command.changes_the_loop() && !operator {
            tracing::warn!(
                uid,
                gid,
                command = request.command.name(),
                "control socket: refused a change from a peer that is not an operator"
            );
            let reply = Reply::error(
                request.id,
                ErrorCode::PermissionDenied,
                format!(
                    "uid {uid} may read but not change the loop: add the user to control.operators or its group to control.operator_groups"
                ),
            );
            if !write(&mut w, &reply).await {
                return;
            }
            continue;
        }
        if let Command::Subscribe { rate_hz } = request.command {
            subscribe(request.id, rate_hz, &mut r, &mut w, shared).await;
            return;
        }
        let s = shared.clone();
        let id = request.id;
        let command = request.command;
        let shutdown = matches!(command, Command::Shutdown);
        // Changes the telemetry marks (settings_generation in every frame's metrics).
        let marks = !matches!(
            command,
            Command::Rebuild | Command::SaveFilter { .. } | Command::Shutdown
        ) && command.changes_the_loop();
        // Commands may wait (for the RT thread, for a validation): off the runtime's thread.
        let reply = tokio::task::spawn_blocking(move || execute(&s, id, command, uid))
            .await
            .unwrap_or_else(|_| Reply::error(id, ErrorCode::Failed, "the command panicked"));
        if marks && reply.ok {
            shared
                .sources
                .counters
                .settings_generation
                .fetch_add(1, Ordering::Relaxed);
        }
        let written = write(&mut w, &reply).await;
        if shutdown && reply.ok {
            // Stop only once the reply is on its way: stopping first would
            // end this runtime, and the connection, before the client read it.
            let _ = w.shutdown().await;
            shared.stop.store(true, Ordering::Relaxed);
            return;
        }
        if !written {
            return;
        }
    }
}

async fn subscribe(
    id: u64,
    rate_hz: f64,
    r: &mut BufReader<tokio::net::unix::OwnedReadHalf>,
    w: &mut tokio::net::unix::OwnedWriteHalf,
    shared: &Arc<Shared>,
) {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut sink = Vec::new();
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let mut reply = Reply::ok(id, serde_json::to_value(shared.sources.status()).unwrap_or_default());
                reply.event = Some("status".into());
                if !write(w, &reply).await {
                    return;
                }
            }
            // Anything the client sends now is ignored; its end ends the stream.
            more = read_line(r, &mut sink) => if !matches!(more, Ok(Some(()))) { return },
        }
    }
}

/// Carry out one command (on a blocking thread: it may wait).
pub fn execute(s: &Shared, id: u64, command: Command, uid: u32) -> Reply {
    let refuse = |code: ErrorCode, m: String| Reply::error(id, code, m);
    match command {
        Command::Status => Reply::ok(
            id,
            serde_json::to_value(s.sources.status()).unwrap_or_default(),
        ),
        Command::Geometry => Reply::ok(
            id,
            serde_json::json!({
                "geometry": s.sources.geometry,
                // What a filter trained elsewhere must name (the link
                // takes it from here: JSON's floats need not come back
                // to the last bit, so it is not computed again there).
                "fingerprint": s.sources.geometry.fingerprint(),
                "frame_width": s.sources.geometry.camera.width,
                "frame_height": s.sources.geometry.camera.height,
            }),
        ),
        Command::Get { key } => {
            let cfg = s.sources.cfg.lock().unwrap();
            match key {
                None => Reply::ok(id, serde_json::Value::Object(crate::status::settings(&cfg))),
                Some(k) => match cfg.get(&k).filter(|_| config::runtime_effect(&k).is_some()) {
                    Some(v) => Reply::ok(
                        id,
                        serde_json::json!({ "key": k, "value": crate::status::toml_to_json(&v) }),
                    ),
                    None => {
                        let keys: Vec<&str> =
                            config::RUNTIME_KEYS.iter().map(|(k, _)| *k).collect();
                        refuse(
                            ErrorCode::InvalidValue,
                            format!(
                                "{k} is not a run-time setting; those are: {}",
                                keys.join(", ")
                            ),
                        )
                    }
                },
            }
        }
        Command::Set { key, value } => set(s, id, &key, value, uid),
        Command::Mode { mode } => {
            if mode == ControllerMode::Open {
                return refuse(
                    ErrorCode::InvalidValue,
                    "mode is integrator or predictor; open the loop with open-loop".into(),
                );
            }
            if mode == ControllerMode::Predictor {
                if let Some(why) = s.sources.predictor_unavailable() {
                    return refuse(
                        ErrorCode::Refused,
                        format!("the predictor cannot run: {why}"),
                    );
                }
            }
            let old = ControllerMode::from_u32(
                s.sources
                    .counters
                    .state
                    .mode_requested
                    .load(Ordering::Relaxed),
            );
            if mode == ControllerMode::Predictor && s.sources.predictor_vetoed().is_some() {
                tracing::warn!(
                    uid,
                    filter = s.sources.counters.state.filter_id.load(Ordering::Relaxed),
                    "control socket: the operator re-admits the filter the loop-health supervisor took out of service"
                );
            }
            match send(s, Request::Mode(mode)) {
                Ok(frame) => {
                    tracing::info!(uid, old = ?old.map(|m| m.name()), new = mode.name(), frame, "control socket: mode changed");
                    Reply::ok(id, serde_json::json!({ "mode": mode, "from_frame": frame }))
                }
                Err(e) => refuse(ErrorCode::Failed, e),
            }
        }
        Command::Rebuild => {
            s.sources.worker.rebuild.store(true, Ordering::Relaxed);
            tracing::info!(uid, "control socket: rebuild requested");
            Reply::ok(id, serde_json::json!({ "rebuild": "requested" }))
        }
        Command::Freeze | Command::Thaw => {
            let frozen = matches!(command, Command::Freeze);
            s.sources.worker.frozen.store(frozen, Ordering::Relaxed);
            tracing::info!(
                uid,
                frozen,
                "control socket: automatic rebuilds {}",
                if frozen { "frozen" } else { "thawed" }
            );
            Reply::ok(id, serde_json::json!({ "frozen": frozen }))
        }
        Command::SaveFilter { path } => {
            let Some(f) = s.sources.worker.in_service.lock().unwrap().clone() else {
                return refuse(
                    ErrorCode::Refused,
                    "no filter has been put in service yet".into(),
                );
            };
            let prefix = telemetry::filter_file::prefix_of(Path::new(&path));
            match telemetry::filter_file::save(&f, &prefix) {
                Ok(()) => {
                    tracing::info!(uid, id = f.meta.id, path = %prefix.display(), "control socket: filter saved");
                    Reply::ok(
                        id,
                        serde_json::json!({ "filter": f.meta.id, "prefix": prefix }),
                    )
                }
                Err(e) => refuse(ErrorCode::Failed, format!("{e:#}")),
            }
        }
        Command::LoadFilter { path } => {
            let f = match telemetry::filter_file::load(Path::new(&path), s.actuators) {
                Ok(f) => f,
                Err(e) => return refuse(ErrorCode::Failed, format!("{e:#}")),
            };
            let (tx, rx) = std::sync::mpsc::sync_channel(1);
            *s.sources.worker.load.lock().unwrap() = Some(LoadJob {
                filter: Box::new(f),
                reply: tx,
                origin: "loaded filter".into(),
            });
            tracing::info!(
                uid,
                path,
                "control socket: filter file loaded; validating it on live POL"
            );
            match rx.recv_timeout(Duration::from_secs(120)) {
                Ok(Ok(message)) => Reply::ok(id, serde_json::json!({ "message": message })),
                Ok(Err(e)) => refuse(ErrorCode::Refused, e),
                Err(_) => refuse(
                    ErrorCode::Failed,
                    "no validation within 120 s: the worker holds too few POL frames or is busy"
                        .into(),
                ),
            }
        }
        Command::OfferFilter { path, from } => offer_filter(s, id, &path, &from, uid),
        Command::LinkReport { link } => {
            *s.sources.link.lock().unwrap() = Some((Instant::now(), *link));
            Reply::ok(id, serde_json::json!({ "noted": true }))
        }
        Command::OpenLoop | Command::CloseLoop | Command::Flatten => {
            let (request, what) = match command {
                Command::OpenLoop => (Request::OpenLoop, "loop opened (mirrors flat)"),
                Command::CloseLoop => (Request::CloseLoop, "loop closed"),
                _ => (Request::Flatten, "integrators zeroed (mirror flattened)"),
            };
            match send(s, request) {
                Ok(frame) => {
                    tracing::info!(uid, frame, "control socket: {what}");
                    Reply::ok(id, serde_json::json!({ "done": what, "from_frame": frame }))
                }
                Err(e) => refuse(ErrorCode::Failed, e),
            }
        }
        Command::Shutdown => {
            tracing::info!(uid, "control socket: shutdown requested");
            // The connection sets `stop` once this reply is written.
            Reply::ok(id, serde_json::json!({ "stopping": true }))
        }
        Command::Subscribe { .. } => refuse(
            ErrorCode::BadRequest,
            "subscribe is served by the connection".into(),
        ),
    }
}

/// A remote trainer's filter, as `pwfcd link serve` hands it over: taken
/// only when predictor.trainer says so, checked as a package (size,
/// checksum, geometry, actuators), then validated on live POL like any
/// loaded filter. Every refusal is logged with its reason.
fn offer_filter(s: &Shared, id: u64, path: &str, from: &str, uid: u32) -> Reply {
    let cfg = s.sources.cfg.lock().unwrap().clone();
    let refused = |code: ErrorCode, why: String| {
        tracing::warn!(uid, from, path, reason = %why, "filter from a remote trainer refused");
        s.sources.worker.remote.lock().unwrap().refused += 1;
        Reply::error(id, code, why)
    };
    if !cfg.predictor.trainer.takes_remote() {
        return refused(
            ErrorCode::Refused,
            "predictor.trainer = \"local\": this daemon takes no filters from a remote trainer (set it to \"remote\" or \"remote-or-local\" in the config and restart)".into(),
        );
    }
    let expect = telemetry::package::Expect {
        actuators: s.actuators,
        geometry: s.sources.geometry.fingerprint(),
        max_bytes: cfg.link.max_filter_mib as usize * (1 << 20),
    };
    let f = match telemetry::package::read(Path::new(path), &expect) {
        Ok(f) => f,
        Err(e) => return refused(ErrorCode::Refused, format!("{e:#}")),
    };
    let offered = f.meta.id;
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    *s.sources.worker.load.lock().unwrap() = Some(LoadJob {
        filter: Box::new(f),
        reply: tx,
        origin: format!("filter {offered} from the remote trainer {from}"),
    });
    tracing::info!(
        uid,
        from,
        offered,
        "a remote trainer's filter arrived; validating it on live POL"
    );
    match rx.recv_timeout(Duration::from_secs(120)) {
        Ok(Ok(message)) => {
            let mut r = s.sources.worker.remote.lock().unwrap();
            r.accepted += 1;
            r.last_accepted = Some(Instant::now());
            Reply::ok(id, serde_json::json!({ "message": message }))
        }
        Ok(Err(e)) => {
            s.sources.worker.remote.lock().unwrap().refused += 1;
            Reply::error(id, ErrorCode::Refused, e)
        }
        Err(_) => refused(
            ErrorCode::Failed,
            "no validation within 120 s: the worker holds too few POL frames or is busy".into(),
        ),
    }
}

/// Hand a request to the RT thread and wait (up to 2 s) until it is applied;
/// returns the camera frame counter of the last frame before it holds.
fn send(s: &Shared, r: Request) -> Result<u64, String> {
    let before = s.sources.counters.requests_applied.load(Ordering::Relaxed);
    let queued = {
        let mut q = s.requests.lock().unwrap();
        let waiting = q.buffer().capacity() - q.slots();
        q.push(r).map(|_| waiting as u64).map_err(|_| "the real-time thread is not taking requests (its queue is full: is the loop running?)".to_string())?
    };
    let t0 = Instant::now();
    while s.sources.counters.requests_applied.load(Ordering::Acquire) <= before + queued {
        if t0.elapsed() > Duration::from_secs(2) {
            return Err(
                "the real-time thread did not apply the change within 2 s (is the loop stalled?)"
                    .into(),
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(s.sources
        .counters
        .state
        .applied_after_frame
        .load(Ordering::Relaxed))
}

fn set(s: &Shared, id: u64, key: &str, value: serde_json::Value, uid: u32) -> Reply {
    let v = match json_to_toml(&value) {
        Some(v) => v,
        None => {
            return Reply::error(
                id,
                ErrorCode::InvalidValue,
                format!("{key}: {value} is not a number, string or boolean"),
            )
        }
    };
    let mut cfg = s.sources.cfg.lock().unwrap();
    let new = match cfg.with_setting(key, v) {
        Ok(c) => c,
        Err(e) => return Reply::error(id, ErrorCode::InvalidValue, e.to_string()),
    };
    let old_value = cfg.get(key).map(|v| crate::status::toml_to_json(&v));
    let new_value = new.get(key).map(|v| crate::status::toml_to_json(&v));
    let effect = config::runtime_effect(key).expect("with_setting checked the key");
    let note = match effect {
        RuntimeEffect::Law => {
            let law = ControlLaw::from_config(&new);
            if let Err(e) = send(s, Request::Law(law, new.predictor.choose_law)) {
                return Reply::error(id, ErrorCode::Failed, e);
            }
            // A closed-loop filter is right only for the law it was trained
            // for: the pipeline stops mixing it in (it no longer fits) and
            // the worker builds one for the new law. A law choice turned on
            // needs a build that makes one.
            let retrain = (new.predictor.compensate_control_law && new.predictor.mix > 0.0)
                || (key == "predictor.choose_law" && new.predictor.choose_law);
            s.sources.worker.update(&new, retrain);
            if key == "predictor.choose_law" && new.predictor.choose_law {
                "a rebuild started: the predictor runs at the g and m it chooses once it validates (until then at loop.gain and predictor.mix)"
            } else if retrain {
                "the loop runs the new law from the next frame; the closed-loop filter was trained for the old one, so the integrator runs until a filter for the new law validates (rebuild started)"
            } else {
                "the loop runs the new law from the next frame; the filter in service (trained for x_{k+τ}) still fits"
            }
        }
        RuntimeEffect::Filter => {
            s.sources.worker.update(&new, true);
            "a rebuild with the new training settings started; the filter in service stays until the new one validates"
        }
        RuntimeEffect::Worker => {
            s.sources.worker.update(&new, false);
            "the worker uses it from its next build"
        }
    };
    // A setting given fixes what the worker chose (config::FIXED_BY): say so.
    let note = match config::fixed_choice(key) {
        Some(choice) if cfg.get(choice) == Some(toml::Value::Boolean(true)) => format!(
            "{key} is fixed from now on ({choice} is now false: pwfcctl set {choice} true gives the choice back); {note}"
        ),
        _ => note.to_string(),
    };
    tracing::info!(uid, key, old = ?old_value, new = ?new_value, "control socket: setting changed");
    *cfg = new;
    Reply::ok(
        id,
        serde_json::json!({ "key": key, "old": old_value, "new": new_value, "effect": note }),
    )
}

/// A JSON scalar as the TOML value of a setting (None for arrays, objects, null).
pub fn json_to_toml(v: &serde_json::Value) -> Option<toml::Value> {
    match v {
        serde_json::Value::Bool(b) => Some(toml::Value::Boolean(*b)),
        serde_json::Value::Number(n) => n
            .as_i64()
            .map(toml::Value::Integer)
            .or_else(|| n.as_f64().map(toml::Value::Float)),
        serde_json::Value::String(s) => Some(toml::Value::String(s.clone())),
        _ => None,
    }
}

/// READY=1 once the loop has run its first frame; STATUS= every second;
/// WATCHDOG=1 every half watchdog period while the RT heartbeat advances
/// (a stalled or dead RT thread stops the pings and systemd restarts us).
async fn notify_systemd(s: Arc<Shared>) {
    let watchdog = sd_notify::watchdog_enabled();
    let ping = watchdog.map(|w| w / 2);
    let mut last_beat = s.sources.counters.heartbeat.load(Ordering::Relaxed);
    let mut ready = false;
    let mut last_status = Instant::now() - Duration::from_secs(1);
    let mut last_ping = Instant::now();
    let tick = ping
        .unwrap_or(Duration::from_secs(1))
        .min(Duration::from_millis(250));
    loop {
        tokio::time::sleep(tick).await;
        if !ready && s.sources.counters.frames.load(Ordering::Relaxed) > 0 {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
            tracing::info!("the loop runs: READY=1 to systemd");
            ready = true;
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            let line = protocol::render::headline(&s.sources.status());
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(&line)]);
            last_status = Instant::now();
        }
        if let Some(p) = ping {
            if last_ping.elapsed() >= p {
                let beat = s.sources.counters.heartbeat.load(Ordering::Relaxed);
                if beat != last_beat {
                    let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                } else {
                    tracing::error!(
                        "the real-time thread's heartbeat stopped: no WATCHDOG=1 to systemd"
                    );
                }
                last_beat = beat;
                last_ping = Instant::now();
            }
        }
    }
}
