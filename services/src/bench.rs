//! `aligndrive bench transport`: what a consumer of the perception feature tensor pays
//! through iceoryx2 with event wake-up (two processes, the real `perception/features` topic and
//! QoS), measured twice, each labelled for what it is:
//!
//! * **hand-off**: publisher loan + send to subscriber receive of a loaned sample, the
//!   subscriber reading nothing (zero copy: independent of the payload size);
//! * **read every byte**: a subscriber that reads the whole payload in place; its latency (loan
//!   to the last byte read) and the read alone (time and throughput, GB/s).
//!
//! Percentiles are nearest-rank, through [`LatencyStats`] (the project's one engine).

use std::io::{BufRead, BufReader};
use std::ops::ControlFlow;
use std::process::{Command, Stdio};
use std::time::Duration;

use aligndrive_config::Config;
use aligndrive_contracts::{Stage, Topic};
use aligndrive_ipc::{EventLoop, Input, Ipc, TensorPublisher, TensorSubscriber, Wake};
use aligndrive_runtime::clock::monotonic_ns;
use aligndrive_runtime::process::{startup_checks, stop_flag};
use aligndrive_runtime::stats::LatencyStats;
use aligndrive_table::TextTable;

/// Gives the bench its own service and iceoryx2 prefixes.
pub fn isolate(cfg: &mut Config, tag: &str) {
    cfg.runtime.service_prefix = format!("{}-bench-{tag}", cfg.runtime.service_prefix);
    // One fixed iceoryx2 prefix: iceoryx2 keeps a small `*.global_mgmt` file per prefix in
    // /dev/shm after the last process exits, so per-run prefixes would accumulate them.
    cfg.runtime.iceoryx2_prefix = Some("iox2_bench_".into());
}

/// What the subscriber of the transport bench does with each sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Consumer {
    /// Receives the sample and reads nothing: the hand-off alone.
    Handoff,
    /// Reads every byte of the payload in place.
    ReadAll,
}

impl Consumer {
    fn arg(self) -> &'static str {
        match self {
            Consumer::Handoff => "handoff",
            Consumer::ReadAll => "read-all",
        }
    }
}

/// Reads every byte of `p` (a wrapping sum of its 4-byte words, which the compiler cannot
/// skip).
fn read_every_byte(p: &[f32]) -> u32 {
    p.iter().fold(0u32, |a, x| a.wrapping_add(x.to_bits()))
}

/// One line of nearest-rank statistics for the parent: `<label> <n> <p50_us> <p99_us> <max_us>`.
fn stats_line(label: &str, s: &mut LatencyStats) -> String {
    format!(
        "{label} {} {:.3} {:.3} {:.3}",
        s.count(),
        s.quantile_us(0.5),
        s.quantile_us(0.99),
        s.max_us()
    )
}

/// The subscriber side (a child process): prints `ready`, then after `iters` samples a
/// `latency` line (loan to receive, or to the last byte read under [`Consumer::ReadAll`]) and,
/// under [`Consumer::ReadAll`], a `read` line (the read alone), each `<n> <p50_us> <p99_us>
/// <max_us>`.
pub fn run_subscriber(cfg: &Config, iters: u64, consumer: Consumer) -> anyhow::Result<()> {
    let stop = stop_flag()?;
    let iox = startup_checks(cfg)?;
    let ipc = Ipc::open("bench_sub", cfg, &iox)?;
    let sub = TensorSubscriber::new(&ipc, Topic::Features)?;
    let mut latency = LatencyStats::with_window(iters as usize);
    let mut read = LatencyStats::with_window(iters as usize);
    let mut checksum = 0u32;
    println!("ready");
    let inputs: [&dyn Input; 1] = [&sub];
    EventLoop::run(&inputs, None, &stop, |w| {
        if let Wake::Data(_) = w {
            while let Ok(Some(s)) = sub.receive() {
                let received = monotonic_ns();
                let loaned = s.user_header().publish_time_ns;
                match consumer {
                    Consumer::Handoff => latency.record_ns(received.saturating_sub(loaned)),
                    Consumer::ReadAll => {
                        checksum = checksum.wrapping_add(read_every_byte(s.payload()));
                        let done = monotonic_ns();
                        latency.record_ns(done.saturating_sub(loaned));
                        read.record_ns(done - received);
                    }
                }
            }
        }
        if latency.count() >= iters {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })?;
    std::hint::black_box(checksum);
    println!("{}", stats_line("latency", &mut latency));
    if consumer == Consumer::ReadAll {
        println!("{}", stats_line("read", &mut read));
    }
    Ok(())
}

/// Nearest-rank statistics a subscriber reported (µs).
#[derive(Debug, Clone, Copy, Default)]
struct Reported {
    n: u64,
    p50: f64,
    p99: f64,
    max: f64,
}

impl Reported {
    fn parse(line: &str) -> anyhow::Result<Self> {
        let f: Vec<&str> = line.split_whitespace().collect();
        let num = |i: usize| -> anyhow::Result<f64> {
            f.get(i)
                .and_then(|x| x.parse().ok())
                .ok_or_else(|| anyhow::anyhow!("the subscriber's line `{line}` does not parse"))
        };
        Ok(Self {
            n: num(1)? as u64,
            p50: num(2)?,
            p99: num(3)?,
            max: num(4)?,
        })
    }
}

/// Runs one subscriber of `consumer` against this process's publisher; returns its lines.
fn measure(
    cfg: &Config,
    config_path: Option<&std::path::Path>,
    iters: u64,
    consumer: Consumer,
) -> anyhow::Result<(usize, Vec<String>)> {
    let tag = format!("{}-{}", std::process::id(), consumer.arg());
    let mut cfg = cfg.clone();
    isolate(&mut cfg, &tag);
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args([
        "bench",
        "transport-sub",
        "--iters",
        &iters.to_string(),
        "--tag",
        &tag,
        "--consumer",
        consumer.arg(),
    ]);
    if let Some(p) = config_path {
        cmd.arg("--config").arg(p);
    }
    let mut child = cmd.stdout(Stdio::piped()).spawn()?;
    let mut lines = BufReader::new(
        child
            .stdout
            .take()
            .ok_or_else(|| anyhow::anyhow!("no stdout"))?,
    )
    .lines();
    let iox = startup_checks(&cfg)?;
    let ipc = Ipc::open("bench_pub", &cfg, &iox)?;
    let mut publisher = TensorPublisher::new(&ipc, Topic::Features)?;
    let floats = publisher.layout().len();
    anyhow::ensure!(
        lines.next().transpose()?.as_deref() == Some("ready"),
        "subscriber did not start"
    );
    // Let the subscriber's connection settle, then send at 20 Hz (a realistic frame rate;
    // wake-up latency grows at low rates, see the iceoryx2 notes).
    std::thread::sleep(Duration::from_millis(200));
    for i in 0..iters + 2 {
        // Stamped before the loan: the hand-off is loan + send + wake-up + receive.
        let loaned = monotonic_ns();
        let mut s = publisher.loan()?;
        s.payload_mut()[0] = i as f32;
        s.user_header_mut().frame_id = i;
        s.user_header_mut().publish_time_ns = loaned;
        publisher.send(s)?;
        std::thread::sleep(Duration::from_millis(50));
    }
    let out: Vec<String> = lines
        .map_while(Result::ok)
        .filter(|l| l.starts_with("latency ") || l.starts_with("read "))
        .collect();
    let status = child.wait()?;
    anyhow::ensure!(
        status.success() && !out.is_empty(),
        "the {} subscriber failed ({status}) or reported nothing",
        consumer.arg()
    );
    Ok((floats, out))
}

/// The publisher side and the report: a Markdown table of the hand-off and of the consumer
/// that reads every byte.
pub fn run_transport(
    cfg: &Config,
    config_path: Option<&std::path::Path>,
    iters: u64,
) -> anyhow::Result<String> {
    let (floats, handoff) = measure(cfg, config_path, iters, Consumer::Handoff)?;
    let (_, read_all) = measure(cfg, config_path, iters, Consumer::ReadAll)?;
    let find = |lines: &[String], label: &str| -> anyhow::Result<Reported> {
        let l = lines
            .iter()
            .find(|l| l.split_whitespace().next() == Some(label))
            .ok_or_else(|| anyhow::anyhow!("the subscriber gave no `{label}` line"))?;
        Reported::parse(l)
    };
    let h = find(&handoff, "latency")?;
    let rl = find(&read_all, "latency")?;
    let rr = find(&read_all, "read")?;
    let bytes = floats as f64 * 4.0;
    // GB/s at a read time in µs.
    let gbps = |us: f64| {
        if us > 0.0 {
            format!("{:.2}", bytes / (us * 1e3))
        } else {
            "-".to_owned()
        }
    };
    let mut t = TextTable::markdown([
        "measure (perception/features, 2 processes, 20 Hz)",
        "n",
        "p50 µs",
        "p99 µs",
        "max µs",
        "GB/s at p50",
    ])
    .right_from(1);
    let us = |x: f64| format!("{x:.1}");
    t.row([
        "hand-off of a loaned sample (loan + send → receive, nothing read)".to_owned(),
        h.n.to_string(),
        us(h.p50),
        us(h.p99),
        us(h.max),
        "-".to_owned(),
    ]);
    t.row([
        "consumer reading every byte: loan → last byte read".to_owned(),
        rl.n.to_string(),
        us(rl.p50),
        us(rl.p99),
        us(rl.max),
        "-".to_owned(),
    ]);
    t.row([
        "consumer reading every byte: the read alone".to_owned(),
        rr.n.to_string(),
        us(rr.p50),
        us(rr.p99),
        us(rr.max),
        gbps(rr.p50),
    ]);
    Ok(format!(
        "transport bench: perception/features, {floats} f32 = {:.2} MB per sample, iceoryx2 + \
         event wake-up; percentiles nearest-rank\n{t}",
        bytes / 1e6
    ))
}

/// The model stages `aligndrive bench stages` times, in its order (and its JSON's names).
pub const MODEL_STAGES: [Stage; 3] = [Stage::Perception, Stage::DrivePath, Stage::Longitudinal];

/// What `aligndrive bench stages` measured.
#[derive(Debug, Clone)]
pub struct StageBench {
    /// Nearest-rank compute p50 of each of [`MODEL_STAGES`] (ns).
    pub p50_ns: [u64; 3],
    /// The printed table.
    pub table: String,
}

/// `aligndrive bench stages`: the three model stages in one process on synthetic frames (no
/// IPC), `iters` frames after one warm-up frame; returns the latency table and the p50s. Use
/// it to derive the `[runtime]` budgets of a configuration on a machine.
pub fn run_stages(cfg: &Config, iters: u64) -> anyhow::Result<StageBench> {
    use aligndrive_contracts::TensorLayout;
    use aligndrive_contracts::messages::VehicleState;
    use aligndrive_runtime::Stage as _;
    use aligndrive_runtime::scene::SyntheticScene;
    use aligndrive_runtime::stage::FrameContext;

    use crate::stages::{DrivePathStage, LongitudinalStage, PerceptionStage};

    let t0 = std::time::Instant::now();
    let src = crate::weights::open(cfg)?;
    let root = src.root();
    let mut perception = PerceptionStage::new(cfg, &root)?;
    let mut drive = DrivePathStage::new(cfg, &root)?;
    let mut long = LongitudinalStage::new(cfg, &root, None)?;
    crate::weights::finish_stage(&src)?;
    let load_s = t0.elapsed().as_secs_f64();
    let (lf, lx, lp, lq) = (
        TensorLayout::frame(cfg)?,
        TensorLayout::features(cfg)?,
        TensorLayout::paths(cfg)?,
        TensorLayout::plan(cfg)?,
    );
    let (mut fr, mut fx, mut fp, mut fq) = (
        vec![0.0f32; lf.len()],
        vec![0.0f32; lx.len()],
        vec![0.0f32; lp.len()],
        vec![0.0f32; lq.len()],
    );
    let mut scene = SyntheticScene::new(cfg)?;
    let mut stats = [
        LatencyStats::with_window(iters as usize),
        LatencyStats::with_window(iters as usize),
        LatencyStats::with_window(iters as usize),
    ];
    let dt_ns = (1e9 / f64::from(cfg.runtime.frame_hz)) as u64;
    for i in 0..=iters {
        let ego = VehicleState::default();
        scene.render(i, &ego, &mut fr)?;
        let ctx = FrameContext {
            frame_id: i,
            sensor_time_ns: 1 + i * dt_ns,
            ego: [0.0; 4],
            learn: true,
        };
        let t = monotonic_ns();
        perception.process(&ctx, &[&fr], &[&lf], &mut fx, &lx)?;
        let t1 = monotonic_ns();
        drive.process(&ctx, &[&fx], &[&lx], &mut fp, &lp)?;
        let t2 = monotonic_ns();
        long.process(&ctx, &[&fp, &fx], &[&lp, &lx], &mut fq, &lq)?;
        let t3 = monotonic_ns();
        if i > 0 {
            stats[0].record_ns(t1 - t);
            stats[1].record_ns(t2 - t1);
            stats[2].record_ns(t3 - t2);
        }
    }
    let mut t = TextTable::markdown(["stage", "p50 ms", "max ms"]).right_from(1);
    let mut p50_ns = [0u64; 3];
    for ((stage, s), p50) in MODEL_STAGES
        .iter()
        .zip(stats.iter_mut())
        .zip(p50_ns.iter_mut())
    {
        *p50 = s.quantile_ns(0.5);
        t.row([
            stage.name().to_owned(),
            format!("{:.1}", *p50 as f64 / 1e6),
            format!("{:.1}", s.max_us() / 1000.0),
        ]);
    }
    Ok(StageBench {
        p50_ns,
        table: format!(
            "stage bench: {iters} frames after 1 warm-up, weights {} built in {load_s:.1} s\n{t}",
            crate::weights::describe(cfg)
        ),
    })
}
