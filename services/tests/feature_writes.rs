//! Issue 13 point 4: the planning stages sample the FPN features in place. Over one frame at
//! tiny, the bytes drive_path and longitudinal change in this process's writable memory (their
//! scratch, their state, the thread stacks; the features and their own output buffers
//! excluded) are counted, and so are the changed words that hold one of the frame's feature
//! values: a private copy or transpose of the features would put nearly every value somewhere
//! (the test shows the count sees one), sampling them in place almost none. At tiny the
//! features (255 KiB) are smaller than the head's scratch, so the value check, not the byte
//! count, is what tells a copy apart.
//!
//! One test in this binary on purpose: another test's threads would write meanwhile.

use std::collections::HashSet;

use aligndrive_config::Config;
use aligndrive_contracts::TensorLayout;
use aligndrive_contracts::layout::features as f;
use aligndrive_contracts::messages::VehicleState;
use aligndrive_nn::WeightSource;
use aligndrive_runtime::Stage as _;
use aligndrive_runtime::scene::SyntheticScene;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_services::stages::{DrivePathStage, LongitudinalStage, PerceptionStage};
use aligndrive_testkit::memory_writes::{Snapshot, range_of};
use aligndrive_testkit::payloads::Payloads;

fn ctx(i: u64) -> FrameContext {
    FrameContext {
        frame_id: i,
        sensor_time_ns: 1_000_000_000 + i * 100_000_000,
        ego: [0.0, 0.0, 0.0, 5.0],
        learn: true,
    }
}

#[test]
fn planning_stages_change_far_fewer_bytes_than_the_features_hold() {
    let cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
    let mut long = LongitudinalStage::new(&cfg, &root, None).unwrap();
    let Payloads {
        lf,
        lx,
        lp,
        lq,
        fr: mut frame,
        mut fp,
        mut fq,
        ..
    } = Payloads::new(&cfg).unwrap();
    // Four frames of a moving ego, through perception (the features of real frames).
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    let features: Vec<Vec<f32>> = (0..4u64)
        .map(|i| {
            let ego = VehicleState {
                x: i as f32 * 0.5,
                speed: 5.0,
                ..VehicleState::default()
            };
            scene.render(i, &ego, &mut frame).unwrap();
            let mut fx = vec![0.0; lx.len()];
            per.process(&ctx(i), &[&frame], &[&lf], &mut fx, &lx)
                .unwrap();
            fx
        })
        .collect();
    fn fpn<'a>(lx: &TensorLayout, fx: &'a [f32]) -> &'a [f32] {
        lx.tensor(fx, f::FPN).unwrap()
    }
    let fpn_bytes = lx.get(f::FPN).unwrap().len * 4;
    let differ = fpn(&lx, &features[2])
        .iter()
        .zip(fpn(&lx, &features[3]))
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        differ * 4 > fpn_bytes / 2,
        "the features of frames 2 and 3 must differ for the check to mean anything"
    );
    // Frames 0..2 warm the stages up (scratch grown, the plan history and the banks filled).
    for (i, fx) in features.iter().enumerate().take(3) {
        let c = ctx(i as u64);
        dp.process(&c, &[fx], &[&lx], &mut fp, &lp).unwrap();
        long.process(&c, &[&fp, fx], &[&lp, &lx], &mut fq, &lq)
            .unwrap();
    }
    // Perception and the weight source are done: their memory need not be compared.
    drop((per, src, scene, frame));
    // The bit patterns of frame 3's features (zero excluded: scratch is full of zeros).
    let marks: HashSet<u32> = fpn(&lx, &features[3])
        .iter()
        .filter(|v| **v != 0.0)
        .map(|v| v.to_bits())
        .collect();
    let mut exclude: Vec<_> = features.iter().map(|v| range_of(v)).collect();
    exclude.extend([range_of(&fp), range_of(&fq)]);
    let c = ctx(3);
    let mut snap = Snapshot::take(&exclude).unwrap();
    dp.process(&c, &[&features[3]], &[&lx], &mut fp, &lp)
        .unwrap();
    let by_dp = snap.changed(&marks);
    drop(snap);
    let mut snap = Snapshot::take(&exclude).unwrap();
    long.process(&c, &[&fp, &features[3]], &[&lp, &lx], &mut fq, &lq)
        .unwrap();
    let by_long = snap.changed(&marks);
    drop(snap);
    // The check sees a copy: frame 3's features copied over a private buffer of frame 2's.
    let mut private = fpn(&lx, &features[2]).to_vec();
    let mut snap = Snapshot::take(&exclude).unwrap();
    private.copy_from_slice(fpn(&lx, &features[3]));
    std::hint::black_box(&private);
    let by_copy = snap.changed(&marks);
    drop(snap);
    let values = fpn(&lx, &features[3]).len();
    eprintln!(
        "features: {values} FPN values ({fpn_bytes} bytes, {} distinct nonzero); one frame \
         changed {} bytes in drive_path ({} words holding a feature value), {} bytes in \
         longitudinal ({} such words); a private copy of the features: {} bytes ({} words)",
        marks.len(),
        by_dp.bytes,
        by_dp.marked_words,
        by_long.bytes,
        by_long.marked_words,
        by_copy.bytes,
        by_copy.marked_words
    );
    assert!(
        by_copy.marked_words * 10 > values * 9,
        "the check must see a copy: {by_copy:?}"
    );
    for (stage, ch) in [("drive_path", by_dp), ("longitudinal", by_long)] {
        assert_eq!(ch.unmapped_ranges, 0, "{stage}: {ch:?}");
        assert!(
            ch.marked_words * 20 < values,
            "{stage} wrote {} words holding feature values over one frame, more than 5% of the \
             {values} FPN values it should sample in place: does it copy or transpose them?",
            ch.marked_words
        );
    }
}
