//! `run_augment` end to end through safetensors files, and the errors a bad file gets.

use aligndrive_augment::io::{decode_frames, encode_ground_truth};
use aligndrive_augment::synth::{SynthConfig, synth_frames};
use aligndrive_augment::{AugmentConfig, AugmentError, augment_frame, figure_name, run_augment};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

/// A fresh scratch directory for one test, removed when it drops.
fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("aligndrive-augment-{name}-"))
        .tempdir()
        .unwrap()
}

fn always() -> AugmentConfig {
    AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::paper()
    }
}

/// Rewrites `bytes` with tensor `name` replaced (or removed when `replacement` is `None`).
fn edit(bytes: &[u8], name: &str, replacement: Option<(Dtype, Vec<usize>, Vec<u8>)>) -> Vec<u8> {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .iter()
        .filter(|(n, _)| *n != name)
        .map(|(n, t)| {
            (
                n.to_string(),
                t.dtype(),
                t.shape().to_vec(),
                t.data().to_vec(),
            )
        })
        .collect();
    if let Some((d, s, data)) = replacement {
        owned.push((name.to_string(), d, s, data));
    }
    let views: Vec<_> = owned
        .iter()
        .map(|(n, d, s, data)| (n.clone(), TensorView::new(*d, s.clone(), data).unwrap()))
        .collect();
    safetensors::serialize(views, None).unwrap()
}

#[test]
fn augments_a_file_and_records_what_was_inserted() {
    let scratch_dir = scratch("roundtrip");
    let dir = scratch_dir.path();
    let frames = synth_frames(&SynthConfig::default(), 40);
    let gt = encode_ground_truth(&frames).unwrap();
    // An extra tensor the crate does not know passes through.
    let gt = edit(
        &gt,
        "scene_token",
        Some((Dtype::I64, vec![40], vec![7; 320])),
    );
    let (input, output, figs) = (
        dir.join("gt.safetensors"),
        dir.join("aug.safetensors"),
        dir.join("figs"),
    );
    std::fs::write(&input, &gt).unwrap();

    let report = run_augment(&input, &output, Some(&figs), &always()).unwrap();
    assert_eq!(report.frames, 40);
    assert_eq!(report.figures, 40);
    assert_eq!(
        report.stationary + report.not_sampled + report.no_slot + report.inserted + report.rejected,
        40
    );
    assert!(report.inserted > 20, "{report}");
    assert!(figs.join(figure_name(3)).exists());
    assert!(report.to_string().contains("40 frames"));

    let bytes = std::fs::read(&output).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let status = st.tensor("aug_status").unwrap();
    assert_eq!(status.shape(), [40]);
    assert_eq!(st.tensor("aug_agent_traj").unwrap().shape(), [40, 16, 2]);
    assert_eq!(st.tensor("scene_token").unwrap().data(), &[7u8; 320][..]);
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    assert_eq!(
        meta.metadata().as_ref().unwrap()["format"],
        "aligndrive-augment/1"
    );
    // The labels written are exactly augment_frame's.
    let slots: Vec<i64> = st
        .tensor("aug_slot")
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let back = decode_frames(&edit(&bytes, "aug_status", None), &output).unwrap();
    for ((f, b), slot) in frames.iter().zip(&back.frames).zip(&slots) {
        let a = augment_frame(f, &always()).unwrap();
        assert_eq!(a.frame.ego_disp, b.ego_disp);
        assert_eq!(a.frame.ego_traj, b.ego_traj);
        assert_eq!(a.frame.agents, b.agents);
        assert_eq!(status.data()[f.frame_id as usize], a.outcome.status_code());
        assert_eq!(*slot, a.outcome.insertion().map_or(-1, |i| i.slot as i64));
    }
}

#[test]
fn frame_ids_make_split_files_agree_with_the_whole() {
    let scratch_dir = scratch("split");
    let dir = scratch_dir.path();
    let frames = synth_frames(&SynthConfig::default(), 30);
    let whole = dir.join("whole.safetensors");
    let tail = dir.join("tail.safetensors");
    std::fs::write(&whole, encode_ground_truth(&frames).unwrap()).unwrap();
    std::fs::write(&tail, encode_ground_truth(&frames[20..]).unwrap()).unwrap();
    let cfg = AugmentConfig {
        insert_probability: 0.5,
        seed: 3,
        ..AugmentConfig::default()
    };
    run_augment(&whole, &dir.join("w.out"), None, &cfg).unwrap();
    run_augment(&tail, &dir.join("t.out"), None, &cfg).unwrap();
    let (w, t) = (
        std::fs::read(dir.join("w.out")).unwrap(),
        std::fs::read(dir.join("t.out")).unwrap(),
    );
    let (w, t) = (
        SafeTensors::deserialize(&w).unwrap(),
        SafeTensors::deserialize(&t).unwrap(),
    );
    assert_eq!(
        &w.tensor("aug_status").unwrap().data()[20..],
        t.tensor("aug_status").unwrap().data()
    );
    assert_eq!(
        &w.tensor("ego_disp").unwrap().data()[20 * 15 * 4..],
        t.tensor("ego_disp").unwrap().data()
    );
}

#[test]
fn bad_files_get_errors_that_name_the_tensor_and_leave_no_output() {
    let scratch_dir = scratch("bad");
    let dir = scratch_dir.path();
    let frames = synth_frames(&SynthConfig::default(), 4);
    let gt = encode_ground_truth(&frames).unwrap();
    let output = dir.join("out.safetensors");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "garbage",
            b"not a safetensors file".to_vec(),
            "not a valid safetensors file",
        ),
        (
            "missing",
            edit(&gt, "agent_conf", None),
            "no tensor `agent_conf`",
        ),
        (
            "traj shape",
            edit(
                &gt,
                "ego_traj",
                Some((Dtype::F32, vec![4, 15, 2], vec![0; 4 * 15 * 2 * 4])),
            ),
            "`ego_traj`",
        ),
        (
            "agents shape",
            edit(
                &gt,
                "agents",
                Some((Dtype::F32, vec![4, 8, 6], vec![0; 4 * 8 * 6 * 4])),
            ),
            "x, y, w, l, yaw, vx, vy",
        ),
        (
            "conf shape",
            edit(
                &gt,
                "agent_conf",
                Some((Dtype::F32, vec![4, 7], vec![0; 4 * 7 * 4])),
            ),
            "A=8",
        ),
        (
            "dtype",
            edit(
                &gt,
                "ego_disp",
                Some((Dtype::F64, vec![4, 15], vec![0; 4 * 15 * 8])),
            ),
            "expected F32",
        ),
        (
            "valid dtype",
            edit(
                &gt,
                "agent_valid",
                Some((Dtype::F32, vec![4, 8], vec![0; 4 * 8 * 4])),
            ),
            "U8 or BOOL",
        ),
        (
            "horizon",
            encode_ground_truth(&synth_frames(
                &SynthConfig {
                    steps: 10,
                    ..SynthConfig::default()
                },
                2,
            ))
            .unwrap(),
            "set horizon_s",
        ),
        (
            "nan",
            {
                let mut disp = vec![0u8; 4 * 15 * 4];
                disp[4 * 17..4 * 18].copy_from_slice(&f32::NAN.to_le_bytes());
                edit(&gt, "ego_disp", Some((Dtype::F32, vec![4, 15], disp)))
            },
            "frame 1 (row 1)",
        ),
        (
            "twice",
            edit(&gt, "aug_status", Some((Dtype::U8, vec![4], vec![0; 4]))),
            "already holds",
        ),
    ];
    for (case, bytes, needle) in cases {
        let input = dir.join(format!("{}.safetensors", case.replace(' ', "_")));
        std::fs::write(&input, bytes).unwrap();
        let err = run_augment(&input, &output, None, &AugmentConfig::default()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(needle), "{case}: {msg}");
        assert!(!output.exists(), "{case}: output written despite the error");
    }
    let err = run_augment(
        &dir.join("absent"),
        &output,
        None,
        &AugmentConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(err, AugmentError::Read { .. }), "{err}");
    let bad_cfg = AugmentConfig {
        safe_distance_m: -1.0,
        ..AugmentConfig::default()
    };
    let input = dir.join("good.safetensors");
    std::fs::write(&input, &gt).unwrap();
    let err = run_augment(&input, &output, None, &bad_cfg).unwrap_err();
    assert!(err.to_string().contains("safe_distance_m"), "{err}");
}

#[test]
fn official_run_writes_its_record() {
    let scratch_dir = scratch("official");
    let dir = scratch_dir.path();
    let frames = synth_frames(&SynthConfig::default(), 60);
    let (input, output) = (dir.join("gt.safetensors"), dir.join("aug.safetensors"));
    std::fs::write(&input, encode_ground_truth(&frames).unwrap()).unwrap();
    let cfg = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::default()
    };
    let report = run_augment(&input, &output, None, &cfg).unwrap();
    let cars: usize = report.official_cars.iter().sum();
    assert_eq!(cars + report.too_short + report.no_slot, 60, "{report}");
    assert!(cars > 30 && report.too_short > 0, "{report}");
    assert!(
        report.to_string().contains("virtual cars (official"),
        "{report}"
    );
    let bytes = std::fs::read(&output).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("aug_agent_traj_2hz").unwrap().shape(), [60, 7, 2]);
    assert_eq!(
        st.tensor("aug_aggressive_traj").unwrap().shape(),
        [60, 16, 2]
    );
    let status = st.tensor("aug_status").unwrap().data().to_vec();
    let geometry = st.tensor("aug_geometry").unwrap().data().to_vec();
    let back = decode_frames(&edit(&bytes, "aug_status", None), &output).unwrap();
    for (f, b) in frames.iter().zip(&back.frames) {
        let a = augment_frame(f, &cfg).unwrap();
        let row = f.frame_id as usize;
        assert_eq!(status[row], a.outcome.status_code());
        assert!([7, 8, 9].contains(&status[row]), "{}", status[row]);
        assert_eq!(
            geometry[row],
            a.outcome
                .official()
                .map_or(0, |o| o.plan.car.geometry.code())
        );
        assert_eq!(a.frame.ego_traj, b.ego_traj);
        assert_eq!(a.frame.agents, b.agents);
    }
    // The switch: the same file through the paper's algorithm writes paper statuses.
    let paper = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::paper()
    };
    run_augment(&input, &output, None, &paper).unwrap();
    let bytes = std::fs::read(&output).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert!(
        st.tensor("aug_status")
            .unwrap()
            .data()
            .iter()
            .all(|s| *s <= 6)
    );
}
