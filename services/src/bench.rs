//! `aligndrive bench transport`: per-hop latency of the perception feature tensor through
//! iceoryx2 with event wake-up (two processes, the real `perception/features` topic and QoS),
//! against one memcpy of the same bytes.

use std::io::{BufRead, BufReader};
use std::ops::ControlFlow;
use std::process::{Command, Stdio};
use std::time::Duration;

use aligndrive_config::Config;
use aligndrive_contracts::Topic;
use aligndrive_ipc::{EventLoop, Input, Ipc, TensorPublisher, TensorSubscriber, Wake};
use aligndrive_runtime::clock::monotonic_ns;
use aligndrive_runtime::process::{startup_checks, stop_flag};
use aligndrive_runtime::stats::LatencyStats;

/// Gives the bench its own service and iceoryx2 prefixes.
pub fn isolate(cfg: &mut Config, tag: &str) {
    cfg.runtime.service_prefix = format!("{}-bench-{tag}", cfg.runtime.service_prefix);
    // One fixed iceoryx2 prefix: iceoryx2 keeps a small `*.global_mgmt` file per prefix in
    // /dev/shm after the last process exits, so per-run prefixes would accumulate them.
    cfg.runtime.iceoryx2_prefix = Some("iox2_bench_".into());
}

/// The subscriber side (a child process): prints `ready`, then `result <n> <p50_us> <p99_us>
/// <max_us>` after `iters` samples.
pub fn run_subscriber(cfg: &Config, iters: u64) -> anyhow::Result<()> {
    let stop = stop_flag()?;
    let iox = startup_checks(cfg)?;
    let ipc = Ipc::open("bench_sub", cfg, &iox)?;
    let sub = TensorSubscriber::new(&ipc, Topic::Features)?;
    let mut stats = LatencyStats::with_window(iters as usize);
    let mut checksum = 0.0f32;
    println!("ready");
    let inputs: [&dyn Input; 1] = [&sub];
    EventLoop::run(&inputs, None, &stop, |w| {
        if let Wake::Data(_) = w {
            while let Ok(Some(s)) = sub.receive() {
                let now = monotonic_ns();
                stats.record_ns(now.saturating_sub(s.user_header().publish_time_ns));
                // Read in place: first and last float of the shared segment.
                let p = s.payload();
                checksum += p[0] + p[p.len() - 1];
            }
        }
        if stats.count() >= iters {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })?;
    println!(
        "result {} {:.1} {:.1} {:.1} {checksum}",
        stats.count(),
        stats.quantile_us(0.5),
        stats.quantile_us(0.99),
        stats.max_us()
    );
    Ok(())
}

/// The publisher side and the report.
pub fn run_transport(
    cfg: &Config,
    config_path: Option<&std::path::Path>,
    iters: u64,
) -> anyhow::Result<String> {
    let tag = std::process::id().to_string();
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
        let mut s = publisher.loan()?;
        s.payload_mut()[0] = i as f32;
        s.user_header_mut().frame_id = i;
        s.user_header_mut().publish_time_ns = monotonic_ns();
        publisher.send(s)?;
        std::thread::sleep(Duration::from_millis(50));
    }
    let result = lines
        .find_map(|l| l.ok().filter(|l| l.starts_with("result ")))
        .ok_or_else(|| anyhow::anyhow!("subscriber gave no result"))?;
    let _ = child.wait();
    let f: Vec<f64> = result
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();

    // One memcpy of the same bytes into a touched buffer.
    let src = vec![1.0f32; floats];
    let mut dst = vec![0.0f32; floats];
    let mut copy = LatencyStats::with_window(iters as usize);
    for _ in 0..iters.min(50) {
        let t = monotonic_ns();
        dst.copy_from_slice(&src);
        copy.record_ns(monotonic_ns() - t);
        std::hint::black_box(&dst);
    }
    let mb = floats as f64 * 4.0 / 1e6;
    Ok(format!(
        "transport bench: perception/features, {floats} f32 = {mb:.1} MB per sample\n\
         iceoryx2 + event wake-up (2 processes): n={} median {:.1} us  p99 {:.1} us  max {:.1} us\n\
         one memcpy of the same bytes:           n={} median {:.1} us  p99 {:.1} us  max {:.1} us",
        f.first().copied().unwrap_or(0.0),
        f.get(1).copied().unwrap_or(0.0),
        f.get(2).copied().unwrap_or(0.0),
        f.get(3).copied().unwrap_or(0.0),
        copy.count(),
        copy.quantile_us(0.5),
        copy.quantile_us(0.99),
        copy.max_us(),
    ))
}

/// `aligndrive bench stages`: the three model stages in one process on synthetic frames (no
/// IPC), `iters` frames after one warm-up frame; returns the latency table. Use it to derive
/// the `[runtime]` budgets of a configuration on a machine.
pub fn run_stages(cfg: &Config, iters: u64) -> anyhow::Result<String> {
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
    let mut out = format!(
        "stage bench: {iters} frames after 1 warm-up, weights {} built in {load_s:.1} s\n",
        crate::weights::describe(cfg)
    );
    for (name, s) in ["perception", "drive_path", "longitudinal"]
        .iter()
        .zip(stats.iter_mut())
    {
        out.push_str(&format!(
            "{name:<13} p50 {:>9.1} ms  max {:>9.1} ms\n",
            s.quantile_us(0.5) / 1000.0,
            s.max_us() / 1000.0
        ));
    }
    Ok(out)
}
