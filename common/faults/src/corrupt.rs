//! In-place tampering with a loaned sample: payload values, the declared shape, the stamps.
//!
//! Plain functions on a header and a float buffer, so every effect is unit-tested on an
//! ordinary `Vec<f32>`; the injector calls them on the shared-memory sample itself (no copy).

use std::ops::Range;

use aligndrive_contracts::{FrameHeader, MAX_TENSORS, Stage};

use crate::plan::Corruption;

/// Floats that can be corrupted in place: a tensor payload (`[f32]`) or the float fields of a
/// fixed-size message gathered as `[&mut f32]`.
pub trait Floats {
    /// Number of floats.
    fn count(&self) -> usize;
    /// The `i`-th float.
    fn at(&mut self, i: usize) -> &mut f32;
}

impl Floats for [f32] {
    fn count(&self) -> usize {
        self.len()
    }
    fn at(&mut self, i: usize) -> &mut f32 {
        &mut self[i]
    }
}

impl Floats for [&mut f32] {
    fn count(&self) -> usize {
        self.len()
    }
    fn at(&mut self, i: usize) -> &mut f32 {
        &mut *self[i]
    }
}

/// The floats a corruption targets: the declared span of tensor `tensor` (clipped to the
/// payload), or the whole payload when no tensor is named or the header declares no such
/// tensor (fixed-size messages declare none).
pub fn target_span(header: &FrameHeader, len: usize, tensor: Option<u64>) -> Range<usize> {
    let whole = 0..len;
    let Some(t) = tensor else { return whole };
    let declared = (header.n_tensors as usize).min(MAX_TENSORS);
    if t as usize >= declared {
        return whole;
    }
    let d = &header.tensors[t as usize];
    let start = (d.offset as usize).min(len);
    let end = start.saturating_add(d.len as usize).min(len);
    if start < end { start..end } else { whole }
}

/// What one corruption should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorruptionSpec {
    /// What to write.
    pub what: Corruption,
    /// Only this declared tensor (`None`: the whole payload).
    pub tensor: Option<u64>,
    /// How many floats (`None`: every float of the span).
    pub n: Option<u64>,
    /// The value of [`Corruption::OutOfRange`].
    pub value: f32,
}

/// Applies `spec` to `header` and `floats` in place; returns how many floats (or, for
/// [`Corruption::Shape`], declared dimensions) were changed. `draw` gives the random numbers
/// that pick the indices when `n` is set (the injector passes the frame's own stream, so the
/// indices of frame N do not depend on earlier frames).
pub fn corrupt_in_place<F: Floats + ?Sized>(
    spec: &CorruptionSpec,
    header: &mut FrameHeader,
    floats: &mut F,
    mut draw: impl FnMut() -> u64,
) -> usize {
    let bad = match spec.what {
        Corruption::Nan => f32::NAN,
        Corruption::Inf => f32::INFINITY,
        Corruption::OutOfRange => spec.value,
        Corruption::Shape => return corrupt_shape(header, spec.tensor.unwrap_or(0)),
    };
    let span = target_span(header, floats.count(), spec.tensor);
    if span.is_empty() {
        return 0;
    }
    match spec.n {
        None => {
            for i in span.clone() {
                *floats.at(i) = bad;
            }
            span.len()
        }
        Some(n) => {
            let width = span.len() as u64;
            for _ in 0..n {
                let i = span.start + (draw() % width) as usize;
                *floats.at(i) = bad;
            }
            n as usize
        }
    }
}

/// Declares a first dimension one larger than the real one for tensor `tensor` (the payload
/// and its length stay as they are, so the consumer's `TensorLayout::check` must refuse the
/// declaration). Returns 0 when the header declares no such tensor.
pub fn corrupt_shape(header: &mut FrameHeader, tensor: u64) -> usize {
    let declared = (header.n_tensors as usize).min(MAX_TENSORS);
    let t = tensor as usize;
    if t >= declared {
        return 0;
    }
    let d = &mut header.tensors[t];
    d.rank = d.rank.max(1);
    d.shape[0] = d.shape[0].wrapping_add(1);
    1
}

fn shift(t: u64, offset_ns: i64) -> u64 {
    // 0 means "not stamped"; keep it so, and never produce 0 from a real stamp.
    if t == 0 {
        0
    } else {
        t.saturating_add_signed(offset_ns).max(1)
    }
}

/// Shifts the stamps `stage` wrote into `header` by `offset_ns`: the publish time, the
/// stage's own start/end stamps and, when `stage` is the sensor, the sensor time (the one
/// every downstream data-age check uses). Stamps inherited from upstream stay as they are.
pub fn skew_stamps(header: &mut FrameHeader, stage: Stage, offset_ns: i64) {
    if offset_ns == 0 {
        return;
    }
    header.publish_time_ns = shift(header.publish_time_ns, offset_ns);
    let i = stage.index();
    header.stage_start_ns[i] = shift(header.stage_start_ns[i], offset_ns);
    header.stage_end_ns[i] = shift(header.stage_end_ns[i], offset_ns);
    // The camera and the vehicle measure: their sensor time is their own clock's.
    if matches!(stage, Stage::Sensor | Stage::Vehicle) {
        header.sensor_time_ns = shift(header.sensor_time_ns, offset_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_contracts::TensorLayout;

    fn sample() -> (FrameHeader, Vec<f32>, TensorLayout) {
        let layout = TensorLayout::new(&[("a", &[2, 3]), ("b", &[4])]).unwrap();
        let mut h = FrameHeader::new(Stage::Perception, 7, 1_000_000_000);
        layout.declare(&mut h);
        (h, vec![0.5; layout.len()], layout)
    }

    fn spec(what: Corruption, tensor: Option<u64>, n: Option<u64>) -> CorruptionSpec {
        CorruptionSpec {
            what,
            tensor,
            n,
            value: 1.0e9,
        }
    }

    #[test]
    fn nan_everywhere_in_place() {
        let (mut h, mut buf, layout) = sample();
        let ptr = buf.as_ptr();
        let n = corrupt_in_place(
            &spec(Corruption::Nan, None, None),
            &mut h,
            &mut buf[..],
            || 0,
        );
        assert_eq!(n, 10);
        assert!(buf.iter().all(|x| x.is_nan()));
        assert_eq!(buf.as_ptr(), ptr, "same buffer: no copy");
        layout.check(&h, buf.len()).unwrap();
    }

    #[test]
    fn inf_only_in_the_named_tensor() {
        let (mut h, mut buf, _) = sample();
        let n = corrupt_in_place(
            &spec(Corruption::Inf, Some(1), None),
            &mut h,
            &mut buf[..],
            || 0,
        );
        assert_eq!(n, 4);
        assert!(buf[..6].iter().all(|x| *x == 0.5));
        assert!(buf[6..].iter().all(|x| *x == f32::INFINITY));
    }

    #[test]
    fn out_of_range_n_values_at_drawn_indices() {
        let (mut h, mut buf, _) = sample();
        let mut draws = [3u64, 4].into_iter();
        let s = CorruptionSpec {
            value: -7.0e6,
            ..spec(Corruption::OutOfRange, Some(0), Some(2))
        };
        corrupt_in_place(&s, &mut h, &mut buf[..], || draws.next().unwrap_or(0));
        let bad: Vec<usize> = (0..buf.len()).filter(|i| buf[*i] != 0.5).collect();
        assert_eq!(bad, [3, 4]);
        assert_eq!(buf[3], -7.0e6);
    }

    #[test]
    fn shape_corruption_is_caught_by_the_layout_check() {
        let (mut h, mut buf, layout) = sample();
        let before = buf.clone();
        assert_eq!(
            corrupt_in_place(
                &spec(Corruption::Shape, Some(1), None),
                &mut h,
                &mut buf[..],
                || 0
            ),
            1
        );
        assert_eq!(buf, before, "payload untouched");
        assert_eq!(h.tensors[1].shape[0], 5);
        assert!(layout.check(&h, buf.len()).is_err());
        // No declared tensor (fixed-size message): nothing to corrupt.
        let mut fixed = FrameHeader::new(Stage::Control, 0, 1);
        assert_eq!(corrupt_shape(&mut fixed, 0), 0);
    }

    #[test]
    fn fields_of_a_fixed_message() {
        let mut h = FrameHeader::new(Stage::Control, 0, 1);
        let (mut steer, mut accel) = (0.1f32, -1.0f32);
        let mut fields = [&mut steer, &mut accel];
        assert_eq!(
            corrupt_in_place(
                &spec(Corruption::Nan, None, None),
                &mut h,
                &mut fields[..],
                || 0
            ),
            2
        );
        assert!(steer.is_nan() && accel.is_nan());
    }

    #[test]
    fn skew_shifts_own_stamps_only() {
        let mut h = FrameHeader::new(Stage::Sensor, 1, 5_000_000_000);
        h.publish_time_ns = 5_100_000_000;
        h.stage_start_ns[0] = 5_000_000_000;
        h.stage_end_ns[0] = 5_050_000_000;
        skew_stamps(&mut h, Stage::Sensor, -500_000_000);
        assert_eq!(h.sensor_time_ns, 4_500_000_000);
        assert_eq!(h.publish_time_ns, 4_600_000_000);
        assert_eq!(h.stage_end_ns[0], 4_550_000_000);
        assert_eq!(h.stage_start_ns[1], 0, "unstamped stays unstamped");
        let mut d = FrameHeader::new(Stage::Perception, 1, 5_000_000_000);
        d.stage_end_ns[1] = 5_200_000_000;
        skew_stamps(&mut d, Stage::Perception, 300_000_000);
        assert_eq!(
            d.sensor_time_ns, 5_000_000_000,
            "inherited sensor time kept"
        );
        assert_eq!(d.stage_end_ns[1], 5_500_000_000);
    }
}
