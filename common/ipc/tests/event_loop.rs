//! The transport in one process, on real iceoryx2 ports: publishing, receiving and the event
//! loop allocate nothing once warm, and the loop's deadlines and tick are never early.

use std::ops::ControlFlow;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::ControlCommand;
use aligndrive_contracts::{FrameHeader, Topic};
use aligndrive_ipc::startup::load_iceoryx2_config;
use aligndrive_ipc::{
    EventLoop, FixedPublisher, FixedSubscriber, Input, Ipc, TensorPublisher, TensorSubscriber, Wake,
};
use aligndrive_telemetry::heap::{Counting, thread_allocations};

#[global_allocator]
static ALLOC: Counting = Counting;

/// A node pair on a private service prefix (two nodes map the segments as two processes would).
fn nodes(tag: &str) -> (Ipc, Ipc) {
    let mut cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").expect("tiny config");
    let id = format!("{tag}{}", std::process::id());
    cfg.runtime.service_prefix = id.clone();
    cfg.runtime.iceoryx2_prefix = Some(format!("iox2_{id}_"));
    let iox = load_iceoryx2_config(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/iceoryx2.toml"),
        &cfg,
    )
    .expect("iceoryx2 config");
    let prod = Ipc::open(&format!("{tag}_producer"), &cfg, &iox).expect("producer node");
    let cons = Ipc::open(&format!("{tag}_consumer"), &cfg, &iox).expect("consumer node");
    (prod, cons)
}

/// A subscriber seen through the loop with a deadline of the test's choosing.
struct WithDeadline<'a>(&'a FixedSubscriber<ControlCommand>, Duration);

impl Input for WithDeadline<'_> {
    fn listener(&self) -> &iceoryx2::port::listener::Listener<aligndrive_ipc::service::Service> {
        self.0.listener()
    }
    fn deadline(&self) -> Option<Duration> {
        Some(self.1)
    }
}

/// Sends round `k`: a tensor sample loaned, written in place and sent, and a command published.
fn send_round(tensors: &mut TensorPublisher, commands: &FixedPublisher<ControlCommand>, k: u64) {
    let mut s = tensors.loan().expect("loan");
    s.payload_mut()[0] = k as f32;
    s.user_header_mut().frame_id = k;
    tensors.send(s).expect("send tensor");
    let header = FrameHeader {
        frame_id: k,
        ..FrameHeader::default()
    };
    let cmd = ControlCommand {
        steer: 0.25,
        ..ControlCommand::default()
    };
    commands.publish(&header, cmd).expect("publish command");
}

#[test]
fn publishing_receiving_and_waiting_allocate_nothing_once_warm() {
    const WARM: u64 = 8;
    const ROUNDS: u64 = 100;
    let (prod, cons) = nodes("evl_alloc");
    let tensor_sub = TensorSubscriber::new(&cons, Topic::Features).expect("tensor subscriber");
    let command_sub: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&cons, Topic::Command).expect("command subscriber");
    let mut tensors = TensorPublisher::new(&prod, Topic::Features).expect("tensor publisher");
    let commands: FixedPublisher<ControlCommand> =
        FixedPublisher::new(&prod, Topic::Command).expect("command publisher");
    let stop = AtomicBool::new(false);
    let (mut k, mut tensor_seen, mut command_seen) = (0u64, false, false);
    let mut before = 0;
    send_round(&mut tensors, &commands, k);
    // One loop, as a stage runs it: each round is received in place, then the next is sent.
    EventLoop::run(&[&tensor_sub, &command_sub], None, &stop, |w| {
        match w {
            Wake::Data(0) => {
                while let Some(got) = tensor_sub.receive().expect("receive tensor") {
                    assert_eq!(got.payload()[0], k as f32);
                    tensor_seen = true;
                }
            }
            Wake::Data(1) => {
                while let Some(got) = command_sub.receive().expect("receive command") {
                    assert_eq!(got.user_header().frame_id, k);
                    command_seen = true;
                }
            }
            _ => {}
        }
        if !(tensor_seen && command_seen) {
            return ControlFlow::Continue(());
        }
        (tensor_seen, command_seen) = (false, false);
        k += 1;
        if k == WARM {
            before = thread_allocations();
        }
        if k == WARM + ROUNDS {
            return ControlFlow::Break(());
        }
        send_round(&mut tensors, &commands, k);
        ControlFlow::Continue(())
    })
    .expect("event loop");
    let made = thread_allocations() - before;
    assert_eq!(
        made, 0,
        "{ROUNDS} rounds (a tensor loaned, written and sent, a command published, the event loop \
         woken by both, both received in place) made {made} heap allocations"
    );
}

#[test]
fn a_deadline_is_missed_once_per_period_never_early_and_restarts_on_data() {
    let (prod, cons) = nodes("evl_deadline");
    let sub: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&cons, Topic::Command).expect("command subscriber");
    let commands: FixedPublisher<ControlCommand> =
        FixedPublisher::new(&prod, Topic::Command).expect("command publisher");
    let period = Duration::from_millis(30);
    let input = WithDeadline(&sub, period);
    let stop = AtomicBool::new(false);
    let t0 = Instant::now();
    // (when, what): the input stays silent for three misses, then gets one command.
    let mut log: Vec<(Instant, Wake)> = Vec::with_capacity(64);
    let mut sent_at = None;
    EventLoop::run(&[&input], Some(Duration::from_millis(20)), &stop, |w| {
        let now = Instant::now();
        log.push((now, w));
        let misses = log
            .iter()
            .filter(|(_, w)| matches!(w, Wake::Missed(_)))
            .count();
        if misses == 3 && sent_at.is_none() {
            commands
                .publish(&FrameHeader::default(), ControlCommand::default())
                .expect("publish");
            sent_at = Some(Instant::now());
        }
        if let Wake::Data(0) = w {
            while sub.receive().expect("receive").is_some() {}
        }
        if misses == 5 || now - t0 > Duration::from_secs(20) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .expect("event loop");
    let misses: Vec<Instant> = log
        .iter()
        .filter_map(|(t, w)| matches!(w, Wake::Missed(0)).then_some(*t))
        .collect();
    let ticks: Vec<Instant> = log
        .iter()
        .filter_map(|(t, w)| matches!(w, Wake::Tick).then_some(*t))
        .collect();
    let data: Vec<Instant> = log
        .iter()
        .filter_map(|(t, w)| matches!(w, Wake::Data(0)).then_some(*t))
        .collect();
    assert_eq!(misses.len(), 5, "wakes: {log:?}");
    assert_eq!(data.len(), 1, "the one command woke the loop once: {log:?}");
    let sent = sent_at.expect("the command was sent");
    assert!(data[0] >= sent);
    // Never early: the j-th miss of a silent stretch comes at least j periods after the stretch
    // began (boundaries stay on the period grid, so a late report does not delay the next).
    let (before, after): (Vec<Instant>, Vec<Instant>) = misses.iter().partition(|t| **t < sent);
    assert_eq!(before.len(), 3, "wakes: {log:?}");
    for (j, t) in before.iter().enumerate() {
        assert!(
            *t - t0 >= period * (j as u32 + 1),
            "miss {j} after {:?}",
            *t - t0
        );
    }
    // The command restarted the deadline: the misses after it count from when it arrived.
    for (j, t) in after.iter().enumerate() {
        assert!(
            *t - sent >= period * (j as u32 + 1),
            "miss {j} {:?} after the data",
            *t - sent
        );
    }
    let tick = Duration::from_millis(20);
    assert!(ticks.len() >= 2, "ticks: {log:?}");
    for (j, t) in ticks.iter().enumerate() {
        assert!(
            *t - t0 >= tick * (j as u32 + 1),
            "tick {j} after {:?}",
            *t - t0
        );
    }
}

#[test]
fn a_loop_with_nothing_to_wait_on_is_refused() {
    let stop = AtomicBool::new(false);
    let e = EventLoop::run(&[], None, &stop, |_| ControlFlow::Continue(()))
        .expect_err("an empty loop would block forever");
    assert!(e.to_string().contains("nothing to wait on"), "{e}");
}
