//! Cost of the span recorder: records N spans (a perception-like nest: a stage span with a
//! backbone, an FPN and six decoder layers each holding a deformable aggregation) with
//!
//! * no subscriber at all,
//! * the subscriber of a process with `record_spans = false` (fmt layer at `info`; the spans
//!   are at `trace` and thus disabled),
//! * the same plus the span recorder (`record_spans = true`),
//!
//! each in its own process with the subscriber installed globally (as `init_subscriber` does),
//! and prints ns per span. Run: `cargo run --release -p aligndrive-telemetry --example overhead
//! [-- SPANS]`.

use std::hint::black_box;
use std::time::Instant;

use aligndrive_telemetry::SpanRecorder;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::{EnvFilter, Layer, Registry};

/// Spans per call of `frame`.
const PER_FRAME: u64 = 1 + 2 + 6 * 2;

fn frame(i: u64) {
    let _stage = tracing::trace_span!("perception").entered();
    {
        let _b = tracing::trace_span!("backbone").entered();
        black_box(i);
    }
    {
        let _f = tracing::trace_span!("fpn").entered();
        black_box(i);
    }
    for layer in 0..6u64 {
        let _l = tracing::trace_span!("decoder_layer", layer).entered();
        let _d = tracing::trace_span!("deformable_aggregation").entered();
        black_box(layer);
    }
}

/// Best of five timed rounds of `frames / 5` frames each (after a warm-up), in ns per span:
/// the minimum is the least disturbed by other work on the machine.
fn run(frames: u64) -> f64 {
    let round = (frames / 5).max(1);
    for i in 0..round / 10 {
        frame(i);
    }
    (0..5)
        .map(|_| {
            let t = Instant::now();
            for i in 0..round {
                frame(i);
            }
            t.elapsed().as_nanos() as f64 / (round * PER_FRAME) as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn fmt_layer() -> impl Layer<Registry> {
    tracing_subscriber::fmt::layer()
        .with_writer(std::io::sink)
        .with_filter(EnvFilter::new("info"))
}

/// Runs one configuration with its subscriber installed globally, as a process would.
fn child(mode: &str, spans: u64) {
    let frames = (spans / PER_FRAME).max(1);
    // Room for the warm-up and the five rounds.
    let rec = SpanRecorder::new((frames * PER_FRAME * 2 + 16) as usize);
    match mode {
        "none" => {}
        "off" => tracing::subscriber::set_global_default(Registry::default().with(fmt_layer()))
            .expect("no subscriber yet"),
        _ => {
            let filter: Targets = "trace".parse().expect("filter");
            let sub = Registry::default()
                .with(fmt_layer())
                .with(rec.layer().with_filter(filter));
            tracing::subscriber::set_global_default(sub).expect("no subscriber yet");
        }
    }
    println!("{} {} {}", run(frames), rec.len(), rec.dropped());
}

/// Cost of the span recorder, in ns per span.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Spans recorded per configuration.
    #[arg(default_value_t = 1_500_000)]
    spans: u64,
    /// Runs one configuration in this process (the example starts itself with it).
    #[arg(long, hide = true, value_parser = ["none", "off", "on"])]
    child: Option<String>,
}

fn main() {
    let args: Args = clap::Parser::parse();
    let spans = args.spans;
    if let Some(mode) = &args.child {
        child(mode, spans);
        return;
    }
    let exe = std::env::current_exe().expect("own path");
    let measure = |mode: &str| -> (f64, String) {
        let out = std::process::Command::new(&exe)
            .args(["--child", mode, &spans.to_string()])
            .output()
            .expect("run child");
        let text = String::from_utf8_lossy(&out.stdout).trim().to_owned();
        let mut parts = text.splitn(2, ' ');
        let ns = parts
            .next()
            .and_then(|v| v.parse().ok())
            .unwrap_or(f64::NAN);
        (ns, parts.next().unwrap_or("").to_owned())
    };
    println!("{spans} spans per configuration, each in its own process (best of 5 rounds)");
    let (none, _) = measure("none");
    println!("no subscriber                     {none:8.1} ns/span");
    let (off, _) = measure("off");
    println!("subscriber, record_spans = false  {off:8.1} ns/span");
    let (on, counts) = measure("on");
    println!("subscriber, record_spans = true   {on:8.1} ns/span");
    println!(
        "recorder overhead                 {:8.1} ns/span (recorded, dropped: {counts})",
        on - off
    );
}
