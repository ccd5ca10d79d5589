//! The iceoryx2 service layout both sides must agree on: service type, port counts, buffer sizes
//! and the names of the two wake-up event services.
//!
//! Shared-memory cost (see the README's table): the daemon's reply segment holds
//! `max_clients * 2 * max_in_flight * 3` chunks of `max_points * 12` bytes (the three being the
//! response buffer, one borrowed and one loaned response, each 1 here); each client's request
//! segment holds `2 * max_in_flight + 1` chunks of `2 * points * 12` bytes, grown on demand.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory as RequestResponseFactory;

use crate::{RequestHeader, ResponseHeader};

/// Thread-safe IPC flavour: with it an `ActiveRequest` is `Send`, so the daemon's receive loop
/// can hand a request to a worker thread without copying its payload out of shared memory.
pub type Ipc = ipc_threadsafe::Service;

/// The request-response port factory of an rcp service.
pub type RcpService = RequestResponseFactory<Ipc, [f32], RequestHeader, [f32], ResponseHeader>;

/// One daemon per service name: a second `rcpd` on the same name fails to create its server.
pub const MAX_SERVERS: usize = 1;
/// Responses queued per pending request: the daemon sends exactly one.
pub const RESPONSE_BUFFER: usize = 1;
/// Requests a client may hold loaned (being filled) at once.
pub const MAX_LOANED_REQUESTS: usize = 1;

/// Settings a daemon creates its service with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSettings {
    pub max_clients: usize,
    pub max_in_flight_per_client: usize,
    /// Worker threads; each holds one notifier on the client wake-up service.
    pub workers: usize,
}

impl ServiceSettings {
    /// Nodes that may use the service: the daemon, one per client, and slack for tools such as
    /// `iox2` inspecting it.
    pub fn max_nodes(&self) -> usize {
        self.max_clients + 4
    }

    /// Chunks in the daemon's reply segment (iceoryx2 0.10's formula, see module docs).
    pub fn reply_chunks(&self) -> usize {
        self.max_clients * 2 * self.max_in_flight_per_client * (RESPONSE_BUFFER + 1 + 1)
    }

    /// Chunks in each client's request segment.
    pub fn request_chunks(&self) -> usize {
        MAX_SERVERS * 2 * self.max_in_flight_per_client + MAX_LOANED_REQUESTS
    }
}

/// Name of the event service clients notify after sending a request (the daemon listens).
pub fn request_wakeup_name(service: &str) -> String {
    format!("{service}/wake-daemon")
}

/// Name of the event service the daemon notifies after sending a response.
pub fn reply_wakeup_name(service: &str) -> String {
    format!("{service}/wake-client")
}

/// Port name of a client's reply listener; the daemon notifies only the listener whose name
/// matches the request's `reply_token`, so one client's reply never wakes another.
pub fn reply_listener_name(token: u32) -> String {
    format!("reply-{token}")
}

fn service_name(name: &str) -> Result<ServiceName, String> {
    ServiceName::new(name).map_err(|e| format!("invalid service name {name:?}: {e:?}"))
}

/// Creates (or re-opens after a crash) the daemon's request-response service.
pub fn create_service(
    node: &Node<Ipc>,
    name: &str,
    settings: &ServiceSettings,
) -> Result<RcpService, String> {
    node.service_builder(&service_name(name)?)
        .request_response::<[f32], [f32]>()
        .request_user_header::<RequestHeader>()
        .response_user_header::<ResponseHeader>()
        .max_servers(MAX_SERVERS)
        .max_clients(settings.max_clients)
        .max_nodes(settings.max_nodes())
        .max_active_requests_per_client(settings.max_in_flight_per_client)
        .max_loaned_requests(MAX_LOANED_REQUESTS)
        .max_response_buffer_size(RESPONSE_BUFFER)
        .max_borrowed_responses_per_pending_response(1)
        .open_or_create()
        .map_err(|e| format!("cannot create service {name:?}: {e:?}"))
}

/// Opens an existing service as a client; only the types are required, the daemon's limits
/// apply.
pub fn open_service(node: &Node<Ipc>, name: &str) -> Result<RcpService, OpenError> {
    node.service_builder(&service_name(name).map_err(OpenError::Other)?)
        .request_response::<[f32], [f32]>()
        .request_user_header::<RequestHeader>()
        .response_user_header::<ResponseHeader>()
        .open()
        .map_err(|e| {
            use iceoryx2::service::builder::request_response::RequestResponseOpenError as E;
            match e {
                E::DoesNotExist => OpenError::NotRunning,
                E::ExceedsMaxNumberOfNodes => OpenError::Full(format!("{e:?}")),
                other => OpenError::Other(format!("cannot open service {name:?}: {other:?}")),
            }
        })
}

/// Why a client could not open the service.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OpenError {
    /// No daemon has created the service.
    NotRunning,
    /// The service has no room for another node.
    Full(String),
    Other(String),
}

fn event_service(
    node: &Node<Ipc>,
    name: &str,
    create: Option<(usize, usize, usize)>,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, OpenError> {
    let builder = node
        .service_builder(&service_name(name).map_err(OpenError::Other)?)
        .event();
    match create {
        Some((listeners, notifiers, nodes)) => builder
            .max_listeners(listeners)
            .max_notifiers(notifiers)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(|e| OpenError::Other(format!("cannot create event service {name:?}: {e:?}"))),
        None => builder.open().map_err(|e| {
            use iceoryx2::service::builder::event::EventOpenError as E;
            match e {
                E::DoesNotExist => OpenError::NotRunning,
                other => OpenError::Other(format!("cannot open event service {name:?}: {other:?}")),
            }
        }),
    }
}

/// The daemon's wake-up ports: a listener for incoming requests and a factory for the
/// per-worker notifiers that wake clients.
pub struct DaemonWakeups {
    pub requests: Listener<Ipc>,
    pub replies: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

pub fn create_daemon_wakeups(
    node: &Node<Ipc>,
    name: &str,
    settings: &ServiceSettings,
) -> Result<DaemonWakeups, String> {
    let nodes = settings.max_nodes();
    let requests = event_service(
        node,
        &request_wakeup_name(name),
        Some((2, settings.max_clients + 2, nodes)),
    )
    .map_err(|e| format!("{e:?}"))?;
    let replies = event_service(
        node,
        &reply_wakeup_name(name),
        Some((settings.max_clients + 2, settings.workers + 2, nodes)),
    )
    .map_err(|e| format!("{e:?}"))?;
    let requests = requests
        .listener_builder()
        .create()
        .map_err(|e| format!("cannot create request listener: {e:?}"))?;
    Ok(DaemonWakeups { requests, replies })
}

/// A client's wake-up ports: a notifier poking the daemon and its own reply listener.
pub struct ClientWakeups {
    pub daemon: Notifier<Ipc>,
    pub replies: Listener<Ipc>,
}

pub fn open_client_wakeups(
    node: &Node<Ipc>,
    name: &str,
    token: u32,
) -> Result<ClientWakeups, OpenError> {
    let requests = event_service(node, &request_wakeup_name(name), None)?;
    let replies = event_service(node, &reply_wakeup_name(name), None)?;
    let daemon = requests
        .notifier_builder()
        .create()
        .map_err(|e| OpenError::Full(format!("cannot create request notifier: {e:?}")))?;
    let port_name = PortName::new(&reply_listener_name(token))
        .map_err(|e| OpenError::Other(format!("bad port name: {e:?}")))?;
    let replies = replies
        .listener_builder()
        .name(&port_name)
        .create()
        .map_err(|e| OpenError::Full(format!("cannot create reply listener: {e:?}")))?;
    Ok(ClientWakeups { daemon, replies })
}

/// Wakes the client whose reply listener carries `token`; a vanished listener is ignored (the
/// client died or gave up, and its reply is dropped by iceoryx2).
pub fn notify_client(notifier: &Notifier<Ipc>, token: u32) {
    if token == 0 {
        return;
    }
    let Ok(wanted) = PortName::new(&reply_listener_name(token)) else {
        return;
    };
    notifier.for_each_listener(|monofier, details| {
        if details.listener_name == wanted {
            let _ = monofier.notify();
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
}
