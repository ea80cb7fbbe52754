//! Zero copy, really: the producer writes into the loaned shared-memory chunk and the consumer
//! reads the very same file-backed segment in place; neither side holds a heap copy.

use aligndrive_config::Config;
use aligndrive_contracts::Topic;
use aligndrive_ipc::startup::load_iceoryx2_config;
use aligndrive_ipc::{Ipc, TensorPublisher, TensorSubscriber};

/// The file mapped at `addr` in this process (from /proc/self/maps).
fn mapping_of(addr: usize) -> Option<String> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().find_map(|l| {
        let mut it = l.split_whitespace();
        let (lo, hi) = it.next()?.split_once('-')?;
        let (lo, hi) = (
            usize::from_str_radix(lo, 16).ok()?,
            usize::from_str_radix(hi, 16).ok()?,
        );
        let path = it.nth(4)?;
        (lo <= addr && addr < hi).then(|| path.to_string())
    })
}

#[test]
fn producer_writes_and_consumer_reads_the_same_shared_segment() {
    let mut cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
    let tag = std::process::id();
    cfg.runtime.service_prefix = format!("zc{tag}");
    cfg.runtime.iceoryx2_prefix = Some(format!("iox2_zc{tag}_"));
    let iox = load_iceoryx2_config(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/iceoryx2.toml"),
        &cfg,
    )
    .unwrap();
    // Two nodes map the segment independently, as two processes would.
    let prod = Ipc::open("zc_producer", &cfg, &iox).unwrap();
    let cons = Ipc::open("zc_consumer", &cfg, &iox).unwrap();
    let sub = TensorSubscriber::new(&cons, Topic::Features).unwrap();
    let mut publisher = TensorPublisher::new(&prod, Topic::Features).unwrap();
    let layout = publisher.layout().clone();
    let n = layout.len();

    let mut sample = publisher.loan().unwrap();
    let out = sample.payload_mut();
    let wrote_at = out.as_ptr() as usize;
    // The "model" writes its outputs into sub-slices carved from the loaned chunk.
    let fpn0 = layout
        .tensor_mut(out, aligndrive_contracts::layout::features::FPN)
        .unwrap();
    let fpn0_at = fpn0.as_ptr() as usize;
    for (i, x) in fpn0.iter_mut().enumerate() {
        *x = i as f32 * 0.5;
    }
    let producer_file = mapping_of(wrote_at).expect("loaned payload is mapped");
    assert!(
        producer_file.starts_with(&format!("/dev/shm/iox2_zc{tag}_"))
            && producer_file.ends_with(".data"),
        "producer writes into {producer_file}, not into the publisher's shared data segment"
    );
    assert_eq!(mapping_of(fpn0_at), Some(producer_file.clone()));
    publisher.send(sample).unwrap();

    let got = sub.receive().unwrap().expect("sample delivered");
    let read_at = got.payload().as_ptr() as usize;
    let consumer_file = mapping_of(read_at).expect("received payload is mapped");
    assert_eq!(
        consumer_file, producer_file,
        "consumer reads the producer's segment in place"
    );
    assert_eq!(got.payload().len(), n);
    let l0 = sub
        .layout()
        .tensor(got.payload(), aligndrive_contracts::layout::features::FPN)
        .unwrap();
    assert!(l0.iter().enumerate().all(|(i, x)| *x == i as f32 * 0.5));
    sub.layout()
        .check(got.user_header(), got.payload().len())
        .unwrap();
}
