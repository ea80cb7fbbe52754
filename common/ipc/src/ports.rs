//! Typed publishers and subscribers; each pairs a publish-subscribe port with the topic's
//! event port (same service name) for wake-ups, deadlines and dead-producer notices.

use std::cell::RefCell;
use std::fmt::Debug;
use std::time::Duration;

use aligndrive_contracts::{FrameHeader, PipelineId, TensorLayout, Topic, TopicQos};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::{Notifier, NotifierNotifyError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::error::{LoanError, PortError, ReceiveError, SendError};
use crate::event_ids;
use crate::faults::{Applied, PublishAction, PublisherFaults, corrupt_fixed};
use crate::node::Ipc;

type Svc = crate::service::Service;

/// A loaned tensor sample: write the outputs into `payload_mut()` in place.
pub type TensorSampleMut = SampleMut<Svc, [f32], FrameHeader>;
/// A received tensor sample: read `payload()` in place.
pub type TensorSample = Sample<Svc, [f32], FrameHeader>;
/// A received fixed-size sample.
pub type FixedSample<T> = Sample<Svc, T, FrameHeader>;

/// What a send achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SendReport {
    /// Subscribers that got the sample.
    pub delivered: usize,
    /// The notification came later than the service's deadline.
    pub missed_deadline: bool,
}

fn service_name(ipc: &Ipc, topic: Topic) -> Result<(String, ServiceName), PortError> {
    let s = ipc.service_name(topic);
    let n = s
        .as_str()
        .try_into()
        .map_err(|_| PortError::Name(s.clone()))?;
    Ok((s, n))
}

/// Both builder flavours (sized payload and slice payload) take the same QoS calls.
macro_rules! open_pubsub {
    ($ipc:expr, $name:expr, $service:expr, $q:expr, $payload:ty) => {
        $ipc.node
            .service_builder($name)
            .publish_subscribe::<$payload>()
            .user_header::<FrameHeader>()
            .max_publishers($q.max_publishers)
            .max_subscribers($q.max_subscribers)
            .max_nodes($q.max_nodes)
            .subscriber_max_buffer_size($q.buffer)
            .subscriber_max_borrowed_samples($q.borrowed)
            .history_size($q.history)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| service_err($service, &$q, e))
    };
}

/// A service that could not be opened; a full node table is [`PortError::Occupied`].
fn service_err(service: &str, q: &TopicQos, e: impl Debug) -> PortError {
    let detail = format!("{e:?}");
    if detail.contains("ExceedsMax") {
        return PortError::Occupied {
            port: "node",
            service: service.into(),
            limit: q.max_nodes,
            detail,
        };
    }
    PortError::Service {
        service: service.into(),
        detail,
    }
}

fn open_event(
    ipc: &Ipc,
    name: &ServiceName,
    service: &str,
    q: &TopicQos,
) -> Result<event::PortFactory<Svc>, PortError> {
    let b = ipc
        .node
        .service_builder(name)
        .event()
        .max_notifiers(q.max_publishers)
        .max_listeners(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .notifier_created_event(EventId::new(event_ids::CREATED))
        .notifier_dropped_event(EventId::new(event_ids::DROPPED))
        .notifier_dead_event(EventId::new(event_ids::DEAD));
    let b = match q.deadline {
        Some(d) => b.deadline(d),
        None => b.disable_deadline(),
    };
    b.open_or_create().map_err(|e| service_err(service, q, e))
}

/// A port that could not be created; iceoryx2's `ExceedsMaxSupported…` (every slot the
/// topic table admits is taken) is [`PortError::Occupied`] with that `limit`.
fn port_err(port: &'static str, service: &str, limit: usize, e: impl Debug) -> PortError {
    let detail = format!("{e:?}");
    if detail.contains("ExceedsMax") {
        return PortError::Occupied {
            port,
            service: service.into(),
            limit,
            detail,
        };
    }
    PortError::Port {
        port,
        service: service.into(),
        detail,
    }
}

/// Stamps the sender's pipeline identity into a header (at send, so that whatever the stage
/// or a fault plan wrote, the header names the pipeline that sent it).
fn stamp(h: &mut FrameHeader, id: PipelineId) {
    h.config_hash = id.config;
    h.weights_hash = id.weights;
}

fn notify(notifier: &Notifier<Svc>, service: &str) -> Result<bool, SendError> {
    match notifier.notify() {
        Ok(_) => Ok(false),
        Err(NotifierNotifyError::MissedDeadline) => Ok(true),
        Err(e) => Err(SendError::Notify {
            service: service.into(),
            detail: format!("{e:?}"),
        }),
    }
}

/// Publishes `[f32]` samples of one tensor topic, written in place.
pub struct TensorPublisher {
    publisher: Publisher<Svc, [f32], FrameHeader>,
    notifier: Notifier<Svc>,
    layout: TensorLayout,
    service: String,
    /// Stamped into every header sent.
    identity: PipelineId,
    /// Addresses of chunks already zero-filled once (capacity fixed at creation).
    initialised: RefCell<Vec<usize>>,
    /// The process's fault injection, when this is its output publisher.
    faults: RefCell<Option<PublisherFaults<Vec<f32>>>>,
    /// The copy a duplicated sample is sent from (allocated on the first duplicate).
    scratch: RefCell<Vec<f32>>,
    _ps: publish_subscribe::PortFactory<Svc, [f32], FrameHeader>,
    _ev: event::PortFactory<Svc>,
}

impl Debug for TensorPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorPublisher")
            .field("service", &self.service)
            .field("floats", &self.layout.len())
            .finish()
    }
}

impl TensorPublisher {
    /// Opens the topic and creates the publisher, sized for exactly one layout's floats.
    pub fn new(ipc: &Ipc, topic: Topic) -> Result<Self, PortError> {
        let (service, name) = service_name(ipc, topic)?;
        let layout = topic
            .layout(ipc.app())
            .ok_or_else(|| PortError::Name(format!("{service} is not a tensor topic")))?
            .map_err(|source| PortError::Layout {
                topic: service.clone(),
                source,
            })?;
        let q = ipc.qos(topic)?;
        let ps = open_pubsub!(ipc, &name, &service, q, [f32])?;
        let ev = open_event(ipc, &name, &service, &q)?;
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(layout.len())
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(q.max_loaned)
            .create()
            .map_err(|e| port_err("publisher", &service, q.max_publishers, e))?;
        let notifier = ev
            .notifier_builder()
            .default_event_id(EventId::new(event_ids::DATA))
            .create()
            .map_err(|e| port_err("notifier", &service, q.max_publishers, e))?;
        Ok(Self {
            publisher,
            notifier,
            layout,
            service,
            identity: ipc.identity(),
            initialised: RefCell::new(Vec::with_capacity(q.chunks())),
            faults: RefCell::new(ipc.take_faults(topic).map(PublisherFaults::new)),
            scratch: RefCell::new(Vec::new()),
            _ps: ps,
            _ev: ev,
        })
    }

    /// The layout every sample has.
    pub fn layout(&self) -> &TensorLayout {
        &self.layout
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Loans a sample in shared memory with its layout declared in the header. A chunk is
    /// zero-filled the first time it is loaned, never again: the stage overwrites the payload
    /// in place, there is no staging buffer and no per-frame allocation.
    pub fn loan(&mut self) -> Result<TensorSampleMut, LoanError> {
        self.loan_chunk()
    }

    fn loan_chunk(&self) -> Result<TensorSampleMut, LoanError> {
        let mut s = self
            .publisher
            .loan_slice_uninit(self.layout.len())
            .map_err(|e| LoanError::Loan {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })?;
        let addr = s.payload().as_ptr() as usize;
        let mut initialised = self.initialised.borrow_mut();
        if !initialised.contains(&addr) {
            for x in s.payload_mut() {
                x.write(0.0);
            }
            if initialised.len() < initialised.capacity() {
                initialised.push(addr);
            } else {
                // More distinct chunks than the QoS predicts: keep correct (zero-fill again
                // next time) rather than grow.
                tracing::debug!(service = %self.service, "chunk cache full");
            }
        }
        // SAFETY: every float of this chunk was written by this publisher, at the latest just
        // above on the chunk's first loan; the chunk belongs to this publisher's data segment,
        // which only ever holds f32 values, and every bit pattern is a valid f32.
        let mut s = unsafe { s.assume_init() };
        let h = s.user_header_mut();
        *h = FrameHeader::default();
        self.layout.declare(h);
        Ok(s)
    }

    /// Sends a loaned sample and wakes the subscribers. On the process's output publisher
    /// the fault plan acts here first: the sample may be delayed, dropped, sent twice,
    /// replaced by the frozen one, corrupted in place or re-stamped; an injected exit comes
    /// back as [`SendError::InjectedExit`].
    pub fn send(&self, mut sample: TensorSampleMut) -> Result<SendReport, SendError> {
        let mut guard = self.faults.borrow_mut();
        let Some(f) = guard.as_mut() else {
            drop(guard);
            return self.send_raw(sample);
        };
        let (action, applied) = f.decide();
        match applied {
            Applied::Send | Applied::SendTwice => {
                let mut h = *sample.user_header();
                let n = f.injector.corrupt(&mut h, sample.payload_mut());
                f.corrupted(n);
                f.stamp(action, &mut h);
                *sample.user_header_mut() = h;
                drop(guard);
                if applied == Applied::Send {
                    return self.send_raw(sample);
                }
                let mut scratch = self.scratch.borrow_mut();
                scratch.clear();
                scratch.extend_from_slice(sample.payload());
                let first = self.send_raw(sample)?;
                let mut copy = self.loan_chunk().map_err(|e| SendError::Send {
                    service: self.service.clone(),
                    detail: e.to_string(),
                })?;
                copy.payload_mut().copy_from_slice(&scratch);
                *copy.user_header_mut() = h;
                let second = self.send_raw(copy)?;
                Ok(SendReport {
                    delivered: first.delivered + second.delivered,
                    missed_deadline: first.missed_deadline || second.missed_deadline,
                })
            }
            Applied::Resend => {
                if f.retained.is_none() {
                    // The first frozen frame: this sample, with its stamps, stays frozen.
                    f.retained = Some((*sample.user_header(), sample.payload().to_vec()));
                    drop(guard);
                    return self.send_raw(sample);
                }
                // The sample holds the only loan: give it back before loaning the copy.
                drop(sample);
                let mut copy = self.loan_chunk().map_err(|e| SendError::Send {
                    service: self.service.clone(),
                    detail: e.to_string(),
                })?;
                if let Some((h, payload)) = &f.retained {
                    copy.payload_mut().copy_from_slice(payload);
                    *copy.user_header_mut() = *h;
                }
                drop(guard);
                self.send_raw(copy)
            }
            Applied::Skip => Ok(SendReport {
                delivered: 0,
                missed_deadline: false,
            }),
            Applied::Exit(code) => Err(SendError::InjectedExit { code }),
        }
    }

    fn send_raw(&self, mut sample: TensorSampleMut) -> Result<SendReport, SendError> {
        stamp(sample.user_header_mut(), self.identity);
        let delivered = sample.send().map_err(|e| SendError::Send {
            service: self.service.clone(),
            detail: format!("{e:?}"),
        })?;
        let missed_deadline = notify(&self.notifier, &self.service)?;
        Ok(SendReport {
            delivered,
            missed_deadline,
        })
    }
}

/// Receives `[f32]` samples of one tensor topic, read in place.
pub struct TensorSubscriber {
    subscriber: Subscriber<Svc, [f32], FrameHeader>,
    listener: Listener<Svc>,
    layout: TensorLayout,
    service: String,
    qos: TopicQos,
    _ps: publish_subscribe::PortFactory<Svc, [f32], FrameHeader>,
    _ev: event::PortFactory<Svc>,
}

impl Debug for TensorSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorSubscriber")
            .field("service", &self.service)
            .finish()
    }
}

impl TensorSubscriber {
    /// Opens the topic and creates the subscriber and its listener.
    pub fn new(ipc: &Ipc, topic: Topic) -> Result<Self, PortError> {
        let (service, name) = service_name(ipc, topic)?;
        let layout = topic
            .layout(ipc.app())
            .ok_or_else(|| PortError::Name(format!("{service} is not a tensor topic")))?
            .map_err(|source| PortError::Layout {
                topic: service.clone(),
                source,
            })?;
        let qos = ipc.qos(topic)?;
        let ps = open_pubsub!(ipc, &name, &service, qos, [f32])?;
        let ev = open_event(ipc, &name, &service, &qos)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(qos.buffer)
            .create()
            .map_err(|e| port_err("subscriber", &service, qos.max_subscribers, e))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", &service, qos.max_subscribers, e))?;
        Ok(Self {
            subscriber,
            listener,
            layout,
            service,
            qos,
            _ps: ps,
            _ev: ev,
        })
    }

    /// The layout the configuration gives (check headers against it).
    pub fn layout(&self) -> &TensorLayout {
        &self.layout
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The topic's QoS (deadline, maximum age).
    pub fn qos(&self) -> &TopicQos {
        &self.qos
    }

    /// The next queued sample, if any.
    pub fn receive(&self) -> Result<Option<TensorSample>, ReceiveError> {
        self.subscriber
            .receive()
            .map_err(|e| ReceiveError::Receive {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })
    }

    /// The newest queued sample, dropping older ones.
    pub fn receive_latest(&self) -> Result<Option<TensorSample>, ReceiveError> {
        let mut last = None;
        while let Some(s) = self.receive()? {
            last = Some(s);
        }
        Ok(last)
    }
}

/// Publishes a fixed-size `#[repr(C)]` payload.
pub struct FixedPublisher<T: Debug + ZeroCopySend + Copy + 'static> {
    publisher: Publisher<Svc, T, FrameHeader>,
    notifier: Notifier<Svc>,
    service: String,
    /// Stamped into every header sent.
    identity: PipelineId,
    /// The process's fault injection, when this is its output publisher.
    faults: RefCell<Option<PublisherFaults<T>>>,
    _ps: publish_subscribe::PortFactory<Svc, T, FrameHeader>,
    _ev: event::PortFactory<Svc>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Debug for FixedPublisher<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FixedPublisher")
            .field("service", &self.service)
            .finish()
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> FixedPublisher<T> {
    /// Opens the topic and creates the publisher.
    pub fn new(ipc: &Ipc, topic: Topic) -> Result<Self, PortError> {
        let (service, name) = service_name(ipc, topic)?;
        let q = ipc.qos(topic)?;
        let ps = open_pubsub!(ipc, &name, &service, q, T)?;
        let ev = open_event(ipc, &name, &service, &q)?;
        let publisher = ps
            .publisher_builder()
            .max_loaned_samples(q.max_loaned)
            .create()
            .map_err(|e| port_err("publisher", &service, q.max_publishers, e))?;
        let notifier = ev
            .notifier_builder()
            .default_event_id(EventId::new(event_ids::DATA))
            .create()
            .map_err(|e| port_err("notifier", &service, q.max_publishers, e))?;
        Ok(Self {
            publisher,
            notifier,
            service,
            identity: ipc.identity(),
            faults: RefCell::new(ipc.take_faults(topic).map(PublisherFaults::new)),
            _ps: ps,
            _ev: ev,
        })
    }

    /// Writes `value` with `header` straight into a loaned chunk, sends it and notifies. On
    /// the process's output publisher the fault plan acts first (as for
    /// [`TensorPublisher::send`]); the float fields of a command or a vehicle state are what a
    /// `corrupt` plan overwrites.
    pub fn publish(&self, header: &FrameHeader, value: T) -> Result<SendReport, SendError> {
        let mut guard = self.faults.borrow_mut();
        let Some(f) = guard.as_mut() else {
            drop(guard);
            return self.publish_raw(header, value);
        };
        let (action, applied) = f.decide();
        let (mut h, mut v) = (*header, value);
        match applied {
            Applied::Send | Applied::SendTwice => {
                let n = corrupt_fixed(&mut f.injector, &mut h, &mut v);
                f.corrupted(n);
                f.stamp(action, &mut h);
                drop(guard);
                let first = self.publish_raw(&h, v)?;
                if applied == Applied::Send {
                    return Ok(first);
                }
                let second = self.publish_raw(&h, v)?;
                Ok(SendReport {
                    delivered: first.delivered + second.delivered,
                    missed_deadline: first.missed_deadline || second.missed_deadline,
                })
            }
            Applied::Resend => {
                let (rh, rv) = *f.retained.get_or_insert((h, v));
                drop(guard);
                self.publish_raw(&rh, rv)
            }
            Applied::Skip => Ok(SendReport {
                delivered: 0,
                missed_deadline: false,
            }),
            Applied::Exit(code) => {
                debug_assert!(matches!(action, PublishAction::Exit(_)));
                Err(SendError::InjectedExit { code })
            }
        }
    }

    fn publish_raw(&self, header: &FrameHeader, value: T) -> Result<SendReport, SendError> {
        let mut s = self.publisher.loan_uninit().map_err(|e| SendError::Send {
            service: self.service.clone(),
            detail: format!("{e:?}"),
        })?;
        *s.user_header_mut() = *header;
        stamp(s.user_header_mut(), self.identity);
        let s = s.write_payload(value);
        let delivered = s.send().map_err(|e| SendError::Send {
            service: self.service.clone(),
            detail: format!("{e:?}"),
        })?;
        let missed_deadline = notify(&self.notifier, &self.service)?;
        Ok(SendReport {
            delivered,
            missed_deadline,
        })
    }
}

/// Receives a fixed-size payload.
pub struct FixedSubscriber<T: Debug + ZeroCopySend + Copy + 'static> {
    subscriber: Subscriber<Svc, T, FrameHeader>,
    listener: Listener<Svc>,
    service: String,
    qos: TopicQos,
    _ps: publish_subscribe::PortFactory<Svc, T, FrameHeader>,
    _ev: event::PortFactory<Svc>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Debug for FixedSubscriber<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FixedSubscriber")
            .field("service", &self.service)
            .finish()
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> FixedSubscriber<T> {
    /// Opens the topic and creates the subscriber and its listener.
    pub fn new(ipc: &Ipc, topic: Topic) -> Result<Self, PortError> {
        let (service, name) = service_name(ipc, topic)?;
        let qos = ipc.qos(topic)?;
        let ps = open_pubsub!(ipc, &name, &service, qos, T)?;
        let ev = open_event(ipc, &name, &service, &qos)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(qos.buffer)
            .create()
            .map_err(|e| port_err("subscriber", &service, qos.max_subscribers, e))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", &service, qos.max_subscribers, e))?;
        Ok(Self {
            subscriber,
            listener,
            service,
            qos,
            _ps: ps,
            _ev: ev,
        })
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The topic's QoS.
    pub fn qos(&self) -> &TopicQos {
        &self.qos
    }

    /// The next queued sample, if any.
    pub fn receive(&self) -> Result<Option<FixedSample<T>>, ReceiveError> {
        self.subscriber
            .receive()
            .map_err(|e| ReceiveError::Receive {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })
    }

    /// Header and value of the newest queued sample, dropping older ones.
    pub fn latest(&self) -> Result<Option<(FrameHeader, T)>, ReceiveError> {
        let mut last = None;
        while let Some(s) = self.receive()? {
            last = Some((*s.user_header(), *s.payload()));
        }
        Ok(last)
    }
}

/// Something the event loop can wait on: a subscriber's listener and its deadline.
pub trait Input {
    /// The listener of the topic's event service.
    fn listener(&self) -> &Listener<Svc>;
    /// The arrival deadline to attach (`None`: plain notification).
    fn deadline(&self) -> Option<Duration>;
}

impl Input for TensorSubscriber {
    fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }
    fn deadline(&self) -> Option<Duration> {
        self.qos.deadline
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Input for FixedSubscriber<T> {
    fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }
    fn deadline(&self) -> Option<Duration> {
        self.qos.deadline
    }
}
