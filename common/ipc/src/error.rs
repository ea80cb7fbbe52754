//! One error enum per operation.

use std::path::PathBuf;

/// Opening the node (configuration, node creation).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OpenError {
    /// The iceoryx2 configuration file could not be loaded.
    #[error("cannot load iceoryx2 config {path}: {detail}")]
    Config {
        /// The file.
        path: PathBuf,
        /// iceoryx2's reason.
        detail: String,
    },
    /// A name is not valid for iceoryx2.
    #[error("invalid iceoryx2 name {name:?}: {detail}")]
    Name {
        /// The name.
        name: String,
        /// Why.
        detail: String,
    },
    /// The pipeline identity (the weights hash) could not be computed.
    #[error(transparent)]
    Identity(aligndrive_contracts::IdentityError),
    /// The node could not be created (another user's resources, exhausted limits).
    #[error("cannot create iceoryx2 node {name:?}: {detail}")]
    Node {
        /// The node name.
        name: String,
        /// iceoryx2's reason.
        detail: String,
    },
}

/// Opening a service or creating a port on it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PortError {
    /// The topic's layout could not be derived from the configuration.
    #[error("layout of {topic}: {source}")]
    Layout {
        /// The service.
        topic: String,
        /// Why.
        source: aligndrive_contracts::LayoutError,
    },
    /// A name is not valid for iceoryx2.
    #[error("invalid service name {0:?}")]
    Name(String),
    /// The service exists with other settings, or could not be created.
    #[error(
        "cannot open service {service}: {detail} (all processes must use the same configuration; a crashed earlier run is cleaned at start-up)"
    )]
    Service {
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
    /// Every slot of this port kind (or every node slot of the service) is taken: the topic
    /// table admits exactly `limit`, and another process holds them.
    #[error(
        "cannot create {port} on {service}: the service admits exactly {limit} and every slot is \
         taken ({detail}); another process holds it: a second process of this pipeline, a stray \
         one, or another pipeline on the same prefix. Stop it, or give this run its own \
         runtime.service_prefix and runtime.iceoryx2_prefix"
    )]
    Occupied {
        /// Which kind of port (or `node` for the service's node slots).
        port: &'static str,
        /// The service.
        service: String,
        /// How many the topic table admits.
        limit: usize,
        /// iceoryx2's reason.
        detail: String,
    },
    /// A publisher, subscriber, notifier or listener could not be created.
    #[error("cannot create {port} on {service}: {detail}")]
    Port {
        /// Which kind of port.
        port: &'static str,
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
}

/// Loaning a sample.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoanError {
    /// iceoryx2 refused the loan (all chunks in use, slice too large).
    #[error("cannot loan a sample on {service}: {detail}")]
    Loan {
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
}

/// Sending a sample or its notification.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SendError {
    /// The sample could not be delivered.
    #[error("cannot send on {service}: {detail}")]
    Send {
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
    /// An injected `exit` fault: the process should leave its loop and exit with `code` (the
    /// ports drop on the way out, so peers see the producer leave cleanly).
    #[error("injected fault: exit with code {code}")]
    InjectedExit {
        /// The exit code of the plan.
        code: u8,
    },
    /// The wake-up notification failed (other than a missed deadline).
    #[error("cannot notify on {service}: {detail}")]
    Notify {
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
}

/// Receiving a sample.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReceiveError {
    /// iceoryx2 failed to receive (too many borrowed samples, corrupted connection).
    #[error("cannot receive on {service}: {detail}")]
    Receive {
        /// The service.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
}

/// Waiting for events.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WaitError {
    /// The event loop was given nothing to wait on or a zero period.
    #[error("cannot set up the event loop: {0}")]
    Setup(String),
    /// Waiting failed.
    #[error("wait failed: {0}")]
    Wait(String),
    /// A listener could not be drained.
    #[error("cannot drain listener: {0}")]
    Drain(String),
}
