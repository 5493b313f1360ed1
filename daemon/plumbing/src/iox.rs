//! iceoryx2 plumbing shared by every pwfc process: nodes, the services with
//! the quality of service pwfc gives them, and the start-up checks (stale
//! shared memory of a crashed run, a second daemon on the same prefix).

use anyhow::anyhow;
use config::{Config, ServiceConfig};
use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
pub use protocol::services::Widths;
use protocol::services::{QosClass, ServiceNames, Trs};
use std::fmt::Debug;

pub type Pub<T, H = ()> = Publisher<ipc::Service, T, H>;
pub type Sub<T, H = ()> = Subscriber<ipc::Service, T, H>;
pub type Factory<T, H = ()> = PortFactory<ipc::Service, T, H>;

/// iceoryx2's configuration for this process, as pwfc sets it (never
/// from iceoryx2's config files, nor one in the current directory).
static CONFIG: std::sync::OnceLock<iceoryx2::config::Config> = std::sync::OnceLock::new();

/// Whether this process owns the data plane (the daemon, the hardware
/// process) or only reads it (recorders, viewers).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Owner,
    Reader,
}

/// Set up iceoryx2 for this process: its console logger quieted to
/// warnings, its root directory `service.iceoryx2_root`, checked first: a
/// directory writable by every user is refused (any of them could replace
/// the services' records), and an owner refuses one another user owns.
pub fn init(s: &ServiceConfig, role: Role) -> anyhow::Result<()> {
    set_log_level(LogLevel::Warn);
    check_root(std::path::Path::new(&s.iceoryx2_root), role)?;
    let config = config_with_root(&s.iceoryx2_root)?;
    if let Some(existing) = CONFIG.get() {
        if existing.global.root_path() != config.global.root_path() {
            return Err(anyhow!(
                "iceoryx2 was set up with another root in this process"
            ));
        }
        return Ok(());
    }
    let _ = CONFIG.set(config);
    Ok(())
}

fn config_with_root(root: &str) -> anyhow::Result<iceoryx2::config::Config> {
    let mut config = iceoryx2::config::Config::default();
    let path = iceoryx2::prelude::Path::new(root.as_bytes())
        .map_err(|e| anyhow!("service.iceoryx2_root {root:?} is not a usable path: {e:?}"))?;
    config.global.set_root_path(&path);
    Ok(config)
}

/// The configuration [`init`] set (iceoryx2's defaults with pwfc's default
/// root where a test or tool did not call it).
pub fn config() -> &'static iceoryx2::config::Config {
    CONFIG.get_or_init(|| {
        config_with_root(&ServiceConfig::default().iceoryx2_root)
            .expect("the default root is valid")
    })
}

/// Refuse a root directory that others could tamper with.
pub fn check_root(root: &std::path::Path, role: Role) -> anyhow::Result<()> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let meta = match std::fs::symlink_metadata(root) {
        Ok(m) => m,
        // iceoryx2 creates it, owned by this user.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => {
            return Err(anyhow!(
                "cannot inspect service.iceoryx2_root {}: {e}",
                root.display()
            ))
        }
    };
    if !meta.is_dir() {
        return Err(anyhow!(
            "service.iceoryx2_root {} is not a directory (a symbolic link or a file): remove it or choose another root",
            root.display()
        ));
    }
    let mode = meta.permissions().mode();
    if mode & 0o002 != 0 {
        return Err(anyhow!(
            "service.iceoryx2_root {} is writable by every user (mode {:o}): any of them could replace pwfc's services. `chmod o-w {}` or choose another root",
            root.display(),
            mode & 0o7777,
            root.display()
        ));
    }
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    if role == Role::Owner && meta.uid() != me {
        return Err(anyhow!(
            "service.iceoryx2_root {} belongs to uid {}, not to this user (uid {me}): the daemon must own its data plane. Run pwfcd as that user, remove the directory, or choose another root",
            root.display(),
            meta.uid()
        ));
    }
    Ok(())
}

/// A node of this process; pwfc handles SIGINT/SIGTERM itself (tokio), so
/// iceoryx2 registers no signal handlers.
pub fn node(name: &str) -> anyhow::Result<Node<ipc::Service>> {
    let node_name =
        NodeName::new(name).map_err(|e| anyhow!("invalid iceoryx2 node name {name:?}: {e:?}"))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| {
            anyhow!("cannot create the iceoryx2 node {name:?}: {e:?} (is /dev/shm writable?)")
        })
}

pub fn service_name(name: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("invalid iceoryx2 service name {name:?}: {e:?}"))
}

/// Quality of service of one publish-subscribe service.
#[derive(Clone, Copy, Debug)]
pub struct Qos {
    pub max_subscribers: usize,
    pub buffer: usize,
    pub history: usize,
    /// The settings these come from, for the errors when the two sides of
    /// a service disagree (None: fixed by pwfc).
    pub settings: Option<QosSettings>,
}

/// The configuration keys of a [`Qos`]'s sizes.
#[derive(Clone, Copy, Debug)]
pub struct QosSettings {
    pub buffer: &'static str,
    pub history: &'static str,
    pub subscribers: &'static str,
}

impl Qos {
    /// The settings of a class of service (protocol::services::QosClass).
    pub fn of(class: QosClass, s: &ServiceConfig) -> Qos {
        match class {
            // PREFIX/trs/*, as configured.
            QosClass::Telemetry => Qos {
                max_subscribers: s.max_subscribers as usize,
                buffer: s.subscriber_buffer_frames as usize,
                history: s.history_frames as usize,
                settings: Some(QosSettings {
                    buffer: "service.subscriber_buffer_frames",
                    history: "service.history_frames",
                    subscribers: "service.max_subscribers",
                }),
            },
            // The camera frames: the pipeline and one viewer, no history.
            QosClass::Camera => Qos {
                max_subscribers: 2,
                buffer: s.camera_buffer_frames as usize,
                history: 0,
                settings: Some(QosSettings {
                    buffer: "service.camera_buffer_frames",
                    history: "(none: the camera keeps no history)",
                    subscribers: "(none: the loop and one viewer)",
                }),
            },
            // DM commands and hardware control: one consumer, a short buffer.
            QosClass::Control => Qos {
                max_subscribers: 2,
                buffer: 16,
                history: 1,
                settings: None,
            },
        }
    }

    /// The telemetry services (`PREFIX/trs/*`) as configured.
    pub fn telemetry(s: &ServiceConfig) -> Qos {
        Qos::of(QosClass::Telemetry, s)
    }

    /// The camera frames.
    pub fn camera(s: &ServiceConfig) -> Qos {
        Qos::of(QosClass::Camera, s)
    }

    /// DM commands and hardware control.
    pub fn control() -> Qos {
        Qos::of(QosClass::Control, &ServiceConfig::default())
    }

    /// Samples a publisher preallocates, as iceoryx2 sizes it:
    /// subscribers × (buffer + borrowed) + history + loaned.
    pub fn preallocated_samples(&self) -> usize {
        self.max_subscribers * (self.buffer + BORROWED) + self.history + LOANED
    }
}

/// Samples a subscriber may hold at once / a publisher may loan at once.
const BORROWED: usize = 2;
const LOANED: usize = 2;

/// The most the configuration's geometry can have: its valid actuators,
/// and both slopes of every subaperture of its grid (calibration finds
/// which are lit): for sizing shared memory before calibration.
pub fn bound_widths(cfg: &Config) -> Widths {
    let n = cfg.sim.geometry.subapertures as usize;
    Widths {
        actuators: cfg.sim.geometry.valid_actuators().len(),
        slopes: 2 * n * n,
    }
}

/// pwfc's quality of service on a publish-subscribe builder: a slow
/// subscriber loses its oldest samples, the publisher never waits.
fn with_qos<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>,
    qos: Qos,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service> {
    b.enable_safe_overflow(true)
        .subscriber_max_buffer_size(qos.buffer.max(1))
        .subscriber_max_borrowed_samples(BORROWED)
        .history_size(qos.history)
        .max_subscribers(qos.max_subscribers)
        // One publisher per service: the TRS, the RT thread's commands, one
        // camera. A second one (a rogue or a second camera) is refused.
        .max_publishers(1)
        .max_nodes(qos.max_subscribers + 4)
}

/// `what`: the service's name, quoted, and what it was opened for.
fn open_error(what: &str, e: impl Debug, qos: Qos) -> anyhow::Error {
    // The two sides of a service sized differently: name the setting.
    let text = format!("{e:?}");
    let disagree = |size: &str, mine: usize, key: &str| {
        anyhow!(
            "cannot open the iceoryx2 service {what}: it exists with a smaller {size} than this process asks for ({mine}, from {key}): every process on the prefix (the daemon, `pwfcd hardware`, a camera of your own) must use the same {key}; set it alike on both sides, or stop the process that made the service ({text})"
        )
    };
    let keys = qos.settings.unwrap_or(QosSettings {
        buffer: "pwfc's fixed buffer",
        history: "pwfc's fixed history",
        subscribers: "pwfc's fixed subscriber count",
    });
    if text.contains("MinBufferSize") {
        return disagree("subscriber buffer", qos.buffer, keys.buffer);
    }
    if text.contains("MinHistorySize") {
        return disagree("history", qos.history, keys.history);
    }
    if text.contains("AmountOfSubscribers") {
        return disagree("subscriber count", qos.max_subscribers, keys.subscribers);
    }
    if let Some(e) = incompatible(what, &text) {
        return e;
    }
    open_error_generic(what, e)
}

/// A service whose types differ from this process's (iceoryx2 compares the
/// type names, sizes and alignments): the two sides were built for different
/// versions of the pwfc interface.
fn incompatible(what: &str, text: &str) -> Option<anyhow::Error> {
    (text.contains("IncompatibleTypes") || text.contains("IncompatiblePayload")).then(|| {
        anyhow!(
            "cannot open the iceoryx2 service {what}: it carries other types than this process's (their iceoryx2 type name, size or alignment differ): the process that made it speaks another version of the pwfc hardware and telemetry interface than this pwfc (version {}; docs/hardware.md gives every layout, `pwfcd hardware --describe` prints them): rebuild or update it against this version ({text})",
            protocol::services::INTERFACE_VERSION
        )
    })
}

fn open_error_generic(what: &str, e: impl Debug) -> anyhow::Error {
    anyhow!("cannot open the iceoryx2 service {what}: {e:?} (a service of that name with other settings, or for another geometry, exists: stop whatever uses it, or choose another service.prefix)")
}

/// A service this process opened or created must be pwfc's: one publisher
/// allowed (the rule of every pwfc service), and its record in the root
/// owned by this user. A service another process made first, allowing more
/// publishers or owned by another user, would let it feed the loop: it is
/// refused, naming its file.
fn ours<T: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    name: &str,
    f: &Factory<T, H>,
) -> anyhow::Result<()> {
    use std::os::unix::fs::MetadataExt;
    let file = static_config_path(name, MessagingPattern::PublishSubscribe)?;
    let publishers = f.static_config().max_publishers();
    if publishers != 1 {
        return Err(anyhow!(
            "the iceoryx2 service {name:?} exists and allows {publishers} publishers: pwfc's services allow one, so another program made it ({}); stop whatever made it and remove that file, or choose another service.prefix",
            file.display()
        ));
    }
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    if let Ok(meta) = std::fs::metadata(&file) {
        if meta.uid() != me {
            return Err(anyhow!(
                "the iceoryx2 service {name:?} was made by uid {}, not by this user (uid {me}): it is not this daemon's ({}); stop whatever made it, or choose another service.prefix",
                meta.uid(),
                file.display()
            ));
        }
    }
    Ok(())
}

/// Open or create a publish-subscribe service of fixed-size samples.
pub fn pubsub<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend + Default>(
    node: &Node<ipc::Service>,
    name: &str,
    qos: Qos,
) -> anyhow::Result<Factory<T, H>> {
    let b = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .user_header::<H>();
    let f = with_qos(b, qos)
        .open_or_create()
        .map_err(|e| open_error(&format!("{name:?}"), e, qos))?;
    ours(name, &f)?;
    Ok(f)
}

/// The service attribute that gives the length of every slice a slice
/// service carries, in decimal: a subscriber knows the width of its rows
/// before the first sample (`pwfcd record` sizes its files by it).
pub const SLICE_LEN: &str = protocol::spec::SLICE_LEN_ATTRIBUTE;

/// Open or create a publish-subscribe service whose samples are a header
/// `H` and a slice of `len` elements `E` (the geometry's count). The
/// length is the service's attribute [`SLICE_LEN`]: a service of that name
/// made for another length (another geometry) is refused.
pub fn pubsub_slice<E: Debug + ZeroCopySend, H: Debug + ZeroCopySend + Default>(
    node: &Node<ipc::Service>,
    name: &str,
    qos: Qos,
    len: usize,
) -> anyhow::Result<Factory<[E], H>> {
    use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
    let bad = |e: &dyn Debug| anyhow!("the attribute {SLICE_LEN} = {len}: {e:?}");
    let key = AttributeKey::try_from(SLICE_LEN).map_err(|e| bad(&e))?;
    let value = AttributeValue::try_from(len.to_string().as_str()).map_err(|e| bad(&e))?;
    let required = AttributeVerifier::new()
        .require(&key, &value)
        .map_err(|e| bad(&e))?;
    let b = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[E]>()
        .user_header::<H>();
    let f = with_qos(b, qos)
        .open_or_create_with_attributes(&required)
        .map_err(|e| open_error(&format!("{name:?} for slices of {len}"), e, qos))?;
    ours(name, &f)?;
    Ok(f)
}

/// `PREFIX/dm/commands` for a mirror of `actuators`: the daemon's RT thread
/// and calibration publish on it, an external DM subscribes.
pub fn dm_commands(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
    actuators: usize,
) -> anyhow::Result<Factory<[f32], protocol::CommandHeader>> {
    pubsub_slice(node, &names.dm_commands(), Qos::control(), actuators)
}

/// The slice length a slice service announces ([`SLICE_LEN`]).
pub fn slice_len<E: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
    f: &Factory<[E], H>,
) -> anyhow::Result<usize> {
    use iceoryx2::service::attribute::AttributeKey;
    let name = f.name().as_str().to_string();
    let key = AttributeKey::try_from(SLICE_LEN)
        .map_err(|e| anyhow!("the attribute key {SLICE_LEN}: {e:?}"))?;
    let value = f
        .attributes()
        .key_value(&key, 0)
        .ok_or_else(|| anyhow!("the iceoryx2 service {name:?} does not say its slice length ({SLICE_LEN}): was it made by another pwfc version?"))?;
    value.to_string().parse().map_err(|_| {
        anyhow!("the iceoryx2 service {name:?} gives {SLICE_LEN} = {value:?}, not a count")
    })
}

/// An existing service as [`open_existing`] reports it: None when there is none.
fn existing<F>(
    name: &str,
    opened: Result<F, iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError>,
) -> anyhow::Result<Option<F>> {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as OpenError;
    match opened {
        Ok(f) => Ok(Some(f)),
        Err(OpenError::DoesNotExist) => Ok(None),
        Err(e) => Err(incompatible(&format!("{name:?}"), &format!("{e:?}")).unwrap_or_else(|| {
            anyhow!("cannot open the iceoryx2 service {name:?}: {e:?} (was it created by another pwfc version?)")
        })),
    }
}

/// Open an existing service as a subscriber would, whatever its settings.
pub fn open_existing<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<Option<Factory<T, H>>> {
    let opened = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .user_header::<H>()
        .open();
    existing(name, opened)
}

/// [`open_existing`] for a service of slices.
pub fn open_existing_slice<E: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<Option<Factory<[E], H>>> {
    let opened = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[E]>()
        .user_header::<H>()
        .open();
    existing(name, opened)
}

fn publisher_error(
    f_name: &str,
    e: iceoryx2::port::publisher::PublisherCreateError,
) -> anyhow::Error {
    match e {
        iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => anyhow!(
            "refused: the iceoryx2 service {f_name:?} already has its publisher (each pwfc service has one: the daemon's, or one camera); is another pwfcd or camera process running on this prefix?"
        ),
        e => anyhow!("cannot create a publisher on {f_name:?}: {e:?}"),
    }
}

pub fn publisher<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend + Default>(
    f: &Factory<T, H>,
) -> anyhow::Result<Pub<T, H>> {
    f.publisher_builder()
        .max_loaned_samples(LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| publisher_error(f.name().as_str(), e))
}

/// A publisher of slices of `len` elements: its shared memory holds samples
/// of exactly that length (iceoryx2's static allocation; a longer loan fails).
pub fn slice_publisher<E: Debug + ZeroCopySend, H: Debug + ZeroCopySend + Default>(
    f: &Factory<[E], H>,
    len: usize,
) -> anyhow::Result<Pub<[E], H>> {
    f.publisher_builder()
        .initial_max_slice_len(len.max(1))
        .max_loaned_samples(LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| publisher_error(f.name().as_str(), e))
}

/// Send `header` and `values` on a slice service (copied straight into the
/// loaned sample). iceoryx2 0.10 allocates a small object per loan
/// (upstream issue #101), so this is the TRS's and the external DM's path,
/// not the embedded RT loop's.
pub fn send_slice<E: Debug + ZeroCopySend + Copy, H: Debug + ZeroCopySend + Default>(
    p: &Pub<[E], H>,
    header: H,
    values: &[E],
) -> anyhow::Result<()> {
    let mut sample = p
        .loan_slice_uninit(values.len())
        .map_err(|e| anyhow!("cannot loan a sample of {} values: {e:?}", values.len()))?;
    *sample.user_header_mut() = header;
    sample
        .write_from_slice(values)
        .send()
        .map_err(|e| anyhow!("cannot send: {e:?}"))?;
    Ok(())
}

pub fn subscriber<T: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    f: &Factory<T, H>,
    buffer: usize,
    history: usize,
) -> anyhow::Result<Sub<T, H>> {
    let max = f.static_config().subscriber_max_buffer_size();
    f.subscriber_builder()
        .buffer_size(buffer.clamp(1, max))
        .history_request(history.min(buffer).min(max))
        .create()
        .map_err(|e| anyhow!("cannot subscribe: {e:?} (all {} subscriber slots in use? raise service.max_subscribers)", f.static_config().max_subscribers()))
}

/// The event service beside a data service, for waiting without spinning.
pub fn event(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_listeners(4)
        .max_notifiers(2)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open the iceoryx2 event service {name:?}: {e:?}"))
}

/// What the start-up check found.
#[derive(Debug, Default)]
pub struct Preflight {
    /// Stale nodes of crashed processes whose shared memory was removed.
    pub removed_stale: usize,
    /// Services of this prefix a crashed process left half-created.
    pub removed_hung: usize,
}

/// The file iceoryx2 keeps a service's static configuration in: the root's
/// service directory, iceoryx2's prefix, the hash of the messaging pattern
/// and the name, the static-config suffix.
fn static_config_path(name: &str, pattern: MessagingPattern) -> anyhow::Result<std::path::PathBuf> {
    use iceoryx2::service::service_hash::ServiceHash;
    let c = config();
    let hash = ServiceHash::new::<<ipc::Service as iceoryx2::service::Service>::ServiceNameHasher>(
        &service_name(name)?,
        pattern,
    );
    let dir = std::path::PathBuf::from(c.global.service_dir().to_string());
    Ok(dir.join(format!(
        "{}{}{}",
        c.global.prefix,
        hash.as_str(),
        c.global.service.static_config_storage_suffix
    )))
}

/// Remove the services of `names` that a crashed process left in creation.
///
/// iceoryx2 creates a service's static configuration file writable by its
/// owner and makes it read-only when the service is complete; a process
/// killed in between leaves a writable file, and every later open or create
/// of that name fails with `HangsInCreation` for ever. A file is removed only
/// when it is one of this prefix's services (its name is the hash of one of
/// `names`), in the root pwfc owns (checked by [`init`]), owned by this
/// user, still writable (in creation), and older than iceoryx2's creation
/// timeout (so nothing alive is creating it). Call it after the
/// single-daemon check. Returns how many were removed.
pub fn remove_hung_services(names: &[String]) -> anyhow::Result<usize> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let timeout = config().global.creation_timeout;
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let mut removed = 0;
    for name in names {
        for pattern in [MessagingPattern::PublishSubscribe, MessagingPattern::Event] {
            let path = static_config_path(name, pattern)?;
            let Ok(meta) = std::fs::symlink_metadata(&path) else {
                continue;
            };
            let in_creation = meta.permissions().mode() & 0o200 != 0;
            let old = meta
                .modified()
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age > timeout);
            if !(meta.is_file() && meta.uid() == me && in_creation && old) {
                continue;
            }
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    removed += 1;
                    tracing::warn!(
                        service = %name,
                        file = %path.display(),
                        "removed a service a crashed process left half-created"
                    );
                }
                Err(e) => {
                    return Err(anyhow!(
                        "the iceoryx2 service {name:?} was left half-created by a crashed process and {} cannot be removed: {e}; remove it by hand",
                        path.display()
                    ))
                }
            }
        }
    }
    Ok(removed)
}

/// Before a daemon starts: remove what crashed processes left in shared
/// memory, and refuse if a live daemon already runs on this prefix.
pub fn preflight(names: &ServiceNames) -> anyhow::Result<Preflight> {
    let config = config();
    let wanted = names.daemon_node();
    let mut alive_pid = None;
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        match state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details() {
                    if d.name().as_str() == wanted {
                        alive_pid = Some(d.process_id().value());
                    }
                }
            }
            NodeState::Dead(view) => dead.push(view),
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    if let Some(pid) = alive_pid {
        return Err(anyhow!(
            "another pwfcd (pid {pid}) is running with service.prefix = {:?}; stop it first (systemctl stop pwfcd) or start this one with another prefix (--set service.prefix=NAME)",
            names.prefix
        ));
    }
    let removed_stale = remove_dead(dead);
    Ok(Preflight {
        removed_stale,
        removed_hung: remove_hung_services(&names.all())?,
    })
}

/// Remove what crashed processes left in shared memory; how many there were.
pub fn remove_stale_nodes() -> anyhow::Result<usize> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    Ok(remove_dead(dead))
}

/// How long start-up waits for iceoryx2 to clean up after crashed processes.
pub const CLEANUP_DEADLINE: std::time::Duration = std::time::Duration::from_secs(5);

/// [`remove_dead_now`] with a deadline: iceoryx2 0.10 waits without end on a
/// connection that a process killed while making it left half-made (seen
/// after SIGKILLing a whole test run: every later start of any prefix hung
/// there). Past [`CLEANUP_DEADLINE`] start-up goes on without it, saying so;
/// the clean-up thread is left to its wait.
fn remove_dead(dead: Vec<iceoryx2::node::DeadNodeView<ipc::Service>>) -> usize {
    if dead.is_empty() {
        return 0;
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("pwfc-iox-cleanup".into())
        .spawn(move || {
            let _ = tx.send(remove_dead_now(dead));
        });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "cannot start the clean-up of crashed processes' shared memory: skipped");
        return 0;
    }
    match rx.recv_timeout(CLEANUP_DEADLINE) {
        Ok(n) => n,
        Err(_) => {
            tracing::warn!(
                "iceoryx2's clean-up after crashed processes did not finish in {} s (a connection a killed process left half-made, on which iceoryx2 waits): going on without it; with no pwfc process running, removing the iceoryx2 root's files (service.iceoryx2_root) clears it",
                CLEANUP_DEADLINE.as_secs()
            );
            0
        }
    }
}

fn remove_dead_now(dead: Vec<iceoryx2::node::DeadNodeView<ipc::Service>>) -> usize {
    let mut removed = 0;
    for view in dead {
        let name = view
            .details()
            .as_ref()
            .map(|d| d.name().as_str().to_string())
            .unwrap_or_default();
        match view.try_remove_stale_resources() {
            Ok(()) => {
                removed += 1;
                tracing::info!(node = %name, "removed the shared memory a crashed process left behind");
            }
            Err(e) => {
                tracing::warn!(node = %name, error = ?e, "could not remove a crashed process's shared memory")
            }
        }
    }
    removed
}

/// Bytes of one sample of a slice service: the header, then the slice,
/// each at its alignment.
pub fn slice_sample_bytes<E, H>(len: usize) -> usize {
    std::mem::size_of::<H>().next_multiple_of(std::mem::align_of::<E>())
        + len * std::mem::size_of::<E>()
}

/// The shared memory a publisher of samples of `sample_bytes` preallocates
/// with `qos`, bytes.
pub fn footprint(qos: Qos, sample_bytes: usize) -> usize {
    qos.preallocated_samples() * sample_bytes
}

/// Log the preallocated shared memory of a publisher of samples of
/// `sample_bytes`, so that it is sized deliberately (see service.* in the
/// config); returns it.
pub fn report_footprint(name: &str, qos: Qos, sample_bytes: usize) -> usize {
    let bytes = footprint(qos, sample_bytes);
    tracing::info!(
        service = name,
        sample_bytes,
        samples = qos.preallocated_samples(),
        mebibytes = format!("{:.1}", bytes as f64 / (1u64 << 20) as f64),
        "publisher shared memory"
    );
    bytes
}

/// The shared memory the daemon's publishers preallocate (camera frames,
/// every TRS service, DM commands and hardware control), bytes, for slices
/// of `w`.
pub fn daemon_footprint(s: &config::ServiceConfig, w: Widths) -> usize {
    use protocol::CameraFrame;
    let trs: usize = Trs::ALL
        .iter()
        .map(|t| footprint(Qos::of(t.qos(), s), t.sample_bytes(w)))
        .sum();
    let command = slice_sample_bytes::<f32, protocol::CommandHeader>(w.actuators);
    footprint(Qos::camera(s), std::mem::size_of::<CameraFrame>())
        + trs
        + footprint(Qos::control(), command)
        + footprint(
            Qos::control(),
            std::mem::size_of::<protocol::services::HardwareControl>(),
        )
}

/// Refuse a configuration whose publishers need more shared memory than
/// `dir` (/dev/shm, where iceoryx2 keeps the data) has free: without this
/// iceoryx2 fails, or the kernel kills the daemon, partway through start-up.
pub fn check_shared_memory(
    s: &config::ServiceConfig,
    w: Widths,
    dir: &std::path::Path,
) -> anyhow::Result<()> {
    let need = daemon_footprint(s, w) as u64;
    let Some(free) = free_bytes(dir) else {
        return Ok(()); // Nothing to measure against: iceoryx2 reports its own error.
    };
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    if need > free {
        return Err(anyhow!(
            "the daemon's shared memory would be {:.0} MiB (camera: 2 subscribers × (service.camera_buffer_frames = {} + 2) frames of 113 KiB; telemetry: service.max_subscribers = {} × (service.subscriber_buffer_frames = {} + 2) + service.history_frames = {} samples of {} services) but {} has {:.0} MiB free: lower those settings, or enlarge it (mount -o remount,size=… {})",
            mib(need),
            s.camera_buffer_frames,
            s.max_subscribers,
            s.subscriber_buffer_frames,
            s.history_frames,
            Trs::ALL.len(),
            dir.display(),
            mib(free),
            dir.display()
        ));
    }
    Ok(())
}

/// Free bytes on the filesystem holding `dir` (None where it cannot be read).
fn free_bytes(dir: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs writes into the struct we own; the path is NUL-terminated.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(path.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}
