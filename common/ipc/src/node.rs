//! The process's iceoryx2 node.

use aligndrive_config::Config;
use aligndrive_contracts::{PipelineId, Topic, TopicQos};
use iceoryx2::config::Config as IoxConfig;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

use std::cell::RefCell;

use crate::error::{OpenError, PortError};
use crate::faults::FaultHooks;
use crate::service::Service as Svc;

/// Whether a producer process is there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// A node of that name is alive.
    Alive,
    /// A node of that name was found dead (its resources were cleaned now).
    Dead,
    /// No node of that name exists (never started, or already cleaned up).
    Absent,
}

/// The iceoryx2 node of one process, with the application configuration that sizes every
/// service.
pub struct Ipc {
    pub(crate) node: Node<Svc>,
    pub(crate) iox: IoxConfig,
    pub(crate) app: Config,
    /// The configuration and weights hashes stamped into every header sent.
    pub(crate) identity: PipelineId,
    /// Fault injection for the process's output publisher, taken when it is created.
    faults: RefCell<Option<FaultHooks>>,
}

impl std::fmt::Debug for Ipc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ipc")
            .field("node", &self.node.name().as_str())
            .field("prefix", &self.app.runtime.service_prefix)
            .finish()
    }
}

impl Ipc {
    /// Creates the node `name` with the explicitly loaded iceoryx2 configuration. iceoryx2's
    /// own signal handling is disabled: processes use signal-hook and leave their loops.
    /// The pipeline identity (configuration hash, weights hash: [`PipelineId::of`]) is
    /// computed here; every publisher stamps it into every header.
    pub fn open(name: &str, app: &Config, iox: &IoxConfig) -> Result<Self, OpenError> {
        let identity = PipelineId::of(app).map_err(OpenError::Identity)?;
        let node_name: NodeName = name.try_into().map_err(|e| OpenError::Name {
            name: name.into(),
            detail: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(iox)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| OpenError::Node {
                name: name.into(),
                detail: format!("{e:?}"),
            })?;
        Ok(Self {
            node,
            iox: iox.clone(),
            app: app.clone(),
            identity,
            faults: RefCell::new(None),
        })
    }

    /// Installs the process's fault injection: the publisher of `hooks.output` created after
    /// this call takes it (no other publisher is ever faulted). Replaces earlier hooks.
    pub fn install_faults(&self, hooks: FaultHooks) {
        *self.faults.borrow_mut() = Some(hooks);
    }

    /// The hooks for a publisher of `topic`, if they target it (taken: one publisher only).
    pub(crate) fn take_faults(&self, topic: Topic) -> Option<FaultHooks> {
        let mut f = self.faults.borrow_mut();
        if f.as_ref().is_some_and(|h| h.output == topic) {
            f.take()
        } else {
            None
        }
    }

    /// The application configuration.
    pub fn app(&self) -> &Config {
        &self.app
    }

    /// The configuration and weights hashes this process stamps into its headers and expects
    /// in every header it receives.
    pub fn identity(&self) -> PipelineId {
        self.identity
    }

    /// The iceoryx2 configuration in use.
    pub fn iox_config(&self) -> &IoxConfig {
        &self.iox
    }

    /// The full service name of a topic.
    pub fn service_name(&self, topic: Topic) -> String {
        topic.service_name(&self.app.runtime.service_prefix)
    }

    /// The QoS of a topic.
    pub fn qos(&self, topic: Topic) -> Result<TopicQos, PortError> {
        TopicQos::new(topic, &self.app).map_err(|source| PortError::Layout {
            topic: self.service_name(topic),
            source,
        })
    }

    /// Looks for the node called `name`; a dead one is cleaned up on the way (which also sends
    /// the dead-notifier event to its listeners).
    pub fn liveness(&self, name: &str) -> Liveness {
        let mut found = Liveness::Absent;
        let res = Node::<Svc>::list(&self.iox, |state| {
            let named = |d: &Option<iceoryx2::node::NodeDetails>| {
                d.as_ref().is_some_and(|d| d.name().as_str() == name)
            };
            match state {
                NodeState::Alive(v) if named(v.details()) => {
                    found = Liveness::Alive;
                    return CallbackProgression::Stop;
                }
                NodeState::Dead(v) if named(v.details()) => {
                    found = Liveness::Dead;
                    if let Err(e) = v.try_remove_stale_resources() {
                        tracing::warn!(node = name, error = ?e, "cleanup of dead node failed");
                    }
                }
                _ => {}
            }
            CallbackProgression::Continue
        });
        if let Err(e) = res {
            tracing::warn!(error = ?e, "listing nodes failed");
        }
        found
    }

    /// Removes the resources of every dead node; returns how many were cleaned.
    pub fn cleanup_dead_nodes(iox: &IoxConfig) -> usize {
        let mut n = 0;
        let _ = Node::<Svc>::list(iox, |state| {
            if let NodeState::Dead(v) = state {
                let name = v
                    .details()
                    .as_ref()
                    .map(|d| d.name().as_str().to_string())
                    .unwrap_or_default();
                match v.try_remove_stale_resources() {
                    Ok(_) => {
                        n += 1;
                        tracing::info!(node = %name, "cleaned stale resources of a dead node");
                    }
                    Err(e) => tracing::warn!(node = %name, error = ?e, "stale cleanup failed"),
                }
            }
            CallbackProgression::Continue
        });
        n
    }
}
